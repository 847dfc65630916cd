"""Learned NLOS models: network symmetries, model files, learning on simulated data, gates, metrics."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch
from sklearn import metrics as skm
from sklearn.svm import SVC

from gate.base import GateEpoch, PredictedState, available_gates, make_gate
from gate.classical import SvmClassifier, XgbClassifier, rbf_decision_function
from gate.evaluate import metrics_table
from gnss_io.metrics import classification_metrics
from epochs.stream import epoch_stream
from gate.features import FeatureConfig, features_from_log
from gate.learned import (
    MODEL_KINDS,
    SHIPPED_MODEL_DIR,
    ModelVersionWarning,
    NlosModel,
    load_model,
    save_model,
)
from gate.nets import AttnLstmClassifier, AttnLstmNet, LstmClassifier
from plumbing.errors import FgoError, InputError, OutputExistsError
from gnss_io.sim.scenario import SimConfig, simulate
from gnss_io.types import Epoch

torch.set_num_threads(2)


@pytest.fixture(scope="module")
def drive_logs():
    """Two simulated high-rise drives (different seeds: different cities), 1 Hz."""
    return (simulate(SimConfig(preset="deep_urban", duration_s=150.0, seed=31, rate_hz=1.0)).log,
            simulate(SimConfig(preset="deep_urban", duration_s=60.0, seed=32, rate_hz=1.0)).log)


@pytest.fixture(scope="module")
def drives(drive_logs):
    return features_from_log(drive_logs[0]), features_from_log(drive_logs[1])


def _random_net(**kw) -> AttnLstmNet:
    """A network with O(1) random weights: the default initialisation makes the attention's
    effect on the output tiny, and these tests are about where information flows."""
    torch.manual_seed(0)
    net = AttnLstmNet(**kw)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.3)
    return net.eval()


def _net_outputs(net, x, g, s, n_groups, n_slots):
    with torch.inference_mode():
        logit, err = net(torch.from_numpy(x), torch.from_numpy(g), torch.from_numpy(s), n_groups, n_slots)
    return logit.numpy(), err.numpy()


def test_attention_network_is_equivariant_to_satellite_order():
    net = _random_net(hidden_size=16, n_heads=4)
    x = np.random.default_rng(1).standard_normal((9, 5, 5)).astype(np.float32)
    g, s = np.zeros(9, np.int64), np.arange(9)
    logit, err = _net_outputs(net, x, g, s, 1, 9)
    perm = np.random.default_rng(2).permutation(9)
    logit_p, err_p = _net_outputs(net, x[perm], g, s, 1, 9)
    np.testing.assert_allclose(logit_p, logit[perm], atol=1e-5)
    np.testing.assert_allclose(err_p, err[perm], atol=1e-5)
    # context matters: dropping one satellite changes the others' outputs
    logit_drop, _ = _net_outputs(net, x[:8], g[:8], s[:8], 1, 8)
    assert np.max(np.abs(logit_drop - logit[:8])) > 1e-2


def test_padding_slots_do_not_leak_into_real_satellites():
    net = _random_net(hidden_size=16, n_heads=2)
    rng = np.random.default_rng(4)
    xa = rng.standard_normal((4, 5, 5)).astype(np.float32)
    xb = rng.standard_normal((11, 5, 5)).astype(np.float32)
    alone, _ = _net_outputs(net, xa, np.zeros(4, np.int64), np.arange(4), 1, 4)
    # batched with an 11-satellite epoch: epoch a gets 7 padded slots
    x = np.concatenate([xa, xb])
    g = np.r_[np.zeros(4, np.int64), np.ones(11, np.int64)]
    s = np.r_[np.arange(4), np.arange(11)]
    both, _ = _net_outputs(net, x, g, s, 2, 11)
    np.testing.assert_allclose(both[:4], alone, atol=1e-5)


@pytest.mark.parametrize("kw", [{}, {"attention": False}, {"bilstm": False}])
def test_per_epoch_fast_path_equals_the_batched_network(kw):
    net = _random_net(hidden_size=16, n_heads=4, **kw)
    x = np.random.default_rng(8).standard_normal((13, 5, 5)).astype(np.float32)
    logit, err = _net_outputs(net, x, np.zeros(13, np.int64), np.arange(13), 1, 13)
    with torch.inference_mode():
        fast_logit, fast_err = net.forward_epoch(torch.from_numpy(x))
    np.testing.assert_allclose(fast_logit.numpy(), logit, atol=1e-5)
    np.testing.assert_allclose(fast_err.numpy(), err, atol=1e-5)


def test_ablations_change_the_architecture():
    full = AttnLstmNet(hidden_size=8, n_heads=2)
    no_att = AttnLstmNet(hidden_size=8, n_heads=2, attention=False)
    no_bi = AttnLstmNet(hidden_size=8, n_heads=2, bilstm=False)
    assert no_att.attn is None and full.attn is not None
    assert full.header.bidirectional and not no_bi.header.bidirectional
    # without attention each satellite is on its own: order and company do not matter
    x = np.random.default_rng(5).standard_normal((6, 5, 5)).astype(np.float32)
    a, _ = _net_outputs(no_att.eval(), x, np.zeros(6, np.int64), np.arange(6), 1, 6)
    b, _ = _net_outputs(no_att.eval(), x[:3], np.zeros(3, np.int64), np.arange(3), 1, 3)
    np.testing.assert_allclose(a[:3], b, atol=1e-6)


def test_attention_network_learns_nlos_on_an_unseen_simulated_drive(drives):
    train, test = drives
    est = AttnLstmClassifier(hidden_size=16, mlp_hidden=32, epochs=12, batch_size=8, lr=3e-3, seed=0)
    est.fit(train.X, train.nlos, groups=train.group, error_m=train.pr_error_m)
    assert est.history_["train_loss"][-1] < 0.6 * est.history_["train_loss"][0]
    p = est.predict_proba(test.X, groups=test.group)[:, 1]
    m = classification_metrics(test.nlos, p)
    # another city: C/N0, residuals and geometry still separate NLOS (a constant answer: 0.5)
    assert m["balanced_accuracy"] > 0.85, m
    # the error head learns the scale: NLOS delays are metres to tens of metres
    e = est.predict_error_m(test.X, groups=test.group)
    ok = np.isfinite(test.pr_error_m)
    assert np.mean(np.abs(e[ok] - test.pr_error_m[ok])) < np.mean(np.abs(test.pr_error_m[ok]))


def _fitted(kind, fs):
    lab = fs.labelled
    if kind == "attn_lstm":
        est = AttnLstmClassifier(hidden_size=8, mlp_hidden=8, epochs=1, batch_size=16)
    elif kind == "lstm":
        est = LstmClassifier(hidden_size=8, mlp_hidden=8, epochs=1, batch_size=16)
    elif kind == "svm":
        est = SvmClassifier(max_train_samples=600, calibration_samples=300)
    else:
        est = XgbClassifier(n_estimators=10)
    X, y, g, e = (fs.X, fs.nlos, fs.group, fs.pr_error_m) if kind in ("attn_lstm", "lstm") else \
        (fs.X[lab], fs.nlos[lab], fs.group[lab], fs.pr_error_m[lab])
    est.fit(X, y, groups=g, error_m=e)
    return NlosModel(kind, est, fs.config, {"training": {"note": "test"}})


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_model_file_round_trip(tmp_path, drives, kind):
    fs = drives[1]
    model = _fitted(kind, fs)
    path = save_model(model, tmp_path / f"{kind}.npz")
    with pytest.raises(OutputExistsError):
        save_model(model, path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelVersionWarning)
        back = load_model(path)
    assert back.kind == kind and back.features == fs.config
    p0, e0 = model.predict(fs)
    p1, e1 = back.predict(fs)
    np.testing.assert_allclose(p1, p0, rtol=1e-6, atol=1e-7)
    if e0 is None:
        assert e1 is None
    else:
        np.testing.assert_allclose(e1, e0, rtol=1e-6, atol=1e-6)
    meta = back.meta
    assert meta["versions"]["fgo_toolkit"] and meta["versions"]["numpy"] == np.__version__
    assert meta["features"]["n_steps"] == 5 and meta["training"]["note"] == "test"


def test_loading_a_model_from_another_version_warns(tmp_path, drives):
    path = save_model(_fitted("xgboost", drives[1]), tmp_path / "x.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["__meta__"]))
    meta["versions"]["fgo_toolkit"] = "0.0.1"
    arrays["__meta__"] = np.array(json.dumps(meta))
    np.savez(path, **arrays)
    with pytest.warns(ModelVersionWarning, match="0.0.1"):
        load_model(path)


def test_a_file_that_is_no_model_is_refused(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    with pytest.raises(InputError, match="not an fgo NLOS model"):
        load_model(bad)
    with pytest.raises(InputError, match="no such model file"):
        load_model(tmp_path / "missing.npz")


def test_numpy_svm_decision_equals_scikit_learn():
    rng = np.random.default_rng(7)
    X = rng.standard_normal((300, 6))
    y = (X[:, 0] + 0.5 * X[:, 1] ** 2 > 0.3).astype(int)
    svc = SVC(C=1.0, kernel="rbf", gamma="scale").fit(X, y)
    f = rbf_decision_function(X, svc.support_vectors_, svc.dual_coef_.ravel(), float(svc.intercept_[0]),
                              float(svc._gamma), chunk_rows=64)
    np.testing.assert_allclose(f, svc.decision_function(X), rtol=1e-9, atol=1e-9)


def test_balanced_svm_trains_on_equal_classes(drives):
    fs = drives[0]
    lab = fs.labelled
    est = SvmClassifier(balanced=True, max_train_samples=100000).fit(fs.X[lab], fs.nlos[lab])
    n_min = min(np.sum(fs.nlos == 1), np.sum(fs.nlos == 0))
    assert est.fit_info_["n_train_rows"] == 2 * n_min


def test_metrics_equal_scikit_learn_on_a_table():
    rng = np.random.default_rng(11)
    y = rng.choice([-1, 0, 1], size=500, p=[0.1, 0.5, 0.4])
    p = np.clip(0.6 * (y == 1) + rng.normal(0.2, 0.3, 500), 0, 1)
    m = classification_metrics(y, p, threshold=0.5)
    lab = y >= 0
    yt, yp = y[lab], (p[lab] > 0.5).astype(int)
    assert m["n_obs"] == lab.sum()
    assert m["nlos_precision"] == pytest.approx(skm.precision_score(yt, yp, pos_label=1))
    assert m["nlos_recall"] == pytest.approx(skm.recall_score(yt, yp, pos_label=1))
    assert m["nlos_f1"] == pytest.approx(skm.f1_score(yt, yp, pos_label=1))
    assert m["los_precision"] == pytest.approx(skm.precision_score(yt, yp, pos_label=0))
    assert m["los_recall"] == pytest.approx(skm.recall_score(yt, yp, pos_label=0))
    assert m["los_f1"] == pytest.approx(skm.f1_score(yt, yp, pos_label=0))
    assert m["accuracy"] == pytest.approx(skm.accuracy_score(yt, yp))
    assert m["balanced_accuracy"] == pytest.approx(skm.balanced_accuracy_score(yt, yp))
    table = metrics_table([("toy", m)])
    assert "| toy | LOS |" in table and "| | NLOS |" in table


def test_constant_nlos_answer_scores_half_balanced_accuracy():
    y = np.array([1] * 59 + [0] * 41)
    m = classification_metrics(y, np.ones(100))
    assert m["nlos_f1"] == pytest.approx(2 * 0.59 / 1.59)  # the 0.74 of the Berlin set
    assert m["balanced_accuracy"] == pytest.approx(0.5)
    assert m["los_precision"] == 0.0 and m["los_recall"] == 0.0


def _gate_epoch(n: int, rng) -> GateEpoch:
    sat = np.array([f"G{k + 1:02d}" for k in range(n)])
    nan = np.full(n, np.nan)
    ep = Epoch(1.4e9, sat, np.full(n, "1C"), np.full(n, 1575.42e6), np.full(n, 2.2e7), nan, nan,
               rng.uniform(25, 50, n), nan, nan, nan, nan, np.zeros(n, np.int32))
    return GateEpoch(epoch=ep, index=0, obs_row=np.arange(n), clock_system=np.full(n, "G"),
                     sat_p_ecef_m=np.zeros((n, 3)), sat_v_ecef_mps=np.zeros((n, 3)), sat_clk_s=np.zeros(n),
                     sat_clk_drift_sps=np.zeros(n), el_rad=rng.uniform(0.2, 1.5, n), az_rad=rng.uniform(0, 6.2, n),
                     pr_corrected_m=np.full(n, 2.2e7), pr_sigma_m=np.full(n, 3.0),
                     ls_residual_m=rng.normal(0, 10, n), spp_p_ecef_m=np.zeros(3))


@pytest.mark.parametrize("kind", ["attn_lstm", "xgboost"])
def test_learned_gate_decides_from_its_model(tmp_path, drives, kind):
    assert set(MODEL_KINDS) <= set(available_gates())
    path = save_model(_fitted(kind, drives[1]), tmp_path / f"{kind}.npz")
    gate = make_gate(kind, model=str(path), threshold=0.3, min_sigma_m=1.5)
    assert gate.window_s == pytest.approx(FeatureConfig().window_s) and not gate.needs_labels
    ge = _gate_epoch(12, np.random.default_rng(0))
    d = gate.decide(ge, (), PredictedState.unknown(ge.t_gps_s))
    assert d.keep.shape == (12,) and d.keep.dtype == bool
    np.testing.assert_array_equal(d.keep, ~(d.p_nlos > 0.3))
    if kind == "attn_lstm":
        assert np.all(d.sigma_m >= 1.5)
    else:
        assert d.sigma_m is None
    empty = gate.decide(_gate_epoch(0, np.random.default_rng(0)), (), PredictedState.unknown(1.4e9))
    assert empty.keep.shape == (0,)


@pytest.mark.parametrize("kind", ["attn_lstm", "svm"])
def test_gate_run_over_a_drive_equals_whole_log_predictions(tmp_path, drives, drive_logs, kind):
    """The per-epoch path (window of GateEpochs, cached stacking, traced network) gives the
    predictions of the batched whole-log path, epoch by epoch."""
    fs = drives[1]
    model = _fitted(kind, fs)
    gate = make_gate(kind, model=str(save_model(model, tmp_path / f"{kind}.npz")))
    p_all, _ = model.predict(fs)
    window = []
    stream = epoch_stream(drive_logs[1])
    for ge in map(stream.gate_epoch, np.flatnonzero(stream.epoch_solved & stream.epoch_new_time).tolist()):
        d = gate.decide(ge, tuple(window), PredictedState.unknown(ge.t_gps_s))
        rows = np.flatnonzero(fs.group == ge.index)
        np.testing.assert_allclose(d.p_nlos, p_all[rows], atol=2e-5)
        window = [w for w in window + [ge] if w.t_gps_s >= ge.t_gps_s - gate.window_s]


def test_gate_refuses_a_model_of_another_kind(tmp_path, drives):
    path = save_model(_fitted("xgboost", drives[1]), tmp_path / "x.npz")
    with pytest.raises(FgoError, match="xgboost"):
        make_gate("svm", model=str(path))


def test_shipped_models_are_small_and_load():
    files = sorted(SHIPPED_MODEL_DIR.glob("*.npz"))
    assert {f.stem for f in files} >= set(MODEL_KINDS), "shipped models missing (examples/train_models.py)"
    assert sum(f.stat().st_size for f in files) <= 10 * 1024 * 1024
    for f in files:
        m = load_model(f)
        assert m.meta["training"]["sources"], f
        if f.stem in MODEL_KINDS:  # the defaults are sim-only; *_sim_hk* (tests/test_train_real.py) saw real drives
            assert all(s.startswith("deep_urban") for s in m.meta["training"]["sources"])


@pytest.mark.parametrize("kind", ["attn_lstm", "lstm"])
def test_onnx_epoch_path_equals_the_torch_network(tmp_path, drives, kind):
    """The model file carries the per-epoch ONNX graph; the gate runs it with ONNX Runtime,
    and it gives the torch network's outputs on real simulated epochs (float32 round-off)."""
    path = save_model(_fitted(kind, drives[1]), tmp_path / f"{kind}.npz")
    model = load_model(path)
    est = model.estimator
    assert est.onnx_epoch_ is not None
    assert est.compile_epoch_path() == "onnxruntime"
    fs = drives[0]
    for g in np.unique(fs.group)[::25]:
        Z = est.scaler_(fs.X[fs.group == g])
        p, e = est.predict_epoch(Z)
        with torch.inference_mode():
            logit, err = est.net_.forward_epoch(torch.from_numpy(Z))
        np.testing.assert_allclose(p, torch.sigmoid(logit).numpy(), atol=1e-5)
        np.testing.assert_allclose(e, err.numpy() * est.error_scale_m, atol=1e-4)


def test_a_model_file_without_the_onnx_graph_still_gets_the_fast_path(tmp_path, drives):
    path = save_model(_fitted("lstm", drives[1]), tmp_path / "lstm.npz")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "onnx_epoch"}
    np.savez(tmp_path / "old.npz", **arrays)
    est = load_model(tmp_path / "old.npz").estimator
    assert est.onnx_epoch_ is None
    assert est.compile_epoch_path() == "onnxruntime"  # exported at load instead


def test_a_gate_model_is_read_once_per_file_version(tmp_path, drives):
    # every gate on the same file shares one read model; a file rewritten since is read again
    path = save_model(_fitted("xgboost", drives[1]), tmp_path / "x.npz")
    a = load_model(path, inference_only=True)
    assert load_model(path, inference_only=True) is a
    assert load_model(path) is not a  # the full estimator (fgo-train --init changes it) is never shared
    save_model(_fitted("svm", drives[1]), path, force=True)
    b = load_model(path, inference_only=True)
    assert b is not a and b.kind == "svm"
