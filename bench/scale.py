"""bipform at scale: ``bipform run`` + ``bipform verify`` of generated scenarios of growing N.

For every N (default 24, 96, 384, 1536) a fresh child process generates
``generate_scenario(N, seed=1)`` (timed: scenario generation, which includes the
reference simulation that picks the run length), designs it (timed: design), builds its
FMUs (cached by content), runs it as ``bipform run`` does (:func:`bipform.orchestrator.master.run`
with the sealing, threaded MCAP logger and a :class:`ZenohTransport` of packed agent
processes, ``agents_per_process = ceil(N / P)`` for ``--processes P``), then verifies the
log with the real CLI (``python -m bipform.orchestrator.cli verify --key KEY LOG``, timed, its
own peak RSS from ``wait4``).

Printed per N: steps/s of the lock-step loop, us per agent-step (1e6 / (steps/s * N)) and its
ratio to the first size's, the join (transport start: spawn + join + READY), design,
generation and verify times, the peak RSS of the orchestrator and of each agent process
(VmHWM, sampled every 0.2 s while they live), the agents' peak RSS per agent
(sum over agent processes / N) and the marginal MB per agent between sizes
((sum_b - sum_a) / (N_b - N_a)).

JSON (``--json``): ``{"rows": [{"row": "scale", "scenario": "N<N>", ...}]}``: rows named
"scale" that bench/run.py's table can merge (``steps_per_s``, ``us_per_agent_step``,
``peak_rss_mb`` as there, plus the figures above).

Usage: ``python bench/scale.py [--sizes 24,96,384,1536] [--processes 2] [--steps S]
[--json F] [--keep DIR]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# one BLAS thread (inherited by the agent processes and verify): the design's per-agent
# DAREs are 4x4..6x6, where OpenBLAS's threads only cost (measured 21 ms against 1.7 ms per
# DARE on the loaded 2-core machine; the N=96 design and its reference run are bit-identical)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _vm_hwm_mb(pid: int) -> float | None:
    """Peak resident set (VmHWM) of a live process, MB; None once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


class _PeakWatch:
    """Samples VmHWM of the given processes every ``period`` s until stopped (the last
    value seen of each is its peak, to within one period of growth)."""

    def __init__(self, pids, *, period: float = 0.2) -> None:
        self._pids = pids  # a callable returning the current pids
        self.peak: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._period = period

    def _run(self) -> None:
        while not self._stop.is_set():
            for pid in self._pids():
                mb = _vm_hwm_mb(pid)
                if mb is not None:
                    self.peak[pid] = max(self.peak.get(pid, 0.0), mb)
            self._stop.wait(self._period)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


def measure(N: int, processes: int, steps: int | None, keep: Path | None) -> dict:
    """One size: generate, design, run, verify; the figures."""
    from bipform.agents.control.design import design
    from bipform.agents.control.generate import generate_scenario
    from bipform.orchestrator.log.mcaplog import McapLogger
    from bipform.orchestrator.log.seal import write_key_file
    from bipform.orchestrator.master import run
    from bipform.orchestrator.spec import load_scenario, scenario_to_toml
    from bipform.orchestrator.transports.zenoh import ZenohTransport

    out: dict = {"row": "scale", "scenario": f"N{N}", "N": N}
    work = Path(keep or tempfile.mkdtemp(prefix=f"scale-N{N}-"))
    work.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    generated = generate_scenario(N, seed=1)
    out["generate_s"] = time.perf_counter() - t
    spec = work / f"N{N}.toml"
    spec.write_text(scenario_to_toml(generated), encoding="utf-8")
    sc = load_scenario(spec)  # as bipform run reads it: the log embeds this text
    t = time.perf_counter()
    dsg = design(sc)
    out["design_s"] = time.perf_counter() - t
    K = sc.run.steps if steps is None else steps
    per = max(1, math.ceil(N / processes))
    out.update(steps=K, processes=math.ceil(N / per), agents_per_process=per, links=len(sc.links))

    phases: dict[str, float] = {}
    transport = ZenohTransport(agents_per_process=per)
    watch = _PeakWatch(lambda: [p.pid for p in transport.processes])
    log = work / f"N{N}.mcap"
    key = work / f"N{N}.key"
    secret = os.urandom(32)
    write_key_file(key, secret)
    logger = McapLogger(str(log), threaded=True, atomic=True, overwrite=True, seal_secret=secret)

    def on_phase(name: str, detail: str) -> None:
        phases[name] = time.perf_counter()
        if name == "start":
            watch.start()

    t = time.perf_counter()
    res = run(
        sc,
        steps=K,
        transport=transport,
        observers=[logger],
        design=dsg,
        secret=secret,
        plant_factory=getattr(transport, "plant_factory", None),
        on_phase=on_phase,
    )
    t_end = time.perf_counter()
    watch.stop()
    if res.status != "ok":
        raise RuntimeError(f"N={N}: run {res.status}: {res.error}")
    out["build_s"] = phases["start"] - phases.get("build", t)
    out["join_s"] = phases["step"] - phases["start"]
    out["run_wall_s"] = t_end - t
    out["steps_per_s"] = res.steps_per_second
    out["us_per_agent_step"] = 1e6 / (res.steps_per_second * N)
    out["orchestrator_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    peaks = sorted(watch.peak.values(), reverse=True)
    out["agent_process_peak_rss_mb"] = [round(v, 1) for v in peaks]
    out["agents_peak_rss_sum_mb"] = sum(peaks)
    out["agent_peak_rss_per_agent_mb"] = sum(peaks) / N
    out["log_mb"] = Path(res.log_path or logger.final_path).stat().st_size / 2**20

    t = time.perf_counter()
    cmd = [sys.executable, "-m", "bipform.orchestrator.cli", "verify", "--key", str(key)]
    proc = subprocess.Popen(
        [*cmd, str(logger.final_path)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    assert proc.stdout is not None
    text = proc.stdout.read().decode("utf-8", "replace")
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    out["verify_s"] = time.perf_counter() - t
    out["verify_peak_rss_mb"] = usage.ru_maxrss / 1024
    out["verify_ok"] = proc.returncode == 0
    if proc.returncode != 0:
        out["verify_output"] = text.strip().splitlines()[-12:]
    out["peak_rss_mb"] = out["orchestrator_peak_rss_mb"]
    if keep is None:
        for p in work.iterdir():
            p.unlink()
        work.rmdir()
    return out


def _child(N: int, processes: int, steps: int | None, keep: str | None) -> dict:
    cmd = [sys.executable, __file__, "--child", str(N), "--processes", str(processes)]
    if steps is not None:
        cmd += ["--steps", str(steps)]
    if keep is not None:
        cmd += ["--keep", keep]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=4 * 3600)
    if p.returncode != 0:
        tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
        return {"row": "scale", "scenario": f"N{N}", "N": N, "error": tail}
    return json.loads(p.stdout.strip().splitlines()[-1])


def _with_ratios(rows: list[dict]) -> list[dict]:
    ok = [r for r in rows if "error" not in r]
    if not ok:
        return rows
    base = ok[0]
    prev = None
    for r in ok:
        r["cost_ratio"] = r["us_per_agent_step"] / base["us_per_agent_step"]
        r["ratio_to"] = base["scenario"]
        if prev is not None:
            r["marginal_mb_per_agent"] = (
                r["agents_peak_rss_sum_mb"] - prev["agents_peak_rss_sum_mb"]
            ) / (r["N"] - prev["N"])
        prev = r
    return rows


def _print_table(rows: list[dict]) -> None:
    print(
        "\n| N | procs x agents | steps | steps/s | us / agent-step | ratio | generate s | "
        "design s | join s | run s | verify s | orch. peak MB | agent proc. peak MB | "
        "MB / agent | marginal MB / agent | log MB | verify |"
    )
    print("|" + "---|" * 17)
    for r in rows:
        if "error" in r:
            print(f"| {r['N']} | error: {' '.join(r['error'])} |" + " |" * 15)
            continue
        procs = r["agent_process_peak_rss_mb"]
        marg = r.get("marginal_mb_per_agent")
        print(
            f"| {r['N']} | {r['processes']} x {r['agents_per_process']} | {r['steps']} | "
            f"{r['steps_per_s']:,.1f} | {r['us_per_agent_step']:.1f} | "
            f"{r['cost_ratio']:.2f} | {r['generate_s']:.1f} | {r['design_s']:.1f} | "
            f"{r['join_s']:.1f} | {r['run_wall_s']:.0f} | {r['verify_s']:.1f} | "
            f"{r['orchestrator_peak_rss_mb']:.0f} | {'/'.join(f'{v:.0f}' for v in procs)} | "
            f"{r['agent_peak_rss_per_agent_mb']:.2f} | "
            f"{'' if marg is None else f'{marg:.2f}'} | {r['log_mb']:.1f} | "
            f"{'PASS' if r['verify_ok'] else 'FAIL'} |"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--sizes", default="24,96,384,1536", help="N values (comma-separated)")
    ap.add_argument("--processes", type=int, default=2, help="agent processes per run (default 2)")
    ap.add_argument("--steps", type=int, default=None, help="steps (default: the scenario's)")
    ap.add_argument("--json", default=None, help="write the rows here")
    ap.add_argument("--keep", default=None, help="keep each size's spec, log and key here")
    args = ap.parse_args(argv)
    if args.child is not None:
        keep = None if args.keep is None else Path(args.keep) / f"N{args.child}"
        res = measure(args.child, args.processes, args.steps, keep)
        print(json.dumps(res))
        return 0
    rows = []
    for N in (int(v) for v in args.sizes.split(",")):
        row = _child(N, args.processes, args.steps, args.keep)
        rows.append(row)
        print(f"N={N}: " + json.dumps(row), file=sys.stderr, flush=True)
    rows = _with_ratios(rows)
    _print_table(rows)
    if args.json:
        doc = {"time": time.strftime("%Y-%m-%dT%H:%M:%S"), "host_cpus": os.cpu_count()}
        doc["rows"] = rows
        Path(args.json).write_text(json.dumps(doc, indent=2))
        print(f"\nresults written to {args.json}")
    return 0 if all("error" not in r and r["verify_ok"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
