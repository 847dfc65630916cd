"""fgo-train and fgo-eval: outputs, refusals, one-line errors."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from gate.cli import eval_main, train_main
from gnss_io.metrics import METRIC_KEYS
from gnss_io.log import write_log
from gnss_io.sim.scenario import SimConfig, simulate


@pytest.fixture(scope="module")
def logs(tmp_path_factory, simulated):
    """A labelled simulated drive, another one, and a copy without labels."""
    d = tmp_path_factory.mktemp("logs")
    a = simulated(SimConfig(preset="deep_urban", duration_s=90.0, seed=41, rate_hz=1.0)).log
    b = simulate(SimConfig(preset="deep_urban", duration_s=40.0, seed=42, rate_hz=1.0)).log
    write_log(d / "train.mcap", a)
    write_log(d / "test.mcap", b)
    write_log(d / "unlabelled.mcap", replace(b, labels=None))
    return d


@pytest.fixture(scope="module")
def trained(logs, tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "xgb.npz"
    cache = tmp_path_factory.mktemp("cache")
    rc = train_main(["--model", "xgboost", str(logs / "train.mcap"), "-o", str(out), "--no-progress",
                     "--cache-dir", str(cache)])
    assert rc == 0
    return out, cache


def _one_error_line(capsys, *needles):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    for n in needles:
        assert n in err[0], err[0]
    return err[0]


def test_train_writes_a_model_and_refuses_to_overwrite(trained, logs, capsys):
    out, cache = trained
    assert out.is_file()
    rc = train_main(["--model", "xgboost", str(logs / "train.mcap"), "-o", str(out), "--no-progress",
                     "--cache-dir", str(cache)])
    assert rc == 1
    _one_error_line(capsys, "fgo-train: error:", "--force")


def test_network_training_writes_loss_curves(logs, tmp_path, capsys):
    out = tmp_path / "lstm.npz"
    rc = train_main(["--model", "lstm", str(logs / "train.mcap"), "--val", str(logs / "test.mcap"), "-o", str(out),
                     "--epochs", "2", "--hidden", "8", "--no-progress", "--no-cache"])
    assert rc == 0, capsys.readouterr().err
    assert out.is_file() and (tmp_path / "lstm_loss.png").stat().st_size > 1000


def test_eval_writes_metrics_and_table(trained, logs, tmp_path, capsys):
    out, cache = trained
    rc = eval_main(["--model", str(out), str(logs / "test.mcap"), "--out", str(tmp_path / "ev"),
                    "--cache-dir", str(cache), "--importance", "--importance-repeats", "1"])
    assert rc == 0, capsys.readouterr().err
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(m)
    assert m["error_mae_m"] is None  # XGBoost predicts no error
    assert 0.5 < m["balanced_accuracy"] <= 1.0 and m["n_obs"] > 100
    assert set(m["permutation_importance"]) == {"el_rad", "az_rad", "cn0_dbhz", "ls_residual_m", "rss_m"}
    assert (tmp_path / "ev" / "importance.png").is_file()
    assert "| NLOS |" in (tmp_path / "ev" / "metrics.md").read_text()
    assert "| LOS |" in capsys.readouterr().out
    # the same folder again without --force
    rc = eval_main(["--model", str(out), str(logs / "test.mcap"), "--out", str(tmp_path / "ev"),
                    "--cache-dir", str(cache)])
    assert rc == 1
    _one_error_line(capsys, "would overwrite", "--force")


def test_eval_refuses_a_log_without_labels(trained, logs, capsys):
    out, cache = trained
    rc = eval_main(["--model", str(out), str(logs / "unlabelled.mcap"), "--cache-dir", str(cache)])
    assert rc == 1
    _one_error_line(capsys, "fgo-eval: error:", "unlabelled.mcap", "no NLOS labels")


def test_eval_refuses_a_missing_model_file(logs, tmp_path, capsys):
    rc = eval_main(["--model", str(tmp_path / "nothing.npz"), str(logs / "test.mcap")])
    assert rc == 1
    _one_error_line(capsys, "nothing.npz", "no such model file")


def test_eval_refuses_an_unknown_model_name(logs, capsys):
    rc = eval_main(["--model", "transformer9000", str(logs / "test.mcap")])
    assert rc == 1
    # the names of the shipped models (the four defaults among them) are listed
    _one_error_line(capsys, "transformer9000", "shipped models: attn_lstm, ", " lstm, ", " svm, ", " xgboost")


def test_train_refuses_a_missing_log(tmp_path, capsys):
    rc = train_main(["--model", "xgboost", str(tmp_path / "none.mcap"), "-o", str(tmp_path / "m.npz")])
    assert rc == 1
    _one_error_line(capsys, "none.mcap", "no such log file")


def test_train_refuses_options_of_another_model(logs, tmp_path, capsys):
    rc = train_main(["--model", "xgboost", str(logs / "train.mcap"), "-o", str(tmp_path / "m.npz"), "--epochs", "3"])
    assert rc == 1
    _one_error_line(capsys, "do not apply to xgboost")
    rc = train_main(["--model", "lstm", str(logs / "train.mcap"), "-o", str(tmp_path / "m.npz"), "--no-attention"])
    assert rc == 1
    _one_error_line(capsys, "attn_lstm only")


def test_train_refuses_a_log_without_labels(logs, tmp_path, capsys):
    rc = train_main(["--model", "xgboost", str(logs / "unlabelled.mcap"), "-o", str(tmp_path / "m.npz"),
                     "--no-cache"])
    assert rc == 1
    _one_error_line(capsys, "no NLOS labels")


@pytest.mark.parametrize("main", [train_main, eval_main])
def test_help_shows_examples(main, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "examples:" in capsys.readouterr().out
