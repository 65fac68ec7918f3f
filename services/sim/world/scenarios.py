"""Scenario instances along a route (Leaderboard 1.0 scenarios 1-10 plus
the edge cases that stall an end-to-end planner).

Each scenario places what must be visible from afar when the route is
loaded (``setup``) and starts its action once the ego reaches its trigger
distance along the route (``trigger``), as the Leaderboard's
``ScenarioTriggerer`` does (``research/leaderboard.md`` §2). Where it goes
is decided first by the placement rules (:mod:`.placement`): the nearest
spot to the requested trigger where its situation can arise; the shift
is recorded, and a scenario with no such spot is skipped. Behaviour
numbers follow the scenario_runner classes where they exist (lead car
25 m ahead braking hard, pedestrian crossing from behind a prop, oncoming
car at 5.56 m/s, ...). All randomness comes from the world's scenario
generator, so a seed fixes every scenario.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np

from schemas.common import ActorFlag, VehicleMode
from schemas.route import ScenarioSpec, ScenarioType
from schemas.sim import ActorKind, TurnKind
from services.driving.control import STOP_DECEL_MPS2, can_stop
from services.driving.kinematics import EGO_LENGTH_M
from services.driving.road import Town
from services.driving.route import DENSE_SPACING_M, PlannedRoute
from services.sim.world.pedestrians import Walker
from services.sim.world.placement import NoSpot, Spot

__all__ = ["SCENARIO_CLASSES", "Scenario", "ScenarioHost", "build_scenario"]


class ScenarioHost(Protocol):
    """What a scenario may see and do in the world (and nothing more)."""

    town: Town
    route: PlannedRoute
    t: float
    progress_m: float

    @property
    def ego_speed_mps(self) -> float: ...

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
        """Place a vehicle; returns its actor id."""
        ...

    def override_speed(self, aid: int, speed_mps: float | None) -> None: ...

    def override_accel(self, aid: int, accel_mps2: float | None) -> None: ...

    def release(self, aid: int) -> None:
        """Let a parked or stalled vehicle drive on."""
        ...

    def set_route(self, aid: int, lanes: list[int]) -> None: ...

    def vehicle_speed(self, aid: int) -> float | None:
        """A vehicle's speed, None once it has left."""
        ...

    def force_green(self, group: int, duration_s: float) -> None:
        """Hold a signal group green (the other phases of its junction red)."""
        ...

    def add_prop(
        self,
        x: float,
        y: float,
        yaw: float,
        length: float,
        width: float,
        colour: tuple[float, float, float],
        label: str,
    ) -> int: ...

    def spawn_walker_scripted(
        self,
        path: np.ndarray,
        speed_mps: float,
        start_s: float,
        kind: ActorKind = ActorKind.PEDESTRIAN,
    ) -> Walker: ...

    def control_noise(
        self, steer_std: float, throttle_std: float, duration_s: float
    ) -> None: ...

    def spot_free(self, lane: int, s: float, clearance_m: float) -> bool: ...


class Scenario:
    """Base: fires once at its spot's trigger distance along the route."""

    kind: ScenarioType

    def __init__(self, spec: ScenarioSpec, index: int) -> None:
        self.spec = spec
        self.id = spec.id or f"{spec.type.value}-{index}"
        self.trigger_m = spec.trigger_m
        self.params: dict[str, Any] = dict(spec.params)
        self.spot: Spot | None = None
        self.skipped = ""
        """Why the scenario was not placed ("" when it was)."""
        self.fired = False
        self.done = False

    def place(self, spot: Spot | NoSpot) -> None:
        """Take the spot the placement rules found (or the reason there is none)."""
        if isinstance(spot, NoSpot):
            self.skipped = spot.reason
            self.done = True
            return
        self.spot = spot
        self.trigger_m = spot.trigger_m

    @property
    def anchor_m(self) -> float:
        """Route distance of the situation (the obstacle, the junction entry)."""
        assert self.spot is not None
        return self.spot.anchor_m

    def record(self) -> dict[str, str | float | int | bool]:
        """Where it went, for the trigger event and the route's record."""
        if self.spot is None:
            return {
                "scenario": self.id,
                "type": self.kind.value,
                "requested_trigger_m": round(self.spec.trigger_m, 2),
                "skipped": True,
                "reason": self.skipped,
            }
        return {
            "scenario": self.id,
            "type": self.kind.value,
            "requested_trigger_m": round(self.spot.requested_m, 2),
            "trigger_m": round(self.spot.trigger_m, 2),
            "shift_m": round(self.spot.shift_m, 2),
            "anchor_m": round(self.spot.anchor_m, 2),
        }

    def p(self, name: str, default: float) -> float:
        return float(self.params.get(name, default))

    def setup(self, world: ScenarioHost) -> None:
        """Place what exists from the start of the route."""

    def trigger(self, world: ScenarioHost) -> None:
        """Start the action (once)."""

    def update(self, world: ScenarioHost) -> None:
        """Per-tick upkeep after firing."""

    # -- helpers -----------------------------------------------------------------
    @staticmethod
    def _lane_spot(world: ScenarioHost, distance_m: float) -> tuple[int, float]:
        """(lane, s) of the route at ``distance_m``."""
        lane = world.route.lane_at(distance_m)
        p = world.route.position_at(distance_m)
        s, _ = world.town.lanes[lane].centre.project(float(p[0]), float(p[1]))
        return lane, s

    @staticmethod
    def _opposite(
        world: ScenarioHost, lane_id: int, s: float
    ) -> tuple[int, float] | None:
        lane = world.town.lanes[lane_id]
        if lane.left_id < 0 or lane.left_same_direction:
            return None
        opp = world.town.lanes[lane.left_id]
        p = lane.position(s)
        s_opp, _ = opp.centre.project(float(p[0]), float(p[1]))
        return opp.id, s_opp

    @staticmethod
    def _upstream(
        world: ScenarioHost, lane_id: int, s: float, back_m: float
    ) -> tuple[int, float, list[int]] | None:
        """A driving-lane spot ``back_m`` upstream of (lane, s), through the
        junctions before it (straight on where it can), and the lanes from
        there to ``lane_id``; None where the lanes run out."""
        town = world.town
        lanes = [lane_id]
        while True:
            if s - back_m >= 0.0 and not town.lanes[lane_id].is_connector:
                return lane_id, s - back_m, lanes[:-1][::-1]
            back_m -= s
            preds = town.lanes[lane_id].predecessors
            if not preds:
                return None
            straight = [p for p in preds if town.lanes[p].turn is TurnKind.STRAIGHT]
            lane_id = (straight or preds)[0]
            if town.lanes[lane_id].is_connector:
                back_m = max(back_m, 0.0)
            s = town.lanes[lane_id].length
            lanes.append(lane_id)
            if len(lanes) > 8:
                return None


class ControlLoss(Scenario):
    """LB 1: the ego's steering and throttle get noisy three times."""

    kind = ScenarioType.CONTROL_LOSS

    def trigger(self, world: ScenarioHost) -> None:
        gaps = (0.0, 35.0, 60.0)
        self._windows = [self.trigger_m + g for g in gaps]
        self._next = 0

    def update(self, world: ScenarioHost) -> None:
        while (
            self._next < len(self._windows)
            and world.progress_m >= self._windows[self._next]
        ):
            world.control_noise(
                self.p("steer_std", 0.06),
                self.p("throttle_std", 0.08),
                self.p("duration_s", 2.0),
            )
            self._next += 1
        self.done = self._next >= len(self._windows)


class LeadVehicleBrake(Scenario):
    """LB 2: a car appears 25 m ahead, drives on, then brakes hard to a stop."""

    kind = ScenarioType.LEAD_VEHICLE_BRAKE

    def trigger(self, world: ScenarioHost) -> None:
        lane, s = self._lane_spot(world, self.anchor_m)
        self.car = world.spawn_vehicle(
            lane, s, v=max(world.ego_speed_mps, 5.0), flags=ActorFlag.NO_LANE_CHANGE
        )
        world.override_speed(self.car, self.p("speed_mps", 8.0))
        self.brake_at = world.t + self.p("drive_s", 4.0)
        self.release_at = math.inf

    def update(self, world: ScenarioHost) -> None:
        speed = world.vehicle_speed(self.car)
        if self.done or speed is None:
            self.done = True
            return
        if world.t >= self.brake_at and math.isinf(self.release_at):
            world.override_accel(self.car, -self.p("decel_mps2", 7.0))
            if speed <= 0.05:
                self.release_at = world.t + self.p("hold_s", 4.0)
        if world.t >= self.release_at:
            world.override_accel(self.car, None)
            world.override_speed(self.car, None)
            self.done = True


class OccludedPedestrian(Scenario):
    """LB 3: a pedestrian steps out from behind a parked van."""

    kind = ScenarioType.OCCLUDED_PEDESTRIAN

    def setup(self, world: ScenarioHost) -> None:
        lane_id, s = self._lane_spot(world, self.anchor_m)
        lane = world.town.lanes[lane_id]
        h = lane.heading_at(s)
        right = np.array([math.sin(h), -math.cos(h)])
        base = lane.position(s)
        van = base + right * (lane.width_m / 2 + 1.3)
        world.add_prop(
            float(van[0]), float(van[1]), h, 5.2, 2.1, (0.85, 0.85, 0.8), "static.van"
        )
        fwd = np.array([math.cos(h), math.sin(h)])
        start = base + right * (lane.width_m / 2 + 2.0) + fwd * 3.4
        width = lane.width_m * (2.0 if lane.left_id >= 0 else 1.0) + 2.5
        end = start - right * (width + lane.width_m / 2 + 1.0)
        self.walker = world.spawn_walker_scripted(
            np.array([start, end]), self.p("speed_mps", 2.2), math.inf
        )

    def trigger(self, world: ScenarioHost) -> None:
        self.walker.start_s = world.t


class CyclistAfterTurn(Scenario):
    """LB 4: after the ego turns at a junction, a cyclist crosses the exit road.

    The cyclist waits at the kerb and sets off so that it reaches the ego's
    lane just before the ego would, judged tick by tick from the ego's
    actual progress and speed: only while the ego can still stop before
    the crossing. Once the ego is too close for that, the cyclist lets it
    pass and crosses behind it (no rider pulls out into the side of a car).
    """

    kind = ScenarioType.CYCLIST_AFTER_TURN
    stop_margin_m = 2.0
    """Room the ego must still have to stop before the crossing when the
    cyclist sets off [m]."""

    def trigger(self, world: ScenarioHost) -> None:
        assert self.spot is not None
        d = self.spot.exit_m + self.p("past_junction_m", 10.0)
        lane_id, s = self._lane_spot(world, d)
        lane = world.town.lanes[lane_id]
        h = lane.heading_at(s)
        right = np.array([math.sin(h), -math.cos(h)])
        base = lane.position(s)
        span = lane.width_m * (2.0 if lane.left_id >= 0 else 1.0) + 4.0
        start = base + right * (lane.width_m / 2 + 2.5)
        end = start - right * (span + 2.0)
        speed = self.p("speed_mps", 4.5)
        self.crossing_m = d
        # it sets off when the ego is this far (in time) from the crossing
        self.lead_s = (span / 2) / speed + 0.5
        self.cyclist = world.spawn_walker_scripted(
            np.array([start, end]), speed, math.inf, kind=ActorKind.BICYCLE
        )
        self.update(world)

    def update(self, world: ScenarioHost) -> None:
        ahead = self.crossing_m - world.progress_m
        if ahead < -EGO_LENGTH_M:
            self._set_off(world)  # the ego has passed: cross behind it
            return
        v = world.ego_speed_mps
        # progress moves in steps of the dense route's spacing: judged on the
        # step's far end, the rider's window (time to go, room to stop) is
        # never stepped over, whatever the speed
        near = max(ahead - DENSE_SPACING_M, 0.0)
        if near / max(v, 3.0) > self.lead_s:
            return
        front = ahead - EGO_LENGTH_M / 2
        if can_stop(front, v, STOP_DECEL_MPS2, self.stop_margin_m):
            self._set_off(world)

    def _set_off(self, world: ScenarioHost) -> None:
        self.cyclist.start_s = world.t
        self.done = True


class SlowLeadVehicle(Scenario):
    """LB 5: a slow car ahead (a third of the limit); change lane or follow."""

    kind = ScenarioType.SLOW_LEAD_VEHICLE

    def trigger(self, world: ScenarioHost) -> None:
        lane, s = self._lane_spot(world, self.anchor_m)
        car = world.spawn_vehicle(lane, s, v=3.0, flags=ActorFlag.NO_LANE_CHANGE)
        world.override_speed(
            car, world.town.lanes[lane].speed_limit_mps / self.p("slowdown", 3.2)
        )


class _Obstacle(Scenario):
    """A stationary car in the ego lane, with oncoming traffic beside it."""

    at_setup = True
    offset_m = 0.0

    def setup(self, world: ScenarioHost) -> None:
        if self.at_setup:
            # far enough that the oncoming cars are on their way before the
            # ego is close enough to decide whether to pass
            self._place(world)

    def trigger(self, world: ScenarioHost) -> None:
        if not self.at_setup:
            self._place(world)
        # the oncoming stream is on its way from the trigger on
        opp = self._opposite(world, self.lane_id, self.s)
        if opp is None:
            return
        opp_lane, opp_s = opp
        speed = self.p("oncoming_speed_mps", 5.56)
        first = self.p("oncoming_start_m", 60.0)
        gap = self.p("oncoming_gap_m", 28.0)
        self.oncoming: list[int] = []
        for k in range(int(self.p("oncoming", 3))):
            for extra in (0.0, 8.0, 16.0, 24.0):
                where = self._upstream(world, opp_lane, opp_s, first + k * gap + extra)
                if where is None:
                    break
                lane, s, then = where
                if not world.spot_free(lane, s, 9.0):
                    continue
                car = world.spawn_vehicle(
                    lane, s, v=speed, flags=ActorFlag.NO_LANE_CHANGE
                )
                if then:
                    world.set_route(car, then)
                world.override_speed(car, speed * 1.6)
                self.oncoming.append(car)
                break

    def _place(self, world: ScenarioHost) -> None:
        lane_id, s = self._lane_spot(world, self.anchor_m)
        self.lane_id, self.s = lane_id, s
        lane = world.town.lanes[lane_id]
        self.car = world.spawn_vehicle(
            lane_id,
            s,
            flags=ActorFlag.STATIC | ActorFlag.HAZARD,
            mode=VehicleMode.PARKED,
            lateral_m=-self.offset_m,
        )
        if self.kind is ScenarioType.BROKEN_DOWN_VEHICLE:
            h = lane.heading_at(s)
            back = lane.position(max(s - 9.0, 0.0))
            world.add_prop(
                float(back[0]),
                float(back[1]),
                h,
                0.5,
                0.5,
                (1.0, 0.3, 0.0),
                "static.triangle",
            )


class OvertakeOncoming(_Obstacle):
    """LB 6: an obstacle car 50 m ahead, an oncoming car in the other lane."""

    kind = ScenarioType.OVERTAKE_ONCOMING
    at_setup = False


class BrokenDownVehicle(_Obstacle):
    """Edge case (the paper's study): a broken-down car blocks the ego lane
    of a two-way road; oncoming cars pass in the other lane."""

    kind = ScenarioType.BROKEN_DOWN_VEHICLE


class DoubleParked(_Obstacle):
    """Edge case: a car double-parked half in the lane of a narrow street."""

    kind = ScenarioType.DOUBLE_PARKED
    offset_m = 0.5


class ConstructionZone(Scenario):
    """Edge case: cones and a barrier close the ego lane for 30 m."""

    kind = ScenarioType.CONSTRUCTION_ZONE

    def setup(self, world: ScenarioHost) -> None:
        d0 = self.anchor_m
        length = self.p("length_m", 30.0)
        lane_id, s = self._lane_spot(world, d0)
        lane = world.town.lanes[lane_id]
        h = lane.heading_at(s)
        p = lane.position(s)
        world.add_prop(
            float(p[0]),
            float(p[1]),
            h + math.pi / 2,
            lane.width_m * 0.8,
            0.4,
            (1.0, 0.55, 0.0),
            "static.barrier",
        )
        # cones follow the route's lane (the placement keeps the whole zone
        # on it): never stacked at a lane end
        for k in np.arange(4.0, length + 0.1, 4.0):
            q = world.route.position_at(d0 + float(k))
            hq = world.route.heading_at(d0 + float(k))
            world.add_prop(
                float(q[0]),
                float(q[1]),
                hq,
                0.45,
                0.45,
                (1.0, 0.45, 0.0),
                "static.cone",
            )


class JunctionDeadlock(Scenario):
    """Edge case: a stalled car just past the next junction blocks the ego's
    exit for a while (an abnormal queue); waiting is the right answer."""

    kind = ScenarioType.JUNCTION_DEADLOCK

    def trigger(self, world: ScenarioHost) -> None:
        assert self.spot is not None
        lane_id, s = self._lane_spot(world, self.spot.exit_m + 3.0)
        self.car = world.spawn_vehicle(
            lane_id,
            s,
            flags=ActorFlag.HAZARD | ActorFlag.NO_LANE_CHANGE,
            mode=VehicleMode.PARKED,
        )
        self.release_at = world.t + self.p("duration_s", 30.0)

    def update(self, world: ScenarioHost) -> None:
        if not self.done and world.t >= self.release_at:
            world.release(self.car)
            self.done = True


class KerbPedestrian(Scenario):
    """Edge case: a pedestrian stands at the kerb right beside the lane."""

    kind = ScenarioType.KERB_PEDESTRIAN

    def setup(self, world: ScenarioHost) -> None:
        lane_id, s = self._lane_spot(world, self.anchor_m)
        lane = world.town.lanes[lane_id]
        h = lane.heading_at(s)
        right = np.array([math.sin(h), -math.cos(h)])
        spot = lane.position(s) + right * (
            lane.width_m / 2 + self.p("kerb_gap_m", 0.45)
        )
        facing = h + math.pi / 2
        far = spot + np.array([math.cos(facing), math.sin(facing)]) * 0.01
        world.spawn_walker_scripted(np.array([spot, far]), 0.0, math.inf)


class _JunctionTraffic(Scenario):
    """Crossing or oncoming cars at the junction the placement chose."""

    flags = ActorFlag.NO_LANE_CHANGE

    def _movers(self, world: ScenarioHost) -> list[tuple[int, int]]:
        """(approach lane, connector) pairs that should carry traffic."""
        raise NotImplementedError

    def _junction(self) -> None:
        assert self.spot is not None
        self.conn, self.entry_d = self.spot.connector, self.spot.anchor_m

    def trigger(self, world: ScenarioHost) -> None:
        self._junction()
        count = int(self.p("vehicles", 3))
        gap = self.p("gap_m", 22.0)
        for approach, conn in self._movers(world):
            lane = world.town.lanes[approach]
            for k in range(count):
                s = lane.length - self.p("first_m", 25.0) - k * gap
                if s < 2.0 or not world.spot_free(approach, s, 9.0):
                    continue
                car = world.spawn_vehicle(
                    approach, s, v=min(lane.speed_limit_mps, 8.0), flags=self.flags
                )
                world.set_route(car, [conn])

    def _conflicting_approaches(
        self, world: ScenarioHost, want_straight: bool = True
    ) -> list[tuple[int, int]]:
        town = world.town
        my_conn = town.lanes[self.conn]
        junction = town.junctions[my_conn.junction_id]
        my_road = town.lanes[my_conn.predecessors[0]].road_id
        out = []
        seen_roads = set()
        for c in junction.conflicts_of(self.conn):
            other = town.lanes[c.other(self.conn)]
            approach = other.predecessors[0]
            road = town.lanes[approach].road_id
            if road == my_road or road in seen_roads:
                continue
            if want_straight and other.turn is not TurnKind.STRAIGHT:
                continue
            seen_roads.add(road)
            out.append((approach, other.id))
        return out


class RedLightRunner(_JunctionTraffic):
    """LB 7: at a signalised junction a crossing car runs its red light."""

    kind = ScenarioType.RED_LIGHT_RUNNER
    flags = ActorFlag.NO_LANE_CHANGE | ActorFlag.RUNS_RED

    def trigger(self, world: ScenarioHost) -> None:
        self._junction()
        town = world.town
        approach_lane = town.lanes[self.conn].predecessors[0]
        group = town.signal_of_lane.get(approach_lane)
        if group is not None:
            world.force_green(group, self.p("green_s", 15.0))
        movers = self._conflicting_approaches(world)[:1]
        ego_eta = max(self.entry_d - world.progress_m, 1.0) / max(
            world.ego_speed_mps, 6.0
        )
        speed = self.p("speed_mps", 10.0)
        for approach, conn in movers:
            lane = town.lanes[approach]
            s = max(lane.length - speed * max(ego_eta - 1.0, 1.0), 2.0)
            car = world.spawn_vehicle(approach, s, v=speed, flags=self.flags)
            world.set_route(car, [conn])
            world.override_speed(car, speed)


class UnprotectedLeft(_JunctionTraffic):
    """LB 8: turning left across a stream of oncoming cars."""

    kind = ScenarioType.UNPROTECTED_LEFT

    def _movers(self, world: ScenarioHost) -> list[tuple[int, int]]:
        town = world.town
        my_conn = town.lanes[self.conn]
        h_in = town.lanes[my_conn.predecessors[0]].heading_at(
            town.lanes[my_conn.predecessors[0]].length
        )
        out = []
        for approach, conn in self._conflicting_approaches(world):
            lane = town.lanes[approach]
            if (
                abs(
                    ((lane.heading_at(lane.length) - h_in - math.pi) + math.pi)
                    % (2 * math.pi)
                    - math.pi
                )
                < 0.6
            ):
                out.append((approach, conn))
        return out or self._conflicting_approaches(world)[:1]


class RightTurnCrossing(_JunctionTraffic):
    """LB 9: turning right while cars cross from the left."""

    kind = ScenarioType.RIGHT_TURN_CROSSING

    def _movers(self, world: ScenarioHost) -> list[tuple[int, int]]:
        return self._conflicting_approaches(world)[:1]


class UnsignalisedJunction(_JunctionTraffic):
    """LB 10: crossing traffic at an unsignalised junction."""

    kind = ScenarioType.UNSIGNALISED_JUNCTION

    def _movers(self, world: ScenarioHost) -> list[tuple[int, int]]:
        return self._conflicting_approaches(world)[:2]


SCENARIO_CLASSES: dict[ScenarioType, type[Scenario]] = {
    cls.kind: cls
    for cls in (
        ControlLoss,
        LeadVehicleBrake,
        OccludedPedestrian,
        CyclistAfterTurn,
        SlowLeadVehicle,
        OvertakeOncoming,
        RedLightRunner,
        UnprotectedLeft,
        RightTurnCrossing,
        UnsignalisedJunction,
        BrokenDownVehicle,
        ConstructionZone,
        DoubleParked,
        JunctionDeadlock,
        KerbPedestrian,
    )
}
"""The class implementing each scenario type."""


def build_scenario(spec: ScenarioSpec, index: int) -> Scenario:
    return SCENARIO_CLASSES[spec.type](spec, index)
