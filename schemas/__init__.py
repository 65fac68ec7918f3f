"""Message models, the key registry and the codec: the stack's contract.

Nothing here imports from ``services``; every process speaks through these
models (DESIGN §3).
"""

from schemas.arbiter import ArbiterState, DecisionRecord, Mode
from schemas.base import Message, Stamped, WireEnum
from schemas.codec import DecodeError, decode, encode
from schemas.common import (
    EGO_ID,
    ActorFlag,
    ActorKind,
    NavCommand,
    SignalState,
    VehicleMode,
)
from schemas.errors import FailureKind, QueryFailure
from schemas.llm import (
    AdjacentLane,
    Decision,
    DecisionReply,
    JunctionRule,
    LaneSide,
    ReasoningTrace,
    RoadContext,
    SceneQuery,
)
from schemas.planner import OBJECT_COLUMNS, Plan
from schemas.route import RouteFile, RouteSpec, ScenarioSpec, ScenarioType, TrafficSpec
from schemas.sim import (
    ACTOR_COLUMNS,
    AdminOp,
    AdminReply,
    AdminRequest,
    ControlCommand,
    EventKind,
    MapData,
    MapRequest,
    RoadData,
    RouteRecord,
    SensorFrame,
    SimEvent,
    SimState,
    SimStatus,
    TimeMode,
    WorldTruth,
)

MESSAGES: tuple[type[Message], ...] = (
    SensorFrame,
    WorldTruth,
    ControlCommand,
    SimEvent,
    MapRequest,
    MapData,
    AdminRequest,
    AdminReply,
    Plan,
    ArbiterState,
    DecisionRecord,
    SceneQuery,
    DecisionReply,
    QueryFailure,
)
"""Every top-level message that travels on its own."""

__all__ = [
    "ACTOR_COLUMNS",
    "EGO_ID",
    "MESSAGES",
    "OBJECT_COLUMNS",
    "ActorFlag",
    "ActorKind",
    "AdjacentLane",
    "AdminOp",
    "AdminReply",
    "AdminRequest",
    "ArbiterState",
    "ControlCommand",
    "Decision",
    "DecisionRecord",
    "DecisionReply",
    "DecodeError",
    "EventKind",
    "FailureKind",
    "JunctionRule",
    "LaneSide",
    "MapData",
    "MapRequest",
    "Message",
    "Mode",
    "NavCommand",
    "Plan",
    "QueryFailure",
    "ReasoningTrace",
    "RoadContext",
    "RoadData",
    "RouteFile",
    "RouteRecord",
    "RouteSpec",
    "ScenarioSpec",
    "ScenarioType",
    "SceneQuery",
    "SensorFrame",
    "SignalState",
    "SimEvent",
    "SimState",
    "SimStatus",
    "Stamped",
    "TimeMode",
    "TrafficSpec",
    "VehicleMode",
    "WireEnum",
    "WorldTruth",
    "decode",
    "encode",
]
