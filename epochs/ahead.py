"""The epoch stream of a long run, its later parts computed ahead in a worker process.

A run needs the epoch stream (:func:`epochs.stream.epoch_stream`) before its first epoch: a
600 s drive at 10 Hz spends ~1.2 s of its ~6 s in the single-point solutions before the smoother
starts, and the smoother then runs on one core. :class:`StreamAhead` computes here only the
first part of the epochs (:data:`HEAD_FRACTION`) and hands the rest to a worker process
(``python -m epochs.ahead JOB``, :class:`plumbing.worker.WorkerProcess`), which computes it on
the other core while the smoother runs, and sends it in parts that end at
:data:`PART_ENDS` (each part as soon as it is done: the run takes the next when it gets
there, :meth:`StreamAhead.extend`). Each epoch's numbers depend on its own data and the whole
log's single-point layout only (:func:`epochs.stream.epoch_stream_part`), so the parts joined
are the whole stream bit for bit; if the worker fails or stalls, the run computes the rest
itself (one warning), with the same numbers.

Used for gates that need no whole stream before their first epoch (no ``prepare`` hook: the
rule gates), from :data:`MIN_EPOCHS` to :data:`MAX_EPOCHS` epochs (below, the worker's start-up
costs more than it saves; above, joining the parts would hold the stream twice, ~450 MB at
3600 s and 10 Hz), on more than one core, on POSIX, and not where ``FGO_GATE_PREFETCH=0``
(``fgo-compare``'s workers: there the other core runs another job).
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, replace

from epochs.stream import EpochStream, StreamConfig, concat_streams, epoch_stream_part, stream_spp_config
from gnss_io.precise import orbit_source
from gnss_io.spp import SppConfig, SppLayout, spp_layout
from gnss_io.types import GnssLog
from plumbing.worker import STALL_S, SendBehind, WorkerGone, WorkerProcess, helpers_allowed, worker_main

__all__ = ["HEAD_FRACTION", "PART_ENDS", "MIN_EPOCHS", "MAX_EPOCHS", "StreamAhead", "ahead_enabled", "part_bounds"]

logger = logging.getLogger(__name__)

#: the part of the epochs computed here before the run starts: it covers the worker's start-up
#: (~0.5 s) and its first part (it computes ~0.3 ms an epoch, the smoother runs ~1 ms an epoch)
HEAD_FRACTION = 0.1
#: where the worker's parts end (fractions of the epochs): each is done before the run gets
#: there (the worker is ~3x faster than the smoother, so the parts may grow), and few, since
#: each join copies the stream so far
PART_ENDS = (0.25, 0.5, 1.0)
#: fewer epochs than this are computed in one go: the worker's start-up would cost more
MIN_EPOCHS = 3000
#: more epochs than this are computed in one go: joining the parts would hold the stream twice
MAX_EPOCHS = 20000


def ahead_enabled(n_epochs: int) -> bool:
    """Whether a run of ``n_epochs`` should have the later part of its stream computed ahead."""
    return helpers_allowed() and MIN_EPOCHS <= n_epochs <= MAX_EPOCHS


def part_bounds(n_epochs: int) -> tuple[int, ...]:
    """Where the parts of a stream of ``n_epochs`` epochs end: the head's end first (at least
    1), then the worker's parts' ends, increasing, the last ``n_epochs``."""
    ends = [max(1, min(n_epochs, int(round(HEAD_FRACTION * n_epochs))))]
    for f in PART_ENDS:
        end = min(n_epochs, int(round(f * n_epochs)))
        if end > ends[-1]:
            ends.append(end)
    if ends[-1] < n_epochs:
        ends.append(n_epochs)
    return tuple(ends)


@dataclass(frozen=True)
class _Job:
    """What the worker needs: the log without its IMU, odometry and reference (the stream does
    not read them), the stream settings, and the parts to compute (``bounds``: epochs
    ``bounds[0]`` to ``bounds[1] - 1``, then on to ``bounds[2] - 1``, ...)."""

    log: GnssLog
    config: StreamConfig
    spp_config: SppConfig
    layout: SppLayout
    bounds: tuple[int, ...]
    name: str


def _worker(job: _Job, out) -> None:
    """The worker: the stream of each part, one message each, sent while the next is computed."""
    log = job.log
    source = orbit_source(log, name=job.name)
    sender = SendBehind(out)
    try:
        for a, b in zip(job.bounds[:-1], job.bounds[1:]):
            sender.send(("part", epoch_stream_part(log, job.config, a, b, spp_config=job.spp_config, source=source,
                                                   layout=job.layout)))
    finally:
        sender.close()


class StreamAhead:
    """The stream of ``log``, epochs ``0 .. split - 1`` now (:attr:`head`), longer from
    :meth:`extend` when the run reaches ``split`` (module docstring); ``split`` is the log's
    epoch count once it is whole. Same arguments as :func:`epochs.stream.epoch_stream`."""

    def __init__(self, log: GnssLog, config: StreamConfig, *, spp_config: SppConfig | None = None, name: str = "log"):
        obs = log.obs
        self._log, self._config, self._name = log, config, name
        self._spp = stream_spp_config(log, config, spp_config, name)
        self._layout = spp_layout(obs, self._spp)
        bounds = part_bounds(obs.n_epochs)
        self.split = bounds[0]
        self._ends = list(bounds[1:])  # the worker's parts still to come
        self._worker: WorkerProcess | None = None
        if self._ends:
            light = replace(log, imu=None, odometry=None, truth=None)
            try:
                self._worker = WorkerProcess("epochs.ahead", _Job(light, config, self._spp, self._layout, bounds,
                                                                  str(name)), prefix="fgo-stream-")
            except OSError as err:
                logger.info("epoch stream: no worker process (%s); computing it here", err)
        try:
            self._source = orbit_source(log, name=name)
            self.head: EpochStream | None = epoch_stream_part(log, config, 0, self.split, spp_config=self._spp,
                                                              source=self._source, layout=self._layout)
        except BaseException:  # a bad log or an interrupt: the worker goes with it
            self.close()
            raise
        self._stream: EpochStream = self.head

    def extend(self) -> EpochStream:
        """The stream up to the next part's end (waits for the worker; computes all the rest
        here if it failed); the whole stream once ``split`` is the epoch count."""
        if not self._ends:
            return self._stream
        part = None
        if self._worker is not None:
            try:
                kind, part = self._worker.receive(STALL_S)
            except WorkerGone as err:
                logger.warning("epoch stream worker stopped (%s); the run computes the rest itself", err)
                self.close()
                self._worker = None
        if part is None:
            part = epoch_stream_part(self._log, self._config, self.split, self._log.obs.n_epochs,
                                     spp_config=self._spp, source=self._source, layout=self._layout)
            self._ends = [self._log.obs.n_epochs]
        self._stream = concat_streams([self._stream, part])
        self.split = self._ends.pop(0)
        self.head = None  # the stream holds its own copy
        if not self._ends:
            self.close()
        return self._stream

    def whole(self) -> EpochStream:
        """The whole stream (:meth:`extend` until it is)."""
        while self._ends:
            self.extend()
        return self._stream

    def close(self) -> None:
        if self._worker is not None:
            self._worker.close()


if __name__ == "__main__":
    sys.exit(worker_main(sys.argv[1], _worker))
