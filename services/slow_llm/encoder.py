"""The scene encoder: a :class:`~schemas.llm.SceneQuery` as words.

Following LeAD (Zhang et al., §III-C), the road topology comes from the HD
map (lane or junction, the adjacent drivable lanes and their direction, a
light ahead, a stop sign ahead) and the participants from the fast
system's perception only (``SceneQuery.objects``, never truth). Each
participant is described by its type (which stands for size and
passability), its coarse position relative to the ego and its lane, its
heading in one of 8 directions relative to the ego, and a speed band.

Numbers are attenuated on purpose: the paper reports that language models
misread raw numbers, so distances, speeds and times become bands, and
widths are rounded to half metres. The encoder works in two steps, both
pure: :func:`describe` turns a query into a :class:`Scene` (exactly the
facts the text states, nothing finer), and :func:`render` writes it out.
The rule-based reasoner reads the same :class:`Scene`, so it knows no more
than a language model reading the text.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass, field

import numpy as np

from schemas.common import ActorKind, NavCommand
from schemas.llm import AdjacentLane, Decision, JunctionRule, LaneSide, SceneQuery
from schemas.planner import OBJECT_COLUMNS
from services.driving.kinematics import EGO_LENGTH_M, EGO_WIDTH_M
from services.slow_llm.decisions import DECISION_TABLE

__all__ = [
    "Closing",
    "Distance",
    "Heading",
    "LaneFacts",
    "Motion",
    "Occupancy",
    "Participant",
    "Room",
    "Scene",
    "Speed",
    "describe",
    "encode_scene",
    "render",
]

_COL = {name: i for i, name in enumerate(OBJECT_COLUMNS)}

MAX_RANGE_M = 60.0
"""Participants farther than this (centre distance) are left out."""
MAX_PARTICIPANTS = 12
"""At most this many participants are listed (the holder always is)."""
MIN_SCORE = 0.3
"""Detections below this confidence are left out."""
UNCERTAIN_SCORE = 0.6
"""Detections below this confidence are marked uncertain."""
STILL_MPS = 0.3
"""Below this speed a participant is standing still."""
PASS_CLEARANCE_M = 0.5
"""Lateral clearance the slow safety controller keeps when it passes [m]
(DESIGN §7: relaxed from 1 m to 0.5 m)."""
OPEN_SIDE_M = 1.0
"""A participant leaves a side of the ego's lane open when at least this
much of the lane is free there [m]."""
CHAIN_GAP_M = 10.0
FRONT_MARGIN_M = 0.3
"""Side margin of the ego's own corridor (``Participant.in_front``)."""
"""Stationary objects in the ego lane closer than this to each other form
one obstruction (a row of cones, a barrier and its cones) [m]."""


class Distance(enum.Enum):
    """Gap between the ego's body and the participant's, as a band."""

    VERY_CLOSE = (0.0, 5.0, "very close (under 5 m)")
    CLOSE = (5.0, 10.0, "close (5-10 m)")
    NEAR = (10.0, 20.0, "near (10-20 m)")
    MID = (20.0, 40.0, "mid-range (20-40 m)")
    FAR = (40.0, math.inf, "far (over 40 m)")

    def __init__(self, low_m: float, high_m: float, text: str) -> None:
        self.low_m = low_m
        self.high_m = high_m
        self.text = text

    @property
    def upper_m(self) -> float:
        """The band's upper bound, capped at the perception range."""
        return min(self.high_m, MAX_RANGE_M)

    @classmethod
    def of(cls, gap_m: float) -> Distance:
        return next(b for b in cls if gap_m < b.high_m)


class Speed(enum.Enum):
    """Absolute speed as a band."""

    STILL = (0.0, STILL_MPS, "standing still")
    CRAWL = (STILL_MPS, 2.0, "crawling (under 2 m/s)")
    SLOW = (2.0, 5.0, "slow (2-5 m/s)")
    MODERATE = (5.0, 10.0, "moderate (5-10 m/s)")
    FAST = (10.0, math.inf, "fast (over 10 m/s)")

    def __init__(self, low: float, high: float, text: str) -> None:
        self.low_mps = low
        self.high_mps = high
        self.text = text

    @classmethod
    def of(cls, speed_mps: float) -> Speed:
        return next(b for b in cls if speed_mps < b.high_mps)


class Closing(enum.Enum):
    """Time until an approaching participant reaches the ego, as a band."""

    UNDER_5 = (0.0, 5.0, "under 5 s")
    UNDER_10 = (5.0, 10.0, "5-10 s")
    UNDER_20 = (10.0, 20.0, "10-20 s")
    LATER = (20.0, math.inf, "over 20 s")

    def __init__(self, low_s: float, high_s: float, text: str) -> None:
        self.low_s = low_s
        self.high_s = high_s
        self.text = text

    @classmethod
    def of(cls, time_s: float) -> Closing:
        return next(b for b in cls if time_s < b.high_s)


class Heading(enum.Enum):
    """Heading relative to the ego's, discretised into 8 directions."""

    SAME = "the same way as yours"
    FORWARD_LEFT = "forward-left"
    LEFT = "across, to your left"
    BACK_LEFT = "back-left"
    TOWARDS = "opposite to yours (towards you)"
    BACK_RIGHT = "back-right"
    RIGHT = "across, to your right"
    FORWARD_RIGHT = "forward-right"

    @classmethod
    def of(cls, yaw_rad: float) -> Heading:
        sector = round(yaw_rad / (math.pi / 4)) % 8
        return list(cls)[sector]


class Motion(enum.Enum):
    """How a participant moves relative to the ego."""

    STILL = "standing still"
    APPROACHING = "coming closer"
    RECEDING = "moving away"
    PASSING = "moving past"


class Occupancy(enum.Enum):
    """How much of the ego's lane a participant covers."""

    NONE = "outside your lane"
    FULL = "blocking your whole lane"
    LEFT_PART = "covering the left part of your lane"
    RIGHT_PART = "covering the right part of your lane"
    MIDDLE = "in the middle of your lane"


class Room(enum.Enum):
    """Whether the ego fits past a participant on one side within its lane."""

    NONE = "no room"
    NUDGE = "room if you nudge within your lane"
    FREE = "room without leaving your path"


@dataclass(frozen=True)
class LaneFacts:
    """The nearest lane on one side of the ego's, from the HD map."""

    side: LaneSide
    same_direction: bool
    crossable: bool
    more_beyond: bool
    """Another lane lies beyond this one."""

    @property
    def name(self) -> str:
        """How participant lines name this lane."""
        if self.same_direction:
            return f"the lane on your {self.side.value} (your direction)"
        return f"the oncoming lane on your {self.side.value}"

    @property
    def kind_text(self) -> str:
        return (
            "a lane of your direction"
            if self.same_direction
            else ("a lane of oncoming traffic")
        )


@dataclass(frozen=True)
class Participant:
    """One perceived participant, attenuated."""

    label: str
    """``P1``, ``P2`` ... in the order listed."""
    row: int
    """Its row in ``SceneQuery.objects``."""
    kind: ActorKind
    large: bool
    """Longer than a car (a truck or bus, a long barrier)."""
    lane: int | None
    """Lanes left of the ego's lane (0: the ego's lane, -1: the one on the
    right, ...); None: off the road."""
    side: LaneSide | None
    """For participants off the road or alongside: which side."""
    ahead: bool
    behind: bool
    occupancy: Occupancy
    room_left: Room
    room_right: Room
    free_left_m: float
    """Width of the ego's lane left free on its left, rounded to 0.5 m."""
    free_right_m: float
    distance: Distance
    heading: Heading
    speed: Speed
    motion: Motion
    closing: Closing | None
    """Only for approaching participants."""
    towards_lane: bool
    """Off the ego's lane and moving sideways towards it."""
    in_front: bool
    """Ahead and overlapping the ego car's own width (plus a margin), wherever
    the car stands in its lane: what driving straight on would meet."""
    uncertain: bool
    holder: bool

    @property
    def in_path(self) -> bool:
        """Whether it stands in the ego's way along its lane."""
        return self.occupancy is not Occupancy.NONE and not (
            self.room_left is Room.FREE or self.room_right is Room.FREE
        )

    @property
    def still(self) -> bool:
        return self.speed is Speed.STILL


@dataclass(frozen=True)
class Scene:
    """Everything the scene text says, as values."""

    in_junction: bool
    junction_ahead_m: float | None
    """Map distance to the next junction's entry, floored to 5 m (None: none
    within the map look-ahead, or inside one). From the map, not perception,
    so it is not cut at the perception range."""
    junction_rule: JunctionRule
    lane_index: int
    lane_count: int
    lane_width_m: float
    """Rounded to 0.5 m."""
    left: LaneFacts | None
    right: LaneFacts | None
    signal_ahead: bool
    red_light: bool
    stop_sign_ahead: bool
    speed_limit_kmh: int
    ego_speed: Speed
    stopped_for: str
    next_command: NavCommand
    next_command_at: Distance
    participants: list[Participant] = field(default_factory=list)
    blockage_length_m: float = 0.0
    """Length of the obstruction that holds the ego (rounded to 5 m; 0 when
    nothing static holds it)."""
    queue_ahead: int = 0
    """Vehicles standing in the ego's lane in front of the vehicle that holds
    it (0 when a static object holds it: vehicles standing just beyond a
    cone or a warning triangle belong to the obstruction)."""
    vehicles_in_obstruction: int = 0
    """Standing vehicles that are part of a static obstruction."""
    stood_long: bool = False
    """Stopped for over ``LONG_STOP_S`` (the top band of the stopped-for text)."""
    offered: tuple[Decision, ...] = ()

    @property
    def open_road(self) -> bool:
        """No light ahead within the map's look-ahead, and no junction (with
        or without a stop sign) within ``QUEUE_REACH_M``."""
        junction_near = (
            self.junction_ahead_m is not None and self.junction_ahead_m < QUEUE_REACH_M
        )
        return not (
            self.in_junction or junction_near or self.signal_ahead or self.red_light
        )

    @property
    def stuck_queue(self) -> bool:
        """Vehicles standing in line in front of the holder for over
        ``LONG_STOP_S`` on an open road: nothing ahead for them to wait for,
        so they are a stationary obstruction, not a queue that clears."""
        return bool(self.queue_ahead) and self.stood_long and self.open_road

    @property
    def holder(self) -> Participant | None:
        return next((p for p in self.participants if p.holder), None)

    def in_lane(self, lane: int) -> list[Participant]:
        return [p for p in self.participants if p.lane == lane]


def _round_half(x: float) -> float:
    return math.floor(x * 2.0 + 0.5) / 2.0


def _lateral_half_extent(yaw: float, length: float, width: float) -> float:
    return abs(math.sin(yaw)) * length / 2 + abs(math.cos(yaw)) * width / 2


def _along_half_extent(yaw: float, length: float, width: float) -> float:
    return abs(math.cos(yaw)) * length / 2 + abs(math.sin(yaw)) * width / 2


def _room(free_m: float, lane_width_m: float, nudge_m: float) -> Room:
    """Whether the ego fits through ``free_m`` of its lane on one side."""
    need_in_place = lane_width_m / 2 + EGO_WIDTH_M / 2 + PASS_CLEARANCE_M
    if free_m >= need_in_place:
        return Room.FREE
    if free_m >= need_in_place - nudge_m:
        return Room.NUDGE
    return Room.NONE


LONG_STOP_S = 40.0
"""Stopped for longer than this, a line of standing vehicles on an open road
is no longer a queue that clears by itself."""
QUEUE_REACH_M = 100.0
"""A queue before a stop sign or a priority junction moves every few
seconds: one that has stood for over ``LONG_STOP_S`` does not reach back
this far from the junction (about 15 cars). A light's queue is waited for
at any distance the map sees."""


def _stopped_text(stopped_for_s: float) -> str:
    if stopped_for_s < 1.0:
        return "you are not stopped"
    for limit, text in (
        (10.0, "under 10 s"),
        (20.0, "10-20 s"),
        (LONG_STOP_S, "20-40 s"),
    ):
        if stopped_for_s < limit:
            return f"you have been stopped for {text}"
    return f"you have been stopped for over {LONG_STOP_S:g} s"


def _adjacent(road_adjacent: list[AdjacentLane], side: LaneSide) -> LaneFacts | None:
    lanes = sorted((a for a in road_adjacent if a.side is side), key=lambda a: a.offset)
    if not lanes or lanes[0].offset != 1:
        return None
    return LaneFacts(
        side=side,
        same_direction=lanes[0].same_direction,
        crossable=lanes[0].crossable,
        more_beyond=len(lanes) > 1,
    )


def _lane_of(
    d_m: float, lane_width_m: float, adjacent: list[AdjacentLane]
) -> int | None:
    """The lane (left positive) a participant outside the ego's lane is in."""
    k = math.floor(d_m / lane_width_m + 0.5)
    if k == 0:
        k = 1 if d_m > 0 else -1
    side = LaneSide.LEFT if k > 0 else LaneSide.RIGHT
    offsets = {a.offset for a in adjacent if a.side is side}
    return k if abs(k) in offsets else None


def _perceive(
    row: int, obj: np.ndarray, query: SceneQuery
) -> tuple[float, Participant] | None:
    """One object row as an (unlabelled) participant and its gap, or None
    when it is left out (broken, too weak, too far)."""
    w = query.lane_width_m
    x, y = float(obj[_COL["x_m"]]), float(obj[_COL["y_m"]])
    yaw, speed = float(obj[_COL["yaw_rad"]]), max(float(obj[_COL["speed_mps"]]), 0.0)
    length, width = float(obj[_COL["length_m"]]), float(obj[_COL["width_m"]])
    score = float(obj[_COL["score"]])
    holder = row == query.holder_index
    if not all(map(math.isfinite, (x, y, yaw, speed, length, width, score))):
        return None
    if not holder and (score < MIN_SCORE or math.hypot(x, y) > MAX_RANGE_M):
        return None
    try:
        kind = ActorKind(round(float(obj[_COL["kind"]])))
    except ValueError:
        kind = ActorKind.STATIC
    # lateral position from the ego's lane centre, left positive, across the
    # lane (the car may stand at an angle to it: then a car straight ahead
    # of its bonnet may well be in the next lane)
    turn = query.heading_error_rad
    c, s = math.cos(turn), math.sin(turn)
    d = x * s + y * c + query.lateral_offset_m
    yaw_lane = yaw + turn
    half_lat = _lateral_half_extent(yaw_lane, length, width)
    gap = max(
        0.0,
        math.hypot(x, y) - EGO_LENGTH_M / 2 - _along_half_extent(yaw, length, width),
    )
    free_left = min(max(w / 2 - (d + half_lat), 0.0), w)
    free_right = min(max((d - half_lat) + w / 2, 0.0), w)
    overlap = min(d + half_lat, w / 2) - max(d - half_lat, -w / 2)
    open_left, open_right = free_left >= OPEN_SIDE_M, free_right >= OPEN_SIDE_M
    if overlap <= 0.05:
        occupancy = Occupancy.NONE
    elif open_left and open_right:
        occupancy = Occupancy.MIDDLE
    elif open_left:
        occupancy = Occupancy.RIGHT_PART
    elif open_right:
        occupancy = Occupancy.LEFT_PART
    else:
        occupancy = Occupancy.FULL
    in_lane = occupancy is not Occupancy.NONE
    nudge_m = abs(DECISION_TABLE[Decision.NUDGE_LEFT].offset_m)
    # motion relative to the ego: closing rate along the line of sight
    vx = speed * math.cos(yaw) - query.ego_speed_mps
    vy = speed * math.sin(yaw)
    dist = math.hypot(x, y)
    closing_rate = -(vx * x + vy * y) / dist if dist > 1e-6 else 0.0
    closing = None
    if speed < STILL_MPS:
        motion = Motion.STILL
    elif closing_rate > 0.5:
        motion, closing = Motion.APPROACHING, Closing.of(gap / closing_rate)
    elif closing_rate < -0.5:
        motion = Motion.RECEDING
    else:
        motion = Motion.PASSING
    participant = Participant(
        label="",
        row=row,
        kind=kind,
        large=length > 6.5 or (kind is ActorKind.STATIC and max(length, width) > 2.5),
        lane=0 if in_lane else _lane_of(d, w, query.road.adjacent),
        side=None if abs(d) < 0.5 else (LaneSide.LEFT if d > 0 else LaneSide.RIGHT),
        ahead=x > EGO_LENGTH_M / 2 + 0.5,
        behind=x < -(EGO_LENGTH_M / 2 + 0.5),
        occupancy=occupancy,
        room_left=_room(free_left, w, nudge_m) if in_lane else Room.FREE,
        room_right=_room(free_right, w, nudge_m) if in_lane else Room.FREE,
        free_left_m=_round_half(free_left),
        free_right_m=_round_half(free_right),
        distance=Distance.of(gap),
        heading=Heading.of(yaw),
        speed=Speed.of(speed),
        motion=motion,
        closing=closing,
        towards_lane=not in_lane
        and speed >= STILL_MPS
        and (-speed * math.sin(yaw_lane) * d) > 0.3,
        in_front=x > 0.0 and abs(y) - half_lat < EGO_WIDTH_M / 2 + FRONT_MARGIN_M,
        uncertain=score < UNCERTAIN_SCORE,
        holder=holder,
    )
    return gap, participant


def describe(query: SceneQuery) -> Scene:
    """The attenuated facts of a query (pure)."""
    road = query.road
    objects = np.asarray(query.objects, dtype=np.float64).reshape(-1, len(_COL))
    seen = [p for row, obj in enumerate(objects) if (p := _perceive(row, obj, query))]
    # movers are never crowded out by a row of cones: keep the holder, then
    # moving classes, then static objects, nearest first; list by distance
    seen.sort(key=lambda gp: (not gp[1].holder, gp[1].kind is ActorKind.STATIC, gp[0]))
    kept = sorted(
        seen[:MAX_PARTICIPANTS], key=lambda gp: (not gp[1].holder, gp[0], gp[1].row)
    )
    participants = [
        dataclasses.replace(p, label=f"P{i + 1}") for i, (_, p) in enumerate(kept)
    ]
    gaps = {p.label: g for p, (g, _) in zip(participants, kept, strict=True)}
    blockage, queue = _blockage(participants, gaps, objects)
    holder = next((p for p in participants if p.holder), None)
    in_obstruction = 0
    if holder is not None and holder.kind is ActorKind.STATIC:
        queue, in_obstruction = 0, queue
    junction_ahead_m = (
        math.floor(road.distance_to_junction_m / 5.0) * 5.0
        if road.distance_to_junction_m is not None and not road.in_junction
        else None
    )
    return Scene(
        in_junction=road.in_junction,
        junction_ahead_m=junction_ahead_m,
        junction_rule=query.junction_rule,
        lane_index=query.lane_index,
        lane_count=query.lane_count,
        lane_width_m=_round_half(query.lane_width_m),
        left=_adjacent(road.adjacent, LaneSide.LEFT),
        right=_adjacent(road.adjacent, LaneSide.RIGHT),
        signal_ahead=road.signal_ahead,
        red_light=query.red_light_prob >= 0.5,
        stop_sign_ahead=road.stop_sign_ahead or query.stop_sign_prob >= 0.5,
        speed_limit_kmh=int(round(road.speed_limit_mps * 3.6 / 10.0) * 10),
        ego_speed=Speed.of(query.ego_speed_mps),
        stopped_for=_stopped_text(query.stopped_for_s),
        stood_long=query.stopped_for_s >= LONG_STOP_S,
        next_command=query.next_command,
        next_command_at=Distance.of(query.next_command_distance_m),
        participants=participants,
        blockage_length_m=blockage,
        queue_ahead=queue,
        vehicles_in_obstruction=in_obstruction,
        offered=tuple(query.offered),
    )


def _blockage(
    participants: list[Participant], gaps: dict[str, float], objects: np.ndarray
) -> tuple[float, int]:
    """(length of the static obstruction that holds the ego, vehicles queued
    in front of the holder) from the listed participants."""
    holder = next((p for p in participants if p.holder), None)
    if holder is None or holder.lane != 0 or not holder.still:
        return 0.0, 0
    ahead = sorted(
        (p for p in participants if p.lane == 0 and p.ahead and not p.holder),
        key=lambda p: gaps[p.label],
    )

    def extent(p: Participant) -> float:
        row = objects[p.row]
        return 2 * _along_half_extent(
            float(row[_COL["yaw_rad"]]),
            float(row[_COL["length_m"]]),
            float(row[_COL["width_m"]]),
        )

    start = gaps[holder.label]
    end = start + extent(holder)
    queue = 0
    for p in ahead:
        if gaps[p.label] < start:
            continue
        if gaps[p.label] - end > CHAIN_GAP_M:
            break
        if p.kind is ActorKind.VEHICLE and p.speed in (Speed.STILL, Speed.CRAWL):
            queue += 1
        elif not p.still:
            break
        end = max(end, gaps[p.label] + extent(p))
    length = end - start
    return max(5.0, math.ceil(length / 5.0) * 5.0), queue


# -- text -------------------------------------------------------------------

_KIND = {
    ActorKind.VEHICLE: ("car", "truck or bus"),
    ActorKind.PEDESTRIAN: ("pedestrian", "group of pedestrians"),
    ActorKind.BICYCLE: ("cyclist", "cyclist"),
    ActorKind.STATIC: (
        "static obstacle (cone, barrier or debris)",
        "long static barrier",
    ),
}

_PASSABILITY = {
    ActorKind.VEHICLE: "a vehicle: it drives on lanes and may start moving",
    ActorKind.PEDESTRIAN: "a person: may step into the road at any time, always yield",
    ActorKind.BICYCLE: "a cyclist: rides on the road, slow, keep a wide berth",
    ActorKind.STATIC: "an object that never moves: pass it or wait",
}

_COMMAND = {
    NavCommand.LEFT: "turn left at the next junction",
    NavCommand.RIGHT: "turn right at the next junction",
    NavCommand.STRAIGHT: "go straight across the next junction",
    NavCommand.LANE_FOLLOW: "follow the road",
    NavCommand.CHANGE_LANE_LEFT: "move to the lane on the left",
    NavCommand.CHANGE_LANE_RIGHT: "move to the lane on the right",
}

_RULE = {
    JunctionRule.SIGNAL: "traffic lights control it",
    JunctionRule.STOP: "you have a stop sign there",
    JunctionRule.PRIORITY: "priority rules apply (no lights, no stop sign for you)",
}


def _lane_line(facts: LaneFacts | None, side: LaneSide) -> str:
    if facts is None:
        return f"- On your {side.value}: no lane (road edge)."
    marking = (
        "a dashed line (may be crossed)"
        if facts.crossable
        else "a solid line (cross it only to pass a stationary obstruction)"
        if not facts.same_direction
        else "a solid line (do not cross)"
    )
    beyond = " More lanes lie beyond it." if facts.more_beyond else ""
    return f"- On your {side.value}: {facts.kind_text}, behind {marking}.{beyond}"


def _where(p: Participant, scene: Scene) -> str:
    along = "ahead" if p.ahead else "behind" if p.behind else "beside you"
    if p.lane == 0:
        return f"{along} in your lane, {p.occupancy.value}"
    if p.lane is None:
        side = p.side.value if p.side is not None else "side"
        return f"{along}, off the road on your {side} (kerb, sidewalk or verge)"
    side_lane = scene.left if p.lane > 0 else scene.right
    if abs(p.lane) == 1 and side_lane is not None:
        return f"{along} in {side_lane.name}"
    side = "left" if p.lane > 0 else "right"
    return f"{along}, {abs(p.lane)} lanes to your {side}"


def _free(width_m: float) -> str:
    return f"about {width_m:g} m" if width_m > 0 else "nothing"


def _participant_line(
    p: Participant, scene: Scene, last: Participant | None = None
) -> str:
    name = _KIND[p.kind][1 if p.large else 0]
    label = p.label
    distance = p.distance.text
    if last is not None:  # a row of like objects, p .. last
        count = int(last.label[1:]) - int(p.label[1:]) + 1
        label = f"{p.label}-{last.label}"
        name = f"{count} x {name}, in a row"
        if last.distance is not p.distance:
            distance = f"{p.distance.text} to {last.distance.text}"
    parts = [f"{label}: {name}", distance, _where(p, scene)]
    if p.lane == 0 and p.occupancy is not Occupancy.FULL:
        parts.append(
            f"leaves {_free(p.free_left_m)} of your lane free on its left "
            f"({p.room_left.value}) and {_free(p.free_right_m)} on its right "
            f"({p.room_right.value})"
        )
    if p.still and p.kind is ActorKind.STATIC:
        parts.append("standing still")
    elif p.still:
        parts.append(f"standing still, facing {p.heading.value}")
    else:
        motion = p.motion.value
        if p.closing is not None:
            motion += f", reaches you in {p.closing.text}"
        parts.append(f"heading {p.heading.value}, {p.speed.text}, {motion}")
    if p.towards_lane:
        parts.append("moving towards your lane")
    if p.in_front and not p.in_path:
        parts.append("straight in front of your car as it stands")
    if p.uncertain:
        parts.append("uncertain detection")
    line = "- " + "; ".join(parts) + "."
    if p.holder:
        line += " This is what holds you."
    return line


def _alike(a: Participant, b: Participant) -> bool:
    """Static objects in the ego lane that one line can describe together."""
    return (
        a.kind is b.kind is ActorKind.STATIC
        and not a.holder
        and not b.holder
        and a.lane == b.lane == 0
        and a.still
        and b.still
        and a.large == b.large
        and a.occupancy is b.occupancy
        and (a.room_left, a.room_right, a.free_left_m, a.free_right_m)
        == (b.room_left, b.room_right, b.free_left_m, b.free_right_m)
        and a.uncertain == b.uncertain
        and a.in_front == b.in_front
    )


def _participant_lines(scene: Scene) -> list[str]:
    lines: list[str] = []
    run: list[Participant] = []
    for p in [*scene.participants, None]:
        if p is not None and run and _alike(run[-1], p):
            run.append(p)
            continue
        if run:
            last = run[-1] if len(run) > 2 else None
            if last is None:
                lines += [_participant_line(q, scene) for q in run]
            else:
                lines.append(_participant_line(run[0], scene, last))
        run = [p] if p is not None else []
    return lines


def render(scene: Scene) -> str:
    """The scene as the prompt's text (pure)."""
    lines = ["Road (from the map):"]
    if scene.in_junction:
        lines.append("- You are inside a junction.")
    elif scene.junction_ahead_m is not None:
        lines.append(
            "- You are on a road; the next junction is about "
            f"{scene.junction_ahead_m:g} m ahead."
        )
    else:
        lines.append("- You are on a road; no junction ahead within sight.")
    if scene.junction_rule in _RULE:
        lines.append(f"- At that junction {_RULE[scene.junction_rule]}.")
    if scene.lane_count > 1:
        lines.append(
            f"- You drive in lane {scene.lane_index + 1} of {scene.lane_count} "
            "of your direction, counted from the right."
        )
    else:
        lines.append("- Your direction has one lane.")
    lines.append(
        f"- Lanes are about {scene.lane_width_m:g} m wide; "
        "your car is about 2 m wide and 4.5 m long."
    )
    lines.append(_lane_line(scene.left, LaneSide.LEFT))
    lines.append(_lane_line(scene.right, LaneSide.RIGHT))
    if scene.signal_ahead or scene.red_light:
        state = "it looks red" if scene.red_light else "it does not look red"
        lines.append(f"- A traffic light ahead: {state}.")
    else:
        lines.append("- No traffic light ahead.")
    lines.append(
        "- A stop sign ahead." if scene.stop_sign_ahead else "- No stop sign ahead."
    )
    if scene.speed_limit_kmh > 0:
        lines.append(f"- Speed limit about {scene.speed_limit_kmh} km/h.")
    lines.append(
        f"- Your route: {_COMMAND[scene.next_command]}"
        + (
            f", {scene.next_command_at.text} ahead."
            if scene.next_command is not NavCommand.LANE_FOLLOW
            else "."
        )
    )
    lines.append("")
    lines.append("You (the ego car):")
    lines.append(f"- Speed: {scene.ego_speed.text}; {scene.stopped_for}.")
    lines.append("")
    lines.append("Participants (from your perception):")
    if scene.participants:
        lines += _participant_lines(scene)
    else:
        lines.append("- None perceived.")
    holder = scene.holder
    lines.append("")
    if holder is None:
        lines.append("What holds you: nothing perceived holds you.")
    else:
        text = f"What holds you: {holder.label}, {_PASSABILITY[holder.kind]}."
        if holder.lane == 0 and holder.still and scene.blockage_length_m > 0:
            text += f" The obstruction is about {scene.blockage_length_m:g} m long."
        if scene.queue_ahead:
            text += (
                f" {scene.queue_ahead} more vehicle(s) stand in your lane "
                "in front of it."
            )
        if scene.vehicles_in_obstruction:
            text += (
                f" {scene.vehicles_in_obstruction} standing vehicle(s) just beyond "
                "it are part of the same obstruction."
            )
        lines.append(text)
    return "\n".join(lines)


def encode_scene(query: SceneQuery) -> str:
    """SceneQuery -> scene text (pure)."""
    return render(describe(query))
