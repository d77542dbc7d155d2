"""One scratch folder per run for every temporary file of the run, removed on every exit path.

A run's unpacked FMUs (one folder per plant) and its key folder live under
``<tmp>/bipform-run-<pid>-<run id>/`` (``<tmp>`` = :func:`tempfile.gettempdir`, i.e.
``$TMPDIR``). :func:`run_scratch` removes that folder when the run ends: normally, on an
error, on Ctrl-C and on SIGTERM. A process killed with SIGKILL cannot run code: its folder
stays behind, and the next run removes the folders whose process is gone (and says so).
"""

from __future__ import annotations

import os
import re
import shutil
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["PREFIX", "mkdtemp", "run_scratch", "scratch_root", "sweep_leftovers"]

PREFIX = "bipform-run-"
_NAME = re.compile(re.escape(PREFIX) + r"(\d+)-")
_root: Path | None = None


def scratch_root() -> Path | None:
    """The scratch folder of the run in progress in this process (None outside a run)."""
    return _root


def mkdtemp(prefix: str) -> str:
    """A new temporary folder, inside the run's scratch folder while a run is in progress."""
    root = _root if _root is not None and _root.is_dir() else None
    return tempfile.mkdtemp(prefix=prefix, dir=root)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_leftovers(tmp: str | os.PathLike[str] | None = None) -> list[Path]:
    """Remove the scratch folders of runs whose process no longer exists; returns them."""
    base = Path(tmp if tmp is not None else tempfile.gettempdir())
    removed: list[Path] = []
    try:
        entries = list(base.iterdir())
    except OSError:
        return removed
    for p in entries:
        m = _NAME.match(p.name)
        if m is None or not p.is_dir() or int(m.group(1)) == os.getpid():
            continue
        if not _alive(int(m.group(1))):
            shutil.rmtree(p, ignore_errors=True)
            if not p.exists():
                removed.append(p)
    return removed


@contextmanager
def run_scratch(run_id: str, *, announce: bool = True) -> Iterator[Path]:
    """Make the run's scratch folder current for :func:`mkdtemp`; remove it at the end.

    Nested use (a run inside a run in one process) keeps the outer folder.
    """
    global _root
    if _root is not None:
        yield _root
        return
    removed = sweep_leftovers()
    if removed and announce:
        print(
            f"removed {len(removed)} temporary folder(s) left by killed runs in "
            f"{removed[0].parent}",
            file=sys.stderr,
        )
    safe = "".join(c if c.isalnum() or c in "-_" else "-" for c in run_id)[:60]
    root = Path(tempfile.mkdtemp(prefix=f"{PREFIX}{os.getpid()}-{safe}-"))
    _root = root
    try:
        yield root
    finally:
        _root = None
        shutil.rmtree(root, ignore_errors=True)
