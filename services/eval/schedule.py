"""Which routes an evaluation drives, in which order, and what a resumed
evaluation may skip.

Repetitions follow Leaderboard 1.0's route indexer (``route_indexer.py``):
each route is driven ``repetitions`` times in a row, the record of
repetition ``r`` of the ``i``-th route has ``index = i * repetitions + r``,
and every repetition keeps the route's id (``RouteScenario_<n>``). The
Leaderboard repeats routes because CARLA does not run the same way twice;
this world does, for a seed, so repetition ``r`` runs with seed
``seed + r`` (the record says which in ``lead.seed``).

Resuming keeps every record of the earlier run whose index, route and
repetition match this evaluation's plan and drives the rest. The
Leaderboard resumes from ``progress[0]`` (records are written in order);
with ``--parallel`` they finish out of order, so the match is by index.
Pure: plain values in and out.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from schemas.route import RouteSpec

__all__ = [
    "RESUME_KEYS",
    "RouteRun",
    "merge_records",
    "plan_runs",
    "resumable",
    "resume_conflicts",
]

RESUME_KEYS: tuple[str, ...] = ("agent", "routes_file", "seed", "repetitions", "only")
"""Settings of ``lead eval`` that a resumed run must share with the earlier one."""


@dataclass(frozen=True)
class RouteRun:
    """One drive of one route: what the evaluator asks the world to do."""

    index: int
    """Position in this evaluation: the record's ``index``."""
    number: int
    """Position of the route in its file: the ``<n>`` of ``RouteScenario_<n>``."""
    repetition: int
    seed: int
    route: RouteSpec
    repetitions: int = 1

    @property
    def name(self) -> str:
        """File name stem of its trace, plot and recording: the route file's id,
        with ``.<repetition>`` when routes repeat (the Leaderboard's config key)."""
        if self.repetitions == 1:
            return self.route.id
        return f"{self.route.id}.{self.repetition}"


def plan_runs(
    routes: Sequence[RouteSpec],
    *,
    only: Iterable[str] | None = None,
    repetitions: int = 1,
    seed: int = 0,
) -> list[RouteRun]:
    """Every drive of an evaluation, in the order the Leaderboard drives them.

    ``routes`` are the file's routes in file order; ``only`` keeps those ids.

    Raises:
        ValueError: for ``repetitions`` below 1 or an ``only`` id not in the file.
    """
    if repetitions < 1:
        raise ValueError(f"repetitions must be at least 1, not {repetitions}")
    wanted = None if only is None else list(only)
    if wanted is not None:
        missing = sorted(set(wanted) - {r.id for r in routes})
        if missing:
            raise ValueError(f"no route {', '.join(missing)} in the file")
    selected = [
        (number, route)
        for number, route in enumerate(routes)
        if wanted is None or route.id in wanted
    ]
    return [
        RouteRun(
            index=k * repetitions + r,
            number=number,
            repetition=r,
            seed=seed + r,
            route=route,
            repetitions=repetitions,
        )
        for k, (number, route) in enumerate(selected)
        for r in range(repetitions)
    ]


def _key(record: Mapping[str, Any]) -> tuple[int, str, int]:
    lead = record.get("lead", {})
    return (
        int(record["index"]),
        str(lead.get("route_file_id", "")),
        int(lead.get("repetition", 0)),
    )


def resumable(
    runs: Sequence[RouteRun], records: Iterable[Mapping[str, Any]]
) -> list[dict[str, Any]]:
    """The earlier records that stand for a drive of ``runs`` (same index, route
    and repetition); records of anything else are left out."""
    planned = {(run.index, run.route.id, run.repetition) for run in runs}
    kept: dict[int, dict[str, Any]] = {}
    for record in records:
        if _key(record) in planned:
            kept[int(record["index"])] = dict(record)
    return [kept[i] for i in sorted(kept)]


def resume_conflicts(before: Mapping[str, Any], now: Mapping[str, Any]) -> list[str]:
    """Settings that differ between an earlier run's ``lead`` meta and this
    one's (see :data:`RESUME_KEYS`), as ``"key: before -> now"``."""
    out = []
    for key in RESUME_KEYS:
        if key in before and before[key] != now.get(key):
            out.append(f"{key}: {before[key]!r} -> {now.get(key)!r}")
    return out


def merge_records(
    earlier: Iterable[Mapping[str, Any]], new: Iterable[Mapping[str, Any]]
) -> list[dict[str, Any]]:
    """Records of both, one per index (a new record replaces an earlier one),
    sorted by index."""
    merged = {int(r["index"]): dict(r) for r in earlier}
    merged.update({int(r["index"]): dict(r) for r in new})
    return [merged[i] for i in sorted(merged)]
