"""Running independent jobs on worker processes: a small executor API.

An :class:`Executor` maps a module-level function over a list of argument tuples and returns
the results in input order::

    with local_executor(2) as ex:
        results = ex.map(fn, [(a1, b1), (a2, b2)], progress=lambda done, total: ...)

:class:`LocalExecutor` is the implementation here: up to :data:`MAX_WORKERS` spawned worker
processes on this machine, or this process itself with one worker. Another implementation
(e.g. a Ray cluster, issue 11) only has to provide :class:`Executor`'s three members; the
callers (``fgo-compare``, ``fgo-report``) take any executor.

Failures. By default an exception raised by the function propagates to the caller (a bug or
bad input fails the same way on a second try). With ``retry_errors=True`` (the many-log runs of
``fgo-compare`` and ``fgo-eval``) a job that raises is reported (a warning naming the job and the
error) and run once more while the other jobs go on; when it raises again its result is a
:class:`JobFailure` carrying the error's text. A job whose worker is lost (the process died: a
crash in native code, out of memory) is reported and retried once, alone in a fresh process,
while the other jobs go on; a job that loses that worker too gets a :class:`JobFailure` as its
result.

The Ray implementation is :class:`plumbing.ray_pool.RayExecutor` (same protocol, same
results, same failure rules), for a cluster given by its address.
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
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

from plumbing.worker import PREFETCH_ENV  # "0" in this module's workers

__all__ = ["limit_torch_threads", "PREFETCH_ENV", "MAX_WORKERS", "JobFailure", "Executor", "LocalExecutor", "local_executor", "n_workers", "parallel_map",
           "call_catching", "JobProgress"]

logger = logging.getLogger(__name__)

#: Most worker processes (the target machine has two cores; more only adds contention).
MAX_WORKERS = 2

#: Jobs of one :meth:`LocalExecutor.map` queued or running per worker (the pool's own queue
#: holds one job beyond the running ones: two keep a worker from waiting for this process)
IN_FLIGHT = 2

#: ``on_done(i, result)``: job ``i`` (its index in the input) finished with ``result``.
OnDone = Callable[[int, Any], None]
#: ``progress(done, total)``: ``done`` of ``total`` jobs have finished.
Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class JobFailure:
    """Stands in for the result of a job that failed twice: its worker was lost twice (e.g. a
    segmentation fault in a native library: once among the other jobs, once alone), or, with
    ``retry_errors``, it raised twice (``reason``: ``"ExceptionType: message"`` of the second
    error)."""

    reason: str


@dataclass(frozen=True)
class _Raised:
    """What :func:`call_catching` returns for a job that raised: the error as text (always
    picklable, whatever the exception holds)."""

    reason: str


def call_catching(fn: Callable, *args: Any) -> Any:
    """``fn(*args)``, or a :class:`_Raised` with ``"Type: message"`` when it raises an
    ``Exception`` (not ``Interrupted``/``KeyboardInterrupt``: those stop the run). Module level,
    so worker processes and Ray tasks can run it."""
    try:
        return fn(*args)
    except Exception as err:  # noqa: BLE001 - the job's failure is its result; the caller retries it once
        text = str(err).strip().splitlines()[0] if str(err).strip() else ""
        return _Raised(f"{type(err).__name__}: {text}" if text else type(err).__name__)


def _job_name(labels: Sequence[str] | None, fn: Callable, i: int) -> str:
    return labels[i] if labels is not None else f"job {i} of {getattr(fn, '__name__', '?')}"


_LOST = ("worker process died (a crash in native code, e.g. GTSAM, or out of memory); "
         "run this job alone with --jobs 1 to see it")


class Executor(Protocol):
    """What the callers of a pool need: the number of workers and an ordered map."""

    @property
    def workers(self) -> int: ...

    def map(self, fn: Callable, items: Sequence[tuple], *, on_done: OnDone | None = None,
            progress: Progress | None = None, retry_errors: bool = False,
            labels: Sequence[str] | None = None) -> list:
        """``[fn(*item) for item in items]`` (a :class:`JobFailure` for a job that failed twice,
        see the module docstring), in input order; ``labels``: the jobs' names in messages."""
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
            progress: Progress | None = None, retry_errors: bool = False,
            labels: Sequence[str] | None = None) -> list:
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

        call, head = (call_catching, (fn,)) if retry_errors else (fn, ())
        if self._workers <= 1:
            out = []
            for i, it in enumerate(items):
                r = call(*head, *it)
                if isinstance(r, _Raised):
                    _warn_retry(_job_name(labels, fn, i), r.reason)
                    r = call(*head, *it)
                    if isinstance(r, _Raised):
                        r = _give_up(_job_name(labels, fn, i), r.reason)
                out.append(r)
                finished(i, r)
            return out
        pending = object()
        results: list = [pending] * total
        try:
            pool = self._process_pool()
            # Submitted a few at a time (IN_FLIGHT per worker), not all at once: the pool runs
            # jobs in the order they are given, so work an ``on_done`` hands on (a log's outputs
            # once its last gate has run, :meth:`submit`) runs next, not after every queued job.
            queue = iter(enumerate(items))
            futures: dict[Future, int] = {}

            def top_up() -> None:
                while len(futures) < IN_FLIGHT * self._workers:
                    nxt = next(queue, None)
                    if nxt is None:
                        return
                    futures[_submit(pool, call, *head, *nxt[1])] = nxt[0]

            top_up()
            retried: set[int] = set()
            while futures:
                ready, _ = wait(list(futures), return_when=FIRST_COMPLETED)
                for fut in ready:
                    i = futures.pop(fut)
                    r = fut.result()
                    if isinstance(r, _Raised):
                        if i not in retried:
                            retried.add(i)
                            _warn_retry(_job_name(labels, fn, i), r.reason)
                            futures[_submit(pool, call, *head, *items[i])] = i
                            continue
                        r = _give_up(_job_name(labels, fn, i), r.reason)
                    results[i] = r
                    finished(i, r)
                top_up()
        except BrokenProcessPool:
            self._drop_pool()
            missing = [i for i, r in enumerate(results) if r is pending]
            logger.warning("a worker process died; running %d unfinished job(s) again, one process each", len(missing))
            for i in missing:
                results[i] = _run_alone(call, (*head, *items[i]))
                if isinstance(results[i], _Raised):
                    results[i] = _give_up(_job_name(labels, fn, i), results[i].reason)
                elif isinstance(results[i], JobFailure):
                    logger.error("%s: %s", _job_name(labels, fn, i), results[i].reason)
                finished(i, results[i])
        return results

    def prestart(self, modules: Sequence[str] = ()) -> None:
        """Start the worker processes now and let each import ``modules`` (e.g. GTSAM, the
        learned gates) while this process still prepares the jobs; returns at once. Nothing
        with one worker."""
        if self._workers <= 1:
            return
        pool = self._process_pool()
        for _ in range(self._workers):
            _submit(pool, _import_modules, tuple(modules))

    def submit(self, fn: Callable, *args: Any) -> Future:
        """``fn(*args)`` on a worker, now, beside this process's own work (one worker: here, at
        once); the future's ``result()`` returns or raises what ``fn`` did. For work ahead of a
        :meth:`map` (e.g. checking the gates while this process reads the logs), or handed on
        by its ``on_done`` (it then runs after the few jobs already queued)."""
        if self._workers <= 1:
            fut: Future = Future()
            try:
                fut.set_result(fn(*args))
            except Exception as err:  # noqa: BLE001 - handed to the caller by result()
                fut.set_exception(err)
            return fut
        return _submit(self._process_pool(), fn, *args)

    def close(self, *, cancel: bool = False) -> None:
        """Release the workers. They are idle here (:meth:`map` returns when its last job is
        done, a :meth:`prestart` only imports), so they are stopped, with or without
        ``cancel``: an orderly exit would run every library's exit handlers first (~0.7 s of
        each worker at the end of a run, measured with GTSAM, Rerun and xgboost loaded)."""
        if self._pool is None:
            return
        _terminate(self._pool)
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
                 progress: Progress | None = None, retry_errors: bool = False,
                 labels: Sequence[str] | None = None) -> list:
    """``executor.map(fn, items, ...)``; without an ``executor``, a :class:`LocalExecutor` of up
    to ``jobs`` workers (no more than there are items) for this call only."""
    opts: dict[str, Any] = dict(on_done=on_done, progress=progress)
    if retry_errors or labels is not None:  # executors written before these options need not know them
        opts.update(retry_errors=retry_errors, labels=labels)
    if executor is not None:
        return executor.map(fn, items, **opts)
    items = list(items)
    with LocalExecutor(n_workers(jobs, len(items))) as own:
        return own.map(fn, items, **opts)


class JobProgress:
    """Jobs done / total on stderr while a pool runs: a bar (tqdm) on a terminal, else one
    plain line per finished job (``PROG: [done/total] TEXT``); nothing at all when disabled
    (``--no-progress``). Call :meth:`done` once per finished job; :meth:`close` at the end."""

    def __init__(self, prog: str, total: int, *, enabled: bool = True, desc: str = "jobs", stream: Any = None):
        self.prog, self.total, self.enabled = prog, int(total), bool(enabled)
        self.stream = stream if stream is not None else sys.stderr
        self.n = 0
        self._bar = None
        isatty = getattr(self.stream, "isatty", None)
        if self.enabled and callable(isatty) and isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc=f"{prog}: {desc}", unit="job", file=self.stream, leave=False,
                             dynamic_ncols=True)

    def done(self, text: str = "") -> None:
        """One more job finished; ``text`` says how (printed as a line, above the bar on a terminal)."""
        self.n += 1
        if not self.enabled:
            return
        line = f"{self.prog}: [{self.n}/{self.total}] {text}".rstrip()
        if self._bar is not None:
            self._bar.write(line, file=self.stream)
            self._bar.update(1)
        else:
            print(line, file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> "JobProgress":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _warn_retry(name: str, reason: str) -> None:
    logger.warning("%s failed (%s); running it once more", name, reason)


def _give_up(name: str, reason: str) -> JobFailure:
    logger.error("%s failed again (%s); the other jobs go on", name, reason)
    return JobFailure(reason)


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
    limit_torch_threads(n_threads)
    os.environ[PREFETCH_ENV] = "0"
    logging.basicConfig(level=logging.WARNING, format="%(processName)s: %(levelname)s: %(message)s")


def limit_torch_threads(n: int) -> None:
    """Limit torch's intra-op thread pool to ``n`` in this worker process without importing
    torch (2.3 s of every worker's start; most jobs never use it).

    Each worker runs one single-threaded job at a time: torch's own pool would only contend
    with the other worker for the same two cores. When torch is loaded already, its pool is
    set now; otherwise through ``OMP_NUM_THREADS``/``MKL_NUM_THREADS``, which torch reads
    when it loads (the same limit ``torch.set_num_threads`` sets). OpenBLAS (numpy, scipy)
    reads ``OPENBLAS_NUM_THREADS`` before ``OMP_NUM_THREADS``: it is pinned to what OpenBLAS
    would have used without this, so numpy's threads, and its results, do not change.
    """
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(n)
        return
    env = os.environ
    if "OPENBLAS_NUM_THREADS" not in env:
        env["OPENBLAS_NUM_THREADS"] = env.get("GOTO_NUM_THREADS") or env.get("OMP_NUM_THREADS") or str(os.cpu_count() or 1)
    env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(int(n))


def _import_modules(modules: tuple[str, ...]) -> None:
    import importlib

    for m in modules:
        importlib.import_module(m)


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
