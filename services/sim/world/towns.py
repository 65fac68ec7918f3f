"""The seven named towns and the procedural generator.

Each named town covers one of the road typologies of the CARLA towns the
Leaderboard uses (``research/leaderboard.md`` §2): rural two-lane roads
(town01), an urban grid with signalised 4-way junctions (town02), multi-lane
boulevards (town03), a highway loop with ramps around a small town
(town04), complex junctions: 5-way, T and offset (town05), unsignalised
junctions with stop signs (town06), narrow residential streets with parked
cars (town07). Towns are built from fixed specs and a fixed seed, so they
are identical on every machine; :func:`procedural_town` makes new ones
from a seed for training data.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from schemas.sim import JunctionControl as J
from schemas.sim import LaneMarking
from services.driving.road import Town
from services.sim.world.town_builder import NodeSpec, RoadSpec, TownSpec, build_town

__all__ = ["NAMED_TOWNS", "load_town", "procedural_spec", "town_spec"]

NAMED_TOWNS = ("town01", "town02", "town03", "town04", "town05", "town06", "town07")
"""Names accepted by :func:`load_town`."""

URBAN_MPS = 11.0
"""Urban speed limit (40 km/h)."""
RESIDENTIAL_MPS = 8.3
RURAL_MPS = 15.0
BOULEVARD_MPS = 13.9
HIGHWAY_MPS = 22.0


def _wavy(
    a: tuple[float, float], b: tuple[float, float], amp: float, n: int, seed: int
) -> tuple:
    """Shape points bending a road between a and b (deterministic)."""
    rng = np.random.default_rng(seed)
    pa, pb = np.array(a, float), np.array(b, float)
    d = pb - pa
    normal = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9)
    pts = []
    for i in range(1, n + 1):
        t = i / (n + 1)
        pts.append(
            tuple(
                pa
                + d * t
                + normal
                * amp
                * math.sin(math.pi * t)
                * rng.uniform(0.4, 1.0)
                * (1 if i % 2 else -0.6)
            )
        )
    return tuple(pts)


def _grid_name(col: int, row: int) -> str:
    return f"{'abcdefgh'[col]}{row + 1}"


def _town01() -> TownSpec:
    """Rural: a loop of curving two-lane roads with T-junctions and one crossroad."""
    pos = {
        "w": (0.0, 0.0),
        "s": (520.0, -60.0),
        "e": (1000.0, 120.0),
        "ne": (940.0, 620.0),
        "n": (480.0, 720.0),
        "nw": (20.0, 600.0),
        "c": (500.0, 330.0),
        "far": (-300.0, 320.0),
    }
    ctl = {k: J.MINOR_STOP for k in pos}
    ctl["c"] = J.ALL_WAY_STOP
    major = {
        "w": ("s", "far"),
        "s": ("w", "e"),
        "e": ("s", "ne"),
        "ne": ("e", "n"),
        "n": ("ne", "nw"),
        "nw": ("n", "far"),
        "far": ("w", "nw"),
    }
    nodes = tuple(
        NodeSpec(k, *p, control=ctl[k], major=major.get(k, ())) for k, p in pos.items()
    )
    edges = [
        ("w", "s", 40),
        ("s", "e", 50),
        ("e", "ne", 60),
        ("ne", "n", 40),
        ("n", "nw", 50),
        ("nw", "far", 40),
        ("far", "w", 40),
        ("w", "c", 30),
        ("s", "c", 25),
        ("c", "n", 30),
        ("c", "e", 35),
    ]
    roads = tuple(
        RoadSpec(
            a,
            b,
            shape=_wavy(pos[a], pos[b], amp, 3, i),
            speed_limit_mps=RURAL_MPS,
            kind="rural",
            sidewalk=False,
            centre_marking=LaneMarking.DASHED,
        )
        for i, (a, b, amp) in enumerate(edges)
    )
    return TownSpec(
        "town01", 101, nodes, roads, building_depth_m=(8.0, 14.0), building_density=0.12
    )


def _grid(
    name: str,
    seed: int,
    cols: int,
    rows: int,
    spacing: tuple[float, float],
    inner: J,
    edge: J,
    road: dict,
    jitter: float = 0.0,
    **town: object,
) -> TownSpec:
    rng = np.random.default_rng(seed)
    nodes = []
    for c in range(cols):
        for r in range(rows):
            x = c * spacing[0] + (
                rng.uniform(-jitter, jitter) if 0 < c < cols - 1 else 0.0
            )
            y = r * spacing[1] + (
                rng.uniform(-jitter, jitter) if 0 < r < rows - 1 else 0.0
            )
            interior = 0 < c < cols - 1 and 0 < r < rows - 1
            corner = c in (0, cols - 1) and r in (0, rows - 1)
            control = inner if interior else (J.PRIORITY if corner else edge)
            major: tuple[str, ...] = ()
            if not interior and not corner:
                if c in (0, cols - 1):
                    major = (_grid_name(c, r - 1), _grid_name(c, r + 1))
                else:
                    major = (_grid_name(c - 1, r), _grid_name(c + 1, r))
            nodes.append(NodeSpec(_grid_name(c, r), x, y, control=control, major=major))
    roads = []
    for c in range(cols):
        for r in range(rows):
            if c + 1 < cols:
                roads.append(RoadSpec(_grid_name(c, r), _grid_name(c + 1, r), **road))
            if r + 1 < rows:
                roads.append(RoadSpec(_grid_name(c, r), _grid_name(c, r + 1), **road))
    return TownSpec(name, seed, tuple(nodes), tuple(roads), **town)  # type: ignore[arg-type]


def _town02() -> TownSpec:
    """Urban grid of 4x4 nodes, 130 m blocks, signalised 4-way junctions."""
    return _grid(
        "town02",
        202,
        4,
        4,
        (130.0, 130.0),
        J.SIGNAL,
        J.SIGNAL,
        {"speed_limit_mps": URBAN_MPS},
        building_density=0.9,
    )


def _town03() -> TownSpec:
    """Boulevards: two lanes each way with a median, crossing 1+1 streets."""
    nodes, roads = [], []
    xs, ys = (0.0, 230.0, 460.0, 690.0), (0.0, 240.0, 480.0)
    for c, x in enumerate(xs):
        for r, y in enumerate(ys):
            corner = c in (0, len(xs) - 1) and r in (0, len(ys) - 1)
            nodes.append(
                NodeSpec(
                    _grid_name(c, r), x, y, control=J.PRIORITY if corner else J.SIGNAL
                )
            )
    boulevard = {
        "lanes_fwd": 2,
        "lanes_bwd": 2,
        "median_m": 2.0,
        "speed_limit_mps": BOULEVARD_MPS,
        "kind": "urban",
    }
    street = {"speed_limit_mps": URBAN_MPS}
    for c in range(len(xs)):
        for r in range(len(ys)):
            if c + 1 < len(xs):
                roads.append(
                    RoadSpec(
                        _grid_name(c, r),
                        _grid_name(c + 1, r),
                        **(boulevard if r != 2 else street),
                    )
                )
            if r + 1 < len(ys):
                roads.append(
                    RoadSpec(
                        _grid_name(c, r),
                        _grid_name(c, r + 1),
                        **(boulevard if c in (1, 2) else street),
                    )
                )
    return TownSpec(
        "town03",
        303,
        tuple(nodes),
        tuple(roads),
        building_density=0.85,
        building_depth_m=(14.0, 28.0),
    )


def _town04() -> TownSpec:
    """A one-way two-lane highway loop (clockwise) with two interchanges
    whose ramps leave and join on the right, around a small town."""
    half_x, half_y = 420.0, 360.0
    nodes = [
        NodeSpec("hd_e", half_x, 200.0, control=J.MERGE, radius_m=22.0),
        NodeSpec(
            "hm_e", half_x, -200.0, control=J.MERGE, radius_m=22.0, major=("hd_e",)
        ),
        NodeSpec("hd_w", -half_x, -200.0, control=J.MERGE, radius_m=22.0),
        NodeSpec(
            "hm_w", -half_x, 200.0, control=J.MERGE, radius_m=22.0, major=("hd_w",)
        ),
    ]
    xs, ys = (-250.0, 0.0, 250.0), (-100.0, 100.0)
    for c, x in enumerate(xs):
        for r, y in enumerate(ys):
            nodes.append(
                NodeSpec(
                    _grid_name(c, r),
                    x,
                    y,
                    control=J.SIGNAL if c == 1 else J.ALL_WAY_STOP,
                )
            )
    r_c = 90.0

    def corner(cx: float, cy: float, a0: float, a1: float) -> list[tuple[float, float]]:
        return [
            (cx + r_c * math.cos(a), cy + r_c * math.sin(a))
            for a in np.linspace(a0, a1, 7)
        ]

    se = corner(half_x - r_c, -half_y + r_c, 0.0, -math.pi / 2)
    sw = corner(-half_x + r_c, -half_y + r_c, -math.pi / 2, -math.pi)
    nw = corner(-half_x + r_c, half_y - r_c, math.pi, math.pi / 2)
    ne = corner(half_x - r_c, half_y - r_c, math.pi / 2, 0.0)
    hw = {
        "lanes_fwd": 2,
        "lanes_bwd": 0,
        "lane_width_m": 3.75,
        "speed_limit_mps": HIGHWAY_MPS,
        "kind": "highway",
        "sidewalk": False,
        "buildings": False,
    }
    ramp = {
        "lanes_fwd": 1,
        "lanes_bwd": 0,
        "lane_width_m": 3.75,
        "speed_limit_mps": 15.0,
        "kind": "highway",
        "sidewalk": False,
        "buildings": False,
    }
    town = {"speed_limit_mps": URBAN_MPS}
    roads = [
        RoadSpec("hd_e", "hm_e", **hw),
        RoadSpec("hm_e", "hd_w", shape=tuple(se + sw), **hw),
        RoadSpec("hd_w", "hm_w", **hw),
        RoadSpec("hm_w", "hd_e", shape=tuple(nw + ne), **hw),
        RoadSpec(
            "hd_e",
            "c2",
            shape=(
                (half_x - 14.0, 150.0),
                (half_x - 60.0, 108.0),
                (half_x - 120.0, 100.0),
            ),
            **ramp,
        ),
        RoadSpec(
            "c1",
            "hm_e",
            shape=(
                (half_x - 120.0, -100.0),
                (half_x - 60.0, -108.0),
                (half_x - 14.0, -150.0),
            ),
            **ramp,
        ),
        RoadSpec(
            "hd_w",
            "a1",
            shape=(
                (-half_x + 14.0, -150.0),
                (-half_x + 60.0, -108.0),
                (-half_x + 120.0, -100.0),
            ),
            **ramp,
        ),
        RoadSpec(
            "a2",
            "hm_w",
            shape=(
                (-half_x + 120.0, 100.0),
                (-half_x + 60.0, 108.0),
                (-half_x + 14.0, 150.0),
            ),
            **ramp,
        ),
    ]
    for c in range(3):
        for r in range(2):
            if c + 1 < 3:
                roads.append(RoadSpec(_grid_name(c, r), _grid_name(c + 1, r), **town))
            if r + 1 < 2:
                roads.append(RoadSpec(_grid_name(c, r), _grid_name(c, r + 1), **town))
    return TownSpec("town04", 404, tuple(nodes), tuple(roads), building_density=0.7)


def _town05() -> TownSpec:
    """Complex junctions: a signalised 5-way, offset T pairs, a skewed crossroad."""
    pos = {
        "p5": (0.0, 0.0),  # five-way
        "n": (20.0, 260.0),
        "ne": (300.0, 210.0),
        "se": (240.0, -230.0),
        "sw": (-260.0, -180.0),
        "w": (-300.0, 60.0),
        "t1": (300.0, 20.0),
        "t2": (300.0, -40.0),  # offset junction on the east road
        "far_e": (560.0, -10.0),
        "nn": (-260.0, 300.0),
        "ss": (20.0, -420.0),
    }
    ctl = {k: J.SIGNAL for k in pos}
    ctl.update(
        {
            "t1": J.MINOR_STOP,
            "t2": J.MINOR_STOP,
            "far_e": J.PRIORITY,
            "nn": J.PRIORITY,
            "ss": J.PRIORITY,
        }
    )
    major = {"t1": ("ne", "t2"), "t2": ("t1", "se")}
    nodes = tuple(
        NodeSpec(k, *p, control=ctl[k], major=major.get(k, ())) for k, p in pos.items()
    )
    street = {"speed_limit_mps": URBAN_MPS}
    wide = {"lanes_fwd": 2, "lanes_bwd": 2, "speed_limit_mps": BOULEVARD_MPS}
    roads = (
        RoadSpec("p5", "n", **wide),
        RoadSpec("p5", "sw", **street),
        RoadSpec("p5", "w", **street),
        RoadSpec("p5", "se", **street),
        RoadSpec("p5", "t1", **street),
        RoadSpec("ne", "t1", **street),
        RoadSpec("t1", "t2", **street),
        RoadSpec("t2", "se", **street),
        RoadSpec("t2", "far_e", **street),
        RoadSpec("n", "ne", **street),
        RoadSpec("ne", "far_e", **street),
        RoadSpec("far_e", "se", shape=((520.0, -200.0),), **street),
        RoadSpec("w", "sw", **street),
        RoadSpec("w", "nn", **street),
        RoadSpec("nn", "n", **wide),
        RoadSpec("sw", "ss", **street),
        RoadSpec("ss", "se", **street),
    )
    return TownSpec("town05", 505, nodes, roads, building_density=0.85)


def _town06() -> TownSpec:
    """Suburban grid with all-way stops inside and minor-road stops at the edge."""
    return _grid(
        "town06",
        606,
        4,
        3,
        (150.0, 140.0),
        J.ALL_WAY_STOP,
        J.MINOR_STOP,
        {"speed_limit_mps": URBAN_MPS},
        jitter=12.0,
        building_density=0.6,
        building_depth_m=(10.0, 16.0),
    )


def _town07() -> TownSpec:
    """Narrow residential streets (3 m lanes) with cars parked at both kerbs."""
    return _grid(
        "town07",
        707,
        4,
        3,
        (120.0, 110.0),
        J.MINOR_STOP,
        J.MINOR_STOP,
        {
            "speed_limit_mps": RESIDENTIAL_MPS,
            "lane_width_m": 3.0,
            "parking": True,
            "kind": "residential",
            "centre_marking": LaneMarking.DASHED,
        },
        jitter=10.0,
        building_density=0.9,
        building_depth_m=(9.0, 14.0),
    )


_SPECS = {
    "town01": _town01,
    "town02": _town02,
    "town03": _town03,
    "town04": _town04,
    "town05": _town05,
    "town06": _town06,
    "town07": _town07,
}


def procedural_spec(seed: int) -> TownSpec:
    """A random grid town: jittered nodes, mixed lane counts and controls."""
    rng = np.random.default_rng(seed)
    cols, rows = int(rng.integers(3, 5)), int(rng.integers(3, 5))
    spacing = (float(rng.uniform(110, 170)), float(rng.uniform(110, 170)))
    controls = [J.SIGNAL, J.ALL_WAY_STOP, J.MINOR_STOP, J.PRIORITY]
    nodes, roads = [], []
    for c in range(cols):
        for r in range(rows):
            interior = 0 < c < cols - 1 and 0 < r < rows - 1
            jitter = 15.0 if interior else 0.0
            x = c * spacing[0] + float(rng.uniform(-jitter, jitter))
            y = r * spacing[1] + float(rng.uniform(-jitter, jitter))
            control = controls[int(rng.integers(0, 4))] if interior else J.MINOR_STOP
            major: tuple[str, ...] = ()
            if not interior:
                if c in (0, cols - 1) and 0 < r < rows - 1:
                    major = (_grid_name(c, r - 1), _grid_name(c, r + 1))
                elif r in (0, rows - 1) and 0 < c < cols - 1:
                    major = (_grid_name(c - 1, r), _grid_name(c + 1, r))
                else:
                    control = J.PRIORITY
            elif control in (J.MINOR_STOP, J.PRIORITY):
                major = (_grid_name(c - 1, r), _grid_name(c + 1, r))
            nodes.append(NodeSpec(_grid_name(c, r), x, y, control=control, major=major))
    for c in range(cols):
        for r in range(rows):
            for dc, dr in ((1, 0), (0, 1)):
                if c + dc >= cols or r + dr >= rows:
                    continue
                kind = rng.choice(
                    ["urban", "urban", "boulevard", "residential", "rural"]
                )
                road: dict = {"speed_limit_mps": URBAN_MPS}
                if kind == "boulevard":
                    road = {
                        "lanes_fwd": 2,
                        "lanes_bwd": 2,
                        "speed_limit_mps": BOULEVARD_MPS,
                    }
                elif kind == "residential":
                    road = {
                        "lane_width_m": 3.0,
                        "parking": True,
                        "kind": "residential",
                        "speed_limit_mps": RESIDENTIAL_MPS,
                        "centre_marking": LaneMarking.DASHED,
                    }
                elif kind == "rural":
                    road = {
                        "kind": "rural",
                        "sidewalk": False,
                        "speed_limit_mps": 13.0,
                        "centre_marking": LaneMarking.DASHED,
                        "buildings": False,
                    }
                roads.append(
                    RoadSpec(_grid_name(c, r), _grid_name(c + dc, r + dr), **road)
                )
    return TownSpec(
        f"procedural-{seed}",
        seed,
        tuple(nodes),
        tuple(roads),
        building_density=float(rng.uniform(0.4, 0.9)),
    )


def town_spec(name: str, seed: int | None = None) -> TownSpec:
    """The spec of a named town, or of ``procedural`` with a seed."""
    if name == "procedural":
        if seed is None:
            raise ValueError("a procedural town needs a seed")
        return procedural_spec(seed)
    try:
        return _SPECS[name]()
    except KeyError:
        raise ValueError(
            f"unknown town {name!r} (known: {', '.join(NAMED_TOWNS)}, procedural)"
        ) from None


@functools.lru_cache(maxsize=8)
def load_town(name: str, seed: int | None = None) -> Town:
    """Build (once per process) a named or procedural town."""
    return build_town(town_spec(name, seed))
