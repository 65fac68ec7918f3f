"""``lead eval`` as a user runs it: parallel runs on one router keep their
messages apart, and an interrupted evaluation resumed with ``--resume``
ends with the global record of an uninterrupted one."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any

import pytest

from schemas.arbiter import Mode
from schemas.llm import Decision
from schemas.sim import ControlCommand, EventKind
from schemas.topics import ARBITER_STATE, CONTROL, DECISIONS, EVENTS
from services.common.bus import Bus, Subscription, poll_until
from services.eval.watch import RunWatch
from tests.conftest import zenoh_peer
from tests.unit.eval.test_watch import state
from tests.unit.viz.conftest import make_decision, make_event

pytestmark = pytest.mark.zenoh

ROOT = Path(__file__).resolve().parents[2]

ROUTES = """\
routes:
  - id: s-town02
    town: town02
    path: [a1, b1]
    start_frac: 0.15
    end_frac: 0.75
    traffic: {vehicles: 6, pedestrians: 2}
  - id: s-town01
    town: town01
    path: [w, s]
    start_frac: 0.05
    end_frac: 0.3
    traffic: {vehicles: 4, pedestrians: 0}
"""
REPETITIONS = 3


def handshake(senders: list[Bus], watchers: list[Bus], timeout_s: float) -> None:
    """Return once every sender's messages reach every watcher of its run.

    Each watcher declares a probe subscription after its watch's own; a
    session's declarations travel in order, so a probe that arrives from a
    sender proves that the router (and any direct peer link) already knew
    the watch's subscriptions when it did. The probe key (``sim/control``)
    is one the watch does not follow: probes never touch what it records.
    """
    probes = [(bus, bus.subscribe(CONTROL)) for bus in watchers]
    try:
        for n, sender in enumerate(senders):
            for bus, sub in probes:
                if bus.run == sender.run:
                    assert poll_until(
                        partial(probe_arrived, sender, sub, f"probe-{n}"),
                        timeout_s,
                        interval_s=0.05,
                    ), f"no probe of sender {n} (run {sender.run}) arrived"
    finally:
        for _, sub in probes:
            sub.close()


def probe_arrived(sender: Bus, sub: Subscription[ControlCommand], mark: str) -> bool:
    """Send one probe marked ``mark``; whether one of them has come through."""
    sender.publish(
        CONTROL,
        ControlCommand(
            tick=0, sim_time_s=0.0, steer=0.0, throttle=0.0, brake=1.0, source=mark
        ),
    )
    return any(message.source == mark for message in sub.drain())


def test_parallel_runs_on_one_router_keep_their_messages_apart(
    router_endpoint: str,
) -> None:
    """Two runs publish the same keys with their own run ids; each evaluator's
    watch sees its own run only. Positive control: a third session publishing
    under run ``pa`` reaches ``pa``'s watch, and a second watch of ``pa`` sees
    what the first one sees."""
    runs = {"pa": Mode.SLOW_EXEC, "pb": Mode.SAFE_STOP}
    buses = {run: zenoh_peer(router_endpoint, run) for run in runs}
    twin = zenoh_peer(router_endpoint, "pa")
    watch_buses = [zenoh_peer(router_endpoint, run) for run in ("pa", "pb", "pa")]
    try:
        watches = [RunWatch(bus) for bus in watch_buses]
        senders = [*buses.values(), twin]
        for bus in senders:
            for topic in (ARBITER_STATE, DECISIONS, EVENTS):
                assert bus.publisher(topic).wait_for_subscribers(10.0)
        # a match above is any subscriber; every watch, the second one of
        # "pa" included, must be reachable before anything is published
        handshake(senders, watch_buses, 10.0)
        for watch in watches:
            watch.begin("viz-short")
        for k, (run, mode) in enumerate(runs.items()):
            bus = buses[run]
            for tick in range(10, 40, 10):
                bus.publish(ARBITER_STATE, state(tick, mode))
            decision = Decision.OVERTAKE_LEFT if run == "pa" else Decision.HOLD
            bus.publish(
                DECISIONS,
                make_decision(20, 1.0).model_copy(
                    update={"request_id": f"q-{run}", "decision": decision}
                ),
            )
            for _ in range(k + 1):  # pa: one infraction, pb: two
                bus.publish(EVENTS, make_event(EventKind.INFRACTION, 1.5))

        def got(watch: RunWatch, calls: int, infractions: int) -> bool:
            watch.poll()
            live = watch.live()
            return live.llm_calls >= calls and live.infractions >= infractions

        a, b, a_again = watches
        # two sessions have no order between them: the twin speaks once
        # "pa"'s own decision is in, so that the twin's is the newest one
        assert poll_until(lambda: got(a, 1, 1), 10.0)
        assert poll_until(lambda: got(a_again, 1, 1), 10.0)
        twin.publish(
            DECISIONS,
            make_decision(30, 1.5).model_copy(
                update={"request_id": "q-twin", "decision": Decision.NUDGE_LEFT}
            ),
        )
        assert poll_until(lambda: got(a, 2, 1), 10.0)
        assert poll_until(lambda: got(b, 1, 2), 10.0)
        assert poll_until(lambda: got(a_again, 2, 1), 10.0)
        time.sleep(0.5)  # what would cross over has had the time to
        seen = []
        for watch in watches:
            watch.poll()
            live = watch.live()
            rows = watch.finish()["rows"]
            seen.append(
                (
                    live.mode,
                    live.llm_calls,
                    live.last_decision,
                    live.infractions,
                    sorted({row[2] for row in rows}),
                    len(rows),
                )
            )
        assert seen == [
            ("slow_exec", 2, "NUDGE_LEFT", 1, ["slow_exec"], 3),
            ("safe_stop", 1, "HOLD", 2, ["safe_stop"], 3),
            ("slow_exec", 2, "NUDGE_LEFT", 1, ["slow_exec"], 3),
        ]
    finally:
        for bus in [*buses.values(), twin, *watch_buses]:
            bus.close()


def lead_eval(*args: str, **popen: Any) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "services.lead", "eval", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **popen,
    )


def progress(out: Path) -> int:
    try:
        data = json.loads((out / "results.json").read_text())
    except (OSError, ValueError):
        return 0
    return int(data["_checkpoint"]["progress"][0])


def comparable(out: Path) -> tuple[dict[str, Any], list[dict[str, Any]], dict]:
    """(global record, records, traces) of a run, less what wall-clock time
    decides: the durations, and how often the sim sent a frame again while an
    agent was slow to answer (it changes nothing in the drive)."""
    data = json.loads((out / "results.json").read_text())["_checkpoint"]
    glob = data["global_record"]
    glob["meta"].pop("duration_system")
    records = data["records"]
    for record in records:
        record["meta"].pop("duration_system")
        record["lead"].pop("resent_ticks")
    traces = {p.name: json.loads(p.read_text()) for p in (out / "traces").iterdir()}
    return glob, records, traces


@pytest.mark.slow
def test_an_interrupted_run_resumed_ends_as_an_uninterrupted_one(
    tmp_path: Path,
) -> None:
    routes = tmp_path / "short.yaml"
    routes.write_text(ROUTES)
    common = ["--routes", str(routes), "--agent", "expert", "--no-plots"]
    common += ["--repetitions", str(REPETITIONS)]
    total = 2 * REPETITIONS
    whole, cut = tmp_path / "whole", tmp_path / "cut"

    run = lead_eval(*common, "--out", str(whole), "--parallel", "2")
    out, _ = run.communicate(timeout=400)
    assert run.returncode == 0, out

    run = lead_eval(*common, "--out", str(cut), start_new_session=True)
    deadline = time.monotonic() + 300
    while progress(cut) < 1:
        assert run.poll() is None and time.monotonic() < deadline, run.stdout
        time.sleep(0.05)
    os.killpg(run.pid, signal.SIGINT)  # Ctrl-C, as a terminal sends it
    out, _ = run.communicate(timeout=120)
    assert run.returncode == 130, out
    assert "--resume drives the rest" in out
    done = progress(cut)
    assert 1 <= done < total, "the interrupt came too late to test anything"

    run = lead_eval(*common, "--out", str(cut), "--resume", "--parallel", "2")
    out, _ = run.communicate(timeout=400)
    assert run.returncode == 0, out
    assert f"resuming {cut}: {done} of {total} routes done" in out
    driven = [line for line in out.splitlines() if line.startswith("[")]
    assert len(driven) == total - done  # only what the checkpoint lacked

    glob, records, traces = comparable(cut)
    assert (glob, records, traces) == comparable(whole)
    assert glob["lead"]["routes"] == total and glob["status"] == "Completed"
    # Leaderboard 1.0 repetitions: index i * repetitions + r, one id per route
    assert [
        (r["index"], r["route_id"], r["lead"]["repetition"], r["lead"]["seed"])
        for r in records
    ] == [
        (i * REPETITIONS + k, f"RouteScenario_{i}", k, k)
        for i in range(2)
        for k in range(REPETITIONS)
    ]
    # two simulations side by side on one router: each record is of its own town
    assert [r["lead"]["town"] for r in records] == ["town02"] * 3 + ["town01"] * 3
    assert sorted(traces) == sorted(
        f"s-{town}.{k}.json" for town in ("town02", "town01") for k in range(3)
    )


def test_a_resume_of_another_evaluation_is_refused(tmp_path: Path) -> None:
    routes = tmp_path / "short.yaml"
    routes.write_text(ROUTES)
    out = tmp_path / "run"
    out.mkdir()
    (out / "results.json").write_text(
        json.dumps(
            {
                "_checkpoint": {"records": [], "progress": [0, 2]},
                "lead": {"agent": "lead", "routes_file": str(routes), "seed": 0},
            }
        )
    )
    run = lead_eval(
        "--routes", str(routes), "--agent", "expert", "--out", str(out), "--resume"
    )
    text, _ = run.communicate(timeout=120)
    assert run.returncode == 2
    assert "cannot resume" in text and "agent: 'lead' -> 'expert'" in text


def routes_loaded(log: Path) -> list[str]:
    """Route ids a world service loaded, from its JSON log lines."""
    ids = []
    for line in log.read_text().splitlines():
        try:
            entry = json.loads(line)
        except ValueError:
            continue
        if entry.get("event") == "route loaded":
            ids.append(entry["route"])
    return ids


@pytest.mark.slow
def test_two_simulations_side_by_side_drive_each_route_as_one_alone(
    tmp_path: Path,
) -> None:
    """``--parallel 2``: two stacks on one router under their own run ids,
    each driving its share of the routes; every record and trace is the one
    ``--parallel 1`` gives."""
    routes = tmp_path / "short.yaml"
    routes.write_text(ROUTES)
    common = ["--routes", str(routes), "--agent", "expert", "--no-plots"]
    common += ["--repetitions", "2"]
    outs = {n: tmp_path / f"parallel{n}" for n in (1, 2)}
    for n, out in outs.items():
        run = lead_eval(*common, "--out", str(out), "--parallel", str(n))
        text, _ = run.communicate(timeout=400)
        assert run.returncode == 0, text

    assert comparable(outs[2]) == comparable(outs[1])
    glob, records, _ = comparable(outs[2])
    assert glob["status"] == "Completed" and len(records) == 4
    assert [r["lead"]["town"] for r in records] == ["town02"] * 2 + ["town01"] * 2
    data = json.loads((outs[2] / "results.json").read_text())
    assert data["lead"]["parallel"] == 2
    # two world services, each loaded only what it drove: four routes in all
    logs = sorted((outs[2] / "logs").glob("sim-*.log"))
    shares = [routes_loaded(log) for log in logs]
    assert len(shares) == 2 and all(shares), shares
    assert sorted(shares[0] + shares[1]) == ["s-town01"] * 2 + ["s-town02"] * 2
