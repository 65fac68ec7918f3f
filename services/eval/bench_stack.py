"""The stack of processes ``lead bench`` measures, and the measurements on it.

:class:`BenchStack` starts, on free loopback ports, one ``lead router`` and
every process the figures need, as separate processes of one
:class:`~services.common.procs.ProcessGroup` (all stopped on exit, even on
an error or Ctrl-C):

- the pub/sub echo (``services.eval.bench_pubsub``);
- the AD stack on run ``bench-ad``: the timed world service
  (``services.eval.bench_sim``), ``lead planner`` and ``lead arbiter
  --no-llm``;
- the expert run on ``bench-expert``: the timed world service and
  ``lead expert``;
- the model server (``services.eval.bench_llm``) and four ``lead worker
  --backend openai --concurrency 1`` processes on it.

Everything starts at once and then idles while one measurement at a time
runs, so the figures do not share the two cores with start-ups.
"""

from __future__ import annotations

import json
import socket
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from schemas.route import RouteSpec, TrafficSpec
from schemas.sim import AdminOp, AdminRequest, SimState, TimeMode
from schemas.topics import ADMIN
from services.common.procs import ProcessGroup
from services.eval.bench_report import FastLoopSample, LlmSample, RunSample

__all__ = ["AD_RUN", "EXPERT_RUN", "BenchStack", "timings_sample"]

AD_RUN = "bench-ad"
EXPERT_RUN = "bench-expert"
WORKER_IDS = ("bench-w1", "bench-w2", "bench-w3", "bench-w4")
READY_TIMEOUT_S = 120.0
"""Start-up allowance of one process (two shared cores, many starting at once)."""
ADMIN_TIMEOUT_S = 30.0


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def bench_route(vehicles: int = 50, pedestrians: int = 10) -> RouteSpec:
    """The headline world of ``lead bench`` as a route (town02's grid)."""
    from services.eval.bench_world import BENCH_ROUTE

    town, path = BENCH_ROUTE
    return RouteSpec(
        id="bench-loop",
        town=town,
        path=list(path),
        traffic=TrafficSpec(vehicles=vehicles, pedestrians=pedestrians),
    )


def timings_sample(data: dict[str, Any], warmup_ticks: int) -> FastLoopSample:
    """The lockstep figures of a timed world service's file (see ``bench_sim``).

    The first ``warmup_ticks`` ticks (first inferences, caches) are left
    out; a tick without its ControlCommand counts as late and its loop
    time is not a sample.
    """
    fields = data["fields"]
    rows = np.asarray(data["rows"], float).reshape(-1, len(fields))[warmup_ticks:]
    if len(rows) < 2:
        raise RuntimeError(f"only {len(rows)} timed ticks (status {data['status']!r})")
    col = {name: rows[:, i] for i, name in enumerate(fields)}
    loop = (col["control"] - col["sent"]) * 1e3
    answered = np.isfinite(loop)
    world = ((col["sent"] - col["start"]) + (col["end"] - col["control"])) * 1e3
    to_plan = (col["plan"] - col["sent"]) * 1e3
    planned = answered & np.isfinite(to_plan)
    return FastLoopSample(
        loop_ms=loop[answered].tolist(),
        tick_ms=((col["end"] - col["start"]) * 1e3).tolist(),
        world_ms=world[answered].tolist(),
        sim_s=len(rows) * float(data["dt_s"]),
        wall_s=float(col["end"][-1] - col["start"][0]),
        late_controls=int((~answered).sum()),
        to_plan_ms=to_plan[planned].tolist(),
        after_plan_ms=(loop - to_plan)[planned].tolist(),
        inference_ms=col["inference_ms"][planned].tolist(),
    )


class BenchStack:
    """Router and services for the process-level figures (a context manager)."""

    def __init__(self, log_dir: Path, *, planner: bool = True) -> None:
        self.log_dir = Path(log_dir)
        self.group = ProcessGroup(self.log_dir)
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.llm_port = _free_port()
        self.with_planner = planner
        self._buses: dict[str, Any] = {}

    # -- life cycle ------------------------------------------------------------------
    def __enter__(self) -> BenchStack:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _module(self, name: str, module: str, *args: str) -> Any:
        return self.group.start(name, [sys.executable, "-m", module, *args])

    def start(self) -> None:
        """Start every process and wait until each says it is ready."""
        g = self.group
        router = g.start_lead("router", "router", "--listen", self.endpoint)
        g.wait_ready(router, "router ready", READY_TIMEOUT_S)
        peer = ["--connect", self.endpoint, "--log-level", "warning"]
        runs = [(EXPERT_RUN, [("expert", ["expert"])])]
        if self.with_planner:
            runs.append(
                (
                    AD_RUN,
                    [("planner", ["planner"]), ("arbiter", ["arbiter", "--no-llm"])],
                )
            )
        ready = [
            (
                self._module(
                    "echo", "services.eval.bench_pubsub", "--connect", self.endpoint
                ),
                "echo ready",
            ),
            (
                self._module(
                    "llm", "services.eval.bench_llm", "--port", str(self.llm_port)
                ),
                "llm server ready",
            ),
        ]
        for run, agents in runs:
            timings = ["--timings", str(self.timings_path(run))]
            sim = self._module(
                f"sim-{run}", "services.eval.bench_sim", *timings, "--run", run, *peer
            )
            ready.append((sim, "sim ready"))
            for name, argv in agents:
                child = g.start_lead(name, *argv, "--run", run, *peer)
                ready.append((child, f"{name} ready"))
        openai = [
            "--backend", "openai", "--base-url", f"http://127.0.0.1:{self.llm_port}/v1",
            "--model", "bench-300ms", "--concurrency", "1", "--no-cache",
        ]  # fmt: skip
        for worker_id in WORKER_IDS:
            child = g.start_lead(worker_id, "worker", "--id", worker_id, *openai, *peer)
            ready.append((child, "worker ready"))
        for child, marker in ready:
            g.wait_ready(child, marker, READY_TIMEOUT_S)

    def close(self) -> None:
        """Close the bench's sessions and stop every process it started."""
        for bus in self._buses.values():
            bus.close()
        self._buses.clear()
        self.group.stop_all()

    def timings_path(self, run: str) -> Path:
        return self.log_dir / f"timings-{run}.json"

    def bus(self, run: str) -> Any:
        """The bench's own session (a peer of the router) for run ``run``."""
        if run not in self._buses:
            from services.common.zenoh_bus import ZenohBus
            from services.common.zenoh_settings import ZenohSettings

            self._buses[run] = ZenohBus(
                ZenohSettings(mode="peer", connect=[self.endpoint]), run=run
            )
        return self._buses[run]

    # -- measurements ----------------------------------------------------------------
    def pubsub(self, payload_bytes: int, messages: int) -> Any:
        """One-way latency of a SensorFrame-sized message via the router."""
        from services.eval.bench_pubsub import measure_pubsub

        return measure_pubsub(self.endpoint, payload_bytes, messages)

    def lockstep(
        self, run: str, route: RouteSpec, sim_s: float, warmup_ticks: int
    ) -> FastLoopSample:
        """Drive ``route`` in lockstep on ``run`` for ``sim_s`` of sim time
        (or to its end) and read the timed world service's figures."""
        bus = self.bus(run)
        path = self.timings_path(run)
        path.unlink(missing_ok=True)
        if not bus.wait_for_server(ADMIN, 30.0):
            raise RuntimeError(f"no world service answers on run {run}")

        def admin(op: AdminOp, **kw: Any) -> Any:
            reply = bus.get(ADMIN, AdminRequest(op=op, **kw), timeout_s=ADMIN_TIMEOUT_S)
            if not reply.ok:
                raise RuntimeError(f"{run}: {op.value} refused: {reply.message}")
            return reply

        admin(AdminOp.LOAD_ROUTE, route=route, seed=0, time_mode=TimeMode.LOCKSTEP)
        admin(AdminOp.START)
        wall_limit = time.monotonic() + 60.0 + 4.0 * sim_s
        while True:
            status = admin(AdminOp.STATUS).status
            if status.state is SimState.ENDED or status.sim_time_s >= sim_s:
                break
            if time.monotonic() > wall_limit:
                break
            time.sleep(0.05)
        if status.state is not SimState.ENDED:
            admin(AdminOp.STOP)
        deadline = time.monotonic() + 15.0
        while not path.exists():
            if time.monotonic() > deadline:
                raise RuntimeError(f"{run}: the world service wrote no timings")
            time.sleep(0.05)
        return timings_sample(json.loads(path.read_text()), warmup_ticks)

    def fast_loop(self, sim_s: float, warmup_ticks: int) -> FastLoopSample:
        """The AD stack (world, planner, arbiter --no-llm) in lockstep."""
        if not self.with_planner:
            raise RuntimeError("the stack was started without the planner")
        return self.lockstep(AD_RUN, bench_route(), sim_s, warmup_ticks)

    def expert_run(self, sim_s: float, warmup_ticks: int) -> RunSample:
        """The world with the expert, in lockstep."""
        s = self.lockstep(EXPERT_RUN, bench_route(), sim_s, warmup_ticks)
        return RunSample(
            sim_s=s.sim_s,
            wall_s=s.wall_s,
            tick_ms=s.tick_ms,
            world_ms=s.world_ms,
            late_controls=s.late_controls,
        )

    def llm(self, counts: tuple[int, ...], duration_s: float) -> list[LlmSample]:
        """Decisions per second for each number of workers, at saturation."""
        from services.eval.bench_llm import saturate

        bus = self.bus(AD_RUN)
        everyone = frozenset(WORKER_IDS)
        # first queries open the HTTP connections and load the prompt templates
        saturate(bus, everyone, 0.0, "warm")
        out = []
        for n in counts:
            if n > len(WORKER_IDS):
                raise ValueError(f"{n} workers asked for, {len(WORKER_IDS)} started")
            workers = frozenset(WORKER_IDS[:n])
            out.append(saturate(bus, workers, duration_s, f"sat{n}"))
        return out
