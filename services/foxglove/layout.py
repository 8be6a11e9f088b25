"""The Foxglove layout that shows a flight, live or recorded: built with the SDK's layout types from the relay's
own topics, written to deploy/foxglove/layout.json (`omnirace foxglove layout --write`; a test fails when the
file is stale), and imported in the app with Layouts -> Import from file.

Left, the camera with the hand's landmarks, bones and gesture over it, and the palm's pose in 3-D from the camera;
in the middle, the track's gates, the flown path and the vehicle in 3-D; right, plots of the demand and of the
velocity, the states (arbiter, mode, link, armed) as transitions, and a tab with the map, the health and the raw
vehicle state.
"""

from __future__ import annotations

import foxglove.layouts as fl

from common.messages import CommandSource
from services.foxglove.core import FrameId, Topic, command_topic

DEMAND = command_topic(CommandSource.ARBITER)


def _plot(title: str, series: list[tuple[str, str]], y_label: str) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=path, label=label, timestamp_method="receiveTime") for path, label in series],
        show_legend=True, legend_display="top", y_axis_label=y_label, time_window_mode="sliding",
        following_view_width=30.0))


def build() -> fl.Layout:
    camera = fl.ImagePanel(title="Camera and hand", config=fl.ImageConfig(image_mode=fl.ImageModeConfig(
        image_topic=Topic.IMAGE,
        annotations={Topic.HAND: fl.ImageAnnotationSettings(visible=True),
                     Topic.GESTURE: fl.ImageAnnotationSettings(visible=True)})))
    palm = fl.ThreeDeePanel(title="Palm pose (camera frame)", config=fl.ThreeDeeConfig(
        follow_tf=FrameId.CAMERA, follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(distance=1.2, perspective=True, phi=60.0, theta_offset=180.0,
                                            target=(0.0, 0.0, 0.4)),
        scene=fl.BaseRendererSceneSettings(transforms=fl.BaseRendererTransforms(show_label=True, axis_size=0.08))))
    scene = fl.ThreeDeePanel(title="Track, path and vehicle", config=fl.ThreeDeeConfig(
        follow_tf=FrameId.WORLD, follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(distance=45.0, perspective=True, phi=55.0, theta_offset=-60.0,
                                            target=(0.0, 10.0, 2.0)),
        scene=fl.BaseRendererSceneSettings(transforms=fl.BaseRendererTransforms(show_label=True, axis_size=1.0)),
        topics={Topic.TRACK: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                Topic.PATH: fl.BaseRendererPosesTopicSettings(visible=True, type="line", line_width=0.08)}))
    demand = _plot("Demand (arbiter)", [(f"{DEMAND}.setpoint.forward", "forward m/s"),
                                        (f"{DEMAND}.setpoint.right", "right m/s"),
                                        (f"{DEMAND}.setpoint.down", "down m/s"),
                                        (f"{DEMAND}.setpoint.yaw_rate", "yaw rate rad/s")], "demand")
    velocity = _plot("Velocity and altitude", [(f"{Topic.VEHICLE}.velocity.north", "north m/s"),
                                               (f"{Topic.VEHICLE}.velocity.east", "east m/s"),
                                               (f"{Topic.VEHICLE}.climb_ms", "climb m/s"),
                                               (f"{Topic.VEHICLE}.altitude_m", "altitude m")], "m/s, m")
    states = fl.StateTransitionsPanel(title="States", config=fl.StateTransitionsConfig(paths=[
        fl.StateTransitionsSeries(value=f"{Topic.ARBITER}.state", label="arbiter", timestamp_method="receiveTime"),
        fl.StateTransitionsSeries(value=f"{Topic.VEHICLE}.mode", label="mode", timestamp_method="receiveTime"),
        fl.StateTransitionsSeries(value=f"{Topic.VEHICLE}.link", label="link", timestamp_method="receiveTime"),
        fl.StateTransitionsSeries(value=f"{Topic.VEHICLE}.armed", label="armed", timestamp_method="receiveTime"),
    ], show_legend=True, time_window_mode="sliding"))
    more = fl.TabContainer(selected_tab_index=0, tabs=[
        fl.TabItem(title="Health", content=fl.RawMessagesPanel(
            title="Health", config=fl.RawMessagesConfig(topic_path=Topic.HEALTH, default_expanded=True))),
        fl.TabItem(title="Vehicle", content=fl.RawMessagesPanel(
            title="Vehicle", config=fl.RawMessagesConfig(topic_path=Topic.VEHICLE, default_expanded=True))),
        fl.TabItem(title="Map", content=fl.MapPanel(title="Map", config=fl.MapConfig(
            follow_topic=Topic.FIX, layer="map", zoom_level=18.0))),
    ])
    left = fl.SplitContainer(direction="column", items=[fl.SplitItem(proportion=3, content=camera),
                                                        fl.SplitItem(proportion=2, content=palm)])
    right = fl.SplitContainer(direction="column", items=[fl.SplitItem(proportion=1, content=demand),
                                                         fl.SplitItem(proportion=1, content=velocity),
                                                         fl.SplitItem(proportion=1, content=states),
                                                         fl.SplitItem(proportion=1, content=more)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=left), fl.SplitItem(proportion=3, content=scene),
        fl.SplitItem(proportion=2, content=right)]))


def text() -> str:
    """The layout file's text: the SDK's JSON, indented for a readable diff, with a final newline."""
    import json

    return json.dumps(json.loads(build().to_json()), indent=2) + "\n"
