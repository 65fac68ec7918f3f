"""``lead sim``: the world service, and ``lead sim render``.

Serves ``sim/admin`` and ``sim/map``; publishes ``sim/sensors``,
``sim/truth`` and ``sim/events`` every tick while a route runs; consumes
``sim/control``. Settings: ``--settings`` YAML of
:class:`services.sim.config.SimConfig`, plus ``--set key=value``.

``lead sim render --town T [--route FILE:ID] --out PNG`` draws a town with
its lanes, junctions, signals, stop signs, and a route with its triggers;
with ``--at T`` it drives the route with the expert to sim time T and draws
the dynamic scene around the ego: actors with ids and speeds, props,
signals as they stand, the path the expert means to drive and its reason.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.common.cli import (
    EXIT_CONFIG,
    Shutdown,
    add_bus_arguments,
    add_settings_arguments,
    run_main,
    zenoh_settings_from_args,
)
from services.common.config import load_config
from services.common.log import get_logger
from services.sim.config import SimConfig

__all__ = ["main"]

_log = get_logger("sim")


def _serve(args: argparse.Namespace, shutdown: Shutdown) -> int:
    from services.common.zenoh_bus import ZenohBus
    from services.sim.service import SimService

    config = load_config(SimConfig, args.settings, args.overrides)
    bus = ZenohBus(zenoh_settings_from_args(args), run=args.run)
    try:
        service = SimService(bus, config)
        _log.info("sim ready", run=args.run)
        print("sim ready", flush=True)
        shutdown.wait()
        service.close()
    finally:
        bus.close()
    return 0


def _render(args: argparse.Namespace) -> int:
    from services.driving.route import RouteError, plan_route
    from services.sim.routes_file import RouteFileError, load_routes
    from services.sim.world.graphics import render_town
    from services.sim.world.towns import load_town

    route = None
    triggers = []
    town_name, seed = args.town, args.seed
    if args.route:
        path, _, route_id = args.route.rpartition(":")
        try:
            routes = load_routes(Path(path))
        except RouteFileError as exc:
            print(f"lead sim render: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        spec = next((r for r in routes.routes if r.id == route_id), None)
        if spec is None:
            print(f"lead sim render: {path}: no route {route_id!r}", file=sys.stderr)
            return EXIT_CONFIG
        town_name, seed = spec.town, spec.town_seed
        if args.at is not None:
            from services.sim.render import render_at

            try:
                out = render_at(
                    spec,
                    args.at,
                    args.out,
                    seed=args.world_seed,
                    window_m=args.window_m,
                )
            except RouteError as exc:
                print(f"lead sim render: {path}: {exc}", file=sys.stderr)
                return EXIT_CONFIG
            print(out)
            return 0
        town = load_town(town_name, seed)
        try:
            planned = plan_route(town, spec)
        except RouteError as exc:
            print(f"lead sim render: {path}: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        route = planned.dense
        triggers = [
            (planned.position_at(s.trigger_m), s.id or s.type.value)
            for s in spec.scenarios
        ]
    elif town_name is None or args.at is not None:
        print(
            "lead sim render: give --town or --route (--at needs --route)",
            file=sys.stderr,
        )
        return EXIT_CONFIG
    try:
        town = load_town(town_name, seed)
    except ValueError as exc:
        print(f"lead sim render: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    out = render_town(
        town,
        args.out,
        route=route,
        triggers=triggers,
        t_s=args.t_s,
        title=f"{town.name}" + (f"  route {args.route}" if args.route else ""),
    )
    print(out)
    return 0


def build_parser(
    parser: argparse.ArgumentParser | None = None,
) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="lead sim", description=__doc__)
    add_bus_arguments(parser)
    add_settings_arguments(parser)
    return parser


def build_render_parser(
    parser: argparse.ArgumentParser | None = None,
) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="lead sim render")
    parser.add_argument("--town", help="town01..town07 or procedural")
    parser.add_argument(
        "--seed", type=int, default=None, help="seed of a procedural town"
    )
    parser.add_argument(
        "--route", help="FILE:ROUTE_ID to draw with its scenario triggers"
    )
    parser.add_argument("--out", type=Path, required=True, help="PNG file to write")
    parser.add_argument(
        "--t-s", type=float, default=0.0, help="sim time for the signal colours"
    )
    parser.add_argument(
        "--at",
        type=float,
        default=None,
        metavar="T",
        help="drive the route with the expert to sim time T and draw the scene",
    )
    parser.add_argument(
        "--world-seed",
        type=int,
        default=0,
        help="with --at: the world's seed (traffic, walkers), as lead eval --seed",
    )
    parser.add_argument(
        "--window-m", type=float, default=120.0, help="with --at: picture width [m]"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["render"]:
        return _render(build_render_parser().parse_args(argv[1:]))
    args = build_parser().parse_args(argv)
    return run_main("sim", args, _serve)
