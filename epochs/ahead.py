"""The epoch stream of a long run, its later part computed ahead in a worker process.

A run needs the epoch stream (:func:`epochs.stream.epoch_stream`) before its first epoch: a
600 s drive at 10 Hz spends ~1.2 s of its ~6 s in the single-point solutions before the smoother
starts, and the smoother then runs on one core. :class:`StreamAhead` computes here only the
first part of the epochs (:data:`HEAD_FRACTION`: enough for the worker to be done before the run
gets there) and hands the rest to a worker process (``python -m epochs.ahead JOB``,
:class:`plumbing.worker.WorkerProcess`), which computes it on the other core while the
smoother runs through the first part. Each epoch's numbers depend on its own data and the whole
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
from plumbing.worker import STALL_S, WorkerGone, WorkerProcess, helpers_allowed, send, worker_main

__all__ = ["HEAD_FRACTION", "MIN_EPOCHS", "MAX_EPOCHS", "StreamAhead", "ahead_enabled"]

logger = logging.getLogger(__name__)

#: the part of the epochs computed before the run starts: the worker (~0.5 s to start, then
#: ~0.33 ms an epoch on one core) must be done before the smoother (~1 ms an epoch) gets there
HEAD_FRACTION = 0.2
#: fewer epochs than this are computed in one go: the worker's start-up would cost more
MIN_EPOCHS = 3000
#: more epochs than this are computed in one go: joining the parts would hold the stream twice
MAX_EPOCHS = 20000


def ahead_enabled(n_epochs: int) -> bool:
    """Whether a run of ``n_epochs`` should have the later part of its stream computed ahead."""
    return helpers_allowed() and MIN_EPOCHS <= n_epochs <= MAX_EPOCHS


@dataclass(frozen=True)
class _Job:
    """What the worker needs: the log without its IMU, odometry and reference (the stream does
    not read them), the stream settings, and the epochs to compute."""

    log: GnssLog
    config: StreamConfig
    spp_config: SppConfig
    layout: SppLayout
    first: int
    name: str


def _worker(job: _Job, out) -> None:
    """The worker: the stream of epochs ``job.first`` to the end, as one message."""
    log = job.log
    part = epoch_stream_part(log, job.config, job.first, log.obs.n_epochs, spp_config=job.spp_config,
                             source=orbit_source(log, name=job.name), layout=job.layout)
    send(out, ("part", part))


class StreamAhead:
    """The stream of ``log``: :attr:`head` (epochs ``0 .. split - 1``) now, :meth:`whole` when the
    run reaches ``split`` (module docstring). Same arguments as :func:`epochs.stream.epoch_stream`."""

    def __init__(self, log: GnssLog, config: StreamConfig, *, spp_config: SppConfig | None = None, name: str = "log"):
        obs = log.obs
        self._log, self._config, self._name = log, config, name
        self._spp = stream_spp_config(log, config, spp_config, name)
        self._layout = spp_layout(obs, self._spp)
        self.split = max(1, min(obs.n_epochs, int(round(HEAD_FRACTION * obs.n_epochs))))
        self._worker: WorkerProcess | None = None
        if self.split < obs.n_epochs:
            light = replace(log, imu=None, odometry=None, truth=None)
            try:
                self._worker = WorkerProcess("epochs.ahead", _Job(light, config, self._spp, self._layout, self.split,
                                                                  str(name)), prefix="fgo-stream-")
            except OSError as err:
                logger.info("epoch stream: no worker process (%s); computing it here", err)
        try:
            self._source = orbit_source(log, name=name)
            self.head: EpochStream = epoch_stream_part(log, config, 0, self.split, spp_config=self._spp,
                                                       source=self._source, layout=self._layout)
        except BaseException:  # a bad log or an interrupt: the worker goes with it
            self.close()
            raise
        self._whole: EpochStream | None = None if self.split < obs.n_epochs else self.head

    def whole(self) -> EpochStream:
        """The whole stream (waits for the worker; computes the rest here if it failed)."""
        if self._whole is not None:
            return self._whole
        rest = None
        if self._worker is not None:
            try:
                kind, rest = self._worker.receive(STALL_S)
            except WorkerGone as err:
                logger.warning("epoch stream worker stopped (%s); the run computes the rest itself", err)
            self._worker.close()
        if rest is None:
            rest = epoch_stream_part(self._log, self._config, self.split, self._log.obs.n_epochs,
                                     spp_config=self._spp, source=self._source, layout=self._layout)
        self._whole = concat_streams([self.head, rest])
        self.head = None  # the whole holds its own copy
        return self._whole

    def close(self) -> None:
        if self._worker is not None:
            self._worker.close()


if __name__ == "__main__":
    sys.exit(worker_main(sys.argv[1], _worker))
