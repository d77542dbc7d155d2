"""The formation as Foxglove sees it: a 3D scene, run events and run status per step.

Three channels go into every log (and over ``--live``) beside the numeric signal channels:

=======================  =====================  ===============================================
``/formation/scene``     ``foxglove.SceneUpdate``  one per step k: a sphere per vehicle at its
                                                output y_i(k) coloured by group (d_i = +1 blue,
                                                d_i = -1 orange) with its trail (the last
                                                ``trail`` outputs), the signed links j -> i
                                                (a_ij > 0 green, a_ij < 0 red; pinning links
                                                from the leader), the leader at y_r(k) and its
                                                mirror image -y_r(k), and each group's target
                                                formation d_i y_r(k) + delta_i (eq. (9)) as a
                                                closed polygon
``/formation/events``    ``foxglove.Log``       the run's events: start, convergence, non-finite
                                                outputs, agents joined (host, pid), rejected
                                                messages by reason, the verdict
``/formation/errors``    ``bipform.ErrorNorms``  one per step k: |e_i(k)|_2 and the observer
                                                errors |eta_i(k) - d_i r(k)|_2 of every
                                                follower (for plots, e.g. ``.@log10``)
``/formation/status``    ``bipform.RunStatus``  the run's state when it changes: starting,
                                                running, converged, then ok | error |
                                                interrupted (for a state-transition panel)
=======================  =====================  ===============================================

The schemas of the ``foxglove.*`` channels are Foxglove's published JSON Schemas (the files
under ``schemas/``, exported from ``@foxglove/schemas`` by ``tests/node/export_schemas.mjs``);
every field the schema requires is written. All geometry is in one frame, ``formation``
(the output plane), so no ``foxglove.FrameTransform`` is needed. A vehicle's output y_i is
drawn at (y_1, y_2, y_3) with missing coordinates 0 (p = 1 draws on the x axis).

The three channels carry the channel metadata ``bipform.view = "true"``: they are derived
from the step records, and :func:`~bipform.orchestrator.log.mcaplog.read_log` does not
decode them as signals. The scene's JSON text comes from a template made once per run
(only the points change from step to step), so its cost per step is a few string joins.
"""

from __future__ import annotations

import json
import math
import re
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources
from itertools import chain
from operator import itemgetter
from typing import Any

import numpy as np

from ...agents.control.design import Design
from ...agents.control.model import Scenario
from ..observers import RunInfo, RunResult, StepRecord

__all__ = [
    "SCENE_TOPIC",
    "EVENTS_TOPIC",
    "STATUS_TOPIC",
    "ERRORS_TOPIC",
    "errors_schema",
    "errors_payload",
    "VIEW_TOPICS",
    "VIEW_METADATA",
    "FRAME_ID",
    "DEFAULT_TRAIL",
    "CONVERGED_BELOW",
    "SceneGeometry",
    "FormationScene",
    "RunEvents",
    "foxglove_schema",
    "status_schema",
    "log_payload",
    "status_payload",
]

SCENE_TOPIC = "/formation/scene"
EVENTS_TOPIC = "/formation/events"
STATUS_TOPIC = "/formation/status"
ERRORS_TOPIC = "/formation/errors"
VIEW_TOPICS = (SCENE_TOPIC, ERRORS_TOPIC, EVENTS_TOPIC, STATUS_TOPIC)
#: channel metadata of the view channels (read_log skips their messages)
VIEW_METADATA = {"bipform.view": "true"}
FRAME_ID = "formation"
DEFAULT_TRAIL = 30
#: max_i |e_i(k)|_inf below which the run is "converged" (the master's threshold)
CONVERGED_BELOW = 1e-6

# foxglove.Log levels
INFO, WARNING, ERROR = 2, 3, 4

GROUP_COLORS = {1: (0.12, 0.47, 0.71, 1.0), -1: (1.0, 0.5, 0.05, 1.0)}
LINK_COLORS = {1: (0.17, 0.63, 0.17, 0.8), -1: (0.84, 0.15, 0.16, 0.8)}
LEADER_COLOR = (0.1, 0.1, 0.1, 1.0)
MIRROR_COLOR = (0.55, 0.55, 0.55, 1.0)


@cache
def foxglove_schema(name: str) -> bytes:
    """The JSON Schema of Foxglove's well-known type ``name`` (e.g. ``"foxglove.Log"``)."""
    return resources.files(__package__).joinpath(f"schemas/{name}.json").read_bytes()


def _step_schema(title: str, description: str, fields: dict[str, Any]) -> dict[str, Any]:
    """A JSON Schema (draft 2020-12) of a message ``{"k", "t", **fields}``, all required."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": {
            "k": {"type": "integer", "minimum": 0, "description": "step k"},
            "t": {"type": "number", "description": "k * Ts in seconds"},
            **fields,
        },
        "required": ["k", "t", *fields],
    }


def status_schema() -> dict[str, Any]:
    """The JSON Schema of ``bipform.RunStatus`` (messages of ``/formation/status``)."""
    return _step_schema(
        "bipform.RunStatus",
        "the run's state from step k on (written when it changes)",
        {
            "status": {
                "enum": ["starting", "running", "converged", "ok", "error", "interrupted"],
                "description": "run state",
            },
            "max_error": {
                "type": ["number", "null"],
                "description": "max_i |e_i(k)|_inf at that step (null before step 0)",
            },
            "detail": {"type": "string"},
        },
    )


def errors_schema() -> dict[str, Any]:
    """The JSON Schema of ``bipform.ErrorNorms`` (messages of ``/formation/errors``)."""
    norms = {"type": "array", "items": {"type": ["number", "null"]}}
    return _step_schema(
        "bipform.ErrorNorms",
        "the error norms of step k, follower i at index i-1 (null: not finite)",
        {
            "e": {**norms, "description": "|e_i(k)|_2, formation error (9)"},
            "observer": {**norms, "description": "|eta_i(k) - d_i r(k)|_2, observer error"},
        },
    )


def _norm_texts(rows: Sequence[Any]) -> str:
    """The 2-norms of the rows as JSON numbers, comma-separated (null if not finite)."""
    try:
        m = np.asarray(rows, dtype=float)
        norms = np.sqrt(np.einsum("ij,ij->i", m, m)).tolist() if m.ndim == 2 else None
    except ValueError:  # rows of different lengths
        norms = None
    if norms is None:
        norms = [math.hypot(*np.asarray(v, dtype=float).reshape(-1).tolist()) for v in rows]
    return ",".join(repr(n) if math.isfinite(n) else "null" for n in norms)


def errors_payload(
    k: int, t: float, e: Sequence[Any], eta: Sequence[Any], r: np.ndarray, d: np.ndarray
) -> bytes:
    """A ``bipform.ErrorNorms`` message: |e_i|_2 and |eta_i - d_i r|_2 for every follower."""
    rr = np.asarray(r, dtype=float).reshape(-1)
    try:
        obs: Any = np.asarray(eta, dtype=float) - np.outer(d, rr)
    except ValueError:  # an eta of another size: compared as given
        obs = [np.asarray(v, dtype=float).reshape(-1) - di * rr for v, di in zip(eta, d)]
    return f'{{"k":{k},"t":{t!r},"e":[{_norm_texts(e)}],"observer":[{_norm_texts(obs)}]}}'.encode()


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def log_payload(t_ns: int, level: int, message: str, *, name: str = "bipform") -> bytes:
    """A ``foxglove.Log`` message (JSON) at time ``t_ns``."""
    msg = {
        "timestamp": _stamp(t_ns),
        "level": level,
        "message": message,
        "name": name,
        "file": "",
        "line": 0,
    }
    return json.dumps(msg, separators=(",", ":")).encode()


def status_payload(
    k: int, t: float, status: str, max_error: float | None, detail: str = ""
) -> bytes:
    """A ``bipform.RunStatus`` message (JSON); a non-finite max_error is written as null."""
    me = None if max_error is None or not math.isfinite(max_error) else float(max_error)
    msg = {"k": k, "t": t, "status": status, "max_error": me, "detail": detail}
    return json.dumps(msg, separators=(",", ":")).encode()


# ------------------------------------------------------------------------------ geometry


@dataclass(frozen=True)
class SceneGeometry:
    """What the scene draws that does not change during a run.

    Attributes
    ----------
    names : (N,) follower names.
    d : (N,) gauge d_i in {+1, -1} (the group of follower i).
    delta : (N, p) output offsets delta_i of eq. (9).
    links : the signed links ``(j, i, a_ij)`` of the augmented digraph (j = 0: the leader).
    size : marker size in output units (from the spread of the offsets).
    """

    names: tuple[str, ...]
    d: np.ndarray
    delta: np.ndarray
    links: tuple[tuple[int, int, float], ...]
    size: float

    def __post_init__(self) -> None:
        N = len(self.names)
        if self.d.shape != (N,) or self.delta.ndim != 2 or self.delta.shape[0] != N:
            raise ValueError(
                f"scene geometry: expected d of shape ({N},) and delta ({N}, p), "
                f"got {self.d.shape} and {self.delta.shape}"
            )
        for j, i, _ in self.links:
            if not (0 <= j <= N and 1 <= i <= N):
                raise ValueError(f"scene geometry: link {j} -> {i} outside nodes 0..{N}")

    @property
    def N(self) -> int:
        return len(self.names)

    @classmethod
    def of(cls, scenario: Scenario, design: Design) -> SceneGeometry:
        """The geometry of a scenario with its designed graph (d_i from the gauge)."""
        d = np.asarray(design.graph.d, dtype=float)
        delta = np.array([np.asarray(f.delta, dtype=float).reshape(-1) for f in scenario.followers])
        links = tuple((int(lk.src), int(lk.dst), float(lk.weight)) for lk in scenario.links)
        spread = float(np.ptp(delta, axis=0).max()) if delta.size else 0.0
        return cls(
            names=tuple(f.name for f in scenario.followers),
            d=d,
            delta=delta,
            links=links,
            size=max(0.05, 0.06 * max(spread, 1.0)),
        )

    def groups(self) -> list[tuple[int, list[int]]]:
        """[(sign, followers in polygon order)] for each non-empty group (+1 first): the
        members ordered by the angle of delta_i around the group's mean offset."""
        out = []
        for sign in (1, -1):
            members = [i for i in range(1, self.N + 1) if self.d[i - 1] == sign]
            if not members:
                continue
            pts = np.array([_plane(self.delta[i - 1]) for i in members])[:, :2]
            c = pts.mean(axis=0)
            ang = np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0])
            out.append((sign, [members[j] for j in np.argsort(ang, kind="stable")]))
        return out


def _plane(v: Any) -> tuple[float, float, float]:
    """An output vector as a point of the scene: (v1, v2, v3), missing coordinates 0."""
    a = v.tolist() if type(v) is np.ndarray and v.ndim == 1 else np.ravel(v).tolist()
    n = len(a)
    if n >= 3:
        return (float(a[0]), float(a[1]), float(a[2]))
    if n == 2:
        return (float(a[0]), float(a[1]), 0.0)
    return (float(a[0]), 0.0, 0.0) if n else (0.0, 0.0, 0.0)


def _color(rgba: Sequence[float]) -> dict[str, float]:
    r, g, b, a = rgba
    return {"r": r, "g": g, "b": b, "a": a}


_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_ORIGIN = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": _IDENTITY}
_MARK = re.compile(r'"@@(\w+)@@"')
_POINT = '{"x":%r,"y":%r,"z":%r}'  # repr: what json.dumps writes for a float


def _slot(name: str) -> str:
    return f"@@{name}@@"


def _entity(eid: str, meta: Mapping[str, str], **prims: list[Any]) -> dict[str, Any]:
    ent: dict[str, Any] = {
        "timestamp": _slot("TS"),
        "frame_id": FRAME_ID,
        "id": eid,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [{"key": k, "value": v} for k, v in meta.items()],
    }
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts"):
        ent[kind] = prims.get(kind, [])
    ent["models"] = []
    return ent


def _line(kind: int, points: Any, rgba: Sequence[float], thickness: float) -> dict[str, Any]:
    return {
        "type": kind,  # 0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST
        "pose": _ORIGIN,
        "thickness": thickness,
        "scale_invariant": False,
        "points": points,
        "color": _color(rgba),
        "colors": [],
        "indices": [],
    }


def _marker(point: str, size: float, rgba: Sequence[float]) -> dict[str, Any]:
    return {
        "pose": {"position": point, "orientation": _IDENTITY},
        "size": {"x": size, "y": size, "z": size},
        "color": _color(rgba),
    }


def _label(point: str, text: str, size: float) -> dict[str, Any]:
    return {
        "pose": {"position": point, "orientation": _IDENTITY},
        "billboard": True,
        "font_size": 14.0,
        "scale_invariant": True,
        "color": _color((0.0, 0.0, 0.0, 1.0)),
        "text": text,
    }


# --------------------------------------------------------------------------------- scene


class FormationScene:
    """The ``foxglove.SceneUpdate`` of each step (JSON bytes), from y_r(k) and y_i(k).

    Call :meth:`update` with every step's outputs (it extends the trails), then
    :meth:`payload` for the scene of the last update. The JSON text is a template made at
    construction with a slot per point (``{"x":..,"y":..,"z":..}``, each float's repr, as
    json.dumps writes it), per trail and for the timestamp: an update formats N + 2 + N
    points, a payload joins
    the trails' kept texts (so a live view that sends only some steps pays little for the
    others).

    Parameters
    ----------
    geometry : the run's :class:`SceneGeometry`.
    trail : outputs kept per vehicle trail (the last ``trail`` updates; >= 1).
    """

    def __init__(self, geometry: SceneGeometry, *, trail: int = DEFAULT_TRAIL) -> None:
        if trail < 1:
            raise ValueError(f"scene trail: expected at least 1 step, got {trail}")
        self.geometry = g = geometry
        self.trail = int(trail)
        # per vehicle: the trail's point texts, and the outputs not yet formatted
        self._trails: list[deque[str]] = [deque(maxlen=self.trail) for _ in range(g.N)]
        self._fresh: list[deque[tuple[float, float, float]]] = [
            deque(maxlen=self.trail) for _ in range(g.N)
        ]
        self._r = (0.0, 0.0, 0.0)
        self._k = -1
        self._t_ns = 0
        s = g.size
        ents = [
            _entity(
                "leader",
                {"node": "0", "output": "+y_r"},
                cubes=[_marker(_slot("R"), 1.4 * s, LEADER_COLOR)],
                texts=[_label(_slot("R"), "leader +y_r", s)],
            ),
            _entity(
                "leader/mirror",
                {"node": "0", "output": "-y_r"},
                cubes=[_marker(_slot("M"), 1.4 * s, MIRROR_COLOR)],
                texts=[_label(_slot("M"), "-y_r", s)],
            ),
        ]
        for sign, members in g.groups():
            rgba = GROUP_COLORS[sign][:3] + (0.6,)
            pts = [_slot(f"G{i}") for i in members]
            ents.append(
                _entity(
                    f"formation/{'+' if sign > 0 else '-'}",
                    {"group": f"{sign:+d}", "members": ",".join(map(str, members))},
                    lines=[_line(1, pts, rgba, 0.3 * s)],
                    spheres=[_marker(p, 0.5 * s, rgba) for p in pts],
                )
            )
        lines = []
        for sign in (1, -1):
            seg = []
            for j, i, w in g.links:
                if (w > 0) == (sign > 0) and w != 0:
                    seg += [_slot("R" if j == 0 else f"P{j}"), _slot(f"P{i}")]
            if seg:
                lines.append(_line(2, seg, LINK_COLORS[sign], (0.25 if sign > 0 else 0.15) * s))
        ents.append(_entity("links", {"positive": "green", "negative": "red"}, lines=lines))
        for i in range(1, g.N + 1):
            sign = 1 if g.d[i - 1] > 0 else -1
            ents.append(
                _entity(
                    f"vehicle/{i}",
                    {"name": g.names[i - 1], "group": f"{sign:+d}", "agent": str(i)},
                    spheres=[_marker(_slot(f"P{i}"), s, GROUP_COLORS[sign])],
                    lines=[_line(0, _slot(f"T{i}"), GROUP_COLORS[sign][:3] + (0.5,), 0.2 * s)],
                    texts=[_label(_slot(f"P{i}"), g.names[i - 1], s)],
                )
            )
        text = json.dumps({"deletions": [], "entities": ents}, separators=(",", ":"))
        parts = _MARK.split(text)
        # one % fills every slot: the pieces (with % escaped) around a %s per slot
        self._template = "%s".join(piece.replace("%", "%%") for piece in parts[0::2])
        self._fill = itemgetter(*parts[1::2])
        self._delta = [_plane(v) for v in g.delta]
        self._sign = [float(v) for v in g.d]

    @property
    def k(self) -> int:
        """The step of the last :meth:`update` (-1 before the first)."""
        return self._k

    def update(self, k: int, t_ns: int, y_r: np.ndarray, y: Sequence[np.ndarray]) -> bool:
        """Take step k's leader output y_r(k) and follower outputs y_i(k).

        Returns False (and changes nothing) when a coordinate is not finite: JSON and the
        schema have no NaN, so that step has no scene.
        """
        g = self.geometry
        r = _plane(y_r)
        ps = [_plane(v) for v in y]
        if len(ps) != g.N:
            raise ValueError(f"scene step {k}: expected {g.N} follower outputs, got {len(ps)}")
        if not all(map(math.isfinite, chain(r, chain.from_iterable(ps)))):
            return False
        for fresh, p in zip(self._fresh, ps):
            fresh.append(p)
        self._r, self._k, self._t_ns = r, k, t_ns
        return True

    def payload(self) -> bytes:
        """The JSON of the scene at the last update (raises before the first)."""
        if self._k < 0:
            raise ValueError("scene: payload() before the first update()")
        r = self._r
        pts = {"R": _POINT % r, "M": _POINT % (-r[0], -r[1], -r[2])}
        sec, nsec = divmod(self._t_ns, 1_000_000_000)
        pts["TS"] = f'{{"sec":{sec},"nsec":{nsec}}}'
        for i, (trail, fresh, dl, sign) in enumerate(
            zip(self._trails, self._fresh, self._delta, self._sign), start=1
        ):
            trail.extend(map(_POINT.__mod__, fresh))
            fresh.clear()
            pts[f"P{i}"] = trail[-1]
            pts[f"T{i}"] = "[" + ",".join(trail) + "]"
            pts[f"G{i}"] = _POINT % (sign * r[0] + dl[0], sign * r[1] + dl[1], sign * r[2] + dl[2])
        return (self._template % self._fill(pts)).encode()


# -------------------------------------------------------------------------------- events


class RunEvents:
    """The run's events and status transitions, as payloads with their step.

    Feed :meth:`started`, :meth:`step` for every step and :meth:`finished`; each returns
    the new ``(topic, payload)`` messages (``foxglove.Log`` on ``/formation/events``,
    ``bipform.RunStatus`` on ``/formation/status``). ``step`` is cheap while nothing changes.
    """

    def __init__(self, info: RunInfo) -> None:
        self.info = info
        self.status = "starting"
        self.max_error: float | None = None
        self._last_k = -1
        self._warned_nonfinite = False

    def _t(self, k: int) -> tuple[int, float]:
        return self.info.time_ns(max(k, 0)), max(k, 0) * self.info.Ts

    def started(self) -> list[tuple[str, bytes]]:
        info = self.info
        sc = info.scenario
        law = "(16)" if info.law != "output" else "(50)"
        msg = (
            f"run {info.run_id}: scenario {sc.name}, {sc.N} followers, law {law}, "
            f"{info.steps} steps of Ts = {info.Ts!r} s over {info.transport}"
            + (" (certificate forced)" if info.forced else "")
        )
        t_ns, t = self._t(0)
        return [
            (EVENTS_TOPIC, log_payload(t_ns, INFO, msg)),
            (STATUS_TOPIC, status_payload(0, t, "starting", None, msg)),
        ]

    def step(self, k: int, max_error: float, *, drawn: bool = True) -> list[tuple[str, bytes]]:
        """Step k is complete with max_i |e_i(k)|_inf = ``max_error``."""
        self._last_k = k
        self.max_error = max_error
        out: list[tuple[str, bytes]] = []
        t_ns, t = self._t(k)
        if self.status == "starting":
            self.status = "running"
            out.append((STATUS_TOPIC, status_payload(k, t, "running", max_error)))
        if not drawn and not self._warned_nonfinite:
            self._warned_nonfinite = True
            msg = f"step {k}: an output is not finite; the scene skips such steps"
            out.append((EVENTS_TOPIC, log_payload(t_ns, WARNING, msg)))
        if self.status == "running" and max_error < CONVERGED_BELOW:
            self.status = "converged"
            msg = f"step {k}: max_i |e_i| = {max_error:.3e} < {CONVERGED_BELOW:g}: converged"
            out.append((EVENTS_TOPIC, log_payload(t_ns, INFO, msg)))
            out.append((STATUS_TOPIC, status_payload(k, t, "converged", max_error, msg)))
        elif self.status == "converged" and not max_error < CONVERGED_BELOW:
            self.status = "running"
            msg = f"step {k}: max_i |e_i| = {max_error:.3e} rose above {CONVERGED_BELOW:g}"
            out.append((EVENTS_TOPIC, log_payload(t_ns, WARNING, msg)))
            out.append((STATUS_TOPIC, status_payload(k, t, "running", max_error, msg)))
        return out

    def finished(self, result: RunResult) -> list[tuple[str, bytes]]:
        """The end of the run: joins, rejected messages, faults, the verdict."""
        k = max(self._last_k, 0)
        t_ns, t = self._t(k)
        out: list[tuple[str, bytes]] = []
        stats = result.stats if isinstance(result.stats, Mapping) else {}
        procs = stats.get("processes") or {}
        if isinstance(procs, Mapping):
            for name, p in sorted(procs.items(), key=lambda kv: str(kv[0])):
                if isinstance(p, Mapping):
                    where = ", ".join(f"{key} {p[key]}" for key in ("host", "pid") if key in p)
                    out.append((EVENTS_TOPIC, log_payload(t_ns, INFO, f"joined: {name} ({where})")))
        plants = stats.get("plants") or {}
        if isinstance(plants, Mapping):
            for name, p in sorted(plants.items(), key=lambda kv: str(kv[0])):
                if isinstance(p, Mapping):
                    msg = f"plant {name} served by host {p.get('host')} pid {p.get('pid')}"
                    out.append((EVENTS_TOPIC, log_payload(t_ns, INFO, msg)))
        rejected = stats.get("rejected") or {}
        if isinstance(rejected, Mapping) and rejected:
            text = ", ".join(f"{why} {n}" for why, n in sorted(rejected.items()))
            out.append((EVENTS_TOPIC, log_payload(t_ns, WARNING, f"rejected messages: {text}")))
        if result.error:
            out.append((EVENTS_TOPIC, log_payload(t_ns, ERROR, f"fault: {result.error}")))
        verdict = (
            f"run {result.status}: {result.completed} steps"
            + (
                f", final max_i |e_i| = {result.max_error_final:.3e}"
                if result.max_error_final is not None
                else ""
            )
            + (
                ""
                if result.converged is None
                else (", formation converged" if result.converged else ", NOT converged")
            )
        )
        level = INFO if result.status == "ok" and result.converged is not False else ERROR
        out.append((EVENTS_TOPIC, log_payload(t_ns, level, verdict)))
        status = result.status if result.status in ("ok", "error", "interrupted") else "error"
        self.status = status
        out.append((STATUS_TOPIC, status_payload(k, t, status, self.max_error, verdict)))
        return out


def max_abs_error(e: Sequence[np.ndarray]) -> float:
    """max_i |e_i|_inf of a step (NaN if any entry is NaN; 0 for no entries)."""
    try:
        flat = np.concatenate([np.asarray(v, dtype=float).reshape(-1) for v in e])
    except ValueError:  # no vectors
        return 0.0
    if not flat.size:
        return 0.0
    return float(np.max(np.abs(flat)))  # NaN propagates


# ------------------------------------------------------------------------------ the log


class LogView:
    """The view channels of a log: registered on the logger's writer, written per step.

    :class:`~bipform.orchestrator.log.mcaplog.McapLogger` makes one at ``start`` (after its
    own channels), calls :meth:`step` after each step's signal messages and :meth:`finish`
    before its summary. Messages are added with the step's log time, so the file stays in
    log-time order; the scene's sequence is k, the events' and status' count their messages.
    """

    def __init__(
        self, writer: Any, info: RunInfo, *, trail: int = DEFAULT_TRAIL, scene_every: int = 1
    ) -> None:
        if scene_every < 1:
            raise ValueError(f"scene_every: expected at least 1 step, got {scene_every}")
        self.writer = w = writer
        self.info = info
        #: a scene every ``scene_every``-th step (k % scene_every == 0) and the last step's
        self.scene_every = int(scene_every)
        self._unwritten: tuple[int, int] | None = None  # the last drawn step without scene
        self.scene = FormationScene(SceneGeometry.of(info.scenario, info.design), trail=trail)
        self.events = RunEvents(info)
        scene_sid = w.register_schema(
            "foxglove.SceneUpdate", "jsonschema", foxglove_schema("foxglove.SceneUpdate")
        )
        log_sid = w.register_schema("foxglove.Log", "jsonschema", foxglove_schema("foxglove.Log"))
        errors_sid = w.register_schema(
            "bipform.ErrorNorms",
            "jsonschema",
            json.dumps(errors_schema(), separators=(",", ":")).encode(),
        )
        status_sid = w.register_schema(
            "bipform.RunStatus",
            "jsonschema",
            json.dumps(status_schema(), separators=(",", ":")).encode(),
        )
        self._ids = {
            SCENE_TOPIC: w.register_channel(SCENE_TOPIC, "json", scene_sid, dict(VIEW_METADATA)),
            ERRORS_TOPIC: w.register_channel(ERRORS_TOPIC, "json", errors_sid, dict(VIEW_METADATA)),
            EVENTS_TOPIC: w.register_channel(EVENTS_TOPIC, "json", log_sid, dict(VIEW_METADATA)),
            STATUS_TOPIC: w.register_channel(STATUS_TOPIC, "json", status_sid, dict(VIEW_METADATA)),
        }
        self._seq = {EVENTS_TOPIC: 0, STATUS_TOPIC: 0}
        self._d = np.asarray(info.design.graph.d, dtype=float)
        self._last_t_ns = 0
        # the start's messages go with step 0 (the first chunk still ends at a step)
        self._starting: list[tuple[str, bytes]] | None = self.events.started()

    def _add(self, t_ns: int, messages: list[tuple[str, bytes]]) -> int:
        n = 0
        for topic, payload in messages:
            seq = self._seq[topic]
            self._seq[topic] = seq + 1
            self.writer.add_messages([self._ids[topic]], [payload], t_ns, t_ns, seq)
            n += len(payload)
        return n

    def step(self, k: int, t_ns: int, y_r: np.ndarray, rec: StepRecord) -> int:
        """Write step k's scene, error norms (and any event); returns the payload bytes."""
        self._last_t_ns = t_ns
        n = 0
        if self._starting is not None:
            n += self._add(0, self._starting)
            self._starting = None
        drawn = self.scene.update(k, t_ns, y_r, rec.y)
        norms = errors_payload(k, k * self.info.Ts, rec.e, rec.eta, rec.r, self._d)
        ids, payloads = [self._ids[ERRORS_TOPIC]], [norms]
        if drawn:
            if k % self.scene_every == 0 or k == self.info.steps - 1:
                ids.append(self._ids[SCENE_TOPIC])
                payloads.append(self.scene.payload())
                self._unwritten = None
            else:
                self._unwritten = (k, t_ns)
        self.writer.add_messages(ids, payloads, t_ns, t_ns, k)
        n += sum(map(len, payloads))
        news = self.events.step(k, max_abs_error(rec.e), drawn=drawn)
        return n + (self._add(t_ns, news) if news else 0)

    def finish(self, result: RunResult) -> None:
        """The last drawn step's scene if it has none yet (a run that ended early), then
        the run's closing events and status, at the last step's time."""
        if self._starting is not None:
            self._add(0, self._starting)
            self._starting = None
        if self._unwritten is not None:
            k, t_ns = self._unwritten
            self._unwritten = None
            self.writer.add_messages(
                [self._ids[SCENE_TOPIC]], [self.scene.payload()], t_ns, t_ns, k
            )
        self._add(self._last_t_ns, self.events.finished(result))
