"""RTKLIB as the peer for single-point positioning, run through pyrtklib.

pyrtklib (PyPI) wraps RTKLIB 2.4.3 b34. Its single-point solver ``pntpos`` is run epoch by
epoch from Python with the settings of the issue's reference point: single mode, broadcast
ephemerides, Klobuchar ionosphere, Saastamoinen troposphere, 10° elevation mask,
GPS + GLONASS unless told otherwise.

One behaviour differs between RTKLIB versions and decides what "RTKLIB's solution" is:
RTKLIB 2.4.3 (this wrapper's binary) *rejects* every epoch whose weighted residuals fail a
chi-square test, while RTKLIB EX / demo5 (2.5.x) only reports the failure and keeps the
solution (``valsol``: "threshold too strict for all use cases"). In a street canyon that
test fails on almost every epoch (Berlin: 1346 of 1375), so :class:`ChiSquare` selects the
behaviour: ``REJECT`` is RTKLIB 2.4.3 as shipped, ``REPORT`` reproduces EX's (the converged
position is kept, EX's GDOP check still applies).

Times: RTKLIB's ``gtime_t`` counts GPS-time calendar seconds since 1970 (no leap seconds),
so ``t_gps_s = time + sec - GPS_UNIX_OFFSET_S``. Epochs are reported at their observation
time tags (the receiver's time, as in the RINEX file and in our logs), so they match ours
exactly; RTKLIB's own solution time (tag minus the estimated receiver clock) is kept too.

For a u-blox UBX stream RTKLIB needs RINEX: :func:`convert_ubx_to_rinex` uses RTKLIB's own
decoder (``convrnx``), and :func:`log_to_rinex` writes our decoded log (observations with
:func:`gnss_io.rinex_export.write_rinex3_obs`, ephemerides with :func:`write_rinex3_nav`)
so RTKLIB can solve exactly the observations and orbits we solve.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from datetime import datetime, timedelta
from enum import Enum
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from plumbing.errors import InputError
from gnss_io.types import (
    GPS_UNIX_OFFSET_S,
    SECONDS_PER_WEEK,
    Ephemeris,
    GlonassEphemeris,
    GnssLog,
    KeplerEphemeris,
    KlobucharParams,
)

__all__ = [
    "ChiSquare",
    "RtklibConfig",
    "RtklibInput",
    "RtklibSolution",
    "PostposRun",
    "rtklib_version",
    "read_rinex",
    "solve_single_point",
    "run_single_point",
    "run_postpos",
    "convert_ubx_to_rinex",
    "write_rinex3_nav",
    "log_to_rinex",
]

logger = logging.getLogger(__name__)

#: BeiDou time = GPS time − 14 s; BDT week 0 starts at GPS week 1356.
_BDT_MINUS_GPST_S = -14.0
_BDT_WEEK0_IN_GPS_WEEKS = 1356
_GPS_EPOCH = datetime(1980, 1, 6)
# pntpos messages of epochs where the Gauss-Newton iteration converged and only the
# validation failed; any other message means there is no position.
_CHI_SQUARE_MSG = "chi-square error"
_GDOP_MSG = "gdop error"


def _rtk():
    """Import pyrtklib lazily: it is a dev/benchmark dependency, not a toolkit one."""
    try:
        import pyrtklib
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise InputError("pyrtklib is not installed (pip install pyrtklib)") from err
    return pyrtklib


class ChiSquare(Enum):
    """What to do with an epoch whose residuals fail RTKLIB's chi-square test."""

    REJECT = "reject"  # RTKLIB 2.4.3: no solution for that epoch
    REPORT = "report"  # RTKLIB EX 2.5.x / demo5: keep the solution, note the failure


@dataclass(frozen=True)
class RtklibConfig:
    """pntpos settings. ``systems``: constellation letters (G, R, E, C, J, S)."""

    systems: tuple[str, ...] = ("G", "R")
    elevation_mask_deg: float = 10.0
    chi_square: ChiSquare = ChiSquare.REPORT
    max_gdop: float = 30.0  # RTKLIB's default (prcopt_default.maxgdop)
    #: RTKLIB 2.4.3 weights by elevation only (no C/N0 term); its SNR mask (dB-Hz, all
    #: elevations, L1) is the closest it comes to fgo-spp's C/N0 weighting. None: no mask.
    snr_mask_dbhz: float | None = None


@dataclass(frozen=True)
class RtklibInput:
    """RINEX files read by RTKLIB: the ``obs_t``/``nav_t`` structs and epoch boundaries.

    ``epoch_t_gps_s`` has shape ``(E,)``, ``epoch_start`` ``(E + 1,)`` (rows of ``obs.data``).
    """

    obs: object
    nav: object
    epoch_t_gps_s: NDArray[np.float64]
    epoch_start: NDArray[np.int64]
    read_s: float


@dataclass(frozen=True)
class RtklibSolution:
    """RTKLIB single-point solutions, one row per observation epoch, shape ``(E, ...)``.

    t_gps_s : observation epoch time tags, GPS seconds since 1980-01-06.
    t_solution_gps_s : RTKLIB's ``sol.time`` (tag minus estimated receiver clock); NaN where
        the iteration did not converge.
    p_ecef_m : ``(E, 3)`` accepted positions, NaN elsewhere.
    valid : the epoch has an accepted position under the configured :class:`ChiSquare` rule.
    chi_square_failed : converged, but the chi-square test failed.
    n_sat : satellites used (0 where the iteration did not converge).
    message : pntpos's message per epoch ("" when the solution passed every test).
    solve_s : wall time of the pntpos loop, seconds.
    """

    t_gps_s: NDArray[np.float64]
    t_solution_gps_s: NDArray[np.float64]
    p_ecef_m: NDArray[np.float64]
    valid: NDArray[np.bool_]
    chi_square_failed: NDArray[np.bool_]
    n_sat: NDArray[np.int64]
    message: NDArray[np.str_]
    solve_s: float

    @property
    def n_epochs(self) -> int:
        return int(self.t_gps_s.shape[0])


@dataclass(frozen=True)
class PostposRun:
    """One ``postpos`` run (RTKLIB's own C driver: read RINEX, solve, write ``.pos``).

    ``t_gps_s`` are the ``.pos`` times (RTKLIB's solution time, printed to 1 ms) and
    ``p_ecef_m`` ``(M, 3)`` the solutions it wrote: postpos always applies 2.4.3's rule
    (:attr:`ChiSquare.REJECT`).
    """

    t_gps_s: NDArray[np.float64]
    p_ecef_m: NDArray[np.float64]
    elapsed_s: float


def rtklib_version() -> str:
    """``"2.4.3 b34"`` for the pyrtklib 0.2.7 wheel."""
    p = _rtk()
    return f"{p.VER_RTKLIB} {p.PATCH_LEVEL}"


def _navsys(systems: Sequence[str]) -> int:
    p = _rtk()
    bits = {"G": p.SYS_GPS, "R": p.SYS_GLO, "E": p.SYS_GAL, "C": p.SYS_CMP, "J": p.SYS_QZS, "S": p.SYS_SBS}
    unknown = set(systems) - set(bits)
    if unknown or not systems:
        raise InputError(f"RTKLIB systems: letters from {''.join(bits)} expected, got {''.join(systems)!r}")
    out = 0
    for s in systems:
        out |= bits[s]
    return out


def _copy_struct(src, dst):
    """Copy the scalar, 1-D array and string fields of a pyrtklib struct into ``dst``.

    pyrtklib exposes ``prcopt_default``/``solopt_default`` as RTKLIB's globals themselves:
    setting their fields would change every later caller's defaults, so we fill a fresh
    struct instead. The 2-D fields (antenna names, ocean loading) are empty in the defaults.
    """
    for name in dir(src):
        if name.startswith("_") or name == "ptr":
            continue
        value = getattr(src, name)
        kind = type(value).__name__
        if isinstance(value, (int, float)):
            setattr(dst, name, value)
        elif kind == "Arr1Dchar":
            target = getattr(dst, name)
            text = value.ptr
            for i, ch in enumerate(text[: len(target) - 1]):
                target[i] = ch
            target[min(len(text), len(target) - 1)] = "\x00"
        elif kind.startswith("Arr1D"):
            target = getattr(dst, name)
            for i in range(len(value)):
                target[i] = value[i]
    return dst


def _prcopt(config: RtklibConfig):
    p = _rtk()
    opt = _copy_struct(p.prcopt_default, p.prcopt_t())
    opt.mode = p.PMODE_SINGLE
    opt.navsys = _navsys(config.systems)
    opt.elmin = np.deg2rad(config.elevation_mask_deg)
    opt.sateph = p.EPHOPT_BRDC
    opt.ionoopt = p.IONOOPT_BRDC
    opt.tropopt = p.TROPOPT_SAAS
    opt.nf = 1
    opt.maxgdop = config.max_gdop
    if config.snr_mask_dbhz is not None:
        opt.snrmask.ena[0] = 1
        for i in range(9):  # one threshold per 10° elevation bin
            opt.snrmask.mask[0, i] = float(config.snr_mask_dbhz)
    return opt


def _gtime_to_gps_s(t) -> float:
    return float(t.time) - GPS_UNIX_OFFSET_S + float(t.sec)


def read_rinex(obs_path: Path, nav_paths: Sequence[Path]) -> RtklibInput:
    """Read a RINEX observation file and navigation files with RTKLIB (``readrnx``).

    Raises InputError when a file is missing or RTKLIB reads nothing from it.
    """
    p = _rtk()
    t0 = time.perf_counter()
    obs, nav, sta = p.obs_t(), p.nav_t(), p.sta_t()
    for path in [Path(obs_path), *map(Path, nav_paths)]:
        if not path.is_file():
            raise InputError(f"{path}: no such file")
        if p.readrnx(str(path), 1, "", obs, nav, sta) <= 0:
            raise InputError(f"{path}: RTKLIB could not read this RINEX file")
    if obs.n == 0:
        raise InputError(f"{obs_path}: RTKLIB found no observations")
    p.sortobs(obs)
    p.uniqnav(nav)
    data = obs.data
    t = np.array([_gtime_to_gps_s(data[i].time) for i in range(obs.n)])
    # RTKLIB groups observations into one epoch when their tags differ by < DTTOL.
    start = np.concatenate([[0], np.flatnonzero(np.diff(t) > p.DTTOL) + 1, [obs.n]]).astype(np.int64)
    return RtklibInput(obs=obs, nav=nav, epoch_t_gps_s=t[start[:-1]], epoch_start=start,
                       read_s=time.perf_counter() - t0)


def _gdop(p, ssat, data, a: int, b: int, elmin_rad: float) -> float:
    """RTKLIB's GDOP of the satellites pntpos used (``ssat[].vs``), as EX's ``valsol`` checks it."""
    azel = []
    for i in range(a, b):
        s = ssat[data[i].sat - 1]
        if s.vs:
            azel.extend((s.azel[0], s.azel[1]))
    n = len(azel) // 2
    if n < 4:
        return float("inf")
    azel_arr, dop = p.Arr1Ddouble(2 * n), p.Arr1Ddouble(4)
    for i, v in enumerate(azel):
        azel_arr[i] = v
    p.dops(n, azel_arr, elmin_rad, dop)
    return float(dop[0]) if dop[0] > 0 else float("inf")


def solve_single_point(inp: RtklibInput, config: RtklibConfig = RtklibConfig(), *,
                       t_start_gps_s: float = -np.inf, t_end_gps_s: float = np.inf) -> RtklibSolution:
    """Run ``pntpos`` on every epoch of ``inp`` with tags in ``[t_start_gps_s, t_end_gps_s]``.

    The solution struct is carried from epoch to epoch, as RTKLIB's ``rtkpos`` does, so each
    epoch starts from the previous position.
    """
    p = _rtk()
    opt = _prcopt(config)
    sel = np.flatnonzero((inp.epoch_t_gps_s >= t_start_gps_s) & (inp.epoch_t_gps_s <= t_end_gps_s))
    n_ep = sel.size
    p_out = np.full((n_ep, 3), np.nan)
    t_sol = np.full(n_ep, np.nan)
    valid = np.zeros(n_ep, dtype=bool)
    chi_failed = np.zeros(n_ep, dtype=bool)
    n_sat = np.zeros(n_ep, dtype=np.int64)
    messages: list[str] = []
    data, nav = inp.obs.data, inp.nav
    sol = p.sol_t()
    azel = p.Arr1Ddouble(2 * p.MAXOBS)
    ssat = p.Arr1Dssat_t(p.MAXSAT)
    msg = p.Arr1Dchar(256)
    t0 = time.perf_counter()
    for k, e in enumerate(sel.tolist()):
        a, b = int(inp.epoch_start[e]), int(inp.epoch_start[e + 1])
        msg[0] = "\x00"  # pntpos writes a message only on failure
        stat = p.pntpos(data[a].ptr, b - a, nav, opt, sol, azel, ssat.ptr, msg)
        try:
            text = msg.ptr
        except UnicodeDecodeError:  # a message buffer RTKLIB left with non-text bytes
            text = "?"
        messages.append(text)
        converged = stat == 1 or text.startswith(_CHI_SQUARE_MSG) or text.startswith(_GDOP_MSG)
        if not converged:
            continue
        chi_failed[k] = text.startswith(_CHI_SQUARE_MSG)
        ok = stat == 1
        if config.chi_square is ChiSquare.REPORT and chi_failed[k]:
            # 2.4.3 returned before its GDOP check; EX would still run it.
            ok = _gdop(p, ssat, data, a, b, opt.elmin) <= config.max_gdop
        t_sol[k] = _gtime_to_gps_s(sol.time)
        n_sat[k] = sol.ns
        if ok:
            valid[k] = True
            p_out[k] = (sol.rr[0], sol.rr[1], sol.rr[2])
    solve_s = time.perf_counter() - t0
    logger.info("RTKLIB pntpos: %d/%d epochs accepted (%d chi-square failures, rule %s) in %.3f s",
                int(valid.sum()), n_ep, int(chi_failed.sum()), config.chi_square.value, solve_s)
    return RtklibSolution(t_gps_s=inp.epoch_t_gps_s[sel].copy(), t_solution_gps_s=t_sol, p_ecef_m=p_out,
                          valid=valid, chi_square_failed=chi_failed, n_sat=n_sat,
                          message=np.array(messages, dtype=str), solve_s=solve_s)


def run_single_point(obs_path: Path, nav_paths: Sequence[Path],
                     config: RtklibConfig = RtklibConfig()) -> tuple[RtklibSolution, RtklibInput]:
    """:func:`read_rinex` then :func:`solve_single_point` over every epoch."""
    inp = read_rinex(obs_path, nav_paths)
    return solve_single_point(inp, config), inp


def run_postpos(obs_path: Path, nav_paths: Sequence[Path], out_pos: Path,
                config: RtklibConfig = RtklibConfig()) -> PostposRun:
    """Run RTKLIB's ``postpos`` (the rnx2rtkp driver) and read back its ECEF ``.pos`` file.

    ``config.chi_square`` does not apply: postpos keeps only epochs that pass 2.4.3's tests.
    """
    p = _rtk()
    paths = [Path(obs_path), *map(Path, nav_paths)]
    for path in paths:
        if not path.is_file():
            raise InputError(f"{path}: no such file")
    opt = _prcopt(config)
    sopt = _copy_struct(p.solopt_default, p.solopt_t())
    sopt.posf = p.SOLF_XYZ
    sopt.times = p.TIMES_GPST
    sopt.timef = 0  # "week tow"
    sopt.outhead = 1
    fopt = p.filopt_t()
    t0 = time.perf_counter()
    rc = p.postpos(p.gtime_t(), p.gtime_t(), 0.0, 0.0, opt, sopt, fopt, [str(x) for x in paths], len(paths),
                   p.Arr1Dchar(str(out_pos)), "", "")
    elapsed = time.perf_counter() - t0
    if rc != 0:
        raise InputError(f"{obs_path}: RTKLIB postpos failed (status {rc})")
    rows = [line.split() for line in Path(out_pos).read_text().splitlines() if line and not line.startswith("%")]
    a = np.array([[float(v) for v in r[:5]] for r in rows]) if rows else np.zeros((0, 5))
    return PostposRun(t_gps_s=a[:, 0] * SECONDS_PER_WEEK + a[:, 1], p_ecef_m=a[:, 2:5], elapsed_s=elapsed)


def convert_ubx_to_rinex(ubx_path: Path, out_dir: Path) -> tuple[Path, Path]:
    """Decode a UBX stream with RTKLIB's own u-blox decoder (``convrnx``) into RINEX 3.04.

    Returns the observation and (mixed) navigation file paths in ``out_dir``. RTKLIB 2.4.3
    knows the signals of u-blox M8/F9 receivers; newer signal ids are dropped by its decoder.
    """
    p = _rtk()
    ubx_path = Path(ubx_path)
    if not ubx_path.is_file():
        raise InputError(f"{ubx_path}: no such file")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    obs_out, nav_out = out_dir / f"{ubx_path.stem}_rtklib.obs", out_dir / f"{ubx_path.stem}_rtklib.nav"
    opt = p.rnxopt_t()
    rows, cols = opt.mask.__len__()  # pyrtklib's Arr2Dchar reports its shape from __len__
    for i in range(rows):
        for j in range(cols - 1):
            opt.mask[i, j] = "1"  # keep every signal code of every system
    opt.rnxver = 304
    opt.navsys = p.SYS_ALL
    opt.obstype = p.OBSTYPE_ALL
    opt.freqtype = p.FREQTYPE_ALL
    opt.ttol = 0.005
    opt.outiono = opt.outtime = opt.outleaps = 1
    ofiles = [str(obs_out), str(nav_out)] + [""] * 7  # obs, nav, then per-system nav files unused
    if p.convrnx(p.STRFMT_UBX, opt, str(ubx_path), ofiles) != 1 or not obs_out.is_file():
        raise InputError(f"{ubx_path}: RTKLIB convrnx could not convert this UBX file")
    return obs_out, nav_out


# --------------------------------------------------------------------------- RINEX 3 navigation writer

def _calendar(t_s: float) -> datetime:
    """Seconds since 1980-01-06 in some time scale -> calendar instant in that scale."""
    return _GPS_EPOCH + timedelta(seconds=round(float(t_s), 3))


def _d19(v: float) -> str:
    return f"{(0.0 if not np.isfinite(v) else float(v)):19.12E}"


def _record(head: str, t_s: float, first: Sequence[float], orbits: Sequence[Sequence[float]]) -> str:
    c = _calendar(t_s)
    out = f"{head} {c.year:4d} {c.month:02d} {c.day:02d} {c.hour:02d} {c.minute:02d} {c.second:02d}"
    out += "".join(_d19(v) for v in first) + "\n"
    for line in orbits:
        out += "    " + "".join(_d19(v) for v in line) + "\n"
    return out


def _kepler_record(e: KeplerEphemeris) -> str:
    system = e.sat_id[0]
    if system == "C":
        shift, week0 = _BDT_MINUS_GPST_S, _BDT_WEEK0_IN_GPS_WEEKS
    else:
        shift, week0 = 0.0, 0
    toe = e.toe_gps_s + shift
    week = int(np.floor(toe / SECONDS_PER_WEEK))
    toe_sow = toe - week * SECONDS_PER_WEEK
    ura = e.ura_m if np.isfinite(e.ura_m) else 0.0
    if system == "E":
        # data sources: I/NAV E1-B (bit 0) + E5b (bit 2), clock for E5b/E1 (bit 9). Our tgd_s is
        # BGD(E1,E5b); it goes into both BGD fields so RTKLIB applies it whichever it reads.
        line5 = (e.idot_radps, 517.0, week, 0.0)
        line6 = (ura, e.health, e.tgd_s, e.tgd_s)
        line7 = (toe_sow, 0.0)
    elif system == "C":
        line5 = (e.idot_radps, 0.0, week - week0, 0.0)
        line6 = (ura, e.health, e.tgd_s, 0.0)
        line7 = (toe_sow, e.iode)
    else:  # GPS, QZSS
        line5 = (e.idot_radps, 0.0, week, 0.0)
        line6 = (ura, e.health, e.tgd_s, e.iode)
        line7 = (toe_sow, e.fit_interval_s / 3600.0)
    orbits = [
        (e.iode, e.crs_m, e.delta_n_radps, e.m0_rad),
        (e.cuc_rad, e.e, e.cus_rad, e.sqrt_a_sqrtm),
        (toe_sow, e.cic_rad, e.omega0_rad, e.cis_rad),
        (e.i0_rad, e.crc_m, e.omega_rad, e.omega_dot_radps),
        line5, line6, line7,
    ]
    return _record(e.sat_id, e.toc_gps_s + shift, (e.af0_s, e.af1_sps, e.af2_sps2), orbits)


def _glonass_record(e: GlonassEphemeris, leap_s: int) -> str:
    toe_utc = e.toe_gps_s - leap_s  # RINEX 3 GLONASS records are tagged in UTC
    frame_s = toe_utc % SECONDS_PER_WEEK  # message frame time (s of UTC week); RTKLIB does not use it
    p_km = np.asarray(e.p_ecef_m) / 1e3
    v_kmps = np.asarray(e.v_ecef_mps) / 1e3
    a_kmps2 = np.asarray(e.a_ecef_mps2) / 1e3
    orbits = [(p_km[0], v_kmps[0], a_kmps2[0], e.health),
              (p_km[1], v_kmps[1], a_kmps2[1], e.freq_slot),
              (p_km[2], v_kmps[2], a_kmps2[2], 0.0)]
    return _record(e.sat_id, toe_utc, (e.clk_bias_s, e.clk_rel_freq, frame_s), orbits)


def _header_line(content: str, label: str) -> str:
    return f"{content:<60.60}{label:<20}\n"


def write_rinex3_nav(path: Path, ephemerides: Sequence[Ephemeris], iono: KlobucharParams | None, *,
                     leap_seconds: int) -> None:
    """Write broadcast ephemerides as a RINEX 3.04 mixed navigation file.

    Parameters
    ----------
    path : output file (overwritten).
    ephemerides : GPS/QZSS/Galileo/BeiDou Kepler and GLONASS records (times in GPS seconds;
        BeiDou is written in BDT, GLONASS in UTC, as RINEX requires).
    iono : GPS Klobuchar parameters for the header, or None.
    leap_seconds : GPS − UTC (s), for the GLONASS UTC tags.
    """
    if not ephemerides:
        raise InputError(f"{path}: no ephemerides to write")
    lines = [_header_line("     3.04           N: GNSS NAV DATA    M: MIXED", "RINEX VERSION / TYPE"),
             # A fixed date keeps the file byte-for-byte reproducible.
             _header_line(f"{'fgo-toolkit benchmarks':<40}{datetime(2000, 1, 1):%Y%m%d %H%M%S} UTC",
                          "PGM / RUN BY / DATE")]
    if iono is not None:
        lines.append(_header_line("GPSA " + "".join(f"{v:12.4E}" for v in iono.alpha), "IONOSPHERIC CORR"))
        lines.append(_header_line("GPSB " + "".join(f"{v:12.4E}" for v in iono.beta), "IONOSPHERIC CORR"))
    lines.append(_header_line(f"{leap_seconds:6d}", "LEAP SECONDS"))
    lines.append(_header_line("", "END OF HEADER"))
    body = [_glonass_record(e, leap_seconds) if isinstance(e, GlonassEphemeris) else _kepler_record(e)
            for e in ephemerides]
    Path(path).write_text("".join(lines) + "".join(body))


def log_to_rinex(log: GnssLog, out_dir: Path, stem: str) -> tuple[Path, Path]:
    """Write a log's observations and ephemerides as RINEX 3.04 (``stem.obs``, ``stem.nav``).

    GPS − UTC comes from the log, else from the leap-second table at the first epoch.
    """
    from gnss_io.convert import glonass_slots
    from gnss_io.types import gps_minus_utc_s
    from gnss_io.rinex_export import write_rinex3_obs

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    obs_path, nav_path = out_dir / f"{stem}.obs", out_dir / f"{stem}.nav"
    leap = log.info.leap_seconds
    if leap < 0:
        t0 = np.datetime64("1980-01-06", "ns") + np.timedelta64(int(log.obs.epoch_t_gps_s[0] * 1e9), "ns")
        leap = int(gps_minus_utc_s(np.array([t0]))[0])
    write_rinex3_obs(obs_path, log.obs, glonass_slots=glonass_slots(log.ephemerides), force=True)
    write_rinex3_nav(nav_path, log.ephemerides, log.iono, leap_seconds=leap)
    return obs_path, nav_path
