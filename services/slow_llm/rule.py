"""The rule-based stand-in for a language model (the ``rule`` backend).

It is not a language model: it runs LeAD's three reasoning phases in code
over the same attenuated :class:`~services.slow_llm.encoder.Scene` that the
prompt states in words, and writes its reasoning into the same JSON answer
a model is asked for (``research/llm_driving.md`` §5.2):

1. perception target analysis: what holds the ego, and who occupies the
   ego's lane, the lanes beside it and the way ahead now and soon;
2. feasibility of every offered decision: safety (who would be in the
   way, judged from distance, speed and closing-time bands), physical
   executability (room to pass, lanes that exist, the junction ahead) and
   waiting time (will the blockage clear by itself?);
3. the final decision: the least intrusive feasible manoeuvre that ends
   the wait (nudge within the lane, then a same-direction lane change,
   then a pass through the oncoming lane), HOLD when the cause will clear
   by itself or nothing is safe, PROCEED when what holds the ego is not
   in its way.

It is deterministic, so offline runs, tests and CI repeat exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from schemas.common import ActorKind
from schemas.llm import Decision
from services.slow_llm.decisions import DECISION_TABLE
from services.slow_llm.encoder import (
    LONG_STOP_S,
    Closing,
    Distance,
    Motion,
    Participant,
    Room,
    Scene,
    Speed,
)

__all__ = ["BACKEND_NAME", "MODEL_NAME", "RETURN_MARGIN_M", "reason"]

BACKEND_NAME = "rule"
MODEL_NAME = "rule-based stand-in (not a language model)"
"""What replies and logs call this backend: it is not a language model."""

RETURN_MARGIN_M = 10.0
HEAD_ON_S = 10.0
"""A participant coming towards me in my lane sooner than this rules out
driving on (PROCEED, CREEP)."""
JUNCTION_NEAR_M = 10.0
"""At or this close to a junction, traffic coming at me rules out PROCEED."""
JUNCTION_CLOSING_S = 5.0
"""... when it reaches me sooner than this."""
PROCEED_CLEAR_M = 20.0
"""Straight in front of my car nearer than this rules out PROCEED."""
"""Room a pass needs beyond the obstruction to return to the lane [m]."""
PASS_SPEED_MPS = 4.0
"""Average speed of a pass under the slow controller's 5 m/s cap."""
LATERAL_TIME_S = 4.0
"""Time a pass spends moving out and back in [s]."""


@dataclass(frozen=True)
class _Check:
    feasible: bool
    reason: str


def _who(p: Participant) -> str:
    kind = {
        ActorKind.VEHICLE: "car",
        ActorKind.PEDESTRIAN: "pedestrian",
        ActorKind.BICYCLE: "cyclist",
        ActorKind.STATIC: "static obstacle",
    }[p.kind]
    return f"{p.label} ({kind}, {p.distance.text.split(' (')[0]})"


def _pass_time_s(length_m: float) -> float:
    return length_m / PASS_SPEED_MPS + LATERAL_TIME_S


def _blocks_lane(
    p: Participant, zone_m: float, pass_time_s: float, *, oncoming: bool
) -> str | None:
    """Why ``p`` makes a lane unusable for a manoeuvre through ``zone_m``
    ahead lasting ``pass_time_s``, or None."""
    beside = not p.ahead and not p.behind
    if beside:
        return f"{_who(p)} is right beside me in it"
    if p.ahead and p.distance.low_m <= zone_m:
        if p.motion is Motion.RECEDING and p.speed not in (Speed.STILL, Speed.CRAWL):
            return None
        return f"{_who(p)} is in it where I would drive"
    if (
        p.motion is Motion.APPROACHING
        and p.closing is not None
        and p.closing.low_s < pass_time_s
    ):
        where = "towards me" if oncoming or p.ahead else "from behind"
        return f"{_who(p)} is coming {where} and reaches me in {p.closing.text}"
    return None


def _clear(
    scene: Scene, lane: int, zone_m: float, pass_time_s: float, oncoming: bool
) -> _Check:
    reasons = [
        r
        for p in scene.in_lane(lane)
        if (r := _blocks_lane(p, zone_m, pass_time_s, oncoming=oncoming)) is not None
    ]
    if reasons:
        return _Check(False, "; ".join(reasons))
    return _Check(True, "that lane is perceived clear for the whole manoeuvre")


def _junction_in_the_way(scene: Scene, zone_m: float) -> bool:
    return scene.in_junction or (
        scene.junction_ahead_m is not None and scene.junction_ahead_m < zone_m
    )


class _Reasoner:
    """One scene's three phases."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.holder = scene.holder
        self.path_ahead = [
            p for p in scene.participants if p.lane == 0 and p.ahead and p.in_path
        ]

    # -- phase 1 -------------------------------------------------------------
    def perception(self) -> str:
        s, h = self.scene, self.holder
        parts: list[str] = []
        if h is None:
            parts.append("Nothing perceived holds me.")
        elif h.lane == 0 and h.in_path:
            state = "standing still" if h.still else f"moving ({h.speed.text})"
            parts.append(
                f"{_who(h)} holds me: it is ahead, "
                f"{h.occupancy.value.replace('your', 'my')}, "
                f"{state}."
            )
            if s.stuck_queue:
                parts.append(
                    f"{s.queue_ahead} more vehicle(s) stand in line in front of "
                    f"it; they have not moved for over {LONG_STOP_S:g} s and "
                    f"nothing is ahead for them to wait for: together a stationary "
                    f"obstruction "
                    f"about {s.blockage_length_m:g} m long."
                )
            elif s.queue_ahead:
                parts.append(
                    f"{s.queue_ahead} more vehicle(s) queue in front of it: a queue."
                )
            elif h.still and h.kind in (ActorKind.VEHICLE, ActorKind.STATIC):
                beyond = (
                    f", with {s.vehicles_in_obstruction} standing vehicle(s) "
                    "just beyond it"
                    if s.vehicles_in_obstruction
                    else ""
                )
                parts.append(
                    f"It looks like a stationary obstruction about "
                    f"{s.blockage_length_m:g} m long{beyond}."
                )
        else:
            where = "off the road" if h.lane is None else "outside my path"
            state = "standing still" if h.still else f"moving ({h.speed.text})"
            parts.append(f"{_who(h)} holds me but is {where}, {state}.")
            if h.towards_lane:
                parts.append("It is moving towards my lane.")
        for lane, name in ((1, "left"), (-1, "right")):
            facts = s.left if lane == 1 else s.right
            if facts is None:
                continue
            users = s.in_lane(lane)
            kind = "oncoming" if not facts.same_direction else "same-direction"
            if not users:
                parts.append(f"The {kind} lane on my {name} looks empty.")
            else:
                listed = ", ".join(
                    f"{_who(p)} {p.motion.value}"
                    + (f", reaches me in {p.closing.text}" if p.closing else "")
                    for p in users
                )
                parts.append(f"In the {kind} lane on my {name}: {listed}.")
        crossing = [
            p
            for p in s.participants
            if p.kind in (ActorKind.PEDESTRIAN, ActorKind.BICYCLE) and p.towards_lane
        ]
        if crossing:
            parts.append(
                "Moving towards my lane: " + ", ".join(_who(p) for p in crossing) + "."
            )
        if s.red_light:
            parts.append("The light ahead looks red.")
        if s.in_junction:
            parts.append("I am inside a junction.")
        return " ".join(parts)

    # -- phase 2 -------------------------------------------------------------
    def feasibility(self, decision: Decision) -> _Check:
        return getattr(self, f"_check_{decision.value.lower()}")()

    def _person_at_obstruction(self) -> bool:
        """The holder is a person standing still just before vehicles that have
        stood for over ``LONG_STOP_S`` on an open road (the driver of a
        broken-down car, or its warning triangle, which perception can take
        for a person): part of a stationary obstruction."""
        s, h = self.scene, self.holder
        return (
            h is not None
            and h.kind in (ActorKind.PEDESTRIAN, ActorKind.BICYCLE)
            and h.still
            and s.stuck_queue
        )

    def _beyond_holder(self) -> list[Participant]:
        """Who else stands in my path just beyond the holder."""
        h = self.holder
        if h is None:
            return []
        return [
            p
            for p in self.path_ahead
            if p is not h and p.distance.low_m <= h.distance.upper_m + 10.0
        ]

    def _parked_line(self) -> bool:
        """The holder and every vehicle standing just beyond it leave room on
        one side within my lane: cars parked in a row at the kerb, passed with
        one nudge. A queue stands in the middle of the lane."""
        h = self.holder
        if h is None:
            return False
        line = [h, *self._beyond_holder()]
        return all(p.room_left is not Room.NONE for p in line) or all(
            p.room_right is not Room.NONE for p in line
        )

    def _static_obstruction(self, *, other_lane: bool = False) -> str | None:
        """Why the holder is not a passable stationary obstruction, or None;
        ``other_lane``: for a pass through another lane, which leaves a
        lane's width to a person standing at the obstruction."""
        s, h = self.scene, self.holder
        if h is None or h.lane != 0 or not h.in_path:
            return "nothing stands in my lane to pass"
        if not h.still:
            return f"{h.label} is moving, not an obstruction"
        if h.kind in (ActorKind.PEDESTRIAN, ActorKind.BICYCLE):
            if other_lane and self._person_at_obstruction():
                return None
            return f"{h.label} is a person; I do not drive round people in my lane"
        if s.queue_ahead and not s.stuck_queue and not self._parked_line():
            return "it is a queue: passing one car only puts me beside the next"
        if s.red_light:
            return "the light ahead is red: the car ahead is waiting, not stuck"
        return None

    def _pass_plan(self) -> tuple[float, float] | _Check:
        """(length, duration) of a manoeuvre round the holder through another
        lane, or why there can be none."""
        why = self._static_obstruction(other_lane=True)
        if why is not None:
            return _Check(False, why)
        h = self.holder
        assert h is not None
        length = h.distance.upper_m + self.scene.blockage_length_m + RETURN_MARGIN_M
        if _junction_in_the_way(self.scene, length):
            return _Check(False, "the manoeuvre would run into the junction ahead")
        return length, _pass_time_s(length)

    def _check_hold(self) -> _Check:
        h = self.holder
        if h is None:
            return _Check(
                True, "safe; but nothing perceived will clear, so the wait may not end"
            )
        if not h.still:
            return _Check(True, f"safe, and the wait is short: {h.label} is moving")
        if self.scene.stuck_queue:
            return _Check(
                True,
                f"safe, but the line in front has stood for over {LONG_STOP_S:g} s "
                "with no junction or light ahead: it is not a queue that clears",
            )
        if self.scene.queue_ahead or self.scene.red_light:
            return _Check(True, "safe; the queue or the light will clear by itself")
        return _Check(
            True,
            f"safe, but {h.label} is standing still and may not move: a long wait",
        )

    def _check_stop(self) -> _Check:
        return _Check(True, "safe, but it only adds waiting")

    def _met_ahead(self, within_m: float) -> Participant | None:
        """What driving on from here would meet: a participant coming towards
        me head-on, or one straight in front of my car as it stands (which
        the lane view misses when I stand off my lane's centre)."""
        for p in self.scene.participants:
            if not p.ahead:
                continue
            head_on = (
                p.motion is Motion.APPROACHING
                and p.closing is not None
                and p.closing.low_s < HEAD_ON_S
                and (p.lane == 0 or p.in_front)
            )
            receding = p.motion is Motion.RECEDING and p.speed is not Speed.STILL
            if head_on or (p.in_front and p.distance.low_m < within_m and not receding):
                return p
        return None

    def _check_proceed(self) -> _Check:
        s = self.scene
        if s.red_light:
            return _Check(False, "the light ahead is red")
        met = self._met_ahead(PROCEED_CLEAR_M)
        if met is not None:
            return _Check(False, f"{_who(met)} is in front of me; driving on meets it")
        if _junction_in_the_way(s, JUNCTION_NEAR_M):
            coming = [
                p
                for p in s.participants
                if p.kind is not ActorKind.STATIC
                and p.motion is Motion.APPROACHING
                and p.closing is not None
                and p.closing.low_s < JUNCTION_CLOSING_S
            ]
            if coming:
                return _Check(
                    False,
                    f"{_who(coming[0])} is coming into the junction and reaches me "
                    f"in {coming[0].closing.text}",
                )
        blockers = [p for p in self.path_ahead if p.distance.low_m < 30.0]
        blockers = [
            p
            for p in blockers
            if not (p.motion is Motion.RECEDING and p.speed is not Speed.STILL)
        ]
        if blockers:
            return _Check(
                False,
                f"{_who(blockers[0])} stands in my path; following the lane hits it",
            )
        walkers = [
            p for p in s.participants if p.towards_lane and p.distance.low_m < 20.0
        ]
        if walkers:
            return _Check(False, f"{_who(walkers[0])} is moving towards my lane")
        crossing = [
            p
            for p in s.participants
            if p.lane == 0
            and p.ahead
            and p.motion is Motion.PASSING
            and p.distance.low_m < 10.0
        ]
        if crossing:
            return _Check(False, f"{_who(crossing[0])} is crossing my path")
        return _Check(True, "my lane ahead is free; following it at low speed is safe")

    def _check_creep(self) -> _Check:
        close = [p for p in self.path_ahead if p.distance is Distance.VERY_CLOSE]
        if close:
            return _Check(False, f"{_who(close[0])} is very close ahead in my path")
        met = self._met_ahead(Distance.CLOSE.low_m)
        if met is not None:
            return _Check(False, f"{_who(met)} is in front of me; creeping meets it")
        walkers = [
            p
            for p in self.scene.participants
            if p.towards_lane and p.distance.low_m < 10.0
        ]
        if walkers:
            return _Check(False, f"{_who(walkers[0])} is moving towards my lane")
        return _Check(True, "there are a few free metres ahead; it gains little")

    def _check_nudge(self, side: str) -> _Check:
        why = self._static_obstruction()
        if why is not None:
            return _Check(False, why)
        h = self.holder
        assert h is not None
        room = h.room_left if side == "left" else h.room_right
        free = h.free_left_m if side == "left" else h.free_right_m
        if room is Room.NONE:
            return _Check(
                False,
                f"{f'only about {free:g} m' if free > 0 else 'nothing'} of my lane "
                f"is free on its {side}: too narrow even with a 1 m nudge",
            )
        # parked in the same row, leaving the same side free: one nudge passes all
        others = [
            p
            for p in self._beyond_holder()
            if (p.room_left if side == "left" else p.room_right) is Room.NONE
        ]
        if others:
            return _Check(False, f"{_who(others[0])} also stands in my lane there")
        lane = 1 if side == "left" else -1
        neighbours = [
            p
            for p in self.scene.in_lane(lane)
            if (not p.ahead and not p.behind)
            or (p.ahead and p.distance.low_m <= h.distance.upper_m + 5.0)
            or (p.closing is not None and p.closing is Closing.UNDER_5)
        ]
        if neighbours:
            return _Check(
                False,
                f"{_who(neighbours[0])} in the lane on my {side} is too close for a "
                "nudge towards it",
            )
        return _Check(True, f"about {free:g} m is free on its {side}: a nudge fits")

    def _check_nudge_left(self) -> _Check:
        return self._check_nudge("left")

    def _check_nudge_right(self) -> _Check:
        return self._check_nudge("right")

    def _check_lane_change(self, side: str) -> _Check:
        s = self.scene
        facts = s.left if side == "left" else s.right
        if facts is None or not facts.same_direction:
            return _Check(False, f"there is no lane of my direction on my {side}")
        plan = self._pass_plan()
        if isinstance(plan, _Check):
            return plan
        length, time_s = plan
        check = _clear(s, 1 if side == "left" else -1, length, time_s, oncoming=False)
        if not check.feasible:
            return check
        return _Check(True, f"the lane on my {side} is clear: {check.reason}")

    def _check_lane_change_left(self) -> _Check:
        return self._check_lane_change("left")

    def _check_lane_change_right(self) -> _Check:
        return self._check_lane_change("right")

    def _check_overtake_left(self) -> _Check:
        s = self.scene
        if s.left is None or s.left.same_direction:
            return _Check(False, "there is no oncoming lane on my left to borrow")
        plan = self._pass_plan()
        if isinstance(plan, _Check):
            return plan
        length, time_s = plan
        check = _clear(s, 1, length, time_s, oncoming=True)
        if not check.feasible:
            return _Check(
                False,
                f"the oncoming lane is not clear for the ~{time_s:.0f} s the pass "
                f"needs: {check.reason}",
            )
        return _Check(
            True,
            f"the oncoming lane is perceived clear for the ~{time_s:.0f} s the "
            "pass needs",
        )

    # -- phase 3 -------------------------------------------------------------
    def decide(self, checks: dict[Decision, _Check]) -> tuple[Decision, str]:
        s, h = self.scene, self.holder

        def ok(d: Decision) -> bool:
            return d in checks and checks[d].feasible

        def first(options: list[Decision]) -> Decision | None:
            return next((d for d in options if ok(d)), None)

        if s.red_light and not s.in_junction:
            return Decision.HOLD, "the light ahead is red: waiting is required"
        if h is None:
            if ok(Decision.PROCEED):
                return Decision.PROCEED, "nothing holds me and my lane is free"
            return Decision.HOLD, "nothing safe ends the wait yet"
        if not h.in_path or h.lane != 0:
            if h.towards_lane:
                return (
                    Decision.HOLD,
                    f"{h.label} is moving towards my lane: let it cross",
                )
            choice = first([Decision.PROCEED, Decision.CREEP])
            if choice is not None:
                return choice, (
                    f"{h.label} is not in my way (a false alarm of the fast "
                    "system); my lane is free"
                )
            return Decision.HOLD, "my way is not free yet"
        if not h.still:
            return Decision.HOLD, (
                f"{h.label} is moving: it will clear by itself, so waiting costs little"
            )
        why = self._static_obstruction(other_lane=True)
        if why is not None:
            return Decision.HOLD, f"{why}; waiting is the safe choice"
        nudge = (
            Decision.NUDGE_LEFT
            if h.room_left is not Room.NONE
            else Decision.NUDGE_RIGHT
        )
        if h.room_left is not Room.NONE and h.room_right is not Room.NONE:
            nudge = (
                Decision.NUDGE_LEFT
                if h.free_left_m >= h.free_right_m
                else Decision.NUDGE_RIGHT
            )
        changes = [Decision.LANE_CHANGE_LEFT, Decision.LANE_CHANGE_RIGHT]
        choice = first([nudge, *changes, Decision.OVERTAKE_LEFT])
        if choice is not None:
            return choice, (
                f"{h.label} will not move by itself; {choice.value} is feasible now "
                f"and the least intrusive way past ({DECISION_TABLE[choice].summary})"
            )
        return Decision.HOLD, (
            f"{h.label} blocks my lane, but no way past is safe right now; "
            "wait and ask again"
        )


def reason(
    scene: Scene, offered: list[Decision] | tuple[Decision, ...]
) -> dict[str, Any]:
    """The three phases over ``scene``: the answer JSON a model would give."""
    reasoner = _Reasoner(scene)
    checks = {d: reasoner.feasibility(d) for d in offered}
    decision, rationale = reasoner.decide(checks)
    if decision not in checks:  # HOLD is always offered; never leave the list
        decision = Decision.HOLD
    return {
        "perception": reasoner.perception(),
        "feasibility": [
            {"option": d.value, "feasible": c.feasible, "reason": c.reason}
            for d, c in checks.items()
        ],
        "decision": decision.value,
        "rationale": rationale,
    }
