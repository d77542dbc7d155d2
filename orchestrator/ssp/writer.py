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

__all__ = ["ExportedComponent", "export_ssp", "export_main", "connector_name", "VARIANT_SSD"]

#: the variant SSD without system connectors (see the module docstring)
VARIANT_SSD = "ComponentsOnly.ssd"

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


@dataclass(frozen=True)
class ExportedComponent:
    """One component of an exported system and its system connectors, in u, y, x order.

    ``inputs`` / ``outputs`` / ``states``: (system connector, FMU variable) pairs.
    """

    name: str
    source: str
    inputs: tuple[tuple[str, str], ...]
    outputs: tuple[tuple[str, str], ...]
    states: tuple[tuple[str, str], ...]
    parameters: tuple[tuple[str, float], ...]


def connector_name(participant: str, role: str, j: int) -> str:
    """The system connector of element j (1-based) of ``role`` (u, y, x) of a participant."""
    return f"{participant}_{role}{j}"


def _elements(md, role: str, count: int) -> list[str]:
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


def _plan(
    scenario: Scenario, fmu_dir: Path, fmi_version: int
) -> list[tuple[ExportedComponent, Path]]:
    import fmpy

    from ..master import build_plants

    parts = build_plants(scenario, fmu_dir, fmi_version=fmi_version)
    paths = {info.participant: Path(info.path) for info in parts.fmus}
    plan = []
    ld = scenario.leader
    rows: list[tuple[str, int, int, int, object]] = [("leader", 0, ld.p, ld.h, None)]
    for f in scenario.followers:
        rows.append((f.name, f.m, f.p, f.n, f.fmu))
    seen: set[str] = set()
    for name, m, p, n, ref in rows:
        path = paths[name]
        md = fmpy.read_model_description(str(path), validate=False)
        if ref is None:
            ins = _elements(md, "u", m)
            outs = _elements(md, "y", p)
            sts = _elements(md, "x", n)
            params = _start_parameters(md)
        else:
            ins, outs, sts = list(ref.inputs), list(ref.outputs), list(ref.states)  # type: ignore[attr-defined]
            params = list(ref.parameters)  # type: ignore[attr-defined]
        comp = ExportedComponent(
            name=name,
            source=f"resources/{name}.fmu",
            inputs=tuple((connector_name(name, "u", j), v) for j, v in enumerate(ins, 1)),
            outputs=tuple((connector_name(name, "y", j), v) for j, v in enumerate(outs, 1)),
            states=tuple((connector_name(name, "x", j), v) for j, v in enumerate(sts, 1)),
            parameters=tuple(params),
        )
        for sc, _ in comp.inputs + comp.outputs + comp.states:
            if sc in seen:
                raise SspError(
                    f"{scenario.source or scenario.name}: system connector {sc!r} would be "
                    "written twice (two participants' names collide); rename a follower"
                )
            seen.add(sc)
        plan.append((comp, path))
    return plan


def _ssd_xml(
    scenario: Scenario, comps: Sequence[ExportedComponent], *, system_connectors: bool = True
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
        description=f"the plants of {scenario.name}: the leader and {len(comps) - 1} followers",
    )

    def connector(parent, name: str, kind: str) -> None:
        c = etree.SubElement(parent, E["ssd"] + "Connector", name=name, kind=kind)
        etree.SubElement(c, E["ssc"] + "Real")

    if system_connectors:
        sys_conns = etree.SubElement(system, E["ssd"] + "Connectors")
        for comp in comps:
            for sc, _ in comp.inputs:
                connector(sys_conns, sc, "input")
            for sc, _ in comp.outputs + comp.states:
                connector(sys_conns, sc, "output")
    elements = etree.SubElement(system, E["ssd"] + "Elements")
    for comp in comps:
        ce = etree.SubElement(
            elements,
            E["ssd"] + "Component",
            name=comp.name,
            type=FMU_TYPE,
            source=comp.source,
            implementation="CoSimulation",
        )
        cc = etree.SubElement(ce, E["ssd"] + "Connectors")
        for _, var in comp.inputs:
            connector(cc, var, "input")
        for _, var in comp.outputs + comp.states:
            connector(cc, var, "output")
        if comp.parameters:
            pb = etree.SubElement(
                etree.SubElement(ce, E["ssd"] + "ParameterBindings"), E["ssd"] + "ParameterBinding"
            )
            pv = etree.SubElement(pb, E["ssd"] + "ParameterValues")
            ps = etree.SubElement(
                pv, E["ssv"] + "ParameterSet", version="1.0", name=f"{comp.name} start values"
            )
            params = etree.SubElement(ps, E["ssv"] + "Parameters")
            for pname, value in comp.parameters:
                pe = etree.SubElement(params, E["ssv"] + "Parameter", name=pname)
                etree.SubElement(pe, E["ssv"] + "Real", value=repr(float(value)))
    if system_connectors:
        conns = etree.SubElement(system, E["ssd"] + "Connections")
        for comp in comps:
            for sc, var in comp.inputs:
                etree.SubElement(
                    conns,
                    E["ssd"] + "Connection",
                    startConnector=sc,
                    endElement=comp.name,
                    endConnector=var,
                )
            for sc, var in comp.outputs + comp.states:
                etree.SubElement(
                    conns,
                    E["ssd"] + "Connection",
                    startElement=comp.name,
                    startConnector=var,
                    endConnector=sc,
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
) -> tuple[Path, tuple[ExportedComponent, ...]]:
    """Write the scenario's plants as an SSP 1.0 archive at ``out`` (see the module docstring).

    Returns the written path and the components (with their system connectors).
    The FMUs are built (or taken from the FMU cache) as ``bipform run`` builds them.
    """
    if fmi_version not in (2, 3):
        raise SspError(f"--fmi: expected 2 or 3, got {fmi_version!r}")
    out = Path(out)
    with tempfile.TemporaryDirectory(prefix="bipform-ssp-") as tmp:
        plan = _plan(scenario, Path(tmp), fmi_version)
        comps = [c for c, _ in plan]
        xml = _ssd_xml(scenario, comps)
        variant = _ssd_xml(scenario, comps, system_connectors=False)
        out.parent.mkdir(parents=True, exist_ok=True)
        part = out.with_name(out.name + ".part")
        with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr(zipfile.ZipInfo(SSD_NAME, _ZIP_DATE), xml, zipfile.ZIP_DEFLATED)
            zf.writestr(zipfile.ZipInfo(VARIANT_SSD, _ZIP_DATE), variant, zipfile.ZIP_DEFLATED)
            for comp, path in plan:
                info = zipfile.ZipInfo(comp.source, _ZIP_DATE)
                zf.writestr(info, path.read_bytes(), zipfile.ZIP_STORED)
        part.replace(out)
    return out, tuple(comps)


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
    n_conn = sum(len(c.inputs) + len(c.outputs) + len(c.states) for c in comps)
    print(
        f"wrote {path}: SSP 1.0, {len(comps)} components (FMI {args.fmi}), "
        f"{n_conn} system connectors"
    )
    for c in comps:
        ins = ", ".join(s for s, _ in c.inputs) or "-"
        outs = ", ".join(s for s, _ in c.outputs)
        print(f"  {c.name:<12} {c.source}  u: {ins}  y: {outs}")
    return 0
