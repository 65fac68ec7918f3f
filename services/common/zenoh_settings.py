"""Zenoh session settings: a json5 file plus command-line overrides.

Multicast scouting is always off: endpoints are explicit (DESIGN §3).
This module does not import zenoh, so configs can be built and tested
without a session; :mod:`services.common.zenoh_bus` turns them into a
``zenoh.Config``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["DEFAULT_ROUTER_ENDPOINT", "ZenohSettings"]

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where ``lead router`` listens and where services connect by default."""

Mode = Literal["peer", "client", "router"]


class ZenohSettings(BaseModel):
    """How to open a session. ``None`` lists mean: the file's, else the default."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mode: Mode | None = None
    connect: list[str] | None = None
    listen: list[str] | None = None
    config_file: Path | None = Field(default=None, description="zenoh json5 file")

    def resolved_mode(self, file_mode: str | None) -> Mode:
        mode = self.mode or file_mode or "peer"
        if mode not in ("peer", "client", "router"):
            raise ValueError(f"unsupported zenoh mode {mode!r}")
        return mode  # type: ignore[return-value]

    def overrides(self, file_values: dict[str, object]) -> dict[str, str]:
        """json5 values to insert into the config (path -> json text).

        ``file_values`` holds what the file already sets for ``mode``,
        ``connect/endpoints`` and ``listen/endpoints`` (None when unset).
        """
        mode = self.resolved_mode(file_values.get("mode"))  # type: ignore[arg-type]
        connect = self.connect
        listen = self.listen
        if connect is None and not file_values.get("connect/endpoints"):
            connect = [] if mode == "router" else [DEFAULT_ROUTER_ENDPOINT]
        if listen is None and not file_values.get("listen/endpoints"):
            listen = {
                "router": [DEFAULT_ROUTER_ENDPOINT],
                "peer": ["tcp/127.0.0.1:0"],
                "client": [],
            }[mode]
        values: dict[str, str] = {
            "mode": json.dumps(mode),
            "scouting/multicast/enabled": "false",
        }
        if connect is not None:
            values["connect/endpoints"] = json.dumps(connect)
        if listen is not None:
            values["listen/endpoints"] = json.dumps(listen)
        return values
