"""bipform benchmarks: one table, every row measured in this invocation, side by side.

Rows (same scenarios, same steps):

1. ``refsim``   the vectorised numpy reference simulation (the arithmetic floor);
2. ``local``    the lock-step master with real FMUs and in-process controllers, no log;
3. ``libcosim`` libcosimpy (Open Simulation Platform) stepping the same FMUs with the same
                fixed step, no controllers: compare its per-FMU-step cost with row 2's FMU part
                (both timed by ``_chunk_timing``: pinned to one CPU, the fastest of many short
                chunks; this row's steps/s is its fastest chunk's);
4. ``bare``     a bare Zenoh lock-step loop with the same graph and message sizes (no FMUs,
                no log, no MAC): the transport floor;
   ``bare_signed`` the same loop with every step message signed and checked by the runtime's
                encoders and checkers (still no law, FMUs or log): the floor of an
                authenticated lock-step;
5. ``full``     ``bipform run`` over Zenoh with FMUs and MCAP logging (the Foxglove view
                channels included: scene, error norms, events, status; log not sealed),
                the log written by its own process as ``bipform run`` does (logproc.py);
   ``full_inproc`` the same with the logger in the orchestrator's process (McapLogger,
                threaded: the payloads built on the lock-step's thread, as before issue 23);
   ``full_sealed`` the same with the sealed log ``bipform run`` writes (seal.py);
   ``full_nolog`` the same without a log;
   ``full_noview`` the same, the log without the view channels (``views=False``);
   ``full_live`` ``full`` plus ``--live`` at its default rate (30 steps/s) with a Foxglove
                WebSocket client subscribed to every channel (tests/node/live_client.mjs,
                when node and tests/node/node_modules are there; else no client);
6. ``log``      the MCAP logger alone writing the reference simulation's steps (no run):
   ``log_sealed`` the same sealed; their difference is the sealing cost per step;
   ``log_proc``   the same through the log process: its rate is the process's throughput,
                ``caller_us_per_step`` the CPU time a step costs the caller's thread (what the
                lock-step pays).

Each (row, scenario) runs in a fresh subprocess (so peak RSS is its own), ``--repeat`` times,
the repetitions interleaved across the rows; the table gives medians.
Usage: ``python bench/run.py [--quick] [--repeat N] [--rows R,..] [--scenarios S,..] [--json F]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ROWS = (
    "refsim",
    "local",
    "libcosim",
    "bare",
    "bare_signed",
    "full",
    "full_sealed",
    "full_nolog",
    "full_noview",
    "full_inproc",
    "full_live",
    "log",
    "log_sealed",
    "log_proc",
)


def _scenario(name: str):
    from bipform.agents.control.generate import generate_scenario
    from bipform.orchestrator.spec import load_scenario

    if name == "paper":
        return load_scenario(ROOT / "specs" / "paper_example.toml")
    N = int(name.removeprefix("N"))
    return generate_scenario(N, seed=1)


def _native_wire() -> bool:
    """Whether the agents and the orchestrator sign and check in C (agents/peer/_wirefast.c)."""
    from bipform.agents.peer import wire

    return wire.NATIVE


def _agents_per_process(N: int) -> int:
    return 1 if N <= 6 else max(1, N // 2)


# the rows run by the lock-step master (in ROWS' order)
FULL_ROWS = ("local", *(r for r in ROWS if r.startswith("full")))
# rows for experiments, not in the default table: the log process at nice +10
EXTRA_ROWS = ("full_nice10",)


def measure(row: str, scen: str, steps: int) -> dict:
    """Run one row once in this process; returns figures."""
    import numpy as np
    from bipform.agents.control.design import design

    sc = _scenario(scen)
    d = design(sc)
    N = sc.N
    out: dict = {"row": row, "scenario": scen, "N": N, "steps": steps}
    if row == "refsim":
        from bipform.agents.control.refsim import simulate

        simulate(sc, d, 5)
        t0 = time.perf_counter()
        simulate(sc, d, steps)
        dt = time.perf_counter() - t0
    elif row in ("log", "log_sealed", "log_proc"):
        dt = _log_row(sc, d, steps, sealed=row == "log_sealed", out=out, proc=row == "log_proc")
    elif row in FULL_ROWS + EXTRA_ROWS:
        from bipform.orchestrator.master import build_plants, run

        fmu_dir = Path(tempfile.gettempdir()) / "bipform-bench-fmus" / scen
        parts = build_plants(sc, fmu_dir)
        observers = []
        from bipform.orchestrator.transport import LocalTransport

        transport = LocalTransport()  # local: the controllers in this process
        if row.startswith("full"):
            from bipform.orchestrator.transports.zenoh import ZenohTransport

            transport = ZenohTransport(agents_per_process=_agents_per_process(N))
            if row != "full_nolog":
                from bipform.orchestrator.log.logproc import ProcessLogger
                from bipform.orchestrator.log.mcaplog import McapLogger

                log = Path(tempfile.mkdtemp()) / "bench.mcap"
                seal = os.urandom(32) if row == "full_sealed" else None
                views = row != "full_noview"
                opts: dict = dict(threaded=True, seal_secret=seal, views=views)
                if row == "full_inproc":
                    observers.append(McapLogger(str(log), **opts))
                else:
                    if row == "full_nice10":
                        opts["nice"] = 10
                    observers.append(ProcessLogger(str(log), **opts))
            if row == "full_live":
                live, client = _live_with_client()
                observers.append(live)
        # the master's rate counts only the step loop (not start-up)
        res = run(
            sc, steps=steps, participants=parts, transport=transport, observers=observers, design=d
        )
        if row == "full_live":
            live.close()
            if client is not None:
                client.wait(timeout=60)
            out["live_client"] = client is not None
            out["live_sent_steps"] = live.sent_steps
        if res.status != "ok":
            raise RuntimeError(res.error)
        dt = steps / res.steps_per_second
        if row == "local":
            # the FMU part of a step as the master runs it: the get, set and doStep phases of
            # its PlantBatch over every FMU, nothing else; timed as the libcosim row is
            # (_chunk_timing: pinned, warmed up, the fastest of many short chunks)
            from bipform.orchestrator.plants.fmu import PlantBatch

            plants = [parts.leader, *parts.followers]
            out["cpu"] = _pin_one_cpu()
            for p in plants:
                p.setup()
            batch = PlantBatch(plants)
            u = [np.zeros(getattr(p, "nu", 0)) for p in plants]
            k = 0

            def fmu_steps(n: int) -> None:
                nonlocal k
                for j in range(k, k + n):
                    batch.get()
                    batch.set_inputs(u)
                    batch.do_step(j)
                k += n

            out.update(_chunk_timing(fmu_steps, len(plants), prefix="fmu_"))
            for p in plants:
                p.terminate()
    elif row == "libcosim":
        from bipform.orchestrator.master import build_plants
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
        from libcosimpy.CosimSlave import CosimLocalSlave

        log_output_level(CosimLogLevel.ERROR)
        fmu_dir = Path(tempfile.gettempdir()) / "bipform-bench-fmus" / scen
        parts = build_plants(sc, fmu_dir)
        # pinned before the execution starts its worker thread, so that the worker shares
        # the CPU: each step's hand-over to it is then a switch on one core, not the wake-up
        # of another (virtual) CPU, whose latency varied tenfold from run to run
        out["cpu"] = _pin_one_cpu()
        ex = CosimExecution.from_step_size(round(sc.run.Ts * 1e9))
        for info in parts.fmus:
            ex.add_local_slave(CosimLocalSlave(fmu_path=info.path, instance_name=info.participant))
        ex.step(1)  # initialisation
        timing = _chunk_timing(ex.step, len(parts.fmus), prefix="fmu_")
        out.update(timing)
        # the row's rate is that of the fastest chunk, the figure the spread is pinned on
        dt = steps * timing["fmu_step_us"] * len(parts.fmus) * 1e-6
    elif row in ("bare", "bare_signed"):
        sys.path.insert(0, str(ROOT / "bench"))
        import zenoh_bench  # type: ignore[import-not-found]

        zenoh_bench._SCENARIO["agents"] = 0 if scen == "paper" else N
        rate = zenoh_bench.bare_row(steps, 50, _agents_per_process(N), signed=row == "bare_signed")
        dt = steps / rate
    else:
        raise SystemExit(f"unknown row {row!r}")
    out["seconds"] = dt
    out["steps_per_s"] = steps / dt
    out["us_per_agent_step"] = dt / (steps * N) * 1e6
    return out


def _pin_one_cpu() -> int | None:
    """Pin this thread, and the threads it starts from now on, to one CPU (the last one it
    may run on); returns that CPU (None: the platform cannot pin)."""
    try:
        cpu = max(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
    except (AttributeError, OSError):
        return None
    return cpu


#: FMU-steps per timed chunk of _chunk_timing (a chunk short against a scheduler time slice)
CHUNK_FMU_STEPS = 64
#: FMU-steps timed by _chunk_timing in all (after a tenth as many to warm up)
TIMED_FMU_STEPS = 100_000


def _chunk_timing(step, n_fmus: int, *, prefix: str) -> dict:
    """Time ``step(n)`` (advance every one of ``n_fmus`` FMUs by n lock steps) in short chunks.

    The same protocol for the ``libcosim`` row and the FMU part of ``local``: the same number
    of steps for the same FMUs, ``TIMED_FMU_STEPS / n_fmus`` of them after a tenth as many to
    warm up, in chunks of ``CHUNK_FMU_STEPS / n_fmus`` steps (at least one), with the garbage
    collector off. On a loaded machine a chunk is either undisturbed or preempted, so the
    fastest chunk is the cost and the others are the load: ``<prefix>step_us`` (µs per
    FMU-step) is the fastest chunk's, ``<prefix>step_us_median`` the median chunk's,
    ``<prefix>step_cpu_us`` the process's CPU time per FMU-step over every chunk (all its
    threads), ``<prefix>chunks`` and ``<prefix>chunk_steps`` the chunks' number and size.
    """
    import gc

    chunk = max(1, CHUNK_FMU_STEPS // n_fmus)
    n_chunks = max(1, TIMED_FMU_STEPS // (n_fmus * chunk))
    step(max(1, n_chunks * chunk // 10))
    wall = []
    clock, cpu_clock = time.perf_counter, time.process_time
    gc.disable()
    try:
        c0 = cpu_clock()
        for _ in range(n_chunks):
            t0 = clock()
            step(chunk)
            wall.append(clock() - t0)
        cpu = cpu_clock() - c0
    finally:
        gc.enable()
    per = 1e6 / (chunk * n_fmus)
    return {
        f"{prefix}step_us": min(wall) * per,
        f"{prefix}step_us_median": statistics.median(wall) * per,
        f"{prefix}step_cpu_us": cpu / n_chunks * per,
        f"{prefix}chunks": n_chunks,
        f"{prefix}chunk_steps": chunk,
    }


def _log_row(sc, d, steps: int, *, sealed: bool, out: dict, proc: bool = False) -> float:
    """Seconds the logger (threaded, as ``bipform run`` uses it) takes for ``steps`` steps of
    the reference simulation, first step to finish. Sealed: ``out["seal_us_per_step"]`` is
    the CPU time spent in the sealer itself (HMAC over the records, the seal messages), a
    figure the machine's load does not blur as much as the difference of two rows.
    ``proc``: through the log process (logproc.py); ``out["caller_us_per_step"]`` is the
    CPU time of the caller's thread per step (the hand-over), not the waits on the pipe."""
    from bipform.agents.control.refsim import simulate
    from bipform.orchestrator.log import seal
    from bipform.orchestrator.log.mcaplog import McapLogger
    from bipform.orchestrator.log.testing import records_from_trajectory, refsim_run_info
    from bipform.orchestrator.observers import RunResult

    spent = [0.0]

    def timed(fn):
        def run(*args, **kwargs):
            t = time.thread_time()  # CPU time of this thread: not the waits for the GIL
            try:
                return fn(*args, **kwargs)
            finally:
                spent[0] += time.thread_time() - t

        return run

    # per chunk: the HMAC over its records and the seal message (the tap's records outside
    # chunks, the header and metadata, are a few per run)
    seal.LogSealer.seal_chunk = timed(seal.LogSealer.seal_chunk)  # type: ignore[method-assign]
    recs = records_from_trajectory(sc, d, simulate(sc, d, steps))
    info = refsim_run_info(sc, d, steps=steps, run_id="bench-log")
    log = Path(tempfile.mkdtemp()) / "bench.mcap"
    if proc:
        from bipform.orchestrator.log.logproc import ProcessLogger

        logger = ProcessLogger(log, threaded=True)
    else:
        logger = McapLogger(log, threaded=True, seal_secret=os.urandom(32) if sealed else None)
    logger.start(info)
    spent[0] = 0.0
    t0 = time.perf_counter()
    c0 = time.thread_time()
    for rec in recs:
        logger.step_complete(rec.k, rec)
    c1 = time.thread_time()
    logger.finish(RunResult("ok", steps))
    dt = time.perf_counter() - t0
    if proc:
        out["caller_us_per_step"] = (c1 - c0) / steps * 1e6
    if sealed:
        out["seal_us_per_step"] = spent[0] / steps * 1e6
        out["log_bytes_per_step"] = log.stat().st_size / steps
    return dt


def _live_with_client():
    """A LiveView on a free port at the default rate and, when Node and tests/node's modules
    are there, a Foxglove WebSocket client that subscribes to every channel before step 0."""
    import shutil

    from bipform.orchestrator.live import LiveView
    from bipform.orchestrator.transports.zenoh import free_port

    node_dir = ROOT / "tests" / "node"
    node = shutil.which("node")
    port = free_port()
    have_client = node is not None and (node_dir / "node_modules").is_dir()
    live = LiveView("127.0.0.1", port, wait=120.0 if have_client else 0.0)
    client = None
    if have_client:
        import threading

        def connect() -> None:
            nonlocal client
            for _ in range(600):  # until the server is up (it starts with the run)
                time.sleep(0.1)
                if live.serving:
                    break
            client = subprocess.Popen(
                [node, str(node_dir / "live_client.mjs"), f"ws://127.0.0.1:{port}", "600"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )

        th = threading.Thread(target=connect, daemon=True)
        th.start()

        class _Joined:
            def wait(self, timeout: float) -> None:
                th.join(timeout)
                if client is not None:
                    client.kill()
                    client.wait(timeout)

        return live, _Joined()
    return live, None


def _child(row: str, scen: str, steps: int) -> dict:
    cmd = [sys.executable, __file__, "--child", row, scen, str(steps)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    if p.returncode != 0:
        return {
            "row": row,
            "scenario": scen,
            "error": (p.stderr or p.stdout).strip().splitlines()[-1:],
        }
    res = json.loads(p.stdout.strip().splitlines()[-1])
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--child", nargs=3, metavar=("ROW", "SCENARIO", "STEPS"), help=argparse.SUPPRESS
    )
    ap.add_argument("--quick", action="store_true", help="paper example and N=24 only, fewer steps")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--scenarios", default=None)
    ap.add_argument("--json", default=str(ROOT / "bench" / "results.json"))
    args = ap.parse_args(argv)
    if args.child:
        row, scen, steps = args.child
        res = measure(row, scen, int(steps))
        res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(res))
        return 0
    scens = (args.scenarios or ("paper,N24" if args.quick else "paper,N6,N24,N96,N384")).split(",")
    rows = args.rows.split(",")
    steps_for = {"paper": 1000, "N6": 1000, "N24": 500, "N96": 200, "N384": 100}
    if args.quick:
        steps_for = {k: max(100, v // 4) for k, v in steps_for.items()}
    table = []
    for scen in scens:
        # repetitions interleaved across the rows, so that a change of the machine's load
        # hits every row of the scenario alike
        by_row: dict[str, list[dict]] = {row: [] for row in rows}
        for _ in range(args.repeat):
            for row in rows:
                by_row[row].append(_child(row, scen, steps_for.get(scen, 200)))
        for row in rows:
            runs = by_row[row]
            ok = [r for r in runs if "error" not in r]
            if not ok:
                table.append({"row": row, "scenario": scen, "error": runs[0]["error"]})
                print(f"{scen:>6} {row:>10}: error {runs[0]['error']}", file=sys.stderr)
                continue
            med = {
                k: statistics.median(r[k] for r in ok)
                for k in ("steps_per_s", "us_per_agent_step", "peak_rss_mb")
            }
            for extra in ("fmu_step_us", "seal_us_per_step", "caller_us_per_step"):
                if extra in ok[0]:
                    med[extra] = statistics.median(r[extra] for r in ok)
            med.update(row=row, scenario=scen, N=ok[0]["N"], steps=ok[0]["steps"], repeats=len(ok))
            med["runs_steps_per_s"] = [round(r["steps_per_s"], 1) for r in ok]  # the spread
            med["spread"] = max(med["runs_steps_per_s"]) / min(med["runs_steps_per_s"])
            for extra in ("fmu_step_us_median", "fmu_step_cpu_us", "fmu_chunks", "fmu_chunk_steps"):
                if extra in ok[0]:  # _chunk_timing's other figures (libcosim, local)
                    med[extra] = statistics.median(r[extra] for r in ok)
            table.append(med)
            print(f"{scen:>6} {row:>10}: {med['steps_per_s']:10.1f} steps/s", file=sys.stderr)
    _print_table(table)
    Path(args.json).write_text(
        json.dumps(
            {
                "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "host_cpus": os.cpu_count(),
                "native_wire": _native_wire(),
                "rows": table,
            },
            indent=2,
        )
    )
    print(f"\nresults written to {args.json}")
    return 0


def _fmu_ratio(loc: dict, lc: dict) -> str:
    """The FMU-step cost of ``local`` over ``libcosim``: fastest chunks, median chunks, CPU."""
    text = f"FMU-step cost local/libcosim (2/3) = {loc['fmu_step_us'] / lc['fmu_step_us']:.2f}"
    if "fmu_step_us_median" in loc and "fmu_step_us_median" in lc:
        text += (
            f" (median chunks {loc['fmu_step_us_median'] / lc['fmu_step_us_median']:.2f}, "
            f"CPU {loc['fmu_step_cpu_us'] / lc['fmu_step_cpu_us']:.2f})"
        )
    return text


def _print_table(table: list[dict]) -> None:
    by = {(r["scenario"], r["row"]): r for r in table}
    print(
        "\n| scenario | N | row | steps/s | spread | us / agent-step | us / FMU-step "
        "| peak RSS MB |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in table:
        if "error" in r:
            print(f"| {r['scenario']} | | {r['row']} | error: {r['error']} | | | | |")
            continue
        fmu = f"{r['fmu_step_us']:.2f}" if "fmu_step_us" in r else ""
        spread = f"{r['spread']:.2f}" if "spread" in r else ""  # max/min of the repeats' rates
        print(
            f"| {r['scenario']} | {r['N']} | {r['row']} | {r['steps_per_s']:,.0f} | {spread} | "
            f"{r['us_per_agent_step']:.1f} | {fmu} | {r['peak_rss_mb']:.0f} |"
        )
    print("\nratios (same invocation):")
    for scen in dict.fromkeys(r["scenario"] for r in table):
        parts = []
        full, bare = by.get((scen, "full")), by.get((scen, "bare"))
        if full and bare and "error" not in full and "error" not in bare:
            parts.append(f"full/bare (5/4) = {full['steps_per_s'] / bare['steps_per_s']:.2f}")
        signed = by.get((scen, "bare_signed"))
        if full and signed and "error" not in full and "error" not in signed:
            parts.append(f"full/bare_signed = {full['steps_per_s'] / signed['steps_per_s']:.2f}")
        if bare and signed and "error" not in bare and "error" not in signed:
            parts.append(f"bare_signed/bare = {signed['steps_per_s'] / bare['steps_per_s']:.2f}")
        loc, lc = by.get((scen, "local")), by.get((scen, "libcosim"))
        if loc and lc and "fmu_step_us" in loc and "fmu_step_us" in lc:
            parts.append(_fmu_ratio(loc, lc))
        nolog = by.get((scen, "full_nolog"))
        if full and nolog and "error" not in full and "error" not in nolog:
            parts.append(
                "MCAP logging adds "
                f"{100 * (nolog['steps_per_s'] / full['steps_per_s'] - 1):.1f} % per step"
            )
        sealed = by.get((scen, "full_sealed"))
        if full and sealed and "error" not in full and "error" not in sealed:
            parts.append(
                "sealing the log adds "
                f"{100 * (full['steps_per_s'] / sealed['steps_per_s'] - 1):.1f} % per step (full)"
            )
        lg, lgs = by.get((scen, "log")), by.get((scen, "log_sealed"))
        if lg and lgs and "error" not in lg and "error" not in lgs:
            us = 1e6 / lgs["steps_per_s"] - 1e6 / lg["steps_per_s"]
            parts.append(
                f"logger per step {1e6 / lg['steps_per_s']:.1f} us, sealed "
                f"{1e6 / lgs['steps_per_s']:.1f} us ({us:+.1f} us); in the sealer "
                f"{lgs['seal_us_per_step']:.1f} us CPU per step"
            )
        lp = by.get((scen, "log_proc"))
        if lp and "error" not in lp:
            parts.append(
                f"log process {1e6 / lp['steps_per_s']:.1f} us per step, "
                f"{lp['caller_us_per_step']:.1f} us CPU of the caller's thread"
            )
        inproc = by.get((scen, "full_inproc"))
        if full and inproc and "error" not in full and "error" not in inproc:
            parts.append(f"full/full_inproc = {full['steps_per_s'] / inproc['steps_per_s']:.2f}")
        if full and nolog and "error" not in full and "error" not in nolog:
            parts.append(f"full/full_nolog = {full['steps_per_s'] / nolog['steps_per_s']:.2f}")
        noview, live = by.get((scen, "full_noview")), by.get((scen, "full_live"))
        if full and noview and "error" not in full and "error" not in noview:
            parts.append(
                "the Foxglove view channels add "
                f"{100 * (noview['steps_per_s'] / full['steps_per_s'] - 1):.1f} % per step"
            )
        if full and live and "error" not in full and "error" not in live:
            parts.append(
                "--live adds "
                f"{100 * (full['steps_per_s'] / live['steps_per_s'] - 1):.1f} % per step"
            )
        if parts:
            print(f"  {scen}: " + "; ".join(parts))
    a, b = by.get(("N24", "full")), by.get(("N384", "full"))
    if a and b and "error" not in a and "error" not in b:
        print(
            "  cost per agent-step N=384 / N=24 (full) = "
            f"{b['us_per_agent_step'] / a['us_per_agent_step']:.2f}"
        )


if __name__ == "__main__":
    sys.exit(main())
