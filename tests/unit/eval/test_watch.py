"""What the evaluator keeps of its run's arbiter, decisions and events."""

from __future__ import annotations

from schemas.arbiter import ArbiterState, Mode
from schemas.llm import Decision
from schemas.sim import EventKind
from schemas.topics import ARBITER_STATE, DECISIONS, EVENTS
from services.common.fake_bus import FakeBus, FakeNetwork
from services.eval.watch import ARBITER_COLUMNS, RunWatch
from tests.unit.viz.conftest import make_decision, make_event


def state(
    tick: int, mode: Mode = Mode.E2E, rule: str = "plan_speed", **kw
) -> ArbiterState:
    return ArbiterState(
        tick=tick,
        sim_time_s=tick * 0.05,
        mode=mode,
        stop_timer_s=kw.pop("stop_timer_s", 0.0),
        plan_age_s=0.05,
        target_speed_mps=kw.pop("target_speed_mps", 8.0),
        active_rule=rule,
        **kw,
    )


def test_samples_every_ten_ticks_and_at_each_change() -> None:
    net = FakeNetwork()
    arbiter, watch = FakeBus(net, run="r"), RunWatch(FakeBus(net, run="r"))
    arbiter.publish(ARBITER_STATE, state(0))  # before the route: not kept
    watch.begin("route-a")
    for tick in range(1, 31):
        mode = Mode.PROTECTIVE_STOP if 13 <= tick < 17 else Mode.E2E
        rule = "idm_follow" if tick >= 25 else "plan_speed"
        arbiter.publish(
            ARBITER_STATE, state(tick, mode, rule, stop_timer_s=tick * 0.05)
        )
    arbiter.publish(ARBITER_STATE, state(3))  # an older tick overtaken: dropped
    trace = watch.finish()
    assert trace["columns"] == list(ARBITER_COLUMNS)
    col = {name: k for k, name in enumerate(ARBITER_COLUMNS)}
    assert [r[col["tick"]] for r in trace["rows"]] == [1, 10, 13, 17, 20, 25, 30]
    assert [r[col["mode"]] for r in trace["rows"]][2:4] == ["protective_stop", "e2e"]
    assert trace["rows"][-1][col["active_rule"]] == "idm_follow"
    assert trace["rows"][-1][col["stop_timer_s"]] == 1.5
    watch.begin("route-b")  # the next route starts empty
    assert watch.finish()["rows"] == []


def test_live_figures_count_each_consultation_once_and_this_routes_infractions() -> (
    None
):
    net = FakeNetwork()
    stack, watch = FakeBus(net, run="r"), RunWatch(FakeBus(net, run="r"))
    watch.begin("viz-short")
    stack.publish(ARBITER_STATE, state(40, Mode.AWAIT_LLM, query_outstanding=True))
    record = make_decision(40, 2.0)
    stack.publish(DECISIONS, record)
    stack.publish(DECISIONS, record.model_copy(update={"outcome": "completed"}))
    other = record.model_copy(update={"request_id": "q-8", "decision": Decision.HOLD})
    stack.publish(DECISIONS, other)
    stack.publish(EVENTS, make_event(EventKind.INFRACTION, 2.5, message="hit a cone"))
    stack.publish(
        EVENTS,
        make_event(EventKind.INFRACTION, 2.5, route_id="elsewhere", message="other"),
    )
    watch.poll()
    live = watch.live()
    assert (live.mode, live.llm_calls, live.last_decision) == ("await_llm", 2, "HOLD")
    assert live.infractions == 1
    assert [line.split(" s  ", 1)[1] for line in live.events] == [
        "LLM decision OVERTAKE_LEFT (worker w1, 1.20 s)",
        "LLM decision HOLD (worker w1, 1.20 s)",
        "infraction: hit a cone",
    ]
    assert watch.live().events == []  # each line is handed out once


def test_a_run_sees_its_own_keys_only() -> None:
    net = FakeNetwork()
    watch = RunWatch(FakeBus(net, run="run-a"))
    other, same = FakeBus(net, run="run-b"), FakeBus(net, run="run-a")
    watch.begin("viz-short")
    other.publish(ARBITER_STATE, state(10, Mode.SLOW_EXEC))
    other.publish(DECISIONS, make_decision(10, 0.5))
    other.publish(EVENTS, make_event(EventKind.INFRACTION, 0.5))
    watch.poll()
    assert (watch.live().llm_calls, watch.live().infractions) == (0, 0)
    # positive control: the same messages under the same run id arrive
    same.publish(ARBITER_STATE, state(10, Mode.SLOW_EXEC))
    same.publish(DECISIONS, make_decision(10, 0.5))
    same.publish(EVENTS, make_event(EventKind.INFRACTION, 0.5))
    watch.poll()
    live = watch.live()
    assert (live.mode, live.llm_calls, live.infractions) == ("slow_exec", 1, 1)
    assert len(watch.finish()["rows"]) == 1
