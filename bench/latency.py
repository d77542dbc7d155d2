"""The step period under an injected one-way delay d (issue 23 goal 2: latency-bound).

Every run is the real thing over Zenoh (FMUs, spawned agent processes, the MCAP log unless
``--no-log``) with ``--inject delay=d`` on the orchestrator's and the agents' outgoing
messages. The lock-step allows one round trip per step: MEAS(k) out (d), U(k) back (d); the
ETA exchange between agents and r(k) are off that path (README "Performance", critical path).
The goal: ``period(d) <= 2 d + 1.2 period(0)`` for d = 2, 5, 10 ms.

The period of a run is the median of the intervals between consecutive steps handed to the
observers (the steady part: the first ``--skip`` steps are left out), so neither the join nor
a stray slow step moves it. Each (d, repeat) runs in a fresh subprocess; the repeats are
interleaved across the delays (0 2 5 10 0 2 5 10 ...) so a change of the machine's load hits
every delay alike; the table gives the median over the repeats.

Usage: ``python bench/latency.py [--scenario paper] [--delays 0,2,5,10] [--steps 300]
[--repeat 3] [--no-log] [--json F] [--merge bench/results.json]``. ``--merge`` puts the rows
(``latency_d0``, ``latency_d2``, ...; the bound and the ratio in each) into bench/run.py's
results file, replacing rows of the same scenario and name.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from merge import merge  # noqa: E402  (bench/merge.py: rows into results.json)

__all__ = ["merge", "rows_of"]


class _Clock:
    """An observer that notes when each step reaches the observers (monotonic seconds)."""

    def __init__(self) -> None:
        self.times: list[float] = []

    def start(self, info) -> None:  # noqa: ANN001 - the Observer protocol
        pass

    def step_complete(self, k: int, rec) -> None:  # noqa: ANN001
        self.times.append(time.monotonic())

    def finish(self, result) -> None:  # noqa: ANN001
        pass


def measure(scen: str, delay_ms: float, steps: int, *, log: bool, skip: int) -> dict:
    """One run with ``--inject delay=delay_ms`` (0: no injection); its step periods."""
    sys.path.insert(0, str(ROOT / "bench"))
    from bipform.orchestrator.master import build_plants, run
    from bipform.orchestrator.transports.zenoh import ZenohTransport
    from run import _agents_per_process, _scenario  # type: ignore[import-not-found]

    sc = _scenario(scen)
    parts = build_plants(sc, Path(tempfile.gettempdir()) / "bipform-bench-fmus" / scen)
    inject = f"delay={delay_ms:g}" if delay_ms > 0 else None
    transport = ZenohTransport(
        agents_per_process=_agents_per_process(sc.N), inject=inject, agent_inject=inject
    )
    clock = _Clock()
    observers: list = [clock]
    if log:
        from bipform.orchestrator.log.mcaplog import McapLogger

        observers.append(McapLogger(str(Path(tempfile.mkdtemp()) / "latency.mcap"), threaded=True))
    res = run(sc, steps=steps, participants=parts, transport=transport, observers=observers)
    if res.status != "ok":
        raise RuntimeError(res.error)
    return {
        "scenario": scen,
        "N": sc.N,
        "delay_ms": delay_ms,
        "steps": steps,
        "log": log,
        **_periods(clock.times, skip),
        "steps_per_s": res.steps_per_second,
    }


#: agents 1-3 on host B, 4-6 on host C (the scenario's [[hosts]])
_PLACEMENT = "".join(
    f'\n[[hosts]]\nname = "{host}"\nagents = {list(ids)}\n'
    for host, ids in (("B", (1, 2, 3)), ("C", (4, 5, 6)))
)


def netns_runs(delays: list[float], steps: int, repeat: int) -> dict[float, list[dict]]:
    """The paper example across network namespaces: ``bipform run`` in namespace A, agents
    1-3 on host B and 4-6 on host C (the commands it prints, one process per host), every
    message crossing a veth pair and a bridge. The period is the run's mean (its summary
    rate), d = 0 included, the repeats interleaved."""
    sys.path.insert(0, str(ROOT / "tests"))
    import netns  # type: ignore[import-not-found]
    from netns import Lab, Orchestrated, netns_unavailable  # type: ignore[import-not-found]

    # the lab starts bipform's own command lines through this file (``--bipform``), so the
    # orchestrator's step times come back as one stdout line
    netns.BIPFORM = (sys.executable, str(Path(__file__).resolve()), "--bipform")
    why = netns_unavailable()
    if why:
        raise SystemExit(f"error: --netns: {why}")
    work = Path(tempfile.mkdtemp(prefix="bipform-latency-"))
    spec = work / "paper_hosts.toml"
    spec.write_text((ROOT / "specs" / "paper_example.toml").read_text() + _PLACEMENT)
    runs: dict[float, list[dict]] = {d: [] for d in delays}
    with Lab(["A", "B", "C"]) as lab:
        for rep in range(repeat):
            for n, d in enumerate(delays):
                ep = f"tcp/{lab.addr('A')}:{7500 + rep * len(delays) + n}"
                args = [
                    str(spec), "--out", str(work / f"d{d:g}-{rep}.mcap"), "--steps", str(steps),
                    "--fmu-dir", str(work / "fmus"), "--no-progress", "--timeout", "20",
                    "-l", ep, "--agents-per-process", "3",
                ]  # fmt: skip
                if d > 0:
                    args += ["--inject", f"delay={d:g}"]
                o = Orchestrated(
                    lab, "A", args, {"B": "B", "C": "C"}, logdir=work / f"logs-{d:g}-{rep}"
                ).start()
                code = o.wait(600)
                got = [x for x in o.stdout if x.startswith(_TIMES)]
                if code != 0 or not got:
                    r: dict = {"error": f"exit {code}: " + " | ".join(o.stderr[-3:])}
                else:
                    r = {"scenario": "paper_netns", "N": 6, "delay_ms": d, "steps": steps,
                         "log": True, "steps_per_s": o.rate(),
                         **_periods(json.loads(got[-1][len(_TIMES):]), 20)}  # fmt: skip
                runs[d].append(r)
                what = r.get("error") or f"{r['period_ms']:.2f} ms"
                print(f"netns d={d:g} ms: {what}", file=sys.stderr)
    return runs


_TIMES = "latency-step-times "


def _as_bipform(argv: list[str]) -> int:
    """``latency.py --bipform ARGS``: ``bipform ARGS``; for ``run``, the monotonic time at
    which each step reached the observers is printed as one stdout line (``_TIMES``)."""
    from bipform.orchestrator import cli, master

    if argv[:1] != ["run"]:
        return cli.main(argv)
    real, clock = master.run, _Clock()

    def timed_run(*args, observers=(), **kwargs):  # noqa: ANN002, ANN003, ANN202
        return real(*args, observers=[*observers, clock], **kwargs)

    master.run = timed_run
    code = cli.main(argv)
    print(_TIMES + json.dumps(clock.times), flush=True)
    return code


def _periods(times: list[float], skip: int) -> dict:
    """The median, mean and 90th percentile of the intervals between steps (ms)."""
    t = times[skip:]
    periods = sorted(b - a for a, b in zip(t, t[1:]))
    return {
        "period_ms": statistics.median(periods) * 1e3,
        "mean_period_ms": statistics.fmean(periods) * 1e3,
        "p90_period_ms": periods[int(0.9 * len(periods))] * 1e3,
    }


def _child(scen: str, delay_ms: float, steps: int, *, log: bool, skip: int) -> dict:
    argv = [sys.executable, __file__, "--child", scen, f"{delay_ms:g}", str(steps)]
    argv += ["--skip", str(skip)] + ([] if log else ["--no-log"])
    p = subprocess.run(argv, capture_output=True, text=True, timeout=900)
    if p.returncode != 0:
        return {"error": (p.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(p.stdout.strip().splitlines()[-1])


def rows_of(runs: dict[float, list[dict]], scen: str) -> list[dict]:
    """The table: per delay the medians over the repeats, the bound 2 d + 1.2 period(0) and
    the ratio period / bound (<= 1: the goal is met)."""
    base = [r for r in runs.get(0.0, []) if "error" not in r]
    p0 = statistics.median(r["period_ms"] for r in base) if base else None
    out = []
    for d, rs in sorted(runs.items()):
        ok = [r for r in rs if "error" not in r]
        row: dict = {"row": f"latency_d{d:g}", "scenario": scen, "delay_ms": d}
        if not ok:
            row["error"] = rs[0]["error"]
            out.append(row)
            continue
        per = statistics.median(r["period_ms"] for r in ok)
        row.update(
            N=ok[0]["N"],
            steps=ok[0]["steps"],
            repeats=len(ok),
            log=ok[0]["log"],
            period_ms=round(per, 3),
            steps_per_s=round(1e3 / per, 1),
            runs_period_ms=[round(r["period_ms"], 3) for r in ok],
            runs_mean_period_ms=[round(r["mean_period_ms"], 3) for r in ok],
        )
        if p0 is not None:
            bound = 2 * d + 1.2 * p0
            row.update(
                bound_ms=round(bound, 3),
                ratio=round(per / bound, 3),
                over_round_trip_ms=round(per - 2 * d, 3),
            )
        out.append(row)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--child", nargs=3, metavar=("SCENARIO", "DELAY_MS", "STEPS"), help=argparse.SUPPRESS
    )
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--delays", default="0,2,5,10", help="one-way delays in ms (0 is needed)")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--skip", type=int, default=20, help="steps left out at the start")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-log", dest="log", action="store_false", help="run without the MCAP log")
    ap.add_argument(
        "--netns",
        action="store_true",
        help="the paper example across network namespaces (root; orchestrator, two agent hosts)",
    )
    ap.add_argument("--json", default=None, help="write the rows here")
    ap.add_argument("--merge", default=None, help="merge the rows into this results.json")
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--bipform"]:
        return _as_bipform(argv[1:])
    args = ap.parse_args(argv)
    if args.child:
        scen, d, steps = args.child
        print(json.dumps(measure(scen, float(d), int(steps), log=args.log, skip=args.skip)))
        return 0
    delays = sorted({float(x) for x in args.delays.split(",")} | {0.0})
    if args.netns:
        args.scenario = "paper_netns"
        runs = netns_runs(delays, args.steps, args.repeat)
    else:
        runs = _local_runs(args, delays)
    rows = rows_of(runs, args.scenario)
    _print(rows)
    doc = {
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "host_cpus": os.cpu_count(),
        "rows": rows,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2))
    if args.merge:
        merge(Path(args.merge), rows)
        print(f"rows merged into {args.merge}")
    return 0


def _local_runs(args: argparse.Namespace, delays: list[float]) -> dict[float, list[dict]]:
    runs: dict[float, list[dict]] = {d: [] for d in delays}
    for _ in range(args.repeat):
        for d in delays:
            r = _child(args.scenario, d, args.steps, log=args.log, skip=args.skip)
            runs[d].append(r)
            what = r.get("error") or f"{r['period_ms']:.2f} ms"
            print(f"{args.scenario} d={d:g} ms: {what}", file=sys.stderr)
    return runs


def _print(rows: list[dict]) -> None:
    print("\n| scenario | d ms | period ms | bound 2d+1.2 T0 ms | ratio | period - 2d ms | runs |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['scenario']} | {r['delay_ms']:g} | error: {r['error']} |  |  |  |  |")
            continue
        print(
            f"| {r['scenario']} | {r['delay_ms']:g} | {r['period_ms']:.2f} | "
            f"{r.get('bound_ms', float('nan')):.2f} | {r.get('ratio', float('nan')):.2f} | "
            f"{r.get('over_round_trip_ms', float('nan')):.2f} | {r['runs_period_ms']} |"
        )


if __name__ == "__main__":
    sys.exit(main())
