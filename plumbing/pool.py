"""Running independent jobs on worker processes: a small executor API.

An :class:`Executor` maps a module-level function over a list of argument tuples and returns
the results in input order::

    with local_executor(2) as ex:
        results = ex.map(fn, [(a1, b1), (a2, b2)], progress=lambda done, total: ...)

:class:`LocalExecutor` is the implementation here: up to :data:`MAX_WORKERS` spawned worker
processes on this machine, or this process itself with one worker. Another implementation
(e.g. a Ray cluster, issue 11) only has to provide :class:`Executor`'s three members; the
callers (``fgo-compare``, ``fgo-report``) take any executor.

Failures. An exception raised by the function propagates to the caller (a bug or bad input
fails the same way on a second try). A job whose worker is lost (the process died: a crash in
native code, out of memory) is reported and retried once, alone in a fresh process, while the
other jobs go on; a job that loses that worker too gets a :class:`JobFailure` as its result.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

__all__ = ["MAX_WORKERS", "JobFailure", "Executor", "LocalExecutor", "local_executor", "n_workers", "parallel_map"]

logger = logging.getLogger(__name__)

#: Most worker processes (the target machine has two cores; more only adds contention).
MAX_WORKERS = 2

#: ``on_done(i, result)``: job ``i`` (its index in the input) finished with ``result``.
OnDone = Callable[[int, Any], None]
#: ``progress(done, total)``: ``done`` of ``total`` jobs have finished.
Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class JobFailure:
    """Stands in for the result of a job whose worker was lost twice (e.g. a segmentation
    fault in a native library): once among the other jobs, once alone."""

    reason: str


_LOST = ("worker process died (a crash in native code, e.g. GTSAM, or out of memory); "
         "run this job alone with --jobs 1 to see it")


class Executor(Protocol):
    """What the callers of a pool need: the number of workers and an ordered map."""

    @property
    def workers(self) -> int: ...

    def map(self, fn: Callable, items: Sequence[tuple], *, on_done: OnDone | None = None,
            progress: Progress | None = None) -> list:
        """``[fn(*item) for item in items]`` (a :class:`JobFailure` for a lost job), in input order."""
        ...

    def close(self, *, cancel: bool = False) -> None:
        """Release the workers; ``cancel``: stop them now (running jobs are lost)."""
        ...


def n_workers(jobs: int, n_items: int | None = None) -> int:
    """Workers for ``jobs`` requested: at least 1, at most the cores, :data:`MAX_WORKERS` and ``n_items``."""
    n = min(max(int(jobs), 1), os.cpu_count() or 1, MAX_WORKERS)
    return n if n_items is None else min(n, max(n_items, 1))


class LocalExecutor:
    """Up to ``jobs`` (≤ :data:`MAX_WORKERS`) spawned worker processes on this machine, shared
    by several :meth:`map` calls; with one worker the jobs run in this process. A context
    manager (leaving it on an exception stops the workers at once).

    Spawned, not forked: a fork of a process that already runs GTSAM or torch threads can
    deadlock. Each worker limits torch to one thread (two workers on two cores) and dies with
    the process that started it. When a worker dies, the process pool is replaced.
    """

    def __init__(self, jobs: int = MAX_WORKERS):
        self._workers = n_workers(jobs)
        self._pool: ProcessPoolExecutor | None = None

    @property
    def workers(self) -> int:
        return self._workers

    def map(self, fn: Callable, items: Sequence[tuple], *, on_done: OnDone | None = None,
            progress: Progress | None = None) -> list:
        """``[fn(*item) for item in items]``, results in input order (see the module docstring
        for failures). ``fn`` must be a module-level function and the items must pickle."""
        items = list(items)
        total = len(items)
        done = 0

        def finished(i: int, r: Any) -> None:
            nonlocal done
            done += 1
            if on_done is not None:
                on_done(i, r)
            if progress is not None:
                progress(done, total)

        if self._workers <= 1:
            out = []
            for i, it in enumerate(items):
                out.append(fn(*it))
                finished(i, out[-1])
            return out
        pending = object()
        results: list = [pending] * total
        try:
            pool = self._process_pool()
            futures = {_submit(pool, fn, *it): i for i, it in enumerate(items)}
            for fut in as_completed(futures):
                i = futures[fut]
                results[i] = fut.result()
                finished(i, results[i])
        except BrokenProcessPool:
            self._drop_pool()
            missing = [i for i, r in enumerate(results) if r is pending]
            logger.warning("a worker process died; running %d unfinished job(s) again, one process each", len(missing))
            for i in missing:
                results[i] = _run_alone(fn, items[i])
                if isinstance(results[i], JobFailure):
                    logger.error("job %d of %s: %s", i, getattr(fn, "__name__", "?"), results[i].reason)
                finished(i, results[i])
        return results

    def close(self, *, cancel: bool = False) -> None:
        if self._pool is None:
            return
        if cancel:
            _terminate(self._pool)
        else:
            self._pool.shutdown(wait=True, cancel_futures=True)
        self._pool = None

    def __enter__(self) -> "LocalExecutor":
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        # e.g. Interrupted (SIGTERM/SIGINT): do not wait minutes for the running jobs
        self.close(cancel=exc_type is not None)

    def _process_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = _spawn_pool(self._workers)
        return self._pool

    def _drop_pool(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


def local_executor(jobs: int = MAX_WORKERS) -> LocalExecutor:
    """A :class:`LocalExecutor` (use as ``with local_executor(2) as ex: ...``)."""
    return LocalExecutor(jobs)


def parallel_map(fn: Callable, items: Sequence[tuple], *, jobs: int = MAX_WORKERS,
                 executor: Executor | None = None, on_done: OnDone | None = None,
                 progress: Progress | None = None) -> list:
    """``executor.map(fn, items, ...)``; without an ``executor``, a :class:`LocalExecutor` of up
    to ``jobs`` workers (no more than there are items) for this call only."""
    if executor is not None:
        return executor.map(fn, items, on_done=on_done, progress=progress)
    items = list(items)
    with LocalExecutor(n_workers(jobs, len(items))) as own:
        return own.map(fn, items, on_done=on_done, progress=progress)


# --------------------------------------------------------------------------- worker processes

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent(parent_pid: int) -> None:
    """Make this worker stop when the process that started it dies, even by SIGKILL.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` (via ctypes; the kernel sends the signal when
    the parent exits). The parent may already have died before this ran, so the parent pid
    is checked afterwards. Elsewhere a daemon thread polls ``os.getppid()`` once a second.
    """
    # The parent handles Ctrl-C (the terminal sends SIGINT to the whole process group) and
    # stops the workers itself; a worker printing its own KeyboardInterrupt traceback would
    # only add noise.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    armed = False
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent_pid:
        os._exit(1)
    if not armed:
        def watch() -> None:
            while os.getppid() == parent_pid:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _worker_init(n_threads: int, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        _die_with_parent(parent_pid)
    # Each worker runs one single-threaded job at a time: torch's own pool would only
    # contend with the other worker for the same two cores.
    try:
        import torch

        torch.set_num_threads(n_threads)
    except ImportError:  # jobs without a learned model do not need torch
        pass
    logging.basicConfig(level=logging.WARNING, format="%(processName)s: %(levelname)s: %(message)s")


def _spawn_pool(n: int) -> ProcessPoolExecutor:
    ctx = multiprocessing.get_context("spawn")
    return ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_worker_init, initargs=(1, os.getpid()))


def _terminate(pool: ProcessPoolExecutor) -> None:
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(timeout=2.0)
            if p.is_alive():
                p.kill()


def _submit(pool: ProcessPoolExecutor, fn: Callable, *args: Any) -> Future:
    """``pool.submit`` with SIGINT blocked while workers may be started: the mask is inherited,
    so a Ctrl-C during a worker's start-up cannot print a traceback there (the worker then
    ignores SIGINT and unblocks it; the parent's own SIGINT arrives right after)."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        return pool.submit(fn, *args)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _run_alone(fn: Callable, item: tuple) -> Any:
    """The retry of a job whose worker was lost: alone in a fresh process."""
    pool = _spawn_pool(1)
    try:
        return _submit(pool, fn, *item).result()
    except BrokenProcessPool:
        return JobFailure(_LOST)
    except BaseException:
        _terminate(pool)
        raise
    finally:
        pool.shutdown(wait=True)
