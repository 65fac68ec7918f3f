"""The ablation's figures agree with the per-agent records they come from."""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import pytest

from services.eval.ablation import (
    ablation_table,
    plot_ablation,
    relative_change_pct,
    summarise,
)
from services.sim.scoring import STATUS_BLOCKED, STATUS_COMPLETED


def record(
    route_id: str,
    rc: float,
    penalty: float,
    time_s: float,
    status: str = STATUS_COMPLETED,
    length_m: float = 1000.0,
    collisions: int = 0,
    modes: dict[str, float] | None = None,
) -> dict:
    return {
        "index": 0,
        "route_id": route_id,
        "status": status,
        "infractions": {"collisions_vehicle": ["hit"] * collisions},
        "scores": {
            "score_route": rc,
            "score_penalty": penalty,
            "score_composed": rc * penalty,
        },
        "meta": {"route_length": length_m, "duration_game": time_s},
        "lead": {"mode_time_s": modes or {"e2e": time_s}},
    }


def runs() -> dict:
    return {
        "ad": {
            0: [
                record("a", 50.0, 1.0, 250.0, STATUS_BLOCKED),
                record("b", 100.0, 0.6, 100.0, collisions=1),
            ],
            1: [
                record("a", 40.0, 1.0, 240.0, STATUS_BLOCKED),
                record("b", 100.0, 1.0, 110.0),
            ],
        },
        "lead": {
            0: [
                record("a", 100.0, 1.0, 200.0, modes={"e2e": 180.0, "slow_exec": 20.0}),
                record("b", 100.0, 1.0, 100.0),
            ],
            1: [
                record("a", 100.0, 0.8, 210.0),
                record("b", 100.0, 1.0, 105.0),
            ],
        },
    }


def test_per_route_means_and_stds_come_from_the_seed_records() -> None:
    s = summarise(runs(), ["a", "b"])
    a_ad = s["routes"]["a"]["ad"]
    assert a_ad.rc.mean == pytest.approx(45.0)
    assert a_ad.rc.std == pytest.approx(statistics.stdev([50.0, 40.0]))
    assert a_ad.blocked.mean == 1.0
    # time per driven km: 250 s over 0.5 km and 240 s over 0.4 km
    assert a_ad.time_per_km_s.mean == pytest.approx((500.0 + 600.0) / 2)
    a_lead = s["routes"]["a"]["lead"]
    assert a_lead.ds.mean == pytest.approx((100.0 + 80.0) / 2)
    assert a_lead.mode_time_s["slow_exec"].mean == pytest.approx(20.0)


def test_relative_changes_match_the_agents_figures() -> None:
    s = summarise(runs(), ["a", "b"])
    for block in (*s["routes"].values(), s["overall"]):
        ad, lead = block["ad"], block["lead"]
        assert block["change"]["rc_pct"] == pytest.approx(
            (lead.rc.mean - ad.rc.mean) / ad.rc.mean * 100.0
        )
        assert block["change"]["time_per_km_pct"] == pytest.approx(
            (lead.time_per_km_s.mean - ad.time_per_km_s.mean)
            / ad.time_per_km_s.mean
            * 100.0
        )
    overall = s["overall"]
    # overall RC per seed is the plain mean over routes, then averaged over seeds
    assert overall["ad"].rc.mean == pytest.approx(((50 + 100) / 2 + (40 + 100) / 2) / 2)
    assert overall["ad"].collisions.mean == pytest.approx(0.5)


def test_table_prints_the_changes_it_computed(tmp_path: Path) -> None:
    s = summarise(runs(), ["a", "b"])
    text = ablation_table(s)
    change = s["overall"]["change"]["rc_pct"]
    assert f"RC {change:+.1f}%" in text
    assert "LeAD" in text and "AD" in text
    out = plot_ablation(s, tmp_path / "ablation.png")
    assert out.stat().st_size > 1000


def test_relative_change_undefined_without_a_base() -> None:
    assert relative_change_pct(None, 3.0) is None
    assert relative_change_pct(0.0, 3.0) is None
    assert math.isclose(relative_change_pct(200.0, 150.0) or 0.0, -25.0)
