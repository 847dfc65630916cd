"""RINEX 3 with GPS + BeiDou: a real u-blox log written as RINEX 3.04 and read back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gnss_io.metrics import error_stats_m, horizontal_errors_m
from gnss_io.orbits import EphemerisTable
from gnss_io.readers.rinex_obs import read_rinex_obs
from gnss_io.readers.truth import read_truth
from gnss_io.readers.ubx import read_ubx
from gnss_io.rinex_export import write_rinex3_obs
from gnss_io.spp import SppConfig, solve_spp
from gnss_io.types import OBS_COLUMNS, ObservationTable

N_EPOCHS = 80  # georinex reads RINEX 3 at ~1,600 observations/s: keep the test short


@pytest.fixture(scope="module")
def walk(walk_dir: Path):
    ubx = read_ubx(walk_dir / "gnss_1730.ubx")
    obs = ubx.obs
    keep = np.arange(obs.n_obs) < obs.epoch_start[N_EPOCHS]
    sub = obs.select(keep)
    sub = ObservationTable(sub.epoch_t_gps_s[:N_EPOCHS], sub.epoch_start[: N_EPOCHS + 1],
                           **{c: getattr(sub, c) for c in OBS_COLUMNS})
    return ubx, sub


def test_round_trip_keeps_every_signal(walk, tmp_path: Path) -> None:
    _, obs = walk
    path = tmp_path / "walk.rnx"
    write_rinex3_obs(path, obs)
    back = read_rinex_obs(path)
    assert back.n_epochs == obs.n_epochs
    assert np.allclose(back.epoch_t_gps_s, obs.epoch_t_gps_s, rtol=0, atol=1e-6)
    assert {"G", "C", "E"} <= set(np.unique(back.system))
    key = lambda t: np.char.add(np.char.add(t.epoch_index.astype(str), t.sat_id), t.signal)  # noqa: E731
    k_in, k_out = key(obs), key(back)
    common, i, j = np.intersect1d(k_in, k_out, return_indices=True)
    assert common.size == obs.n_obs == back.n_obs
    # RINEX keeps three decimals: 1 mm, 1e-3 cycles, 1e-3 Hz
    assert np.allclose(obs.pr_m[i], back.pr_m[j], atol=6e-4)
    assert np.allclose(obs.doppler_hz[i], back.doppler_hz[j], atol=6e-4, equal_nan=True)
    assert np.allclose(obs.cn0_dbhz[i], back.cn0_dbhz[j], atol=6e-4, equal_nan=True)
    assert np.allclose(obs.freq_hz[i], back.freq_hz[j])


def test_gps_plus_beidou_spp_from_rinex3_equals_the_receiver_log(walk, walk_dir: Path, tmp_path: Path) -> None:
    ubx, obs = walk
    path = tmp_path / "walk.rnx"
    write_rinex3_obs(path, obs)
    back = read_rinex_obs(path)
    table = EphemerisTable.from_records(ubx.ephemerides)
    config = SppConfig(systems=("G", "C"))
    a = solve_spp(obs, table, ubx.iono, config)
    b = solve_spp(back, table, ubx.iono, config)
    assert a.systems == b.systems == ("G", "C")
    assert a.solved.all() and b.solved.all()
    # BeiDou B3I and GPS L1 both used in every epoch
    used_sys = np.unique(back.system[b.used])
    assert set(used_sys) == {"G", "C"}
    # 1 mm pseudorange rounding moves a 10-satellite fix by millimetres
    assert np.abs(a.p_ecef_m - b.p_ecef_m).max() < 0.02
    truth = read_truth(walk_dir / "gnss_1730_sf.pos", height_offset_m=-21.387)
    stats = error_stats_m(horizontal_errors_m(b.t_gps_s, b.p_ecef_m, truth))
    # No broadcast ionosphere in this 134 s stream: ~8 m horizontal bias from the unmodelled
    # ionosphere (2025 solar maximum, local noon) and backyard multipath; a broken system or
    # time scale would give tens to thousands of metres.
    assert stats.h_rmse_m < 15.0
