"""The step-period model checked at the sizes this machine runs: network namespaces as hosts.

    sudo .venv/bin/python bench/netns_scale.py [--sizes 24,96,384] [--hosts 2,4]
        [--delays 0,5] [--steps 200] [--costs FILE] [--json FILE]

One namespace ``A`` runs the orchestrator (``ZenohTransport`` with every agent external,
placed on hosts ``B1..BH``, listening on A's veth address) and H namespaces ``B1..BH`` run
the agents: the ``bipform agent`` command lines the transport hands out, each started in the
namespace its ``--host-name`` names, the N agents split evenly over the hosts and packed
``N / (H P)`` per process (``--processes-per-host P``, default 1). Every namespace has one
veth on a bridge (tests/netns.py): every message between hosts crosses two veth pairs and the
bridge. ``--hosts 0`` puts the agents in A itself (loopback). Each run times ``--steps``
``exchange`` calls (the real signed step: r and MEAS out, every agent's U in, ETAs between
hosts) after ``--warmup`` steps, ``--repeat`` times (the layouts interleaved; medians),
with fixed r and x (no plants, no log), and with ``--inject
delay=d`` on every process's outgoing messages for each ``--delays`` d (milliseconds).

Every run prints measured and predicted period (the model of bench/msgcost.py, fed by its
microbenchmarks: ``--costs FILE`` from ``bench/msgcost.py --netns --json FILE``, else they
are measured first) and the error. ``--json FILE`` writes rows named ``netns_h<H>_d<d>``
(scenario ``N<N>``) in the format of bench/results.json. Needs root and ``ip netns``; says
why and exits 0 (skipped) otherwise.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "tests"))

import msgcost  # noqa: E402  (bench/msgcost.py: the model and its costs)

CLI = (sys.executable, "-m", "bipform.orchestrator.cli")
RESULT = "RESULT "
CMD = "CMD "


# ------------------------------------------------------------------------------ parsing
def parse_line(line: str) -> tuple[str, Any] | None:
    """One line of the orchestrator driver's stdout: ``("cmd", (host, argv))`` for an agent
    command (argv to run: this Python's ``bipform`` CLI), ``("result", dict)`` for the
    figures, None for anything else."""
    line = line.rstrip("\n")
    if line.startswith(CMD):
        words = shlex.split(line[len(CMD) :])
        if len(words) < 2 or words[0] != "bipform":
            raise ValueError(f"not a bipform command: {line!r}")
        host = None
        if "--host-name" in words:
            at = words.index("--host-name")
            if at + 1 >= len(words):
                raise ValueError(f"--host-name without a name: {line!r}")
            host = words[at + 1]
        return "cmd", (host, [*CLI, *words[1:]])
    if line.startswith(RESULT):
        got = json.loads(line[len(RESULT) :])
        for key in ("periods_us", "N", "per_process", "hosts", "delay_ms"):
            if key not in got:
                raise ValueError(f"result line without {key!r}: {line[:80]!r}")
        return "result", got
    return None


def split_hosts(ids: list[int], hosts: list[str]) -> dict[int, str]:
    """Agent id -> host: contiguous, as even as possible (the first hosts get one more)."""
    if not hosts:
        return {}
    q, r = divmod(len(ids), len(hosts))
    out: dict[int, str] = {}
    n = 0
    for h, name in enumerate(hosts):
        take = q + (1 if h < r else 0)
        for i in ids[n : n + take]:
            out[i] = name
        n += take
    return out


def per_process_of(N: int, hosts: int, processes_per_host: int, most: int) -> int:
    """Agents per process: N over ``hosts`` (0: one host) x ``processes_per_host``, at most
    ``most`` (more processes per host then)."""
    if N < 1 or processes_per_host < 1 or most < 1:
        raise ValueError("per_process_of: N, processes per host and most must be >= 1")
    return min(-(-N // (max(hosts, 1) * processes_per_host)), most)


def summarize(periods_us: list[float]) -> dict[str, float]:
    """Median, mean and 90th percentile of per-step periods (microseconds) and the rate."""
    if not periods_us:
        raise ValueError("no step periods")
    s = sorted(periods_us)
    mean = sum(s) / len(s)
    return {
        "median_us": statistics.median(s),
        "mean_us": mean,
        "p90_us": s[min(len(s) - 1, (len(s) * 9) // 10)],
        "steps_per_s": 1e6 / mean,
    }


# --------------------------------------------------------------- the orchestrator (in A)
def orchestrate(spec: dict[str, Any]) -> int:
    """Namespace A: the transport with external agents; prints CMD lines, then RESULT."""
    import numpy as np
    from bipform.orchestrator.transport import RunSetup
    from bipform.orchestrator.transports.zenoh import ZenohTransport

    N, K = int(spec["N"]), int(spec["per_process"])
    sc, configs = msgcost._scenario(N)
    hosts = list(spec["hosts"])
    d = float(spec["delay_ms"])
    inject = f"delay={d:g}" if d > 0 else None

    def emit(line: str) -> None:
        print(CMD + line, flush=True)

    tr = ZenohTransport(
        agents="external",
        agents_per_process=K,
        listen=[spec["listen"]],
        agent_hosts=split_hosts([c.i for c in configs], hosts),
        on_command=emit,
        inject=inject,
        agent_inject=inject,
        join_timeout=300,
        multicast_scouting=False,
    )
    # a loaded shared host starves processes for seconds: a silent agent would abort the run
    tr.alive_timeout = float(spec.get("alive_timeout", 30.0))
    r = np.array(sc.leader.r0, dtype=float)
    meas = [np.array(f.x0, dtype=float) for f in sc.followers]
    periods: list[float] = []
    try:
        tr.start(RunSetup(f"scale-{os.getpid()}", configs, timeout=60))
        for k in range(int(spec["warmup"])):
            tr.exchange(k, r, meas)
        k0 = int(spec["warmup"])
        for k in range(k0, k0 + int(spec["steps"])):
            t0 = time.perf_counter()
            tr.exchange(k, r, meas)
            periods.append((time.perf_counter() - t0) * 1e6)
    finally:
        tr.close()
    print(RESULT + json.dumps({
        "N": N, "per_process": K, "hosts": len(hosts), "delay_ms": d, "periods_us": periods,
    }), flush=True)  # fmt: skip
    return 0


# ----------------------------------------------------------------------- one run (root ns)
def one_run(lab: Any, *, N: int, hosts: int, per_process: int, delay_ms: float, steps: int,
            warmup: int, port: int, logdir: Path) -> dict[str, Any]:  # fmt: skip
    """Start the driver in A and every agent command in its namespace; the driver's result."""
    names = [f"B{h}" for h in range(1, hosts + 1)]
    spec = {
        "N": N, "per_process": per_process, "hosts": names, "delay_ms": delay_ms,
        "listen": f"tcp/{lab.addr('A')}:{port}", "steps": steps, "warmup": warmup,
    }  # fmt: skip
    drv = lab.popen(
        "A", [sys.executable, __file__, "--orchestrate", json.dumps(spec)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    err: list[str] = []
    t_err = threading.Thread(target=lambda: err.extend(drv.stderr), daemon=True)
    t_err.start()
    children: list[subprocess.Popen] = []
    result = None
    logdir.mkdir(parents=True, exist_ok=True)
    try:
        for line in drv.stdout:
            got = parse_line(line)
            if got is None:
                continue
            kind, val = got
            if kind == "cmd":
                host, argv = val
                log = open(logdir / f"N{N}-h{hosts}-d{delay_ms:g}-{len(children)}.log", "w")  # noqa: SIM115
                children.append(lab.popen(host or "A", argv, stdout=log, stderr=subprocess.STDOUT))
                log.close()
            else:
                result = val
        code = drv.wait(timeout=120)
    finally:
        if drv.poll() is None:
            drv.kill()
            drv.wait()
        for c in children:  # they end when the orchestrator stops the run
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.wait(timeout=20)
            if c.poll() is None:
                c.kill()  # reaped by the lab (Lab.close)
    t_err.join(5)
    if code != 0 or result is None:
        raise RuntimeError(
            f"run N={N} hosts={hosts} d={delay_ms:g}: orchestrator status {code}: "
            + (err[-1].rstrip() if err else "no output")  # the error line itself
        )
    result["processes"] = len(children)
    return result


HDR = (
    f"{'N':>5} {'hosts':>5} {'K':>4} {'proc':>4} {'d ms':>5} {'measured':>9} {'p90':>8} "
    f"{'predicted':>9} {'error':>7}  terms (ms): fanout link agent fanin | path cpu   load"
)


def table_line(N: int, H: int, per: int, procs: int, d: float, med: float, p90: float,
               pr: dict[str, float], ld: float) -> str:  # fmt: skip
    """One row of the table: measured median and p90 period against the model's terms."""
    err = (pr["T"] - med) / med
    return (
        f"{N:>5} {H:>5} {per:>4} {procs:>4} {d:>5g} {med / 1e3:>7.2f}ms {p90 / 1e3:>6.2f}ms "
        f"{pr['T'] / 1e3:>7.2f}ms {err:>+7.0%}  {pr['fanout'] / 1e3:.2f} {pr['link'] / 1e3:.2f} "
        f"{pr['agent'] / 1e3:.2f} {pr['fanin'] / 1e3:.2f} | {pr['path'] / 1e3:.2f} "
        f"{pr['cpu'] / 1e3:.2f}  {ld:.1f}"
    )


def load1() -> float:
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except OSError:  # pragma: no cover
        return float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="24,96,384")
    p.add_argument("--hosts", default="2,4")
    p.add_argument("--delays", default="0,5")
    p.add_argument("--processes-per-host", type=int, default=1)
    p.add_argument(
        "--max-per-process", type=int, default=48,
        help="at most this many agents per process (default 48: the key file of a process is "
        "named after its agent ids, and beyond ~60 ids the name is too long for the file system)",
    )  # fmt: skip
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--repeat", type=int, default=3, help="runs per layout, interleaved")
    p.add_argument("--costs", default=None, help="bench/msgcost.py --json output to use")
    p.add_argument("--cores", type=float, default=float(os.cpu_count() or 2),
                   help="cores the namespaces share (default: this machine's)")  # fmt: skip
    p.add_argument("--json", default=None, help="write the rows (results.json format) here")
    p.add_argument("--repredict", default=None, metavar="ROWS",
                   help="no runs: print the rows of an earlier --json output against the "
                   "model fed by --costs")  # fmt: skip
    p.add_argument("--orchestrate", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.orchestrate is not None:
        return orchestrate(json.loads(args.orchestrate))
    if args.repredict is not None:
        if not args.costs:
            p.error("--repredict needs --costs")
        costs = msgcost.costs_from(json.loads(Path(args.costs).read_text()))
        old = json.loads(Path(args.repredict).read_text())["rows"]
        print(HDR)
        errs = []
        for r in old:
            lay = msgcost.Layout(N=r["N"], per_process=r["per_process"],
                                 link="veth" if r["hosts"] else "lo", delay_ms=r["delay_ms"],
                                 cores=args.cores)  # fmt: skip
            pr = msgcost.predict(costs, lay)
            errs.append(abs(pr["T"] - r["period_median_us"]) / r["period_median_us"])
            print(table_line(r["N"], r["hosts"], r["per_process"], r["processes"], r["delay_ms"],
                             r["period_median_us"], r["period_p90_us"], pr,
                             r["load1"]))  # fmt: skip
        print(f"|error|: median {statistics.median(errs):.0%}, max {max(errs):.0%}")
        return 0

    from netns import Lab, netns_unavailable  # type: ignore[import-not-found]

    why = netns_unavailable()
    if why:
        print(f"netns_scale: skipped: {why}")
        return 0
    sizes = [int(x) for x in args.sizes.split(",")]
    host_counts = [int(x) for x in args.hosts.split(",")]
    delays = [float(x) for x in args.delays.split(",")]
    if args.costs:
        figures = json.loads(Path(args.costs).read_text())
    else:
        print("measuring the costs first (bench/msgcost.py --netns) ...", flush=True)
        figures = msgcost.measure(argparse.Namespace(
            agents=24, agents_per_process=12, steps=300, delay_ms=max(delays), netns=True,
            plants=False, router=False, packed="6,24,96"))  # fmt: skip
        msgcost.print_table(figures)
    costs = msgcost.costs_from(figures)
    rows = []
    logdir = Path(os.environ.get("TMPDIR", "/tmp")) / f"netns_scale-{os.getpid()}"
    with Lab(["A", *[f"B{h}" for h in range(1, max(host_counts) + 1)]],
             tag=f"ns{os.getpid() % 10000}") as lab:  # fmt: skip
        port = 7500
        plan = []
        for N in sizes:
            for H in host_counts:
                per = per_process_of(N, H, args.processes_per_host, args.max_per_process)
                for d in delays:
                    plan.append((N, H, per, d))
        runs: dict[tuple, list[dict[str, Any]]] = {cfg: [] for cfg in plan}
        failed: list[str] = []
        for rep in range(args.repeat):  # interleaved: load changes hit every layout alike
            for N, H, per, d in plan:
                port += 1
                try:
                    res = one_run(lab, N=N, hosts=H, per_process=per, delay_ms=d,
                                  steps=args.steps, warmup=args.warmup, port=port,
                                  logdir=logdir)  # fmt: skip
                except RuntimeError as exc:  # recorded, the other layouts still run
                    failed.append(f"N={N} hosts={H} K={per} d={d:g}: {exc}"[:400])
                    print(f"  (run {rep + 1}/{args.repeat} FAILED: {failed[-1]})", flush=True)
                    continue
                got = summarize(res["periods_us"])
                got["processes"] = res["processes"]
                got["load1"] = load1()
                runs[(N, H, per, d)].append(got)
                print(
                    f"  (run {rep + 1}/{args.repeat} N={N} hosts={H} d={d:g}: "
                    f"{got['median_us'] / 1e3:.2f} ms, load {got['load1']:.1f})",
                    flush=True,
                )
        print(HDR, flush=True)
        for (N, H, per, d), got_runs in runs.items():
            if not got_runs:
                continue
            med = statistics.median(g["median_us"] for g in got_runs)
            p90 = statistics.median(g["p90_us"] for g in got_runs)
            ld = statistics.median(g["load1"] for g in got_runs)
            procs = got_runs[0]["processes"]
            lay = msgcost.Layout(N=N, per_process=per, link="veth" if H else "lo", delay_ms=d,
                                 cores=args.cores)  # fmt: skip
            pr = msgcost.predict(costs, lay)
            err = (pr["T"] - med) / med
            print(table_line(N, H, per, procs, d, med, p90, pr, ld), flush=True)
            rows.append({
                "row": f"netns_h{H}_d{d:g}", "scenario": f"N{N}", "N": N, "steps": args.steps,
                "hosts": H, "per_process": per, "processes": procs, "delay_ms": d,
                "repeats": len(got_runs), "steps_per_s": 1e6 / med, "period_median_us": med,
                "period_p90_us": p90, "runs_period_median_us": [g["median_us"] for g in got_runs],
                "predicted_us": pr["T"], "predicted_terms_us": pr, "error": err, "load1": ld,
            })  # fmt: skip
    errs = [abs(r["error"]) for r in rows]
    if errs:
        print(f"|error|: median {statistics.median(errs):.0%}, max {max(errs):.0%} "
              f"over {len(rows)} layouts")  # fmt: skip
    for f in failed:
        print(f"failed: {f}")
    if args.json:
        Path(args.json).write_text(
            json.dumps({"time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                        "host_cpus": os.cpu_count(), "costs": figures, "rows": rows,
                        "failed": failed},
                       indent=1) + "\n")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
