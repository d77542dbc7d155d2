"""Lock-step throughput: a bare Zenoh loop, the same loop signed, and the ZenohTransport
exchange loop.

    python bench/zenoh_bench.py [--steps 500] [--repeat 3] [--agents-per-process 1] [--json]

All rows use the paper example's graph (6 agents, law 16) with one process per agent (or
``--agents-per-process K``), peer mode on 127.0.0.1, multicast scouting off, congestion
control BLOCK, and the same message pattern and sizes per step k:

    orchestrator -> agent i : r(k) (node 0's eta, 4 floats) and meas_i(k) (x_i(k), 4 floats)
    agent i -> orchestrator : u_i(k) | eta_i(k)  (6 floats)
    agent j -> agent i      : eta_j(k+1) for every signed link j -> i (4 floats)

``bare``: 8-byte step number + float64 payload + zero padding to the size of the signed
message (header and MAC), no MAC computed or checked, no control law (agents echo fixed
arrays), no plant, no log; the same threading as the real rows (agents handle MEAS / ETA in
the Zenoh callback once the run started; the orchestrator is woken once per step, when every
U is in). ``bare signed``: the same loop, every step message built by the runtime's
``FloatEncoder`` and checked by its ``FloatStream`` (HMAC-SHA256, run tag, step window)
on every receiver, the orchestrator included, with protocol v2's keys: one key per link and
agent channel, one MAC per receiver (an eta_j carries a MAC for each out-neighbour of j,
each receiver checks its own); still no law, plant or log: the floor of a signed lock-step.
``transport``: ``ZenohTransport.exchange`` with the real agent runtime (signed, verified
messages, the control law), fed fixed r and x (no plant, no log). Each repetition starts
fresh processes, runs ``--warmup`` steps, then times ``--steps`` steps; the rows'
repetitions are interleaved and each row reports its median steps/s. ``--agents N`` uses a
generated N-agent scenario instead of the paper example.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import statistics
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

_K = struct.Struct("<Q")
#: what a signed message has beyond the step number and the floats (36 B header - 8 + one
#: 36 B MAC entry): the bare messages carry it as zeros, so both rows move about the same
#: bytes (a signed eta_j carries one entry per out-neighbour of j, protocol v2)
_PAD = bytes(36 - 8 + 36)
_SECRET = bytes(range(32))
ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "specs" / "paper_example.toml"


def _zenoh_config(listen, connect):
    from bipform.agents.peer.session import make_zenoh_config

    return make_zenoh_config(mode="peer", listen=listen, connect=connect, multicast_scouting=False)


#: CPU seconds per step of the last repetition's timed steps: orchestrator, then each agent
#: process (``/proc/<pid>/stat`` utime + stime; load changes them far less than steps/s)
LAST_CPU: list[float] = []
_HZ = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _cpu_ticks(pids: list[int]) -> list[int]:
    """utime + stime (clock ticks) of every pid (0 for one that is gone)."""
    out = []
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rpartition(")")[2].split()
            out.append(int(fields[11]) + int(fields[12]))
        except (OSError, IndexError, ValueError):
            out.append(0)
    return out


def _record_cpu(pids: list[int], before: list[int], steps: int) -> None:
    after = _cpu_ticks(pids)
    LAST_CPU[:] = [(b - a) / _HZ / steps for a, b in zip(before, after, strict=True)]


# -- the bare agent process -------------------------------------------------------------------
def bare_agent(
    run: str,
    ids: list[int],
    links: dict[int, list[int]],
    connect: str,
    sizes: tuple[int, int, int],
    signed: bool = False,
    out: dict[int, list[int]] | None = None,
) -> int:
    """Bare agents: same keys, message pattern and message sizes as the runtime, the same
    threading (a worker thread for the join, then MEAS / ETA handled in the Zenoh callback,
    one lock), no arithmetic; no MAC, or (``signed``) the runtime's signing and checking of
    every step message and nothing else: protocol v2, the keys the orchestrator hands these
    agents (their links and channels only) and one MAC per receiver (``out``: node j -> the
    agents with an in-link from j)."""
    import zenoh
    from bipform.agents.peer.keyring import PeerKeyRing, RunKeyRing
    from bipform.agents.peer.keys import RunKeys
    from bipform.agents.peer.wire import Kind, Signer, Verifier

    n_meas, n_u, h = sizes
    keys = RunKeys(run)
    q: queue.SimpleQueue = queue.SimpleQueue()
    s = zenoh.open(_zenoh_config(["tcp/127.0.0.1:0"], [connect]))
    block = zenoh.CongestionControl.BLOCK
    keep: list[Any] = []
    lock = threading.Lock()
    direct = [False]

    local = set(ids)
    need = {i: set(links[i]) for i in ids}
    subs_of: dict[int, list[int]] = {}
    for i in ids:
        for j in links[i]:
            subs_of.setdefault(j, []).append(i)
    eta_pad = np.arange(h, dtype="<f8").tobytes() + _PAD
    u_pad = np.arange(n_u + h, dtype="<f8").tobytes() + _PAD
    # signed: the runtime's step-path encoders and checkers (specs/protocol.md section 5),
    # with what the CONFIG replies would hand this process (section 7.2)
    orch = RunKeyRing(_SECRET, run, out=out or {})
    ring = PeerKeyRing()
    for i in ids:
        ring.add(orch.agent_keys(i), out={i: orch.out.get(i, ())})
    signer = Signer(ring, run)
    verifier = {i: Verifier(ring, run, me=i) for i in ids}
    eta_vals, u_vals = np.arange(h, dtype=float), np.arange(n_u + h, dtype=float)
    eta_enc = {i: signer.float_stream(Kind.ETA, i, i, h) for i in ids}
    u_enc = {i: signer.float_stream(Kind.U, i, i, n_u + h) for i in ids}
    meas_chk = {i: verifier[i].float_stream(Kind.MEAS, 0, i, n_meas) for i in ids}
    eta_chk = {(i, j): verifier[i].float_stream(Kind.ETA, j, j, h) for i in ids for j in links[i]}
    step = dict.fromkeys(ids, 0)
    u_sent = dict.fromkeys(ids, False)
    meas: dict[int, set[int]] = {i: set() for i in ids}
    etas: dict[tuple[int, int], set[int]] = {}
    pending: list[tuple[str, int, bytes]] = []

    def publish_eta(i: int, k: int) -> None:
        data = eta_enc[i].encode(k, eta_vals) if signed else _K.pack(k) + eta_pad
        pub_eta[i].put(data)
        if i in subs_of:
            pending.append(("eta", i, data))

    def advance(i: int) -> None:
        while True:
            k = step[i]
            if not u_sent[i]:
                if k not in meas[i]:
                    return
                meas[i].discard(k)
                pub_u[i].put(u_enc[i].encode(k, u_vals) if signed else _K.pack(k) + u_pad)
                u_sent[i] = True
            have = etas.get((i, k), set())
            if not need[i] <= have:
                return
            etas.pop((i, k), None)
            u_sent[i] = False
            step[i] = k + 1
            publish_eta(i, k + 1)

    def step_of(chk: Any, data: bytes) -> int | None:
        if not signed:
            return _K.unpack_from(data)[0]
        got = chk.verify(data)
        return None if got is None else got[0]

    def handle(tag: str, val: int, data: bytes) -> None:
        if tag == "meas":
            k = step_of(meas_chk[val], data)
            if k is None:
                return
            meas[val].add(k)
            advance(val)
        else:
            for i in subs_of.get(val, ()):  # each receiver checks its own MAC (v2)
                k = step_of(eta_chk.get((i, val)), data)
                if k is not None and k >= step[i]:
                    etas.setdefault((i, k), set()).add(val)
                    advance(i)
        while pending:
            handle(*pending.pop())

    def cb(tag: str, val: int) -> zenoh.handlers.Callback:
        def on(sample: zenoh.Sample, put=q.put) -> None:
            data = sample.payload.to_bytes()
            with lock:
                if direct[0] and tag != "ctl":
                    handle(tag, val, data)
                    return
            put((tag, val, data))

        return zenoh.handlers.Callback(on, indirect=False)

    pub_eta = {
        i: s.declare_publisher(
            keys.eta(i), congestion_control=block, allowed_destination=zenoh.Locality.REMOTE
        )
        for i in ids
    }
    pub_u = {i: s.declare_publisher(keys.u(i), congestion_control=block) for i in ids}
    keep += [*pub_eta.values(), *pub_u.values()]
    keep.append(s.declare_subscriber(keys.control, cb("ctl", 0)))
    for i in ids:
        keep.append(s.declare_subscriber(keys.meas(i), cb("meas", i)))
    for j in sorted(set(subs_of) - local):
        keep.append(s.declare_subscriber(keys.eta(j), cb("eta", j)))
    keep.append(s.liveliness().declare_token(keys.alive_agent(ids[0])))

    next_hello = 0.0
    while True:
        if not direct[0] and time.monotonic() >= next_hello:
            with lock:
                for i in ids:
                    publish_eta(i, 0)
            next_hello = time.monotonic() + 0.05
        try:
            tag, val, data = q.get(timeout=0.05 if not direct[0] else 30)
        except queue.Empty:
            if direct[0]:
                break
            continue
        with lock:
            if tag == "ctl":
                cmd = data.decode()
                if cmd == "stop":
                    break
                if cmd == "probe":
                    for i in ids:
                        if (need[i] - {0}) <= etas.get((i, 0), set()):
                            pub_u[i].put(b"ready")
                continue
            handle(tag, val, data)
            if tag == "meas" and not direct[0]:  # the run started: what is queued, then direct
                while True:
                    try:
                        ev = q.get_nowait()
                    except queue.Empty:
                        break
                    if ev[0] == "ctl":
                        q.put(ev)
                        break
                    handle(*ev)
                direct[0] = True
    direct[0] = False
    for obj in reversed(keep):
        obj.undeclare()
    s.close()
    return 0


# -- rows -------------------------------------------------------------------------------------
_SCENARIO: dict[str, int] = {"agents": 0}


def _paper():
    """The paper example, or (``--agents N``) a generated N-agent scenario."""
    from bipform.agents.control.design import design
    from bipform.agents.control.laws import agent_configs
    from bipform.orchestrator.spec import load_scenario

    if _SCENARIO["agents"]:
        from bipform.agents.control.generate import generate_scenario

        sc = generate_scenario(_SCENARIO["agents"], seed=1)
    else:
        sc = load_scenario(SPEC)
    return sc, agent_configs(sc, design(sc))


def bare_row(steps: int, warmup: int, per_process: int, signed: bool = False) -> float:
    """One repetition of the bare loop (``signed``: every step message signed and checked as
    the runtime does it); returns steps/s."""
    import zenoh
    from bipform.agents.peer.keyring import RunKeyRing
    from bipform.agents.peer.keys import RunKeys
    from bipform.agents.peer.wire import Kind, Signer, Verifier
    from bipform.orchestrator.transports.zenoh import free_port

    sc, configs = _paper()
    run = f"bare-{os.getpid()}-{time.monotonic_ns() % 10**6}"
    keys = RunKeys(run)
    ep = f"tcp/127.0.0.1:{free_port()}"
    s = zenoh.open(_zenoh_config([ep], []))
    block = zenoh.CongestionControl.BLOCK
    q: queue.SimpleQueue = queue.SimpleQueue()
    ids = [c.i for c in configs]
    slot = {i: n for n, i in enumerate(ids)}
    keep: list[Any] = []
    # as ZenohTransport: U of the step being collected is gathered in the callback, and the
    # worker is woken once, when every agent's U is in
    lock = threading.Lock()
    collect: list[bytes | None] = [None]
    seen: set[int] = set()
    c0 = configs[0]
    sizes = (int(c0.K1.shape[1]), c0.m, int(c0.eta0.shape[0]))
    out: dict[int, list[int]] = {}
    for c in configs:
        for j in c.neighbours:
            out.setdefault(int(j), []).append(c.i)
    ring = RunKeyRing(_SECRET, run, out=out, control=ids)  # the orchestrator's keys (v2)
    signer, verifier = Signer(ring, run), Verifier(ring, run, me=0)
    u_chk = {i: verifier.float_stream(Kind.U, i, i, sizes[1] + sizes[2]) for i in ids}
    r_enc = signer.float_stream(Kind.ETA, 0, 0, sizes[2])
    meas_enc = [signer.float_stream(Kind.MEAS, 0, i, sizes[0]) for i in ids]

    def is_u_of_step(i: int, data: bytes) -> bool:
        if collect[0] is None:
            return False
        if not signed:
            return data[:8] == collect[0]
        got = u_chk[i].verify(data)
        return got is not None and _K.pack(got[0]) == collect[0]

    for i in ids:

        def on(sample, put=q.put, i=i):
            data = sample.payload.to_bytes()
            with lock:
                if is_u_of_step(i, data):
                    seen.add(i)
                    if len(seen) == len(ids):
                        put((0, b"all"))
                    return
            put((i, data))

        keep.append(s.declare_subscriber(keys.u(i), zenoh.handlers.Callback(on, indirect=False)))
    pub_r = s.declare_publisher(keys.eta(0), congestion_control=block)
    pub_meas = [s.declare_publisher(keys.meas(i), congestion_control=block) for i in ids]
    pub_ctl = s.declare_publisher(keys.control, congestion_control=block)
    keep += [pub_r, *pub_meas, pub_ctl]
    procs = []
    for n in range(0, len(ids), per_process):
        group = ids[n : n + per_process]
        links = {i: list(configs[slot[i]].neighbours) for i in group}
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    __file__,
                    "--bare-agent",
                    json.dumps(
                        {
                            "run": run,
                            "ids": group,
                            "links": {str(i): v for i, v in links.items()},
                            "connect": ep,
                            "sizes": sizes,
                            "signed": signed,
                            "out": {str(j): v for j, v in out.items()},
                        }
                    ),
                ]
            )
        )
    try:
        ready: set[int] = set()
        deadline = time.monotonic() + 60
        while len(ready) < len(ids):
            if time.monotonic() > deadline:
                raise RuntimeError(f"bare agents not ready: {sorted(set(ids) - ready)}")
            pub_ctl.put(b"probe")
            t_end = time.monotonic() + 0.05
            while (left := t_end - time.monotonic()) > 0:
                try:
                    i, data = q.get(timeout=left)
                except queue.Empty:
                    break
                if data == b"ready":
                    ready.add(i)
        r = np.zeros(sizes[2]).tobytes() + _PAD
        x = np.zeros(sizes[0]).tobytes() + _PAD
        r_vals, x_vals = np.zeros(sizes[2]), np.zeros(sizes[0])

        def step(k: int) -> None:
            kb = _K.pack(k)
            with lock:
                collect[0] = kb
                seen.clear()
            if signed:
                pub_r.put(r_enc.encode(k, r_vals))
                for p, enc in zip(pub_meas, meas_enc):
                    p.put(enc.encode(k, x_vals))
            else:
                pub_r.put(kb + r)
                for p in pub_meas:
                    p.put(kb + x)
            while q.get(timeout=10)[1] != b"all":
                pass

        for k in range(warmup):
            step(k)
        pids = [os.getpid(), *(p.pid for p in procs)]
        ticks = _cpu_ticks(pids)
        t0 = time.perf_counter()
        for k in range(warmup, warmup + steps):
            step(k)
        rate = steps / (time.perf_counter() - t0)
        _record_cpu(pids, ticks, steps)
        return rate
    finally:
        pub_ctl.put(b"stop")
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for obj in reversed(keep):
            obj.undeclare()
        s.close()


def transport_row(steps: int, warmup: int, per_process: int) -> float:
    """One repetition of the ZenohTransport exchange loop; returns steps/s."""
    from bipform.orchestrator.transport import RunSetup
    from bipform.orchestrator.transports.zenoh import ZenohTransport

    sc, configs = _paper()
    r = np.array(sc.leader.r0, dtype=float)
    meas = [np.array(f.x0, dtype=float) for f in sc.followers]
    tr = ZenohTransport(agents_per_process=per_process)
    try:
        tr.start(
            RunSetup(f"bench-{os.getpid()}-{time.monotonic_ns() % 10**6}", configs, timeout=10)
        )
        for k in range(warmup):
            tr.exchange(k, r, meas)
        pids = [os.getpid(), *(p.pid for p in tr.processes)]
        ticks = _cpu_ticks(pids)
        t0 = time.perf_counter()
        for k in range(warmup, warmup + steps):
            tr.exchange(k, r, meas)
        rate = steps / (time.perf_counter() - t0)
        _record_cpu(pids, ticks, steps)
        return rate
    finally:
        tr.close()


def bare_signed_row(steps: int, warmup: int, per_process: int) -> float:
    """One repetition of the bare loop with signed, checked messages; returns steps/s."""
    return bare_row(steps, warmup, per_process, signed=True)


ROWS = {
    "bare zenoh lock-step (no MAC, no law)": bare_row,
    "bare, signed and checked (no law)": bare_signed_row,
    "ZenohTransport.exchange": transport_row,
}
#: ``--rows`` names of the rows, in ROWS order
ROW_NAMES = dict(zip(("bare", "bare_signed", "transport"), ROWS, strict=True))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--warmup", type=int, default=50)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--agents-per-process", type=int, default=1)
    p.add_argument(
        "--agents",
        type=int,
        default=0,
        help="a generated N-agent scenario instead of the paper example",
    )
    p.add_argument(
        "--rows",
        default=",".join(ROW_NAMES),
        help="comma-separated rows to run (default: all): " + ", ".join(ROW_NAMES),
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--bare-agent", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.bare_agent is not None:
        spec = json.loads(args.bare_agent)
        return bare_agent(
            spec["run"],
            spec["ids"],
            {int(i): v for i, v in spec["links"].items()},
            spec["connect"],
            tuple(spec["sizes"]),
            bool(spec.get("signed", False)),
            {int(j): v for j, v in spec.get("out", {}).items()},
        )
    _SCENARIO["agents"] = args.agents
    wanted = [w.strip() for w in args.rows.split(",") if w.strip()]
    bad = [w for w in wanted if w not in ROW_NAMES]
    if bad or not wanted:
        p.error(f"--rows: expected some of {', '.join(ROW_NAMES)}, got {args.rows!r}")
    rows = {ROW_NAMES[w]: ROWS[ROW_NAMES[w]] for w in ROW_NAMES if w in wanted}
    results: dict[str, dict] = {}
    rates: dict[str, list[float]] = {name: [] for name in rows}
    cpus: dict[str, list[list[float]]] = {name: [] for name in rows}
    for _ in range(args.repeat):  # interleaved, so that load changes hit every row alike
        for name, fn in rows.items():
            rates[name].append(fn(args.steps, args.warmup, args.agents_per_process))
            cpus[name].append(list(LAST_CPU))
    for name, runs in rates.items():
        # per process (orchestrator first), the median over repetitions, in us per step
        cpu = [statistics.median(c) * 1e6 for c in zip(*cpus[name], strict=True)]
        results[name] = {"median": statistics.median(runs), "runs": runs, "cpu_us_per_step": cpu}
        if not args.json:
            print(
                f"{name:<40} {statistics.median(runs):8.0f} steps/s   "
                f"(runs: {', '.join(f'{x:.0f}' for x in runs)}; CPU us/step orchestrator "
                f"{cpu[0]:.0f}, agent processes {' '.join(f'{c:.0f}' for c in cpu[1:])})",
                flush=True,
            )
    med = {w: results[n]["median"] for w, n in ROW_NAMES.items() if n in results}
    ratios = {
        f"{a.replace('_', ' ')} / {b.replace('_', ' ')}": med[a] / med[b]
        for a, b in (("transport", "bare"), ("transport", "bare_signed"), ("bare_signed", "bare"))
        if a in med and b in med
    }
    graph = f"generated, {args.agents} agents" if args.agents else "paper example, 6 agents"
    layout = f"{graph}, {args.agents_per_process} per process"
    if args.json:
        print(
            json.dumps(
                {
                    "layout": layout,
                    "steps": args.steps,
                    "rows": results,
                    "ratios": ratios,
                }
            )
        )
    else:
        for name, ratio in ratios.items():
            print(f"{'ratio ' + name:<40} {ratio:8.2f}")
        print(f"({layout}, {args.steps} steps, median of {args.repeat})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
