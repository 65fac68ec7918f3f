"""Unit tests for services.sim.scoring (Leaderboard 1.0 route scoring)."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.sim.scoring import (
    CHECKPOINT_LABELS,
    PENALTY,
    STATUS_BLOCKED,
    STATUS_COMPLETED,
    STATUS_DEVIATED,
    STATUS_TIMED_OUT,
    STD_UNDEFINED,
    BlockedMonitor,
    CollisionFilter,
    DenseRoute,
    EntryStatus,
    Infraction,
    InfractionKind,
    OutsideLanesMonitor,
    RedLightMonitor,
    RouteCompletionMonitor,
    RouteDeviationMonitor,
    RouteScorer,
    StopSignMonitor,
    TickSample,
    checkpoint,
    entry_status,
    global_record,
    route_timeout_s,
    scores_std_dev,
    tail_crosses_stop_line,
)

ALL_KEYS = [
    "collisions_layout",
    "collisions_pedestrian",
    "collisions_vehicle",
    "red_light",
    "stop_infraction",
    "outside_route_lanes",
    "route_dev",
    "route_timeout",
    "vehicle_blocked",
]


def straight(length_m: float) -> DenseRoute:
    return DenseRoute.from_polyline([[0.0, 0.0], [length_m, 0.0]])


def sample(
    t: float, x: float, y: float = 0.0, speed: float = 10.0, **kw: Any
) -> TickSample:
    return TickSample(sim_time_s=t, x_m=x, y_m=y, yaw_rad=0.0, speed_mps=speed, **kw)


# --------------------------------------------------------------------------------------
# Dense route
# --------------------------------------------------------------------------------------


def test_dense_route_straight() -> None:
    route = straight(10.0)
    assert route.num_points == 11
    np.testing.assert_allclose(route.accum_m, np.arange(11.0), atol=1e-12)
    np.testing.assert_allclose(route.forward, np.tile([1.0, 0.0], (11, 1)))
    assert route.length_m == pytest.approx(10.0)
    assert not route.points.flags.writeable


def test_dense_route_keeps_vertices_and_drops_duplicates() -> None:
    poly = [[0.0, 0.0], [0.0, 0.0], [2.5, 0.0], [2.5, 0.0], [2.5, 3.0]]
    route = DenseRoute.from_polyline(poly)
    steps = np.hypot(*np.diff(route.points, axis=0).T)
    assert steps.max() <= 1.0 + 1e-12
    assert steps.min() > 0.0
    for vertex in ([0.0, 0.0], [2.5, 0.0], [2.5, 3.0]):
        assert np.min(np.hypot(*(route.points - vertex).T)) < 1e-12
    # 2.5 m -> 3 pieces, 3 m -> 3 pieces, plus the final vertex.
    assert route.num_points == 7
    assert route.length_m == pytest.approx(5.5)
    # Last forward vector repeats the previous one (pointing +y on the last leg).
    np.testing.assert_allclose(route.forward[-1], [0.0, 1.0])
    np.testing.assert_allclose(route.forward[-2], [0.0, 1.0])


@pytest.mark.parametrize(
    ("points", "hop_m"),
    [
        ([[1.0, 2.0]], 1.0),  # single point
        ([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]], 1.0),  # zero length
        (np.zeros((0, 2)), 1.0),  # empty
        ([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], 1.0),  # wrong shape
        ([[0.0, 0.0], [math.nan, 1.0]], 1.0),  # not finite
        ([[0.0, 0.0], [1.0, 0.0]], 0.0),  # bad hop
    ],
)
def test_dense_route_rejects_bad_input(points: Any, hop_m: float) -> None:
    with pytest.raises(ValueError):
        DenseRoute.from_polyline(points, hop_m=hop_m)


@settings(max_examples=40, deadline=None)
@given(
    pts=st.lists(
        st.tuples(
            st.floats(-50, 50, allow_nan=False), st.floats(-50, 50, allow_nan=False)
        ),
        min_size=2,
        max_size=6,
    ),
    hop_m=st.floats(0.2, 3.0),
)
def test_dense_route_properties(pts: list[tuple[float, float]], hop_m: float) -> None:
    raw = np.array(pts)
    seg = np.hypot(*np.diff(raw, axis=0).T)
    if seg.sum() < 1e-6:
        with pytest.raises(ValueError):
            DenseRoute.from_polyline(raw, hop_m=hop_m)
        return
    route = DenseRoute.from_polyline(raw, hop_m=hop_m)
    steps = np.hypot(*np.diff(route.points, axis=0).T)
    assert steps.max() <= hop_m * (1 + 1e-9)
    assert route.length_m == pytest.approx(seg.sum(), rel=1e-9, abs=1e-9)
    np.testing.assert_allclose(np.hypot(*route.forward.T), 1.0)
    np.testing.assert_allclose(route.accum_m[-1], route.length_m)


QUARTER_R_M = 100.0


def quarter_circle() -> DenseRoute:
    angles = np.radians(np.arange(0.0, 90.0 + 1e-9, 2.0))  # chords of ~3.5 m
    return DenseRoute.from_polyline(
        np.column_stack([QUARTER_R_M * np.cos(angles), QUARTER_R_M * np.sin(angles)])
    )


def test_quarter_circle_density_length_and_half_completion() -> None:
    route = quarter_circle()
    arc_m = math.pi / 2 * QUARTER_R_M
    steps = np.hypot(*np.diff(route.points, axis=0).T)
    assert steps.max() <= 1.0 + 1e-12
    assert route.length_m == pytest.approx(arc_m, rel=0.01)
    monitor = RouteCompletionMonitor(route)
    for phi in np.radians(np.arange(0.0, 45.0 + 1e-9, 0.25)):
        monitor.update(QUARTER_R_M * math.cos(phi), QUARTER_R_M * math.sin(phi))
    assert monitor.completion_pct == pytest.approx(50.0, abs=1.0)
    assert not monitor.completed


# --------------------------------------------------------------------------------------
# Timeout
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("length_m", "expected_s"),
    [(100.0, 85.0), (1234.5, 992.0), (0.0, 5.0), (10.9, 13.0), (1000.0, 805.0)],
)
def test_route_timeout_formula(length_m: float, expected_s: float) -> None:
    assert route_timeout_s(length_m) == expected_s


def test_scorer_times_out_only_once_elapsed_exceeds_the_budget() -> None:
    # LB1.0 TimeOut compares elapsed > budget: reaching 85 s exactly is still fine.
    scorer = RouteScorer("r0", 0, straight(100.0))
    assert scorer.timeout_s == 85.0
    for t in range(86):  # 1 Hz, 0.5 m/s: slow but never blocked
        assert scorer.update(sample(float(t), 0.5 * t, speed=0.5)) is None
    assert scorer.update(sample(85.5, 42.75, speed=0.5)) == STATUS_TIMED_OUT
    assert scorer.ended
    rec = scorer.finish(duration_system_s=3.0)
    assert rec["status"] == "Failed - Agent timed out"
    assert rec["infractions"]["route_timeout"] == ["Route timeout."]
    assert rec["scores"]["score_route"] == pytest.approx(42.0)
    assert rec["scores"]["score_penalty"] == 1.0
    assert rec["scores"]["score_composed"] == pytest.approx(42.0)
    assert rec["meta"]["duration_game"] == 85.5
    assert rec["lead"]["infraction_count"] == 0


def test_timeout_budget_counts_from_the_first_tick() -> None:
    scorer = RouteScorer("r0", 0, straight(100.0))
    assert scorer.update(sample(10.0, 0.0, speed=0.5)) is None
    assert scorer.update(sample(95.0, 1.0, speed=0.5)) is None  # 85 s after start
    assert scorer.update(sample(95.25, 1.0, speed=0.5)) == STATUS_TIMED_OUT


def coinciding(*, blocked: bool, deviated: bool, timed_out: bool) -> RouteScorer:
    """A 1 km route (805 s budget) at 1 Hz whose failures all fall on t = 806 s.

    The ego drives 1 m/s along the route until t = 625 s, then stands (blocked once
    more than 180 s pass); at t = 806 s it may jump 40 m off the route (deviation)."""
    scorer = RouteScorer("r", 0, straight(1000.0))
    assert scorer.timeout_s == 805.0
    start = 0.0 if timed_out else 200.0
    for t in range(int(start), 806):
        moving = t <= 625 or not blocked
        x = float((min(t, 625) if blocked else t) - start)
        assert scorer.update(sample(float(t), x, speed=1.0 if moving else 0.0)) is None
    x = float((625 if blocked else 806) - start)
    status = scorer.update(
        sample(806.0, x, y=40.0 if deviated else 0.0, speed=0.0 if blocked else 1.0)
    )
    assert status is not None
    return scorer


@pytest.mark.parametrize(
    ("blocked", "deviated", "timed_out", "status"),
    [
        (True, True, True, STATUS_BLOCKED),
        (True, False, True, STATUS_BLOCKED),
        (False, True, True, STATUS_DEVIATED),
        (True, True, False, STATUS_BLOCKED),
        (False, False, True, STATUS_TIMED_OUT),
        (False, True, False, STATUS_DEVIATED),
    ],
)
def test_coinciding_failures_follow_the_leaderboard_overwrite_order(
    blocked: bool, deviated: bool, timed_out: bool, status: str
) -> None:
    # LB1.0 compute_route_statistics: timeout set first, then InRouteTest, then
    # AgentBlockedTest; the last one set is the status, and every one is recorded.
    scorer = coinciding(blocked=blocked, deviated=deviated, timed_out=timed_out)
    rec = scorer.finish(duration_system_s=1.0)
    assert rec["status"] == status
    infractions = rec["infractions"]
    assert len(infractions["vehicle_blocked"]) == int(blocked)
    assert len(infractions["route_dev"]) == int(deviated)
    assert len(infractions["route_timeout"]) == int(timed_out)


# --------------------------------------------------------------------------------------
# Route completion
# --------------------------------------------------------------------------------------


def test_completion_window_limits_jumps() -> None:
    monitor = RouteCompletionMonitor(straight(100.0))
    monitor.update(50.0, 0.0)  # only waypoints 0..2 are inspected
    assert monitor.index == 2
    assert monitor.completion_pct == pytest.approx(2.0)


def drive_completion(
    route: DenseRoute, x_end: float, y: float
) -> RouteCompletionMonitor:
    monitor = RouteCompletionMonitor(route)
    for x in np.arange(0.0, x_end + 1e-9, 0.5):
        monitor.update(float(x), y)
    return monitor


@pytest.mark.parametrize(
    ("length_m", "x_end", "y", "completed", "rc"),
    [
        (200.0, 199.5, 0.0, True, 100.0),  # RC 99.5, 0.5 m from the end
        (200.0, 196.5, 0.0, False, 98.0),  # 3.5 m from the end but RC 98
        (200.0, 199.5, 12.0, False, 99.5),  # RC 99.5 but 12 m from the end
        (2000.0, 1989.5, 0.0, False, 99.45),  # RC > 99 but 10.5 m from the end
        (2000.0, 1990.5, 0.0, True, 100.0),  # RC 99.5, 9.5 m from the end
    ],
)
def test_completion_thresholds(
    length_m: float, x_end: float, y: float, completed: bool, rc: float
) -> None:
    monitor = drive_completion(straight(length_m), x_end, y)
    assert monitor.completed is completed
    assert monitor.completion_pct == pytest.approx(rc)


def test_scorer_completes() -> None:
    scorer = RouteScorer("r0", 0, straight(200.0))
    status = None
    for i, x in enumerate(np.arange(0.0, 199.5 + 1e-9, 0.5)):
        status = scorer.update(sample(i * 0.05, float(x)))
    assert status == STATUS_COMPLETED
    assert scorer.completion_pct == 100.0
    # Further updates are ignored.
    assert scorer.update(sample(100.0, 500.0, collisions=[(1, "vehicle", "v")])) == (
        STATUS_COMPLETED
    )
    rec = scorer.finish(duration_system_s=1.0)
    assert rec["status"] == "Completed"
    assert rec["scores"] == {
        "score_route": 100.0,
        "score_penalty": 1.0,
        "score_composed": 100.0,
    }
    assert rec["lead"]["driven_km"] == pytest.approx(0.2)
    assert rec["lead"]["infractions_per_km"] == 0.0
    assert rec["meta"]["route_length"] == pytest.approx(200.0)


# --------------------------------------------------------------------------------------
# Route deviation
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("offset_m", "deviated"),
    [(0.0, False), (29.0, False), (29.99, False), (30.0, True)],
)
def test_deviation_distance(offset_m: float, deviated: bool) -> None:
    monitor = RouteDeviationMonitor(straight(100.0))
    assert monitor.update(0.0, offset_m) is deviated
    assert monitor.distance_m == pytest.approx(offset_m)


def test_deviation_measured_against_window_only() -> None:
    # The closest waypoint is searched in idx..idx+5 only: 40 m ahead on the route
    # itself is 35 m from waypoint 5, hence a deviation.
    assert RouteDeviationMonitor(straight(100.0)).update(40.0, 0.0) is True


def drive_offset(
    y: float, x_end: float = 100.0
) -> tuple[RouteDeviationMonitor, float | None]:
    monitor = RouteDeviationMonitor(straight(100.0))
    for x in np.arange(0.0, x_end + 1e-9, 0.2):
        if monitor.update(float(x), y):
            return monitor, float(x)
    return monitor, None


def test_deviation_thirty_percent_rule() -> None:
    monitor, x_dev = drive_offset(20.0)
    # Waypoint 31 becomes the closest at x=30.6; 31 m > 30 % of 100 m.
    assert x_dev == pytest.approx(30.6)
    assert monitor.out_of_route_m == pytest.approx(31.0)


@pytest.mark.parametrize(("y", "deviates"), [(14.9, False), (15.0, True), (29.5, True)])
def test_deviation_safe_corridor(y: float, deviates: bool) -> None:
    _, x_dev = drive_offset(y)
    assert (x_dev is not None) is deviates


def test_deviation_needs_progress() -> None:
    monitor = RouteDeviationMonitor(straight(100.0))
    for _ in range(100):
        assert monitor.update(0.0, 20.0) is False
    assert monitor.out_of_route_m == 0.0


def test_scorer_deviation_keeps_rc() -> None:
    scorer = RouteScorer("r1", 3, straight(100.0))
    status = None
    for i, x in enumerate(np.arange(0.0, 40.0, 0.2)):
        status = scorer.update(sample(i * 0.05, float(x), y=20.0, speed=4.0))
        if status:
            break
    assert status == STATUS_DEVIATED
    rec = scorer.finish(duration_system_s=0.5)
    assert rec["status"] == "Failed - Agent deviated from the route"
    assert rec["index"] == 3 and rec["route_id"] == "r1"
    assert rec["scores"]["score_route"] == pytest.approx(30.0)
    assert rec["scores"]["score_penalty"] == 1.0
    assert len(rec["infractions"]["route_dev"]) == 1


# --------------------------------------------------------------------------------------
# Blocked
# --------------------------------------------------------------------------------------


def run_blocked(speeds: dict[int, float], ticks: int, t0_s: float = 0.5) -> int | None:
    """2 Hz ticks from ``t0_s``, stopped unless ``speeds`` says otherwise; the
    first blocked tick."""
    monitor = BlockedMonitor()
    for i in range(ticks):
        if monitor.update(t0_s + i / 2.0, speeds.get(i, 0.0)):
            return i
    return None


def test_blocked_after_more_than_180_s() -> None:
    assert run_blocked({}, 359) is None  # stood 179 s
    assert run_blocked({}, 361) is None  # stood exactly 180 s: still fine
    assert run_blocked({}, 362) == 361  # 180.5 s -> blocked


def test_blocked_timer_set_on_first_tick_even_when_moving() -> None:
    assert run_blocked({0: 5.0}, 400) == 361


def test_blocked_timer_reset_by_motion() -> None:
    # Stopped 0..100 s, one tick of motion at 100.5 s, stopped again.
    assert run_blocked({200: 0.1}, 200 + 361) is None  # 280.5 s
    assert run_blocked({200: 0.1}, 200 + 362) == 200 + 361  # 281.0 s
    # 0.099 m/s is below the threshold and does not reset the timer.
    assert run_blocked({200: 0.099}, 400) == 361


def test_blocked_timer_stored_at_zero_counts_as_unset() -> None:
    # LB1.0 tests the stored time for truth: a first tick at t = 0 s does not start
    # the clock, the next one does, so the ego is blocked one tick later.
    assert run_blocked({}, 362, t0_s=0.0) is None
    assert run_blocked({}, 363, t0_s=0.0) == 362


def test_scorer_blocked() -> None:
    scorer = RouteScorer("r2", 0, straight(1000.0))  # timeout 805 s
    status = None
    for i in range(3602):
        status = scorer.update(sample((i + 1) / 20.0, 0.0, speed=0.0))
    assert status == STATUS_BLOCKED
    rec = scorer.finish(duration_system_s=10.0)
    assert rec["status"] == "Failed - Agent got blocked"
    assert rec["infractions"]["vehicle_blocked"] == [
        "Agent got blocked at (x=0.0, y=0.0, z=0.0)"
    ]
    assert rec["scores"]["score_route"] == 0.0
    assert rec["lead"]["infractions_per_km"] is None
    assert rec["meta"]["duration_game"] == pytest.approx(180.05)


# --------------------------------------------------------------------------------------
# Collisions
# --------------------------------------------------------------------------------------


def test_collision_same_id_within_5_s_ignored() -> None:
    f = CollisionFilter()
    hit = [(7, "vehicle", "vehicle.car")]
    assert len(f.update(0.0, 0.0, 0.0, hit)) == 1
    assert f.update(3.0, 10.0, 0.0, hit) == []  # far from the spot, same id
    assert f.update(5.0, 20.0, 0.0, hit) == []  # exactly 5 s: still remembered
    assert f.update(5.05, 30.0, 0.0, hit) == hit  # > 5 s: counted again


def test_collision_other_id_same_place_ignored() -> None:
    f = CollisionFilter()
    assert len(f.update(0.0, 0.0, 0.0, [(7, "vehicle", "car")])) == 1
    assert f.update(0.1, 1.0, 0.0, [(8, "vehicle", "car")]) == []  # 1 m away
    assert f.update(0.2, 3.0, 0.0, [(9, "pedestrian", "walker")]) == []  # 3 m: inside
    assert len(f.update(0.3, 3.5, 0.0, [(8, "vehicle", "car")])) == 1  # 3.5 m away


def test_collision_static_dedup_only_by_area() -> None:
    f = CollisionFilter()
    wall = [(None, "static", "wall")]
    assert len(f.update(0.0, 0.0, 0.0, wall)) == 1
    assert f.update(0.05, 2.0, 0.0, wall) == []  # within 3 m
    assert len(f.update(0.1, 3.5, 0.0, wall)) == 1  # no id rule for static hits
    assert f.update(0.15, 3.6, 0.0, wall) == []
    assert f.last_id is None
    # 5.0 m from the first spot: still remembered, so the 3 m rule of (3.5, 0) applies.
    assert f.update(0.2, 5.0, 0.0, wall) == []
    # Beyond 5 m from both spots, both are forgotten; coming back counts again.
    f.update(0.3, 9.0, 0.0, [])
    assert f.registered_xy == []
    assert len(f.update(0.4, 0.0, 0.0, wall)) == 1


def test_collision_static_hit_does_not_replace_last_id_but_restarts_its_clock() -> None:
    f = CollisionFilter()
    car = [(7, "vehicle", "car")]
    assert len(f.update(0.0, 0.0, 0.0, car)) == 1
    assert len(f.update(1.0, 10.0, 0.0, [(None, "static", "pole")])) == 1
    assert f.last_id == 7
    # As in LB1.0 the id is remembered for 5 s after the latest accepted collision.
    assert f.update(5.5, 20.0, 0.0, car) == []
    assert f.update(6.05, 30.0, 0.0, car) == car


def slide_along(contact: tuple, speed_mps: float, seconds: float = 10.0) -> list:
    """Accepted events while the ego keeps touching one thing at 20 Hz: the contact
    is reported on every step, as CARLA's collision sensor does."""
    f = CollisionFilter()
    got = []
    for i in range(round(seconds * 20) + 1):
        t = i * 0.05
        got += [(t, ev) for ev in f.update(t, speed_mps * t, 0.0, [contact])]
    return got


def test_collision_a_standing_contact_reported_every_step_counts_once() -> None:
    # Same id for 5 s, then the 3 m rule around the registered spot.
    assert len(slide_along((7, "vehicle", "vehicle.car"), 0.0)) == 1
    assert len(slide_along((None, "static", "static.building"), 0.0)) == 1


def test_collision_sliding_along_an_actor_counts_again_after_its_id_expires() -> None:
    got = slide_along((7, "vehicle", "vehicle.car"), 1.0)
    assert [round(t, 2) for t, _ in got] == [0.0, 5.05]


def test_collision_props_keep_the_last_id_rule_only_map_geometry_skips_it() -> None:
    # A prop has an actor id: like a car it counts once per 5 s of contact.
    prop = slide_along((42, "static", "static.prop"), 1.0)
    assert [round(t, 2) for t, _ in prop] == [0.0, 5.05]
    # Map geometry (no id) is deduplicated by place only: one event per 3 m.
    wall = slide_along((None, "static", "static.building"), 1.0)
    gaps_m = np.diff([t for t, _ in wall])  # 1 m/s: seconds are metres
    assert len(wall) == 4 and np.all((gaps_m > 3.0) & (gaps_m < 3.06))


def test_collision_message_names_type_and_id_like_the_leaderboard() -> None:
    scorer = RouteScorer("r", 0, straight(100.0))
    scorer.update(sample(0.05, 1.0, collisions=[(12, "vehicle", "vehicle.car")]))
    scorer.update(sample(0.1, 9.0, collisions=[(None, "static", "static.building")]))
    rec = scorer.finish(duration_system_s=1.0)
    assert rec["infractions"]["collisions_vehicle"] == [
        "Agent collided against object with type=vehicle.car and id=12 "
        "at (x=1.0, y=0.0, z=0.0)"
    ]
    assert rec["infractions"]["collisions_layout"] == [
        "Agent collided against object with type=static.building and id=0 "
        "at (x=9.0, y=0.0, z=0.0)"
    ]
    kinds = [(e["kind"], e["x_m"]) for e in rec["lead"]["events"]]
    assert kinds == [("collisions_vehicle", 1.0), ("collisions_layout", 9.0)]


def test_collision_several_contacts_in_one_tick() -> None:
    f = CollisionFilter()
    got = f.update(0.0, 0.0, 0.0, [(1, "vehicle", "a"), (2, "pedestrian", "b")])
    assert got == [(1, "vehicle", "a")]  # the second one is within 3 m of the first
    with pytest.raises(ValueError):
        f.update(0.1, 50.0, 0.0, [(3, "tree", "x")])  # type: ignore[list-item]


# --------------------------------------------------------------------------------------
# Penalties through the scorer
# --------------------------------------------------------------------------------------

STOP_RUN = {
    10: {"targeted_stop_id": "S1", "in_stop_trigger": False},
    11: {"targeted_stop_id": "S1", "in_stop_trigger": True},
    12: {"targeted_stop_id": "S1", "in_stop_trigger": True},
}


@pytest.mark.parametrize(
    ("events", "key_counts", "penalty"),
    [
        ({}, {}, 1.0),
        (
            {10: {"collisions": [(1, "pedestrian", "walker")]}},
            {"collisions_pedestrian": 1},
            0.5,
        ),
        ({10: {"collisions": [(1, "vehicle", "car")]}}, {"collisions_vehicle": 1}, 0.6),
        (
            {10: {"collisions": [(2, "vehicle", "bike")]}},
            {"collisions_vehicle": 1},
            0.6,
        ),
        (
            {10: {"collisions": [(None, "static", "wall")]}},
            {"collisions_layout": 1},
            0.65,
        ),
        ({10: {"red_light_crossed": "L1"}}, {"red_light": 1}, 0.7),
        (STOP_RUN, {"stop_infraction": 1}, 0.8),
        (
            {
                10: {"collisions": [(1, "vehicle", "car")]},
                30: {"red_light_crossed": "L1"},
            },
            {"collisions_vehicle": 1, "red_light": 1},
            0.42,
        ),
        (
            {
                10: {"collisions": [(1, "vehicle", "car")]},
                30: {"collisions": [(2, "vehicle", "car")]},
            },
            {"collisions_vehicle": 2},
            0.36,
        ),
        (
            {
                **STOP_RUN,
                20: {"collisions": [(1, "pedestrian", "walker")]},
                40: {"collisions": [(2, "vehicle", "car")]},
                60: {"collisions": [(None, "static", "wall")]},
                80: {"red_light_crossed": "L1"},
            },
            {
                "stop_infraction": 1,
                "collisions_pedestrian": 1,
                "collisions_vehicle": 1,
                "collisions_layout": 1,
                "red_light": 1,
            },
            0.5 * 0.6 * 0.65 * 0.7 * 0.8,
        ),
    ],
)
def test_penalties(
    events: dict[int, dict[str, Any]], key_counts: dict[str, int], penalty: float
) -> None:
    scorer = RouteScorer("r", 0, straight(100.0))
    for i in range(102):  # x = 0 .. 50.5 m at 10 m/s
        assert scorer.update(sample(i * 0.05, 0.5 * i, **events.get(i, {}))) is None
    rec = scorer.finish(duration_system_s=1.0)
    assert rec["status"] == "Failed"
    assert rec["scores"]["score_route"] == pytest.approx(50.0)
    assert rec["scores"]["score_penalty"] == pytest.approx(penalty)
    assert rec["scores"]["score_composed"] == pytest.approx(50.0 * penalty)
    assert scorer.penalty == pytest.approx(penalty)
    for key in ALL_KEYS:
        assert len(rec["infractions"][key]) == key_counts.get(key, 0), key
    count = sum(key_counts.values())
    assert rec["lead"]["infraction_count"] == count
    assert rec["lead"]["driven_km"] == pytest.approx(0.05)
    assert rec["lead"]["infractions_per_km"] == pytest.approx(count / 0.05)
    assert all(isinstance(i, Infraction) for i in scorer.infractions)


def test_penalty_table_values() -> None:
    assert PENALTY == {
        InfractionKind.COLLISIONS_PEDESTRIAN: 0.5,
        InfractionKind.COLLISIONS_VEHICLE: 0.6,
        InfractionKind.COLLISIONS_LAYOUT: 0.65,
        InfractionKind.RED_LIGHT: 0.7,
        InfractionKind.STOP_INFRACTION: 0.8,
    }
    assert [str(k) for k in InfractionKind] == ALL_KEYS


# --------------------------------------------------------------------------------------
# Outside route lanes
# --------------------------------------------------------------------------------------


def test_outside_lanes_monitor_counts_progress() -> None:
    monitor = OutsideLanesMonitor(straight(10.0))
    monitor.update(0.5, 0.0, False)
    assert monitor.total_m == 0.0
    monitor.update(5.5, 0.0, True)  # waypoints 1..3 passed (window 3) -> 3 m flagged
    assert (monitor.index, monitor.total_m, monitor.wrong_m) == (3, 3.0, 3.0)
    monitor.update(5.5, 0.0, False)  # waypoints 4, 5
    assert monitor.total_m == pytest.approx(5.0)
    assert monitor.percentage == pytest.approx(60.0)
    assert monitor.factor == pytest.approx(0.4)


def test_outside_lanes_fraction_through_scorer() -> None:
    scorer = RouteScorer("r", 0, straight(100.0))
    status = None
    for i, x in enumerate(np.arange(0.5, 100.5 + 1e-9, 1.0)):
        # Waypoint k is passed at x = k + 0.5; flag k = 51..75 (25 m), half of it
        # as off the driving lanes and half as wrong lane.
        k = int(x)
        status = scorer.update(
            sample(
                i * 0.1,
                float(x),
                outside_driving_lanes=51 <= k <= 63,
                wrong_lane=64 <= k <= 75,
            )
        )
    assert status == STATUS_COMPLETED
    assert scorer.penalty == 1.0  # the off-road event is only added in finish()
    rec = scorer.finish(duration_system_s=1.0)
    assert rec["scores"]["score_penalty"] == pytest.approx(0.75)
    assert rec["scores"]["score_composed"] == pytest.approx(75.0)
    assert len(rec["infractions"]["outside_route_lanes"]) == 1
    assert rec["lead"]["infraction_count"] == 1
    # finish() again does not add a second event.
    again = scorer.finish(duration_system_s=2.0)
    assert again["scores"]["score_penalty"] == pytest.approx(0.75)
    assert len(again["infractions"]["outside_route_lanes"]) == 1
    assert again["meta"]["duration_system"] == 2.0


# --------------------------------------------------------------------------------------
# Red lights and stop signs
# --------------------------------------------------------------------------------------


def test_red_light_counted_once_per_id() -> None:
    monitor = RedLightMonitor()
    seq = ["A", None, "A", "A", "B", "A", None, "B", "B"]
    assert [monitor.update(s) for s in seq] == [
        True,
        False,
        False,
        False,
        True,
        True,
        False,
        True,
        False,
    ]
    assert monitor.count == 4


def test_red_light_through_scorer() -> None:
    scorer = RouteScorer("r", 0, straight(100.0))
    for i, light in enumerate(["L1", "L1", None, "L1", "L2", "L1"]):
        scorer.update(sample(i * 0.05, 0.5 * i, red_light_crossed=light))
    rec = scorer.finish(duration_system_s=1.0)
    assert len(rec["infractions"]["red_light"]) == 3
    assert rec["scores"]["score_penalty"] == pytest.approx(0.7**3)


LINE = ((10.0, -2.0), (10.0, 2.0))


@pytest.mark.parametrize(
    ("prev", "now", "line", "crossed"),
    [
        ((12.4, 0.0, 0.0), (12.6, 0.0, 0.0), LINE, True),  # tail 9.9 -> 10.1
        ((12.4, 0.0, 0.0), (12.6, 0.0, 0.0), LINE[::-1], True),  # line orientation
        ((12.0, 0.0, 0.0), (12.2, 0.0, 0.0), LINE, False),  # tail not there yet
        ((12.6, 0.0, 0.0), (12.8, 0.0, 0.0), LINE, False),  # already across
        ((12.6, 0.0, 0.0), (12.4, 0.0, 0.0), LINE, False),  # reversing over it
        ((7.6, 0.0, math.pi), (7.4, 0.0, math.pi), LINE, True),  # driving -x
        ((12.4, 3.0, 0.0), (12.6, 3.0, 0.0), LINE, False),  # beside the segment
        ((12.4, 2.0, 0.0), (12.6, 2.0, 0.0), LINE, True),  # segment end included
        ((12.5, 0.0, 0.0), (12.7, 0.0, 0.0), LINE, False),  # tail starts on the line
        ((12.3, 0.0, 0.0), (12.5, 0.0, 0.0), LINE, True),  # ... and ends on it
    ],
)
def test_tail_crosses_stop_line(
    prev: tuple[float, float, float],
    now: tuple[float, float, float],
    line: tuple[tuple[float, float], tuple[float, float]],
    crossed: bool,
) -> None:
    got = tail_crosses_stop_line(
        now[0], now[1], now[2], prev[0], prev[1], prev[2], 2.5, line[0], line[1]
    )
    assert got is crossed


S = "S1"


@pytest.mark.parametrize(
    ("ticks", "runs"),
    [
        # (targeted_stop_id, in_trigger_box, speed) per tick
        ([(S, False, 8.0), (S, True, 8.0), (S, True, 5.0), (None, False, 8.0)], [3]),
        ([(S, False, 8.0), (S, True, 0.05), (S, True, 3.0), (None, False, 8.0)], []),
        ([(S, False, 8.0), (S, False, 0.0), (S, True, 5.0), (None, False, 8.0)], []),
        ([(S, False, 8.0), (S, False, 8.0), (None, False, 8.0)], []),  # never inside
        ([(S, False, 8.0), (S, True, 8.0), ("S2", False, 8.0)], [2]),  # switch
        ([(S, True, 8.0), (S, True, 8.0)], []),  # still targeted: not judged yet
        ([(None, False, 8.0)] * 3, []),
    ],
)
def test_stop_sign(
    ticks: list[tuple[str | None, bool, float]], runs: list[int]
) -> None:
    monitor = StopSignMonitor()
    got = [i for i, tick in enumerate(ticks) if monitor.update(*tick) is not None]
    assert got == runs


def test_stop_sign_tick_that_picks_the_target_checks_neither_speed_nor_box() -> None:
    # LB1.0 RunningStopTest.update: with no target the tick only scans.
    monitor = StopSignMonitor()
    assert monitor.update(S, True, 0.0) is None  # standing inside, but only scanned
    assert not monitor.stop_completed and not monitor.affected
    assert monitor.update(S, True, 6.0) is None  # now inside: affected, not stopped
    assert monitor.update(None, False, 6.0) == S


def test_stop_sign_leaving_tick_checks_speed_before_judging() -> None:
    # The tick on which the stop stops affecting the ego still notes its speed.
    monitor = StopSignMonitor()
    for tick in [(S, False, 8.0), (S, True, 4.0), (S, True, 1.0)]:
        assert monitor.update(*tick) is None
    assert monitor.update(None, False, 0.05) is None  # stopped just as it left
    monitor = StopSignMonitor()
    for tick in [(S, False, 8.0), (S, True, 4.0), (S, True, 1.0)]:
        assert monitor.update(*tick) is None
    assert monitor.update(None, False, 0.2) == S


def test_stop_sign_switch_is_judged_and_the_next_stop_scanned_a_tick_later() -> None:
    monitor = StopSignMonitor()
    assert monitor.update(S, False, 8.0) is None
    assert monitor.update(S, True, 8.0) is None
    # S2 now affects the ego: S is judged (run) and the state is cleared ...
    assert monitor.update("S2", True, 8.0) == S
    assert monitor.target_id is None
    # ... and S2 is only picked up on the next tick, which judges nothing.
    assert monitor.update("S2", True, 8.0) is None
    assert monitor.target_id == "S2" and not monitor.affected
    assert monitor.update("S2", True, 8.0) is None
    assert monitor.affected
    assert monitor.update(None, False, 8.0) == "S2"


def test_stop_sign_through_scorer_names_the_stop() -> None:
    scorer = RouteScorer("r", 0, straight(100.0))
    ticks = [(S, False), (S, True), (S, True), (None, False)]
    for i, (stop, inside) in enumerate(ticks):
        scorer.update(
            sample(
                0.05 * (i + 1), 0.5 * i, targeted_stop_id=stop, in_stop_trigger=inside
            )
        )
    rec = scorer.finish(duration_system_s=1.0)
    assert rec["infractions"]["stop_infraction"] == [
        "Agent ran a stop with id=S1 at (x=1.5, y=0.0, z=0.0)"
    ]
    assert rec["scores"]["score_penalty"] == pytest.approx(0.8)


# --------------------------------------------------------------------------------------
# finish() semantics
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("failure", "status"),
    [
        (None, "Failed"),
        ("Failed - Simulation crashed", "Failed - Simulation crashed"),
        ("Simulation crashed", "Failed - Simulation crashed"),
    ],
)
def test_finish_while_running(failure: str | None, status: str) -> None:
    scorer = RouteScorer("r", 1, straight(100.0))
    scorer.update(sample(0.0, 0.0))
    scorer.update(sample(0.05, 0.5))
    assert not scorer.ended
    rec = scorer.finish(duration_system_s=1.5, failure=failure, extra={"town": "T1"})
    assert scorer.ended
    assert rec["status"] == status
    assert rec["lead"]["town"] == "T1"
    assert rec["lead"]["traversal_time_s"] == pytest.approx(0.05)
    assert list(rec["infractions"]) == ALL_KEYS
    assert set(rec) == {
        "index",
        "route_id",
        "status",
        "infractions",
        "scores",
        "meta",
        "lead",
    }
    json.dumps(rec, allow_nan=False)


def test_finish_without_samples() -> None:
    rec = RouteScorer("r", 0, straight(5.0)).finish(duration_system_s=0.0)
    assert rec["status"] == "Failed"
    assert rec["scores"]["score_composed"] == 0.0
    assert rec["meta"]["duration_game"] == 0.0


# --------------------------------------------------------------------------------------
# Aggregation
# --------------------------------------------------------------------------------------


def record(
    route_id: str,
    rc: float,
    penalty: float,
    length_m: float = 1000.0,
    status: str = "Completed",
    counts: dict[str, int] | None = None,
) -> dict[str, Any]:
    infractions = {key: ["x"] * (counts or {}).get(key, 0) for key in ALL_KEYS}
    return {
        "index": int(route_id[1:]),
        "route_id": route_id,
        "status": status,
        "infractions": infractions,
        "scores": {
            "score_route": rc,
            "score_penalty": penalty,
            "score_composed": rc * penalty,
        },
        "meta": {
            "route_length": length_m,
            "duration_game": 1.0,
            "duration_system": 1.0,
        },
        "lead": {},
    }


def test_global_means_differ_from_rc_times_ip() -> None:
    recs = [
        record("r0", 100.0, 0.5),  # DS 50
        record("r1", 50.0, 1.0, status="Failed - Agent got blocked"),  # DS 50
    ]
    glob = global_record(recs)
    assert glob["scores"]["score_composed"] == pytest.approx(50.0)
    assert glob["scores"]["score_route"] == pytest.approx(75.0)
    assert glob["scores"]["score_penalty"] == pytest.approx(0.75)
    assert glob["scores"]["score_route"] * glob["scores"][
        "score_penalty"
    ] == pytest.approx(56.25)
    assert glob["scores_std_dev"]["score_composed"] == pytest.approx(0.0)
    assert glob["scores_std_dev"]["score_route"] == pytest.approx(math.sqrt(1250.0))
    assert glob["scores_std_dev"]["score_penalty"] == pytest.approx(math.sqrt(0.125))
    assert glob["status"] == "Failed"
    assert glob["meta"]["exceptions"] == [["r1", 1, "Failed - Agent got blocked"]]
    assert (glob["index"], glob["route_id"]) == (-1, -1)
    assert glob["lead"]["routes"] == 2


def test_global_single_route_std_is_the_string_nan() -> None:
    glob = global_record([record("r0", 80.0, 0.5)])
    assert glob["status"] == "Completed"
    assert glob["scores_std_dev"] == {
        "score_route": STD_UNDEFINED,
        "score_penalty": STD_UNDEFINED,
        "score_composed": STD_UNDEFINED,
    }
    assert STD_UNDEFINED == "NaN"
    json.dumps(glob, allow_nan=False)


def test_global_std_runs_over_the_records_that_exist() -> None:
    # LB1.0: the mean divides by every route of the evaluation, the squared
    # deviations are summed over existing records only, over (total - 1).
    glob = global_record([record("r0", 80.0, 0.5)], total_routes=2)
    assert glob["scores"]["score_composed"] == pytest.approx(20.0)
    assert glob["scores"]["score_route"] == pytest.approx(40.0)
    assert glob["scores_std_dev"]["score_route"] == pytest.approx(40.0)  # not 56.6
    assert glob["scores_std_dev"]["score_composed"] == pytest.approx(20.0)
    assert glob["scores_std_dev"]["score_penalty"] == pytest.approx(0.25)
    three = [record("r0", 100.0, 1.0), record("r1", 40.0, 1.0)]
    std = scores_std_dev(three, 3)["score_route"]
    assert std == pytest.approx(
        math.sqrt(((100 - 140 / 3) ** 2 + (40 - 140 / 3) ** 2) / 2)
    )
    # the missing route neither fails the global status nor lists an exception
    assert glob["status"] == "Completed" and "exceptions" not in glob["meta"]
    with pytest.raises(ValueError):
        global_record([record("r0", 80.0, 0.5)], total_routes=0)


def test_global_meta_sums_lengths_and_durations() -> None:
    recs = [record("r0", 100.0, 1.0, 1000.0), record("r1", 50.0, 1.0, 250.0)]
    recs[1]["meta"].update(duration_game=20.5, duration_system=4.0)
    meta = global_record(recs)["meta"]
    assert meta == {
        "total_length": 1250.0,
        "duration_game": 21.5,
        "duration_system": 5.0,
    }


@pytest.mark.parametrize(
    ("statuses", "total", "expected"),
    [
        (["Completed", "Completed"], 2, (EntryStatus.FINISHED, True)),
        (
            ["Completed", "Failed - Agent got blocked"],
            2,
            (EntryStatus.FINISHED_AGENT_ERRORS, True),
        ),
        (["Completed", "Failed"], 2, (EntryStatus.FINISHED, True)),
        (["Completed"], 2, (EntryStatus.FINISHED_MISSING_DATA, False)),
        (
            ["Failed - Agent timed out"],
            2,
            (EntryStatus.FINISHED_MISSING_DATA, False),
        ),
        (
            ["Completed", "Failed - Simulation crashed"],
            2,
            (EntryStatus.CRASHED, False),
        ),
    ],
)
def test_entry_status_as_the_leaderboard_writes_it(
    statuses: list[str], total: int, expected: tuple[EntryStatus, bool]
) -> None:
    recs = [record(f"r{i}", 100.0, 1.0, status=st) for i, st in enumerate(statuses)]
    assert entry_status(recs, total) == expected
    assert str(expected[0]) in {
        "Started",
        "Finished",
        "Finished with missing data",
        "Finished with agent errors",
        "Rejected",
        "Crashed",
    }


def test_infractions_per_km_both_flavours() -> None:
    recs = [
        record("r0", 50.0, 0.6, 1000.0, "Failed", {"collisions_vehicle": 1}),  # 0.5 km
        record(
            "r1",
            100.0,
            0.3,
            2000.0,
            "Completed",
            {"collisions_vehicle": 1, "red_light": 2},
        ),
        record("r2", 0.0, 0.5, 500.0, "Failed", {"collisions_pedestrian": 1}),  # 0 km
    ]
    glob = global_record(recs)
    lb = glob["infractions"]
    assert lb["collisions_vehicle"] == pytest.approx(1 / 0.5 + 1 / 2.0)  # 2.5
    assert lb["red_light"] == pytest.approx(2 / 2.0)
    assert lb["collisions_pedestrian"] == 0.0  # RC = 0 routes are skipped
    fixed = glob["lead"]["infractions_per_km"]
    assert fixed["collisions_vehicle"] == pytest.approx(2 / 2.5)
    assert fixed["red_light"] == pytest.approx(2 / 2.5)
    assert fixed["collisions_pedestrian"] == pytest.approx(1 / 2.5)
    assert glob["lead"]["driven_km"] == pytest.approx(2.5)
    assert glob["lead"]["infractions_per_km_total"] == pytest.approx(5 / 2.5)


def test_per_km_without_distance() -> None:
    glob = global_record([record("r0", 0.0, 1.0, status="Failed")])
    assert glob["lead"]["infractions_per_km_total"] is None
    assert glob["lead"]["infractions_per_km"]["red_light"] is None
    assert glob["infractions"]["red_light"] == 0.0


def test_checkpoint_shape_and_json() -> None:
    scorer = RouteScorer("r0", 0, straight(100.0))
    for i in range(102):
        hits = [(5, "vehicle", "car")] if i == 20 else []
        scorer.update(sample(i * 0.05, 0.5 * i, collisions=hits))
    recs = [scorer.finish(duration_system_s=2.0), record("r1", 100.0, 1.0)]
    partial = checkpoint(recs[:1], 2)
    assert partial["entry_status"] == "Finished with missing data"
    assert partial["eligible"] is False
    assert partial["_checkpoint"]["progress"] == [1, 2]
    full = checkpoint(recs, 2, sensors=["carla_opendrive_map", "carla_speedometer"])
    text = json.dumps(full, allow_nan=False)
    assert json.loads(text) == full
    assert set(full) == {
        "sensors",
        "_checkpoint",
        "entry_status",
        "eligible",
        "values",
        "labels",
    }
    assert full["sensors"] == ["carla_opendrive_map", "carla_speedometer"]
    assert set(full["_checkpoint"]) == {"global_record", "progress", "records"}
    # r0 stopped at RC 50 without an agent error ("Failed"): still Finished
    assert full["entry_status"] == "Finished" and full["eligible"] is True
    assert full["labels"] == list(CHECKPOINT_LABELS)
    assert len(full["values"]) == len(full["labels"]) == 12
    # DS mean = (50 * 0.6 + 100) / 2, RC mean = 75, IP mean = 0.8, vehicles 1/0.05 km.
    assert full["values"][:5] == ["65.000", "75.000", "0.800", "0.000", "20.000"]
    assert all(isinstance(v, str) for v in full["values"])


def test_checkpoint_refuses_sensor_names_the_leaderboard_tools_do_not_know() -> None:
    with pytest.raises(ValueError, match="lidar_bev"):
        checkpoint([record("r0", 100.0, 1.0)], 1, sensors=["carla_lidar", "lidar_bev"])
