"""Per-message and per-agent-step costs of a lock-step, and the step-period model built on them.

    python bench/msgcost.py [--agents 24] [--steps 300] [--netns] [--delay-ms 5] [--json F]

Microbenchmarks (each prints one figure, microseconds):

``compute``  in one process, no Zenoh: the runtime's own objects (agents/peer/wire.py
             encoders and checkers with protocol v2's keys, ``AgentController``) for a
             generated N-agent scenario: per message sign MEAS, verify MEAS, ``control``, sign
             U, verify U (at the orchestrator), verify one ETA, ``observe``, sign ETA; and a
             thread hand-off (queue put -> get in another thread).
``zenoh``    two processes, peer mode, one TCP link, congestion control BLOCK, payloads of
             the size of a signed MEAS: the round trip of one message (main thread put ->
             peer's callback put -> callback -> queue -> main thread, the orchestrator's own
             path), the caller's time of one put in a burst of N puts to N subscribed keys
             (the fan-out), and the receiver's time per message in a burst of N messages the
             peer puts back-to-back on N keys (the fan-in; an upper bound: when the sender is
             slower than the receiver it measures the sender). On 127.0.0.1 (``lo``) and, with
             ``--netns`` as root, across a veth pair between two network namespaces through
             a bridge (``veth``, tests/netns.py).
``inject``   the same round trip with both ends putting through the runtime's
             :class:`~bipform.agents.peer.faults.Injector` (``--inject delay=MS``) and the
             peer's handling in a worker thread (the runtime leaves direct mode when it
             injects): the overhead beyond RTT + 2 d.

The model (:func:`predict`; the arithmetic is pinned by tests/test_scaling_model.py, the
derivation and its limits are in specs/scaling.md):

    T_path = max(N c_out + L + K c_agent + c_recv,  N (c_out + c_recv)) + N c_verify_u + c_wake
    T_cpu  = (N (c_out + c_recv + c_verify_u) + N c_agent_cpu) / cores        (shared cores)
    T      = max(T_path, T_cpu) + N c_plant

with c_out = sign MEAS + put, L = RTT + 2 d (+ the injector's overhead when d > 0),
c_agent = verify MEAS + control + sign U + put + deg (verify ETA) + observe + sign ETA + put
(+ 2 hand-offs in worker mode), c_agent_cpu = c_agent + deg_remote c_recv, K agents per
process. ``cores`` is None when every process has its own cores (the 50-host layout).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import statistics
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
_SECRET = bytes(range(32))
US = 1e6


# ------------------------------------------------------------------------------ the model
@dataclass(frozen=True)
class Costs:
    """Measured costs, microseconds (per message unless said otherwise).

    sign_meas, put : the orchestrator's sign and put of one MEAS (its fan-out, per agent).
    recv : receiving one message in a Zenoh callback (per U at the orchestrator, per MEAS
        or remote ETA at an agent process).
    verify_u : the orchestrator's check of one U.
    agent : one agent-step in a packed process on the step path (verify MEAS, control,
        sign and put U, verify deg ETAs, observe, sign and put ETA).
    handoff : one thread hand-off (queue put -> get), per message in worker mode.
    wake : the orchestrator worker's wake-up once every U is in.
    rtt : {link name: one message's round trip}.
    inject_overhead : round trip with both ends injecting ``delay`` minus RTT minus 2 delay.
    plant : one FMU step as the master runs it (0: no plants).
    deg_remote : mean in-links per agent from other processes (extra receives, off the path).
    fixed : what a step costs beyond these on the path (the intercept of the packed fit, less
        RTT and wake), once per step.
    """

    sign_meas: float
    put: float
    recv: float
    verify_u: float
    agent: float
    handoff: float
    wake: float
    rtt: Mapping[str, float]
    inject_overhead: float = 0.0
    plant: float = 0.0
    deg_remote: float = 0.0
    fixed: float = 0.0

    def __post_init__(self) -> None:
        for name in ("sign_meas", "put", "recv", "verify_u", "agent", "handoff", "wake"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"Costs.{name}: expected a finite cost >= 0 us, got {v!r}")
        if not self.rtt:
            raise ValueError("Costs.rtt: expected at least one link's round trip")

    @property
    def out(self) -> float:
        """c_out: sign and put one MEAS."""
        return self.sign_meas + self.put


@dataclass(frozen=True)
class Layout:
    """One run's shape.

    N : agents (followers). per_process : K, agents packed per process. link : a key of
    ``Costs.rtt`` (``lo``, ``veth``, or a measured WAN link). delay_ms : the one-way delay
    injected on every message. cores : cores shared by every process (None: every process
    has its own, as on separate hosts). plants : whether the orchestrator steps FMUs.
    """

    N: int
    per_process: int
    link: str = "lo"
    delay_ms: float = 0.0
    cores: float | None = None
    plants: bool = False

    def __post_init__(self) -> None:
        if self.N < 1 or self.per_process < 1:
            raise ValueError(
                f"Layout: N and per_process must be >= 1, got {self.N}, {self.per_process}"
            )
        if self.delay_ms < 0:
            raise ValueError(f"Layout.delay_ms: expected >= 0, got {self.delay_ms}")
        if self.cores is not None and self.cores <= 0:
            raise ValueError(f"Layout.cores: expected > 0 or None, got {self.cores}")

    @property
    def K(self) -> int:
        """Agents in the fullest process."""
        return min(self.per_process, self.N)

    @property
    def processes(self) -> int:
        return -(-self.N // self.per_process)


def predict(c: Costs, lay: Layout) -> dict[str, float]:
    """The predicted step period of ``lay`` from ``c``, with its terms (all microseconds).

    Returns ``fanout`` (N c_out), ``link`` (L), ``agent`` (K c_agent), ``fanin`` (N (recv +
    verify_u) + wake: the orchestrator's side), ``path`` (the critical path), ``cpu`` (the
    shared-cores bound, 0 with ``cores=None``), ``plants`` and ``T``.
    """
    if lay.link not in c.rtt:
        raise KeyError(f"no measured round trip for link {lay.link!r} (have {sorted(c.rtt)})")
    N, K = lay.N, lay.K
    d = lay.delay_ms * 1000.0
    link = c.rtt[lay.link] + (2 * d + c.inject_overhead if d > 0 else 0.0)
    per_agent = c.agent + (2 * c.handoff if d > 0 else 0.0)  # worker mode when injecting
    fanout = N * c.out
    agent = K * per_agent
    verify = N * c.verify_u + c.wake
    path = max(fanout + link + agent + c.recv, N * (c.out + c.recv)) + verify + c.fixed
    cpu = 0.0
    if lay.cores is not None:
        work = N * (c.out + c.recv + c.verify_u) + N * (per_agent + c.deg_remote * c.recv)
        cpu = work / lay.cores
    plants = N * c.plant if lay.plants else 0.0
    return {
        "fanout": fanout,
        "link": link,
        "agent": agent,
        "fanin": N * (c.recv + c.verify_u) + c.wake,
        "path": path,
        "cpu": cpu,
        "plants": plants,
        "T": max(path, cpu) + plants,
    }


def costs_from(figures: Mapping[str, Any]) -> Costs:
    """The :class:`Costs` of a ``--json`` output of this script (its ``costs`` object)."""
    got = dict(figures["costs"] if "costs" in figures else figures)
    got["rtt"] = dict(got["rtt"])
    return Costs(**got)


# ------------------------------------------------------------------------ compute (no Zenoh)
def _scenario(N: int):
    from bipform.agents.control.design import design
    from bipform.agents.control.generate import generate_scenario
    from bipform.agents.control.laws import agent_configs

    sc = generate_scenario(N, seed=1)
    return sc, agent_configs(sc, design(sc))


def compute_costs(N: int, steps: int, per_process: int) -> dict[str, float]:
    """Per-message costs of the step path's arithmetic and crypto, microseconds."""
    import numpy as np
    from bipform.agents.control.laws import AgentController
    from bipform.agents.peer.hosted import meas_stream
    from bipform.agents.peer.keyring import PeerKeyRing, RunKeyRing
    from bipform.agents.peer.wire import Kind, Signer, Verifier

    sc, configs = _scenario(N)
    run = "msgcost"
    ids = [c.i for c in configs]
    out: dict[int, list[int]] = {}
    for c in configs:
        for j in c.neighbours:
            out.setdefault(int(j), []).append(c.i)
    orch = RunKeyRing(_SECRET, run, out=out, control=ids)
    osign, over = Signer(orch, run), Verifier(orch, run, me=0)
    ring = PeerKeyRing()
    for i in ids:
        ring.add(orch.agent_keys(i), out={i: orch.out.get(i, ())})
    asign = Signer(ring, run)
    h = int(configs[0].eta0.shape[0])
    r_enc = osign.float_stream(Kind.ETA, 0, 0, h)
    ag = []
    for c in configs:
        v = Verifier(ring, run, me=c.i)
        nx = 0 if c.xhat0 is None else int(c.xhat0.shape[0])
        ag.append(
            {
                "cfg": c,
                "ctl": AgentController(c),
                "meas_in": meas_stream(v, c),
                "eta_in": {j: v.float_stream(Kind.ETA, j, j, h) for j in c.neighbours},
                "u_out": asign.float_stream(Kind.U, c.i, c.i, c.m + h + nx),
                "eta_out": asign.float_stream(Kind.ETA, c.i, c.i, h),
                "meas_enc": osign.float_stream(Kind.MEAS, 0, c.i, int(c.K1.shape[1])),
                "u_chk": over.float_stream(Kind.U, c.i, c.i, c.m + h + nx),
            }
        )
    x = {c.i: np.asarray(f.x0, dtype=float) for c, f in zip(configs, sc.followers)}
    r = np.asarray(sc.leader.r0, dtype=float)
    etas = {0: r_enc.encode(0, r)}
    for a in ag:
        etas[a["cfg"].i] = a["eta_out"].encode(0, a["ctl"].eta)
    names = ("sign_meas", "verify_meas", "control", "sign_u", "verify_u", "verify_eta",
             "observe", "sign_eta")  # fmt: skip
    t: dict[str, list[float]] = {name: [] for name in names}  # per step: robust to preemption
    n_eta = 0
    pc = time.perf_counter
    for k in range(steps):
        t0 = pc()
        meas = [a["meas_enc"].encode(k, x[a["cfg"].i]) for a in ag]
        t1 = pc()
        got = [a["meas_in"].verify(m, k, k + 1) for a, m in zip(ag, meas)]
        t2 = pc()
        us = [a["ctl"].control(k, g[1]) for a, g in zip(ag, got)]
        t3 = pc()
        ubytes = [a["u_out"].encode(k, u, a["ctl"].eta, a["ctl"].xhat) for a, u in zip(ag, us)]
        t4 = pc()
        for a, b in zip(ag, ubytes):
            assert a["u_chk"].verify(b, k, k) is not None
        t5 = pc()
        states = []
        for a in ag:
            st = {}
            for j, chk in a["eta_in"].items():
                g = chk.verify(etas[j], k, k + 2)
                assert g is not None, (a["cfg"].i, j, k)
                st[j] = g[1]
                n_eta += 1
            states.append(st)
        t6 = pc()
        new = [a["ctl"].observe(k, st) for a, st in zip(ag, states)]
        t7 = pc()
        nxt = {0: r_enc.encode(k + 1, r)}
        for a, e in zip(ag, new):
            nxt[a["cfg"].i] = a["eta_out"].encode(k + 1, e)
        t8 = pc()
        etas = nxt
        for name, a0, a1 in (
            ("sign_meas", t0, t1), ("verify_meas", t1, t2), ("control", t2, t3),
            ("sign_u", t3, t4), ("verify_u", t4, t5), ("verify_eta", t5, t6),
            ("observe", t6, t7), ("sign_eta", t7, t8),
        ):  # fmt: skip
            t[name].append(a1 - a0)
    deg = n_eta / (steps * N)
    per = {name: statistics.median(v) / N * US for name, v in t.items()}
    per["verify_eta"] /= deg
    # in-links from agents in other processes (ids packed in order, as children.py does)
    proc = {i: n // per_process for n, i in enumerate(ids)}
    remote = sum(1 for c in configs for j in c.neighbours if j != 0 and proc[j] != proc[c.i])
    per["deg"] = deg
    per["deg_remote"] = remote / N + 1.0  # + r(k) from the orchestrator
    per["handoff"] = _handoff_cost()
    return per


def _handoff_cost(n: int = 3000) -> float:
    """One queue put in this thread -> get in another, microseconds (median of round trips / 2)."""
    a: queue.SimpleQueue = queue.SimpleQueue()
    b: queue.SimpleQueue = queue.SimpleQueue()

    def echo() -> None:
        while (v := a.get()) is not None:
            b.put(v)

    th = threading.Thread(target=echo, daemon=True)
    th.start()
    rt = []
    for i in range(n):
        t0 = time.perf_counter()
        a.put(i)
        b.get()
        rt.append(time.perf_counter() - t0)
    a.put(None)
    th.join()
    return statistics.median(rt) / 2 * US


# ----------------------------------------------------------------------- Zenoh microbenchmarks
def _config(listen: list[str], connect: list[str], mode: str = "peer"):
    from bipform.agents.peer.session import make_zenoh_config

    return make_zenoh_config(mode=mode, listen=listen, connect=connect, multicast_scouting=False)


def peer_main(spec: dict[str, Any]) -> int:
    """The far end: echoes ``ping`` (directly in the callback, or through a worker thread and
    an Injector), subscribes to the N fan-out keys, answers ``blast`` with N puts."""
    import zenoh
    from bipform.agents.peer.faults import Injector, InjectSpec

    n, size, pre = int(spec["N"]), int(spec["size"]), spec["prefix"]
    s = zenoh.open(_config([], [spec["connect"]], spec.get("mode", "peer")))
    block = zenoh.CongestionControl.BLOCK
    pong = s.declare_publisher(f"{pre}/pong", congestion_control=block)
    ups = [s.declare_publisher(f"{pre}/u/{i}", congestion_control=block) for i in range(n)]
    done = threading.Event()
    payload = bytes(size)
    inj = None
    if spec.get("delay_ms"):
        inj = Injector(InjectSpec(delay=float(spec["delay_ms"]) / 1000.0), "msgcost-peer")
    work: queue.SimpleQueue = queue.SimpleQueue()

    def worker() -> None:
        while (data := work.get()) is not None:
            assert inj is not None
            inj.put(f"{pre}/pong", lambda d=data: pong.put(d))

    if inj is not None:
        threading.Thread(target=worker, daemon=True).start()

    def on_ping(sample) -> None:
        data = sample.payload.to_bytes()
        if inj is None:
            pong.put(data)
        else:
            work.put(data)

    bt = s.declare_publisher(f"{pre}/blasttime", congestion_control=block)

    def on_blast(sample) -> None:
        t0 = time.perf_counter()
        for p in ups:
            p.put(payload)
        bt.put(struct.pack("<d", (time.perf_counter() - t0) / n))

    count = [0]

    def on_meas(sample) -> None:
        count[0] += 1

    keep = [
        s.declare_subscriber(f"{pre}/ping", zenoh.handlers.Callback(on_ping, indirect=False)),
        s.declare_subscriber(f"{pre}/blast", zenoh.handlers.Callback(on_blast, indirect=False)),
        s.declare_subscriber(f"{pre}/meas/*", zenoh.handlers.Callback(on_meas, indirect=False)),
        s.declare_subscriber(f"{pre}/stop", zenoh.handlers.Callback(lambda _: done.set())),
        s.liveliness().declare_token(f"{pre}/alive"),
    ]
    done.wait(600)
    work.put(None)
    if inj is not None:
        inj.close(1.0)
    for k in keep:
        k.undeclare()
    s.close()
    return 0


def zenoh_costs(
    *,
    N: int,
    size: int,
    listen: str,
    spawn: Any,
    rounds: int = 400,
    bursts: int = 60,
    delay_ms: float = 0.0,
    router: str | None = None,
) -> dict[str, float]:
    """RTT, put (fan-out) and receive (fan-in) costs against a peer ``spawn(argv)`` starts;
    ``router``: both ends are clients of the router at that endpoint (one hop between)."""
    import zenoh

    pre = f"msgcost/{os.getpid()}-{time.monotonic_ns() % 10**6}"
    if router is None:
        s = zenoh.open(_config([listen], []))
    else:
        s = zenoh.open(_config([], [router], "client"))
    block = zenoh.CongestionControl.BLOCK
    q: queue.SimpleQueue = queue.SimpleQueue()
    alive = threading.Event()
    lock = threading.Lock()
    got = {"n": 0, "want": 0, "last": 0.0}
    sent: list[float] = []  # the peer's time per put of each blast
    inj = None
    if delay_ms:
        from bipform.agents.peer.faults import Injector, InjectSpec

        inj = Injector(InjectSpec(delay=delay_ms / 1000.0), "msgcost")

    def on_u(sample) -> None:
        sample.payload.to_bytes()
        with lock:
            got["n"] += 1
            if got["n"] == got["want"]:
                got["last"] = time.perf_counter()
                q.put("all")

    keep = [
        s.declare_subscriber(
            f"{pre}/pong",
            zenoh.handlers.Callback(lambda smp: q.put(smp.payload.to_bytes()), indirect=False),
        ),
        s.declare_subscriber(f"{pre}/u/*", zenoh.handlers.Callback(on_u, indirect=False)),
        s.declare_subscriber(
            f"{pre}/blasttime",
            zenoh.handlers.Callback(
                lambda smp: sent.append(struct.unpack("<d", smp.payload.to_bytes())[0]),
                indirect=False,
            ),
        ),
        s.liveliness().declare_subscriber(f"{pre}/alive", lambda _: alive.set()),
    ]
    ping = s.declare_publisher(f"{pre}/ping", congestion_control=block)
    blast = s.declare_publisher(f"{pre}/blast", congestion_control=block)
    stop = s.declare_publisher(f"{pre}/stop", congestion_control=block)
    meas = [s.declare_publisher(f"{pre}/meas/{i}", congestion_control=block) for i in range(N)]
    peer = spawn(
        [sys.executable, __file__, "--peer", json.dumps(
            {"N": N, "size": size, "prefix": pre, "connect": router or listen,
             "delay_ms": delay_ms, "mode": "client" if router else "peer"})]
    )  # fmt: skip
    try:
        if not alive.wait(60):
            raise RuntimeError("msgcost peer did not come up within 60 s")
        payload = bytes(size)
        # round trips (the first ones warm the link up and wait for the routes)
        rt = []
        for n in range(rounds + 50):
            t0 = time.perf_counter()
            if inj is None:
                ping.put(payload)
            else:
                inj.put(f"{pre}/ping", lambda: ping.put(payload))
            try:
                q.get(timeout=5)
            except queue.Empty:
                continue
            if n >= 50:
                rt.append(time.perf_counter() - t0)
        res = {"rtt": statistics.median(rt) * US, "rtt_p90": sorted(rt)[len(rt) * 9 // 10] * US}
        if inj is not None:
            res["inject_overhead"] = res["rtt"] - 2 * delay_ms * 1000.0
            return res
        # fan-out: the caller's time of N puts in a burst (as the barrier puts every MEAS)
        per_put = []
        for _ in range(bursts):
            t0 = time.perf_counter()
            for p in meas:
                p.put(payload)
            per_put.append((time.perf_counter() - t0) / N)
            time.sleep(0.005)
        res["put"] = statistics.median(per_put) * US
        # fan-in: the peer puts N messages back-to-back; time to the last one less one RTT
        per_in = []
        for _ in range(bursts):
            with lock:
                got["n"], got["want"] = 0, N
            t0 = time.perf_counter()
            blast.put(b"go")
            q.get(timeout=10)
            per_in.append(max(got["last"] - t0 - res["rtt"] / US, 0.0) / N)
            time.sleep(0.005)
        res["recv"] = statistics.median(per_in) * US
        time.sleep(0.05)
        # the sender's own time per put: recv near it means the sender bounded the burst
        res["blast_put"] = statistics.median(sent) * US if sent else float("nan")
        return res
    finally:
        stop.put(b"stop")
        try:
            peer.wait(timeout=10)
        except subprocess.TimeoutExpired:
            peer.kill()
            peer.wait()
        if inj is not None:
            inj.close(1.0)
        for k in reversed(keep):
            k.undeclare()
        s.close()


def packed_costs(Ks: list[int], steps: int, warmup: int = 30) -> dict[str, Any]:
    """The real runtime's cost per agent-step in one packed process: ``ZenohTransport``
    exchanges (signed, the law, no plants, no log) of a generated K-agent scenario with all K
    agents in one spawned process, on 127.0.0.1; the median period for each K and the
    least-squares line ``T(K) = fixed + slope K``. With one process the critical path is one
    MEAS out, the K agent-steps in series (the orchestrator puts and gathers meanwhile), the
    last U back and K checks of U: slope - verify_u is the agent-step."""
    import numpy as np
    from bipform.orchestrator.transport import RunSetup
    from bipform.orchestrator.transports.zenoh import ZenohTransport

    med = {}
    for K in Ks:
        sc, configs = _scenario(K)
        r = np.array(sc.leader.r0, dtype=float)
        meas = [np.array(f.x0, dtype=float) for f in sc.followers]
        tr = ZenohTransport(agents_per_process=K)
        periods = []
        try:
            tr.start(RunSetup(f"msgcost-{os.getpid()}-{K}", configs, timeout=30))
            for k in range(warmup):
                tr.exchange(k, r, meas)
            for k in range(warmup, warmup + steps):
                t0 = time.perf_counter()
                tr.exchange(k, r, meas)
                periods.append(time.perf_counter() - t0)
        finally:
            tr.close()
        med[K] = statistics.median(periods) * US
    slope, fixed = fit_line(list(med), list(med.values()))
    return {"period_us": {str(k): v for k, v in med.items()}, "slope": slope, "fixed": fixed}


def fit_line(xs: list[float], ys: list[float]) -> tuple[float, float]:
    """Least-squares ``(slope, intercept)`` of ys over xs (two points at least)."""
    if len(xs) < 2 or len(xs) != len(ys):
        raise ValueError(f"fit_line: need >= 2 points of (x, y), got {len(xs)} and {len(ys)}")
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    if sxx == 0:
        raise ValueError("fit_line: every x is the same")
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx
    return slope, my - slope * mx


def _free_endpoint() -> str:
    from bipform.orchestrator.transports.zenoh import free_port

    return f"tcp/127.0.0.1:{free_port()}"


def _router_costs(N: int, size: int) -> dict[str, float]:
    """zenoh_costs with both ends clients of a ``bipform router`` on 127.0.0.1."""
    ep = _free_endpoint()
    router = subprocess.Popen(
        [sys.executable, "-m", "bipform.orchestrator.cli", "router", "-l", ep],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = router.stdout.readline() if router.stdout else ""
        if not line.startswith("bipform router: ready"):
            raise RuntimeError(f"bipform router did not start: {line!r}")
        return zenoh_costs(N=N, size=size, listen=ep, spawn=subprocess.Popen, router=ep)
    finally:
        router.terminate()
        router.wait(10)


def _netns_rtt(N: int, size: int, rounds: int) -> dict[str, float] | str:
    """zenoh_costs across a veth pair between two namespaces; a reason string if impossible."""
    sys.path.insert(0, str(ROOT / "tests"))
    from netns import Lab, netns_unavailable  # type: ignore[import-not-found]

    why = netns_unavailable()
    if why:
        return why
    with Lab(["A", "B"], tag=f"mc{os.getpid() % 10000}") as lab:
        here = [sys.executable, __file__, "--zenoh-side", json.dumps(
            {"N": N, "size": size, "listen": f"tcp/{lab.addr('A')}:7447", "rounds": rounds,
             "peer_ns": lab.ns["B"]})]  # fmt: skip
        p = lab.popen("A", here, stdout=subprocess.PIPE, text=True)
        out, _ = p.communicate(timeout=300)
        if p.returncode != 0:
            raise RuntimeError(f"msgcost in namespace A failed (status {p.returncode})")
        return json.loads(out.strip().splitlines()[-1])


def _plant_cost(N: int, steps: int) -> float:
    """One FMU step as the master runs it (PlantBatch get / set / doStep), microseconds.

    The same phases as bench/run.py's ``local`` row's ``fmu_step_us``, without its run of
    the master (which needs a transport)."""
    import tempfile

    import numpy as np
    from bipform.orchestrator.master import build_plants
    from bipform.orchestrator.plants.fmu import PlantBatch

    sc, _ = _scenario(N)
    fmu_dir = Path(os.environ.get("BIPFORM_FMU_CACHE", tempfile.gettempdir())) / f"msgcost-N{N}"
    fmus = build_plants(sc, fmu_dir)
    plants = [fmus.leader, *fmus.followers]
    for plant in plants:
        plant.setup()
    batch = PlantBatch(plants)
    zero = [np.zeros(getattr(plant, "nu", 0)) for plant in plants]
    per_step = []
    for k in range(steps):
        t0 = time.perf_counter()
        batch.get()
        batch.set_inputs(zero)
        batch.do_step(k)
        per_step.append(time.perf_counter() - t0)
    for plant in plants:
        plant.terminate()
    return statistics.median(per_step) / len(plants) * US


@dataclass
class Measured:
    compute: dict[str, float] = field(default_factory=dict)
    zenoh: dict[str, dict[str, float]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def measure(args: argparse.Namespace) -> dict[str, Any]:
    """Run every microbenchmark; returns the figures and the model's :class:`Costs`."""
    m = Measured()
    m.compute = compute_costs(args.agents, args.steps, args.agents_per_process)
    c = m.compute
    size = 36 + 8 * 4 + 36  # a signed MEAS of 4 floats (header, floats, one MAC entry)

    def local(argv):
        return subprocess.Popen(argv)

    m.zenoh["lo"] = zenoh_costs(N=args.agents, size=size, listen=_free_endpoint(), spawn=local)
    if args.delay_ms:
        m.zenoh["lo_inject"] = zenoh_costs(
            N=args.agents, size=size, listen=_free_endpoint(), spawn=local, rounds=100,
            delay_ms=args.delay_ms,
        )  # fmt: skip
    if args.router:
        m.zenoh["lo_router"] = _router_costs(args.agents, size)
    if args.netns:
        got = _netns_rtt(args.agents, size, 400)
        if isinstance(got, str):
            m.notes.append(f"veth: skipped: {got}")
        else:
            m.zenoh["veth"] = got
    plant = _plant_cost(args.agents, args.steps) if args.plants else 0.0
    z = m.zenoh["lo"]
    agent_sum = (
        c["verify_meas"] + c["control"] + c["sign_u"] + z["put"]
        + c["deg"] * c["verify_eta"] + c["observe"] + c["sign_eta"] + z["put"] + z["recv"]
    )  # fmt: skip
    c["agent_sum"] = agent_sum
    agent, fixed = agent_sum, 0.0
    packed = None
    if args.packed:
        packed = packed_costs([int(x) for x in args.packed.split(",")], args.steps)
        agent = max(packed["slope"] - c["verify_u"], 0.0)
        fixed = max(packed["fixed"] - z["rtt"] - c["handoff"], 0.0)
    costs = Costs(
        sign_meas=c["sign_meas"],
        put=z["put"],
        recv=z["recv"],
        verify_u=c["verify_u"],
        agent=agent,
        handoff=c["handoff"],
        wake=c["handoff"],
        rtt={k: v["rtt"] for k, v in m.zenoh.items() if k != "lo_inject"},  # lo, veth, lo_router
        inject_overhead=m.zenoh.get("lo_inject", {}).get("inject_overhead", 0.0),
        plant=plant,
        deg_remote=c["deg_remote"],
        fixed=fixed,
    )
    return {
        "packed": packed,
        "agents": args.agents,
        "agents_per_process": args.agents_per_process,
        "compute": m.compute,
        "zenoh": m.zenoh,
        "notes": m.notes,
        "costs": asdict(costs),
    }


def print_table(res: dict[str, Any]) -> None:
    c = res["compute"]
    print(f"per message / per agent-step, microseconds (generated N={res['agents']}):")
    for name in ("sign_meas", "verify_meas", "control", "sign_u", "verify_u", "verify_eta",
                 "observe", "sign_eta", "handoff"):  # fmt: skip
        print(f"  {name:<26} {c[name]:8.1f}")
    print(
        f"  {'in-links per agent':<26} {c['deg']:8.2f}  "
        f"(from other processes: {c['deg_remote']:.2f})"
    )
    for link, z in res["zenoh"].items():
        line = f"  zenoh {link:<20} rtt {z['rtt']:7.1f} (p90 {z['rtt_p90']:.1f})"
        if "put" in z:
            line += f"  put {z['put']:6.1f}  recv {z['recv']:6.1f} (sender {z['blast_put']:.1f})"
        if "inject_overhead" in z:
            line += f"  injector overhead {z['inject_overhead']:.1f}"
        print(line)
    k = res["costs"]
    print(f"model costs: c_out {k['sign_meas'] + k['put']:.1f}  c_agent {k['agent']:.1f}  "
          f"recv {k['recv']:.1f}  verify_u {k['verify_u']:.1f}  "
          f"plant {k['plant']:.1f}")  # fmt: skip
    if res.get("packed"):
        pk = res["packed"]
        pts = ", ".join(f"K={k}: {v / 1e3:.2f} ms" for k, v in pk["period_us"].items())
        print(f"  packed process (real runtime, loopback): {pts}; slope {pk['slope']:.1f} us "
              f"per agent, intercept {pk['fixed']:.0f} us")  # fmt: skip
    print(f"  agent-step as the sum of its parts: {c['agent_sum']:.1f} us")
    for note in res["notes"]:
        print(f"  note: {note}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", type=int, default=24)
    p.add_argument("--agents-per-process", type=int, default=12)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument(
        "--delay-ms", type=float, default=5.0, help="injected delay of the inject row (0: none)"
    )
    p.add_argument("--netns", action="store_true", help="also across a veth pair (root)")
    p.add_argument("--packed", default=None, metavar="K,K,..",
                   help="also the real runtime's agent-step in one packed process of K agents "
                   "(e.g. 6,24,96): then the model's c_agent and fixed come from "
                   "this fit")  # fmt: skip
    p.add_argument("--router", action="store_true", help="also through a bipform router")
    p.add_argument("--plants", action="store_true", help="also one FMU step (builds FMUs)")
    p.add_argument("--json", default=None, help="write the figures to this file")
    p.add_argument("--peer", default=None, help=argparse.SUPPRESS)
    p.add_argument("--zenoh-side", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.peer is not None:
        return peer_main(json.loads(args.peer))
    if args.zenoh_side is not None:  # inside namespace A: the peer runs in namespace B
        spec = json.loads(args.zenoh_side)

        def in_b(argv):
            return subprocess.Popen(["ip", "netns", "exec", spec["peer_ns"], *argv])

        got = zenoh_costs(N=spec["N"], size=spec["size"], listen=spec["listen"], spawn=in_b,
                          rounds=spec["rounds"])  # fmt: skip
        print(json.dumps(got))
        return 0
    res = measure(args)
    print_table(res)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
