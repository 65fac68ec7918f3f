"""Pictures of a route as it unfolds: run the world with the expert up to a
sim time and draw the dynamic scene around the ego (``lead sim render
--route FILE:ID --at T``).

The world runs in-process in lockstep with the expert, exactly as an
evaluation with ``--agent expert`` and the same seed drives it, so a
failure seen in an evaluation can be looked at frame by frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from schemas.common import ActorFlag
from schemas.route import RouteSpec
from schemas.sim import ActorKind
from services.driving import map_codec
from services.sim import adapters
from services.sim.expert import Expert
from services.sim.world.graphics import SceneActor, render_scene
from services.sim.world.world import World

__all__ = ["Snapshot", "render_at", "snapshot_at"]


@dataclass
class Snapshot:
    """The world and the expert at one sim time."""

    world: World
    expert: Expert
    events: list[str]
    """Infractions and scenario events up to then, with their times."""


def snapshot_at(spec: RouteSpec, t_s: float, seed: int = 0) -> Snapshot:
    """Drive ``spec`` with the expert until sim time ``t_s`` (or the end)."""
    world = World(spec, seed=seed)
    expert = Expert(map_codec.town_from_map(map_codec.map_data(world.town)))
    events: list[str] = []
    while world.ended is None and world.t < t_s - 1e-9:
        control = expert.act(adapters.world_truth(world, world.truth()))
        for event in world.step(control):
            if event.kind in ("infraction", "scenario_triggered", "route_ended"):
                events.append(f"{world.t:6.1f} s  {event.message}")
    # the expert's view of the final tick (its plan and reason there)
    expert.act(adapters.world_truth(world, world.truth()))
    return Snapshot(world, expert, events)


def _actors(world: World) -> list[SceneActor]:
    truth = world.truth()
    labels = {
        int(p["id"]): str(p["label"]).removeprefix("static.") for p in world.props
    }
    out = []
    for k, aid in enumerate(truth.ids.tolist()):
        x, y, yaw, v, length, width = truth.states[k].tolist()
        flags = int(truth.flags[k])
        label = labels.get(aid, "")
        if flags & ActorFlag.HAZARD:
            label = (label + " hazard").strip()
        if flags & ActorFlag.RUNS_RED:
            label = (label + " runs red").strip()
        out.append(
            SceneActor(
                aid, ActorKind(int(truth.kinds[k])), x, y, yaw, v, length, width, label
            )
        )
    e = world.ego
    out.append(
        SceneActor(
            0, ActorKind.VEHICLE, e.x, e.y, e.yaw, e.v, e.length, e.width, ego=True
        )
    )
    return out


def render_at(
    spec: RouteSpec,
    t_s: float,
    out: Path | str,
    *,
    seed: int = 0,
    window_m: float = 120.0,
) -> Path:
    """The picture of ``spec`` at sim time ``t_s``."""
    snap = snapshot_at(spec, t_s, seed)
    world, expert = snap.world, snap.expert
    d = expert.debug
    lines = [
        f"{spec.id}  t={world.t:.2f} s  progress {world.progress_m:.0f} / "
        f"{world.route.length_m:.0f} m  seed {seed}",
        f"ego {world.ego.v:.1f} m/s  target {d.target_speed_mps:.1f}  "
        f"accel {d.accel_mps2:+.1f}  reason: {d.reason}"
        + (f" ({d.detail})" if d.detail else ""),
    ]
    if world.ended:
        lines.append(f"route ended: {world.ended}")
    lines += snap.events[-6:]
    return render_scene(
        world.town,
        out,
        centre=(world.ego.x, world.ego.y),
        actors=_actors(world),
        signal_states=world.truth().signal_states.tolist(),
        route=world.route.dense,
        planned=expert.planned_path(),
        track=d.track if len(d.track) else None,
        lines=lines,
        window_m=window_m,
    )
