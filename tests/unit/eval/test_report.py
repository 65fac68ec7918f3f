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
from services.eval.report import (
    MIN_STANDSTILL_S,
    end_reason,
    plot_route,
    standstills,
)
from services.sim.scoring import InfractionKind


def trace_row(t: float, x: float, y: float, v: float) -> list[Any]:
    return [t, x, y, v, "expert"]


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


def test_route_plot_marks_the_stand_the_infraction_and_the_end(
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
        rows.append(trace_row(t, *at(s), 8.0))
        t += 0.5
    stand_xy = at(half)
    for _ in range(61):
        rows.append(trace_row(t, *stand_xy, 0.0))
        t += 0.5
    for s in np.arange(half + 4.0, half + 40.0, 4.0):
        rows.append(trace_row(t, *at(s), 8.0))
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
        route=np.array(route_xy),
        driven=np.array([r[1:3] for r in rows]),
        driven_modes=["expert"] * len(rows),
        bounds=(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
        px_per_m=2.0,
        max_px=1600,
    )
    base = np.asarray(Image.open(bare).convert("RGB")).astype(int)
    # the picture is the bare map under a header, with a legend below
    assert image.shape[0] > base.shape[0] + 120
    h, w = base.shape[:2]
    head = next(
        row
        for row in range(image.shape[0] - h + 1)
        if (image[row, :w] == base[0]).all()
    )
    assert np.abs(image[head : head + h, :w] - base).mean() < 10  # marks only
    assert head > 80  # room for five lines of header

    k = min(2.0, 1600 / max(hi[0] - lo[0], hi[1] - lo[1]))

    def px(x: float, y: float) -> tuple[int, int]:
        return (
            round((x - lo[0]) * k),
            head + round(math.ceil((hi[1] - lo[1]) * k) - (y - lo[1]) * k),
        )

    def near(xy: tuple[float, float], colour: tuple[int, int, int], r: int) -> bool:
        u, v = px(*xy)
        patch = image[v - r : v + r + 1, u - r : u + r + 1]
        return bool((np.abs(patch - np.array(colour)).sum(axis=2) < 60).any())

    assert near(stand_xy, (255, 170, 0), 22)  # orange ring of the 30 s stand
    assert near(hit_xy, (255, 40, 40), 10)  # red cross of the collision
    assert near(tuple(rows[-1][1:3]), (255, 255, 255), 6)  # white end square
    assert not near(at(half / 2), (255, 170, 0), 6)  # no ring where it drove on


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
