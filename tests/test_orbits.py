"""Broadcast orbits and clocks against GFZ precise orbits (real data, Berlin drive, 2016-06-06).

Reference: gbm19001.sp3 (GFZ multi-GNSS final orbits, 5 min grid, centre of mass, clocks
without the periodic relativistic term). The drive window is GPS week 1900,
time of week 126641.7 … 126925.1 s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gnss_io.corrections import geometric_range_m
from gnss_io.orbits import (
    EphemerisTable,
    is_beidou_geo,
    satellite_states,
    select_ephemeris,
    transmit_states,
)
from gnss_io.readers.rinex_nav import read_rinex_nav
from gnss_io.readers.sp3 import interpolate_sp3, read_sp3
from gnss_io.types import SPEED_OF_LIGHT_MPS, gps_seconds

WEEK = 1900
TOW_START_S, TOW_END_S = 126641.7, 126925.1
MIXED_NAV = "BRDC00WRD_U_20161580000_01D_MN.rnx"


@pytest.fixture(scope="module")
def sp3(berlin_dir: Path):
    return read_sp3(berlin_dir / "gbm19001.sp3")


@pytest.fixture(scope="module")
def table_rinex2(berlin_dir: Path) -> EphemerisTable:
    records, _ = read_rinex_nav([berlin_dir / "brdc1580.16n", berlin_dir / "brdc1580.16g"])
    return EphemerisTable.from_records(records)


@pytest.fixture(scope="module")
def table_mixed(berlin_dir: Path) -> EphemerisTable:
    records, _ = read_rinex_nav([berlin_dir / MIXED_NAV])
    return EphemerisTable.from_records(records)


def _grid(sat_ids: np.ndarray, tow_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (satellite, time) pairs, flattened: sat_id (N,), t_gps_s (N,)."""
    sat, tow = np.meshgrid(sat_ids, tow_s)
    return sat.ravel(), gps_seconds(WEEK, tow.ravel())


def _orbit_errors_m(table, sp3, system: str, tow_s: np.ndarray) -> tuple[np.ndarray, int]:
    """3D broadcast − precise distances of every satellite of ``system`` both sources have."""
    sat, t = _grid(sp3.sat_id[sp3.sat_id.astype("<U1") == system], tow_s)
    states = satellite_states(table, sat, t)
    p_ref, _, ok_ref = interpolate_sp3(sp3, sat, t)
    ok = states.valid & ok_ref
    err = np.linalg.norm(states.p_ecef_m[ok] - p_ref[ok], axis=1)
    return err, len(set(sat[ok].tolist()))


DRIVE_TOW_S = np.arange(TOW_START_S, TOW_END_S, 30.0)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


# --------------------------------------------------------------------------- orbits vs SP3

def test_gps_broadcast_orbits_within_3m_rms_of_precise(table_rinex2, sp3):
    # Acceptance criterion of the project. GPS broadcast orbit error is ~1 m RMS (SPS PS 2008
    # URE budget), plus the antenna phase centre (broadcast) vs centre of mass (SP3) offset of
    # up to ~2.5 m along the nadir axis depending on the block: 3 m bounds both.
    err, n_sats = _orbit_errors_m(table_rinex2, sp3, "G", DRIVE_TOW_S)
    assert n_sats >= 25  # the whole constellation is in both files: the test cannot pass empty
    print(f"GPS broadcast vs SP3: 3D RMS {_rms(err):.2f} m, max {err.max():.2f} m, {n_sats} sats, {err.size} samples")
    assert _rms(err) <= 3.0, f"GPS 3D RMS {_rms(err):.2f} m"


def test_glonass_broadcast_orbits_within_6m_rms_of_precise(table_rinex2, sp3):
    # GLONASS-M broadcast orbits are ~3 m 3D (fit of a 30 min state vector, no harmonics),
    # plus PZ-90.11 vs ITRF (< 0.1 m) and the phase-centre offset: 6 m is the project's bound.
    err, n_sats = _orbit_errors_m(table_rinex2, sp3, "R", DRIVE_TOW_S)
    assert n_sats >= 18
    print(f"GLONASS broadcast vs SP3: 3D RMS {_rms(err):.2f} m, max {err.max():.2f} m, {n_sats} sats, {err.size} samples")
    assert _rms(err) <= 6.0, f"GLONASS 3D RMS {_rms(err):.2f} m"


def test_galileo_broadcast_orbits_within_3m_rms_of_precise(table_mixed, sp3):
    # Galileo broadcast orbits were ~1 m in 2016; few satellites had a record within 2 h here.
    err, n_sats = _orbit_errors_m(table_mixed, sp3, "E", DRIVE_TOW_S)
    assert n_sats >= 2
    print(f"Galileo broadcast vs SP3: 3D RMS {_rms(err):.2f} m, max {err.max():.2f} m, {n_sats} sats, {err.size} samples")
    assert _rms(err) <= 3.0, f"Galileo 3D RMS {_rms(err):.2f} m"


def test_beidou_broadcast_orbits_within_6m_rms_of_precise(table_mixed, sp3):
    # BeiDou-2 MEO/IGSO broadcast orbits: a few metres 3D (regional monitoring network).
    err, n_sats = _orbit_errors_m(table_mixed, sp3, "C", DRIVE_TOW_S)
    assert n_sats >= 2
    print(f"BeiDou broadcast vs SP3: 3D RMS {_rms(err):.2f} m, max {err.max():.2f} m, {n_sats} sats, {err.size} samples")
    assert _rms(err) <= 6.0, f"BeiDou 3D RMS {_rms(err):.2f} m"


def test_beidou_geo_orbits_match_precise_with_the_5_degree_rotation(table_mixed, sp3):
    # GEO records exist only later in the day here; evaluate around their toe. Without the GEO
    # transformation the positions would be kilometres off, so 10 m separates right from wrong
    # while allowing the few-metre GEO broadcast error (poor along-track observability).
    k = table_mixed.kepler
    geo_rows = np.flatnonzero(k.beidou_geo & (k.health == 0))
    assert geo_rows.size >= 5
    sat = np.repeat(k.sat_id[geo_rows], 5)
    t = np.repeat(k.toe_gps_s[geo_rows], 5) + np.tile(np.array([-1800.0, -900.0, 0.0, 900.0, 1800.0]), geo_rows.size)
    states = satellite_states(table_mixed, sat, t)
    p_ref, _, ok_ref = interpolate_sp3(sp3, sat, t)
    ok = states.valid & ok_ref
    assert ok.sum() >= 20
    err = np.linalg.norm(states.p_ecef_m[ok] - p_ref[ok], axis=1)
    print(f"BeiDou GEO broadcast vs SP3: 3D RMS {_rms(err):.2f} m, {ok.sum()} samples")
    assert _rms(err) <= 10.0, f"BeiDou GEO 3D RMS {_rms(err):.2f} m"


def test_rinex3_gps_orbits_equal_rinex2_orbits(table_rinex2, table_mixed):
    # The same broadcasts written with 12 (RINEX 2) vs 13 (RINEX 3) digits: the rounding of
    # M0/√A moves the satellite by < 1e-4 m. Compare rows served by the same record (toe, IODE).
    sat, t = _grid(np.array([f"G{i:02d}" for i in range(1, 33)]), DRIVE_TOW_S)
    s2, s3 = select_ephemeris(table_rinex2, sat, t), select_ephemeris(table_mixed, sat, t)
    both = s2.valid & s3.valid
    same = both.copy()
    same[both] = (table_rinex2.kepler.toe_gps_s[s2.kepler_row[both]] == table_mixed.kepler.toe_gps_s[s3.kepler_row[both]]) & (
        table_rinex2.kepler.iode[s2.kepler_row[both]] == table_mixed.kepler.iode[s3.kepler_row[both]])
    assert same.sum() >= 150
    a = satellite_states(table_rinex2, sat[same], t[same])
    b = satellite_states(table_mixed, sat[same], t[same])
    assert np.max(np.linalg.norm(a.p_ecef_m - b.p_ecef_m, axis=1)) < 1e-3
    assert np.max(np.abs(a.clk_s - b.clk_s)) < 1e-12


# --------------------------------------------------------------------------- clocks vs SP3

def _clock_residuals_s(table, sp3, system: str) -> np.ndarray:
    """Broadcast − precise clock at SP3 grid epochs (no clock interpolation), per-epoch mean
    removed (SP3 clocks are tied to a different datum and, for GLONASS, to GPS time)."""
    tow = np.array([126600.0, 126900.0])
    sat, t = _grid(sp3.sat_id[sp3.sat_id.astype("<U1") == system], tow)
    sel = select_ephemeris(table, sat, t)
    st = satellite_states(table, sat, t, selection=sel)
    _, clk_ref, ok_ref = interpolate_sp3(sp3, sat, t)
    ok = st.valid & ok_ref & np.isfinite(clk_ref)
    tgd = np.where(sel.kepler_row >= 0, table.kepler.tgd_s[np.maximum(sel.kepler_row, 0)], 0.0)
    # SP3 excludes the periodic relativistic term (IGS convention: −2 r·v / c²); our clock has
    # it (from e·√A·sin E, the same quantity) and removes the single-frequency group delay.
    rel = -2.0 * np.einsum("ij,ij->i", st.p_ecef_m, st.v_ecef_mps) / SPEED_OF_LIGHT_MPS**2
    d = st.clk_s - (clk_ref + rel - tgd)
    out = []
    for tq in np.unique(t[ok]):
        m = ok & (t == tq)
        out.append(d[m] - d[m].mean())
    return np.concatenate(out)


def test_gps_broadcast_clocks_within_3ns_rms_of_precise(table_rinex2, sp3):
    # GPS broadcast clocks are good to ~1–2 ns (0.3–0.6 m); the C1 vs P1/P2 reference of the
    # two clock products (P1−C1 bias, up to ~2 ns) adds to it: 3 ns.
    d = _clock_residuals_s(table_rinex2, sp3, "G")
    assert d.size >= 50
    print(f"GPS broadcast vs SP3 clock (per-epoch mean removed): RMS {_rms(d) * 1e9:.2f} ns, {d.size} samples")
    assert _rms(d) <= 3e-9, f"GPS clock RMS {_rms(d) * 1e9:.2f} ns"


def test_glonass_broadcast_clocks_within_10ns_rms_of_precise(table_rinex2, sp3):
    # GLONASS broadcast clocks are ~5 ns, plus FDMA inter-frequency biases: 10 ns.
    d = _clock_residuals_s(table_rinex2, sp3, "R")
    assert d.size >= 30
    print(f"GLONASS broadcast vs SP3 clock (per-epoch mean removed): RMS {_rms(d) * 1e9:.2f} ns, {d.size} samples")
    assert _rms(d) <= 10e-9, f"GLONASS clock RMS {_rms(d) * 1e9:.2f} ns"


# --------------------------------------------------------------------------- velocities

@pytest.mark.parametrize("system", ["G", "R", "E", "C"])
def test_velocities_equal_finite_differences_of_positions(table_rinex2, table_mixed, system):
    # Central difference over ±0.5 s has truncation error h²/6·|jerk| ≈ 1e-5 m/s for a GNSS
    # orbit (|jerk| ≈ ω³r ≈ 1e-4 m/s³), far below the 1 mm/s bound.
    table = table_rinex2 if system in "GR" else table_mixed
    cols = table.glonass if system == "R" else table.kepler
    sats = np.unique(cols.sat_id[cols.sat_id.astype("<U1") == system])
    sat, t = _grid(sats, DRIVE_TOW_S)
    if system == "C":  # add the GEO satellites around their toe (not valid in the drive window)
        geo = np.flatnonzero(is_beidou_geo(cols.sat_id) & (cols.health == 0))
        sat = np.concatenate([sat, cols.sat_id[geo]])
        t = np.concatenate([t, cols.toe_gps_s[geo] + 600.0])
    mid = satellite_states(table, sat, t)
    ok = mid.valid
    sel = select_ephemeris(table, sat[ok], t[ok])  # same record on both sides of the difference
    plus = satellite_states(table, sat[ok], t[ok] + 0.5, selection=sel)
    minus = satellite_states(table, sat[ok], t[ok] - 0.5, selection=sel)
    assert ok.sum() >= 10
    fd = plus.p_ecef_m - minus.p_ecef_m
    assert np.max(np.linalg.norm(mid.v_ecef_mps[ok] - fd, axis=1)) < 1e-3
    fd_clk = plus.clk_s - minus.clk_s
    assert np.max(np.abs(mid.clk_drift_sps[ok] - fd_clk)) < 1e-15  # (< 0.3 µm/s of range rate)


# --------------------------------------------------------------------------- selection

def test_selection_is_the_nearest_healthy_record_within_the_window(table_rinex2):
    # Brute force over the records for a spread of query times (incl. a day after the file).
    g = table_rinex2.kepler
    sats = np.array([f"G{i:02d}" for i in range(1, 33)] + ["R01", "R07", "X01", "E11"])
    tow = np.array([0.0, 30000.0, TOW_START_S, 150000.0, 172000.0, 260000.0])
    sat, t = _grid(sats, tow)
    sel = select_ephemeris(table_rinex2, sat, t)
    for i in range(sat.size):
        if sat[i][0] == "G":
            cand = np.flatnonzero((g.sat_id == sat[i]) & (g.health == 0))
            toe, age = g.toe_gps_s[cand], np.maximum(7200.0, 0.5 * g.fit_interval_s[cand])
            row = sel.kepler_row[i]
        elif sat[i][0] == "R":
            r = table_rinex2.glonass
            cand = np.flatnonzero((r.sat_id == sat[i]) & (r.health == 0))
            toe, age = r.toe_gps_s[cand], np.full(cand.size, 1200.0)
            row = sel.glonass_row[i]
        else:
            assert not sel.valid[i]
            continue
        d = np.abs(t[i] - toe)
        near = d <= age
        if not near.any():
            assert not sel.valid[i] and row == -1
        else:
            assert sel.valid[i]
            assert d[cand == row][0] == d[near].min()


def test_unhealthy_satellite_is_never_selected(table_rinex2):
    # G04 is flagged unhealthy (63) in every record of the day.
    assert np.all(table_rinex2.kepler.health[table_rinex2.kepler.sat_id == "G04"] != 0)
    sat, t = _grid(np.array(["G04"]), DRIVE_TOW_S)
    states = satellite_states(table_rinex2, sat, t)
    assert not states.valid.any()
    assert np.all(np.isnan(states.p_ecef_m)) and np.all(np.isnan(states.clk_s))


# --------------------------------------------------------------------------- transmit time

def test_transmit_states_recover_the_transmit_time_of_simulated_pseudoranges(table_rinex2, berlin_dir):
    # Physically generated pseudoranges: receiver at the drive's first truth point, signals
    # leaving at a known GPS time; ρ = range(t_tx) + Sagnac − c·clk_sat(t_tx) (receiver clock 0).
    first = (berlin_dir / "ground_truth_librsf.txt").read_text().splitlines()[0].split()
    p_rx = np.array([float(x) for x in first[2:5]])
    sats = np.array([f"G{i:02d}" for i in range(1, 33) if i != 4] + [f"R{i:02d}" for i in range(1, 25)])
    t_tx_true = np.full(sats.size, gps_seconds(WEEK, TOW_START_S))
    truth = satellite_states(table_rinex2, sats, t_tx_true)
    ok = truth.valid
    rng_m = geometric_range_m(rx_ecef_m=p_rx, sat_ecef_m=truth.p_ecef_m[ok])
    t_rx = t_tx_true[ok] + rng_m / SPEED_OF_LIGHT_MPS
    pr = rng_m - SPEED_OF_LIGHT_MPS * truth.clk_s[ok]
    states = transmit_states(table_rinex2, sats[ok], t_rx, pr)
    assert states.valid.all() and ok.sum() >= 40
    # float64 GPS seconds resolve 2.4e-7 s at 1.15e9 s (one ulp): allow two ulps, i.e. 2 mm of
    # satellite motion (3.9 km/s); the iteration itself converges to < 1e-14 s.
    assert np.max(np.abs(states.t_gps_s - t_tx_true[ok])) <= 5e-7
    assert np.max(np.linalg.norm(states.p_ecef_m - truth.p_ecef_m[ok], axis=1)) < 2e-3


def test_transmit_states_invalid_for_missing_pseudorange(table_rinex2):
    t = gps_seconds(WEEK, TOW_START_S)
    states = transmit_states(table_rinex2, np.array(["G02", "G02"]), np.array([t, t]), np.array([2.2e7, np.nan]))
    assert states.valid.tolist() == [True, False]
    assert np.isnan(states.p_ecef_m[1]).all()


# --------------------------------------------------------------------------- SP3 reader

def test_sp3_reader_agrees_with_georinex_on_a_complete_file(berlin_dir, sp3):
    # georinex is only trustworthy on files that list every satellite at every epoch, as this
    # one does; there it must agree with ours after the km -> m and µs -> s conversion.
    import warnings

    import georinex

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = georinex.load(berlin_dir / "gbm19001.sp3")
    order = np.argsort(ds.sv.values.astype(str))
    assert np.array_equal(ds.sv.values.astype(str)[order], sp3.sat_id)
    assert np.array_equal(ds.position.values[:, order] * 1e3, sp3.p_ecef_m)
    assert np.array_equal(ds.clock.values[:, order] * 1e-6, sp3.clk_s)
    assert sp3.t_gps_s[0] == gps_seconds(WEEK, 86400.0) and np.all(np.diff(sp3.t_gps_s) == 300.0)


def test_sp3_interpolation_reproduces_nodes_and_converges_between_them(sp3):
    sat = np.repeat(sp3.sat_id, 3)
    t_nodes = np.tile(sp3.t_gps_s[[100, 101, 102]], sp3.sat_id.size)
    p, clk, ok = interpolate_sp3(sp3, sat, t_nodes)
    assert ok.all()
    assert np.max(np.abs(p - sp3.p_ecef_m[[100, 101, 102]].transpose(1, 0, 2).reshape(-1, 3))) < 1e-6
    assert np.array_equal(np.isnan(clk), np.zeros(sat.size, bool))
    # Midway between nodes a degree-9 and a degree-11 interpolant agree to < 1 cm (the
    # truncation error of 10-point Lagrange at 5-min spacing is sub-millimetre for MEO).
    t_mid = t_nodes + 150.0
    p9, _, ok9 = interpolate_sp3(sp3, sat, t_mid)
    p11, _, ok11 = interpolate_sp3(sp3, sat, t_mid, n_points=12)
    assert ok9.all() and ok11.all()
    assert np.max(np.linalg.norm(p9 - p11, axis=1)) < 1e-2


def test_sp3_reader_rejects_non_sp3_and_missing_files(berlin_dir, tmp_path):
    from plumbing.errors import InputError

    for path in (berlin_dir / "brdc1580.16n", tmp_path / "missing.sp3"):
        with pytest.raises(InputError, match=path.name):
            read_sp3(path)
