"""The lock-step co-simulation master.

One step k (ARCHITECTURE.md):

1. read the leader's state r(k) and, for law (16), every follower's state x_i(k);
2. ``transport.exchange(k, r, meas)``: every controller returns u_i(k) (law (50) gets
   y_i(k-1)), and the controllers advance their observers on the signed links;
3. set u_i(k) on every follower; read y_i(k) (after the input: direct feedthrough exact);
4. doStep on every FMU (k*Ts -> (k+1)*Ts);
5. the step is complete: ``observer.step_complete(k, record)`` (MCAP log, progress bar).
   The observers get step k while the controllers work on step k + 1: the transport calls
   them (``exchange(..., meanwhile=...)``) once step k + 1's messages are out, so the log's
   CPU time overlaps the controllers' instead of lengthening the lock-step; the step's
   record (y_r(k), the errors e_i(k)) is built there too. The last step, and the last
   complete one of a failed run, are handed over before the observers finish.

Steps 1, 3 and 4 are phases of a :class:`~bipform.orchestrator.plants.fmu.PlantBatch` over the
leader and the followers: one call into the compiled stepper serves every local FMU.

A step whose doStep fails is not complete: the log holds steps 0..k-1 and the error names
the participant and the step. Observers are finished on every exit path.
"""

from __future__ import annotations

import os
import secrets
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..agents.control.design import Design
from ..agents.control.design import design as make_design
from ..agents.control.laws import agent_configs
from ..agents.control.model import Law, Scenario
from ..errors import BipformError
from . import scratch
from .observers import FmuInfo, Observer, RunInfo, RunResult, StepRecord, formation_converged
from .plants.fmu import FmuPlant, Plant, PlantBatch, fmu_variables, read_fmu_description
from .transport import AgentReply, ControllerTransport, RunSetup

__all__ = [
    "CertificateError",
    "Participants",
    "Terminated",
    "build_plants",
    "default_fmu_dir",
    "run",
    "new_run_id",
    "sigterm_interrupts",
    "versions",
]


class CertificateError(BipformError, ValueError):
    """The design's certificate fails; the run refuses to start unless forced."""


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, systemd, a container runtime) arrived: handled like Ctrl-C."""

    def __init__(self, signum: int = signal.SIGTERM) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` in the main thread, so a run ends
    as after Ctrl-C: controllers stopped, log finished with its result record, temporary
    folders removed. A second SIGTERM while that happens kills the process at once."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        raise Terminated(signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@dataclass
class Participants:
    leader: Plant
    followers: list[Plant]
    fmus: tuple[FmuInfo, ...]


def new_run_id(name: str) -> str:
    safe = "".join(c if c.isalnum() or c in "-_" else "-" for c in name)[:40]
    return f"{safe}-{time.strftime('%Y%m%dT%H%M%S')}-{secrets.token_hex(3)}"


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("bipform", "numpy", "scipy", "fmpy", "eclipse-zenoh", "mcap"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    import platform

    out["python"] = platform.python_version()
    return out


def default_fmu_dir() -> Path:
    """Where :func:`run` builds FMUs by default: ``<tmp>/bipform-fmus``, one sub-folder per
    FMU content hash, so a path always holds the one FMU built from what its name hashes."""
    import tempfile

    return Path(tempfile.gettempdir()) / "bipform-fmus"


def build_plants(
    scenario: Scenario,
    fmu_dir: str | Path | None,
    *,
    fmi_version: int = 2,
    cache_dir: str | None = None,
    plant_factory: Callable[..., Plant] | None = None,
) -> Participants:
    """Build (or reuse) the scenario's plant FMUs and wrap them as participants.

    ``plant_factory(path, name, **settings)`` makes each participant (default
    :class:`FmuPlant`); e.g. ``ZenohTransport.plant_factory`` returns a RemotePlant for the
    participants served by a plant host on another machine.
    ``fmu_dir`` None: content-addressed folders under :func:`default_fmu_dir`
    (``<hash>/<participant>.fmu``), so no later build can change an FMU a log points to.
    """
    make = plant_factory or FmuPlant
    import fmpy

    from ..fmus.builder import build_plant_fmu, fmu_sha256, plant_fmu_key

    addressed = fmu_dir is None
    out = default_fmu_dir() if fmu_dir is None else Path(fmu_dir)
    out.mkdir(parents=True, exist_ok=True)

    def target(name: str, *matrices: Any, **settings: object) -> Path:
        if not addressed:
            return out / f"{name}.fmu"
        key = plant_fmu_key(*matrices, **settings)  # type: ignore[arg-type]
        return out / key[:32] / f"{name}.fmu"

    ld = scenario.leader
    infos = []

    def wrap(path: Path, name: str, n: int, m: int, p: int, feed: bool) -> Plant:
        md = fmpy.read_model_description(str(path), validate=False)
        with __import__("zipfile").ZipFile(path) as z:
            xml = z.read("modelDescription.xml").decode("utf-8")
        infos.append(
            FmuInfo(
                participant=name, path=str(path), sha256=fmu_sha256(path), model_description=xml
            )
        )
        return make(
            path,
            name,
            inputs=fmu_variables(md, "u", m),
            outputs=fmu_variables(md, "y", p),
            states=fmu_variables(md, "x", n),
            sizes=(m, p, n),
            Ts=scenario.run.Ts,
            has_feedthrough=feed,
        )

    leader_args = (ld.S, np.zeros((ld.h, 0)), ld.C, np.zeros((ld.p, 0)), ld.r0, scenario.run.Ts)
    leader_settings = dict(
        model_name="leader",
        fmi_version=fmi_version,
        description=f"bipform leader (exosystem) of {scenario.name}",
    )
    lpath = build_plant_fmu(
        target("leader", *leader_args, **leader_settings),
        *leader_args,
        cache_dir=cache_dir,
        **leader_settings,  # type: ignore[arg-type]
    )
    leader = wrap(Path(lpath), "leader", ld.h, 0, ld.p, False)
    followers: list[Plant] = []
    for i, f in enumerate(scenario.followers, start=1):
        if f.fmu is not None:
            followers.append(third_party_plant(f, scenario.run.Ts, infos, factory=make))
            continue
        args = (f.A, f.B, f.C, f.D, f.x0, scenario.run.Ts)
        settings = dict(
            model_name=f"follower_{i}",
            fmi_version=fmi_version,
            description=f"bipform follower {i} ({f.name}) of {scenario.name}",
        )
        path = build_plant_fmu(
            target(f.name, *args, **settings),
            *args,
            cache_dir=cache_dir,
            **settings,  # type: ignore[arg-type]
        )
        followers.append(wrap(Path(path), f.name, f.n, f.m, f.p, bool(np.any(f.D != 0))))
    return Participants(leader=leader, followers=followers, fmus=tuple(infos))


def third_party_plant(
    f, Ts: float, infos: list | None = None, factory: Callable[..., Plant] | None = None
) -> Plant:
    """A user's FMU as follower ``f`` (its ``fmu`` mapping names u, y and optionally x)."""
    import zipfile

    from ..fmus.builder import fmu_sha256

    ref = f.fmu
    comps = (
        [(f"{f.name}.{c.name}", c.path) for c in ref.system.components]
        if ref.system is not None
        else [(f.name, ref.path)]
    )
    for participant, fpath in comps:
        path = Path(fpath)
        if not path.is_file():
            raise BipformError(f"follower {f.name}: FMU file not found: {path}")
        try:
            read_fmu_description(path)
        except ValueError as exc:
            raise BipformError(f"follower {f.name}: {exc}") from None
        if infos is not None:
            with zipfile.ZipFile(path) as z:
                xml = z.read("modelDescription.xml").decode("utf-8")
            infos.append(
                FmuInfo(
                    participant=participant,
                    path=str(path),
                    sha256=fmu_sha256(path),
                    model_description=xml,
                )
            )
    if ref.system is not None:
        from .plants.system import SystemPlant

        # a plant system is stepped here, component by component (not on a plant host)
        return SystemPlant(ref.system, f.name, Ts=Ts, start_values=dict(ref.parameters))
    path = Path(ref.path)
    from .plants.thirdparty import _fmu_plant_class

    cls = _fmu_plant_class(path)
    if cls is not FmuPlant:  # a Model Exchange FMU is integrated here (fmpy's CVode)
        factory = cls
    return (factory or FmuPlant)(
        path,
        f.name,
        inputs=list(ref.inputs),
        outputs=list(ref.outputs),
        states=list(ref.states),
        Ts=Ts,
        start_values=dict(ref.parameters),
        has_feedthrough=True,
    )


def run(
    scenario: Scenario,
    *,
    law: Law | None = None,
    steps: int | None = None,
    transport: ControllerTransport,
    observers: Sequence[Observer] = (),
    participants: Participants | None = None,
    fmu_dir: str | Path | None = None,
    fmi_version: int = 2,
    force: bool = False,
    run_id: str | None = None,
    secret: bytes | None = None,
    timeout: float = 10.0,
    design: Design | None = None,
    plant_factory: Callable[..., Plant] | None = None,
    on_phase: Callable[[str, str], None] | None = None,
) -> RunResult:
    """Co-simulate ``scenario`` in lock step; returns how the run ended.

    Raises nothing for failures *during* the run: they are in ``RunResult.error`` (the
    observers have been finished with it). Set-up errors (spec, certificate, FMU build)
    raise before any observer starts. ``plant_factory`` is handed to :func:`build_plants`.
    A transport with a ``prepare(setup)`` method gets it called before the plants' setup
    (the Zenoh transport opens its session there, which remote plants use). ``transport``
    is explicit: the in-memory :class:`LocalTransport` is for tests, never a default.
    ``on_phase(name, detail)`` is told what the run is doing before its first step: "build"
    (the FMUs), "start" (the controllers, joining) and "step" (the lock-step loop starts: the
    instant the rate ``RunResult.steps_per_second`` is measured from).
    Temporary folders of the run (unpacked FMUs, keys) are removed on every exit path
    (:mod:`~bipform.orchestrator.scratch`).
    """
    law = law or scenario.run.law
    K = scenario.run.steps if steps is None else int(steps)
    if K < 1:
        raise BipformError(f"steps: expected a positive number of steps, got {K}")
    for f in scenario.followers:
        if f.fmu is not None and law == "state" and len(f.fmu.states) != f.n:
            raise BipformError(
                f"follower {f.name}: law (16) needs the state of its {f.fmu.label}, but "
                f"fmu.states maps {len(f.fmu.states)} of {f.n} states; "
                "use law (50) (--controller output)"
            )
    dsg = design or make_design(scenario, law)
    if not dsg.ok and not force:
        bad = dsg.failures
        raise CertificateError(
            "certificate fails: "
            + "; ".join(f"{c.label()} = {c.value:.6g} (limit {c.limit:g})" for c in bad[:6])
            + (f" (+{len(bad) - 6} more)" if len(bad) > 6 else "")
            + " -- use --force to run anyway"
        )
    if transport is None:
        raise TypeError("run(): transport is required (LocalTransport() for the in-memory one)")
    run_id = run_id or new_run_id(scenario.name)
    secret = secret if secret is not None else os.urandom(32)
    with scratch.run_scratch(run_id):
        return _run(
            scenario,
            law=law,
            K=K,
            dsg=dsg,
            transport=transport,
            observers=observers,
            participants=participants,
            fmu_dir=fmu_dir,
            fmi_version=fmi_version,
            force=force,
            run_id=run_id,
            secret=secret,
            timeout=timeout,
            plant_factory=plant_factory,
            on_phase=on_phase or (lambda name, detail: None),
        )


def _run(
    scenario: Scenario,
    *,
    law: Law,
    K: int,
    dsg: Design,
    transport: ControllerTransport,
    observers: Sequence[Observer],
    participants: Participants | None,
    fmu_dir: str | Path | None,
    fmi_version: int,
    force: bool,
    run_id: str,
    secret: bytes,
    timeout: float,
    plant_factory: Callable[..., Plant] | None,
    on_phase: Callable[[str, str], None],
) -> RunResult:
    if participants is None:
        on_phase("build", f"building {scenario.N + 1} FMUs (FMI {fmi_version})")
        participants = build_plants(
            scenario, fmu_dir, fmi_version=fmi_version, plant_factory=plant_factory
        )
    info = RunInfo(
        run_id=run_id,
        scenario=scenario,
        design=dsg,
        law=law,
        steps=K,
        Ts=scenario.run.Ts,
        transport=transport.name,
        spec_text=scenario.text,
        spec_path=scenario.source,
        fmus=participants.fmus,
        versions=versions(),
        forced=force and not dsg.ok,
    )
    configs = agent_configs(scenario, dsg)
    d = dsg.graph.d
    Cr = scenario.leader.C
    deltas = [f.delta for f in scenario.followers]
    leader, fol = participants.leader, participants.followers
    started: list[Observer] = []
    state_law = law == "state"
    # the complete steps the observers have not had yet, as the loop left them: (k, r, the
    # followers' get(), their outputs y(k), the replies); their record (y_r, e) is built in
    # complete(), which the transport calls while the agents compute the next step
    pending: list[tuple[int, np.ndarray, list, list, Sequence[AgentReply]]] = []
    last_e: list[np.ndarray] | None = None

    # observers of pending[0] already given it: complete() resumes there after an interrupt
    # (Ctrl-C, SIGTERM) that lands inside it, so no completed step is lost or logged twice
    given = [0]

    # e_i = y_i - d_i y_r - delta_i for every agent in three array operations (the same
    # floats as per agent: the same operations in the same order); a step whose outputs are
    # not N float64 vectors of size p is computed per agent
    p = Cr.shape[0]
    d_col = np.asarray(d, dtype=float).reshape(-1, 1)
    delta_rows = np.array([np.asarray(de, dtype=float).reshape(-1) for de in deltas])
    y_rows = np.empty((len(deltas), p))

    def errors(ys: list, yr: np.ndarray) -> list[np.ndarray]:
        if delta_rows.shape == y_rows.shape:
            try:
                np.concatenate(ys, out=y_rows.reshape(-1), casting="no")
            except (ValueError, TypeError):
                pass
            else:
                return list(y_rows - d_col * yr - delta_rows)  # rows: views of a new array
        return [y - di * yr - de for y, di, de in zip(ys, d, deltas)]

    def complete() -> None:
        nonlocal last_e
        while pending:
            k, r, pre, ys, replies = pending[0]
            yr = Cr @ r
            e = errors(ys, yr)
            rec = StepRecord(
                k=k,
                r=r,
                x=[x for _, x in pre],
                y=ys,
                u=[rep.u for rep in replies],
                eta=[rep.eta for rep in replies],
                xhat=None if state_law else [rep.xhat for rep in replies],  # type: ignore[misc]
                e=e,
            )
            last_e = e
            while given[0] < len(started):
                started[given[0]].step_complete(rec.k, rec)
                given[0] += 1
            given[0] = 0
            pending.pop(0)

    result = RunResult(status="error", completed=0)
    k = 0
    t0 = time.perf_counter()
    try:
        for ob in observers:
            ob.start(info)
            started.append(ob)
        setup = RunSetup(run_id=run_id, configs=configs, secret=secret, timeout=timeout)
        prepare = getattr(transport, "prepare", None)
        if prepare is not None:
            prepare(setup)
        for p in [leader, *fol]:
            p.setup()
        plants = PlantBatch([leader, *fol])
        on_phase("start", f"starting {scenario.N} controllers ({transport.name}) and joining")
        transport.start(setup)
        t0 = time.perf_counter()  # the rate counts the lock-step loop, not the join
        on_phase("step", f"{K} steps")
        y_prev: list[np.ndarray | None] = [None] * len(fol)
        no_input = np.zeros(0)  # the leader takes no input
        for k in range(K):
            (_, r), *pre = plants.get()
            meas = [x for _, x in pre] if state_law else y_prev
            replies = transport.exchange(k, r, meas, meanwhile=complete)
            _, *ys = plants.set_inputs([no_input, *(rep.u for rep in replies)])
            plants.do_step(k)
            pending.append((k, r, pre, ys, replies))
            y_prev = list[np.ndarray | None](ys)
        complete()
        k = K
        result.status = "ok"
        if last_e is not None:
            result.max_error_final = float(max(np.max(np.abs(v)) for v in last_e))
    except Terminated as exc:
        result.status = "interrupted"
        result.error = f"terminated by {exc} at step {k}"
    except KeyboardInterrupt:
        result.status = "interrupted"
        result.error = f"interrupted by the user at step {k}"
    except BipformError as exc:
        result.error = str(exc)
    except Exception as exc:  # an unexpected failure still finishes the log
        result.error = f"step {k}: {type(exc).__name__}: {exc}"
    finally:
        try:
            complete()  # a failed run: its last complete step
        except Exception as exc:  # noqa: BLE001 - the run's own error comes first
            if result.error is None:
                result.status = "error"
                result.error = f"{type(exc).__name__}: {exc}"
        elapsed = time.perf_counter() - t0
        result.completed = k
        result.steps_per_second = k / elapsed if elapsed > 0 else None
        try:
            result.stats = transport.stats()
        except Exception as exc:  # noqa: BLE001
            result.stats = {"error": str(exc)}
        if result.status != "ok":
            # the run failed outside the transport (a plant, an observer, Ctrl-C): the
            # controllers are aborted with the reason, not told that the run completed
            fail = getattr(transport, "fail", None)
            if fail is not None:
                fail(result.error or result.status)
        try:
            transport.close()
        finally:
            for p in [leader, *fol]:
                p.terminate()
            if result.max_error_final is not None and last_e is not None:
                # the rule bipform verify applies (third-party plants: THIRDPARTY_TOL)
                result.converged = formation_converged(
                    [float(np.max(np.abs(v), initial=0.0)) for v in last_e],
                    [f.fmu is not None for f in scenario.followers],
                )
            for ob in started:
                try:
                    ob.finish(result)
                except BipformError as exc:  # e.g. the disk is full: said, not raised
                    result.status = "error"
                    result.error = f"{result.error}; {exc}" if result.error else str(exc)
    return result
