"""Satellite positions, velocities and clocks from broadcast ephemerides, vectorised.

Contract (read this before using the states):

- Every state is in the **ECEF frame at the epoch it is evaluated at** (``t_gps_s`` of
  :func:`satellite_states`, the transmit time for :func:`transmit_states`). No Earth-rotation
  (Sagnac) correction is applied here: GTSAM's ``PseudorangeFactor`` adds the Sagnac term
  itself, and so does :func:`gnss_io.corrections.geometric_range_m` used by our SPP. Rotating the
  satellite into the receive-time frame here as well would count the effect twice (up to ~40 m).
- ``clk_s`` is the satellite clock offset for a **single-frequency** user of the L1 C/A, E1 or
  B1I signal: clock polynomial + periodic relativistic correction − group delay (GPS/QZSS TGD,
  Galileo BGD, BeiDou TGD1). GLONASS: −τn + γn·(t − tb) (relativity is in the broadcast clock).
  Pseudorange model: ρ = |p_sat(t_tx) − p_rx| + sagnac + c·(dt_rx − clk_s) + atmosphere.
- Times are GPS seconds since 1980-01-06 (BeiDou records were converted to GPS time at parse).

Algorithms: Keplerian orbits per IS-GPS-200 Table 20-IV with each system's μ and Ω̇_E
(Galileo OS SIS ICD §5.1.1, BeiDou B1I ICD §5.2.4; BeiDou GEO satellites with the −5° tilt
of BDS-SIS-ICD-B1I-3.0 §5.2.4.12), with analytic velocities (time derivative of the same
expressions, so velocity and position are consistent to round-off). GLONASS: RK4 integration of
the PZ-90 equations of motion (GLONASS ICD 5.1 §A.3.1.2: central body + J2 + Earth rotation,
luni-solar acceleration held constant as broadcast) from tb to t.

Everything is vectorised over observations; the only loops are fixed-count iterations
(Kepler's equation, RK4 steps), each over whole arrays.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Mapping, Protocol, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gnss_io.types import (
    SECONDS_PER_WEEK,
    SPEED_OF_LIGHT_MPS,
    Ephemeris,
    GlonassEphemeris,
    KeplerEphemeris,
)

__all__ = [
    "MAX_EPHEMERIS_AGE_S",
    "KeplerColumns",
    "GlonassColumns",
    "EphemerisTable",
    "EphemerisSelection",
    "SatelliteStates",
    "SatelliteSource",
    "select_ephemeris",
    "satellite_states",
    "transmit_states",
    "is_beidou_geo",
    "glonass_rk4_step",
]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

# Gravitational constants (m^3/s^2) and Earth rotation rates (rad/s) as each system's ICD fixes
# them: the broadcast parameters were fitted with these, so using another system's value
# costs metres (μ differs by 6e8 m^3/s^2 between GPS and Galileo: ~1 m along-track per hour).
_MU = {"G": 3.986005e14, "J": 3.986005e14, "E": 3.986004418e14, "C": 3.986004418e14}
_OMEGA_E = {"G": 7.2921151467e-5, "J": 7.2921151467e-5, "E": 7.2921151467e-5, "C": 7.292115e-5}
#: GLONASS PZ-90 constants (GLONASS ICD edition 5.1, 2008, Table 3.2 / §A.3.1.2).
_MU_GLO = 3.9860044e14
_AE_GLO_M = 6378136.0
_J2_GLO = 1.0826257e-3
_OMEGA_E_GLO = 7.292115e-5
#: BDT = GPST − 14 s (BeiDou B1I ICD §5.1.3); BDT week 0 starts at GPS week 1356.
_BDT_OFFSET_S = 14.0
#: BeiDou GEO tilt of the orbit-plane frame (B1I ICD §5.2.4.12).
_BDS_GEO_TILT_RAD = np.deg2rad(-5.0)
#: RK4 step for GLONASS; RTKLIB uses 60 s, errors scale with h^4, 30 s keeps them well below 1 mm.
_GLO_STEP_S = 30.0
_KEPLER_ITERATIONS = 10  # Newton from E = M converges to 1e-15 rad for e < 0.1 in 4; margin.

#: Largest |t − toe| (s) at which a record is used, per system. GPS/QZSS records are fitted
#: over 4 h (±2 h about toe, longer if the fit interval says so), Galileo uploads are valid
#: for ±2 h in practice, BeiDou broadcasts hourly, GLONASS every 30 min (±15 min plus margin).
MAX_EPHEMERIS_AGE_S: Mapping[str, float] = {"G": 7200.0, "J": 7200.0, "E": 7200.0, "C": 3600.0, "R": 1200.0}

_KEPLER_SYSTEMS = ("G", "J", "E", "C")


_BDS_GEO_PRNS = frozenset(list(range(1, 6)) + list(range(59, 64)))


def is_beidou_geo(sat_id: ArrayLike) -> NDArray[np.bool_]:
    """True for BeiDou geostationary satellites (C01–C05, C59–C63), shape ``(N,)``."""
    ids = np.asarray(sat_id, dtype="<U3").reshape(-1).tolist()
    return np.array([s[:1] == "C" and s[1:].isdigit() and int(s[1:]) in _BDS_GEO_PRNS for s in ids], dtype=bool)


# --------------------------------------------------------------------------- tables

@dataclass(frozen=True)
class KeplerColumns:
    """Keplerian records as columns, shape ``(M,)`` each, sorted by ``(sat_id, toe_gps_s)``.

    Same fields and units as :class:`gnss_io.types.KeplerEphemeris`, plus ``system``
    (``G``/``J``/``E``/``C``) and ``beidou_geo`` (GEO satellites need their own rotation).
    """

    sat_id: NDArray[np.str_]
    system: NDArray[np.str_]
    toc_gps_s: FloatArray
    toe_gps_s: FloatArray
    af0_s: FloatArray
    af1_sps: FloatArray
    af2_sps2: FloatArray
    sqrt_a_sqrtm: FloatArray
    e: FloatArray
    i0_rad: FloatArray
    omega0_rad: FloatArray
    omega_rad: FloatArray
    m0_rad: FloatArray
    delta_n_radps: FloatArray
    idot_radps: FloatArray
    omega_dot_radps: FloatArray
    cuc_rad: FloatArray
    cus_rad: FloatArray
    crc_m: FloatArray
    crs_m: FloatArray
    cic_rad: FloatArray
    cis_rad: FloatArray
    tgd_s: FloatArray
    iode: NDArray[np.int64]
    health: NDArray[np.int64]
    ura_m: FloatArray
    fit_interval_s: FloatArray
    beidou_geo: NDArray[np.bool_]

    def __len__(self) -> int:
        return int(self.sat_id.shape[0])


@dataclass(frozen=True)
class GlonassColumns:
    """GLONASS records as columns, sorted by ``(sat_id, toe_gps_s)``.

    ``p_ecef_m``, ``v_ecef_mps``, ``a_ecef_mps2`` have shape ``(M, 3)`` (PZ-90 at tb), the
    others ``(M,)``; units as in :class:`gnss_io.types.GlonassEphemeris`.
    """

    sat_id: NDArray[np.str_]
    toe_gps_s: FloatArray
    p_ecef_m: FloatArray
    v_ecef_mps: FloatArray
    a_ecef_mps2: FloatArray
    clk_bias_s: FloatArray
    clk_rel_freq: FloatArray
    freq_slot: NDArray[np.int64]
    health: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.sat_id.shape[0])


_KEPLER_FLOAT_FIELDS = (
    "toc_gps_s", "toe_gps_s", "af0_s", "af1_sps", "af2_sps2", "sqrt_a_sqrtm", "e", "i0_rad",
    "omega0_rad", "omega_rad", "m0_rad", "delta_n_radps", "idot_radps", "omega_dot_radps",
    "cuc_rad", "cus_rad", "crc_m", "crs_m", "cic_rad", "cis_rad", "tgd_s", "ura_m", "fit_interval_s",
)


@dataclass(frozen=True)
class EphemerisTable:
    """All broadcast records of a log in columnar form (built once, queried many times)."""

    kepler: KeplerColumns
    glonass: GlonassColumns

    def __len__(self) -> int:
        return len(self.kepler) + len(self.glonass)

    def transmit_states(self, sat_id: ArrayLike, t_rx_gps_s: ArrayLike, pr_m: ArrayLike) -> "SatelliteStates":
        """:func:`transmit_states` on these records (the :class:`SatelliteSource` interface)."""
        return transmit_states(self, sat_id, t_rx_gps_s, pr_m)

    @staticmethod
    def from_records(records: Sequence[Ephemeris]) -> "EphemerisTable":
        """Columns from :class:`KeplerEphemeris` / :class:`GlonassEphemeris` records.

        Records of systems without a Keplerian or GLONASS model (e.g. SBAS) do not exist as
        types; anything else raises ``TypeError``. Order of ``records`` does not matter.
        """
        kep = [r for r in records if isinstance(r, KeplerEphemeris)]
        glo = [r for r in records if isinstance(r, GlonassEphemeris)]
        if len(kep) + len(glo) != len(records):
            bad = next(r for r in records if not isinstance(r, (KeplerEphemeris, GlonassEphemeris)))
            raise TypeError(f"not an ephemeris record: {type(bad).__name__}")
        kep.sort(key=lambda r: (r.sat_id, r.toe_gps_s))
        glo.sort(key=lambda r: (r.sat_id, r.toe_gps_s))

        sat = np.array([r.sat_id for r in kep], dtype="<U3")
        kcols = {f: np.array([getattr(r, f) for r in kep], dtype=np.float64) for f in _KEPLER_FLOAT_FIELDS}
        kepler = KeplerColumns(
            sat_id=sat, system=sat.astype("<U1"),
            iode=np.array([r.iode for r in kep], dtype=np.int64),
            health=np.array([r.health for r in kep], dtype=np.int64),
            beidou_geo=is_beidou_geo(sat),
            **kcols,
        )
        unknown = set(kepler.system.tolist()) - set(_KEPLER_SYSTEMS)
        if unknown:
            raise ValueError(f"Keplerian records of unsupported systems: {sorted(unknown)}")

        def vec(name: str) -> FloatArray:
            return np.array([getattr(r, name) for r in glo], dtype=np.float64).reshape(len(glo), 3)

        glonass = GlonassColumns(
            sat_id=np.array([r.sat_id for r in glo], dtype="<U3"),
            toe_gps_s=np.array([r.toe_gps_s for r in glo], dtype=np.float64),
            p_ecef_m=vec("p_ecef_m"), v_ecef_mps=vec("v_ecef_mps"), a_ecef_mps2=vec("a_ecef_mps2"),
            clk_bias_s=np.array([r.clk_bias_s for r in glo], dtype=np.float64),
            clk_rel_freq=np.array([r.clk_rel_freq for r in glo], dtype=np.float64),
            freq_slot=np.array([r.freq_slot for r in glo], dtype=np.int64),
            health=np.array([r.health for r in glo], dtype=np.int64),
        )
        return EphemerisTable(kepler, glonass)


# --------------------------------------------------------------------------- selection

@dataclass(frozen=True)
class EphemerisSelection:
    """Which record serves each query, shape ``(N,)`` each.

    ``kepler_row`` indexes ``table.kepler`` (−1 where the query is GLONASS or unmatched),
    ``glonass_row`` indexes ``table.glonass`` (−1 otherwise); ``valid`` marks matched queries.
    """

    kepler_row: NDArray[np.int64]
    glonass_row: NDArray[np.int64]
    valid: NDArray[np.bool_]


_KEY_STRIDE_S = 1e10  # > any GPS time until 2297: keeps satellites apart in one sorted key


def select_ephemeris(
    table: EphemerisTable,
    sat_id: ArrayLike,
    t_gps_s: ArrayLike,
    *,
    max_age_s: Mapping[str, float] | None = None,
) -> EphemerisSelection:
    """For each ``(sat_id, t_gps_s)`` pick the healthy record with the nearest toe.

    Parameters
    ----------
    table : the records.
    sat_id : (N,) satellite ids (``G07``, ``R12``, ...).
    t_gps_s : (N,) or scalar query time, GPS seconds.
    max_age_s : per-system largest |t − toe| (s); defaults to :data:`MAX_EPHEMERIS_AGE_S`.
        GPS/QZSS records whose fit interval is longer than 4 h get half their fit interval.

    Returns
    -------
    EphemerisSelection with ``valid`` false where no healthy record is close enough
    (unknown satellite, unsupported system, NaN time, gap in the records).
    """
    ages = dict(MAX_EPHEMERIS_AGE_S)
    if max_age_s is not None:
        ages.update(max_age_s)
    sat_q = np.asarray(sat_id, dtype="<U3").reshape(-1)
    t_q = np.broadcast_to(np.asarray(t_gps_s, dtype=np.float64), sat_q.shape)
    n = sat_q.shape[0]
    kep, glo = table.kepler, table.glonass
    nk = len(kep)

    # One candidate list over both kinds of record: global row r < nk is Kepler row r,
    # otherwise GLONASS row r − nk. Only healthy records are candidates.
    cand_sat = np.concatenate([kep.sat_id, glo.sat_id]).astype("<U3")
    cand_toe = np.concatenate([kep.toe_gps_s, glo.toe_gps_s])
    kep_age = np.array([ages.get(sys_, 0.0) for sys_ in kep.system.tolist()], dtype=np.float64)
    kep_age = np.where(np.isin(kep.system, ("G", "J")), np.fmax(kep_age, 0.5 * kep.fit_interval_s), kep_age)
    cand_age = np.concatenate([kep_age, np.full(len(glo), ages.get("R", 0.0))])
    healthy = np.concatenate([kep.health == 0, glo.health == 0])
    rows = np.flatnonzero(healthy & (cand_age > 0) & np.isfinite(cand_toe))
    kep_row = np.full(n, -1, dtype=np.int64)
    glo_row = np.full(n, -1, dtype=np.int64)
    if rows.size == 0 or n == 0:
        return EphemerisSelection(kep_row, glo_row, np.zeros(n, dtype=bool))

    usat, code = np.unique(cand_sat[rows], return_inverse=True)
    key = code * _KEY_STRIDE_S + cand_toe[rows]
    order = np.argsort(key, kind="stable")
    key, rows, code = key[order], rows[order], code[order]

    q_code = np.clip(np.searchsorted(usat, sat_q), 0, usat.size - 1)
    known = (usat[q_code] == sat_q) & np.isfinite(t_q)
    q_key = q_code * _KEY_STRIDE_S + np.where(known, t_q, 0.0)
    right = np.clip(np.searchsorted(key, q_key), 0, key.size - 1)
    left = np.clip(right - 1, 0, key.size - 1)
    d_left = np.where(code[left] == q_code, np.abs(t_q - cand_toe[rows[left]]), np.inf)
    d_right = np.where(code[right] == q_code, np.abs(t_q - cand_toe[rows[right]]), np.inf)
    best = np.where(d_right < d_left, right, left)
    d_best = np.minimum(d_left, d_right)
    g = rows[best]
    valid = known & (d_best <= cand_age[g])
    is_kep = g < nk
    kep_row = np.where(valid & is_kep, g, -1).astype(np.int64)
    glo_row = np.where(valid & ~is_kep, g - nk, -1).astype(np.int64)
    return EphemerisSelection(kep_row, glo_row, valid)


# --------------------------------------------------------------------------- states

@dataclass(frozen=True)
class SatelliteStates:
    """Satellite states at ``t_gps_s`` in the ECEF frame of that same epoch (no Sagnac).

    Attributes
    ----------
    p_ecef_m : (N, 3) position, m (antenna phase centre for GPS broadcast orbits).
    v_ecef_mps : (N, 3) velocity in the rotating ECEF frame, m/s.
    clk_s : (N,) single-frequency (L1/E1/B1I/G1) clock offset incl. relativity and group delay, s.
    clk_drift_sps : (N,) clock drift, s/s.
    valid : (N,) a healthy record was found and the inputs were finite; rows with false are NaN.
    t_gps_s : (N,) epoch the states refer to (the transmit time for :func:`transmit_states`).
    tgd_s : (N,) the broadcast group delay already subtracted in ``clk_s`` (0 for GLONASS), so
        users of another signal (e.g. BeiDou B3I, to which the clock refers) can add it back.
    """

    p_ecef_m: FloatArray
    v_ecef_mps: FloatArray
    clk_s: FloatArray
    clk_drift_sps: FloatArray
    valid: NDArray[np.bool_]
    t_gps_s: FloatArray
    tgd_s: FloatArray

    def __len__(self) -> int:
        return int(self.valid.shape[0])


class SatelliteSource(Protocol):
    """Where satellite states come from: broadcast records (:class:`EphemerisTable`) or precise
    products (:class:`gnss_io.precise.PreciseSource`); :func:`gnss_io.precise.orbit_source`
    picks the one a log carries. SPP and the smoother only call this method."""

    def transmit_states(self, sat_id: ArrayLike, t_rx_gps_s: ArrayLike, pr_m: ArrayLike) -> SatelliteStates:
        """States at the transmit time, same contract as :func:`transmit_states`."""
        ...


def satellite_states(
    table: EphemerisTable,
    sat_id: ArrayLike,
    t_gps_s: ArrayLike,
    *,
    selection: EphemerisSelection | None = None,
) -> SatelliteStates:
    """Positions, velocities and clocks of satellites at GPS times (ECEF at that time).

    Parameters
    ----------
    table : broadcast records.
    sat_id : (N,) satellite ids.
    t_gps_s : (N,) or scalar GPS time at which to evaluate, s (system time, i.e. already
        corrected for the satellite clock when it is a transmit time).
    selection : records to use (from :func:`select_ephemeris`); chosen here when omitted.

    Returns
    -------
    SatelliteStates, rows aligned with the queries.
    """
    sat_q = np.asarray(sat_id, dtype="<U3").reshape(-1)
    t_q = np.array(np.broadcast_to(np.asarray(t_gps_s, dtype=np.float64), sat_q.shape))
    sel = selection if selection is not None else select_ephemeris(table, sat_q, t_q)
    return _states(table, sel, t_q)


def transmit_states(
    table: EphemerisTable,
    sat_id: ArrayLike,
    t_rx_gps_s: ArrayLike,
    pr_m: ArrayLike,
) -> SatelliteStates:
    """States at the transmit time of pseudoranges received at ``t_rx_gps_s``.

    ``t_tx = t_rx − ρ/c − clk_s(t_tx)``, solved by two fixed-point updates (the clock changes
    by < 1e-14 s between them). The receiver clock error is not removed here: a receiver
    clock offset δ shifts t_tx by δ and the satellite position by v·δ (≈ 3.9 mm per µs),
    which is what the pseudorange model of the estimator expects when δ is small; steer the
    receive times first if the receiver clock is off by milliseconds.

    Parameters
    ----------
    sat_id : (N,) satellite ids.
    t_rx_gps_s : (N,) or scalar receive time, GPS seconds (receiver clock).
    pr_m : (N,) pseudoranges, m (NaN gives an invalid row).

    Returns
    -------
    SatelliteStates at the transmit times (``t_gps_s`` holds them), ECEF at transmit time.
    """
    sat_q = np.asarray(sat_id, dtype="<U3").reshape(-1)
    t_rx = np.array(np.broadcast_to(np.asarray(t_rx_gps_s, dtype=np.float64), sat_q.shape))
    pr = np.asarray(pr_m, dtype=np.float64).reshape(-1)
    if pr.shape != sat_q.shape:
        raise ValueError(f"pr_m has shape {pr.shape}, expected {sat_q.shape}")
    sel = select_ephemeris(table, sat_q, t_rx)
    t0 = t_rx - pr / SPEED_OF_LIGHT_MPS
    t_tx = t0
    for _ in range(2):
        t_tx = t0 - _clock(table, sel, t_tx)
    return _states(table, sel, t_tx)


# --------------------------------------------------------------------------- kernels

def _states(table: EphemerisTable, sel: EphemerisSelection, t: FloatArray) -> SatelliteStates:
    n = t.shape[0]
    p = np.full((n, 3), np.nan)
    v = np.full((n, 3), np.nan)
    clk = np.full(n, np.nan)
    drift = np.full(n, np.nan)
    ok_t = np.isfinite(t)
    ik = np.flatnonzero((sel.kepler_row >= 0) & ok_t)
    if ik.size:
        p[ik], v[ik], clk[ik], drift[ik] = _kepler(table.kepler, sel.kepler_row[ik], t[ik])
    ig = np.flatnonzero((sel.glonass_row >= 0) & ok_t)
    if ig.size:
        p[ig], v[ig], clk[ig], drift[ig] = _glonass(table.glonass, sel.glonass_row[ig], t[ig])
    tgd = np.zeros(n)
    if ik.size:
        tgd[ik] = table.kepler.tgd_s[sel.kepler_row[ik]]
    valid = sel.valid & ok_t
    return SatelliteStates(p, v, clk, drift, valid, np.where(valid, t, np.nan), np.where(valid, tgd, np.nan))


def _clock(table: EphemerisTable, sel: EphemerisSelection, t: FloatArray) -> FloatArray:
    """Clock offset only (no orbit); NaN where invalid. Used for the transmit-time iteration."""
    clk = np.full(t.shape[0], np.nan)
    ok_t = np.isfinite(t)
    ik = np.flatnonzero((sel.kepler_row >= 0) & ok_t)
    if ik.size:
        k, r, tt = table.kepler, sel.kepler_row[ik], t[ik]
        mu = _per_system(k.system[r], _MU)
        e_anom, _ = _eccentric_anomaly(k, r, tt, mu)
        clk[ik] = _kepler_clock(k, r, tt, mu, e_anom, None)[0]
    ig = np.flatnonzero((sel.glonass_row >= 0) & ok_t)
    if ig.size:
        g, r = table.glonass, sel.glonass_row[ig]
        clk[ig] = g.clk_bias_s[r] + g.clk_rel_freq[r] * (t[ig] - g.toe_gps_s[r])
    return clk


def _per_system(system: NDArray[np.str_], values: Mapping[str, float]) -> FloatArray:
    out = np.full(system.shape[0], np.nan)
    for s, val in values.items():
        out[system == s] = val
    return out


def _eccentric_anomaly(k: KeplerColumns, r: NDArray[np.int64], t: FloatArray, mu: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(E, n) for rows ``r`` at times ``t``: Kepler's equation by vectorised Newton steps."""
    a = k.sqrt_a_sqrtm[r] ** 2
    n = np.sqrt(mu / a**3) + k.delta_n_radps[r]
    m = k.m0_rad[r] + n * (t - k.toe_gps_s[r])
    e = k.e[r]
    e_anom = m.copy()
    for _ in range(_KEPLER_ITERATIONS):
        e_anom = e_anom - (e_anom - e * np.sin(e_anom) - m) / (1.0 - e * np.cos(e_anom))
    return e_anom, n


def _kepler_clock(
    k: KeplerColumns, r: NDArray[np.int64], t: FloatArray, mu: FloatArray,
    e_anom: FloatArray, e_dot: FloatArray | None,
) -> tuple[FloatArray, FloatArray | None]:
    """Clock offset (and drift when ``e_dot`` is given), IS-GPS-200 §20.3.3.3.3.1."""
    dt = t - k.toc_gps_s[r]
    f_rel = -2.0 * np.sqrt(mu) / SPEED_OF_LIGHT_MPS**2  # −4.442807633e-10 s/√m for GPS
    ecc_sqrt_a = k.e[r] * k.sqrt_a_sqrtm[r]
    clk = (k.af0_s[r] + dt * (k.af1_sps[r] + dt * k.af2_sps2[r])
           + f_rel * ecc_sqrt_a * np.sin(e_anom) - k.tgd_s[r])
    if e_dot is None:
        return clk, None
    drift = k.af1_sps[r] + 2.0 * k.af2_sps2[r] * dt + f_rel * ecc_sqrt_a * np.cos(e_anom) * e_dot
    return clk, drift


def _kepler(k: KeplerColumns, r: NDArray[np.int64], t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """IS-GPS-200 Table 20-IV orbit + analytic velocity for Kepler rows ``r`` at times ``t``."""
    system = k.system[r]
    mu = _per_system(system, _MU)
    omega_e = _per_system(system, _OMEGA_E)
    geo = k.beidou_geo[r]

    tk = t - k.toe_gps_s[r]
    a = k.sqrt_a_sqrtm[r] ** 2
    e = k.e[r]
    e_anom, n = _eccentric_anomaly(k, r, t, mu)
    sin_e, cos_e = np.sin(e_anom), np.cos(e_anom)
    one_m_ecos = 1.0 - e * cos_e
    sq = np.sqrt(1.0 - e * e)
    nu = np.arctan2(sq * sin_e, cos_e - e)
    phi = nu + k.omega_rad[r]
    s2, c2 = np.sin(2.0 * phi), np.cos(2.0 * phi)
    cus, cuc, crs, crc, cis, cic = (k.cus_rad[r], k.cuc_rad[r], k.crs_m[r], k.crc_m[r],
                                    k.cis_rad[r], k.cic_rad[r])
    u = phi + cus * s2 + cuc * c2
    rad = a * one_m_ecos + crs * s2 + crc * c2
    inc = k.i0_rad[r] + k.idot_radps[r] * tk + cis * s2 + cic * c2

    e_dot = n / one_m_ecos
    phi_dot = sq * e_dot / one_m_ecos
    u_dot = phi_dot * (1.0 + 2.0 * (cus * c2 - cuc * s2))
    rad_dot = a * e * sin_e * e_dot + 2.0 * phi_dot * (crs * c2 - crc * s2)
    inc_dot = k.idot_radps[r] + 2.0 * phi_dot * (cis * c2 - cic * s2)

    cos_u, sin_u = np.cos(u), np.sin(u)
    xp, yp = rad * cos_u, rad * sin_u
    xp_dot = rad_dot * cos_u - rad * u_dot * sin_u
    yp_dot = rad_dot * sin_u + rad * u_dot * cos_u

    # Ω is referred to the start of the system's own week: toe as time of week in that scale.
    toe_sow = np.mod(k.toe_gps_s[r] - np.where(system == "C", _BDT_OFFSET_S, 0.0), SECONDS_PER_WEEK)
    # GEO: the broadcast elements describe an inertial-like frame; Earth rotation is applied
    # after the −5° tilt (B1I ICD §5.2.4.12), so Ω̇ omits −Ω̇_E here.
    om_dot = k.omega_dot_radps[r] - np.where(geo, 0.0, omega_e)
    om = k.omega0_rad[r] + om_dot * tk - omega_e * toe_sow
    cos_om, sin_om = np.cos(om), np.sin(om)
    cos_i, sin_i = np.cos(inc), np.sin(inc)

    x = xp * cos_om - yp * cos_i * sin_om
    y = xp * sin_om + yp * cos_i * cos_om
    z = yp * sin_i
    vx = xp_dot * cos_om - yp_dot * cos_i * sin_om + yp * sin_i * inc_dot * sin_om - y * om_dot
    vy = xp_dot * sin_om + yp_dot * cos_i * cos_om - yp * sin_i * inc_dot * cos_om + x * om_dot
    vz = yp_dot * sin_i + yp * cos_i * inc_dot

    if np.any(geo):
        g = np.flatnonzero(geo)
        cf, sf = np.cos(_BDS_GEO_TILT_RAD), np.sin(_BDS_GEO_TILT_RAD)
        # R_X(−5°): x1 = x, y1 = cos·y + sin·z, z1 = −sin·y + cos·z
        x1, y1, z1 = x[g], cf * y[g] + sf * z[g], -sf * y[g] + cf * z[g]
        vx1, vy1, vz1 = vx[g], cf * vy[g] + sf * vz[g], -sf * vy[g] + cf * vz[g]
        th = omega_e[g] * tk[g]
        ct, st = np.cos(th), np.sin(th)
        # R_Z(Ω̇_E·tk): x = c·x1 + s·y1, y = −s·x1 + c·y1; its time derivative adds (ω·y, −ω·x).
        xg, yg = ct * x1 + st * y1, -st * x1 + ct * y1
        vx[g] = ct * vx1 + st * vy1 + omega_e[g] * yg
        vy[g] = -st * vx1 + ct * vy1 - omega_e[g] * xg
        vz[g] = vz1
        x[g], y[g], z[g] = xg, yg, z1

    clk, drift = _kepler_clock(k, r, t, mu, e_anom, e_dot)
    return np.stack([x, y, z], axis=1), np.stack([vx, vy, vz], axis=1), clk, drift  # type: ignore[return-value]


def _glonass_derivative(state: FloatArray, acc: FloatArray) -> FloatArray:
    """d/dt of (N, 6) PZ-90 states (GLONASS ICD §A.3.1.2), luni-solar ``acc`` (N, 3) constant."""
    x, y, z = state[:, 0], state[:, 1], state[:, 2]
    vx, vy = state[:, 3], state[:, 4]
    r2 = x * x + y * y + z * z
    r = np.sqrt(r2)
    mu_r3 = _MU_GLO / (r2 * r)
    j2 = 1.5 * _J2_GLO * _MU_GLO * _AE_GLO_M**2 / (r2 * r2 * r)
    z2r = 5.0 * z * z / r2
    w2 = _OMEGA_E_GLO**2
    out = np.empty_like(state)
    out[:, :3] = state[:, 3:]
    out[:, 3] = -mu_r3 * x - j2 * x * (1.0 - z2r) + w2 * x + 2.0 * _OMEGA_E_GLO * vy + acc[:, 0]
    out[:, 4] = -mu_r3 * y - j2 * y * (1.0 - z2r) + w2 * y - 2.0 * _OMEGA_E_GLO * vx + acc[:, 1]
    out[:, 5] = -mu_r3 * z - j2 * z * (3.0 - z2r) + acc[:, 2]
    return out


def glonass_rk4_step(state: FloatArray, acc: FloatArray, h: FloatArray) -> FloatArray:
    """One RK4 step of length ``h`` ((N,) or scalar seconds, may be negative) of (N, 6) PZ-90
    states (position m, velocity m/s in the rotating frame) under constant luni-solar ``acc`` (N, 3)."""
    h = np.asarray(h, dtype=np.float64).reshape(-1, 1) if np.ndim(h) else h
    k1 = _glonass_derivative(state, acc)
    k2 = _glonass_derivative(state + 0.5 * h * k1, acc)
    k3 = _glonass_derivative(state + 0.5 * h * k2, acc)
    k4 = _glonass_derivative(state + h * k3, acc)
    return state + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _glonass(g: GlonassColumns, r: NDArray[np.int64], t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """GLONASS states for rows ``r`` at times ``t``.

    Each distinct record is integrated once onto a grid toe + k·h (k = −K…K, h = 30 s), all
    records together; every query then takes one RK4 step of at most h/2 from its nearest
    node. Same accuracy as stepping each query from toe, at a cost independent of N.
    """
    urows, inv = np.unique(r, return_inverse=True)
    dt = t - g.toe_gps_s[r]
    k_node = np.rint(dt / _GLO_STEP_S).astype(np.int64)
    k_max = int(max(k_node.max(), 0))
    k_min = int(min(k_node.min(), 0))
    acc = g.a_ecef_mps2[urows]
    start = np.concatenate([g.p_ecef_m[urows], g.v_ecef_mps[urows]], axis=1)
    grid = np.empty((k_max - k_min + 1, urows.size, 6))
    grid[-k_min] = start
    state = start
    for k in range(1, k_max + 1):
        state = glonass_rk4_step(state, acc, _GLO_STEP_S)
        grid[k - k_min] = state
    state = start
    for k in range(1, -k_min + 1):
        state = glonass_rk4_step(state, acc, -_GLO_STEP_S)
        grid[-k - k_min] = state
    node = grid[k_node - k_min, inv]
    final = glonass_rk4_step(node, acc[inv], dt - k_node * _GLO_STEP_S)
    clk = g.clk_bias_s[r] + g.clk_rel_freq[r] * dt
    return final[:, :3], final[:, 3:], clk, g.clk_rel_freq[r].copy()
