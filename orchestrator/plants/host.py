"""Plants on other hosts: FMUs served over Zenoh, stepped by the lock-step master.

The role libcosim's proxy-fmu plays, over Zenoh and the run's authenticated wire protocol
(kinds 10-19 of :mod:`bipform.agents.peer.wire`, keys ``fmu/<p>/...`` of
:mod:`bipform.agents.peer.keys`):

- :class:`RemotePlant` (orchestrator side) implements the master's
  :class:`~bipform.orchestrator.plants.fmu.Plant` interface; its calls travel through the
  orchestrator's :class:`~bipform.orchestrator.transports.zenoh.ZenohTransport` session
  (``ZenohTransport.plant_factory`` makes them for the participants placed on plant hosts).
- :class:`PlantHost` (``bipform plant-host``) serves one or more FMUs of a run. It steps each
  with :class:`~bipform.orchestrator.plants.fmu.FmuPlant`, the class the master uses for local
  plants, so a remote plant's numbers are bit-identical to a local one's.

Call order (as for every Plant) and what travels::

    setup()        host joins (PLANT_JOIN -> PLANT_CONFIG), then PLANT_INIT -> PLANT_INFO
    get()          cached (y, x) of the last PLANT_STEP / PLANT_GET reply; else PLANT_GET
    set_inputs(u)  nothing yet: u rides on the next call
    get_outputs()  PLANT_OUT (step | u) -> VALUES y            (feedthrough plants only)
    do_step(k)     PLANT_STEP (k | u) -> VALUES y | x after the step (the next get())
    terminate()    PLANT_END -> PLANT_INFO (the transport's close() sends it)

so a plant without feedthrough costs one round trip per step, one with feedthrough two. A
failure on the host comes back as PLANT_ERROR carrying the FMU's own message; the
orchestrator raises :class:`~bipform.errors.ParticipantError` naming the host, the
participant and the step. A host that stops answering (link down) is named the same way
after the run's step timeout.

Plant host sequence
-------------------
1. open the session; subscribe to ``control`` and to the orchestrator's liveliness token
   (history); wait for the token (bounded by ``join_timeout``).
2. query ``config/plants`` with a signed PLANT_JOIN naming its participants and the SHA-256
   of each FMU; the orchestrator answers PLANT_CONFIG (participant numbers p and the
   FmuPlant settings) or refuses (unknown participant, another FMU) with a message naming
   both hashes.
3. per participant p: subscribe to ``fmu/<p>/call``, declare the publisher ``fmu/<p>/reply``
   (congestion control BLOCK) and the liveliness token ``alive/fmu/<p>``.
4. answer every call (verified: MAC, run, kind, sender 0, subject p, and the call number
   must be the next one: the orchestrator waits for each reply before the next call) until
   every FMU got PLANT_END (exit 0), CONTROL stop (exit 0) / abort (exit 1),
   the orchestrator's token goes (exit 1) or a signal (exit 128 + signal). The exit status is
   1 whenever an FMU call failed.
"""

from __future__ import annotations

import argparse
import os
import queue
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ...agents.peer.cli_common import (
    add_session_args,
    require_endpoint,
    serve,
    zenoh_config_from_args,
)
from ...agents.peer.join import EV_ALIVE, EV_CTL, EV_SIGNAL, Interrupted, Joiner
from ...agents.peer.keyring import JoinKeyRing, PeerKeyRing, ProcessKey, join_key
from ...agents.peer.keys import RunKeys, validate_run_id
from ...agents.peer.sealing import open_keys
from ...agents.peer.wire import FMU_BASE, VERSION, Kind, Signer, Verifier, check_version
from ...argtypes import positive_float
from ...errors import BipformError, ParticipantError, PeerError, ProtocolError

if TYPE_CHECKING:
    import zenoh

__all__ = ["RemotePlant", "PlantHost", "plant_host_main", "build_parser"]

EXIT_OK = 0
EXIT_ERROR = 1

_EV_CALL = 1  # the join's tags (EV_CTL, EV_ALIVE, EV_SIGNAL, ...): agents/peer/join.py

_CALLS = frozenset(
    {Kind.PLANT_INIT, Kind.PLANT_OUT, Kind.PLANT_GET, Kind.PLANT_STEP, Kind.PLANT_END}
)
_CALL_NAMES = {
    Kind.PLANT_INIT: "instantiate",
    Kind.PLANT_OUT: "set inputs / get outputs",
    Kind.PLANT_GET: "get",
    Kind.PLANT_STEP: "doStep",
    Kind.PLANT_END: "terminate",
}


# ------------------------------------------------------------------------- orchestrator side
class PlantLink(Protocol):
    """What a RemotePlant needs from the orchestrator's transport (ZenohTransport)."""

    def plant_setup(self, rp: RemotePlant) -> None: ...

    def plant_call(
        self, rp: RemotePlant, kind: Kind, step: int, u: np.ndarray | None, *, what: str
    ) -> np.ndarray | dict[str, Any]: ...

    def plant_end(self, rp: RemotePlant) -> None: ...


class RemotePlant:
    """A plant whose FMU runs on a plant host; the :class:`Plant` interface of the master.

    Parameters
    ----------
    link : the orchestrator's transport (``ZenohTransport``), which carries the calls.
    path : the orchestrator's copy of the FMU: the host must serve a file with the same
        SHA-256 (and the log records this one).
    name : the participant name.
    host : the host it is placed on (a label for messages and printed commands; the host's
        own ``--host-name`` replaces it once it joins).
    inputs, outputs, states, Ts, sizes, start_values, has_feedthrough : as for
        :class:`~bipform.orchestrator.plants.fmu.FmuPlant` (sent to the host, which builds one).
    """

    def __init__(
        self,
        link: PlantLink,
        path: str | os.PathLike[str],
        name: str,
        *,
        inputs: Sequence[str],
        outputs: Sequence[str],
        states: Sequence[str] = (),
        Ts: float,
        sizes: tuple[int, int, int] | None = None,
        start_values: dict[str, float] | None = None,
        has_feedthrough: bool = True,
        host: str | None = None,
    ) -> None:
        from ...fmus.builder import fmu_sha256

        self.path = Path(path)
        self.name = name
        self.has_feedthrough = bool(has_feedthrough)
        self.host = host
        nu, ny, nx = sizes if sizes is not None else (len(inputs), len(outputs), len(states))
        self.nu, self.ny, self.nx = int(nu), int(ny), int(nx)
        try:
            self.sha256 = fmu_sha256(self.path)
        except OSError as exc:
            raise ParticipantError(
                f"{name}: cannot read FMU {self.path}: {exc.strerror or exc}", participant=name
            ) from None
        self.settings: dict[str, Any] = {
            "inputs": list(inputs),
            "outputs": list(outputs),
            "states": list(states),
            "sizes": [self.nu, self.ny, self.nx],
            "Ts": float(Ts),
            "start_values": {
                k: np.atleast_1d(np.asarray(v, dtype=float)).tolist()
                for k, v in (start_values or {}).items()
            },
            "has_feedthrough": self.has_feedthrough,
        }
        self._link = link
        # bound / updated by the transport
        self.index: int | None = None
        self.pub: Any = None
        self.pid: int | None = None
        self.calls = 0
        self.joined = False
        self.setup_done = False
        self.ended = False
        self.failed = False
        self.end_info: dict[str, Any] | None = None
        self.refusal = ""  # why the last plant host asking for it was refused
        # hot loop state
        self.step = 0
        self._cache: tuple[np.ndarray, np.ndarray] | None = None
        self._pending: np.ndarray | None = None

    def __repr__(self) -> str:
        return f"RemotePlant({self.name!r}, participant {self.index}, host {self.host!r})"

    # -- lifecycle ---------------------------------------------------------------------------
    def setup(self) -> None:
        """Wait for the plant host, then instantiate and initialise the FMU there."""
        self._link.plant_setup(self)

    def terminate(self) -> None:
        self._link.plant_end(self)

    # -- FMU state: not carried over the wire ------------------------------------------------
    @property
    def can_save_state(self) -> bool:
        return False

    def save_state(self) -> Any:
        raise ParticipantError(
            f"{self.name}: FMU states of a remote plant stay on its host", participant=self.name
        )

    def restore_state(self, state: Any, k: int) -> None:
        self.save_state()

    def free_state(self, state: Any) -> None:
        pass

    # -- hot loop ----------------------------------------------------------------------------
    def set_inputs(self, u: np.ndarray) -> None:
        if not self.nu:
            return
        self._pending = np.array(u, dtype=float).reshape(self.nu)
        self._cache = None

    def _take(self) -> np.ndarray | None:
        u, self._pending = self._pending, None
        return u

    def _split(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return values[: self.ny].copy(), values[self.ny :].copy()

    def get(self) -> tuple[np.ndarray, np.ndarray]:
        """(y, x) now (copies)."""
        if self._cache is None:
            vals = self._link.plant_call(self, Kind.PLANT_GET, self.step, self._take(), what="get")
            assert isinstance(vals, np.ndarray)
            self._cache = self._split(vals)
        y, x = self._cache
        return y.copy(), x.copy()

    def get_outputs(self) -> np.ndarray:
        """y now, after the inputs set since the last call (feedthrough)."""
        vals = self._link.plant_call(
            self, Kind.PLANT_OUT, self.step, self._take(), what="set inputs / get outputs"
        )
        assert isinstance(vals, np.ndarray)
        return vals.copy()

    def do_step(self, k: int) -> None:
        """Advance from k*Ts to (k+1)*Ts on the host; keeps the post-step (y, x)."""
        vals = self._link.plant_call(self, Kind.PLANT_STEP, k, self._take(), what="doStep")
        assert isinstance(vals, np.ndarray)
        self._cache = self._split(vals)
        self.step = k + 1


# ------------------------------------------------------------------------------ host side
@dataclass
class _Served:
    name: str
    path: Path
    sha256: str
    index: int = -1
    settings: dict[str, Any] | None = None
    plant: Any = None  # FmuPlant once instantiated
    pub: Any = None
    last_n: int = 0
    ended: bool = False
    failed: bool = False


class PlantHost:
    """Serves the FMUs ``fmus`` (participant name -> .fmu file) of run ``run_id``.

    Parameters
    ----------
    run_id : the run to join.
    fmus : ``[(participant name, FMU path), ...]``.
    key : this host's key (:class:`~bipform.agents.peer.keyring.ProcessKey`, process
        ``plants/<p>,...``); the orchestrator hands it its participants' keys, sealed.
    config : the Zenoh config (see :func:`bipform.agents.peer.session.make_zenoh_config`).
    join_timeout : seconds to wait for the orchestrator and the configuration.
    host_name : how the orchestrator's messages name this host (default: the host name).
    log : where progress lines go (default: stderr).
    alive_timeout : seconds without a signed message of the orchestrator (CONTROL beats, calls)
        after which it counts as gone, whatever its liveliness token says.
    """

    def __init__(
        self,
        run_id: str,
        fmus: Sequence[tuple[str, str | os.PathLike[str]]],
        key: ProcessKey,
        *,
        config: zenoh.Config,
        join_timeout: float = 60.0,
        host_name: str | None = None,
        log: Callable[[str], None] | None = None,
        alive_timeout: float = 2.0,
    ) -> None:
        from ...fmus.builder import fmu_sha256

        self.keys = RunKeys(run_id)
        if not fmus:
            raise ValueError("fmus: expected at least one (participant, FMU) pair")
        names = [n for n, _ in fmus]
        if len(set(names)) != len(names):
            raise ValueError(f"participants: expected distinct names, got {names}")
        self._served: list[_Served] = []
        for name, path in fmus:
            p = Path(path)
            if not p.is_file():
                raise BipformError(f"participant {name}: FMU file not found: {p}")
            self._served.append(_Served(name=name, path=p, sha256=fmu_sha256(p)))
        if key.role != "plants":
            raise BipformError(f"key: the key of process {key.process!r} is not a plant host's")
        key.check_run(run_id)
        self.process_key = key
        self.ring = PeerKeyRing()
        self.signer = Signer(self.ring, run_id)
        first = FMU_BASE + min(key.ids)
        self.verifier = Verifier(self.ring, run_id, me=first, role="plant host")
        self._join_ring = JoinKeyRing(join_key(key.secret, run_id))
        self.alive_timeout = float(alive_timeout)
        self._orch_seen = time.monotonic()
        self.forged_replies = 0
        self._config = config
        self.join_timeout = float(join_timeout)
        self.host_name = host_name or socket.gethostname()
        self._log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._session: Any = None
        self._keep: list[Any] = []
        self._by_index: dict[int, _Served] = {}
        self.exit_reason = ""
        self.failures = 0

    @property
    def name(self) -> str:
        return f"plant host {self.host_name} (" + ", ".join(s.name for s in self._served) + ")"

    def request_stop(self, signum: int) -> None:
        """Ask the worker to stop (safe from a signal handler)."""
        self._q.put((EV_SIGNAL, int(signum), b""))

    # ---------------------------------------------------------------------------------------
    def run(self) -> int:
        """Join, serve until the run ends; return the exit status (see the module doc)."""
        import zenoh

        try:
            self._session = zenoh.open(self._config)
        except Exception as exc:
            raise PeerError(f"{self.name}: cannot open the zenoh session: {exc}") from exc
        try:
            self._join()
            return self._loop()
        except Interrupted as stop:
            self.exit_reason = f"signal {stop.signum}"
            self._log(f"bipform {self.name}: stopped by signal {stop.signum}")
            return 128 + stop.signum
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        for srv in self._served:
            if srv.plant is not None:
                srv.plant.terminate()
                srv.plant = None
        for obj in reversed(self._keep):
            try:
                obj.undeclare()
            except Exception:  # already gone with the session
                pass
        self._keep.clear()
        if self._session is not None:
            from ...agents.peer.session import close_session

            session, self._session = self._session, None
            close_session(session)

    def _get(self, deadline: float | None) -> tuple[int, int, Any] | None:
        try:
            if deadline is None:
                return self._q.get()
            return self._q.get(timeout=max(deadline - time.monotonic(), 0.0))
        except queue.Empty:
            return None

    # -- join --------------------------------------------------------------------------------
    def _join(self) -> None:
        import zenoh

        from ...agents.peer.session import queue_callback

        s = self._session
        keys = self.keys
        q = self._q
        deadline = time.monotonic() + self.join_timeout
        joiner = Joiner(s, keys, q, self._get, name=self.name, join_timeout=self.join_timeout)
        self._keep += joiner.watch()
        joiner.await_orchestrator(deadline)
        plants = self._fetch_config(joiner, deadline)
        block = zenoh.CongestionControl.BLOCK
        for srv in self._served:
            cfg = plants[srv.name]
            srv.index = int(cfg["index"])
            srv.settings = {k: v for k, v in cfg.items() if k != "index"}
            self._by_index[srv.index] = srv
            srv.pub = s.declare_publisher(keys.fmu_reply(srv.index), congestion_control=block)
            self._keep.append(srv.pub)
            self._keep.append(
                s.declare_subscriber(
                    keys.fmu_call(srv.index),
                    queue_callback(q, _EV_CALL, srv.index),
                    allowed_origin=zenoh.Locality.REMOTE,
                )
            )
        for srv in self._served:
            self._keep.append(s.liveliness().declare_token(keys.alive_fmu(srv.index)))
        self._log(
            f"bipform {self.name}: serving run {keys.run_id}: "
            + ", ".join(f"{srv.name} = participant {srv.index}" for srv in self._served)
        )

    def _fetch_config(self, joiner: Joiner, deadline: float) -> dict[str, dict[str, Any]]:
        join = Signer(self._join_ring, self.keys.run_id).json(
            Kind.PLANT_JOIN,
            0,
            0,
            0,
            {
                "participants": {
                    srv.name: {"sha256": srv.sha256, "fmu": srv.path.name} for srv in self._served
                },
                "host": self.host_name,
                "process": self.process_key.process,
                "pid": os.getpid(),
                "protocol": VERSION,
            },
        )
        # every reply counts (Joiner.query: consolidation off); only the orchestrator's
        # verifies, with this host's join key
        verifier = Verifier(self._join_ring, self.keys.run_id, me=FMU_BASE, role="plant host")

        def accept(body: bytes) -> tuple[dict[str, dict[str, Any]] | None, str | None]:
            check_version(body, peer="orchestrator", me="plant host")
            msg = verifier.verify(body, kinds=Kind.PLANT_CONFIG, sender=0, subject=0)
            verifier.forget(Kind.PLANT_CONFIG, 0, 0)  # every reply has k = 0
            if msg is None or msg.obj is None:
                return None, f"configuration reply rejected ({verifier.last_reason})"
            if "error" in msg.obj:  # a refusal signed with this host's join key
                raise PeerError(f"{self.name}: the orchestrator refused it: {msg.obj['error']}")
            try:
                keys, _ = open_keys(
                    self.process_key.secret, self.keys.run_id, 0, msg.obj["keys"], who=self.name
                )
            except (KeyError, TypeError) as exc:
                raise ProtocolError(f"{self.name}: unusable configuration: {exc!r}") from exc
            got = msg.obj.get("plants")
            if not isinstance(got, dict) or any(srv.name not in got for srv in self._served):
                raise ProtocolError(f"{self.name}: unusable configuration: {msg.obj!r}")
            self.ring.add(keys)
            return got, None

        def no_answer(forged: list[str]) -> str:
            detail = (
                f"; {len(forged)} forged or unauthenticated replies rejected (last: {forged[-1]})"
                if forged
                else ""
            )
            return (
                f"{self.name}: no authentic answer from {self.keys.plant_config} within "
                f"{self.join_timeout:g} s (does the run place plants on plant hosts? is "
                f"the key file this run's?){detail}"
            )

        try:
            plants = joiner.query(
                self.keys.plant_config, join, deadline, accept, no_answer=no_answer
            )
        finally:
            self.forged_replies = joiner.forged_replies
        self._orch_seen = time.monotonic()
        return plants

    # -- serving -----------------------------------------------------------------------------
    def _loop(self) -> int:
        while True:
            silent = self._orch_seen + self.alive_timeout
            ev = self._get(silent)
            if ev is None:
                self.exit_reason = (
                    f"orchestrator of run {self.keys.run_id} silent for "
                    f"{time.monotonic() - self._orch_seen:.1f} s: no signed message within "
                    f"{self.alive_timeout:g} s (its liveliness token is someone else's: a "
                    "forged token)"
                )
                self._log(f"error: bipform {self.name}: {self.exit_reason}")
                return EXIT_ERROR
            tag, val, data = ev
            if tag == _EV_CALL:
                srv = self._by_index.get(val)
                if srv is not None:
                    self._on_call(srv, data)
                    if all(s.ended for s in self._served):
                        self.exit_reason = "every FMU terminated by the orchestrator"
                        self._log(f"bipform {self.name}: {self.exit_reason}")
                        return EXIT_ERROR if self.failures else EXIT_OK
            elif tag == EV_CTL:
                msg = self.verifier.verify(data, kinds=Kind.CONTROL, sender=0, subject=0)
                if msg is not None:
                    self._orch_seen = time.monotonic()
                cmd = msg.obj.get("cmd") if msg is not None and msg.obj is not None else None
                if cmd in ("stop", "abort"):
                    reason = str(msg.obj.get("reason", "")) if msg and msg.obj else ""
                    self.exit_reason = f"run {'stopped' if cmd == 'stop' else 'aborted'} by the "
                    self.exit_reason += "orchestrator" + (f": {reason}" if reason else "")
                    self._log(f"bipform {self.name}: {self.exit_reason}")
                    return EXIT_ERROR if cmd == "abort" or self.failures else EXIT_OK
            elif tag == EV_ALIVE and val == 0:
                self.exit_reason = (
                    f"orchestrator of run {self.keys.run_id} left (liveliness token lost)"
                )
                self._log(f"error: bipform {self.name}: {self.exit_reason}")
                return EXIT_ERROR
            elif tag == EV_SIGNAL:
                raise Interrupted(val)

    def _on_call(self, srv: _Served, data: bytes) -> None:
        nxt = srv.last_n + 1  # calls are sequential: only the next number is accepted
        msg = self.verifier.verify(
            data,
            kinds=_CALLS,
            sender=0,
            subject=srv.index,
            min_k=nxt,
            max_k=nxt,
            me=FMU_BASE + srv.index,
        )
        if msg is None:
            return
        self._orch_seen = time.monotonic()
        srv.last_n = msg.k
        n = msg.k
        kind = msg.kind
        step: int = 0
        try:
            if kind in (Kind.PLANT_INIT, Kind.PLANT_END):
                obj = msg.obj or {}
                step = int(obj.get("step", 0))
                if kind == Kind.PLANT_INIT:
                    self._reply_info(srv, n, self._instantiate(srv))
                else:
                    if srv.plant is not None:
                        srv.plant.terminate()
                        srv.plant = None
                    srv.ended = True
                    self._reply_info(
                        srv, n, {"participant": srv.name, "counts": self.verifier.counts()}
                    )
                return
            vals = msg.values
            assert vals is not None
            step = int(vals[0]) if vals.size else 0
            plant = srv.plant
            if plant is None:
                raise ParticipantError(f"{srv.name}: {_CALL_NAMES[kind]} before instantiate")
            u = vals[1:]
            if u.size not in (0, plant.nu):
                raise ParticipantError(
                    f"{srv.name}: {_CALL_NAMES[kind]} at step {step}: expected {plant.nu} "
                    f"inputs, got {u.size}"
                )
            if u.size:
                plant.set_inputs(u)
            if kind == Kind.PLANT_OUT:
                out: tuple[np.ndarray, ...] = (plant.get_outputs(),)
            else:
                if kind == Kind.PLANT_STEP:
                    plant.do_step(step)
                out = plant.get()
            bad = [a for a in out if not np.isfinite(a).all()]
            if bad:
                raise ParticipantError(
                    f"{srv.name}: non-finite values after {_CALL_NAMES[kind]} at step {step} "
                    f"({' | '.join(np.array2string(a) for a in out)}); the wire carries "
                    "finite numbers only",
                    participant=srv.name,
                    step=step,
                )
            srv.pub.put(self.signer.floats(Kind.PLANT_VALUES, srv.index, srv.index, n, *out))
        except Exception as exc:  # every failure goes back to the orchestrator
            self.failures += 1
            srv.failed = True
            text = str(exc) if isinstance(exc, BipformError) else f"{type(exc).__name__}: {exc}"
            self._log(f"error: bipform {self.name}: step {step}: {text}")
            srv.pub.put(
                self.signer.json(
                    Kind.PLANT_ERROR,
                    srv.index,
                    srv.index,
                    n,
                    {
                        "error": text,
                        "participant": srv.name,
                        "host": self.host_name,
                        "pid": os.getpid(),
                        "step": step,
                        "call": _CALL_NAMES[kind],
                    },
                )
            )

    def _instantiate(self, srv: _Served) -> dict[str, Any]:
        from .fmu import FmuPlant

        if srv.plant is not None:
            srv.plant.terminate()
            srv.plant = None
        st = dict(srv.settings or {})
        plant = FmuPlant(
            srv.path,
            srv.name,
            inputs=st.get("inputs", []),
            outputs=st.get("outputs", []),
            states=st.get("states", []),
            Ts=float(st["Ts"]),
            sizes=tuple(st["sizes"]) if st.get("sizes") else None,  # type: ignore[arg-type]
            start_values={
                k: (v[0] if isinstance(v, list) and len(v) == 1 else v)
                for k, v in (st.get("start_values") or {}).items()
            },
            has_feedthrough=bool(st.get("has_feedthrough", True)),
        )
        try:
            plant.setup()
        except BaseException:
            plant.terminate()
            raise
        srv.plant = plant
        return {"participant": srv.name, "sha256": srv.sha256, "fmi": plant.md.fmiVersion}

    def _reply_info(self, srv: _Served, n: int, obj: dict[str, Any]) -> None:
        obj = {**obj, "host": self.host_name, "pid": os.getpid()}
        srv.pub.put(self.signer.json(Kind.PLANT_INFO, srv.index, srv.index, n, obj))


# ------------------------------------------------------------------------------ command line
def build_parser(prog: str = "bipform plant-host") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Serve FMUs of a bipform run over Zenoh, so that the orchestrator on "
        "another host steps them in lock step (settings come from the orchestrator; the FMU "
        "file must be the same bytes as the orchestrator's).",
    )
    p.add_argument("--run", required=True, help="run id to join")
    p.add_argument(
        "--participant",
        "-p",
        action="append",
        required=True,
        metavar="NAME",
        help="participant name (a follower's name, or leader); repeatable, paired in order "
        "with --fmu",
    )
    p.add_argument(
        "--fmu",
        action="append",
        required=True,
        metavar="PATH",
        help="the participant's FMU file; repeatable",
    )
    add_session_args(
        p,
        connect_example="tcp/10.0.0.1:7447",
        listen_help="endpoint to listen on (repeatable; peer default as for bipform agent)",
    )
    p.add_argument(
        "--key-file",
        default=None,
        metavar="F",
        help="this host's key file (written by bipform run; holds no run secret)",
    )
    p.add_argument(
        "--join-timeout",
        type=positive_float,
        default=300.0,
        metavar="S",
        help="seconds to wait for the orchestrator and the configuration (default 300)",
    )
    p.add_argument(
        "--host-name",
        default=None,
        metavar="NAME",
        help="how the orchestrator names this host in its messages (default: the host name)",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no progress lines")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def plant_host_main(argv: Sequence[str] | None = None, *, prog: str = "bipform plant-host") -> int:
    """Parse ``argv`` and serve the FMUs until the run ends; return the exit status."""
    from ...agents.peer.main import load_process_key

    parser = build_parser(prog)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # usage error (2) or --help (0)
        return int(exc.code or 0)
    try:
        validate_run_id(args.run)
        if len(args.participant) != len(args.fmu):
            raise ValueError(
                f"expected one --fmu per --participant, got {len(args.participant)} "
                f"participants and {len(args.fmu)} FMUs"
            )
        if args.join_timeout <= 0:
            raise ValueError("--join-timeout: expected a positive number of seconds")
        require_endpoint(args)
        secret = load_process_key(args.key_file)
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except BipformError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1

    try:
        conf = zenoh_config_from_args(args)
        host = PlantHost(
            args.run,
            list(zip(args.participant, args.fmu)),
            secret,
            config=conf,
            join_timeout=args.join_timeout,
            host_name=args.host_name,
            log=(lambda msg: None) if args.quiet else None,
        )
    except (BipformError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1

    return serve(host, debug=args.debug)


if __name__ == "__main__":
    sys.exit(plant_host_main(prog="python -m bipform.orchestrator.plants.host"))
