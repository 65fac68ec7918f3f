"""``lead collect``: drive the expert over random routes and save what the
planner sees with its labels (format: :mod:`services.fast_planner.dataset`).

The world and the expert run in one process with no bus (``World`` +
``Expert`` + the adapters), many times faster than real time. Routes come
from :func:`services.sim.route_tool.random_route` over procedural and
named towns, with random traffic and Leaderboard 1.0 scenarios; the edge
cases that stall a planner (broken-down car, construction zone,
double-parked car, junction deadlock) are left out, as long-tail cases
are missing from real driving logs. A random route that matches one of
the shipped route files is never driven.

Recovery data comes from **control perturbation**: for short spells the
executed steering (and sometimes the pedals) is pushed off the expert's
command; frames whose label horizon overlaps a spell are not saved, so
every label is the expert's own driving, and the frames right after a
spell show the expert bringing the car back (flagged ``recovery``).

**Planner spells** (off by default; ``perturb.planner_rate_per_s`` and
``perturb.planner_turn_rate_per_s``) let a trained planner drive through
the arbiter's fast path (:mod:`services.fast_planner.learner`), more often
where the route turns. The frames after such a spell show the expert
recovering from the states the planner itself reaches, which are the
states where a fine-tuned planner needs labels (a DAgger round); their
labels stay the expert's driving, as for every spell.

**Stop spells** brake the car to a standstill where the expert would drive
on, and hold it there for a moment. The expert then sets off again, so
the frames after such a spell show a standing car whose plan starts:
without them nearly every standing frame is one where the expert waits
(a red light, a queue), and a planner learns that a car that stands
stays standing (the inertia problem of behaviour cloning, Codevilla et
al., "Exploring the Limitations of Behavior Cloning for Autonomous
Driving", ICCV 2019).

A frame is saved every ``save_every_ticks`` (every ``still_every_ticks``
while the car stands and will stand). Routes are atomic: a route's shards
are written, then its manifest record, so re-running the same command
continues after the last complete route and never duplicates one.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import Field

from schemas.common import NavCommand
from schemas.route import RouteSpec, ScenarioType
from services.common.cli import add_logging_arguments, add_settings_arguments
from services.common.config import ServiceConfig, load_config
from services.common.errors import ConfigError
from services.common.log import configure_logging, get_logger
from services.fast_planner.config import DEFAULT_CHECKPOINT
from services.fast_planner.dataset import (
    DatasetError,
    Manifest,
    RouteEntry,
    ShardWriter,
    read_manifest,
    write_manifest,
)
from services.fast_planner.inputs import planner_inputs
from services.fast_planner.labels import (
    RouteTrack,
    bev_hit_points,
    future_waypoints,
    visible_objects,
)
from services.fast_planner.progress import Progress

__all__ = [
    "EDGE_CASES",
    "CollectConfig",
    "PerturbConfig",
    "Perturber",
    "collect",
    "drive_route",
    "main",
    "split_of",
]

_log = get_logger("collect")

EDGE_CASES: tuple[ScenarioType, ...] = (
    ScenarioType.BROKEN_DOWN_VEHICLE,
    ScenarioType.CONSTRUCTION_ZONE,
    ScenarioType.DOUBLE_PARKED,
    ScenarioType.JUNCTION_DEADLOCK,
)
"""Scenario types left out of the training data."""
ROUTES_DIR = Path(__file__).resolve().parents[2] / "routes"
"""Shipped route files (never driven for training data)."""


class PerturbConfig(ServiceConfig):
    """Control perturbation for recovery data."""

    rate_per_s: float = Field(
        default=0.08, ge=0.0, description="spells started per second of driving"
    )
    min_speed_mps: float = Field(default=3.0, ge=0.0)
    duration_s: tuple[float, float] = (0.4, 1.2)
    steer: tuple[float, float] = Field(
        default=(0.08, 0.3), description="range of the added steering (either side)"
    )
    pedal_share: float = Field(
        default=0.3, ge=0.0, le=1.0, description="share of spells that also coast"
    )
    recovery_s: float = Field(
        default=3.0, gt=0.0, description="frames this soon after a spell are 'recovery'"
    )
    stop_rate_per_s: float = Field(
        default=0.0,
        ge=0.0,
        description="stop spells started per second of driving: brake to a "
        "standstill where the expert drives on, then let it set off",
    )
    stop_min_speed_mps: float = Field(default=2.0, ge=0.0)
    stop_hold_s: tuple[float, float] = Field(
        default=(0.5, 3.0), description="range of the standstill of a stop spell"
    )
    planner_rate_per_s: float = Field(
        default=0.0,
        ge=0.0,
        description="planner spells started per second anywhere: the trained "
        "planner (``planner_checkpoint``) drives through the arbiter's fast path",
    )
    planner_turn_rate_per_s: float = Field(
        default=0.0,
        ge=0.0,
        description="planner spells started per second while the route's next "
        "command is a turn (where a planner's plans leave the lane)",
    )
    planner_duration_s: tuple[float, float] = Field(
        default=(1.0, 5.0), description="range of a planner spell's length"
    )


class CollectConfig(ServiceConfig):
    """Settings of ``lead collect`` (also via --settings / --set)."""

    frames: int = Field(default=40_000, ge=1, description="stop after this many")
    seed: int = 0
    save_every_ticks: int = Field(default=2, ge=1)
    still_every_ticks: int = Field(
        default=10, ge=1, description="save rate while the car stands still"
    )
    shard_frames: int = Field(default=256, ge=1)
    waypoints: int = Field(default=6, ge=4, le=12)
    waypoint_dt_s: float = Field(default=0.5, gt=0.0)
    max_route_s: float = Field(
        default=300.0, gt=0.0, description="sim time after which a route is cut"
    )
    towns: list[str] = Field(
        default_factory=lambda: [f"town0{i}" for i in range(1, 8)] + ["procedural"]
    )
    exclude: list[ScenarioType] = Field(default_factory=lambda: list(EDGE_CASES))
    props: tuple[int, int] = Field(
        default=(5, 25),
        description="range of props beside each route (warning triangles, cones, "
        "barriers, on kerbs and on lanes the route never takes): the edge cases' "
        "props are left out with them, and a network that never saw a static "
        "object takes a warning triangle for a pedestrian",
    )
    val_every: int = Field(
        default=8,
        ge=2,
        description="every Nth route of a named town and procedural towns whose "
        "seed is a multiple of N go to the validation split",
    )
    perturb: PerturbConfig = Field(default_factory=PerturbConfig)
    planner_checkpoint: Path = Field(
        default=DEFAULT_CHECKPOINT,
        description="the planner that drives in planner spells (a DAgger round: "
        "the checkpoint this data will fine-tune)",
    )

    @property
    def planner_spells(self) -> bool:
        """Whether a planner drives in spells (so it must be loaded)."""
        p = self.perturb
        return p.planner_rate_per_s > 0.0 or p.planner_turn_rate_per_s > 0.0


TURNS = (NavCommand.LEFT, NavCommand.RIGHT)
"""Route commands of a turn (where planner spells may be more frequent)."""


def split_of(route: RouteSpec, index: int, val_every: int) -> str:
    """``val`` for held-out procedural towns and held-out named-town routes."""
    if route.town == "procedural":
        return "val" if (route.town_seed or 0) % val_every == 0 else "train"
    return "val" if index % val_every == 0 else "train"


def _world_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, index, 7]).generate_state(1)[0])


@dataclass
class _Spell:
    until_t: float
    steer: float
    coast: bool
    hold_s: float | None = None
    """A stop spell: brake, then stand this long (``until_t`` set once standing)."""
    planner: bool = False
    """A planner spell: the stack's control is executed."""


class Perturber:
    """Pushes the executed control off the expert's for short spells."""

    def __init__(self, config: PerturbConfig, rng: np.random.Generator) -> None:
        self.cfg = config
        self.rng = rng
        self.spell: _Spell | None = None

    def apply(
        self,
        control,
        t_s: float,
        speed_mps: float,
        dt_s: float,
        stack_control=None,
        turning: bool = False,
    ):
        """(the control to execute, whether it is perturbed). ``stack_control``
        is the planner's control this tick (None: no planner spells);
        ``turning``, whether the route's next command is a turn."""
        from services.sim.world.world import Control

        spell = self.spell
        if spell is not None and spell.hold_s is not None:
            if speed_mps < 0.1 and math.isinf(spell.until_t):
                spell.until_t = t_s + spell.hold_s  # standing: the hold begins
            if t_s >= spell.until_t:
                spell = None
        elif spell is not None and t_s >= spell.until_t:
            spell = None
        if spell is None:
            spell = self._start(
                control, t_s, speed_mps, dt_s, stack_control is not None, turning
            )
        self.spell = spell
        if spell is None:
            return control, False
        if spell.planner:
            return stack_control, True
        if spell.hold_s is not None:  # a stop spell: brake, the expert steers
            return Control(steer=control.steer, throttle=0.0, brake=1.0), True
        steer = float(np.clip(control.steer + spell.steer, -1.0, 1.0))
        if spell.coast:
            return Control(steer=steer, throttle=0.0, brake=0.0), True
        return Control(
            steer=steer, throttle=control.throttle, brake=control.brake
        ), True

    def _start(
        self,
        control,
        t_s: float,
        speed_mps: float,
        dt_s: float,
        planner: bool,
        turning: bool,
    ):
        """A new spell, or None."""
        cfg = self.cfg
        if planner:
            rate = cfg.planner_turn_rate_per_s if turning else cfg.planner_rate_per_s
            if self.rng.random() < rate * dt_s:
                until = t_s + float(self.rng.uniform(*cfg.planner_duration_s))
                return _Spell(until_t=until, steer=0.0, coast=False, planner=True)
        # only where the expert drives on (not where it brakes anyway)
        if (
            cfg.stop_rate_per_s > 0.0
            and speed_mps >= cfg.stop_min_speed_mps
            and control.brake == 0.0
            and self.rng.random() < cfg.stop_rate_per_s * dt_s
        ):
            hold = float(self.rng.uniform(*cfg.stop_hold_s))
            return _Spell(until_t=math.inf, steer=0.0, coast=False, hold_s=hold)
        if speed_mps >= cfg.min_speed_mps and self.rng.random() < cfg.rate_per_s * dt_s:
            side = 1.0 if self.rng.random() < 0.5 else -1.0
            return _Spell(
                until_t=t_s + float(self.rng.uniform(*cfg.duration_s)),
                steer=side * float(self.rng.uniform(*cfg.steer)),
                coast=bool(self.rng.random() < cfg.pedal_share),
            )
        return None


@dataclass
class _Pending:
    tick: int
    frame: dict[str, np.ndarray]
    objects: np.ndarray
    still: bool


@dataclass
class RouteOutcome:
    status: str
    frames: int
    shards: list[str]
    sim_time_s: float
    planner_s: float = 0.0
    """Sim time the planner drove (planner spells)."""


def drive_route(
    spec: RouteSpec,
    world_seed: int,
    cfg: CollectConfig,
    writer: ShardWriter,
    on_frame=None,
    stack=None,
) -> RouteOutcome:
    """Drive one route with the expert, writing its frames to ``writer``;
    ``stack`` (a :class:`~services.fast_planner.learner.StackDriver`) drives
    in planner spells."""
    from services.driving import map_codec
    from services.sim import adapters
    from services.sim.expert import Expert
    from services.sim.world.world import World

    world = World(spec, seed=world_seed)
    expert = Expert(world.town)
    track = RouteTrack(world.town, world.route.dense, world.route.dense_lane)
    perturber = Perturber(cfg.perturb, np.random.default_rng([world_seed, 1]))
    sensors = world.config.sensors
    step = max(1, round(cfg.waypoint_dt_s / world.dt))
    horizon = step * cfg.waypoints
    recovery_ticks = round(cfg.perturb.recovery_s / world.dt)
    poses: list[tuple[float, float, float]] = []
    perturbed: list[bool] = []
    last_spell_tick = -(10**9)
    planner_ticks = 0
    pending: deque[_Pending] = deque()
    if stack is not None:
        stack.start_route(map_codec.map_data(world.town))

    def release() -> None:
        pose_arr = None
        while pending and pending[0].tick + horizon < len(poses):
            item = pending.popleft()
            if any(perturbed[item.tick : item.tick + horizon]):
                continue
            if pose_arr is None:
                pose_arr = np.asarray(poses)
            wps = future_waypoints(pose_arr, item.tick, step, cfg.waypoints)
            assert wps is not None
            still = item.still and float(np.abs(wps).max()) < 0.5
            if still and item.tick % cfg.still_every_ticks:
                continue
            item.frame["waypoints_m"] = wps
            writer.add(item.frame, item.objects)
            if on_frame is not None:
                on_frame()

    while world.ended is None and world.t < cfg.max_route_s:
        reading = world.read_sensors()
        truth = adapters.world_truth(world, world.truth())
        tick = world.tick
        ego = world.ego
        poses.append((ego.x, ego.y, ego.yaw))
        distance = track.locate(ego.x, ego.y)
        wanted = expert.act(truth)
        frame = inputs = stack_control = None
        turning = False
        if stack is not None:
            frame = adapters.sensor_frame(world, reading)
            inputs = planner_inputs(frame)
            stack_control = adapters.control_of(stack.control(frame))
            turning = inputs.command in TURNS
        control, is_perturbed = perturber.apply(
            wanted, world.t, ego.v, world.dt, stack_control, turning
        )
        perturbed.append(is_perturbed)
        if is_perturbed:
            last_spell_tick = tick
            planner_ticks += perturber.spell is not None and perturber.spell.planner
        if tick % cfg.save_every_ticks == 0 and not is_perturbed:
            if frame is None or inputs is None:
                frame = adapters.sensor_frame(world, reading)
                inputs = planner_inputs(frame)
            flags = track.flags(distance, ego.length, ego.v, truth.signal_states)
            hits = bev_hit_points(
                frame.lidar_bev,
                sensors.bev_m_per_px,
                sensors.bev_ego_row_px,
                sensors.bev_ego_col_px,
            )
            pending.append(
                _Pending(
                    tick,
                    {
                        "bev": inputs.bev,
                        "cameras": inputs.cameras,
                        "speed_mps": np.float32(inputs.speed_mps),
                        "target_xy_m": inputs.target_xy_m,
                        "command": np.uint8(inputs.command),
                        "red_light": np.uint8(flags.red_light),
                        "stop_sign": np.uint8(flags.stop_sign),
                        "junction": np.uint8(flags.junction),
                        "stop_line_m": np.float32(
                            math.nan if flags.stop_line_m is None else flags.stop_line_m
                        ),
                        "signal_state": np.uint8(flags.signal_state),
                        "recovery": np.uint8(tick - last_spell_tick <= recovery_ticks),
                        "tick": np.int32(tick),
                        "ego_pose": np.array([ego.x, ego.y, ego.yaw], np.float32),
                        "expert_control": np.array(
                            [wanted.steer, wanted.throttle, wanted.brake], np.float32
                        ),
                    },
                    visible_objects(truth, hits),
                    ego.v < 0.1,
                )
            )
        world.step(control)
        release()
    writer.flush()
    status = world.ended or f"Cut at {cfg.max_route_s:.0f} s"
    planner_s = planner_ticks * world.dt
    return RouteOutcome(status, writer.frames, list(writer.files), world.t, planner_s)


def _shipped_routes() -> set[tuple[str, int | None, tuple[str, ...]]]:
    from services.sim.routes_file import RouteFileError, load_routes

    out: set[tuple[str, int | None, tuple[str, ...]]] = set()
    for path in sorted(ROUTES_DIR.glob("*.yaml")):
        try:
            for r in load_routes(path).routes:
                out.add((r.town, r.town_seed, tuple(r.path)))
        except RouteFileError as exc:
            _log.warning("route file unreadable", error=str(exc))
    return out


PLANNER_SPELL_SETTINGS = (
    "planner_rate_per_s",
    "planner_turn_rate_per_s",
    "planner_duration_s",
)
"""The perturbation settings that matter only with planner spells."""


def _settings_key(cfg: CollectConfig) -> dict:
    """Settings that must match to continue a dataset (all but the frame
    target). Without planner spells their settings are left out, so a
    dataset resumes from any checkout (the default checkpoint's path is the
    checkout's) and datasets from before planner spells resume too."""
    if cfg.planner_spells:
        return cfg.model_dump(mode="json", exclude={"frames"})
    key = cfg.model_dump(mode="json", exclude={"frames", "planner_checkpoint"})
    for name in PLANNER_SPELL_SETTINGS:
        del key["perturb"][name]
    return key


def _open_manifest(out: Path, cfg: CollectConfig) -> Manifest:
    from services.sim.world.sensors import SensorSpec

    spec = SensorSpec()
    fresh = Manifest(
        settings=_settings_key(cfg),
        sensor={
            "bev_px": spec.bev_px,
            "bev_m_per_px": spec.bev_m_per_px,
            "bev_ego_row_px": spec.bev_ego_row_px,
            "bev_ego_col_px": spec.bev_ego_col_px,
            "camera_px": spec.camera_px,
            "camera_fov_deg": spec.camera_fov_deg,
        },
        waypoints=cfg.waypoints,
        waypoint_dt_s=cfg.waypoint_dt_s,
    )
    if not (out / "manifest.json").exists():
        out.mkdir(parents=True, exist_ok=True)
        write_manifest(out, fresh)
        return fresh
    try:
        manifest = read_manifest(out)
    except DatasetError as exc:
        raise ConfigError(str(exc)) from exc
    if manifest.settings != fresh.settings or manifest.sensor != fresh.sensor:
        changed = sorted(
            k
            for k in {*manifest.settings, *fresh.settings}
            if manifest.settings.get(k) != fresh.settings.get(k)
        )
        raise ConfigError(
            f"{out / 'manifest.json'}: collected with other settings "
            f"({', '.join(changed) or 'sensor layout'}); use another --out"
        )
    return manifest


def _remove_leftovers(out: Path, manifest: Manifest) -> int:
    listed = {name for r in manifest.routes for name in r.shards}
    removed = 0
    shards = out / "shards"
    if shards.is_dir():
        for path in shards.iterdir():
            if path.name not in listed:
                path.unlink()
                removed += 1
    return removed


def collect(
    out: Path, cfg: CollectConfig, progress: Progress | None = None
) -> Manifest:
    """Collect until the dataset holds ``cfg.frames`` frames (resuming)."""
    manifest = _open_manifest(out, cfg)
    removed = _remove_leftovers(out, manifest)
    if removed:
        _log.info("removed leftovers of an interrupted run", files=removed)
    shipped = _shipped_routes()
    stack = None
    if cfg.planner_spells and manifest.frames < cfg.frames:
        from services.fast_planner.learner import StackDriver

        stack = StackDriver(cfg.planner_checkpoint)
    try:
        return _collect_routes(out, cfg, manifest, shipped, stack, progress)
    finally:
        if stack is not None:
            stack.close()


def _collect_routes(
    out: Path,
    cfg: CollectConfig,
    manifest: Manifest,
    shipped: set[tuple[str, int | None, tuple[str, ...]]],
    stack,
    progress: Progress | None,
) -> Manifest:
    """The route loop of :func:`collect`."""
    from services.sim.route_tool import RandomRouteSettings, random_route

    done = {r.index for r in manifest.routes}
    index = 0
    total = manifest.frames
    if progress is not None:
        progress.start(total, cfg.frames, len(manifest.routes))
    while total < cfg.frames:
        if index in done:
            index += 1
            continue
        spec = random_route(
            cfg.seed,
            index,
            towns=cfg.towns,
            exclude_types=cfg.exclude,
            settings=RandomRouteSettings(props=cfg.props),
            prefix="col",
        )
        world_seed = _world_seed(cfg.seed, index)
        split = split_of(spec, index, cfg.val_every)
        started = time.monotonic()
        writer = ShardWriter(out / "shards", spec.id, cfg.shard_frames)
        if (spec.town, spec.town_seed, tuple(spec.path)) in shipped:
            outcome = RouteOutcome("Skipped - a shipped route", 0, [], 0.0)
        else:
            try:
                outcome = drive_route(
                    spec,
                    world_seed,
                    cfg,
                    writer,
                    on_frame=None if progress is None else progress.frame,
                    stack=stack,
                )
            except Exception as exc:  # a world bug costs one route, not the run
                _log.exception("route failed", route=spec.id)
                for name in writer.files:
                    (out / "shards" / name).unlink(missing_ok=True)
                if progress is not None:
                    progress.frame(-writer.frames)
                outcome = RouteOutcome(
                    f"Skipped - {type(exc).__name__}: {exc}", 0, [], 0.0
                )
        entry = RouteEntry(
            index=index,
            id=spec.id,
            town=spec.town,
            town_seed=spec.town_seed,
            world_seed=world_seed,
            split=split,
            status=outcome.status[:200],
            frames=outcome.frames,
            shards=outcome.shards,
            sim_time_s=round(outcome.sim_time_s, 2),
            wall_s=round(time.monotonic() - started, 2),
        )
        manifest = manifest.model_copy(update={"routes": [*manifest.routes, entry]})
        write_manifest(out, manifest)
        total = manifest.frames
        done.add(index)
        _log.info(
            "route done",
            route=spec.id,
            split=split,
            status=entry.status,
            frames=entry.frames,
            sim_s=entry.sim_time_s,
            planner_s=round(outcome.planner_s, 1),
            wall_s=entry.wall_s,
            total=total,
        )
        if progress is not None:
            progress.route(total, len(manifest.routes))
    if progress is not None:
        progress.finish()
    return manifest


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lead collect", description=__doc__)
    parser.add_argument("--out", type=Path, required=True, help="dataset directory")
    parser.add_argument("--frames", type=int, help="frames to collect (in total)")
    parser.add_argument("--seed", type=int, help="seed of the route set and worlds")
    add_settings_arguments(parser)
    add_logging_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging("collect", json=args.log_json, level=args.log_level)
    overrides = list(args.overrides)
    if args.frames is not None:
        overrides.append(f"frames={args.frames}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    try:
        cfg = load_config(CollectConfig, args.settings, overrides)
        started = time.monotonic()
        manifest = collect(args.out, cfg, Progress("collect", sys.stderr))
    except ConfigError as exc:
        print(f"lead collect: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lead collect: interrupted; run again to continue", file=sys.stderr)
        return 130
    print(
        f"{args.out}: {manifest.frames} frames "
        f"(train {manifest.frames_of('train')}, val {manifest.frames_of('val')}) "
        f"from {len(manifest.routes)} routes in {time.monotonic() - started:.0f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
