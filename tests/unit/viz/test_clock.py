"""One increasing timeline for a recording of several routes."""

from __future__ import annotations

import pytest

from services.viz.clock import NS_PER_S, Timeline

ORIGIN = 1_700_000_000 * NS_PER_S


def test_within_a_route_log_time_is_origin_plus_sim_time() -> None:
    t = Timeline(ORIGIN)
    assert t.log_time_ns(0.0, "r1") == ORIGIN
    assert t.log_time_ns(12.35, "r1") == ORIGIN + 12_350_000_000
    assert t.log_time_ns(12.3) == ORIGIN + 12_300_000_000  # a late plan keeps its time
    assert t.segments == 1 and t.route == "r1"


def test_routes_follow_each_other_without_going_back_in_time() -> None:
    t = Timeline(ORIGIN, gap_s=1.0)
    end_1 = t.log_time_ns(30.0, "r1")
    start_2 = t.log_time_ns(0.0, "r2")
    assert start_2 == end_1 + NS_PER_S
    assert t.log_time_ns(0.05) == start_2 + 50_000_000  # a plan of route 2
    assert t.log_time_ns(4.0, "r2") == start_2 + 4 * NS_PER_S
    assert t.segments == 2


def test_the_same_route_driven_again_starts_a_new_segment() -> None:
    t = Timeline(ORIGIN, gap_s=2.0)
    end_1 = t.log_time_ns(20.0, "r1")
    again = t.log_time_ns(0.0, "r1")
    assert again == end_1 + 2 * NS_PER_S and t.segments == 2


def test_a_message_without_route_opens_the_segment_the_next_route_id_adopts() -> None:
    t = Timeline(ORIGIN)
    end_1 = t.log_time_ns(20.0, "r1")
    plan = t.log_time_ns(0.0)  # the next route's first plan, before its truth
    truth = t.log_time_ns(0.0, "r2")
    assert plan == truth == end_1 + NS_PER_S
    assert t.segments == 2 and t.route == "r2"


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError):
        Timeline(0, rewind_s=0.0)
