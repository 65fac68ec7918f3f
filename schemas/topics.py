"""The key registry: the only place key strings exist (DESIGN §3.1).

Each :class:`Topic` names its key template, its message model(s), its
pattern and its QoS. Services import these constants and never spell a
key themselves. Templates use ``<run>`` (many simulations share a router)
and ``<id>`` (per-worker keys); :meth:`Topic.key` fills them and refuses
ids that would change the meaning of a key expression.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass, field
from typing import Generic, TypeVar

from schemas.arbiter import ArbiterState, DecisionRecord
from schemas.base import Message
from schemas.llm import DecisionReply, SceneQuery
from schemas.planner import Plan
from schemas.sim import (
    AdminReply,
    AdminRequest,
    ControlCommand,
    MapData,
    MapRequest,
    SensorFrame,
    SimEvent,
    WorldTruth,
)

__all__ = [
    "ADMIN",
    "ARBITER_STATE",
    "CONTROL",
    "DECISIONS",
    "EVENTS",
    "LLM_ALIVE",
    "LLM_WORKER",
    "MAP",
    "PLAN",
    "SENSORS",
    "TOPICS",
    "TRUTH",
    "Congestion",
    "Delivery",
    "KeyTemplateError",
    "Pattern",
    "Priority",
    "QoS",
    "Topic",
    "check_id",
]

M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)

ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
"""Allowed run and worker ids: one key chunk with no wildcard or verbatim
characters (``*``, ``$``, ``?``, ``#``) and no separator (``/``)."""

PREFIX = "lead/v1"
"""Root and protocol version of every key."""


class KeyTemplateError(ValueError):
    """An id cannot be placed into a key template."""


def check_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a safe key chunk, else raise."""
    if not isinstance(value, str) or not ID_PATTERN.fullmatch(value):
        raise KeyTemplateError(
            f"{what} {value!r} is not a valid key chunk "
            "(1-64 of A-Z a-z 0-9 _ . -, starting with a letter or digit)"
        )
    return value


class Pattern(enum.StrEnum):
    """How a key is used."""

    PUBSUB = "pubsub"
    QUERYABLE = "queryable"
    LIVELINESS = "liveliness"


class Congestion(enum.StrEnum):
    """What a publisher does when the network queue is full."""

    DROP = "drop"
    BLOCK = "block"


class Priority(enum.StrEnum):
    """Zenoh priority classes, highest first."""

    REAL_TIME = "real_time"
    INTERACTIVE_HIGH = "interactive_high"
    INTERACTIVE_LOW = "interactive_low"
    DATA_HIGH = "data_high"
    DATA = "data"
    DATA_LOW = "data_low"
    BACKGROUND = "background"


class Delivery(enum.StrEnum):
    """How a subscriber queues arriving messages."""

    LATEST = "latest"  # keep only the newest: an old observation is worse than none
    FIFO = "fifo"  # bounded queue; the oldest is dropped (and counted) when full


@dataclass(frozen=True)
class QoS:
    """Transport settings of one topic."""

    congestion: Congestion = Congestion.DROP
    priority: Priority = Priority.DATA
    express: bool = False
    delivery: Delivery = Delivery.FIFO
    depth: int = 64
    """Queue length of a FIFO subscriber or a queryable's backlog."""


@dataclass(frozen=True)
class Topic(Generic[M, R]):
    """One entry of the registry.

    ``model`` is the published message (pub/sub) or the request
    (queryable); ``reply`` is the reply model of a queryable.
    """

    name: str
    template: str
    pattern: Pattern
    model: type[M] | None
    reply: type[R] | None = None
    qos: QoS = field(default_factory=QoS)
    description: str = ""

    @property
    def params(self) -> tuple[str, ...]:
        """Placeholders of the template, in order (``run``, ``id``)."""
        return tuple(re.findall(r"<(\w+)>", self.template))

    def key(self, run: str = "default", id: str | None = None) -> str:
        """The concrete key for a run (and a worker id where the key has one)."""
        key = self.template
        if "run" in self.params:
            key = key.replace("<run>", check_id(run, "run id"))
        if "id" in self.params:
            if id is None:
                raise KeyTemplateError(f"{self.name} needs an id")
            key = key.replace("<id>", check_id(id, "id"))
        elif id is not None:
            raise KeyTemplateError(f"{self.name} takes no id")
        return key

    def wildcard(self, run: str = "default") -> str:
        """Key expression matching every id of this topic (for watchers)."""
        if "id" not in self.params:
            raise KeyTemplateError(f"{self.name} has no id to match")
        key = self.template.replace("<id>", "*")
        return key.replace("<run>", check_id(run, "run id"))

    def id_of(self, key: str, run: str = "default") -> str:
        """The id a concrete key carries (inverse of :meth:`key`)."""
        head, _, tail = self.template.partition("<id>")
        head = head.replace("<run>", run)
        if not key.startswith(head) or not key.endswith(tail):
            raise KeyTemplateError(f"{key!r} is not a {self.name} key")
        return check_id(key[len(head) : len(key) - len(tail)])


_STREAM = QoS(
    congestion=Congestion.DROP,
    priority=Priority.DATA_HIGH,
    delivery=Delivery.LATEST,
    depth=1,
)

SENSORS: Topic[SensorFrame, Message] = Topic(
    "sensors",
    f"{PREFIX}/<run>/sim/sensors",
    Pattern.PUBSUB,
    SensorFrame,
    qos=_STREAM,
    description="ego sensors every tick (sim -> planner, arbiter)",
)
TRUTH: Topic[WorldTruth, Message] = Topic(
    "truth",
    f"{PREFIX}/<run>/sim/truth",
    Pattern.PUBSUB,
    WorldTruth,
    qos=QoS(Congestion.DROP, Priority.DATA, delivery=Delivery.LATEST, depth=1),
    description="privileged world state (sim -> expert, viewer, recorder)",
)
CONTROL: Topic[ControlCommand, Message] = Topic(
    "control",
    f"{PREFIX}/<run>/sim/control",
    Pattern.PUBSUB,
    ControlCommand,
    qos=QoS(Congestion.BLOCK, Priority.REAL_TIME, express=True, depth=16),
    description="actuation every tick (arbiter or expert -> sim)",
)
EVENTS: Topic[SimEvent, Message] = Topic(
    "events",
    f"{PREFIX}/<run>/sim/events",
    Pattern.PUBSUB,
    SimEvent,
    qos=QoS(Congestion.BLOCK, Priority.DATA, depth=1024),
    description="infractions, scenario triggers, route end",
)
MAP: Topic[MapRequest, MapData] = Topic(
    "map",
    f"{PREFIX}/<run>/sim/map",
    Pattern.QUERYABLE,
    MapRequest,
    MapData,
    qos=QoS(depth=8),
    description="HD map of the loaded town",
)
ADMIN: Topic[AdminRequest, AdminReply] = Topic(
    "admin",
    f"{PREFIX}/<run>/sim/admin",
    Pattern.QUERYABLE,
    AdminRequest,
    AdminReply,
    qos=QoS(depth=8),
    description="load route, start, stop, status, results",
)
PLAN: Topic[Plan, Message] = Topic(
    "plan",
    f"{PREFIX}/<run>/planner/plan",
    Pattern.PUBSUB,
    Plan,
    qos=QoS(
        Congestion.BLOCK,
        Priority.INTERACTIVE_HIGH,
        express=True,
        delivery=Delivery.LATEST,
        depth=1,
    ),
    description="waypoints, objects, flags every tick (planner -> arbiter)",
)
ARBITER_STATE: Topic[ArbiterState, Message] = Topic(
    "arbiter_state",
    f"{PREFIX}/<run>/arbiter/state",
    Pattern.PUBSUB,
    ArbiterState,
    qos=QoS(Congestion.DROP, Priority.DATA, delivery=Delivery.LATEST, depth=1),
    description="mode, timers, active decision every tick",
)
DECISIONS: Topic[DecisionRecord, Message] = Topic(
    "decisions",
    f"{PREFIX}/<run>/arbiter/decisions",
    Pattern.PUBSUB,
    DecisionRecord,
    qos=QoS(Congestion.BLOCK, Priority.DATA, depth=256),
    description="each slow-system consultation and its outcome",
)
LLM_WORKER: Topic[SceneQuery, DecisionReply] = Topic(
    "llm_worker",
    f"{PREFIX}/llm/worker/<id>",
    Pattern.QUERYABLE,
    SceneQuery,
    DecisionReply,
    qos=QoS(Congestion.BLOCK, Priority.INTERACTIVE_LOW, depth=32),
    description="one LLM worker (arbiter -> worker); shared by every run",
)
LLM_ALIVE: Topic[Message, Message] = Topic(
    "llm_alive",
    f"{PREFIX}/llm/alive/<id>",
    Pattern.LIVELINESS,
    None,
    description="liveliness token of a running worker",
)

TOPICS: tuple[Topic[Message, Message], ...] = (
    SENSORS,
    TRUTH,
    CONTROL,
    EVENTS,
    MAP,
    ADMIN,
    PLAN,
    ARBITER_STATE,
    DECISIONS,
    LLM_WORKER,
    LLM_ALIVE,
)  # type: ignore[assignment]
"""Every topic, in DESIGN §3.1 order."""
