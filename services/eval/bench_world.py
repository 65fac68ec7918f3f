"""In-process measurements of ``lead bench``: the world tick, the codec and
the planner network, each on its own, with no transport.
"""

from __future__ import annotations

import time

import numpy as np

from schemas import SensorFrame, decode, encode
from services.eval.bench_report import PlannerSample, WorldSample

__all__ = [
    "BENCH_ROUTE",
    "NPC_ROUTE",
    "codec_round_trips_us",
    "planner_infer",
    "sample_sensor_frame",
    "world_ticks",
]

BENCH_ROUTE = ("town02", ("a1", "b1", "b2", "c2", "c3", "c4"))
"""The headline world: town02's urban grid (the route ``lead bench`` always used)."""

NPC_ROUTE = ("town03", ("a3", "b3", "b2", "a2", "a1", "b1"))
"""The world of the NPC sweep: town03's boulevards hold 200 moving vehicles
(town02's grid fills up near 140)."""


def sample_sensor_frame(**overrides: object) -> SensorFrame:
    """A SensorFrame of the real sizes filled with seeded noise (benchmarks, tests)."""
    rng = np.random.default_rng(0)
    values: dict[str, object] = dict(
        tick=7,
        sim_time_s=0.35,
        lidar_bev=rng.integers(0, 255, (3, 128, 128), dtype=np.uint8),
        bev_m_per_px=0.375,
        bev_ego_row_px=96,
        bev_ego_col_px=64,
        camera_front=rng.random((128, 4), dtype=np.float32),
        camera_left=rng.random((128, 4), dtype=np.float32),
        camera_right=rng.random((128, 4), dtype=np.float32),
        camera_fov_deg=60.0,
        camera_yaws_deg=[0.0, 60.0, -60.0],
        speed_mps=4.2,
        gnss_x_m=10.0,
        gnss_y_m=-3.0,
        compass_rad=0.3,
        route_xy_m=rng.random((30, 2), dtype=np.float32),
        route_commands=np.full(30, 4, np.uint8),
    )
    values.update(overrides)
    return SensorFrame(**values)  # type: ignore[arg-type]


def codec_round_trips_us(repeats: int) -> list[float]:
    """Encode + decode of one SensorFrame, ``repeats`` times [µs each]."""
    frame = sample_sensor_frame()
    for _ in range(20):
        decode(encode(frame), SensorFrame)
    out = []
    clock = time.perf_counter
    for _ in range(repeats):
        t0 = clock()
        decode(encode(frame), SensorFrame)
        out.append((clock() - t0) * 1e6)
    return out


def world_ticks(
    vehicles: int,
    pedestrians: int,
    ticks: int,
    *,
    warmup: int = 100,
    route: tuple[str, tuple[str, ...]] = BENCH_ROUTE,
    frames: list[SensorFrame] | None = None,
    seed: int = 3,
) -> WorldSample:
    """``ticks`` world ticks driven by the expert, after ``warmup`` unmeasured.

    A tick is the world step (traffic, pedestrians, collisions, scoring) plus
    every ego sensor (LiDAR BEV, three camera strips, GNSS); the expert's
    own time is kept apart. When ``frames`` is given, the SensorFrames of the
    last ticks are appended to it (real input for the planner's timing).
    """
    from schemas.route import RouteSpec, TrafficSpec
    from services.driving import map_codec
    from services.sim import adapters
    from services.sim.expert import Expert
    from services.sim.world.world import World

    town, path = route
    spec = RouteSpec(
        id="bench",
        town=town,
        path=list(path),
        traffic=TrafficSpec(vehicles=vehicles, pedestrians=pedestrians),
    )
    world = World(spec, seed=seed)
    expert = Expert(map_codec.town_from_map(map_codec.map_data(world.town)))
    for _ in range(warmup):
        world.step(expert.act(adapters.world_truth(world, world.truth())))
        world.read_sensors()
    step, sense, drive = [], [], []
    clock = time.perf_counter
    keep_from = ticks - 16
    for k in range(ticks):
        t0 = clock()
        control = expert.act(adapters.world_truth(world, world.truth()))
        t1 = clock()
        world.step(control)
        t2 = clock()
        reading = world.read_sensors()
        t3 = clock()
        drive.append((t1 - t0) * 1e3)
        step.append((t2 - t1) * 1e3)
        sense.append((t3 - t2) * 1e3)
        if frames is not None and k >= keep_from:
            frames.append(adapters.sensor_frame(world, reading))
    return WorldSample(
        step_ms=step,
        sensors_ms=sense,
        expert_ms=drive,
        npc_vehicles=int(world.traffic.active.sum()),
        pedestrians=len(world.peds.walkers),
        town=town,
    )


def planner_infer(frames: list[SensorFrame], repeats: int) -> PlannerSample:
    """The shipped checkpoint on single frames, at the planner service's
    thread count (``PlannerConfig`` defaults), ``repeats`` plans in all."""
    from services.fast_planner.config import PlannerConfig
    from services.fast_planner.inference import Planner

    planner = Planner(PlannerConfig())
    if not frames:
        frames = [sample_sensor_frame()]
    for frame in frames[:10]:
        planner.plan(frame)
    out = []
    clock = time.perf_counter
    for k in range(repeats):
        frame = frames[k % len(frames)]
        t0 = clock()
        planner.plan(frame)
        out.append((clock() - t0) * 1e3)
    return PlannerSample(
        infer_ms=out, threads=planner.threads, model_id=planner.model_id
    )
