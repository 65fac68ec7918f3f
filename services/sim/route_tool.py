"""Generate route files: the shipped ones, and random sets.

``python -m services.sim.route_tool --out routes`` writes
``leaderboard_v1.yaml`` (26 routes over the seven towns, 0.4-2.5 km, with
scenarios placed where their geometry allows: obstacles on straight
two-way stretches, junction scenarios before the right kind of junction)
and ``ablation_long.yaml`` (``town01-long``, ``town02-long``,
``town04-long`` with more edge cases as they go, as in the paper's
ablation). Run it again after changing a town and review the diff.

``python -m services.sim.route_tool random --count N --seed S --out FILE``
writes N random routes (:func:`random_routes`): procedural towns of any
seed and the named towns, 20-70 vehicles, 0-30 pedestrians, parked cars
and 1-3 scenarios of mixed types per route, each placed where its
geometry allows (``--props LO,HI`` adds props beside the route; none by
default, so that a set's routes stay what they were). The same seed
gives the same file; data collection draws its routes from the same
function.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import yaml

from schemas.route import RouteSpec, ScenarioSpec, ScenarioType, TrafficSpec
from schemas.sim import JunctionControl, TurnKind
from services.driving.road import Town
from services.driving.route import PlannedRoute, RouteError, plan_route
from services.sim.world.towns import NAMED_TOWNS, load_town

__all__ = [
    "PROCEDURAL",
    "RandomRouteSettings",
    "generate",
    "main",
    "random_route",
    "random_routes",
]

T = ScenarioType
MIN_SPACING_M = 130.0
"""Distance kept between two scenario triggers on one route."""
START_CLEAR_M = 40.0


@dataclass
class _Marks:
    """Where a planned route runs straight and where it crosses junctions."""

    stretches: list[tuple[float, float, int]]
    """(start, end, lane) of runs on one driving lane."""
    junctions: list[tuple[float, float, int]]
    """(start, end, connector) of runs through a junction."""


def _marks(town: Town, route: PlannedRoute) -> _Marks:
    s = np.concatenate(
        ([0.0], np.cumsum(np.linalg.norm(np.diff(route.dense, axis=0), axis=1)))
    )
    lanes = route.dense_lane
    stretches, junctions = [], []
    i = 0
    while i < len(lanes):
        j = i
        while j + 1 < len(lanes) and lanes[j + 1] == lanes[i]:
            j += 1
        lane = town.lanes[int(lanes[i])]
        target = junctions if lane.is_connector else stretches
        target.append((float(s[i]), float(s[j]), int(lanes[i])))
        i = j + 1
    return _Marks(stretches, junctions)


def _two_way(town: Town, lane_id: int) -> bool:
    lane = town.lanes[lane_id]
    return lane.left_id >= 0 and not lane.left_same_direction


def _multi_lane(town: Town, lane_id: int) -> bool:
    lane = town.lanes[lane_id]
    return (lane.left_id >= 0 and lane.left_same_direction) or (
        lane.right_id >= 0 and lane.right_same_direction
    )


def _stretch_trigger(marks: _Marks, need_m: float, town: Town, pred) -> list[float]:
    """Trigger points whose next ``need_m`` metres lie on one suitable lane."""
    out = []
    for start, end, lane in marks.stretches:
        if not pred(town, lane):
            continue
        d = start + 15.0
        while d + need_m <= end - 15.0:
            out.append(d)
            d += 25.0
    return out


def _junction_trigger(marks: _Marks, town: Town, before_m: float, pred) -> list[float]:
    out = []
    for start, _end, conn in marks.junctions:
        lane = town.lanes[conn]
        junction = town.junctions[lane.junction_id]
        if len(junction.connectors) <= 2 or not pred(town, lane, junction):
            continue
        if start - before_m > START_CLEAR_M:
            out.append(start - before_m)
    return out


def _any(town: Town, lane: int) -> bool:
    return True


def _candidates(kind: ScenarioType, marks: _Marks, town: Town) -> list[float]:
    straight = {
        T.CONTROL_LOSS: (100.0, _any),
        T.LEAD_VEHICLE_BRAKE: (75.0, _any),
        T.OCCLUDED_PEDESTRIAN: (30.0, _any),
        T.SLOW_LEAD_VEHICLE: (80.0, _any),
        T.OVERTAKE_ONCOMING: (110.0, _two_way),
        T.BROKEN_DOWN_VEHICLE: (100.0, _two_way),
        T.CONSTRUCTION_ZONE: (
            85.0,
            lambda t, lane: _two_way(t, lane) or _multi_lane(t, lane),
        ),
        T.DOUBLE_PARKED: (90.0, _two_way),
        T.KERB_PEDESTRIAN: (40.0, _any),
    }
    if kind in straight:
        need, pred = straight[kind]
        return _stretch_trigger(marks, need, town, pred)
    signal = {JunctionControl.SIGNAL}
    unsignalised = {
        JunctionControl.ALL_WAY_STOP,
        JunctionControl.MINOR_STOP,
        JunctionControl.PRIORITY,
    }
    junction = {
        T.CYCLIST_AFTER_TURN: (
            15.0,
            lambda t, lane, j: lane.turn in (TurnKind.LEFT, TurnKind.RIGHT),
        ),
        T.RED_LIGHT_RUNNER: (45.0, lambda t, lane, j: j.control in signal),
        T.UNPROTECTED_LEFT: (45.0, lambda t, lane, j: lane.turn is TurnKind.LEFT),
        T.RIGHT_TURN_CROSSING: (45.0, lambda t, lane, j: lane.turn is TurnKind.RIGHT),
        T.UNSIGNALISED_JUNCTION: (45.0, lambda t, lane, j: j.control in unsignalised),
        T.JUNCTION_DEADLOCK: (50.0, lambda t, lane, j: True),
    }
    before, pred = junction[kind]
    return _junction_trigger(marks, town, before, pred)


def _neighbours(town: Town, node: str) -> list[str]:
    out = []
    for road in town.roads:
        if road.a == node and road.forward:
            out.append(road.b)
        elif road.b == node and road.backward:
            out.append(road.a)
    return sorted(out)


def _walk(town: Town, rng: np.random.Generator, target_m: float) -> list[str]:
    nodes = sorted(n for n in town.nodes if _neighbours(town, n))
    path = [nodes[int(rng.integers(0, len(nodes)))]]
    used: set[tuple[str, str]] = set()
    length = 0.0
    while length < target_m and len(path) < 40:
        here = path[-1]
        options = [
            n
            for n in _neighbours(town, here)
            if (len(path) < 2 or n != path[-2]) and (here, n) not in used
        ]
        if not options:
            break
        nxt = options[int(rng.integers(0, len(options)))]
        used.add((here, nxt))
        length += town.road_between(here, nxt).centre.length
        path.append(nxt)
    return path


def _place(
    kinds: list[ScenarioType],
    marks: _Marks,
    town: Town,
    length_m: float,
    rng: np.random.Generator,
    limit: int | None = None,
) -> list[ScenarioSpec]:
    """Scenarios of ``kinds`` (in order) at trigger points their geometry allows.

    A kind without a valid spot, at least ``MIN_SPACING_M`` from the ones
    already placed, is left out; with ``limit`` it stops after that many.
    """
    placed: list[ScenarioSpec] = []
    for kind in kinds:
        if limit is not None and len(placed) >= limit:
            break
        taken = [p.trigger_m for p in placed]
        options = [
            d
            for d in _candidates(kind, marks, town)
            if d >= START_CLEAR_M
            and d < length_m - 60.0
            and all(abs(d - t) >= MIN_SPACING_M for t in taken)
        ]
        if options:
            d = options[int(rng.integers(0, len(options)))]
            placed.append(
                ScenarioSpec(
                    id=f"{kind.value}-{len(placed)}",
                    type=kind,
                    trigger_m=round(d, 1),
                )
            )
    return sorted(placed, key=lambda p: p.trigger_m)


def _search(
    town: Town,
    rng: np.random.Generator,
    length_m: tuple[float, float],
    tries: int,
    spec_of: Callable[[list[str]], RouteSpec],
    place: Callable[[_Marks, float], list[ScenarioSpec]],
    enough: int,
) -> tuple[int, RouteSpec] | None:
    """Random walks until one plans within ``length_m`` with ``enough``
    scenarios placed; the walk that placed most, with that count."""
    best: tuple[int, RouteSpec] | None = None
    for _ in range(tries):
        target = float(rng.uniform(*length_m))
        path = _walk(town, rng, target / 0.9)
        if len(path) < 2:
            continue
        spec = spec_of(path)
        try:
            planned = plan_route(town, spec)
        except RouteError:
            continue
        if not length_m[0] <= planned.length_m <= length_m[1]:
            continue
        placed = place(_marks(town, planned), planned.length_m)
        if best is None or len(placed) > best[0]:
            best = (len(placed), spec.model_copy(update={"scenarios": placed}))
        if len(placed) >= enough:
            break
    return best


def _route(
    town_name: str,
    route_id: str,
    wishes: list[ScenarioType],
    length_m: tuple[float, float],
    traffic: TrafficSpec,
    seed: int,
) -> RouteSpec:
    town = load_town(town_name)
    rng = np.random.default_rng(seed)
    best = _search(
        town,
        rng,
        length_m,
        400,
        lambda path: RouteSpec(
            id=route_id,
            town=town_name,
            path=path,
            start_frac=0.1,
            end_frac=0.8,
            traffic=traffic,
        ),
        lambda marks, length: _place(wishes, marks, town, length, rng),
        len(wishes),
    )
    if best is None:
        raise RuntimeError(f"no route found for {route_id}")
    return best[1]


PROCEDURAL = "procedural"
"""Town name of a procedural town (its seed goes into ``town_seed``)."""


@dataclass(frozen=True)
class RandomRouteSettings:
    """Ranges a random route set is drawn from (both ends inclusive)."""

    length_m: tuple[float, float] = (400.0, 1500.0)
    vehicles: tuple[int, int] = (20, 70)
    pedestrians: tuple[int, int] = (0, 30)
    parked: tuple[int, int] = (5, 40)
    """Parked cars at kerbs (capped by the town's parking spots)."""
    props: tuple[int, int] = (0, 0)
    """Props beside the route (warning triangles, cones, barriers, on kerbs and
    on lanes the route never takes). Drawn from a generator of their own, so
    that sets without props stay the routes they always were."""
    scenarios: tuple[int, int] = (1, 3)
    procedural_share: float = 0.5
    """Share of routes in procedural towns when both kinds are allowed."""
    procedural_seeds: tuple[int, int] = (100, 99_999)
    """Range of procedural town seeds (below 100 is left to hand-made sets)."""


def _draw_town(
    rng: np.random.Generator, towns: Sequence[str], settings: RandomRouteSettings
) -> tuple[str, int | None]:
    named = [t for t in towns if t != PROCEDURAL]
    procedural = PROCEDURAL in towns
    if procedural and (not named or rng.random() < settings.procedural_share):
        lo, hi = settings.procedural_seeds
        return PROCEDURAL, int(rng.integers(lo, hi + 1))
    return named[int(rng.integers(0, len(named)))], None


def _random_route(
    route_id: str,
    town_name: str,
    town_seed: int | None,
    kinds: list[ScenarioType],
    settings: RandomRouteSettings,
    rng: np.random.Generator,
) -> RouteSpec | None:
    """One random route in one town; None when the town offers no route."""
    town = load_town(town_name, town_seed)
    lo, hi = settings.vehicles
    traffic = TrafficSpec(
        vehicles=int(rng.integers(lo, hi + 1)),
        pedestrians=int(
            rng.integers(settings.pedestrians[0], settings.pedestrians[1] + 1)
        ),
        parked=int(rng.integers(settings.parked[0], settings.parked[1] + 1)),
    )
    want = int(rng.integers(settings.scenarios[0], settings.scenarios[1] + 1))

    def spec_of(path: list[str]) -> RouteSpec:
        return RouteSpec(
            id=route_id,
            town=town_name,
            town_seed=town_seed,
            path=path,
            start_frac=round(float(rng.uniform(0.05, 0.3)), 2),
            end_frac=round(float(rng.uniform(0.6, 0.9)), 2),
            traffic=traffic,
        )

    def place(marks: _Marks, length: float) -> list[ScenarioSpec]:
        order = [kinds[int(k)] for k in rng.permutation(len(kinds))]
        return _place(order, marks, town, length, rng, want)

    best = _search(town, rng, settings.length_m, 200, spec_of, place, want)
    if best is None or best[0] < settings.scenarios[0]:
        return None
    route = best[1]
    lo, hi = settings.props
    if hi > 0:
        own = np.random.default_rng([int(rng.integers(0, 2**31)), 11])
        props = int(own.integers(lo, hi + 1))
        route = route.model_copy(
            update={"traffic": route.traffic.model_copy(update={"props": props})}
        )
    return route


def random_route(
    seed: int,
    index: int,
    *,
    towns: Sequence[str] = (*NAMED_TOWNS, PROCEDURAL),
    exclude_types: Sequence[ScenarioType] = (),
    settings: RandomRouteSettings | None = None,
    prefix: str = "rand",
) -> RouteSpec:
    """Route ``index`` of the random set ``seed`` (see :func:`random_routes`).

    Each route has its own generator (seeded by ``seed`` and ``index``), so
    any route of a set is made without the ones before it.
    """
    if not towns:
        raise ValueError("towns must name at least one town")
    unknown = sorted(set(towns) - {*NAMED_TOWNS, PROCEDURAL})
    if unknown:
        raise ValueError(f"unknown towns: {', '.join(unknown)}")
    settings = settings or RandomRouteSettings()
    kinds = [k for k in ScenarioType if k not in set(exclude_types)]
    if not kinds and settings.scenarios[0] > 0:
        raise ValueError("every scenario type is excluded")
    rng = np.random.default_rng([seed, index])
    for _ in range(25):
        town_name, town_seed = _draw_town(rng, towns, settings)
        label = town_name if town_seed is None else f"p{town_seed}"
        route = _random_route(
            f"{prefix}{seed}-{index:04d}-{label}",
            town_name,
            town_seed,
            kinds,
            settings,
            rng,
        )
        if route is not None:
            return route
    raise RuntimeError(f"no random route found for seed {seed}, index {index}")


def random_routes(
    count: int,
    seed: int,
    *,
    towns: Sequence[str] = (*NAMED_TOWNS, PROCEDURAL),
    exclude_types: Sequence[ScenarioType] = (),
    settings: RandomRouteSettings | None = None,
    prefix: str = "rand",
) -> list[RouteSpec]:
    """``count`` random routes, the same for the same arguments.

    Towns are drawn from ``towns`` (``"procedural"`` stands for a procedural
    town of a random seed); each route gets random traffic within the
    ``settings`` ranges and 1-3 scenarios of distinct types (none of
    ``exclude_types``), each at a trigger point its geometry allows (the
    candidate rules of the shipped files). A town that yields no route with
    a scenario is replaced by another draw. Ids are
    ``<prefix><seed>-<index>-<town>``.
    """
    if count < 0:
        raise ValueError("count must be >= 0")
    return [
        random_route(
            seed,
            i,
            towns=towns,
            exclude_types=exclude_types,
            settings=settings,
            prefix=prefix,
        )
        for i in range(count)
    ]


_LEADERBOARD: list[tuple[str, list[list[ScenarioType]], TrafficSpec]] = [
    (
        "town01",
        [
            [T.BROKEN_DOWN_VEHICLE, T.CONTROL_LOSS],
            [T.OVERTAKE_ONCOMING, T.SLOW_LEAD_VEHICLE],
            [T.UNSIGNALISED_JUNCTION, T.LEAD_VEHICLE_BRAKE],
            [T.CONTROL_LOSS, T.CYCLIST_AFTER_TURN],
        ],
        TrafficSpec(vehicles=30, pedestrians=0),
    ),
    (
        "town02",
        [
            [T.RED_LIGHT_RUNNER, T.OCCLUDED_PEDESTRIAN],
            [T.UNPROTECTED_LEFT, T.KERB_PEDESTRIAN],
            [T.RIGHT_TURN_CROSSING, T.LEAD_VEHICLE_BRAKE],
            [T.JUNCTION_DEADLOCK, T.OCCLUDED_PEDESTRIAN],
        ],
        TrafficSpec(vehicles=45, pedestrians=14),
    ),
    (
        "town03",
        [
            [T.CONSTRUCTION_ZONE, T.SLOW_LEAD_VEHICLE],
            [T.RED_LIGHT_RUNNER, T.LEAD_VEHICLE_BRAKE],
            [T.UNPROTECTED_LEFT, T.CONSTRUCTION_ZONE],
            [T.RIGHT_TURN_CROSSING, T.CYCLIST_AFTER_TURN],
        ],
        TrafficSpec(vehicles=50, pedestrians=14),
    ),
    (
        "town04",
        [
            [T.LEAD_VEHICLE_BRAKE, T.SLOW_LEAD_VEHICLE],
            [T.CONSTRUCTION_ZONE, T.UNSIGNALISED_JUNCTION],
            [T.CYCLIST_AFTER_TURN, T.RED_LIGHT_RUNNER],
            [T.CONTROL_LOSS, T.JUNCTION_DEADLOCK],
        ],
        TrafficSpec(vehicles=50, pedestrians=8),
    ),
    (
        "town05",
        [
            [T.UNPROTECTED_LEFT, T.OCCLUDED_PEDESTRIAN],
            [T.RED_LIGHT_RUNNER, T.RIGHT_TURN_CROSSING],
            [T.JUNCTION_DEADLOCK, T.KERB_PEDESTRIAN],
            [T.BROKEN_DOWN_VEHICLE, T.CYCLIST_AFTER_TURN],
        ],
        TrafficSpec(vehicles=45, pedestrians=14),
    ),
    (
        "town06",
        [
            [T.UNSIGNALISED_JUNCTION, T.OCCLUDED_PEDESTRIAN],
            [T.UNSIGNALISED_JUNCTION, T.DOUBLE_PARKED],
            [T.KERB_PEDESTRIAN, T.LEAD_VEHICLE_BRAKE],
        ],
        TrafficSpec(vehicles=35, pedestrians=12),
    ),
    (
        "town07",
        [
            [T.DOUBLE_PARKED, T.KERB_PEDESTRIAN],
            [T.BROKEN_DOWN_VEHICLE, T.UNSIGNALISED_JUNCTION],
            [T.OCCLUDED_PEDESTRIAN, T.DOUBLE_PARKED],
        ],
        TrafficSpec(vehicles=30, pedestrians=12),
    ),
]

_ABLATION: list[tuple[str, list[ScenarioType], TrafficSpec, tuple[float, float]]] = [
    (
        "town01",
        [T.CONTROL_LOSS, T.BROKEN_DOWN_VEHICLE],
        TrafficSpec(vehicles=30, pedestrians=0),
        (1800.0, 2300.0),
    ),
    (
        "town02",
        [T.RED_LIGHT_RUNNER, T.KERB_PEDESTRIAN, T.DOUBLE_PARKED, T.JUNCTION_DEADLOCK],
        TrafficSpec(vehicles=45, pedestrians=14),
        (1800.0, 2400.0),
    ),
    (
        "town04",
        [
            T.LEAD_VEHICLE_BRAKE,
            T.CONSTRUCTION_ZONE,
            T.DOUBLE_PARKED,
            T.KERB_PEDESTRIAN,
            T.JUNCTION_DEADLOCK,
            T.OCCLUDED_PEDESTRIAN,
        ],
        TrafficSpec(vehicles=50, pedestrians=10),
        (2000.0, 2500.0),
    ),
]


def generate() -> dict[str, dict]:
    """The route files, as plain data keyed by file name."""
    routes = []
    for t, (town, wish_lists, traffic) in enumerate(_LEADERBOARD):
        for k, wishes in enumerate(wish_lists):
            lo, hi = (400.0, 1200.0) if k % 2 == 0 else (900.0, 2500.0)
            routes.append(
                _route(
                    town,
                    f"{town}-r{k + 1}",
                    wishes,
                    (lo, hi),
                    traffic,
                    seed=1000 * t + k,
                )
            )
    ablation = [
        _route(town, f"{town}-long", wishes, length, traffic, seed=5000 + i)
        for i, (town, wishes, traffic, length) in enumerate(_ABLATION)
    ]

    def dump(items: list[RouteSpec], description: str) -> dict:
        return {
            "version": 1,
            "description": description,
            "routes": [r.model_dump(mode="json", exclude_none=True) for r in items],
        }

    return {
        "leaderboard_v1.yaml": dump(
            routes,
            "26 routes over the seven towns (0.4-2.5 km), Leaderboard 1.0 "
            "scenarios 1-10 and the edge cases; generated by services.sim.route_tool",
        ),
        "ablation_long.yaml": dump(
            ablation,
            "Long routes of rising difficulty for the LLM ablation "
            "(more edge cases each); generated by services.sim.route_tool",
        ),
    }


def _dump_yaml(path: Path, data: dict) -> None:
    path.write_text(yaml.safe_dump(data, sort_keys=False, width=100))


def _int_range(text: str) -> tuple[int, int]:
    """``"LO,HI"`` as an inclusive integer range (argparse type)."""
    parts = text.split(",")
    try:
        lo, hi = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected LO,HI (two integers), got {text!r}"
        ) from None
    if lo < 0 or hi < lo:
        raise argparse.ArgumentTypeError(f"expected 0 <= LO <= HI, got {text!r}")
    return lo, hi


def _random_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.sim.route_tool random",
        description="Write a random route set (see random_routes).",
    )
    parser.add_argument("--count", type=int, required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="YAML file to write")
    parser.add_argument(
        "--towns",
        default=",".join((*NAMED_TOWNS, PROCEDURAL)),
        help="comma-separated town names ('procedural' for procedural towns)",
    )
    parser.add_argument(
        "--exclude",
        default="",
        help="comma-separated scenario types to leave out",
    )
    defaults = RandomRouteSettings()
    for name, what in (
        ("vehicles", "NPC vehicles"),
        ("pedestrians", "pedestrians"),
        ("scenarios", "scenarios"),
        ("props", "props beside the route"),
    ):
        parser.add_argument(
            f"--{name}",
            type=_int_range,
            default=getattr(defaults, name),
            metavar="LO,HI",
            help=f"range of {what} per route (default %(default)s)",
        )
    args = parser.parse_args(argv)
    try:
        towns = [t for t in args.towns.split(",") if t]
        exclude = [ScenarioType(t) for t in args.exclude.split(",") if t]
        settings = replace(
            defaults,
            vehicles=args.vehicles,
            pedestrians=args.pedestrians,
            scenarios=args.scenarios,
            props=args.props,
        )
        routes = random_routes(
            args.count,
            args.seed,
            towns=towns,
            exclude_types=exclude,
            settings=settings,
        )
    except ValueError as exc:
        parser.error(str(exc))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    _dump_yaml(
        args.out,
        {
            "version": 1,
            "description": f"{args.count} random routes (seed {args.seed}, "
            f"vehicles {args.vehicles[0]}-{args.vehicles[1]}, "
            f"scenarios {args.scenarios[0]}-{args.scenarios[1]}); "
            "generated by services.sim.route_tool random",
            "routes": [r.model_dump(mode="json", exclude_none=True) for r in routes],
        },
    )
    procedural = sum(r.town == PROCEDURAL for r in routes)
    print(f"{args.out}: {len(routes)} routes ({procedural} in procedural towns)")
    return 0


def main(argv: list[str] | None = None) -> int:
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "random":
        return _random_main(argv[1:])
    parser = argparse.ArgumentParser(
        prog="python -m services.sim.route_tool",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=Path, default=Path("routes"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, data in generate().items():
        path = args.out / name
        _dump_yaml(path, data)
        print(f"{path}: {len(data['routes'])} routes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
