"""A worker process that computes ahead for a run, on the machine's other core.

Two parts of a run can be computed away from the smoother's thread: a per-epoch model's
predictions (:mod:`gate.prefetch`) and the later part of the epoch stream
(:mod:`epochs.ahead`). Both use this: a fresh interpreter (``python -m MODULE JOB``), not a
multiprocessing child, because a child re-runs the caller's ``__main__`` script when it has no
``if __name__ == "__main__"`` guard, and a script's side effects must not happen twice. The
job goes in a pickle file (read after the worker's start-up, not through a pipe the parent
would block on); results come back on the worker's stdout as length-framed pickles
(:func:`send`). The parent reads them with a stall timeout (:data:`STALL_S`) and kills the
worker when done, on error, or when the parent object is collected.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import queue
import select
import subprocess
import sys
import tempfile
import threading
import weakref
from pathlib import Path
from typing import Any, Callable

__all__ = ["PREFETCH_ENV", "STALL_S", "SendBehind", "WorkerProcess", "WorkerGone", "helpers_allowed", "send",
           "worker_main"]

#: a worker that sends nothing for this long is taken as hung
STALL_S = 60.0

#: environment variable a pool's worker sets to "0" (plumbing.pool, plumbing.ray_pool): its job
#: shares the cores with the other workers' jobs, so no run starts a helper process on another
#: core (gate.prefetch, epochs.ahead)
PREFETCH_ENV = "FGO_GATE_PREFETCH"


def helpers_allowed() -> bool:
    """Whether a run may start a helper process on another core: more than one core, POSIX (the
    results are read with select() on a pipe), and not where ``FGO_GATE_PREFETCH=0``."""
    return os.environ.get(PREFETCH_ENV, "1") != "0" and (os.cpu_count() or 1) > 1 and os.name == "posix"


class WorkerGone(Exception):
    """The worker ended, failed, sent an error, or sent nothing for the stall timeout."""


def _framed(message: Any) -> bytes:
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    return len(data).to_bytes(8, "little") + data


def send(out, message: Any) -> None:
    """One message to ``out``: its pickle's length (8 bytes, little-endian), then the pickle."""
    out.write(_framed(message))
    out.flush()


class SendBehind:
    """Messages to ``out`` (as :func:`send` frames them) written by a thread, in order, so the
    worker goes on computing while the parent is not reading yet: a pipe holds 64 KB, and a
    worker whose parent reads its first message only later would wait on the write of it.
    :meth:`close` waits until all are written and raises what the writing raised
    (BrokenPipeError: the parent is done)."""

    def __init__(self, out):
        self._out = out
        self._queue: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._write, name="send-behind", daemon=True)
        self._thread.start()

    def send(self, message: Any) -> None:
        if self._error is not None:
            raise self._error
        self._queue.put(_framed(message))

    def _write(self) -> None:
        while (data := self._queue.get()) is not None:
            try:
                self._out.write(data)
                self._out.flush()
            except BaseException as err:  # noqa: BLE001 - handed to the computing thread
                self._error = err
                return

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join()
        if self._error is not None:
            raise self._error


def _read_exact(fd: int, n: int, timeout_s: float) -> bytes:
    """``n`` bytes from the pipe ``fd``; EOFError at its end or after ``timeout_s`` without data.
    (Unbuffered, so that select() on the pipe sees every byte not yet read.)"""
    parts, left = [], n
    while left:
        if not select.select([fd], [], [], timeout_s)[0]:
            raise EOFError(f"no data for {timeout_s:.0f} s")
        b = os.read(fd, min(left, 1 << 20))
        if not b:
            raise EOFError("the worker process ended")
        parts.append(b)
        left -= len(b)
    return b"".join(parts)


def worker_main(job_path: str, work: Callable[[Any, Any], None]) -> int:
    """The body of ``python -m MODULE JOB``: the job file is read and removed, ``work(job, out)``
    writes its messages to stdout (:func:`send`); an exception is sent as ``("error", text)``,
    then exit 1. A closed pipe (the parent is done) ends it quietly."""
    out = sys.stdout.buffer
    try:
        with open(job_path, "rb") as f:
            job = pickle.load(f)
        os.unlink(job_path)
        work(job, out)
        return 0
    except (BrokenPipeError, KeyboardInterrupt):
        return 0
    except Exception as err:  # reported to the parent, which then does the work itself
        with contextlib.suppress(OSError):
            send(out, ("error", f"{type(err).__name__}: {err}"))
        return 1


class WorkerProcess:
    """``python -m module JOB`` with ``job`` pickled to JOB, this checkout's code on its path.

    :meth:`receive` gives the worker's next message; :meth:`ready` whether one has begun to
    arrive. Raises OSError from the constructor when no process can be started.
    """

    def __init__(self, module: str, job: Any, *, prefix: str = "fgo-worker-"):
        self.proc: subprocess.Popen | None = None
        fd, self.job_path = tempfile.mkstemp(prefix=prefix, suffix=".pkl")
        try:
            with os.fdopen(fd, "wb") as f:
                pickle.dump(job, f, protocol=pickle.HIGHEST_PROTOCOL)
            env = dict(os.environ)
            root = str(Path(__file__).resolve().parents[1])  # this very checkout's code in the worker
            env["PYTHONPATH"] = os.pathsep.join([root, env["PYTHONPATH"]]) if env.get("PYTHONPATH") else root
            # -P: `python -m` would put the working directory first on the path, and a folder
            # holding another checkout would then run its code with this one's job
            self.proc = subprocess.Popen([sys.executable, "-P", "-m", module, self.job_path], stdin=subprocess.DEVNULL,
                                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, bufsize=0)
        except OSError:
            with contextlib.suppress(OSError):
                os.unlink(self.job_path)
            raise
        self._fd = self.proc.stdout.fileno()
        # a run that ends early (an error) must not leave the worker behind
        weakref.finalize(self, _stop_process, self.proc, self.job_path)

    def ready(self) -> bool:
        """Whether the worker has begun to send (a receive() would not wait for its start)."""
        return bool(select.select([self._fd], [], [], 0)[0])

    def receive(self, timeout_s: float = STALL_S) -> Any:
        """The next message; WorkerGone when the worker ended, stalled, or sent ``("error", text)``."""
        try:
            n = int.from_bytes(_read_exact(self._fd, 8, timeout_s), "little")
            message = pickle.loads(_read_exact(self._fd, n, timeout_s))
        except (EOFError, OSError, pickle.UnpicklingError) as err:
            raise WorkerGone(str(err) or "the worker process ended") from None
        if isinstance(message, tuple) and message and message[0] == "error":
            raise WorkerGone(message[1])
        return message

    def close(self) -> None:
        """Stop the worker (kill: it holds nothing to save, and a stopped one ignores SIGTERM)."""
        _stop_process(self.proc, self.job_path)


def _stop_process(proc: subprocess.Popen, job: str) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    if proc.stdout is not None:
        proc.stdout.close()
    with contextlib.suppress(OSError):
        os.unlink(job)  # if the worker never read it
