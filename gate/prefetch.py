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

The worker sends its results in blocks of ``block_epochs``; it runs at most one block ahead
of what the run has read (the pipe's buffer holds it back), so memory does not grow with the
drive. Until its first block arrives (process start and model load, ~1 s) and if it fails,
:meth:`EpochPrefetch.get` returns None and the gate computes the epoch itself, as without it.
Turned off by ``FGO_GATE_PREFETCH=0`` (``fgo-compare``'s workers: there the other core runs
another job).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import weakref
from dataclasses import dataclass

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
    ``FGO_GATE_PREFETCH=0``, on a single core, or for fewer than :data:`MIN_EPOCHS`."""
    return (os.environ.get(PREFETCH_ENV, "1") != "0" and (os.cpu_count() or 1) > 1
            and n_feature_epochs >= MIN_EPOCHS)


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


def _worker(conn, model_ref: str, columns: _FeatureColumns, block_epochs: int) -> None:
    """The worker process: each feature epoch's (p, err) in order, sent a block at a time."""
    from gate.features import StreamFeatures
    from gate.learned import load_model

    try:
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
            conn.send(("block", block, ps, errs))
        conn.send(("end", None, None, None))
    except (BrokenPipeError, EOFError, KeyboardInterrupt):
        pass  # the run ended or was stopped
    except Exception as err:  # reported to the run, which then predicts by itself
        try:
            conn.send(("error", f"{type(err).__name__}: {err}", None, None))
        except (BrokenPipeError, OSError):
            pass
    finally:
        conn.close()


def _stop_process(proc) -> None:
    if proc.is_alive():
        proc.terminate()
        proc.join(timeout=5.0)


class EpochPrefetch:
    """Predictions of ``model_ref`` (a model name or file, :func:`gate.learned.load_model`) for
    the feature epochs of ``stream``, made by a worker process (module docstring).

    :meth:`get` gives an epoch's ``(p, err or None)`` as ``predict_epoch`` of the model returns
    it, or None when the worker has none for it yet (starting, failed, or not a feature epoch):
    the caller then predicts the epoch itself. ``feature_index(epoch) -> int | None`` says which
    stream epoch a gate epoch is (None: not one of the stream's feature epochs as it holds them).
    """

    def __init__(self, stream, model_ref: str, feature_index, *, block_epochs: int = 128):
        self._feature_index = feature_index
        fe = np.zeros(stream.n_epochs, dtype=bool)
        fe[stream.epoch[stream.feature_row]] = True
        self._last = int(np.flatnonzero(fe)[-1]) if fe.any() else -1
        self._results: dict[int, tuple[NDArray, NDArray | None]] = {}
        self._started = False  # the first block arrived: from now on get() waits for the worker
        #: epochs whose prediction came from the worker
        self.served = 0
        self._done = False
        ctx = mp.get_context("spawn")  # not fork: the run's process holds GTSAM and ONNX Runtime threads
        self._conn, child = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_worker, args=(child, str(model_ref), _FeatureColumns.of(stream), block_epochs),
                                 name="fgo-gate-prefetch", daemon=True)
        try:
            self._proc.start()
        except OSError as err:
            logger.info("gate prefetch: no worker process (%s); predicting in the run", err)
            self._proc = None
            self._done = True
        child.close()
        if self._proc is not None:  # a run that ends early (an error) must not leave it behind
            weakref.finalize(self, _stop_process, self._proc)

    def get(self, epoch) -> tuple[NDArray, NDArray | None] | None:
        i = self._feature_index(epoch)
        if i is None or self._done:
            return None
        for k in [k for k in self._results if k < i]:
            del self._results[k]  # epochs the run went past without asking (not as the stream holds them)
        while i not in self._results and not self._done:
            if not self._started and not self._conn.poll():
                return None  # still starting: the run predicts this epoch itself
            self._receive()
        made = self._results.pop(i, None)
        self.served += made is not None
        if i == self._last:
            self.close()  # the stream's last feature epoch: the worker is done
        return made

    def _receive(self) -> None:
        try:
            kind, block, ps, errs = self._conn.recv()
        except (EOFError, OSError):
            kind, block = "error", "the worker process ended"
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
        try:
            self._conn.close()
        except OSError:
            pass
        if self._proc is not None:
            _stop_process(self._proc)
