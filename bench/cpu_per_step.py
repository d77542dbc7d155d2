"""CPU time per step of every process of a ``full`` run (orchestrator, agent processes, the log
process), read from /proc over the steady part of the lock-step (steps K/5 .. K-1): a figure
that a loaded machine blurs far less than steps/s.

Usage: ``python bench/cpu_per_step.py ROW SCENARIO STEPS`` with ROW one of ``full``
(the log process), ``full_inproc`` (the logger in the orchestrator), ``full_noview``,
``full_nolog``.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import run as bench  # type: ignore[import-not-found]  # noqa: E402

_HZ = os.sysconf("SC_CLK_TCK")


def _tree() -> dict[int, tuple[str, float]]:
    """pid -> (name, CPU seconds) of this process and its descendants."""
    procs = {}
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                with open(f"/proc/{pid}/stat") as f:
                    st = f.read()
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            rest = st.rpartition(")")[2].split()
            procs[int(pid)] = (int(rest[1]), (int(rest[11]) + int(rest[12])) / _HZ, cmd)
    mine, stack = {}, [os.getpid()]
    while stack:
        p = stack.pop()
        if p in procs:
            cmd = procs[p][2]
            name = (
                "orchestrator"
                if p == os.getpid()
                else "log process"
                if "logproc" in cmd
                else "agents"
                if "agents" in cmd or "peer" in cmd
                else cmd[:40]
            )
            mine[p] = (name, procs[p][1])
        stack += [q for q, v in procs.items() if v[0] == p]
    return mine


class Snap:
    def __init__(self, K: int) -> None:
        self.K, self.at = K, {}

    def start(self, info) -> None:
        pass

    def step_complete(self, k, rec) -> None:
        if k in (self.K // 5, self.K - 1):
            self.at[k] = (time.perf_counter(), _tree())

    def finish(self, result) -> None:
        pass


def main() -> None:
    row, scen, K = sys.argv[1], sys.argv[2], int(sys.argv[3])
    from bipform.agents.control.design import design
    from bipform.orchestrator.log.logproc import ProcessLogger
    from bipform.orchestrator.log.mcaplog import McapLogger
    from bipform.orchestrator.master import build_plants, run
    from bipform.orchestrator.transports.zenoh import ZenohTransport

    sc = bench._scenario(scen)
    d = design(sc)
    parts = build_plants(sc, Path(tempfile.gettempdir()) / "bipform-bench-fmus" / scen)
    snap = Snap(K)
    observers: list = []
    if row != "full_nolog":
        log = Path(tempfile.mkdtemp()) / "bench.mcap"
        make = McapLogger if row == "full_inproc" else ProcessLogger
        observers.append(make(str(log), threaded=True, views=row != "full_noview"))
    observers.append(snap)
    transport = ZenohTransport(agents_per_process=bench._agents_per_process(sc.N))
    res = run(sc, steps=K, participants=parts, transport=transport, observers=observers, design=d)
    assert res.status == "ok", res.error
    (t0, a), (t1, b) = snap.at[K // 5], snap.at[K - 1]
    steps = K - 1 - K // 5
    per: dict[str, float] = {}
    for pid, (name, cpu) in b.items():
        per[name] = per.get(name, 0.0) + cpu - a.get(pid, (name, 0.0))[1]
    print(
        f"{row} {scen}: {steps / (t1 - t0):.0f} steps/s; CPU us/step: "
        + ", ".join(f"{n} {1e6 * v / steps:.0f}" for n, v in sorted(per.items()))
        + f"; total {1e6 * sum(per.values()) / steps:.0f}",
        flush=True,
    )


if __name__ == "__main__":
    main()
