"""Single-point positioning: exactness on noise-free pseudoranges, accuracy on the real drive."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pymap3d
import pytest

from gnss_io.metrics import error_stats_m, horizontal_errors_m
from gnss_io.convert import from_rinex, SideInputs
from gnss_io.corrections import klobuchar_delay_m, saastamoinen_delay_m, elevation_azimuth_rad, sagnac_m
from gnss_io.orbits import EphemerisTable, satellite_states
from gnss_io.spp import SppConfig, solve_spp
from gnss_io.types import SPEED_OF_LIGHT_MPS, ObservationTable, OBS_COLUMNS

RTKLIB_BERLIN_H_RMSE_M = 35.8  # RTKLIB EX 2.5.1 single point, GPS+GLONASS, 10° mask (FACTS.md)


@pytest.fixture(scope="module")
def berlin(berlin_dir: Path):
    d = berlin_dir
    return from_rinex(d / "Berlin_Potsdamer_Platz.obs", [d / "brdc1580.16n", d / "brdc1580.16g"],
                      SideInputs(truth=d / "ground_truth_librsf.txt", truth_time_offset_s=126641.7))


def _noise_free(log, epochs: int, clock_m: dict[str, float]) -> tuple[ObservationTable, np.ndarray]:
    """Pseudoranges generated from the broadcast orbits at the reference positions.

    Physics of the generation: the receiver clock is off by b/c, so the true receive time is
    t_rx − b/c and the signal left the satellite one travel time earlier; the pseudorange is
    geometric range (with Sagnac) + b − c·dt_sat + ionosphere + troposphere.
    """
    table = EphemerisTable.from_records(log.ephemerides)
    obs = log.obs
    keep = np.zeros(obs.n_obs, dtype=bool)
    keep[: obs.epoch_start[epochs]] = True
    sub = obs.select(keep)
    sub = ObservationTable(sub.epoch_t_gps_s[:epochs], sub.epoch_start[: epochs + 1],
                           **{c: getattr(sub, c) for c in OBS_COLUMNS})
    t_rx = sub.t_gps_s
    ep = sub.epoch_index
    ref = np.column_stack([np.interp(sub.epoch_t_gps_s, log.truth.t_gps_s, log.truth.p_ecef_m[:, k])
                           for k in range(3)])
    p_rx = ref[ep]
    b = np.array([clock_m.get(s, np.nan) for s in sub.system])
    tau = np.full(sub.n_obs, 0.075)
    for _ in range(4):
        st = satellite_states(table, sub.sat_id, t_rx - b / SPEED_OF_LIGHT_MPS - tau)
        rng = np.linalg.norm(st.p_ecef_m - p_rx, axis=1) + sagnac_m(rx_ecef_m=p_rx, sat_ecef_m=st.p_ecef_m)
        tau = rng / SPEED_OF_LIGHT_MPS
    el, az = elevation_azimuth_rad(rx_ecef_m=p_rx, sat_ecef_m=st.p_ecef_m)
    lat, lon, h = pymap3d.ecef2geodetic(p_rx[:, 0], p_rx[:, 1], p_rx[:, 2], deg=False)
    atmo = klobuchar_delay_m(log.iono, lat, lon, el, az, t_rx, sub.freq_hz) + \
        saastamoinen_delay_m(lat, h, el)
    pr = rng + b - SPEED_OF_LIGHT_MPS * st.clk_s + atmo
    cols = {c: getattr(sub, c) for c in OBS_COLUMNS}
    cols["pr_m"] = np.where(st.valid & np.isfinite(b), pr, np.nan)
    out = ObservationTable(sub.epoch_t_gps_s, sub.epoch_start, **cols)
    return out.select(np.isfinite(out.pr_m)), ref


def test_noise_free_pseudoranges_recover_the_position(berlin) -> None:
    clock_m = {"G": 1.2e5, "R": 1.2e5 + 37.0}  # receiver clock + a GLONASS inter-system bias
    obs, ref = _noise_free(berlin, 20, clock_m)
    sol = solve_spp(obs, EphemerisTable.from_records(berlin.ephemerides), berlin.iono,
                    SppConfig(elevation_mask_deg=0.0))
    assert sol.solved.all()
    # The model is the generator's, so only the iteration tolerance (1 mm) remains.
    assert np.abs(sol.p_ecef_m - ref).max() < 5e-3
    assert sol.systems == ("G", "R")
    assert np.allclose(sol.clk_m[:, 0], clock_m["G"], atol=5e-3)
    assert np.allclose(sol.clk_m[:, 1], clock_m["R"], atol=5e-3)
    assert np.nanmax(np.abs(sol.residual_m)) < 5e-3


def test_too_few_satellites_is_not_solved(berlin) -> None:
    obs, _ = _noise_free(berlin, 5, {"G": 0.0})  # GPS only
    first = obs.epoch_index == 0
    keep = ~first | (np.cumsum(first) <= 3)  # epoch 0 keeps 3 satellites: 4 unknowns
    sol = solve_spp(obs.select(keep), EphemerisTable.from_records(berlin.ephemerides), berlin.iono,
                    SppConfig(elevation_mask_deg=0.0))
    assert not sol.solved[0] and np.isnan(sol.p_ecef_m[0]).all()
    assert sol.solved[1:].all()


def test_berlin_drive_is_no_worse_than_rtklib(berlin) -> None:
    sol = solve_spp(berlin.obs, EphemerisTable.from_records(berlin.ephemerides), berlin.iono)
    stats = error_stats_m(horizontal_errors_m(sol.t_gps_s, sol.p_ecef_m, berlin.truth))
    assert sol.solved.mean() > 0.99
    assert stats.n_matched > 1300
    assert stats.h_rmse_m <= RTKLIB_BERLIN_H_RMSE_M


def test_doppler_velocity_follows_the_reference(berlin) -> None:
    sol = solve_spp(berlin.obs, EphemerisTable.from_records(berlin.ephemerides), berlin.iono)
    tr = berlin.truth
    v_ref = np.diff(tr.p_ecef_m, axis=0) / np.diff(tr.t_gps_s)[:, None]
    t_mid = 0.5 * (tr.t_gps_s[1:] + tr.t_gps_s[:-1])
    v_at = np.column_stack([np.interp(sol.t_gps_s, t_mid, v_ref[:, k]) for k in range(3)])
    err = np.linalg.norm(sol.v_ecef_mps - v_at, axis=1)
    # The car drives at ~6 m/s: a Doppler sign error would give ~12 m/s, a missing satellite
    # velocity km/s. Urban multipath on Doppler and a 5 Hz finite-difference reference leave
    # ~1 m/s (measured median 1.1 m/s).
    assert np.nanmedian(err) < 2.0


def test_simulated_open_sky_fix_and_velocity() -> None:
    """The whole chain on a simulated log: simulator -> ephemerides -> SPP."""
    from gnss_io.sim.scenario import SimConfig, simulate

    log = simulate(SimConfig(preset="open_sky", duration_s=60, seed=3)).log
    sol = solve_spp(log.obs, EphemerisTable.from_records(log.ephemerides), log.iono)
    stats = error_stats_m(horizontal_errors_m(sol.t_gps_s, sol.p_ecef_m, log.truth))
    # Open sky, ~30 satellites with metre-level code noise and residual atmosphere: sub-metre to
    # metre horizontally (the truth is the IMU, 0.3 m behind the antenna).
    assert stats.h_rmse_m < 1.5
    v_ref = np.column_stack([np.interp(sol.t_gps_s, log.truth.t_gps_s, log.truth.v_ecef_mps[:, k]) for k in range(3)])
    # Doppler noise ~0.1 m/s per satellite averaged over ~30: centimetres per second; a wrong
    # Sagnac-rate sign would still pass (1e-2 m/s), a wrong Doppler sign or wavelength would not.
    assert np.nanmedian(np.linalg.norm(sol.v_ecef_mps - v_ref, axis=1)) < 0.05


def test_two_threads_give_the_same_bits(monkeypatch) -> None:
    # The solution is computed in two halves of the epochs (and of the rows for the orbits) on
    # two threads: every number depends on its own epoch (row) alone, so the split must not
    # change a bit. 10 Hz, four constellations (GLONASS's integrated orbits included).
    from dataclasses import fields

    import gnss_io.spp as spp
    from gnss_io.sim.scenario import SimConfig, simulate

    log = simulate(SimConfig(preset="deep_urban", duration_s=60.0, seed=3, rate_hz=10.0, systems="GECR")).log
    eph = EphemerisTable.from_records(log.ephemerides)
    monkeypatch.setattr(spp, "_threads", lambda: 1)
    one = solve_spp(log.obs, eph, log.iono)
    monkeypatch.setattr(spp, "_threads", lambda: 2)
    monkeypatch.setattr(spp, "_CHUNK_MIN_EPOCHS", 10)  # 601 epochs, ~16,000 rows: split here
    monkeypatch.setattr(spp, "_CHUNK_MIN_ROWS", 100)
    two = solve_spp(log.obs, eph, log.iono)
    for f in fields(one):
        a, b = getattr(one, f.name), getattr(two, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), f.name
        else:
            assert a == b, f.name


def test_parts_of_a_log_give_the_whole_logs_bits() -> None:
    # Each epoch iterates to its own convergence, with the whole log's clocks and padded width
    # (SppLayout): a part of the epochs solved alone gives the whole solution's numbers for
    # them, which is what lets epochs.ahead compute the rest of a stream elsewhere. 10 Hz, four
    # constellations, BeiDou absent from the first part's last epochs would change the clocks.
    from dataclasses import fields

    from gnss_io.sim.scenario import SimConfig, simulate
    from gnss_io.spp import spp_layout

    log = simulate(SimConfig(preset="deep_urban", duration_s=30.0, seed=3, rate_hz=10.0, systems="GECR")).log
    eph = EphemerisTable.from_records(log.ephemerides)
    whole = solve_spp(log.obs, eph, log.iono)
    layout = spp_layout(log.obs)
    cut = 123
    parts = [solve_spp(log.obs.epochs(a, b), eph, log.iono, layout=layout)
             for a, b in ((0, cut), (cut, log.obs.n_epochs))]
    for f in fields(whole):
        a = getattr(whole, f.name)
        if isinstance(a, np.ndarray):
            b = np.concatenate([getattr(p, f.name) for p in parts])
            assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), f.name
        else:
            assert all(getattr(p, f.name) == a for p in parts), f.name
