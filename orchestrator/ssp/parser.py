"""Read and validate SSP files (System Structure and Parameterization, Modelica Association).

An ``.ssp`` is a zip archive holding ``SystemStructure.ssd`` (the system: components,
connectors, connections, parameter bindings), the FMUs under ``resources/`` and optional
``.ssv`` parameter sets. :func:`read_ssp` reads one in three passes:

1. the XML is parsed with lxml (a real XML parser) and validated against the SSP 1.0 XML
   Schemas that fmpy ships (``fmpy/ssp/schema/``): the SSD against
   ``SystemStructureDescription.xsd``, every parameter set (inline or ``.ssv``) against
   ``SystemStructureParameterValues.xsd`` (the SSD schema accepts any content there);
2. fmpy's reader (:func:`fmpy.ssp.ssd.read_ssd`) builds the element tree: components, their
   connectors and parameter bindings, the system's connectors and connections;
3. a second pass over the same lxml tree adds what fmpy's reader leaves out: each
   connector's type and unit, each connection's ``ssc:LinearTransformation`` (fmpy looks for
   it in the wrong namespace) and ``suppressUnitConversion``, a component's
   ``implementation``, nested systems, signal dictionaries and parameter mappings (recorded
   so that :mod:`~bipform.orchestrator.ssp.loader` can refuse them by name).

Every error is an :class:`SspError` whose message names the file, the element (with its line
in the SSD where there is one) and what is supported.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ...errors import BipformError

__all__ = [
    "SspError",
    "SspConnector",
    "SspParameter",
    "SspComponent",
    "SspConnection",
    "SspSystem",
    "SspDocument",
    "NS",
    "SSD_NAME",
    "FMU_TYPE",
    "read_ssp",
    "validate_xml",
    "schema_dir",
]

SSD_NAME = "SystemStructure.ssd"
#: the MIME type of an FMU component (the SSP default when ``type`` is absent)
FMU_TYPE = "application/x-fmu-sharedlibrary"
SUPPORTED_VERSIONS = ("1.0",)
NS = {
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssm": "http://ssp-standard.org/SSP1/SystemStructureParameterMapping",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "ssb": "http://ssp-standard.org/SSP1/SystemStructureSignalDictionary",
}
_TYPES = ("Real", "Integer", "Boolean", "String", "Enumeration", "Binary")


class SspError(BipformError, ValueError):
    """An SSP file cannot be read or uses a part bipform does not support.

    The message names the file, the element and what is supported.
    """


@dataclass(frozen=True)
class SspConnector:
    """A connector of the system or of a component (``kind``: input, output, parameter, ...)."""

    name: str
    kind: str
    type: str = "Real"
    unit: str | None = None
    line: int = 0


@dataclass(frozen=True)
class SspParameter:
    """One parameter value of a binding (``type`` Real / Integer / Boolean / String / ...)."""

    name: str
    type: str
    value: str
    unit: str | None = None


@dataclass(frozen=True)
class SspComponent:
    """An ``ssd:Component``: an FMU (``source`` inside the archive) and its bindings.

    ``parameters``: every binding's values in document order, each name with its binding's
    ``prefix`` prepended (a later value of the same name wins).
    ``mappings``: how many ``ssd:ParameterMapping`` elements its bindings carry.
    """

    name: str
    source: str
    type: str
    implementation: str
    connectors: tuple[SspConnector, ...]
    parameters: tuple[SspParameter, ...] = ()
    mappings: int = 0
    line: int = 0

    def connector(self, name: str) -> SspConnector | None:
        for c in self.connectors:
            if c.name == name:
                return c
        return None


@dataclass(frozen=True)
class SspConnection:
    """An ``ssd:Connection``; ``None`` as an element is the enclosing system itself.

    ``factor`` / ``offset``: its ``ssc:LinearTransformation`` (1 and 0 without one);
    ``transformation``: the kind of transformation element (``""`` without one).
    """

    start_element: str | None
    start_connector: str
    end_element: str | None
    end_connector: str
    factor: float = 1.0
    offset: float = 0.0
    transformation: str = ""
    suppress_unit_conversion: bool = False
    line: int = 0

    def label(self) -> str:
        a = (
            f"{self.start_element}.{self.start_connector}"
            if self.start_element
            else (self.start_connector)
        )
        b = f"{self.end_element}.{self.end_connector}" if self.end_element else self.end_connector
        return f"Connection {a} -> {b} (line {self.line})"


@dataclass(frozen=True)
class SspSystem:
    """The top-level ``ssd:System``.

    ``subsystems`` / ``signal_dictionaries``: names of nested systems and signal dictionary
    references among its elements (read, not supported by the loader); ``parameters``: the
    system's own bindings (hierarchical names ``Component.variable``, often by ``prefix``).
    """

    name: str
    connectors: tuple[SspConnector, ...]
    components: tuple[SspComponent, ...]
    connections: tuple[SspConnection, ...]
    subsystems: tuple[str, ...] = ()
    signal_dictionaries: tuple[str, ...] = ()
    parameters: tuple[SspParameter, ...] = ()

    def connector(self, name: str) -> SspConnector | None:
        for c in self.connectors:
            if c.name == name:
                return c
        return None

    def component(self, name: str) -> SspComponent | None:
        for c in self.components:
            if c.name == name:
                return c
        return None


@dataclass(frozen=True)
class SspDocument:
    """A read and validated SSP archive."""

    path: str
    version: str
    name: str
    system: SspSystem
    generation_tool: str = ""
    start_time: float | None = None
    stop_time: float | None = None
    members: tuple[str, ...] = ()

    def where(self, element: str, line: int = 0) -> str:
        """``file: SystemStructure.ssd line N: element`` for an error message."""
        at = f" line {line}" if line else ""
        return f"{self.path}: {SSD_NAME}{at}: {element}"


def schema_dir() -> Path:
    """fmpy's SSP 1.0 XML Schema folder."""
    import fmpy.ssp.ssd

    return Path(fmpy.ssp.ssd.__file__).resolve().parent / "schema"


_SCHEMAS: dict[str, Any] = {}


def _schema(name: str) -> Any:
    from lxml import etree

    if name not in _SCHEMAS:
        _SCHEMAS[name] = etree.XMLSchema(file=str(schema_dir() / name))
    return _SCHEMAS[name]


def validate_xml(root: Any, schema: str, where: str) -> None:
    """Validate an lxml element against one of fmpy's SSP schemas; raise on the first errors.

    ``where`` names the file (and member) in the message.
    """
    xsd = _schema(schema)
    if xsd.validate(root):
        return
    errs = [f"line {e.line}: {e.message}" for e in list(xsd.error_log)[:3]]
    more = len(xsd.error_log) - len(errs)
    raise SspError(
        f"{where}: not valid against the SSP 1.0 schema {schema}: "
        + "; ".join(errs)
        + (f" (+{more} more)" if more > 0 else "")
    )


def _parse(data: bytes, where: str) -> Any:
    from lxml import etree

    try:
        return etree.fromstring(data, parser=etree.XMLParser(resolve_entities=False))
    except etree.XMLSyntaxError as exc:
        raise SspError(f"{where}: not well-formed XML: {exc}") from None


def _q(prefix: str, tag: str) -> str:
    return f"{{{NS[prefix]}}}{tag}"


def _connectors(el: Any) -> tuple[SspConnector, ...]:
    out = []
    for c in el.findall("ssd:Connectors/ssd:Connector", namespaces=NS):
        typ, unit = "Real", None
        for t in _TYPES:
            te = c.find(f"ssc:{t}", namespaces=NS)
            if te is not None:
                typ, unit = t, te.get("unit")
                break
        out.append(
            SspConnector(
                name=c.get("name", ""),
                kind=c.get("kind", ""),
                type=typ,
                unit=unit,
                line=c.sourceline or 0,
            )
        )
    return tuple(out)


def _parameter_set(ps: Any, where: str) -> list[SspParameter]:
    validate_xml(ps, "SystemStructureParameterValues.xsd", where)
    out = []
    for p in ps.findall("ssv:Parameters/ssv:Parameter", namespaces=NS):
        for t in _TYPES:
            te = p.find(f"ssv:{t}", namespaces=NS)
            if te is not None:
                out.append(
                    SspParameter(
                        name=p.get("name", ""),
                        type=t,
                        value=te.get("value", ""),
                        unit=te.get("unit"),
                    )
                )
                break
    return out


def _bindings(el: Any, doc_path: str, zf: zipfile.ZipFile) -> tuple[list[SspParameter], int]:
    """Every binding's parameter values (prefix prepended) and the number of mappings."""
    params: list[SspParameter] = []
    mappings = 0
    for b in el.findall("ssd:ParameterBindings/ssd:ParameterBinding", namespaces=NS):
        prefix = b.get("prefix", "")
        line = b.sourceline or 0
        sets: list[SspParameter] = []
        src = b.get("source")
        if src is not None:
            member = src[2:] if src.startswith("./") else src
            where = f"{doc_path}: {member} (ParameterBinding source, {SSD_NAME} line {line})"
            if member not in zf.namelist():
                raise SspError(
                    f"{doc_path}: {SSD_NAME} line {line}: ParameterBinding source={src!r}: no "
                    "such file in the archive (supported: .ssv files inside the .ssp, relative "
                    "to its root)"
                )
            sets += _parameter_set(_parse(zf.read(member), where), where)
        for ps in b.findall("ssd:ParameterValues/ssv:ParameterSet", namespaces=NS):
            where = f"{doc_path}: {SSD_NAME} line {ps.sourceline}: inline ssv:ParameterSet"
            sets += _parameter_set(ps, where)
        for pm in b.findall("ssd:ParameterMapping", namespaces=NS):
            mappings += 1
            msrc = pm.get("source")
            if msrc is not None:
                member = msrc[2:] if msrc.startswith("./") else msrc
                where = f"{doc_path}: {member} (ParameterMapping source, {SSD_NAME} line {line})"
                if member not in zf.namelist():
                    raise SspError(f"{where}: no such file in the archive")
                validate_xml(
                    _parse(zf.read(member), where), "SystemStructureParameterMapping.xsd", where
                )
        for p in sets:
            name = p.name
            name = prefix + name  # SSP: the prefix is prepended to every name of the source
            params.append(SspParameter(name=name, type=p.type, value=p.value, unit=p.unit))
    return params, mappings


def _connections(system: Any) -> tuple[SspConnection, ...]:
    out = []
    for c in system.findall("ssd:Connections/ssd:Connection", namespaces=NS):
        factor, offset, kind = 1.0, 0.0, ""
        for child in c:
            tag = child.tag if isinstance(child.tag, str) else ""
            if tag.startswith(f"{{{NS['ssc']}}}") and tag.endswith("Transformation"):
                kind = tag.split("}")[1]
                if kind == "LinearTransformation":
                    factor = float(child.get("factor", "1.0"))
                    offset = float(child.get("offset", "0.0"))
        out.append(
            SspConnection(
                start_element=c.get("startElement") or None,  # "" is the system too
                start_connector=c.get("startConnector", ""),
                end_element=c.get("endElement") or None,
                end_connector=c.get("endConnector", ""),
                factor=factor,
                offset=offset,
                transformation=kind,
                suppress_unit_conversion=c.get("suppressUnitConversion", "false") in ("true", "1"),
                line=c.sourceline or 0,
            )
        )
    return tuple(out)


def read_ssp(path: str | Path) -> SspDocument:
    """Read and validate an ``.ssp`` archive (see the module docstring).

    Raises
    ------
    SspError
        The file is not a zip, has no ``SystemStructure.ssd``, is not well-formed, is not
        valid against the SSP 1.0 schemas, declares another SSP version than 1.0, or a
        referenced ``.ssv`` is missing or invalid.
    """
    from fmpy.ssp.ssd import Component
    from fmpy.ssp.ssd import read_ssd as fmpy_read_ssd

    p = Path(path)
    label = str(path)
    if not p.is_file():
        raise SspError(f"{label}: SSP file not found")
    if not zipfile.is_zipfile(p):
        raise SspError(f"{label}: not an SSP archive (a .ssp is a zip file)")
    with zipfile.ZipFile(p) as zf:
        members = tuple(zf.namelist())
        if SSD_NAME not in members:
            raise SspError(f"{label}: the archive has no {SSD_NAME} at its root")
        root = _parse(zf.read(SSD_NAME), f"{label}: {SSD_NAME}")
        if root.tag != _q("ssd", "SystemStructureDescription"):
            raise SspError(
                f"{label}: {SSD_NAME}: root element {root.tag!r} is not "
                f"ssd:SystemStructureDescription (supported: SSP 1.0, namespace {NS['ssd']})"
            )
        version = root.get("version", "")
        if version not in SUPPORTED_VERSIONS:
            raise SspError(
                f"{label}: {SSD_NAME} line {root.sourceline}: SystemStructureDescription "
                f"version={version!r} (supported: SSP {', '.join(SUPPORTED_VERSIONS)})"
            )
        validate_xml(root, "SystemStructureDescription.xsd", f"{label}: {SSD_NAME}")
        system = root.find("ssd:System", namespaces=NS)
        comps_xml = system.findall("ssd:Elements/ssd:Component", namespaces=NS)
        comp_params = [_bindings(c, label, zf) for c in comps_xml]
        sys_params, _ = _bindings(system, label, zf)
    try:
        # schema already checked (and the .ssv sets): fmpy builds the element tree
        ssd = fmpy_read_ssd(str(p), validate=False)
    except Exception as exc:  # noqa: BLE001 - fmpy raises bare Exception / KeyError types
        raise SspError(f"{label}: fmpy cannot read {SSD_NAME}: {exc}") from None
    fsys = ssd.system
    fcomps = [e for e in fsys.elements if isinstance(e, Component)]
    components = []
    for fc, cx, (params, nmap) in zip(fcomps, comps_xml, comp_params, strict=True):
        conns = _connectors(cx)
        assert [c.name for c in conns] == [c.name for c in fc.connectors]
        components.append(
            SspComponent(
                name=fc.name,
                source=fc.source or "",
                type=fc.type or FMU_TYPE,
                implementation=cx.get("implementation", "any"),
                connectors=conns,
                parameters=tuple(params),
                mappings=nmap,
                line=cx.sourceline or 0,
            )
        )
    connections = _connections(system)
    assert len(connections) == len(fsys.connections)
    de = root.find("ssd:DefaultExperiment", namespaces=NS)
    return SspDocument(
        path=label,
        version=version,
        name=ssd.name or "",
        system=SspSystem(
            name=fsys.name or "",
            connectors=_connectors(system),
            components=tuple(components),
            connections=connections,
            subsystems=tuple(
                s.get("name", "") for s in system.findall("ssd:Elements/ssd:System", namespaces=NS)
            ),
            signal_dictionaries=tuple(
                s.get("name", "")
                for s in system.findall("ssd:Elements/ssd:SignalDictionaryReference", namespaces=NS)
            ),
            parameters=tuple(sys_params),
        ),
        generation_tool=root.get("generationTool", ""),
        start_time=float(de.get("startTime")) if de is not None and de.get("startTime") else None,
        stop_time=float(de.get("stopTime")) if de is not None and de.get("stopTime") else None,
        members=members,
    )


def summary(doc: SspDocument) -> str:
    """The readable listing ``bipform ssp check`` prints."""
    s = doc.system
    lines = [
        f"SSP          {doc.path}  (SSP {doc.version}, name {doc.name!r}"
        + (f", generated by {doc.generation_tool})" if doc.generation_tool else ")"),
        f"system       {s.name!r}: {len(s.components)} components, {len(s.connectors)} system "
        f"connectors, {len(s.connections)} connections",
    ]
    for c in s.components:
        kinds: dict[str, int] = {}
        for cc in c.connectors:
            kinds[cc.kind] = kinds.get(cc.kind, 0) + 1
        conn = ", ".join(f"{v} {k}" for k, v in kinds.items()) or "no connectors"
        lines.append(
            f"  {c.name:<14} {c.source}  ({c.implementation}; {conn}; "
            f"{len(c.parameters)} parameter values)"
        )
    ins = [c.name for c in s.connectors if c.kind == "input"]
    outs = [c.name for c in s.connectors if c.kind == "output"]
    lines.append(f"inputs       {', '.join(ins) or '-'}")
    lines.append(f"outputs      {', '.join(outs) or '-'}")
    lt = [c for c in s.connections if c.transformation]
    if lt:
        lines.append(f"transforms   {len(lt)} connections carry a transformation")
    if s.subsystems or s.signal_dictionaries:
        lines.append(
            f"not run      nested systems: {', '.join(s.subsystems) or '-'}; signal "
            f"dictionaries: {', '.join(s.signal_dictionaries) or '-'}"
        )
    return "\n".join(lines)


def check_main(argv: list[str] | None = None) -> int:
    """``bipform ssp check FILE.ssp``: exit 0 valid and readable, 1 not, 2 usage error."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(
        prog="bipform ssp check",
        description="Read an .ssp with lxml, validate it against the SSP 1.0 schemas fmpy ships, "
        "and list its components, connectors and connections.",
    )
    ap.add_argument("ssp", help="the .ssp archive")
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else 2
    try:
        doc = read_ssp(args.ssp)
    except SspError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(summary(doc))
    return 0
