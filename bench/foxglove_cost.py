"""What the Foxglove views cost the lock-step's thread, per step (issue 21).

The observers run on the master's thread while the controllers work on the next step, so
what a view can take from the lock-step is its time inside ``step_complete``. This measures
that time directly, per step, on the paper's example (records of the reference simulation,
``--steps`` steps), ``--repeat`` times interleaved, medians:

- ``log``        McapLogger (threaded, as ``bipform run``) without the view channels;
- ``log+views``  the same with the view channels (scene, error norms, events, status);
- ``live``       LiveView at its default rate (30 steps/s), the steps paced at ``--period``
                 ms (a run's step period), with a Foxglove WebSocket client subscribed to
                 every channel when Node and tests/node's modules are there.

Usage: ``python bench/foxglove_cost.py [--steps 1000] [--repeat 5] [--period 2.0]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))


def _records(steps: int):
    from bipform.agents.control.design import design
    from bipform.agents.control.refsim import simulate
    from bipform.orchestrator.log.testing import records_from_trajectory, refsim_run_info
    from bipform.orchestrator.spec import load_scenario

    sc = load_scenario(ROOT / "specs" / "paper_example.toml")
    d = design(sc)
    return refsim_run_info(sc, d, steps=steps), records_from_trajectory(
        sc, d, simulate(sc, d, steps)
    )


def _timed(observer, info, recs, period: float) -> float:
    """Median seconds inside step_complete per step (steps paced at ``period`` s)."""
    from bipform.orchestrator.observers import RunResult

    observer.start(info)
    spent = []
    nxt = time.perf_counter()
    for rec in recs:
        t0 = time.perf_counter()
        observer.step_complete(rec.k, rec)
        t1 = time.perf_counter()
        spent.append(t1 - t0)
        nxt += period
        while period and time.perf_counter() < nxt:
            time.sleep(max(0.0, min(nxt - time.perf_counter(), 0.001)))
    observer.finish(RunResult("ok", len(recs), converged=True, max_error_final=0.0))
    return statistics.fmean(spent)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--period", type=float, default=2.0, help="step period of the live row, ms")
    args = ap.parse_args(argv)
    from bipform.orchestrator.log.mcaplog import McapLogger
    from run import _live_with_client  # bench/run.py

    info, recs = _records(args.steps)
    tmp = Path(tempfile.mkdtemp())
    res: dict[str, list[float]] = {"log": [], "log+views": [], "live": []}
    client_seen = False
    for _ in range(args.repeat):
        res["log"].append(
            _timed(McapLogger(tmp / "a.mcap", threaded=True, views=False), info, recs, 0.0)
        )
        res["log+views"].append(_timed(McapLogger(tmp / "b.mcap", threaded=True), info, recs, 0.0))
        live, client = _live_with_client()
        client_seen |= client is not None
        res["live"].append(_timed(live, info, recs, args.period / 1000))
        live.close()
        if client is not None:
            client.wait(timeout=60)
    med = {k: statistics.median(v) * 1e6 for k, v in res.items()}
    print(f"paper example (N = 6), {args.steps} steps, {args.repeat} runs interleaved, medians")
    print("| observer | us / step on the lock-step's thread | runs |")
    print("|---|---|---|")
    for k, v in res.items():
        print(f"| {k} | {med[k]:.1f} | {', '.join(f'{x * 1e6:.0f}' for x in v)} |")
    print(
        f"view channels: +{med['log+views'] - med['log']:.1f} us / step "
        f"({med['log+views'] / med['log']:.2f} x the log without them)"
    )
    print(f"live / log (same thread, same load) = {med['live'] / med['log']:.2f}")
    print(
        f"live (rate 30, client {'subscribed' if client_seen else 'absent'}, step period "
        f"{args.period:g} ms): {med['live']:.1f} us / step = "
        f"{100 * med['live'] / (args.period * 1000):.2f} % of that period (a loaded machine "
        "inflates the us, not the period: compare with the log's cost instead)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
