"""Propagation corrections and line-of-sight geometry: pure, vectorised functions.

Sign conventions (one place): the modelled pseudorange is

    ρ = geometric_range_m(rx_ecef_m=p_rx, sat_ecef_m=p_sat) + c·(dt_rx − dt_sat) + iono + tropo,
    geometric_range_m = |p_sat − p_rx| + sagnac_m(rx_ecef_m=p_rx, sat_ecef_m=p_sat),

with the satellite at transmit time and the receiver at receive time, both in ECEF *of their
own epochs* (what :mod:`gnss_io.orbits` returns). ``sagnac_m`` is the Earth rotation during
the signal's flight, the same term GTSAM's ``PseudorangeFactor`` adds (checked in
tests/test_corrections.py), and RTKLIB's ``geodist``.

Atmosphere models follow RTKLIB 2.4.3 (``rtkcmn.c``: ``ionmodel``, ``tropmodel``) term for term,
so results are comparable with RTKLIB single-point solutions; both return 0 below the
horizon, as RTKLIB does.
"""

from __future__ import annotations

import logging

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

from gnss_io.types import SECONDS_PER_WEEK, SPEED_OF_LIGHT_MPS, KlobucharParams
from gnss_io.vec3 import norm3

__all__ = [
    "OMEGA_E_WGS84_RADPS",
    "FREQ_L1_HZ",
    "KLOBUCHAR_DEFAULT",
    "elevation_azimuth_rad",
    "elevation_azimuth_at_rad",
    "sagnac_m",
    "geometric_range_m",
    "klobuchar_delay_m",
    "saastamoinen_delay_m",
]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: WGS 84 Earth rotation rate (rad/s), as in IS-GPS-200 and GTSAM's PseudorangeFactor.
OMEGA_E_WGS84_RADPS = 7.2921151467e-5
FREQ_L1_HZ = 1575.42e6
#: RTKLIB's fallback Klobuchar coefficients (rtkcmn.c ``ion_default``, 2004/1/1), used when a
#: log has no broadcast ionosphere parameters.
KLOBUCHAR_DEFAULT = KlobucharParams(
    alpha=(0.1118e-07, -0.7451e-08, -0.5961e-07, 0.1192e-06),
    beta=(0.1167e06, -0.2294e06, -0.1311e06, 0.1049e07),
)


def elevation_azimuth_rad(*, rx_ecef_m: ArrayLike, sat_ecef_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Elevation and azimuth of satellites seen from receivers (WGS 84 ellipsoid normal).

    Parameters
    ----------
    rx_ecef_m : (N, 3) or (3,) receiver ECEF position, m (one receiver for all rows if (3,)).
    sat_ecef_m : (N, 3) satellite ECEF positions, m.

    Returns
    -------
    el_rad : (N,) elevation in [−π/2, π/2].
    az_rad : (N,) azimuth in [0, 2π), clockwise from north.
    """
    p_sat = np.atleast_2d(np.asarray(sat_ecef_m, dtype=np.float64))
    p_rx = np.broadcast_to(np.asarray(rx_ecef_m, dtype=np.float64), p_sat.shape)
    lat0, lon0, _h0 = pymap3d.ecef2geodetic(p_rx[:, 0], p_rx[:, 1], p_rx[:, 2], deg=False)
    return elevation_azimuth_at_rad(rx_ecef_m=p_rx, lat0_rad=lat0, lon0_rad=lon0, sat_ecef_m=p_sat)


def elevation_azimuth_at_rad(*, rx_ecef_m: ArrayLike, lat0_rad: ArrayLike, lon0_rad: ArrayLike,
                             sat_ecef_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """:func:`elevation_azimuth_rad` for receivers whose geodetic latitude/longitude (rad) are
    already known: skips the iterative ECEF→geodetic step (batch solvers reuse it per epoch)."""
    p_sat = np.atleast_2d(np.asarray(sat_ecef_m, dtype=np.float64))
    d = p_sat - np.asarray(rx_ecef_m, dtype=np.float64)
    # deg=False: pymap3d then takes lat0/lon0 in radians.
    e, n, u = pymap3d.uvw2enu(d[:, 0], d[:, 1], d[:, 2], lat0_rad, lon0_rad, deg=False)
    el = np.arctan2(u, np.hypot(e, n))
    az = np.mod(np.arctan2(e, n), 2.0 * np.pi)
    az = np.where(az >= 2.0 * np.pi, 0.0, az)  # mod of −0.0/−tiny rounds to 2π
    return np.asarray(el, dtype=np.float64), np.asarray(az, dtype=np.float64)


def sagnac_m(*, rx_ecef_m: ArrayLike, sat_ecef_m: ArrayLike) -> FloatArray:
    """Earth-rotation (Sagnac) range term ω_E/c·(x_s·y_r − y_s·x_r), m, shape (N,).

    The receiver turns with the Earth while the signal flies; add this to |p_sat − p_rx|
    (satellite at transmit time, receiver at receive time, each in ECEF of its own epoch).
    Inputs (N, 3), or (3,) for one receiver. At most ~40 m for a satellite on the horizon.
    """
    s = np.asarray(sat_ecef_m, dtype=np.float64)
    r = np.asarray(rx_ecef_m, dtype=np.float64)
    return OMEGA_E_WGS84_RADPS / SPEED_OF_LIGHT_MPS * (s[..., 0] * r[..., 1] - s[..., 1] * r[..., 0])


def geometric_range_m(*, rx_ecef_m: ArrayLike, sat_ecef_m: ArrayLike) -> FloatArray:
    """Range |p_sat − p_rx| + Sagnac term, m, shape (N,); inputs (N, 3), or (3,) for the receiver."""
    s = np.asarray(sat_ecef_m, dtype=np.float64)
    r = np.asarray(rx_ecef_m, dtype=np.float64)
    return norm3(s - r) + sagnac_m(rx_ecef_m=r, sat_ecef_m=s)


def klobuchar_delay_m(
    iono: KlobucharParams | None,
    lat_rad: ArrayLike,
    lon_rad: ArrayLike,
    el_rad: ArrayLike,
    az_rad: ArrayLike,
    t_gps_s: ArrayLike,
    freq_hz: ArrayLike = FREQ_L1_HZ,
) -> FloatArray:
    """Broadcast (Klobuchar) ionospheric group delay, m, IS-GPS-200 §20.3.3.5.2.5.

    Computed at L1 as RTKLIB ``ionmodel`` does, then scaled by (f_L1/f)² for other carriers
    (first-order ionosphere). All inputs broadcast against each other.

    Parameters
    ----------
    iono : broadcast coefficients; None uses :data:`KLOBUCHAR_DEFAULT` (as RTKLIB).
    lat_rad, lon_rad : receiver geodetic latitude and longitude, rad.
    el_rad, az_rad : satellite elevation and azimuth, rad.
    t_gps_s : GPS time, s (only the time of day matters).
    freq_hz : carrier frequency, Hz.

    Returns
    -------
    Delay in metres (positive: the code arrives late); 0 where ``el_rad <= 0``.
    """
    p = iono if iono is not None and np.any(np.asarray(iono.alpha + iono.beta) != 0) else KLOBUCHAR_DEFAULT
    a0, a1, a2, a3 = p.alpha
    b0, b1, b2, b3 = p.beta
    lat, lon, el, az, t, f = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in
                                                   (lat_rad, lon_rad, el_rad, az_rad, t_gps_s, freq_hz)))
    el_sc = np.maximum(el, 0.0) / np.pi  # semicircles; below the horizon is masked at the end
    psi = 0.0137 / (el_sc + 0.11) - 0.022  # Earth-centred angle to the pierce point, semicircles
    phi = np.clip(lat / np.pi + psi * np.cos(az), -0.416, 0.416)
    lam = lon / np.pi + psi * np.sin(az) / np.cos(phi * np.pi)
    phi_m = phi + 0.064 * np.cos((lam - 1.617) * np.pi)  # geomagnetic latitude
    tow = np.mod(t, SECONDS_PER_WEEK)
    local_s = np.mod(43200.0 * lam + tow, 86400.0)
    slant = 1.0 + 16.0 * (0.53 - el_sc) ** 3
    amp = np.maximum(a0 + phi_m * (a1 + phi_m * (a2 + phi_m * a3)), 0.0)
    per = np.maximum(b0 + phi_m * (b1 + phi_m * (b2 + phi_m * b3)), 72000.0)
    x = 2.0 * np.pi * (local_s - 50400.0) / per
    delay_s = slant * np.where(np.abs(x) < 1.57, 5e-9 + amp * (1.0 + x * x * (-0.5 + x * x / 24.0)), 5e-9)
    scale = (FREQ_L1_HZ / f) ** 2
    return np.where(el > 0.0, SPEED_OF_LIGHT_MPS * delay_s * scale, 0.0)


def saastamoinen_delay_m(
    lat_rad: ArrayLike,
    h_m: ArrayLike,
    el_rad: ArrayLike,
    *,
    rel_humidity: float = 0.7,
) -> FloatArray:
    """Tropospheric delay, m: Saastamoinen model with a standard atmosphere.

    Term for term RTKLIB 2.4.3 ``tropmodel`` (pressure 1013.25 hPa and 15 °C at sea level with
    the standard lapse rates, relative humidity 0.7 as RTKLIB's ``pntpos`` passes), mapped by
    1/cos(zenith angle). About 2.3 m hydrostatic + 0.12 m wet at zenith at sea level.

    Parameters
    ----------
    lat_rad : receiver geodetic latitude, rad.
    h_m : receiver ellipsoidal height, m (RTKLIB uses it as height above sea level).
    el_rad : satellite elevation, rad.
    rel_humidity : relative humidity in [0, 1].

    Returns
    -------
    Delay in metres; 0 where ``el_rad <= 0`` or the height is outside [−100 m, 10 km] (RTKLIB).
    """
    lat, h, el = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in (lat_rad, h_m, el_rad)))
    # Clipped so that far-off heights (an SPP iterate, an aircraft) stay finite before masking.
    hgt = np.clip(h, 0.0, 1e4)
    pres_hpa = 1013.25 * (1.0 - 2.2557e-5 * hgt) ** 5.2568
    temp_k = 15.0 - 6.5e-3 * hgt + 273.16
    e_hpa = 6.108 * rel_humidity * np.exp((17.15 * temp_k - 4684.0) / (temp_k - 38.45))
    cos_z = np.cos(np.pi / 2.0 - el)
    with np.errstate(divide="ignore", invalid="ignore"):  # cos z = 0 at the horizon (masked)
        dry = 0.0022768 * pres_hpa / (1.0 - 0.00266 * np.cos(2.0 * lat) - 0.00028 * hgt / 1e3) / cos_z
        wet = 0.002277 * (1255.0 / temp_k + 0.05) * e_hpa / cos_z
    ok = (el > 0.0) & (h >= -100.0) & (h <= 1e4)
    return np.where(ok, dry + wet, 0.0)
