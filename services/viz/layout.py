"""A Foxglove layout for the channels of :data:`~services.viz.bridge.CHANNELS`.

Foxglove opens a recording with its own default panels; importing this
layout (Layouts -> Import from file) arranges the run the way it reads
best: the 3D scene following the ego from above, the camera panorama and
the LiDAR BEV, the sim and LLM log, speed and the stop timer over time, the
arbiter's modes as state transitions, and the latest decision record.
``lead record`` writes it beside each recording.
"""

from __future__ import annotations

from pathlib import Path

import foxglove.layouts as fl

from services.viz.scene import EGO_FRAME, WORLD_FRAME

__all__ = ["SCENE_TOPICS", "layout", "write_layout"]

SCENE_TOPICS = (
    "/map",
    "/map/route",
    "/world/actors",
    "/world/signals",
    "/world/infractions",
    "/planner/plan",
)
"""Scene channels the 3D panel shows."""


def layout() -> fl.Layout:
    """The layout as a value (see the module docstring)."""
    scene = fl.ThreeDeePanel(
        title="world (follows the ego)",
        config=fl.ThreeDeeConfig(
            follow_tf=EGO_FRAME,
            fixed_frame=WORLD_FRAME,
            follow_mode="follow-heading",
            camera_state=fl.ThreeDeeCameraState(
                perspective=False, distance=90.0, phi=0.0, theta_offset=0.0
            ),
            topics={
                topic: fl.BaseRendererSceneUpdateTopicSettings(visible=True)
                for topic in SCENE_TOPICS
            },
        ),
    )

    def image(topic: str, title: str) -> fl.ImagePanel:
        return fl.ImagePanel(
            title=title,
            config=fl.ImageConfig(image_mode=fl.ImageModeConfig(image_topic=topic)),
        )

    timeline = fl.TabContainer(
        tabs=[
            fl.TabItem(
                title="speed",
                content=fl.PlotPanel(
                    title="speed and stop timer",
                    config=fl.PlotConfig(
                        paths=[
                            fl.PlotSeries(
                                value="/ego/state.speed_mps", label="speed m/s"
                            ),
                            fl.PlotSeries(
                                value="/arbiter/state.target_speed_mps",
                                label="target m/s",
                            ),
                            fl.PlotSeries(
                                value="/arbiter/state.stop_timer_s",
                                label="stop timer s",
                            ),
                        ]
                    ),
                ),
            ),
            fl.TabItem(
                title="modes",
                content=fl.StateTransitionsPanel(
                    title="arbiter mode and safety rule",
                    config=fl.StateTransitionsConfig(
                        paths=[
                            fl.StateTransitionsSeries(
                                value="/arbiter/state.mode", label="mode"
                            ),
                            fl.StateTransitionsSeries(
                                value="/arbiter/state.active_rule", label="rule"
                            ),
                        ]
                    ),
                ),
            ),
            fl.TabItem(
                title="decision",
                content=fl.RawMessagesPanel(
                    title="last LLM decision",
                    config=fl.RawMessagesConfig(topic_path="/arbiter/decisions"),
                ),
            ),
        ]
    )
    side = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(
                proportion=1,
                content=image("/sensors/cameras", "cameras: left | front | right"),
            ),
            fl.SplitItem(
                proportion=2, content=image("/sensors/lidar_bev", "LiDAR BEV")
            ),
            fl.SplitItem(
                proportion=2,
                content=fl.LogPanel(
                    title="sim events and decisions", config=fl.LogConfig()
                ),
            ),
        ],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="column",
            items=[
                fl.SplitItem(
                    proportion=3,
                    content=fl.SplitContainer(
                        direction="row",
                        items=[
                            fl.SplitItem(proportion=3, content=scene),
                            fl.SplitItem(proportion=2, content=side),
                        ],
                    ),
                ),
                fl.SplitItem(proportion=1, content=timeline),
            ],
        )
    )


def write_layout(path: Path | str) -> Path:
    """Write the layout as Foxglove's layout JSON; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(layout().to_json() + "\n", encoding="utf-8")
    return path
