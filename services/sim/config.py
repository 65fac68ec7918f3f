"""Settings of the world service (defaults here only; YAML and --set override)."""

from __future__ import annotations

from pydantic import Field

from services.common.config import ServiceConfig
from services.sim.world.sensors import SensorSpec
from services.sim.world.world import WorldConfig

__all__ = ["SimConfig"]


class SensorSettings(ServiceConfig):
    """Sensor layout and noise (see services/sim/world/sensors.py)."""

    # defaults come from SensorSpec, the one place they are set
    lidar_rays: int = Field(default=SensorSpec.lidar_rays, ge=90, le=4096)
    lidar_range_m: float = Field(default=SensorSpec.lidar_range_m, gt=5.0)
    lidar_noise_m: float = Field(default=SensorSpec.lidar_noise_m, ge=0.0)
    lidar_dropout: float = Field(default=SensorSpec.lidar_dropout, ge=0.0, lt=1.0)
    history_ticks: int = Field(default=SensorSpec.history_ticks, ge=1, le=100)
    camera_px: int = Field(default=SensorSpec.camera_px, ge=16, le=1024)
    gnss_noise_m: float = Field(default=SensorSpec.gnss_noise_m, ge=0.0)
    compass_noise_rad: float = Field(default=SensorSpec.compass_noise_rad, ge=0.0)

    def spec(self) -> SensorSpec:
        return SensorSpec(**self.model_dump())


class SimConfig(ServiceConfig):
    """The world service."""

    dt_s: float = Field(default=0.05, gt=0.0, le=0.2, description="tick length [s]")
    control_timeout_s: float = Field(
        default=2.0,
        gt=0.0,
        description="lockstep: wall time to wait for ControlCommand(k)",
    )
    first_control_timeout_s: float = Field(
        default=30.0,
        gt=0.0,
        description="lockstep: wall time to wait for a route's first command "
        "(agents fetch the map and build their lane model when a route starts; "
        "a shorter wait would make the run depend on the machine's speed)",
    )
    resend_s: float = Field(
        default=0.5,
        gt=0.0,
        description="lockstep: while ControlCommand(k) has not come, send tick "
        "k's frames again after this much wall time (the world stream drops "
        "under congestion, and an agent that joined late missed them; agents "
        "answer each tick once, so a repeat changes nothing else; shorter "
        "than the arbiter's plan_wait_s, so a planner that lost a frame still "
        "answers before the arbiter gives up on its plan)",
    )
    max_defer_s: float = Field(
        default=60.0,
        gt=0.0,
        le=120.0,
        description="lockstep: longest declared wait for an agent's slow system",
    )
    max_late_in_a_row: int = Field(
        default=50,
        ge=1,
        description="lockstep: end the route after this many missed ticks",
    )
    watchdog_s: float = Field(
        default=0.25,
        gt=0.0,
        description="realtime: brake when no command is this fresh",
    )
    agent_wait_s: float = Field(
        default=30.0,
        ge=0.0,
        description="at start, wait this long for a sensors/truth subscriber",
    )
    trace_every_ticks: int = Field(
        default=10, ge=1, description="trace sampling in results"
    )
    parked_fraction: float = Field(default=0.35, ge=0.0, le=1.0)
    sensors: SensorSettings = Field(default_factory=SensorSettings)

    def world(self) -> WorldConfig:
        return WorldConfig(
            dt_s=self.dt_s,
            sensors=self.sensors.spec(),
            parked_fraction=self.parked_fraction,
        )
