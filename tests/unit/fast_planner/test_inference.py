"""The planner's inference on SensorFrames, and the agent loop on a fake bus."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from schemas.common import NavCommand
from schemas.planner import OBJECT_COLUMNS, Plan
from schemas.topics import PLAN, SENSORS
from services.common.fake_bus import FakeBus, FakeNetwork
from services.eval.bench import sample_sensor_frame
from services.fast_planner.config import ModelConfig, PlannerConfig
from services.fast_planner.inference import Planner
from services.fast_planner.main import PlannerAgent
from services.fast_planner.model import PlannerNet


@pytest.fixture
def planner(tiny: ModelConfig) -> Planner:
    torch.manual_seed(0)
    return Planner(PlannerConfig(threads=1, object_threshold=0.0), PlannerNet(tiny))


def test_a_frame_becomes_a_valid_plan(planner: Planner) -> None:
    frame = sample_sensor_frame(tick=12, sim_time_s=0.6)
    plan = planner.plan(frame)
    assert isinstance(plan, Plan)
    assert plan.tick == 12 and plan.sim_time_s == pytest.approx(0.6)
    assert plan.waypoints_m.shape == (6, 2) and plan.waypoint_dt_s == 0.5
    assert plan.objects.shape[1] == len(OBJECT_COLUMNS)
    kinds = plan.objects[:, OBJECT_COLUMNS.index("kind")]
    assert set(kinds.tolist()) <= {1.0, 2.0, 3.0, 4.0}
    scores = plan.objects[:, OBJECT_COLUMNS.index("score")]
    assert ((scores >= 0) & (scores <= 1)).all()
    for p in (plan.red_light_prob, plan.stop_sign_prob, plan.junction_prob):
        assert 0.0 <= p <= 1.0
    assert plan.command is NavCommand.LANE_FOLLOW
    assert plan.speed_mps == pytest.approx(4.2) and plan.inference_ms > 0
    again = planner.plan(frame)
    np.testing.assert_array_equal(again.waypoints_m, plan.waypoints_m)


def test_agent_answers_new_frames_and_skips_stale_ones(planner: Planner) -> None:
    network = FakeNetwork()
    sim, agent_bus = FakeBus(network, run="t"), FakeBus(network, run="t")
    agent = PlannerAgent(agent_bus, planner)
    plans = sim.subscribe(PLAN)
    sensors = sim.publisher(SENSORS)
    answered = []
    # 2 again is a duplicate; 1 after 2 is the route loaded again; r2 a new route
    for route, tick in (("r1", 1), ("r1", 2), ("r1", 2), ("r1", 1), ("r2", 0)):
        sensors.put(sample_sensor_frame(tick=tick, route_id=route))
        assert agent.step(1.0)
        answered.append([(p.tick) for p in plans.drain()])
    assert answered == [[1], [2], [], [1], [0]]
    assert not agent.step(0.05)


def test_a_frame_the_network_cannot_take_costs_one_plan(planner: Planner) -> None:
    network = FakeNetwork()
    sim, agent_bus = FakeBus(network, run="t"), FakeBus(network, run="t")
    agent = PlannerAgent(agent_bus, planner)
    plans = sim.subscribe(PLAN)
    sensors = sim.publisher(SENSORS)
    bad = sample_sensor_frame(tick=1, lidar_bev=np.zeros((3, 10, 10), np.uint8))
    sensors.put(bad)
    agent.step(1.0)
    sensors.put(sample_sensor_frame(tick=2))
    agent.step(1.0)
    assert agent.failures == 1 and [p.tick for p in plans.drain()] == [2]
