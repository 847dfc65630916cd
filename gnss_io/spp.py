"""Single-point positioning: iterative weighted least squares, vectorised across epochs.

Every epoch of a log is solved at once: observations are scattered into padded
``(E, S_max)`` arrays and each Gauss-Newton step is one batched ``numpy.linalg.solve``
over all epochs, so the cost per epoch is a few microseconds of numpy, not a Python loop.

Model (per observation i of epoch k, satellite position at transmit time, ECEF):

    ρ_i = |p_sat,i − p_k| + sagnac_i + b_k,sys(i) − c·dt_sat,i + I_i + T_i + ε_i

with one receiver clock ``b`` (metres) per constellation (QZSS shares GPS's), Klobuchar
ionosphere ``I``, Saastamoinen troposphere ``T``, and weights from elevation and C/N0.
Velocity follows from Doppler by a second, linear least squares.

The per-observation products (satellite states, elevation/azimuth, corrections, LS
residuals) are kept: the gates and the smoother read them from :class:`SppSolution`.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from dataclasses import dataclass

import numpy as np
import pymap3d
from numpy.typing import NDArray

from gnss_io.corrections import elevation_azimuth_at_rad, klobuchar_delay_m, saastamoinen_delay_m, sagnac_m
from gnss_io.obs_model import CLOCK_OF_SYSTEM, clock_system, corrected_pseudorange_m, elevation_cn0_sigma
from plumbing.errors import InputError
from gnss_io.orbits import SatelliteSource, SatelliteStates
from gnss_io.signals import applies_broadcast_group_delay, primary_signal_mask
from gnss_io.types import SPEED_OF_LIGHT_MPS, KlobucharParams, ObservationTable
from gnss_io.vec3 import norm3

__all__ = ["SppConfig", "SppLayout", "SppSolution", "solve_spp", "spp_layout", "atmosphere_delays_m"]

logger = logging.getLogger(__name__)

OMEGA_EARTH_RADPS = 7.2921151467e-5


@dataclass(frozen=True)
class SppConfig:
    """Settings of :func:`solve_spp`.

    elevation_mask_deg, cn0_mask_dbhz : observations below are not used.
    systems : constellation letters to use.
    sigma_zenith_m : pseudorange sigma at zenith and at ``cn0_ref_dbhz``; the sigma grows as
        1/sin(el) and with 10^((cn0_ref − C/N0)/20) below the reference C/N0.
    max_iterations, tol_m : Gauss-Newton stopping rule (on the position step).
    """

    elevation_mask_deg: float = 10.0
    cn0_mask_dbhz: float = 0.0
    systems: tuple[str, ...] = ("G", "R", "E", "C", "J")
    sigma_zenith_m: float = 3.0
    cn0_ref_dbhz: float = 45.0
    max_iterations: int = 12
    tol_m: float = 1e-3
    use_ionosphere: bool = True
    use_troposphere: bool = True
    min_redundancy: int = 0  # observations beyond the number of unknowns needed for a fix


@dataclass(frozen=True)
class SppSolution:
    """Per-epoch solutions ``(E, ...)`` and per-observation products ``(N, ...)``.

    Per observation arrays are aligned with the rows of the ObservationTable that was
    solved. Satellite states, geometry and corrections are computed for the candidate rows
    (each satellite's preferred single-frequency signal, selected systems, valid ephemeris;
    ``sat_valid``) and are NaN elsewhere; ``residual_m`` is finite only where ``used``.
    ``pr_corrected_m`` = ρ + c·dt_sat − I − T: the pseudorange a factor with satellite clock 0
    and no atmosphere expects (geometric range + Sagnac + receiver clock).
    """

    t_gps_s: NDArray[np.float64]
    p_ecef_m: NDArray[np.float64]
    v_ecef_mps: NDArray[np.float64]
    clk_m: NDArray[np.float64]
    clk_drift_mps: NDArray[np.float64]
    systems: tuple[str, ...]
    solved: NDArray[np.bool_]
    n_used: NDArray[np.int64]
    pdop: NDArray[np.float64]
    sat_p_ecef_m: NDArray[np.float64]
    sat_v_ecef_mps: NDArray[np.float64]
    sat_clk_s: NDArray[np.float64]
    sat_clk_drift_sps: NDArray[np.float64]
    sat_valid: NDArray[np.bool_]
    el_rad: NDArray[np.float64]
    az_rad: NDArray[np.float64]
    iono_m: NDArray[np.float64]
    tropo_m: NDArray[np.float64]
    pr_corrected_m: NDArray[np.float64]
    sigma_m: NDArray[np.float64]
    residual_m: NDArray[np.float64]
    used: NDArray[np.bool_]


@dataclass(frozen=True)
class SppLayout:
    """What every epoch's solution shares with the others of a log: the receiver clocks solved
    for (``systems``, columns of ``clk_m``) and the padded width (``width``, observations of the
    fullest epoch). Each epoch's numbers depend on its own data and on these alone, so a part of
    a log solved with the whole log's layout (:func:`spp_layout`) gives the same bits as the
    whole (numpy's sums over the padded axis round by its length)."""

    systems: tuple[str, ...]
    width: int


def spp_layout(obs: ObservationTable, config: SppConfig = SppConfig()) -> SppLayout:
    """The layout :func:`solve_spp` uses for ``obs`` by default."""
    clock_sys = clock_system(obs.system)
    systems = tuple(s for s in ("G", "R", "E", "C") if s in {CLOCK_OF_SYSTEM.get(x, "") for x in config.systems}
                    and np.any(clock_sys == s))
    return SppLayout(systems, int(np.diff(obs.epoch_start).max()) if obs.n_epochs else 0)


def solve_spp(obs: ObservationTable, ephemerides: SatelliteSource, iono: KlobucharParams | None,
              config: SppConfig = SppConfig(), *, layout: SppLayout | None = None) -> SppSolution:
    """Solve every epoch of ``obs``; see the module docstring for the model.

    ``ephemerides`` is any satellite source: broadcast records (:class:`~gnss_io.orbits.EphemerisTable`)
    or precise products (:class:`~gnss_io.precise.PreciseSource`), as :func:`gnss_io.precise.orbit_source`
    gives them for a log. ``layout``: the clocks and padded width (default ``spp_layout(obs)``;
    a part of a log solved with the whole log's layout gives the whole's numbers for its epochs).
    Each epoch iterates until its own step is below ``tol_m`` (from the third step on).
    """
    n, n_ep = obs.n_obs, obs.n_epochs
    if n_ep == 0:
        raise InputError("no observation epochs to solve")
    layout = layout or spp_layout(obs, config)
    ep = obs.epoch_index
    t_rx = obs.epoch_t_gps_s[ep]
    system = obs.system
    clock_sys = clock_system(system)
    systems = layout.systems
    candidate = (primary_signal_mask(obs.sat_id, obs.signal, ep) & np.isin(system, config.systems)
                 & np.isfinite(obs.pr_m) & (obs.pr_m > 1e6))

    sat = _candidate_states(ephemerides, obs, t_rx, candidate)
    candidate &= sat.valid
    cn0 = obs.cn0_dbhz
    if config.cn0_mask_dbhz > 0:
        candidate &= ~(cn0 < config.cn0_mask_dbhz)

    # Padded layout: row k = epoch, column = position within the epoch.
    col = np.arange(n) - obs.epoch_start[ep]
    s_max = layout.width
    fullest = int(np.diff(obs.epoch_start).max())
    if fullest > s_max:
        raise ValueError(f"SppLayout width {s_max} below the fullest epoch's {fullest}")
    n_sys = len(systems)
    n_x = 3 + n_sys
    sys_col = np.full(n, -1)
    for j, s in enumerate(systems):
        sys_col[clock_sys == s] = j

    p_sat = np.zeros((n_ep, s_max, 3))
    p_sat[ep, col] = np.where(candidate[:, None], sat.p_ecef_m, 0.0)
    pr = np.zeros((n_ep, s_max))
    # The atmosphere changes with the position: it goes into the prediction, not here.
    pr[ep, col] = np.where(candidate, corrected_pseudorange_m(obs.pr_m, sat.clk_s, 0.0, 0.0), 0.0)
    onehot = np.zeros((n_ep, s_max, n_sys))
    ok_sys = candidate & (sys_col >= 0)
    onehot[ep[ok_sys], col[ok_sys], sys_col[ok_sys]] = 1.0
    cand_pad = np.zeros((n_ep, s_max), dtype=bool)
    cand_pad[ep, col] = ok_sys
    cn0_pad = np.full((n_ep, s_max), np.nan)
    cn0_pad[ep, col] = cn0
    # Klobuchar scales with (f_L1/f)^2: GLONASS G1 and BeiDou B1I/B3I differ from L1.
    freq_pad = np.full((n_ep, s_max), 1575.42e6)
    freq_pad[ep, col] = np.where(np.isfinite(obs.freq_hz), obs.freq_hz, 1575.42e6)

    x = np.zeros((n_ep, n_x))
    use = cand_pad.copy()
    el = np.full((n_ep, s_max), np.pi / 2)
    az = np.zeros((n_ep, s_max))
    iono_pad = np.zeros((n_ep, s_max))
    tropo_pad = np.zeros((n_ep, s_max))
    geometry_known = np.zeros(n_ep, dtype=bool)
    p_geometry = np.full((n_ep, 3), np.inf)  # receiver positions the geometry was computed at
    dx = np.zeros((n_ep, n_x))
    mask_rad = np.deg2rad(config.elevation_mask_deg)

    def step(sl: slice, geometry_known: NDArray, stale: NDArray, any_stale: bool) -> None:
        """One Gauss-Newton step of the epochs ``sl``: every quantity is per epoch, so a slice
        gives the same numbers as the whole batch (the rule of :func:`_in_halves`)."""
        p_rx = x[sl, :3]
        if any_stale:  # as one batch would: `use` is renewed for every epoch when any moved
            st = stale[sl]
            if st.any():
                el_new, az_new, iono_new, tropo_new = _geometry_and_corrections(
                    p_rx, p_sat[sl], cand_pad[sl], freq_pad[sl], obs.epoch_t_gps_s[sl], iono, config, st)
                el[sl][st], az[sl][st] = el_new[st], az_new[st]
                iono_pad[sl][st], tropo_pad[sl][st] = iono_new[st], tropo_new[st]
                p_geometry[sl][st] = p_rx[st]
            use[sl] = cand_pad[sl] & (~geometry_known[sl, None] | (el[sl] >= mask_rad))
        los, pred = _range_model(p_rx, p_sat[sl], onehot[sl], x[sl, 3:], iono_pad[sl], tropo_pad[sl])
        res = np.where(use[sl], pr[sl] - pred, 0.0)
        sigma = np.where(geometry_known[sl, None],
                         elevation_cn0_sigma(el[sl], cn0_pad[sl], sigma_zenith=config.sigma_zenith_m,
                                             cn0_ref_dbhz=config.cn0_ref_dbhz), config.sigma_zenith_m)
        w = np.where(use[sl], 1.0 / sigma**2, 0.0)
        H = np.concatenate([-los, onehot[sl]], axis=2)
        dx[sl] = _weighted_step(H, w, res)

    done = np.zeros(n_ep, dtype=bool)  # epochs whose own step fell below tol_m: kept as they are
    for it in range(config.max_iterations):
        p_rx = x[:, :3]
        geometry_known = np.linalg.norm(p_rx, axis=1) > 6.0e6
        # A 1 m position change moves the troposphere by < 3 mm (height, at 10° elevation) and
        # elevation by 5e-8 rad: recompute the geometry only for epochs that moved more.
        stale = geometry_known & (np.linalg.norm(p_rx - p_geometry, axis=1) > 1.0)
        any_stale = bool(stale.any())
        _in_halves(n_ep, lambda sl: step(sl, geometry_known, stale, any_stale), _CHUNK_MIN_EPOCHS)
        # Each epoch stops on its own step (not when the last epoch converges): its solution
        # then depends on its own data alone, whatever else is solved with it.
        move = np.nan_to_num(dx)
        move[done] = 0.0
        x = x + move
        if it >= 2:
            done |= geometry_known & (np.linalg.norm(move[:, :3], axis=1) < config.tol_m)
            if done.all():
                break

    # Final residuals at the solution.
    p_rx = x[:, :3]
    res_pad = np.empty((n_ep, s_max))
    sigma_pad = np.empty((n_ep, s_max))
    cov = np.empty((n_ep, n_x, n_x))

    def final(sl: slice) -> None:  # per epoch, as step()
        p = p_rx[sl]
        g = _geometry_and_corrections(p, p_sat[sl], cand_pad[sl], freq_pad[sl], obs.epoch_t_gps_s[sl], iono,
                                      config, np.ones(p.shape[0], dtype=bool))
        el[sl], az[sl], iono_pad[sl], tropo_pad[sl] = g
        use[sl] = cand_pad[sl] & (el[sl] >= mask_rad)
        los, pred = _range_model(p, p_sat[sl], onehot[sl], x[sl, 3:], iono_pad[sl], tropo_pad[sl])
        res_pad[sl] = pr[sl] - pred
        sigma_pad[sl] = elevation_cn0_sigma(el[sl], cn0_pad[sl], sigma_zenith=config.sigma_zenith_m,
                                            cn0_ref_dbhz=config.cn0_ref_dbhz)
        H = np.concatenate([-los, onehot[sl]], axis=2)
        cov[sl] = _covariance(H, use[sl].astype(np.float64))  # unit weights: dilution of precision

    _in_halves(n_ep, final, _CHUNK_MIN_EPOCHS)
    n_used = use.sum(axis=1)
    sys_present = (onehot * use[..., None]).sum(axis=1) > 0
    n_unknown = 3 + sys_present.sum(axis=1)
    pdop = np.sqrt(np.trace(cov[:, :3, :3], axis1=1, axis2=2))
    solved = (n_used >= n_unknown + config.min_redundancy) & np.isfinite(pdop) & \
             (np.abs(np.linalg.norm(p_rx, axis=1) - 6.371e6) < 1.0e5)
    clk = np.where(sys_present, x[:, 3:], np.nan)

    # Back to per-observation arrays.
    used = np.zeros(n, dtype=bool)
    used[ok_sys] = use[ep[ok_sys], col[ok_sys]] & solved[ep[ok_sys]]
    residual = np.where(used, res_pad[ep, col], np.nan)
    el_obs = np.where(ok_sys, el[ep, col], np.nan)
    az_obs = np.where(ok_sys, az[ep, col], np.nan)
    iono_obs = np.where(ok_sys, iono_pad[ep, col], np.nan)
    tropo_obs = np.where(ok_sys, tropo_pad[ep, col], np.nan)
    pr_corr = np.where(ok_sys, corrected_pseudorange_m(obs.pr_m, sat.clk_s, iono_obs, tropo_obs), np.nan)
    sigma_obs = np.where(ok_sys, sigma_pad[ep, col], np.nan)

    v, drift = _solve_velocity(obs, sat, used, p_rx, ep, col, n_ep, s_max, sigma_pad)
    p_out = np.where(solved[:, None], p_rx, np.nan)
    logger.info("SPP: %d/%d epochs solved", int(solved.sum()), n_ep)
    return SppSolution(
        t_gps_s=obs.epoch_t_gps_s.copy(), p_ecef_m=p_out, v_ecef_mps=np.where(solved[:, None], v, np.nan),
        clk_m=clk, clk_drift_mps=np.where(solved, drift, np.nan), systems=systems, solved=solved,
        n_used=n_used.astype(np.int64), pdop=pdop, sat_p_ecef_m=sat.p_ecef_m, sat_v_ecef_mps=sat.v_ecef_mps,
        sat_clk_s=sat.clk_s, sat_clk_drift_sps=sat.clk_drift_sps, sat_valid=sat.valid, el_rad=el_obs,
        az_rad=az_obs, iono_m=iono_obs, tropo_m=tropo_obs, pr_corrected_m=pr_corr, sigma_m=sigma_obs,
        residual_m=residual, used=used,
    )


#: epochs below which a batch is not split (threads cost ~0.1 ms to hand work to; a step of
#: 300 epochs takes ~5 ms: a 60 s 10 Hz log's solution 180 -> 110-140 ms split)
_CHUNK_MIN_EPOCHS = 300
#: observation rows below which the satellite states are not split
_CHUNK_MIN_ROWS = 20 * _CHUNK_MIN_EPOCHS


def _range_model(p_rx: NDArray, p_sat: NDArray, onehot: NDArray, clk_m: NDArray, iono_m: NDArray,
                 tropo_m: NDArray) -> tuple[NDArray, NDArray]:
    """Unit lines of sight receiver -> satellite (E, S, 3) and predicted pseudoranges (E, S), m,
    of receivers ``p_rx`` (E, 3) with clocks ``clk_m`` (E, n_sys) (ECEF, padded layout)."""
    diff = p_sat - p_rx[:, None, :]
    rng = norm3(diff)
    los = diff / np.where(rng > 0, rng, 1.0)[..., None]
    pred = (rng + sagnac_m(rx_ecef_m=p_rx[:, None, :], sat_ecef_m=p_sat)
            + np.einsum("esj,ej->es", onehot, clk_m) + iono_m + tropo_m)
    return los, pred


def _in_halves(n: int, fn, min_n: int) -> list:
    """``[fn(slice)]`` over ``0..n``, in two halves on two threads from ``min_n`` on (numpy
    releases the GIL in its array loops: two single-point solutions of a 600 s 10 Hz log run
    side by side in 1.06x the time of one); the halves' results in order. Only for work whose
    every number depends on its own row (epoch) alone, which gives the same bits in any split;
    ``fn`` writes disjoint rows."""
    if n < min_n or _threads() < 2:
        return [fn(slice(0, n))]
    half = n // 2
    # the second half on the pool's one thread, the first here: one more malloc arena, not two
    # (each thread's freed arrays stay in its own arena: with two pool threads the 3600 s log
    # peaked ~480 MB higher)
    other = _pool().submit(fn, slice(half, n))
    try:
        first = fn(slice(0, half))
    finally:
        second = other.result()
    return [first, second]


_POOL = None


def _threads() -> int:
    """2, or 1 on one core and where the process is to use one thread (``OMP_NUM_THREADS=1``,
    as ``fgo-compare``'s workers set it: the other core runs another job there)."""
    return 1 if os.environ.get("OMP_NUM_THREADS") == "1" else min(2, os.cpu_count() or 1)


def _pool():
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="spp")
    return _POOL


def _candidate_states(ephemerides: SatelliteSource, obs: ObservationTable, t_rx: NDArray,
                      candidate: NDArray[np.bool_]) -> SatelliteStates:
    """Transmit-time states of the candidate rows (NaN/invalid elsewhere), with each row's
    satellite clock for its own signal (group delay added back where it does not apply)."""
    idx = np.flatnonzero(candidate)
    # rows are independent (fixed Kepler iterations, GLONASS grid per record): two halves on
    # two threads give the same states
    parts = _in_halves(idx.size, lambda sl: ephemerides.transmit_states(obs.sat_id[idx[sl]], t_rx[idx[sl]],
                                                                         obs.pr_m[idx[sl]]), _CHUNK_MIN_ROWS)
    sub = parts[0] if len(parts) == 1 else SatelliteStates(
        *(np.concatenate([getattr(q, f.name) for q in parts]) for f in dataclasses.fields(SatelliteStates)))
    del parts  # the halves: ~80 B a row, not to be held beside the whole
    no_tgd = ~applies_broadcast_group_delay(obs.sat_id[idx], obs.signal[idx])
    clk = np.where(no_tgd, sub.clk_s + sub.tgd_s, sub.clk_s)
    n = obs.n_obs

    def scatter(values: NDArray, fill) -> NDArray:
        out = np.full((n, *values.shape[1:]), fill, dtype=values.dtype)
        out[idx] = values
        return out

    return SatelliteStates(scatter(sub.p_ecef_m, np.nan), scatter(sub.v_ecef_mps, np.nan), scatter(clk, np.nan),
                           scatter(sub.clk_drift_sps, np.nan), scatter(sub.valid, False),
                           scatter(sub.t_gps_s, np.nan), scatter(sub.tgd_s, np.nan))


def _geometry_and_corrections(p_rx, p_sat, cand, freq, t_epoch, iono, config, rows):
    """Elevation, azimuth and atmospheric delays on the padded grid, for epochs in ``rows``."""
    n_ep, s_max = cand.shape
    el = np.full((n_ep, s_max), np.pi / 2)
    az = np.zeros((n_ep, s_max))
    iono_d = np.zeros((n_ep, s_max))
    tropo_d = np.zeros((n_ep, s_max))
    mask = cand & rows[:, None]
    if not mask.any():
        return el, az, iono_d, tropo_d
    k, s = np.nonzero(mask)
    # one (iterative) ECEF->geodetic conversion per epoch, not per observation
    lat_e, lon_e, h_e = pymap3d.ecef2geodetic(p_rx[:, 0], p_rx[:, 1], p_rx[:, 2], deg=False)
    lat, lon, h = lat_e[k], lon_e[k], h_e[k]
    e, a = elevation_azimuth_at_rad(rx_ecef_m=p_rx[k], lat0_rad=lat, lon0_rad=lon, sat_ecef_m=p_sat[k, s])
    el[k, s], az[k, s] = e, a
    iono_d[k, s], tropo_d[k, s] = atmosphere_delays_m(lat, lon, h, e, a, t_epoch[k], freq[k, s], iono, config)
    return el, az, iono_d, tropo_d


def atmosphere_delays_m(lat_rad: NDArray, lon_rad: NDArray, h_m: NDArray, el_rad: NDArray, az_rad: NDArray,
                        t_gps_s: NDArray, freq_hz: NDArray, iono: KlobucharParams | None,
                        config: SppConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Ionospheric (Klobuchar) and tropospheric (Saastamoinen) delays, m, as the solver applies
    them: zero where ``config`` turns one off, no ionosphere without broadcast parameters.
    Receiver geodetic position (rad, rad, m), satellite elevation/azimuth (rad), GPS time (s),
    carrier (Hz); inputs broadcast."""
    shape = np.broadcast(lat_rad, el_rad).shape
    iono_m = (klobuchar_delay_m(iono, lat_rad, lon_rad, el_rad, az_rad, t_gps_s, freq_hz)
              if config.use_ionosphere and iono is not None else np.zeros(shape))
    tropo_m = saastamoinen_delay_m(lat_rad, h_m, el_rad) if config.use_troposphere else np.zeros(shape)
    return iono_m, tropo_m


def _normal_equations(H: NDArray, w: NDArray, res: NDArray) -> tuple[NDArray, NDArray]:
    """Batched normal matrix H^T W H (E, n_x, n_x) and right side H^T W r (E, n_x).

    Unknowns with no information in an epoch (a constellation it does not see) get a unit
    diagonal so the batch stays solvable; their step is zero.
    """
    Hw = H * w[..., None]
    N = np.einsum("esi,esj->eij", Hw, H)
    b = np.einsum("esi,es->ei", Hw, res)
    empty = np.abs(np.diagonal(N, axis1=1, axis2=2)) < 1e-12
    return N + np.eye(N.shape[1])[None] * empty[:, None, :], b


def _weighted_step(H: NDArray, w: NDArray, res: NDArray) -> NDArray:
    """Batched weighted LS step dx (E, n_x); NaN rows where the geometry is singular."""
    N, b = _normal_equations(H, w, res)
    try:
        return np.linalg.solve(N, b[..., None])[..., 0]
    except np.linalg.LinAlgError:  # some epoch is singular: solve the rest, NaN for it
        ok = np.linalg.matrix_rank(N) == N.shape[1]
        dx = np.full(b.shape, np.nan)
        dx[ok] = np.linalg.solve(N[ok], b[ok][..., None])[..., 0]
        return dx


def _covariance(H: NDArray, w: NDArray) -> NDArray:
    """(H^T W H)^-1 (E, n_x, n_x); NaN for singular epochs."""
    N, _ = _normal_equations(H, w, np.zeros(w.shape))
    eig = np.linalg.eigvalsh(N)
    ok = eig[:, 0] > 1e-12 * eig[:, -1]
    cov = np.full(N.shape, np.nan)
    cov[ok] = np.linalg.inv(N[ok])
    return cov


def _solve_velocity(obs, sat, used, p_rx, ep, col, n_ep, s_max, sigma_pad):
    """Receiver velocity (E, 3) and clock drift (E,) in m/s from Doppler of the used signals."""
    wavelength = SPEED_OF_LIGHT_MPS / obs.freq_hz
    rate = -wavelength * obs.doppler_hz  # m/s, positive when receding (RINEX sign convention)
    ok = used & np.isfinite(rate)
    v_sat = np.zeros((n_ep, s_max, 3))
    p_sat = np.zeros((n_ep, s_max, 3))
    meas = np.zeros((n_ep, s_max))
    use = np.zeros((n_ep, s_max), dtype=bool)
    v_sat[ep[ok], col[ok]] = sat.v_ecef_mps[ok]
    p_sat[ep[ok], col[ok]] = sat.p_ecef_m[ok]
    meas[ep[ok], col[ok]] = rate[ok] + SPEED_OF_LIGHT_MPS * sat.clk_drift_sps[ok]
    use[ep[ok], col[ok]] = True
    p = np.where(np.isfinite(p_rx), p_rx, 0.0)
    diff = p_sat - p[:, None, :]
    rng = norm3(diff)
    los = diff / np.where(rng > 0, rng, 1.0)[..., None]
    # Sagnac rate: the time derivative of the range's Sagnac term ω/c·(x_s·y_r − y_s·x_r) for
    # the satellite's motion, as GTSAM's DopplerFactorArm and the simulator model it (RTKLIB's
    # resdop has the opposite sign, ~1e-2 m/s apart). The receiver-velocity part is ~1e-6 m/s.
    sag_rate = OMEGA_EARTH_RADPS / SPEED_OF_LIGHT_MPS * (v_sat[..., 0] * p[:, None, 1] - v_sat[..., 1] * p[:, None, 0])
    pred_sat = np.einsum("esk,esk->es", los, v_sat) + sag_rate
    res = np.where(use, meas - pred_sat, 0.0)
    H = np.concatenate([-los, np.ones((n_ep, s_max, 1))], axis=2)
    w = np.where(use, 1.0 / np.maximum(sigma_pad, 1e-3) ** 2, 0.0)
    x = _weighted_step(H, w, res)
    enough = use.sum(axis=1) >= 5
    return np.where(enough[:, None], x[:, :3], np.nan), np.where(enough, x[:, 3], np.nan)
