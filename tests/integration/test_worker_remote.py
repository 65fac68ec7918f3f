"""A worker "on another host": a client over TLS with user/password, using
the shipped ``deploy/zenoh/router-tls.json5`` and ``remote-worker.json5``
with their placeholders filled in (a private CA made for the test, loopback
addresses only)."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from schemas.llm import Decision
from schemas.topics import LLM_ALIVE, LLM_WORKER
from services.common.procs import ProcessGroup
from services.common.zenoh_bus import ZenohBus, open_session
from services.common.zenoh_settings import ZenohSettings
from services.slow_llm.prompt import exemplar_query
from tests.conftest import free_port

pytestmark = [
    pytest.mark.zenoh,
    pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl"),
]

ROOT = Path(__file__).resolve().parents[2]


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(
        ["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60
    )


def _uncommented(json5: str) -> str:
    return "\n".join(line.split("//")[0] for line in json5.splitlines())


def make_certificates(folder: Path) -> None:
    """A CA and a router certificate for ``localhost`` (EC keys: quick)."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.crt",
             "-subj", "/CN=lead-test-ca", "-days", "2", cwd=folder)  # fmt: skip
    _openssl("req", *ec, "-keyout", "router.key", "-out", "router.csr",
             "-subj", "/CN=localhost", cwd=folder)  # fmt: skip
    (folder / "san.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.crt", "-CAkey", "ca.key",
             "-CAcreateserial", "-out", "router.crt", "-days", "2",
             "-extfile", "san.cnf", cwd=folder)  # fmt: skip


@pytest.fixture
def head_router(tmp_path: Path) -> Iterator[tuple[str, Path, Path]]:
    """(local tcp endpoint, remote worker config, local peer config)."""
    make_certificates(tmp_path)
    (tmp_path / "users.txt").write_text("gpu-box:worker-pw\ncore:core-pw\n")
    tcp, tls = free_port(), free_port()
    router = (ROOT / "deploy/zenoh/router-tls.json5").read_text()
    router = (
        router.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{tcp}")
        .replace("<PUBLIC_HOST>:7448", f"127.0.0.1:{tls}")
        .replace("/etc/lead/tls/", f"{tmp_path}/")
        .replace("/etc/lead/users.txt", str(tmp_path / "users.txt"))
    )
    (tmp_path / "router.json5").write_text(router)
    worker = (ROOT / "deploy/zenoh/remote-worker.json5").read_text()
    worker = (
        worker.replace("<ROUTER_HOST>:7448", f"localhost:{tls}")
        .replace("<WORKER_USER>", "gpu-box")
        .replace("<WORKER_PASSWORD>", "worker-pw")
        .replace("/etc/lead/tls/", f"{tmp_path}/")
    )
    (tmp_path / "worker.json5").write_text(worker)
    for text in (router, worker):  # every placeholder outside comments is filled
        assert "<" not in _uncommented(text)
    # with accounts on the router, the local services need one too
    (tmp_path / "core.json5").write_text(
        '{ mode: "peer", transport: { auth: { usrpwd: '
        '{ user: "core", password: "core-pw" } } } }'
    )
    session = open_session(
        ZenohSettings(mode="router", config_file=tmp_path / "router.json5")
    )
    try:
        yield f"tcp/127.0.0.1:{tcp}", tmp_path / "worker.json5", tmp_path / "core.json5"
    finally:
        session.close()


def test_remote_worker_over_tls_with_user_and_password(
    head_router: tuple[str, Path, Path], tmp_path: Path
) -> None:
    endpoint, worker_config, core_config = head_router
    caller = ZenohBus(
        ZenohSettings(mode="peer", connect=[endpoint], config_file=core_config)
    )
    try:
        watch = caller.watch(LLM_ALIVE)
        with ProcessGroup(tmp_path / "logs") as procs:
            child = procs.start_lead(
                "worker", "worker", "--id", "gpu-box-1", "--config", str(worker_config)
            )
            procs.wait_ready(child, "worker ready", 60.0)
            assert watch.wait_for(lambda alive: "gpu-box-1" in alive, 20.0)
            reply = caller.get(
                LLM_WORKER, exemplar_query(), timeout_s=10.0, id="gpu-box-1"
            )
            assert reply.decision is Decision.OVERTAKE_LEFT and reply.valid
            procs.stop_all()
            assert child.proc.returncode == 0
        assert watch.wait_for(lambda alive: "gpu-box-1" not in alive, 5.0)
    finally:
        caller.close()
