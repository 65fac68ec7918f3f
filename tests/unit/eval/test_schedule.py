"""Which drives an evaluation makes (Leaderboard 1.0 repetitions) and what a
resumed evaluation keeps."""

from __future__ import annotations

import pytest

from schemas.route import RouteSpec
from services.eval.schedule import (
    merge_records,
    plan_runs,
    resumable,
    resume_conflicts,
)

ROUTES = [RouteSpec(id=f"r{k}", town="town02", path=["a1", "b1"]) for k in range(3)]


def test_each_route_repeats_in_a_row_with_the_leaderboards_indices() -> None:
    runs = plan_runs(ROUTES, repetitions=2, seed=5)
    # route_indexer: config.index = i * repetitions + repetition
    assert [(r.index, r.number, r.route.id, r.repetition) for r in runs] == [
        (0, 0, "r0", 0),
        (1, 0, "r0", 1),
        (2, 1, "r1", 0),
        (3, 1, "r1", 1),
        (4, 2, "r2", 0),
        (5, 2, "r2", 1),
    ]
    assert [r.seed for r in runs] == [5, 6, 5, 6, 5, 6]
    assert [r.name for r in runs[:2]] == ["r0.0", "r0.1"]


def test_one_repetition_keeps_plain_names_and_only_keeps_file_numbers() -> None:
    runs = plan_runs(ROUTES, only=["r2", "r0"])
    assert [(r.index, r.number, r.name, r.seed) for r in runs] == [
        (0, 0, "r0", 0),
        (1, 2, "r2", 0),
    ]


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [({"repetitions": 0}, "at least 1"), ({"only": ["r9"]}, "no route r9")],
)
def test_bad_selections_say_what_is_wrong(kwargs: dict, words: str) -> None:
    with pytest.raises(ValueError, match=words):
        plan_runs(ROUTES, **kwargs)


def rec(index: int, route: str, repetition: int = 0, ds: float = 50.0) -> dict:
    return {
        "index": index,
        "route_id": f"RouteScenario_{index}",
        "scores": {"score_composed": ds},
        "lead": {"route_file_id": route, "repetition": repetition},
    }


def test_resume_keeps_only_records_of_the_planned_drives() -> None:
    runs = plan_runs(ROUTES, repetitions=2)
    earlier = [
        rec(3, "r1", 1),
        rec(0, "r0", 0),
        rec(1, "r0", 0),  # index 1 is r0's second repetition, not its first
        rec(2, "r9", 0),  # a route this file does not have there
        rec(40, "r0", 0),
    ]
    kept = resumable(runs, earlier)
    assert [(r["index"], r["lead"]["route_file_id"]) for r in kept] == [
        (0, "r0"),
        (3, "r1"),
    ]


def test_merge_is_one_record_per_index_in_order_new_ones_win() -> None:
    merged = merge_records(
        [rec(2, "r1", ds=1.0), rec(0, "r0")], [rec(1, "r0", 1), rec(2, "r1", ds=9.0)]
    )
    assert [r["index"] for r in merged] == [0, 1, 2]
    assert merged[2]["scores"]["score_composed"] == 9.0


def test_a_resume_with_other_settings_is_refused_by_name() -> None:
    before = {"agent": "ad", "routes_file": "a.yaml", "seed": 0, "repetitions": 1}
    now = {**before, "agent": "lead", "seed": 1}
    assert resume_conflicts(before, now) == ["agent: 'ad' -> 'lead'", "seed: 0 -> 1"]
    assert resume_conflicts(before, dict(before)) == []
