"""``fgo-run`` end to end on simulated logs: accuracy, gate ordering, outputs, Rerun, errors."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from evaluation.run_cli import main
from epochs.stream import epoch_stream
from fgo.run import run_fgo
from fgo.config import FgoConfig
from fgo.summary import run_errors_m
from gnss_io.metrics import divergence, error_stats_m
from gnss_io.reference import truth_point
from gate.base import make_gate
from gnss_io.log import write_log
from gnss_io.sim.scenario import SimConfig, simulate


@pytest.fixture(scope="module")
def open_sky_log():
    return simulate(SimConfig(preset="open_sky", duration_s=30.0, seed=2)).log


@pytest.fixture(scope="module")
def deep_log():
    return simulate(SimConfig(preset="deep_urban", duration_s=40.0, seed=2)).log


@pytest.fixture(scope="module")
def open_sky_file(open_sky_log, tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("logs") / "open_sky.mcap"
    write_log(p, open_sky_log)
    return p


def h_rmse(log, gate: str, config: FgoConfig = FgoConfig()) -> float:
    result = run_fgo(log, make_gate(gate), config)
    err, _ = run_errors_m(result, log)
    return error_stats_m(err).h_rmse_m


def test_open_sky_with_imu_meets_the_accuracy_target(open_sky_log):
    # Line-of-sight code noise ~1 m (the simulator's), tightly coupled with a MEMS IMU: the
    # issue's target is 1.5 m horizontal RMSE.
    assert h_rmse(open_sky_log, "passthrough") <= 1.5


def test_oracle_beats_passthrough_in_deep_urban(deep_log):
    # ~30 % NLOS with errors of tens of metres: removing exactly those must clearly help.
    assert h_rmse(deep_log, "oracle") < 0.5 * h_rmse(deep_log, "passthrough")


def test_labels_align_with_observations(deep_log):
    stream = epoch_stream(deep_log)
    nlos, err = stream.nlos, stream.label_pr_error_m
    assert (nlos >= 0).mean() > 0.9  # the simulator labels nearly every candidate
    assert np.nanmean(np.abs(err[nlos == 1])) > 3 * np.nanmean(np.abs(err[nlos == 0]))


def test_cli_writes_results_with_the_summary_keys(open_sky_file, tmp_path):
    out = tmp_path / "out"
    assert main(["--gate", "passthrough", str(open_sky_file), "--out", str(out), "--no-viewer", "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("gate", "epochs", "wall_s", "epochs_per_s", "realtime_factor", "n_obs", "n_excluded",
                "h_rmse_m", "h_p50_m", "h_p95_m", "h_max_m", "diverged"):
        assert key in summary, key
    assert summary["gate"] == "passthrough" and summary["diverged"] is False
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert len(rows) == 1 + summary["epochs"]
    assert (out / "excluded.csv").read_text().splitlines()[0].startswith("gps_week,gps_tow_s,sat_id")


def test_cli_refuses_to_overwrite(open_sky_file, tmp_path, capsys):
    out = tmp_path / "out"
    args = ["--gate", "passthrough", str(open_sky_file), "--out", str(out), "--no-viewer", "--no-progress"]
    assert main(args) == 0
    assert main(args) == 1
    assert "--force" in capsys.readouterr().err


def test_cli_saves_a_rerun_recording(open_sky_file, tmp_path):
    from rerun.chunk import RrdReader

    rrd = tmp_path / "run.rrd"
    assert main(["--gate", "passthrough", str(open_sky_file), "--save", str(rrd), "--no-progress"]) == 0
    paths = {c.entity_path for c in RrdReader(rrd).stream().to_chunks()}
    for entity in ("/map/passthrough/position", "/enu/passthrough/position", "/sky/passthrough/used",
                   "/error/passthrough", "/map/reference/position"):
        assert entity in paths, entity
    assert not any(p.startswith("/p_nlos/") for p in paths)  # passthrough has no p(NLOS)


def test_rerun_recording_shows_the_learned_gates_p_nlos(open_sky_file, open_sky_log, tmp_path):
    from rerun.chunk import RrdReader

    rrd = tmp_path / "attn.rrd"
    assert main(["--gate", "attn_lstm", str(open_sky_file), "--save", str(rrd), "--no-progress"]) == 0
    paths = {c.entity_path for c in RrdReader(rrd).stream().to_chunks()}
    sats = {p.removeprefix("/p_nlos/attn_lstm/") for p in paths if p.startswith("/p_nlos/attn_lstm/")}
    # one series per satellite the gate was asked about: a subset of the log's, most of them
    logged = set(np.unique(open_sky_log.obs.sat_id).tolist())
    assert sats and sats <= logged and len(sats) >= len(logged) // 2


@pytest.mark.parametrize("argv, message", [
    (["--gate", "passthrough", "missing.mcap"], "no such file"),
    (["--gate", "no_such_gate", "LOG"], "known gates: "),
    (["--gate", "passthrough", "LOG", "--lag", "-1"], "--lag"),
    (["--gate", "raim", "LOG", "--gate-arg", "p_false_alarm"], "KEY=VALUE"),
])
def test_cli_bad_input_is_one_error_line(argv, message, open_sky_file, capsys):
    argv = [str(open_sky_file) if a == "LOG" else a for a in argv] + ["--no-viewer", "--no-progress"]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fgo-run: error:") and message in err[0]


def test_oracle_on_a_log_without_labels_is_refused(open_sky_log, tmp_path, capsys):
    p = tmp_path / "nolabels.mcap"
    write_log(p, replace(open_sky_log, labels=None))
    assert main(["--gate", "oracle", str(p), "--no-viewer", "--no-progress"]) == 1
    assert "labels" in capsys.readouterr().err


def test_log_without_ephemerides_is_refused(open_sky_log, tmp_path, capsys):
    p = tmp_path / "noeph.mcap"
    write_log(p, replace(open_sky_log, ephemerides=()))
    assert main(["--gate", "passthrough", str(p), "--no-viewer", "--no-progress"]) == 1
    assert "ephemerides" in capsys.readouterr().err


def test_simulated_truth_is_the_body_origin(open_sky_log):
    assert truth_point(open_sky_log) == "body"


@pytest.mark.parametrize("errors, diverged, longest", [
    ([5, 5, 5, 5, 5, 5, 5, 5], False, 0.0),          # never above 30 m
    ([5, 40, 40, 5, 5, 5, 5, 5], False, 2.0),        # 2 s excursion: a jump, not a divergence
    ([5, 40, 40, 40, 40, 5, 5, 5], True, 4.0),       # 4 s > 3 s
    ([5, 40, 40, np.nan, 40, 40, 5, 5], False, 2.0),  # a gap in the reference splits excursions
    ([5, 5, 5, 5, 5, 40, 40, 40], False, 3.0),       # runs to the end: 3 s is not more than 3 s
])
def test_divergence_definition(errors, diverged, longest):
    t = 1000.0 + np.arange(len(errors), dtype=float)  # 1 Hz
    d = divergence(t, np.array(errors, dtype=float))
    assert d.diverged is diverged and d.longest_s == pytest.approx(longest)


def test_without_out_or_save_results_and_recording_go_beside_the_log(open_sky_log, tmp_path, capsys):
    # Issue 13: the headline command used to print a table, warn about a missing display and save nothing.
    log = tmp_path / "drive.mcap"
    write_log(log, open_sky_log)
    assert main(["--gate", "passthrough", str(log), "--no-progress"]) == 0
    out = tmp_path / "drive_passthrough"
    assert sorted(p.name for p in out.iterdir()) == ["excluded.csv", "recording.rrd", "summary.json", "trajectory.csv"]
    assert str(out / "recording.rrd") in capsys.readouterr().err
    before = (out / "trajectory.csv").read_bytes()
    assert main(["--gate", "passthrough", str(log), "--no-progress"]) == 1  # never overwritten without --force
    assert "--force" in capsys.readouterr().err
    assert (out / "trajectory.csv").read_bytes() == before


def test_default_output_folder_names_log_and_gate():
    from evaluation.run_cli import default_output_dir

    assert default_output_dir(Path("/d/berlin.mcap"), "attn_lstm") == Path("/d/berlin_attn_lstm")
    assert default_output_dir(Path("berlin.mcap"), "examples.custom_gate:MyGate") == Path("berlin_examples.custom_gate_MyGate")
