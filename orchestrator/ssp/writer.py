"""Write a scenario's plants as an SSP 1.0 archive (``bipform ssp export``).

The archive holds one ``SystemStructure.ssd`` whose system (named ``plants``) has the leader
and every follower plant as FMU components, their FMUs under ``resources/`` exactly as
``bipform run`` builds them (:func:`~bipform.orchestrator.master.build_plants`; a third-party
follower's own FMU is copied), and:

* one parameter binding per component holding the FMU's start values as an inline
  ``ssv:ParameterSet`` (bipform's FMI 2 plants: Ts, every A, B, C, D and x0 entry; FMI 3
  plants: Ts only, since SSP 1.0 parameters are scalars and the matrices stay the FMU's
  array start values; a third-party follower: its ``fmu.parameters``);
* one system connector per u_i, y_i (and x_i) element named after the follower:
  ``<follower>_u<j>``, ``<follower>_y<j>``, ``<follower>_x<j>``, and ``leader_y<j>``,
  ``leader_x<j>`` for the leader, each connected to its component's variable;
* a ``DefaultExperiment`` from 0 to steps * Ts.

The archive also holds a variant SSD, ``ComponentsOnly.ssd`` (SSP allows further ``.ssd``
files at the root): the same components and parameter bindings without the system
connectors and their connections, for masters that accept only connections between two
components (libcosim / cosim-cli refuse a connection without ``endElement``; load the
variant with ``CosimExecution.from_ssp_file("<extracted>/ComponentsOnly.ssd", step_ns)``).

Every float is written as Python's shortest round-tripping decimal (``repr``), so a reader
gets the same doubles back. The written SSD is validated against fmpy's SSP 1.0 schema
before the archive is closed.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ...agents.control.model import Scenario
from ...errors import BipformError
from .parser import FMU_TYPE, NS, SSD_NAME, SspError, validate_xml

__all__ = [
    "ExportedComponent",
    "ExportedParticipant",
    "export_ssp",
    "export_main",
    "connector_name",
    "VARIANT_SSD",
]

#: the variant SSD without system connectors (see the module docstring)
VARIANT_SSD = "ComponentsOnly.ssd"

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


@dataclass(frozen=True)
class ExportedComponent:
    """One FMU component of an exported system.

    ``connectors``: (FMU variable, kind) in order; ``parameters``: its start values.
    """

    name: str
    source: str
    connectors: tuple[tuple[str, str], ...]
    parameters: tuple[tuple[str, float], ...]


@dataclass(frozen=True)
class ExportedParticipant:
    """The leader or one follower: its system connectors, in u, y, x order.

    ``inputs`` / ``outputs`` / ``states``: (system connector, component, FMU variable);
    ``links``: connections inside a follower's plant system,
    (src component, variable, dst component, variable, factor, offset).
    """

    name: str
    components: tuple[ExportedComponent, ...]
    inputs: tuple[tuple[str, str, str], ...]
    outputs: tuple[tuple[str, str, str], ...]
    states: tuple[tuple[str, str, str], ...]
    links: tuple[tuple[str, str, str, str, float, float], ...] = ()

    @property
    def connectors(self) -> tuple[tuple[str, str, str], ...]:
        return self.inputs + self.outputs + self.states


def connector_name(participant: str, role: str, j: int) -> str:
    """The system connector of element j (1-based) of ``role`` (u, y, x) of a participant."""
    return f"{participant}_{role}{j}"


def _elements(role: str, count: int) -> list[str]:
    """The FMU's names of the ``count`` elements of u / y / x (FMI 3: ``u[1]`` of array u)."""
    return [f"{role}[{j}]" for j in range(1, count + 1)]


def _start_parameters(md) -> list[tuple[str, float]]:
    """The scalar Real parameters of a bipform plant FMU with their start values."""
    out = []
    for v in md.modelVariables:
        if v.causality != "parameter" or v.type not in ("Real", "Float64"):
            continue
        if getattr(v, "dimensions", None):
            continue  # an FMI 3 array: SSP 1.0 parameters are scalars
        out.append((v.name, float(v.start)))
    return out


def _connectors(md, used: Sequence[tuple[str, str]]) -> tuple[tuple[str, str], ...]:
    """(variable, kind) of the used variables, kinds from the FMU's causality."""
    by_name = {v.name: v for v in md.modelVariables}
    out: dict[str, str] = {}
    for var, kind in used:
        v = by_name.get(var)
        causality = v.causality if v is not None else kind
        out.setdefault(var, causality if causality in ("input", "output") else kind)
    return tuple(out.items())


def _plan(
    scenario: Scenario, fmu_dir: Path, fmi_version: int
) -> tuple[list[ExportedParticipant], dict[str, Path]]:
    import fmpy

    from ..master import build_plants

    parts = build_plants(scenario, fmu_dir, fmi_version=fmi_version)
    paths = {info.participant: Path(info.path) for info in parts.fmus}
    sources: dict[str, Path] = {}
    plan = []
    ld = scenario.leader
    seen: set[str] = set()

    def sys_conns(name, role, ports):
        return tuple(
            (connector_name(name, role, j), comp, var) for j, (comp, var) in enumerate(ports, 1)
        )

    for f in [None, *scenario.followers]:
        name = "leader" if f is None else f.name
        ref = None if f is None else f.fmu
        comps: list[ExportedComponent] = []
        links: tuple = ()
        if ref is not None and ref.system is not None:
            sysm = ref.system
            extra: dict[str, list[tuple[str, float]]] = {}
            for key, v in ref.parameters:
                c, _, var = key.partition(".")
                extra.setdefault(c, []).append((var, float(v)))
            cname = {c.name: f"{name}_{c.name}" for c in sysm.components}
            ins = [(cname[p.component], p.variable) for p in sysm.inputs]
            outs = [(cname[p.component], p.variable) for p in sysm.outputs]
            sts = [(cname[p.component], p.variable) for p in sysm.states]
            links = tuple(
                (
                    cname[c.src.component],
                    c.src.variable,
                    cname[c.dst.component],
                    c.dst.variable,
                    c.factor,
                    c.offset,
                )
                for c in sysm.connections
            )
            for c in sysm.components:
                path = paths[f"{name}.{c.name}"]
                md = fmpy.read_model_description(str(path), validate=False)
                used = [(v, "input") for cc, v in ins if cc == cname[c.name]]
                used += [(v, "output") for cc, v in outs + sts if cc == cname[c.name]]
                used += [(lk[1], "output") for lk in links if lk[0] == cname[c.name]]
                used += [(lk[3], "input") for lk in links if lk[2] == cname[c.name]]
                comps.append(
                    ExportedComponent(
                        name=cname[c.name],
                        source=f"resources/{cname[c.name]}.fmu",
                        connectors=_connectors(md, used),
                        parameters=tuple(c.parameters) + tuple(extra.get(c.name, ())),
                    )
                )
                sources[cname[c.name]] = path
        else:
            path = paths[name]
            md = fmpy.read_model_description(str(path), validate=False)
            if ref is None:
                m, p, n = (0, ld.p, ld.h) if f is None else (f.m, f.p, f.n)
                vins, vouts, vsts = _elements("u", m), _elements("y", p), _elements("x", n)
                params = _start_parameters(md)
            else:
                vins, vouts, vsts = list(ref.inputs), list(ref.outputs), list(ref.states)
                params = list(ref.parameters)
            ins = [(name, v) for v in vins]
            outs = [(name, v) for v in vouts]
            sts = [(name, v) for v in vsts]
            used = [(v, "input") for v in vins] + [(v, "output") for v in vouts + vsts]
            comps.append(
                ExportedComponent(
                    name=name,
                    source=f"resources/{name}.fmu",
                    connectors=_connectors(md, used),
                    parameters=tuple(params),
                )
            )
            sources[name] = path
        part = ExportedParticipant(
            name=name,
            components=tuple(comps),
            inputs=sys_conns(name, "u", ins),
            outputs=sys_conns(name, "y", outs),
            states=sys_conns(name, "x", sts),
            links=links,
        )
        for sc in [c[0] for c in part.connectors] + [c.name for c in comps]:
            if sc in seen:
                raise SspError(
                    f"{scenario.source or scenario.name}: the name {sc!r} would be written "
                    "twice in the SSD (two participants' names collide); rename a follower"
                )
            seen.add(sc)
        plan.append(part)
    return plan, sources


def _ssd_xml(
    scenario: Scenario, parts: Sequence[ExportedParticipant], *, system_connectors: bool = True
) -> bytes:
    from lxml import etree

    from bipform import __version__

    E = {k: f"{{{v}}}" for k, v in NS.items()}
    root = etree.Element(
        E["ssd"] + "SystemStructureDescription",
        nsmap={k: NS[k] for k in ("ssd", "ssc", "ssv")},
        version="1.0",
        name=scenario.name,
        generationTool=f"bipform {__version__}",
    )
    system = etree.SubElement(
        root,
        E["ssd"] + "System",
        name="plants",
        description=f"the plants of {scenario.name}: the leader and {len(parts) - 1} followers",
    )

    def connector(parent, name: str, kind: str) -> None:
        c = etree.SubElement(parent, E["ssd"] + "Connector", name=name, kind=kind)
        etree.SubElement(c, E["ssc"] + "Real")

    if system_connectors:
        sys_conns = etree.SubElement(system, E["ssd"] + "Connectors")
        for part in parts:
            for sc, _, _ in part.inputs:
                connector(sys_conns, sc, "input")
            for sc, _, _ in part.outputs + part.states:
                connector(sys_conns, sc, "output")
    elements = etree.SubElement(system, E["ssd"] + "Elements")
    for part in parts:
        for comp in part.components:
            ce = etree.SubElement(
                elements,
                E["ssd"] + "Component",
                name=comp.name,
                type=FMU_TYPE,
                source=comp.source,
                implementation="CoSimulation",
            )
            cc = etree.SubElement(ce, E["ssd"] + "Connectors")
            for var, kind in comp.connectors:
                connector(cc, var, kind)
            if comp.parameters:
                pb = etree.SubElement(
                    etree.SubElement(ce, E["ssd"] + "ParameterBindings"),
                    E["ssd"] + "ParameterBinding",
                )
                pv = etree.SubElement(pb, E["ssd"] + "ParameterValues")
                ps = etree.SubElement(
                    pv, E["ssv"] + "ParameterSet", version="1.0", name=f"{comp.name} start values"
                )
                params = etree.SubElement(ps, E["ssv"] + "Parameters")
                for pname, value in comp.parameters:
                    pe = etree.SubElement(params, E["ssv"] + "Parameter", name=pname)
                    etree.SubElement(pe, E["ssv"] + "Real", value=repr(float(value)))
    rows: list[tuple[str | None, str, str | None, str, tuple[float, float] | None]] = []
    for part in parts:
        if system_connectors:
            rows += [(None, sc, comp, var, None) for sc, comp, var in part.inputs]
            rows += [(comp, var, None, sc, None) for sc, comp, var in part.outputs + part.states]
        rows += [(a, av, b, bv, (fa, off)) for a, av, b, bv, fa, off in part.links]
    if rows:
        conns = etree.SubElement(system, E["ssd"] + "Connections")
        for a, av, b, bv, lt in rows:
            attrs = {"startConnector": av, "endConnector": bv}
            if a is not None:
                attrs["startElement"] = a
            if b is not None:
                attrs["endElement"] = b
            ce = etree.SubElement(conns, E["ssd"] + "Connection", **attrs)
            if lt is not None and lt != (1.0, 0.0):
                etree.SubElement(
                    ce,
                    E["ssc"] + "LinearTransformation",
                    factor=repr(float(lt[0])),
                    offset=repr(float(lt[1])),
                )
    etree.SubElement(
        root,
        E["ssd"] + "DefaultExperiment",
        startTime="0.0",
        stopTime=repr(scenario.run.steps * scenario.run.Ts),
    )
    validate_xml(root, "SystemStructureDescription.xsd", f"exported {SSD_NAME}")
    for ps in root.iter(E["ssv"] + "ParameterSet"):
        validate_xml(ps, "SystemStructureParameterValues.xsd", f"exported {SSD_NAME}")
    return etree.tostring(root, xml_declaration=True, encoding="UTF-8", pretty_print=True)


def export_ssp(
    scenario: Scenario, out: str | Path, *, fmi_version: int = 2
) -> tuple[Path, tuple[ExportedParticipant, ...]]:
    """Write the scenario's plants as an SSP 1.0 archive at ``out`` (see the module docstring).

    Returns the written path and the participants (with their system connectors).
    The FMUs are built (or taken from the FMU cache) as ``bipform run`` builds them.
    """
    if fmi_version not in (2, 3):
        raise SspError(f"--fmi: expected 2 or 3, got {fmi_version!r}")
    out = Path(out)
    with tempfile.TemporaryDirectory(prefix="bipform-ssp-") as tmp:
        parts, sources = _plan(scenario, Path(tmp), fmi_version)
        xml = _ssd_xml(scenario, parts)
        variant = _ssd_xml(scenario, parts, system_connectors=False)
        out.parent.mkdir(parents=True, exist_ok=True)
        part_file = out.with_name(out.name + ".part")
        with zipfile.ZipFile(part_file, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr(zipfile.ZipInfo(SSD_NAME, _ZIP_DATE), xml, zipfile.ZIP_DEFLATED)
            zf.writestr(zipfile.ZipInfo(VARIANT_SSD, _ZIP_DATE), variant, zipfile.ZIP_DEFLATED)
            for p in parts:
                for comp in p.components:
                    info = zipfile.ZipInfo(comp.source, _ZIP_DATE)
                    zf.writestr(info, sources[comp.name].read_bytes(), zipfile.ZIP_STORED)
        part_file.replace(out)
    return out, tuple(parts)


def export_main(argv: Sequence[str] | None = None) -> int:
    """``bipform ssp export SPEC --out plants.ssp [--fmi 2|3]``; exit 0 / 1 / 2 (usage)."""
    ap = argparse.ArgumentParser(
        prog="bipform ssp export",
        description="Write the leader and every follower plant of a scenario as one SSP 1.0 "
        "archive (SystemStructure.ssd + the FMUs under resources/).",
    )
    ap.add_argument("spec", help="the scenario file (.toml)")
    ap.add_argument("--out", required=True, help="the .ssp file to write")
    ap.add_argument("--fmi", type=int, choices=[2, 3], default=2, help="FMI version of the FMUs")
    try:
        args = ap.parse_args(list(argv) if argv is not None else None)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else 2
    from ..spec import load_scenario

    try:
        sc = load_scenario(args.spec)
        path, comps = export_ssp(sc, args.out, fmi_version=args.fmi)
    except (BipformError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    n_conn = sum(len(p.connectors) for p in comps)
    n_comp = sum(len(p.components) for p in comps)
    print(
        f"wrote {path}: SSP 1.0, {n_comp} components (FMI {args.fmi}), {n_conn} system connectors"
    )
    for p in comps:
        ins = ", ".join(s for s, _, _ in p.inputs) or "-"
        outs = ", ".join(s for s, _, _ in p.outputs)
        srcs = ", ".join(c.source for c in p.components)
        print(f"  {p.name:<12} {srcs}  u: {ins}  y: {outs}")
    return 0
