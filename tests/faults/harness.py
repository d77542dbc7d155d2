"""One real bipform run with a fault injected at step k (bipform's fault-injection suite).

    python tests/faults/harness.py SPEC OUT.mcap --status STATUS.jsonl
        [--fault none|kill-agent|stop-agent|kill-orchestrator] [--at K] [--victim I]
        [--intruder record|dup|outsider|insider] [--connect-at K1] [--attack-at K2]
        [--capture FILE] [--replay FILE]
        [--inject SPEC] [--agent-inject [IDS:]SPEC ...]
        [--steps N] [--run-id R] [--secret HEX] [--timeout S] [--grace S] [--fmu-dir D]

The run is what ``bipform run`` does, for real: the scenario's plants are FMUs stepped by
the lock-step master (:func:`bipform.orchestrator.master.run`), every controller is its own
Zenoh peer process (:class:`~bipform.orchestrator.transports.zenoh.ZenohTransport`, one agent
per process, 127.0.0.1, multicast scouting off), and every step goes to an MCAP log
(:class:`~bipform.orchestrator.log.mcaplog.McapLogger`, ``threaded=False``). An injector observer,
after the logger, acts when step k is complete:

``kill-agent``         SIGKILL agent I's process (then reaps it, so the exit status is known)
``stop-agent``         SIGSTOP agent I's process (it hangs: sockets open, nothing answers)
``kill-orchestrator``  SIGKILL this process (nothing is finished: the log is cut where it is)

FMU faults come with the spec (``tests/faults/faultyplant.py``: ``fault_step``, ``fault_mode``).
So do link policies (``[[graph.link_policy]]``: handed to the transport as ``bipform run``
does). ``--inject SPEC`` is bipform's own fault injection (``bipform run --inject``: delay,
reorder, duplicate the orchestrator's and, unless ``--agent-inject``, every agent's outgoing
messages); ``--agent-inject [IDS:]SPEC`` the agents' (e.g. ``2:stop=40,resume=1200``: agent
2's process stops itself after putting u_2(40) and is continued 1.2 s later).

``--intruder MODE`` starts ``tests/faults/intruder.py`` (its own Zenoh session, connected to
this run's endpoint), lets it mesh at step K1 and, at step K2, makes it attack (``dup``:
duplicate every genuine message from K1 to K2, then replay some of step <= K2 - 2;
``outsider``: forged messages without the secret and a replay of ``--replay`` (an earlier
run); ``insider``: malformed messages signed with the run's secret and the earlier run's
messages moved onto this run's keys; ``record``: only capture genuine messages to
``--capture``). The lock-step waits while the intruder meshes and attacks, so each forged
message reaches its receivers at a known step. From the intruder's report and the run's
signed graph the harness computes how many rejections every receiver must count.

Output: JSON lines in ``--status`` (``started`` with the pids and the endpoint, one ``step``
line per completed step with the last step flushed to disk, ``fault``) and, when the run
returns, one JSON object on stdout (status, error, completed, stats, timings, expected
rejections). Times are ``time.monotonic()`` (CLOCK_MONOTONIC: comparable across processes).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import resource
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
INTRUDER = HERE / "intruder.py"
FAULTS = ("none", "kill-agent", "stop-agent", "kill-orchestrator")
INTRUDER_MODES = ("record", "dup", "outsider", "insider", "squatter", "tokens")


class Status:
    """JSON lines, flushed at once (the process may be killed right after a write)."""

    def __init__(self, path: str | None) -> None:
        self._f = open(path, "a", encoding="utf-8") if path else None  # noqa: SIM115

    def write(self, **event: Any) -> None:
        if self._f is not None:
            self._f.write(json.dumps(event) + "\n")
            self._f.flush()


class TimedTransport:
    """Delegates to a ZenohTransport and notes when (and how) an exchange failed.

    The master's ``meanwhile`` (step k-1 to the observers, where the Injector strikes) runs
    before step k's messages go out, not while the agents work on step k: a fault "at step
    k" then happens between steps k and k+1, which the tests' step numbers count on.
    """

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name = inner.name
        self.t_error: float | None = None
        self.error_type: str | None = None
        self.squatter: Intruder | None = None  # answers the configuration queries first
        self.reports: dict[str, Any] = {}

    def start(self, setup: Any) -> None:
        if self.squatter is not None:
            # the orchestrator is up (session, queryable, token), no agent yet: the squatter
            # joins the mesh and answers every configuration query with forgeries
            self.inner.prepare(setup)
            self.reports["ready"] = self.squatter.ask(
                30.0, cmd="connect", endpoints=list(self.inner.endpoints), peers=1, keys={},
                sizes={"h": 0, "u": {}, "meas": {}},
            )  # fmt: skip
            self.reports["squat"] = self.squatter.ask(10.0, cmd="squat")
        self.inner.start(setup)

    def exchange(self, k: int, r: Any, meas: Any, meanwhile: Any = None) -> Any:
        try:
            if meanwhile is not None:
                meanwhile()
            return self.inner.exchange(k, r, meas)
        except BaseException as exc:
            self.t_error = time.monotonic()
            self.error_type = type(exc).__name__
            raise

    def stats(self) -> dict[str, Any]:
        return self.inner.stats()

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str) -> Any:  # e.g. prepare(), if the transport has one
        return getattr(self.inner, name)


class Intruder:
    """The intruder process, driven by JSON lines on its stdin / stdout."""

    def __init__(
        self,
        mode: str,
        run_id: str,
        secret: bytes,
        capture: str | None,
        replay: str | None,
        configs: Sequence[Any] = (),
    ) -> None:
        env = dict(os.environ)
        env.pop("BIPFORM_SECRET", None)
        if mode == "insider":  # agent 2's keys: what its CONFIG hands a compromised agent 2
            from bipform.agents.peer.keyring import RunKeyRing

            out: dict[int, list[int]] = {}
            for c in configs:
                for j in c.neighbours:
                    out.setdefault(int(j), []).append(c.i)
            ring = RunKeyRing(secret, run_id, out=out)
            env["BIPFORM_INSIDER_KEYS"] = json.dumps(
                {
                    "keys": {ch: k.hex() for ch, k in ring.agent_keys(2).items()},
                    "out": {"2": list(ring.out.get(2, ()))},
                }
            )
        argv = [sys.executable, str(INTRUDER), "--mode", mode, "--run", run_id]
        if capture:
            argv += ["--capture", capture]
        if replay:
            argv += ["--replay", replay]
        self.proc = subprocess.Popen(
            argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
        )
        self._lines: queue.SimpleQueue = queue.SimpleQueue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._lines.put(line)
        self._lines.put(None)

    def ask(self, timeout: float, **cmd: Any) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self._lines.get(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                raise TimeoutError(
                    f"intruder: no answer to {cmd['cmd']!r} within {timeout:g} s"
                ) from None
            if line is None:
                raise RuntimeError(f"intruder exited (status {self.proc.wait()}) during {cmd}")
            if line.startswith("{"):
                reply = json.loads(line)
                if reply.get("error"):
                    raise RuntimeError(f"intruder: {reply['error']}")
                return reply

    def close(self) -> int | None:
        try:
            if self.proc.poll() is None and self.proc.stdin is not None:
                self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
                self.proc.stdin.flush()
                self.proc.stdin.close()
        except (BrokenPipeError, OSError):
            pass
        try:
            return self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            return None


def subscribers(configs: Sequence[Any], keys: Any) -> dict[str, list[str]]:
    """Key expression -> the receivers (verifiers) a message put on it reaches.

    Receivers are named as in ``ZenohTransport.stats()``: ``orchestrator``, ``agent <i>``
    (an agent's own verifier: eta of its in-neighbours, its measurement) and ``process <i>``
    (the control key's verifier of the process whose first hosted agent is i; one agent per
    process here).
    """
    out: dict[str, list[str]] = {}
    ids = [c.i for c in configs]
    for j in [0, *ids]:
        out[keys.eta(j)] = [f"agent {c.i}" for c in configs if j in c.neighbours]
    for i in ids:
        out[keys.u(i)] = ["orchestrator"]
        out[keys.meas(i)] = [f"agent {i}"]
    out[keys.control] = [f"process {i}" for i in ids]
    return out


def receiver_ids(configs: Sequence[Any], keys: Any) -> dict[str, list[int]]:
    """Key expression -> the receiver ids whose MAC entries a message put on it carries."""
    out: dict[str, list[int]] = {}
    ids = [c.i for c in configs]
    for j in [0, *ids]:
        out[keys.eta(j)] = [c.i for c in configs if j in c.neighbours]
    for i in ids:
        out[keys.u(i)] = [0]
        out[keys.meas(i)] = [i]
    out[keys.control] = list(ids)
    return out


def expected_rejections(
    puts: Sequence[dict[str, Any]], subs: dict[str, list[str]]
) -> dict[str, dict[str, int]]:
    """{receiver: {reason: count}} for the intruder's report of what it put where."""
    out: dict[str, dict[str, int]] = {}
    for p in puts:
        for rcv in subs.get(p["key"], []):
            reason = p.get("reasons", {}).get(rcv, p["reason"])
            slot = out.setdefault(rcv, {})
            slot[reason] = slot.get(reason, 0) + int(p["n"])
    return out


class Injector:
    """An observer after the MCAP logger: performs the fault when step k is complete."""

    def __init__(
        self,
        args: argparse.Namespace,
        transport: Any,
        timed: TimedTransport,
        logger: Any,
        status: Status,
        intruder: Intruder | None,
    ) -> None:
        self.args = args
        self.tr = transport
        self.timed = timed
        self.logger = logger
        self.status = status
        self.intruder = intruder
        self.flushed = -1
        self._bytes = -1
        self.t_fault: float | None = None
        self.t_last_step: float | None = None
        self.victim_pid: int | None = None
        self.puts: list[dict[str, Any]] = []
        self.reports: dict[str, Any] = {}
        self.configs: tuple = ()

    def start(self, info: Any) -> None:
        from bipform.agents.control.laws import agent_configs

        self.configs = tuple(agent_configs(info.scenario, info.design))
        self._bytes = self.logger.bytes_written

    def _victim(self) -> subprocess.Popen:
        want = str(self.args.victim)
        for p in self.tr.processes:
            argv = p.args
            if argv[argv.index("--agent") + 1] == want:
                return p
        raise RuntimeError(f"no process hosts agent {want}")

    def step_complete(self, k: int, rec: Any) -> None:
        a = self.args
        if self.logger.bytes_written != self._bytes:  # the logger flushed after this step
            self._bytes = self.logger.bytes_written
            self.flushed = k
        if k == 0:
            self.status.write(
                event="started",
                run_id=self.tr.run_id,
                endpoints=list(self.tr.endpoints),
                pids=[p.pid for p in self.tr.processes],
                agents=[c.i for c in self.configs],
                intruder_pid=self.intruder.proc.pid if self.intruder else None,
                harness_pid=os.getpid(),
            )
        self.t_last_step = time.monotonic()
        self.status.write(event="step", k=k, t=self.t_last_step, flushed=self.flushed)
        if self.intruder is not None:
            self._intrude(k)
        if a.fault == "none" or k != a.at:
            return
        if a.fault == "kill-orchestrator":
            self.t_fault = time.monotonic()
            self.status.write(
                event="fault",
                fault=a.fault,
                k=k,
                t=self.t_fault,
                pid=os.getpid(),
                flushed=self.flushed,
            )
            os.kill(os.getpid(), signal.SIGKILL)
        victim = self._victim()
        self.victim_pid = victim.pid
        if a.fault == "kill-agent":
            victim.send_signal(signal.SIGKILL)
            victim.wait(5)  # reaped here: the transport sees the exit status at once
        elif a.fault == "stop-agent":
            os.kill(victim.pid, signal.SIGSTOP)
            _wait_stopped(victim.pid, 5.0)
        self.t_fault = time.monotonic()
        self.status.write(
            event="fault", fault=a.fault, k=k, t=self.t_fault, pid=victim.pid, agent=a.victim
        )

    def _intrude(self, k: int) -> None:
        a = self.args
        it = self.intruder
        assert it is not None
        if k == a.connect_at:
            from bipform.agents.peer.keys import RunKeys

            subs = subscribers(self.configs, RunKeys(self.tr.run_id))
            self.subs = subs
            c0 = self.configs[0]
            sizes = {
                "h": int(c0.eta0.shape[0]),
                "u": {
                    str(c.i): c.m
                    + int(c.eta0.shape[0])
                    + (0 if c.xhat0 is None else int(c.xhat0.shape[0]))
                    for c in self.configs
                },
                "meas": {
                    str(c.i): int(c.K1.shape[1])
                    if c.law == "state"
                    else (0 if c.C is None else int(c.C.shape[0]))
                    for c in self.configs
                },
            }
            self.reports["ready"] = it.ask(
                30.0,
                cmd="connect",
                endpoints=list(self.tr.endpoints),
                peers=len(self.tr.processes) + 1,
                keys={key: len(v) for key, v in subs.items()},
                ids=receiver_ids(self.configs, RunKeys(self.tr.run_id)),
                sizes=sizes,
            )
            if a.intruder == "tokens":
                self.reports["tokens"] = it.ask(10.0, cmd="tokens", agents=[a.victim])
            if a.intruder == "dup":
                it.ask(10.0, cmd="dup_on")
        if k == a.attack_at and a.intruder not in ("tokens", "squatter"):
            if a.intruder == "record":
                self.reports["saved"] = it.ask(20.0, cmd="save")
            elif a.intruder == "dup":
                rep = it.ask(20.0, cmd="dup_off")
                self.reports["dup"] = rep
                self.puts += rep["puts"]
                rep = it.ask(20.0, cmd="replay_steps", k=k)
                self.reports["replay_steps"] = rep
                self.puts += rep["puts"]
            else:
                rep = it.ask(20.0, cmd="attack", k=k)
                self.reports["attack"] = rep
                self.puts += rep["puts"]

    def finish(self, result: Any) -> None:
        pass


def _wait_stopped(pid: int, timeout: float) -> None:
    """Bounded poll until /proc says the process is stopped (state T)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] in ("T", "t"):
                    return
        except FileNotFoundError:
            return
        time.sleep(0.005)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("spec")
    ap.add_argument("out")
    ap.add_argument("--status", default=None)
    ap.add_argument("--fault", choices=FAULTS, default="none")
    ap.add_argument("--at", type=int, default=-1, help="the step after which the fault happens")
    ap.add_argument("--victim", type=int, default=2, help="agent id of kill-/stop-agent")
    ap.add_argument("--intruder", choices=INTRUDER_MODES, default=None)
    ap.add_argument("--connect-at", type=int, default=20)
    ap.add_argument("--attack-at", type=int, default=60)
    ap.add_argument("--capture", default=None)
    ap.add_argument("--replay", default=None)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--run-id", default=None)
    ap.add_argument("--secret", default=None, help="hex; default random")
    ap.add_argument("--timeout", type=float, default=2.0)
    ap.add_argument("--grace", type=float, default=1.0)
    ap.add_argument("--fmu-dir", default=None)
    ap.add_argument("--inject", default=None, help="bipform run --inject SPEC")
    ap.add_argument("--agent-inject", action="append", default=None, metavar="[IDS:]SPEC")
    args = ap.parse_args(argv)
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))  # crashing FMUs: no core files

    from bipform.agents.control.design import design
    from bipform.orchestrator.cli import _inject_options, load_resolved
    from bipform.orchestrator.log.mcaplog import McapLogger
    from bipform.orchestrator.master import new_run_id, run
    from bipform.orchestrator.spec import link_policy_of
    from bipform.orchestrator.transports.zenoh import ZenohTransport

    sc = load_resolved(args.spec, quiet=True)
    dsg = design(sc, sc.run.law)
    run_id = args.run_id or new_run_id("faults")
    secret = bytes.fromhex(args.secret) if args.secret else os.urandom(32)
    status = Status(args.status)
    from bipform.agents.control.laws import agent_configs

    intruder = (
        Intruder(args.intruder, run_id, secret, args.capture, args.replay, agent_configs(sc, dsg))
        if args.intruder
        else None
    )
    inject, agent_inject = _inject_options(
        argparse.Namespace(inject=args.inject, agent_inject=args.agent_inject, transport="zenoh")
    )
    zt = ZenohTransport(
        agents_per_process=1,
        timeout=args.timeout,
        grace=args.grace,
        join_timeout=60,
        link_policy=link_policy_of(sc) or None,
        inject=inject,
        agent_inject=agent_inject,
    )
    timed = TimedTransport(zt)
    if args.intruder == "squatter":
        timed.squatter = intruder
    logger = McapLogger(args.out, threaded=False, seal_secret=secret)
    injector = Injector(args, zt, timed, logger, status, intruder)
    t0 = time.monotonic()
    try:
        res = run(
            sc,
            steps=args.steps,
            transport=timed,
            observers=[logger, injector],
            fmu_dir=args.fmu_dir,
            run_id=run_id,
            secret=secret,
            timeout=args.timeout,
            design=dsg,
        )
    finally:
        if intruder is not None and args.intruder == "squatter":
            try:
                timed.reports["squat_off"] = intruder.ask(10.0, cmd="squat_off")
            except (RuntimeError, TimeoutError) as exc:
                timed.reports["squat_off"] = {"error": str(exc)}
        intruder_status = intruder.close() if intruder is not None else None
    t_end = time.monotonic()
    subs = getattr(injector, "subs", None)
    out = {
        "run_id": run_id,
        "status": res.status,
        "error": res.error,
        "completed": res.completed,
        "stats": res.stats,
        "converged": res.converged,
        "t_start": t0,
        "t_end": t_end,
        "t_fault": injector.t_fault,
        "t_last_step": injector.t_last_step,
        "t_error": timed.t_error,
        "error_type": timed.error_type,
        "victim_pid": injector.victim_pid,
        "pids": [p.pid for p in zt.processes],
        "returncodes": [p.poll() for p in zt.processes],
        "flushed": injector.flushed,
        "intruder": {**timed.reports, **injector.reports},
        "intruder_status": intruder_status,
        "puts": injector.puts,
        "expected_rejections": expected_rejections(injector.puts, subs) if subs else {},
    }
    status.write(event="end", t=t_end)
    print(json.dumps(out, default=str), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
