"""Messages of the world service (``services/sim``).

Conventions: world frame x east, y north, yaw counter-clockwise from +x
[rad]. The ego frame has x forward and y to the left. Arrays carry the
bulk data; their columns are named by the ``*_COLUMNS`` constants.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field

from schemas.arbiter import Mode
from schemas.base import Message, Stamped, WireEnum
from schemas.common import (
    EGO_ID,
    ActorFlag,
    ActorKind,
    NavCommand,
    SignalState,
    VehicleMode,
)
from schemas.ndarray import NDArray
from schemas.route import RouteSpec

__all__ = [
    "ACTOR_COLUMNS",
    "EGO_ID",
    "ActorFlag",
    "ActorKind",
    "AdminOp",
    "AdminReply",
    "AdminRequest",
    "ControlCommand",
    "CrosswalkData",
    "EgoTruth",
    "EventKind",
    "JunctionControl",
    "JunctionData",
    "LaneData",
    "LaneMarking",
    "MapData",
    "MapRequest",
    "NavCommand",
    "PolygonData",
    "RoadData",
    "RouteMeta",
    "RouteRecord",
    "RouteScores",
    "SensorFrame",
    "SignalGroupData",
    "SignalState",
    "SimEvent",
    "SimState",
    "SimStatus",
    "StopSignData",
    "TimeMode",
    "TurnKind",
    "VehicleMode",
    "WorldTruth",
]


ACTOR_COLUMNS: tuple[str, ...] = (
    "x_m",
    "y_m",
    "yaw_rad",
    "speed_mps",
    "length_m",
    "width_m",
)
"""Columns of ``WorldTruth.actor_states``."""


class SensorFrame(Stamped):
    """What the ego's sensors report at one tick (the fast system's input).

    ``lidar_bev`` is (channels, rows, cols) uint8: 0 obstacle hits of this
    sweep, 1 obstacle hits of an earlier sweep re-projected into the current
    ego frame (motion is visible as the difference), 2 ground intensity
    (lane paint returns strongly). Row 0 is the farthest ahead, column 0
    the farthest left; the ego sits at (``bev_ego_row_px``,
    ``bev_ego_col_px``). Camera strips are (pixels, 4) float32 of R, G, B
    in [0, 1] and depth [m], pixel 0 at the left edge.
    """

    SCHEMA = "SensorFrame"

    route_id: str = ""
    lidar_bev: NDArray("uint8", (None, None, None))
    bev_m_per_px: float = Field(gt=0.0)
    bev_ego_row_px: int = Field(ge=0)
    bev_ego_col_px: int = Field(ge=0)
    camera_front: NDArray("float32", (None, 4))
    camera_left: NDArray("float32", (None, 4))
    camera_right: NDArray("float32", (None, 4))
    camera_fov_deg: float = Field(gt=0.0, le=180.0)
    camera_yaws_deg: list[float] = Field(
        min_length=3, max_length=3, description="front, left, right mount yaw"
    )
    speed_mps: float
    gnss_x_m: float
    gnss_y_m: float
    compass_rad: float
    route_xy_m: NDArray("float32", (None, 2)) = Field(
        description="sparse route plan in the world frame"
    )
    route_commands: NDArray("uint8", (None,)) = Field(
        description="NavCommand code of each route point"
    )


class EgoTruth(Message):
    """Privileged ego state."""

    SCHEMA = "EgoTruth"

    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    steer: float = Field(ge=-1.0, le=1.0, description="applied steering")
    length_m: float = Field(gt=0.0)
    width_m: float = Field(gt=0.0)
    lane_id: int = Field(description="lane the ego is on, -1 when none")


class WorldTruth(Stamped):
    """Privileged world state for the expert, viewers and recorders only."""

    SCHEMA = "WorldTruth"

    route_id: str
    ego: EgoTruth
    actor_ids: NDArray("int32", (None,))
    actor_kinds: NDArray("uint8", (None,)) = Field(
        description="participant class of each actor, ActorKind codes"
    )
    actor_states: NDArray("float32", (None, len(ACTOR_COLUMNS))) = Field(
        description="one row per actor, columns ACTOR_COLUMNS"
    )
    actor_lanes: NDArray("int32", (None,)) = Field(
        description="lane id of each actor, -1 when off the lane graph"
    )
    actor_lane_s: NDArray("float32", (None,)) = Field(
        description="arc length of each actor along its lane [m]"
    )
    actor_next_lanes: NDArray("int32", (None,)) = Field(
        description="lane each vehicle takes next (its junction connector), -1 if none"
    )
    actor_flags: NDArray("uint8", (None,)) = Field(
        description="ActorFlag bits: 1 static (parked, broken down, prop), "
        "2 hazard lights, 4 ignores signals, 8 holds right of way into its next "
        "junction, 16 scripted to keep its lane"
    )
    signal_states: NDArray("uint8", (None,)) = Field(
        description="SignalState code per signal group, indexed by group id"
    )
    route_lane_ids: NDArray("int32", (None,)) = Field(
        description="lanes the route drives through, in order"
    )
    ego_lane_s: float = Field(default=0.0, description="ego arc length on its lane [m]")
    route_progress_m: float = Field(ge=0.0)
    route_length_m: float = Field(ge=0.0)
    scenarios_active: list[str] = Field(default_factory=list)


class ControlCommand(Stamped):
    """Actuation for tick ``tick`` (answers ``SensorFrame(tick)``)."""

    SCHEMA = "ControlCommand"

    steer: float = Field(ge=-1.0, le=1.0, description="+1 is full left")
    throttle: float = Field(ge=0.0, le=1.0)
    brake: float = Field(ge=0.0, le=1.0)
    source: str = Field(default="", max_length=64)
    mode: Mode | None = Field(default=None, description="arbiter mode, if any")
    defer_s: float = Field(
        default=0.0,
        ge=0.0,
        le=120.0,
        description="lockstep only: the agent declares that it holds this tick's "
        "command while it waits for the slow system, for at most this many wall "
        "seconds; the sim keeps waiting (without counting a late control) for a "
        "command of the same tick with defer_s = 0, whose pedals it then applies",
    )


class EventKind(WireEnum):
    """What a :class:`SimEvent` reports."""

    ROUTE_STARTED = "route_started"
    ROUTE_ENDED = "route_ended"
    INFRACTION = "infraction"
    SCENARIO_TRIGGERED = "scenario_triggered"
    LATE_CONTROL = "late_control"
    WATCHDOG_BRAKE = "watchdog_brake"


class SimEvent(Stamped):
    """Something noteworthy happened in the world."""

    SCHEMA = "SimEvent"

    kind: EventKind
    route_id: str
    message: str = ""
    infraction: str | None = Field(
        default=None, description="Leaderboard record key, for infractions"
    )
    x_m: float | None = None
    y_m: float | None = None
    detail: dict[str, str | float | int | bool] = Field(default_factory=dict)


class LaneMarking(WireEnum):
    """Paint on one side of a lane."""

    NONE = "none"
    DASHED = "dashed"
    SOLID = "solid"
    DOUBLE_SOLID = "double_solid"
    KERB = "kerb"


class TurnKind(WireEnum):
    """Manoeuvre a junction connector lane performs."""

    STRAIGHT = "straight"
    LEFT = "left"
    RIGHT = "right"


class JunctionControl(WireEnum):
    """How right of way is given at a junction."""

    SIGNAL = "signal"
    ALL_WAY_STOP = "all_way_stop"
    MINOR_STOP = "minor_stop"
    PRIORITY = "priority"
    MERGE = "merge"


class LaneData(Message):
    """One lane: a directed centre line with width and neighbours."""

    SCHEMA = "LaneData"

    id: int = Field(ge=0)
    road_id: int = Field(description="road the lane belongs to, -1 for connectors")
    centre_m: NDArray("float32", (None, 2))
    width_m: float = Field(gt=0.0)
    speed_limit_mps: float = Field(gt=0.0)
    junction_id: int = Field(default=-1, description="junction of a connector")
    turn: TurnKind | None = None
    successors: list[int] = Field(default_factory=list)
    predecessors: list[int] = Field(default_factory=list)
    left_id: int = Field(default=-1, description="lane to the left, -1 if none")
    left_same_direction: bool = False
    right_id: int = Field(default=-1, description="lane to the right, -1 if none")
    right_same_direction: bool = False
    left_marking: LaneMarking = LaneMarking.NONE
    right_marking: LaneMarking = LaneMarking.NONE
    index: int = Field(default=0, ge=0, description="0 = rightmost of its direction")
    from_node: str = ""
    to_node: str = ""
    stop_s_m: float | None = Field(
        default=None, description="where to stop before the junction at the lane end"
    )
    curve_speed_mps: float = Field(default=99.0, gt=0.0)


class RoadData(Message):
    """A road between two graph nodes and its lanes in each direction."""

    SCHEMA = "RoadData"

    id: int = Field(ge=0)
    a: str = Field(description="node at the start of the centre line")
    b: str = Field(description="node at its end")
    centre_m: NDArray("float32", (None, 2))
    forward: list[int] = Field(description="lane ids from a to b, rightmost first")
    backward: list[int] = Field(description="lane ids from b to a, rightmost first")
    kind: str = Field(max_length=32, description="rural, urban, boulevard, highway ...")
    half_width_m: float = Field(ge=0.0)
    sidewalk: bool = False
    parking: bool = False


class JunctionData(Message):
    """A junction: its area, connectors and where connectors conflict."""

    SCHEMA = "JunctionData"

    id: int = Field(ge=0)
    node: str = Field(description="road-graph node id")
    control: JunctionControl
    polygon_m: NDArray("float32", (None, 2))
    connector_ids: list[int]
    conflict_lanes: NDArray("int32", (None, 2)) = Field(
        description="pairs of connector lane ids whose paths overlap"
    )
    conflict_s_m: NDArray("float32", (None, 4)) = Field(
        description="overlap interval on each: a_start, a_end, b_start, b_end"
    )
    major_road_ids: list[int] = Field(
        default_factory=list, description="roads with priority here"
    )


class SignalGroupData(Message):
    """Lamps that always show the same colour, and their phase cycle."""

    SCHEMA = "SignalGroupData"

    id: int = Field(ge=0)
    junction_id: int
    lane_ids: list[int] = Field(description="incoming lanes the group controls")
    stop_lines_m: NDArray("float32", (None, 2, 2)) = Field(
        description="stop line segment of each controlled lane"
    )
    lamps_m: NDArray("float32", (None, 3)) = Field(
        description="lamp posts: x, y, facing yaw"
    )
    cycle_s: float = Field(gt=0.0)
    green_start_s: float = Field(ge=0.0)
    green_s: float = Field(ge=0.0)
    yellow_s: float = Field(ge=0.0)


class StopSignData(Message):
    """A stop sign and the stop line it governs."""

    SCHEMA = "StopSignData"

    id: int = Field(ge=0)
    lane_id: int
    junction_id: int
    stop_line_m: NDArray("float32", (2, 2))
    sign_m: NDArray("float32", (3,)) = Field(description="x, y, facing yaw")
    trigger_m: NDArray("float32", (None, 2)) = Field(
        description="area in which a vehicle counts as at the stop"
    )


class CrosswalkData(Message):
    """A pedestrian crossing over one or more lanes."""

    SCHEMA = "CrosswalkData"

    id: int = Field(ge=0)
    road_id: int = -1
    polygon_m: NDArray("float32", (None, 2))
    ends_m: NDArray("float32", (2, 2)) = Field(description="the two kerb ends")
    lane_ids: list[int]


class PolygonData(Message):
    """A footprint: building, prop, sidewalk area."""

    SCHEMA = "PolygonData"

    kind: str = Field(max_length=32)
    polygon_m: NDArray("float32", (None, 2))


class MapRequest(Message):
    """Ask the world for its HD map."""

    SCHEMA = "MapRequest"


class MapData(Message):
    """The HD map of the loaded town (never contains dynamic state)."""

    SCHEMA = "MapData"

    town: str
    seed: int
    bounds_m: list[float] = Field(
        min_length=4, max_length=4, description="min_x, min_y, max_x, max_y"
    )
    lanes: list[LaneData]
    roads: list[RoadData]
    junctions: list[JunctionData]
    signal_groups: list[SignalGroupData]
    stop_signs: list[StopSignData]
    crosswalks: list[CrosswalkData]
    sidewalks: list[PolygonData]
    buildings: list[PolygonData]
    nodes: dict[str, list[float]] = Field(
        default_factory=dict, description="road-graph node positions: x, y"
    )


class AdminOp(WireEnum):
    """Operations of the ``sim/admin`` queryable."""

    LOAD_ROUTE = "load_route"
    START = "start"
    STOP = "stop"
    STATUS = "status"
    RESULTS = "results"


class TimeMode(WireEnum):
    """How the world clock advances (DESIGN §4)."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


class SimState(WireEnum):
    """Lifecycle of the world service."""

    IDLE = "idle"
    LOADED = "loaded"
    RUNNING = "running"
    ENDED = "ended"


class AdminRequest(Message):
    """A command to the world service."""

    SCHEMA = "AdminRequest"

    op: AdminOp
    route: RouteSpec | None = Field(default=None, description="for load_route")
    seed: int = 0
    time_mode: TimeMode = TimeMode.LOCKSTEP


class SimStatus(Message):
    """Where the world service stands."""

    SCHEMA = "SimStatus"

    state: SimState
    route_id: str = ""
    tick: int = 0
    sim_time_s: float = 0.0
    route_progress_pct: float = 0.0
    time_mode: TimeMode = TimeMode.LOCKSTEP
    end_status: str = ""
    route_length_m: float = Field(
        default=0.0, ge=0.0, description="dense length of the loaded route"
    )
    route_timeout_s: float = Field(
        default=0.0,
        ge=0.0,
        description="Leaderboard 1.0 sim-time budget of the loaded route",
    )


class RouteScores(Message):
    """The three scores of a route (Leaderboard 1.0 ``scores``)."""

    SCHEMA = "RouteScores"

    score_route: float = Field(ge=0.0, le=100.0, description="route completion [%]")
    score_penalty: float = Field(ge=0.0, le=1.0, description="infraction penalty")
    score_composed: float = Field(ge=0.0, le=100.0, description="driving score")


class RouteMeta(Message):
    """Leaderboard 1.0 ``meta`` of a route record."""

    SCHEMA = "RouteMeta"

    route_length: float = Field(ge=0.0, description="dense route length [m]")
    duration_game: float = Field(ge=0.0, description="sim time driven [s]")
    duration_system: float = Field(ge=0.0, description="wall time taken [s]")


class RouteRecord(Message):
    """One route's result in the Leaderboard 1.0 record shape, plus ``lead``.

    ``infractions`` maps each Leaderboard record key (``collisions_vehicle``,
    ``red_light``, ...) to the messages of its events. ``lead`` holds this
    stack's own per-route figures (traversal time, infractions per km, late
    controls, time per arbiter mode, trace, decisions ...).
    """

    SCHEMA = "RouteRecord"

    index: int = Field(
        ge=0, description="position of the route in its evaluation (LB1 resume order)"
    )
    route_id: str
    status: str
    infractions: dict[str, list[str]]
    scores: RouteScores
    meta: RouteMeta
    lead: dict[str, Any] = Field(default_factory=dict)


class AdminReply(Message):
    """Answer to an :class:`AdminRequest`."""

    SCHEMA = "AdminReply"

    ok: bool
    message: str = ""
    status: SimStatus
    record: RouteRecord | None = Field(
        default=None, description="the route's record, for results"
    )
