"""Where each scenario goes on a route: the placement rules.

A route file asks for a scenario at a trigger distance; the world puts it
at the nearest spot where its situation can arise and be resolved:

- things on the road (a broken-down, double-parked or overtaken car, a
  construction zone, a pedestrian at the kerb or behind a van, a lead car,
  control loss) need a section of one driving lane with room before the
  next junction and after the last one, straight enough to pass on, with
  the neighbour lane a pass needs (an oncoming lane, or any lane beside a
  construction zone);
- junction scenarios need a junction of their kind ahead: a left turn with
  oncoming traffic, a right turn with crossing traffic, a signal with a
  crossing approach, an unsignalised junction with a crossing approach, an
  exit with room for a stalled car, a turn with an exit for a cyclist;
- two scenarios never share a stretch of road.

The spot records how far the trigger moved (``shift_m``); a scenario with
no valid spot on its route is skipped, never placed where it makes an
impossible situation. Pure functions of the town and the planned route.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from schemas.route import ScenarioType
from schemas.sim import JunctionControl, TurnKind
from services.driving.geometry import cumulative_length, wrap_angle
from services.driving.road import Town
from services.driving.route import PlannedRoute

__all__ = ["RULES", "Rule", "Spot", "place_scenarios"]

T = ScenarioType
MIN_TRIGGER_M = 5.0
"""No scenario fires closer than this to the route start [m]."""
SCAN_STEP_M = 1.0
"""Resolution of the search for a spot along the route [m]."""


@dataclass(frozen=True)
class Rule:
    """What a scenario type needs around its anchor.

    The anchor is where the situation is (the obstacle, the pedestrian, the
    junction entry); the trigger fires ``lead_m`` before it.
    """

    lead_m: float
    """Trigger distance before the anchor (overridden by ``ahead_m``)."""
    before_m: float = 0.0
    """Room on the same driving lane before the anchor [m]."""
    after_m: float = 0.0
    """Room on the same driving lane after the anchor [m]."""
    neighbour: str = ""
    """Lane a pass needs: ``oncoming``, ``any`` (oncoming or same
    direction) or nothing."""
    max_bend_rad: float = math.radians(35.0)
    """Heading change allowed over the span (a pass needs a straight road)."""
    junction: str = ""
    """For junction scenarios: which junction (see :func:`_junction_fits`)."""
    length_param: str = ""
    """Parameter that lengthens the span after the anchor (a zone's length)."""
    length_default: float = 0.0
    one_lane: bool = True
    """The span lies on one driving lane; otherwise it only keeps out of
    junctions (lanes may follow each other through lane changes)."""


RULES: dict[ScenarioType, Rule] = {
    T.CONTROL_LOSS: Rule(lead_m=0.0, after_m=80.0, one_lane=False),
    T.LEAD_VEHICLE_BRAKE: Rule(lead_m=25.0, before_m=25.0, after_m=40.0),
    T.OCCLUDED_PEDESTRIAN: Rule(lead_m=16.0, before_m=16.0, after_m=12.0),
    T.SLOW_LEAD_VEHICLE: Rule(lead_m=35.0, before_m=35.0, after_m=10.0),
    T.OVERTAKE_ONCOMING: Rule(
        lead_m=50.0, before_m=35.0, after_m=25.0, neighbour="oncoming"
    ),
    T.BROKEN_DOWN_VEHICLE: Rule(
        lead_m=60.0, before_m=35.0, after_m=25.0, neighbour="oncoming"
    ),
    T.DOUBLE_PARKED: Rule(
        lead_m=60.0, before_m=35.0, after_m=25.0, neighbour="oncoming"
    ),
    T.CONSTRUCTION_ZONE: Rule(
        lead_m=30.0,
        before_m=30.0,
        after_m=22.0,
        neighbour="any",
        length_param="length_m",
        length_default=30.0,
    ),
    T.KERB_PEDESTRIAN: Rule(lead_m=20.0, before_m=15.0, after_m=10.0),
    T.CYCLIST_AFTER_TURN: Rule(lead_m=15.0, junction="turn_exit"),
    T.RED_LIGHT_RUNNER: Rule(lead_m=45.0, junction="signal_crossing"),
    T.UNPROTECTED_LEFT: Rule(lead_m=45.0, junction="left_oncoming"),
    T.RIGHT_TURN_CROSSING: Rule(lead_m=45.0, junction="right_crossing"),
    T.UNSIGNALISED_JUNCTION: Rule(lead_m=45.0, junction="unsignalised_crossing"),
    T.JUNCTION_DEADLOCK: Rule(lead_m=50.0, junction="exit_room"),
}
"""The placement rule of every scenario type."""


@dataclass(frozen=True)
class Spot:
    """Where a scenario was placed."""

    trigger_m: float
    """Route distance at which it fires."""
    anchor_m: float
    """Route distance of its situation (obstacle, pedestrian, junction entry)."""
    requested_m: float
    """The trigger the route file asked for."""
    span_m: tuple[float, float]
    """Stretch of route the situation takes (no other scenario shares it)."""
    connector: int = -1
    """The route's connector at the junction of a junction scenario."""
    exit_m: float = math.nan
    """Route distance where the route leaves that junction."""

    @property
    def shift_m(self) -> float:
        """How far the trigger moved from the requested one (+: later)."""
        return self.trigger_m - self.requested_m


@dataclass(frozen=True)
class NoSpot:
    """Why a scenario could not be placed on its route."""

    requested_m: float
    reason: str


class _RouteView:
    """The planned route as runs of lanes, for the rules."""

    def __init__(self, town: Town, route: PlannedRoute) -> None:
        self.town = town
        self.route = route
        self.s = cumulative_length(route.dense)
        self.length = float(self.s[-1])
        self.lane = route.dense_lane
        d = np.diff(route.dense, axis=0)
        heading = np.arctan2(d[:, 1], d[:, 0])
        self.heading = np.unwrap(np.append(heading, heading[-1]))
        runs = []
        i = 0
        n = len(self.lane)
        while i < n:
            j = i
            while j + 1 < n and self.lane[j + 1] == self.lane[i]:
                j += 1
            end = self.s[min(j + 1, n - 1)]  # runs meet: no gaps between them
            runs.append((float(self.s[i]), float(end), int(self.lane[i])))
            i = j + 1
        self.runs = runs
        """(start, end, lane) of every run on one lane."""

    def run_at(self, d: float) -> tuple[float, float, int]:
        for run in self.runs:
            if run[0] <= d <= run[1]:
                return run
        return self.runs[-1]

    def connector_within(self, a: float, b: float) -> bool:
        """Whether the route crosses a junction between distances a and b."""
        return any(
            self.town.lanes[lane].is_connector and s0 <= b and s1 >= a
            for s0, s1, lane in self.runs
        )

    def bend(self, a: float, b: float) -> float:
        """Largest heading change over the route between distances a and b."""
        i, j = np.searchsorted(self.s, [max(a, 0.0), min(b, self.length)])
        seg = self.heading[i : max(j, i + 1)]
        return float(seg.max() - seg.min()) if len(seg) else 0.0


def _neighbour_ok(town: Town, lane_id: int, need: str) -> bool:
    lane = town.lanes[lane_id]
    oncoming = lane.left_id >= 0 and not lane.left_same_direction
    if need == "oncoming":
        return oncoming
    if need == "any":
        beside = (lane.left_id >= 0 and lane.left_same_direction) or (
            lane.right_id >= 0 and lane.right_same_direction
        )
        return oncoming or beside
    return True


def _span(rule: Rule, params: dict[str, Any]) -> tuple[float, float]:
    extra = float(params.get(rule.length_param, rule.length_default))
    return rule.before_m, rule.after_m + (extra if rule.length_param else 0.0)


def _road_spot_ok(view: _RouteView, rule: Rule, d: float, span: tuple) -> bool:
    start, end, lane_id = view.run_at(d)
    lane = view.town.lanes[lane_id]
    if lane.is_connector:
        return False
    before, after = span
    if rule.one_lane:
        # the whole span on this one lane: no junction, no lane change in it
        if d - before < start - 1e-6 or d + after > end + 1e-6:
            return False
    elif view.connector_within(d - before, d + after):
        return False
    if not _neighbour_ok(view.town, lane_id, rule.neighbour):
        return False
    return view.bend(d - before, d + after) <= rule.max_bend_rad


def _conflicting_straights(town: Town, conn: int) -> list[int]:
    """Straight connectors from other roads that cross ``conn``."""
    lane = town.lanes[conn]
    junction = town.junctions[lane.junction_id]
    my_road = town.lanes[lane.predecessors[0]].road_id
    out = []
    for c in junction.conflicts_of(conn):
        other = town.lanes[c.other(conn)]
        if other.turn is not TurnKind.STRAIGHT:
            continue
        if town.lanes[other.predecessors[0]].road_id == my_road:
            continue
        out.append(other.id)
    return out


def _opposing(town: Town, conn: int, other: int) -> bool:
    """Whether connector ``other`` comes from the approach facing ``conn``'s."""
    mine = town.lanes[town.lanes[conn].predecessors[0]]
    theirs = town.lanes[town.lanes[other].predecessors[0]]
    diff = wrap_angle(
        theirs.heading_at(theirs.length) - mine.heading_at(mine.length) - math.pi
    )
    return abs(float(diff)) < 0.6


def _junction_fits(town: Town, kind: str, conn: int) -> bool:
    lane = town.lanes[conn]
    junction = town.junctions[lane.junction_id]
    exit_len = town.lanes[lane.successors[0]].length
    if len(junction.connectors) <= 2 and kind != "exit_room":
        return False  # a bend, not a junction
    crossing = _conflicting_straights(town, conn)
    if kind == "turn_exit":
        return lane.turn in (TurnKind.LEFT, TurnKind.RIGHT) and exit_len >= 30.0
    if kind == "signal_crossing":
        approach = lane.predecessors[0]
        return (
            junction.control is JunctionControl.SIGNAL
            and approach in town.signal_of_lane
            and bool(crossing)
        )
    if kind == "left_oncoming":
        return lane.turn is TurnKind.LEFT and any(
            _opposing(town, conn, c) for c in crossing
        )
    if kind == "right_crossing":
        return lane.turn is TurnKind.RIGHT and bool(crossing)
    if kind == "unsignalised_crossing":
        return junction.control is not JunctionControl.SIGNAL and bool(crossing)
    if kind == "exit_room":
        return exit_len >= 20.0 and len(junction.connectors) > 2
    raise ValueError(f"unknown junction rule {kind!r}")


def _place_one(
    view: _RouteView,
    kind: ScenarioType,
    params: dict[str, Any],
    requested_m: float,
    taken: list[tuple[float, float]],
) -> Spot | NoSpot:
    rule = RULES[kind]
    lead = float(params.get("ahead_m", rule.lead_m))
    if kind is T.CYCLIST_AFTER_TURN:
        lead = rule.lead_m

    def free(a: float, b: float) -> bool:
        return all(b < t0 or a > t1 for t0, t1 in taken)

    if rule.junction:
        best: Spot | None = None
        for start, end, lane_id in view.runs:
            if not view.town.lanes[lane_id].is_connector:
                continue
            if not _junction_fits(view.town, rule.junction, lane_id):
                continue
            trigger = start - lead
            if trigger < MIN_TRIGGER_M:
                continue
            exit_end = min(end + 30.0, view.length)
            if not free(trigger, exit_end):
                continue
            spot = Spot(trigger, start, requested_m, (trigger, exit_end), lane_id, end)
            if best is None or abs(spot.shift_m) < abs(best.shift_m):
                best = spot
        if best is None:
            return NoSpot(requested_m, f"no junction fit for {kind.value} on the route")
        return best
    span = _span(rule, params)
    wanted = requested_m + lead
    candidates = np.arange(0.0, view.length, SCAN_STEP_M)
    order = candidates[np.argsort(np.abs(candidates - wanted), kind="stable")]
    for d in order:
        d = float(d)
        trigger = d - lead
        if trigger < MIN_TRIGGER_M:
            continue
        a, b = min(trigger, d - span[0]), d + span[1]
        if b > view.length - 5.0 or not free(a, b):
            continue
        if _road_spot_ok(view, rule, d, span):
            return Spot(trigger, d, requested_m, (a, b))
    return NoSpot(requested_m, f"no road section fits {kind.value} on the route")


def place_scenarios(
    town: Town,
    route: PlannedRoute,
    wishes: list[tuple[ScenarioType, dict[str, Any], float]],
) -> list[Spot | NoSpot]:
    """Spots for scenarios (type, params, requested trigger), in the order
    given; later ones keep off the stretches of earlier ones."""
    view = _RouteView(town, route)
    taken: list[tuple[float, float]] = []
    out: list[Spot | NoSpot] = []
    for kind, params, requested in wishes:
        spot = _place_one(view, kind, params, requested, taken)
        if isinstance(spot, Spot):
            taken.append(spot.span_m)
        out.append(spot)
    return out
