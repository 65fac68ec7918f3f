"""The ablation's figures agree with the per-agent records they come from."""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

import pytest

from services.eval import ablation
from services.eval.ablation import (
    ablation_table,
    plot_ablation,
    relative_change_pct,
    summarise,
)
from services.eval.report import write_results
from services.sim.scoring import STATUS_BLOCKED, STATUS_COMPLETED, InfractionKind

ROUTE_IDS = ["a", "b"]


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
    number = ROUTE_IDS.index(route_id)
    return {
        "index": number,
        # named as lead eval names them: the Leaderboard's id, the file's beside it
        "route_id": f"RouteScenario_{number}",
        "status": status,
        "infractions": {str(k): [] for k in InfractionKind}
        | {"collisions_vehicle": ["hit"] * collisions},
        "scores": {
            "score_route": rc,
            "score_penalty": penalty,
            "score_composed": rc * penalty,
        },
        "meta": {
            "route_length": length_m,
            "duration_game": time_s,
            "duration_system": time_s / 10,
        },
        "lead": {"mode_time_s": modes or {"e2e": time_s}, "route_file_id": route_id},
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


def test_ablation_json_and_the_printed_table_agree_with_the_agents_results(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``lead ablation --resume`` over finished per-agent runs: what it writes and
    prints are the figures of those runs' ``results.json``."""
    routes = tmp_path / "routes.yaml"
    routes.write_text(
        "routes:\n"
        + "".join(f"  - {{id: {r}, town: town02, path: [a1, b1]}}\n" for r in ROUTE_IDS)
    )
    out = tmp_path / "abl"
    for agent, by_seed in runs().items():
        for seed, records in by_seed.items():
            write_results(out / f"{agent}-seed{seed}", records, 2, {"agent": agent})
    code = ablation.main(
        ["--routes", str(routes), "--seeds", "0", "1", "--out", str(out), "--resume"]
    )
    assert code == 0
    printed = capsys.readouterr().out
    data = json.loads((out / "ablation.json").read_text())
    expected = summarise(runs(), ROUTE_IDS)
    for name in ROUTE_IDS:
        for agent in ("ad", "lead"):
            got, want = data["routes"][name][agent], expected["routes"][name][agent]
            assert got["rc"]["mean"] == pytest.approx(want.rc.mean)
            assert got["ds"]["mean"] == pytest.approx(want.ds.mean)
            assert got["time_per_km_s"]["mean"] == pytest.approx(
                want.time_per_km_s.mean
            )
    assert data["routes"]["a"]["ad"]["rc"]["mean"] == pytest.approx(45.0)
    assert data["routes"]["a"]["lead"]["ds"]["mean"] == pytest.approx(90.0)
    overall = data["overall"]
    rc_ad = statistics.mean([(50 + 100) / 2, (40 + 100) / 2])
    rc_lead = 100.0
    assert overall["ad"]["rc"]["mean"] == pytest.approx(rc_ad)
    assert overall["change"]["rc_pct"] == pytest.approx((rc_lead - rc_ad) / rc_ad * 100)
    # the printed changes are those of the file, per route and overall
    for block in (*data["routes"].values(), overall):
        assert f"RC {block['change']['rc_pct']:+.1f}%" in printed
        assert f"traversal time per km {block['change']['time_per_km_pct']:+.1f}%" in (
            printed
        )
    assert (out / "ablation.png").stat().st_size > 10_000


def test_resume_drives_the_routes_an_interrupted_agent_run_lacks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A finished agent run is kept; one that lacks a route is resumed with
    ``lead eval --resume`` (which drives only what it lacks), not taken as done."""
    import services.eval.main as eval_main

    routes = tmp_path / "routes.yaml"
    routes.write_text(
        "routes:\n"
        + "".join(f"  - {{id: {r}, town: town02, path: [a1, b1]}}\n" for r in ROUTE_IDS)
    )
    out = tmp_path / "abl"
    full = runs()
    write_results(out / "ad-seed0", full["ad"][0], 2, {"agent": "ad"})
    write_results(out / "lead-seed0", full["lead"][0][:1], 2, {"agent": "lead"})
    calls: list[list[str]] = []

    def fake_eval(argv: list[str]) -> int:
        calls.append(argv)
        write_results(out / "lead-seed0", full["lead"][0], 2, {"agent": "lead"})
        return 0

    monkeypatch.setattr(eval_main, "main", fake_eval)
    code = ablation.main(
        ["--routes", str(routes), "--seeds", "0", "--out", str(out), "--resume"]
    )
    assert code == 0
    assert len(calls) == 1
    argv = calls[0]
    assert argv[argv.index("--agent") + 1] == "lead" and "--resume" in argv
