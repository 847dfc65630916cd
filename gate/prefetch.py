"""A per-epoch model's predictions of a run's feature epochs, made ahead in a worker process.

A model that must be called one epoch at a time (``attn_lstm``: its attention looks across
the epoch's satellites, so epochs cannot share a call) spends ~0.5 ms per 10 Hz epoch in ONNX
Runtime, on the same core as the smoother. The sequences of the epochs with a fix come from
the epoch stream, not from the smoother (:class:`gate.features.StreamFeatures`), so a second
process can build them and call the model epoch by epoch, in order, with the same inputs the
gate would give it, while the run smooths: the same numbers (one thread each, the same
model file), on the other core.

A thread would not do: the model call releases the GIL, but the smoother's thread holds it
between its short GTSAM calls, and the switch interval (5 ms) then throttles the model thread
to a third of its speed (measured; the run got slower).

The worker is a fresh interpreter (``python -m gate.prefetch JOB``; the job file holds the
model's name or path and the stream's feature columns) that writes its results to its stdout
in blocks of ``block_epochs``; it runs at most a block or two ahead of what the run has read
(the pipe's buffer holds it back), so memory does not grow with the drive. Until its first
block arrives (process start and model load, ~1 s), and if it fails or stalls,
:meth:`EpochPrefetch.get` returns None and the gate computes the epoch itself, as without it.
Turned off by ``FGO_GATE_PREFETCH=0`` (``fgo-compare``'s workers: there the other core runs
another job).
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import select
import subprocess
import sys
import tempfile
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from plumbing.pool import PREFETCH_ENV  # "0" in fgo-compare's workers

__all__ = ["PREFETCH_ENV", "MIN_EPOCHS", "EpochPrefetch", "prefetch_enabled"]

logger = logging.getLogger(__name__)

#: fewer feature epochs than this are predicted in the run itself: the worker's start (a
#: Python process, ONNX Runtime, the model: ~1 s of CPU) costs more than 0.5 ms an epoch saves
MIN_EPOCHS = 3000


def prefetch_enabled(n_feature_epochs: int) -> bool:
    """Whether a run of ``n_feature_epochs`` should have its predictions made ahead: not when
    ``FGO_GATE_PREFETCH=0``, on a single core, for fewer than :data:`MIN_EPOCHS`, or off POSIX."""
    return (os.environ.get(PREFETCH_ENV, "1") != "0" and (os.cpu_count() or 1) > 1
            and n_feature_epochs >= MIN_EPOCHS and os.name == "posix")  # select() on a pipe


@dataclass(frozen=True)
class _Table:
    cn0_dbhz: NDArray[np.float64]


@dataclass(frozen=True)
class _FeatureColumns:
    """The columns of an :class:`epochs.stream.EpochStream` that its feature sequences are
    made of (:class:`gate.features.StreamFeatures`, :func:`gate.features.stream_sequences`):
    ~12 MB for 600 s at 10 Hz where the whole stream pickles to 75 MB."""

    n_epochs: int
    epoch: NDArray[np.int64]
    feature_row: NDArray[np.bool_]
    epoch_t_gps_s: NDArray[np.float64]
    start: NDArray[np.int64]
    row: NDArray[np.int64]
    sat_id: NDArray[np.str_]
    t_gps_s: NDArray[np.float64]
    el_rad: NDArray[np.float64]
    az_rad: NDArray[np.float64]
    ls_residual_m: NDArray[np.float64]
    table: _Table

    @classmethod
    def of(cls, stream) -> "_FeatureColumns":
        return cls(int(stream.n_epochs), stream.epoch, stream.feature_row, stream.epoch_t_gps_s, stream.start,
                   stream.row, stream.sat_id, stream.t_gps_s, stream.el_rad, stream.az_rad, stream.ls_residual_m,
                   _Table(stream.table.cn0_dbhz))


#: a worker that sends nothing for this long is taken as hung: the run predicts by itself
STALL_S = 60.0


def _send(out, message) -> None:
    """One message: its pickle's length (8 bytes, little-endian), then the pickle."""
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    out.write(len(data).to_bytes(8, "little") + data)
    out.flush()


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


def _worker(model_ref: str, columns: _FeatureColumns, block_epochs: int, out) -> None:
    """The worker: each feature epoch's (p, err) in order, pickled to ``out`` a block at a time."""
    from gate.features import StreamFeatures
    from gate.learned import load_model

    model = load_model(model_ref, inference_only=True)
    sf = StreamFeatures(columns, model.features)
    epochs = sf.feature_epochs.tolist()
    for b in range(0, len(epochs), block_epochs):
        block = epochs[b:b + block_epochs]
        ps, errs = [], []
        for i in block:
            p, err = model.predict_epoch(sf.sequences_at(i))
            ps.append(np.asarray(p))
            errs.append(None if err is None else np.asarray(err))
        _send(out, ("block", block, ps, errs))
    _send(out, ("end", None, None, None))


def _worker_main(job_path: str) -> int:
    """``python -m gate.prefetch JOB``: the job file (model, columns, block size) is read and
    removed, results go to stdout; an error is sent as one message, then exit 1."""
    out = sys.stdout.buffer
    try:
        with open(job_path, "rb") as f:
            model_ref, columns, block_epochs = pickle.load(f)
        os.unlink(job_path)
        _worker(model_ref, columns, block_epochs, out)
        return 0
    except (BrokenPipeError, KeyboardInterrupt):
        return 0  # the run ended or was stopped
    except Exception as err:  # reported to the run, which then predicts by itself
        try:
            _send(out, ("error", f"{type(err).__name__}: {err}", None, None))
        except OSError:
            pass
        return 1


class EpochPrefetch:
    """Predictions of ``model_ref`` (a model name or file, :func:`gate.learned.load_model`) for
    the feature epochs of ``stream``, made by a worker process (module docstring).

    :meth:`get` gives an epoch's ``(p, err or None)`` as ``predict_epoch`` of the model returns
    it, or None when the worker has none for it yet (starting, failed, or not a feature epoch):
    the caller then predicts the epoch itself. ``features``: the gate's
    :class:`gate.features.StreamFeatures` of ``stream`` (which epochs are its feature epochs).

    The worker is a fresh interpreter (``python -m gate.prefetch``), not a multiprocessing child:
    those re-run the caller's ``__main__`` script when it has no ``if __name__ == "__main__"``
    guard, and a script's side effects must not happen twice.
    """

    def __init__(self, stream, model_ref: str, features, *, block_epochs: int = 128):
        self._feature_index = features.feature_index
        self._last = int(features.feature_epochs[-1]) if features.feature_epochs.size else -1
        self._results: dict[int, tuple[NDArray, NDArray | None]] = {}
        self._started = False  # the first block arrived: from now on get() waits for the worker
        #: epochs whose prediction came from the worker
        self.served = 0
        self._done = False
        self._proc = None
        fd, job = tempfile.mkstemp(prefix="fgo-prefetch-", suffix=".pkl")
        try:
            with os.fdopen(fd, "wb") as f:  # a file, not the pipe: the worker reads it after its start-up
                pickle.dump((str(model_ref), _FeatureColumns.of(stream), int(block_epochs)), f,
                            protocol=pickle.HIGHEST_PROTOCOL)
            env = dict(os.environ)
            root = str(Path(__file__).resolve().parents[1])  # this very checkout's code in the worker
            env["PYTHONPATH"] = os.pathsep.join([root, env["PYTHONPATH"]]) if env.get("PYTHONPATH") else root
            self._proc = subprocess.Popen([sys.executable, "-m", "gate.prefetch", job], stdin=subprocess.DEVNULL,
                                          stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, bufsize=0)
        except OSError as err:
            logger.info("gate prefetch: no worker process (%s); predicting in the run", err)
            self._done = True
            with contextlib.suppress(OSError):
                os.unlink(job)
            return
        self._job = job
        self._fd = self._proc.stdout.fileno()
        # a run that ends early (an error) must not leave the worker behind
        weakref.finalize(self, _stop_process, self._proc, job)

    def get(self, epoch) -> tuple[NDArray, NDArray | None] | None:
        i = self._feature_index(epoch)
        if i is None or self._done:
            return None
        for k in [k for k in self._results if k < i]:
            del self._results[k]  # epochs the run went past without asking (not as the stream holds them)
        while i not in self._results and not self._done:
            if not self._started and not select.select([self._fd], [], [], 0)[0]:
                return None  # still starting: the run predicts this epoch itself
            self._receive()
        made = self._results.pop(i, None)
        self.served += made is not None
        if i == self._last:
            self.close()  # the stream's last feature epoch: the worker is done
        return made

    def _receive(self) -> None:
        try:
            n = int.from_bytes(_read_exact(self._fd, 8, STALL_S), "little")
            kind, block, ps, errs = pickle.loads(_read_exact(self._fd, n, STALL_S))
        except (EOFError, OSError, pickle.UnpicklingError) as err:
            kind, block = "error", str(err) or "the worker process ended"
        if kind == "block":
            self._started = True
            self._results.update(zip(block, zip(ps, errs)))
        else:
            if kind == "error":
                logger.warning("gate prefetch stopped (%s); the run predicts the remaining epochs itself", block)
            self.close()

    def close(self) -> None:
        """Stop the worker (it ends by itself after the stream's last feature epoch)."""
        self._done = True
        self._results.clear()
        if self._proc is not None:
            _stop_process(self._proc, self._job)


def _stop_process(proc: subprocess.Popen, job: str) -> None:
    if proc.poll() is None:
        proc.kill()  # it holds nothing to save (and a stopped or hung one ignores SIGTERM)
        proc.wait()
    if proc.stdout is not None:
        proc.stdout.close()
    with contextlib.suppress(OSError):
        os.unlink(job)  # if the worker never read it


if __name__ == "__main__":
    sys.exit(_worker_main(sys.argv[1]))
