"""``bipform plot RUN.mcap``: figures like the paper's Figs 4-7, from the log alone.

Files written into ``out_dir`` (``<stem>`` = the log's file name without ``.mcap``):

- ``<stem>_trajectories.png`` (Figs 4 / 6): the outputs y_i in the plane (p = 2), each
  group in its own colour family (V1 blue: tracks +y_r, V2 red: tracks -y_r), start o,
  end square, the leader's +y_r and -y_r paths in black, and the formation of each group drawn
  as a polygon at three times (lighter = earlier). For p != 2: y_i - delta_i against d_i y_r
  over time, one panel per output component.
- ``<stem>_formation_errors.png`` (Figs 5 / 7): |e_i(k)|_2 per agent on a log axis, with
  max_i |e_i|_inf dashed.
- ``<stem>_observer_errors.png``: |eta_i(k) - d_i r(k)|_2 per agent on a log axis.
- ``<stem>_estimator_errors.png`` (law (50) only): |xhat_i(k) - x_i(k)|_2 per agent.

delta_i is recovered from the log as y_i - d_i y_r - e_i (no spec needed); d_i comes from
the channel metadata or the design. Rendering uses matplotlib's Agg canvas (no display
needed) unless ``show=True`` and a display exists.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .mcaplog import LogData, LogError, read_log

__all__ = ["plot_log", "plot_main"]

_FLOOR = 1e-17  # log axes: zeros are drawn at this value


def _has_display() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _colours(d: np.ndarray) -> list[Any]:
    from matplotlib import colormaps

    blues, reds = colormaps["Blues"], colormaps["Reds"]
    n1 = max(1, int((d > 0).sum()))
    n2 = max(1, int((d < 0).sum()))
    out = []
    c1 = c2 = 0
    for di in d:
        if di > 0:
            out.append(blues(0.45 + 0.5 * c1 / max(1, n1 - 1) if n1 > 1 else 0.7))
            c1 += 1
        else:
            out.append(reds(0.45 + 0.5 * c2 / max(1, n2 - 1) if n2 > 1 else 0.7))
            c2 += 1
    return out


class _Signals:
    """The arrays the figures need, by step (NaN where a step is missing)."""

    def __init__(self, log: LogData) -> None:
        self.log = log
        self.N = log.N
        self.K = log.steps_seen
        if self.K == 0:
            raise LogError(f"{log.path}: no steps recorded, nothing to plot")
        Ts = log.Ts
        self.t = np.arange(self.K) * Ts if Ts > 0 else np.arange(self.K, dtype=float)
        self.t_label = "t [s]" if Ts > 0 else "step k"
        dj = log.design
        d = []
        names = []
        for i in range(1, self.N + 1):
            ch = log.channels.get(f"/agent/{i}/y")
            md = ch.metadata if ch is not None else {}
            if "d" in md:
                d.append(float(md["d"]))
            elif dj is not None:
                d.append(float(dj["graph"]["d"][i - 1]))
            else:
                d.append(1.0)
            names.append(md.get("name", f"agent {i}"))
        self.d = np.array(d)
        self.names = names
        self.r = log.leader("r", self.K)
        self.yr = log.leader("y_r", self.K)
        self.y = [log.agent(i, "y", self.K) for i in range(1, self.N + 1)]
        self.e = [log.agent(i, "e", self.K) for i in range(1, self.N + 1)]
        self.eta = [log.agent(i, "eta", self.K) for i in range(1, self.N + 1)]
        self.law = log.law
        if self.law == "output":
            self.x = [log.agent(i, "x", self.K) for i in range(1, self.N + 1)]
            self.xhat = [log.agent(i, "xhat", self.K) for i in range(1, self.N + 1)]
        self.colours = _colours(self.d)
        self.delta = []
        for i in range(self.N):
            with np.errstate(invalid="ignore"):
                dl = self.y[i] - self.d[i] * self.yr - self.e[i]
            rows = np.flatnonzero(np.isfinite(dl).all(axis=1))
            self.delta.append(dl[rows[0]] if rows.size else np.zeros(self.yr.shape[1]))

    @property
    def p(self) -> int:
        return int(self.yr.shape[1])


def _norms(a: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", over="ignore"):
        n = np.linalg.norm(a, axis=1)
    return np.where(np.isfinite(n), np.maximum(n, _FLOOR), n)


def _polygon(points: np.ndarray, order: np.ndarray) -> np.ndarray:
    pts = points[order]
    return np.vstack([pts, pts[:1]])


def _fig_trajectories(S: _Signals, new_fig: Callable[..., Any], title: str) -> Any:
    if S.p != 2:
        return _fig_outputs_time(S, new_fig, title)
    fig = new_fig(figsize=(7.5, 6.5))
    ax = fig.add_subplot(1, 1, 1)
    yr = S.yr
    ax.plot(yr[:, 0], yr[:, 1], color="black", lw=1.6, label="leader $+y_r$")
    ax.plot(-yr[:, 0], -yr[:, 1], color="black", lw=1.6, ls="--", label="leader $-y_r$")
    for i in range(S.N):
        y = S.y[i]
        grp = "V1" if S.d[i] > 0 else "V2"
        ax.plot(y[:, 0], y[:, 1], color=S.colours[i], lw=1.2, label=f"{i + 1} {S.names[i]} ({grp})")
        ok = np.flatnonzero(np.isfinite(y).all(axis=1))
        if ok.size:
            ax.plot(*y[ok[0]], marker="o", color=S.colours[i], ms=5)
            ax.plot(*y[ok[-1]], marker="s", color=S.colours[i], ms=6, mec="black", mew=0.6)
    # Formation shapes: each group's members joined in the angular order of their offsets.
    snaps = sorted({S.K // 3, (2 * S.K) // 3, S.K - 1})
    for sign, edge in ((1.0, "tab:blue"), (-1.0, "tab:red")):
        members = [i for i in range(S.N) if S.d[i] == sign]
        if len(members) < 2:
            continue
        offs = np.array([S.delta[i] for i in members])
        cen = offs.mean(axis=0)
        order = np.argsort(np.arctan2(offs[:, 1] - cen[1], offs[:, 0] - cen[0]))
        for n, k in enumerate(snaps):
            pts = np.array([S.y[i][k] for i in members])
            if not np.isfinite(pts).all():
                continue
            alpha = 0.25 + 0.75 * (n + 1) / len(snaps)
            poly = _polygon(pts, order)
            ax.fill(poly[:, 0], poly[:, 1], color=edge, alpha=0.08 * alpha)
            ax.plot(poly[:, 0], poly[:, 1], color=edge, lw=1.0, alpha=alpha)
            if np.isfinite(yr[k]).all():
                ax.plot(*(sign * yr[k]), marker="*", color="black", ms=8, alpha=alpha)
    ax.set_xlabel("$y_{i,1}$ (x position)")
    ax.set_ylabel("$y_{i,2}$ (y position)")
    ax.set_title(title + ": bipartite formation trajectories")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="best", ncol=2)
    fig.tight_layout()
    return fig


def _fig_outputs_time(S: _Signals, new_fig: Callable[..., Any], title: str) -> Any:
    p = S.p
    fig = new_fig(figsize=(8, 2.4 * max(1, p)))
    for c in range(p):
        ax = fig.add_subplot(p, 1, c + 1)
        ax.plot(S.t, S.yr[:, c], color="black", lw=1.4, label="$+y_r$")
        ax.plot(S.t, -S.yr[:, c], color="black", lw=1.4, ls="--", label="$-y_r$")
        for i in range(S.N):
            ax.plot(
                S.t,
                S.y[i][:, c] - S.delta[i][c],
                color=S.colours[i],
                lw=1.0,
                label=f"{i + 1} {S.names[i]}",
            )
        ax.set_ylabel(f"$y_{{i,{c + 1}}} - \\delta_{{i,{c + 1}}}$")
        ax.grid(True, alpha=0.3)
        if c == 0:
            ax.set_title(title + ": outputs against $\\pm y_r$")
            ax.legend(fontsize=7, ncol=2)
    fig.axes[-1].set_xlabel(S.t_label)
    fig.tight_layout()
    return fig


def _fig_norms(
    S: _Signals,
    new_fig: Callable[..., Any],
    series: Sequence[np.ndarray],
    ylabel: str,
    title: str,
    extra: np.ndarray | None = None,
    extra_label: str = "",
) -> Any:
    fig = new_fig(figsize=(7.5, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    for i, s in enumerate(series):
        ax.semilogy(S.t, _norms(s), color=S.colours[i], lw=1.2, label=f"{i + 1} {S.names[i]}")
    if extra is not None:
        ax.semilogy(
            S.t, np.maximum(extra, _FLOOR), color="black", lw=1.0, ls="--", label=extra_label
        )
    ax.set_xlabel(S.t_label)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


def plot_log(
    path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    show: bool = False,
    *,
    fmt: str = "png",
    dpi: int = 120,
) -> list[Path]:
    """Write the figures of the log ``path`` into ``out_dir``; return their paths.

    Three files for law (16), four for law (50) (see the module docstring). ``show`` also
    opens them in windows when a display is available.
    """
    log = read_log(path)
    S = _Signals(log)
    interactive = show and _has_display()
    if interactive:
        import matplotlib.pyplot as plt

        new_fig: Callable[..., Any] = plt.figure
    else:
        from matplotlib.figure import Figure

        new_fig = Figure
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = Path(path).name.removesuffix(".mcap")
    law = "law (16)" if S.law == "state" else "law (50)"
    name = log.scenario_info.get("name", stem)
    title = f"{name}, {law}" + (" [truncated log]" if log.truncated else "")
    figs: list[tuple[str, Any]] = [
        ("trajectories", _fig_trajectories(S, new_fig, title)),
    ]
    emax = None
    ch = log.channels.get("/formation/max_error")
    if ch is not None and ch.size:
        emax = ch.series(S.K)[:, 0]
    figs.append(
        (
            "formation_errors",
            _fig_norms(
                S,
                new_fig,
                S.e,
                "$\\|e_i(k)\\|_2$",
                title + ": formation errors",
                emax,
                "$\\max_i \\|e_i\\|_\\infty$",
            ),
        )
    )
    obs = [S.eta[i] - S.d[i] * S.r for i in range(S.N)]
    figs.append(
        (
            "observer_errors",
            _fig_norms(
                S,
                new_fig,
                obs,
                "$\\|\\eta_i(k) - d_i r(k)\\|_2$",
                title + ": distributed observer errors",
            ),
        )
    )
    # third-party plants have no recorded state (and a static plant none at all): no estimator
    # error to draw for them (NaN: no line); the figure only when some agent has one
    has_est = (
        [S.xhat[i].shape == S.x[i].shape and S.x[i].shape[1] > 0 for i in range(S.N)]
        if S.law == "output"
        else []
    )
    if any(has_est):
        est = [
            S.xhat[i] - S.x[i] if has_est[i] else np.full((S.x[i].shape[0], 1), np.nan)
            for i in range(S.N)
        ]
        figs.append(
            (
                "estimator_errors",
                _fig_norms(
                    S,
                    new_fig,
                    est,
                    "$\\|\\hat x_i(k) - x_i(k)\\|_2$",
                    title + ": state estimator errors",
                ),
            )
        )
    paths = []
    for kind, fig in figs:
        p = out / f"{stem}_{kind}.{fmt}"
        fig.savefig(p, dpi=dpi)
        paths.append(p)
    if interactive:
        import matplotlib.pyplot as plt

        plt.show()
    return paths


def plot_main(argv: Sequence[str] | None = None) -> int:
    """``bipform plot RUN.mcap [--out DIR] [--show]``: exit 0 written, 1 error, 2 usage."""
    ap = argparse.ArgumentParser(
        prog="bipform plot",
        description="Figures of a recorded run like the paper's Figs 4-7.",
    )
    ap.add_argument("log", help="the run's .mcap file")
    ap.add_argument("--out", "-o", help="output folder (default: <log folder>/<stem>_figs)")
    ap.add_argument("--show", action="store_true", help="also show the figures (needs a display)")
    ap.add_argument("--format", default="png", choices=["png", "svg", "pdf"])
    ap.add_argument("--dpi", type=int, default=120)
    ap.add_argument("--debug", action="store_true", help="show tracebacks")
    try:
        args = ap.parse_args(list(argv) if argv is not None else None)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else 2
    log = Path(args.log)
    out = Path(args.out) if args.out else log.parent / f"{log.name.removesuffix('.mcap')}_figs"
    try:
        paths = plot_log(log, out, show=args.show, fmt=args.format, dpi=args.dpi)
    except (LogError, OSError, ValueError) as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for p in paths:
        print(p)
    return 0
