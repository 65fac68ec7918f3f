"""``lead bench``'s report: every figure present, finite and positive, from
samples injected at the seams of the report builder (the benchmark itself
is ``lead bench --quick``, not a test: tests assert no timings)."""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import replace
from pathlib import Path

import pytest

from services.eval.bench import (
    FULL,
    QUICK,
    BenchSizes,
    LocalProbes,
    build_report,
    error_lines,
)
from services.eval.bench_report import (
    REQUIRED_KEYS,
    FastLoopSample,
    LlmSample,
    PlannerSample,
    PubSubSample,
    RunSample,
    WorldSample,
    growth,
    missing_or_bad,
)
from services.eval.bench_sim import TimedSimService
from services.eval.bench_stack import BenchStack, timings_sample
from services.eval.planner_check import PlannerUnavailable, planner_missing
from services.sim.config import SimConfig
from tests.unit.sim.test_route_end import drive_with_expert

TINY = BenchSizes(
    world_ticks=12,
    world_warmup=2,
    npc_counts=(2, 4, 6, 8),
    npc_ticks=6,
    npc_warmup=2,
    codec_repeats=5,
    planner_repeats=4,
    pubsub_messages=5,
    loop_sim_s=0.5,
    expert_sim_s=0.5,
    warmup_ticks=1,
    llm_counts=(1, 2, 4),
    llm_window_s=0.1,
)


class StubStack:
    """The process-level measurements, as fixed samples."""

    def pubsub(self, payload_bytes: int, messages: int) -> PubSubSample:
        return PubSubSample(
            [250.0 + k for k in range(messages)], [520.0], payload_bytes, "stub"
        )

    def fast_loop(self, sim_s: float, warmup_ticks: int) -> FastLoopSample:
        ticks = int(sim_s / 0.05)
        return FastLoopSample(
            loop_ms=[9.0 + 0.1 * k for k in range(ticks)],
            tick_ms=[14.0] * ticks,
            world_ms=[4.0] * ticks,
            sim_s=sim_s,
            wall_s=ticks * 0.014,
            to_plan_ms=[7.0] * ticks,
            after_plan_ms=[2.0] * ticks,
            inference_ms=[6.0] * ticks,
        )

    def expert_run(self, sim_s: float, warmup_ticks: int) -> RunSample:
        return RunSample(sim_s=sim_s, wall_s=sim_s / 9.0, tick_ms=[5.5], world_ms=[4.0])

    def llm(self, counts: tuple[int, ...], duration_s: float) -> list[LlmSample]:
        return [LlmSample(n, 3 * n, 0, 1.0, [0.31] * (3 * n)) for n in counts]


class StubProbes:
    """Every seam of the report builder, with numbers shaped like real ones."""

    def __init__(self, fail: str | None = None) -> None:
        self.fail = fail
        self.worlds: list[int] = []

    def _maybe_fail(self, name: str) -> None:
        if self.fail == name:
            raise RuntimeError(f"{name} is broken")

    def world(self, vehicles, pedestrians, ticks, warmup, route, frames):
        self._maybe_fail("world")
        self.worlds.append(vehicles)
        step = [1.5 + 0.02 * vehicles + 0.01 * k for k in range(ticks)]
        return WorldSample(
            step, [1.0] * ticks, [0.9] * ticks, vehicles, pedestrians, "stub"
        )

    def codec(self, repeats: int) -> list[float]:
        return [60.0 + k for k in range(repeats)]

    def planner(self, frames, repeats: int) -> PlannerSample:
        self._maybe_fail("planner")
        return PlannerSample([6.0 + 0.1 * k for k in range(repeats)], 1, "stub-model")

    def stack(self):
        self._maybe_fail("stack")
        return contextlib.nullcontext(StubStack())


def _numbers(value: object) -> list[object]:
    return list(value.values()) if isinstance(value, dict) else [value]


def test_the_report_has_every_figure_as_a_finite_positive_number() -> None:
    probes = StubProbes()
    report = build_report(TINY, probes)
    assert "errors" not in report
    for key in REQUIRED_KEYS:
        assert key in report, key
        for value in _numbers(report[key]):
            assert isinstance(value, int | float) and not isinstance(value, bool), key
            assert math.isfinite(value) and value > 0, (key, value)
    assert set(report["world_tick_ms_by_npcs"]) == {"2", "4", "6", "8"}
    assert set(report["llm_decisions_per_s"]) == {"1", "2", "4"}
    assert report["llm_scaling_4v1"] == pytest.approx(4.0)
    assert report["world_tick_growth"] == "linear"  # the stub costs 0.02 ms per car
    assert report["closed_loop_rtf"] == pytest.approx(0.05 / 0.014, rel=1e-2)
    machine = report["machine"]
    for key in ("cpu", "cores", "torch_threads", "python", "torch", "zenoh", "numpy"):
        assert machine[key], key
    assert probes.worlds == [50, 2, 4, 6, 8]  # the headline world, then the sweep
    json.dumps(report, allow_nan=False)


def test_a_broken_part_is_named_and_the_rest_is_still_measured() -> None:
    report = build_report(TINY, StubProbes(fail="planner"))
    assert "planner is broken" in report["errors"]["planner"]
    assert "planner_infer_ms_p50" in report["errors"]["missing"]
    assert "planner_infer_ms_p50" not in report
    assert missing_or_bad(report) == ["planner_infer_ms_p50", "planner_infer_ms_p99"]
    assert report["fast_loop_ms_p99"] > 0 and report["llm_scaling_4v1"] > 0


def test_a_stack_that_does_not_start_costs_only_its_figures() -> None:
    report = build_report(TINY, StubProbes(fail="stack"))
    assert "stack is broken" in report["errors"]["stack"]
    assert report["world_tick_ms_p50"] > 0 and report["planner_infer_ms_p50"] > 0
    assert "fast_loop_ms_p50" not in report


def test_the_real_in_process_parts_on_a_tiny_world(tmp_path: Path) -> None:
    """World, sweep and codec measured for real (a few ticks); the planner and
    the processes from stubs."""
    local = LocalProbes(tmp_path)

    class Mixed(StubProbes):
        world = staticmethod(local.world)
        codec = staticmethod(local.codec)

    sizes = replace(TINY, npc_counts=(2, 4, 6))
    report = build_report(sizes, Mixed())
    # a few ticks of tiny worlds say nothing of growth; the figures must be there
    assert set(report.get("errors", {})) <= {"missing"}
    assert "world_tick_ms_per_npc" in report and "world_tick_growth" in report
    assert report["npc_vehicles"] == 50 and report["pedestrians"] == 10
    assert report["world_npcs_active_by_npcs"] == {"2": 2, "4": 4, "6": 6}
    assert report["world_tick_ms_p50"] > 0 and report["codec_sensorframe_us_p50"] > 0


def test_growth_says_whether_cost_is_linear_in_the_traffic() -> None:
    linear = growth({10: 2.0, 50: 3.0, 100: 4.25, 200: 6.75})
    assert linear["world_tick_growth"] == "linear"
    assert linear["world_tick_ratio_to_linear"] == pytest.approx(1.0)
    assert linear["world_tick_ms_per_npc"] == pytest.approx(0.025)
    square = growth({n: 1.0 + 1e-4 * n * n for n in (10, 50, 100, 200)})
    assert square["world_tick_growth"] == "faster than linear"
    assert square["world_tick_ratio_to_linear"] > 1.15


def test_timings_of_the_world_service_become_loop_and_real_time_figures() -> None:
    nan = float("nan")
    # start, sent, control, end, plan, inference_ms (s; ms) of five ticks
    rows = [
        [0.000, 0.002, 0.012, 0.015, 0.009, 6.0],  # warm-up, dropped
        [0.015, 0.017, 0.027, 0.030, 0.024, 6.0],
        [0.030, 0.032, nan, 0.047, nan, nan],  # no control in time: late
        [0.047, 0.049, 0.059, 0.062, 0.056, 6.5],
        [0.062, 0.064, 0.074, 0.077, 0.071, 7.0],
    ]
    data = {
        "fields": ["start", "sent", "control", "end", "plan", "inference_ms"],
        "rows": rows,
        "dt_s": 0.05,
        "status": "",
    }
    s = timings_sample(json.loads(json.dumps(data)), warmup_ticks=1)
    assert s.loop_ms == pytest.approx([10.0, 10.0, 10.0])
    assert s.late_controls == 1
    assert s.to_plan_ms == pytest.approx([7.0, 7.0, 7.0])
    assert s.after_plan_ms == pytest.approx([3.0, 3.0, 3.0])
    assert s.sim_s == pytest.approx(0.2)
    assert s.wall_s == pytest.approx(0.062)
    assert s.world_ms == pytest.approx([5.0, 5.0, 5.0])


def test_quick_and_full_sweep_the_traffic_and_the_workers_alike() -> None:
    for sizes in (QUICK, FULL):
        assert sizes.npc_counts == (10, 50, 100, 200)
        assert sizes.llm_counts == (1, 2, 4)


class NoPlannerStack(StubStack):
    def fast_loop(self, sim_s: float, warmup_ticks: int) -> FastLoopSample:
        raise PlannerUnavailable("no planner checkpoint at p.pt")


class NoPlanner(StubProbes):
    def planner(self, frames, repeats: int) -> PlannerSample:
        raise PlannerUnavailable("no planner checkpoint at p.pt")

    def stack(self):
        return contextlib.nullcontext(NoPlannerStack())


def test_without_the_planner_its_figures_are_left_out_with_the_reason() -> None:
    report = build_report(TINY, NoPlanner())
    errors = report["errors"]
    reason = "PlannerUnavailable: no planner checkpoint at p.pt; planner_infer_ms"
    assert errors["planner"].startswith(reason)
    assert errors["fast_loop"] == errors["planner"]
    assert {"planner_infer_ms_p50", "fast_loop_ms_p99", "closed_loop_rtf"} <= set(
        missing_or_bad(report)
    )
    # the figures that need no planner are all there
    for key in ("world_tick_ms_p50", "sim_expert_rtf", "llm_scaling_4v1"):
        assert report[key] > 0, key
    lines = error_lines(report)
    assert lines[0] == f"lead bench: planner not measured: {errors['planner']}"
    assert lines[-1].startswith("lead bench: figures left out: ")
    assert "closed_loop_rtf" in lines[-1]


def test_the_planner_is_measured_or_refused_with_the_reason(tmp_path: Path) -> None:
    """The real probe: the shipped checkpoint on a frame when it is here,
    else the reason, with no process started for the loop."""
    reason = planner_missing()
    probes = LocalProbes(tmp_path)
    stack = BenchStack(tmp_path, without_planner=reason)
    if reason is None:
        sample = probes.planner([], 3)
        assert len(sample.infer_ms) == 3 and sample.threads >= 1
        assert sample.model_id
        return
    with pytest.raises(PlannerUnavailable) as caught:
        probes.planner([], 3)
    assert caught.value.reason == reason
    with pytest.raises(PlannerUnavailable, match="closed_loop_rtf"):
        stack.fast_loop(1.0, 1)
    assert not stack.group.children


def test_the_timed_world_service_drives_a_route_and_writes_one_row_a_tick(
    tmp_path: Path,
) -> None:
    """The world service the stack benchmark times: a route driven by the
    expert in lockstep ends completed, with one timing row per tick."""
    timings = tmp_path / "timings.json"
    record, _ = drive_with_expert(
        SimConfig(agent_wait_s=10.0),
        make_service=lambda bus, cfg: TimedSimService(bus, cfg, timings),
    )
    data = json.loads(timings.read_text())
    assert record.status == "Completed" and data["status"] == "Completed"
    assert len(data["rows"]) == record.lead["ticks"]
    assert all(len(row) == len(data["fields"]) for row in data["rows"])
