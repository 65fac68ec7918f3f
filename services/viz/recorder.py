"""Record one run of the stack to an MCAP file with the Foxglove SDK.

:class:`Recorder` is usable in-process: give it a bus and a path, let the
run happen, close it. ``lead record`` (:mod:`services.viz.record_main`)
wraps it as a command; an evaluator can embed it the same way.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from services.common.bus import Bus
from services.viz.bridge import Bridge, BridgeSink

__all__ = ["Recorder", "record_until"]


class Recorder(BridgeSink):
    """Writes everything a :class:`~services.viz.bridge.Bridge` logs to ``path``.

    The file is a valid MCAP (summary, indexes) once :meth:`close` returns;
    use it as a context manager or call :meth:`close`.
    ``overwrite=False`` refuses to replace an existing file.
    """

    def __init__(
        self,
        bus: Bus,
        path: Path | str,
        *,
        sensors: bool = True,
        overwrite: bool = False,
        origin_ns: int | None = None,
        metadata: dict[str, str] | None = None,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.context = foxglove.Context()
        self._writer = foxglove.open_mcap(
            self.path,
            allow_overwrite=overwrite,
            context=self.context,
            writer_options=MCAPWriteOptions(
                compression=MCAPCompression.Zstd,
                # compress on the writer's thread: the stack needs the other core
                compression_threads=0,
            ),
        )
        self._writer.write_metadata(
            "lead",
            {
                "run": bus.run,
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "sensors": str(sensors).lower(),
                **(metadata or {}),
            },
        )
        try:
            self.bridge = Bridge(
                bus, self.context, sensors=sensors, origin_ns=origin_ns
            )
        except Exception:
            self._writer.close()
            raise

    def _close_sink(self) -> None:
        self._writer.close()


def record_until(
    recorder: Recorder,
    stop: threading.Event,
    *,
    duration_s: float | None = None,
    routes: int = 1,
    poll_s: float = 0.1,
) -> str:
    """Wait until ``stop`` is set, ``duration_s`` passes, or ``routes`` routes
    have ended (0: never); returns which of ``stop``/``duration``/``routes``."""
    deadline = None if duration_s is None else time.monotonic() + duration_s
    while True:
        if stop.is_set():
            return "stop"
        if routes > 0 and recorder.bridge.stats.routes_ended >= routes:
            return "routes"
        if deadline is not None and time.monotonic() >= deadline:
            return "duration"
        stop.wait(poll_s)
