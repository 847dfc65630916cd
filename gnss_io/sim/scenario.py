"""The scenario engine: city + drive + sky + signal model -> a labelled :class:`GnssLog`.

Frames and times (stated once):

- Navigation frame: East-North-Up at ``origin_lla`` (ground level), flat earth, gravity
  ``[0, 0, −9.81] m/s²``, no Earth rotation (GTSAM ``MakeSharedU(9.81)``). The city, the
  vehicle and all ray casting live in it; ``ecef_T_nav`` is the exact rigid transform
  (:class:`gnss_io.frames.EnuFrame`: WGS84 ECEF of the origin, rotation of the local ENU axes).
- Truth (``/ground_truth``) is the *body origin* (the IMU) at the GNSS epoch times; the antenna
  is at ``p + R·lever_body_m`` (``LogInfo.mounting``). Attitude ``q_enu_body_wxyz`` is body →
  nav ENU.
- IMU and truth are stamped in GPS time. GNSS epochs are stamped in receiver time,
  ``t_tag = t_true + dt_rx``, as a real receiver does; the measurements are those of the
  signals received at ``t_true``. Hence ``t_tag − ρ/c − clk_sat`` is the true transmit time
  (up to the atmosphere and error delays), which is what
  :func:`gnss_io.orbits.transmit_states` computes. The receiver clock stays within
  microseconds of GPS time (:class:`~gnss_io.sim.signal.ClockParams`), so the vehicle moves
  ≤ 0.3 mm between ``t_true`` and ``t_tag``.

Per observation (all vectorised over epochs × satellites): transmit-time satellite state from
the log's own ephemerides (:func:`gnss_io.orbits.satellite_states`), receiver-side elevation and
azimuth (:func:`gnss_io.corrections.elevation_azimuth_rad`), direct ray cast, facade
reflection search, then the signal model of :mod:`gnss_io.sim.signal`:

    ρ  = r + c·(dt_rx − clk_sat) + I_true + T_true + e_path + ε_code
    Φλ = r + c·(dt_rx − clk_sat) − I_true + T_true + e_phase + Nλ + ε_phase
    D  = −ṙ/λ + ε_D,  ṙ = e·(v_s − v_r) + c·(ḋt_rx − ċlk_sat) + d/dt(Sagnac term) (GTSAM's form)

``r`` is ``|p_sat − p_rx| + sagnac`` (:func:`gnss_io.corrections.geometric_range_m`); for an
NLOS signal ``e_path`` is the reflected path's extra length and ``ṙ`` the range rate to the
mirror image of the antenna. Labels (paper Sec. II-B): NLOS (1) where the 3D model blocks
the direct ray and ``|pr_error| > label_threshold_m``; LOS (0) where the direct ray is free;
no information (−1) for a blocked satellite whose error stays below the threshold.
``pr_error_m`` = ρ − r − c·(dt_rx − clk_sat) − (Klobuchar + Saastamoinen of the receiver side).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pymap3d
from numpy.typing import NDArray

from gnss_io.corrections import elevation_azimuth_rad, geometric_range_m, klobuchar_delay_m, saastamoinen_delay_m
from gnss_io.frames import EnuFrame
from plumbing.errors import InputError
from gnss_io.orbits import EphemerisTable, satellite_states
from gnss_io.signals import carrier_frequency_hz
from gnss_io.sim import constellation as cons
from gnss_io.sim.city import City, load_geojson_city, procedural_city
from gnss_io.sim.imu import ImuErrorParams, ImuErrors, corrupt_imu
from gnss_io.sim.presets import get_preset
from gnss_io.sim.raycast import Reflections, find_reflections, rays_blocked, sky_length_m
from gnss_io.sim.signal import (
    CHIP_LENGTH_M,
    SIGNAL_OF_SYSTEM,
    ClockParams,
    SignalParams,
    ar1_series,
    carrier_multipath_m,
    cn0_los_dbhz,
    code_multipath_m,
    interference_gain_db,
    noise_scale,
    saastamoinen_met_m,
    shadowing_loss_db,
    simulate_clock,
)
from gnss_io.sim.trajectory import DriveParams, Trajectory, drive
from gnss_io.types import (
    SPEED_OF_LIGHT_MPS,
    GlonassEphemeris,
    GnssLog,
    ImuMounting,
    LabelSource,
    LogInfo,
    NlosLabels,
    ObservationTable,
    TruthSamples,
    gps_seconds,
)

__all__ = [
    "DEFAULT_ORIGIN_LLA",
    "DEFAULT_START_GPS_S",
    "SimConfig",
    "SimDetails",
    "SimResult",
    "simulate",
]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Potsdamer Platz, Berlin (the smartLoc drive), ground level, WGS84 ellipsoidal height.
DEFAULT_ORIGIN_LLA = (52.5046, 13.3737, 74.0)
#: GPS week 2400, Monday 11:00 GPST (2026-01-05).
DEFAULT_START_GPS_S = float(gps_seconds(2400, 86400.0 + 11 * 3600.0))
#: gtsam::gnss::OMGE, the Earth rotation rate in GTSAM's Sagnac terms (rad/s).
_OMEGA_E_GTSAM = 7.2921151467e-5
_CHUNK_S = 15.0
_VERSION = "1"


@dataclass(frozen=True)
class SimConfig:
    """Everything a simulation depends on; equal configs give identical logs.

    ``signal``, ``drive``, ``imu_errors`` and ``clock`` override the preset's models (tests
    use ideal receivers through them). ``lever_body_m`` is the antenna relative to the IMU in
    the FLU body frame.
    """

    preset: str = "urban"
    duration_s: float = 60.0
    seed: int = 0
    rate_hz: float = 10.0
    imu_rate_hz: float = 100.0
    start_gps_s: float | None = None
    origin_lla: tuple[float, float, float] | None = None
    buildings_path: Path | None = None
    nav_paths: tuple[Path, ...] = ()
    systems: tuple[str, ...] = cons.SYSTEMS
    lever_body_m: tuple[float, float, float] = (0.3, 0.0, 0.9)
    signal: SignalParams | None = None
    drive: DriveParams | None = None
    imu_errors: ImuErrorParams | None = None
    clock: ClockParams | None = None

    def validated(self) -> "SimConfig":
        if not (self.duration_s > 0 and math.isfinite(self.duration_s)):
            raise InputError(f"--duration must be a positive number of seconds, got {self.duration_s}")
        if self.duration_s > 6 * 3600:
            raise InputError(f"--duration {self.duration_s:g} s: at most 6 h per log")
        if not (self.rate_hz > 0):
            raise InputError(f"--rate must be positive, got {self.rate_hz}")
        ratio = self.imu_rate_hz / self.rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise InputError(f"--rate {self.rate_hz:g} Hz must divide the IMU rate {self.imu_rate_hz:g} Hz")
        if self.seed < 0:
            raise InputError(f"--seed must be ≥ 0, got {self.seed}")
        get_preset(self.preset)
        return self


@dataclass(frozen=True)
class SimDetails:
    """Simulator-internal truth behind each observation of the log, rows aligned with ``log.obs``.

    Per observation ``(N,)``/``(N, 3)``: ``epoch`` index, receiver-side ``el_rad``/``az_rad``,
    ``blocked`` (direct ray hits a building), ``nlos`` (received only via a reflection),
    ``reflect_wall`` (wall of the NLOS path or of the LOS multipath, −1 none), ``specular``
    (that path is a mirror reflection, not facade scattering),
    ``extra_delay_m`` (that reflection's extra path, NaN none), ``q_enu_m`` (reflection point),
    ``rx_enu_m``/``rx_ecef_m`` (antenna at the true reception time), ``sat_enu_m``/``sat_ecef_m``,
    ``sat_vel_ecef_mps``, ``sat_clk_s``, ``sat_clk_drift_sps`` (transmit-time state),
    ``range_m`` (geometric incl. Sagnac), ``iono_true_m``, ``tropo_true_m``, ``iono_model_m``,
    ``tropo_model_m``, ``path_error_m`` (multipath or NLOS code error), ``code_noise_m``,
    ``wavelength_m``, ``shadow_loss_db`` (near-receiver shadowing, 0 when unobstructed).
    Per epoch ``(E,)``: ``clock_bias_s``, ``clock_drift_sps``.
    """

    epoch: NDArray[np.int64]
    el_rad: FloatArray
    az_rad: FloatArray
    blocked: NDArray[np.bool_]
    nlos: NDArray[np.bool_]
    reflect_wall: NDArray[np.int64]
    specular: NDArray[np.bool_]
    extra_delay_m: FloatArray
    q_enu_m: FloatArray
    rx_enu_m: FloatArray
    rx_ecef_m: FloatArray
    sat_enu_m: FloatArray
    sat_ecef_m: FloatArray
    sat_vel_ecef_mps: FloatArray
    sat_clk_s: FloatArray
    sat_clk_drift_sps: FloatArray
    range_m: FloatArray
    iono_true_m: FloatArray
    tropo_true_m: FloatArray
    iono_model_m: FloatArray
    tropo_model_m: FloatArray
    path_error_m: FloatArray
    code_noise_m: FloatArray
    wavelength_m: FloatArray
    shadow_loss_db: FloatArray
    clock_bias_s: FloatArray
    clock_drift_sps: FloatArray
    n_candidates: int
    n_blocked_unreceived: int


@dataclass(frozen=True)
class SimResult:
    """The log to write and what the simulator knows about it."""

    log: GnssLog
    details: SimDetails
    city: City
    trajectory: Trajectory
    frame: EnuFrame
    imu_errors: ImuErrors
    config: SimConfig


# --------------------------------------------------------------------------- helpers

def _streams(seed: int) -> dict[str, np.random.Generator]:
    """Independent random streams: changing one model's draws leaves the others alone."""
    names = ("city", "drive", "sky", "imu", "clock", "atmosphere", "signal", "shadowing")
    seqs = np.random.SeedSequence(seed).spawn(len(names))
    return {n: np.random.default_rng(s) for n, s in zip(names, seqs)}


def _range_rate_gtsam(p_sat, v_sat, p_rx, v_rx, drift_rx_sps, clk_drift_sps) -> FloatArray:
    """Range rate as the GTSAM 4.3.0 wheel's ``DopplerFactor(Arm)`` models it, (N,) m/s.

    ``e·(v_s − v_r) + c·(drift_rx − drift_sat)`` plus the time derivative of the Sagnac range
    term ``ω/c·(x_s·y_r − y_s·x_r)``. (RTKLIB's ``resdop`` adds this rate with the opposite
    sign: ~1e-2 m/s apart; checked against the factor in tests/test_sim_physics.py.)
    """
    d = p_sat - p_rx
    e = d / np.linalg.norm(d, axis=1)[:, None]
    k = _OMEGA_E_GTSAM / SPEED_OF_LIGHT_MPS
    sagnac_rate = k * (v_sat[:, 0] * p_rx[:, 1] + p_sat[:, 0] * v_rx[:, 1]
                       - v_sat[:, 1] * p_rx[:, 0] - p_sat[:, 1] * v_rx[:, 0])
    return (np.einsum("ij,ij->i", e, v_sat - v_rx) + SPEED_OF_LIGHT_MPS * (drift_rx_sps - clk_drift_sps)
            + sagnac_rate)


@dataclass(frozen=True)
class _Geometry:
    """Per (epoch, satellite) candidate above the mask, before the receiver decides anything."""

    epoch: NDArray[np.int64]
    sat: NDArray[np.int64]
    el: FloatArray
    az: FloatArray
    rx_enu: FloatArray
    rx_ecef: FloatArray
    sat_enu: FloatArray
    p_sat: FloatArray
    v_sat: FloatArray
    clk: FloatArray
    clk_drift: FloatArray
    range_m: FloatArray
    blocked: NDArray[np.bool_]
    refl: Reflections
    rr_direct: FloatArray
    rr_image: FloatArray
    delay_rate_mps: FloatArray

    @staticmethod
    def concat(parts: list["_Geometry"]) -> "_Geometry":
        def cat(get):
            return np.concatenate([get(p) for p in parts])
        fields_ = {f: cat(lambda p, f=f: getattr(p, f)) for f in
                   ("epoch", "sat", "el", "az", "rx_enu", "rx_ecef", "sat_enu", "p_sat", "v_sat", "clk",
                    "clk_drift", "range_m", "blocked", "rr_direct", "rr_image", "delay_rate_mps")}
        refl = Reflections(*(cat(lambda p, f=f: getattr(p.refl, f)) for f in
                             ("wall", "q_enu_m", "image_enu_m", "extra_delay_m", "loss_db", "specular")))
        return _Geometry(refl=refl, **fields_)


def _geometry_chunk(ep_idx: NDArray[np.int64], *, table: EphemerisTable, sat_ids: NDArray[np.str_], city: City,
                    frame: EnuFrame, t_true: FloatArray, ant_enu: FloatArray, ant_vel_enu: FloatArray,
                    clk_drift: FloatArray, sp: SignalParams, wall_normal_enu: FloatArray) -> _Geometry:
    mask_rad = math.radians(sp.elevation_mask_deg)
    # candidate satellites: above (mask − 3°) at the chunk's middle, seen from the origin
    t_mid = float(np.median(t_true[ep_idx]))
    st_mid = satellite_states(table, sat_ids, np.full(len(sat_ids), t_mid - 0.07))
    el_mid, _ = elevation_azimuth_rad(rx_ecef_m=frame.origin_ecef_m, sat_ecef_m=np.where(st_mid.valid[:, None], st_mid.p_ecef_m, 0.0))
    cand = np.flatnonzero(st_mid.valid & (el_mid > mask_rad - math.radians(3.0)))
    ep = np.repeat(ep_idx, len(cand))
    sat = np.tile(cand, len(ep_idx))
    rx_enu = ant_enu[ep]
    rx_ecef = frame.to_ecef(rx_enu)
    tau = np.full(len(ep), 0.075)
    for _ in range(3):  # light-time iteration: converges to < 1e-12 s in three steps
        st = satellite_states(table, sat_ids[sat], t_true[ep] - tau)
        rng_m = geometric_range_m(rx_ecef_m=rx_ecef, sat_ecef_m=st.p_ecef_m)
        tau = np.where(st.valid, rng_m / SPEED_OF_LIGHT_MPS, 0.075)
    el, az = elevation_azimuth_rad(rx_ecef_m=rx_ecef, sat_ecef_m=np.where(st.valid[:, None], st.p_ecef_m, rx_ecef + 1.0))
    keep = st.valid & (el >= mask_rad)
    ep, sat, rx_enu, rx_ecef = ep[keep], sat[keep], rx_enu[keep], rx_ecef[keep]
    el, az, rng_m = el[keep], az[keep], rng_m[keep]
    p_sat, v_sat, clk, clk_dr = st.p_ecef_m[keep], st.v_ecef_mps[keep], st.clk_s[keep], st.clk_drift_sps[keep]
    sat_enu = frame.to_nav(p_sat)
    d = sat_enu - rx_enu
    d /= np.linalg.norm(d, axis=1)[:, None]
    dh = np.linalg.norm(d[:, :2], axis=1)
    u = d[:, :2] / dh[:, None]
    tan_el = d[:, 2] / dh
    blocked = rays_blocked(city, rx_enu, u, tan_el, sky_length_m(city, rx_enu[:, 2], tan_el))
    d_max = np.where(blocked, sp.nlos_max_dist_m, sp.multipath_max_dist_m)
    refl = find_reflections(city, rx_enu, sat_enu, ep, d_max, scatter=blocked & sp.scattering,
                            scatter_max_deg=sp.scatter_max_deg, scatter_loss_db=sp.scatter_loss_db,
                            scatter_loss_dbpdeg=sp.scatter_loss_dbpdeg)
    v_rx_enu = ant_vel_enu[ep]
    v_rx = frame.vec_to_ecef(v_rx_enu)
    rr_direct = _range_rate_gtsam(p_sat, v_sat, rx_ecef, v_rx, clk_drift[ep], clk_dr)
    has = (refl.wall >= 0) & refl.specular
    rr_image = np.full(len(ep), np.nan)
    delay_rate = np.full(len(ep), np.nan)
    sc = (refl.wall >= 0) & ~refl.specular
    if sc.any():
        # path S → P → R with P fixed on the facade: d/dt|S − P| + d/dt|P − R|
        p_ecef = frame.to_ecef(refl.q_enu_m[sc])
        u_pr = rx_enu[sc] - refl.q_enu_m[sc]
        u_pr /= np.linalg.norm(u_pr, axis=1)[:, None]
        rr_image[sc] = (_range_rate_gtsam(p_sat[sc], v_sat[sc], p_ecef, np.zeros_like(p_ecef), clk_drift[ep[sc]],
                                          clk_dr[sc]) + np.einsum("ij,ij->i", u_pr, v_rx_enu[sc]))
    if has.any():
        n_enu = wall_normal_enu[refl.wall[has]]
        # δ = 2·D·(n·d): it changes as the antenna moves towards or away from the facade
        delay_rate[has] = 2.0 * np.einsum("ij,ij->i", v_rx_enu[has], n_enu) * np.einsum("ij,ij->i", n_enu, d[has])
        v_img_enu = v_rx_enu[has] - 2.0 * np.einsum("ij,ij->i", v_rx_enu[has], n_enu)[:, None] * n_enu
        img_ecef = frame.to_ecef(refl.image_enu_m[has])
        rr_image[has] = _range_rate_gtsam(p_sat[has], v_sat[has], img_ecef, frame.vec_to_ecef(v_img_enu),
                                          clk_drift[ep[has]], clk_dr[has])
    return _Geometry(ep, sat, el, az, rx_enu, rx_ecef, sat_enu, p_sat, v_sat, clk, clk_dr, rng_m, blocked, refl,
                     rr_direct, rr_image, delay_rate)


# --------------------------------------------------------------------------- main entry

def simulate(config: SimConfig, *, progress: Callable[[int, int], None] | None = None) -> SimResult:
    """Run one scenario. ``progress(done_epochs, total_epochs)`` is called as geometry advances.

    Raises :class:`InputError` for inconsistent settings (unknown preset, rates, a start time
    outside the navigation data, unreadable building or navigation files).
    """
    cfg = config.validated()
    preset = get_preset(cfg.preset)
    sp = cfg.signal or preset.signal
    dp = cfg.drive or preset.drive
    rngs = _streams(cfg.seed)

    # sky: ephemerides and the time span they allow
    nav = cons.load_nav(cfg.nav_paths, cfg.systems) if cfg.nav_paths else None
    if cfg.start_gps_s is not None:
        t0 = float(cfg.start_gps_s)
    else:
        t0 = nav.default_start_gps_s if nav is not None else DEFAULT_START_GPS_S
    t_end = t0 + cfg.duration_s
    if nav is not None:
        ephemerides = cons.records_for_window(nav.ephemerides, t0, t_end)
        iono = nav.iono
    else:
        ephemerides = cons.nominal_ephemerides(t0, t_end, rngs["sky"], cfg.systems)
        iono = cons.NOMINAL_KLOBUCHAR
    if not ephemerides:
        raise InputError(f"{', '.join(map(str, cfg.nav_paths))}: no ephemeris within 2 h of the start time "
                         f"(use --start inside the file's day)")
    table = EphemerisTable.from_records(list(ephemerides))
    sat_ids = np.array(sorted({r.sat_id for r in ephemerides}), dtype="<U3")
    glo_slot = {r.sat_id: r.freq_slot for r in ephemerides if isinstance(r, GlonassEphemeris)}

    # city and origin
    origin = cfg.origin_lla or DEFAULT_ORIGIN_LLA
    if cfg.buildings_path is not None:
        city = load_geojson_city(cfg.buildings_path, origin, rng=rngs["city"],
                                 reflection_loss_db=preset.city.reflection_loss_db)
    else:
        city = procedural_city(preset.city, rngs["city"])
    frame = EnuFrame.from_lla(origin)
    wall_normal_enu = np.column_stack([city.wall_normal_xy, np.zeros(city.n_walls)])

    # vehicle, IMU, clock
    traj = drive(city.roads, dp, rngs["drive"], t0_gps_s=t0, duration_s=cfg.duration_s, imu_rate_hz=cfg.imu_rate_hz)
    imu, imu_err = corrupt_imu(traj.t_gps_s, traj.f_body_mps2, traj.w_body_radps,
                               cfg.imu_errors or ImuErrorParams(), rngs["imu"])
    step = int(round(cfg.imu_rate_hz / cfg.rate_hz))
    k_ep = np.arange(0, len(traj), step)
    n_ep = len(k_ep)
    t_tag = t0 + k_ep / cfg.imu_rate_hz
    bias, drift = simulate_clock(n_ep, 1.0 / cfg.rate_hz, cfg.clock or ClockParams(), rngs["clock"])
    lever = np.asarray(cfg.lever_body_m, dtype=np.float64)
    R_nb = traj.R_nav_body(k_ep)
    w_b = traj.w_body_radps[k_ep]
    ant_enu_tag = traj.p_nav_m[k_ep] + R_nb @ lever
    ant_vel_enu = traj.v_nav_mps[k_ep] + np.einsum("kij,kj->ki", R_nb, np.cross(w_b, lever))
    t_true = t_tag - bias
    ant_enu = ant_enu_tag - ant_vel_enu * bias[:, None]  # the signal arrived dt_rx before the tag

    # geometry, chunked over epochs (the progress bar advances here)
    chunk = max(1, int(_CHUNK_S * cfg.rate_hz))
    parts = []
    for a in range(0, n_ep, chunk):
        idx = np.arange(a, min(a + chunk, n_ep))
        parts.append(_geometry_chunk(idx, table=table, sat_ids=sat_ids, city=city, frame=frame, t_true=t_true,
                                     ant_enu=ant_enu, ant_vel_enu=ant_vel_enu, clk_drift=drift, sp=sp,
                                     wall_normal_enu=wall_normal_enu))
        if progress is not None:
            progress(int(idx[-1]) + 1, n_ep)
    g = _Geometry.concat(parts)
    log, details = _receive(g, cfg=cfg, sp=sp, rngs=rngs, sat_ids=sat_ids, glo_slot=glo_slot, t_tag=t_tag,
                            t_true=t_true, bias=bias, drift=drift, iono=iono, frame=frame)

    truth = TruthSamples(
        t_gps_s=traj.t_gps_s[k_ep].copy(),
        p_ecef_m=frame.to_ecef(traj.p_nav_m[k_ep]),
        v_ecef_mps=frame.vec_to_ecef(traj.v_nav_mps[k_ep]),
        q_enu_body_wxyz=traj.q_nav_body_wxyz[k_ep].copy(),
    )
    leap = cons.leap_seconds_at(t0)
    info = LogInfo(
        source="fgo-sim",
        source_files=tuple(str(p) for p in ((cfg.buildings_path,) if cfg.buildings_path else ()) + tuple(cfg.nav_paths)),
        receiver="fgo-sim virtual single-frequency receiver (L1 C/A, E1, B1I, G1)",
        leap_seconds=leap,
        mounting=ImuMounting(lever_body_m=tuple(float(x) for x in lever)),
        simulated=True,
        extra={
            "truth_point": "body",
            "preset": cfg.preset,
            "seed": str(cfg.seed),
            "origin_lla": json.dumps(list(origin)),
            "duration_s": f"{cfg.duration_s:g}",
            "rate_hz": f"{cfg.rate_hz:g}",
            "imu_rate_hz": f"{cfg.imu_rate_hz:g}",
            "nav_frame": "ENU at origin_lla (ground level), flat earth, gravity [0,0,-9.81] m/s^2, "
                         "no Earth rotation; truth = body origin (IMU)",
            "label_threshold_m": f"{sp.label_threshold_m:g}",
            "imu_noise": (cfg.imu_errors or ImuErrorParams()).gtsam_hint(),
            "sky": "broadcast navigation files" if nav is not None else "nominal constellations",
            "sim_version": _VERSION,
        },
    )
    full = GnssLog(obs=log.obs, ephemerides=tuple(ephemerides), iono=iono, imu=imu, truth=truth,
                   labels=log.labels, info=info)
    return SimResult(full, details, city, traj, frame, imu_err, cfg)


def _receive(g: _Geometry, *, cfg: SimConfig, sp: SignalParams, rngs, sat_ids, glo_slot, t_tag, t_true, bias,
             drift, iono, frame: EnuFrame) -> tuple[GnssLog, SimDetails]:
    """The receiver: which signals it tracks and what it measures (random draws happen here)."""
    rs, ra = rngs["signal"], rngs["atmosphere"]
    n_ep, n_sat = len(t_tag), len(sat_ids)
    dt = 1.0 / cfg.rate_hz
    system = sat_ids[g.sat].astype("<U1")
    # per-satellite constants (a loop over satellites, not observations)
    sat_sys = sat_ids.astype("<U1").tolist()
    sat_signal = np.array([SIGNAL_OF_SYSTEM[s] for s in sat_sys], dtype="<U3")
    sat_chip = np.array([CHIP_LENGTH_M[s] for s in sat_sys], dtype=np.float64)
    sat_slot = np.array([glo_slot.get(s, 0) for s in sat_ids.tolist()], dtype=np.int64)
    signal = sat_signal[g.sat]
    freq = carrier_frequency_hz(sat_ids[g.sat], signal, sat_slot[g.sat])
    lam = SPEED_OF_LIGHT_MPS / freq
    chip = sat_chip[g.sat]

    # C/N0 and what is tracked
    sat_off = sp.sat_offset_sigma_db * rs.standard_normal(n_sat)
    fluct = ar1_series(n_sat, n_ep, dt, sp.fluct_tau_s, sp.fluct_sigma_db, rs)
    nlos_fade = sp.nlos_fading_sigma_db * rs.standard_normal(len(g.epoch))
    has_refl = g.refl.wall >= 0
    loss = np.where(has_refl, g.refl.loss_db + sp.polarization_loss_db, np.inf)
    alpha = np.where(has_refl, 10.0 ** (-loss / 20.0), 0.0)
    delay = np.where(has_refl, g.refl.extra_delay_m, 0.0)
    theta = 2 * np.pi * delay / lam + np.pi
    # the DLL and the C/N0 estimator average over dll_averaging_s: the relative phase sweeps
    # 2π·δ̇·T/λ in that time (fast when driving towards a facade, ~0 along a street)
    sweep = 2 * np.pi * np.abs(np.nan_to_num(g.delay_rate_mps)) * sp.dll_averaging_s / lam
    theta_k = theta[:, None] + sweep[:, None] * np.linspace(-0.5, 0.5, 9)[None, :]
    shadow = shadowing_loss_db(g.sat, g.epoch, g.el, n_sat, n_ep, dt, sp, rngs["shadowing"])
    cn0_base = cn0_los_dbhz(g.el, sp) + sp.system_offset(system) + sat_off[g.sat] + fluct[g.sat, g.epoch] - shadow
    mp = has_refl & ~g.blocked & sp.multipath
    cn0 = np.where(g.blocked, cn0_base - np.where(has_refl, loss, 0.0) + nlos_fade,
                   cn0_base + np.where(mp, interference_gain_db(alpha[:, None], theta_k), 0.0))
    received = (~g.blocked | has_refl) & (cn0 >= sp.track_threshold_dbhz)
    n_blocked_lost = int(np.sum(g.blocked & ~received))
    n_cand = len(g.epoch)

    r = np.flatnonzero(received)
    ep, sat = g.epoch[r], g.sat[r]
    blocked, wall = g.blocked[r], g.refl.wall[r]
    nlos = blocked  # a received blocked signal is the reflection
    cn0, lam_r, freq_r, chip_r = cn0[r], lam[r], freq[r], chip[r]
    alpha_r, delay_r, theta_r, mp_r, theta_kr = alpha[r], delay[r], theta[r], mp[r], theta_k[r]

    # atmosphere: receiver-side models and the truth that differs from them
    lat, lon, h = pymap3d.ecef2geodetic(g.rx_ecef[r, 0], g.rx_ecef[r, 1], g.rx_ecef[r, 2], deg=False)
    el, az = g.el[r], g.az[r]
    iono_model = klobuchar_delay_m(iono, lat, lon, el, az, t_true[ep], freq_r)
    tropo_model = saastamoinen_delay_m(lat, h, el)
    if sp.atmosphere_errors:
        k_iono = ra.uniform(*sp.iono_scale_range)
        k_sat = 1.0 + sp.iono_sat_sigma * ra.standard_normal(n_sat)
        iono_true = iono_model * k_iono * k_sat[sat]
        met = dict(pressure_offset_hpa=float(sp.pressure_sigma_hpa * ra.standard_normal()),
                   temperature_offset_k=float(sp.temperature_sigma_k * ra.standard_normal()),
                   rel_humidity=float(ra.uniform(*sp.humidity_range)))
        tropo_true = saastamoinen_met_m(lat, h, el, **met)
    else:
        iono_true, tropo_true = iono_model.copy(), tropo_model.copy()

    # code and carrier errors
    code_mp = np.where(mp_r, code_multipath_m(alpha_r[:, None], delay_r[:, None], theta_kr, chip_r[:, None],
                                              sp.correlator_spacing_chip).mean(axis=1), 0.0)
    path_err = np.where(nlos, delay_r, code_mp)
    phase_err = np.where(nlos, delay_r, np.where(mp_r, carrier_multipath_m(alpha_r, theta_r, lam_r), 0.0))
    scale = noise_scale(cn0)
    sig_code = sp.code_sigma45_m * scale
    sig_phase = sp.phase_sigma45_cyc * scale
    sig_dopp = sp.doppler_sigma45_hz * scale
    z = rs.standard_normal((3, len(r))) if sp.noise else np.zeros((3, len(r)))
    code_noise = sig_code * z[0]
    clk_term = SPEED_OF_LIGHT_MPS * (bias[ep] - g.clk[r])
    rng_m = g.range_m[r]
    pr = rng_m + clk_term + iono_true + tropo_true + path_err + code_noise
    rr = np.where(nlos, g.rr_image[r], g.rr_direct[r])
    doppler = -rr / lam_r + sig_dopp * z[2]

    # carrier lock: segments end at gaps, LOS/NLOS switches, reflector changes and random slips
    order = np.lexsort((ep, sat))
    s_sat, s_ep = sat[order], ep[order]
    state = np.where(nlos, wall, -1)[order]
    p_slip = np.clip(sp.slip_rate_hz * dt * 10.0 ** ((35.0 - cn0[order]) / 10.0), 0.0, 0.5)
    slip = rs.random(len(r)) < p_slip
    first = np.ones(len(r), dtype=bool)
    first[1:] = s_sat[1:] != s_sat[:-1]
    new = first.copy()
    new[1:] |= (s_ep[1:] - s_ep[:-1] != 1) | (state[1:] != state[:-1]) | slip[1:]
    seg = np.cumsum(new) - 1
    seg_start_ep = s_ep[new][seg]
    lock_sorted = (s_ep - seg_start_ep) / cfg.rate_hz  # exact; differences of ~1.4e9 s tags are not
    lli_sorted = (new & ~first).astype(np.int32)
    amb_seg = rs.integers(-1_000_000, 1_000_000, size=int(seg[-1]) + 1 if len(seg) else 0).astype(np.float64)
    lock_s = np.empty(len(r)); lock_s[order] = lock_sorted
    lli = np.empty(len(r), np.int32); lli[order] = lli_sorted
    amb = np.empty(len(r)); amb[order] = amb_seg[seg] if len(seg) else 0.0
    cp = (rng_m + clk_term - iono_true + tropo_true + phase_err) / lam_r + amb + sig_phase * z[1]

    # rows in epoch order, satellites sorted within an epoch (geometry already is)
    counts = np.bincount(ep, minlength=n_ep)
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    sat_col = sat_ids[sat]
    obs = ObservationTable(
        epoch_t_gps_s=t_tag.copy(), epoch_start=start, sat_id=sat_col, signal=signal[r],
        freq_hz=freq_r, pr_m=pr, cp_cyc=cp, doppler_hz=doppler, cn0_dbhz=cn0, pr_std_m=sig_code,
        cp_std_cyc=sig_phase, doppler_std_hz=sig_dopp, lock_s=lock_s, lli=lli,
    )
    pr_error = pr - rng_m - clk_term - iono_model - tropo_model
    label = np.where(blocked, np.where(np.abs(pr_error) > sp.label_threshold_m, 1, -1), 0).astype(np.int8)
    labels = NlosLabels(t_gps_s=t_tag[ep], sat_id=sat_col, signal=signal[r], nlos=label, pr_error_m=pr_error,
                         source=LabelSource.SIMULATOR_RAYTRACE)
    details = SimDetails(
        epoch=ep, el_rad=el, az_rad=az, blocked=blocked, nlos=nlos, reflect_wall=np.where(nlos | mp_r, wall, -1),
        specular=(nlos | mp_r) & g.refl.specular[r],
        extra_delay_m=np.where(nlos | mp_r, delay_r, np.nan),
        q_enu_m=np.where((nlos | mp_r)[:, None], g.refl.q_enu_m[r], np.nan),
        rx_enu_m=g.rx_enu[r], rx_ecef_m=g.rx_ecef[r], sat_enu_m=g.sat_enu[r], sat_ecef_m=g.p_sat[r],
        sat_vel_ecef_mps=g.v_sat[r], sat_clk_s=g.clk[r], sat_clk_drift_sps=g.clk_drift[r], range_m=rng_m,
        iono_true_m=iono_true, tropo_true_m=tropo_true, iono_model_m=iono_model, tropo_model_m=tropo_model,
        path_error_m=path_err, code_noise_m=code_noise, wavelength_m=lam_r, shadow_loss_db=shadow[r],
        clock_bias_s=bias, clock_drift_sps=drift,
        n_candidates=n_cand, n_blocked_unreceived=n_blocked_lost,
    )
    return GnssLog(obs=obs, labels=labels), details
