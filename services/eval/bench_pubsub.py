"""Zenoh pub/sub latency of a SensorFrame-sized message between two processes.

The measuring process publishes pings on the ``sim/sensors`` key of a
bench run (with that topic's QoS); ``python -m services.eval.bench_pubsub``
is the other process, which answers each ping with a pong of the same size
on the same key of a second run. Both are Zenoh clients of one router, so
every message crosses it. Each message carries its sequence number and the
``CLOCK_MONOTONIC`` time it was sent (one clock for every process of a
Linux host), so both legs give a one-way latency; the round trip is kept
too. As in the services, a transport callback only enqueues and the
process's own loop takes the message (DESIGN §3).
"""

from __future__ import annotations

import argparse
import queue
import struct
import time
from typing import Any

from schemas.topics import SENSORS
from services.eval.bench_report import PubSubSample

__all__ = ["PING_RUN", "PONG_RUN", "echo_main", "measure_pubsub"]

PING_RUN = "bench-ping"
PONG_RUN = "bench-pong"
_HEADER = struct.Struct("<qqq")
"""Sequence number, send time of the ping, send time of the pong [ns]."""
TOPOLOGY = "two processes, each a zenoh client of one router (tcp loopback)"


def _session(endpoint: str) -> Any:
    import zenoh

    from services.common.zenoh_bus import open_session
    from services.common.zenoh_settings import ZenohSettings

    zenoh.init_log_from_env_or("error")
    return open_session(ZenohSettings(mode="client", connect=[endpoint]))


def _publisher(session: Any, run: str) -> Any:
    """A publisher on ``sim/sensors`` of ``run`` with that topic's QoS."""
    import zenoh

    qos = SENSORS.qos
    return session.declare_publisher(
        SENSORS.key(run),
        congestion_control=getattr(zenoh.CongestionControl, qos.congestion.name),
        priority=getattr(zenoh.Priority, qos.priority.name),
        express=qos.express,
    )


def _subscriber(session: Any, run: str, inbox: queue.Queue[bytes]) -> Any:
    import zenoh

    def on_sample(sample: zenoh.Sample) -> None:
        inbox.put(sample.payload.to_bytes())

    return session.declare_subscriber(
        SENSORS.key(run), zenoh.handlers.Callback(on_sample)
    )


def measure_pubsub(
    endpoint: str, payload_bytes: int, messages: int, gap_s: float = 0.005
) -> PubSubSample:
    """Ping-pong ``messages`` times with the echo process on ``endpoint``.

    Messages go one at a time, ``gap_s`` apart (a stream, not a burst); the
    first tenth (at least 10) warm the path and are not counted. A pong
    that does not come within a second is counted lost (raises if most are).
    """
    session = _session(endpoint)
    inbox: queue.Queue[bytes] = queue.Queue()
    try:
        pub = _publisher(session, PING_RUN)
        sub = _subscriber(session, PONG_RUN, inbox)
        deadline = time.monotonic() + 20.0
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                raise RuntimeError("the echo process never subscribed")
            time.sleep(0.01)
        padding = bytes(max(payload_bytes - _HEADER.size, 0))
        warm = max(10, messages // 10)
        one_way: list[float] = []
        round_trip: list[float] = []
        lost = 0
        for seq in range(warm + messages):
            sent = time.monotonic_ns()
            pub.put(_HEADER.pack(seq, sent, 0) + padding)
            while True:
                try:
                    data = inbox.get(timeout=1.0)
                except queue.Empty:
                    lost += 1
                    break
                back, ping_ns, pong_ns = _HEADER.unpack_from(data)
                if back != seq:
                    continue  # a late pong of an earlier ping
                now = time.monotonic_ns()
                if seq >= warm:
                    one_way += [(pong_ns - ping_ns) / 1e3, (now - pong_ns) / 1e3]
                    round_trip.append((now - ping_ns) / 1e3)
                break
            time.sleep(gap_s)
        if lost > messages // 2:
            raise RuntimeError(f"{lost} of {warm + messages} pings got no pong")
        sub.undeclare()
        pub.undeclare()
    finally:
        session.close()
    return PubSubSample(
        one_way_us=one_way,
        round_trip_us=round_trip,
        payload_bytes=len(padding) + _HEADER.size,
        topology=TOPOLOGY,
    )


def echo_main(argv: list[str] | None = None) -> int:
    """The echo process: answer each ping with a pong of the same size."""
    from services.common.cli import Shutdown

    parser = argparse.ArgumentParser(prog="python -m services.eval.bench_pubsub")
    parser.add_argument("--connect", required=True, metavar="ENDPOINT")
    args = parser.parse_args(argv)
    shutdown = Shutdown()
    shutdown.install()
    session = _session(args.connect)
    inbox: queue.Queue[bytes] = queue.Queue()
    try:
        pub = _publisher(session, PONG_RUN)
        sub = _subscriber(session, PING_RUN, inbox)
        print("echo ready", flush=True)
        while not shutdown.is_set():
            try:
                data = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            seq, ping_ns, _ = _HEADER.unpack_from(data)
            now = time.monotonic_ns()
            pub.put(_HEADER.pack(seq, ping_ns, now) + data[_HEADER.size :])
        sub.undeclare()
        pub.undeclare()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(echo_main())
