"""The MCAP logger in its own process: the lock-step's thread only copies each step's arrays.

:class:`ProcessLogger` is an :class:`~bipform.orchestrator.observers.Observer` with
:class:`~bipform.orchestrator.log.mcaplog.McapLogger`'s options and errors. It starts a child
Python process (``python -m bipform.orchestrator.log.logproc``: exec'd at once, never a fork
of a process that holds a Zenoh session) that runs today's ``McapLogger``; so the log's bytes
are the in-process logger's, byte for byte. Per step the caller packs every signal of the
:class:`StepRecord` (r, then per agent x, y, u, eta, (xhat), e) into one preallocated
float64 buffer (one ``numpy.concatenate``) and writes it to a pipe: a few microseconds
whatever the number of agents, instead of the payload building and the Foxglove views (which
hold the GIL, so a thread would not take them off the lock-step). The pipe (1 MiB where the
system allows) gives backpressure: a caller faster than the disk waits.

A step whose vectors are not the float64 1-d arrays of the first step's sizes (a plant
returning another shape) goes pickled, and the child hands the logger the very objects.

Errors keep their text: a failed write in the child (disk full, RLIMIT_FSIZE) comes back as
the :class:`~bipform.orchestrator.log.mcaplog.LogError` the in-process logger raises, naming
the step and the steps on disk, at the caller's next ``step_complete`` (or ``finish``). The
child ignores SIGINT and SIGTERM (a Ctrl-C to the process group, a container stop): the
parent finishes the log through the pipe. When the pipe closes without a ``finish`` (the
parent was killed) the child writes the complete steps it holds and leaves the ``.partial``
file (or ``path``) as a truncated log, readable like any other (``bipform recover``).

Frames (both directions): ``<4s kind><u4 length><i8 k>`` then ``length`` bytes. To the
child: ``INIT`` (pickle: path, options), ``STRT`` (pickle: RunInfo), ``STEP`` (float64
values), ``RECD`` (pickle: StepRecord), ``FINI`` (pickle: RunResult). Back: ``OKAY``
(pickle: state), ``FAIL`` (the error's text; k = -1 unless a step failed).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
from collections.abc import Iterator, Sequence
from itertools import chain
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from ..observers import RunInfo, RunResult, StepRecord
from .mcaplog import LogError, McapLogger, _plain


@contextlib.contextmanager
def _held_signals() -> Iterator[None]:
    """Hold SIGINT and SIGTERM (their Python handlers: KeyboardInterrupt, the master's
    Terminated) for the few operations of a hand-over, then deliver them: an interrupt then
    lands between two steps' frames, never inside one. Main thread only (elsewhere no Python
    signal handler runs)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []

    def hold(signum: int, frame: object) -> None:
        got.append(signum)

    old_int = old_term = None
    try:
        old_int = signal.signal(signal.SIGINT, hold)
        old_term = signal.signal(signal.SIGTERM, hold)
        yield
    finally:
        try:
            if old_int is not None:
                signal.signal(signal.SIGINT, old_int)
        finally:
            if old_term is not None:
                signal.signal(signal.SIGTERM, old_term)
        for signum in got:  # the caller's own handlers, now
            signal.raise_signal(signum)


__all__ = ["ProcessLogger", "child_main"]

_HEADER = struct.Struct("<4sIq")
#: the log process's niceness increment (0: the caller's priority). +10 measured worse on a
#: loaded machine (interleaved bench rows, N = 24: 101 vs 124 steps/s): a starved log
#: process fills the pipe, and then the lock-step waits for it anyway
NICE = 0
_PIPE_SIZE = 1 << 20
_F_SETPIPE_SZ = 1031  # fcntl.F_SETPIPE_SZ (Linux; Python 3.10+ names it)


def _enlarge(fd: int) -> None:
    try:
        import fcntl

        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", _F_SETPIPE_SZ), _PIPE_SIZE)
    except (OSError, ImportError):  # not Linux, or above /proc/sys/fs/pipe-max-size
        pass


def _read_exact(f: BinaryIO, n: int) -> bytearray | None:
    """``n`` bytes from ``f`` (None at end of file, also inside a frame)."""
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        r = f.readinto(view[got:])  # type: ignore[attr-defined]
        if not r:
            return None
        got += r
    return buf


def _read_frame(f: BinaryIO) -> tuple[bytes, int, bytearray] | None:
    head = _read_exact(f, _HEADER.size)
    if head is None:
        return None
    kind, length, k = _HEADER.unpack(head)
    body = _read_exact(f, length)
    if body is None:
        return None
    return kind, k, body


def _frame(kind: bytes, body: bytes, k: int = -1) -> bytes:
    return _HEADER.pack(kind, len(body), k) + body


def _signals(rec: StepRecord, state_law: bool) -> list[Any]:
    """r, then per agent x, y, u, eta, (xhat), e: the order of the packed step."""
    per = (
        (rec.x, rec.y, rec.u, rec.eta, rec.e)
        if state_law
        else (rec.x, rec.y, rec.u, rec.eta, rec.xhat, rec.e)
    )
    return [rec.r, *chain.from_iterable(zip(*per, strict=True))]


class ProcessLogger:
    """:class:`~bipform.orchestrator.log.mcaplog.McapLogger` in a child process.

    Same parameters (``path`` and McapLogger's keyword options, passed on unchanged), same
    observer protocol, same :class:`LogError` texts; ``nice`` is the log process's niceness
    increment (:data:`NICE`; 0: the caller's priority); ``final_path``, ``steps_logged``,
    ``bytes_written`` and ``writing_path`` are known after ``finish`` (``writing_path``
    after ``start``). The child process starts here (its Python start-up overlaps the FMU
    build and the join); :meth:`close` ends it if the logger is never finished.
    """

    def __init__(self, path: str | os.PathLike[str], *, nice: int = NICE, **options: Any) -> None:
        self.path = Path(path)
        self.final_path = self.path
        self.writing_path = self.path
        self.bytes_written = 0
        self._steps = 0  # steps handed to the child
        self._options = dict(options)
        McapLogger(path, **options)  # the options' errors, here and now
        self._finished = False
        self._started = False
        self._error: str | None = None  # the child's LogError text
        self._state_law = True
        self._lens: list[int] | None = None
        self._frame = bytearray()
        self._values = np.zeros(0)
        self._unsent = memoryview(b"")
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        _enlarge(self._to_child)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", __name__, str(to_child_r), str(from_child_w)],
                pass_fds=(to_child_r, from_child_w),
                stdin=subprocess.DEVNULL,
                close_fds=True,
                start_new_session=True,  # a Ctrl-C to the terminal's group is the parent's
            )
        finally:
            os.close(to_child_r)
            os.close(from_child_w)
        if nice > 0:
            try:
                os.setpriority(
                    os.PRIO_PROCESS, self._proc.pid, os.getpriority(os.PRIO_PROCESS, 0) + nice
                )
            except OSError:  # not permitted here: the caller's priority
                pass
        self._replies = os.fdopen(self._from_child, "rb", buffering=0)
        self._send(_frame(b"INIT", pickle.dumps((str(path), self._options))))

    # -- pipe -----------------------------------------------------------------------------
    def _flush_unsent(self) -> None:
        if not self._unsent:
            return
        with _held_signals():
            self._write_unsent()

    def _write_unsent(self) -> None:
        # signals held (_held_signals): an interrupt raised between os.write returning a
        # partial count and the store of the rest would lose track of the bytes written
        # (a pipe write blocked by backpressure returns partly written when a signal comes)
        while self._unsent:
            n = os.write(self._to_child, self._unsent)
            self._unsent = self._unsent[n:]

    def _send(self, frame: bytes | bytearray, steps: int | None = None) -> None:
        """Write a frame (and count ``steps`` handed over) with Ctrl-C / SIGTERM held until
        it is all in the pipe; the interrupt is raised right after (:func:`_held_signals`)."""
        with _held_signals():
            self._write_unsent()
            self._unsent = memoryview(frame)
            if steps is not None:
                self._steps = steps
            try:
                self._write_unsent()
            except BrokenPipeError:
                self._unsent = memoryview(b"")
                raise self._died() from None

    def _died(self) -> LogError:
        code = self._proc.wait()
        return LogError(
            f"{self.path}: the log writer process ended (exit code {code}) at step "
            f"{self._steps}; the log holds the steps it wrote (bipform verify {self.path}; "
            f"bipform recover {self.path} --out FIXED.mcap)"
        )

    def _poll_error(self) -> None:
        """Raise the child's error if it sent one (without waiting)."""
        if self._error is None:
            ready, _, _ = select.select([self._from_child], [], [], 0)
            if not ready:
                return
            reply = self._reply()
            if reply[0] == b"FAIL":
                self._error = reply[2].decode("utf-8")
        if self._error is not None:
            raise LogError(self._error)

    def _reply(self) -> tuple[bytes, int, bytearray]:
        reply = _read_frame(self._replies)  # type: ignore[arg-type]
        if reply is None:
            raise self._died()
        return reply

    def _wait(self) -> Any:
        """The child's answer to a request: its state, or its error raised as LogError."""
        while True:
            kind, _, body = self._reply()
            if kind == b"OKAY":
                return pickle.loads(body)
            text = body.decode("utf-8")
            if self._error is None:  # a step's error the caller has not seen yet
                self._error = text
            raise LogError(text)

    # -- observer protocol ----------------------------------------------------------------
    @property
    def steps_logged(self) -> int:
        return self._steps

    @property
    def finished(self) -> bool:
        return self._finished

    def start(self, info: RunInfo) -> None:
        """Start the log in the child (the header, metadata, channels); its errors raise here."""
        if self._started:
            raise LogError(f"{self.path}: start() called twice")
        self._started = True
        self._state_law = info.law != "output"
        try:
            self._send(_frame(b"STRT", pickle.dumps(info, protocol=pickle.HIGHEST_PROTOCOL)))
            self.writing_path = Path(self._wait()["writing_path"])
        except BaseException:
            self._finished = True  # the master finishes only observers that started
            self._end()
            raise

    def step_complete(self, k: int, rec: StepRecord) -> None:
        """Hand step k to the child (a step already handed over is not sent again: the
        master repeats a step whose hand-over an interrupt cut short)."""
        self._flush_unsent()
        if k < self._steps:
            return
        self._poll_error()
        vectors = _signals(rec, self._state_law)
        lens = self._lens
        try:
            sizes = [*map(len, vectors)]
            if lens is None:
                self._layout(sizes)
            elif sizes != lens:
                raise ValueError("not the first step's sizes")
            np.concatenate(vectors, out=self._values, casting="no")
        except (TypeError, ValueError):  # not float64 1-d arrays of the first step's sizes
            body = pickle.dumps(rec, protocol=pickle.HIGHEST_PROTOCOL)
            self._send(_frame(b"RECD", body, k), steps=k + 1)
            return
        _HEADER.pack_into(self._frame, 0, b"STEP", len(self._frame) - _HEADER.size, k)
        self._send(self._frame, steps=k + 1)

    def _layout(self, sizes: list[int]) -> None:
        self._lens = sizes
        self._frame = bytearray(_HEADER.size + 8 * sum(sizes))
        self._values = np.frombuffer(self._frame, dtype=np.float64, offset=_HEADER.size)
        body = pickle.dumps(sizes)
        self._send(_frame(b"LAYO", body))

    def finish(self, result: RunResult) -> None:
        """Finish the log in the child and wait for it; its error raises here as LogError."""
        if self._finished:
            return
        self._finished = True
        try:
            self._flush_unsent()
            try:
                body = pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)
            except (pickle.PicklingError, TypeError, AttributeError):
                plain = RunResult(**{**vars(result), "stats": _plain(result.stats)})
                body = pickle.dumps(plain, protocol=pickle.HIGHEST_PROTOCOL)
            self._send(_frame(b"FINI", body))
            state = self._wait()
            self.final_path = Path(state["final_path"])
            self.bytes_written = int(state["bytes_written"])
        finally:
            self._end()

    def close(self) -> None:
        """End the child if :meth:`finish` was never called (the log is left unfinished)."""
        if not self._finished:
            self._finished = True
            self._end()

    def _end(self) -> None:
        try:
            os.close(self._to_child)  # end of file: the child exits
        except OSError:
            pass
        try:
            self._proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._replies.close()

    def __enter__(self) -> ProcessLogger:
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        if self._finished:
            return
        if not self._started:
            self.close()
            return
        if exc is None:
            res = RunResult("error", self._steps, error="logger closed before finish()")
        elif isinstance(exc, KeyboardInterrupt):
            res = RunResult("interrupted", self._steps, error="interrupted by the user")
        else:
            res = RunResult("error", self._steps, error=f"{type(exc).__name__}: {exc}")
        self.finish(res)


# ------------------------------------------------------------------------------------ child


class _Child:
    """The child's side: one McapLogger fed from the pipe."""

    def __init__(self, replies: BinaryIO) -> None:
        self.replies = replies
        self.logger: McapLogger | None = None
        self.state_law = True
        self.bounds: list[tuple[int, int]] = []
        self.failed = False  # a step failed: the rest of the steps are dropped

    def reply(self, kind: bytes, body: bytes, k: int = -1) -> None:
        self.replies.write(_frame(kind, body, k))
        self.replies.flush()

    def okay(self, **state: Any) -> None:
        self.reply(b"OKAY", pickle.dumps(state))

    def state(self) -> dict[str, Any]:
        lg = self.logger
        assert lg is not None
        return {
            "writing_path": str(lg.writing_path),
            "final_path": str(lg.final_path),
            "bytes_written": lg.bytes_written,
            "steps_logged": lg.steps_logged,
        }

    def record(self, k: int, body: bytearray) -> StepRecord:
        values = np.frombuffer(body, dtype=np.float64)
        vs = [values[a:b] for a, b in self.bounds]
        r, per = vs[0], vs[1:]
        s = 5 if self.state_law else 6
        cols = [per[j::s] for j in range(s)]
        return StepRecord(
            k=k,
            r=r,
            x=cols[0],
            y=cols[1],
            u=cols[2],
            eta=cols[3],
            xhat=None if self.state_law else cols[4],
            e=cols[-1],
        )

    def handle(self, kind: bytes, k: int, body: bytearray) -> bool:
        """One frame; False when the log is finished."""
        if kind == b"INIT":
            path, options = pickle.loads(body)
            self.logger = McapLogger(path, **options)
            return True
        lg = self.logger
        assert lg is not None
        if kind == b"STRT":
            info: RunInfo = pickle.loads(body)
            self.state_law = info.law != "output"
            try:
                lg.start(info)
            except LogError as exc:
                self.reply(b"FAIL", str(exc).encode("utf-8"))
                return False
            except Exception as exc:  # noqa: BLE001 - named to the parent
                text = f"{lg.path}: cannot start the log: {type(exc).__name__}: {exc}"
                self.reply(b"FAIL", text.encode("utf-8"))
                return False
            self.okay(**self.state())
        elif kind == b"LAYO":
            sizes: Sequence[int] = pickle.loads(body)
            ends = np.cumsum([0, *sizes]).tolist()
            self.bounds = list(zip(ends[:-1], ends[1:]))
        elif kind in (b"STEP", b"RECD"):
            if self.failed:
                return True
            rec = self.record(k, body) if kind == b"STEP" else pickle.loads(body)
            try:
                lg.step_complete(k, rec)
            except LogError as exc:
                self.failed = True
                self.reply(b"FAIL", str(exc).encode("utf-8"), k)
            except Exception as exc:  # noqa: BLE001 - named to the parent
                self.failed = True
                text = f"{lg.path}: cannot write step {k}: {type(exc).__name__}: {exc}"
                self.reply(b"FAIL", text.encode("utf-8"), k)
        elif kind == b"FINI":
            result: RunResult = pickle.loads(body)
            try:
                lg.finish(result)
            except LogError as exc:
                self.reply(b"FAIL", str(exc).encode("utf-8"))
                return False
            self.okay(**self.state())
            return False
        return True

    def orphaned(self) -> None:
        """The parent went away without finish(): keep the complete steps, leave the file
        unfinished (a truncated log; ``.partial`` with ``atomic``)."""
        if self.logger is not None:
            self.logger.abandon()


def child_main(argv: Sequence[str]) -> int:
    """``python -m bipform.orchestrator.log.logproc <read fd> <reply fd>``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent finishes the log
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    source = os.fdopen(int(argv[0]), "rb", buffering=_PIPE_SIZE)
    child = _Child(os.fdopen(int(argv[1]), "wb", buffering=0))  # type: ignore[arg-type]
    while True:
        frame = _read_frame(source)  # type: ignore[arg-type]
        if frame is None:
            child.orphaned()
            return 0
        try:
            if not child.handle(*frame):
                return 0
        except BrokenPipeError:  # the parent is gone
            child.orphaned()
            return 0


if __name__ == "__main__":
    raise SystemExit(child_main(sys.argv[1:]))
