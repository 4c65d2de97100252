"""The Foxglove / Lichtblick layout that opens a `whatif --mcap` file.

The layout is the JSON both apps import ("Import from file..."): ``configById`` (panel id
``"<PanelType>!<name>"`` -> panel config), ``globalVariables``, ``userNodes``,
``playbackConfig`` and ``layout``, the panel tree (splits with ``first``, ``second``,
``direction`` and ``splitPercentage``). Panels: the 3D scene seen from above, one Plot
per quantity with one series per run (coloured as :func:`scpipeline.viewer.scene.run_color`),
the AV's decisions of every run in a State Transitions panel, and every run's events in a
Log panel.
``data_schema/foxglove/whatif-layout.json`` is :func:`whatif_layout` (a test keeps them
equal).
"""

from __future__ import annotations

import json
from typing import Any, Final

from scpipeline.contract import vocabulary
from scpipeline.viewer import scene

__all__ = ["EVENTS_TOPIC", "LAYOUT_FILE", "QUANTITIES", "layout_json", "run_names", "whatif_layout"]

#: Where the layout lives in the repository.
LAYOUT_FILE: Final = "data_schema/foxglove/whatif-layout.json"
#: The topic of every run's events (``foxglove.Log``), shown in the Log panel.
EVENTS_TOPIC: Final = "/events"
#: Plot panels: (panel name, field of ``<run>/series``, title).
QUANTITIES: Final = (
    ("av_speed", "av_speed_kmh", "AV speed (km/h)"),
    ("hv_speed", "hv_speed_kmh", "truck speed (km/h)"),
    ("av_dist", "av_dist_m", "AV distance to the conflict area (m)"),
    ("hv_dist", "hv_dist_m", "truck distance to the conflict area (m)"),
    ("av_cmd", "av_cmd_mps2", "AV command (m/s²)"),
    ("visibility", "visibility", "visibility F(θ) of the AV to the truck driver"),
)


def run_names() -> list[tuple[str, str, str, str]]:
    """``(topic prefix, label, algorithm, hv_mode)`` of every run a file can hold."""
    out = [("/logged", "logged", "", "")]
    for alg in vocabulary.ALGORITHMS:
        for mode in vocabulary.REPLAY_HV_MODES:
            label = f"{vocabulary.ALGORITHM_LABELS.get(alg, alg)} {mode}"
            out.append((f"/replay/{alg}/{mode}", label, alg, mode))
    return out


def _plot(field: str, title: str) -> dict[str, Any]:
    paths = [
        {
            "value": f"{prefix}/series.{field}",
            "enabled": True,
            "timestampMethod": "receiveTime",
            "label": label,
            "color": scene.run_color(alg, mode),
            "showLine": True,
            "lineSize": 1.5,
        }
        for prefix, label, alg, mode in run_names()
    ]
    config: dict[str, Any] = {
        "paths": paths,
        "showLegend": True,
        "legendDisplay": "top",
        "showPlotValuesInLegend": False,
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "sidebarDimension": 240,
        "foxglovePanelTitle": title,
    }
    if field == "visibility":
        config |= {"minYValue": 0, "maxYValue": 1.05}
    return config


def _three_dee() -> dict[str, Any]:
    topics = {"/crossing/scene": {"visible": True}}
    for prefix, _, _, _ in run_names():
        topics |= {f"{prefix}/scene": {"visible": True}, f"{prefix}/markers": {"visible": True}}
    return {
        "cameraState": {
            "perspective": False,
            "distance": 90,
            "phi": 0,
            "thetaOffset": 0,
            "target": [0, 0, 0],
            "targetOffset": [1.75, -1.75, 0],
            "targetOrientation": [0, 0, 0, 1],
            "fovy": 45,
            "near": 0.5,
            "far": 5000,
        },
        "followMode": "follow-none",
        "followTf": "world",
        "scene": {"transforms": {"showLabel": False, "axisScale": 0.5}},
        "transforms": {},
        "topics": topics,
        "layers": {
            "grid": {
                "visible": True,
                "frameLocked": True,
                "label": "Grid",
                "instanceId": "grid",
                "layerId": "foxglove.Grid",
                "frameId": "world",
                "size": 120,
                "divisions": 24,
                "lineWidth": 1,
                "color": "#9aa3ad",
                "position": [0, 0, 0],
                "rotation": [0, 0, 0],
                "order": 1,
            }
        },
        "foxglovePanelTitle": "scene (top view, each run beside the last; boxes: AV and "
        "truck, zones: blind zones, dots: events)",
    }


def _column(ids: list[str]) -> str | dict[str, Any]:
    """Panels stacked top to bottom, equal heights."""
    if len(ids) == 1:
        return ids[0]
    return {
        "first": ids[0],
        "second": _column(ids[1:]),
        "direction": "column",
        "splitPercentage": 100 / len(ids),
    }


def whatif_layout() -> dict[str, Any]:
    """The layout as a JSON-ready dict."""
    config: dict[str, Any] = {"3D!whatif": _three_dee()}
    for name, field, title in QUANTITIES:
        config[f"Plot!{name}"] = _plot(field, title)
    config["StateTransitions!decision"] = {
        "paths": [
            {"value": f"{prefix}/series.decision", "label": label, "timestampMethod": "receiveTime"}
            for prefix, label, _, _ in run_names()
        ],
        "isSynced": True,
        "showPoints": False,
        "foxglovePanelTitle": "AV decision",
    }
    config["RosOut!events"] = {
        "topicToRender": EVENTS_TOPIC,
        "searchTerms": [],
        "minLogLevel": 1,
        "foxglovePanelTitle": "events of every run (switch-on, decisions, AEB, end, collision)",
    }
    left = [f"Plot!{q[0]}" for q in QUANTITIES[0::2]]
    right = [f"Plot!{q[0]}" for q in QUANTITIES[1::2]]
    plots = {"first": _column(left), "second": _column(right), "direction": "row"}
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "first": "3D!whatif",
            "second": {
                "first": plots,
                "second": {
                    "first": "StateTransitions!decision",
                    "second": "RosOut!events",
                    "direction": "row",
                    "splitPercentage": 60,
                },
                "direction": "column",
                "splitPercentage": 75,
            },
            "direction": "row",
            "splitPercentage": 40,
        },
    }


def layout_json() -> str:
    """:func:`whatif_layout` as the file holds it (2-space indent, final newline)."""
    return json.dumps(whatif_layout(), indent=2, ensure_ascii=False) + "\n"
