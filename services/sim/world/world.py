"""The world of one route: town, ego, traffic, pedestrians, scenarios,
sensors and the Leaderboard scorer, advanced in fixed 50 ms ticks.

``World`` is pure: it takes controls and returns plain values. The world
service (``services/sim/service.py``) moves those over the bus.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np

from schemas.common import EGO_ID, ActorFlag, VehicleMode
from schemas.route import RouteSpec
from schemas.sim import ActorKind, SignalState
from services.driving.corridor import footprints
from services.driving.geometry import box_corners, point_in_polygon, wrap_angle
from services.driving.kinematics import (
    EGO_LENGTH_M,
    EGO_WHEELBASE_M,
    EGO_WIDTH_M,
    EgoParams,
    bicycle_step,
)
from services.driving.lane_table import LaneTable
from services.driving.right_of_way import (
    Occupancy,
    Occupant,
    add_occupant,
    distance_to_stop_line,
    stopped_at_line,
)
from services.driving.road import Town, signal_phases, signal_timing
from services.driving.route import PlannedRoute, plan_route
from services.sim.scoring import (
    DenseRoute,
    RouteScorer,
    TickSample,
    tail_crosses_stop_line,
)
from services.sim.world.pedestrians import Pedestrians, Walker
from services.sim.world.physics import Physics
from services.sim.world.placement import place_scenarios
from services.sim.world.scenarios import Scenario, build_scenario
from services.sim.world.sensors import Scene, SensorRig, SensorSpec
from services.sim.world.towns import load_town
from services.sim.world.traffic import (
    ActorBoxes,
    EgoPose,
    Traffic,
    TrafficConfig,
    TrafficDecision,
    TrafficInputs,
)

__all__ = [
    "Control",
    "Ego",
    "SensorReading",
    "TruthState",
    "World",
    "WorldConfig",
    "WorldEvent",
]

EGO_COVER_EXCESS_M = 0.1
"""The ego's footprint circles cover its corners, sticking out this much."""
EGO_CLAIM_MPS = 1.0
"""A moving ego claims the junction it approaches: NPCs treat it as granted."""
DISTANCE_LIGHT_M = 15.0
"""Red lights whose stop line is this close are checked (LB1.0 RunningRedLightTest)."""
STOP_PROXIMITY_M = 50.0
"""Stop signs this close can target the ego (LB1.0 RunningStopTest)."""
OUT_OF_LANE_M = 1.3
"""Allowed distance beyond a lane edge (LB1.0 ALLOWED_OUT_DISTANCE)."""
WRONG_WAY_RAD = math.radians(120.0)
"""A lane heading this far from the ego's counts as the opposite direction."""


@dataclass(frozen=True)
class _RoadsideProp:
    label: str
    length_m: tuple[float, float]
    width_m: float
    colour: tuple[float, float, float]
    along_road: bool


# the sizes and colours of the scenarios' props (scenarios.py)
_ROADSIDE_PROPS = (
    _RoadsideProp("static.triangle", (0.5, 0.5), 0.5, (1.0, 0.3, 0.0), True),
    _RoadsideProp("static.cone", (0.45, 0.45), 0.45, (1.0, 0.45, 0.0), False),
    _RoadsideProp("static.barrier", (1.5, 2.8), 0.4, (1.0, 0.55, 0.0), True),
)


@dataclass(frozen=True)
class WorldConfig:
    """World settings (the sim service's config embeds these)."""

    dt_s: float = 0.05
    sensors: SensorSpec = field(default_factory=SensorSpec)
    parked_fraction: float = 0.35
    """Share of kerb parking spots holding a car."""
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    """How NPC vehicles drive."""


@dataclass(frozen=True)
class Control:
    """Ego actuation: steer in [-1, 1] (+1 full left), throttle and brake in [0, 1]."""

    steer: float = 0.0
    throttle: float = 0.0
    brake: float = 0.0


@dataclass
class Ego:
    x: float
    y: float
    yaw: float
    v: float = 0.0
    delta: float = 0.0
    """Applied road-wheel angle [rad]."""
    length: float = EGO_LENGTH_M
    width: float = EGO_WIDTH_M
    applied: Control = field(default_factory=Control)


@dataclass(frozen=True)
class WorldEvent:
    """Something to report on ``sim/events``."""

    kind: str
    message: str
    infraction: str | None = None
    x_m: float | None = None
    y_m: float | None = None
    detail: dict[str, str | float | int | bool] = field(default_factory=dict)


@dataclass
class SensorReading:
    """What the ego's sensors report (values for a SensorFrame)."""

    bev: np.ndarray
    cameras: list[np.ndarray]
    speed_mps: float
    gnss: tuple[float, float, float]


@dataclass
class TruthState:
    """Privileged state (values for a WorldTruth)."""

    ids: np.ndarray
    kinds: np.ndarray
    states: np.ndarray
    lanes: np.ndarray
    lane_s: np.ndarray
    flags: np.ndarray
    next_lanes: np.ndarray
    signal_states: np.ndarray
    ego_lane: int
    ego_lane_s: float


class World:
    """One route's world, from route start to route end."""

    def __init__(
        self,
        spec: RouteSpec,
        *,
        seed: int = 0,
        config: WorldConfig | None = None,
        index: int = 0,
    ) -> None:
        self.config = config or WorldConfig()
        self.dt = self.config.dt_s
        self.spec = spec
        self.town: Town = load_town(spec.town, spec.town_seed)
        self.route: PlannedRoute = plan_route(self.town, spec)
        self.table = LaneTable(self.town)
        seq = np.random.SeedSequence([seed, zlib.crc32(spec.id.encode())])
        rng_traffic, rng_peds, rng_sensors, rng_scen, rng_noise = (
            np.random.default_rng(s) for s in seq.spawn(5)
        )
        self.scenario_rng = rng_scen
        self._noise_rng = rng_noise
        self._next_aid = 100
        self.t = 0.0
        self.tick = 0
        self._actors_now: dict[str, np.ndarray] | None = None
        """The actors as they stand (None once a host method moved them)."""
        self._prepared: tuple[TrafficDecision, np.ndarray] | None = None
        """This tick's NPC decisions and the vehicles walkers see (prepare)."""
        start = self.route.dense[0]
        self.ego = Ego(float(start[0]), float(start[1]), self.route.heading_at(0.5))
        self._prev_pose = (self.ego.x, self.ego.y, self.ego.yaw)
        self.traffic = Traffic(
            self.town,
            self.table,
            rng_traffic,
            self._new_id,
            config=self.config.traffic,
        )
        self.peds = Pedestrians(self.town, rng_peds)
        self.props: list[dict] = []
        self._static_dirty = True
        self._forced: dict[int, tuple[SignalState, float]] = {}
        self._noise: tuple[float, float, float] = (0.0, 0.0, -1.0)
        self.scorer = RouteScorer(
            spec.id, index, DenseRoute.from_polyline(self.route.dense)
        )
        self.progress_m = 0.0
        self.ended: str | None = None
        self.sensors = SensorRig(self.town, self.config.sensors, rng_sensors)
        self._next_conn = self._next_connector_of_lane()
        self.ego_lane, self.ego_s = -1, 0.0
        self._ego_stopped_at = math.nan
        """When the ego stopped at the stop line of its lane (NaN: not yet)."""
        self._ego_still_s = 0.0
        """How long the ego has waited on its lane (see _ego_waiting)."""
        self._ego_wait_lane = -1
        self._locate_ego()
        self.scenarios: list[Scenario] = [
            build_scenario(s, i) for i, s in enumerate(spec.scenarios)
        ]
        spots = place_scenarios(
            self.town,
            self.route,
            [(s.kind, s.params, s.spec.trigger_m) for s in self.scenarios],
        )
        for scenario, spot in zip(self.scenarios, spots, strict=True):
            scenario.place(spot)
            if scenario.spot is not None:
                scenario.setup(self)
        self._update_statics()
        self._populate()
        self.physics = Physics(self.town.buildings)
        for stop in self.town.stop_signs:
            self.physics.add_trigger(f"stop-{stop.id}", stop.trigger)
        self._posts = self._post_boxes()
        self._scene_static = self._static_scene()
        self._signal_timing = signal_timing(self.town.signal_groups)
        self._signals = self._signal_states()
        self._stop_target: int | None = None
        self._stop_centres = np.array(
            [s.trigger.mean(axis=0) for s in self.town.stop_signs]
        ).reshape(-1, 2)
        self._lines = [
            (g.id, line) for g in self.town.signal_groups for line in g.stop_lines
        ]
        self._line_mid = np.array(
            [line.mean(axis=0) for _, line in self._lines]
        ).reshape(-1, 2)
        self.events: list[WorldEvent] = []

    # -- ids and spawning ------------------------------------------------------------
    def _new_id(self) -> int:
        self._next_aid += 1
        return self._next_aid

    def spawn_vehicle(
        self,
        lane: int,
        s: float,
        *,
        v: float = 0.0,
        flags: ActorFlag | None = None,
        mode: VehicleMode = VehicleMode.DRIVE,
        lateral_m: float = 0.0,
    ) -> int:
        """Place a (scenario) vehicle on ``lane`` at ``s``; returns its actor id."""
        aid = self._new_id()
        self.traffic.add(aid, lane, s, v=v, flags=flags, mode=mode, lateral_m=lateral_m)
        self._actors_now = None
        if flags is not None and flags & ActorFlag.STATIC:
            self._static_dirty = True
        return aid

    def _slot(self, aid: int) -> int | None:
        return self.traffic.slot_of(aid)

    def override_speed(self, aid: int, speed_mps: float | None) -> None:
        """Cap a vehicle's desired speed (None: back to its lane's limit)."""
        slot = self._slot(aid)
        if slot is not None:
            self.traffic.override_speed(slot, speed_mps)

    def override_accel(self, aid: int, accel_mps2: float | None) -> None:
        """Impose a vehicle's acceleration (None: back to car following)."""
        slot = self._slot(aid)
        if slot is not None:
            self.traffic.override_accel(slot, accel_mps2)

    def release(self, aid: int) -> None:
        """Let a parked or stalled vehicle drive on."""
        slot = self._slot(aid)
        if slot is not None:
            self.traffic.release(slot)
            self._static_dirty = True
            self._actors_now = None

    def set_route(self, aid: int, lanes: list[int]) -> None:
        """Make a vehicle take ``lanes`` next."""
        slot = self._slot(aid)
        if slot is not None:
            self.traffic.set_route(slot, lanes)

    def vehicle_speed(self, aid: int) -> float | None:
        """A vehicle's speed (None once it has left the world)."""
        slot = self._slot(aid)
        return None if slot is None else float(self.traffic.v[slot])

    @property
    def ego_speed_mps(self) -> float:
        return self.ego.v

    def spawn_walker_scripted(
        self,
        path: np.ndarray,
        speed_mps: float,
        start_s: float,
        kind: ActorKind = ActorKind.PEDESTRIAN,
    ) -> Walker:
        self._actors_now = None
        return self.peds.add_scripted(
            self._new_id(), path, speed_mps, start_s, kind=kind
        )

    def add_prop(
        self,
        x: float,
        y: float,
        yaw: float,
        length: float,
        width: float,
        colour: tuple[float, float, float],
        label: str,
    ) -> int:
        aid = self._new_id()
        self.props.append(
            {
                "id": aid,
                "x": x,
                "y": y,
                "yaw": yaw,
                "length": length,
                "width": width,
                "colour": np.array(colour, np.float32),
                "label": label,
            }
        )
        self._static_dirty = True
        self._actors_now = None
        return aid

    def _update_statics(self) -> None:
        """Tell traffic which actors are static obstacles and which lanes they block."""
        tr = self.traffic
        static = np.flatnonzero(tr.active & ((tr.flags & ActorFlag.STATIC) != 0))
        tr.static_ids = {int(tr.aid[i]) for i in static} | {
            int(p["id"]) for p in self.props
        }
        blocked = {int(tr.lane[i]) for i in static if tr.lane[i] >= 0}
        for p in self.props:
            for lane_id, _s, _off, dist in self.town.index.nearby(p["x"], p["y"], 4.0):
                if (
                    dist < self.town.lanes[lane_id].width_m / 2
                    and not self.town.lanes[lane_id].is_connector
                ):
                    blocked.add(lane_id)
        tr.blocked_lanes = blocked

    def spot_free(self, lane: int, s: float, clearance_m: float) -> bool:
        """Whether no actor (the ego, vehicles, walkers, props) stands within
        ``clearance_m`` of a lane position (buildings beside the road do not
        count: the lane itself is clear of them)."""
        p = self.town.lanes[lane].position(s)
        others = self._all_xy()
        return bool(
            np.min(np.hypot(others[:, 0] - p[0], others[:, 1] - p[1])) >= clearance_m
        )

    def _all_xy(self) -> np.ndarray:
        parts = [self.traffic.positions(), np.array([[self.ego.x, self.ego.y]])]
        if self.peds.walkers:
            parts.append(self.peds.states()[:, :2])
        if self.props:
            parts.append(np.array([[p["x"], p["y"]] for p in self.props]))
        return np.vstack(parts)

    def _populate(self) -> None:
        traffic = self.spec.traffic
        rng = self.traffic.rng
        spots = self.town.parking_spots
        if spots:
            count = traffic.parked or int(len(spots) * self.config.parked_fraction)
            chosen = rng.choice(len(spots), size=min(count, len(spots)), replace=False)
            start = np.array([self.ego.x, self.ego.y])
            placed = self._all_xy()  # the ego and what scenarios placed
            for k in sorted(int(c) for c in chosen):
                x, y, yaw = spots[k]
                if math.hypot(x - start[0], y - start[1]) < 8.0:
                    continue
                # keep the kerb beside a scenario's props, cars and walkers free
                if np.min(np.hypot(placed[:, 0] - x, placed[:, 1] - y)) < 6.0:
                    continue
                slot = self.traffic.add(
                    self._new_id(),
                    0,
                    0.0,
                    mode=VehicleMode.PARKED,
                    flags=ActorFlag.STATIC,
                    pose=(x, y, yaw),
                    length=float(rng.uniform(4.2, 4.9)),
                )
                self.traffic.lane[slot] = -1
        if traffic.props:
            self._roadside_props(traffic.props, rng)
        ego_xy = np.array([self.ego.x, self.ego.y])
        for _ in range(traffic.vehicles):
            spot = self.traffic.spawn_point(self._all_xy(), ego_xy, 30.0)
            if spot is None:
                break
            lane = self.town.lanes[spot[0]]
            self.traffic.add(
                self._new_id(),
                spot[0],
                spot[1],
                v=0.5 * lane.speed_limit_mps,
                background=True,
            )
        for _ in range(traffic.pedestrians):
            if self.peds.add_background(self._new_id()) is None:
                break

    def _roadside_props(self, count: int, rng: np.random.Generator) -> None:
        """Up to ``count`` props beside the route: two in three on the kerbs
        (just outside the right edge of outer lanes), the others on the
        road surface of lanes the route never takes, each clear of
        buildings and placed actors, and never on the ego's way.

        They are there to be seen, so that the props of a scenario are not
        the first static objects a learned planner meets, on the kerb or
        on the road. A prop on a lane closes it to traffic as any static
        obstacle does (cars route round it, or leave the road behind it).
        """
        town = self.town
        route_lanes = set(self.route.lane_ids)
        lanes = [
            lane
            for lane in town.driving_lanes()
            if not lane.is_connector and lane.length > 20.0
        ]
        outer = [lane for lane in lanes if lane.right_id < 0]
        # nor the lanes beside the route's in its own direction: it may need them
        beside = {
            lane.left_id
            for lane in lanes
            if lane.id in route_lanes and lane.left_same_direction
        } | {
            lane.right_id
            for lane in lanes
            if lane.id in route_lanes and lane.right_same_direction
        }
        off_route = [lane for lane in lanes if lane.id not in route_lanes | beside]
        # lanes are drawn by length
        by_length = [
            np.array([lane.length for lane in pool]) for pool in (outer, off_route)
        ]
        p_outer, p_off_route = (w / w.sum() if len(w) else w for w in by_length)
        start = np.array([self.ego.x, self.ego.y])
        for _ in range(4 * count):
            if count == 0:
                break
            on_road = bool(off_route) and rng.random() < 1 / 3
            pool, p = (off_route, p_off_route) if on_road else (outer, p_outer)
            if not pool:
                continue
            lane = pool[int(rng.choice(len(pool), p=p))]
            s = float(rng.uniform(8.0, lane.length - 8.0))
            kind = _ROADSIDE_PROPS[int(rng.integers(len(_ROADSIDE_PROPS)))]
            length = float(rng.uniform(*kind.length_m))
            h = lane.heading_at(s)
            reach = max(length, kind.width_m) / 2
            if on_road:
                room = max(lane.width_m / 2 - reach, 0.0)
                out = float(rng.uniform(-room, room))
            else:
                out = (
                    lane.width_m / 2 + kind.width_m / 2 + float(rng.uniform(0.15, 0.9))
                )
            c = lane.position(s) + out * np.array([math.sin(h), -math.cos(h)])
            x, y = float(c[0]), float(c[1])
            placed = self._all_xy()
            # the lanes it stands on (or beside): on the road only its own
            # lane and others off the route, never a junction's
            touched = [
                town.lanes[lid]
                for lid, _s, _off, dist in town.index.nearby(x, y, 6.0)
                if dist < town.lanes[lid].width_m / 2 + reach + 0.1
            ]
            if (
                math.hypot(x - start[0], y - start[1]) < 10.0
                or np.min(np.hypot(placed[:, 0] - x, placed[:, 1] - y)) < 4.0
                or any(
                    point_in_polygon(np.array([[x, y]]), b)[0] for b in town.buildings
                )
                or any(
                    not on_road
                    or t.is_connector
                    or t.id in route_lanes
                    or t.id in beside
                    for t in touched
                )
            ):
                continue
            yaw = h if kind.along_road else float(rng.uniform(-math.pi, math.pi))
            self.add_prop(x, y, yaw, length, kind.width_m, kind.colour, kind.label)
            count -= 1
        self._update_statics()

    def _next_connector_of_lane(self) -> dict[int, int]:
        """The connector the route takes next from each of its lanes."""
        out: dict[int, int] = {}
        ids = self.route.lane_ids
        for k, lane in enumerate(ids):
            for nxt in ids[k:]:
                if self.town.lanes[nxt].is_connector:
                    out.setdefault(lane, nxt)
                    break
        return out

    def control_noise(
        self, steer_std: float, throttle_std: float, duration_s: float
    ) -> None:
        self._noise = (steer_std, throttle_std, self.t + duration_s)

    def force_green(self, group: int, duration_s: float) -> None:
        """Hold a signal group green (its junction's other phases red)."""
        town = self.town
        g = town.signal_groups[group]
        until = self.t + duration_s
        for other in town.signal_groups:
            if other.junction_id == g.junction_id:
                same = math.isclose(other.green_start_s, g.green_start_s)
                self._forced[other.id] = (
                    SignalState.GREEN if same else SignalState.RED,
                    until,
                )

    # -- per-tick pieces ---------------------------------------------------------------
    def _signal_states(self) -> np.ndarray:
        """Lamp state of every group now (forced phases included); also notes
        how long each keeps its state in ``self._signal_left``."""
        states, left = signal_phases(self.t, self._signal_timing)
        for gid, (state, until) in list(self._forced.items()):
            if self.t < until:
                states[gid] = int(state)
                left[gid] = until - self.t
            else:
                del self._forced[gid]
        self._signal_left = left
        return states

    def _locate_ego(self) -> None:
        self._near_ego = self.town.index.nearby(self.ego.x, self.ego.y, 6.0)
        found = self.town.locate(
            self.ego.x, self.ego.y, self.ego.yaw, near=self._near_ego
        )
        lane = -1 if found is None else found[0]
        if lane != self.ego_lane:
            self._ego_stopped_at = math.nan
        if found is None:
            self.ego_lane, self.ego_s = -1, 0.0
            return
        self.ego_lane, self.ego_s = found[0], found[1]
        if (
            math.isnan(self._ego_stopped_at)
            and self.ego_lane in self.town.stop_of_lane
            and stopped_at_line(
                self.ego.v,
                distance_to_stop_line(
                    self.town, self.ego_lane, self.ego_s, self.ego.length
                ),
            )
        ):
            self._ego_stopped_at = self.t

    def _post_boxes(self) -> np.ndarray:
        posts = [lamp[:2] for g in self.town.signal_groups for lamp in g.lamps]
        posts += [s.sign[:2] for s in self.town.stop_signs]
        if not posts:
            return np.zeros((0, 4, 2))
        p = np.array(posts)
        return box_corners(
            p[:, 0],
            p[:, 1],
            np.zeros(len(p)),
            np.full(len(p), 0.3),
            np.full(len(p), 0.3),
        )

    def _static_scene(self) -> Scene:
        buildings = [b for b in self.town.buildings if len(b) == 4]
        parts = []
        if buildings:
            parts.append(
                Scene.boxes(
                    np.array(buildings),
                    np.full((len(buildings), 3), (0.55, 0.45, 0.4)),
                    True,
                )
            )
        if len(self._posts):
            parts.append(
                Scene.boxes(
                    self._posts, np.full((len(self._posts), 3), (0.3, 0.3, 0.3)), True
                )
            )
        if self.props:
            corners = box_corners(
                np.array([p["x"] for p in self.props]),
                np.array([p["y"] for p in self.props]),
                np.array([p["yaw"] for p in self.props]),
                np.array([p["length"] for p in self.props]),
                np.array([p["width"] for p in self.props]),
            )
            parts.append(
                Scene.boxes(corners, np.array([p["colour"] for p in self.props]), True)
            )
        self._static_dirty = False
        return (
            Scene.join(*parts)
            if parts
            else Scene.boxes(np.zeros((0, 4, 2)), np.zeros((0, 3)), True)
        )

    def _actors(self) -> dict[str, np.ndarray]:
        """Every dynamic actor and prop as flat arrays (ego first)."""
        tr = self.traffic
        idx = np.flatnonzero(tr.active)
        walkers = self.peds.walkers
        props = self.props
        first_walker = 1 + len(idx)
        first_prop = first_walker + len(walkers)
        ids = np.empty(first_prop + len(props), dtype=np.int64)
        kinds = np.empty_like(ids)
        ids[0], kinds[0] = EGO_ID, int(ActorKind.VEHICLE)
        ids[1:first_walker], kinds[1:first_walker] = tr.aid[idx], tr.kind[idx]
        # x, y, yaw, v, length, width: one row each
        cols = np.empty((6, len(ids)))
        e = self.ego
        cols[:, 0] = (e.x, e.y, e.yaw, e.v, e.length, e.width)
        for row, values in zip(
            cols, (tr.x, tr.y, tr.yaw, tr.v, tr.length, tr.width), strict=True
        ):
            values.take(idx, out=row[1:first_walker])
        if walkers:
            ids[first_walker:first_prop] = [w.aid for w in walkers]
            kinds[first_walker:first_prop] = [int(w.kind) for w in walkers]
            cols[:, first_walker:first_prop] = np.array(
                [[w.x, w.y, w.yaw, w.v, w.length_m, w.width_m] for w in walkers],
                dtype=float,
            ).T
        if props:
            ids[first_prop:] = [p["id"] for p in props]
            kinds[first_prop:] = int(ActorKind.STATIC)
            cols[:, first_prop:] = np.array(
                [
                    [p["x"], p["y"], p["yaw"], 0.0, p["length"], p["width"]]
                    for p in props
                ],
                dtype=float,
            ).T
        x, y, yaw, v, length, width = cols
        return {
            "ids": ids,
            "kinds": kinds,
            "x": x,
            "y": y,
            "yaw": yaw,
            "v": v,
            "length": length,
            "width": width,
            "slots": idx,
        }

    def _occupancy(self) -> Occupancy:
        tr = self.traffic
        occ: Occupancy = {}
        idx = np.flatnonzero(tr.active & (tr.lane >= 0))
        lateral = tr.lateral[idx].tolist()
        for here, off in zip(tr.occupants(idx), lateral, strict=True):
            add_occupant(occ, self.town, here, off)
        if self.ego_lane >= 0:
            e = self.ego
            add_occupant(
                occ,
                self.town,
                Occupant(
                    EGO_ID,
                    self.ego_lane,
                    self.ego_s,
                    e.v,
                    e.length,
                    next_lane=self._next_conn.get(self.ego_lane, -1),
                    granted=e.v > EGO_CLAIM_MPS,
                    stopped_at_s=self._ego_stopped_at,
                    standing_s=self._ego_still_s,
                ),
            )
        return occ

    # -- the tick ----------------------------------------------------------------------
    def prepare(self) -> None:
        """The half of a tick that needs no control: scenarios act, the
        lamps change and every NPC driver decides how it drives, all on the
        world as it stands now.

        NPCs so never react to the ego's control of the same tick, as under
        CARLA's traffic manager, which plans the NPCs on each tick's
        snapshot while the ego agent computes its own control. A service
        calls it while it waits for that control (nothing here depends on
        it); :meth:`step` calls it when nobody has. Calling it again before
        the next :meth:`step` does nothing.
        """
        if self.ended is not None or self._prepared is not None:
            return
        self.events = []
        for scenario in self.scenarios:
            if not scenario.fired and self.progress_m >= scenario.trigger_m:
                scenario.fired = True
                if scenario.spot is None:
                    message = f"{scenario.id} skipped: {scenario.skipped}"
                else:
                    scenario.trigger(self)
                    shift = scenario.spot.shift_m
                    message = f"{scenario.id} triggered" + (
                        f" (moved {shift:+.1f} m to a valid spot)"
                        if abs(shift) > 0.05
                        else ""
                    )
                self.events.append(
                    WorldEvent("scenario_triggered", message, detail=scenario.record())
                )
            if scenario.fired and not scenario.done:
                scenario.update(self)
        if self._static_dirty:
            self._scene_static = self._static_scene()
            self._update_statics()
        self._signals = self._signal_states()
        # as the last step left them, unless a scenario moved them since
        actors = self._current_actors()
        self._actors_now = actors
        cols = [actors[k] for k in ("ids", "x", "y", "yaw", "v", "length", "width")]
        # NPCs see the ego's whole box, corners too: it may stand at any angle
        # across their path (in a junction, mid-pass), unlike cars in lanes
        ego_feet = footprints(*(c[:1] for c in cols), cover_excess_m=EGO_COVER_EXCESS_M)
        e = self.ego
        avoid = [self.peds.states()[:, :2]] if self.peds.walkers else []
        if self.props:
            avoid.append(np.array([[p["x"], p["y"]] for p in self.props]))
        decision = self.traffic.decide(
            TrafficInputs(
                dt_s=self.dt,
                t_s=self.t,
                ego_feet=ego_feet,
                boxes=ActorBoxes(*(c[1:] for c in cols)),
                occupancy=self._occupancy(),
                signal_states=self._signals,
                signal_left_s=self._signal_left,
                ego=EgoPose(e.x, e.y, e.yaw, e.v),
                avoid_xy=np.vstack(avoid) if avoid else np.zeros((0, 2)),
            )
        )
        kinds = actors["kinds"]
        vehicles = np.column_stack(
            (actors["x"], actors["y"], actors["yaw"], actors["v"])
        )[(kinds == int(ActorKind.VEHICLE)) | (kinds == int(ActorKind.BICYCLE))]
        self._prepared = (decision, vehicles)

    def step(self, control: Control) -> list[WorldEvent]:
        """Apply ``control`` for one tick and advance everything (after
        :meth:`prepare`, which it calls if nobody has)."""
        if self.ended is not None:
            return []
        self.prepare()
        assert self._prepared is not None
        decision, vehicles = self._prepared
        self._prepared = None
        dt = self.dt
        self._apply_control(control)
        self._locate_ego()
        self._ego_waiting()
        self.traffic.advance(decision)
        self.peds.step(dt, self.t, self._signals, vehicles)
        actors = self._actors()
        self._actors_now = actors
        self.physics.sync(
            actors["ids"],
            actors["kinds"],
            actors["x"],
            actors["y"],
            actors["yaw"],
            actors["length"],
            actors["width"],
            EGO_ID,
        )
        contacts = self.physics.step(dt)
        self.t += dt
        self.tick += 1
        self._score(contacts)
        self._prev_pose = (self.ego.x, self.ego.y, self.ego.yaw)
        return self.events

    def _ego_waiting(self) -> None:
        """Count how long the ego has waited on its lane: slower than
        standing speed (edging up to the line is waiting too), and kept
        while it pulls away on that lane, so a driver let in after a long
        wait does not lose its turn by starting."""
        if self.ego_lane != self._ego_wait_lane:
            self._ego_wait_lane, self._ego_still_s = self.ego_lane, 0.0
        if self.ego.v < self.config.traffic.right_of_way.standing_mps:
            self._ego_still_s += self.dt

    def _apply_control(self, control: Control) -> None:
        e, p, dt = self.ego, EgoParams, self.dt
        steer, throttle = control.steer, control.throttle
        std_s, std_t, until = self._noise
        if self.t < until:
            steer += float(self._noise_rng.normal(0.0, std_s))
            throttle += float(self._noise_rng.normal(0.0, std_t))
        # min(max()) is np.clip for a float, signed zeros and NaN alike
        steer = float(min(max(steer, -1.0), 1.0))
        throttle = float(min(max(throttle, 0.0), 1.0))
        brake = float(min(max(control.brake, 0.0), 1.0))
        e.applied = Control(steer, throttle, brake)
        e.delta += (steer * p.max_steer_rad - e.delta) * min(dt / p.steer_tau_s, 1.0)
        accel = (
            throttle * p.max_accel_mps2 * max(0.0, 1.0 - e.v / p.top_speed_mps)
            - brake * p.max_brake_mps2
        )
        accel -= p.drag_per_mps * e.v
        if e.v <= 0.0 and accel < 0.0:
            accel = 0.0
        x, y, yaw, v = bicycle_step(
            np.array([e.x]),
            np.array([e.y]),
            np.array([e.yaw]),
            np.array([e.v]),
            np.array([e.delta]),
            np.array([accel]),
            EGO_WHEELBASE_M,
            dt,
        )
        e.x, e.y, e.yaw, e.v = float(x[0]), float(y[0]), float(yaw[0]), float(v[0])

    # -- infractions and score ---------------------------------------------------------
    def _red_light_crossed(self) -> str | None:
        if not self._lines:
            return None
        px, py, pyaw = self._prev_pose
        e = self.ego
        near = np.flatnonzero(
            np.hypot(self._line_mid[:, 0] - e.x, self._line_mid[:, 1] - e.y)
            <= DISTANCE_LIGHT_M
        )
        for k in near:
            gid, line = self._lines[int(k)]
            if self._signals[gid] != int(SignalState.RED):
                continue
            if tail_crosses_stop_line(
                e.x, e.y, e.yaw, px, py, pyaw, e.length / 2, line[0], line[1]
            ):
                return f"light-{gid}"
        return None

    def _stop_sign_state(self) -> tuple[str | None, bool]:
        if not len(self._stop_centres):
            return None, False
        e = self.ego
        d = np.hypot(self._stop_centres[:, 0] - e.x, self._stop_centres[:, 1] - e.y)
        near = np.flatnonzero(d < STOP_PROXIMITY_M)
        if len(near) == 0 or self.ego_lane < 0:
            return None, False
        lane = self.town.lanes[self.ego_lane]
        if abs(float(wrap_angle(lane.heading_at(self.ego_s) - e.yaw))) > math.pi / 2:
            return None, False
        ahead = lane.centre.position(
            np.linspace(self.ego_s, min(self.ego_s + 20.0, lane.length), 21)
        )
        probe = np.vstack(([e.x, e.y], ahead))
        for k in near:
            stop = self.town.stop_signs[int(k)]
            if point_in_polygon(probe, stop.trigger).any():
                tag = f"stop-{stop.id}"
                return tag, tag in self.physics.triggers_at(e.x, e.y)
        return None, False

    def _lane_flags(self) -> tuple[bool, bool]:
        e = self.ego
        near = self._near_ego
        if not near:
            return True, False
        lane_id, s, _off, dist = near[0]
        lane = self.town.lanes[lane_id]
        outside = dist > lane.width_m / 2 + OUT_OF_LANE_M
        in_junction = any(
            self.town.lanes[n[0]].is_connector
            and n[3] < self.town.lanes[n[0]].width_m / 2
            for n in near
        )
        wrong = False
        if not in_junction and not lane.is_connector and dist < lane.width_m / 2:
            wrong = abs(float(wrap_angle(lane.heading_at(s) - e.yaw))) > WRONG_WAY_RAD
        return outside, wrong

    def _score(self, contacts: list) -> None:
        outside, wrong = self._lane_flags()
        stop_id, in_stop = self._stop_sign_state()
        sample = TickSample(
            sim_time_s=self.t,
            x_m=self.ego.x,
            y_m=self.ego.y,
            yaw_rad=self.ego.yaw,
            speed_mps=self.ego.v,
            outside_driving_lanes=outside,
            wrong_lane=wrong,
            collisions=[(c.other_id, c.other_kind, c.label) for c in contacts],
            red_light_crossed=self._red_light_crossed(),
            targeted_stop_id=stop_id,
            in_stop_trigger=in_stop,
        )
        before = len(self.scorer.infractions)
        status = self.scorer.update(sample)
        self.progress_m = self.scorer.progress_m
        for inf in self.scorer.infractions[before:]:
            self.events.append(
                WorldEvent(
                    "infraction",
                    inf.message,
                    infraction=str(inf.kind),
                    x_m=inf.x_m,
                    y_m=inf.y_m,
                )
            )
        if status is not None:
            self.ended = status
            self.events.append(WorldEvent("route_ended", status))

    # -- outputs -----------------------------------------------------------------------
    def dynamic_scene(self, actors: dict[str, np.ndarray]) -> Scene:
        """Boxes of every moving actor but the ego (props are in the static scene)."""
        keep = actors["ids"] != EGO_ID
        keep &= actors["kinds"] != int(ActorKind.STATIC)
        colours = (
            actors["colours"] if "colours" in actors else self._actor_colours(actors)
        )
        return Scene.oriented_boxes(
            actors["x"][keep],
            actors["y"][keep],
            actors["yaw"][keep],
            actors["length"][keep],
            actors["width"][keep],
            colours[keep],
            False,
        )

    def _actor_colours(self, actors: dict[str, np.ndarray]) -> np.ndarray:
        tr = self.traffic
        parts = [np.zeros((1, 3), np.float32), tr.colour[actors["slots"]]]
        if self.peds.walkers:
            parts.append(np.array([w.colour for w in self.peds.walkers], np.float32))
        if self.props:
            parts.append(np.array([p["colour"] for p in self.props], np.float32))
        return np.concatenate(parts)

    def _current_actors(self) -> dict[str, np.ndarray]:
        return self._actors_now if self._actors_now is not None else self._actors()

    def read_sensors(self) -> SensorReading:
        """The ego's sensors now (advances the LiDAR history)."""
        actors = self._current_actors()
        e = self.ego
        spec = self.config.sensors
        radius = max(spec.lidar_range_m, spec.camera_range_m + spec.camera_forward_m)
        # the boxes of dynamic_scene, of the actors near enough to be seen
        keep = np.hypot(actors["x"] - e.x, actors["y"] - e.y) < radius + 10.0
        keep &= actors["ids"] != EGO_ID
        keep &= actors["kinds"] != int(ActorKind.STATIC)
        boxes = {k: actors[k][keep] for k in ("x", "y", "yaw", "length", "width")}
        boxes["colours"] = self._actor_colours(actors)[keep]
        bev, cams = self.sensors.sense(
            e.x, e.y, e.yaw, self._scene_static, radius, boxes, self._signals
        )
        return SensorReading(
            bev=bev,
            cameras=cams,
            speed_mps=e.v,
            gnss=self.sensors.gnss(e.x, e.y, e.yaw),
        )

    def truth(self) -> TruthState:
        actors = self._current_actors()
        keep = actors["ids"] != EGO_ID
        tr = self.traffic
        slots = actors["slots"]
        n_walk = len(self.peds.walkers)
        n_prop = len(self.props)
        lanes = np.concatenate((tr.lane[slots], np.full(n_walk + n_prop, -1))).astype(
            np.int32
        )
        lane_s = np.concatenate((tr.s[slots], np.zeros(n_walk + n_prop))).astype(
            np.float32
        )
        flags = np.concatenate(
            (tr.flags[slots], np.zeros(n_walk), np.full(n_prop, int(ActorFlag.STATIC)))
        ).astype(np.uint8)
        next_lanes = np.concatenate(
            (tr.path[slots, 0], np.full(n_walk + n_prop, -1))
        ).astype(np.int32)
        states = np.column_stack(
            (
                actors["x"],
                actors["y"],
                actors["yaw"],
                actors["v"],
                actors["length"],
                actors["width"],
            )
        )[keep].astype(np.float32)
        return TruthState(
            ids=actors["ids"][keep].astype(np.int32),
            kinds=actors["kinds"][keep].astype(np.uint8),
            states=states,
            lanes=lanes,
            lane_s=lane_s,
            flags=flags,
            next_lanes=next_lanes,
            signal_states=self._signals.copy(),
            ego_lane=self.ego_lane,
            ego_lane_s=self.ego_s,
        )
