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

import logging
import sys
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from plumbing.worker import PREFETCH_ENV, STALL_S, WorkerGone, WorkerProcess, helpers_allowed, send, worker_main

__all__ = ["PREFETCH_ENV", "MIN_EPOCHS", "EpochPrefetch", "prefetch_enabled"]

logger = logging.getLogger(__name__)

#: fewer feature epochs than this are predicted in the run itself: the worker's start (a
#: Python process, ONNX Runtime, the model: ~1 s of CPU) costs more than 0.5 ms an epoch saves
MIN_EPOCHS = 3000


def prefetch_enabled(n_feature_epochs: int) -> bool:
    """Whether a run of ``n_feature_epochs`` should have its predictions made ahead: not when
    ``FGO_GATE_PREFETCH=0``, on a single core, for fewer than :data:`MIN_EPOCHS`, or off POSIX."""
    return helpers_allowed() and n_feature_epochs >= MIN_EPOCHS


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


def _worker(job: tuple[str, _FeatureColumns, int], out) -> None:
    """The worker: each feature epoch's (p, err) in order, pickled to ``out`` a block at a time."""
    from gate.features import StreamFeatures
    from gate.learned import load_model

    model_ref, columns, block_epochs = job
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
        send(out, ("block", block, ps, errs))
    send(out, ("end", None, None, None))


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
        self._worker: WorkerProcess | None = None
        try:
            self._worker = WorkerProcess("gate.prefetch", (str(model_ref), _FeatureColumns.of(stream), int(block_epochs)),
                                         prefix="fgo-prefetch-")
        except OSError as err:
            logger.info("gate prefetch: no worker process (%s); predicting in the run", err)
            self._done = True

    def get(self, epoch) -> tuple[NDArray, NDArray | None] | None:
        i = self._feature_index(epoch)
        if i is None or self._done:
            return None
        for k in [k for k in self._results if k < i]:
            del self._results[k]  # epochs the run went past without asking (not as the stream holds them)
        while i not in self._results and not self._done:
            if not self._started and not self._worker.ready():
                return None  # still starting: the run predicts this epoch itself
            self._receive()
        made = self._results.pop(i, None)
        self.served += made is not None
        if i == self._last:
            self.close()  # the stream's last feature epoch: the worker is done
        return made

    def _receive(self) -> None:
        try:
            kind, block, ps, errs = self._worker.receive(STALL_S)
        except WorkerGone as err:
            logger.warning("gate prefetch stopped (%s); the run predicts the remaining epochs itself", err)
            self.close()
            return
        if kind == "block":
            self._started = True
            self._results.update(zip(block, zip(ps, errs)))
        else:
            self.close()

    def close(self) -> None:
        """Stop the worker (it ends by itself after the stream's last feature epoch)."""
        self._done = True
        self._results.clear()
        if self._worker is not None:
            self._worker.close()


if __name__ == "__main__":
    sys.exit(worker_main(sys.argv[1], _worker))
