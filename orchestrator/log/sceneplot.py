"""Draw a log's ``/formation/scene`` (``foxglove.SceneUpdate``) with matplotlib: a PNG of the
same geometry Foxglove's 3D panel shows, seen from above (x, y of the output plane).

Every primitive the scene uses is drawn from the message itself: spheres and cubes as
markers in their colour, line strips (trails), line loops (target formations) and line
lists (signed links) in theirs, texts as labels. Next to the snapshots: log10 |e_i(k)| and
log10 |eta_i(k) - d_i r(k)| from ``/formation/errors``.

``bipform scene-png LOG --out run.png [--steps 0,10,149]``.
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
from mcap.reader import make_reader

from .foxglove import ERRORS_TOPIC, SCENE_TOPIC

__all__ = ["read_scenes", "draw_scene", "scene_png", "scene_png_main"]


def read_scenes(path: str | os.PathLike[str]) -> dict[int, dict[str, Any]]:
    """{step k: scene dict} of a log's ``/formation/scene`` (the message sequence is k)."""
    with open(path, "rb") as fh:
        return {
            int(m.sequence): json.loads(m.data)
            for _, _, m in make_reader(fh).iter_messages(topics=[SCENE_TOPIC])
        }


def _read_errors(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ks, es, obs = [], [], []
    with open(path, "rb") as fh:
        for _, _, m in make_reader(fh).iter_messages(topics=[ERRORS_TOPIC]):
            d = json.loads(m.data)
            ks.append(d["k"])
            es.append([np.nan if v is None else v for v in d["e"]])
            obs.append([np.nan if v is None else v for v in d["observer"]])
    return np.array(ks), np.array(es), np.array(obs)


def _rgba(c: dict[str, float]) -> tuple[float, float, float, float]:
    return (c["r"], c["g"], c["b"], c["a"])


def _xy(points: Sequence[dict[str, float]]) -> np.ndarray:
    return np.array([[p["x"], p["y"]] for p in points], dtype=float).reshape(-1, 2)


def draw_scene(ax: Any, scene: dict[str, Any], *, labels: bool = True) -> None:
    """Draw one SceneUpdate on a matplotlib axes (top view; marker sizes relative to the
    largest sphere, so the picture reads at any zoom)."""
    sizes = [p["size"]["x"] for e in scene["entities"] for p in e["spheres"] + e["cubes"]]
    unit = max(sizes, default=1.0) or 1.0
    for ent in scene["entities"]:
        for line in ent["lines"]:
            pts = _xy(line["points"])
            if not len(pts):
                continue
            color = _rgba(line["color"])
            lw = 1.2 if line["type"] == 2 else 2.0
            if line["type"] == 0:  # LINE_STRIP
                ax.plot(pts[:, 0], pts[:, 1], "-", color=color, lw=lw, zorder=2)
            elif line["type"] == 1:  # LINE_LOOP
                loop = np.vstack([pts, pts[:1]])
                ax.plot(loop[:, 0], loop[:, 1], "--", color=color, lw=lw, zorder=1)
            else:  # LINE_LIST
                for a, b in zip(pts[0::2], pts[1::2]):
                    ax.annotate(
                        "",
                        xy=b,
                        xytext=a,
                        arrowprops={"arrowstyle": "->", "color": color, "lw": lw},
                        zorder=1,
                    )
        for kind, marker in (("spheres", "o"), ("cubes", "s")):
            for prim in ent[kind]:
                p = prim["pose"]["position"]
                size = prim["size"]["x"]
                ax.plot(
                    p["x"],
                    p["y"],
                    marker,
                    color=_rgba(prim["color"]),
                    ms=7.0 * size / unit,
                    zorder=3,
                )
        if labels:
            for text in ent["texts"]:
                p = text["pose"]["position"]
                ax.annotate(
                    text["text"],
                    (p["x"], p["y"]),
                    xytext=(4, 4),
                    textcoords="offset points",
                    fontsize=7,
                    zorder=4,
                )
    ax.grid(True, lw=0.3)


def _bounds(scenes: Sequence[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) corner of every point the scenes draw, with a 10 % margin."""
    pts = []
    for scene in scenes:
        for ent in scene["entities"]:
            for line in ent["lines"]:
                pts.append(_xy(line["points"]))
            for kind in ("spheres", "cubes"):
                pts.append(_xy([prim["pose"]["position"] for prim in ent[kind]]))
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.1 * max(float((hi - lo).max()), 1.0)
    return lo - pad, hi + pad


def scene_png(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    steps: Sequence[int] | None = None,
    dpi: int = 110,
) -> Path:
    """Write a PNG: the scene at ``steps`` (default: first, 10 % of the run, last) and the
    error norms of the whole run. Each snapshot is framed on its own scene (the leader
    drifts: r is a ramp in the paper's example)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = read_scenes(path)
    if not scenes:
        raise ValueError(f"{path}: the log has no {SCENE_TOPIC} messages")
    ks = sorted(scenes)
    if steps is None:
        steps = sorted({ks[0], ks[len(ks) // 20], ks[len(ks) // 6], ks[-1]})
    missing = [k for k in steps if k not in scenes]
    if missing:
        raise ValueError(f"{path}: no scene at step(s) {missing} (steps {ks[0]}..{ks[-1]})")
    n = len(steps)
    fig = plt.figure(figsize=(3.6 * n + 4.0, 4.4))
    grid = fig.add_gridspec(2, n + 1, width_ratios=[1.0] * n + [1.1])
    for j, k in enumerate(steps):
        ax = fig.add_subplot(grid[:, j])
        draw_scene(ax, scenes[k], labels=j == n - 1)
        lo, hi = _bounds([scenes[k]])
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal", adjustable="box")
        ts = scenes[k]["entities"][0]["timestamp"]
        ax.set_title(f"k = {k}  (t = {ts['sec'] + ts['nsec'] * 1e-9:g} s)", fontsize=9)
    ek, e, obs = _read_errors(path)
    for row, (vals, name) in enumerate(((e, "|e_i(k)|"), (obs, "|eta_i(k) - d_i r(k)|"))):
        ax = fig.add_subplot(grid[row, n])
        if vals.size:
            ax.semilogy(ek, np.where(vals > 0, vals, np.nan))
        ax.set_title(name, fontsize=9)
        ax.grid(True, lw=0.3)
        if row == 1:
            ax.set_xlabel("step k")
    fig.suptitle(
        "bipartite output formation: groups d_i = +1 (blue) / -1 (orange), leader +y_r "
        "(black) and -y_r (grey), links a_ij > 0 green / < 0 red, target shapes dashed",
        fontsize=9,
    )
    fig.tight_layout()
    outp = Path(out)
    outp.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(outp, dpi=dpi)
    plt.close(fig)
    return outp


def scene_png_main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="bipform scene-png",
        description="Draw a log's /formation/scene (the geometry Foxglove shows) to a PNG.",
    )
    p.add_argument("log")
    p.add_argument("--out", "-o", required=True, help="PNG to write")
    p.add_argument("--steps", help="comma-separated steps to draw (default: first, 10 %%, last)")
    args = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        steps = [int(s) for s in args.steps.split(",")] if args.steps else None
    except ValueError:
        print(
            f"error: --steps: expected integers like 0,10,149, got {args.steps!r}", file=sys.stderr
        )
        return 2
    try:
        out = scene_png(args.log, args.out, steps=steps)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {out}", file=sys.stderr)
    return 0
