"""Stand-ins for the arbiter's integration tests, usable in-process or as
processes (``python -m tests.integration.arbiter_stack planner|worker ...``).

- :class:`TruthPlanner` publishes a Plan for every tick, **derived from the
  privileged truth** (the expert's own path and speed, actors in the ego
  frame, the signal and stop sign at the next entry). The handoff tests
  use it instead of ``lead planner`` where they need exact detections of
  a constructed scene; the tests that use it say so. Like a planner
  trained without the edge cases, it never passes a standing obstacle: it
  stops behind it.
- :class:`ScriptedWorker` answers ``lead/v1/llm/worker/<id>`` after a set
  wall delay with the first offered decision of a preference list, and
  holds a liveliness token; a scripted slow backend, not a language model.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import numpy as np

from schemas import AdminOp, AdminRequest, SimState
from schemas.common import NavCommand, SignalState
from schemas.llm import Decision, DecisionReply, ReasoningTrace, SceneQuery
from schemas.planner import Plan
from schemas.route import RouteSpec
from schemas.sim import MapRequest, WorldTruth
from schemas.topics import ADMIN, LLM_ALIVE, LLM_WORKER, MAP, PLAN, TRUTH
from services.common.bus import Bus
from services.common.procs import Child, ProcessGroup
from services.driving.control import can_stop
from services.driving.geometry import to_local
from services.driving.map_codec import town_from_map
from services.sim.expert import Expert

PREFERENCE = (
    Decision.LANE_CHANGE_LEFT,
    Decision.LANE_CHANGE_RIGHT,
    Decision.OVERTAKE_LEFT,
    Decision.NUDGE_LEFT,
    Decision.PROCEED,
    Decision.HOLD,
)
PERCEPTION_RANGE_M = 35.0


class _StayingExpert(Expert):
    """The expert, except that it waits behind a standing obstacle."""

    def _plan_pass(self, *args: object, **kwargs: object) -> str:
        return "a planner trained without edge cases does not pass"


class TruthPlanner:
    """Plans from truth (a test stand-in for the E2E planner)."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.truth = bus.subscribe(TRUTH)
        self.pub = bus.publisher(PLAN)
        self.expert: _StayingExpert | None = None
        self.route_id = ""
        self.last_tick = -1

    def step(self, timeout_s: float = 0.2) -> bool:
        truth = self.truth.recv(timeout_s)
        if truth is None:
            return False
        if truth.route_id != self.route_id or truth.tick < self.last_tick:
            data = self.bus.get(MAP, MapRequest(), timeout_s=10.0)
            self.expert = _StayingExpert(town_from_map(data))
            self.route_id = truth.route_id
        self.last_tick = truth.tick
        assert self.expert is not None
        self.pub.put(self.plan(truth))
        return True

    def plan(self, truth: WorldTruth) -> Plan:
        expert = self.expert
        assert expert is not None
        expert.act(truth)
        ego = truth.ego
        d = expert.debug
        v, acc = ego.speed_mps, d.accel_mps2
        top = max(d.target_speed_mps, v)
        s, speed, marks = 0.0, v, []
        for k in range(1, 101):
            speed = float(np.clip(speed + acc * 0.05, 0.0, top))
            s += speed * 0.05
            if k % 10 == 0:
                marks.append(s)
        pts, _ = expert._offset_points(expert.path_s[expert.idx] + np.array(marks))
        wp = to_local(pts, ego.x_m, ego.y_m, ego.yaw_rad).astype(np.float32)
        states = np.asarray(truth.actor_states, dtype=np.float64)
        local = to_local(states[:, :2], ego.x_m, ego.y_m, ego.yaw_rad)
        near = np.hypot(local[:, 0], local[:, 1]) < PERCEPTION_RANGE_M
        rows = np.column_stack(
            (
                local[near],
                states[near, 2] - ego.yaw_rad,
                states[near, 3],
                states[near, 4],
                states[near, 5],
                np.ones(int(near.sum())),
                np.asarray(truth.actor_kinds)[near].astype(np.float64),
            )
        ).astype(np.float32)
        red, stop, line = 0.0, 0.0, None
        nxt = expert._next_junction()
        if nxt is not None:
            approach, _, dist = nxt
            front = dist - ego.length_m / 2
            if -0.5 < front <= 40.0:
                line = max(front, 0.0)
                group = expert.town.signal_of_lane.get(approach)
                if group is not None:
                    state = int(truth.signal_states[group])
                    if state == int(SignalState.RED) or (
                        state == int(SignalState.YELLOW) and can_stop(front, v)
                    ):
                        red = 1.0
                if approach in expert.town.stop_of_lane:
                    stop = 1.0
        junction = (
            1.0 if ego.lane_id >= 0 and ego.lane_id in _connectors(expert) else 0.0
        )
        return Plan(
            tick=truth.tick,
            sim_time_s=truth.sim_time_s,
            waypoints_m=wp,
            waypoint_dt_s=0.5,
            objects=rows.reshape(-1, 8),
            red_light_prob=red,
            stop_sign_prob=stop,
            junction_prob=junction,
            stop_line_m=line,
            speed_mps=v,
            target_xy_m=[float(wp[-1, 0]), float(wp[-1, 1])],
            command=NavCommand.LANE_FOLLOW,
            inference_ms=0.0,
            model_id="truth-stand-in",
        )


def _connectors(expert: Expert) -> set[int]:
    cached = getattr(expert, "_connector_ids", None)
    if cached is None:
        cached = {lane.id for lane in expert.town.lanes if lane.is_connector}
        expert._connector_ids = cached  # type: ignore[attr-defined]
    return cached


class ScriptedWorker:
    """A worker that answers after ``delay_s`` of wall time (one at a time;
    a second query meanwhile gets the bus's busy reply)."""

    def __init__(
        self,
        bus: Bus,
        worker_id: str,
        delay_s: float = 0.0,
        preference: tuple[Decision, ...] = PREFERENCE,
    ) -> None:
        self.worker_id = worker_id
        self.delay_s = delay_s
        self.preference = preference
        self.queries: list[SceneQuery] = []
        self._lock = threading.Lock()
        self.server = bus.serve(
            LLM_WORKER, self.answer, id=worker_id, workers=1, backlog=0
        )
        self.token = bus.declare_token(LLM_ALIVE, id=worker_id)

    def answer(self, query: SceneQuery) -> DecisionReply:
        with self._lock:
            self.queries.append(query)
        started = time.monotonic()
        time.sleep(self.delay_s)
        choice = next((d for d in self.preference if d in query.offered), Decision.HOLD)
        return DecisionReply(
            request_id=query.request_id,
            worker_id=self.worker_id,
            decision=choice,
            reasoning=ReasoningTrace(
                perception=f"{len(query.objects)} objects; holder {query.holder_index}",
                feasibility="offered: " + ", ".join(d.value for d in query.offered),
                decision=f"scripted preference picks {choice.value}",
            ),
            valid=True,
            backend="scripted",
            latency_s=round(time.monotonic() - started, 4),
            scene_text=f"stopped for {query.stopped_for_s:.1f} s",
        )


def start_stack(
    group: ProcessGroup,
    endpoint: str,
    run: str,
    *,
    arbiter: list[str],
    workers: dict[str, float] | None = None,
    rule_workers: tuple[str, ...] = (),
    planner: str = "truth",
) -> dict[str, Child]:
    """sim, a planner, arbiter and workers as processes: scripted workers
    (id -> answer delay) and ``lead worker --backend rule`` ones. ``planner``
    is ``"lead"`` (``lead planner`` with the shipped checkpoint) or
    ``"truth"`` (the :class:`TruthPlanner` stand-in)."""
    common = ["--connect", endpoint, "--run", run]
    started = {}
    for worker_id in rule_workers:
        started[worker_id] = group.start_lead(
            worker_id, "worker", "--id", worker_id, "--backend", "rule", *common
        )
    for worker_id, delay in (workers or {}).items():
        started[worker_id] = group.start(
            worker_id,
            [
                sys.executable,
                "-m",
                "tests.integration.arbiter_stack",
                "worker",
                "--id",
                worker_id,
                "--delay-s",
                str(delay),
                *common,
            ],
        )
    started["sim"] = group.start_lead(
        "sim", "sim", *common, "--set", "control_timeout_s=10"
    )
    if planner == "lead":
        started["planner"] = group.start_lead("planner", "planner", *common)
    else:
        started["planner"] = group.start(
            "planner",
            [
                sys.executable,
                "-m",
                "tests.integration.arbiter_stack",
                "planner",
                *common,
            ],
        )
    started["arbiter"] = group.start_lead(
        "arbiter", "arbiter", *arbiter, *common, "--set", "plan_wait_s=5"
    )
    for name, child in started.items():
        marker = f"{name} ready"
        if name in (workers or {}):
            marker = f"worker {name} ready"
        elif name in rule_workers:
            marker = "worker ready"
        group.wait_ready(child, marker, timeout_s=120.0)
    return started


def admin(bus: Bus, op: AdminOp, **kwargs):
    assert bus.wait_for_server(ADMIN, 30.0)
    return bus.get(ADMIN, AdminRequest(op=op, **kwargs), timeout_s=30.0)


def drive(bus: Bus, route: RouteSpec, limit_s: float, seed: int = 0):
    assert admin(bus, AdminOp.LOAD_ROUTE, route=route, seed=seed).ok
    assert admin(bus, AdminOp.START).ok
    deadline = time.monotonic() + limit_s
    while admin(bus, AdminOp.STATUS).status.state is not SimState.ENDED:
        assert time.monotonic() < deadline, "route did not end in time"
        time.sleep(0.25)
    return admin(bus, AdminOp.RESULTS).record


def _main() -> int:
    from services.common.cli import zenoh_settings_from_args
    from services.common.zenoh_bus import ZenohBus

    parser = argparse.ArgumentParser()
    parser.add_argument("role", choices=["planner", "worker"])
    parser.add_argument("--connect", action="append")
    parser.add_argument("--run", default="default")
    parser.add_argument("--id", default="w0")
    parser.add_argument("--delay-s", type=float, default=0.0)
    parser.add_argument("--mode", default=None)
    parser.add_argument("--listen", action="append")
    parser.add_argument("--config", default=None)
    args = parser.parse_args()
    bus = ZenohBus(zenoh_settings_from_args(args), run=args.run)
    try:
        if args.role == "planner":
            planner = TruthPlanner(bus)
            print("planner ready", flush=True)
            while True:
                planner.step(0.2)
        ScriptedWorker(bus, args.id, args.delay_s)
        print(f"worker {args.id} ready", flush=True)
        while True:
            time.sleep(1.0)
    finally:
        bus.close()


if __name__ == "__main__":
    raise SystemExit(_main())
