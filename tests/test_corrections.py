"""Geometry and atmosphere corrections: edge-case tables, RTKLIB as reference, GTSAM's sign."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gnss_io.corrections import (
    FREQ_L1_HZ,
    KLOBUCHAR_DEFAULT,
    elevation_azimuth_rad,
    geometric_range_m,
    klobuchar_delay_m,
    saastamoinen_delay_m,
    sagnac_m,
)
from gnss_io.types import SPEED_OF_LIGHT_MPS, KlobucharParams, gps_seconds

# Broadcast coefficients of brdc1580.16n (2016-06-06).
IONO = KlobucharParams(alpha=(0.6519e-08, 0.2235e-07, -0.5960e-07, -0.1192e-06),
                       beta=(0.8602e05, 0.9830e05, -0.6554e05, -0.5243e06))
ANGLE_ATOL_RAD = 1e-9  # 2 cm at 20,000 km: far below any use, far above round-off


def _geodetic_to_ecef_m(lat_rad: float, lon_rad: float, h_m: float) -> np.ndarray:
    a, f = 6378137.0, 1.0 / 298.257223563  # WGS 84
    e2 = f * (2.0 - f)
    n = a / np.sqrt(1.0 - e2 * np.sin(lat_rad) ** 2)
    return np.array([(n + h_m) * np.cos(lat_rad) * np.cos(lon_rad),
                     (n + h_m) * np.cos(lat_rad) * np.sin(lon_rad),
                     (n * (1.0 - e2) + h_m) * np.sin(lat_rad)])


def _enu_axes(lat_rad: float, lon_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sl, cl, sp, cp = np.sin(lon_rad), np.cos(lon_rad), np.sin(lat_rad), np.cos(lat_rad)
    return np.array([-sl, cl, 0.0]), np.array([-sp * cl, -sp * sl, cp]), np.array([cp * cl, cp * sl, sp])


# --------------------------------------------------------------------------- elevation, azimuth

# (receiver lat, lon, h) x (true elevation, azimuth), degrees; satellite placed 20,200 km away.
GEOMETRY_CASES = [
    ((52.51, 13.37, 80.0), (90.0, None)),      # zenith: azimuth undefined
    ((52.51, 13.37, 80.0), (0.0, 90.0)),       # horizon, due east
    ((0.0, 0.0, 0.0), (0.0, 180.0)),           # horizon, due south, on the equator
    ((-33.9, 151.2, 30.0), (30.0, 0.0)),       # north (azimuth 0, not 2π)
    ((-33.9, 151.2, 30.0), (45.0, 225.0)),     # south-west, southern hemisphere
    ((89.9, -120.0, 2000.0), (10.0, 300.0)),   # near the pole
    ((35.0, -100.0, 0.0), (-90.0, None)),      # nadir
]


@pytest.mark.parametrize(("rx", "aer"), GEOMETRY_CASES)
def test_elevation_azimuth_edge_cases(rx, aer):
    lat, lon, h = np.deg2rad(rx[0]), np.deg2rad(rx[1]), rx[2]
    el_true = np.deg2rad(aer[0])
    az_true = np.deg2rad(aer[1] if aer[1] is not None else 0.0)
    east, north, up = _enu_axes(lat, lon)
    direction = np.cos(el_true) * (np.sin(az_true) * east + np.cos(az_true) * north) + np.sin(el_true) * up
    p_rx = _geodetic_to_ecef_m(lat, lon, h)
    el, az = elevation_azimuth_rad(rx_ecef_m=p_rx, sat_ecef_m=(p_rx + 2.02e7 * direction)[None, :])
    assert el.shape == az.shape == (1,)
    assert el[0] == pytest.approx(el_true, abs=ANGLE_ATOL_RAD)
    if aer[1] is not None:
        assert 0.0 <= az[0] < 2.0 * np.pi
        assert np.angle(np.exp(1j * (az[0] - az_true))) == pytest.approx(0.0, abs=ANGLE_ATOL_RAD)


def test_elevation_azimuth_one_receiver_many_satellites_equals_row_by_row():
    rng = np.random.default_rng(7)
    p_rx = _geodetic_to_ecef_m(np.deg2rad(52.5), np.deg2rad(13.4), 50.0)
    p_sat = rng.normal(size=(20, 3)) * 1.5e7 + p_rx
    el, az = elevation_azimuth_rad(rx_ecef_m=p_rx, sat_ecef_m=p_sat)
    el_rows, az_rows = elevation_azimuth_rad(rx_ecef_m=np.tile(p_rx, (20, 1)), sat_ecef_m=p_sat)
    assert np.array_equal(el, el_rows) and np.array_equal(az, az_rows)


# --------------------------------------------------------------------------- Sagnac vs GTSAM

def test_range_with_sagnac_equals_gtsam_pseudorange_factor_error(berlin_dir: Path):
    gtsam = pytest.importorskip("gtsam")
    from gnss_io.orbits import EphemerisTable, satellite_states
    from gnss_io.readers.rinex_nav import read_rinex_nav

    records, _ = read_rinex_nav([berlin_dir / "brdc1580.16n"])
    table = EphemerisTable.from_records(records)
    first = (berlin_dir / "ground_truth_librsf.txt").read_text().splitlines()[0].split()
    p_rx = np.array([float(x) for x in first[2:5]])
    sats = np.array([f"G{i:02d}" for i in range(1, 33)])
    states = satellite_states(table, sats, np.full(sats.size, gps_seconds(1900, 126641.7)))
    el, _ = elevation_azimuth_rad(rx_ecef_m=p_rx, sat_ecef_m=states.p_ecef_m)
    ok = states.valid & (el > 0)
    p_sat, clk_sat = states.p_ecef_m[ok], states.clk_s[ok]
    rng = np.random.default_rng(42)
    dt_rx_s = 3.2e-4
    rho = geometric_range_m(rx_ecef_m=p_rx, sat_ecef_m=p_sat) + rng.normal(0.0, 30.0, ok.sum())  # any pseudorange
    ours = geometric_range_m(rx_ecef_m=p_rx, sat_ecef_m=p_sat) + SPEED_OF_LIGHT_MPS * (dt_rx_s - clk_sat) - rho

    values = gtsam.Values()
    values.insert(0, gtsam.Point3(*p_rx))
    values.insert(1, dt_rx_s)
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
    theirs = np.array([
        gtsam.PseudorangeFactor(0, 1, float(r), p, float(c), noise).unwhitenedError(values)[0]
        for r, p, c in zip(rho, p_sat, clk_sat)
    ])
    # The Sagnac term is metres here, so a sign or frame mismatch could not hide below 1 mm.
    assert np.max(np.abs(sagnac_m(rx_ecef_m=p_rx, sat_ecef_m=p_sat))) > 1.0
    assert np.max(np.abs(theirs - ours)) < 1e-3


# --------------------------------------------------------------------------- Klobuchar

def test_klobuchar_equals_rtklib_ionmodel_on_random_cases():
    prk = pytest.importorskip("pyrtklib")
    rng = np.random.default_rng(3)
    n = 200
    lat, lon = rng.uniform(-1.4, 1.4, n), rng.uniform(-np.pi, np.pi, n)
    el, az = rng.uniform(0.01, np.pi / 2, n), rng.uniform(0.0, 2 * np.pi, n)
    tow = rng.uniform(0.0, 604800.0, n)
    ion = prk.Arr1Ddouble(8)
    for i, v in enumerate(IONO.alpha + IONO.beta):
        ion[i] = v
    ref = np.empty(n)
    for i in range(n):
        pos, azel = prk.Arr1Ddouble(3), prk.Arr1Ddouble(2)
        pos[0], pos[1], pos[2] = lat[i], lon[i], 100.0
        azel[0], azel[1] = az[i], el[i]
        ref[i] = prk.ionmodel(prk.gpst2time(1900, float(tow[i])), ion, pos, azel)
    ours = klobuchar_delay_m(IONO, lat, lon, el, az, gps_seconds(1900, tow))
    assert np.max(np.abs(ours - ref)) < 1e-6  # 1 µm: same formula, double precision


def test_klobuchar_night_time_floor_is_5_ns_times_the_slant_factor():
    # Local midnight at the zenith: the cosine term is off (|x| > 1.57), IS-GPS-200 leaves the
    # constant 5 ns, times the obliquity factor F = 1 + 16·(0.53 − 0.5)³ = 1.000432.
    delay = klobuchar_delay_m(IONO, 0.0, 0.0, np.pi / 2, 0.0, gps_seconds(1900, 86400.0))
    assert delay == pytest.approx(SPEED_OF_LIGHT_MPS * 5e-9 * 1.000432, abs=1e-9)


def test_klobuchar_afternoon_exceeds_night_and_scales_with_frequency_squared():
    lat, lon = np.deg2rad(52.5), np.deg2rad(13.4)
    t_14h_local = gps_seconds(1900, 86400.0 + 14 * 3600.0 - 13.4 / 15.0 * 3600.0)
    day = klobuchar_delay_m(IONO, lat, lon, np.deg2rad(40.0), 0.0, t_14h_local)
    night = klobuchar_delay_m(IONO, lat, lon, np.deg2rad(40.0), 0.0, t_14h_local + 12 * 3600.0)
    assert day > night > 0
    l2 = klobuchar_delay_m(IONO, lat, lon, np.deg2rad(40.0), 0.0, t_14h_local, freq_hz=1227.60e6)
    assert l2 / day == pytest.approx((FREQ_L1_HZ / 1227.60e6) ** 2, rel=1e-12)


def test_klobuchar_below_horizon_is_zero_and_none_uses_rtklib_default():
    t = gps_seconds(1900, 126641.7)
    assert klobuchar_delay_m(IONO, 0.9, 0.2, np.array([0.0, -0.1]), 0.0, t).tolist() == [0.0, 0.0]
    assert klobuchar_delay_m(None, 0.9, 0.2, 0.5, 1.0, t) == klobuchar_delay_m(KLOBUCHAR_DEFAULT, 0.9, 0.2, 0.5, 1.0, t)


# --------------------------------------------------------------------------- Saastamoinen

def test_saastamoinen_zenith_hydrostatic_delay_at_sea_level_is_2_307_m():
    # Saastamoinen's zenith hydrostatic delay 0.0022768·P with P = 1013.25 hPa at 45° latitude
    # (where the gravity correction cos 2φ vanishes): 2.3070 m.
    dry = saastamoinen_delay_m(np.deg2rad(45.0), 0.0, np.pi / 2, rel_humidity=0.0)
    assert dry == pytest.approx(0.0022768 * 1013.25, abs=1e-6)


def test_saastamoinen_zenith_total_at_sea_level_with_rtklib_humidity():
    # 70 % humidity at 15 °C: water vapour pressure ~12 hPa, wet delay ~0.12 m on top.
    total = saastamoinen_delay_m(np.deg2rad(45.0), 0.0, np.pi / 2)
    assert 2.38 < total < 2.48


def test_saastamoinen_maps_with_one_over_sine_of_elevation():
    zenith = saastamoinen_delay_m(0.9, 100.0, np.pi / 2)
    assert saastamoinen_delay_m(0.9, 100.0, np.deg2rad(30.0)) == pytest.approx(2.0 * zenith, rel=1e-12)


def test_saastamoinen_equals_rtklib_tropmodel_on_random_cases():
    prk = pytest.importorskip("pyrtklib")
    rng = np.random.default_rng(5)
    n = 200
    lat, h = rng.uniform(-1.5, 1.5, n), rng.uniform(-200.0, 12000.0, n)
    el = rng.uniform(-0.2, np.pi / 2, n)
    ref = np.empty(n)
    for i in range(n):
        pos, azel = prk.Arr1Ddouble(3), prk.Arr1Ddouble(2)
        pos[0], pos[1], pos[2] = lat[i], 0.3, h[i]
        azel[0], azel[1] = 0.0, el[i]
        ref[i] = prk.tropmodel(prk.gpst2time(1900, 0.0), pos, azel, 0.7)
    ours = saastamoinen_delay_m(lat, h, el)
    assert np.any(ours == 0.0) and np.any(ours > 0.0)  # the table covers both branches
    assert np.max(np.abs(ours - ref)) < 1e-9
