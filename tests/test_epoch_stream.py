"""The epoch stream: one rule for labels, and training and running see the same gate inputs.

The must-show of issue 14: a learned gate at run time (``fgo.run.run_fgo``: per epoch, a window
of past GateEpochs, ``gate.features.EpochFeatureBuilder``) and its training data
(``gate.features.features_from_log``) see identical candidates, features, step validity and
labels, element by element, on a simulated drive (with epochs whose fix does not solve) and on
the real smartLoc Berlin table.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from epochs.labels import align_labels
from epochs.stream import StreamConfig, epoch_stream
from fgo.run import run_fgo
from fgo.config import FgoConfig
from gate.base import GateDecision
from gate.features import EpochFeatureBuilder, FeatureConfig, features_from_log
from gnss_io.sim.scenario import SimConfig, simulate
from gnss_io.types import NlosLabels

T0 = 1.4e9


class _RecordingGate:
    """Keeps every observation and records what a learned gate with ``config`` computes from each
    (epoch, window) the run gives it, with the epoch's labels."""

    name = "recording"
    needs_labels = False

    def __init__(self, config: FeatureConfig):
        self.window_s = config.window_s
        self._features = EpochFeatureBuilder(config)
        self.seen: list[tuple] = []

    def decide(self, epoch, window, predicted) -> GateDecision:
        X, valid = self._features(epoch, window)
        self.seen.append((epoch.index, epoch.spp_solved, epoch.sat_id.copy(), X, valid,
                          np.asarray(epoch.nlos_label).copy(), np.asarray(epoch.label_pr_error_m).copy()))
        return GateDecision(keep=np.ones(len(epoch), dtype=bool))


def _run_and_train_inputs(log, config: FgoConfig = FgoConfig()):
    """(what the run's gate saw at epochs with a fix, the training FeatureSet, epochs seen without a fix)."""
    cfg = FeatureConfig(elevation_mask_deg=config.obs.elevation_mask_deg)
    gate = _RecordingGate(cfg)
    run_fgo(log, gate, config)
    solved = [s for s in gate.seen if s[1]]
    n_unsolved = sum(1 for s in gate.seen if not s[1] and len(s[2]))
    return solved, features_from_log(log, cfg), n_unsolved


def _assert_same(seen, fs) -> None:
    group = np.concatenate([np.full(len(s[2]), s[0], dtype=np.int64) for s in seen])
    np.testing.assert_array_equal(group, fs.group)  # the same epochs, the same number of candidates each
    np.testing.assert_array_equal(np.concatenate([s[2] for s in seen]), fs.sat_id)
    assert np.array_equal(np.concatenate([s[3] for s in seen]), fs.X)
    assert np.array_equal(np.concatenate([s[4] for s in seen]), fs.step_valid)
    assert np.array_equal(np.concatenate([s[5] for s in seen]), fs.nlos)
    assert np.array_equal(np.concatenate([s[6] for s in seen]), fs.pr_error_m, equal_nan=True)


def _without_fix(log, epochs: range, n_keep: int = 3):
    """``log`` with only ``n_keep`` observations in ``epochs``: too few for a single-point fix."""
    obs = log.obs
    keep = np.ones(obs.n_obs, dtype=bool)
    for i in epochs:
        keep[obs.epoch_start[i] + n_keep:obs.epoch_start[i + 1]] = False
    return replace(log, obs=obs.select(keep))


def test_running_and_training_see_the_same_gate_inputs_on_a_simulated_drive():
    log = simulate(SimConfig(preset="deep_urban", duration_s=60.0, seed=3, rate_hz=1.0)).log
    log = _without_fix(log, range(30, 33))
    seen, fs, n_unsolved = _run_and_train_inputs(log)
    assert n_unsolved == 3  # the gate decided on them (at the prediction's geometry) ...
    assert len(fs) > 500 and np.mean(fs.nlos >= 0) > 0.95
    _assert_same(seen, fs)  # ... and later windows, like training, leave them out


def test_running_and_training_see_the_same_gate_inputs_on_real_berlin(berlin_dir):
    from gnss_io.convert import from_smartloc

    log = from_smartloc(berlin_dir / "nlos_labels_rxm_rawx_first60s.csv",
                        [berlin_dir / "brdc1580.16n", berlin_dir / "brdc1580.16g"])
    seen, fs, _ = _run_and_train_inputs(log)
    assert len(fs) > 3000 and np.mean(fs.nlos >= 0) > 0.9  # smartLoc labels nearly every candidate
    _assert_same(seen, fs)


def test_unsolved_epochs_are_candidates_without_the_mask_and_not_feature_rows():
    log = simulate(SimConfig(preset="urban", duration_s=20.0, seed=4, rate_hz=1.0)).log
    cut = _without_fix(log, range(5, 7))
    s = epoch_stream(cut)
    assert not s.epoch_solved[5:7].any() and s.epoch_solved[7:].all()
    rows = np.r_[s.slice(5), s.slice(6)]
    assert rows.size == 6 and not s.feature_row[rows].any()  # all three kept, none a training row
    above = s.el_rad[s.epoch_solved[s.epoch]] >= np.deg2rad(StreamConfig().elevation_mask_deg)
    assert above.all()


def test_a_repeated_epoch_time_is_no_feature_row():
    log = simulate(SimConfig(preset="urban", duration_s=10.0, seed=4, rate_hz=1.0)).log
    t = log.obs.epoch_t_gps_s.copy()
    t[4] = t[3]  # the receiver stamped epoch 4 with epoch 3's time
    s = epoch_stream(replace(log, obs=replace(log.obs, epoch_t_gps_s=t)))
    np.testing.assert_array_equal(np.flatnonzero(~s.epoch_new_time), [4])
    assert not s.feature_row[s.slice(4)].any() and s.feature_row[s.slice(3)].all()


def test_align_labels_by_time_satellite_and_signal():
    t = T0 + np.array([0.0, 0.0, 0.0, 1.0, 2.0])
    sat = np.array(["G01", "G01", "E11", "G01", "G01"])
    sig = np.array(["1C", "2W", "1C", "1C", "1C"])
    labels = NlosLabels(
        t_gps_s=T0 + np.array([0.0, 0.004, 0.0, 1.05, 2.0]),
        sat_id=np.array(["G01", "E11", "G01", "G01", "G02"]),
        signal=np.array(["", "1C", "2W", "1C", ""]),
        nlos=np.array([1, 0, 0, 1, 1], dtype=np.int8),
        pr_error_m=np.array([30.0, 0.5, 1.0, 40.0, 9.0]),
    )
    nlos, err = align_labels(t, sat, sig, labels, tolerance_s=0.01)
    # G01 1C at 0 s: "any signal" label; G01 2W: its own label wins; E11 within 4 ms;
    # G01 at 1 s: 50 ms off, outside the tolerance; G01 at 2 s: only G02 is labelled
    np.testing.assert_array_equal(nlos, [1, 0, 0, -1, -1])
    np.testing.assert_allclose(err, [30.0, 1.0, 0.5, np.nan, np.nan])


@pytest.mark.parametrize("std", [0.4, np.nan])
def test_stream_sigmas_follow_the_noise_rule(std):
    """The receiver's std with the floor where it reports one, else the elevation/C/N0 model."""
    log = simulate(SimConfig(preset="open_sky", duration_s=5.0, seed=1, rate_hz=1.0)).log
    log = replace(log, obs=replace(log.obs, pr_std_m=np.full(log.obs.n_obs, std)))
    s = epoch_stream(log)
    sin_el = np.clip(np.sin(s.el_rad), 0.1, 1.0)
    if np.isfinite(std):
        expected = np.hypot(std, 0.7 / sin_el)
    else:
        cn0 = np.where(np.isfinite(s.table.cn0_dbhz), s.table.cn0_dbhz, 45.0)
        expected = 3.0 / sin_el * 10.0 ** (np.maximum(45.0 - cn0, 0.0) / 20.0)
    np.testing.assert_allclose(s.pr_sigma_m, expected, rtol=1e-12)


class _PerEpochOnly:
    """The learned gate ``kind`` without its stream hook: every epoch from its window."""

    def __init__(self, kind: str):
        from gate.base import make_gate

        self._gate = make_gate(kind)
        self.name, self.window_s, self.needs_labels = self._gate.name, self._gate.window_s, False

    def decide(self, epoch, window, predicted):
        return self._gate.decide(epoch, window, predicted)


@pytest.mark.parametrize("kind, block", [("attn_lstm", 3), ("attn_lstm", 256), ("lstm", 3), ("xgboost", 3), ("svm", 3)])
def test_a_learned_gate_given_the_stream_decides_as_from_each_window(kind, block, monkeypatch):
    # blocks of epochs (gate.features.StreamFeatures; lstm and xgboost also predict a block at
    # once) against each epoch's own window and one model call per epoch, on a drive with
    # epochs without a fix (their features come from the window) and a repeated time stamp
    import gate.features as gf
    from gate.base import make_gate

    log = simulate(SimConfig(preset="deep_urban", duration_s=60.0, seed=3, rate_hz=2.0)).log
    log = _without_fix(log, range(40, 44))
    t = log.obs.epoch_t_gps_s.copy()
    t[80] = t[79]
    log = replace(log, obs=replace(log.obs, epoch_t_gps_s=t))
    init = gf.StreamFeatures.__init__
    monkeypatch.setattr(gf.StreamFeatures, "__init__",
                        lambda self, stream, config, block_epochs=256, **kw: init(self, stream, config, block_epochs=block, **kw))
    given = run_fgo(log, make_gate(kind), FgoConfig())
    alone = run_fgo(log, _PerEpochOnly(kind), FgoConfig())
    assert np.isfinite(given.p_nlos).sum() > 1000
    assert np.array_equal(given.p_nlos, alone.p_nlos, equal_nan=True)
    assert np.array_equal(given.sigma_pred_m, alone.sigma_pred_m, equal_nan=True)  # the predicted errors
    assert np.array_equal(given.p_ecef_m, alone.p_ecef_m, equal_nan=True)


def _same_stream(a, b) -> None:
    from dataclasses import fields, is_dataclass

    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), f.name
        elif is_dataclass(x) and not isinstance(x, type):
            _same_stream(x, y)
        else:
            assert x == y, f.name


def test_parts_joined_are_the_whole_stream() -> None:
    # epochs.ahead computes a stream in parts (one in a worker): joined, they must be the whole
    # stream bit for bit, labels and "later than every earlier epoch" included (a repeated time
    # just after the cut).
    from epochs.stream import concat_streams, epoch_stream_part
    from gnss_io.precise import orbit_source
    from gnss_io.spp import SppConfig

    log = simulate(SimConfig(preset="urban", duration_s=40.0, seed=2, rate_hz=5.0)).log
    t = log.obs.epoch_t_gps_s.copy()
    t[101] = t[99]  # the epoch after the cut goes back in time
    log = replace(log, obs=replace(log.obs, epoch_t_gps_s=t))
    config = StreamConfig()
    spp = SppConfig(elevation_mask_deg=config.elevation_mask_deg)
    src = orbit_source(log)
    cuts = (0, 100, 150, log.obs.n_epochs)
    parts = [epoch_stream_part(log, config, a, b, spp_config=spp, source=src) for a, b in zip(cuts[:-1], cuts[1:])]
    whole = epoch_stream(log)
    assert whole.nlos is not None and not whole.epoch_new_time[101]
    _same_stream(whole, concat_streams(parts))


@pytest.mark.parametrize("worker", ["runs", "killed", "killed_after_a_part"])
def test_a_run_on_a_stream_computed_ahead_is_the_same_run(worker, monkeypatch) -> None:
    # With the later parts of the stream from a worker process (or, when it dies at the start or
    # after its first part, computed by the run itself) the run's every number is the run's with
    # the whole stream made first.
    import os
    import signal

    import epochs.ahead
    from gate.base import make_gate
    from plumbing.pool import PREFETCH_ENV

    log = simulate(SimConfig(preset="urban", duration_s=30.0, seed=2, rate_hz=10.0)).log
    monkeypatch.setenv(PREFETCH_ENV, "0")
    alone = run_fgo(log, make_gate("raim"), FgoConfig())
    monkeypatch.setenv(PREFETCH_ENV, "1")
    monkeypatch.setattr(epochs.ahead, "MIN_EPOCHS", 100)  # 301 epochs here
    splits = []
    start, extend = epochs.ahead.StreamAhead.__init__, epochs.ahead.StreamAhead.extend

    def start_and_watch(self, *args, **kwargs):
        start(self, *args, **kwargs)
        splits.append(self.split)
        if worker == "killed":
            os.kill(self._worker.proc.pid, signal.SIGKILL)

    def extend_and_watch(self):
        stream = extend(self)
        splits.append(self.split)
        if worker == "killed_after_a_part" and len(splits) == 2:
            os.kill(self._worker.proc.pid, signal.SIGKILL)
        return stream
    monkeypatch.setattr(epochs.ahead.StreamAhead, "__init__", start_and_watch)
    monkeypatch.setattr(epochs.ahead.StreamAhead, "extend", extend_and_watch)
    ahead = run_fgo(log, make_gate("raim"), FgoConfig())
    bounds = list(epochs.ahead.part_bounds(log.obs.n_epochs))
    assert len(bounds) == 4  # a head and three parts
    # the parts the run went through: the worker's, or the rest computed here after it died
    expected = {"runs": bounds, "killed": [bounds[0], bounds[-1]], "killed_after_a_part": [*bounds[:2], bounds[-1]]}
    assert splits == expected[worker]
    for name in ("p_ecef_m", "keep", "p_online_ecef_m", "el_rad", "pr_sigma_m", "residual_m", "obs_row"):
        np.testing.assert_array_equal(getattr(ahead, name), getattr(alone, name), err_msg=name)


def test_a_stream_ahead_whose_first_part_has_no_candidate(monkeypatch) -> None:
    # No observation in the first part (an antenna connected late): the run takes the whole
    # stream at once and gives what the run without a worker gives; with no usable orbit at all
    # it stops with the same one-line error.
    import epochs.ahead
    from gate.base import make_gate
    from plumbing.errors import InputError
    from plumbing.pool import PREFETCH_ENV

    log = simulate(SimConfig(preset="urban", duration_s=30.0, seed=2, rate_hz=10.0)).log
    o = log.obs
    late = o.select(np.repeat(np.arange(o.n_epochs) >= 120, np.diff(o.epoch_start)))
    log = replace(log, obs=late)
    monkeypatch.setenv(PREFETCH_ENV, "0")
    alone = run_fgo(log, make_gate("passthrough"), FgoConfig())
    monkeypatch.setenv(PREFETCH_ENV, "1")
    monkeypatch.setattr(epochs.ahead, "MIN_EPOCHS", 100)
    ahead = run_fgo(log, make_gate("passthrough"), FgoConfig())
    np.testing.assert_array_equal(ahead.p_ecef_m, alone.p_ecef_m)
    no_orbits = replace(log, ephemerides=tuple(e for e in log.ephemerides if e.sat_id.startswith("S")))
    with pytest.raises(InputError, match="satellite orbits|usable ephemeris"):
        run_fgo(no_orbits, make_gate("passthrough"), FgoConfig())


def test_a_stream_worker_runs_this_checkouts_code_from_any_folder(tmp_path, monkeypatch, caplog) -> None:
    # `python -m` puts the working directory first on the path: run from a folder holding an
    # older checkout, the worker must still run this one's code (else it dies on this job and
    # the run computes the rest itself, with a warning).
    import logging

    import epochs.ahead
    from gnss_io.precise import orbit_source
    from gnss_io.spp import SppConfig
    from epochs.stream import epoch_stream_part

    other = tmp_path / "epochs"
    other.mkdir()
    (other / "__init__.py").write_text("")
    (other / "ahead.py").write_text("raise SystemExit('an older checkout')\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("FGO_GATE_PREFETCH", "1")
    log = simulate(SimConfig(preset="urban", duration_s=20.0, seed=2, rate_hz=5.0)).log
    config = StreamConfig()
    with caplog.at_level(logging.WARNING, logger="epochs.ahead"):
        ahead = epochs.ahead.StreamAhead(log, config)
        whole = ahead.whole()
    assert not [r for r in caplog.records if "worker stopped" in r.getMessage()]
    spp = SppConfig(elevation_mask_deg=config.elevation_mask_deg)
    _same_stream(epoch_stream_part(log, config, 0, log.obs.n_epochs, spp_config=spp, source=orbit_source(log)), whole)
