"""Helpers for tests of recorded runs: make logs, alter logs, assert that a log verifies.

Test a recorded log in a few lines::

    from bipform.orchestrator.log.testing import assert_log_ok, log_report_fixture

    report = log_report_fixture("runs/paper_example.mcap")   # a pytest fixture

    def test_run_verifies():
        assert_log_ok("runs/paper_example.mcap", tol=1e-6)

    def test_decay_rate(report):
        assert report["formation"].passed, report["formation"].detail

Logs without a co-simulation (fast, for unit tests): :func:`write_refsim_log` drives
:class:`~bipform.orchestrator.log.mcaplog.McapLogger` with the records of the numpy reference
simulation (:func:`records_from_trajectory`). :func:`rewrite_log` copies a log record by
record with edits (change a value, drop a message, edit metadata) to build negative tests.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from ...agents.control.design import Design
from ...agents.control.design import design as make_design
from ...agents.control.model import Law, Scenario
from ...agents.control.refsim import Trajectory, simulate
from ..observers import FmuInfo, RunInfo, RunResult, StepRecord
from .mcaplog import McapLogger, _decode_record, scan_records

__all__ = [
    "records_from_trajectory",
    "refsim_run_info",
    "write_refsim_log",
    "rewrite_log",
    "truncate_log",
    "edit_design",
    "load_report",
    "assert_log_ok",
    "log_report_fixture",
]


def records_from_trajectory(
    scenario: Scenario, design: Design, traj: Trajectory
) -> list[StepRecord]:
    """The :class:`StepRecord` of every step of a reference simulation (what the master sends)."""
    N = scenario.N
    out = []
    for k in range(traj.steps):
        out.append(
            StepRecord(
                k=k,
                r=traj.r[k].copy(),
                x=[traj.agent_x(i)[k].copy() for i in range(1, N + 1)],
                y=[traj.y[k, i].copy() for i in range(N)],
                u=[traj.agent_u(i)[k].copy() for i in range(1, N + 1)],
                eta=[traj.eta[k, i].copy() for i in range(N)],
                xhat=(
                    None
                    if traj.xhat is None
                    else [traj.agent_xhat(i)[k].copy() for i in range(1, N + 1)]
                ),
                e=[traj.e[k, i].copy() for i in range(N)],
            )
        )
    return out


def refsim_run_info(
    scenario: Scenario,
    design: Design,
    *,
    steps: int,
    run_id: str | None = None,
    transport: str = "refsim",
    forced: bool | None = None,
    fmus: Sequence[FmuInfo] = (),
) -> RunInfo:
    """A :class:`RunInfo` for a run of ``scenario`` without a co-simulation."""
    return RunInfo(
        run_id=run_id or f"{scenario.name}-refsim",
        scenario=scenario,
        design=design,
        law=design.law,
        steps=int(steps),
        Ts=scenario.run.Ts,
        transport=transport,
        spec_text=scenario.text,
        spec_path=scenario.source,
        fmus=tuple(fmus),
        forced=(not design.ok) if forced is None else forced,
    )


def write_refsim_log(
    path: str | os.PathLike[str],
    scenario: Scenario,
    *,
    law: Law | None = None,
    steps: int | None = None,
    design: Design | None = None,
    fail_at: int | None = None,
    run_id: str | None = None,
    transport: str = "refsim",
    forced: bool | None = None,
    fmus: Sequence[FmuInfo] = (),
    stats: dict[str, Any] | None = None,
    **logger_options: Any,
) -> Path:
    """Log the reference simulation of ``scenario`` as a run would be logged.

    ``fail_at=k`` ends the run with status "error" after steps 0..k-1 (a failing step k).
    ``logger_options`` go to :class:`McapLogger` (chunk_size, compression, ...).
    """
    dsg = design or make_design(scenario, law)
    K = scenario.run.steps if steps is None else int(steps)
    with np.errstate(all="ignore"):
        traj = simulate(scenario, dsg, K)
    info = refsim_run_info(
        scenario, dsg, steps=K, run_id=run_id, transport=transport, forced=forced, fmus=fmus
    )
    logger = McapLogger(path, **logger_options)
    logger.start(info)
    n = K if fail_at is None else min(K, int(fail_at))
    try:
        for rec in records_from_trajectory(scenario, dsg, traj)[:n]:
            logger.step_complete(rec.k, rec)
    finally:
        last = float(np.max(np.abs(traj.e[n - 1]))) if n > 0 else None
        if fail_at is None:
            res = RunResult("ok", n, max_error_final=last, converged=None)
            if last is not None:
                res.converged = bool(last < 1e-6)
        else:
            res = RunResult(
                "error", n, error=f"step {n}: participant failed (injected by the test)"
            )
        res.stats = (
            stats
            if stats is not None
            else {"transport": transport, "steps": n, "rejected": {}, "accepted": 0}
        )
        logger.finish(res)
    return Path(path)


# ------------------------------------------------------------------------- editing logs

MessageEdit = Callable[[str, dict[str, Any]], "dict[str, Any] | list[dict[str, Any]] | None"]
MetadataEdit = Callable[[str, dict[str, str]], "dict[str, str] | None"]
AttachmentEdit = Callable[[str, str, bytes], "bytes | None"]


def rewrite_log(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    message: MessageEdit | None = None,
    metadata: MetadataEdit | None = None,
    attachment: AttachmentEdit | None = None,
    chunk_size: int = 128 * 1024,
) -> Path:
    """Copy the MCAP log ``src`` to ``dst`` record by record, with edits.

    ``message(topic, payload)`` gets each message's decoded JSON payload (a dict with k, t,
    value, ...) and returns it (edited), a list of payloads (to duplicate), or None (to drop).
    A payload may carry ``"_log_time"`` / ``"_sequence"`` to override those fields.
    ``metadata(name, data)`` and ``attachment(name, media_type, data)`` return the new
    value or None to drop. The copy is a complete (finished) MCAP file.
    """
    data = Path(src).read_bytes()
    framed, _, _ = scan_records(data)
    out = open(dst, "wb")  # noqa: SIM115 - closed below
    try:
        w: Writer | None = None
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        topics: dict[int, str] = {}
        for opcode, start, end in framed:
            if opcode == 0x0F:  # data end: the summary is rebuilt by the writer
                break
            for rec in _decode_record(data[start:end]):
                if isinstance(rec, Header):
                    w = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD)
                    w.start(profile=rec.profile, library=rec.library)
                    continue
                assert w is not None, "MCAP file without a header"
                if isinstance(rec, Schema):
                    if rec.id not in schema_ids:
                        schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in channel_ids:
                        channel_ids[rec.id] = w.register_channel(
                            rec.topic,
                            rec.message_encoding,
                            schema_ids.get(rec.schema_id, 0),
                            dict(rec.metadata),
                        )
                        topics[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    payload = json.loads(rec.data)
                    edited = (
                        payload if message is None else message(topics[rec.channel_id], payload)
                    )
                    if edited is None:
                        continue
                    for p in edited if isinstance(edited, list) else [edited]:
                        p = dict(p)
                        lt = int(p.pop("_log_time", rec.log_time))
                        seq = int(p.pop("_sequence", rec.sequence))
                        body = json.dumps(p, separators=(",", ":"), allow_nan=False).encode()
                        w.add_message(channel_ids[rec.channel_id], lt, body, lt, seq)
                elif isinstance(rec, Metadata):
                    md = (
                        dict(rec.metadata)
                        if metadata is None
                        else metadata(rec.name, dict(rec.metadata))
                    )
                    if md is not None:
                        w.add_metadata(rec.name, md)
                elif isinstance(rec, Attachment):
                    att = (
                        bytes(rec.data)
                        if attachment is None
                        else attachment(rec.name, rec.media_type, bytes(rec.data))
                    )
                    if att is not None:
                        w.add_attachment(
                            rec.create_time, rec.log_time, rec.name, rec.media_type, att
                        )
        if w is None:
            raise ValueError(f"{src}: no MCAP header")
        w.finish()
    finally:
        out.close()
    return Path(dst)


def truncate_log(
    src: str | os.PathLike[str], dst: str | os.PathLike[str], *, keep: float | int
) -> Path:
    """Copy the first bytes of ``src`` to ``dst``: ``keep`` bytes (int) or a fraction (float)."""
    data = Path(src).read_bytes()
    n = int(len(data) * keep) if isinstance(keep, float) else int(keep)
    Path(dst).write_bytes(data[:n])
    return Path(dst)


def edit_design(mutate: Callable[[dict[str, Any]], None]) -> MetadataEdit:
    """A :func:`rewrite_log` metadata edit that applies ``mutate`` to the design JSON."""

    def edit(name: str, md: dict[str, str]) -> dict[str, str]:
        if name == "bipform.design":
            obj = json.loads(md["json"])
            mutate(obj)
            md = {**md, "json": json.dumps(obj, separators=(",", ":"))}
        return md

    return edit


# ---------------------------------------------------------------------- pytest helpers


def load_report(path: str | os.PathLike[str], **verify_options: Any):
    """:func:`~bipform.orchestrator.log.verify.verify_log` of ``path`` (a :class:`Report`)."""
    from .verify import verify_log

    return verify_log(path, **verify_options)


def assert_log_ok(
    path: str | os.PathLike[str], *, allow: Iterable[str] = (), **verify_options: Any
):
    """Verify ``path``; raise AssertionError with the table when a check (not in ``allow``) fails.

    Returns the :class:`Report` so further figures can be asserted on.
    """
    report = load_report(path, **verify_options)
    allowed = set(allow)
    bad = [c for c in report.checks if not c.passed and c.name not in allowed]
    if bad:
        names = ", ".join(c.name for c in bad)
        raise AssertionError(f"{path}: checks failed: {names}\n{report.table()}")
    return report


def log_report_fixture(
    *paths: str | os.PathLike[str], scope: Any = "module", **verify_options: Any
) -> Any:
    """A pytest fixture giving the :class:`Report` of each log (parametrised over ``paths``).

    Assign it to a name in a test module: ``report = log_report_fixture("a.mcap", "b.mcap")``.
    """
    import pytest

    params = [str(p) for p in paths]

    @pytest.fixture(scope=scope, params=params, ids=[Path(p).name for p in params])
    def _report(request: Any):
        return load_report(request.param, **verify_options)

    return _report
