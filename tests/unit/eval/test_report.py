"""The evaluation's report: what the route plot marks, and that the evaluator
never loads the world."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from schemas.route import RouteSpec
from services.driving import map_codec
from services.driving.route import plan_route
from services.eval.draw import DECISION_COLOUR, INFRACTION_COLOUR, mode_colour
from services.eval.report import (
    MIN_STANDSTILL_S,
    end_reason,
    format_table,
    plot_route,
    standstills,
    table_one,
)
from services.sim.scoring import InfractionKind


def trace_row(
    t: float, x: float, y: float, v: float, mode: str = "expert"
) -> list[Any]:
    return [t, x, y, v, mode]


def test_standstills_find_each_stop_of_the_trace_and_how_long_it_lasted() -> None:
    rows = [trace_row(0.5 * i, float(i), 0.0, 5.0) for i in range(10)]
    rows += [trace_row(5.0 + 0.5 * i, 10.0, 0.0, 0.0) for i in range(25)]  # 12 s still
    rows += [trace_row(17.5 + 0.5 * i, 11.0 + i, 0.0, 5.0) for i in range(4)]
    rows += [
        trace_row(19.5 + 0.5 * i, 15.0, 0.0, 0.05) for i in range(3)
    ]  # 1 s: too short
    rows += [trace_row(21.0, 30.0, 0.0, 5.0)]
    rows += [trace_row(21.5 + 0.5 * i, 40.0, 1.0, 0.0) for i in range(9)]  # at the end
    found = standstills(rows)
    assert [(s.x_m, s.y_m, s.start_s, s.duration_s, s.stops) for s in found] == [
        (10.0, 0.0, 5.0, 12.5, 1),
        (40.0, 1.0, 21.5, 4.0, 1),
    ]
    assert MIN_STANDSTILL_S == 2.0
    assert standstills(rows, speed_mps=0.01)[0].duration_s == 12.5


def test_standstills_creeping_in_a_queue_make_one_mark() -> None:
    rows = []
    for k in range(3):  # three 5 s stands, 4 m apart, with a 1 s creep between
        t0 = 6.0 * k
        rows += [trace_row(t0 + 0.5 * i, 4.0 * k, 0.0, 0.0) for i in range(10)]
        rows += [
            trace_row(t0 + 5.0 + 0.5 * i, 4.0 * k + 2.0, 0.0, 3.0) for i in range(2)
        ]
    (mark,) = standstills(rows)
    assert (mark.x_m, mark.start_s, mark.stops) == (0.0, 0.0, 3)
    assert mark.duration_s == pytest.approx(15.0)
    assert len(standstills(rows, merge_m=1.0)) == 3


@pytest.mark.parametrize(
    ("status", "words"),
    [
        ("Completed", "reached the end of the route"),
        ("Failed - Agent got blocked", "stood still for more than 180 s"),
        ("Failed - Agent timed out", "ran out of the route's 85 s of sim time"),
        ("Failed - Agent deviated from the route", "30 m or more off the route"),
        ("Failed - Agent stopped answering", "the agent stopped sending controls"),
        ("Failed - Simulation crashed (KeyError)", "simulation crashed (KeyError)"),
    ],
)
def test_end_reason_says_why_in_words(status: str, words: str) -> None:
    record = {"status": status, "meta": {"route_length": 100.0}}
    assert words in end_reason(record)


@pytest.fixture(scope="module")
def town02() -> Any:
    from services.sim.world.towns import load_town

    return map_codec.town_from_map(map_codec.map_data(load_town("town02")))


def test_route_plot_marks_the_stand_the_infraction_the_decision_and_the_end(
    tmp_path: Path, town02: Any
) -> None:
    spec = RouteSpec(id="t", town="town02", path=["a1", "b1", "b2"])
    dense = plan_route(town02, spec).dense
    steps = np.hypot(*np.diff(dense, axis=0).T)
    s_m = np.concatenate(([0.0], np.cumsum(steps)))
    half = float(s_m[-1]) / 2

    def at(s: float) -> tuple[float, float]:
        return float(np.interp(s, s_m, dense[:, 0])), float(
            np.interp(s, s_m, dense[:, 1])
        )

    rows, t = [], 0.0
    for s in np.arange(0.0, half, 4.0):  # 8 m/s to half way, 30 s stand, then on
        rows.append(trace_row(t, *at(s), 8.0, "e2e"))
        t += 0.5
    stand_xy, stand_t = at(half), t
    for k in range(61):
        rows.append(
            trace_row(t, *stand_xy, 0.0, "protective_stop" if k < 40 else "await_llm")
        )
        t += 0.5
    for s in np.arange(half + 4.0, half + 40.0, 4.0):
        rows.append(trace_row(t, *at(s), 4.0, "slow_exec"))
        t += 0.5
    hit_xy = at(half + 20.0)
    record = {
        "route_id": "RouteScenario_3",
        "index": 0,
        "status": "Failed - Agent got blocked",
        "scores": {"score_route": 55.0, "score_penalty": 0.6, "score_composed": 33.0},
        "meta": {"route_length": float(s_m[-1]), "duration_game": t},
        "infractions": {str(k): [] for k in InfractionKind}
        | {"collisions_vehicle": ["x"], "vehicle_blocked": ["y"]},
        "lead": {
            "route_file_id": "town02-x",
            "town": "town02",
            "events": [
                {
                    "kind": "collisions_vehicle",
                    "sim_time_s": 40.0,
                    "x_m": hit_xy[0],
                    "y_m": hit_xy[1],
                },
            ],
            "decisions": [decision(stand_t + 20.0, "OVERTAKE_LEFT")],
            "scenarios": [
                {"type": "broken_down_vehicle", "trigger_m": 0.25 * half, "fired": True}
            ],
            "mode_time_s": {"e2e": 20.0, "protective_stop": 20.0, "slow_exec": 5.0},
        },
    }
    route_xy = dense[::5].tolist()
    out = plot_route(
        record, {"trace": rows, "route_xy": route_xy}, tmp_path / "p.png", town02
    )
    assert out is not None
    image = np.asarray(Image.open(out).convert("RGB")).astype(int)
    bare = tmp_path / "bare.png"
    from services.sim.world.graphics import render_town

    pts = np.vstack([np.array(route_xy), np.array([r[1:3] for r in rows])])
    lo, hi = pts.min(axis=0) - 60.0, pts.max(axis=0) + 60.0
    render_town(
        town02,
        bare,
        bounds=(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
        px_per_m=2.0,
        max_px=1600,
    )
    base = np.asarray(Image.open(bare).convert("RGB")).astype(int)
    # the picture is the bare map under a header, with a legend below
    assert image.shape[0] > base.shape[0] + 160
    h, w = base.shape[:2]
    head = next(
        row
        for row in range(image.shape[0] - h + 1)
        if (image[row, :w] == base[0]).all()
    )
    assert np.abs(image[head : head + h, :w] - base).mean() < 12  # marks only
    assert head > 120  # room for the header's seven lines

    k = min(2.0, 1600 / max(hi[0] - lo[0], hi[1] - lo[1]))
    drawn = np.abs(image[head : head + h, :w] - base).sum(axis=2) > 30

    def px(x: float, y: float) -> tuple[int, int]:
        return (
            round((x - lo[0]) * k),
            round(math.ceil((hi[1] - lo[1]) * k) - (y - lo[1]) * k),
        )

    def marked(xy: tuple[float, float], colour: tuple[int, int, int], r: int) -> bool:
        """A pixel of ``colour`` that the bare map does not have, near ``xy``."""
        u, v = px(*xy)
        patch = image[head + v - r : head + v + r + 1, u - r : u + r + 1]
        near = np.abs(patch - np.array(colour)).sum(axis=2) < 60
        return bool((near & drawn[v - r : v + r + 1, u - r : u + r + 1]).any())

    assert marked(stand_xy, (255, 255, 255), 22)  # white ring of the 30 s stand
    assert marked(stand_xy, DECISION_COLOUR, 9)  # the decision took effect there
    assert marked(hit_xy, INFRACTION_COLOUR, 10)  # red cross of the collision
    assert marked(tuple(rows[-1][1:3]), (255, 255, 255), 6)  # white end square
    assert marked(at(0.25 * half), (255, 225, 120), 9)  # the scenario's trigger
    assert marked(at(0.5 * half), mode_colour("e2e"), 4)  # path coloured by mode
    assert marked(at(half + 12.0), mode_colour("slow_exec"), 4)
    assert not marked(at(0.5 * half), (255, 255, 255), 6)  # no ring where it drove


def decision(asked_s: float, choice: str) -> dict[str, Any]:
    """A decision record as the results hold it (the last update of one query)."""
    return {
        "request_id": f"q{asked_s:.0f}",
        "decision": choice,
        "sim_time_s": asked_s + 9.0,
        "sim_latency_s": 1.5,
        "query": {"sim_time_s": asked_s, "stopped_for_s": 8.0},
    }


def test_the_evaluator_loads_neither_the_world_nor_pymunk() -> None:
    code = (
        "import sys, services.eval.main, services.eval.report, services.eval.runner\n"
        "bad = [m for m in ('pymunk', 'services.sim.world.world',"
        " 'services.sim.world.towns', 'services.driving.route') if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == ""


def lb_record(
    index: int,
    status: str,
    rc: float,
    ip: float,
    length_m: float,
    infractions: dict[str, int] | None = None,
    decisions: int = 0,
) -> dict[str, Any]:
    counts = {str(k): 0 for k in InfractionKind} | (infractions or {})
    return {
        "index": index,
        "route_id": f"RouteScenario_{index}",
        "status": status,
        "scores": {"score_route": rc, "score_penalty": ip, "score_composed": rc * ip},
        "meta": {
            "route_length": length_m,
            "duration_game": 100.0 + index,
            "duration_system": 10.0,
        },
        "infractions": {k: ["x"] * n for k, n in counts.items()},
        "lead": {"route_file_id": f"r{index}", "decisions": [{}] * decisions},
    }


def test_the_table_has_the_paper_table_one_columns_and_rates_per_km() -> None:
    records = [
        lb_record(0, "Completed", 100.0, 0.6, 2000.0, {"collisions_vehicle": 1}, 2),
        lb_record(
            1, "Failed - Agent got blocked", 50.0, 1.0, 2000.0, {"vehicle_blocked": 1}
        ),
        lb_record(
            2,
            "Failed - Agent timed out",
            50.0,
            1.0,
            2000.0,
            {"route_timeout": 1, "red_light": 1},
        ),
    ]
    table = format_table(records, 4)
    lines = table.splitlines()
    assert lines[0].split()[:6] == ["route", "status", "DS", "RC", "IP", "km"]
    assert lines[2].split()[-3:] == ["1", "2", "100.0"]  # infractions, LLM, time
    head = next(line for line in lines if "route timeouts" in line)
    assert head.split()[:3] == ["DS", "RC", "IP"] and "agent blocked" in head
    glob = next(line for line in lines if line.startswith("GLOBAL"))
    # four routes in the file, one missing: the means count it as zero
    assert glob.split()[3:6] == ["40.00", "50.00", "0.650"]
    assert "1 (0.25/km)" in glob  # timeouts and blocked over 4 km driven
    assert "0.50/km" in glob  # vehicle collision + red light over 4 km
    at = next(i for i, line in enumerate(lines) if line.startswith("infractions per"))
    assert "4.00 km driven" in lines[at]
    assert "vehicles 0.25" in lines[at + 1] and "red lights 0.25" in lines[at + 1]
    assert "route timeouts 0.25 | agent blocked 0.25" in lines[at + 2]
    assert table_one(records, 3).count("GLOBAL (3/3 routes)") == 1


def arbiter_rows() -> dict[str, Any]:
    rows = []
    for tick in range(0, 800, 10):
        t = tick * 0.05
        mode = "e2e" if t < 10 else "protective_stop" if t < 18 else "await_llm"
        mode = "slow_exec" if t >= 19.5 else mode
        timer = min(max(t - 10.0, 0.0), 9.5) if t < 19.5 else 0.0
        rule = "plan_speed" if t < 8 else "idm_follow" if t < 19.5 else "slow_follow"
        rows.append([t, tick, mode, timer, rule, 5.0, mode == "await_llm", ""])
    from services.eval.watch import ARBITER_COLUMNS

    return {"columns": list(ARBITER_COLUMNS), "rows": rows}


def colour_pixels(path: Path, colour: tuple[int, int, int]) -> int:
    with Image.open(path) as picture:
        image = np.asarray(picture.convert("RGB")).astype(int)
    return int((np.abs(image - np.array(colour)).sum(axis=2) < 30).sum())


def test_the_timeline_shows_speed_modes_stop_timer_rules_and_decisions(
    tmp_path: Path,
) -> None:
    from services.eval.timeline import TIMER_COLOUR, plot_timeline

    trace = [
        trace_row(0.5 * i, float(i), 0.0, 8.0 if i < 20 or i > 40 else 0.0, "e2e")
        for i in range(80)
    ]
    record = lb_record(0, "Completed", 100.0, 1.0, 400.0)
    record["lead"]["decisions"] = [decision(18.0, "OVERTAKE_LEFT")]
    full = plot_timeline(
        record,
        {"trace": trace, "arbiter": arbiter_rows()},
        tmp_path / "full.png",
    )
    bare = plot_timeline(record, {"trace": trace}, tmp_path / "bare.png")
    assert full is not None and bare is not None
    for mode in ("e2e", "protective_stop", "await_llm", "slow_exec"):
        assert colour_pixels(full, mode_colour(mode)) > 200, mode
    assert colour_pixels(full, TIMER_COLOUR) > 100
    assert colour_pixels(full, DECISION_COLOUR) > 50  # query mark and its line
    # without arbiter samples: no stop timer, no rules, a shorter picture
    assert colour_pixels(bare, TIMER_COLOUR) == 0
    with Image.open(bare) as b, Image.open(full) as f:
        assert b.height < f.height - 150
    assert plot_timeline(record, {"trace": []}, tmp_path / "none.png") is None
