"""gate.prefetch: attn_lstm's per-epoch predictions made ahead in a worker process are the
gate's own, and a worker that fails leaves the run to predict by itself."""

from __future__ import annotations

import os
import select
import signal

import numpy as np
import pytest

from epochs.stream import epoch_stream
from fgo.config import FgoConfig
from fgo.run import run_fgo
from gate.base import make_gate
from gate.prefetch import PREFETCH_ENV, EpochPrefetch
from gnss_io.sim.scenario import SimConfig, simulate


@pytest.fixture(scope="module")
def log():
    # 10 Hz, four constellations: ~27 satellites an epoch, as bench_speed's drive
    return simulate(SimConfig(preset="urban", duration_s=40.0, seed=5, rate_hz=10.0, systems="GECR")).log


def test_prefetched_predictions_are_the_gates_own(log, monkeypatch):
    monkeypatch.setenv(PREFETCH_ENV, "0")
    alone = run_fgo(log, make_gate("attn_lstm"), FgoConfig())
    monkeypatch.setenv(PREFETCH_ENV, "1")
    monkeypatch.setattr("gate.prefetch.MIN_EPOCHS", 100)  # 400 epochs here
    start = EpochPrefetch.__init__

    def start_and_wait(self, *args, **kwargs):
        # this short run would be over before the worker's start-up (~1 s): wait for its first block
        start(self, *args, **kwargs)
        assert select.select([self._worker._fd], [], [], 60.0)[0]
    monkeypatch.setattr(EpochPrefetch, "__init__", start_and_wait)
    gate = make_gate("attn_lstm")
    ahead = run_fgo(log, gate, FgoConfig())
    n_feature = gate._stream_features.feature_epochs.size
    assert gate._prefetch is not None and gate._prefetch.served >= 0.9 * n_feature  # the worker did them
    np.testing.assert_array_equal(ahead.p_nlos, alone.p_nlos)
    np.testing.assert_array_equal(ahead.keep, alone.keep)
    np.testing.assert_array_equal(ahead.p_ecef_m, alone.p_ecef_m)


@pytest.mark.parametrize("failure", ["killed", "hung"])
def test_a_failed_worker_leaves_the_epochs_to_the_gate(log, failure, monkeypatch):
    monkeypatch.setattr("gate.prefetch.STALL_S", 0.5)
    gate = make_gate("attn_lstm")
    stream = epoch_stream(log)
    gate.prepare(stream)  # the gate's own inputs, for what the worker stops giving
    pf = EpochPrefetch(stream, "attn_lstm", gate._stream_features, block_epochs=16)
    # the worker's first block (this loop is faster than its start-up)
    assert select.select([pf._worker._fd], [], [], 60.0)[0]
    got = {}
    for i in range(stream.n_epochs):
        ge = stream.gate_epoch(i)
        if len(ge) == 0:
            continue
        made = pf.get(ge)
        if made is not None:
            got[i] = made
        if pf.served == 20:
            # a crash in native code or an out-of-memory kill; a worker that stops answering
            os.kill(pf._worker.proc.pid, signal.SIGKILL if failure == "killed" else signal.SIGSTOP)
    pf.close()
    assert 20 <= len(got) < stream.n_epochs // 2
    for i, (p, err) in got.items():  # what it gave before it died is the model's answer
        p_own, err_own = gate.model_.predict_epoch(gate._stream_features.get(stream.gate_epoch(i)))
        np.testing.assert_array_equal(p, p_own)
        np.testing.assert_array_equal(err, err_own)


def test_a_short_run_predicts_by_itself(log):
    # 400 feature epochs: the worker's start-up would cost more than it saves (MIN_EPOCHS)
    gate = make_gate("attn_lstm")
    gate.prepare(epoch_stream(log))
    assert gate._prefetch is None
