"""Collection: the expert's frames with labels, perturbation spells kept out
of the labels, resumable runs, progress output."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from schemas.route import RouteSpec, TrafficSpec
from services.common.errors import ConfigError
from services.fast_planner.collect import (
    CollectConfig,
    PerturbConfig,
    Perturber,
    collect,
    drive_route,
    split_of,
)
from services.fast_planner.dataset import ShardWriter, load_frames, read_manifest
from services.fast_planner.progress import Progress
from services.sim.world.world import Control

ROUTE = RouteSpec(
    id="c1",
    town="town02",
    path=["a1", "b1", "b2"],
    start_frac=0.5,
    traffic=TrafficSpec(vehicles=8, pedestrians=4),
)


def test_a_driven_route_yields_labelled_frames(tmp_path: Path) -> None:
    cfg = CollectConfig(
        max_route_s=20.0, perturb=PerturbConfig(rate_per_s=0.15, min_speed_mps=1.0)
    )
    writer = ShardWriter(tmp_path / "shards", "c1", 16)
    outcome = drive_route(ROUTE, 3, cfg, writer)
    assert outcome.status.startswith("Cut") and outcome.sim_time_s == pytest.approx(
        20.0
    )
    assert outcome.frames > 20 and len(outcome.shards) == -(-outcome.frames // 16)
    from services.fast_planner.dataset import Manifest, RouteEntry, write_manifest

    write_manifest(
        tmp_path,
        Manifest(
            waypoints=6,
            waypoint_dt_s=0.5,
            routes=[
                RouteEntry(
                    index=0,
                    id="c1",
                    town="town02",
                    world_seed=3,
                    split="train",
                    status=outcome.status,
                    frames=outcome.frames,
                    shards=outcome.shards,
                )
            ],
        ),
    )
    frames = load_frames(tmp_path)
    a = frames.arrays
    ticks = a["tick"]
    assert (np.diff(ticks) > 0).all() and (ticks % 2 == 0).all()
    # the last 3 s of the route have no known future and are not saved
    assert ticks.max() <= round(20.0 / 0.05) - 60
    wps = a["waypoints_m"]
    assert wps.shape == (len(ticks), 6, 2)
    moving = a["speed_mps"] > 3.0
    # the expert drives forward along its lane: waypoints ahead, spaced by speed
    assert (wps[moving, 0, 0] > 0.5 * 0.5 * a["speed_mps"][moving]).all()
    steps = np.linalg.norm(np.diff(wps, axis=1, prepend=0.0), axis=-1)
    assert steps.max() < 0.5 * 15.0  # no faster than the town's limits
    assert a["recovery"].any(), "spells happened, and frames after them are flagged"
    assert np.isfinite(a["target_xy_m"]).all()
    assert a["bev"].dtype == np.uint8 and a["bev"][:, 0].any()
    assert sum(len(o) for o in frames.objects) > 0


def test_spells_push_the_control_and_are_reported() -> None:
    rng = np.random.default_rng(0)
    p = Perturber(PerturbConfig(rate_per_s=20.0), rng)
    base = Control(steer=0.0, throttle=0.5, brake=0.0)
    out = [p.apply(base, 0.05 * k, 8.0, 0.05) for k in range(200)]
    pushed = [c for c, flag in out if flag]
    assert pushed and all(abs(c.steer) >= 0.08 for c in pushed)
    assert not any(
        flag for _, flag in (p.apply(base, 20.0 + k, 1.0, 0.05) for k in range(5))
    )
    calm = Perturber(PerturbConfig(rate_per_s=0.0), rng)
    assert not any(calm.apply(base, 0.05 * k, 8.0, 0.05)[1] for k in range(200))


def test_validation_holds_out_procedural_towns_and_named_town_routes() -> None:
    proc = ROUTE.model_copy(update={"town": "procedural", "town_seed": 160})
    assert split_of(proc, 3, 8) == "val"
    assert split_of(proc.model_copy(update={"town_seed": 161}), 16, 8) == "train"
    assert split_of(ROUTE, 16, 8) == "val" and split_of(ROUTE, 17, 8) == "train"


def small(**kw) -> CollectConfig:
    return CollectConfig(
        towns=["town02"], max_route_s=6.0, shard_frames=8, val_every=2, **kw
    )


def test_collection_resumes_without_duplicates(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    first = collect(out, small(frames=1))
    assert len(first.routes) == 1 and first.frames >= 1
    leftover = out / "shards" / "col0-0009-town02-000.npz"
    leftover.write_bytes(b"half a shard")
    second = collect(out, small(frames=first.frames + 1))
    assert not leftover.exists()
    assert second.routes[0] == first.routes[0]
    assert [r.index for r in second.routes] == [0, 1]
    assert len({r.id for r in second.routes}) == 2
    assert read_manifest(out) == second
    listed = {name for r in second.routes for name in r.shards}
    assert listed == {p.name for p in (out / "shards").iterdir()}
    again = collect(out, small(frames=first.frames + 1))  # nothing left to do
    assert again == second
    with pytest.raises(ConfigError, match=r"other settings.*seed"):
        collect(out, small(frames=10, seed=5))


def test_progress_writes_plain_lines_off_a_terminal() -> None:
    stream = io.StringIO()
    progress = Progress("collect", stream, line_every_s=0.0)
    progress.start(0, 10)
    for _ in range(4):
        progress.frame()
    progress.route(4, 1)
    progress.finish()
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("collect: 0/10 frames")
    assert "4/10 frames (40%, 1 routes" in lines[-1]
    assert "\r" not in stream.getvalue()


def test_stop_spells_brake_to_a_standstill_hold_then_release() -> None:
    p = Perturber(
        PerturbConfig(rate_per_s=0.0, stop_rate_per_s=1000.0, stop_hold_s=(1.0, 1.0)),
        np.random.default_rng(0),
    )
    go = Control(steer=0.1, throttle=0.6, brake=0.0)
    control, flag = p.apply(go, 0.0, 8.0, 0.05)
    assert flag and control.brake == 1.0 and control.throttle == 0.0
    assert control.steer == pytest.approx(0.1)  # the expert still steers
    # braking until the car stands, then standing for hold_s
    assert p.apply(go, 2.0, 3.0, 0.05)[1]
    assert p.apply(go, 3.0, 0.0, 0.05)[1]
    assert p.apply(go, 3.9, 0.0, 0.05)[1]
    control, flag = p.apply(go, 4.05, 0.0, 0.05)
    assert not flag and control == go  # released: the expert sets off
    # no stop spell where the expert brakes anyway, or while slow
    q = Perturber(
        PerturbConfig(rate_per_s=0.0, stop_rate_per_s=1000.0), np.random.default_rng(0)
    )
    assert not q.apply(Control(steer=0.0, throttle=0.0, brake=0.4), 0.0, 8.0, 0.05)[1]
    assert not q.apply(go, 0.0, 1.0, 0.05)[1]


def test_kerb_props_are_labelled_static_objects(tmp_path: Path) -> None:
    from schemas.common import ActorKind
    from services.fast_planner.labels import OBJECT_LABEL_COLUMNS

    route = ROUTE.model_copy(
        update={"traffic": TrafficSpec(vehicles=0, pedestrians=0, props=60)}
    )
    writer = ShardWriter(tmp_path / "shards", "c1", 64)
    drive_route(route, 3, CollectConfig(max_route_s=15.0), writer)
    kinds = np.concatenate(
        [np.load(tmp_path / "shards" / name)["objects"] for name in writer.files]
    )[:, OBJECT_LABEL_COLUMNS.index("kind")]
    assert (kinds == int(ActorKind.STATIC)).sum() > 20
    assert set(np.unique(kinds).astype(int)) <= {
        int(ActorKind.STATIC),
        int(ActorKind.VEHICLE),
    }


def test_planner_spells_execute_the_stack_and_favour_turns() -> None:
    expert = Control(steer=0.0, throttle=0.5, brake=0.0)
    stack = Control(steer=-0.4, throttle=0.0, brake=0.2)
    cfg = PerturbConfig(
        rate_per_s=0.0, planner_turn_rate_per_s=1000.0, planner_duration_s=(1.0, 1.0)
    )
    p = Perturber(cfg, np.random.default_rng(0))
    # no planner this tick, or no turn ahead: no planner spell
    assert p.apply(expert, 0.0, 8.0, 0.05, None, True) == (expert, False)
    assert p.apply(expert, 0.05, 8.0, 0.05, stack, False) == (expert, False)
    out = [p.apply(expert, 0.1 + 0.05 * k, 8.0, 0.05, stack, k < 3) for k in range(40)]
    driven = [k for k, (c, flag) in enumerate(out) if flag]
    assert all(out[k][0] is stack for k in driven)
    # one spell of 1 s (20 ticks) begun at the turn, then the expert again
    assert driven == list(range(20))
    assert out[25] == (expert, False)


def test_the_planner_drives_in_spells_and_the_labels_stay_the_experts(
    tmp_path: Path,
) -> None:
    from services.fast_planner.learner import StackDriver

    cfg = CollectConfig(
        max_route_s=12.0,
        perturb=PerturbConfig(
            rate_per_s=0.0, planner_rate_per_s=0.5, planner_duration_s=(1.0, 2.0)
        ),
    )
    stack = StackDriver(cfg.planner_checkpoint)
    try:
        runs = []
        for name in ("a", "b"):
            writer = ShardWriter(tmp_path / name, "c1", 32)
            outcome = drive_route(ROUTE, 3, cfg, writer, stack=stack)
            runs.append(
                (
                    outcome,
                    [np.load(tmp_path / name / f) for f in writer.files],
                )
            )
    finally:
        stack.close()
    (first, shards), (second, again) = runs
    assert first.planner_s > 1.0 and first.frames > 0
    recovery = np.concatenate([s["recovery"] for s in shards])
    assert recovery.any(), "frames after a planner spell are flagged"
    # the same route twice: the same spells, the same frames
    assert (first.frames, first.planner_s) == (second.frames, second.planner_s)
    for x, y in zip(shards, again, strict=True):
        assert np.array_equal(x["tick"], y["tick"])
        assert np.array_equal(x["waypoints_m"], y["waypoints_m"])


def test_an_unusable_planner_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    from services.fast_planner.learner import StackDriver

    bad = tmp_path / "planner.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match=r"planner\.pt"):
        StackDriver(bad)


def test_datasets_without_planner_spells_resume_from_any_checkout() -> None:
    from services.fast_planner.collect import _settings_key

    plain = _settings_key(CollectConfig())
    moved = _settings_key(CollectConfig(planner_checkpoint=Path("/elsewhere/p.pt")))
    assert plain == moved and "planner_checkpoint" not in plain
    assert "planner_rate_per_s" not in plain["perturb"]
    spells = CollectConfig(perturb=PerturbConfig(planner_rate_per_s=0.1))
    other = spells.model_copy(update={"planner_checkpoint": Path("/elsewhere/p.pt")})
    # with planner spells, the planner that drove is part of the dataset
    assert _settings_key(spells) != _settings_key(other)
