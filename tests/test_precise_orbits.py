"""Precise products (SP3 orbits/clocks, RINEX clocks) as the satellite source.

Synthetic checks use a Keplerian constellation (the broadcast model of gnss_io.orbits with
one record per satellite) sampled into SP3 / RINEX clock files written here: the files'
resolution is 1 mm (SP3 km with 6 decimals) and 1 ps (µs with 6 decimals), so what the
interpolation returns can be compared with the analytic truth to millimetres.
The real-data checks use Berlin (gbm19001.sp3, GFZ final orbits at 5 min, GPS+GLONASS+...).
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from plumbing.errors import InputError
from gnss_io.log import read_log, write_log
from gnss_io.orbits import EphemerisTable, satellite_states, select_ephemeris, transmit_states
from gnss_io.precise import interpolate_orbits, make_precise_source, orbit_source
from gnss_io.readers.clk import read_rinex_clk
from gnss_io.readers.sp3 import read_sp3, read_sp3_files
from gnss_io.types import (
    SPEED_OF_LIGHT_MPS, Epoch, GnssLog, KeplerEphemeris, ObservationTable, PreciseClocks, PreciseOrbits,
    dataclass_arrays_equal, gps_seconds,
)

WEEK = 1900
T0_GPS_S = gps_seconds(WEEK, 86400.0)  # 2016-06-06 00:00 GPST
STEP_S = 900.0  # 15-min grid, as IGS final orbits
N_EPOCHS = 25  # 6 h
_GPS_EPOCH = dt.datetime(1980, 1, 6)


# --------------------------------------------------------------------------- synthetic products

def _constellation() -> tuple[list[KeplerEphemeris], NDArray]:
    """90 MEO satellites (G01-G32, E01-E30, C06-C33), one record each at the middle of the span."""
    ids = ([f"G{k:02d}" for k in range(1, 33)] + [f"E{k:02d}" for k in range(1, 31)]
           + [f"C{k:02d}" for k in range(6, 34)])
    sqrt_a = {"G": 5153.6, "E": 5440.6, "C": 5282.6}
    tgd = {"G": 5.1e-9, "E": -2.3e-9, "C": -4.0e-9}
    toe = T0_GPS_S + 3 * 3600.0
    recs = []
    for k, s in enumerate(ids):
        # Radial harmonics (crs, crc) left at 0: then the broadcast relativistic term F·e·√A·sin E
        # equals −2 r·v/c² exactly, so broadcast and precise clocks can be compared to 1e-12 s.
        recs.append(KeplerEphemeris(
            s, toe, toe, 1.0e-4 * np.sin(k), 2.0e-12 * np.cos(k), 0.0, sqrt_a[s[0]], 0.002 + 0.0002 * k,
            0.96, 2 * np.pi * (k % 6) / 6, 0.3 * k, 2 * np.pi * k / 7.3, 4.5e-9, 1e-10, -8.0e-9,
            5e-6, -4e-6, 0.0, 0.0, 1e-7, -1e-7, tgd[s[0]], fit_interval_s=1e6))
    return recs, np.array(ids, dtype="<U3")


_AGES = {"G": 1e6, "E": 1e6, "C": 1e6}


def _truth(table: EphemerisTable, sat: NDArray, t: NDArray):
    return satellite_states(table, sat, t, selection=select_ephemeris(table, sat, t, max_age_s=_AGES))


def _if_clock_s(recs: list[KeplerEphemeris], sat: NDArray, t: NDArray) -> NDArray:
    """The clock a precise product gives: polynomial only (no relativity, no group delay)."""
    by_id = {r.sat_id: r for r in recs}
    af0 = np.array([by_id[s].af0_s for s in sat])
    af1 = np.array([by_id[s].af1_sps for s in sat])
    toc = np.array([by_id[s].toc_gps_s for s in sat])
    return af0 + af1 * (t - toc)


def _calendar(t_gps_s: float) -> dt.datetime:
    return _GPS_EPOCH + dt.timedelta(seconds=float(t_gps_s))


def _write_sp3(path: Path, t: NDArray, sat_ids: NDArray, p_m: NDArray, clk_s: NDArray, *,
               n_epochs_header: int | None = None, n_sats_header: int | None = None, time_system: str = "GPS",
               extra_records: bool = True) -> Path:
    """SP3-d file: ``p_m`` (T, S, 3) metres (NaN -> 0.000000 = bad), ``clk_s`` (T, S) (NaN -> 999999.999999)."""
    c0 = _calendar(t[0])
    n_ep = len(t) if n_epochs_header is None else n_epochs_header
    n_sat = len(sat_ids) if n_sats_header is None else n_sats_header
    lines = [f"#dP{c0.year:4d} {c0.month:2d} {c0.day:2d} {c0.hour:2d} {c0.minute:2d} {c0.second:11.8f} "
             f"{n_ep:7d} ORBIT IGS14 HLM  TEST",
             f"## {WEEK:4d} {86400.0:15.8f} {STEP_S:14.8f} 57545 0.0000000000000"]
    ids = list(sat_ids)
    for i in range(0, max(len(ids), 85), 17):
        chunk = "".join(ids[i:i + 17]).ljust(51, " ")
        head = f"+  {n_sat:3d}   " if i == 0 else "+        "
        lines.append(head + chunk)
    for i in range(0, max(len(ids), 85), 17):
        lines.append("++       " + "  7" * 17)
    lines += [f"%c M  cc {time_system} ccc cccc cccc cccc cccc ccccc ccccc ccccc ccccc",
              "%c cc cc ccc ccc cccc cccc cccc cccc ccccc ccccc ccccc ccccc",
              "%f  1.2500000  1.025000000  0.00000000000  0.000000000000000",
              "%f  0.0000000  0.000000000  0.00000000000  0.000000000000000",
              "%i    0    0    0    0      0      0      0      0         0",
              "%i    0    0    0    0      0      0      0      0         0",
              "/* synthetic Keplerian constellation written by tests/test_precise_orbits.py",
              "/* SP3-d allows any number of comment lines",
              "/* third comment line", "/* fourth comment line", "/* fifth comment line"]
    for k in range(len(t)):
        c = _calendar(t[k])
        lines.append(f"*  {c.year:4d} {c.month:2d} {c.day:2d} {c.hour:2d} {c.minute:2d} {c.second:11.8f}")
        for j, s in enumerate(ids):
            pk = np.where(np.isfinite(p_m[k, j]), p_m[k, j] / 1e3, 0.0)
            ck = clk_s[k, j] * 1e6 if np.isfinite(clk_s[k, j]) else 999999.999999
            lines.append(f"P{s}{pk[0]:14.6f}{pk[1]:14.6f}{pk[2]:14.6f}{ck:14.6f}")
            if extra_records:  # correlation / velocity records every reader must skip
                lines.append("EP  55  55  55     222 1234567 -1234567 5999999      -30      21 -1230000")
                lines.append(f"V{s}  12345.678901 -23456.789012   3456.789012  999999.999999")
                lines.append("EV  22  22  22     111 1234567 -1234567 5999999      -30      21 -1230000")
    lines.append("EOF")
    path.write_text("\n".join(lines) + "\n")
    return path


def _write_clk(path: Path, t: NDArray, sat_ids: NDArray, clk_s: NDArray, *, time_system: str = "GPS") -> Path:
    """RINEX clock 3.00 file with ``AS`` records (NaN -> record left out)."""
    lines = [f"{3.00:9.2f}{'':11s}C{'':19s}M{'':19s}RINEX VERSION / TYPE",
             f"{'fgo tests':20s}{'':20s}{'':20s}PGM / RUN BY / DATE",
             f"{time_system:60s}TIME SYSTEM ID",
             f"{'':60s}END OF HEADER"]
    for k in range(len(t)):
        c = _calendar(t[k])
        for j, s in enumerate(sat_ids):
            if np.isfinite(clk_s[k, j]):
                lines.append(f"AS {s}  {c.year:4d} {c.month:02d} {c.day:02d} {c.hour:02d} {c.minute:02d} "
                             f"{c.second + c.microsecond * 1e-6:9.6f}  2   {clk_s[k, j]:19.12E}  1.0E-11")
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def kepler():
    recs, ids = _constellation()
    table = EphemerisTable.from_records(recs)
    t = T0_GPS_S + STEP_S * np.arange(N_EPOCHS)
    sat, tt = np.meshgrid(ids, t)
    st = _truth(table, sat.ravel(), tt.ravel())
    assert st.valid.all()
    p = st.p_ecef_m.reshape(N_EPOCHS, ids.size, 3)
    clk = _if_clock_s(recs, sat.ravel(), tt.ravel()).reshape(N_EPOCHS, ids.size)
    return recs, table, ids, t, p, clk


@pytest.fixture(scope="module")
def sp3_file(kepler, tmp_path_factory) -> Path:
    _recs, _table, ids, t, p, clk = kepler
    return _write_sp3(tmp_path_factory.mktemp("sp3") / "kep.sp3", t, ids, p, clk)


# --------------------------------------------------------------------------- reader

def test_sp3d_reader_reads_90_satellites_and_skips_ep_v_ev_records(kepler, sp3_file):
    _recs, _table, ids, t, p, clk = kepler
    orb = read_sp3(sp3_file)
    assert np.array_equal(orb.sat_id, np.sort(ids)) and np.array_equal(orb.t_gps_s, t)
    order = np.argsort(ids)
    # the file holds km with 6 decimals and µs with 6 decimals: 0.5 mm and 0.5 ps rounding
    assert np.max(np.abs(orb.p_ecef_m - p[:, order])) <= 0.5e-3 + 1e-9
    assert np.max(np.abs(orb.clk_s - clk[:, order])) <= 0.5e-12 + 1e-18


def test_compressed_products_read_like_plain_ones(kepler, sp3_file, tmp_path):
    import gzip

    _recs, _table, ids, t, _p, clk = kepler
    gz = tmp_path / "kep.sp3.gz"
    gz.write_bytes(gzip.compress(sp3_file.read_bytes()))
    assert dataclass_arrays_equal(read_sp3(gz), read_sp3(sp3_file))
    plain = _write_clk(tmp_path / "a.clk", t[:3], ids[:4], clk[:3, :4])
    (tmp_path / "a.clk.gz").write_bytes(gzip.compress(plain.read_bytes()))
    assert dataclass_arrays_equal(read_rinex_clk(tmp_path / "a.clk.gz"), read_rinex_clk(plain))
    (tmp_path / "empty.sp3").write_bytes(b"")
    with pytest.raises(InputError, match="empty file"):
        read_sp3(tmp_path / "empty.sp3")


def test_consecutive_sp3_files_merge_into_one_grid(kepler, sp3_file, tmp_path):
    # Two "days" sharing the boundary epoch (as daily products do), one with fewer satellites.
    _recs, _table, ids, t, p, clk = kepler
    a = _write_sp3(tmp_path / "a.sp3", t[:13], ids, p[:13], clk[:13], extra_records=False)
    b = _write_sp3(tmp_path / "b.sp3", t[12:], ids[:60], p[12:, :60], clk[12:, :60], extra_records=False)
    merged = read_sp3_files([a, b])
    whole = read_sp3(sp3_file)
    assert np.array_equal(merged.t_gps_s, whole.t_gps_s) and np.array_equal(merged.sat_id, whole.sat_id)
    in_b = np.isin(merged.sat_id, ids[:60])
    assert np.array_equal(merged.p_ecef_m[:13], whole.p_ecef_m[:13])
    assert np.array_equal(merged.p_ecef_m[13:, in_b], whole.p_ecef_m[13:, in_b])
    assert np.isnan(merged.p_ecef_m[13:, ~in_b]).all()


def test_sp3_bad_markers_become_nan(kepler, tmp_path):
    _recs, _table, ids, t, p, clk = kepler
    p, clk = p.copy(), clk.copy()
    p[3, 5] = np.nan  # written as 0.000000 0.000000 0.000000
    clk[4, 6] = np.nan  # written as 999999.999999
    orb = read_sp3(_write_sp3(tmp_path / "bad.sp3", t, ids, p, clk, extra_records=False))
    j5, j6 = np.searchsorted(orb.sat_id, ids[5]), np.searchsorted(orb.sat_id, ids[6])
    assert np.isnan(orb.p_ecef_m[3, j5]).all() and np.isfinite(orb.clk_s[3, j5])
    assert np.isnan(orb.clk_s[4, j6]) and np.isfinite(orb.p_ecef_m[4, j6]).all()
    assert np.isfinite(orb.p_ecef_m).sum() == p.size - 3


@pytest.mark.parametrize("case, match", [
    ("truncated", "truncated SP3 file: header announces 25 epochs, found 13 and no EOF line"),
    ("cut_line", r"truncated SP3 file: the last line \(line \d+\) is cut short"),
    ("bad_number", r"malformed SP3 record at line 30 "),
    ("zero_epochs", "announces 0 epochs"),
    ("absurd_epochs", "announces 9999999 epochs"),
    ("zero_sats", "announces 0 satellites"),
    ("too_few_listed", "announces 95 satellites but lists 90"),
    ("utc", "time system 'UTC' is not supported"),
])
def test_sp3_reader_refuses_damaged_headers_and_truncation(kepler, tmp_path, case, match):
    _recs, _table, ids, t, p, clk = kepler
    path = tmp_path / f"{case}.sp3"
    kw = {"extra_records": False}
    if case == "truncated":
        _write_sp3(path, t, ids, p, clk, **kw)
        text = path.read_text().splitlines()
        cut = [i for i, ln in enumerate(text) if ln.startswith("*")][12] + 3  # inside epoch 13
        path.write_text("\n".join(text[:cut]) + "\n")
    elif case == "cut_line":
        _write_sp3(path, t, ids, p, clk, **kw)
        text = path.read_text()
        path.write_text(text[:len(text) // 2 - 20].rstrip("\n") + "\n")  # the half file, last line mid-record
        assert not path.read_text().splitlines()[-1].startswith("*")
    elif case == "bad_number":
        _write_sp3(path, t, ids, p, clk, **kw)
        text = path.read_text().splitlines()
        text[29] = text[29][:10] + "x" + text[29][11:]
        assert text[29].startswith("P")
        path.write_text("\n".join(text) + "\n")
    elif case == "zero_epochs":
        _write_sp3(path, t, ids, p, clk, n_epochs_header=0, **kw)
    elif case == "absurd_epochs":
        _write_sp3(path, t, ids, p, clk, n_epochs_header=9999999, **kw)
    elif case == "zero_sats":
        _write_sp3(path, t, ids, p, clk, n_sats_header=0, **kw)
    elif case == "too_few_listed":
        _write_sp3(path, t, ids, p, clk, n_sats_header=95, **kw)
    else:
        _write_sp3(path, t, ids, p, clk, time_system="UTC", **kw)
    with pytest.raises(InputError, match=match):
        read_sp3(path)


def test_rinex_clock_reader_reads_as_records(kepler, tmp_path):
    _recs, _table, ids, t, _p, clk = kepler
    t30 = T0_GPS_S + 30.0 * np.arange(40)
    c = np.tile(clk[0], (40, 1)) + 1e-12 * np.arange(40)[:, None]
    c[7, 3] = np.nan  # a missing sample
    got = read_rinex_clk(_write_clk(tmp_path / "a.clk", t30, ids, c))
    order = np.argsort(ids)
    assert np.array_equal(got.t_gps_s, t30) and np.array_equal(got.sat_id, ids[order])
    assert np.array_equal(np.isnan(got.clk_s), np.isnan(c[:, order]))
    assert np.nanmax(np.abs(got.clk_s - c[:, order])) < 1e-16  # 13 significant digits of ~1e-4 s


@pytest.mark.parametrize("case, match", [
    ("not_clock", "not a RINEX clock file"),
    ("no_end", "no END OF HEADER"),
    ("glonass_time", "time system 'GLO' is not supported"),
    ("truncated", "malformed or truncated AS record"),
    ("no_as", "no satellite clock"),
])
def test_rinex_clock_reader_refuses_bad_files(kepler, tmp_path, case, match):
    _recs, _table, ids, t, _p, clk = kepler
    system = "GLO" if case == "glonass_time" else "GPS"
    path = _write_clk(tmp_path / "c.clk", t[:3], ids[:4], clk[:3, :4], time_system=system)
    lines = path.read_text().splitlines()
    if case == "not_clock":
        lines[0] = lines[0][:20] + "O" + lines[0][21:]
    elif case == "no_end":
        lines = [ln for ln in lines if "END OF HEADER" not in ln]
    elif case == "truncated":
        lines[-1] = lines[-1][:30]
    elif case == "no_as":
        lines = lines[:4]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=match):
        read_rinex_clk(path)


# --------------------------------------------------------------------------- interpolation

def test_interpolated_orbits_match_the_kepler_truth_within_1cm(kepler, sp3_file):
    recs, table, ids, t, _p, _clk = kepler
    orb = read_sp3(sp3_file)
    rng = np.random.default_rng(3)
    sat = rng.choice(ids, 4000)
    tq = rng.uniform(t[0], t[-1], 4000)
    p, v, _c, ok = interpolate_orbits(orb, sat, tq)
    assert ok.all()
    truth = _truth(table, sat, tq)
    err_p = np.linalg.norm(p - truth.p_ecef_m, axis=1)
    err_v = np.linalg.norm(v - truth.v_ecef_mps, axis=1)
    inner = (tq > t[4]) & (tq < t[-5])  # a centred 10-point window
    print(f"Kepler, 15-min SP3, 10-point Lagrange: position RMS {np.sqrt(np.mean(err_p[inner] ** 2)) * 1e3:.2f} mm, "
          f"max {err_p[inner].max() * 1e3:.2f} mm (within 1 h of the file ends: "
          f"max {err_p[~inner].max() * 1e3:.2f} mm); "
          f"velocity max {err_v.max() * 1e3:.3f} mm/s")
    # 1 cm with a centred window: the file's 0.5 mm rounding plus the degree-9 truncation error
    # at 15-min spacing (~0.5 mm); within 4 samples of the file ends the window is one-sided and
    # the error grows (13 mm measured): 3 cm there. Concatenate days (--sp3 A B) to avoid it.
    assert err_p[inner].max() < 0.01
    assert err_p[~inner].max() < 0.03
    # velocity from the polynomial's derivative: rounding/(window length) ~1e-6 m/s, truncation ~1e-5
    assert err_v.max() < 1e-4


def test_precise_clock_adds_relativity_and_the_broadcast_group_delay(kepler, sp3_file):
    recs, table, ids, t, _p, _clk = kepler
    src = make_precise_source(read_sp3(sp3_file), None, table)
    rng = np.random.default_rng(4)
    sat = rng.choice(ids, 3000)
    tq = rng.uniform(t[0], t[-1], 3000)
    st = src.satellite_states(sat, tq)
    truth = _truth(table, sat, tq)
    assert st.valid.all()
    gpsgal = np.isin(sat.astype("<U1"), ("G", "E"))
    # GPS/Galileo: precise = af0 + af1·dt − 2r·v/c² − TGD, the broadcast single-frequency clock
    # (1 ps file rounding; F·e·√A·sin E = −2r·v/c² without radial harmonics).
    assert np.max(np.abs(st.clk_s[gpsgal] - truth.clk_s[gpsgal])) < 5e-12
    # BeiDou: the B1I clock from a B1I/B3I clock is IF + f3²/(f1²−f3²)·TGD1, while the broadcast
    # clock refers to B3I (B1I = B3I − TGD1): the two differ by (f1²/(f1²−f3²))·TGD1.
    bds = ~gpsgal
    k = 1268.52e6**2 / (1561.098e6**2 - 1268.52e6**2)
    tgd = -4.0e-9
    assert np.max(np.abs(st.clk_s[bds] - (truth.clk_s[bds] + tgd + k * tgd))) < 5e-12
    assert np.allclose(st.tgd_s, np.where(gpsgal, np.where(sat.astype("<U1") == "G", 5.1e-9, -2.3e-9), tgd))
    # drift: polynomial slope + d/dt of the relativistic term
    assert np.max(np.abs(st.clk_drift_sps - truth.clk_drift_sps)) < 1e-14


def test_no_state_outside_the_grid_or_across_a_missing_sample(kepler, tmp_path):
    _recs, _table, ids, t, p, clk = kepler
    p = p.copy()
    p[12, 0] = np.nan
    orb = read_sp3(_write_sp3(tmp_path / "hole.sp3", t, ids, p, clk, extra_records=False))
    s0 = ids[0]
    tq = np.array([t[0] - 1.0, t[-1] + 1.0, t[12] - 100.0, t[12] + 2000.0, t[2] + 1.0, t[0], t[-1]])
    _p, _v, _c, ok = interpolate_orbits(orb, np.full(tq.size, s0), tq)
    # outside (2), window holding the missing sample (2), far from it (1), the grid ends (2)
    assert ok.tolist() == [False, False, False, False, True, True, True]
    _p, _v, _c, ok = interpolate_orbits(orb, np.array(["G99", "R01"]), np.full(2, t[5]))
    assert not ok.any()


def test_clock_file_is_preferred_where_it_covers_the_satellite(kepler, sp3_file, tmp_path):
    recs, table, ids, t, _p, _clk = kepler
    t30 = np.arange(t[4], t[8] + 1.0, 30.0)
    sat30, tt30 = np.meshgrid(ids[:10], t30)
    c30 = _if_clock_s(recs, sat30.ravel(), tt30.ravel()).reshape(tt30.shape) + 7e-9  # a distinct datum
    clocks = read_rinex_clk(_write_clk(tmp_path / "c.clk", t30, ids[:10], c30))
    orb = read_sp3(sp3_file)
    with_clk = make_precise_source(orb, clocks, table)
    without = make_precise_source(orb, None, table)
    sat = np.array([ids[0], ids[5], ids[20], ids[0]])
    tq = np.array([t[5] + 17.0, t[7] + 200.0, t[5] + 17.0, t[10]])  # covered, covered, other satellite, after
    a, b = with_clk.satellite_states(sat, tq), without.satellite_states(sat, tq)
    assert a.valid.all() and b.valid.all()
    d = a.clk_s - b.clk_s
    assert np.allclose(d[:2], 7e-9, atol=2e-12) and np.allclose(d[2:], 0.0, atol=1e-15)


def test_transmit_states_solve_the_light_time_with_the_precise_clock(kepler, sp3_file):
    recs, table, ids, t, _p, _clk = kepler
    src = make_precise_source(read_sp3(sp3_file), None, None)
    rng = np.random.default_rng(5)
    sat = rng.choice(ids, 200)
    t_tx = rng.uniform(t[3], t[-4], 200)
    rho = rng.uniform(2.0e7, 2.6e7, 200)
    clk = _if_clock_s(recs, sat, t_tx)
    # receive time and pseudorange of a perfect receiver clock: pr = ρ − c·clk_sat
    t_rx = t_tx + rho / SPEED_OF_LIGHT_MPS
    pr = rho - SPEED_OF_LIGHT_MPS * clk
    st = src.transmit_states(sat, t_rx, pr)
    assert st.valid.all()
    # exact up to the float64 resolution of GPS seconds near 1.15e9 (2.4e-7 s per ulp)
    assert np.max(np.abs(st.t_gps_s - t_tx)) <= 2.5e-7
    pr[3] = np.nan
    assert not src.transmit_states(sat, t_rx, pr).valid[3]


def test_mixed_source_uses_broadcast_for_satellites_the_sp3_lacks(kepler, tmp_path):
    recs, table, ids, t, p, clk = kepler
    gps = np.char.startswith(ids, "G")
    orb = read_sp3(_write_sp3(tmp_path / "gps.sp3", t, ids[gps], p[:, gps], clk[:, gps], extra_records=False))
    src = make_precise_source(orb, None, table)
    sat = np.array(["G03", "E07", "C10", "G05"])
    t_rx = np.full(4, t[12] + 0.07)  # at the records' toe: every broadcast state is valid
    pr = np.full(4, 2.3e7)
    mixed = src.transmit_states(sat, t_rx, pr)
    brd = transmit_states(table, sat, t_rx, pr)
    assert mixed.valid.all() and brd.valid.all()
    # satellites the SP3 lacks: exactly the broadcast states
    for name in ("p_ecef_m", "v_ecef_mps", "clk_s", "clk_drift_sps", "t_gps_s", "tgd_s"):
        assert np.array_equal(getattr(mixed, name)[1:3], getattr(brd, name)[1:3]), name
    # GPS from the SP3: the Kepler truth to the file's millimetres, computed by the precise path
    d = np.linalg.norm(mixed.p_ecef_m[[0, 3]] - brd.p_ecef_m[[0, 3]], axis=1)
    assert np.all(d < 0.01) and np.all(d > 0.0)


# --------------------------------------------------------------------------- log

def _small_obs(t0: float) -> ObservationTable:
    n = 3
    eps = [Epoch(t0 + i, np.array(["G01", "G02", "E05"], dtype="<U3"), np.full(n, "1C", dtype="<U3"),
                 np.full(n, 1575.42e6), np.full(n, 2.2e7), np.full(n, np.nan), np.full(n, np.nan),
                 np.full(n, 40.0), np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan),
                 np.zeros(n, np.int32)) for i in range(4)]
    return ObservationTable.from_epochs(eps)


def test_log_round_trip_keeps_precise_orbits_and_clocks(kepler, tmp_path):
    _recs, _table, ids, t, p, clk = kepler
    p, clk = p.copy(), clk.copy()
    p[2, 3] = np.nan  # a bad position with a good clock stays so
    clk[5, 4] = np.nan
    orbits = PreciseOrbits(t, np.sort(ids), p[:, np.argsort(ids)], clk[:, np.argsort(ids)])
    c = clk[:3, :5].copy()
    c[1, 2] = np.nan
    clocks = PreciseClocks(t[:3], np.sort(ids[:5]), c[:, np.argsort(ids[:5])])
    log = GnssLog(obs=_small_obs(t[3]), precise_orbits=orbits, precise_clocks=clocks)
    write_log(tmp_path / "p.mcap", log)
    back = read_log(tmp_path / "p.mcap")
    assert dataclass_arrays_equal(back.precise_orbits, orbits)
    assert dataclass_arrays_equal(back.precise_clocks, clocks)
    assert back.ephemerides == ()
    assert isinstance(orbit_source(back), type(make_precise_source(orbits)))


def test_orbit_source_says_which_observed_satellites_fall_back_to_broadcast(kepler, caplog):
    recs, _table, ids, t, p, clk = kepler
    gps = np.char.startswith(ids, "G")
    orbits = PreciseOrbits(t, ids[gps], p[:, gps], clk[:, gps])
    log = GnssLog(obs=_small_obs(t[3]), ephemerides=tuple(recs), precise_orbits=orbits)  # observes G01 G02 E05
    with caplog.at_level("WARNING", logger="gnss_io.precise"):
        orbit_source(log, name="m.mcap")
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["m.mcap: 1 observed satellites are not in the precise orbits and use broadcast records: E05"]


def test_orbit_source_refuses_a_log_without_orbits(kepler):
    with pytest.raises(InputError, match="no satellite orbits"):
        orbit_source(GnssLog(obs=_small_obs(T0_GPS_S)), name="x.mcap")


# --------------------------------------------------------------------------- Berlin (real data)

def test_berlin_sp3_leave_out_interpolation_error(berlin_dir):
    # Every other epoch of the 5-min GFZ file kept (10-min grid), the dropped ones interpolated:
    # an upper bound of the error at the file's own 5-min spacing.
    sp3 = read_sp3(berlin_dir / "gbm19001.sp3")
    keep = np.arange(0, len(sp3), 2)
    coarse = PreciseOrbits(sp3.t_gps_s[keep], sp3.sat_id, sp3.p_ecef_m[keep], sp3.clk_s[keep])
    drop = np.arange(11, len(sp3) - 11, 2)
    sat, k = np.meshgrid(sp3.sat_id, drop)
    p, _v, _c, ok = interpolate_orbits(coarse, sat.ravel(), sp3.t_gps_s[k.ravel()])
    ref = sp3.p_ecef_m[k.ravel(), np.searchsorted(sp3.sat_id, sat.ravel())]
    ok &= np.isfinite(ref).all(axis=1)
    err = np.linalg.norm(p[ok] - ref[ok], axis=1)
    meo = ~np.isin(sat.ravel()[ok], [f"C{i:02d}" for i in range(1, 17)])  # BeiDou GEO/IGSO apart
    print(f"Berlin SP3, 10-min grid, 10-point Lagrange, leave-out: MEO RMS {np.sqrt(np.mean(err[meo]**2))*1e3:.2f} mm "
          f"max {err[meo].max()*1e3:.2f} mm ({meo.sum()} samples); all incl. GEO/IGSO max {err.max()*1e3:.2f} mm")
    assert ok.sum() > 10000
    assert np.sqrt(np.mean(err[meo] ** 2)) < 0.005 and err.max() < 0.05


def test_berlin_fgo_spp_with_sp3_matches_broadcast(berlin_dir):
    from gnss_io.convert import SideInputs, from_rinex
    from gnss_io.spp import solve_spp
    from gnss_io.metrics import error_stats_m, horizontal_errors_m

    obs = berlin_dir / "Berlin_Potsdamer_Platz.obs"
    nav = [berlin_dir / "brdc1580.16n", berlin_dir / "brdc1580.16g"]
    side = SideInputs(truth=berlin_dir / "ground_truth_librsf.txt", truth_time_offset_s=126641.7)
    sp3 = (berlin_dir / "gbm19001.sp3",)
    broadcast = from_rinex(obs, nav, side)
    sp3_only = from_rinex(obs, [], SideInputs(truth=side.truth, truth_time_offset_s=126641.7, sp3=sp3))
    mixed = from_rinex(obs, nav, SideInputs(truth=side.truth, truth_time_offset_s=126641.7, sp3=sp3))
    assert sp3_only.ephemerides == () and sp3_only.iono is None and mixed.precise_orbits is not None

    # orbits at the observation epochs: precise vs broadcast, same figures as tests/test_orbits.py
    table = EphemerisTable.from_records(broadcast.ephemerides)
    src = orbit_source(mixed)
    o = broadcast.obs
    t = o.epoch_t_gps_s[o.epoch_index]
    a = src._precise_states(o.sat_id, t)
    b = satellite_states(table, o.sat_id, t)
    for system, limit in (("G", 3.0), ("R", 6.0)):
        m = a.valid & b.valid & (o.system == system)
        d = np.linalg.norm(a.p_ecef_m[m] - b.p_ecef_m[m], axis=1)
        rms = np.sqrt(np.mean(d**2))
        print(f"Berlin broadcast vs SP3 at the observations, {system}: RMS {rms:.2f} m, max {d.max():.2f} m")
        assert rms < limit

    h = {}
    for name, log in (("broadcast", broadcast), ("sp3 only", sp3_only), ("sp3 + nav", mixed)):
        sol = solve_spp(log.obs, orbit_source(log), log.iono)
        h[name] = error_stats_m(horizontal_errors_m(sol.t_gps_s, sol.p_ecef_m, log.truth)).h_rmse_m
    print("Berlin fgo-spp h_rmse: " + ", ".join(f"{k} {v:.2f} m" for k, v in h.items()))
    # SP3 only has no ionosphere model (no nav file) and no group delays: a few metres allowed
    assert abs(h["sp3 only"] - h["broadcast"]) < 3.0
    # with the nav files for the ionosphere the orbit/clock change is sub-metre on the solution
    assert abs(h["sp3 + nav"] - h["broadcast"]) < 1.5


def test_fgo_convert_cli_errors_for_sp3_options(berlin_dir, sp3_file, tmp_path, capsys):
    from gnss_io.cli import convert_main

    obs = berlin_dir / "Berlin_Potsdamer_Platz.obs"
    nav = str(berlin_dir / "brdc1580.16n")
    cases = [
        (["rinex", str(obs)], "(or precise orbits: --sp3)"),
        (["rinex", str(obs), nav, "--clk", str(berlin_dir / "gbm19001.sp3")], "--clk needs --sp3"),
        # the synthetic file spans 00:00-06:00 of the drive's day, the drive is at 11:10
        (["rinex", str(obs), "--sp3", str(sp3_file)], "precise orbit times (GPS week 1900 TOW 86400-108000) do not "
                                                      "overlap the observations"),
        (["rinex", str(obs), "--sp3", str(berlin_dir / "brdc1580.16n")], "not an SP3 file"),
    ]
    for i, (argv, message) in enumerate(cases):
        assert convert_main([*argv, "-o", str(tmp_path / f"{i}.mcap")]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("fgo-convert: error: ") and message in err[0], err
    assert not any(tmp_path.iterdir())


def test_berlin_fgo_run_on_an_sp3_only_log_matches_broadcast(berlin_dir, tmp_path):
    # The smoother takes its satellites from the log through orbit_source: an SP3-only log of the
    # first 250 epochs (50 s, odometry) runs end to end and lands near the broadcast run.
    import json
    from dataclasses import replace

    from evaluation.run_cli import main
    from gnss_io.convert import SideInputs, from_rinex

    d = berlin_dir
    kw = dict(truth=d / "ground_truth_librsf.txt", truth_time_offset_s=126641.7,
              odometry=d / "librsf_input_preprocessed.txt")
    obs_path = d / "Berlin_Potsdamer_Platz.obs"
    h = {}
    for name, nav, sp3 in (("broadcast", [d / "brdc1580.16n", d / "brdc1580.16g"], ()),
                           ("sp3 only", [], (d / "gbm19001.sp3",))):
        log = from_rinex(obs_path, nav, SideInputs(**kw, sp3=sp3))
        log = replace(log, obs=ObservationTable.from_epochs([log.obs.epoch(i) for i in range(250)]))
        write_log(tmp_path / f"{len(h)}.mcap", log)
        out = tmp_path / f"out{len(h)}"
        assert main([str(tmp_path / f"{len(h)}.mcap"), "--gate", "passthrough", "--out", str(out), "--no-viewer",
                     "--no-progress"]) == 0
        s = json.loads((out / "summary.json").read_text())
        assert s["epochs_fgo"] == 250
        h[name] = s["h_rmse_m"]
    print("Berlin fgo-run passthrough, first 250 epochs, h_rmse: " + ", ".join(f"{k} {v:.2f} m" for k, v in h.items()))
    # no ionosphere model and no group delays in the SP3-only log: a few metres allowed
    assert abs(h["sp3 only"] - h["broadcast"]) < 3.0
