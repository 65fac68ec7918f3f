"""Settings of the arbiter: every threshold of the fast and slow safety
controllers, the handoff and the worker client, with units in the names.

Defaults live here only; ``--settings`` YAML and ``--set section.key=value``
override them (``--set handoff.wait_threshold_s=6``).
"""

from __future__ import annotations

from pydantic import Field, model_validator

from services.common.config import ServiceConfig
from services.driving.control import PIDGains

__all__ = [
    "ArbiterConfig",
    "FastSafetyConfig",
    "HandoffConfig",
    "PIDSettings",
    "SlowSafetyConfig",
    "WorkerClientConfig",
]


class PIDSettings(ServiceConfig):
    """Gains of one PID controller (``services.driving.control.PID``)."""

    kp: float
    ki: float = 0.0
    kd: float = 0.0
    window: int = Field(default=20, ge=1, description="errors in the integral mean")

    def gains(self) -> PIDGains:
        return PIDGains(self.kp, self.ki, self.kd, self.window)


class FastSafetyConfig(ServiceConfig):
    """The fast safety controller (``services/arbiter/safety.py``).

    Gains and the rule shapes follow the InterFuser and TransFuser
    controllers (``research/leaderboard.md`` §3); distances are tuned to
    this world's ego (4.6 m x 1.9 m) and its actuation.
    """

    max_speed_mps: float = Field(default=14.0, gt=0.0, description="cap on any plan")
    plan_speed_points: int = Field(
        default=2, ge=1, description="waypoint steps averaged for the plan's speed"
    )
    plan_stop_speed_mps: float = Field(
        default=0.3, ge=0.0, description="a plan slower than this wants to stop"
    )
    plan_start_speed_mps: float = Field(
        default=0.8,
        ge=0.0,
        description="a standing car with an object close ahead (within hold_gap_m, "
        "seen in the last obstacle_memory_s) starts only for a plan at least this "
        "fast: slower plans are a creep, and creeping when stuck is the slow "
        "system's job",
    )
    obstacle_memory_s: float = Field(
        default=1.5,
        ge=0.0,
        description="an object held the car this recently still counts as there "
        "(detections of a standing obstacle flicker)",
    )
    min_object_score: float = Field(default=0.3, ge=0.0, le=1.0)
    clearance_m: float = Field(
        default=0.5, ge=0.0, description="lateral room kept to vehicles and props"
    )
    pedestrian_clearance_m: float = Field(
        default=1.0,
        ge=0.0,
        description="lateral room kept to pedestrians and cyclists (they may step in)",
    )
    squeeze_clearance_m: float = Field(
        default=0.25,
        ge=0.0,
        description="lateral room kept, at squeeze_speed_mps, to a standing vehicle "
        "or prop that only the full clearance touches (a narrow street's parked cars)",
    )
    squeeze_speed_mps: float = Field(
        default=2.0, gt=0.0, description="speed cap while squeezing past"
    )
    horizons_s: tuple[float, ...] = Field(
        default=(0.5, 1.0, 1.5, 2.0), description="predicted occupancy times"
    )
    look_m: float = Field(
        default=30.0, gt=5.0, description="path length searched for objects"
    )
    min_gap_m: float = Field(
        default=2.0,
        ge=0.0,
        description="emergency brake when a bumper gap falls below "
        "max(min_gap_m, speed x reaction_s)",
    )
    reaction_s: float = Field(default=0.3, ge=0.0)
    predicted_buffer_m: float = Field(
        default=1.5, ge=0.0, description="room kept before a predicted occupancy"
    )
    comfort_accel_mps2: float = Field(default=2.5, gt=0.0)
    comfort_decel_mps2: float = Field(default=3.5, gt=0.0)
    max_decel_mps2: float = Field(default=8.0, gt=0.0)
    idm_headway_s: float = Field(default=1.5, ge=0.0)
    idm_jam_m: float = Field(default=3.0, ge=0.0, description="gap kept to a leader")
    static_jam_m: float = Field(
        default=6.0,
        ge=0.0,
        description="gap kept to a standing object: room to steer around it",
    )
    standing_speed_mps: float = Field(
        default=0.3, ge=0.0, description="an object slower than this is standing"
    )
    hold_gap_m: float = Field(
        default=15.0,
        gt=0.0,
        description="an object this close ahead holds the car when it stands",
    )
    red_light_threshold: float = Field(default=0.5, ge=0.0, le=1.0)
    stop_sign_threshold: float = Field(default=0.5, ge=0.0, le=1.0)
    stop_line_jam_m: float = Field(
        default=0.8, ge=0.0, description="front bumper to stop line when stopped"
    )
    red_light_jam_m: float = Field(
        default=2.5,
        ge=0.0,
        description=(
            "front bumper to stop line when stopped at a red light: lamps stand "
            "beside the line and show their colour within 60 degrees of the way "
            "they face, so a car at the line itself no longer sees its own light "
            "turn green"
        ),
    )
    line_decel_mps2: float = Field(
        default=2.5, gt=0.0, description="deceleration of a stop at a line"
    )
    too_late_decel_mps2: float = Field(
        default=6.0,
        gt=0.0,
        description="a red-light stop line nearer than the stopping distance at "
        "this deceleration is crossed rather than braked for",
    )
    map_line_range_m: float = Field(
        default=40.0,
        ge=0.0,
        description="within this distance the HD map's stop line of a light or "
        "stop sign ahead replaces the planner's estimate of it (0: never)",
    )
    map_stop_signs: bool = Field(
        default=True,
        description="a stop sign the HD map has at the junction ahead on the "
        "car's lane is obeyed whatever the planner reads: a sign is fixed map "
        "content (lights change, and only the planner sees them)",
    )
    stop_speed_mps: float = Field(
        default=0.1, ge=0.0, description="a full stop (Leaderboard 1.0 stop sign)"
    )
    stop_near_line_m: float = Field(
        default=4.0, gt=0.0, description="a full stop counts this close to the line"
    )
    stop_hold_s: float = Field(default=1.0, ge=0.0, description="time at the stop")
    stop_release_m: float = Field(
        default=20.0,
        gt=0.0,
        description="after a full stop the stop sign is ignored for this far",
    )
    stop_go_s: float = Field(
        default=2.5,
        ge=0.0,
        description="after a full stop at a sign the car sets off for this long "
        "at stop_go_speed_mps at least, unless something is close ahead",
    )
    stop_go_m: float = Field(
        default=5.0,
        ge=0.0,
        description="after a full stop at a sign the car also sets off (as for "
        "stop_go_s) until it has driven this far from where it stood: crossing "
        "traffic may keep it at the line longer than stop_go_s",
    )
    stop_go_speed_mps: float = Field(default=1.5, ge=0.0)
    stop_approach_m: float = Field(
        default=15.0,
        ge=0.0,
        description="a car whose plan stands this close to a stop sign's line, "
        "but farther than stop_near_line_m, with nothing close ahead, is moved "
        "up to the line at stop_go_speed_mps (0: never)",
    )
    signal_go_after_s: float = Field(
        default=2.0,
        ge=0.0,
        description="a car that stood this long at a red light sets off as after "
        "a stop sign when the red clears (not where the route turns left)",
    )
    signal_clear_s: float = Field(
        default=0.5,
        ge=0.0,
        description="a red counts as cleared once the planner has not seen it "
        "for this long (a red misread for a frame or two is no green)",
    )
    signal_commit_s: float = Field(
        default=6.0,
        ge=0.0,
        description="... and does not obey that light again for this long: "
        "pulling up to the line it loses its lamp from view, and a green lasts "
        "longer",
    )
    lookahead_s: float = Field(default=0.8, gt=0.0)
    lookahead_min_m: float = Field(default=3.5, gt=0.0)
    lookahead_max_m: float = Field(default=10.0, gt=0.0)
    lateral_pid: PIDSettings = Field(
        default_factory=lambda: PIDSettings(kp=1.6, ki=0.4, kd=0.3, window=20)
    )
    route_guard_m: float = Field(
        default=1.5,
        ge=0.0,
        description="in a junction the car steers along the route's lanes "
        "instead of the plan's waypoints while the waypoints' look-ahead point "
        "is more than this from the lanes' (0: never; services/arbiter/route_guard.py)",
    )
    route_guard_before_m: float = Field(
        default=8.0,
        ge=0.0,
        description="the route's path through a junction is taken this far "
        "before its entry",
    )
    route_guard_after_m: float = Field(
        default=10.0, ge=0.0, description="... and kept this far into the exit lane"
    )
    route_guard_lost_m: float = Field(
        default=4.0,
        gt=0.0,
        description="... unless the car is more than this beside it (then it "
        "is not on that path)",
    )
    longitudinal_pid: PIDSettings = Field(
        default_factory=lambda: PIDSettings(kp=1.5, ki=0.3, kd=0.0, window=20)
    )


class HandoffConfig(ServiceConfig):
    """The handoff state machine (``services/arbiter/modes.py``)."""

    signal_stall_m: float = Field(
        default=15.0,
        ge=0.0,
        description=(
            "a plan that stands this close before a signalised junction's entry "
            "(by the map) is taken as stopping for its light, not as a stalled "
            "planner: the planner's waypoints may see a red its light head misses"
        ),
    )
    signal_stall_s: float = Field(
        default=90.0,
        gt=0.0,
        description=(
            "... while the car has stood there for at most this long, through "
            "the light's phases (longer than any red phase of the towns' signal "
            "cycles); standing longer before a light or a stop sign, the car is "
            "stuck and the stop is a protective stop (the slow system is asked)"
        ),
    )

    stale_plan_s: float = Field(
        default=0.2, gt=0.0, description="no fresh plan for this long: SAFE_STOP"
    )
    held_speed_mps: float = Field(
        default=0.1, gt=0.0, description="the stop timer runs below this speed"
    )
    moving_speed_mps: float = Field(
        default=0.5, gt=0.0, description="above this the car is driving again"
    )
    release_s: float = Field(
        default=1.0,
        ge=0.0,
        description="not held for this long ends a protective stop",
    )
    wait_threshold_s: float = Field(
        default=8.0, gt=0.0, description="stop timer before the slow system is asked"
    )
    hold_cooldown_s: float = Field(
        default=5.0,
        ge=0.0,
        description="after HOLD or a failed query, before asking again",
    )
    abort_cooldown_s: float = Field(
        default=3.0, ge=0.0, description="after an aborted decision, before asking"
    )


class SlowSafetyConfig(ServiceConfig):
    """The slow safety controller (``services/arbiter/slow_safety.py``)."""

    max_speed_mps: float = Field(default=5.0, gt=0.0, le=5.0)
    clearance_m: float = Field(
        default=0.25, ge=0.0, description="relaxed lateral room to vehicles, props"
    )
    pedestrian_clearance_m: float = Field(default=0.5, ge=0.0)
    horizon_s: float = Field(
        default=2.0, gt=0.0, description="predicted collisions braked for within"
    )
    min_gap_m: float = Field(
        default=1.0, ge=0.0, description="bumper gap it always keeps"
    )
    jam_m: float = Field(default=2.0, ge=0.0)
    ramp_m: float = Field(
        default=12.0, gt=0.0, description="length of a full lane-width shift"
    )
    nudge_ramp_m: float = Field(default=6.0, gt=0.0)
    min_room_m: float = Field(
        default=2.5,
        ge=0.0,
        description="a sideways move needs this much room before the obstacle",
    )
    nose_m: float = Field(
        default=0.8,
        ge=0.0,
        description="room kept straight ahead of the bumper, whatever the path",
    )
    return_margin_m: float = Field(
        default=2.0,
        ge=0.0,
        description="the car moves back once its rear is this far past the obstacle",
    )
    return_ramp_m: float = Field(
        default=9.0, gt=0.0, description="length of the move back into the lane"
    )
    pass_gap_s: float = Field(
        default=3.0,
        ge=0.0,
        description="the opposite lane must stay clear this long beyond the pass",
    )
    oncoming_min_speed_mps: float = Field(
        default=8.0,
        ge=0.0,
        description="oncoming cars are timed at least at this speed",
    )
    lane_check_back_m: float = Field(
        default=12.0, ge=0.0, description="target lane kept clear behind the car"
    )
    done_offset_m: float = Field(
        default=0.4, gt=0.0, description="on the target line within this"
    )
    blocked_abort_s: float = Field(
        default=6.0,
        gt=0.0,
        description="way closed (stopped, not allowed on) this long: abort",
    )
    cluster_gap_m: float = Field(
        default=8.0, ge=0.0, description="standing objects this close pass as one"
    )
    lateral_pid: PIDSettings = Field(
        default_factory=lambda: PIDSettings(kp=1.8, ki=0.3, kd=0.3, window=20)
    )
    longitudinal_pid: PIDSettings = Field(
        default_factory=lambda: PIDSettings(kp=1.5, ki=0.3, kd=0.0, window=20)
    )
    lookahead_m: float = Field(default=5.0, gt=0.0)


class WorkerClientConfig(ServiceConfig):
    """How the arbiter asks LLM workers (``services/arbiter/workers.py``)."""

    attempt_timeout_s: float = Field(
        default=5.0, gt=0.0, description="one worker's budget for an answer"
    )
    query_deadline_s: float = Field(
        default=10.0,
        gt=0.0,
        description="wall time after which a query counts as unanswered",
    )
    retries: int = Field(default=1, ge=0, le=4, description="on other workers")


class ArbiterConfig(ServiceConfig):
    """The whole arbiter."""

    llm_enabled: bool = Field(default=True, description="False: the fast path alone")
    llm_latency_s: float = Field(
        default=1.5,
        ge=0.0,
        description="lockstep: sim time from a query until its decision acts",
    )
    plan_wait_s: float = Field(
        default=1.0,
        ge=0.0,
        description="lockstep: wall time to wait for the plan of a frame",
    )
    map_timeout_s: float = Field(default=10.0, gt=0.0)
    gnss_gain: float = Field(
        default=0.15,
        gt=0.0,
        le=1.0,
        description="weight of each GNSS fix against dead reckoning",
    )
    fast: FastSafetyConfig = Field(default_factory=FastSafetyConfig)
    handoff: HandoffConfig = Field(default_factory=HandoffConfig)
    slow: SlowSafetyConfig = Field(default_factory=SlowSafetyConfig)
    client: WorkerClientConfig = Field(default_factory=WorkerClientConfig)

    @model_validator(mode="after")
    def _check(self) -> ArbiterConfig:
        if self.client.attempt_timeout_s > self.client.query_deadline_s:
            raise ValueError("client.attempt_timeout_s exceeds query_deadline_s")
        return self
