"""Route scoring that reproduces the CARLA Leaderboard 1.0 metrics in a 2D world.

The Leaderboard 1.0 (branch ``leaderboard-1.0`` of carla-simulator/leaderboard plus
scenario_runner) scores a route with three numbers:

* route completion ``RC`` in percent, measured along a densified route,
* infraction penalty ``P``, a product of one factor per accepted infraction event,
* driving score ``DS = max(RC * P, 0)``.

This module re-implements those rules for a planar world fed by plain floats and
booleans, so that a simulator or a log replay can score a run without CARLA. Each
Leaderboard criterion is one small monitor class with an ``update`` method;
:class:`RouteScorer` owns one of each and produces the per-route record, and
:func:`global_record` / :func:`checkpoint` aggregate records into the Leaderboard
JSON shapes. Everything returned is JSON-serialisable (plain ``float``/``int``/``str``;
an undefined standard deviation is the string ``"NaN"``, as the Leaderboard writes it).

Source references in comments use these abbreviations (all on ``leaderboard-1.0``):

* ``atomic_criteria`` = scenario_runner ``srunner/scenariomanager/scenarioatomics/
  atomic_criteria.py`` (``ActorSpeedAboveThresholdTest`` lives in leaderboard's
  ``leaderboard/scenarios/scenarioatomics/atomic_criteria.py``)
* ``timer`` = scenario_runner ``srunner/scenariomanager/timer.py`` (``TimeOut``)
* ``route_scenario`` = leaderboard ``leaderboard/scenarios/route_scenario.py``
* ``statistics_manager`` = leaderboard ``leaderboard/utils/statistics_manager.py``
* ``checkpoint_tools`` = leaderboard ``leaderboard/utils/checkpoint_tools.py``
* ``leaderboard_evaluator`` = leaderboard ``leaderboard/leaderboard_evaluator.py``

Known differences left in place: the Leaderboard's ``meta.route_length`` sums the
straight distances between the route file's sparse waypoints, here it is the dense
route length; and its stop-sign "affected" test checks an axis-aligned box of the
trigger volume's extent centred on the sign actor's location, here the caller reports
whether the ego is inside the trigger area itself.
"""

from __future__ import annotations

import enum
import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

# --------------------------------------------------------------------------------------
# Constants
# --------------------------------------------------------------------------------------

# LB1.0 route_scenario: interpolate_trajectory(world, trajectory, hop_resolution=1.0)
DEFAULT_HOP_M: float = 1.0
"""Spacing of the dense route the criteria walk along, in metres."""

_DUPLICATE_EPS_M: float = 1e-9
"""Consecutive polyline vertices closer than this are treated as one point."""

MIN_ROUTE_LENGTH_M: float = 1e-6
"""Routes shorter than this are degenerate and refused."""

TIMEOUT_S_PER_M: float = 0.8  # LB1.0 route_scenario: SECONDS_GIVEN_PER_METERS
"""Simulated seconds granted per metre of dense route."""

TIMEOUT_INITIAL_S: float = 5.0  # LB1.0 route_scenario: INITIAL_SECONDS_DELAY
"""Simulated seconds granted on top of the per-metre budget."""

COMPLETION_WINDOW: int = 2  # LB1.0 atomic_criteria.RouteCompletionTest: WINDOWS_SIZE
"""Extra dense waypoints ahead of the current one that route completion inspects."""

# LB1.0 atomic_criteria.RouteCompletionTest: PERCENTAGE_THRESHOLD
COMPLETION_PCT_THRESHOLD: float = 99.0
"""Route completion (percent) that must be exceeded for the route to count as done."""

COMPLETION_DISTANCE_M: float = 10.0  # LB1.0 RouteCompletionTest: DISTANCE_THRESHOLD
"""The ego must be closer than this to the last dense waypoint to complete the route."""

DEVIATION_WINDOW: int = 5  # LB1.0 atomic_criteria.InRouteTest: WINDOWS_SIZE
"""Extra dense waypoints ahead of the current one searched for the closest one."""

DEVIATION_MAX_DISTANCE_M: float = 30.0  # LB1.0 InRouteTest: offroad_max
"""At or beyond this distance from the route the ego has deviated at once."""

DEVIATION_SAFE_DISTANCE_M: float = 15.0  # LB1.0 InRouteTest: offroad_min
"""Closer than this to the route the ego is 'in safe route' (progress is not counted
as out-of-route)."""

DEVIATION_MAX_ROUTE_PCT: float = 30.0  # LB1.0 InRouteTest: MAX_ROUTE_PERCENTAGE
"""Deviation when progress made outside the safe corridor exceeds this share of the
route length (percent)."""

BLOCKED_SPEED_MPS: float = 0.1  # LB1.0 route_scenario: ActorSpeedAboveThresholdTest
"""Speeds below this count as standing still for the blocked test."""

BLOCKED_TIME_S: float = 180.0  # LB1.0 route_scenario: below_threshold_max_time
"""Standing still for longer than this (simulated seconds) blocks the agent."""

# LB1.0 atomic_criteria.CollisionTest: MIN_AREA_OF_COLLISION
COLLISION_MIN_AREA_M: float = 3.0
"""A contact this close (or closer) to a registered collision location is ignored."""

COLLISION_MAX_AREA_M: float = 5.0  # LB1.0 CollisionTest: MAX_AREA_OF_COLLISION
"""A registered collision location is forgotten once the ego is farther than this."""

COLLISION_MAX_ID_TIME_S: float = 5.0  # LB1.0 CollisionTest: MAX_ID_TIME
"""The id of the last collided actor is remembered for this many simulated seconds."""

# LB1.0 atomic_criteria.OutsideRouteLanesTest: WINDOWS_SIZE
OUTSIDE_LANES_WINDOW: int = 3
"""Dense waypoints ahead of the current one checked by the off-road progress test."""

STOP_SPEED_MPS: float = 0.1  # LB1.0 atomic_criteria.RunningStopTest: SPEED_THRESHOLD
"""Speed below which the ego counts as having stopped at a stop sign."""

STATUS_COMPLETED: str = "Completed"
"""Status of a route that reached its end."""

STATUS_FAILED: str = "Failed"
"""Status prefix of a route that did not reach its end."""

STATUS_DEVIATED: str = "Failed - Agent deviated from the route"
"""Status of a route ended by the route deviation test."""

STATUS_BLOCKED: str = "Failed - Agent got blocked"
"""Status of a route ended by the blocked test."""

STATUS_TIMED_OUT: str = "Failed - Agent timed out"
"""Status of a route ended by the route timeout."""


class InfractionKind(enum.StrEnum):
    """Record keys of the ``infractions`` dict of a Leaderboard 1.0 route record.

    The order follows ``statistics_manager.RouteRecord.infractions``.
    """

    COLLISIONS_LAYOUT = "collisions_layout"
    COLLISIONS_PEDESTRIAN = "collisions_pedestrian"
    COLLISIONS_VEHICLE = "collisions_vehicle"
    RED_LIGHT = "red_light"
    STOP_INFRACTION = "stop_infraction"
    OUTSIDE_ROUTE_LANES = "outside_route_lanes"
    ROUTE_DEV = "route_dev"
    ROUTE_TIMEOUT = "route_timeout"
    VEHICLE_BLOCKED = "vehicle_blocked"


# LB1.0 statistics_manager: PENALTY_COLLISION_PEDESTRIAN, PENALTY_COLLISION_VEHICLE,
# PENALTY_COLLISION_STATIC, PENALTY_TRAFFIC_LIGHT, PENALTY_STOP
PENALTY: dict[InfractionKind, float] = {
    InfractionKind.COLLISIONS_PEDESTRIAN: 0.50,
    InfractionKind.COLLISIONS_VEHICLE: 0.60,
    InfractionKind.COLLISIONS_LAYOUT: 0.65,
    InfractionKind.RED_LIGHT: 0.70,
    InfractionKind.STOP_INFRACTION: 0.80,
}
"""Fixed multiplicative penalty per accepted event. The off-road factor depends on the
driven share and is computed at route end; deviation, blocked and timeout end the
route without a factor."""

PENALIZED_KINDS: frozenset[InfractionKind] = frozenset(
    [*PENALTY, InfractionKind.OUTSIDE_ROUTE_LANES]
)
"""Kinds whose events multiply the penalty (and count as infractions per km)."""

OtherKind = Literal["pedestrian", "vehicle", "static"]
"""Class of the other party of a contact; bicycles are reported as ``"vehicle"``."""

Contact = tuple[int | None, OtherKind, str]
"""One contact reported by the caller: ``(other_id, other_kind, other_label)``.

``other_id`` is ``None`` for map geometry only (buildings, walls: id 0 in CARLA);
props and other static actors carry their actor id. ``other_label`` is a CARLA-like
type id (``vehicle.car``, ``walker.pedestrian``, ``static.prop`` ...)."""

_COLLISION_KIND: dict[str, InfractionKind] = {
    "pedestrian": InfractionKind.COLLISIONS_PEDESTRIAN,
    "vehicle": InfractionKind.COLLISIONS_VEHICLE,
    "static": InfractionKind.COLLISIONS_LAYOUT,
}
"""Map from contact class to the record key it is filed under."""

CHECKPOINT_LABELS: tuple[str, ...] = (
    "Avg. driving score",
    "Avg. route completion",
    "Avg. infraction penalty",
    "Collisions with pedestrians",
    "Collisions with vehicles",
    "Collisions with layout",
    "Red lights infractions",
    "Stop sign infractions",
    "Off-road infractions",
    "Route deviations",
    "Route timeouts",
    "Agent blocked",
)
"""``labels`` of a Leaderboard 1.0 checkpoint; the scores, then
:data:`CHECKPOINT_VALUE_KEYS`."""

CHECKPOINT_VALUE_KEYS: tuple[InfractionKind, ...] = (
    InfractionKind.COLLISIONS_PEDESTRIAN,
    InfractionKind.COLLISIONS_VEHICLE,
    InfractionKind.COLLISIONS_LAYOUT,
    InfractionKind.RED_LIGHT,
    InfractionKind.STOP_INFRACTION,
    InfractionKind.OUTSIDE_ROUTE_LANES,
    InfractionKind.ROUTE_DEV,
    InfractionKind.ROUTE_TIMEOUT,
    InfractionKind.VEHICLE_BLOCKED,
)
"""Order of the per-km values after the three scores in a checkpoint's ``values``."""


# --------------------------------------------------------------------------------------
# Dense route
# --------------------------------------------------------------------------------------

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class DenseRoute:
    """A route polyline resampled so that consecutive points are at most a hop apart.

    The Leaderboard criteria walk along such a dense route (1 m hops) to measure
    progress; keeping it as one immutable object lets every monitor share it.

    Attributes:
        points: ``(M, 2)`` waypoint positions in metres, ``M >= 2``.
        forward: ``(M, 2)`` unit vectors towards the next waypoint; the last row
            repeats the previous one.
        accum_m: ``(M,)`` distance along the route from the first waypoint.
        length_m: total route length, ``accum_m[-1]``.
    """

    points: FloatArray
    forward: FloatArray
    accum_m: FloatArray
    length_m: float

    def __post_init__(self) -> None:
        # Own read-only float64 copies so the route cannot change under the monitors.
        for name in ("points", "forward", "accum_m"):
            array = np.array(getattr(self, name), dtype=np.float64)
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        object.__setattr__(self, "length_m", float(self.length_m))
        m = self.points.shape[0] if self.points.ndim == 2 else 0
        if m < 2 or self.points.shape != (m, 2):
            raise ValueError("points must have shape (M, 2) with M >= 2")
        if self.forward.shape != (m, 2) or self.accum_m.shape != (m,):
            raise ValueError("forward must be (M, 2) and accum_m (M,)")

    @property
    def num_points(self) -> int:
        """Number of dense waypoints ``M``."""
        return int(self.points.shape[0])

    @classmethod
    def from_polyline(
        cls, points: npt.ArrayLike, hop_m: float = DEFAULT_HOP_M
    ) -> DenseRoute:
        """Densify a polyline so that consecutive points are at most ``hop_m`` apart.

        Original vertices are kept; each segment is split into equal pieces.
        Consecutive duplicate vertices are dropped first.

        Raises:
            ValueError: if the input is not ``(N, 2)`` finite numbers, ``hop_m`` is not
                a positive finite number, or fewer than two distinct points remain
                (a single point or a zero-length route).
        """
        if not (math.isfinite(hop_m) and hop_m > 0.0):
            raise ValueError(f"hop_m must be positive and finite, got {hop_m!r}")
        raw = np.asarray(points, dtype=np.float64)
        if raw.ndim != 2 or raw.shape[1] != 2:
            raise ValueError(f"points must have shape (N, 2), got {raw.shape}")
        if not np.all(np.isfinite(raw)):
            raise ValueError("points must be finite")
        if raw.shape[0] == 0:
            raise ValueError("route needs at least two distinct points, got none")
        step_len = np.hypot(*np.diff(raw, axis=0).T)
        keep = np.concatenate(([True], step_len > _DUPLICATE_EPS_M))
        verts = raw[keep]
        if verts.shape[0] < 2 or step_len.sum() < MIN_ROUTE_LENGTH_M:
            raise ValueError(
                "route needs at least two distinct points (single point or "
                "zero-length polyline given)"
            )
        pieces: list[FloatArray] = []
        for start, end in itertools.pairwise(verts):
            seg_len = float(np.hypot(*(end - start)))
            n_pieces = max(1, math.ceil(seg_len / hop_m))
            frac = np.arange(n_pieces, dtype=np.float64)[:, None] / n_pieces
            pieces.append(start + frac * (end - start))
        pieces.append(verts[-1:])
        dense = np.ascontiguousarray(np.concatenate(pieces, axis=0))
        steps = np.diff(dense, axis=0)
        step_len = np.hypot(steps[:, 0], steps[:, 1])
        forward = np.empty_like(dense)
        forward[:-1] = steps / step_len[:, None]
        forward[-1] = forward[-2]
        accum = np.concatenate(([0.0], np.cumsum(step_len)))
        return cls(
            points=dense, forward=forward, accum_m=accum, length_m=float(accum[-1])
        )


def route_timeout_s(length_m: float) -> float:
    """Simulated-time budget of a route of dense length ``length_m``.

    ``int(0.8 s/m * L + 5 s)``, truncated to whole seconds like the Leaderboard
    (LB1.0 route_scenario ``_estimate_route_timeout``).
    """
    return float(int(TIMEOUT_S_PER_M * float(length_m) + TIMEOUT_INITIAL_S))


# --------------------------------------------------------------------------------------
# Monitors
# --------------------------------------------------------------------------------------


class _RouteWalker:
    """Shared plain-Python copies of a dense route for fast per-tick loops."""

    def __init__(self, route: DenseRoute) -> None:
        self.route = route
        self._pts: list[list[float]] = route.points.tolist()
        self._fwd: list[list[float]] = route.forward.tolist()
        self._accum: list[float] = route.accum_m.tolist()
        self._m = len(self._pts)

    def _passed(self, index: int, x_m: float, y_m: float) -> bool:
        """Whether the ego is past waypoint ``index`` along its forward direction."""
        px, py = self._pts[index]
        fx, fy = self._fwd[index]
        return (x_m - px) * fx + (y_m - py) * fy > 0.0


class RouteCompletionMonitor(_RouteWalker):
    """Route completion in percent, and whether the route end was reached.

    LB1.0 atomic_criteria.RouteCompletionTest: the current dense index moves to any
    waypoint of the window ``idx .. idx+2`` that the ego has passed (positive dot
    product with that waypoint's forward vector); RC is the share of route length up
    to that index. The route is complete when RC exceeds 99 % and the ego is within
    10 m of the last waypoint, which sets RC to 100.
    """

    def __init__(self, route: DenseRoute) -> None:
        super().__init__(route)
        self.index: int = 0
        """Current dense waypoint index."""
        self.completion_pct: float = 0.0
        """Route completion in percent."""
        self.completed: bool = False
        """Whether the route end was reached."""

    def update(self, x_m: float, y_m: float) -> bool:
        """Advance with the ego position; return whether the route is completed."""
        if self.completed:
            return True
        start = self.index
        for i in range(start, min(start + COMPLETION_WINDOW + 1, self._m)):
            if self._passed(i, x_m, y_m):
                self.index = i
                self.completion_pct = 100.0 * self._accum[i] / self._accum[-1]
        end_x, end_y = self._pts[-1]
        if (
            self.completion_pct > COMPLETION_PCT_THRESHOLD
            and math.hypot(x_m - end_x, y_m - end_y) < COMPLETION_DISTANCE_M
        ):
            self.completed = True
            self.completion_pct = 100.0
        return self.completed


class RouteDeviationMonitor(_RouteWalker):
    """Detects that the ego left the route (LB1.0 atomic_criteria.InRouteTest).

    Each tick the closest dense waypoint in ``idx .. idx+5`` is found (ties go to the
    later waypoint). At 30 m or more from it the ego has deviated. Otherwise, when the
    closest index moves, the route distance between old and new index is added to an
    out-of-route total unless the ego is within 15 m ("safe route"); a total above
    30 % of the route length is a deviation as well.
    """

    def __init__(self, route: DenseRoute) -> None:
        super().__init__(route)
        self.index: int = 0
        """Current closest dense waypoint index (independent of route completion)."""
        self.out_of_route_m: float = 0.0
        """Route distance progressed while outside the safe corridor."""
        self.in_safe_route: bool = True
        """Whether the last on-route tick was within the safe distance."""
        self.distance_m: float = 0.0
        """Distance to the closest waypoint at the last tick."""
        self.deviated: bool = False
        """Whether a deviation has been detected (sticky)."""

    def update(self, x_m: float, y_m: float) -> bool:
        """Advance with the ego position; return whether the ego has deviated."""
        if self.deviated:
            return True
        best_i = self.index
        best_d = math.inf
        for i in range(self.index, min(self.index + DEVIATION_WINDOW + 1, self._m)):
            px, py = self._pts[i]
            d = math.hypot(x_m - px, y_m - py)
            if d <= best_d:
                best_i, best_d = i, d
        self.distance_m = best_d
        deviated = True
        if best_d < DEVIATION_MAX_DISTANCE_M:
            deviated = False
            self.in_safe_route = best_d < DEVIATION_SAFE_DISTANCE_M
        if best_i != self.index:
            if not self.in_safe_route:
                self.out_of_route_m += self._accum[best_i] - self._accum[self.index]
                out_pct = 100.0 * self.out_of_route_m / self._accum[-1]
                if out_pct > DEVIATION_MAX_ROUTE_PCT:
                    deviated = True
            self.index = best_i
        self.deviated = deviated
        return deviated


class BlockedMonitor:
    """Detects an agent standing still for too long.

    LB1.0 atomic_criteria.ActorSpeedAboveThresholdTest with 0.1 m/s and 180 s: the
    time of the last tick at or above the speed threshold is kept (the first tick sets
    it whatever the speed; a stored time of exactly 0.0 counts as unset, as there);
    a tick below the threshold more than 180 s after it means the agent is blocked.
    """

    def __init__(
        self,
        speed_threshold_mps: float = BLOCKED_SPEED_MPS,
        max_time_s: float = BLOCKED_TIME_S,
    ) -> None:
        self.speed_threshold_mps = speed_threshold_mps
        """Speeds below this count as standing still."""
        self.max_time_s = max_time_s
        """Longest tolerated stand-still, simulated seconds."""
        self.last_valid_time_s: float | None = None
        """Time of the last tick that moved fast enough (or of the first tick)."""
        self.blocked: bool = False
        """Whether the agent got blocked (sticky)."""

    def update(self, sim_time_s: float, speed_mps: float) -> bool:
        """Feed one tick; return whether the agent is blocked."""
        if self.blocked:
            return True
        # LB1.0 tests the stored time for truth, so a time of 0.0 counts as unset
        if speed_mps < self.speed_threshold_mps and self.last_valid_time_s:
            if sim_time_s - self.last_valid_time_s > self.max_time_s:
                self.blocked = True
        else:
            self.last_valid_time_s = sim_time_s
        return self.blocked


class CollisionFilter:
    """Turns raw contacts into accepted collision events (LB1.0 CollisionTest).

    The caller reports every contact on every tick it lasts, as CARLA's collision
    sensor does. A contact is ignored when it is with the same actor as the remembered
    last id, or when the ego is within 3 m of a registered collision location. An
    accepted contact registers the ego location and the time and, unless it is map
    geometry (id ``None`` here, id 0 in CARLA), becomes the last id: props and parked
    cars are actors with ids, so only buildings and walls are deduplicated by place
    alone. Each tick, before the contacts are judged, locations farther than 5 m from
    the ego are forgotten and the last id is dropped when more than 5 s have passed
    since the last accepted collision (of any kind, as in the Leaderboard).
    """

    def __init__(self) -> None:
        self.registered_xy: list[tuple[float, float]] = []
        """Ego locations of accepted collisions still within the forget radius."""
        self.last_id: int | None = None
        """Actor id of the last accepted non-static collision, while remembered."""
        self.last_time_s: float | None = None
        """Time of the last accepted collision of any kind."""

    def update(
        self, sim_time_s: float, x_m: float, y_m: float, contacts: Iterable[Contact]
    ) -> list[Contact]:
        """Feed one tick's contacts; return the accepted ones in order.

        Raises:
            ValueError: for an ``other_kind`` other than pedestrian/vehicle/static.
        """
        self.registered_xy = [
            (cx, cy)
            for cx, cy in self.registered_xy
            if math.hypot(x_m - cx, y_m - cy) <= COLLISION_MAX_AREA_M
        ]
        if (
            self.last_id is not None
            and self.last_time_s is not None
            and sim_time_s - self.last_time_s > COLLISION_MAX_ID_TIME_S
        ):
            self.last_id = None
        accepted: list[Contact] = []
        for other_id, other_kind, other_label in contacts:
            if other_kind not in _COLLISION_KIND:
                raise ValueError(f"unknown collision kind {other_kind!r}")
            if other_id is not None and other_id == self.last_id:
                continue
            if any(
                math.hypot(x_m - cx, y_m - cy) <= COLLISION_MIN_AREA_M
                for cx, cy in self.registered_xy
            ):
                continue
            self.registered_xy.append((x_m, y_m))
            self.last_time_s = sim_time_s
            if other_id is not None:
                self.last_id = other_id
            accepted.append((other_id, other_kind, other_label))
        return accepted


class OutsideLanesMonitor(_RouteWalker):
    """Share of driven route distance spent off the driving lanes or in a wrong lane.

    LB1.0 atomic_criteria.OutsideRouteLanesTest: each tick, for the waypoints
    ``idx+1 .. idx+3`` the ego has passed, the route distance from the current index
    is added to the total and, when this tick is flagged, to the wrong distance; the
    index then moves there. At route end one event with
    ``pct = 100 * wrong / total`` yields the factor ``1 - pct/100``.
    """

    def __init__(self, route: DenseRoute) -> None:
        super().__init__(route)
        self.index: int = 0
        """Current dense waypoint index (independent of the other monitors)."""
        self.total_m: float = 0.0
        """Route distance progressed."""
        self.wrong_m: float = 0.0
        """Route distance progressed while flagged."""

    def update(self, x_m: float, y_m: float, flagged: bool) -> None:
        """Feed one tick; ``flagged`` = outside driving lanes or in a wrong lane."""
        start = self.index
        for i in range(start + 1, min(start + OUTSIDE_LANES_WINDOW + 1, self._m)):
            if self._passed(i, x_m, y_m):
                step_m = self._accum[i] - self._accum[self.index]
                self.total_m += step_m
                if flagged:
                    self.wrong_m += step_m
                self.index = i

    @property
    def percentage(self) -> float:
        """Flagged share of the progressed distance in percent (0 if none)."""
        if self.wrong_m <= 0.0 or self.total_m <= 0.0:
            return 0.0
        return 100.0 * self.wrong_m / self.total_m

    @property
    def factor(self) -> float:
        """Penalty factor ``1 - pct/100`` (1.0 when nothing was flagged)."""
        return 1.0 - self.percentage / 100.0


class RedLightMonitor:
    """Counts red-light runs once per light (LB1.0 atomic_criteria.RunningRedLightTest).

    The caller reports the id of a red light whose stop line the ego tail crossed
    this tick (see :func:`tail_crosses_stop_line`). The id of the last counted light is
    kept and the same id is not counted again until another light has been counted.
    """

    def __init__(self) -> None:
        self.last_light_id: str | None = None
        """Id of the last counted light."""
        self.count: int = 0
        """Number of counted red-light runs."""

    def update(self, light_id: str | None) -> bool:
        """Feed one tick; return whether a red-light run is counted now."""
        if light_id is None or light_id == self.last_light_id:
            return False
        self.last_light_id = light_id
        self.count += 1
        return True


def tail_crosses_stop_line(
    x_m: float,
    y_m: float,
    yaw_rad: float,
    prev_x_m: float,
    prev_y_m: float,
    prev_yaw_rad: float,
    half_length_m: float,
    line_a: tuple[float, float],
    line_b: tuple[float, float],
) -> bool:
    """Whether the ego tail crossed the stop line segment this tick, driving forward.

    The tail point is ``half_length_m`` behind the centre along the heading, taken at
    the previous and the current pose. Distances to the infinite line through
    ``line_a``/``line_b`` are signed along the line normal that points the way the ego
    currently heads, so "behind the line" and "past the line" follow the direction of
    travel and the line orientation does not matter. The tail crosses when it was
    strictly behind the line at the previous pose, is on or past it now, and the point
    where it met the line lies on the segment (end points included). Reversing over a
    line, or a heading parallel to it, never counts; a tail resting exactly on the line
    is counted only on the tick that brought it there.
    """
    ax, ay = float(line_a[0]), float(line_a[1])
    ex, ey = float(line_b[0]) - ax, float(line_b[1]) - ay
    seg_len2 = ex * ex + ey * ey
    if seg_len2 == 0.0:
        return False
    hx, hy = math.cos(yaw_rad), math.sin(yaw_rad)
    # Normal of the line, flipped to point along the heading.
    nx, ny = -ey, ex
    facing = nx * hx + ny * hy
    if facing == 0.0:
        return False
    if facing < 0.0:
        nx, ny = -nx, -ny
    p0x = prev_x_m - half_length_m * math.cos(prev_yaw_rad)
    p0y = prev_y_m - half_length_m * math.sin(prev_yaw_rad)
    p1x = x_m - half_length_m * hx
    p1y = y_m - half_length_m * hy
    s0 = nx * (p0x - ax) + ny * (p0y - ay)
    s1 = nx * (p1x - ax) + ny * (p1y - ay)
    if not (s0 < 0.0 <= s1):
        return False
    frac = s0 / (s0 - s1)  # where along the tail's motion it met the line, in (0, 1]
    hit_x = p0x + frac * (p1x - p0x)
    hit_y = p0y + frac * (p1y - p0y)
    along = ((hit_x - ax) * ex + (hit_y - ay) * ey) / seg_len2
    return 0.0 <= along <= 1.0


class StopSignMonitor:
    """Detects stop signs run without stopping (LB1.0 atomic_criteria.RunningStopTest).

    The caller reports, each tick, the stop sign that affects the ego (the one
    ``RunningStopTest._scan_for_stop_sign`` would find: within 50 m, driving along the
    lane, the ego location or one of 20 look-ahead points inside its trigger box),
    whether the ego location is inside that trigger box, and the speed. The tick order
    is the Leaderboard's:

    * with no target, the tick only picks up the affecting stop as the target; it
      checks neither speed nor trigger box;
    * with a target, the tick first notes a speed below 0.1 m/s as "stopped" and the
      ego inside the trigger box as "affected", and then, if the target no longer
      affects the ego (another stop or none is reported), judges it: affected and never
      stopped is an infraction. The state is cleared, and the next tick scans again.

    So the tick on which the ego leaves the stop's influence still counts its speed,
    and the tick on which a stop becomes the target does not. A stop still targeted at
    route end is not judged.
    """

    def __init__(self, speed_threshold_mps: float = STOP_SPEED_MPS) -> None:
        self.speed_threshold_mps = speed_threshold_mps
        """Speeds below this count as a stop."""
        self.target_id: str | None = None
        """Stop currently affecting the ego."""
        self.stop_completed: bool = False
        """Whether the ego stopped while the current target was active."""
        self.affected: bool = False
        """Whether the ego entered the current target's trigger area."""

    def update(
        self, targeted_stop_id: str | None, in_trigger_box: bool, speed_mps: float
    ) -> str | None:
        """Feed one tick; return the id of a stop that was just run, else ``None``."""
        if self.target_id is None:
            self.target_id = targeted_stop_id
            return None
        if not self.stop_completed and speed_mps < self.speed_threshold_mps:
            self.stop_completed = True
        if not self.affected and in_trigger_box:
            self.affected = True
        if targeted_stop_id == self.target_id:
            return None
        run_id = self.target_id if self.affected and not self.stop_completed else None
        self.target_id = None
        self.stop_completed = False
        self.affected = False
        return run_id


# --------------------------------------------------------------------------------------
# Route scorer
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Infraction:
    """One recorded event of a route, filed under ``kind`` in the route record."""

    kind: InfractionKind
    sim_time_s: float
    x_m: float
    y_m: float
    message: str


@dataclass
class TickSample:
    """Everything the scorer needs from one simulation tick.

    Attributes:
        sim_time_s: simulated time of the tick.
        x_m, y_m, yaw_rad: ego pose of the tick.
        speed_mps: ego speed magnitude.
        outside_driving_lanes: ego is outside any driving lane this tick.
        wrong_lane: ego is in a lane against its direction this tick.
        collisions: contacts reported this tick as ``(other_id, kind, label)``.
        red_light_crossed: id of a red light whose stop line the ego tail crossed.
        targeted_stop_id: stop sign currently affecting the ego.
        in_stop_trigger: ego inside the trigger area of ``targeted_stop_id``.
    """

    sim_time_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    outside_driving_lanes: bool = False
    wrong_lane: bool = False
    collisions: list[Contact] = field(default_factory=list)
    red_light_crossed: str | None = None
    targeted_stop_id: str | None = None
    in_stop_trigger: bool = False


def _at(x_m: float, y_m: float) -> str:
    """Where an event happened, as the Leaderboard 1.0 event messages put it."""
    return f"at (x={round(x_m, 3)}, y={round(y_m, 3)}, z=0.0)"


def _failure_status(failure: str | None) -> str:
    """Status for a route stopped from outside, e.g. ``"Failed - Simulation crashed"``.

    ``failure`` may be a full status (starting with ``"Failed"``) or just the reason.
    """
    if not failure:
        return STATUS_FAILED
    if failure.startswith(STATUS_FAILED):
        return failure
    return f"{STATUS_FAILED} - {failure}"


class RouteScorer:
    """Scores one route like Leaderboard 1.0 and produces its route record.

    Feed one :class:`TickSample` per tick to :meth:`update` until it returns a status,
    then call :meth:`finish`. The route ends on completion, deviation, blocking or
    timeout, or when :meth:`finish` is called first. If several failures trigger on the
    same tick all are recorded and the status follows the Leaderboard's overwrite
    order (blocked over deviation over timeout); completion beats all of them.
    """

    def __init__(self, route_id: str, index: int, route: DenseRoute) -> None:
        self.route_id = route_id
        """Route identifier copied into the record."""
        self.index = index
        """Position of the route in the evaluation, copied into the record."""
        self.route = route
        """Dense route being scored."""
        self.timeout_s: float = route_timeout_s(route.length_m)
        """Simulated-time budget, counted from the first tick."""
        self.infractions: list[Infraction] = []
        """All recorded events, penalised or not, in order."""
        self.penalty: float = 1.0
        """Product of the factors of all penalised events so far."""
        self.status: str | None = None
        """``None`` while running, then the final status."""
        self._completion = RouteCompletionMonitor(route)
        self._deviation = RouteDeviationMonitor(route)
        self._blocked = BlockedMonitor()
        self._collisions = CollisionFilter()
        self._outside = OutsideLanesMonitor(route)
        self._red_light = RedLightMonitor()
        self._stop = StopSignMonitor()
        self._start_time_s: float | None = None
        self._last_time_s: float | None = None
        self._last_xy: tuple[float, float] = (
            float(route.points[0, 0]),
            float(route.points[0, 1]),
        )
        self._outside_lanes_recorded = False

    @property
    def progress_m(self) -> float:
        """Distance along the dense route that route completion has reached."""
        return float(self.route.accum_m[self._completion.index])

    @property
    def completion_pct(self) -> float:
        """Route completion in percent."""
        return self._completion.completion_pct

    @property
    def completed(self) -> bool:
        """Whether the route end was reached."""
        return self._completion.completed

    @property
    def ended(self) -> bool:
        """Whether the route has ended (further updates are ignored)."""
        return self.status is not None

    @property
    def duration_game_s(self) -> float:
        """Simulated seconds from the first tick to the last scored tick."""
        if self._start_time_s is None or self._last_time_s is None:
            return 0.0
        return self._last_time_s - self._start_time_s

    def _record(
        self, kind: InfractionKind, t: float, x: float, y: float, message: str
    ) -> None:
        self.infractions.append(Infraction(kind, t, x, y, message))
        factor = PENALTY.get(kind)
        if factor is not None:
            self.penalty *= factor

    def update(self, sample: TickSample) -> str | None:
        """Score one tick.

        Returns:
            ``None`` while the route runs, else the final status (``"Completed"`` or a
            ``"Failed - ..."`` status). Once ended, samples are ignored and the final
            status is returned again.
        """
        if self.status is not None:
            return self.status
        t = float(sample.sim_time_s)
        x, y = float(sample.x_m), float(sample.y_m)
        if self._start_time_s is None:
            self._start_time_s = t
        self._last_time_s = t
        self._last_xy = (x, y)
        where = _at(x, y)

        for other_id, other_kind, label in self._collisions.update(
            t, x, y, sample.collisions
        ):
            # LB1.0 CollisionTest message; map geometry is id 0 there
            self._record(
                _COLLISION_KIND[other_kind],
                t,
                x,
                y,
                f"Agent collided against object with type={label} and "
                f"id={0 if other_id is None else other_id} {where}",
            )
        if self._red_light.update(sample.red_light_crossed):
            self._record(
                InfractionKind.RED_LIGHT,
                t,
                x,
                y,
                f"Agent ran a red light {sample.red_light_crossed} {where}",
            )
        run_stop = self._stop.update(
            sample.targeted_stop_id, bool(sample.in_stop_trigger), sample.speed_mps
        )
        if run_stop is not None:
            self._record(
                InfractionKind.STOP_INFRACTION,
                t,
                x,
                y,
                f"Agent ran a stop with id={run_stop} {where}",
            )
        self._outside.update(
            x, y, bool(sample.outside_driving_lanes or sample.wrong_lane)
        )

        if self._completion.update(x, y):
            self.status = STATUS_COMPLETED
            return self.status

        # LB1.0 statistics_manager.compute_route_statistics sets the failure of the
        # timeout first, then walks the criteria in route_scenario order (InRouteTest
        # before AgentBlockedTest): when failures coincide the last one set stands.
        deviated = self._deviation.update(x, y)
        blocked = self._blocked.update(t, sample.speed_mps)
        # LB1.0 TimeOut (SimulationTimeCondition "greaterThan"): elapsed > budget
        timed_out = t - self._start_time_s > self.timeout_s
        failure: str | None = None
        if timed_out:
            self._record(InfractionKind.ROUTE_TIMEOUT, t, x, y, "Route timeout.")
            failure = STATUS_TIMED_OUT
        if deviated:
            self._record(
                InfractionKind.ROUTE_DEV,
                t,
                x,
                y,
                f"Agent deviated from the route {where}",
            )
            failure = STATUS_DEVIATED
        if blocked:
            self._record(
                InfractionKind.VEHICLE_BLOCKED, t, x, y, f"Agent got blocked {where}"
            )
            failure = STATUS_BLOCKED
        self.status = failure
        return failure

    def finish(
        self,
        *,
        duration_system_s: float,
        failure: str | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """End the route (if still running) and return its Leaderboard 1.0 record.

        A running route gets ``"Completed"`` if its end was reached, else ``"Failed"``
        or the failure given (a full ``"Failed - ..."`` status or just the reason).
        The off-road event, if any progress was flagged, is added here, once. Calling
        again returns an up-to-date record without adding anything.

        Args:
            duration_system_s: wall-clock seconds the route took.
            failure: reason a still-running route is being stopped.
            extra: additional entries merged into ``record["lead"]``.
        """
        if self.status is None:
            self.status = (
                STATUS_COMPLETED if self.completed else _failure_status(failure)
            )
        if not self._outside_lanes_recorded and self._outside.wrong_m > 0.0:
            self._outside_lanes_recorded = True
            pct = self._outside.percentage
            t = self._last_time_s if self._last_time_s is not None else 0.0
            x, y = self._last_xy
            # LB1.0 OutsideRouteLanesTest.terminate message
            self.infractions.append(
                Infraction(
                    InfractionKind.OUTSIDE_ROUTE_LANES,
                    t,
                    x,
                    y,
                    "Agent went outside its route lanes for about "
                    f"{round(self._outside.wrong_m, 3)} meters "
                    f"({round(pct, 2)}% of the completed route)",
                )
            )
            self.penalty *= self._outside.factor

        rc = float(self.completion_pct)
        penalty = float(self.penalty)
        length_m = float(self.route.length_m)
        driven_km = rc / 100.0 * length_m / 1000.0
        count = sum(1 for inf in self.infractions if inf.kind in PENALIZED_KINDS)
        lead: dict[str, Any] = {
            "traversal_time_s": float(self.duration_game_s),
            "driven_km": driven_km,
            "infraction_count": count,
            "infractions_per_km": count / driven_km if driven_km > 0.0 else None,
            "outside_route_lanes_pct": float(self._outside.percentage),
            "events": [
                {
                    "kind": str(inf.kind),
                    "sim_time_s": round(inf.sim_time_s, 2),
                    "x_m": round(inf.x_m, 2),
                    "y_m": round(inf.y_m, 2),
                }
                for inf in self.infractions
            ],
        }
        if extra:
            lead.update(extra)
        return {
            "index": int(self.index),
            "route_id": str(self.route_id),
            "status": self.status,
            "infractions": {
                str(kind): [inf.message for inf in self.infractions if inf.kind == kind]
                for kind in InfractionKind
            },
            "scores": {
                "score_route": rc,
                "score_penalty": penalty,
                "score_composed": max(rc * penalty, 0.0),
            },
            "meta": {
                "route_length": length_m,
                "duration_game": float(self.duration_game_s),
                "duration_system": float(duration_system_s),
            },
            "lead": lead,
        }


# --------------------------------------------------------------------------------------
# Aggregation
# --------------------------------------------------------------------------------------


class EntryStatus(enum.StrEnum):
    """``entry_status`` of a results file, as the Leaderboard 1.0 evaluator writes it.

    ``leaderboard_evaluator`` writes ``Started`` while routes run, ``Rejected`` for an
    invalid sensor set and ``Crashed`` when the simulation failed (and stops there);
    ``statistics_manager.save_global_record`` writes the three ``Finished`` values.
    """

    STARTED = "Started"
    FINISHED = "Finished"
    FINISHED_MISSING_DATA = "Finished with missing data"
    FINISHED_AGENT_ERRORS = "Finished with agent errors"
    REJECTED = "Rejected"
    CRASHED = "Crashed"


SENSOR_ICONS: frozenset[str] = frozenset(
    {
        "carla_camera",
        "carla_lidar",
        "carla_radar",
        "carla_gnss",
        "carla_imu",
        "carla_opendrive_map",
        "carla_speedometer",
    }
)
"""Names the Leaderboard 1.0 tools accept in a results file's ``sensors`` list
(``leaderboard_evaluator.sensors_to_icons``; ``generate_evalai_stdout`` fails on any
other)."""

STD_UNDEFINED: str = "NaN"
"""What Leaderboard 1.0 writes as the standard deviation of a one-route evaluation."""

CRASH_MARK: str = "Simulation crashed"
"""Part of a route status that says the simulation, not the agent, failed."""

_SCORE_KEYS = ("score_route", "score_penalty", "score_composed")


def scores_std_dev(
    records: Sequence[Mapping[str, Any]], total_routes: int
) -> dict[str, float | str]:
    """Standard deviation of the three scores, the Leaderboard 1.0 way.

    LB1.0 statistics_manager.compute_global_statistics: the squared deviations from
    the mean (taken over ``total_routes``) are summed over the records that exist and
    divided by ``total_routes - 1``; a one-route evaluation gets the string ``"NaN"``.
    With no record at all every value stays 0.
    """
    if not records:
        return {key: 0.0 for key in _SCORE_KEYS}
    if total_routes == 1:
        return {key: STD_UNDEFINED for key in _SCORE_KEYS}
    out: dict[str, float | str] = {}
    for key in _SCORE_KEYS:
        values = [float(rec["scores"][key]) for rec in records]
        mean = math.fsum(values) / total_routes
        squares = math.fsum((v - mean) ** 2 for v in values)
        out[key] = math.sqrt(squares / (total_routes - 1))
    return out


def global_record(
    records: Sequence[Mapping[str, Any]], total_routes: int | None = None
) -> dict[str, Any]:
    """Aggregate route records into the Leaderboard 1.0 global record.

    As LB1.0 statistics_manager.compute_global_statistics: scores are sums over the
    records that exist divided by ``total_routes`` (default: the records given), so
    a route without a record counts as zero in the means; standard deviations follow
    :func:`scores_std_dev`; ``meta`` sums ``total_length``, ``duration_game`` and
    ``duration_system`` and lists ``exceptions`` (route id, index, status of every
    record that is not ``"Completed"``) when there are any; the status is
    ``"Failed"`` when such a record exists. ``infractions`` holds the Leaderboard
    per-km rates, which sum each route's own rate over routes with RC > 0 (a known
    flaw: it grows with the number of routes); ``lead["infractions_per_km"]`` holds
    the corrected rate, total count over total driven km (``None`` when nothing was
    driven).

    Raises:
        ValueError: if ``total_routes`` is below 1 or below ``len(records)``.
    """
    n = len(records) if total_routes is None else int(total_routes)
    if n < 1 or n < len(records):
        raise ValueError(
            f"total_routes must be >= max(1, len(records)), got {total_routes!r}"
        )
    scores = {
        key: math.fsum(float(rec["scores"][key]) for rec in records) / n
        for key in _SCORE_KEYS
    }
    lb_rates = {str(kind): 0.0 for kind in InfractionKind}
    counts = {str(kind): 0 for kind in InfractionKind}
    total_km = 0.0
    for rec in records:
        km = (
            float(rec["scores"]["score_route"])
            / 100.0
            * float(rec["meta"]["route_length"])
            / 1000.0
        )
        total_km += km
        for kind in InfractionKind:
            num = len(rec["infractions"].get(str(kind), []))
            counts[str(kind)] += num
            if km > 0.0:
                lb_rates[str(kind)] += num / km
    total_count = sum(counts[str(kind)] for kind in PENALIZED_KINDS)
    fixed_rates = {
        key: (num / total_km if total_km > 0.0 else None) for key, num in counts.items()
    }
    meta: dict[str, Any] = {
        "total_length": math.fsum(float(r["meta"]["route_length"]) for r in records),
        "duration_game": math.fsum(float(r["meta"]["duration_game"]) for r in records),
        "duration_system": math.fsum(
            float(r["meta"]["duration_system"]) for r in records
        ),
    }
    exceptions = [
        [rec["route_id"], rec["index"], rec["status"]]
        for rec in records
        if rec["status"] != STATUS_COMPLETED
    ]
    if exceptions:
        meta["exceptions"] = exceptions
    return {
        "index": -1,
        "route_id": -1,
        "status": STATUS_FAILED if exceptions else STATUS_COMPLETED,
        "infractions": lb_rates,
        "scores": scores,
        "scores_std_dev": scores_std_dev(records, n),
        "meta": meta,
        "lead": {
            "infractions_per_km": fixed_rates,
            "infractions_per_km_total": (
                total_count / total_km if total_km > 0.0 else None
            ),
            "driven_km": total_km,
            "routes": n,
        },
    }


def entry_status(
    records: Sequence[Mapping[str, Any]], total_routes: int
) -> tuple[EntryStatus, bool]:
    """``(entry_status, eligible)`` of a finished evaluation.

    LB1.0 statistics_manager.save_global_record: missing records make it "Finished
    with missing data" and not eligible; otherwise a status naming the agent
    ("Failed - Agent ...") makes it "Finished with agent errors", still eligible.
    The Leaderboard evaluator stops at a simulation crash and leaves the entry
    "Crashed", not eligible; this evaluation drives the other routes on, and says
    "Crashed" all the same.
    """
    if any(CRASH_MARK in str(rec["status"]) for rec in records):
        return EntryStatus.CRASHED, False
    if len(records) != total_routes:
        return EntryStatus.FINISHED_MISSING_DATA, False
    if any("Agent" in str(rec["status"]) for rec in records):
        return EntryStatus.FINISHED_AGENT_ERRORS, True
    return EntryStatus.FINISHED, True


def checkpoint(
    records: Sequence[Mapping[str, Any]],
    total_routes: int,
    sensors: Sequence[str] = (),
) -> dict[str, Any]:
    """Build the Leaderboard 1.0 results/checkpoint file content.

    The keys are those of LB1.0 checkpoint_tools.create_default_json_msg, filled as
    statistics_manager.save_global_record and save_sensors fill them: ``values`` are
    the three mean scores followed by the Leaderboard-flavour per-km rates, each with
    three decimals, in the order of ``labels``; ``progress`` is ``[records,
    total_routes]``.

    Raises:
        ValueError: for a sensor name the Leaderboard tools do not know.
    """
    unknown = sorted(set(sensors) - SENSOR_ICONS)
    if unknown:
        raise ValueError(f"unknown Leaderboard sensor names {unknown}")
    glob = global_record(records, total_routes)
    status, eligible = entry_status(records, total_routes)
    values = [
        f"{glob['scores']['score_composed']:.3f}",
        f"{glob['scores']['score_route']:.3f}",
        f"{glob['scores']['score_penalty']:.3f}",
    ] + [f"{glob['infractions'][str(kind)]:.3f}" for kind in CHECKPOINT_VALUE_KEYS]
    return {
        "sensors": list(sensors),
        "_checkpoint": {
            "global_record": glob,
            "progress": [len(records), int(total_routes)],
            "records": [dict(rec) for rec in records],
        },
        "entry_status": str(status),
        "eligible": eligible,
        "values": values,
        "labels": list(CHECKPOINT_LABELS),
    }
