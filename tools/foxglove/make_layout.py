"""Write tools/foxglove/carslam-layout.json, the Foxglove layout of carslam (docs/foxglove.md).

The panels are built with the SDK's own layout types (``foxglove.layouts``: the panels' config
keys as Foxglove has them) and written in the format of the app's "Export layout" / "Import
from file": ``configById`` (panel id ``<Type>!<name>`` -> its config, the title as
``foxglovePanelTitle``), ``layout`` (the mosaic tree: ``first`` / ``second`` / ``direction`` /
``splitPercentage``), ``globalVariables``, ``userNodes``, ``playbackConfig``.
``python tools/foxglove/make_layout.py`` rewrites it; ``--check`` fails when the committed
file differs (a test runs that).

Layout: on the left the 3D panel (map, car, scan, path, truth and walls, in ``map``, following
``base_link``); on the right, stacked, plots of speed, yaw rate, CPU and Neff, and the raw
``/diagnostics`` message (every counter, expandable).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import foxglove.layouts as fl

OUT = Path(__file__).resolve().parent / "carslam-layout.json"


def three_d() -> fl.ThreeDeePanel:
    return fl.ThreeDeePanel(
        title="carslam: map, car, scan, path",
        config=fl.ThreeDeeConfig(
            follow_tf="base_link",
            fixed_frame="map",
            follow_mode="follow-position",
            camera_state=fl.ThreeDeeCameraState(perspective=False, distance=12.0),
            transforms={
                "frame:map": fl.BaseRendererLayerSettingsTransform(visible=True),
                "frame:base_link": fl.BaseRendererLayerSettingsTransform(visible=True),
            },
            layers={
                "grid": fl.BaseRendererGridLayerSettings(
                    frame_id="map", size=40, divisions=40, color="#ffffff22"
                )
            },
            topics={
                "/map": fl.BaseRendererGridTopicSettings(
                    visible=True, color_mode="rgba-fields", frame_locked=True, draw_behind=True
                ),
                "/scan": fl.BaseRendererLaserScanTopicSettings(
                    visible=True, point_size=4, color_mode="flat", flat_color="#ff3030"
                ),
                "/pose": fl.BaseRendererPoseTopicSettings(
                    visible=True, type="arrow", arrow_scale=(0.4, 0.08, 0.08), color="#30c030"
                ),
                "/path": fl.BaseRendererPosesTopicSettings(
                    visible=True, type="line", line_width=0.03, gradient=("#30c030", "#30c030")
                ),
                "/truth": fl.BaseRendererPoseTopicSettings(
                    visible=True, type="arrow", arrow_scale=(0.4, 0.08, 0.08), color="#3070ff"
                ),
                "/world": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/odom": fl.BaseRendererPoseTopicSettings(visible=False),
            },
        ),
    )


def plot(title: str, *series: tuple[str, str]) -> fl.PlotPanel:
    return fl.PlotPanel(
        title=title,
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value=path, label=label, enabled=True, timestamp_method="receiveTime")
                for path, label in series
            ],
            show_legend=True,
            legend_display="top",
            following_view_width=30,
        ),
    )


def layout() -> fl.Layout:
    plots = [
        plot(
            "speed (m/s)",
            ("/odom.linear_velocity.x", "fused speed"),
            ("/can/ODOMETRY.wheel_speed", "wheel_speed (cm/s, exports)"),
        ),
        plot(
            "yaw rate",
            ("/odom.angular_velocity.z", "yaw rate (rad/s)"),
            ("/can/ODOMETRY.gyro_z", "gyro_z (deg/s, exports)"),
        ),
        plot("daemon CPU (%)", ("/diagnostics.cpu_pct", "cpu_pct")),
        plot(
            "particles / Neff",
            ("/diagnostics.slam.neff", "Neff"),
            ("/diagnostics.slam.particles", "particles"),
        ),
    ]
    right = fl.SplitContainer(
        direction="column",
        items=[
            *(fl.SplitItem(proportion=1, content=p) for p in plots),
            fl.SplitItem(
                proportion=2,
                content=fl.RawMessagesPanel(
                    title="diagnostics",
                    config=fl.RawMessagesConfig(topic_path="/diagnostics", expansion="all"),
                ),
            ),
        ],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=3, content=three_d()),
                fl.SplitItem(proportion=2, content=right),
            ],
        )
    )


#: the app's panel type names where they differ from the SDK's
APP_PANEL_TYPES = {"ThreeDee": "3D"}


def app_layout(sdk: dict[str, Any]) -> dict[str, Any]:
    """An SDK layout document (``Layout.to_json()``) in the app's layout file format."""
    config_by_id: dict[str, Any] = {}

    def node(n: dict[str, Any]) -> Any:
        if n["type"] == "panel":
            kind = APP_PANEL_TYPES.get(n["panelType"], n["panelType"])
            pid = f"{kind}!carslam{len(config_by_id)}"
            config = dict(n.get("config") or {})
            if n.get("title"):
                config["foxglovePanelTitle"] = n["title"]
            config_by_id[pid] = config
            return pid
        if n["type"] != "split":
            raise ValueError(f"container {n['type']!r} not converted")
        return split(n["items"], n["direction"])

    def split(items: list[dict[str, Any]], direction: str) -> Any:
        if len(items) == 1:
            return node(items[0]["content"])
        total = sum(float(i.get("proportion", 1)) for i in items)
        share = float(items[0].get("proportion", 1)) / total
        return {
            "first": node(items[0]["content"]),
            "second": split(items[1:], direction),
            "direction": direction,
            "splitPercentage": round(100.0 * share, 3),
        }

    tree = node(sdk["content"])
    return {
        "configById": config_by_id,
        "globalVariables": sdk.get("variables") or {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": tree,
    }


def render() -> str:
    return json.dumps(app_layout(json.loads(layout().to_json())), indent=2) + "\n"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--check", action="store_true", help="fail if the committed file is stale")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        if not OUT.is_file() or OUT.read_text() != text:
            print(f"{OUT} is stale: run python tools/foxglove/make_layout.py", file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
