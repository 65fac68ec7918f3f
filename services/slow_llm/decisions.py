"""The slow system's decisions: what each one means, and which the map allows.

A language model never emits numbers here: it names one decision id, and
this fixed table turns that id into trajectory parameters (lateral target,
speed, how it ends), which the arbiter's slow safety controller executes
and re-checks every tick (DESIGN §7; ``research/llm_driving.md`` §5.3).

Which decisions a query offers depends only on the HD map and on what the
fast system perceives (:func:`offered_decisions`), in the manner of
LimSim++'s per-frame pruning: no lane change where no same-direction lane
exists, no overtaking on a one-way road, and no crossing of a solid line
except to pass a stationary obstruction, which traffic codes allow (UK
Highway Code rule 129: a continuous centre line may be crossed "to pass a
stationary vehicle"); never inside a junction.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from schemas.llm import Decision, LaneSide, RoadContext

__all__ = [
    "DECISION_TABLE",
    "Lateral",
    "Manoeuvre",
    "describe_decisions",
    "offered_decisions",
]


class Lateral(enum.StrEnum):
    """Where a manoeuvre puts the car across the road."""

    KEEP = "keep"
    """Stay on the lane centre."""
    OFFSET = "offset"
    """Shift by ``offset_m`` within the own lane (left positive)."""
    LANE_LEFT = "lane_left"
    """Move into the same-direction lane on the left and stay there."""
    LANE_RIGHT = "lane_right"
    """Move into the same-direction lane on the right and stay there."""
    OPPOSITE_PASS = "opposite_pass"
    """Borrow the opposite-direction lane on the left, pass, come back."""


@dataclass(frozen=True)
class Manoeuvre:
    """Trajectory parameters of one decision (executed by the arbiter)."""

    decision: Decision
    summary: str
    """One line for the prompt: what the car will do."""
    lateral: Lateral
    offset_m: float
    """Lateral target for ``OFFSET`` [m, left positive]; 0 otherwise."""
    target_speed_mps: float
    """Speed cap while it runs (the slow controller never exceeds 5 m/s)."""
    max_duration_s: float
    """It ends after this long whatever happens (0: ends at once)."""
    pass_margin_m: float
    """It completes once the car is this far beyond the object that held it
    (0: completes on duration alone)."""
    min_progress_m: float = 0.0
    """For decisions with no holder to pass: distance driven that completes it."""


DECISION_TABLE: dict[Decision, Manoeuvre] = {
    m.decision: m
    for m in (
        Manoeuvre(
            Decision.HOLD,
            "keep waiting where the car is; ask again after a cooldown",
            Lateral.KEEP,
            0.0,
            0.0,
            0.0,
            0.0,
        ),
        Manoeuvre(
            Decision.STOP,
            "stay stopped now, whatever the fast system plans, for 5 s",
            Lateral.KEEP,
            0.0,
            0.0,
            5.0,
            0.0,
        ),
        Manoeuvre(
            Decision.PROCEED,
            "follow the lane at up to 4 m/s with reduced margins "
            "(the block was a false alarm, e.g. a pedestrian standing still "
            "off the lane)",
            Lateral.KEEP,
            0.0,
            4.0,
            12.0,
            4.0,
            15.0,
        ),
        Manoeuvre(
            Decision.CREEP,
            "edge forward at up to 2 m/s for a few metres to see better",
            Lateral.KEEP,
            0.0,
            2.0,
            5.0,
            0.0,
            4.0,
        ),
        Manoeuvre(
            Decision.NUDGE_LEFT,
            "shift up to 1 m left within the own lane and pass at up to 3 m/s",
            Lateral.OFFSET,
            1.0,
            3.0,
            15.0,
            4.0,
        ),
        Manoeuvre(
            Decision.NUDGE_RIGHT,
            "shift up to 1 m right within the own lane and pass at up to 3 m/s",
            Lateral.OFFSET,
            -1.0,
            3.0,
            15.0,
            4.0,
        ),
        Manoeuvre(
            Decision.LANE_CHANGE_LEFT,
            "change into the same-direction lane on the left at up to 5 m/s",
            Lateral.LANE_LEFT,
            0.0,
            5.0,
            20.0,
            6.0,
        ),
        Manoeuvre(
            Decision.LANE_CHANGE_RIGHT,
            "change into the same-direction lane on the right at up to 5 m/s",
            Lateral.LANE_RIGHT,
            0.0,
            5.0,
            20.0,
            6.0,
        ),
        Manoeuvre(
            Decision.OVERTAKE_LEFT,
            "borrow the oncoming lane on the left, pass the obstruction at up "
            "to 5 m/s, return to the own lane",
            Lateral.OPPOSITE_PASS,
            0.0,
            5.0,
            30.0,
            6.0,
        ),
    )
}
"""The fixed decision -> trajectory table."""

_NUDGE_MIN_ROOM_M = 0.4
"""Free width a nudge needs between the car and its lane edge [m]."""


def offered_decisions(
    road: RoadContext,
    *,
    lane_width_m: float,
    ego_width_m: float = 1.9,
    holder_static: bool = False,
) -> list[Decision]:
    """The decisions the map and perception make possible, in table order.

    ``holder_static`` says the object holding the car is perceived as not
    moving (a stationary obstruction may be passed across a solid line).
    """
    offered = [Decision.HOLD, Decision.STOP, Decision.PROCEED, Decision.CREEP]
    if road.in_junction:
        return offered
    if lane_width_m - ego_width_m >= 2 * _NUDGE_MIN_ROOM_M:
        offered += [Decision.NUDGE_LEFT, Decision.NUDGE_RIGHT]
    nearest = {lane.side: lane for lane in road.adjacent if lane.offset == 1}
    left = nearest.get(LaneSide.LEFT)
    right = nearest.get(LaneSide.RIGHT)
    if left is not None and left.same_direction and left.crossable:
        offered.append(Decision.LANE_CHANGE_LEFT)
    if right is not None and right.same_direction and right.crossable:
        offered.append(Decision.LANE_CHANGE_RIGHT)
    if (
        left is not None
        and not left.same_direction
        and (left.crossable or holder_static)
    ):
        offered.append(Decision.OVERTAKE_LEFT)
    return offered


def describe_decisions(offered: list[Decision]) -> str:
    """One line per offered decision: ``ID: what it does``."""
    return "\n".join(f"{d.value}: {DECISION_TABLE[d].summary}" for d in offered)
