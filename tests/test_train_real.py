"""Training with real labels (issue 12): weights per label source, fine-tuning, and the
predicted pseudorange error at work in the run (bias correction, de-weighting)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from fgo.config import FgoConfig
from fgo.run import run_fgo
from fgo.summary import run_errors_m
from gate.base import GateDecision, check_decision, make_gate
from gate.cli import train_main
from gate.features import FeatureSet, features_from_log
from gate.learned import MODEL_KINDS, SHIPPED_MODEL_DIR, load_model, resolve_model_path
from gate.train import parse_source_weights, row_weights, train_model
from gnss_io.metrics import error_stats_m
from gnss_io.sim.scenario import SimConfig
from gnss_io.types import LabelSource
from plumbing.errors import FgoError, InputError

torch.set_num_threads(2)
SIM, REAL = LabelSource.SIMULATOR_RAYTRACE, LabelSource.REFERENCE_RESIDUAL


@pytest.fixture(scope="module")
def deep_log(simulated):
    return simulated(SimConfig(preset="deep_urban", duration_s=90.0, seed=41, rate_hz=1.0)).log


@pytest.fixture(scope="module")
def two_sources(deep_log):
    """One simulated drive twice: as labelled, and as a 'real' log whose labels say the opposite,
    so the source with the larger weight decides what a model learns."""
    fs = features_from_log(deep_log)
    flipped = replace(fs, nlos=np.where(fs.nlos >= 0, 1 - fs.nlos, fs.nlos).astype(np.int8), sources=("real",))
    return FeatureSet.concat([fs, flipped]), fs, flipped


def _agreement(model, fs) -> float:
    p, _ = model.predict(fs)
    lab = fs.labelled
    return float(np.mean((p[lab] > 0.5) == (fs.nlos[lab] == 1)))


@pytest.mark.parametrize("kind", ["xgboost", "lstm"])
def test_the_heavier_label_source_decides(two_sources, kind):
    mixed, truth, flipped = two_sources
    params = ({"epochs": 8, "batch_size": 8, "lr": 5e-3, "hidden_size": 8, "mlp_hidden": 16} if kind == "lstm"
              else {"n_estimators": 20})
    agree = {}
    for heavy, val in ((SIM, truth), (REAL, flipped)):
        w = row_weights(mixed, [SIM, REAL], {heavy: 10.0})
        model, _ = train_model(kind, mixed, val, params=params, sample_weight=w)
        agree[heavy] = _agreement(model, truth)
    assert agree[SIM] > 0.7 and agree[REAL] < 0.3, agree


def test_row_weights_follow_the_label_source_of_each_log(two_sources):
    mixed, _, _ = two_sources
    w = row_weights(mixed, [SIM, REAL], {REAL: 2.0})
    np.testing.assert_array_equal(w, np.where(mixed.source == 1, 2.0, 1.0))
    assert row_weights(mixed, [SIM, REAL], {SIM: 1.0}) is None  # exactly the unweighted training
    with pytest.raises(InputError, match="receiver-tracking"):
        row_weights(mixed, [SIM, REAL], {LabelSource.RECEIVER_TRACKING: 2.0})


def test_source_weight_texts():
    assert parse_source_weights(["reference-residual=2.5"]) == {REAL: 2.5}
    for bad in ("real=2", "reference-residual", "reference-residual=-1", "simulator-raytrace=nan"):
        with pytest.raises(InputError, match="--source-weight"):
            parse_source_weights([bad])


def test_fine_tuning_starts_from_the_initial_network(two_sources):
    _, fs, _ = two_sources
    init = load_model("lstm")
    # a vanishing learning rate: the weights stay the shipped model's, so do its predictions
    model, _ = train_model("lstm", fs, fs, params={"epochs": 1, "lr": 1e-12}, init=init)
    p0, e0 = init.predict(fs)
    p1, e1 = model.predict(fs)
    np.testing.assert_allclose(p1, p0, atol=1e-5)
    np.testing.assert_allclose(e1, e0, atol=1e-4)
    assert model.estimator.scaler_ is init.estimator.scaler_
    assert model.estimator.hidden_size == init.estimator.hidden_size


def test_refit_scaler_normalises_by_the_new_data(two_sources):
    _, fs, _ = two_sources
    init = load_model("lstm")
    model, _ = train_model("lstm", fs, fs, params={"epochs": 1, "lr": 1e-12}, init=init, refit_scaler=True)
    assert not np.allclose(model.estimator.scaler_.mean, init.estimator.scaler_.mean)


@pytest.mark.parametrize("argv, match", [
    (["--model", "svm", "--init", "svm"], "fine-tunes a network"),
    (["--model", "lstm", "--init", "lstm", "--hidden", "16"], "--hidden"),
    (["--model", "lstm", "--refit-scaler"], "--refit-scaler"),
    (["--model", "xgboost", "--source-weight", "real=2"], "--source-weight"),
])
def test_train_cli_refuses_options_that_cannot_apply(tmp_path, capsys, argv, match):
    log = tmp_path / "x.mcap"
    log.write_bytes(b"")
    assert train_main([*argv, str(log), "-o", str(tmp_path / "m.npz")]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0]


class _LabelBiasGate:
    """Keeps everything; reports a bias per observation from the labels (for the run's maths)."""

    name = "label_bias"
    needs_labels = True

    def __init__(self, make_bias):
        self.make_bias = make_bias

    def decide(self, epoch, window, predicted) -> GateDecision:
        return GateDecision(keep=np.ones(len(epoch), dtype=bool), bias_m=self.make_bias(epoch))


def _h_rmse(log, gate, config: FgoConfig = FgoConfig()) -> float:
    err, _ = run_errors_m(run_fgo(log, gate, config), log)
    return error_stats_m(err).h_rmse_m


# Bias and extra sigma act on the pseudoranges only; a reflected signal's Doppler is wrong too
# and stays in the graph (with Doppler on, the true error as bias still leaves 9.1 m of 10.0 m
# here, the oracle's exclusion of both 1.7 m), so the pseudorange maths is tested without it.
PR_ONLY = replace(FgoConfig(), use_doppler=False)


def test_a_common_bias_goes_into_the_clock(deep_log):
    # the same bias on every satellite is a receiver clock offset: the positions do not move
    base = run_fgo(deep_log, make_gate("passthrough"))
    common = run_fgo(deep_log, _LabelBiasGate(lambda e: np.full(len(e), 7.0)))
    np.testing.assert_allclose(common.p_ecef_m, base.p_ecef_m, atol=2e-3)


def test_subtracting_the_true_error_removes_it(deep_log):
    # the labels' pseudorange error as the predicted bias: the sign the run applies must undo it
    oracle_bias = _LabelBiasGate(lambda e: np.asarray(e.label_pr_error_m, dtype=np.float64))
    assert _h_rmse(deep_log, oracle_bias, PR_ONLY) < 0.5 * _h_rmse(deep_log, make_gate("passthrough"), PR_ONLY)


def test_deweighting_by_the_true_error_helps(deep_log):
    class Deweight(_LabelBiasGate):
        def decide(self, epoch, window, predicted):
            err = np.abs(np.nan_to_num(np.asarray(epoch.label_pr_error_m, dtype=np.float64)))
            return GateDecision(keep=np.ones(len(epoch), dtype=bool), extra_sigma_m=err)

    assert _h_rmse(deep_log, Deweight(None), PR_ONLY) < 0.7 * _h_rmse(deep_log, make_gate("passthrough"), PR_ONLY)


@pytest.mark.parametrize("decision, match", [
    (GateDecision(keep=np.ones(3, dtype=bool), bias_m=np.array([0.0, np.inf, 1.0])), "infinite bias_m"),
    (GateDecision(keep=np.ones(3, dtype=bool), extra_sigma_m=np.array([0.0, -1.0, 1.0])), "extra_sigma_m"),
    (GateDecision(keep=np.ones(3, dtype=bool), bias_m=np.zeros(2)), "bias_m of shape"),
])
def test_check_decision_refuses_bad_bias_and_sigma(decision, match):
    with pytest.raises(FgoError, match=match):
        check_decision(decision, 3, "x")


def test_learned_gate_puts_its_predicted_error_to_work(deep_log):
    from epochs.stream import epoch_stream

    stream = epoch_stream(deep_log)
    ge = stream.gate_epoch(int(np.flatnonzero(stream.epoch_new_time)[10]))
    plain = make_gate("lstm").decide(ge, (), None)
    both = make_gate("lstm", threshold=1.0, deweight=2.0, correct_bias=True).decide(ge, (), None)
    assert plain.bias_m is None and plain.extra_sigma_m is None
    assert both.keep.all()
    np.testing.assert_allclose(both.extra_sigma_m, 2.0 * np.abs(both.bias_m))
    with pytest.raises(FgoError, match="predicts the pseudorange error"):
        make_gate("xgboost", correct_bias=True)


def test_shipped_real_models_say_what_they_saw():
    real = sorted(p for p in SHIPPED_MODEL_DIR.glob("*_sim_*.npz"))
    for path in real:
        assert resolve_model_path(path.stem) == path
        m = load_model(path.stem)
        sources = m.meta["training"]["sources"]
        saw_berlin = any(s.startswith("berlin") for s in sources)
        assert saw_berlin == ("berlin" in path.stem), (path.stem, sources)
    for kind in MODEL_KINDS:  # the defaults never see a real drive
        assert all(s.startswith("deep_urban") for s in load_model(kind).meta["training"]["sources"])
