"""Running the jobs of :mod:`plumbing.pool` on a Ray cluster (``fgo-compare --ray ADDRESS``).

:class:`RayExecutor` is a :class:`plumbing.pool.Executor`: the same ordered ``map``, the same
failure rules (a job whose Ray worker dies is retried once, and with ``retry_errors`` a job
that raises is retried once; a job that fails twice gets a :class:`~plumbing.pool.JobFailure`)
and so the same results as :class:`~plumbing.pool.LocalExecutor`: every job is the same
module-level function on the same arguments, single-threaded, wherever it runs. Ray's own task
retries are switched off (``max_retries=0``) so that the retry is this module's, reported like
the local pool's.

Where the cluster comes from (``address``):

- ``"auto"``: the cluster this machine belongs to (``ray start --head`` ran here, or
  ``RAY_ADDRESS`` is set); none is an :class:`~plumbing.errors.InputError`;
- ``"HOST:PORT"`` or ``"ray://HOST:PORT"``: that cluster's head node;
- ``"local"``: a new single-machine cluster started in this process with ``num_cpus`` CPUs
  (stopped again by :meth:`RayExecutor.close`);
- when Ray is already initialised in this process (e.g. a test called ``ray.init()``), that
  connection is used whatever the address, and left open.

Each job asks for one CPU, so a cluster runs as many jobs at once as it has CPUs. Arguments
that are not plain values (a log, a gate spec, the smoother's settings) are put into Ray's
object store once per distinct object, so twelve gates on one log ship the log once.
The worker nodes must be able to import the toolkit (the same environment, e.g. the cluster
started from this venv); results come back to this process, which writes every output.
"""

from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path, PurePath
from typing import Any, Callable, Sequence

from plumbing.errors import InputError
from plumbing.pool import PREFETCH_ENV, JobFailure, OnDone, Progress, _give_up, _job_name, _Raised, _warn_retry, call_catching, limit_torch_threads

__all__ = ["RayExecutor", "ray_executor"]

logger = logging.getLogger(__name__)

_PLAIN = (str, bytes, int, float, bool, type(None), PurePath)

_LOST = "Ray worker died or its node was lost (a crash in native code, out of memory)"


def _ray_job(fn: Callable, catch: bool, *args: Any) -> Any:
    """Body of every Ray task: one thread for torch (as the local workers), then the job
    (``args`` arrive resolved: Ray fetches top-level object-store arguments itself)."""
    _limit_threads()
    return call_catching(fn, *args) if catch else fn(*args)


_THREADS_LIMITED = False


def _limit_threads() -> None:
    global _THREADS_LIMITED
    if _THREADS_LIMITED:
        return
    _THREADS_LIMITED = True
    limit_torch_threads(1)
    os.environ[PREFETCH_ENV] = "0"  # one job per core here too (plumbing.pool._worker_init)


#: Seconds to wait for a head node's port to accept a connection (ray.init itself would keep
#: retrying for minutes).
PROBE_TIMEOUT_S = 5.0


def _probe(address: str) -> None:
    """InputError unless the head node's port at ``address`` (``auto``: ``RAY_ADDRESS`` or the
    cluster started on this machine, when either is known) accepts a TCP connection."""
    import socket

    target = address
    if address == "auto":
        target = os.environ.get("RAY_ADDRESS", "")
        if not target:
            try:
                target = Path(tempfile.gettempdir(), "ray", "ray_current_cluster").read_text().strip()
            except OSError:
                return  # ray.init says that no cluster runs here
        if target in ("", "auto", "local"):
            return
    hostport = target.split("://", 1)[-1].rsplit("/", 1)[0]
    host, _sep, port = hostport.rpartition(":")
    try:
        port_n = int(port)
    except ValueError as err:
        raise InputError(f"--ray {address}: {port!r} is not a port number") from err
    try:
        with socket.create_connection((host or "127.0.0.1", port_n), timeout=PROBE_TIMEOUT_S):
            pass
    except OSError as err:
        raise InputError(f"--ray {address}: no Ray cluster reachable ({host}:{port_n}: "
                         f"{err.strerror or type(err).__name__})") from err


class RayExecutor:
    """Jobs as Ray tasks on the cluster at ``address`` (module docstring); a context manager.

    Parameters
    ----------
    address : ``"auto"``, ``"HOST:PORT"``, ``"ray://HOST:PORT"`` or ``"local"``.
    num_cpus : CPUs of a ``"local"`` cluster (default :data:`plumbing.pool.MAX_WORKERS`).

    Raises
    ------
    InputError
        when Ray is not installed or no cluster answers at ``address`` (one line).
    """

    def __init__(self, address: str, *, num_cpus: int | None = None):
        try:
            import ray
        except ImportError as err:
            raise InputError(f"--ray {address}: the ray package is not installed (pip install 'fgo-toolkit[ray]')") from err
        self._ray = ray
        self._own = False
        address = str(address).strip()
        if not address:
            raise InputError("--ray: empty address (use auto, local or HOST:PORT)")
        if not ray.is_initialized():
            from plumbing.pool import MAX_WORKERS

            kw: dict[str, Any] = dict(log_to_driver=False, include_dashboard=False, logging_level=logging.WARNING)
            try:
                if address == "local":
                    ray.init(num_cpus=int(num_cpus or MAX_WORKERS), **kw)
                else:
                    if ":" not in address and address != "auto":
                        raise InputError(f"--ray {address}: expected auto, local, HOST:PORT or ray://HOST:PORT")
                    _probe(address)
                    kw.pop("include_dashboard")
                    ray.init(address=address, **kw)
            except InputError:
                raise
            except Exception as err:  # ConnectionError, ValueError, RayError, grpc errors: one line
                text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
                raise InputError(f"--ray {address}: no Ray cluster reachable ({text})") from err
            self._own = True
        self._workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._task = ray.remote(_ray_job).options(num_cpus=1, max_retries=0)
        self._running: list = []

    @property
    def workers(self) -> int:
        """CPUs of the cluster (jobs that run at once)."""
        return self._workers

    def map(self, fn: Callable, items: Sequence[tuple], *, on_done: OnDone | None = None,
            progress: Progress | None = None, retry_errors: bool = False,
            labels: Sequence[str] | None = None) -> list:
        """``[fn(*item) for item in items]`` as Ray tasks, results in input order (module
        docstring of :mod:`plumbing.pool` for failures)."""
        ray = self._ray
        from ray.exceptions import RayTaskError

        items = list(items)
        total = len(items)
        stored: dict[int, Any] = {}

        def ship(a: Any) -> Any:
            if isinstance(a, _PLAIN):
                return a
            ref = stored.get(id(a))
            if ref is None:
                ref = stored[id(a)] = ray.put(a)
            return ref

        def submit(i: int) -> Any:
            return self._task.remote(fn, retry_errors, *(ship(a) for a in items[i]))

        refs = {submit(i): i for i in range(total)}
        self._running = list(refs)
        results: list = [None] * total
        tries = [0] * total
        done = 0
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                i = refs.pop(ref)
                try:
                    r = ray.get(ref)
                except RayTaskError as err:  # the job raised, retry_errors off: the caller sees its error
                    self.close(cancel=True)
                    cause = getattr(err, "cause", None)
                    raise (cause if isinstance(cause, BaseException) else err) from None
                except ray.exceptions.RayError as err:  # worker or node lost
                    r = _Raised(f"{_LOST}: {type(err).__name__}")
                    if tries[i] == 0:
                        tries[i] += 1
                        logger.warning("%s: %s; running it once more", _job_name(labels, fn, i), r.reason)
                        refs[submit(i)] = i
                        continue
                    r = JobFailure(r.reason)
                    logger.error("%s: %s", _job_name(labels, fn, i), r.reason)
                if isinstance(r, _Raised):
                    if tries[i] == 0:
                        tries[i] += 1
                        _warn_retry(_job_name(labels, fn, i), r.reason)
                        refs[submit(i)] = i
                        continue
                    r = _give_up(_job_name(labels, fn, i), r.reason)
                results[i] = r
                done += 1
                if on_done is not None:
                    on_done(i, r)
                if progress is not None:
                    progress(done, total)
            self._running = list(refs)
        return results

    def close(self, *, cancel: bool = False) -> None:
        """Cancel running tasks (``cancel``) and disconnect from a cluster this executor started
        or joined (a connection made before it is left open)."""
        if cancel:
            for ref in self._running:
                try:
                    self._ray.cancel(ref, force=True)
                except Exception:  # noqa: BLE001 - already finished or gone
                    pass
        self._running = []
        if self._own and self._ray.is_initialized():
            self._ray.shutdown()
            self._own = False

    def __enter__(self) -> "RayExecutor":
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(cancel=exc_type is not None)


def ray_executor(address: str, *, num_cpus: int | None = None) -> RayExecutor:
    """A :class:`RayExecutor` (``with ray_executor("auto") as ex: ...``)."""
    return RayExecutor(address, num_cpus=num_cpus)
