"""Saving and loading the planner's weights with their config.

A checkpoint is two files side by side: ``NAME.pt`` (a ``torch.save`` of
a plain dict: format tag, version, the config as a dict and the state
dict, loaded with ``weights_only=True``, so no code runs) and
``NAME.json`` (the :class:`ModelConfig` as JSON, readable without torch).
Loading refuses a missing or unreadable file, a config that does not
validate, a ``.pt`` whose embedded config differs from the ``.json``, and
weights that do not fit the network the config describes; the error
names the file and the problem.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from pydantic import ValidationError

from services.fast_planner.config import ModelConfig
from services.fast_planner.model import PlannerNet

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "config_path",
    "load_checkpoint",
    "save_checkpoint",
]

CHECKPOINT_FORMAT = "lead-planner"
CHECKPOINT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used; the message names file and problem."""


def config_path(weights: Path | str) -> Path:
    """The JSON config beside a ``.pt`` file."""
    return Path(weights).with_suffix(".json")


def save_checkpoint(
    path: Path | str, net: PlannerNet, extra: dict | None = None
) -> str:
    """Write ``path`` and its JSON config atomically; returns the model id."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    config = net.cfg.model_dump(mode="json")
    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    blob = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": config,
        "state_dict": state,
        "extra": extra or {},
    }
    tmp = path.with_suffix(".pt.tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)
    cfg_tmp = config_path(path).with_suffix(".json.tmp")
    cfg_tmp.write_text(json.dumps(config, indent=1) + "\n", encoding="utf-8")
    os.replace(cfg_tmp, config_path(path))
    return model_id(path)


def model_id(path: Path | str) -> str:
    """Short content hash of a weights file (goes into ``Plan.model_id``)."""
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    return f"{Path(path).stem}-{digest[:12]}"


def _read_config(path: Path) -> ModelConfig:
    cfg_file = config_path(path)
    try:
        raw = json.loads(cfg_file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CheckpointError(
            f"{cfg_file}: config missing (it goes beside {path.name})"
        ) from None
    except OSError as exc:
        raise CheckpointError(f"{cfg_file}: cannot read ({exc.strerror})") from exc
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{cfg_file}: not valid JSON ({exc})") from exc
    try:
        return ModelConfig.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        where = ".".join(str(p) for p in first["loc"]) or "config"
        raise CheckpointError(f"{cfg_file}: {where}: {first['msg']}") from exc


def _embedded_config(raw: object) -> ModelConfig | None:
    """The config saved inside a checkpoint, with the defaults of fields
    added since (a checkpoint without ``red_light_head`` has none)."""
    if not isinstance(raw, dict):
        return None
    try:
        return ModelConfig.model_validate(raw)
    except ValidationError:
        return None


def load_checkpoint(path: Path | str) -> tuple[PlannerNet, str]:
    """The network of a checkpoint (in eval mode) and its model id."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint missing")
    cfg = _read_config(path)
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a damaged file
        raise CheckpointError(
            f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})"
        ) from exc
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    if blob.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {blob.get('version')}, this code reads "
            f"{CHECKPOINT_VERSION}"
        )
    if _embedded_config(blob.get("config")) != cfg:
        embedded = blob.get("config") or {}
        embedded = {**ModelConfig().model_dump(mode="json"), **embedded}
        differ = sorted(
            k
            for k in {*embedded, *cfg.model_dump(mode="json")}
            if embedded.get(k) != cfg.model_dump(mode="json").get(k)
        )
        raise CheckpointError(
            f"{path}: weights were trained with another config than "
            f"{config_path(path).name} ({', '.join(differ)})"
        )
    net = PlannerNet(cfg)
    try:
        net.load_state_dict(blob["state_dict"], strict=True)
    except (RuntimeError, KeyError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0:2]
        raise CheckpointError(
            f"{path}: weights do not fit the network ({' '.join(first)})"
        ) from exc
    net.eval()
    return net, model_id(path)
