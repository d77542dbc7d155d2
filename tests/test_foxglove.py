"""The formation in Foxglove: the scene channel's geometry, Foxglove's own TypeScript MCAP
reader and JSON Schemas on real logs (Node), and ``bipform run --live`` to a Foxglove
WebSocket protocol client over a real Zenoh run."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from bipform.agents.control.design import design
from bipform.agents.control.refsim import simulate
from bipform.orchestrator.log.foxglove import (
    DEFAULT_TRAIL,
    GROUP_COLORS,
    LINK_COLORS,
    SCENE_TOPIC,
    FormationScene,
    SceneGeometry,
)
from bipform.orchestrator.log.mcaplog import LogError, McapLogger, read_log
from bipform.orchestrator.log.testing import (
    records_from_trajectory,
    refsim_run_info,
    rewrite_log,
    write_refsim_log,
)
from mcap.reader import make_reader

NODE_DIR = Path(__file__).parent / "node"
STEPS = 40


def _scenes(path):
    """[(log_time, sequence, scene dict)] of a log's /formation/scene, in file order."""
    with open(path, "rb") as fh:
        return [
            (m.log_time, m.sequence, json.loads(m.data))
            for _, _, m in make_reader(fh).iter_messages(topics=[SCENE_TOPIC])
        ]


def _color(rgba):
    return {"r": rgba[0], "g": rgba[1], "b": rgba[2], "a": rgba[3]}


def _xyz(p):
    return np.array([p["x"], p["y"], p["z"]])


# ----------------------------------------------------------------------- scene geometry


def test_the_scene_draws_the_formation_of_the_reference_simulation(tmp_path, paper):
    """Every step's scene puts vehicle i at y_i(k), the leader at y_r(k), its mirror at
    -y_r(k), each group's polygon through d_i y_r(k) + delta_i, the signed links between
    the right vertices in the colour of their sign, and the trail of the last outputs."""
    d = design(paper)
    tr = simulate(paper, d, STEPS)
    path = write_refsim_log(tmp_path / "s.mcap", paper, steps=STEPS)
    scenes = _scenes(path)
    assert [s for _, s, _ in scenes] == list(range(STEPS))
    Ts_ns = round(paper.run.Ts * 1e9)
    assert [t for t, _, _ in scenes] == [k * Ts_ns for k in range(STEPS)]
    Cr = np.asarray(paper.leader.C, dtype=float)
    dd = d.graph.d
    for k, (_, _, sc) in enumerate(scenes):
        ents = {e["id"]: e for e in sc["entities"]}
        yr = Cr @ tr.r[k]
        assert all(e["frame_id"] == "formation" for e in ents.values())
        assert all(
            e["timestamp"] == {"sec": k // 10, "nsec": (k % 10) * 100_000_000}
            for e in ents.values()
        )
        np.testing.assert_allclose(
            _xyz(ents["leader"]["cubes"][0]["pose"]["position"])[:2], yr, rtol=1e-6, atol=1e-9
        )
        np.testing.assert_allclose(
            _xyz(ents["leader/mirror"]["cubes"][0]["pose"]["position"])[:2],
            -yr,
            rtol=1e-6,
            atol=1e-9,
        )
        pos = {}
        for i in range(1, paper.N + 1):
            v = ents[f"vehicle/{i}"]
            sign = int(dd[i - 1])
            p = _xyz(v["spheres"][0]["pose"]["position"])
            np.testing.assert_allclose(p[:2], tr.y[k, i - 1], rtol=1e-6, atol=1e-9)
            assert p[2] == 0.0
            assert v["spheres"][0]["color"] == _color(GROUP_COLORS[sign])
            assert {m["key"]: m["value"] for m in v["metadata"]}["group"] == f"{sign:+d}"
            trail = np.array([_xyz(q)[:2] for q in v["lines"][0]["points"]])
            n = min(k + 1, DEFAULT_TRAIL)
            np.testing.assert_allclose(trail, tr.y[k + 1 - n : k + 1, i - 1], rtol=1e-6, atol=1e-9)
            pos[i] = p
        pos[0] = _xyz(ents["leader"]["cubes"][0]["pose"]["position"])
        for sign, key in ((1, "formation/+"), (-1, "formation/-")):
            members = [i for i in range(1, paper.N + 1) if dd[i - 1] == sign]
            loop = ents[key]["lines"][0]
            assert loop["type"] == 1  # LINE_LOOP
            got = sorted(tuple(np.round(_xyz(q)[:2], 5)) for q in loop["points"])
            want = sorted(
                tuple(np.round(sign * yr + np.asarray(paper.followers[i - 1].delta), 5))
                for i in members
            )
            assert got == want
        segs = {1: [], -1: []}
        for line in ents["links"]["lines"]:
            assert line["type"] == 2  # LINE_LIST
            sign = 1 if line["color"] == _color(LINK_COLORS[1]) else -1
            assert line["color"] == _color(LINK_COLORS[sign])
            pts = [_xyz(q) for q in line["points"]]
            segs[sign] += list(zip(pts[0::2], pts[1::2]))
        for sign in (1, -1):
            want = [(lk.src, lk.dst) for lk in paper.links if np.sign(lk.weight) == sign]
            assert len(segs[sign]) == len(want)
            for (a, b), (j, i) in zip(segs[sign], want):
                np.testing.assert_allclose(a, pos[j], rtol=1e-6, atol=1e-9)
                np.testing.assert_allclose(b, pos[i], rtol=1e-6, atol=1e-9)
    assert {-1, 1} <= {int(np.sign(lk.weight)) for lk in paper.links}


def test_error_norms_are_those_of_the_reference_simulation(tmp_path, paper_output):
    d = design(paper_output)
    tr = simulate(paper_output, d, STEPS)
    path = write_refsim_log(tmp_path / "e.mcap", paper_output, steps=STEPS)
    with open(path, "rb") as fh:
        msgs = [
            (m.sequence, json.loads(m.data))
            for _, _, m in make_reader(fh).iter_messages(topics=["/formation/errors"])
        ]
    assert [s for s, _ in msgs] == list(range(STEPS))
    e = np.array([m["e"] for _, m in msgs])
    obs = np.array([m["observer"] for _, m in msgs])
    np.testing.assert_allclose(e, np.linalg.norm(tr.e, axis=2), rtol=1e-12, atol=0)
    want = np.linalg.norm(tr.eta - d.graph.d[None, :, None] * tr.r[:, None, :], axis=2)
    np.testing.assert_allclose(obs, want, rtol=1e-12, atol=1e-300)
    assert obs[-1].max() < 1e-3 * obs[0].max()  # the observers converge (Theorem 1)


def test_non_finite_outputs_skip_the_scene_and_say_so(tmp_path, paper):
    from bipform.orchestrator.log.mcaplog import McapLogger
    from bipform.orchestrator.observers import RunResult, StepRecord

    d = design(paper)
    recs = records_from_trajectory(paper, d, simulate(paper, d, 6))
    recs[3] = StepRecord(**{**recs[3].__dict__, "y": [np.array([np.nan, 1.0])] + recs[3].y[1:]})
    path = tmp_path / "nan.mcap"
    with McapLogger(path) as lg:
        lg.start(refsim_run_info(paper, d, steps=6))
        for rec in recs:
            lg.step_complete(rec.k, rec)
        lg.finish(RunResult("ok", 6))
    assert [s for _, s, _ in _scenes(path)] == [0, 1, 2, 4, 5]
    log = read_log(path)
    assert log.views["/formation/scene"] == 5 and not log.truncated
    with open(path, "rb") as fh:
        events = [
            json.loads(m.data)
            for _, _, m in make_reader(fh).iter_messages(topics=["/formation/events"])
        ]
    assert any(
        e["level"] == 3 and e["message"].startswith("step 3: an output is not finite")
        for e in events
    )
    assert math.isnan(log.agent(1, "y")[3, 0])  # the record itself is untouched


@pytest.mark.parametrize("steps, fail_at", [(STEPS, None), (STEPS, 23)])
def test_scene_every_n_steps_keeps_the_last_and_every_other_view_per_step(
    tmp_path, paper, steps, fail_at
):
    """scene_every=4: scenes at k = 0, 4, 8, ... and at the last logged step (the run's last,
    or the last complete step of a run that failed); each is the every-step log's scene of
    that step, byte for byte (the trails follow every step); the error norms stay per step."""
    full = write_refsim_log(tmp_path / "every.mcap", paper, steps=steps, fail_at=fail_at)
    some = write_refsim_log(
        tmp_path / "some.mcap", paper, steps=steps, fail_at=fail_at, scene_every=4
    )
    last = (fail_at or steps) - 1
    want = sorted({*range(0, last + 1, 4), last})
    with open(full, "rb") as fa, open(some, "rb") as fb:
        a = {m.sequence: m for _, _, m in make_reader(fa).iter_messages(topics=[SCENE_TOPIC])}
        b = [m for _, _, m in make_reader(fb).iter_messages(topics=[SCENE_TOPIC])]
    assert [m.sequence for m in b] == want
    for m in b:
        assert m.data == a[m.sequence].data and m.log_time == a[m.sequence].log_time
    log = read_log(some)
    assert log.views["/formation/scene"] == len(want)
    assert log.views["/formation/errors"] == last + 1
    assert log.complete_steps() == last + 1
    with pytest.raises(LogError, match="scene_every: expected at least 1 step, got 0"):
        McapLogger(tmp_path / "x.mcap", scene_every=0)


def test_scene_options_are_checked(paper):
    d = design(paper)
    with pytest.raises(ValueError, match="trail"):
        FormationScene(SceneGeometry.of(paper, d), trail=0)
    with pytest.raises(ValueError, match="payload"):
        FormationScene(SceneGeometry.of(paper, d)).payload()


# ------------------------------------------------------------------- Node: Foxglove's reader


@pytest.fixture(scope="session")
def node_project():
    """tests/node with its node_modules (``npm ci`` from the lockfile when missing)."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are not installed: the Foxglove reader/schema tests need them")
    if not (NODE_DIR / "node_modules" / ".package-lock.json").exists():
        for _ in range(2):  # a fresh machine: one retry for a flaky registry
            proc = subprocess.run(
                [npm, "ci", "--no-audit", "--no-fund", "--prefer-offline"],
                cwd=NODE_DIR,
                capture_output=True,
                text=True,
                timeout=900,
            )
            if proc.returncode == 0:
                break
        assert proc.returncode == 0, f"npm ci in {NODE_DIR} failed:\n{proc.stdout}\n{proc.stderr}"
    return node


def _validate(node, path):
    proc = subprocess.run(
        [node, str(NODE_DIR / "validate_log.mjs"), str(path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.stdout, proc.stderr
    return proc.returncode, json.loads(proc.stdout)


def _assert_valid(node, path, steps):
    rc, out = _validate(node, path)
    assert rc == 0 and out["problems"] == [], out["problems"]
    topics = out["topics"]
    assert topics["/formation/scene"]["schema"] == "foxglove.SceneUpdate"
    assert topics["/formation/scene"]["sequences"] == list(range(steps))
    assert topics["/formation/events"]["schema"] == "foxglove.Log"
    assert topics["/formation/events"]["count"] >= 2  # start, verdict
    assert all(t["invalid"] == 0 for t in topics.values())
    # the signal channels are read by the same reader, every step
    assert topics["/agent/1/e"]["count"] == steps
    return out


def test_foxglove_reader_validates_every_message_of_a_law_50_log(
    node_project, tmp_path, paper_output
):
    path = write_refsim_log(tmp_path / "out.mcap", paper_output, steps=STEPS)
    out = _assert_valid(node_project, path, STEPS)
    assert out["topics"]["/agent/1/xhat"]["count"] == STEPS


def test_foxglove_reader_rejects_a_scene_foxglove_could_not_draw(node_project, tmp_path, paper):
    """The check can fail: a scene entity without its ``lines`` and a line of an unknown type
    are named by the validator."""
    src = write_refsim_log(tmp_path / "s.mcap", paper, steps=8)

    def edit(topic, payload):
        if topic == SCENE_TOPIC and payload.get("entities"):
            if payload["entities"][0]["timestamp"]["nsec"] == 300_000_000:
                del payload["entities"][0]["lines"]
            if payload["entities"][0]["timestamp"]["nsec"] == 500_000_000:
                payload["entities"][4]["lines"][0]["type"] = 7
        return payload

    bad = rewrite_log(src, tmp_path / "bad.mcap", message=edit)
    rc, out = _validate(node_project, bad)
    assert rc == 1
    assert out["topics"]["/formation/scene"]["invalid"] == 2
    assert any("must have required property 'lines'" in p for p in out["problems"]), out["problems"]
    assert any("/type" in p for p in out["problems"]), out["problems"]


# ------------------------------------------------------------------ live: a real Zenoh run

LIVE_STEPS = 60  # the paper example converges (max |e_i| < 1e-6) from step 45


@pytest.fixture(scope="module")
def live_run(node_project, tmp_path_factory, specs_dir):
    """``bipform run --live`` of the paper's example (FMUs, one Zenoh peer per agent) with a
    Foxglove WebSocket client subscribed before step 0; Ctrl-C once the client has seen the
    final state sent again."""
    from bipform.orchestrator.transports.zenoh import free_port

    tmp = tmp_path_factory.mktemp("live")
    port = free_port()
    log = tmp / "live.mcap"
    env = dict(os.environ)
    bip = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bipform.orchestrator.cli",
            "run",
            str(specs_dir / "paper_example.toml"),
            "--steps",
            str(LIVE_STEPS),
            "--out",
            str(log),
            "--no-progress",
            "--fmu-dir",
            str(tmp / "fmus"),
            "--live",
            f"127.0.0.1:{port}",
            "--live-rate",
            "0",
            "--live-wait",
            "300",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        client = None
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and bip.poll() is None:
            # the server is up once the FMUs are built; retry until the client connects
            client = subprocess.run(
                [node_project, str(NODE_DIR / "live_client.mjs"), f"ws://127.0.0.1:{port}", "300"],
                capture_output=True,
                text=True,
                timeout=400,
            )
            if "ECONNREFUSED" not in client.stdout:
                break
            time.sleep(1.0)
        assert client is not None and bip.poll() is None, bip.communicate(timeout=60)
        bip.send_signal(signal.SIGINT)  # the run ended; it serves the final state until Ctrl-C
        out, err = bip.communicate(timeout=120)
    finally:
        if bip.poll() is None:
            bip.kill()
            bip.communicate()
    lines = [ln for ln in client.stdout.splitlines() if ln.startswith("{")]
    return {
        "rc": bip.returncode,
        "stdout": out,
        "stderr": err,
        "client_rc": client.returncode,
        "client": json.loads(lines[-1]),
        "subscribed": json.loads(lines[0]),
        "log": log,
    }


@pytest.mark.fmu
@pytest.mark.zenoh
@pytest.mark.slow
def test_live_client_receives_the_scene_and_errors_of_every_step(live_run, paper):
    got = live_run["client"]
    assert live_run["client_rc"] == 0 and got["problems"] == [], got["problems"]
    assert live_run["rc"] == 0, live_run["stderr"]
    assert "serves the final state" in live_run["stderr"]
    N = paper.N
    assert live_run["subscribed"]["subscribed"] == 4 + 1 + N
    assert got["schemas"]["/formation/scene"] == "foxglove.SceneUpdate"
    assert got["schemas"]["/formation/events"] == "foxglove.Log"
    ks = list(range(LIVE_STEPS))
    # every step, in order (the run is paced by nothing but itself: rate 0 = every step)
    scene_ks = [round(float(t) / paper.run.Ts) for t in got["steps"]["/formation/scene"]]
    assert scene_ks[:LIVE_STEPS] == ks
    for i in range(1, N + 1):
        assert got["steps"][f"/agent/{i}/e"][:LIVE_STEPS] == ks
    assert got["steps"]["/formation/max_error"][:LIVE_STEPS] == ks
    assert got["steps"]["/formation/errors"][:LIVE_STEPS] == ks
    # after the run: the final state again (a viewer that connects late sees it)
    assert got["final"]["status"] == "ok" and got["final"]["k"] == LIVE_STEPS - 1
    assert got["sceneAfterFinal"] >= 2
    assert set(scene_ks[LIVE_STEPS:]) == {LIVE_STEPS - 1}
    assert any(m.startswith("run ok") for m in got["steps"]["/formation/events"])


@pytest.mark.fmu
@pytest.mark.zenoh
@pytest.mark.slow
def test_the_live_run_log_is_complete_and_validates_in_foxglove_reader(live_run, node_project):
    from bipform.orchestrator.log.verify import verify_log

    assert live_run["rc"] == 0, live_run["stderr"]
    log = read_log(live_run["log"])
    assert log.run["transport"] == "zenoh" and log.views["/formation/scene"] == LIVE_STEPS
    rep = verify_log(live_run["log"])
    assert rep.ok, rep.table()
    out = _assert_valid(node_project, live_run["log"], LIVE_STEPS)
    assert out["library"].startswith("bipform/")


def test_live_rate_is_bounded_and_the_last_step_is_sent(paper):
    """At rate 20 steps/s a fast run sends about 20 steps per second of run, and always the
    last step; trails still take every step."""
    from bipform.orchestrator.live import LiveView
    from bipform.orchestrator.observers import RunResult

    d = design(paper)
    K = 200
    recs = records_from_trajectory(paper, d, simulate(paper, d, K))
    live = LiveView("127.0.0.1", 0, rate=20.0, repeat=0.05)
    live.start(refsim_run_info(paper, d, steps=K))
    try:
        assert live.serving and live.port and live.port > 0
        t0 = time.monotonic()
        for rec in recs:
            live.step_complete(rec.k, rec)
            time.sleep(0.001)
        elapsed = time.monotonic() - t0
        sent_during = live.sent_steps
        live.finish(RunResult("ok", K, converged=True, max_error_final=0.0))
        assert 1 <= sent_during <= 20 * elapsed + 2
        assert sent_during < K / 2
        assert live.sent_steps == sent_during + 1  # the last step, held back, then sent
        assert live._final[0][0] == SCENE_TOPIC
        scene = json.loads(live._final[0][1])
        trail = next(e for e in scene["entities"] if e["id"] == "vehicle/1")["lines"][0]["points"]
        assert len(trail) == DEFAULT_TRAIL
    finally:
        live.close()
    assert not live.serving


def test_live_options_are_checked():
    from bipform.orchestrator.cli import main
    from bipform.orchestrator.live import LiveError, LiveView, parse_live_address

    assert parse_live_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_live_address("9001") == ("127.0.0.1", 9001)
    assert parse_live_address(":9002") == ("127.0.0.1", 9002)
    with pytest.raises(LiveError, match="HOST:PORT"):
        parse_live_address("host:port")
    with pytest.raises(LiveError, match="live-rate"):
        LiveView(rate=-1)
    assert main(["run", "specs/paper_example.toml", "--live", "x:y", "--transport", "local"]) == 2


# ------------------------------------------------------------------------ layout and PNG


def _layout_panels(node):
    if isinstance(node, str):
        return [node]
    return _layout_panels(node["first"]) + _layout_panels(node["second"])


def test_foxglove_layout_opens_the_views_of_the_log(tmp_path, paper):
    from bipform.orchestrator.cli import main

    path = write_refsim_log(tmp_path / "s.mcap", paper, steps=STEPS)
    out = tmp_path / "layout.json"
    assert main(["foxglove-layout", str(path), "--out", str(out)]) == 0
    lay = json.loads(out.read_text())
    panels = _layout_panels(lay["layout"])
    assert sorted(panels) == sorted(lay["configById"])  # every panel placed, once
    kinds = {p.split("!")[0] for p in panels}
    assert kinds == {"3D", "Plot", "StateTransitions", "RosOut", "RawMessages"}
    cfg = lay["configById"]
    assert cfg["3D!formation"]["topics"] == {"/formation/scene": {"visible": True}}
    assert cfg["3D!formation"]["followTf"] == "formation"
    assert cfg["3D!formation"]["cameraState"]["perspective"] is False  # top view of the plane
    log = read_log(path)
    with open(path, "rb") as fh:
        errs = json.loads(
            next(m for _, _, m in make_reader(fh).iter_messages(topics=["/formation/errors"])).data
        )
    for key, field in (("Plot!errors", "e"), ("Plot!observers", "observer")):
        paths = [p["value"] for p in cfg[key]["paths"]]
        assert paths == [f"/formation/errors.{field}[{i}].@log10" for i in range(paper.N)]
        assert len(errs[field]) == paper.N
    assert cfg["StateTransitions!status"]["paths"][0]["value"] == "/formation/status.status"
    assert cfg["RosOut!events"]["topicToRender"] in log.views
    assert cfg["RawMessages!errors"]["topicPath"] in log.views
    # the camera looks at the region the outputs visit
    ys = np.concatenate([log.agent(i, "y")[:, :2] for i in range(1, paper.N + 1)])
    centre = cfg["3D!formation"]["cameraState"]["targetOffset"]
    assert ys.min(axis=0)[0] <= centre[0] <= ys.max(axis=0)[0]


def test_foxglove_layout_errors(tmp_path, paper, capsys):
    from bipform.orchestrator.cli import main
    from bipform.orchestrator.log.mcaplog import McapLogger
    from bipform.orchestrator.observers import RunResult

    assert main(["foxglove-layout", str(tmp_path / "missing.mcap")]) == 2
    assert "missing.mcap" in capsys.readouterr().err
    d = design(paper)
    recs = records_from_trajectory(paper, d, simulate(paper, d, 3))
    path = tmp_path / "plain.mcap"
    with McapLogger(path, views=False) as lg:
        lg.start(refsim_run_info(paper, d, steps=3))
        for rec in recs:
            lg.step_complete(rec.k, rec)
        lg.finish(RunResult("ok", 3))
    assert read_log(path).views == {}
    assert main(["foxglove-layout", str(path)]) == 1
    assert "no /formation/scene" in capsys.readouterr().err


def test_scene_png_draws_every_primitive_of_the_scene(tmp_path, paper):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from bipform.orchestrator.log.sceneplot import draw_scene, read_scenes, scene_png
    from matplotlib.text import Annotation

    path = write_refsim_log(tmp_path / "s.mcap", paper, steps=STEPS)
    scenes = read_scenes(path)
    assert sorted(scenes) == list(range(STEPS))
    scene = scenes[10]
    fig, ax = plt.subplots()
    draw_scene(ax, scene)
    ents = scene["entities"]
    n_lines = sum(1 for e in ents for ln in e["lines"] if ln["type"] in (0, 1))
    n_markers = sum(len(e["spheres"]) + len(e["cubes"]) for e in ents)
    n_links = sum(len(ln["points"]) // 2 for e in ents for ln in e["lines"] if ln["type"] == 2)
    n_texts = sum(len(e["texts"]) for e in ents)
    assert len(ax.lines) == n_lines + n_markers
    notes = [c for c in ax.get_children() if isinstance(c, Annotation)]
    assert len(notes) == n_links + n_texts == len(paper.links) + paper.N + 2
    # the markers sit where the scene puts them
    v1 = next(e for e in ents if e["id"] == "vehicle/1")["spheres"][0]["pose"]["position"]
    assert any(np.allclose(ln.get_xydata(), [[v1["x"], v1["y"]]]) for ln in ax.lines)
    plt.close(fig)
    png = scene_png(path, tmp_path / "run.png", steps=[0, 10, STEPS - 1])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no scene at step"):
        scene_png(path, tmp_path / "x.png", steps=[STEPS + 5])
