"""The on-disk dataset of ``lead collect``, read by ``lead train``.

Format (version 1)
------------------
A dataset is a directory::

    DIR/manifest.json          the index (written last, atomically)
    DIR/shards/<route>-<k>.npz compressed shards, one route's frames each

``manifest.json`` (:class:`Manifest`) holds the format name and version,
the collection settings, the sensor layout, the waypoint count and
spacing, and one record per route driven: its index in the random set,
id, town (and procedural seed), world seed, split (``train`` or ``val``),
status, frame count, shard file names, sim and wall seconds. A route's
shards are written before its record, so the manifest only ever lists
complete routes; files not listed are leftovers of an interrupted run
and are removed when collection resumes.

Each shard is an ``np.savez_compressed`` archive of F frames of one
route. Arrays, frame-major:

============== ================= =========================================
key            shape, dtype      meaning
============== ================= =========================================
bev            (F,3,H,W) uint8   LiDAR BEV histogram as sensed (SensorFrame)
cameras        (F,3,4,W) f16     front/left/right strips: R,G,B, depth/60 m
speed_mps      (F,) f32          speedometer
target_xy_m    (F,2) f32         route target point, ego frame (inputs.py)
command        (F,) u8           NavCommand code in force
waypoints_m    (F,N,2) f32       ego's actual future positions, every dt
objects        (M,8) f32         labelled objects, OBJECT_LABEL_COLUMNS
object_index   (F+1,) i64        frame i owns objects[index[i]:index[i+1]]
red_light      (F,) u8           labels.py rules
stop_sign      (F,) u8
junction       (F,) u8
stop_line_m    (F,) f32          NaN where there is none within 40 m
signal_state   (F,) u8           SignalState of the next entry's signal
recovery       (F,) u8           1 within a few seconds after a perturbation
tick           (F,) i32          world tick of the frame
ego_pose       (F,3) f32         true x, y, yaw (world frame; not an input)
expert_control (F,3) f32         the expert's steer, throttle, brake (executed)
============== ================= =========================================

Inputs are exactly :func:`services.fast_planner.inputs.planner_inputs` of
the frame's SensorFrame (cameras stored as float16); labels follow
:mod:`services.fast_planner.labels`.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "FRAME_KEYS",
    "DatasetError",
    "Frames",
    "Manifest",
    "RouteEntry",
    "ShardWriter",
    "concat_frames",
    "load_frames",
    "read_manifest",
    "read_shard",
    "write_manifest",
]

FORMAT_NAME = "lead-fast-planner-dataset"
FORMAT_VERSION = 1
FRAME_KEYS: tuple[str, ...] = (
    "bev",
    "cameras",
    "speed_mps",
    "target_xy_m",
    "command",
    "waypoints_m",
    "red_light",
    "stop_sign",
    "junction",
    "stop_line_m",
    "signal_state",
    "recovery",
    "tick",
    "ego_pose",
    "expert_control",
)
"""Per-frame arrays of a shard (plus ``objects`` and ``object_index``)."""
_DTYPES = {
    "bev": np.uint8,
    "cameras": np.float16,
    "speed_mps": np.float32,
    "target_xy_m": np.float32,
    "command": np.uint8,
    "waypoints_m": np.float32,
    "red_light": np.uint8,
    "stop_sign": np.uint8,
    "junction": np.uint8,
    "stop_line_m": np.float32,
    "signal_state": np.uint8,
    "recovery": np.uint8,
    "tick": np.int32,
    "ego_pose": np.float32,
    "expert_control": np.float32,
}

Split = Literal["train", "val"]


class DatasetError(ValueError):
    """A dataset directory or shard that cannot be used (names the file)."""


class RouteEntry(BaseModel):
    """One driven route of the dataset."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    index: int = Field(ge=0, description="index in the random route set")
    id: str
    town: str
    town_seed: int | None = None
    world_seed: int
    split: Split
    status: str = Field(description="how the route ended (or why it was skipped)")
    frames: int = Field(ge=0)
    shards: list[str] = Field(default_factory=list)
    sim_time_s: float = Field(default=0.0, ge=0.0)
    wall_s: float = Field(default=0.0, ge=0.0)


class Manifest(BaseModel):
    """``manifest.json``: what a dataset holds and how it was made."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    format: Literal["lead-fast-planner-dataset"] = FORMAT_NAME
    version: int = FORMAT_VERSION
    settings: dict = Field(default_factory=dict, description="collection settings")
    sensor: dict = Field(default_factory=dict, description="BEV and camera layout")
    waypoints: int = Field(ge=1)
    waypoint_dt_s: float = Field(gt=0.0)
    routes: list[RouteEntry] = Field(default_factory=list)

    @property
    def frames(self) -> int:
        return sum(r.frames for r in self.routes)

    def frames_of(self, split: Split) -> int:
        return sum(r.frames for r in self.routes if r.split == split)


def read_manifest(directory: Path | str) -> Manifest:
    """The manifest of a dataset directory (raises :class:`DatasetError`)."""
    path = Path(directory) / "manifest.json"
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read ({exc.strerror})") from exc
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from exc
    try:
        manifest = Manifest.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        where = ".".join(str(p) for p in first["loc"])
        raise DatasetError(f"{path}: {where}: {first['msg']}") from exc
    if manifest.version != FORMAT_VERSION:
        raise DatasetError(
            f"{path}: format version {manifest.version}, this reader knows "
            f"{FORMAT_VERSION}"
        )
    return manifest


def write_manifest(directory: Path | str, manifest: Manifest) -> None:
    """Write ``manifest.json`` atomically (a reader never sees half a file)."""
    path = Path(directory) / "manifest.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(manifest.model_dump_json(indent=1), encoding="utf-8")
    os.replace(tmp, path)


class ShardWriter:
    """Buffers one route's frames and writes them as shards of ``shard_frames``."""

    def __init__(self, directory: Path, stem: str, shard_frames: int) -> None:
        self.directory = directory
        self.stem = stem
        self.shard_frames = shard_frames
        self.files: list[str] = []
        self.frames = 0
        self._buffer: list[tuple[dict[str, np.ndarray], np.ndarray]] = []
        directory.mkdir(parents=True, exist_ok=True)

    def add(self, frame: dict[str, np.ndarray], objects: np.ndarray) -> None:
        """One frame: arrays of FRAME_KEYS (unbatched) and its object rows."""
        missing = set(FRAME_KEYS) - frame.keys()
        if missing:
            raise ValueError(f"frame lacks {', '.join(sorted(missing))}")
        self._buffer.append((frame, np.asarray(objects, np.float32).reshape(-1, 8)))
        self.frames += 1
        if len(self._buffer) >= self.shard_frames:
            self.flush()

    def flush(self) -> None:
        """Write the buffered frames (if any) as one shard."""
        if not self._buffer:
            return
        name = f"{self.stem}-{len(self.files):03d}.npz"
        arrays = {
            key: np.stack([np.asarray(f[key]) for f, _ in self._buffer]).astype(
                _DTYPES[key]
            )
            for key in FRAME_KEYS
        }
        counts = [len(o) for _, o in self._buffer]
        arrays["objects"] = (
            np.concatenate([o for _, o in self._buffer])
            if sum(counts)
            else np.zeros((0, 8), np.float32)
        )
        arrays["object_index"] = np.concatenate(([0], np.cumsum(counts))).astype(
            np.int64
        )
        tmp = self.directory / (name + ".tmp")
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, self.directory / name)
        self.files.append(name)
        self._buffer.clear()


def read_shard(path: Path | str) -> dict[str, np.ndarray]:
    """All arrays of one shard, checked for shape agreement."""
    path = Path(path)
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise DatasetError(f"{path}: cannot read shard ({exc})") from exc
    missing = {*FRAME_KEYS, "objects", "object_index"} - arrays.keys()
    if missing:
        raise DatasetError(f"{path}: shard lacks {', '.join(sorted(missing))}")
    n = len(arrays["bev"])
    bad = [k for k in FRAME_KEYS if len(arrays[k]) != n]
    if bad or len(arrays["object_index"]) != n + 1:
        raise DatasetError(f"{path}: arrays disagree on the frame count ({bad})")
    if int(arrays["object_index"][-1]) != len(arrays["objects"]):
        raise DatasetError(f"{path}: object_index does not cover objects")
    return arrays


@dataclass
class Frames:
    """Frames of several shards, concatenated (numpy; objects as a ragged list)."""

    arrays: dict[str, np.ndarray]
    objects: list[np.ndarray]
    route: np.ndarray
    """(F,) route index of each frame."""

    def __len__(self) -> int:
        return len(self.route)

    def subset(self, idx: np.ndarray) -> Frames:
        """The frames at ``idx``, in that order."""
        return Frames(
            {k: v[idx] for k, v in self.arrays.items()},
            [self.objects[i] for i in idx],
            self.route[idx],
        )


def load_frames(
    directory: Path | str,
    split: Split | None = None,
    routes: Iterable[int] | None = None,
) -> Frames:
    """Every frame of a split (or all) of a dataset, in manifest order."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    wanted = None if routes is None else set(routes)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in FRAME_KEYS}
    objects: list[np.ndarray] = []
    route_of: list[np.ndarray] = []
    for entry in manifest.routes:
        if split is not None and entry.split != split:
            continue
        if wanted is not None and entry.index not in wanted:
            continue
        for name in entry.shards:
            shard = read_shard(directory / "shards" / name)
            for k in FRAME_KEYS:
                parts[k].append(shard[k])
            idx = shard["object_index"]
            objects.extend(
                shard["objects"][idx[i] : idx[i + 1]] for i in range(len(idx) - 1)
            )
            route_of.append(np.full(len(shard["bev"]), entry.index, np.int32))
    if not route_of:
        return Frames(
            {k: np.zeros((0,)) for k in FRAME_KEYS}, [], np.zeros(0, np.int32)
        )
    return Frames(
        {k: np.concatenate(v) for k, v in parts.items()},
        objects,
        np.concatenate(route_of),
    )


def concat_frames(parts: list[Frames]) -> Frames:
    """Frames of several datasets, one after the other."""
    parts = [p for p in parts if len(p)]
    if not parts:
        return Frames(
            {k: np.zeros((0,)) for k in FRAME_KEYS}, [], np.zeros(0, np.int32)
        )
    if len(parts) == 1:
        return parts[0]
    return Frames(
        {k: np.concatenate([p.arrays[k] for p in parts]) for k in FRAME_KEYS},
        [o for p in parts for o in p.objects],
        np.concatenate([p.route for p in parts]),
    )
