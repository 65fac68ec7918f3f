"""The dataset format: shards and manifest round trip, broken files named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.fast_planner.dataset import (
    FRAME_KEYS,
    DatasetError,
    ShardWriter,
    load_frames,
    read_manifest,
    read_shard,
)
from tests.unit.fast_planner.conftest import fake_frame, write_dataset


def test_frames_and_objects_round_trip_by_split(tmp_path: Path) -> None:
    written = write_dataset(tmp_path, {0: ("train", 9), 1: ("val", 3), 2: ("train", 2)})
    manifest = read_manifest(tmp_path)
    assert manifest.frames == 14 and manifest.frames_of("val") == 3
    assert len(manifest.routes[0].shards) == 3  # 4 + 4 + 1
    train = load_frames(tmp_path, "train")
    assert len(train) == 11 and train.route.tolist() == [0] * 9 + [2] * 2
    expected = written[0] + written[2]
    for i, (frame, objects) in enumerate(expected):
        for key in FRAME_KEYS:
            got, want = train.arrays[key][i], frame[key]
            if key == "cameras":
                np.testing.assert_allclose(got, want, atol=1e-3)  # stored as float16
            else:
                np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(train.objects[i], objects)
    assert len(load_frames(tmp_path, "val")) == 3
    assert len(load_frames(tmp_path, routes=[1, 2])) == 5


def test_a_frame_missing_arrays_is_refused(tmp_path: Path) -> None:
    writer = ShardWriter(tmp_path, "r", 4)
    frame = fake_frame(np.random.default_rng(0), 0)
    del frame["waypoints_m"]
    with pytest.raises(ValueError, match="waypoints_m"):
        writer.add(frame, np.zeros((0, 8)))


def test_broken_shards_and_manifests_are_named(tmp_path: Path) -> None:
    write_dataset(tmp_path, {0: ("train", 5)})
    shard = tmp_path / "shards" / "route0-000.npz"
    shard.write_bytes(shard.read_bytes()[:100])
    with pytest.raises(DatasetError, match=r"route0-000\.npz: cannot read shard"):
        load_frames(tmp_path)
    np.savez_compressed(shard, bev=np.zeros((1, 3, 4, 4), np.uint8))
    with pytest.raises(DatasetError, match=r"route0-000\.npz: shard lacks"):
        read_shard(shard)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"manifest\.json: not valid JSON"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text('{"waypoints": 0, "waypoint_dt_s": 0.5}')
    with pytest.raises(DatasetError, match=r"manifest\.json: waypoints"):
        read_manifest(tmp_path)
    with pytest.raises(DatasetError, match="cannot read"):
        read_manifest(tmp_path / "nowhere")
