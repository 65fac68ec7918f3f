"""The handoff state machine, one row per transition."""

from __future__ import annotations

from dataclasses import replace

import pytest

from schemas.arbiter import Mode
from schemas.llm import Decision
from services.arbiter.config import HandoffConfig
from services.arbiter.modes import (
    Answer,
    Effect,
    HandoffInputs,
    HandoffState,
    SignalWait,
    SlowStatus,
    next_mode,
)

CFG = HandoffConfig()
T = 100.0

HELD = dict(speed_mps=0.0, obstacle_hold=True, live_workers=2)
"""Standing, held by an obstacle, workers alive."""


def inputs(**kw) -> HandoffInputs:
    base = dict(
        sim_time_s=T, dt_s=0.05, plan_age_s=0.0, speed_mps=5.0, obstacle_hold=False
    )
    base.update(kw)
    return HandoffInputs(**base)


def state(mode: Mode, **kw) -> HandoffState:
    return HandoffState(mode=mode, **kw)


ROWS = [
    # (name, state, inputs, mode after, effect, reason contains)
    ("driving stays e2e", state(Mode.E2E), inputs(), Mode.E2E, Effect.NONE, ""),
    (
        "held at a standstill starts the protective stop",
        state(Mode.E2E),
        inputs(**HELD),
        Mode.PROTECTIVE_STOP,
        Effect.NONE,
        "held",
    ),
    (
        "red light wait never starts the timer",
        state(Mode.E2E),
        inputs(**HELD, traffic_stop=True),
        Mode.E2E,
        Effect.NONE,
        "",
    ),
    (
        "crawling is not held",
        state(Mode.E2E),
        inputs(speed_mps=0.5, obstacle_hold=True),
        Mode.E2E,
        Effect.NONE,
        "",
    ),
    (
        "timer below the threshold keeps waiting",
        state(Mode.PROTECTIVE_STOP, stop_timer_s=3.0),
        inputs(**HELD),
        Mode.PROTECTIVE_STOP,
        Effect.NONE,
        "",
    ),
    (
        "timer past the threshold sends one query",
        state(Mode.PROTECTIVE_STOP, stop_timer_s=CFG.wait_threshold_s),
        inputs(**HELD),
        Mode.AWAIT_LLM,
        Effect.SEND_QUERY,
        "asking",
    ),
    (
        "no query during the cooldown after HOLD",
        state(Mode.PROTECTIVE_STOP, stop_timer_s=20.0, cooldown_until_s=T + 1.0),
        inputs(**HELD),
        Mode.PROTECTIVE_STOP,
        Effect.NONE,
        "cooling down",
    ),
    (
        "re-query once the cooldown is over",
        state(Mode.PROTECTIVE_STOP, stop_timer_s=20.0, cooldown_until_s=T),
        inputs(**HELD),
        Mode.AWAIT_LLM,
        Effect.SEND_QUERY,
        "asking",
    ),
    (
        "no query without a live worker",
        state(Mode.PROTECTIVE_STOP, stop_timer_s=20.0),
        inputs(**{**HELD, "live_workers": 0}),
        Mode.PROTECTIVE_STOP,
        Effect.NONE,
        "no live LLM worker",
    ),
    (
        "no query with the slow system off",
        state(Mode.PROTECTIVE_STOP, stop_timer_s=20.0),
        inputs(**HELD, llm_enabled=False),
        Mode.PROTECTIVE_STOP,
        Effect.NONE,
        "slow system is off",
    ),
    (
        "moving again ends the protective stop",
        state(Mode.PROTECTIVE_STOP, stop_timer_s=5.0),
        inputs(speed_mps=1.0, obstacle_hold=False),
        Mode.E2E,
        Effect.NONE,
        "moving again",
    ),
    (
        "released for long enough ends the protective stop",
        state(Mode.PROTECTIVE_STOP, stop_timer_s=5.0, released_s=CFG.release_s),
        inputs(speed_mps=0.0, obstacle_hold=False),
        Mode.E2E,
        Effect.NONE,
        "no longer held",
    ),
    (
        "a light turning red while held does not end the stop at once",
        state(Mode.PROTECTIVE_STOP, stop_timer_s=5.0),
        inputs(**HELD, traffic_stop=True),
        Mode.PROTECTIVE_STOP,
        Effect.NONE,
        "",
    ),
    (
        "the fast system keeps commanding while a query is out",
        state(Mode.AWAIT_LLM, stop_timer_s=9.0, query_sent_s=T - 1.0),
        inputs(**HELD),
        Mode.AWAIT_LLM,
        Effect.NONE,
        "",
    ),
    (
        "a decision hands over to the slow controller",
        state(Mode.AWAIT_LLM, stop_timer_s=9.5, query_sent_s=T - 1.5),
        inputs(**HELD, answer=Answer(Decision.OVERTAKE_LEFT)),
        Mode.SLOW_EXEC,
        Effect.START_DECISION,
        "OVERTAKE_LEFT",
    ),
    (
        "HOLD goes back to waiting with a cooldown",
        state(Mode.AWAIT_LLM, stop_timer_s=9.5),
        inputs(**HELD, answer=Answer(Decision.HOLD)),
        Mode.PROTECTIVE_STOP,
        Effect.NONE,
        "HOLD",
    ),
    (
        "an unanswered query counts as HOLD",
        state(Mode.AWAIT_LLM, stop_timer_s=9.5),
        inputs(**HELD, answer=Answer(Decision.HOLD, "no answer: no live worker")),
        Mode.PROTECTIVE_STOP,
        Effect.NONE,
        "no answer",
    ),
    (
        "the car driving off drops the query",
        state(Mode.AWAIT_LLM, stop_timer_s=9.5),
        inputs(speed_mps=2.0, obstacle_hold=False),
        Mode.E2E,
        Effect.CANCEL,
        "moving again",
    ),
    (
        "a running decision continues",
        state(
            Mode.SLOW_EXEC,
            decision=Decision.NUDGE_LEFT,
            decision_started_s=T - 2.0,
        ),
        inputs(slow_status=SlowStatus.RUNNING),
        Mode.SLOW_EXEC,
        Effect.NONE,
        "",
    ),
    (
        "a completed decision returns to e2e",
        state(Mode.SLOW_EXEC, decision=Decision.NUDGE_LEFT, decision_started_s=T - 5.0),
        inputs(slow_status=SlowStatus.COMPLETED),
        Mode.E2E,
        Effect.END_DECISION,
        "completed",
    ),
    (
        "a decision past its duration returns to e2e",
        state(Mode.SLOW_EXEC, decision=Decision.STOP, decision_started_s=T - 5.0),
        inputs(speed_mps=0.0),
        Mode.E2E,
        Effect.END_DECISION,
        "ran its",
    ),
    (
        "an aborted decision stops and waits with a cooldown",
        state(
            Mode.SLOW_EXEC,
            stop_timer_s=12.0,
            decision=Decision.OVERTAKE_LEFT,
            decision_started_s=T - 3.0,
        ),
        inputs(slow_status=SlowStatus.ABORTED, slow_reason="oncoming traffic"),
        Mode.PROTECTIVE_STOP,
        Effect.END_DECISION,
        "aborted: oncoming traffic",
    ),
    (
        "stale plans brake",
        state(Mode.E2E),
        inputs(plan_age_s=CFG.stale_plan_s + 0.05),
        Mode.SAFE_STOP,
        Effect.NONE,
        "no fresh plan",
    ),
    (
        "stale plans during a decision brake and drop it",
        state(Mode.SLOW_EXEC, decision=Decision.CREEP, decision_started_s=T - 1.0),
        inputs(plan_age_s=1.0),
        Mode.SAFE_STOP,
        Effect.CANCEL,
        "no fresh plan",
    ),
    (
        "stale plans while a query is out drop it",
        state(Mode.AWAIT_LLM, stop_timer_s=9.0),
        inputs(**HELD, plan_age_s=0.5),
        Mode.SAFE_STOP,
        Effect.CANCEL,
        "no fresh plan",
    ),
    (
        "a plan only one tick old is fresh",
        state(Mode.E2E),
        inputs(plan_age_s=0.05),
        Mode.E2E,
        Effect.NONE,
        "",
    ),
    (
        "still stale stays in safe stop",
        state(Mode.SAFE_STOP),
        inputs(plan_age_s=3.0),
        Mode.SAFE_STOP,
        Effect.NONE,
        "",
    ),
    (
        "fresh plans leave the safe stop",
        state(Mode.SAFE_STOP),
        inputs(),
        Mode.E2E,
        Effect.NONE,
        "fresh again",
    ),
]


@pytest.mark.parametrize(
    ("name", "before", "given", "after", "effect", "reason"),
    ROWS,
    ids=[row[0] for row in ROWS],
)
def test_transition(name, before, given, after, effect, reason) -> None:
    t = next_mode(before, given, CFG)
    assert t.mode is after
    assert t.effect is effect
    assert reason in t.reason


def run(states: list[HandoffInputs], start: HandoffState | None = None):
    s = start or HandoffState()
    out = []
    for i in states:
        t = next_mode(s, i, CFG)
        s = t.state
        out.append(t)
    return out


def test_timer_counts_only_while_held_and_queries_once() -> None:
    ticks = []
    for k in range(400):  # 20 s standing behind an obstacle
        ticks.append(inputs(sim_time_s=T + 0.05 * k, **HELD))
    out = run(ticks)
    sent = [k for k, t in enumerate(out) if t.effect is Effect.SEND_QUERY]
    assert len(sent) == 1  # one query, then waiting for its answer
    assert sent[0] * 0.05 == pytest.approx(CFG.wait_threshold_s, abs=0.06)
    assert out[-1].mode is Mode.AWAIT_LLM


def test_red_light_wait_then_a_blocked_road_starts_the_timer_from_zero() -> None:
    red = [
        inputs(sim_time_s=T + 0.05 * k, **HELD, traffic_stop=True) for k in range(400)
    ]
    out = run(red)
    assert all(t.mode is Mode.E2E for t in out)
    blocked = [inputs(sim_time_s=T + 20 + 0.05 * k, **HELD) for k in range(100)]
    out = run(blocked, out[-1].state)
    assert out[-1].mode is Mode.PROTECTIVE_STOP
    assert out[-1].state.stop_timer_s == pytest.approx(100 * 0.05)


def test_brief_loss_of_the_holder_pauses_the_timer() -> None:
    s = HandoffState(mode=Mode.PROTECTIVE_STOP, stop_timer_s=4.0)
    blink = inputs(speed_mps=0.0, obstacle_hold=False)
    t = next_mode(s, blink, CFG)
    assert t.mode is Mode.PROTECTIVE_STOP
    assert t.state.stop_timer_s == 4.0
    t = next_mode(t.state, inputs(**HELD), CFG)
    assert t.state.stop_timer_s == pytest.approx(4.05)
    assert t.state.released_s == 0.0


def test_hold_answer_keeps_the_timer_and_requery_comes_after_cooldown() -> None:
    s = HandoffState(mode=Mode.AWAIT_LLM, stop_timer_s=9.5, query_sent_s=T - 1.5)
    t = next_mode(s, inputs(**HELD, answer=Answer(Decision.HOLD)), CFG)
    s = t.state
    assert s.stop_timer_s >= 9.5 and s.cooldown_until_s == T + CFG.hold_cooldown_s
    later = [
        inputs(sim_time_s=T + 0.05 * (k + 1), **HELD)
        for k in range(round(CFG.hold_cooldown_s / 0.05) + 1)
    ]
    out = run(later, s)
    sent = [t for t in out if t.effect is Effect.SEND_QUERY]
    assert len(sent) == 1
    assert sent[0].state.query_sent_s == pytest.approx(T + CFG.hold_cooldown_s)


def test_safe_stop_forgets_the_stop_timer() -> None:
    s = replace(HandoffState(), mode=Mode.PROTECTIVE_STOP, stop_timer_s=7.0)
    t = next_mode(s, inputs(**HELD, plan_age_s=1.0), CFG)
    assert t.mode is Mode.SAFE_STOP and t.state.stop_timer_s == 0.0


def test_a_standing_plan_at_a_signal_waits_for_the_light_only_so_long() -> None:
    wait = SignalWait()
    assert all(wait.update(True, True, 0.05, 90.0) for _ in range(1800))  # 90 s
    assert not wait.update(True, True, 0.05, 90.0)  # standing longer: stalled
    assert not wait.update(False, True, 0.05, 90.0)  # moved on: the clock restarts
    assert wait.update(True, True, 0.05, 90.0)


def test_the_wait_at_a_signal_runs_on_through_its_red_phases() -> None:
    """A car that stands through red and green alike, its plan standing at
    every green, has stalled once it has stood longer than a red lasts."""
    wait = SignalWait()
    greens = []
    for _ in range(5):  # 5 cycles: 30 s of red held by the light, 20 s of green
        reds = [wait.update(True, False, 0.05, 90.0) for _ in range(600)]
        assert not any(reds)  # the light holds the car: not the plan's wait
        greens.append([wait.update(True, True, 0.05, 90.0) for _ in range(400)])
    assert all(greens[0])  # at the first green the car has stood 30-50 s
    assert not any(greens[-1])  # by the last it has stood over 200 s


def test_standing_before_a_light_or_sign_longer_than_a_red_lasts_is_stuck() -> None:
    """Held by the light or the sign itself (crossing traffic that never
    leaves a gap, a light read red at green), the car is stuck all the same
    once it has stood longer than any red phase: then its stop counts as a
    protective stop and the slow system is asked."""
    wait = SignalWait()
    for _ in range(1800):  # 90 s held by the sign: not the plan's own wait
        assert not wait.update(True, False, 0.05, 90.0)
        assert not wait.stalled(90.0)
    wait.update(True, False, 0.05, 90.0)
    assert wait.stalled(90.0)
    wait.update(False, False, 0.05, 90.0)  # it moved: the clock restarts
    assert not wait.stalled(90.0)
