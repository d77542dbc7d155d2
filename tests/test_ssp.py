"""SSP export and import: schema-valid archives that libcosim and fmpy load, bit-identical runs."""

from __future__ import annotations

import re
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
from bipform.orchestrator.master import build_plants, run
from bipform.orchestrator.spec import SpecError, load_scenario, loads_scenario
from bipform.orchestrator.ssp.parser import SspError, read_ssp, schema_dir
from bipform.orchestrator.ssp.writer import VARIANT_SSD, export_ssp
from bipform.orchestrator.transport import LocalTransport

pytestmark = [
    pytest.mark.fmu,
    pytest.mark.skipif(
        shutil.which("cc") is None and shutil.which("gcc") is None, reason="needs a C compiler"
    ),
]

ROOT = Path(__file__).resolve().parent.parent
SPECS = ROOT / "specs"
NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
}


class Recorder:
    def __init__(self):
        self.records = []
        self.result = None

    def start(self, info):
        self.info = info

    def step_complete(self, k, rec):
        assert k == len(self.records)
        self.records.append(rec)

    def finish(self, result):
        self.result = result


def stacked(records, key):
    return np.array([np.concatenate(getattr(r, key)) for r in records])


@pytest.fixture(scope="module")
def exported(tmp_path_factory, paper):
    out = tmp_path_factory.mktemp("ssp") / "plants.ssp"
    path, comps = export_ssp(paper, out, fmi_version=2)
    return path, comps


def _xsd(name):
    from lxml import etree

    return etree.XMLSchema(file=str(schema_dir() / name))


def _import_text(comps, ssp_name: str, *, text: str | None = None) -> str:
    """The paper example with every follower's plant taken from the exported SSP."""
    text = text or (SPECS / "paper_example.toml").read_text()
    for c in comps[1:]:
        line = f'name = "{c.name}"'
        assert line in text
        q = lambda names: "[" + ", ".join(f'"{s}"' for s, *_ in names) + "]"  # noqa: E731
        plant = (
            f'plant = {{ ssp = "{ssp_name}", inputs = {q(c.inputs)}, outputs = {q(c.outputs)}, '
            f'states = {q(c.states)}, model = "given" }}'
        )
        text = text.replace(line, line + "\n" + plant, 1)
    return text


# ---------------------------------------------------------------------------------- export


@pytest.mark.parametrize("fmi", [2, 3])
def test_export_is_schema_valid_and_fmpy_reads_it(paper, tmp_path, fmi):
    from fmpy.ssp.ssd import read_ssd
    from lxml import etree

    path, comps = export_ssp(paper, tmp_path / "plants.ssp", fmi_version=fmi)
    names = ["leader", *(f.name for f in paper.followers)]
    with zipfile.ZipFile(path) as zf:
        members = set(zf.namelist())
        assert {f"resources/{n}.fmu" for n in names} <= members
        ssd_schema = _xsd("SystemStructureDescription.xsd")
        ssv_schema = _xsd("SystemStructureParameterValues.xsd")
        for member in ("SystemStructure.ssd", VARIANT_SSD):
            root = etree.fromstring(zf.read(member))
            assert ssd_schema.validate(root), (member, ssd_schema.error_log)
            sets = root.findall(".//ssv:ParameterSet", namespaces=NS)
            assert len(sets) == len(names)
            for ps in sets:
                assert ssv_schema.validate(ps), ssv_schema.error_log
        variant = etree.fromstring(zf.read(VARIANT_SSD))
        assert variant.find("ssd:System/ssd:Connections", namespaces=NS) is None
    ssd = read_ssd(str(path), validate=True)  # fmpy's own reader and schema check
    assert [e.name for e in ssd.system.elements] == names
    # one system connector per u, y, x element, named after the participant
    want = []
    for c in comps:
        want += [s for s, *_ in c.connectors]
    assert [c.name for c in ssd.system.connectors] == want
    v1 = paper.followers[0]
    assert [c.name for c in ssd.system.connectors if c.name.startswith("vehicle1_u")] == [
        f"vehicle1_u{j}" for j in range(1, v1.m + 1)
    ]
    assert len(ssd.system.connections) == len(want)
    # the bindings hold the FMU's start values, every digit
    bound = {
        p.name: p.value
        for p in ssd.system.elements[1].parameterBindings[0].parameterValues[0].parameters
    }
    assert float(bound["Ts"]) == paper.run.Ts
    if fmi == 2:
        for i in range(v1.n):
            for j in range(v1.n):
                assert float(bound[f"A[{i + 1},{j + 1}]"]) == v1.A[i, j]
            assert float(bound[f"x0[{i + 1}]"]) == v1.x0[i]
        assert len(bound) == 1 + v1.n * v1.n + v1.n * v1.m + v1.p * v1.n + v1.p * v1.m + v1.n
    else:
        assert set(bound) == {"Ts"}  # SSP 1.0 parameters are scalars: arrays stay in the FMU


def _libcosim(ssd: Path, Ts: float):
    """libcosim's execution of an SSD: (execution, last-value observer, override
    manipulator, {slave: index}, {slave: {variable: reference}})."""
    cosim = pytest.importorskip("libcosimpy.CosimExecution")
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.ERROR)
    ex = cosim.CosimExecution.from_ssp_file(ssp_path=str(ssd), step_size=round(Ts * 1e9))
    observer = CosimObserver.create_last_value()
    ex.add_observer(observer)
    manip = CosimManipulator.create_override()
    ex.add_manipulator(manip)
    index = {s.name.decode(): s.index for s in ex.slave_infos()}
    refs = {
        name: {v.name.decode(): v.reference for v in ex.slave_variables(i)}
        for name, i in index.items()
    }
    return ex, observer, manip, index, refs


def _unzip(path: Path, folder: Path) -> Path:
    with zipfile.ZipFile(path) as zf:
        zf.extractall(folder)
    return folder


def test_libcosim_steps_the_export_bit_identical_to_bipforms_plants(paper, exported, tmp_path):
    path, comps = exported
    Ts_ns = round(paper.run.Ts * 1e9)
    ex, observer, manip, index, refs = _libcosim(
        _unzip(path, tmp_path / "unzipped") / VARIANT_SSD, paper.run.Ts
    )
    assert set(index) == {c.name for c in comps}

    parts = build_plants(paper, tmp_path / "fmus")
    plants = [parts.leader, *parts.followers]
    for p in plants:
        p.setup()
    rng = np.random.default_rng(4)
    K = 40
    got_cosim, got_own = [], []
    try:
        for k in range(K):
            us = [np.zeros(0)] + [rng.normal(size=f.m) for f in paper.followers]
            for c, u in zip(comps, us):
                if len(u):
                    vrs = [refs[comp][var] for _, comp, var in c.inputs]
                    assert manip.slave_real_values(index[c.name], vrs, [float(v) for v in u])
            assert ex.step(1)
            row_c, row_o = [], []
            for c, p, u in zip(comps, plants, us):
                vrs = [refs[c.name][var] for _, _, var in c.outputs + c.states]
                row_c.append(np.array(observer.last_real_values(index[c.name], vrs)))
                p.set_inputs(u)
                p.do_step(k)
                y, x = p.get()  # after the step, u(k) still applied: what libcosim observes
                row_o.append(np.concatenate([y, x]))
            got_cosim.append(np.concatenate(row_c))
            got_own.append(np.concatenate(row_o))
    finally:
        for p in plants:
            p.terminate()
    assert ex.status().current_time == K * Ts_ns
    A, B = np.array(got_cosim), np.array(got_own)
    assert A.shape == (K, sum(len(c.outputs) + len(c.states) for c in comps))
    assert np.max(np.abs(B)) > 1.0  # the inputs moved the plants
    assert np.array_equal(A, B), f"max difference {np.max(np.abs(A - B))}"


def test_libcosim_applies_the_exported_bindings(paper, exported, tmp_path):
    """Changing a bound start value in the SSD changes what libcosim simulates."""
    from lxml import etree

    path, _ = exported
    folder = _unzip(path, tmp_path / "unzipped")
    tree = etree.parse(str(folder / VARIANT_SSD))
    (value,) = tree.xpath(
        "//ssd:Component[@name='vehicle2']//ssv:Parameter[@name='x0[1]']/ssv:Real", namespaces=NS
    )
    value.set("value", "123.5")
    tree.write(str(folder / "Edited.ssd"), xml_declaration=True, encoding="UTF-8")
    ex, ob, _, index, refs = _libcosim(folder / "Edited.ssd", paper.run.Ts)
    idx = index["vehicle2"]
    assert ex.step(1)
    f = paper.followers[1]
    x0 = f.x0.copy()
    x0[0] = 123.5
    x1 = f.A @ x0  # u = 0
    assert ob.last_real_values(idx, [refs["vehicle2"]["x[1]"]]) == [x1[0]]


def test_export_cli(tmp_path, capsys):
    from bipform.orchestrator.cli import main

    out = tmp_path / "p.ssp"
    assert (
        main(["ssp", "export", str(SPECS / "paper_example.toml"), "--out", str(out), "--fmi", "3"])
        == 0
    )
    assert "7 components (FMI 3)" in capsys.readouterr().out
    doc = read_ssp(out)
    assert [c.name for c in doc.system.components][0] == "leader"
    assert main(["ssp", "export", str(SPECS / "paper_example.toml")]) == 2  # --out missing
    assert main(["ssp", "export", str(tmp_path / "none.toml"), "--out", str(out)]) == 1
    assert "error:" in capsys.readouterr().err


# ---------------------------------------------------------------------------------- import


def test_round_trip_paper_example_bit_identical(paper, exported, tmp_path):
    path, comps = exported
    shutil.copy(path, tmp_path / "plants.ssp")
    spec = tmp_path / "imported.toml"
    spec.write_text(_import_text(comps, "plants.ssp"))
    imported = load_scenario(spec)
    for f in imported.followers:
        assert f.fmu is not None and Path(f.fmu.path).name == f"{f.name}.fmu"
        assert "ssp" in Path(f.fmu.path).parts  # extracted from the archive, not rebuilt
        assert dict(f.fmu.parameters)["Ts"] == paper.run.Ts
    a, b = Recorder(), Recorder()
    ra = run(paper, transport=LocalTransport(), observers=[a], fmu_dir=tmp_path / "own")
    rb = run(imported, transport=LocalTransport(), observers=[b], fmu_dir=tmp_path / "imp")
    assert ra.status == rb.status == "ok", (ra.error, rb.error)
    assert len(a.records) == len(b.records) == paper.run.steps
    assert np.array_equal([r.r for r in a.records], [r.r for r in b.records])
    for key in ("x", "y", "u", "eta", "e"):
        assert np.array_equal(stacked(a.records, key), stacked(b.records, key)), key
    assert rb.converged


def _io(nx: int, indent: str = "          ") -> str:
    """Component connectors u[1..2], y[1..2], x[1..nx] (Real)."""
    rows = [("u", 2, "input"), ("y", 2, "output"), ("x", nx, "output")]
    return "".join(
        f'{indent}<ssd:Connector name="{v}[{j}]" kind="{k}"><ssc:Real /></ssd:Connector>\n'
        for v, n, k in rows
        for j in range(1, n + 1)
    )


_SYSTEM_CONNECTORS = (
    "    <ssd:Connectors>\n"
    + "".join(
        f'      <ssd:Connector name="{c}" kind="{k}"><ssc:Real /></ssd:Connector>\n'
        for c, k in (("ux", "input"), ("uy", "input"), ("px", "output"), ("py", "output"))
    )
    + "    </ssd:Connectors>\n"
)


def _fill(template: str) -> str:
    return (
        template.replace("{system_connectors}", _SYSTEM_CONNECTORS)
        .replace("{io_x4}", _io(4))
        .replace("{io_x2}", _io(2))
        .replace("{io}", _io(0))
    )


_OMS_SSD = """<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon"
  xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription"
  xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues"
  xmlns:ssm="http://ssp-standard.org/SSP1/SystemStructureParameterMapping"
  xmlns:ssb="http://ssp-standard.org/SSP1/SystemStructureSignalDictionary"
  xmlns:oms="https://raw.githubusercontent.com/OpenModelica/OMSimulator/master/schema/oms.xsd"
  name="vehicle" version="1.0">
  <ssd:System name="root">
{system_connectors}    <ssd:Elements>
      <ssd:Component name="body" type="application/x-fmu-sharedlibrary" source="resources/body.fmu">
        <ssd:Connectors>
{io_x4}        </ssd:Connectors>
        <ssd:ParameterBindings>
          <ssd:ParameterBinding source="resources/body.ssv" />
          <ssd:ParameterBinding>
            <ssd:ParameterValues>
              <ssv:ParameterSet version="1.0" name="parameters">
                <ssv:Parameters>
{inline}
                </ssv:Parameters>
              </ssv:ParameterSet>
            </ssd:ParameterValues>
          </ssd:ParameterBinding>
        </ssd:ParameterBindings>
      </ssd:Component>
    </ssd:Elements>
    <ssd:Connections>
      <ssd:Connection startElement="" startConnector="ux" endElement="body" endConnector="u[1]" />
      <ssd:Connection startConnector="uy" endElement="body" endConnector="u[2]" />
      <ssd:Connection startElement="body" startConnector="y[1]" endConnector="px" />
      <ssd:Connection startElement="body" startConnector="y[2]" endConnector="py"{transform}
    </ssd:Connections>
    <ssd:Annotations>
      <ssc:Annotation type="org.openmodelica">
        <oms:Annotations><oms:SimulationInformation><oms:FixedStepMaster description="oms-ma" stepSize="0.1" /></oms:SimulationInformation></oms:Annotations>
      </ssc:Annotation>
    </ssd:Annotations>
  </ssd:System>
  <ssd:DefaultExperiment startTime="0.000000" stopTime="15.000000">
    <ssd:Annotations>
      <ssc:Annotation type="org.openmodelica">
        <oms:Annotations><oms:SimulationInformation resultFile="vehicle_res.mat" loggingInterval="0.0" /></oms:Annotations>
      </ssc:Annotation>
    </ssd:Annotations>
  </ssd:DefaultExperiment>
</ssd:SystemStructureDescription>
"""

_OMS_SSD = _fill(_OMS_SSD)

_SSV = """<?xml version="1.0" encoding="UTF-8"?>
<ssv:ParameterSet xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues"
  version="1.0" name="body">
  <ssv:Parameters>
{params}
  </ssv:Parameters>
</ssv:ParameterSet>
"""


def _param(name, value):
    return f'<ssv:Parameter name="{name}"><ssv:Real value="{value!r}" /></ssv:Parameter>'


def _handmade_ssp(tmp_path, f, *, transform="/>", ssd=None, extra=()):
    """An SSP as OMSimulator writes one: a body FMU built with WRONG defaults whose true
    A, B (from an .ssv) and x0 (inline) come from the parameter bindings."""
    from bipform.fmus.builder import build_plant_fmu

    wrong = build_plant_fmu(
        tmp_path / "body.fmu",
        np.eye(f.n) * 0.5,
        np.zeros_like(f.B),
        f.C,
        f.D,
        np.zeros(f.n),
        0.1,
        model_name="body",
    )
    ab = [
        _param(f"{lab}[{i + 1},{j + 1}]", float(M[i, j]))
        for lab, M in (("A", f.A), ("B", f.B))
        for i in range(M.shape[0])
        for j in range(M.shape[1])
    ]
    x0 = [_param(f"x0[{i + 1}]", float(v)) for i, v in enumerate(f.x0)]
    out = tmp_path / "vehicle.ssp"
    text = ssd or _OMS_SSD.replace("{inline}", "\n".join(x0)).replace("{transform}", transform)
    with zipfile.ZipFile(out, "w") as zf:
        zf.writestr("SystemStructure.ssd", text)
        zf.writestr("resources/body.ssv", _SSV.replace("{params}", "\n".join(ab)))
        zf.write(wrong, "resources/body.fmu")
        for name, data in extra:
            zf.writestr(name, data)
    return out


_HANDMADE_PLANT = (
    'plant = { ssp = "vehicle.ssp", inputs = ["ux", "uy"], outputs = ["px", "py"], '
    'states = ["body.x[1]", "body.x[2]", "body.x[3]", "body.x[4]"], model = "given" }'
)


def test_handmade_omsimulator_style_ssp_imports_and_runs(paper, tmp_path):
    f = paper.followers[0]
    _handmade_ssp(tmp_path, f)
    text = (SPECS / "paper_example.toml").read_text()
    text = text.replace('name = "vehicle1"', 'name = "vehicle1"\n' + _HANDMADE_PLANT, 1)
    sc = loads_scenario(text, source="handmade.toml", base=tmp_path)
    ref = sc.followers[0].fmu
    assert ref.inputs == ("u[1]", "u[2]") and ref.outputs == ("y[1]", "y[2]")
    params = dict(ref.parameters)
    assert params["A[1,1]"] == f.A[0, 0] and params["x0[1]"] == f.x0[0]
    a, b = Recorder(), Recorder()
    ra = run(paper, transport=LocalTransport(), observers=[a], fmu_dir=tmp_path / "own", steps=60)
    rb = run(sc, transport=LocalTransport(), observers=[b], fmu_dir=tmp_path / "imp", steps=60)
    assert ra.status == rb.status == "ok", (ra.error, rb.error)
    # the FMU's own defaults (A = I/2, B = 0, x0 = 0) would give other numbers: the
    # bindings (.ssv then inline) were applied, so the run is the paper's, bit for bit
    for key in ("x", "y", "u", "e"):
        assert np.array_equal(stacked(a.records, key), stacked(b.records, key)), key


# ---------------------------------------------------------------------------------- errors


def _spec_with(tmp_path, plant=_HANDMADE_PLANT):
    text = (SPECS / "paper_example.toml").read_text()
    return text.replace('name = "vehicle1"', 'name = "vehicle1"\n' + plant, 1)


@pytest.mark.parametrize(
    ("edit", "expect"),
    [
        (
            {
                "transform": '><ssc:LinearTransformation factor="2.0" offset="0.5" /></ssd:Connection>'
            },
            ["Connection body.y[2] -> py", "LinearTransformation factor=2.0", "supported"],
        ),
        (
            {
                "transform": '><ssc:BooleanMappingTransformation><ssc:MapEntry source="true" target="false"/></ssc:BooleanMappingTransformation></ssd:Connection>'
            },
            ["ssc:BooleanMappingTransformation", "supported: ssc:LinearTransformation"],
        ),
    ],
)
def test_unsupported_connection_features_are_named(paper, tmp_path, edit, expect):
    _handmade_ssp(tmp_path, paper.followers[0], **edit)
    with pytest.raises(SpecError) as exc:
        loads_scenario(_spec_with(tmp_path), source="s.toml", base=tmp_path)
    msg = str(exc.value)
    assert msg.startswith("s.toml: followers[0].plant.ssp: ") and "vehicle.ssp" in msg
    for part in expect:
        assert part in msg


_SSM = (
    '<ssm:ParameterMapping xmlns:ssm="http://ssp-standard.org/SSP1/SystemStructureParameterMapping"'
    ' version="1.0"><ssm:MappingEntry source="k" target="A[1,1]"/></ssm:ParameterMapping>'
)


def _ssd_variant(old, new):
    assert old in _OMS_SSD
    return _OMS_SSD.replace(old, new).replace("{inline}", "").replace("{transform}", "/>")


@pytest.mark.parametrize(
    ("old", "new", "expect"),
    [
        (
            'name="vehicle" version="1.0"',
            'name="vehicle" version="2.0"',
            ["version='2.0'", "supported: SSP 1.0"],
        ),
        (
            '<ssd:System name="root">',
            "<ssd:System>",
            ["SystemStructureDescription.xsd", "line 9", "name"],
        ),
        (
            '<ssd:Connector name="px" kind="output"><ssc:Real /></ssd:Connector>',
            '<ssd:Connector name="px" kind="output"><ssc:Real unit="mm" /></ssd:Connector>',
            [],  # units only on one end: nothing to convert
        ),
        (
            'type="application/x-fmu-sharedlibrary" source="resources/body.fmu"',
            'type="application/x-ssp-package" source="resources/body.fmu"',
            ["Component 'body'", "application/x-ssp-package", "supported: FMU components"],
        ),
        (
            'source="resources/body.fmu"',
            'source="resources/body.fmu" implementation="ModelExchange"',
            ["implementation='ModelExchange' on an FMU that also has Co-Simulation"],
        ),
        (
            'source="resources/body.fmu"',
            'source="resources/body.fmu" implementation="ScheduledExecution"',
            [
                "SystemStructureDescription.xsd",
                "attribute 'implementation'",
                "'ScheduledExecution'",
            ],
        ),
        (
            '<ssd:ParameterBinding source="resources/body.ssv" />',
            '<ssd:ParameterBinding source="resources/body.ssv"><ssd:ParameterMapping source="resources/m.ssm"/></ssd:ParameterBinding>',
            ["ParameterMapping is not supported", "supported: ParameterValues"],
        ),
        (
            '<ssd:ParameterBinding source="resources/body.ssv" />',
            '<ssd:ParameterBinding source="resources/missing.ssv" />',
            ["resources/missing.ssv", "no such file in the archive"],
        ),
    ],
)
def test_unsupported_or_invalid_ssd_is_named(paper, tmp_path, old, new, expect):
    ssd = _ssd_variant(old, new)
    _handmade_ssp(tmp_path, paper.followers[0], ssd=ssd, extra=[("resources/m.ssm", _SSM)])
    if not expect:
        sc = loads_scenario(_spec_with(tmp_path), source="s.toml", base=tmp_path)
        assert sc.followers[0].fmu.outputs == ("y[1]", "y[2]")
        return
    with pytest.raises(SpecError) as exc:
        loads_scenario(_spec_with(tmp_path), source="s.toml", base=tmp_path)
    msg = str(exc.value)
    assert "vehicle.ssp" in msg and "SystemStructure.ssd" in msg or "resources/" in msg
    for part in expect:
        assert part in msg, msg


def test_unit_conversion_is_refused(paper, tmp_path):
    ssd = _ssd_variant(
        '<ssd:Connector name="px" kind="output"><ssc:Real /></ssd:Connector>',
        '<ssd:Connector name="px" kind="output"><ssc:Real unit="mm" /></ssd:Connector>',
    ).replace(
        '<ssd:Connector name="y[1]" kind="output"><ssc:Real /></ssd:Connector>',
        '<ssd:Connector name="y[1]" kind="output"><ssc:Real unit="m" /></ssd:Connector>',
    )
    _handmade_ssp(tmp_path, paper.followers[0], ssd=ssd)
    with pytest.raises(SpecError, match=r"unit conversion 'mm' -> 'm' is not supported"):
        loads_scenario(_spec_with(tmp_path), source="s.toml", base=tmp_path)
    suppressed = ssd.replace(
        'endConnector="px" />', 'endConnector="px" suppressUnitConversion="true" />'
    )
    _handmade_ssp(tmp_path, paper.followers[0], ssd=suppressed)
    loads_scenario(_spec_with(tmp_path), source="s.toml", base=tmp_path)


def test_mapping_errors_name_the_connector(paper, tmp_path):
    _handmade_ssp(tmp_path, paper.followers[0])
    bad = _HANDMADE_PLANT.replace('"ux"', '"speed"')
    with pytest.raises(
        SpecError, match=r"no system connector 'speed' \(system connectors: ux, uy, px, py"
    ):
        loads_scenario(_spec_with(tmp_path, bad), source="s.toml", base=tmp_path)
    swapped = _HANDMADE_PLANT.replace('inputs = ["ux", "uy"]', 'inputs = ["px", "uy"]')
    with pytest.raises(
        SpecError, match=r"System Connector 'px'.*kind='output', mapped as an input"
    ):
        loads_scenario(_spec_with(tmp_path, swapped), source="s.toml", base=tmp_path)
    both = _spec_with(tmp_path).replace(
        _HANDMADE_PLANT,
        _HANDMADE_PLANT + '\nfmu = { path = "x.fmu", inputs = ["a"], outputs = ["b", "c"] }',
    )
    with pytest.raises(SpecError, match="either fmu or plant"):
        loads_scenario(both, source="s.toml", base=tmp_path)


def test_two_exported_components_make_one_plant_system(paper, exported, tmp_path):
    """y1 from vehicle1 and y2 from vehicle2 of the exported SSP: a two-FMU plant system
    (every system input that reaches the two FMUs must be mapped)."""
    path, _ = exported
    shutil.copy(path, tmp_path / "plants.ssp")
    plant = (
        'plant = { ssp = "plants.ssp", inputs = ["vehicle1_u1", "vehicle2_u2"], '
        'outputs = ["vehicle1_y1", "vehicle2_y2"], model = "identify" }'
    )
    text = _spec_with(tmp_path, plant)
    with pytest.raises(SpecError, match="the system input 'vehicle1_u2' drives vehicle1.u"):
        loads_scenario(text, source="s.toml", base=tmp_path)
    text = text.replace('"vehicle2_u2"]', '"vehicle1_u2", "vehicle2_u1", "vehicle2_u2"]')
    for key in ("A", "B", "C", "D", "x0"):  # an identified plant has no model in the spec
        text = re.sub(rf"(name = \"vehicle1\"[\s\S]*?)\n{key} = [^\n]*", r"\1", text, count=1)
    sc = loads_scenario(text, source="s.toml", base=tmp_path)
    system = sc.followers[0].fmu.system
    assert [c.name for c in system.components] == ["vehicle1", "vehicle2"]
    assert [str(p) for p in system.inputs] == [
        "vehicle1.u[1]",
        "vehicle1.u[2]",
        "vehicle2.u[1]",
        "vehicle2.u[2]",
    ]
    assert [str(p) for p in system.outputs] == ["vehicle1.y[1]", "vehicle2.y[2]"]
    assert system.connections == ()


# --------------------------------------------------------------------- several FMUs, one follower

_F = 0.5  # the LinearTransformation factor on actuator -> body
_AA = 0.5  # the actuator's lag: xa+ = 0.5 xa + 0.5 u, ya = xa


def _system_model(f):
    """The composite model of actuator -> (factor) -> body, state [xa; xv]."""
    Aa, Ba, Ca = _AA * np.eye(2), (1 - _AA) * np.eye(2), np.eye(2)
    A = np.block([[Aa, np.zeros((2, f.n))], [_F * f.B @ Ca, f.A]])
    B = np.vstack([Ba, np.zeros((f.n, 2))])
    C = np.hstack([np.zeros((f.p, 2)), f.C])
    return A, B, C, np.zeros((f.p, 2)), np.concatenate([np.zeros(2), f.x0])


def _system_fmus(tmp_path, f):
    from bipform.fmus.builder import build_plant_fmu

    act = build_plant_fmu(
        tmp_path / "act.fmu",
        _AA * np.eye(2),
        (1 - _AA) * np.eye(2),
        np.eye(2),
        np.zeros((2, 2)),
        np.zeros(2),
        0.1,
        model_name="act",
    )
    body = build_plant_fmu(
        tmp_path / "body.fmu", f.A, f.B, f.C, f.D, np.zeros(f.n), 0.1, model_name="body"
    )
    return act, body


def _model_toml(A, B, C, D, x0):
    def rows(M):
        return "[" + ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in M) + "]"

    return (
        f"A = {rows(A)}\nB = {rows(B)}\nC = {rows(C)}\nD = {rows(D)}\n"
        f"x0 = [{', '.join(repr(float(v)) for v in x0)}]\n"
    )


def _with_vehicle1(text_follower: str) -> str:
    """The paper example with vehicle1's table replaced (its delta kept)."""
    text = (SPECS / "paper_example.toml").read_text()
    start = text.index('name = "vehicle1"')
    end = text.index("[[followers]]", start)
    block = text[start:end]
    delta = next(line for line in block.splitlines() if line.startswith("delta"))
    return text[:start] + 'name = "vehicle1"\n' + delta + "\n" + text_follower + "\n" + text[end:]


_STATES = '["act.x[1]", "act.x[2]", "body.x[1]", "body.x[2]", "body.x[3]", "body.x[4]"]'

_SYS_SSD = """<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon"
  xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription"
  xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues"
  name="vehicle" version="1.0">
  <ssd:System name="root">
{system_connectors}    <ssd:Elements>
      <ssd:Component name="act" type="application/x-fmu-sharedlibrary" source="resources/act.fmu">
        <ssd:Connectors>
{io_x2}        </ssd:Connectors>
      </ssd:Component>
      <ssd:Component name="body" type="application/x-fmu-sharedlibrary" source="resources/body.fmu">
        <ssd:Connectors>
{io}          {body_x}
        </ssd:Connectors>
        <ssd:ParameterBindings>
          <ssd:ParameterBinding source="resources/body.ssv" />
        </ssd:ParameterBindings>
      </ssd:Component>
    </ssd:Elements>
    <ssd:Connections>
      <ssd:Connection startConnector="ux" endElement="act" endConnector="u[1]" />
      <ssd:Connection startConnector="uy" endElement="act" endConnector="u[2]" />
      <ssd:Connection startElement="act" startConnector="y[1]" endElement="body" endConnector="u[1]">
        <ssc:LinearTransformation factor="{factor}" />
      </ssd:Connection>
      <ssd:Connection startElement="body" startConnector="u[2]" endElement="act" endConnector="y[2]">
        <ssc:LinearTransformation factor="{factor}" />
      </ssd:Connection>
      <ssd:Connection startElement="body" startConnector="y[1]" endConnector="px" />
      <ssd:Connection startElement="body" startConnector="y[2]" endConnector="py" />
      {extra}
    </ssd:Connections>
  </ssd:System>
</ssd:SystemStructureDescription>
"""


_SYS_SSD = _fill(_SYS_SSD)


def _system_ssp(tmp_path, f, *, extra="", edit=None):
    act, body = _system_fmus(tmp_path, f)
    body_x = "".join(
        f'<ssd:Connector name="x[{i + 1}]" kind="output"><ssc:Real /></ssd:Connector>'
        for i in range(f.n)
    )
    ssd = (
        _SYS_SSD.replace("{body_x}", body_x).replace("{factor}", repr(_F)).replace("{extra}", extra)
    )
    if edit is not None:
        ssd = edit(ssd)
    ssv = _SSV.replace(
        "{params}", "\n".join(_param(f"x0[{i + 1}]", float(v)) for i, v in enumerate(f.x0))
    )
    out = tmp_path / "vehicle.ssp"
    with zipfile.ZipFile(out, "w") as zf:
        zf.writestr("SystemStructure.ssd", ssd)
        zf.writestr("resources/body.ssv", ssv)
        zf.write(act, "resources/act.fmu")
        zf.write(body, "resources/body.fmu")
    return out


def _toml_system(f, *, offset: float = 0.0) -> str:
    """vehicle1 as actuator -> body in the TOML system form (model given)."""
    A, B, C, D, x0 = _system_model(f)
    x0_body = ", ".join(f'"x0[{i + 1}]" = {float(v)!r}' for i, v in enumerate(f.x0))
    off = f", offset = {offset!r}" if offset else ""
    return _with_vehicle1(
        _model_toml(A, B, C, D, x0) + 'fmu = { components = [{ name = "act", path = "act.fmu" }, '
        f'{{ name = "body", path = "body.fmu", parameters = {{ {x0_body} }} }}], '
        f'connections = [{{ from = "act.y[1]", to = "body.u[1]", factor = 0.5{off} }}, '
        '{ from = "act.y[2]", to = "body.u[2]", factor = 0.5 }], '
        'inputs = ["act.u[1]", "act.u[2]"], outputs = ["body.y[1]", "body.y[2]"], '
        f'states = {_STATES}, model = "given" }}'
    )


def _ssp_system(f, ssp: str, part=None) -> str:
    """vehicle1 from an SSP: the hand-made one (ux, uy, ...) or an export's participant."""
    A, B, C, D, x0 = _system_model(f)
    if part is None:
        mapping = f'inputs = ["ux", "uy"], outputs = ["px", "py"], states = {_STATES}'
    else:
        q = lambda names: "[" + ", ".join(f'"{s}"' for s, *_ in names) + "]"  # noqa: E731
        mapping = (
            f"inputs = {q(part.inputs)}, outputs = {q(part.outputs)}, states = {q(part.states)}"
        )
    return _with_vehicle1(
        _model_toml(A, B, C, D, x0) + f'plant = {{ ssp = "{ssp}", {mapping}, model = "given" }}'
    )


def test_toml_and_ssp_plant_systems_give_bit_identical_runs(paper, tmp_path):
    """Two FMUs (actuator -> factor 0.5 -> body) as vehicle1: the TOML system form and the
    SSP form of the same system run bit for bit alike, and match the numpy reference."""
    from bipform.agents.control.design import design
    from bipform.agents.control.refsim import simulate

    f = paper.followers[0]
    n = f.n + 2
    _system_ssp(tmp_path, f)
    toml_form = _toml_system(f)
    ssp_form = _ssp_system(f, "vehicle.ssp")
    sc_t = loads_scenario(toml_form, source="toml.toml", base=tmp_path)
    sc_s = loads_scenario(ssp_form, source="ssp.toml", base=tmp_path)
    sys_t, sys_s = sc_t.followers[0].fmu.system, sc_s.followers[0].fmu.system
    assert sys_s is not None and sys_s.order == ("act", "body")
    assert [(str(c.src), str(c.dst), c.factor) for c in sys_s.connections] == [
        ("act.y[1]", "body.u[1]", 0.5),
        ("act.y[2]", "body.u[2]", 0.5),  # written body -> act in the SSD: oriented by kind
    ]
    assert dict(sys_s.components[1].parameters)["x0[1]"] == f.x0[0]
    assert sys_t.inputs == sys_s.inputs and sys_t.outputs == sys_s.outputs
    K = 80
    a, b = Recorder(), Recorder()
    ra = run(sc_t, transport=LocalTransport(), observers=[a], steps=K, fmu_dir=tmp_path / "t")
    rb = run(sc_s, transport=LocalTransport(), observers=[b], steps=K, fmu_dir=tmp_path / "s")
    assert ra.status == rb.status == "ok", (ra.error, rb.error)
    for key in ("x", "y", "u", "eta", "e"):
        assert np.array_equal(stacked(a.records, key), stacked(b.records, key)), key
    # the TOML system exported to SSP and imported back: the same run again
    _, parts = export_ssp(sc_t, tmp_path / "exported.ssp")
    v1 = parts[1]
    assert [c.name for c in v1.components] == ["vehicle1_act", "vehicle1_body"]
    assert v1.links == (
        ("vehicle1_act", "y[1]", "vehicle1_body", "u[1]", 0.5, 0.0),
        ("vehicle1_act", "y[2]", "vehicle1_body", "u[2]", 0.5, 0.0),
    )
    from fmpy.ssp.ssd import read_ssd

    read_ssd(str(tmp_path / "exported.ssp"), validate=True)
    back = _ssp_system(f, "exported.ssp", v1)
    sc_b = loads_scenario(back, source="back.toml", base=tmp_path)
    assert [c.name for c in sc_b.followers[0].fmu.system.components] == [
        "vehicle1_act",
        "vehicle1_body",
    ]
    c = Recorder()
    rc = run(sc_b, transport=LocalTransport(), observers=[c], steps=K, fmu_dir=tmp_path / "b")
    assert rc.status == "ok", rc.error
    for key in ("x", "y", "u", "eta", "e"):
        assert np.array_equal(stacked(a.records, key), stacked(c.records, key)), key
    tr = simulate(sc_s, design(sc_s, "state"), K)
    y = stacked(b.records, "y")
    assert np.max(np.abs(y - tr.y.reshape(K, -1))) <= 1e-9 * max(1.0, np.max(np.abs(y)))
    x1 = np.array([r.x[0] for r in b.records])
    assert np.max(np.abs(x1 - tr.x[:, :n])) <= 1e-9 * max(1.0, np.max(np.abs(x1)))


def test_algebraic_loop_in_an_ssp_is_refused_by_name(paper, tmp_path):
    f = paper.followers[0]
    loop = (
        '<ssd:Connection startElement="body" startConnector="y[1]" endElement="act" '
        'endConnector="u[1]" />'
    )
    _system_ssp(
        tmp_path,
        f,
        edit=lambda t: t.replace(
            '<ssd:Connection startConnector="ux" endElement="act" endConnector="u[1]" />', loop
        ),
    )
    plant = (
        'plant = { ssp = "vehicle.ssp", inputs = ["uy"], outputs = ["px", "py"], model = "given" }'
    )
    with pytest.raises(SpecError) as exc:
        loads_scenario(_spec_with(tmp_path, plant), source="s.toml", base=tmp_path)
    msg = str(exc.value)
    assert "vehicle.ssp: SystemStructure.ssd: Connections:" in msg
    assert "act -> body -> act" in msg or "body -> act -> body" in msg
    assert "supported: connections without algebraic loops" in msg


def test_unmapped_system_input_into_the_plant_is_refused(paper, tmp_path):
    _system_ssp(tmp_path, paper.followers[0])
    plant = (
        'plant = { ssp = "vehicle.ssp", inputs = ["ux"], outputs = ["px", "py"], model = "given" }'
    )
    with pytest.raises(SpecError, match=r"the system input 'uy' drives act.u\[2\]"):
        loads_scenario(_spec_with(tmp_path, plant), source="s.toml", base=tmp_path)


def test_reader_errors(tmp_path):
    bad = tmp_path / "x.ssp"
    bad.write_text("not a zip")
    with pytest.raises(SspError, match="not an SSP archive"):
        read_ssp(bad)
    with zipfile.ZipFile(bad, "w") as zf:
        zf.writestr("other.ssd", "<a/>")
    with pytest.raises(SspError, match="has no SystemStructure.ssd"):
        read_ssp(bad)
    with zipfile.ZipFile(bad, "w") as zf:
        zf.writestr("SystemStructure.ssd", "<a>")
    with pytest.raises(SspError, match="not well-formed XML"):
        read_ssp(bad)


def test_plant_tables_follow_the_json_schema(exported):
    import json

    import tomllib

    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads((SPECS / "scenario.schema.json").read_text())
    v = jsonschema.Draft202012Validator(schema)
    _, comps = exported
    text = _import_text(comps, "plants.ssp")
    assert list(v.iter_errors(tomllib.loads(text))) == []
    head, _, tail = text.replace('model = "given" }', 'model = "identify" }').partition(
        "[[followers]]"
    )
    for key in ("A", "B", "C", "D", "x0"):  # an identified plant has no model in the spec
        tail = re.sub(rf"\n{key} = [^\n]*", "", tail)
    identify = head + "[[followers]]" + tail
    assert list(v.iter_errors(tomllib.loads(identify))) == []
    bad = text.replace(
        'plant = { ssp = "plants.ssp", ', 'plant = { ssp = "plants.ssp", fmu = 1, ', 1
    )
    assert any("fmu" in e.message for e in v.iter_errors(tomllib.loads(bad)))
    no_model = re.sub(r"\nA = [^\n]*", "", text, count=1)  # model "given" needs A
    assert list(v.iter_errors(tomllib.loads(no_model)))


def test_fmi3_round_trip_bit_identical(paper, tmp_path):
    """FMI 3 plants: export (u[1] element connectors of the array u), import, same run."""
    _, comps = export_ssp(paper, tmp_path / "plants3.ssp", fmi_version=3)
    sc = loads_scenario(_import_text(comps, "plants3.ssp"), source="s.toml", base=tmp_path)
    assert sc.followers[0].fmu.inputs == ("u[1]", "u[2]")
    a, b = Recorder(), Recorder()
    K = 40
    ra = run(
        paper,
        transport=LocalTransport(),
        observers=[a],
        steps=K,
        fmu_dir=tmp_path / "a",
        fmi_version=3,
    )
    rb = run(
        sc,
        transport=LocalTransport(),
        observers=[b],
        steps=K,
        fmu_dir=tmp_path / "b",
        fmi_version=3,
    )
    assert ra.status == rb.status == "ok", (ra.error, rb.error)
    for key in ("x", "y", "u", "eta", "e"):
        assert np.array_equal(stacked(a.records, key), stacked(b.records, key)), key


def test_model_exchange_component_runs_with_cvode(tmp_path):
    """implementation="ModelExchange" on an ME-only FMU: integrated like the fmu = {...} form."""
    pytest.importorskip("pythonfmu3")
    from bipform.orchestrator.plants.me import MePlant
    from bipform.orchestrator.plants.thirdparty import follower_plant
    from pythonfmu3 import FmuBuilder

    me = Path(FmuBuilder.build_FMU(ROOT / "tests" / "thirdparty" / "osc_me.py", dest=tmp_path))
    ssd = f"""<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription xmlns:ssc="{NS["ssc"]}" xmlns:ssd="{NS["ssd"]}" name="osc" version="1.0">
  <ssd:System name="root">
    <ssd:Elements>
      <ssd:Component name="osc" source="resources/osc.fmu" implementation="ModelExchange">
        <ssd:Connectors>
          <ssd:Connector name="F1" kind="input"><ssc:Real /></ssd:Connector>
          <ssd:Connector name="F2" kind="input"><ssc:Real /></ssd:Connector>
          <ssd:Connector name="p1" kind="output"><ssc:Real /></ssd:Connector>
          <ssd:Connector name="p2" kind="output"><ssc:Real /></ssd:Connector>
        </ssd:Connectors>
      </ssd:Component>
    </ssd:Elements>
  </ssd:System>
</ssd:SystemStructureDescription>
"""
    with zipfile.ZipFile(tmp_path / "osc.ssp", "w") as zf:
        zf.writestr("SystemStructure.ssd", ssd)
        zf.write(me, "resources/osc.fmu")
    text = (SPECS / "paper_example.toml").read_text()
    head, _, tail = text.partition("[[followers]]")
    follower = (
        'name = "osc"\ndelta = [0.0, 0.0]\n'
        'plant = { ssp = "osc.ssp", inputs = ["osc.F1", "osc.F2"], '
        'outputs = ["osc.p1", "osc.p2"], model = "identify" }\n\n'
    )
    sc = loads_scenario(
        head + "[[followers]]\n" + follower + "[[followers]]" + tail.split("[[followers]]", 1)[1],
        source="s.toml",
        base=tmp_path,
    )
    f = sc.followers[0]
    ssp_plant = follower_plant(f, 0.1, states=False)
    own = MePlant(me, "osc", inputs=["F1", "F2"], outputs=["p1", "p2"], Ts=0.1)
    assert isinstance(ssp_plant, MePlant)
    rng = np.random.default_rng(2)
    ys = {"ssp": [], "own": []}
    for p in (ssp_plant, own):
        p.setup()
    try:
        for k in range(15):
            u = rng.normal(size=2)
            for key, p in (("ssp", ssp_plant), ("own", own)):
                p.set_inputs(u)
                ys[key].append(p.get_outputs())
                p.do_step(k)
    finally:
        for p in (ssp_plant, own):
            p.terminate()
    assert np.max(np.abs(ys["own"])) > 0.01
    assert np.array_equal(ys["ssp"], ys["own"])


def test_connector_that_is_no_fmu_variable_is_named(paper, tmp_path):
    ssd = _ssd_variant('name="y[2]" kind="output"', 'name="pos_y" kind="output"').replace(
        'startConnector="y[2]" endConnector="py"', 'startConnector="pos_y" endConnector="py"'
    )
    _handmade_ssp(tmp_path, paper.followers[0], ssd=ssd)
    with pytest.raises(SpecError, match=r"Component 'body' Connector 'pos_y'.*no variable 'pos_y'"):
        loads_scenario(_spec_with(tmp_path), source="s.toml", base=tmp_path)


def test_libcosim_steps_an_exported_plant_system_like_bipform(paper, tmp_path):
    """actuator -> (0.5 u + 0.25) -> body exported: libcosim applies the LinearTransformation
    and steps the two FMUs bit for bit like bipform's SystemPlant; importing the export back
    gives the same connections (factor and offset)."""
    from bipform.orchestrator.plants.thirdparty import follower_plant

    f = paper.followers[0]
    _system_fmus(tmp_path, f)
    text = _toml_system(f, offset=0.25)
    sc = loads_scenario(text, source="t.toml", base=tmp_path)
    path, parts = export_ssp(sc, tmp_path / "e.ssp")
    ex, ob, manip, idx, refs = _libcosim(_unzip(path, tmp_path / "x") / VARIANT_SSD, paper.run.Ts)
    plant = follower_plant(sc.followers[0], paper.run.Ts)
    plant.setup()
    rng = np.random.default_rng(1)
    got_c, got_b = [], []
    try:
        for k in range(30):
            u = rng.normal(size=2)
            act = refs["vehicle1_act"]
            assert manip.slave_real_values(
                idx["vehicle1_act"], [act["u[1]"], act["u[2]"]], [float(v) for v in u]
            )
            assert ex.step(1)
            body = refs["vehicle1_body"]
            got_c.append(
                ob.last_real_values(idx["vehicle1_body"], [body[f"x[{i}]"] for i in range(1, 5)])
            )
            plant.set_inputs(u)
            plant.do_step(k)
            got_b.append(plant.get()[1][2:])  # state [xa; xv]: the body's part
    finally:
        plant.terminate()
    Xc, Xb = np.array(got_c), np.array(got_b)
    assert np.max(np.abs(Xb[:, 2:])) > 0.1  # the inputs and the offset moved the body
    assert np.array_equal(Xc, Xb), f"max difference {np.max(np.abs(Xc - Xb))}"
    back = _ssp_system(f, "e.ssp", parts[1])
    sysb = loads_scenario(back, source="b.toml", base=tmp_path).followers[0].fmu.system
    assert [(str(c.src), str(c.dst), c.factor, c.offset) for c in sysb.connections] == [
        ("vehicle1_act.y[1]", "vehicle1_body.u[1]", 0.5, 0.25),
        ("vehicle1_act.y[2]", "vehicle1_body.u[2]", 0.5, 0.0),
    ]


def test_missing_archive_fails_when_the_plants_are_built(paper, exported, tmp_path):
    """A log's embedded spec parses where the .ssp is not (verify needs only the spec); a
    run fails naming the missing archive."""
    _, comps = exported
    sc = loads_scenario(_import_text(comps, "plants.ssp"), source="s.toml", base=tmp_path)
    ref = sc.followers[0].fmu
    assert ref.path == str(tmp_path / "plants.ssp") and ref.inputs == ("vehicle1_u1", "vehicle1_u2")
    from bipform.errors import BipformError

    with pytest.raises(BipformError, match=r"follower vehicle1: FMU file not found: .*plants\.ssp"):
        run(sc, transport=LocalTransport(), steps=2, fmu_dir=tmp_path / "f")


def test_system_level_binding_with_prefix_overrides_the_component(paper, tmp_path):
    """A system binding with prefix="body." targets the component; the higher level wins."""
    f = paper.followers[0]
    x0 = "\n".join(_param(f"x0[{i + 1}]", 9.0) for i in range(f.n))  # wrong, overridden
    system_set = (
        '<ssd:ParameterBindings><ssd:ParameterBinding prefix="body."><ssd:ParameterValues>'
        '<ssv:ParameterSet version="1.0" name="system"><ssv:Parameters>'
        + "".join(_param(f"x0[{i + 1}]", float(v)) for i, v in enumerate(f.x0))
        + "</ssv:Parameters></ssv:ParameterSet></ssd:ParameterValues></ssd:ParameterBinding>"
        "</ssd:ParameterBindings>\n    <ssd:Elements>"
    )
    ssd = (
        _OMS_SSD.replace("{inline}", x0)
        .replace("{transform}", "/>")
        .replace("<ssd:Elements>", system_set, 1)
    )
    _handmade_ssp(tmp_path, f, ssd=ssd)
    sc = loads_scenario(_spec_with(tmp_path), source="s.toml", base=tmp_path)
    params = sc.followers[0].fmu.parameters
    assert [v for k, v in params if k == "x0[1]"] == [f.x0[0]]  # the last binding wins
    a, b = Recorder(), Recorder()
    assert (
        run(
            paper, transport=LocalTransport(), observers=[a], steps=20, fmu_dir=tmp_path / "a"
        ).status
        == "ok"
    )
    assert (
        run(sc, transport=LocalTransport(), observers=[b], steps=20, fmu_dir=tmp_path / "b").status
        == "ok"
    )
    assert np.array_equal(stacked(a.records, "x"), stacked(b.records, "x"))
    bad = ssd.replace('prefix="body."', 'prefix="wheel."')
    _handmade_ssp(tmp_path, f, ssd=bad)
    with pytest.raises(SpecError, match=r"parameter 'wheel.x0\[1\]' names no component"):
        loads_scenario(_spec_with(tmp_path), source="s.toml", base=tmp_path)


def test_check_cli(paper, exported, tmp_path, capsys):
    from bipform.orchestrator.cli import main

    path, _ = exported
    assert main(["ssp", "check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "SSP 1.0" in out and "7 components, 54 system connectors, 54 connections" in out
    assert "vehicle1       resources/vehicle1.fmu  (CoSimulation; 2 input, 6 output" in out
    bad = tmp_path / "bad.ssp"
    bad.write_text("no zip")
    assert main(["ssp", "check", str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "bad.ssp: not an SSP archive" in err
    assert main(["ssp", "check"]) == 2
    assert main(["ssp"]) == 2
