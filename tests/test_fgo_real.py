"""``fgo-run`` on the real recordings (skipped without ../shared/data; CI requires them).

Berlin Potsdamer Platz (u-blox GPS+GLONASS, wheel odometry, no IMU): the issue asks for a best
gate at or below 10 m horizontal RMSE (libRSF's references on the same inputs: 33.3 m Gaussian,
18.4 m DCS, 11.9 m EM mixture, 4.9 m adaptive mixture). The walk (u-blox + IMU CSV, RTK
reference) must run tightly coupled with the real IMU from end to end.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from evaluation.run_cli import main
from gnss_io.convert import SideInputs, from_rinex, from_ubx
from gnss_io.log import write_log
from gnss_io.readers.imu import ImuCsvFormat


@pytest.fixture(scope="module")
def berlin_mcap(berlin_dir: Path, tmp_path_factory) -> Path:
    d = berlin_dir
    log = from_rinex(d / "Berlin_Potsdamer_Platz.obs", [d / "brdc1580.16n", d / "brdc1580.16g"],
                     SideInputs(truth=d / "ground_truth_librsf.txt", truth_time_offset_s=126641.7,
                                odometry=d / "librsf_input_preprocessed.txt"))
    p = tmp_path_factory.mktemp("berlin") / "berlin.mcap"
    write_log(p, log)
    return p


@pytest.fixture(scope="module")
def walk_mcap(walk_dir: Path, tmp_path_factory) -> Path:
    d = walk_dir
    log = from_ubx(d / "gnss_1730.ubx", (), SideInputs(truth=d / "gnss_1730_sf.pos", imu=d / "imu_1730_sf.csv",
                                                      imu_format=ImuCsvFormat(), imu_rpy_deg=(180.0, 0.0, -90.0)))
    p = tmp_path_factory.mktemp("walk") / "walk.mcap"
    write_log(p, log)
    return p


def run(log: Path, out: Path, *extra: str) -> dict:
    assert main([str(log), "--out", str(out), "--no-viewer", "--no-progress", *extra]) == 0
    return json.loads((out / "summary.json").read_text())


def test_berlin_best_gate_is_within_ten_metres(berlin_mcap, tmp_path):
    s = run(berlin_mcap, tmp_path / "raim_cauchy", "--gate", "raim", "--robust", "cauchy", "--pr-sigma", "1.0")
    assert s["epochs_fgo"] == s["epochs"]  # odometry + first fix: the smoother runs from epoch 0
    assert s["h_rmse_m"] <= 10.0
    assert s["diverged"] is False


def test_berlin_robust_kernel_beats_plain_least_squares(berlin_mcap, tmp_path):
    plain = run(berlin_mcap, tmp_path / "plain", "--gate", "passthrough")
    cauchy = run(berlin_mcap, tmp_path / "cauchy", "--gate", "passthrough", "--robust", "cauchy")
    assert cauchy["h_rmse_m"] < 0.75 * plain["h_rmse_m"]


def test_walk_runs_tightly_coupled_with_the_real_imu(walk_mcap, tmp_path):
    s = run(walk_mcap, tmp_path / "walk", "--gate", "passthrough")
    # The smoother starts once the walker moves (IMU yaw alignment) and then never stops.
    assert s["epochs_fgo"] > 0.8 * s["epochs"] and s["resets"] == 0
    traj = np.genfromtxt(tmp_path / "walk" / "trajectory.csv", delimiter=",", names=True, dtype=None,
                         encoding="utf-8")
    fgo = traj["source"] == "fgo"
    speed = np.hypot(traj["ve_mps"][fgo], traj["vn_mps"][fgo])
    # A walker: the estimated speed stays at walking pace (the IMU did not run away).
    assert np.percentile(speed, 95) < 3.0
    # The RTK reference of this sample sits ~8 m (plus 12 m in height) from every single-point
    # and smoothed solution alike (a base-position offset): only a loose absolute bound here.
    assert s["h_p50_m"] < 12.0
