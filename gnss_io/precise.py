"""Satellite states from precise products (SP3 orbits/clocks, RINEX clocks), and the one
function downstream code calls to get its satellite source: :func:`orbit_source`.

:class:`PreciseSource` gives the same :class:`~gnss_io.orbits.SatelliteStates` as the broadcast
model (:func:`gnss_io.orbits.transmit_states`), with the same contract: ECEF of the epoch the
state refers to (no Sagnac rotation), clock for a single-frequency user.

- **Orbits**: Lagrange interpolation of degree ``n_points − 1`` (default 10 points: 45 min of
  a 5-min grid, 2 h 15 min of a 15-min grid) over the grid epochs nearest the query, in ECEF;
  velocity is the derivative of the same polynomial (the nodal derivatives from the
  interpolation's differentiation matrix, interpolated again: exact for a polynomial of this
  degree, and stable at the nodes). A query outside the grid, or whose window has a missing
  sample or a gap wider than 1.5 grid steps, gets no state (NaN, ``valid`` false): no
  extrapolation.
- **Clocks**: linear between the two samples that bracket the query (a RINEX clock file is
  preferred when given: 30 s / 5 s samples instead of 5–15 min); both must be present.
  High-degree polynomials through clock samples ring on their noise.
- **Relativity**: IGS clocks exclude the periodic relativistic term; it is added here,
  Δt_rel = −2 r·v / c² (the IGS convention, as RTKLIB's ``peph2pos`` applies it; the broadcast
  model has the same term as F·e·√A·sin E), and its rate −2 (|v_i|² − μ/|r|) / c² goes into the
  drift.
- **Group delay**: IGS clocks refer to the ionosphere-free pair (GPS L1/L2 P, Galileo E1/E5a,
  BeiDou B1I/B3I). The single-frequency clock uses the broadcast group delay of the satellite
  from the log's broadcast records: GPS/QZSS/Galileo ``clk − TGD`` (as the broadcast model;
  Galileo's BGD E1/E5b stands in for E1/E5a, ~1 ns), BeiDou ``clk + f3²/(f1² − f3²)·TGD1``
  (B1I from the B1I/B3I clock; products on another BeiDou pair, e.g. B1I/B2I in older MGEX
  files, are off by ~0.5·TGD1, a few decimetres). Without broadcast records no group delay is
  applied (GPS TGD is up to ~±6 ns, ~2 m of range; a warning says so). ``tgd_s`` carries the
  value used, as for broadcast states, so other signals can add it back.
- **Not applied**: the antenna phase-centre offset. SP3 positions are the centre of mass;
  GPS broadcast orbits refer to the antenna phase centre, ~1–2 m away (mostly radial).

Mixing: with broadcast records and precise orbits in one log, the precise products serve every
(satellite, time) they cover and the broadcast records the rest.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from plumbing.errors import InputError
from gnss_io.orbits import EphemerisTable, SatelliteSource, SatelliteStates, satellite_states, transmit_states
from gnss_io.types import SPEED_OF_LIGHT_MPS, GnssLog, PreciseClocks, PreciseOrbits

__all__ = ["PreciseSource", "interpolate_orbits", "interpolate_clocks", "make_precise_source", "orbit_source",
           "describe_source"]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

_MU_EARTH_M3PS2 = 3.986004418e14
_OMEGA_EARTH_RADPS = 7.2921151467e-5
#: BeiDou B1I / B3I carriers (Hz): the B1I clock from the B1I/B3I ionosphere-free clock.
_F_B1I_HZ, _F_B3I_HZ = 1561.098e6, 1268.52e6
#: Single-frequency clock = IF clock + factor · broadcast group delay, per system (module docstring).
_GROUP_DELAY_FACTOR = {"G": -1.0, "J": -1.0, "E": -1.0,
                       "C": _F_B3I_HZ**2 / (_F_B1I_HZ**2 - _F_B3I_HZ**2), "R": 0.0}
#: A Lagrange window may not hold a gap wider than this many grid steps (no bridging of holes).
_MAX_GAP_STEPS = 1.5


# --------------------------------------------------------------------------- kernels

def _grid_index(t_grid: FloatArray, sat_grid: NDArray[np.str_], sat_q: NDArray[np.str_],
                t_q: FloatArray) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Column of each query satellite and whether the query lies inside the grid."""
    if sat_grid.size == 0 or t_grid.size == 0:
        return np.zeros(sat_q.shape, np.int64), np.zeros(sat_q.shape, bool)
    s = np.clip(np.searchsorted(sat_grid, sat_q), 0, sat_grid.size - 1)
    inside = (sat_grid[s] == sat_q) & np.isfinite(t_q) & (t_q >= t_grid[0]) & (t_q <= t_grid[-1])
    return s.astype(np.int64), inside


def _linear(t_grid: FloatArray, values: FloatArray, s: NDArray[np.int64], t_q: FloatArray,
            inside: NDArray[np.bool_]) -> tuple[FloatArray, FloatArray]:
    """Linear interpolation of ``values`` (T, S) at (column ``s``, time ``t_q``): value, slope."""
    T = t_grid.size
    if T < 2:
        nan = np.full(t_q.shape, np.nan)
        return nan, nan.copy()
    t_safe = np.where(inside, t_q, t_grid[0])
    i1 = np.clip(np.searchsorted(t_grid, t_safe, side="right"), 1, T - 1)
    i0 = i1 - 1
    h = t_grid[i1] - t_grid[i0]
    slope = (values[i1, s] - values[i0, s]) / h
    val = values[i0, s] + slope * (t_safe - t_grid[i0])
    bad = ~inside
    val[bad] = np.nan
    slope[bad] = np.nan
    return val, slope


def interpolate_orbits(
    orbits: PreciseOrbits,
    sat_id: ArrayLike,
    t_gps_s: ArrayLike,
    *,
    n_points: int = 10,
) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
    """Positions and velocities by Lagrange interpolation, raw clocks linearly.

    Parameters
    ----------
    orbits : precise orbits (grid).
    sat_id : (N,) satellite ids.
    t_gps_s : (N,) or scalar GPS times, s.
    n_points : nodes of the interpolating polynomial (degree ``n_points − 1``).

    Returns
    -------
    p_ecef_m : (N, 3) centre-of-mass position, ECEF at ``t_gps_s``, m; NaN where not valid.
    v_ecef_mps : (N, 3) velocity in the rotating ECEF frame, m/s; NaN where not valid.
    clk_s : (N,) the file's clock, linear between the bracketing samples (no relativity, no group
        delay); NaN outside the grid or where a bracketing sample is missing.
    valid : (N,) the position could be interpolated (satellite known, all ``n_points`` samples
        present without a gap, time inside the grid).
    """
    sat_q = np.asarray(sat_id, dtype="<U3").reshape(-1)
    t_q = np.array(np.broadcast_to(np.asarray(t_gps_s, dtype=np.float64), sat_q.shape))
    n = sat_q.shape[0]
    t_grid = orbits.t_gps_s
    T = t_grid.shape[0]
    m = min(n_points, T)
    s, inside = _grid_index(t_grid, orbits.sat_id, sat_q, t_q)
    p = np.full((n, 3), np.nan)
    v = np.full((n, 3), np.nan)
    if T < 2 or n == 0:
        return p, v, np.full(n, np.nan), np.zeros(n, bool)

    right = np.searchsorted(t_grid, np.where(inside, t_q, t_grid[0]))
    start = np.clip(right - m // 2, 0, T - m)
    # Queries share few windows (satellite, first node); everything but the basis is per window.
    key, inv = np.unique(s * T + start, return_inverse=True)  # 1-D key: a fast sort
    inv = inv.reshape(-1)
    w_s, w_start = key // T, key % T
    # Node times relative to the window's first node: keeps the products well scaled.
    t_ref = t_grid[w_start]
    tn = t_grid[w_start[:, None] + np.arange(m)[None, :]] - t_ref[:, None]  # (P, m)
    eye = np.eye(m, dtype=bool)[None]
    diff_nodes = tn[:, :, None] - tn[:, None, :]  # (P, m, m): t_j − t_k
    w = 1.0 / np.prod(np.where(eye, 1.0, diff_nodes), axis=2)  # barycentric weights (P, m)
    pts = orbits.p_ecef_m[w_start[:, None] + np.arange(m)[None, :], w_s[:, None]]  # (P, m, 3)
    # Differentiation matrix of the nodes: D_jk = (w_k / w_j) / (t_j − t_k), D_jj = −Σ_k D_jk;
    # D @ samples = the polynomial's derivative at the nodes.
    off = np.where(eye, 0.0, (w[:, None, :] / w[:, :, None]) / np.where(eye, 1.0, diff_nodes))
    dmat = off - np.eye(m)[None] * off.sum(axis=2, keepdims=True)
    node_rates = np.matmul(dmat, pts)  # (P, m, 3)
    # Lagrange basis L_j(t) = w_j Π_{k≠j} (t − t_k): exact 1/0 at the nodes.
    x = (t_q - t_ref[inv])[:, None]
    num = np.where(eye, 1.0, (x - tn[inv])[:, None, :])
    basis = np.prod(num, axis=2) * w[inv]  # (N, m)
    pos = np.matmul(basis[:, None, :], pts[inv])[:, 0]
    vel = np.matmul(basis[:, None, :], node_rates[inv])[:, 0]
    win_ok = np.all(np.isfinite(pts), axis=(1, 2))

    step = np.median(np.diff(t_grid))
    win_ok &= np.max(np.diff(tn, axis=1), axis=1) <= _MAX_GAP_STEPS * step
    valid = inside & win_ok[inv]
    p[valid], v[valid] = pos[valid], vel[valid]
    clk, _ = _linear(t_grid, orbits.clk_s, s, t_q, inside)
    return p, v, clk, valid


def interpolate_clocks(clocks: PreciseClocks, sat_id: ArrayLike, t_gps_s: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Clock offset and drift linear between the bracketing samples of a clock file.

    Returns ``clk_s`` (N,), ``clk_drift_sps`` (N,): NaN outside the file or where a bracketing
    sample is missing or the two are more than 1.5 sampling steps apart.
    """
    sat_q = np.asarray(sat_id, dtype="<U3").reshape(-1)
    t_q = np.array(np.broadcast_to(np.asarray(t_gps_s, dtype=np.float64), sat_q.shape))
    s, inside = _grid_index(clocks.t_gps_s, clocks.sat_id, sat_q, t_q)
    clk, drift = _linear(clocks.t_gps_s, clocks.clk_s, s, t_q, inside)
    if clocks.t_gps_s.size >= 2:
        # The grid is the union of every satellite's epochs; a satellite's own samples may be
        # sparser, which shows as NaN at a bracketing node and is excluded by _linear.
        step = np.median(np.diff(clocks.t_gps_s))
        i1 = np.clip(np.searchsorted(clocks.t_gps_s, t_q, side="right"), 1, clocks.t_gps_s.size - 1)
        wide = (clocks.t_gps_s[i1] - clocks.t_gps_s[i1 - 1]) > _MAX_GAP_STEPS * step
        clk[wide], drift[wide] = np.nan, np.nan
    return clk, drift


# --------------------------------------------------------------------------- source

@dataclass(frozen=True)
class PreciseSource:
    """Satellite states from precise products, broadcast records for what they do not cover.

    Build with :func:`make_precise_source`. Attributes: ``orbits`` (SP3), ``clocks`` (RINEX
    clock file or None), ``broadcast`` (the log's records or None), ``tgd_sat_id`` (K,) sorted /
    ``tgd_s`` (K,) the broadcast group delay per satellite, ``n_points`` Lagrange nodes.
    """

    orbits: PreciseOrbits
    clocks: PreciseClocks | None
    broadcast: EphemerisTable | None
    tgd_sat_id: NDArray[np.str_]
    tgd_s: FloatArray
    n_points: int = 10

    def satellite_states(self, sat_id: ArrayLike, t_gps_s: ArrayLike) -> SatelliteStates:
        """States at GPS times ``t_gps_s`` (system time), precise where covered, else broadcast."""
        sat_q = np.asarray(sat_id, dtype="<U3").reshape(-1)
        t_q = np.array(np.broadcast_to(np.asarray(t_gps_s, dtype=np.float64), sat_q.shape))
        st = self._precise_states(sat_q, t_q)
        if self.broadcast is None or st.valid.all():
            return st
        rest = np.flatnonzero(~st.valid)
        return _fill(st, rest, satellite_states(self.broadcast, sat_q[rest], t_q[rest]))

    def transmit_states(self, sat_id: ArrayLike, t_rx_gps_s: ArrayLike, pr_m: ArrayLike) -> SatelliteStates:
        """States at the transmit time of pseudoranges received at ``t_rx_gps_s``.

        Same contract as :func:`gnss_io.orbits.transmit_states`: ``t_tx = t_rx − ρ/c − clk(t_tx)``
        by two fixed-point updates on the raw precise clock (the relativistic and group-delay
        terms, < 0.1 µs, move t_tx by < 0.4 mm of orbit and are left out of the iteration).
        Rows without precise coverage come from the broadcast records, if any.
        """
        sat_q = np.asarray(sat_id, dtype="<U3").reshape(-1)
        t_rx = np.array(np.broadcast_to(np.asarray(t_rx_gps_s, dtype=np.float64), sat_q.shape))
        pr = np.asarray(pr_m, dtype=np.float64).reshape(-1)
        if pr.shape != sat_q.shape:
            raise ValueError(f"pr_m has shape {pr.shape}, expected {sat_q.shape}")
        t0 = t_rx - pr / SPEED_OF_LIGHT_MPS
        t_tx = t0
        for _ in range(2):
            clk, _drift = self._raw_clock(sat_q, t_tx)
            t_tx = t0 - np.where(np.isfinite(clk), clk, 0.0)
        t_tx = np.where(np.isfinite(pr), t_tx, np.nan)
        st = self._precise_states(sat_q, t_tx)
        if self.broadcast is None or st.valid.all():
            return st
        rest = np.flatnonzero(~st.valid)
        return _fill(st, rest, transmit_states(self.broadcast, sat_q[rest], t_rx[rest], pr[rest]))

    # ------------------------------------------------------------------ internals

    def _raw_clock(self, sat_q: NDArray[np.str_], t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Clock and drift from the clock file where it covers the query, else from the SP3."""
        s, inside = _grid_index(self.orbits.t_gps_s, self.orbits.sat_id, sat_q, t)
        clk, drift = _linear(self.orbits.t_gps_s, self.orbits.clk_s, s, t, inside)
        if self.clocks is not None:
            c_clk, c_drift = interpolate_clocks(self.clocks, sat_q, t)
            use = np.isfinite(c_clk)
            clk, drift = np.where(use, c_clk, clk), np.where(use, c_drift, drift)
        return clk, drift

    def _precise_states(self, sat_q: NDArray[np.str_], t: FloatArray) -> SatelliteStates:
        p, v, _clk_sp3, ok_orbit = interpolate_orbits(self.orbits, sat_q, t, n_points=self.n_points)
        clk, drift = self._raw_clock(sat_q, t)
        valid = ok_orbit & np.isfinite(clk) & np.isfinite(drift)
        r_dot_v = np.einsum("ij,ij->i", p, v)
        v_inertial = v + np.cross(np.array([0.0, 0.0, _OMEGA_EARTH_RADPS]), p)
        rel_s = -2.0 * r_dot_v / SPEED_OF_LIGHT_MPS**2
        rel_rate = -2.0 * (np.einsum("ij,ij->i", v_inertial, v_inertial)
                           - _MU_EARTH_M3PS2 / np.linalg.norm(p, axis=1)) / SPEED_OF_LIGHT_MPS**2
        tgd = self._group_delay(sat_q)
        system = sat_q.astype("<U1")
        factor = np.zeros(system.shape[0])
        for letter, f in _GROUP_DELAY_FACTOR.items():
            factor[system == letter] = f
        clk_sf = clk + rel_s + factor * tgd
        nan3 = np.full_like(p, np.nan)
        return SatelliteStates(
            p_ecef_m=np.where(valid[:, None], p, nan3), v_ecef_mps=np.where(valid[:, None], v, nan3),
            clk_s=np.where(valid, clk_sf, np.nan), clk_drift_sps=np.where(valid, drift + rel_rate, np.nan),
            valid=valid, t_gps_s=np.where(valid, t, np.nan), tgd_s=np.where(valid, tgd, np.nan))

    def _group_delay(self, sat_q: NDArray[np.str_]) -> FloatArray:
        if self.tgd_sat_id.size == 0:
            return np.zeros(sat_q.shape[0])
        i = np.clip(np.searchsorted(self.tgd_sat_id, sat_q), 0, self.tgd_sat_id.size - 1)
        return np.where(self.tgd_sat_id[i] == sat_q, self.tgd_s[i], 0.0)


def _fill(st: SatelliteStates, rows: NDArray[np.int64], other: SatelliteStates) -> SatelliteStates:
    """``st`` with ``rows`` replaced by ``other`` (aligned with ``rows``); inputs unchanged."""
    out = {}
    for name in ("p_ecef_m", "v_ecef_mps", "clk_s", "clk_drift_sps", "valid", "t_gps_s", "tgd_s"):
        a = getattr(st, name).copy()
        a[rows] = getattr(other, name)
        out[name] = a
    return SatelliteStates(**out)


def make_precise_source(orbits: PreciseOrbits, clocks: PreciseClocks | None = None,
                        broadcast: EphemerisTable | None = None, *, n_points: int = 10) -> PreciseSource:
    """A :class:`PreciseSource`; group delays from ``broadcast`` (latest record per satellite)."""
    if broadcast is not None and len(broadcast.kepler):
        k = broadcast.kepler  # sorted by (sat_id, toe): the last row of each satellite is its latest
        last = np.flatnonzero(np.r_[k.sat_id[1:] != k.sat_id[:-1], True])
        tgd_sat, tgd = k.sat_id[last], k.tgd_s[last]
        ok = np.isfinite(tgd)
        tgd_sat, tgd = tgd_sat[ok], tgd[ok]
    else:
        tgd_sat, tgd = np.array([], dtype="<U3"), np.array([], dtype=np.float64)
    return PreciseSource(orbits, clocks, broadcast, tgd_sat.astype("<U3"), tgd.astype(np.float64), n_points)


def orbit_source(log: GnssLog, *, name: str | Path = "log") -> SatelliteSource:
    """The satellite source of a log: precise products if it carries them (broadcast records
    for the satellites they do not cover), else its broadcast records.

    Raises
    ------
    InputError
        The log has neither broadcast records nor precise orbits, or unusable records.
    """
    broadcast = None
    if log.ephemerides:
        try:
            broadcast = EphemerisTable.from_records(log.ephemerides)
        except (TypeError, ValueError) as err:
            raise InputError(f"{name}: unusable ephemerides: {err}") from None
    if log.precise_orbits is None:
        if broadcast is None:
            raise InputError(f"{name}: log has no satellite orbits (neither /gnss/ephemeris nor "
                             "/gnss/precise_orbit messages)")
        return broadcast
    src = make_precise_source(log.precise_orbits, log.precise_clocks, broadcast)
    n_prec = int(log.precise_orbits.sat_id.size)
    if broadcast is None:
        logger.info("%s: satellite states from precise orbits only (%d satellites%s)", name, n_prec,
                    ", clock file" if log.precise_clocks is not None else "")
    else:
        others = sorted(set(broadcast.kepler.sat_id.tolist() + broadcast.glonass.sat_id.tolist())
                        - set(log.precise_orbits.sat_id.tolist()))
        logger.info("%s: precise orbits%s for the %d satellites they cover, broadcast records for %d others",
                    name, " and clock file" if log.precise_clocks is not None else "", n_prec, len(others))
        served = sorted(set(others) & set(log.obs.sat_id.tolist()))
        if served:
            # Broadcast and precise orbits/clocks differ by ~1-3 m per satellite (orbit error,
            # antenna vs centre of mass, clock datum): one solution mixes both. Worth a line.
            logger.warning("%s: %d observed satellites are not in the precise orbits and use broadcast records: %s",
                           name, len(served), ", ".join(served[:12]) + (" ..." if len(served) > 12 else ""))
    # Only satellites that are observed matter; GLONASS has no group delay in this model.
    observed = set(log.obs.sat_id.tolist()) & set(log.precise_orbits.sat_id.tolist())
    missing = sorted(s for s in observed if s[:1] in ("G", "J", "E", "C") and s not in set(src.tgd_sat_id.tolist()))
    if missing:
        logger.warning("%s: no broadcast group delay (TGD/BGD) for %d observed satellites of the precise orbits; "
                       "their single-frequency clocks omit it (up to ~2 m of range): %s", name, len(missing),
                       ", ".join(missing[:12]) + (" ..." if len(missing) > 12 else ""))
    return src


def describe_source(source: SatelliteSource) -> str:
    """One line naming where satellite states come from (for summaries and console output)."""
    if isinstance(source, PreciseSource):
        parts = [f"precise orbits (SP3, {source.orbits.sat_id.size} satellites)"]
        if source.clocks is not None:
            parts.append(f"clock file ({source.clocks.sat_id.size} satellites)")
        if source.broadcast is not None:
            parts.append("broadcast records for the other satellites/times")
        return ", ".join(parts)
    if isinstance(source, EphemerisTable):
        return f"broadcast records ({len(source)})"
    return type(source).__name__
