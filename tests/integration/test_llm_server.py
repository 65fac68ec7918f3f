"""The openai backend against a real OpenAI-compatible server: llama.cpp's,
from ``llama-cpp-python[server]``, serving a tiny GGUF model this test
writes itself (llama architecture, random weights, a byte-level
vocabulary). Its answers are garbage, which is the point: through the
format fallbacks the backend must still end in a valid decision or in a
HOLD whose reason is recorded.

``llama-cpp-python`` has no CPU wheel on the package index, so it is built
from source once (about 11 CPU-minutes) into ``~/.cache/lead-wheels``
and installed, with its pinned server dependencies, into a virtualenv of
its own under ``~/.cache/lead-llama-server`` (outside the clone, beside
nothing of the project's). Later runs find both and start at once. The
test triggers the build itself, so ``deploy/test.sh`` and CI need nothing
else; ``python -m tests.integration.test_llm_server`` prepares it ahead.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from schemas.llm import Decision
from services.slow_llm.backend import RequestFormat
from services.slow_llm.cache import ResponseCache
from services.slow_llm.config import OpenAISettings
from services.slow_llm.openai_backend import OpenAIBackend
from services.slow_llm.prompt import exemplar_query
from services.slow_llm.worker import Worker
from tests.conftest import free_port

LLAMA_CPP_PYTHON = "0.3.36"
"""The pinned llama-cpp-python release (it vendors its llama.cpp)."""
SERVER_PINS = (
    "uvicorn==0.54.0",
    "fastapi==0.163.2",
    "pydantic-settings==2.16.3",
    "sse-starlette==3.7.0",
    "starlette-context==0.3.6",
    "diskcache==5.6.3",
    "jinja2==3.1.6",
)
"""The server extra's dependencies, pinned."""
CMAKE_ARGS = " ".join(
    (
        "-DLLAVA_BUILD=OFF",  # no multimodal library
        "-DGGML_NATIVE=OFF",  # portable code: the cached wheel outlives the CPU check
        "-DLLAMA_BUILD_TESTS=OFF",
        "-DLLAMA_BUILD_EXAMPLES=OFF",
        "-DLLAMA_BUILD_TOOLS=OFF",
        "-DLLAMA_BUILD_SERVER=OFF",
    )
)
CACHE_ROOT = Path.home() / ".cache"
WHEELS = CACHE_ROOT / "lead-wheels"
SERVER_ENV = CACHE_ROOT / "lead-llama-server" / f"venv-{LLAMA_CPP_PYTHON}"
BUILD_TIMEOUT_S = 3600.0


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Hold an exclusive lock file (parallel runs build only once)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _run(argv: list[str], *, env: dict[str, str] | None = None, what: str) -> None:
    done = subprocess.run(
        argv,
        env={**os.environ, **(env or {})},
        capture_output=True,
        text=True,
        timeout=BUILD_TIMEOUT_S,
        check=False,
    )
    if done.returncode != 0:
        raise RuntimeError(
            f"{what} failed ({done.returncode}):\n{done.stdout[-3000:]}\n"
            f"{done.stderr[-3000:]}"
        )


def ensure_wheel() -> Path:
    """The cached llama-cpp-python wheel, built from source if missing."""
    pattern = f"llama_cpp_python-{LLAMA_CPP_PYTHON}-*.whl"
    with _locked(WHEELS / ".build.lock"):
        found = sorted(WHEELS.glob(pattern))
        if found:
            return found[-1]
        with tempfile.TemporaryDirectory(prefix="lead-llama-build-") as out:
            _run(
                [
                    sys.executable,
                    "-m",
                    "pip",
                    "wheel",
                    "--no-deps",
                    "--no-binary",
                    "llama-cpp-python",
                    "--disable-pip-version-check",
                    "-w",
                    out,
                    f"llama-cpp-python=={LLAMA_CPP_PYTHON}",
                ],
                env={
                    "CMAKE_ARGS": CMAKE_ARGS,
                    "CMAKE_BUILD_PARALLEL_LEVEL": str(os.cpu_count() or 2),
                },
                what="building llama-cpp-python",
            )
            [built] = Path(out).glob(pattern)
            target = WHEELS / built.name
            shutil.move(str(built), target)
            return target


def ensure_server_python() -> Path:
    """The Python of the server's own virtualenv, created if missing."""
    wheel = ensure_wheel()
    python = SERVER_ENV / "bin" / "python"
    stamp = SERVER_ENV / ".lead-ready"
    want = json.dumps([wheel.name, *SERVER_PINS])
    with _locked(SERVER_ENV.parent / ".env.lock"):
        if stamp.exists() and stamp.read_text() == want and python.exists():
            return python
        shutil.rmtree(SERVER_ENV, ignore_errors=True)
        _run([sys.executable, "-m", "venv", str(SERVER_ENV)], what="creating the venv")
        _run(
            [
                str(python),
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
                f"llama_cpp_python[server] @ {wheel.as_uri()}",
                *SERVER_PINS,
            ],
            what="installing the llama.cpp server",
        )
        stamp.write_text(want)
    return python


def write_tiny_gguf(path: Path, *, seed: int = 0) -> Path:
    """A llama-architecture GGUF with random weights and a byte vocabulary.

    The vocabulary is SentencePiece-style: ``<unk>``, ``<s>``, ``</s>``, the
    word boundary ``▁`` and the 256 byte tokens ``<0x00>`` .. ``<0xFF>``, so
    any text tokenizes (by byte fallback) and any output detokenizes.
    """
    import gguf

    n_embd, n_ff, n_layer, n_head, ctx = 64, 128, 2, 4, 32768
    rng = np.random.default_rng(seed)
    tokens = ["<unk>", "<s>", "</s>", "\u2581"] + [f"<0x{b:02X}>" for b in range(256)]
    types = [
        gguf.TokenType.UNKNOWN,
        gguf.TokenType.CONTROL,
        gguf.TokenType.CONTROL,
        gguf.TokenType.NORMAL,
    ] + [gguf.TokenType.BYTE] * 256
    writer = gguf.GGUFWriter(str(path), "llama")
    writer.add_name("lead-tiny-random")
    writer.add_context_length(ctx)
    writer.add_embedding_length(n_embd)
    writer.add_block_count(n_layer)
    writer.add_feed_forward_length(n_ff)
    writer.add_head_count(n_head)
    writer.add_head_count_kv(n_head)
    writer.add_rope_dimension_count(n_embd // n_head)
    writer.add_layer_norm_rms_eps(1e-5)
    writer.add_file_type(gguf.LlamaFileType.ALL_F32)
    writer.add_tokenizer_model("llama")
    writer.add_token_list(tokens)
    writer.add_token_scores([0.0] * len(tokens))
    writer.add_token_types(types)
    writer.add_unk_token_id(0)
    writer.add_bos_token_id(1)
    writer.add_eos_token_id(2)

    def weight(*shape: int) -> np.ndarray:
        return (rng.standard_normal(shape) * 0.05).astype(np.float32)

    ones = np.ones(n_embd, dtype=np.float32)
    writer.add_tensor("token_embd.weight", weight(len(tokens), n_embd))
    writer.add_tensor("output_norm.weight", ones)
    writer.add_tensor("output.weight", weight(len(tokens), n_embd))
    for i in range(n_layer):
        blk = f"blk.{i}"
        writer.add_tensor(f"{blk}.attn_norm.weight", ones)
        for name in ("attn_q", "attn_k", "attn_v", "attn_output"):
            writer.add_tensor(f"{blk}.{name}.weight", weight(n_embd, n_embd))
        writer.add_tensor(f"{blk}.ffn_norm.weight", ones)
        writer.add_tensor(f"{blk}.ffn_gate.weight", weight(n_ff, n_embd))
        writer.add_tensor(f"{blk}.ffn_up.weight", weight(n_ff, n_embd))
        writer.add_tensor(f"{blk}.ffn_down.weight", weight(n_embd, n_ff))
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()
    return path


@pytest.fixture(scope="module")
def llama_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A llama.cpp OpenAI-compatible server on loopback; yields its /v1 URL."""
    python = ensure_server_python()
    folder = tmp_path_factory.mktemp("llama")
    model = write_tiny_gguf(folder / "tiny-random.gguf")
    port = free_port()
    log = open(folder / "server.log", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        [
            str(python),
            "-m",
            "llama_cpp.server",
            "--model",
            str(model),
            "--model_alias",
            "tiny-random",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--n_ctx",
            "32768",
            "--n_threads",
            "2",
            "--chat_format",
            "chatml",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )
    base_url = f"http://127.0.0.1:{port}/v1"
    try:
        deadline = time.monotonic() + 120.0
        while True:
            if proc.poll() is not None:
                raise RuntimeError(
                    "llama.cpp server exited:\n"
                    + (folder / "server.log").read_text(errors="replace")[-3000:]
                )
            try:
                if (
                    httpx.get(
                        f"{base_url}/models", timeout=2.0, trust_env=False
                    ).status_code
                    == 200
                ):
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("llama.cpp server did not come up in 120 s")
            time.sleep(0.5)
        yield base_url
    finally:
        proc.terminate()
        try:
            proc.wait(15.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
        log.close()


def _backend(base_url: str, cache: ResponseCache | None, **settings) -> OpenAIBackend:
    return OpenAIBackend(
        OpenAISettings(
            base_url=base_url,
            model="tiny-random",
            max_tokens=48,
            read_timeout_s=300.0,
            trust_env=False,
            **settings,
        ),
        api_key=None,
        cache=cache,
    )


@pytest.mark.slow
@pytest.mark.timeout(BUILD_TIMEOUT_S + 600)
def test_garbage_from_a_real_server_ends_in_a_valid_decision_or_recorded_hold(
    llama_server: str, tmp_path: Path
) -> None:
    query = exemplar_query().model_copy(update={"deadline_s": 240.0})
    cache = ResponseCache(tmp_path / "cache.sqlite")
    backend = _backend(llama_server, cache)
    worker = Worker("w-llama", backend)
    try:
        reply = worker.handle(query)
        # llama-cpp-python's request model knows only "text" and "json_object":
        # json_schema is refused (HTTP 500 naming response_format), json_object
        # with the schema is taken and turned into a grammar, and remembered
        assert backend.start_format() is RequestFormat.JSON_OBJECT_SCHEMA
        assert reply.decision in query.offered
        if reply.valid:
            assert reply.fallback_reason is None
        else:
            assert reply.decision is Decision.HOLD and reply.fallback_reason
        assert reply.prompt_tokens > 1000  # the whole prompt was read
        again = worker.handle(query)
    finally:
        worker.close()
    assert again.cache_hit
    assert (again.decision, again.valid, again.fallback_reason) == (
        reply.decision,
        reply.valid,
        reply.fallback_reason,
    )
    assert again.reasoning == reply.reasoning


@pytest.mark.slow
@pytest.mark.timeout(BUILD_TIMEOUT_S + 600)
def test_a_json_grammar_without_the_schema_ends_valid_or_in_a_recorded_hold(
    llama_server: str,
) -> None:
    query = exemplar_query().model_copy(update={"deadline_s": 240.0})
    backend = _backend(llama_server, None, formats=["json_object", "text"])
    worker = Worker("w-llama", backend)
    try:
        reply = worker.handle(query)
    finally:
        worker.close()
    # any JSON, or failing that text: a valid id only by luck, else HOLD
    # with the reason (a JSON object without a decision moves on to text)
    assert backend.start_format() in (RequestFormat.JSON_OBJECT, RequestFormat.TEXT)
    assert reply.decision in query.offered
    assert reply.valid or (reply.decision is Decision.HOLD and reply.fallback_reason)
    assert reply.prompt_tokens > 1000


if __name__ == "__main__":
    print(ensure_server_python())
