"""``fgo-label`` / epochs.labelling: labels and pseudorange errors from a reference trajectory.

One short simulated deep_urban drive (15 s at 10 Hz, ~3,000 observations, ~35 % NLOS) serves
most tests: the simulator knows each signal's true error and whether the 3D model blocks it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from sklearn.metrics import balanced_accuracy_score

from epochs.cli import main
from epochs.labelling import label_log
from gnss_io.log import read_log, write_log
from gnss_io.readers.truth import static_truth
from gnss_io.sim.scenario import SimConfig, simulate
from gnss_io.types import SPEED_OF_LIGHT_MPS, LabelSource


@pytest.fixture(scope="module")
def sim():
    return simulate(SimConfig(preset="deep_urban", seed=11, duration_s=15.0))


@pytest.fixture(scope="module")
def sim_labels(sim):
    return label_log(sim.log)


@pytest.fixture(scope="module")
def sim_path(sim, tmp_path_factory):
    path = tmp_path_factory.mktemp("label") / "deep.mcap"
    write_log(path, sim.log)
    return path


def _by_obs_row(log, labels):
    """Labeller rows -> rows of the log's observations (the simulator's labels are aligned with them)."""
    key = np.char.add(np.round(log.obs.t_gps_s * 1e3).astype(np.int64).astype(str), log.obs.sat_id)
    lab_key = np.char.add(np.round(labels.t_gps_s * 1e3).astype(np.int64).astype(str), labels.sat_id)
    order = np.argsort(key)
    return order[np.searchsorted(key[order], lab_key)]


def test_labels_agree_with_the_simulators_ray_tracing(sim, sim_labels):
    _, labels = sim_labels
    rows = _by_obs_row(sim.log, labels)
    truth = sim.log.labels.nlos[rows]
    both = (truth >= 0) & (labels.nlos >= 0)
    # 0.980 on an unseen 120 s deep_urban drive (benchmarks/bench_labeller.py); 0.9 is issue 12's bar
    assert balanced_accuracy_score(truth[both], labels.nlos[both]) >= 0.90
    assert both.sum() >= 0.8 * np.sum(truth >= 0)  # the unknown band leaves most observations labelled


def test_estimated_errors_match_the_true_ones_up_to_a_common_offset(sim, sim_labels):
    _, labels = sim_labels
    rows = _by_obs_row(sim.log, labels)
    ok = np.isfinite(labels.pr_error_m)
    d = labels.pr_error_m[ok] - sim.log.labels.pr_error_m[rows][ok]
    # The clock absorbs the common part of the simulator's atmosphere-model errors (Klobuchar
    # scaled by 0.6-1.5): up to ~1.5 m, the same for every satellite of an epoch.
    assert np.median(np.abs(d)) < 1.5
    ep = sim.log.obs.epoch_index[rows][ok]
    offset = np.array([np.median(d[ep == k]) for k in range(sim.log.obs.n_epochs)])
    # What remains is the elevation-dependent part of that error and the clock fit's noise:
    # centimetres to decimetres (0.03 m median, 0.05 m p95 on the unseen benchmark seed).
    assert np.percentile(np.abs(d - offset[ep]), 95) < 0.5


def test_the_clock_is_not_pulled_by_injected_nlos_errors(sim, sim_labels):
    clean, _ = sim_labels
    log = sim.log
    rng = np.random.default_rng(3)
    hit = rng.random(log.obs.n_obs) < 0.3  # 30 % of all signals get a reflection's 20-80 m delay
    extra = np.where(hit, rng.uniform(20.0, 80.0, log.obs.n_obs), 0.0)
    faulty = replace(log, obs=replace(log.obs, pr_m=log.obs.pr_m + extra))
    result, labels = label_log(faulty)
    both = np.isfinite(result.clock.clock_m) & np.isfinite(clean.clock.clock_m)
    assert both.all()
    # a mean over the satellites would move by ~0.3 * 50 m = 15 m
    assert np.percentile(np.abs(result.clock.clock_m - clean.clock.clock_m), 95) < 0.5
    # and the injected delays come out as errors of their size, labelled NLOS
    injected = np.isfinite(result.error_m) & hit
    assert np.mean(result.nlos[injected] == 1) > 0.95


def test_a_receiver_clock_jump_splits_the_fit_and_keeps_the_labels(sim, sim_labels):
    clean, _ = sim_labels
    log = sim.log
    ep = log.obs.epoch_index
    jump = np.where(ep >= 70, 1e-3 * SPEED_OF_LIGHT_MPS, 0.0)  # u-blox: the clock steps by 1 ms
    result, _ = label_log(replace(log, obs=replace(log.obs, pr_m=log.obs.pr_m + jump)))
    assert result.clock.n_jumps == 1
    same = (result.nlos >= 0) | (clean.nlos >= 0)
    assert np.mean(result.nlos[same] == clean.nlos[same]) > 0.97


def test_a_static_point_is_a_reference(shared_data, tmp_path):
    from gnss_io.convert import from_rinex

    h = shared_data / "hk_tst_static_2020"
    log = from_rinex(h / "2020_06_03_TST_03.obs", [h / f"hksc155d.20{k}" for k in "nglb"])
    point = static_truth(22.299915404, 114.177707462, 4.89, log.obs.epoch_t_gps_s)
    result, labels = label_log(log, reference=point)
    # a surveyed point gives every epoch a clock, smooth to centimetres (0.07 m measured), and
    # most signals of this street canyon line of sight (76 % measured, 18 % NLOS)
    assert result.clock.epochs_with_clock == log.obs.n_epochs and result.clock.scatter_m < 0.2
    assert np.mean(labels.nlos == 0) > 0.6
    # the same point 10 m north (a reference as poor as a single-point fix): the range errors it
    # makes differ per satellite, no clock absorbs them, and half the LOS labels go (46 % measured)
    moved = static_truth(22.299915404 + 10.0 / 111_000.0, 114.177707462, 4.89, log.obs.epoch_t_gps_s)
    _, wrong = label_log(log, reference=moved)
    assert np.mean(wrong.nlos == 0) < np.mean(labels.nlos == 0) - 0.2


def test_a_log_without_reference_is_one_error_line(sim, tmp_path, capsys):
    path = tmp_path / "noref.mcap"
    write_log(path, replace(sim.log, truth=None, labels=None))
    assert main([str(path), "-o", str(tmp_path / "out.mcap")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fgo-label: error:") and "no reference trajectory" in err[0]
    assert not (tmp_path / "out.mcap").exists()


def test_the_labelled_log_round_trips_with_its_source(sim_path, sim_labels, tmp_path, capsys):
    out = tmp_path / "labelled.mcap"
    assert main([str(sim_path), "-o", str(out), "--replace-labels"]) == 0
    line = capsys.readouterr().err
    assert "NLOS" in line and "LOS" in line and "unknown" in line and "scatter" in line
    back = read_log(out)
    _, expected = sim_labels
    assert back.labels.source is LabelSource.REFERENCE_RESIDUAL
    order = np.lexsort((back.labels.sat_id, back.labels.t_gps_s))
    ref_order = np.lexsort((expected.sat_id, expected.t_gps_s))
    assert np.array_equal(back.labels.nlos[order], expected.nlos[ref_order])
    assert np.allclose(back.labels.pr_error_m[order], expected.pr_error_m[ref_order], equal_nan=True)
    assert back.obs.n_obs == read_log(sim_path).obs.n_obs


def test_the_simulators_labels_say_where_they_come_from(sim_path):
    assert read_log(sim_path).labels.source is LabelSource.SIMULATOR_RAYTRACE


def test_replacing_labels_needs_the_flag(sim_path, tmp_path, capsys):
    out = tmp_path / "o.mcap"
    assert main([str(sim_path), "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--replace-labels" in err[0] and "simulator-raytrace" in err[0]
    assert not out.exists()


def test_thresholds_in_the_wrong_order_are_refused(sim_path, tmp_path, capsys):
    assert main([str(sim_path), "-o", str(tmp_path / "o.mcap"), "--replace-labels",
                 "--nlos-above-m", "2", "--los-below-m", "4"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--los-below-m" in err[0]


def _label_message(**extra):
    from types import SimpleNamespace

    return SimpleNamespace(gps_week=2400, gps_tow_s=100.0, sat_id=["G01"], signal=["1C"], nlos=[1], pr_error_m=[12.0],
                           **extra)


def test_label_messages_of_an_older_schema_read_as_unknown_source():
    from gnss_io.log import _labels_from_msgs

    # a log written before the field existed decodes with its own schema: no `source` attribute
    assert _labels_from_msgs([_label_message()]).source is LabelSource.UNKNOWN
    assert _labels_from_msgs([_label_message(source="reference-residual")]).source is LabelSource.REFERENCE_RESIDUAL


def test_labels_of_two_sources_in_one_log_are_refused():
    from gnss_io.log import _labels_from_msgs
    from plumbing.errors import InputError

    with pytest.raises(InputError, match="different sources"):
        _labels_from_msgs([_label_message(source="simulator-raytrace"), _label_message(source="receiver-tracking")])
    with pytest.raises(InputError, match="unknown label source"):
        _labels_from_msgs([_label_message(source="map")])


def test_the_receivers_sigma_only_moves_nlos_labels_to_unknown(sim, sim_labels):
    from epochs.labelling import LabelConfig

    plain, _ = sim_labels
    strict, _ = label_log(sim.log, config=LabelConfig(nlos_sigma_factor=3.0))
    std = sim.log.obs.pr_std_m
    # the clock and the errors do not depend on the option, only the NLOS test does
    assert np.allclose(strict.error_m, plain.error_m, equal_nan=True)
    assert np.all(strict.error_m[strict.nlos == 1] >= 3.0 * std[strict.nlos == 1])
    assert np.array_equal(strict.nlos == 0, plain.nlos == 0)
    changed = strict.nlos != plain.nlos
    assert changed.any() and np.all(plain.nlos[changed] == 1) and np.all(strict.nlos[changed] == -1)


def test_precise_satellites_label_berlin_as_its_second_receiver_does(shared_data, tmp_path, capsys):
    from sklearn.metrics import balanced_accuracy_score

    from gnss_io.convert import from_smartloc

    b = shared_data / "berlin_potsdamer_platz"
    log = from_smartloc(b / "nlos_labels_rxm_rawx_first60s.csv", [b / "brdc1580.16n", b / "brdc1580.16g"])
    path, out = tmp_path / "smartloc.mcap", tmp_path / "labelled.mcap"
    write_log(path, log)
    assert main([str(path), "-o", str(out), "--replace-labels", "--sp3", str(b / "gbm19001.sp3")]) == 0
    capsys.readouterr()
    back = read_log(out)
    # the precise products serve the labels only: the log keeps its broadcast records
    assert back.precise_orbits is None and len(back.ephemerides) == len(log.ephemerides)
    assert back.info.extra["label_sp3"] == "gbm19001.sp3"
    key = np.char.add(np.round(log.labels.t_gps_s * 1e3).astype(np.int64).astype(str), log.labels.sat_id)
    lab_key = np.char.add(np.round(back.labels.t_gps_s * 1e3).astype(np.int64).astype(str), back.labels.sat_id)
    order = np.argsort(key)
    rows = order[np.searchsorted(key[order], lab_key)]
    assert np.array_equal(key[rows], lab_key)
    y, p = log.labels.nlos[rows], back.labels.nlos
    both = (y >= 0) & (p >= 0)
    # 0.807 measured (0.786 with the broadcast records); issue 12 asks for 0.80
    assert balanced_accuracy_score(y[both], p[both]) >= 0.80
