"""``bipform foxglove-layout LOG --out layout.json``: a Foxglove layout for a run's log.

The layout (Foxglove's layout JSON: ``configById`` + a ``layout`` split tree) opens

- a 3D panel on ``/formation/scene``, looking down on the output plane (orthographic, frame
  ``formation``), the camera on the region the outputs visit;
- a plot of log10 |e_i(k)| for every follower (``/formation/errors.e[i].@log10``: Foxglove's
  Plot panel has no log axis, its ``.@log10`` function gives the decades);
- a plot of log10 |eta_i(k) - d_i r(k)|, the observer errors;
- a state-transition panel of ``/formation/status.status`` (starting, running, converged, ok);
- a Log panel on ``/formation/events`` and a raw-message panel on ``/formation/errors``.

Import it in Foxglove with Layouts -> Import from file, then open the log.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .foxglove import ERRORS_TOPIC, EVENTS_TOPIC, FRAME_ID, SCENE_TOPIC, STATUS_TOPIC
from .mcaplog import LogData, LogError, read_log

__all__ = ["foxglove_layout", "layout_main"]


def _view_extent(log: LogData) -> tuple[list[float], float]:
    """(centre [x, y, 0], half-size) of the plane region the outputs and y_r visit."""
    pts = []
    for i in range(1, log.N + 1):
        ch = log.channels.get(f"/agent/{i}/y")
        if ch is not None and ch.values.size:
            pts.append(ch.values[:, :2])
    ch = log.channels.get("/leader/y_r")
    if ch is not None and ch.values.size:
        pts += [ch.values[:, :2], -ch.values[:, :2]]
    if not pts:
        return [0.0, 0.0, 0.0], 5.0
    allp = np.concatenate([np.pad(p, ((0, 0), (0, 2 - p.shape[1]))) for p in pts])
    allp = allp[np.isfinite(allp).all(axis=1)]
    if not allp.size:
        return [0.0, 0.0, 0.0], 5.0
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    centre = (lo + hi) / 2
    half = float(max((hi - lo).max() / 2, 1.0))
    return [float(centre[0]), float(centre[1]), 0.0], half


def _plot(title: str, paths: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "title": title,
        "paths": paths,
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": False,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "sidebarDimension": 240,
    }


def foxglove_layout(log: LogData) -> dict[str, Any]:
    """The Foxglove layout of a bipform log (see the module docstring)."""
    names = {}
    for i in range(1, log.N + 1):
        ch = log.channels.get(f"/agent/{i}/e")
        names[i] = ch.metadata.get("name", f"agent {i}") if ch is not None else f"agent {i}"
    centre, half = _view_extent(log)

    def log10_paths(field: str, what: str) -> list[dict[str, Any]]:
        return [
            {
                "value": f"{ERRORS_TOPIC}.{field}[{i - 1}].@log10",
                "enabled": True,
                "timestampMethod": "receiveTime",
                "label": f"log10 |{what.format(i=i)}| {names[i]}",
            }
            for i in names
        ]

    errs = log10_paths("e", "e_{i}")
    obs = log10_paths("observer", "eta_{i} - d_{i} r")
    config: dict[str, Any] = {
        "3D!formation": {
            "followTf": FRAME_ID,
            "followMode": "follow-none",
            "scene": {"enableStats": False, "transforms": {"showLabel": False}},
            "cameraState": {
                "perspective": False,
                "distance": 4.0 * half,
                "phi": 0.0,
                "thetaOffset": 0.0,
                "targetOffset": centre,
                "target": [0.0, 0.0, 0.0],
                "targetOrientation": [0.0, 0.0, 0.0, 1.0],
                "fovy": 45.0,
                "near": 0.01,
                "far": 5000.0,
            },
            "topics": {SCENE_TOPIC: {"visible": True}},
            "layers": {
                "grid": {
                    "layerId": "foxglove.Grid",
                    "instanceId": "grid",
                    "label": "Grid",
                    "visible": True,
                    "frameLocked": True,
                    "frameId": FRAME_ID,
                    "size": float(2 * round(2 * half)),
                    "divisions": int(2 * round(2 * half)),
                    "lineWidth": 1,
                    "color": "#24242480",
                    "position": [0, 0, 0],
                    "rotation": [0, 0, 0],
                    "order": 1,
                }
            },
            "transforms": {},
            "publish": {"type": "point"},
            "imageMode": {},
        },
        "Plot!errors": _plot("formation errors log10 |e_i(k)|", errs),
        "Plot!observers": _plot("observer errors log10 |eta_i(k) - d_i r(k)|", obs),
        "StateTransitions!status": {
            "paths": [
                {"value": f"{STATUS_TOPIC}.status", "timestampMethod": "receiveTime"},
            ],
            "isSynced": True,
        },
        "RosOut!events": {"searchTerms": [], "minLogLevel": 1, "topicToRender": EVENTS_TOPIC},
        "RawMessages!errors": {
            "topicPath": ERRORS_TOPIC,
            "diffEnabled": False,
            "diffMethod": "custom",
            "diffTopicPath": "",
            "showFullMessageForDiff": False,
            "expansion": "all",
        },
    }
    layout = {
        "direction": "row",
        "splitPercentage": 50,
        "first": {
            "direction": "column",
            "splitPercentage": 75,
            "first": "3D!formation",
            "second": "StateTransitions!status",
        },
        "second": {
            "direction": "column",
            "splitPercentage": 60,
            "first": {
                "direction": "column",
                "splitPercentage": 50,
                "first": "Plot!errors",
                "second": "Plot!observers",
            },
            "second": {
                "direction": "row",
                "splitPercentage": 50,
                "first": "RosOut!events",
                "second": "RawMessages!errors",
            },
        },
    }
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": layout,
    }


def layout_main(argv: Sequence[str] | None = None) -> int:
    """``bipform foxglove-layout LOG [--out layout.json]`` (stdout without --out)."""
    p = argparse.ArgumentParser(
        prog="bipform foxglove-layout",
        description="Write a Foxglove layout for a bipform log: the formation scene (3D panel), "
        "log10 |e_i| and observer-error plots, run status transitions, events and raw errors. "
        "In Foxglove: Layouts -> Import from file, then open the log.",
    )
    p.add_argument("log", help="a bipform MCAP log")
    p.add_argument("--out", "-o", help="layout file to write (default: stdout)")
    args = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        log = read_log(args.log)
    except LogError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2 if not os.path.exists(args.log) else 1
    if not log.views.get(SCENE_TOPIC):
        print(
            f"error: {args.log}: the log has no {SCENE_TOPIC} messages (written by bipform "
            "before the Foxglove view channels, or with views=False)",
            file=sys.stderr,
        )
        return 1
    text = json.dumps(foxglove_layout(log), indent=2) + "\n"
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text, encoding="utf-8")
        print(f"wrote {args.out}: Foxglove layout for {args.log}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0
