"""Right of way at junctions: one rule for NPC traffic, the expert and the
arbiter's safety controllers.

A driver about to enter a junction through a connector lane may go when

1. its signal lets it (:func:`must_stop_for_signal`): on red it stops
   unless it is past the line or already committed and unable to stop; on
   yellow it stops if it still can, and a car standing at the line starts
   only to clear a left turn early in the yellow;
2. it has stood at its stop sign for the wait (:func:`stop_sign_pending`);
3. its exit has room and nothing stands on its connector, and nobody who
   is inside one of its connector's conflict zones, about to cross one, or
   approaching with right of way over it will be in such a zone while it
   passes, with a margin in time (:func:`may_enter`).

Who goes first (:func:`has_priority`): a red-light runner before anyone
(it will not yield); at signals, a car its light lets through before a
left turner crossing its path; at all-way stops, whoever stopped first; at
minor-stop, priority and merge junctions, the major road before the minor
ones, until a minor-road driver has waited long: then the next major-road
driver that can still stop lets it in. A driver holding a grant keeps it,
and everyone yields to it; one with priority that has long stood without a
grant (held by its exit, say) claims nothing, so the others are not held
by it in turn.

Both sides of every encounter evaluate the same functions on the same
plain values (:class:`Occupant` per lane), so an NPC and the expert can
never both believe they go first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.sim import JunctionControl, SignalState, TurnKind
from services.driving.control import STOP_DECEL_MPS2, can_stop
from services.driving.kinematics import time_to_cover
from services.driving.road import SignalGroup, Town

__all__ = [
    "CHANGING_LANE_M",
    "Decision",
    "Occupancy",
    "Occupant",
    "RightOfWayConfig",
    "add_occupant",
    "distance_to_stop_line",
    "has_priority",
    "may_enter",
    "must_stop_for_signal",
    "signal_time_left_s",
    "stop_sign_pending",
    "stopped_at_line",
]


@dataclass(frozen=True)
class RightOfWayConfig:
    """The margins of the rule, shared by every driver that follows it."""

    window_margin_s: float = 1.5
    """Time kept between two drivers' passages through one conflict zone."""
    priority_horizon_s: float = 6.0
    """A driver with priority arriving within this time makes others wait."""
    zone_margin_m: float = 1.0
    """Added before and after a conflict zone when timing a passage [m]."""
    junction_speed_factor: float = 0.9
    """Share of a connector's speed cap assumed while crossing."""
    exit_room_m: float = 4.0
    """Room needed at the exit beyond a driver's own length [m]."""
    exit_queue_mps: float = 2.0
    """A car slower than this at the exit's start counts as a queue."""
    connector_queue_mps: float = 1.0
    """A car slower than this on the connector itself counts as a queue."""
    stop_wait_s: float = 1.0
    """Time stood at a stop line before going."""
    stop_decel_mps2: float = STOP_DECEL_MPS2
    """Deceleration that decides whether a driver can still stop for a light."""
    stop_margin_m: float = 1.0
    """Spare distance that stopping must leave before the line [m]."""
    line_passed_m: float = 0.5
    """A front this far past the stop line has crossed it [m]."""
    standing_mps: float = 1.0
    """Slower than this, a driver at a yellow light is standing at the line."""
    left_clear_near_m: float = 2.0
    """A left turner this close to the line may clear on a fresh yellow [m]."""
    left_clear_yellow_s: float = 2.5
    """Yellow time that must remain for a left turner to clear [s]."""
    stale_claim_s: float = 5.0
    """A driver with priority that has stood this long without a grant is
    held by something else (its exit, a pedestrian): it claims nothing."""
    courtesy_after_s: float = 20.0
    """A minor-road driver that has stood at the junction this long is let
    in: a major-road driver that can still stop before the junction gives
    way to it (without this, a busy major road shuts a minor one for good)."""


CHANGING_LANE_M = 1.0
"""A driver further than this off its lane's centre line (towards a
same-direction neighbour) fills that lane too [m]."""
STOP_SPEED_MPS = 0.05
"""A driver this slow has stopped (Leaderboard 1.0 counts < 0.1 m/s)."""
STOP_ZONE_M = (-1.5, 3.5)
"""Front distance to the stop line within which a stop counts [m]."""


@dataclass(slots=True)
class Occupant:
    """A driver on a lane, as the right-of-way rule sees it."""

    key: int
    """Actor id (the ego's is ``EGO_ID``)."""
    lane: int
    s: float
    """Arc length of its centre along ``lane`` [m]."""
    v: float
    length: float
    next_lane: int = -1
    """The connector it takes next, -1 when unknown."""
    granted: bool = False
    """Holds permission to enter the junction ahead (others yield to it)."""
    runs_red: bool = False
    """Ignores signals and right of way."""
    stopped_at_s: float = math.nan
    """When it stopped at its stop line (all-way stop order), NaN if not."""
    static: bool = False
    """Parked, broken down or stalled: it is not going to move."""
    standing_s: float = 0.0
    """How long it has stood still."""


Occupancy = dict[int, list[Occupant]]
"""Drivers by the lane they fill."""


@dataclass(frozen=True)
class Decision:
    """Whether a driver may enter, and who or what holds it back."""

    go: bool
    reason: str = ""
    blocker: int = -1
    """Actor id of the driver it yields to (-1: none or a signal)."""


def add_occupant(
    occupancy: Occupancy, town: Town, occ: Occupant, lateral_m: float = 0.0
) -> None:
    """Put ``occ`` on its lane; a driver more than ``CHANGING_LANE_M`` off its
    centre line towards a same-direction neighbour (changing lanes) fills that
    lane too."""
    occupancy.setdefault(occ.lane, []).append(occ)
    if abs(lateral_m) > CHANGING_LANE_M:
        lane = town.lanes[occ.lane]
        side, same = (
            (lane.left_id, lane.left_same_direction)
            if lateral_m > 0
            else (lane.right_id, lane.right_same_direction)
        )
        if side >= 0 and same:
            occupancy.setdefault(side, []).append(occ)


def distance_to_stop_line(town: Town, lane_id: int, s: float, length: float) -> float:
    """Front distance of a driver at ``s`` on ``lane_id`` to its lane's stop
    line (to the lane end where it has none) [m]."""
    lane = town.lanes[lane_id]
    stop = lane.stop_s_m if lane.stop_s_m is not None else lane.length
    return stop - s - length / 2


def signal_time_left_s(group: SignalGroup, t_s: float, state: int) -> float:
    """How long the lamps keep ``state`` by the group's cycle; 0 when the
    state is not the scheduled one (a forced phase can end any time)."""
    if int(group.state_at(t_s)) != int(state):
        return 0.0
    return group.time_to_change_s(t_s)


def must_stop_for_signal(
    state: np.ndarray | int,
    distance_m: np.ndarray | float,
    speed_mps: np.ndarray | float,
    *,
    committed: np.ndarray | bool,
    left_turn: np.ndarray | bool,
    time_left_s: np.ndarray | float,
    cfg: RightOfWayConfig,
) -> np.ndarray:
    """Whether drivers ``distance_m`` before their stop line must stop for
    their lamp ``state`` (vectorised; scalars give a 0-d array).

    ``committed`` drivers (holding a grant) stop on red only if they still
    can, and carry on through a yellow.
    """
    state = np.asarray(state)
    distance_m = np.asarray(distance_m, dtype=np.float64)
    speed_mps = np.asarray(speed_mps, dtype=np.float64)
    committed = np.asarray(committed, dtype=bool)
    before = distance_m > -cfg.line_passed_m
    able = can_stop(distance_m, speed_mps, cfg.stop_decel_mps2, cfg.stop_margin_m)
    red = (state == int(SignalState.RED)) & before & (~committed | able)
    clearing = (
        np.asarray(left_turn, dtype=bool)
        & (distance_m < cfg.left_clear_near_m)
        & (np.asarray(time_left_s) > cfg.left_clear_yellow_s)
    )
    standing = speed_mps < cfg.standing_mps
    yellow = (
        (state == int(SignalState.YELLOW))
        & before
        & ~committed
        & (able | (standing & ~clearing))
    )
    return red | yellow


def stop_sign_pending(
    has_stop_sign: np.ndarray | bool,
    stopped_at_s: np.ndarray | float,
    t_s: float,
    cfg: RightOfWayConfig,
) -> np.ndarray:
    """Whether a stop sign still holds drivers (not stopped, or not long enough)."""
    stopped_at_s = np.asarray(stopped_at_s, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        waited = t_s - stopped_at_s >= cfg.stop_wait_s
    return np.asarray(has_stop_sign, dtype=bool) & (np.isnan(stopped_at_s) | ~waited)


def stopped_at_line(
    speed_mps: np.ndarray | float, distance_m: np.ndarray | float
) -> np.ndarray:
    """Whether drivers have come to a stop at their stop line."""
    d = np.asarray(distance_m, dtype=np.float64)
    return (
        (np.asarray(speed_mps) < STOP_SPEED_MPS)
        & (d > STOP_ZONE_M[0])
        & (d < STOP_ZONE_M[1])
    )


def has_priority(
    town: Town,
    other: Occupant,
    other_conn: int,
    me: Occupant,
    my_conn: int,
    signal_states: np.ndarray,
    cfg: RightOfWayConfig,
) -> bool:
    """Whether ``other`` (about to take ``other_conn``) goes before ``me``
    (about to take ``my_conn`` of the same junction)."""
    if other.runs_red:
        return True
    junction = town.junctions[town.lanes[my_conn].junction_id]
    control = junction.control
    stale = other.standing_s > cfg.stale_claim_s and not other.granted
    if control is JunctionControl.SIGNAL:
        if stale:
            return False
        group = town.signal_of_lane.get(other.lane)
        if group is None:
            return False
        state = int(signal_states[group])
        if state == int(SignalState.RED):
            return False
        if state == int(SignalState.YELLOW) and can_stop(
            distance_to_stop_line(town, other.lane, other.s, other.length),
            other.v,
            cfg.stop_decel_mps2,
            cfg.stop_margin_m,
        ):
            return False
        return (
            town.lanes[my_conn].turn is TurnKind.LEFT
            and town.lanes[other_conn].turn is not TurnKind.LEFT
        )
    if control is JunctionControl.ALL_WAY_STOP:
        mine, theirs = me.stopped_at_s, other.stopped_at_s
        return not math.isnan(theirs) and (math.isnan(mine) or theirs < mine)
    major = junction.major_roads
    if not major:
        return False
    other_major = town.lanes[other.lane].road_id in major
    me_major = town.lanes[me.lane].road_id in major
    if other_major and not me_major:
        return not stale and not _courtesy(town, me, other, cfg)
    if me_major and not other_major:
        # a minor-road driver stands while it waits: no stale claim
        return _courtesy(town, other, me, cfg)
    return False


def _courtesy(
    town: Town, minor: Occupant, major: Occupant, cfg: RightOfWayConfig
) -> bool:
    """Whether ``major`` lets ``minor`` in: the minor-road driver has stood
    long, and the major-road one is still on its approach, holds no grant
    and can still stop before the junction."""
    return (
        minor.standing_s > cfg.courtesy_after_s
        and not major.granted
        and not town.lanes[major.lane].is_connector
        and can_stop(
            distance_to_stop_line(town, major.lane, major.s, major.length),
            major.v,
            cfg.stop_decel_mps2,
            cfg.stop_margin_m,
        )
    )


def _cap(town: Town, lane_id: int) -> float:
    lane = town.lanes[lane_id]
    return min(lane.curve_speed_mps, lane.speed_limit_mps)


def _claims(
    town: Town,
    occ: Occupant,
    other: int,
    zone: tuple[float, float],
    me: Occupant,
    conn_id: int,
    window: tuple[float, float],
    signal_states: np.ndarray,
    cfg: RightOfWayConfig,
) -> bool:
    """Whether ``occ``, approaching ``other`` (whose conflict zone with
    ``me`` is ``zone`` along it), goes first and would be in that zone
    while ``me`` passes through its own (in the time ``window``)."""
    if not (
        occ.granted or has_priority(town, occ, other, me, conn_id, signal_states, cfg)
    ):
        return False
    # drivers pull away from a standstill: time them accelerating
    remaining = town.lanes[occ.lane].length - occ.s - occ.length / 2
    v_other = _cap(town, other)
    t_in = time_to_cover(remaining + zone[0], occ.v, v_other)
    if t_in > cfg.priority_horizon_s and not occ.granted:
        return False
    t_out = time_to_cover(remaining + zone[1] + occ.length, occ.v, v_other)
    margin = cfg.window_margin_s
    return t_in < window[1] + margin and window[0] < t_out + margin


def may_enter(
    town: Town,
    me: Occupant,
    conn_id: int,
    stop_dist_m: float,
    signal_states: np.ndarray,
    occupancy: Occupancy,
    cfg: RightOfWayConfig,
    ignore: frozenset[int] = frozenset(),
) -> Decision:
    """Whether ``me`` (on its approach lane, ``stop_dist_m`` before the stop
    line) may enter connector ``conn_id`` now, as far as other drivers go.

    Signals and stop signs are judged apart (:func:`must_stop_for_signal`,
    :func:`stop_sign_pending`). ``ignore`` names actors ``me`` has a plan
    for (static blockers it will pass), which are no queue to wait behind.
    """
    conn = town.lanes[conn_id]
    junction = town.junctions[conn.junction_id]
    exit_lane = conn.successors[0]
    for occ in occupancy.get(exit_lane, ()):
        if occ.key == me.key or occ.key in ignore:
            continue
        if (
            occ.s - occ.length / 2 < me.length + cfg.exit_room_m
            and occ.v < cfg.exit_queue_mps
        ):
            return Decision(False, f"exit blocked by {occ.key}", occ.key)
    for occ in occupancy.get(conn_id, ()):
        if occ.key in ignore:
            continue
        if occ.key != me.key and occ.v < cfg.connector_queue_mps:
            return Decision(False, f"queue in the junction ({occ.key})", occ.key)
    approach = town.lanes[me.lane]
    stop_s = approach.stop_s_m if approach.stop_s_m is not None else approach.length
    to_conn = max(stop_dist_m, 0.0) + (approach.length - stop_s)
    v_conn = _cap(town, conn_id) * cfg.junction_speed_factor
    half = me.length / 2
    margin = cfg.window_margin_s
    for conflict in junction.conflicts_of(conn_id):
        other = conflict.other(conn_id)
        a0, a1 = conflict.interval(conn_id)
        b0, b1 = conflict.interval(other)
        t_in = time_to_cover(to_conn + a0 - half - cfg.zone_margin_m, me.v, v_conn)
        t_out = time_to_cover(to_conn + a1 + half + cfg.zone_margin_m, me.v, v_conn)
        v_other = _cap(town, other)
        for occ in occupancy.get(other, ()):
            if occ.key == me.key or occ.key in ignore:
                continue
            if occ.s - occ.length / 2 > b1 + 0.5:
                continue  # already past the zone
            if occ.s + occ.length / 2 > b0 - cfg.zone_margin_m:
                return Decision(
                    False, f"{occ.key} inside conflict zone on {other}", occ.key
                )
            t_other = time_to_cover(b0 - occ.s - occ.length / 2, occ.v, v_other)
            if t_other < t_out + margin:
                return Decision(False, f"{occ.key} about to cross on {other}", occ.key)
        for pred in town.lanes[other].predecessors:
            # front of the queue first: nobody overtakes a car standing ahead
            # of it, so those behind one that waits (or behind me, in my own
            # lane, whether or not I am listed there) cannot arrive yet
            for occ in sorted(occupancy.get(pred, ()), key=lambda o: -o.s):
                if occ.key == me.key or (pred == me.lane and occ.s < me.s):
                    break
                if occ.next_lane == other and _claims(
                    town,
                    occ,
                    other,
                    (b0, b1),
                    me,
                    conn_id,
                    (t_in, t_out),
                    signal_states,
                    cfg,
                ):
                    return Decision(
                        False, f"{occ.key} has right of way on {other}", occ.key
                    )
                if occ.v < cfg.standing_mps and not occ.granted:
                    break
    return Decision(True)
