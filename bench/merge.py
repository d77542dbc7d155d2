"""Merge benchmark rows into ``bench/results.json`` (bench/run.py's results file).

    python bench/merge.py bench/results.json ROWS.json [ROWS.json ...]

Each ROWS.json is the ``--json`` output of bench/latency.py, bench/scale.py or
bench/netns_scale.py (``{"rows": [...]}``); a row replaces the row of the same scenario and
name, every other row is kept, so the file stays comparable over time. ``make bench`` runs
the scripts and this.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def merge(path: Path, rows: list[dict]) -> None:
    """Put ``rows`` into the results file at ``path`` (same scenario and row name: replaced)."""
    data = json.loads(path.read_text()) if path.exists() else {"rows": []}
    names = {(r["scenario"], r["row"]) for r in rows}
    data["rows"] = [
        r for r in data.get("rows", []) if (r.get("scenario"), r.get("row")) not in names
    ]
    data["rows"] += rows
    path.write_text(json.dumps(data, indent=2))


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    target = Path(argv[0])
    for name in argv[1:]:
        src = Path(name)
        if not src.exists():  # a script that skipped (no root for the namespaces)
            print(f"merge: {src}: not there, skipped", file=sys.stderr)
            continue
        rows = json.loads(src.read_text()).get("rows", [])
        merge(target, rows)
        print(f"merge: {len(rows)} rows of {src} into {target}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
