"""Scenario files (``specs/*.toml``) -> frozen :class:`~bipform.agents.control.model.Scenario`.

Every error names the file and the field path and says what was expected and what was found:
``specs/x.toml: followers[3].B: expected 4x2, got 4x3``.

A matrix field is a nested list (rows), a scalar 0 (a zero matrix of the right shape), or the
paper's per-axis notation ``{ per_axis = [[1, 1], [0, 1]], axes = 2 }`` meaning
``kron(per_axis, I_axes)`` (state ``[px, py, vx, vy]`` for a 2-D double integrator).
See README.md "Scenario files" and ``specs/scenario.schema.json``.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Collection, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..agents.control.graph import GraphError, analyse, links_from_laplacian
from ..agents.control.model import (
    DesignSettings,
    FmuRef,
    Follower,
    GainSetting,
    Leader,
    Link,
    ObserverSetting,
    RunSettings,
    Scenario,
    frozen_array,
)
from ..errors import BipformError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "SpecError",
    "load_scenario",
    "loads_scenario",
    "scenario_to_toml",
    "FORMAT_VERSION",
    "HostPlacement",
    "Placement",
    "placement_of",
    "LinkPolicy",
    "link_policy_of",
    "ON_TIMEOUT",
]

FORMAT_VERSION = 1
_HOST_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
MAX_AXES = 16
MAX_ENTRIES = 1_000_000  # per matrix: a scenario file is not a data set

_TOP = {"format", "name", "description", "run", "leader", "followers", "graph", "design", "hosts"}
_HOST = {"name", "agents", "plants"}
_RUN = {"steps", "Ts", "law"}
_LEADER = {"S", "C", "r0"}
_FOLLOWER = {
    "name",
    "A",
    "B",
    "C",
    "D",
    "x0",
    "delta",
    "K1",
    "K2",
    "K3",
    "Gamma",
    "gamma",
    "mu",
    "xhat0",
    "eta0",
    "fmu",
    "plant",
}
_GRAPH = {"links", "laplacian", "pinned", "pin_signs", "on_timeout", "link_timeout", "link_policy"}
_LINK_POLICY = {"from", "to", "on_timeout", "timeout"}
ON_TIMEOUT = ("abort", "hold-last")
_DESIGN = {"K1", "observer", "Gamma", "gamma", "mu"}
_GAIN = {"method", "Q", "R", "poles"}
_OBSERVER = {"H", "F", "F_method", "Q", "R"}
_FMU = {
    "path",
    "inputs",
    "outputs",
    "states",
    "parameters",
    "model",
    "order",
    "u_op",
    "max_fit_error",
    "identify_steps",
    "y_op",
    "components",
    "connections",
}
#: ``plant = { ssp = ... }``: the fmu table's mapping and model keys, the archive for the FMUs
_PLANT = (_FMU - {"path", "components", "connections"}) | {"ssp"}
_COMPONENT = {"name", "path", "parameters"}
_CONNECTION = {"from", "to", "factor", "offset"}


class SpecError(BipformError, ValueError):
    """A scenario file is invalid; the message names the file and the field path."""

    def __init__(self, source: str, path: str, message: str) -> None:
        self.source = source
        self.path = path
        self.detail = message
        where = f"{source}: {path}: " if path else f"{source}: "
        super().__init__(where + message)


class _Ctx:
    def __init__(self, source: str, base: Path | None = None) -> None:
        self.source = source
        self.base = base

    def fail(self, path: str, msg: str) -> SpecError:
        return SpecError(self.source, path, msg)

    def table(
        self, obj: Any, path: str, allowed: set[str], required: Collection[str] = ()
    ) -> Mapping:
        if not isinstance(obj, Mapping):
            raise self.fail(path, f"expected a table, got {_kind(obj)}")
        for key in obj:
            if key not in allowed:
                raise self.fail(
                    _join(path, key), f"unknown field (allowed: {', '.join(sorted(allowed))})"
                )
        for key in sorted(required):
            if key not in obj:
                raise self.fail(_join(path, key), "missing required field")
        return obj

    def number(
        self, obj: Any, path: str, *, positive: bool = False, integer: bool = False
    ) -> float:
        if isinstance(obj, bool) or not isinstance(obj, (int, float)):
            raise self.fail(path, f"expected a number, got {_kind(obj)}")
        if integer and not float(obj).is_integer():
            raise self.fail(path, f"expected an integer, got {obj!r}")
        if not np.isfinite(obj):
            raise self.fail(path, f"expected a finite number, got {obj!r}")
        if positive and obj <= 0:
            raise self.fail(path, f"expected a positive number, got {obj!r}")
        return obj

    def matrix(self, obj: Any, path: str, shape: tuple[int | None, int | None]) -> np.ndarray:
        """A matrix of ``shape`` (None = any) from rows / scalar 0 / per-axis form."""
        if isinstance(obj, Mapping):
            self.table(obj, path, {"per_axis", "axes"}, {"per_axis", "axes"})
            axes = int(self.number(obj["axes"], _join(path, "axes"), positive=True, integer=True))
            if axes > MAX_AXES:
                raise self.fail(
                    _join(path, "axes"), f"expected at most {MAX_AXES} axes, got {axes}"
                )
            base = self.matrix(obj["per_axis"], _join(path, "per_axis"), (None, None))
            if base.size * axes * axes > MAX_ENTRIES:
                raise self.fail(
                    path, f"expected at most {MAX_ENTRIES} entries, got {base.size * axes * axes}"
                )
            M = np.kron(base, np.eye(axes))
        elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
            if obj != 0 or None in shape:
                raise self.fail(
                    path, f"expected a matrix (rows), got the scalar {obj!r} (only 0 is a matrix)"
                )
            M = np.zeros((shape[0], shape[1]))  # type: ignore[arg-type]
        elif isinstance(obj, list):
            if not obj:
                if None in shape or 0 in shape:
                    M = np.zeros((shape[0] or 0, shape[1] or 0))
                else:
                    raise self.fail(path, f"expected {_shape(shape)}, got an empty list")
            elif all(isinstance(r, list) for r in obj):
                widths = {len(r) for r in obj}
                if len(widths) != 1:
                    raise self.fail(path, f"rows have different lengths {sorted(widths)}")
                for a, row in enumerate(obj):
                    for b, v in enumerate(row):
                        self.number(v, f"{path}[{a}][{b}]")
                M = np.array(obj, dtype=float)
            elif all(not isinstance(r, list) for r in obj):
                for b, v in enumerate(obj):
                    self.number(v, f"{path}[{b}]")
                # a flat list is one row (e.g. C = [1, 0]) unless a column is expected
                M = np.array(obj, dtype=float).reshape(1, -1)
                if shape[1] == 1 and shape[0] != 1:
                    M = M.T
            else:
                raise self.fail(path, "mixes numbers and rows")
        else:
            raise self.fail(path, f"expected a matrix (list of rows), got {_kind(obj)}")
        for want, got in zip(shape, M.shape):
            if want is not None and want != got:
                raise self.fail(path, f"expected {_shape(shape)}, got {M.shape[0]}x{M.shape[1]}")
        return frozen_array(M)

    def vector(self, obj: Any, path: str, size: int | None) -> np.ndarray:
        if (
            isinstance(obj, (int, float))
            and not isinstance(obj, bool)
            and obj == 0
            and size is not None
        ):
            return frozen_array(np.zeros(size))
        if not isinstance(obj, list) or any(isinstance(v, list) for v in obj):
            raise self.fail(
                path,
                f"expected a vector of {size if size is not None else 'n'} numbers, "
                f"got {_kind(obj)}",
            )
        for b, v in enumerate(obj):
            self.number(v, f"{path}[{b}]")
        if size is not None and len(obj) != size:
            raise self.fail(path, f"expected {size} entries, got {len(obj)}")
        return frozen_array(obj)


def _kind(obj: Any) -> str:
    if isinstance(obj, bool):
        return f"the boolean {obj!r}"
    if isinstance(obj, (int, float)):
        return f"the number {obj!r}"
    if isinstance(obj, str):
        return f"the string {obj!r}"
    if isinstance(obj, list):
        return f"a list of {len(obj)}"
    if isinstance(obj, Mapping):
        return "a table"
    return type(obj).__name__


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _shape(shape: tuple[int | None, int | None]) -> str:
    return "x".join("?" if s is None else str(s) for s in shape)


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SpecError(str(path), "", f"cannot read: {exc.strerror or exc}") from None
    return loads_scenario(text, source=str(path), base=path.resolve().parent)


def loads_scenario(text: str, source: str = "<string>", base: Path | None = None) -> Scenario:
    """Parse and validate scenario TOML text (``source`` names it in errors; relative FMU
    paths are taken from ``base``, default the current folder)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(source, "", f"not valid TOML: {exc}") from None
    return replace(_build(data, _Ctx(source, base)), source=source, text=text)


def _build(data: Mapping, cx: _Ctx) -> Scenario:
    cx.table(data, "", _TOP, {"leader", "followers", "graph"})
    fmt = data.get("format", FORMAT_VERSION)
    if fmt != FORMAT_VERSION:
        raise cx.fail(
            "format",
            f"expected {FORMAT_VERSION}, got {fmt!r} (this bipform reads format {FORMAT_VERSION})",
        )
    name = data.get("name", "scenario")
    if not isinstance(name, str) or not name:
        raise cx.fail("name", f"expected a non-empty string, got {_kind(name)}")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise cx.fail("description", f"expected a string, got {_kind(desc)}")

    run_t = cx.table(data.get("run", {}), "run", _RUN)
    steps = int(cx.number(run_t.get("steps", 200), "run.steps", positive=True, integer=True))
    Ts = float(cx.number(run_t.get("Ts", 0.1), "run.Ts", positive=True))
    law = run_t.get("law", "state")
    if law not in ("state", "output"):
        raise cx.fail("run.law", f'expected "state" (law 16) or "output" (law 50), got {law!r}')
    run = RunSettings(steps=steps, Ts=Ts, law=law)

    lt = cx.table(data["leader"], "leader", _LEADER, {"S", "C", "r0"})
    S = cx.matrix(lt["S"], "leader.S", (None, None))
    if S.shape[0] != S.shape[1] or S.shape[0] == 0:
        raise cx.fail("leader.S", f"expected a square matrix, got {S.shape[0]}x{S.shape[1]}")
    h = S.shape[0]
    Cr = cx.matrix(lt["C"], "leader.C", (None, h))
    p = Cr.shape[0]
    r0 = cx.vector(lt["r0"], "leader.r0", h)
    leader = Leader(S=S, C=Cr, r0=r0)

    flist = data["followers"]
    if not isinstance(flist, list) or not flist:
        raise cx.fail("followers", f"expected at least one [[followers]] table, got {_kind(flist)}")
    followers = []
    names: set[str] = set()
    for idx, ft in enumerate(flist):
        followers.append(_follower(cx, ft, f"followers[{idx}]", idx, h, p, names))
    N = len(followers)

    links = _graph(cx, data["graph"], N)
    _link_policy(cx, data["graph"], links)
    design = _design(cx, data.get("design", {}), h, p)
    _placement(cx, data.get("hosts", []), [f.name for f in followers])
    sc = Scenario(
        name=name,
        leader=leader,
        followers=tuple(followers),
        links=links,
        design=design,
        run=run,
        description=desc,
    )
    return sc


@dataclass(frozen=True)
class HostPlacement:
    """One ``[[hosts]]`` entry: what runs on another machine.

    ``agents``: controllers started there with ``bipform agent``; ``plants``: participant
    names (followers, or ``"leader"``) whose FMUs are served there by ``bipform plant-host``.
    """

    name: str
    agents: tuple[int, ...] = ()
    plants: tuple[str, ...] = ()


@dataclass(frozen=True)
class Placement:
    """Where each participant runs; participants not named run on the orchestrator's host."""

    hosts: tuple[HostPlacement, ...] = ()

    @property
    def agent_hosts(self) -> dict[int, str]:
        return {i: h.name for h in self.hosts for i in h.agents}

    @property
    def plant_hosts(self) -> dict[str, str]:
        return {n: h.name for h in self.hosts for n in h.plants}


def placement_of(sc: Scenario) -> Placement:
    """The ``[[hosts]]`` placement of a loaded scenario (empty when it has none)."""
    if not sc.text:
        return Placement()
    data = tomllib.loads(sc.text)
    return _placement(
        _Ctx(sc.source or "<string>"), data.get("hosts", []), [f.name for f in sc.followers]
    )


#: (from j, to i) -> (on_timeout, timeout s) of every agent link j -> i with a link timeout
LinkPolicy = dict[tuple[int, int], tuple[str, float]]


def link_policy_of(sc: Scenario) -> LinkPolicy:
    """The agent-side link policies of a loaded scenario (``graph.on_timeout``,
    ``graph.link_timeout``, ``[[graph.link_policy]]``): every link j -> i (j >= 1) that has
    a timeout, with what to do when eta_j(k) is not in within it. Empty when none is set."""
    if not sc.text:
        return {}
    data = tomllib.loads(sc.text)
    return _link_policy(_Ctx(sc.source or "<string>"), data.get("graph", {}), sc.links)


def _link_policy(cx: _Ctx, gt: Mapping, links: tuple[Link, ...]) -> LinkPolicy:
    def policy(v: Any, path: str) -> str:
        if v not in ON_TIMEOUT:
            raise cx.fail(path, f'expected "abort" or "hold-last", got {v!r}')
        return str(v)

    def seconds(v: Any, path: str) -> float:
        t = float(cx.number(v, path))
        if not (t > 0 and np.isfinite(t)):
            raise cx.fail(path, f"expected seconds > 0, got {v!r}")
        return t

    default = policy(gt.get("on_timeout", "abort"), "graph.on_timeout")
    timeout = None
    if "link_timeout" in gt:
        timeout = seconds(gt["link_timeout"], "graph.link_timeout")
    if default == "hold-last" and timeout is None:
        raise cx.fail(
            "graph.on_timeout",
            "hold-last needs a timeout: give graph.link_timeout (seconds)",
        )
    agent_links = [(ln.src, ln.dst) for ln in links if ln.src != 0]
    out: LinkPolicy = {}
    if timeout is not None:
        out = {lk: (default, timeout) for lk in agent_links}
    raw = gt.get("link_policy", [])
    if not isinstance(raw, list):
        raise cx.fail(
            "graph.link_policy",
            f"expected a list of [[graph.link_policy]] tables, got {_kind(raw)}",
        )
    seen: set[tuple[int, int]] = set()
    for a, item in enumerate(raw):
        lp = f"graph.link_policy[{a}]"
        cx.table(item, lp, _LINK_POLICY, {"from", "to"})
        src = int(cx.number(item["from"], f"{lp}.from", integer=True))
        dst = int(cx.number(item["to"], f"{lp}.to", integer=True))
        if src == 0:
            raise cx.fail(
                f"{lp}.from",
                "the leader link 0 -> i has no link policy: r(k) comes from the orchestrator "
                "with the measurement",
            )
        if (src, dst) not in agent_links:
            known = ", ".join(f"{j} -> {i}" for j, i in agent_links)
            raise cx.fail(lp, f"no link {src} -> {dst} in the graph (links: {known})")
        if (src, dst) in seen:
            raise cx.fail(lp, f"link {src} -> {dst} has a policy already")
        seen.add((src, dst))
        p = policy(item.get("on_timeout", default), f"{lp}.on_timeout")
        t = seconds(item["timeout"], f"{lp}.timeout") if "timeout" in item else timeout
        if t is None:
            raise cx.fail(lp, "expected a timeout (seconds): give timeout or graph.link_timeout")
        out[(src, dst)] = (p, t)
    return out


def _placement(cx: _Ctx, obj: Any, names: list[str]) -> Placement:
    if not isinstance(obj, list):
        raise cx.fail("hosts", f"expected a list of [[hosts]] tables, got {_kind(obj)}")
    N = len(names)
    participants = ["leader", *names]
    hosts = []
    seen_hosts: set[str] = set()
    agent_at: dict[int, str] = {}
    plant_at: dict[str, str] = {}
    for idx, ht in enumerate(obj):
        path = f"hosts[{idx}]"
        cx.table(ht, path, _HOST, {"name"})
        name = ht["name"]
        if not isinstance(name, str) or not _HOST_NAME.match(name):
            raise cx.fail(
                f"{path}.name",
                f"expected 1-64 characters from [A-Za-z0-9_.-], got {_kind(name)}",
            )
        if name in seen_hosts:
            raise cx.fail(f"{path}.name", f"duplicate host name {name!r}")
        seen_hosts.add(name)
        agents = ht.get("agents", [])
        if not isinstance(agents, list):
            raise cx.fail(f"{path}.agents", f"expected a list of agent ids, got {_kind(agents)}")
        for b, i in enumerate(agents):
            if isinstance(i, bool) or not isinstance(i, int) or not 1 <= i <= N:
                raise cx.fail(f"{path}.agents[{b}]", f"expected an agent id 1..{N}, got {i!r}")
            if i in agent_at:
                raise cx.fail(f"{path}.agents[{b}]", f"agent {i} is placed on {agent_at[i]!r}")
            agent_at[i] = name
        plants = ht.get("plants", [])
        if not isinstance(plants, list):
            raise cx.fail(f"{path}.plants", f"expected a list of names, got {_kind(plants)}")
        for b, n in enumerate(plants):
            if n not in participants:
                raise cx.fail(
                    f"{path}.plants[{b}]",
                    f"expected a participant ({', '.join(participants)}), got {n!r}",
                )
            if n in plant_at:
                raise cx.fail(f"{path}.plants[{b}]", f"{n} is placed on {plant_at[n]!r}")
            plant_at[n] = name
        hosts.append(HostPlacement(name=name, agents=tuple(agents), plants=tuple(plants)))
    return Placement(hosts=tuple(hosts))


def _fmu_path(cx: _Ctx, fpath: Any, path: str) -> str:
    if not isinstance(fpath, str) or not fpath:
        raise cx.fail(path, f"expected the FMU file path, got {_kind(fpath)}")
    if cx.base is not None and not Path(fpath).is_absolute():
        fpath = str((cx.base / fpath).resolve())
    return fpath


def _parameters(cx: _Ctx, params: Any, path: str) -> tuple[tuple[str, float], ...]:
    if not isinstance(params, Mapping):
        raise cx.fail(path, f"expected a table name = value, got {_kind(params)}")
    return tuple((str(k), float(cx.number(v, f"{path}.{k}"))) for k, v in params.items())


def _plant_system(cx: _Ctx, obj: Any, path: str, names: dict[str, tuple[str, ...]]) -> Any:
    """``fmu.components`` + ``fmu.connections``: a PlantSystem (ports ``component.variable``)."""
    from .plants.system import Component, Connection, PlantSystem, PlantSystemError, Port

    comps_raw = obj["components"]
    if not isinstance(comps_raw, list) or not comps_raw:
        raise cx.fail(f"{path}.components", f"expected a list of tables, got {_kind(comps_raw)}")
    comps = []
    for j, c in enumerate(comps_raw):
        where = f"{path}.components[{j}]"
        cx.table(c, where, _COMPONENT, {"name", "path"})
        try:
            comps.append(
                Component(
                    name=c["name"],
                    path=_fmu_path(cx, c["path"], f"{where}.path"),
                    parameters=_parameters(cx, c.get("parameters", {}), f"{where}.parameters"),
                )
            )
        except PlantSystemError as exc:
            raise cx.fail(f"{where}.name", str(exc)) from None
    conns = []
    conns_raw = obj.get("connections", [])
    if not isinstance(conns_raw, list):
        raise cx.fail(f"{path}.connections", f"expected a list of tables, got {_kind(conns_raw)}")
    try:
        for j, c in enumerate(conns_raw):
            where = f"{path}.connections[{j}]"
            cx.table(c, where, _CONNECTION, {"from", "to"})
            conns.append(
                Connection(
                    src=Port.parse(c["from"], where=f"{where}.from"),
                    dst=Port.parse(c["to"], where=f"{where}.to"),
                    factor=float(cx.number(c.get("factor", 1.0), f"{where}.factor")),
                    offset=float(cx.number(c.get("offset", 0.0), f"{where}.offset")),
                )
            )
        ports = {
            key: tuple(Port.parse(v, where=f"{path}.{key}[{j}]") for j, v in enumerate(vals))
            for key, vals in names.items()
        }
        return PlantSystem(
            components=tuple(comps),
            connections=tuple(conns),
            inputs=ports["inputs"],
            outputs=ports["outputs"],
            states=ports["states"],
        )
    except PlantSystemError as exc:
        raise cx.fail(path, str(exc)) from None


def _fmu_ref(cx: _Ctx, obj: Any, path: str, p: int) -> FmuRef:
    cx.table(obj, path, _FMU, {"inputs", "outputs"})
    if ("path" in obj) == ("components" in obj):
        raise cx.fail(
            path, "give exactly one of fmu.path (one FMU) or fmu.components (several FMUs)"
        )
    fpath = _fmu_path(cx, obj["path"], f"{path}.path") if "path" in obj else ""
    names = {}
    for key in ("inputs", "outputs", "states"):
        raw = obj.get(key, [])
        if not isinstance(raw, list) or not all(isinstance(v, str) and v for v in raw):
            raise cx.fail(f"{path}.{key}", f"expected a list of variable names, got {_kind(raw)}")
        names[key] = tuple(raw)
    if not names["inputs"]:
        raise cx.fail(f"{path}.inputs", "expected at least one input variable (u)")
    # an FMI 3 array name carries several values: the exact count (p) is checked against
    # the FMU before anything runs (thirdparty.check_follower_plant)
    if len(names["outputs"]) > p:
        raise cx.fail(
            f"{path}.outputs",
            f"expected {p} output variables (p = {p}), got {len(names['outputs'])}",
        )
    plist = _parameters(cx, obj.get("parameters", {}), f"{path}.parameters")
    system = _plant_system(cx, obj, path, names) if "components" in obj else None
    if system is None and "connections" in obj:
        raise cx.fail(f"{path}.connections", "only with fmu.components (several FMUs)")
    model = obj.get("model", "identify")
    if model not in ("identify", "given"):
        raise cx.fail(f"{path}.model", f'expected "identify" or "given", got {model!r}')
    order = obj.get("order")
    if order is not None:
        order = int(cx.number(order, f"{path}.order", positive=True, integer=True))
    u_op = obj.get("u_op")
    if u_op is not None:
        u_op = tuple(float(v) for v in cx.vector(u_op, f"{path}.u_op", None))
    y_op = obj.get("y_op")
    if y_op is not None:
        y_op = tuple(float(v) for v in cx.vector(y_op, f"{path}.y_op", p))
    mfe = float(cx.number(obj.get("max_fit_error", 0.05), f"{path}.max_fit_error", positive=True))
    isteps = int(
        cx.number(
            obj.get("identify_steps", 200), f"{path}.identify_steps", positive=True, integer=True
        )
    )
    return FmuRef(
        path=fpath,
        inputs=names["inputs"],
        outputs=names["outputs"],
        states=names["states"],
        parameters=plist,
        model=model,
        order=order,
        u_op=u_op,
        max_fit_error=mfe,
        identify_steps=isteps,
        y_op=y_op,
        system=system,
    )


def _plant_ref(cx: _Ctx, obj: Any, path: str, p: int) -> FmuRef:
    """``plant = { ssp = "x.ssp", inputs, outputs, ... }``: a follower's plant from an SSP
    (:mod:`bipform.orchestrator.ssp.loader`), checked like the ``fmu`` table it maps to."""
    from .ssp.loader import plant_fmu_table
    from .ssp.parser import SspError

    cx.table(obj, path, _PLANT, {"ssp", "inputs", "outputs"})
    spath = obj["ssp"]
    if not isinstance(spath, str) or not spath:
        raise cx.fail(f"{path}.ssp", f"expected the .ssp file path, got {_kind(spath)}")
    if cx.base is not None and not Path(spath).is_absolute():
        spath = str((cx.base / spath).resolve())
    if not Path(spath).exists():
        # like a missing fmu.path, a missing archive fails when the plants are built (a log's
        # embedded spec is parsed for verification where the archive is not)
        raw = {k: v for k, v in obj.items() if k != "ssp"}
        return _fmu_ref(cx, {**raw, "path": spath}, path, p)
    try:
        table = plant_fmu_table(spath, obj, where=path)
    except SspError as exc:
        raise cx.fail(f"{path}.ssp", str(exc)) from None
    return _fmu_ref(cx, table, path, p)


def _follower_name(cx: _Ctx, ft: Any, path: str, idx: int, names: set[str]) -> str:
    """Every follower's name: letters, digits, '_' or '-' (it names files and key segments)."""
    name = ft.get("name", f"follower_{idx + 1}")
    if not isinstance(name, str) or not name.replace("_", "").replace("-", "").isalnum():
        raise cx.fail(
            f"{path}.name", f"expected a name of letters, digits, '_' or '-', got {name!r}"
        )
    if name in names:
        raise cx.fail(f"{path}.name", f"duplicate follower name {name!r}")
    names.add(name)
    return name


def _follower(cx: _Ctx, ft: Any, path: str, idx: int, h: int, p: int, names: set[str]) -> Follower:
    cx.table(ft, path, _FOLLOWER, {"delta"})
    if "fmu" in ft and "plant" in ft:
        raise cx.fail(f"{path}.plant", "give either fmu or plant, not both")
    fmu = _fmu_ref(cx, ft["fmu"], f"{path}.fmu", p) if "fmu" in ft else None
    if "plant" in ft:
        fmu = _plant_ref(cx, ft["plant"], f"{path}.plant", p)
    name = _follower_name(cx, ft, path, idx, names)
    if fmu is not None and fmu.model == "identify":
        for key in ("A", "B", "C", "D", "x0", "K1", "Gamma"):
            if key in ft:
                raise cx.fail(
                    f"{path}.{key}", 'not with fmu.model = "identify" (the model is identified)'
                )
        delta = cx.vector(ft["delta"], f"{path}.delta", p)
        z = frozen_array(np.zeros((0, 0)))
        opt: dict[str, Any] = {
            k: float(cx.number(ft[k], f"{path}.{k}", positive=True))
            for k in ("gamma", "mu")
            if k in ft
        }
        if "eta0" in ft:
            opt["eta0"] = cx.vector(ft["eta0"], f"{path}.eta0", h)
        return Follower(
            name=name, A=z, B=z, C=z, D=z, x0=frozen_array([]), delta=delta, fmu=fmu, **opt
        )
    for key in ("A", "B", "C", "x0"):
        if key not in ft:
            raise cx.fail(f"{path}.{key}", "missing required field")
    A = cx.matrix(ft["A"], f"{path}.A", (None, None))
    if A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise cx.fail(f"{path}.A", f"expected a square matrix, got {A.shape[0]}x{A.shape[1]}")
    n = A.shape[0]
    B = cx.matrix(ft["B"], f"{path}.B", (n, None))
    m = B.shape[1]
    if m == 0:
        raise cx.fail(f"{path}.B", f"expected {n}xm with m >= 1 inputs, got {n}x0")
    C = cx.matrix(ft["C"], f"{path}.C", (p, n))
    D = cx.matrix(ft.get("D", 0), f"{path}.D", (p, m))
    x0 = cx.vector(ft["x0"], f"{path}.x0", n)
    delta = cx.vector(ft["delta"], f"{path}.delta", p)
    opt = {}
    for key, shape in (("K1", (m, n)), ("K2", (m, h)), ("K3", (m, p)), ("Gamma", (n, p))):
        if key in ft:
            opt[key] = cx.matrix(ft[key], f"{path}.{key}", shape)
    for key in ("gamma", "mu"):
        if key in ft:
            opt[key] = float(cx.number(ft[key], f"{path}.{key}", positive=True))
    if "xhat0" in ft:
        opt["xhat0"] = cx.vector(ft["xhat0"], f"{path}.xhat0", n)
    if "eta0" in ft:
        opt["eta0"] = cx.vector(ft["eta0"], f"{path}.eta0", h)
    if fmu is not None:
        if fmu.u_op is not None:
            if len(fmu.u_op) != m:
                raise cx.fail(f"{path}.fmu.u_op", f"expected {m} values (m = {m})")
            opt["u_op"] = frozen_array(fmu.u_op)
        if fmu.y_op is not None:
            opt["y_op"] = frozen_array(fmu.y_op)
    return Follower(name=name, A=A, B=B, C=C, D=D, x0=x0, delta=delta, fmu=fmu, **opt)


def _graph(cx: _Ctx, gt: Any, N: int) -> tuple[Link, ...]:
    cx.table(gt, "graph", _GRAPH)
    if ("links" in gt) == ("laplacian" in gt):
        raise cx.fail(
            "graph", "give exactly one of graph.links or graph.laplacian (+ graph.pinned)"
        )
    if "links" in gt:
        raw = gt["links"]
        if not isinstance(raw, list) or not raw:
            raise cx.fail("graph.links", f"expected a list of links, got {_kind(raw)}")
        for key in ("pinned", "pin_signs"):
            if key in gt:
                raise cx.fail(
                    f"graph.{key}", "only with graph.laplacian (pinning is the link 0 -> i)"
                )
        links = []
        for a, item in enumerate(raw):
            lp = f"graph.links[{a}]"
            if isinstance(item, Mapping):
                cx.table(item, lp, {"from", "to", "weight"}, {"from", "to", "weight"})
                src, dst, w = item["from"], item["to"], item["weight"]
            elif isinstance(item, list) and len(item) == 3:
                src, dst, w = item
            else:
                raise cx.fail(
                    lp, f"expected {{from, to, weight}} or [from, to, weight], got {_kind(item)}"
                )
            src = int(cx.number(src, f"{lp}.from", integer=True))
            dst = int(cx.number(dst, f"{lp}.to", integer=True))
            w = float(cx.number(w, f"{lp}.weight"))
            if not 0 <= src <= N:
                raise cx.fail(f"{lp}.from", f"expected a node 0..{N} (0 = leader), got {src}")
            if not 1 <= dst <= N:
                raise cx.fail(f"{lp}.to", f"expected a follower 1..{N}, got {dst}")
            links.append(Link(src, dst, w))
        links_t = tuple(links)
    else:
        L = cx.matrix(gt["laplacian"], "graph.laplacian", (N, N))
        pinned = gt.get("pinned")
        if not isinstance(pinned, list) or not pinned:
            raise cx.fail(
                "graph.pinned", "expected the list of agents that receive the leader (1-based)"
            )
        for a, v in enumerate(pinned):
            v = cx.number(v, f"graph.pinned[{a}]", integer=True)
            if not 1 <= v <= N:
                raise cx.fail(f"graph.pinned[{a}]", f"expected a follower 1..{N}, got {v}")
        off = np.abs(L).sum(axis=1) - np.abs(np.diag(L))
        g = np.diag(L) - off
        for i in range(N):
            if (g[i] > 1e-12) != ((i + 1) in pinned):
                raise cx.fail(
                    f"graph.laplacian[{i}]",
                    f"row {i + 1} implies g_{i + 1} = {g[i]:g}, but agent {i + 1} is "
                    f"{'' if (i + 1) in pinned else 'not '}in graph.pinned",
                )
        signs = gt.get("pin_signs")
        if signs is not None:
            signs = list(cx.vector(signs, "graph.pin_signs", len(pinned)))
        links_t = links_from_laplacian(L, [int(v) for v in pinned], signs)
    try:
        analyse(N, links_t)
    except GraphError as exc:
        raise cx.fail("graph", str(exc)) from None
    return links_t


def _gain(cx: _Ctx, obj: Any, path: str, default: str, methods: set[str]) -> GainSetting:
    if obj is None:
        return GainSetting(default)
    if isinstance(obj, str):
        obj = {"method": obj}
    cx.table(obj, path, _GAIN)
    method = obj.get("method", default)
    if method not in methods:
        raise cx.fail(f"{path}.method", f"expected one of {sorted(methods)}, got {method!r}")
    Q = _weight(cx, obj.get("Q"), f"{path}.Q")
    R = _weight(cx, obj.get("R"), f"{path}.R")
    poles = None
    if "poles" in obj:
        raw = obj["poles"]
        if not isinstance(raw, list):
            raise cx.fail(f"{path}.poles", f"expected a list of poles, got {_kind(raw)}")
        vals: list[complex] = []
        for a, v in enumerate(raw):
            if isinstance(v, list) and len(v) == 2:
                vals.append(
                    complex(
                        cx.number(v[0], f"{path}.poles[{a}]"), cx.number(v[1], f"{path}.poles[{a}]")
                    )
                )
            else:
                vals.append(complex(cx.number(v, f"{path}.poles[{a}]")))
            if abs(vals[-1]) >= 1:
                raise cx.fail(f"{path}.poles[{a}]", f"expected |pole| < 1 (Schur), got {vals[-1]}")
        poles = tuple(vals)
    if method == "place" and poles is None:
        raise cx.fail(f"{path}.poles", 'method "place" needs poles')
    return GainSetting(method, Q, R, poles)


def _weight(cx: _Ctx, obj: Any, path: str) -> np.ndarray | None:
    if obj is None:
        return None
    if isinstance(obj, (int, float)) and not isinstance(obj, bool):
        cx.number(obj, path, positive=True)
        return frozen_array(obj)
    if isinstance(obj, list) and obj and not isinstance(obj[0], list):
        return cx.vector(obj, path, None)
    M = cx.matrix(obj, path, (None, None))
    if M.shape[0] != M.shape[1] or not np.allclose(M, M.T):
        raise cx.fail(path, f"expected a symmetric square weight, got {M.shape[0]}x{M.shape[1]}")
    return M


def _design(cx: _Ctx, dt: Any, h: int, p: int) -> DesignSettings:
    cx.table(dt, "design", _DESIGN)
    K1 = _gain(cx, dt.get("K1"), "design.K1", "lqr", {"lqr", "place", "given"})
    Gamma = _gain(cx, dt.get("Gamma"), "design.Gamma", "dare", {"dare", "place", "given"})
    ot = cx.table(dt.get("observer", {}), "design.observer", _OBSERVER)
    H = cx.matrix(ot["H"], "design.observer.H", (p, h)) if "H" in ot else None
    F = cx.matrix(ot["F"], "design.observer.F", (h, p)) if "F" in ot else None
    F_method = ot.get("F_method", "given" if F is not None else "dare")
    if F_method not in ("dare", "given"):
        raise cx.fail("design.observer.F_method", f'expected "dare" or "given", got {F_method!r}')
    if F_method == "given" and F is None:
        raise cx.fail("design.observer.F", 'F_method = "given" needs F')
    observer = ObserverSetting(
        H=H,
        F=F if F_method == "given" else None,
        F_method=F_method,
        Q=_weight(cx, ot.get("Q"), "design.observer.Q"),
        R=_weight(cx, ot.get("R"), "design.observer.R"),
    )
    gamma = float(cx.number(dt.get("gamma", 1.0), "design.gamma", positive=True))
    mu = dt.get("mu", "formula")
    if mu != "formula":
        raise cx.fail(
            "design.mu", f'expected "formula" (per-agent mu is followers[i].mu), got {mu!r}'
        )
    return DesignSettings(K1=K1, observer=observer, Gamma=Gamma, gamma=gamma, mu=mu)


def scenario_text(sc: Scenario) -> str:
    """The TOML text a scenario was loaded from (or a fresh dump)."""
    return sc.text or scenario_to_toml(sc)


def _plain(v: Any) -> Any:
    """``v`` as TOML values: arrays to (nested) lists of floats, numpy scalars to Python."""
    if isinstance(v, np.ndarray):
        return v.astype(float).tolist()
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def _gain_table(g: GainSetting) -> dict[str, Any]:
    t: dict[str, Any] = {"method": g.method}
    if g.Q is not None:
        t["Q"] = _plain(g.Q)
    if g.R is not None:
        t["R"] = _plain(g.R)
    if g.poles is not None:
        t["poles"] = [[float(z.real), float(z.imag)] for z in g.poles]
    return t


def _fmu_table(r: FmuRef) -> dict[str, Any]:
    t: dict[str, Any] = {
        "path": r.path,
        "inputs": list(r.inputs),
        "outputs": list(r.outputs),
        "model": r.model,
    }
    if r.states:
        t["states"] = list(r.states)
    if r.parameters:
        t["parameters"] = {k: float(v) for k, v in r.parameters}
    if r.order is not None:
        t["order"] = int(r.order)
    if r.u_op is not None:
        t["u_op"] = [float(v) for v in r.u_op]
    if r.y_op is not None:
        t["y_op"] = [float(v) for v in r.y_op]
    if r.system is not None:
        del t["path"]
        t["components"] = [
            {"name": c.name, "path": c.path}
            | ({"parameters": {k: float(v) for k, v in c.parameters}} if c.parameters else {})
            for c in r.system.components
        ]
        if r.system.connections:
            t["connections"] = [
                {
                    "from": str(c.src),
                    "to": str(c.dst),
                    "factor": float(c.factor),
                    "offset": float(c.offset),
                }
                for c in r.system.connections
            ]
    t["max_fit_error"] = float(r.max_fit_error)
    t["identify_steps"] = int(r.identify_steps)
    return t


def scenario_to_toml(
    sc: Scenario,
    *,
    placement: Placement | None = None,
    link_policy: LinkPolicy | None = None,
) -> str:
    """Write a scenario as a spec file (the generator uses this); floats keep all digits.

    Written by tomli-w, so any name, description or parameter name is quoted as TOML needs.
    ``placement`` (``[[hosts]]``) and ``link_policy`` (written as one ``[[graph.link_policy]]``
    per link) default to what the scenario's own text says (:func:`placement_of`,
    :func:`link_policy_of`); ``loads_scenario`` of the result gives the same scenario, hosts
    and link policies."""
    import tomli_w

    placement = placement_of(sc) if placement is None else placement
    link_policy = link_policy_of(sc) if link_policy is None else link_policy
    doc: dict[str, Any] = {"format": FORMAT_VERSION, "name": sc.name}
    if sc.description:
        doc["description"] = sc.description
    doc["run"] = {"steps": int(sc.run.steps), "Ts": float(sc.run.Ts), "law": sc.run.law}
    doc["leader"] = {
        "S": _plain(sc.leader.S),
        "C": _plain(sc.leader.C),
        "r0": _plain(sc.leader.r0),
    }
    graph: dict[str, Any] = {
        "links": [[int(ln.src), int(ln.dst), float(ln.weight)] for ln in sc.links]
    }
    if link_policy:
        graph["link_policy"] = [
            {"from": int(j), "to": int(i), "on_timeout": pol, "timeout": float(t)}
            for (j, i), (pol, t) in sorted(link_policy.items())
        ]
    doc["graph"] = graph
    d = sc.design
    observer: dict[str, Any] = {"F_method": d.observer.F_method}
    for key in ("H", "F", "Q", "R"):
        v = getattr(d.observer, key)
        if v is not None:
            observer[key] = _plain(v)
    doc["design"] = {
        "K1": _gain_table(d.K1),
        "Gamma": _gain_table(d.Gamma),
        "gamma": float(d.gamma),
        "observer": observer,
    }
    followers = []
    for f in sc.followers:
        ft: dict[str, Any] = {"name": f.name}
        identify = f.fmu is not None and f.fmu.model == "identify"
        for key in ("A", "B", "C", "D", "x0", "delta", "K1", "K2", "K3", "Gamma", "xhat0", "eta0"):
            v = getattr(f, key)
            if v is not None and not (identify and key in ("A", "B", "C", "D", "x0")):
                ft[key] = _plain(v)
        for key in ("gamma", "mu"):
            v = getattr(f, key)
            if v is not None:
                ft[key] = float(v)
        if f.fmu is not None:
            ft["fmu"] = _fmu_table(f.fmu)
        followers.append(ft)
    doc["followers"] = followers
    if placement.hosts:
        doc["hosts"] = [
            {"name": h.name, "agents": [int(i) for i in h.agents], "plants": list(h.plants)}
            for h in placement.hosts
        ]
    return tomli_w.dumps(doc)
