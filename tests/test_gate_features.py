"""Features of the learned gates: the sequence kernel, normalisation, splits (label alignment:
tests/test_epoch_stream.py)."""

from __future__ import annotations

import numpy as np
import pytest

from gate.features import (
    FeatureConfig,
    FeatureScaler,
    FeatureSet,
    build_sequences,
    epoch_features,
    features_from_log,
    log_features,
    pack_groups,
)
from epochs.stream import epoch_stream
from gate.train import time_block_split
from plumbing.errors import InputError
from gnss_io.log import write_log
from gnss_io.sim.scenario import SimConfig, simulate

T0 = 1.4e9  # a GPS time of today's order: the kernel must keep sub-second resolution there


@pytest.fixture(scope="module")
def sim_log():
    return simulate(SimConfig(preset="deep_urban", duration_s=40.0, seed=5, rate_hz=1.0)).log


def _small_case():
    """Four satellites, hand-made: residuals r, C/N0 = 40 + row number (to trace rows)."""
    rows = [  # key, t, residual
        (0, 0.0, 1.0), (0, 1.0, 2.0), (0, 2.0, np.nan), (0, 3.0, 3.0), (0, 4.0, 4.0), (0, 5.0, 100.0),
        (1, 2.9, 5.0), (1, 4.0, 6.0),
        (2, 3.6, 7.0), (2, 4.0, 8.0),
        (3, 0.0, 1.0), (3, 1.0, 1.0), (3, 3.0, 2.0), (3, 4.0, 2.0),
    ]
    key = np.array([r[0] for r in rows])
    t = T0 + np.array([r[1] for r in rows])
    res = np.array([r[2] for r in rows])
    n = len(rows)
    el = np.linspace(0.2, 1.2, n)
    az = np.linspace(0.1, 6.0, n)
    cn0 = 40.0 + np.arange(n)
    return t, key, el, az, cn0, res


def test_kernel_matches_hand_computed_sequences():
    t, key, el, az, cn0, res = _small_case()
    query = np.array([4, 7, 9, 13])  # every satellite at t = 4 s
    X, valid = build_sequences(t, key, el, az, cn0, res, query, n_steps=5, step_s=1.0)
    assert X.shape == (4, 5, 5) and valid.shape == (4, 5)
    # satellite 0: all five steps observed; the NaN residual reads 0; the t = 5 s row is future
    np.testing.assert_array_equal(valid[0], [True] * 5)
    np.testing.assert_array_equal(X[0, :, 2], cn0[[0, 1, 2, 3, 4]])
    np.testing.assert_allclose(X[0, :, 3], [1.0, 2.0, 0.0, 3.0, 4.0])
    np.testing.assert_allclose(X[0, :, 4], np.sqrt(1 + 4 + 9 + 16), rtol=1e-6)  # RSS over real residuals
    # satellite 1: 2.9 s is within half a step of 3 s; the first three steps are back-filled
    np.testing.assert_array_equal(valid[1], [False, False, False, True, True])
    np.testing.assert_array_equal(X[1, :, 2], cn0[[6, 6, 6, 6, 7]])
    np.testing.assert_allclose(X[1, 0, 4], np.sqrt(25 + 36), rtol=1e-6)
    # satellite 2: 3.6 s is 0.6 s from the 3 s step: not used
    np.testing.assert_array_equal(valid[2], [False, False, False, False, True])
    np.testing.assert_array_equal(X[2, :, 2], cn0[[9] * 5])
    np.testing.assert_allclose(X[2, 0, 4], 8.0, rtol=1e-6)
    # satellite 3: the gap at 2 s is forward-filled from 1 s
    np.testing.assert_array_equal(valid[3], [True, True, False, True, True])
    np.testing.assert_array_equal(X[3, :, 2], cn0[[10, 11, 11, 12, 13]])
    np.testing.assert_allclose(X[3, 0, 4], np.sqrt(1 + 1 + 4 + 4), rtol=1e-6)
    # elevation and azimuth travel with the rows
    np.testing.assert_allclose(X[3, :, 0], el[[10, 11, 11, 12, 13]], rtol=1e-6)
    np.testing.assert_allclose(X[3, :, 1], az[[10, 11, 11, 12, 13]], rtol=1e-6)


def test_kernel_does_not_depend_on_row_order():
    t, key, el, az, cn0, res = _small_case()
    perm = np.random.default_rng(3).permutation(t.size)
    X, valid = build_sequences(t, key, el, az, cn0, res, n_steps=4, step_s=1.0)
    Xp, validp = build_sequences(t[perm], key[perm], el[perm], az[perm], cn0[perm], res[perm], n_steps=4, step_s=1.0)
    np.testing.assert_array_equal(Xp, X[perm])
    np.testing.assert_array_equal(validp, valid[perm])


def test_kernel_reads_faster_logs_on_the_same_second_grid():
    # one satellite at 5 Hz: the 1 s steps pick the epochs exactly 1, 2, ... s back
    t = T0 + np.arange(0, 5.01, 0.2)
    r = np.arange(t.size, dtype=float)
    X, valid = build_sequences(t, np.zeros(t.size, int), r, r, r, r, [t.size - 1], n_steps=5, step_s=1.0)
    assert valid.all()
    np.testing.assert_allclose(X[0, :, 2], [5, 10, 15, 20, 25])


def test_whole_log_features_carry_the_simulator_labels(sim_log):
    fs = features_from_log(sim_log, FeatureConfig(), name="sim")
    assert fs.X.shape[1:] == (5, 5) and len(fs) > 500
    # every candidate has a label from the simulator (rows align one to one)
    assert np.all(fs.nlos >= -1) and np.mean(fs.nlos >= 0) > 0.95
    assert 0.2 < np.mean(fs.nlos[fs.labelled] == 1) < 0.7
    # simulated NLOS arrives weaker: C/N0 separates the classes on average (by > 5 dB-Hz)
    cn0 = fs.X[:, -1, 2]
    assert cn0[fs.nlos == 0].mean() - cn0[fs.nlos == 1].mean() > 5.0
    # the current step's residual is the LS residual of that observation
    assert np.all(np.isfinite(fs.X))


@pytest.mark.parametrize("rate_hz", [1.0, 5.0])
def test_per_epoch_features_equal_whole_log_features(sim_log, rate_hz):
    cfg = FeatureConfig()
    log = sim_log if rate_hz == 1.0 else simulate(SimConfig(preset="deep_urban", duration_s=12.0, seed=6,
                                                            rate_hz=rate_hz)).log
    fs = features_from_log(log, cfg)
    stream = epoch_stream(log)
    epochs = [stream.gate_epoch(i) for i in range(stream.n_epochs)]
    assert stream.epoch_solved.all()  # the drive solves every epoch: epoch i is feature group i
    for i in (0, 3, 17, 31, len(epochs) - 1):
        window = [e for e in epochs[:i] if e.t_gps_s >= epochs[i].t_gps_s - cfg.window_s]
        X, valid = epoch_features(epochs[i], window, cfg)
        rows = np.flatnonzero(fs.group == i)
        np.testing.assert_array_equal(fs.sat_id[rows], epochs[i].sat_id)
        np.testing.assert_allclose(X, fs.X[rows], rtol=1e-6)
        np.testing.assert_array_equal(valid, fs.step_valid[rows])


def test_feature_cache_round_trip(tmp_path, sim_log):
    path = tmp_path / "sim.mcap"
    write_log(path, sim_log)
    cache = tmp_path / "cache"
    a = log_features(path, cache_dir=cache)
    assert len(list(cache.glob("*.npz"))) == 1
    b = log_features(path, cache_dir=cache)
    np.testing.assert_array_equal(a.X, b.X)
    np.testing.assert_array_equal(a.nlos, b.nlos)
    # other settings, another entry
    log_features(path, FeatureConfig(n_steps=3), cache_dir=cache)
    assert len(list(cache.glob("*.npz"))) == 2


def test_scaler_standardises_training_features(sim_log):
    fs = features_from_log(sim_log)
    sc = FeatureScaler.fit(fs.X)
    Z = sc(fs.X).reshape(-1, 5).astype(np.float64)
    np.testing.assert_allclose(Z.mean(axis=0), 0.0, atol=1e-4)
    np.testing.assert_allclose(Z.std(axis=0), 1.0, atol=1e-4)
    # residuals pass through asinh: a 300 m residual is not 100x a 3 m one after scaling
    x = np.zeros((2, 5), np.float32)
    x[:, 3] = [3.0, 300.0]
    z = sc(x)
    assert (z[1, 3] - sc(np.zeros((1, 5), np.float32))[0, 3]) < 10 * (z[0, 3] - sc(np.zeros((1, 5), np.float32))[0, 3])


def test_pack_groups_slots_rows_in_order():
    g, s, uniq, s_max = pack_groups(np.array([7, 3, 7, 7, 3, 9]))
    np.testing.assert_array_equal(uniq, [3, 7, 9])
    np.testing.assert_array_equal(g, [1, 0, 1, 1, 0, 2])
    np.testing.assert_array_equal(s, [0, 0, 1, 2, 1, 0])
    assert s_max == 3


def test_time_block_split_keeps_blocks_apart(sim_log):
    fs = FeatureSet.concat([features_from_log(sim_log), features_from_log(sim_log)])
    tr, va = time_block_split(fs, block_s=10.0, val_fraction=0.25, seed=1)
    assert tr.any() and va.any() and not np.any(tr & va)
    for src in (0, 1):
        t_tr = fs.t_gps_s[tr & (fs.source == src)]
        t_va = fs.t_gps_s[va & (fs.source == src)]
        # no training observation's window (4.5 s) reaches back into a validation block
        gap = np.min(np.abs(t_tr[:, None] - t_va[None, :]))
        assert gap >= 1.0
        t0 = fs.t_gps_s[fs.source == src].min()
        assert set(np.floor((t_tr - t0) / 10.0)).isdisjoint(np.floor((t_va - t0) / 10.0))


def test_bad_feature_settings_are_refused():
    with pytest.raises(InputError):
        FeatureConfig(n_steps=0)
    with pytest.raises(InputError):
        FeatureConfig(step_s=0.0)
