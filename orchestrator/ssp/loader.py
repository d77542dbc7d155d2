"""A follower's plant from an SSP: ``plant = { ssp = "x.ssp", inputs = [...], outputs = [...] }``.

The scenario maps the SSD's system connectors (or a component's connectors written
``Component.connector``) to u_i (``inputs``), y_i (``outputs``) and optionally x_i
(``states``). The loader follows each mapped connector through the system's connections to
the FMU component it reaches, then takes every component connected to those (through
connections between two components) as the follower's plant, and writes the SSP as the
``fmu = {...}`` table a scenario would give (:mod:`~bipform.orchestrator.plants.thirdparty`):

- one component and no connections inside: ``fmu = { path, inputs, outputs, states,
  parameters }`` (one FMU, as a third-party follower);
- several components: a plant system (:mod:`~bipform.orchestrator.plants.system`),
  ``fmu = { components = [{name, path, parameters}], connections = [{from, to, factor,
  offset}], inputs = ["component.variable", ...], ... }``; each connection between two
  components runs from the output to the input connector, with its
  ``ssc:LinearTransformation`` as ``factor`` / ``offset``.

Each component's FMU is extracted from the archive into the FMU cache (content-addressed,
``$BIPFORM_FMU_CACHE/ssp/``); its parameter bindings (inline ``ssv:ParameterSet`` and
``.ssv`` files, in document order) become its start values; the plant table's own
``parameters`` are applied after them. Components the mapped connectors do not reach are not
used (so one follower can be taken out of a whole exported system).

Supported: FMU components (FMI 2 or 3; Co-Simulation, or Model Exchange for an FMU that has
only Model Exchange, integrated by fmpy's CVode) of the top-level system, Real
connectors, LinearTransformation on connections between two components (identity on the
connections of the mapped system connectors), equal units (or
``suppressUnitConversion="true"``), Real parameter values, connections without algebraic
loops. Everything else is refused with an :class:`~bipform.orchestrator.ssp.parser.SspError`
naming the file, the element and what is supported.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .parser import (
    FMU_TYPE,
    SspComponent,
    SspConnection,
    SspConnector,
    SspDocument,
    SspError,
    read_ssp,
)

__all__ = [
    "PlantMapping",
    "resolve_mapping",
    "plant_fmu_table",
    "component_parameters",
    "extract_fmu",
]

_SUPPORTED_IMPL = ("any", "CoSimulation", "ModelExchange")


@dataclass(frozen=True)
class Endpoint:
    """A mapped connector resolved to a component connector (and the connection used)."""

    mapped: str
    component: SspComponent
    connector: SspConnector
    connection: SspConnection | None


@dataclass(frozen=True)
class Link:
    """A connection between two components, oriented from the output to the input."""

    src: tuple[str, str]
    dst: tuple[str, str]
    factor: float
    offset: float
    connection: SspConnection


@dataclass(frozen=True)
class PlantMapping:
    """A follower's mapping resolved in an SSP: the components and connections it uses.

    ``components``: in document order; ``links``: the connections between them.
    """

    doc: SspDocument
    inputs: tuple[Endpoint, ...]
    outputs: tuple[Endpoint, ...]
    states: tuple[Endpoint, ...]
    components: tuple[SspComponent, ...] = ()
    links: tuple[Link, ...] = ()


def _check_component(doc: SspDocument, comp: SspComponent) -> None:
    el = f"Component {comp.name!r}"
    if comp.type != FMU_TYPE:
        raise SspError(
            f"{doc.where(el, comp.line)}: type={comp.type!r} cannot be run (supported: FMU "
            f"components, type={FMU_TYPE!r})"
        )
    if comp.implementation not in _SUPPORTED_IMPL:
        raise SspError(
            f"{doc.where(el, comp.line)}: implementation={comp.implementation!r} (supported: "
            "any, CoSimulation, ModelExchange)"
        )
    src = comp.source[2:] if comp.source.startswith("./") else comp.source
    if src not in doc.members:
        raise SspError(
            f"{doc.where(el, comp.line)}: source={comp.source!r} is not in the archive "
            "(supported: FMUs inside the .ssp, e.g. resources/x.fmu)"
        )
    if comp.mappings:
        raise SspError(
            f"{doc.where(el, comp.line)}: ssd:ParameterMapping is not supported (supported: "
            "ParameterValues, inline ssv:ParameterSet or an .ssv source)"
        )
    for p in comp.parameters:
        if p.type != "Real":
            raise SspError(
                f"{doc.where(el, comp.line)}: parameter {p.name!r} is ssv:{p.type} (supported: "
                "ssv:Real parameter values)"
            )


def _check_connection(
    doc: SspDocument,
    conn: SspConnection,
    a: SspConnector,
    b: SspConnector,
    *,
    boundary: bool = True,
) -> None:
    el = conn.label()
    if conn.transformation and conn.transformation != "LinearTransformation":
        raise SspError(
            f"{doc.path}: {el}: ssc:{conn.transformation} is not supported (supported: "
            "ssc:LinearTransformation)"
        )
    if boundary and (conn.factor != 1.0 or conn.offset != 0.0):
        raise SspError(
            f"{doc.path}: {el}: ssc:LinearTransformation factor={conn.factor!r} "
            f"offset={conn.offset!r} on a mapped system connector (supported: "
            "LinearTransformation on connections between two components; factor 1, offset 0 "
            "where u or y enters or leaves the plant)"
        )
    if not conn.suppress_unit_conversion and a.unit and b.unit and a.unit != b.unit:
        raise SspError(
            f"{doc.path}: {el}: unit conversion {a.unit!r} -> {b.unit!r} is not supported "
            '(supported: equal units, or suppressUnitConversion="true")'
        )
    for c in (a, b):
        if c.type != "Real":
            raise SspError(
                f"{doc.path}: {el}: connector {c.name!r} is ssc:{c.type} (supported: ssc:Real)"
            )


def _component_end(
    doc: SspDocument, conn: SspConnection, elem: str | None, cname: str
) -> tuple[SspComponent, SspConnector]:
    """The FMU component and connector at one end of a connection (checked)."""
    system = doc.system
    comp = system.component(elem or "")
    if comp is None:
        kind = (
            "a nested ssd:System"
            if elem in system.subsystems
            else "an ssd:SignalDictionaryReference"
            if elem in system.signal_dictionaries
            else "no element of the system"
        )
        raise SspError(
            f"{doc.path}: {conn.label()}: {elem!r} is {kind} (supported: connections to FMU "
            "components of the top-level system)"
        )
    _check_component(doc, comp)
    cc = comp.connector(cname)
    if cc is None:
        raise SspError(f"{doc.path}: {conn.label()}: component {elem!r} has no connector {cname!r}")
    return comp, cc


def _resolve(doc: SspDocument, name: str, role: str) -> Endpoint:
    """Follow one mapped connector (``role``: input / output) to a component connector."""
    system = doc.system
    sc = system.connector(name)
    if sc is None:
        comp_name, dot, conn_name = name.partition(".")
        comp = system.component(comp_name) if dot else None
        cc = comp.connector(conn_name) if comp is not None else None
        if comp is None or cc is None:
            known = ", ".join(c.name for c in system.connectors) or "none"
            raise SspError(
                f"{doc.where(f'System {system.name!r}')}: no system connector {name!r} "
                f"(system connectors: {known}; or write Component.connector)"
            )
        if cc.kind not in (role, "inout"):
            raise SspError(
                f"{doc.where(f'Component {comp.name!r} Connector {cc.name!r}', cc.line)}: "
                f"kind={cc.kind!r}, mapped as an {role} (supported: kind={role!r})"
            )
        _check_component(doc, comp)
        return Endpoint(name, comp, cc, None)
    if sc.kind not in (role, "inout"):
        raise SspError(
            f"{doc.where(f'System Connector {name!r}', sc.line)}: kind={sc.kind!r}, mapped as an "
            f"{role} (supported: kind={role!r})"
        )
    found = []
    for conn in system.connections:
        for here, other in (
            ((conn.start_element, conn.start_connector), (conn.end_element, conn.end_connector)),
            ((conn.end_element, conn.end_connector), (conn.start_element, conn.start_connector)),
        ):
            if here == (None, name):
                found.append((conn, other))
    if not found:
        raise SspError(
            f"{doc.where(f'System Connector {name!r}', sc.line)}: no ssd:Connection connects it "
            "to a component"
        )
    if len(found) > 1:
        others = ", ".join(f"{e}.{c}" if e else c for _, (e, c) in found)
        raise SspError(
            f"{doc.where(f'System Connector {name!r}', sc.line)}: connected to {others} "
            "(supported: one connection per mapped connector, to one FMU component)"
        )
    conn, (elem, cname) = found[0]
    if elem is None:
        raise SspError(
            f"{doc.path}: {conn.label()}: connects two system connectors (supported: system "
            "connector <-> FMU component connector)"
        )
    comp, cc = _component_end(doc, conn, elem, cname)
    if cc.kind not in (role, "inout"):
        raise SspError(
            f"{doc.path}: {conn.label()}: {elem}.{cname} has kind={cc.kind!r}, but {name!r} is "
            f"mapped as an {role} (supported: a system {role} connected to a component {role})"
        )
    _check_connection(doc, conn, sc, cc)
    return Endpoint(name, comp, cc, conn)


def _link(doc: SspDocument, conn: SspConnection) -> Link:
    """A connection between two components, oriented output -> input."""
    ends = []
    for elem, cname in (
        (conn.start_element, conn.start_connector),
        (conn.end_element, conn.end_connector),
    ):
        comp, cc = _component_end(doc, conn, elem, cname)
        ends.append((comp.name, cc))
    (a, ca), (b, cb) = ends
    _check_connection(doc, conn, ca, cb, boundary=False)
    kinds = (ca.kind, cb.kind)
    if kinds == ("output", "input"):
        return Link((a, ca.name), (b, cb.name), conn.factor, conn.offset, conn)
    if kinds == ("input", "output"):
        return Link((b, cb.name), (a, ca.name), conn.factor, conn.offset, conn)
    raise SspError(
        f"{doc.path}: {conn.label()}: connects kind={ca.kind!r} to kind={cb.kind!r} "
        "(supported: an output connector to an input connector)"
    )


def resolve_mapping(
    doc: SspDocument,
    inputs: tuple[str, ...],
    outputs: tuple[str, ...],
    states: tuple[str, ...] = (),
) -> PlantMapping:
    """Resolve a follower's mapped connectors in ``doc`` (see the module docstring).

    The plant is every component a mapped connector reaches and every component connected
    to one of those (transitively) by a connection between two components.
    """
    ins = tuple(_resolve(doc, n, "input") for n in inputs)
    outs = tuple(_resolve(doc, n, "output") for n in outputs)
    sts = tuple(_resolve(doc, n, "output") for n in states)
    system = doc.system
    used = {e.component.name for e in ins + outs + sts}
    internal = [c for c in system.connections if c.start_element and c.end_element]
    grown = True
    while grown:
        grown = False
        for c in internal:
            a, b = c.start_element, c.end_element
            if (a in used) != (b in used):
                used.add(a if b in used else b)  # type: ignore[arg-type]
                grown = True
    links = tuple(_link(doc, c) for c in internal if c.start_element in used)
    mapped = set(inputs)
    for c in system.connections:
        for here, other in (
            ((c.start_element, c.start_connector), (c.end_element, c.end_connector)),
            ((c.end_element, c.end_connector), (c.start_element, c.start_connector)),
        ):
            sc = system.connector(here[1]) if here[0] is None else None
            if (
                sc is not None
                and other[0] in used
                and sc.kind in ("input", "inout")
                and sc.name not in mapped
            ):
                raise SspError(
                    f"{doc.path}: {c.label()}: the system input {sc.name!r} drives "
                    f"{other[0]}.{other[1]} of the plant but is not one of its inputs "
                    "(supported: map every system input that reaches the plant in inputs)"
                )
    comps = tuple(c for c in system.components if c.name in used)
    return PlantMapping(doc, ins, outs, sts, comps, links)


def _plant_system(mp: PlantMapping, paths: dict[str, str]) -> Any:
    """The :class:`~bipform.orchestrator.plants.system.PlantSystem` of a mapping (checks it)."""
    from ..plants.system import (
        AlgebraicLoopError,
        Component,
        Connection,
        PlantSystem,
        PlantSystemError,
        Port,
    )

    doc = mp.doc
    comps = []
    for c in mp.components:
        try:
            comps.append(
                Component(
                    name=c.name,
                    path=paths[c.name],
                    parameters=tuple(component_parameters(doc, c)),
                )
            )
        except PlantSystemError as exc:
            raise SspError(f"{doc.where(f'Component {c.name!r}', c.line)}: {exc}") from None
    try:
        return PlantSystem(
            components=tuple(comps),
            connections=tuple(
                Connection(Port(*lk.src), Port(*lk.dst), lk.factor, lk.offset) for lk in mp.links
            ),
            inputs=tuple(Port(e.component.name, e.connector.name) for e in mp.inputs),
            outputs=tuple(Port(e.component.name, e.connector.name) for e in mp.outputs),
            states=tuple(Port(e.component.name, e.connector.name) for e in mp.states),
        )
    except AlgebraicLoopError as exc:
        raise SspError(
            f"{doc.where('Connections')}: {exc} (supported: connections without algebraic "
            "loops; bipform steps the components one after the other)"
        ) from None
    except PlantSystemError as exc:
        raise SspError(f"{doc.where('Connections')}: {exc}") from None


def extract_fmu(doc: SspDocument, comp: SspComponent, cache: Path | None = None) -> Path:
    """The component's FMU extracted into the FMU cache (content-addressed by the archive)."""
    from ...fmus.builder import default_cache_dir, fmu_sha256

    key = fmu_sha256(doc.path)[:24]
    base = (cache or default_cache_dir()) / "ssp" / key
    src = comp.source[2:] if comp.source.startswith("./") else comp.source
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in comp.name)
    out = base / f"{safe}.fmu"
    if out.is_file():
        return out
    base.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(doc.path) as zf:
        data = zf.read(src)
    part = out.with_name(f"{out.name}.{os.getpid()}.part")
    part.write_bytes(data)
    part.replace(out)
    return out


def component_parameters(doc: SspDocument, comp: SspComponent) -> list[tuple[str, float]]:
    """The component's start values: its own bindings, then the system's bindings of
    ``Component.variable`` names (the higher level applied last, so it wins)."""
    out = [(p.name, float(p.value)) for p in comp.parameters]
    for p in doc.system.parameters:
        if p.type != "Real":
            raise SspError(
                f"{doc.where(f'System {doc.system.name!r}')}: parameter {p.name!r} is "
                f"ssv:{p.type} (supported: ssv:Real parameter values)"
            )
        cname, dot, var = p.name.partition(".")
        if dot and cname == comp.name:
            out.append((var, float(p.value)))
    return out


def _check_system_parameters(doc: SspDocument) -> None:
    names = {c.name for c in doc.system.components}
    for p in doc.system.parameters:
        cname, dot, var = p.name.partition(".")
        if not dot or cname not in names or not var:
            raise SspError(
                f"{doc.where(f'System {doc.system.name!r} ParameterBindings')}: parameter "
                f"{p.name!r} names no component's variable (supported: system-level values "
                'named Component.variable, e.g. a binding with prefix="body.")'
            )


def _check_variables(doc: SspDocument, mp: PlantMapping, paths: dict[str, str]) -> None:
    """Every connector the plant uses is a variable of its component's FMU."""
    import fmpy

    used: dict[str, set[str]] = {}
    for e in mp.inputs + mp.outputs + mp.states:
        used.setdefault(e.component.name, set()).add(e.connector.name)
    for lk in mp.links:
        used.setdefault(lk.src[0], set()).add(lk.src[1])
        used.setdefault(lk.dst[0], set()).add(lk.dst[1])
    for comp in mp.components:
        try:
            md = fmpy.read_model_description(paths[comp.name], validate=False)
        except Exception as exc:  # noqa: BLE001 - fmpy raises bare Exception types
            raise SspError(
                f"{doc.where(f'Component {comp.name!r}', comp.line)}: {comp.source} is not a "
                f"readable FMU: {exc}"
            ) from None
        where = doc.where(f"Component {comp.name!r}", comp.line)
        cs, me = md.coSimulation is not None, md.modelExchange is not None
        if comp.implementation == "CoSimulation" and not cs:
            raise SspError(
                f"{where}: implementation='CoSimulation' but {comp.source} has no Co-Simulation "
                "interface (supported: implementation='ModelExchange' or 'any' for it)"
            )
        if comp.implementation == "ModelExchange" and (cs or not me):
            raise SspError(
                f"{where}: implementation='ModelExchange' on an FMU "
                + ("that also has Co-Simulation" if cs else "without Model Exchange")
                + " (supported: Model Exchange for FMUs that have only Model Exchange, "
                "integrated with fmpy's CVode; otherwise implementation='CoSimulation')"
            )
        by_name = {v.name: v for v in md.modelVariables}
        for name in sorted(used.get(comp.name, ())):
            if name in by_name:
                continue
            base = name.split("[", 1)[0]
            v = by_name.get(base)
            if v is not None and getattr(v, "dimensions", None) and name.endswith("]"):
                continue  # an element of an FMI 3 array (SSP 1.0 connectors are scalars)
            raise SspError(
                f"{doc.where(f'Component {comp.name!r} Connector {name!r}', comp.line)}: "
                f"{comp.source} has no variable {name!r}"
            )


def _names(table: Mapping, key: str, where: str) -> tuple[str, ...]:
    raw = table.get(key, [])
    if not isinstance(raw, list) or not all(isinstance(v, str) and v for v in raw):
        raise SspError(f"{where}.{key}: expected a list of connector names, got {raw!r}")
    return tuple(raw)


def plant_fmu_table(ssp: str | Path, table: Mapping[str, Any], *, where: str) -> dict[str, Any]:
    """A scenario's ``plant = { ssp = ... }`` table as the equivalent ``fmu = {...}`` table.

    ``ssp``: the archive's path (already resolved against the scenario's folder);
    ``where``: the table's path in the scenario (for messages). The returned table has
    ``path`` (the extracted FMU), ``inputs`` / ``outputs`` / ``states`` (the FMU's
    variables) and ``parameters`` (the SSP's bindings, then the table's own), plus the
    table's model keys (``model``, ``order``, ...) unchanged.
    """
    doc = read_ssp(ssp)
    mp = resolve_mapping(
        doc,
        _names(table, "inputs", where),
        _names(table, "outputs", where),
        _names(table, "states", where),
    )
    if not mp.components:
        raise SspError(f"{where}: no connector mapped (inputs and outputs are empty)")
    out: dict[str, Any] = {
        k: v for k, v in table.items() if k not in ("ssp", "inputs", "outputs", "states")
    }
    own = table.get("parameters", {})
    _check_system_parameters(doc)
    paths = {c.name: str(extract_fmu(doc, c)) for c in mp.components}
    _check_variables(doc, mp, paths)
    if len(mp.components) == 1 and not mp.links:
        comp = mp.components[0]
        params: dict[str, Any] = dict(component_parameters(doc, comp))
        if isinstance(own, Mapping):
            params.update(own)
        out.update(
            path=paths[comp.name],
            inputs=[e.connector.name for e in mp.inputs],
            outputs=[e.connector.name for e in mp.outputs],
            states=[e.connector.name for e in mp.states],
            parameters=params,
        )
        return out
    system = _plant_system(mp, paths)
    out.update(
        components=[
            {"name": c.name, "path": c.path, "parameters": dict(c.parameters)}
            for c in system.components
        ],
        connections=[
            {"from": str(c.src), "to": str(c.dst), "factor": c.factor, "offset": c.offset}
            for c in system.connections
        ],
        inputs=[str(p) for p in system.inputs],
        outputs=[str(p) for p in system.outputs],
        states=[str(p) for p in system.states],
    )
    if own:
        out["parameters"] = own
    return out
