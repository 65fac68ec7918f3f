"""``lead bench``: performance figures of this machine, as one JSON object.

Measured here (wall clock, single process, no Zenoh in the loop):

- ``codec_sensorframe_us``: encode + decode of a SensorFrame (3x128x128
  uint8 BEV, three 128x4 float32 strips);
- ``world_tick_ms``: one world tick with 50 NPC vehicles and 10
  pedestrians on town02 (traffic, pedestrians, collisions, scoring) plus
  every ego sensor (LiDAR BEV, three camera strips, GNSS), with the expert
  driving (its own time is reported apart as ``expert_ms``). On a shared VM
  that steals CPU in bursts, ``world_tick_ms_best_block_p50`` (the median
  of the quietest fifth of the ticks) is the code's own cost.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from schemas import SensorFrame, decode, encode

__all__ = ["main", "measure", "sample_sensor_frame"]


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


def _codec_us(repeats: int) -> float:
    frame = sample_sensor_frame()
    for _ in range(20):
        decode(encode(frame), SensorFrame)
    start = time.perf_counter()
    for _ in range(repeats):
        decode(encode(frame), SensorFrame)
    return (time.perf_counter() - start) / repeats * 1e6


def _world_ms(ticks: int) -> dict[str, float]:
    from schemas.route import RouteSpec, TrafficSpec
    from services.driving import map_codec
    from services.sim import adapters
    from services.sim.expert import Expert
    from services.sim.world.world import World

    spec = RouteSpec(
        id="bench",
        town="town02",
        path=["a1", "b1", "b2", "c2", "c3", "c4"],
        traffic=TrafficSpec(vehicles=50, pedestrians=10),
    )
    world = World(spec, seed=3)
    expert = Expert(map_codec.town_from_map(map_codec.map_data(world.town)))
    for _ in range(100):
        world.step(expert.act(adapters.world_truth(world, world.truth())))
        world.read_sensors()
    step, sense, drive = [], [], []
    for _ in range(ticks):
        t0 = time.perf_counter()
        control = expert.act(adapters.world_truth(world, world.truth()))
        t1 = time.perf_counter()
        world.step(control)
        t2 = time.perf_counter()
        world.read_sensors()
        t3 = time.perf_counter()
        drive.append(t1 - t0)
        step.append(t2 - t1)
        sense.append(t3 - t2)
    tick = (np.array(step) + np.array(sense)) * 1e3
    # a shared VM steals time in bursts: the quietest fifth shows the code's own cost
    blocks = np.array_split(tick, 5)
    return {
        "world_tick_ms_best_block_p50": round(
            float(min(np.median(b) for b in blocks)), 3
        ),
        "world_tick_ms_p50": round(float(np.median(tick)), 3),
        "world_tick_ms_mean": round(float(tick.mean()), 3),
        "world_tick_ms_p95": round(float(np.percentile(tick, 95)), 3),
        "world_step_ms_p50": round(float(np.median(step) * 1e3), 3),
        "sensors_ms_p50": round(float(np.median(sense) * 1e3), 3),
        "expert_ms_p50": round(float(np.median(drive) * 1e3), 3),
        "real_time_factor": round(50.0 / float(np.median(tick)), 1),
        "npc_vehicles": int(world.traffic.active.sum()),
        "pedestrians": len(world.peds.walkers),
    }


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown cpu"


def measure(quick: bool = False) -> dict[str, object]:
    """Every figure, as a JSON-ready dict."""
    result: dict[str, object] = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cpu, {_cpu_name()}, "
        f"Python {platform.python_version()}",
        "codec_sensorframe_us": round(_codec_us(200 if quick else 2000), 1),
    }
    result.update(_world_ms(200 if quick else 1000))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lead bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = parser.parse_args(argv)
    print(json.dumps(measure(args.quick)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
