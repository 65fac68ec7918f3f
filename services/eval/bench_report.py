"""The figures of ``lead bench`` from raw samples: pure, no transport, no world.

Each measurement of the benchmark (``bench_world``, ``bench_stack``,
``bench_llm``) returns raw samples in one of the dataclasses below; the
``*_figures`` functions turn them into the keys of the flat JSON object
``lead bench`` prints (``services.eval.bench.build_report`` calls them).
Keeping the arithmetic here, apart from the processes and worlds that
produce the samples, lets a unit test check the report on synthetic
samples in milliseconds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "LINEAR_TOLERANCE",
    "REQUIRED_KEYS",
    "FastLoopSample",
    "LlmSample",
    "PlannerSample",
    "PubSubSample",
    "RunSample",
    "WorldSample",
    "best_block_p50",
    "codec_figures",
    "expert_figures",
    "fast_loop_figures",
    "growth",
    "llm_figures",
    "missing_or_bad",
    "npc_figures",
    "pct",
    "planner_figures",
    "pubsub_figures",
    "world_figures",
]

REQUIRED_KEYS: tuple[str, ...] = (
    "world_tick_ms_p50",
    "world_tick_ms_p99",
    "world_tick_ms_best_block_p50",
    "world_tick_ms_by_npcs",
    "world_tick_ratio_to_linear",
    "codec_sensorframe_us_p50",
    "zenoh_pubsub_us_p50",
    "zenoh_pubsub_us_p99",
    "planner_infer_ms_p50",
    "planner_infer_ms_p99",
    "fast_loop_ms_p50",
    "fast_loop_ms_p99",
    "closed_loop_rtf",
    "sim_expert_rtf",
    "llm_decisions_per_s",
    "llm_scaling_4v1",
)
"""Numeric figures every complete report has (dicts hold numbers too)."""

LINEAR_TOLERANCE = 0.15
"""``world_tick_ratio_to_linear`` within 1 ± this reads as linear growth."""

BLOCKS = 5
"""A shared VM steals time in bursts: the quietest fifth shows the code's cost."""


@dataclass(frozen=True)
class WorldSample:
    """Ticks of one world (no transport), each split into its parts [ms]."""

    step_ms: Sequence[float]
    sensors_ms: Sequence[float]
    expert_ms: Sequence[float]
    npc_vehicles: int
    pedestrians: int
    town: str

    @property
    def tick_ms(self) -> np.ndarray:
        """World step plus every ego sensor (the expert is not the world)."""
        return np.asarray(self.step_ms, float) + np.asarray(self.sensors_ms, float)


@dataclass(frozen=True)
class PlannerSample:
    """The shipped network on single frames."""

    infer_ms: Sequence[float]
    threads: int
    model_id: str


@dataclass(frozen=True)
class PubSubSample:
    """One message type between two processes."""

    one_way_us: Sequence[float]
    round_trip_us: Sequence[float]
    payload_bytes: int
    topology: str


@dataclass(frozen=True)
class FastLoopSample:
    """A lockstep run measured inside the world service.

    ``loop_ms``: from the SensorFrame's publication to the arrival of the
    ControlCommand of the same tick; ``tick_ms``: the whole wall time of each
    tick (world, sensors, publication, wait); ``world_ms``: world step plus
    sensors, inside the service. The loop splits at the Plan's arrival in
    the world service: ``to_plan_ms`` (transport, planner) and
    ``after_plan_ms`` (arbiter, transport); ``inference_ms`` is what each
    Plan says its inference took.
    """

    loop_ms: Sequence[float]
    tick_ms: Sequence[float]
    world_ms: Sequence[float]
    sim_s: float
    wall_s: float
    late_controls: int = 0
    to_plan_ms: Sequence[float] = ()
    after_plan_ms: Sequence[float] = ()
    inference_ms: Sequence[float] = ()


@dataclass(frozen=True)
class RunSample:
    """A lockstep run's clocks (sim time driven over wall time)."""

    sim_s: float
    wall_s: float
    tick_ms: Sequence[float] = ()
    world_ms: Sequence[float] = ()
    late_controls: int = 0


@dataclass(frozen=True)
class LlmSample:
    """LLM workers driven at saturation for a while."""

    workers: int
    answered: int
    failed: int
    elapsed_s: float
    latency_s: Sequence[float] = field(default_factory=list)


def pct(samples: Sequence[float] | np.ndarray, q: float, digits: int = 3) -> float:
    """The ``q``-th percentile, rounded; NaN for no samples."""
    a = np.asarray(samples, float)
    if a.size == 0:
        return math.nan
    return round(float(np.percentile(a, q)), digits)


def best_block_p50(
    samples: Sequence[float] | np.ndarray, blocks: int = BLOCKS
) -> float:
    """The lowest median of ``blocks`` consecutive blocks of the samples."""
    a = np.asarray(samples, float)
    if a.size == 0:
        return math.nan
    parts = [b for b in np.array_split(a, min(blocks, a.size)) if b.size]
    return round(float(min(np.median(b) for b in parts)), 3)


def growth(p50_by_n: dict[int, float]) -> dict[str, object]:
    """How tick cost grows with the number of NPCs.

    ``world_tick_ms_per_npc``: least-squares slope over every point;
    ``world_tick_ratio_to_linear``: the cost at the largest count over the
    straight line through the smaller counts, extrapolated (1 = linear,
    above 1 = faster than linear, e.g. pairwise terms); ``world_tick_growth``
    says which, within :data:`LINEAR_TOLERANCE`.
    """
    ns = sorted(p50_by_n)
    x = np.array(ns, float)
    y = np.array([p50_by_n[n] for n in ns], float)
    out: dict[str, object] = {}
    if len(ns) < 2:
        return out
    slope, intercept = np.polyfit(x, y, 1)
    out["world_tick_ms_per_npc"] = round(float(slope), 5)
    out["world_tick_ms_at_0_npcs"] = round(float(intercept), 3)
    if len(ns) >= 3:
        s_small, i_small = np.polyfit(x[:-1], y[:-1], 1)
        predicted = s_small * x[-1] + i_small
        ratio = float(y[-1] / predicted) if predicted > 0 else math.inf
        out["world_tick_ratio_to_linear"] = round(ratio, 3)
        if not math.isfinite(ratio) or ratio > 1 + LINEAR_TOLERANCE:
            verdict = "faster than linear"
        elif ratio < 1 - LINEAR_TOLERANCE:
            verdict = "slower than linear (sub-linear)"
        else:
            verdict = "linear"
        out["world_tick_growth"] = verdict
    return out


def world_figures(sample: WorldSample) -> dict[str, object]:
    """The single-world figures under the names ``lead bench`` always used."""
    tick = sample.tick_ms
    p50 = float(np.median(tick)) if tick.size else math.nan
    return {
        "world_tick_ms_best_block_p50": best_block_p50(tick),
        "world_tick_ms_p50": round(p50, 3),
        "world_tick_ms_p99": pct(tick, 99),
        "world_tick_ms_mean": round(float(tick.mean()), 3) if tick.size else math.nan,
        "world_tick_ms_p95": pct(tick, 95),
        "world_step_ms_p50": pct(sample.step_ms, 50),
        "sensors_ms_p50": pct(sample.sensors_ms, 50),
        "expert_ms_p50": pct(sample.expert_ms, 50),
        "real_time_factor": round(50.0 / p50, 1) if p50 > 0 else math.nan,
        "npc_vehicles": sample.npc_vehicles,
        "pedestrians": sample.pedestrians,
        "world_town": sample.town,
    }


def npc_figures(samples: dict[int, WorldSample]) -> dict[str, object]:
    """``world_tick_ms_by_npcs`` (keys: NPC vehicles asked for) and its growth."""
    p50 = {n: float(np.median(s.tick_ms)) for n, s in samples.items()}
    towns = sorted({s.town for s in samples.values()})
    out: dict[str, object] = {
        "world_tick_ms_by_npcs": {str(n): round(p50[n], 3) for n in sorted(p50)},
        "world_npcs_active_by_npcs": {
            str(n): samples[n].npc_vehicles for n in sorted(samples)
        },
        "world_npcs_town": ",".join(towns),
    }
    # fit on the vehicles really driving (a town may hold fewer than asked)
    out.update(growth({samples[n].npc_vehicles: p50[n] for n in samples}))
    return out


def codec_figures(round_trip_us: Sequence[float]) -> dict[str, object]:
    a = np.asarray(round_trip_us, float)
    return {
        "codec_sensorframe_us_p50": pct(a, 50, 1),
        "codec_sensorframe_us": round(float(a.mean()), 1) if a.size else math.nan,
    }


def planner_figures(sample: PlannerSample) -> dict[str, object]:
    return {
        "planner_infer_ms_p50": pct(sample.infer_ms, 50),
        "planner_infer_ms_p99": pct(sample.infer_ms, 99),
        "planner_threads": sample.threads,
        "planner_model": sample.model_id,
    }


def pubsub_figures(sample: PubSubSample) -> dict[str, object]:
    return {
        "zenoh_pubsub_us_p50": pct(sample.one_way_us, 50, 1),
        "zenoh_pubsub_us_p99": pct(sample.one_way_us, 99, 1),
        "zenoh_roundtrip_us_p50": pct(sample.round_trip_us, 50, 1),
        "zenoh_pubsub_bytes": sample.payload_bytes,
        "zenoh_pubsub_topology": sample.topology,
    }


def _rtf(sim_s: float, wall_s: float) -> float:
    return round(sim_s / wall_s, 2) if wall_s > 0 else math.nan


def fast_loop_figures(sample: FastLoopSample) -> dict[str, object]:
    return {
        "fast_loop_ms_p50": pct(sample.loop_ms, 50),
        "fast_loop_ms_p99": pct(sample.loop_ms, 99),
        "fast_loop_ticks": len(sample.loop_ms),
        "closed_loop_rtf": _rtf(sample.sim_s, sample.wall_s),
        "closed_loop_tick_ms_p50": pct(sample.tick_ms, 50),
        "closed_loop_world_ms_p50": pct(sample.world_ms, 50),
        "closed_loop_late_controls": sample.late_controls,
        "fast_loop_to_plan_ms_p50": pct(sample.to_plan_ms, 50),
        "fast_loop_after_plan_ms_p50": pct(sample.after_plan_ms, 50),
        "planner_service_infer_ms_p50": pct(sample.inference_ms, 50),
    }


def expert_figures(sample: RunSample) -> dict[str, object]:
    return {
        "sim_expert_rtf": _rtf(sample.sim_s, sample.wall_s),
        "sim_expert_tick_ms_p50": pct(sample.tick_ms, 50),
        "sim_expert_world_ms_p50": pct(sample.world_ms, 50),
        "sim_expert_late_controls": sample.late_controls,
    }


def llm_figures(samples: Sequence[LlmSample]) -> dict[str, object]:
    """Decisions per second per worker count, and the 4-over-1 scaling."""
    rate = {
        s.workers: (s.answered / s.elapsed_s if s.elapsed_s > 0 else math.nan)
        for s in samples
    }
    out: dict[str, object] = {
        "llm_decisions_per_s": {str(n): round(rate[n], 3) for n in sorted(rate)},
        "llm_latency_s_p50": {
            str(s.workers): pct(s.latency_s, 50) for s in sorted(samples, key=_n)
        },
        "llm_failed": sum(s.failed for s in samples),
    }
    if 1 in rate and 4 in rate and rate[1] > 0:
        out["llm_scaling_4v1"] = round(rate[4] / rate[1], 3)
    return out


def _n(s: LlmSample) -> int:
    return s.workers


def missing_or_bad(report: dict[str, object]) -> list[str]:
    """Required keys that are absent or not finite positive numbers."""
    bad = []
    for key in REQUIRED_KEYS:
        value = report.get(key)
        values = list(value.values()) if isinstance(value, dict) else [value]
        if not values or not all(_positive(v) for v in values):
            bad.append(key)
    return bad


def _positive(value: object) -> bool:
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and value > 0
    )
