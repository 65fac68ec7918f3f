"""One increasing timeline for a recording of several routes."""

from __future__ import annotations

import pytest

from services.viz.clock import NS_PER_S, Timeline

ORIGIN = 1_700_000_000 * NS_PER_S


def ns(t_s: float) -> int:
    return round(t_s * NS_PER_S)


def test_within_a_route_log_time_is_origin_plus_sim_time() -> None:
    t = Timeline(ORIGIN)
    assert t.log_time_ns(0.0, "r1", "truth") == ORIGIN
    assert t.log_time_ns(12.35, "r1", "truth") == ORIGIN + ns(12.35)
    assert t.log_time_ns(12.3) == ORIGIN + ns(12.3)  # a plan, a tick late
    assert t.segments == 1 and t.route_of("truth") == "r1"


def test_a_lagging_stream_keeps_its_own_times() -> None:
    t = Timeline(ORIGIN)
    for k in range(60):  # truth runs 2 s ahead of the sensor frames
        assert t.log_time_ns(k * 0.05, "r1", "truth") == ORIGIN + ns(k * 0.05)
    assert t.log_time_ns(0.0, "r1", "sensors") == ORIGIN
    assert t.log_time_ns(0.05, "r1", "sensors") == ORIGIN + ns(0.05)
    assert t.segments == 1


def test_routes_follow_each_other_and_late_streams_follow_into_them() -> None:
    t = Timeline(ORIGIN, gap_s=1.0)
    end_1 = t.log_time_ns(30.0, "r1", "truth")
    t.log_time_ns(29.0, "r1", "sensors")  # still route 1
    start_2 = t.log_time_ns(0.0, "r2", "truth")
    assert start_2 == end_1 + NS_PER_S and t.segments == 2
    assert t.log_time_ns(29.95, "r1", "sensors") == ORIGIN + ns(29.95)
    assert t.log_time_ns(0.0, "r2", "sensors") == start_2  # into route 2
    assert t.log_time_ns(0.05) == start_2 + ns(0.05)  # a plan of route 2
    assert t.segments == 2
    assert t.segment_of("truth") == t.segment_of("sensors") == 1


def test_the_same_route_driven_again_starts_a_new_segment() -> None:
    t = Timeline(ORIGIN, gap_s=2.0)
    end_1 = t.log_time_ns(20.0, "r1", "truth")
    again = t.log_time_ns(0.0, "r1", "truth")
    assert again == end_1 + 2 * NS_PER_S and t.segments == 2
    assert t.log_time_ns(0.0, "r1", "events") == again  # a new stream joins it


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError):
        Timeline(0, rewind_s=0.0)
