"""Loading route files (``routes/*.yaml``) with errors that name the file,
the route id and the field, so a broken file is fixed in one look."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from schemas.route import RouteFile

__all__ = ["RouteFileError", "check_routes", "load_routes"]


class RouteFileError(ValueError):
    """A route file that cannot be used."""


def _route_label(raw: Any, index: int) -> str:
    try:
        route_id = raw["routes"][index].get("id")
    except (KeyError, IndexError, TypeError, AttributeError):
        route_id = None
    return f"route {route_id}" if route_id else f"route #{index}"


def load_routes(path: Path | str) -> RouteFile:
    """Parse and validate a route file (raises :class:`RouteFileError`)."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise RouteFileError(f"{path}: cannot read ({exc.strerror})") from exc
    except yaml.YAMLError as exc:
        raise RouteFileError(f"{path}: not valid YAML ({exc})") from exc
    if not isinstance(raw, dict):
        raise RouteFileError(f"{path}: top level must be a mapping with 'routes'")
    try:
        return RouteFile.model_validate(raw, strict=False)
    except ValidationError as exc:
        problems = []
        for err in exc.errors(include_url=False):
            loc = list(err["loc"])
            where = ""
            if len(loc) >= 2 and loc[0] == "routes" and isinstance(loc[1], int):
                where = _route_label(raw, loc[1]) + ": "
                loc = loc[2:]
            field = ".".join(str(p) for p in loc) or "routes"
            problems.append(f"{where}{field}: {err['msg']}")
        raise RouteFileError(f"{path}: " + "; ".join(problems)) from exc


def check_routes(routes: RouteFile, path: Path | str) -> None:
    """Lay every route onto its town (unknown nodes, impossible turns ...)."""
    from services.driving.route import RouteError, plan_route
    from services.sim.world.towns import load_town

    for route in routes.routes:
        try:
            town = load_town(route.town, route.town_seed)
        except ValueError as exc:
            raise RouteFileError(f"{path}: route {route.id}: town: {exc}") from exc
        try:
            planned = plan_route(town, route)
        except RouteError as exc:
            raise RouteFileError(f"{path}: {exc}") from exc
        for scenario in route.scenarios:
            if scenario.trigger_m > planned.length_m:
                name = scenario.id or scenario.type.value
                raise RouteFileError(
                    f"{path}: route {route.id}: scenarios.{name}.trigger_m: "
                    f"{scenario.trigger_m} is past the route end "
                    f"({planned.length_m:.0f} m)"
                )
