"""Real messages of a short drive, and a decoder for Foxglove values.

The world and the expert run in-process for a few ticks (no bus), so the
tests convert exactly what the sim service would publish.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

from schemas.arbiter import ArbiterState, DecisionRecord, Mode
from schemas.common import ActorKind, NavCommand
from schemas.llm import Decision, ReasoningTrace, RoadContext, SceneQuery
from schemas.planner import Plan
from schemas.route import RouteSpec, TrafficSpec
from schemas.sim import EventKind, MapData, SensorFrame, SimEvent, WorldTruth
from services.driving import map_codec
from services.sim import adapters
from services.sim.config import SimConfig
from services.sim.expert import Expert
from services.sim.world.world import Control, World

ROUTE = RouteSpec(
    id="viz-short",
    town="town02",
    path=["a1", "b1"],
    start_frac=0.15,
    end_frac=0.75,
    traffic=TrafficSpec(vehicles=6, pedestrians=3),
)
TICKS = 12


@dataclass(frozen=True)
class Drive:
    """What the sim published over a few ticks of :data:`ROUTE`."""

    map: MapData
    truths: list[WorldTruth]
    sensors: list[SensorFrame]


@pytest.fixture(scope="session")
def drive() -> Drive:
    world = World(ROUTE, seed=3, config=SimConfig().world())
    data = map_codec.map_data(world.town)
    expert = Expert(map_codec.town_from_map(data))
    truths, sensors = [], []
    for _ in range(TICKS):
        truth = adapters.world_truth(world, world.truth())
        truths.append(truth)
        sensors.append(adapters.sensor_frame(world, world.read_sensors()))
        c = expert.act(truth)
        world.step(Control(steer=c.steer, throttle=c.throttle, brake=c.brake))
    return Drive(data, truths, sensors)


def make_plan(tick: int, sim_time_s: float) -> Plan:
    objects = np.array(
        [
            [12.0, 0.5, 0.1, 3.0, 4.5, 1.9, 0.9, float(ActorKind.VEHICLE)],
            [6.0, -4.0, 1.5, 1.2, 0.6, 0.6, 0.3, float(ActorKind.PEDESTRIAN)],
        ],
        np.float32,
    )
    return Plan(
        tick=tick,
        sim_time_s=sim_time_s,
        waypoints_m=np.array([[1.0, 0.0], [2.1, 0.1], [3.3, 0.3]], np.float32),
        objects=objects,
        red_light_prob=0.1,
        stop_sign_prob=0.0,
        junction_prob=0.4,
        stop_line_m=18.5,
        speed_mps=2.0,
        target_xy_m=[20.0, 1.5],
        command=NavCommand.LANE_FOLLOW,
        inference_ms=3.2,
        model_id="test-net",
    )


def make_state(tick: int, sim_time_s: float, mode: Mode = Mode.E2E) -> ArbiterState:
    return ArbiterState(
        tick=tick,
        sim_time_s=sim_time_s,
        mode=mode,
        reason="plan wants to move",
        stop_timer_s=0.0 if mode is Mode.E2E else 8.5,
        plan_age_s=0.05,
        target_speed_mps=4.0,
        live_workers=2,
        active_rule="idm",
    )


def make_decision(tick: int, sim_time_s: float) -> DecisionRecord:
    query = SceneQuery(
        tick=tick,
        sim_time_s=sim_time_s,
        request_id="q-7",
        offered=[Decision.HOLD, Decision.OVERTAKE_LEFT],
        ego_speed_mps=0.0,
        stopped_for_s=8.2,
        objects=np.array([[9.0, 0.0, 0.0, 0.0, 4.5, 1.9, 0.95, 1.0]], np.float32),
        red_light_prob=0.0,
        stop_sign_prob=0.0,
        junction_prob=0.0,
        road=RoadContext(in_junction=False),
        deadline_s=10.0,
    )
    return DecisionRecord(
        tick=tick,
        sim_time_s=sim_time_s,
        request_id="q-7",
        worker_id="w1",
        offered=[Decision.HOLD, Decision.OVERTAKE_LEFT],
        decision=Decision.OVERTAKE_LEFT,
        reasoning=ReasoningTrace(
            perception="a stopped car blocks the ego lane 9 m ahead",
            feasibility="the oncoming lane is clear for 12 s",
            decision="OVERTAKE_LEFT",
        ),
        query=query,
        latency_s=1.2,
        sim_latency_s=1.5,
        backend="rule",
        outcome="applied",
    )


def make_event(
    kind: EventKind, sim_time_s: float, route_id: str = ROUTE.id, **fields: Any
) -> SimEvent:
    return SimEvent(
        tick=round(sim_time_s / 0.05),
        sim_time_s=sim_time_s,
        kind=kind,
        route_id=route_id,
        message=fields.pop("message", kind.value),
        **fields,
    )


_decoders: dict[str, Any] = {}


def decode(value: Any) -> Any:
    """A Foxglove message value as the protobuf message Foxglove reads."""
    schema = type(value).get_schema()
    decoder = _decoders.get(schema.name)
    if decoder is None:
        record = Schema(
            id=len(_decoders) + 1,
            name=schema.name,
            encoding=schema.encoding,
            data=schema.data,
        )
        decoder = _decoders[schema.name] = DecoderFactory().decoder_for(
            "protobuf", record
        )
    return decoder(value.encode())
