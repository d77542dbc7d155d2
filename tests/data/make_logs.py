"""Regenerate the recorded logs of tests/data (run from the repository root).

    python tests/data/make_logs.py            # real runs: FMUs + Zenoh agent peers + MCAP

Each log is what ``bipform run`` writes: the plants are the scenario's FMUs (built with the
machine's C compiler), the six controllers are separate Zenoh peer processes on 127.0.0.1,
and the orchestrator records every signal with :class:`~bipform.orchestrator.log.mcaplog.McapLogger`.

- paper_example_state.mcap   specs/paper_example.toml, law (16), 100 steps
- paper_example_output.mcap  specs/paper_example_output.toml, law (50), 100 steps
- printed_gains_literal_forced.mcap
                             specs/paper_printed_gains_literal.toml, law (16), 60 steps,
                             certificate fails, run forced (--force): the formation diverges
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent

LOGS = {
    "paper_example_state.mcap": ("specs/paper_example.toml", 100, False),
    "paper_example_output.mcap": ("specs/paper_example_output.toml", 100, False),
    "printed_gains_literal_forced.mcap": ("specs/paper_printed_gains_literal.toml", 60, True),
}


def main(argv: list[str] | None = None) -> int:
    from bipform.orchestrator.cli import run_to_log
    from bipform.orchestrator.transports.zenoh import ZenohTransport

    os.chdir(ROOT)  # the logs record the spec path relative to the repository root
    fmu_dir = Path(tempfile.mkdtemp(prefix="bipform-testdata-"))
    for name, (spec, steps, force) in LOGS.items():
        res, out = run_to_log(
            spec,
            str(HERE / name),
            steps=steps,
            transport=ZenohTransport(),
            force=force,
            fmu_dir=fmu_dir / Path(name).stem,
            run_id=f"testdata-{Path(name).stem.replace('_', '-')}",
            progress=False,
        )
        if res.status != "ok":
            print(f"{name}: run failed: {res.error}", file=sys.stderr)
            return 1
        print(
            f"{Path(out).relative_to(ROOT)}: {Path(out).stat().st_size} bytes, {res.completed} steps"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
