"""The smoother on data that starves it (issue 10): it completes, says what happened, recovers.

One simulated urban drive (90 s at 1 Hz, GPS + Galileo + ..., MEMS IMU) is damaged with numpy
the way real receivers damage logs: a 20 s outage (epochs without observations), a longer one,
2-satellite epochs, no Doppler, a 1 ms receiver clock jump (299,792 m on every pseudorange),
GPS only, a duplicated epoch, a satellite seen for one epoch, and all of them at once. Each
run must complete (library and ``evaluation.run_cli.main``), report the counts the damage implies, and
come back to the undamaged run's accuracy once the damage is over.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from evaluation.run_cli import main
from fgo.run import run_fgo
from fgo.config import FgoConfig, SmootherConfig, SolverKind
from fgo.engines import FixedLagEngine, SmootherFailure
from fgo.summary import run_errors_m, summarize
from gate.base import make_gate
from gnss_io.log import write_log
from gnss_io.sim.scenario import SimConfig, simulate
from gnss_io.sim.trajectory import DriveParams
from gnss_io.types import OBS_COLUMNS, SPEED_OF_LIGHT_MPS, GnssLog, ObservationTable

# Once GNSS is back (5 s after the damage ends, i.e. the smoother has re-converged within its
# lag) the damaged run must be as good as the undamaged one up to one zenith pseudorange sigma
# (ObservationNoise.pr_sigma_zenith_m = 3 m): the damage may not leave a lasting bias.
RECOVERY_M = 3.0
OUTAGE = (30.0, 20.0)  # start (s after the first epoch) and length of the outage


# --------------------------------------------------------------------------- damage

def _epoch_of_row(obs: ObservationTable) -> np.ndarray:
    return np.repeat(np.arange(obs.n_epochs), np.diff(obs.epoch_start))


def _rel_s(obs: ObservationTable) -> np.ndarray:
    return obs.epoch_t_gps_s - obs.epoch_t_gps_s[0]


def _with_columns(log: GnssLog, **cols) -> GnssLog:
    o = log.obs
    all_cols = {c: cols.get(c, getattr(o, c)) for c in OBS_COLUMNS}
    return replace(log, obs=ObservationTable(o.epoch_t_gps_s, o.epoch_start, **all_cols))


def outage(log: GnssLog, start_s: float, length_s: float) -> GnssLog:
    """Epochs in [start, start + length) keep their time but lose every observation."""
    rel = _rel_s(log.obs)[_epoch_of_row(log.obs)]
    return replace(log, obs=log.obs.select(~((rel >= start_s) & (rel < start_s + length_s))))


def few_satellites(log: GnssLog, start_s: float, length_s: float, n: int) -> GnssLog:
    """Epochs in the interval keep the observations of their first ``n`` satellites only."""
    o = log.obs
    e = _epoch_of_row(o)
    rel = _rel_s(o)[e]
    rank = np.zeros(o.n_obs, dtype=np.int64)
    for i in range(o.n_epochs):  # test set-up, 90 epochs
        a, b = o.epoch_start[i], o.epoch_start[i + 1]
        rank[a:b] = np.unique(o.sat_id[a:b], return_inverse=True)[1]
    inside = (rel >= start_s) & (rel < start_s + length_s)
    return replace(log, obs=o.select(~inside | (rank < n)))


def no_doppler(log: GnssLog) -> GnssLog:
    return _with_columns(log, doppler_hz=np.full(log.obs.n_obs, np.nan))


def clock_jump(log: GnssLog, from_s: float, jump_s: float = 1e-3) -> GnssLog:
    """A receiver clock step: every pseudorange from ``from_s`` on grows by c·jump."""
    rel = _rel_s(log.obs)[_epoch_of_row(log.obs)]
    return _with_columns(log, pr_m=log.obs.pr_m + np.where(rel >= from_s, SPEED_OF_LIGHT_MPS * jump_s, 0.0))


def gps_only(log: GnssLog) -> GnssLog:
    return replace(log, obs=log.obs.select(np.char.startswith(log.obs.sat_id.astype(str), "G")))


def duplicate_epoch(log: GnssLog, i: int) -> GnssLog:
    """Epoch ``i`` written twice (same time, same observations), as some loggers do."""
    o = log.obs
    a, b = int(o.epoch_start[i]), int(o.epoch_start[i + 1])
    order = np.concatenate([np.arange(b), np.arange(a, b), np.arange(b, o.n_obs)])
    t = np.insert(o.epoch_t_gps_s, i + 1, o.epoch_t_gps_s[i])
    start = np.insert(o.epoch_start, i + 1, b) + np.r_[np.zeros(i + 2, dtype=np.int64),
                                                        np.full(o.n_epochs - i, b - a, dtype=np.int64)]
    cols = {c: getattr(o, c)[order] for c in OBS_COLUMNS}
    return replace(log, obs=ObservationTable(t, start.astype(np.int64), **cols))


def one_epoch_satellite(log: GnssLog, i: int) -> tuple[GnssLog, str]:
    """One satellite of epoch ``i`` removed from every other epoch: seen once."""
    o = log.obs
    sat = str(o.sat_id[o.epoch_start[i]])
    e = _epoch_of_row(o)
    return replace(log, obs=o.select((o.sat_id != sat) | (e == i))), sat


def everything(log: GnssLog) -> GnssLog:
    """All damages at once (GPS only, no Doppler, outage, 2 satellites, jump, duplicate)."""
    d = outage(gps_only(no_doppler(log)), *OUTAGE)
    d = few_satellites(d, 55.0, 10.0, 2)
    d = clock_jump(d, 70.0)
    return duplicate_epoch(d, 80)


# --------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="session")
def drive() -> GnssLog:
    return simulate(SimConfig(preset="urban", duration_s=90.0, seed=3, rate_hz=1.0)).log


@pytest.fixture(scope="session")
def reference(drive):
    """Horizontal error (E,) of the undamaged run per gate and motion model."""
    cache: dict[tuple[str, bool], np.ndarray] = {}

    def get(gate: str = "passthrough", imu: bool = True) -> np.ndarray:
        if (gate, imu) not in cache:
            cache[gate, imu] = run_errors_m(run_fgo(drive, make_gate(gate), FgoConfig(use_imu=imu)), drive)[0]
        return cache[gate, imu]
    return get


def run(log: GnssLog, gate: str = "passthrough", config: FgoConfig = FgoConfig()):
    result = run_fgo(log, make_gate(gate), config)
    return result, summarize(result, log).to_dict(), run_errors_m(result, log)[0]


def after(rel_s: np.ndarray, t_s: float) -> np.ndarray:
    return rel_s >= t_s


# --------------------------------------------------------------------------- cases

@pytest.mark.parametrize("imu", [True, False], ids=["imu", "constant_velocity"])
def test_outage_epochs_are_predicted_and_the_run_recovers(drive, reference, imu):
    log = outage(drive, *OUTAGE)
    result, s, err = run(log, config=FgoConfig(use_imu=imu))
    rel = _rel_s(log.obs)
    gap = (rel >= OUTAGE[0]) & (rel < sum(OUTAGE))
    assert np.all(result.status[gap] == "predicted")
    assert s["epochs_predicted"] == int(gap.sum()) == 20
    assert s["epochs_predicted_why"] == {"no_satellites": 20, "all_excluded": 0}
    assert s["smoother_resets"] == 0 and s["restarts_after_outage"] == 0
    back = after(rel, sum(OUTAGE) + 5.0)
    assert np.max(np.abs(err[back] - reference("passthrough", imu)[back])) < RECOVERY_M


def test_outage_longer_than_max_prediction_restarts_from_a_fix(drive, reference):
    # 45 s without observations from t = 30 s; max_prediction_s = 30: epochs 30-59 s are
    # predicted (the last GNSS factor was at 29 s), 60-74 s have no estimate, and the
    # smoother restarts from the single-point fix at 75 s.
    log = outage(drive, 30.0, 45.0)
    result, s, err = run(log)
    assert s["epochs_predicted"] == 30
    assert s["epochs_skipped"].get("no_satellites") == 15 and s["epochs_none"] == 15
    assert s["restarts_after_outage"] == 1 and s["epochs_restart"] == 1
    rel = _rel_s(log.obs)
    assert result.status[np.flatnonzero(rel == 75.0)[0]] == "restart"
    back = after(rel, 80.0)
    assert np.max(np.abs(err[back] - reference()[back])) < RECOVERY_M


def test_two_satellite_epochs_still_add_their_factors(drive, reference, gate="raim"):
    log = few_satellites(drive, *OUTAGE, n=2)
    result, s, err = run(log, gate)
    rel = _rel_s(log.obs)
    inside = (rel >= OUTAGE[0]) & (rel < sum(OUTAGE))
    assert np.all(result.n_candidates[inside] <= 2)
    assert s["epochs_predicted"] == 0 and s["smoother_resets"] == 0
    assert np.all(result.status[inside] == "fgo")
    back = after(rel, sum(OUTAGE) + 5.0)
    assert np.max(np.abs(err[back] - reference(gate)[back])) < RECOVERY_M


@pytest.mark.parametrize("gate", ["passthrough", "raim"])
def test_one_millisecond_clock_jump_is_detected_and_absorbed(drive, reference, gate):
    log = clock_jump(drive, 45.0)
    result, s, err = run(log, gate)
    assert s["clock_jumps"] == 1 and s["smoother_resets"] == 0
    rel = _rel_s(log.obs)
    # The gate saw the re-initialised clock: it did not throw away the epochs after the jump.
    assert np.array_equal(result.n_kept[rel >= 45.0] > 0, result.n_candidates[rel >= 45.0] > 0)
    back = after(rel, 45.0)
    assert np.max(np.abs(err[back] - reference(gate)[back])) < RECOVERY_M


@pytest.mark.parametrize("imu", [True, False], ids=["imu", "constant_velocity"])
def test_clock_jump_without_a_single_point_fix(drive, reference, imu):
    # The jump falls inside 10 s of 3-satellite epochs (GPS only: no fix, so no single-point
    # clock): it is found from the common-mode residual, exactly once. (Before: the unsolved
    # epochs' zero clocks were taken as fixes, the jump went unseen, and the run either
    # aborted with an indeterminate system or ended kilometres off.)
    log = clock_jump(few_satellites(gps_only(drive), 40.0, 10.0, 3), 45.0)
    result, s, err = run(log, config=FgoConfig(use_imu=imu))
    assert s["clock_jumps"] == 1 and s["smoother_resets"] == 0 and s["restarts_after_divergence"] == 0
    rel = _rel_s(log.obs)
    assert np.nanmax(err[after(rel, 40.0)]) < 2 * RECOVERY_M


def test_large_receiver_clock_is_not_a_jump_at_epochs_without_a_fix(drive):
    # u-blox clocks sit anywhere within ±0.5 ms (150 km) and drift; a constant 0.3 ms offset
    # on every pseudorange, with 3-satellite epochs (no fix) in between, is no jump.
    log = few_satellites(clock_jump(gps_only(drive), 0.0, 3e-4), 40.0, 10.0, 3)
    _result, s, _err = run(log)
    assert s["clock_jumps"] == 0 and s["h_rmse_m"] < 5.0


def test_without_doppler_the_imu_smoother_still_starts(drive):
    # No Doppler: no single-point velocity; the start heading comes from positions 5 s apart.
    result, s, _err = run(no_doppler(drive))
    assert s["epochs_fgo_any"] >= s["epochs"] - 15  # started within 15 s (5 s baseline + speed)
    assert s["h_rmse_m"] < 5.0  # urban code noise with an IMU: a few metres


def test_dopplers_missing_on_some_rows_are_dropped_alone(drive, monkeypatch):
    # Receivers leave Doppler out on some signals: those epochs keep their pseudoranges and lose
    # only those Doppler rows. run_fgo checks the rows of the whole log at once and skips the
    # per-epoch check for epochs found clean; the same run checked epoch by epoch (as before
    # that shortcut) must give the same bits.
    import fgo.run as fgo_run

    dop = drive.obs.doppler_hz.copy()
    dop[::7] = np.nan
    log = _with_columns(drive, doppler_hz=dop)
    fast = run_fgo(log, make_gate("raim"), FgoConfig())
    monkeypatch.setattr(fgo_run, "_clean_epochs", lambda stream, sigma: np.zeros(stream.n_epochs, dtype=bool))
    slow = run_fgo(log, make_gate("raim"), FgoConfig())
    assert np.array_equal(fast.p_ecef_m, slow.p_ecef_m, equal_nan=True)
    assert np.array_equal(fast.keep, slow.keep)


def test_gps_only_log(drive):
    result, s, _err = run(gps_only(drive))
    assert s["systems"] == ["G"] and s["epochs_fgo"] > 0.8 * s["epochs"]


def test_duplicated_epoch_is_skipped_and_copies_its_twin(drive):
    log = duplicate_epoch(drive, 40)
    result, s, _err = run(log)
    assert log.obs.n_epochs == drive.obs.n_epochs + 1
    assert s["epochs_duplicate"] == 1 and s["epochs_skipped"].get("duplicate_time") == 1
    assert result.status[41] == "duplicate"
    assert np.array_equal(result.p_ecef_m[41], result.p_ecef_m[40])


def test_satellite_seen_for_one_epoch(drive, reference):
    log, sat = one_epoch_satellite(drive, 50)
    assert int(np.sum(log.obs.sat_id == sat)) == int(np.sum(drive.obs.sat_id[drive.obs.epoch_start[50]:
                                                                             drive.obs.epoch_start[51]] == sat))
    result, s, err = run(log)
    assert s["epochs_predicted"] == 0 and s["smoother_resets"] == 0
    assert np.nanmax(np.abs(err - reference())) < RECOVERY_M


def test_constellations_that_appear_and_disappear(drive, reference):
    # Galileo lost after 30 s, BeiDou only from 50 s, GLONASS missing 20-60 s: the clock keys
    # of the absent systems stay tied by the clock model (no indeterminate system, no reset).
    o = drive.obs
    rel = _rel_s(o)[_epoch_of_row(o)]
    system = o.sat_id.astype("<U1")
    gone = (((system == "E") & (rel >= 30.0)) | ((system == "C") & (rel < 50.0))
            | ((system == "R") & (rel >= 20.0) & (rel < 60.0)))
    log = replace(drive, obs=o.select(~gone))
    result, s, err = run(log)
    assert s["smoother_resets"] == 0 and s["epochs_predicted"] == 0
    assert np.nanmax(np.abs(err - reference())) < RECOVERY_M


def test_gtsam_failure_is_recovered_locally(drive, reference, monkeypatch):
    # An indeterminate system reported by ISAM2 at the 30th update: the smoother restarts
    # there from its prediction and the run goes on.
    real_update = FixedLagEngine.update
    calls = {"n": 0}

    def failing_update(self, epochs, graph, values, **kw):
        calls["n"] += 1
        if calls["n"] == 30:
            raise SmootherFailure("GTSAM update failed: Indeterminant linear system detected (injected)")
        return real_update(self, epochs, graph, values, **kw)

    monkeypatch.setattr(FixedLagEngine, "update", failing_update)
    result, s, err = run(drive)
    assert s["smoother_resets"] == 1 and s["epochs_reset"] == 1
    rel = _rel_s(drive.obs)
    i_reset = int(np.flatnonzero(result.status == "reset")[0])
    back = after(rel, rel[i_reset] + 5.0)
    assert np.max(np.abs(err[back] - reference()[back])) < RECOVERY_M


@pytest.mark.parametrize("gate", ["passthrough", "raim"])
def test_everything_at_once_through_the_command_line(drive, tmp_path, gate):
    log = everything(drive)
    path = tmp_path / "starved.mcap"
    write_log(path, log)
    out = tmp_path / "out"
    assert main([str(path), "--gate", gate, "--out", str(out), "--no-viewer", "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["epochs"] == drive.obs.n_epochs + 1  # the duplicate
    assert s["clock_jumps"] == 1 and s["epochs_duplicate"] == 1
    assert s["epochs_predicted_why"]["no_satellites"] == 20
    total = sum(s[f"epochs_{k}"] for k in ("fgo", "predicted", "reset", "restart", "spp", "duplicate", "none"))
    assert total == s["epochs"]
    rows = np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert int(np.sum(rows["status"] == "predicted")) == s["epochs_predicted"]
    h = rows["h_err_m"]
    rel = rows["gps_tow_s"] - rows["gps_tow_s"][0]
    # GPS only without Doppler after all that: back to single-point quality at the end.
    assert np.nanmax(h[rel >= 75.0]) < 10.0


def test_everything_at_once_with_a_learned_gate(drive):
    result, s, _err = run(everything(drive), "attn_lstm")
    assert s["clock_jumps"] == 1 and s["epochs_fgo_any"] > 0.7 * s["epochs"]


def test_batch_solver_re_solves_the_whole_graph():
    # Deep urban NLOS errors are biased for many seconds: what lies beyond a 5 s lag changes
    # the estimate by metres (measured 5.4 m RMS here; seeds 5, 6: 9.9, 5.3 m), so a "batch"
    # answer equal to the fixed-lag one means Levenberg-Marquardt did not run. It must still
    # be a sane answer (batch / fixed-lag h_rmse measured 0.81, 0.71, 1.24 on seeds 4-6).
    log = simulate(SimConfig(preset="deep_urban", duration_s=40.0, seed=4, rate_hz=1.0)).log
    inc, s_inc, _ = run(log)
    bat, s_bat, _ = run(log, config=FgoConfig(smoother=SmootherConfig(solver=SolverKind.BATCH)))
    d = np.linalg.norm(inc.p_ecef_m - bat.p_ecef_m, axis=1)
    assert np.sqrt(np.nanmean(d**2)) > 1.0
    assert s_bat["h_rmse_m"] < 1.5 * s_inc["h_rmse_m"]


def test_static_receiver_option_holds_the_receiver_still():
    # A receiver that never moves (as the Hong Kong static recording), no IMU. The default
    # constant-velocity model follows each epoch's errors (measured speeds up to 0.08 m/s,
    # 0.9 m spread); --static ties velocity to 0 (sigma 0.01 m/s) and poses to each other.
    log = simulate(SimConfig(preset="deep_urban", duration_s=40.0, seed=2, rate_hz=1.0,
                             drive=DriveParams(start_still_s=100.0))).log
    spread = {}
    for static in (False, True):
        result, s, _err = run(log, config=FgoConfig(use_imu=False, static=static))
        assert s["epochs_fgo"] == s["epochs"]
        p = result.p_ecef_m - result.p_ecef_m.mean(axis=0)
        spread[static] = float(np.sqrt(np.mean(np.sum(p**2, axis=1))))
        if static:
            assert np.max(np.linalg.norm(result.v_ecef_mps, axis=1)) < 0.01
    assert spread[True] < 0.6 * spread[False]


@pytest.fixture(scope="module")
def damaged_10_hz() -> GnssLog:
    return everything(simulate(SimConfig(preset="urban", duration_s=90.0, seed=3, rate_hz=10.0)).log)


def test_key_states_survive_every_damage_at_10_hz(damaged_10_hz):
    # Key states (fgo.carry) at 10 Hz through all damages at once: the carried epochs across the
    # outage, the two-satellite stretch, the clock jump (a forced key state) and the duplicate
    # must neither abort nor reset the smoother. Measured: 3.44 m with key states against 2.94 m
    # with states at every epoch; twice the per-epoch error plus 1 m bounds it.
    _r, s_every, _e = run(damaged_10_hz, "raim", FgoConfig(smoother=SmootherConfig(key_interval_s=0.0)))
    _r, s_key, _e = run(damaged_10_hz, "raim", FgoConfig(smoother=SmootherConfig(key_interval_s=0.5)))
    assert s_key["smoother_resets"] == 0 and s_key["epochs_fgo"] == s_every["epochs_fgo"]
    assert s_key["h_rmse_m"] < 2 * s_every["h_rmse_m"] + 1.0


def test_key_states_settle_after_a_gnss_gap(damaged_10_hz, monkeypatch):
    # After the outage (and after the start) the prediction's velocity is least certain and a
    # carried epoch takes it as exact, times up to 0.4 s; so every epoch gets states of its own
    # for fgo.carry.SETTLE_S. Measured on this log (raim): 3.44 m settling, 4.02 m without.
    _r, s_settled, _e = run(damaged_10_hz, "raim", FgoConfig(smoother=SmootherConfig(key_interval_s=0.5)))
    monkeypatch.setattr("fgo.smoother.SETTLE_S", 0.0)
    _r, s_unsettled, _e = run(damaged_10_hz, "raim", FgoConfig(smoother=SmootherConfig(key_interval_s=0.5)))
    assert s_settled["key_states"] > s_unsettled["key_states"]
    assert s_settled["h_rmse_m"] < s_unsettled["h_rmse_m"]


@pytest.mark.parametrize("lever,expected_s", [((0.0, 0.0, 0.0), 0.0), ((0.3, 0.0, 0.9), 0.5)])
def test_automatic_key_interval_needs_a_declared_lever_arm(lever, expected_s, caplog):
    # the default (key_interval_s None, --key-interval auto) carries epochs only where that is
    # as accurate as states at every epoch: an IMU and a lever arm declared (docs/fgo.md)
    log = simulate(SimConfig(preset="urban", duration_s=20.0, seed=3, rate_hz=10.0)).log
    log = replace(log, info=replace(log.info, mounting=replace(log.info.mounting, lever_body_m=lever)))
    with caplog.at_level("WARNING"):
        result = run_fgo(log, make_gate("passthrough"), FgoConfig())
    assert result.key_interval_s == expected_s
    n_fgo = int(np.sum(result.status == "fgo"))
    assert (result.key_states < n_fgo) == (expected_s > 0)
    assert not [r for r in caplog.records if "no lever arm declared" in r.getMessage()]


@pytest.mark.parametrize("lever", [(0.0, 0.0, 0.0), (0.3, 0.0, 0.9)])
def test_key_states_warn_when_no_lever_arm_is_declared(lever, caplog):
    # carried epochs take the IMU's motion as exact, antenna offset included: a log that declares
    # none gets one warning (the walk's loss, docs/fgo.md), one that declares it gets none
    log = simulate(SimConfig(preset="urban", duration_s=5.0, seed=3, rate_hz=10.0)).log
    log = replace(log, info=replace(log.info, mounting=replace(log.info.mounting, lever_body_m=lever)))
    with caplog.at_level("WARNING"):
        run_fgo(log, make_gate("passthrough"), FgoConfig(smoother=SmootherConfig(key_interval_s=0.5)))
    warned = [r for r in caplog.records if "no lever arm declared" in r.getMessage()]
    assert len(warned) == (1 if not any(lever) else 0)
