"""Whether a stretch of another lane stays clear while a driver borrows it.

A pass around a blocker (through the oncoming lane, a free lane beside,
or the room beside a connector in a junction) borrows stretches of other
lanes for a while. Each vehicle on or towards such a stretch gets an
arrival window from its actual motion: it accelerates from the speed it
has (a standing car must pull away first), a car held by a red light or a
stop sign only starts when that lets it go, and nobody overtakes the car
standing ahead of it. The pass may go when no window meets the pass's own
by less than a named margin. The expert plans with it, and the arbiter's
safety controllers may check a slow-system pass with the same rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from schemas.sim import SignalState
from services.driving.control import can_stop
from services.driving.kinematics import time_to_cover
from services.driving.right_of_way import (
    Occupancy,
    Occupant,
    RightOfWayConfig,
    distance_to_stop_line,
)
from services.driving.road import Town

__all__ = [
    "ClearanceConfig",
    "Relation",
    "Stretch",
    "arrival_window",
    "signal_hold_s",
    "stretch_conflict",
]


@dataclass(frozen=True)
class ClearanceConfig:
    """Assumptions about other drivers and the margins of a borrowed stretch."""

    others_accel_mps2: float = 3.0
    """Acceleration assumed for other vehicles (the briskest NPC)."""
    others_speed_factor: float = 1.05
    """Share of the lane's limit the fastest other vehicle drives at."""
    margin_s: float = 2.0
    """Time kept between a pass leaving a stretch and another vehicle
    reaching it (or the other way round)."""
    standing_mps: float = 1.0
    """Slower than this a vehicle stands (a queue cannot pass it)."""


class Relation(Enum):
    """How a borrowed lane runs relative to the borrower."""

    SAME = "same"
    ONCOMING = "oncoming"
    CROSSING = "crossing"


@dataclass(frozen=True)
class Stretch:
    """A piece of another lane a pass occupies, and when."""

    lane: int
    s0_m: float
    s1_m: float
    t_in_s: float
    """When the borrower first covers the stretch."""
    t_out_s: float
    """When it has left it."""
    relation: Relation


def signal_hold_s(
    town: Town,
    occ: Occupant,
    signal_states: np.ndarray,
    signal_left_s: np.ndarray,
    rules: RightOfWayConfig,
) -> float:
    """How long the signal or stop sign at the end of ``occ``'s lane keeps
    it back before the junction (0: it may drive on)."""
    lane = town.lanes[occ.lane]
    if lane.is_connector:
        return 0.0
    before = distance_to_stop_line(town, occ.lane, occ.s, occ.length)
    if before < -rules.line_passed_m:
        return 0.0
    group = town.signal_of_lane.get(occ.lane)
    if group is not None and len(signal_states) > group:
        state = int(signal_states[group])
        left = float(signal_left_s[group]) if len(signal_left_s) > group else 0.0
        g = town.signal_groups[group]
        red_s = max(g.cycle_s - g.green_s - g.yellow_s, 0.0)
        if state == int(SignalState.RED) and not occ.runs_red:
            return left
        if (
            state == int(SignalState.YELLOW)
            and not occ.runs_red
            and not occ.granted
            and can_stop(before, occ.v, rules.stop_decel_mps2, rules.stop_margin_m)
        ):
            return left + (red_s if left > 0.0 else 0.0)
    if occ.lane in town.stop_of_lane and math.isnan(occ.stopped_at_s):
        return rules.stop_wait_s
    return 0.0


def _distance_to(town: Town, occ: Occupant, lane_id: int) -> float | None:
    """Distance along ``occ``'s known path from its centre to the start of
    ``lane_id`` (0 on it), None if its path does not lead there."""
    if occ.lane == lane_id:
        return 0.0
    here = town.lanes[occ.lane]
    d = here.length - occ.s
    nxt = occ.next_lane
    if nxt < 0:
        return None
    if nxt == lane_id:
        return d
    after = town.lanes[nxt]
    if after.is_connector and after.successors and after.successors[0] == lane_id:
        return d + after.length
    return None


def arrival_window(
    town: Town,
    occ: Occupant,
    lane_id: int,
    s0_m: float,
    s1_m: float,
    signal_states: np.ndarray,
    signal_left_s: np.ndarray,
    rules: RightOfWayConfig,
    cfg: ClearanceConfig,
) -> tuple[float, float] | None:
    """When vehicle ``occ`` is within [s0, s1] of lane ``lane_id``: the
    (earliest entry, latest exit) times, None if it never gets there (its
    path leads elsewhere, or it is past the stretch)."""
    to_lane = _distance_to(town, occ, lane_id)
    if to_lane is None:
        return None
    half = occ.length / 2
    if to_lane == 0.0:
        if occ.s - half > s1_m:
            return None  # already past
        d_in, d_out = s0_m - occ.s - half, s1_m - occ.s + half
    else:
        d_in, d_out = to_lane + s0_m - half, to_lane + s1_m + half
    if d_in <= 0.0:
        d_in = 0.0
    if occ.static:
        return (0.0, math.inf) if d_in == 0.0 else None
    target = town.lanes[lane_id]
    v_max = min(target.speed_limit_mps, target.curve_speed_mps)
    v_max *= cfg.others_speed_factor
    hold = (
        0.0
        if to_lane == 0.0
        else signal_hold_s(town, occ, signal_states, signal_left_s, rules)
    )
    v = 0.0 if hold > 0.0 else occ.v
    a = cfg.others_accel_mps2
    t_in = hold + time_to_cover(d_in, v, v_max, a)
    if d_in == 0.0 and hold == 0.0:
        t_in = 0.0
    # the latest it leaves: as slowly as it goes now, but at least crawling
    slow = max(min(occ.v, v_max), 0.5)
    t_out = hold + d_out / slow
    return t_in, t_out


def stretch_conflict(
    town: Town,
    stretch: Stretch,
    occupancy: Occupancy,
    signal_states: np.ndarray,
    signal_left_s: np.ndarray,
    rules: RightOfWayConfig,
    cfg: ClearanceConfig,
    ignore: frozenset[int] = frozenset(),
    margin_s: float | None = None,
) -> Occupant | None:
    """The first vehicle that would meet the borrower on ``stretch`` (None
    when it stays clear). Vehicles on the lane itself and on the lanes that
    feed it (connectors, and the approaches before them) are timed."""
    margin = cfg.margin_s if margin_s is None else margin_s
    lanes = [stretch.lane]
    for pred in town.lanes[stretch.lane].predecessors:
        lanes.append(pred)
        if town.lanes[pred].is_connector:
            lanes.extend(town.lanes[pred].predecessors)
    for lane_id in lanes:
        # front of the queue first: a car standing ahead holds those behind
        for occ in sorted(occupancy.get(lane_id, ()), key=lambda o: -o.s):
            if occ.key in ignore:
                continue
            window = arrival_window(
                town,
                occ,
                stretch.lane,
                stretch.s0_m,
                stretch.s1_m,
                signal_states,
                signal_left_s,
                rules,
                cfg,
            )
            if window is not None and _meets(stretch, window, margin):
                return occ
            if occ.v < cfg.standing_mps and not occ.granted and lane_id != stretch.lane:
                break
    return None


def _meets(stretch: Stretch, window: tuple[float, float], margin: float) -> bool:
    t_in, t_out = window
    if stretch.relation is Relation.ONCOMING:
        # it comes towards the borrower: it must not reach the stretch before
        # the borrower has left it
        return t_in < stretch.t_out_s + margin
    if stretch.relation is Relation.SAME:
        # it follows behind: it must not reach the stretch before the
        # borrower is in it (ahead, it is followed like any leader)
        return t_in == 0.0 or t_in < stretch.t_in_s + margin
    return t_in < stretch.t_out_s + margin and stretch.t_in_s < t_out + margin
