"""The arbiter service on the in-memory bus, driven tick by tick like the sim
drives it: handoff, the declared lockstep wait, stale plans, records."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from schemas.arbiter import ArbiterState, DecisionRecord, Mode
from schemas.llm import Decision, DecisionReply, ReasoningTrace, SceneQuery
from schemas.sim import (
    AdminReply,
    AdminRequest,
    ControlCommand,
    MapData,
    MapRequest,
    SimState,
    SimStatus,
    TimeMode,
)
from schemas.topics import (
    ADMIN,
    ARBITER_STATE,
    CONTROL,
    DECISIONS,
    LLM_ALIVE,
    LLM_WORKER,
    MAP,
    PLAN,
    SENSORS,
)
from services.arbiter.config import ArbiterConfig, HandoffConfig
from services.arbiter.service import ArbiterService
from services.arbiter.tracking import Actuation
from services.common.fake_bus import FakeBus, FakeNetwork
from services.driving.map_codec import map_data
from tests.unit.arbiter.roadworld import (
    Body,
    Ego,
    StraightRoad,
    sensor_frame,
    straight_town,
)

MAP_MESSAGE = map_data(straight_town())
TICKS_PER_S = 20


class Stack:
    """The arbiter between a scripted world, planner and one worker."""

    def __init__(
        self,
        cfg: ArbiterConfig,
        *,
        road: StraightRoad,
        time_mode: TimeMode = TimeMode.LOCKSTEP,
        worker_delay_s: float | None = 0.0,
        decision: Decision = Decision.OVERTAKE_LEFT,
    ) -> None:
        self.net = FakeNetwork()
        self.sim = FakeBus(self.net, run="t")
        self.sim.serve(MAP, self._map)
        self.sim.serve(ADMIN, self._admin)
        self.time_mode = time_mode
        self.controls = self.sim.subscribe(CONTROL)
        self.states = self.sim.subscribe(ARBITER_STATE)
        self.records = self.sim.subscribe(DECISIONS)
        self.road = road
        self.decision = decision
        self.worker_delay_s = worker_delay_s
        self.queries: list[SceneQuery] = []
        self.worker = FakeBus(self.net, run="t")
        if worker_delay_s is not None:
            self.worker.serve(LLM_WORKER, self._answer, id="w0", workers=2)
            self.worker.declare_token(LLM_ALIVE, id="w0")
        self.arbiter_bus = FakeBus(self.net, run="t")
        self.arbiter = ArbiterService(self.arbiter_bus, cfg)
        self.log: list[tuple[int, list[ControlCommand], ArbiterState]] = []
        self.record_log: list[DecisionRecord] = []

    def _map(self, request: MapRequest) -> MapData:
        return MAP_MESSAGE

    def _admin(self, request: AdminRequest) -> AdminReply:
        return AdminReply(
            ok=True, status=SimStatus(state=SimState.RUNNING, time_mode=self.time_mode)
        )

    def _answer(self, query: SceneQuery) -> DecisionReply:
        self.queries.append(query)
        time.sleep(self.worker_delay_s or 0.0)
        return DecisionReply(
            request_id=query.request_id,
            worker_id="w0",
            decision=self.decision,
            reasoning=ReasoningTrace(decision="scripted"),
            valid=True,
            backend="scripted",
            latency_s=self.worker_delay_s or 0.0,
        )

    def tick(self, *, plan: bool = True) -> list[ControlCommand]:
        road = self.road
        self.sim.publish(SENSORS, sensor_frame(road))
        if plan:
            self.sim.publish(PLAN, road.plan(plan_speed_mps=road.plan_speed_mps))
        assert self.arbiter.step(0.0)
        commands = self.controls.drain()
        state = self.states.latest()
        assert commands and all(c.tick == road.tick for c in commands)
        assert state is not None and state.tick == road.tick
        self.log.append((road.tick, commands, state))
        self.record_log += self.records.drain()
        last = commands[-1]
        assert last.defer_s == 0.0
        road.step(Actuation(last.steer, last.throttle, last.brake))
        return commands

    def run(self, seconds: float, **kw) -> None:
        for _ in range(round(seconds * TICKS_PER_S)):
            self.tick(**kw)

    def modes(self) -> list[Mode]:
        return [state.mode for _, _, state in self.log]

    def close(self) -> None:
        self.arbiter.close()
        for bus in (self.arbiter_bus, self.worker, self.sim):
            bus.close()


def blocked_road() -> StraightRoad:
    """A broken-down car 30 m ahead in the ego's lane; the plan wants 8 m/s."""
    return StraightRoad(
        ego=Ego(x=0.0, v=6.0), bodies=[Body(32.0, 0.0, 0.0, 0.0)], plan_speed_mps=8.0
    )


@pytest.fixture
def stacks() -> Iterator[list[Stack]]:
    made: list[Stack] = []
    try:
        yield made
    finally:
        for s in made:
            s.close()


def make(stacks: list[Stack], cfg: ArbiterConfig, **kw) -> Stack:
    s = Stack(cfg, **kw)
    stacks.append(s)
    deadline = time.monotonic() + 5.0
    while (
        s.arbiter.client
        and not s.arbiter.client.live()
        and kw.get("worker_delay_s", 0.0) is not None
    ):
        assert time.monotonic() < deadline
        time.sleep(0.01)
    return s


def test_no_llm_waits_behind_the_obstacle_and_never_asks(stacks) -> None:
    s = make(stacks, ArbiterConfig(llm_enabled=False), road=blocked_road())
    s.run(20.0)
    assert s.modes()[-1] is Mode.PROTECTIVE_STOP
    state = s.log[-1][2]
    assert state.stop_timer_s > 10.0 and state.active_rule == "idm_follow"
    assert "slow system is off" in state.reason
    assert not s.queries and not s.record_log
    assert s.road.ego.v < 0.05
    assert all(c.source == "arbiter" for _, cs, _ in s.log for c in cs)


def test_lockstep_decision_acts_exactly_llm_latency_after_the_query(stacks) -> None:
    cfg = ArbiterConfig(llm_latency_s=1.5)
    s = make(stacks, cfg, road=blocked_road(), worker_delay_s=0.4)
    s.run(30.0)
    modes = s.modes()
    sent = next(k for k, m in enumerate(modes) if m is Mode.AWAIT_LLM)
    acted = next(k for k, m in enumerate(modes) if m is Mode.SLOW_EXEC)
    assert acted - sent == round(1.5 * TICKS_PER_S)
    # the reply was slower than the loop: that tick declared the wait first
    deferred = [(tick, cs) for tick, cs, _ in s.log if len(cs) > 1]
    assert len(deferred) == 1
    tick, commands = deferred[0]
    assert tick == s.log[acted][0]
    assert commands[0].defer_s > 0.0 and commands[0].mode is Mode.AWAIT_LLM
    assert commands[1].defer_s == 0.0 and commands[1].mode is Mode.SLOW_EXEC
    assert s.arbiter.counters["slow_waits"] == 1
    first = s.record_log[0]
    assert first.decision is Decision.OVERTAKE_LEFT and first.outcome == "applied"
    assert first.sim_latency_s == pytest.approx(1.5)
    assert first.query is not None and first.query.holder_index == 0
    assert first.worker_id == "w0" and first.backend == "scripted"
    assert s.record_log[-1].request_id == first.request_id
    assert "completed" in s.record_log[-1].outcome
    assert Mode.E2E in modes[acted:]  # handed back
    assert s.road.ego.x > 40.0  # and past the car


def test_a_fast_reply_still_waits_for_llm_latency_without_a_declared_wait(
    stacks,
) -> None:
    s = make(stacks, ArbiterConfig(), road=blocked_road(), worker_delay_s=0.0)
    for _ in range(30 * TICKS_PER_S):
        s.tick()
        # let the in-memory worker answer before the next tick
        time.sleep(0.001) if s.arbiter.query else None
    modes = s.modes()
    sent = modes.index(Mode.AWAIT_LLM)
    assert modes.index(Mode.SLOW_EXEC) - sent == 30
    assert all(len(cs) == 1 for _, cs, _ in s.log)
    assert s.arbiter.counters["slow_waits"] == 0


def test_realtime_decision_acts_when_it_arrives(stacks) -> None:
    s = make(
        stacks,
        ArbiterConfig(),
        road=blocked_road(),
        worker_delay_s=0.0,
        time_mode=TimeMode.REALTIME,
    )
    for _ in range(20 * TICKS_PER_S):
        s.tick()
        if s.arbiter.query is not None:
            s.arbiter.query.consultation.wait(time.monotonic() + 2.0)
    modes = s.modes()
    sent = modes.index(Mode.AWAIT_LLM)
    assert modes.index(Mode.SLOW_EXEC) - sent <= 2


def test_hold_answers_requery_after_the_cooldown(stacks) -> None:
    cfg = ArbiterConfig(handoff=HandoffConfig(hold_cooldown_s=3.0))
    s = make(
        stacks, cfg, road=blocked_road(), worker_delay_s=0.0, decision=Decision.HOLD
    )
    s.run(25.0)
    assert len(s.queries) >= 2
    first, second = s.queries[:2]
    # asked again 1.5 s (the answer) + 3 s (the cooldown) later
    assert second.sim_time_s - first.sim_time_s == pytest.approx(4.5, abs=0.06)
    assert second.stopped_for_s > first.stopped_for_s
    assert [r.outcome for r in s.record_log[:2]] == ["hold", "hold"]
    assert Mode.SLOW_EXEC not in s.modes()


def test_no_worker_answers_and_the_car_keeps_waiting(stacks) -> None:
    s = make(stacks, ArbiterConfig(), road=blocked_road(), worker_delay_s=None)
    s.run(20.0)
    assert Mode.AWAIT_LLM not in s.modes()
    assert "no live LLM worker" in s.log[-1][2].reason


def test_stale_plans_brake_and_fresh_plans_release(stacks) -> None:
    cfg = ArbiterConfig(llm_enabled=False, plan_wait_s=0.0)
    road = StraightRoad(ego=Ego(v=8.0), plan_speed_mps=8.0)
    s = make(stacks, cfg, road=road)
    s.run(2.0)
    assert s.modes()[-1] is Mode.E2E
    s.run(1.0, plan=False)
    modes = s.modes()[-20:]
    stale_at = modes.index(Mode.SAFE_STOP)
    assert 3 <= stale_at <= 5  # after 0.2 s without a fresh plan
    braking = [cs[-1] for _, cs, _ in s.log[-20 + stale_at :]]
    assert all(c.brake == 1.0 and c.throttle == 0.0 for c in braking)
    assert s.log[-1][2].active_rule == "safe_stop"
    s.run(1.0)
    assert s.modes()[-1] is Mode.E2E


def test_a_bug_in_a_tick_brakes_instead_of_killing_the_service(
    stacks, monkeypatch
) -> None:
    s = make(
        stacks, ArbiterConfig(llm_enabled=False), road=StraightRoad(ego=Ego(v=5.0))
    )

    def broken(*args, **kwargs):
        raise RuntimeError("bug")

    monkeypatch.setattr(s.arbiter.fast, "step", broken)
    s.sim.publish(SENSORS, sensor_frame(s.road))
    s.sim.publish(PLAN, s.road.plan())
    assert s.arbiter.step(0.0)
    command = s.controls.drain()[-1]
    assert command.brake == 1.0 and command.mode is Mode.SAFE_STOP
    assert s.arbiter.counters["errors"] == 1


def test_records_never_hold_non_finite_numbers(stacks) -> None:
    cfg = ArbiterConfig(llm_enabled=False, plan_wait_s=0.0)
    s = make(stacks, cfg, road=StraightRoad())
    s.sim.publish(SENSORS, sensor_frame(s.road))  # no plan at all
    assert s.arbiter.step(0.0)
    state = s.states.latest()
    assert state is not None and state.mode is Mode.SAFE_STOP
    assert np.isfinite(state.plan_age_s)
