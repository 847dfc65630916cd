"""Broadcast ephemerides for the simulator: nominal constellations, or a real navigation file.

Nominal constellations are written as ordinary broadcast records, so the receiver side of the
toolkit computes orbits from the log exactly as for real data (:mod:`gnss_io.orbits`), and the
simulator uses the very same :func:`~gnss_io.orbits.satellite_states` on the same records as
its truth:

- GPS: 31 satellites in 6 planes (a = 26 559.7 km, i = 55°), records every 2 h;
- Galileo: Walker 24/3/1 (a = 29 599.8 km, i = 56°), records every 2 h;
- BeiDou: 24 MEO (Walker 24/3/1, a = 27 906.1 km, i = 55°), 3 IGSO (i = 55°, centred on
  118° E) and 5 GEO (58.75°–160° E), records every hour (BDT hours), GEO elements in the
  B1I-ICD GEO convention (−5° tilted frame);
- GLONASS: 24 satellites in 3 planes (a = 25 510 km, i = 64.8°) with their real frequency
  channels; state vectors every 30 min at hh:15 and hh:45 UTC, from our own RK4 integration
  (10 s steps) of the PZ-90 equations of motion (central body, J2, Earth rotation).

Keplerian records of one satellite describe one unperturbed orbit (each record's mean anomaly
and node are advanced with that system's μ and Ω̇_E), so a receiver switching records sees no
jump; the tests check this at every handover. The constellation's orientation (node
longitudes, phases) is drawn from the seed, so different seeds give different skies.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from plumbing.errors import InputError
from gnss_io.orbits import glonass_rk4_step
from gnss_io.types import SECONDS_PER_WEEK, Ephemeris, GlonassEphemeris, KeplerEphemeris, KlobucharParams

__all__ = [
    "SYSTEMS",
    "NOMINAL_KLOBUCHAR",
    "leap_seconds_at",
    "nominal_ephemerides",
    "NavData",
    "load_nav",
    "records_for_window",
]

logger = logging.getLogger(__name__)

SYSTEMS = ("G", "E", "C", "R")
#: Broadcast ionosphere coefficients of a mid-2016 day (brdc1580.16n), used for nominal skies.
NOMINAL_KLOBUCHAR = KlobucharParams(
    alpha=(0.6519e-08, 0.2235e-07, -0.5960e-07, -0.1192e-06),
    beta=(0.8602e05, 0.9830e05, -0.6554e05, -0.5243e06),
)

_MU = {"G": 3.986005e14, "E": 3.986004418e14, "C": 3.986004418e14}
_OMEGA_E = {"G": 7.2921151467e-5, "E": 7.2921151467e-5, "C": 7.292115e-5}
_RECORD_SPACING_S = {"G": 7200.0, "E": 7200.0, "C": 3600.0}
_BDT_OFFSET_S = 14.0
_MU_GLO = 3.9860044e14
_OMEGA_GLO = 7.292115e-5
#: Real GLONASS frequency channels of slots R01..R24 (antipodal satellites share a channel).
_GLO_CHANNEL = (1, -4, 5, 6, 1, -4, 5, 6, -2, -7, 0, -1, -2, -7, 0, -1, 4, -3, 3, 2, 4, -3, 3, 2)
_GAL_PRN = (1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12, 13, 14, 15, 18, 19, 21, 24, 25, 26, 27, 30, 31, 33)
_BDS_MEO_PRN = tuple(range(19, 31)) + tuple(range(32, 38)) + tuple(range(41, 47))
_BDS_GEO = ((1, 140.0), (2, 80.0), (3, 110.5), (4, 160.0), (5, 58.75))
_BDS_IGSO_PRN = (38, 39, 40)

# UTC − GPS leap-second steps (GPS seconds at which GPST − UTC becomes n).
_LEAPS = ((16, 1025136015.0), (17, 1119744016.0), (18, 1167264017.0))


def leap_seconds_at(t_gps_s: float) -> int:
    """GPST − UTC in seconds at a GPS time (table from 2012-07; 15 before that)."""
    n = 15
    for val, t in _LEAPS:
        if t_gps_s >= t:
            n = val
    return n


@dataclass(frozen=True)
class _Orbit:
    """One satellite's orbit at reference time ``t_ref``: node longitude in ECEF, phase."""

    sat_id: str
    a_m: float
    e: float
    i_rad: float
    node_lon_rad: float      # ECEF longitude of the ascending node at t_ref
    arg_perigee_rad: float
    m_ref_rad: float         # mean anomaly at t_ref
    omega_dot_radps: float
    geo_lon_rad: float = float("nan")


def _walker(system: str, prns: Sequence[int], planes: int, phasing: int, a_m: float, i_deg: float,
            rng: np.random.Generator, omega_dot_radps: float) -> list[_Orbit]:
    t = len(prns)
    per_plane = int(math.ceil(t / planes))
    node0 = rng.uniform(0.0, 2 * math.pi)
    u0 = rng.uniform(0.0, 2 * math.pi)
    out = []
    for k, prn in enumerate(prns):
        p, j = k % planes, k // planes
        node = node0 + 2 * math.pi * p / planes
        u = u0 + 2 * math.pi * j / per_plane + 2 * math.pi * phasing * p / t
        e = float(rng.uniform(0.0, 0.01))
        w = float(rng.uniform(0.0, 2 * math.pi))
        out.append(_Orbit(f"{system}{prn:02d}", a_m, e, math.radians(i_deg) + float(rng.normal(0, 0.005)),
                          node, w, u - w, omega_dot_radps))
    return out


def _nominal_orbits(rng: np.random.Generator, systems: Sequence[str]) -> list[_Orbit]:
    orbits: list[_Orbit] = []
    if "G" in systems:
        # 6 planes, 5–6 satellites each (the 24-slot baseline plus expanded slots)
        orbits += _walker("G", range(1, 32), 6, 1, 26_559_700.0, 55.0, rng, -8.0e-9)
    if "E" in systems:
        orbits += _walker("E", _GAL_PRN, 3, 1, 29_599_800.0, 56.0, rng, -5.5e-9)
    if "C" in systems:
        orbits += _walker("C", _BDS_MEO_PRN, 3, 1, 27_906_100.0, 55.0, rng, -6.9e-9)
        a_geo = (_MU["C"] / _OMEGA_E["C"] ** 2) ** (1.0 / 3.0)
        for k, prn in enumerate(_BDS_IGSO_PRN):
            u = 2 * math.pi * k / 3
            orbits.append(_Orbit(f"C{prn:02d}", a_geo, 0.002, math.radians(55.0), math.radians(118.0) - u,
                                 0.0, u, -1.5e-9))
        for prn, lon in _BDS_GEO:
            orbits.append(_Orbit(f"C{prn:02d}", a_geo, 0.0, math.radians(5.0), math.pi, 0.0, 0.0, 0.0,
                                 geo_lon_rad=math.radians(lon)))
    if "R" in systems:
        orbits += _walker("R", range(1, 25), 3, 1, 25_510_000.0, 64.8, rng, 0.0)
    return orbits


def _kepler_records(orb: _Orbit, t_ref: float, toes: NDArray, clk: tuple[float, float, float],
                    ) -> list[KeplerEphemeris]:
    system = orb.sat_id[0]
    mu, we = _MU[system], _OMEGA_E[system]
    n = math.sqrt(mu / orb.a_m ** 3)
    af0, af1, tgd = clk
    out = []
    for iode, toe in enumerate(toes.tolist()):
        toe_sow = (toe - (_BDT_OFFSET_S if system == "C" else 0.0)) % SECONDS_PER_WEEK
        if math.isfinite(orb.geo_lon_rad):
            # B1I ICD GEO: the elements live in the ECEF frame of toe tilted by −5°; an orbit
            # with i = 5°, Ω = π in that frame is equatorial, and M0 = λ − π puts the
            # satellite above longitude λ (checked against gnss_io.orbits in the tests).
            omega0 = math.pi + we * toe_sow
            m0 = orb.geo_lon_rad - math.pi
        else:
            node_lon = orb.node_lon_rad + (orb.omega_dot_radps - we) * (toe - t_ref)
            omega0 = node_lon + we * toe_sow
            m0 = orb.m_ref_rad + n * (toe - t_ref)
        out.append(KeplerEphemeris(
            sat_id=orb.sat_id, toc_gps_s=toe, toe_gps_s=toe,
            af0_s=af0 + af1 * (toe - t_ref), af1_sps=af1, af2_sps2=0.0,
            sqrt_a_sqrtm=math.sqrt(orb.a_m), e=orb.e, i0_rad=orb.i_rad,
            omega0_rad=_wrap_pi(omega0), omega_rad=orb.arg_perigee_rad, m0_rad=_wrap_pi(m0),
            delta_n_radps=0.0, idot_radps=0.0, omega_dot_radps=orb.omega_dot_radps,
            cuc_rad=0.0, cus_rad=0.0, crc_m=0.0, crs_m=0.0, cic_rad=0.0, cis_rad=0.0,
            tgd_s=tgd, iode=iode % 256, health=0, ura_m=2.0, fit_interval_s=4 * 3600.0,
        ))
    return out


def _wrap_pi(x: float) -> float:
    return (x + math.pi) % (2 * math.pi) - math.pi


def _kepler_to_state(orb: _Orbit, mu: float) -> tuple[NDArray, NDArray]:
    """Inertial position/velocity at t_ref in axes that coincide with ECEF at t_ref."""
    m, e = orb.m_ref_rad, orb.e
    ea = m
    for _ in range(10):
        ea -= (ea - e * math.sin(ea) - m) / (1 - e * math.cos(ea))
    nu = math.atan2(math.sqrt(1 - e * e) * math.sin(ea), math.cos(ea) - e)
    r = orb.a_m * (1 - e * math.cos(ea))
    p = orb.a_m * (1 - e * e)
    u = nu + orb.arg_perigee_rad
    pos_pf = np.array([r * math.cos(u), r * math.sin(u), 0.0])
    h = math.sqrt(mu * p)
    vel_pf = np.array([-(mu / h) * (math.sin(u) + e * math.sin(orb.arg_perigee_rad)),
                       (mu / h) * (math.cos(u) + e * math.cos(orb.arg_perigee_rad)), 0.0])
    ci, si = math.cos(orb.i_rad), math.sin(orb.i_rad)
    co, so = math.cos(orb.node_lon_rad), math.sin(orb.node_lon_rad)
    rot = np.array([[co, -so * ci, so * si], [so, co * ci, -co * si], [0.0, si, ci]])
    return rot @ pos_pf, rot @ vel_pf


def _glonass_records(orbits: list[_Orbit], t_ref: float, toes: NDArray, rng: np.random.Generator,
                     step_s: float = 10.0) -> list[GlonassEphemeris]:
    """Integrate all GLONASS satellites together from t_ref and sample at the toes."""
    if not orbits:
        return []
    state = np.zeros((len(orbits), 6))
    w = np.array([0.0, 0.0, _OMEGA_GLO])
    for k, orb in enumerate(orbits):
        r, v = _kepler_to_state(orb, _MU_GLO)
        state[k, :3] = r
        state[k, 3:] = v - np.cross(w, r)  # velocity relative to the rotating frame
    no_acc = np.zeros((len(orbits), 3))
    clk0 = rng.uniform(-2e-4, 2e-4, len(orbits))
    gamma = rng.normal(0.0, 2e-12, len(orbits))
    out: list[GlonassEphemeris] = []
    t = t_ref
    for toe in toes.tolist():  # one RK4 sweep over the whole window, all satellites at once
        n_steps = int(math.ceil((toe - t) / step_s - 1e-9))
        h = (toe - t) / n_steps if n_steps > 0 else 0.0
        for _ in range(n_steps):  # the receiver's own propagator, without luni-solar terms
            state = glonass_rk4_step(state, no_acc, h)
        t = toe
        for k, orb in enumerate(orbits):
            slot = int(orb.sat_id[1:])
            out.append(GlonassEphemeris(
                sat_id=orb.sat_id, toe_gps_s=toe, p_ecef_m=tuple(state[k, :3].tolist()),
                v_ecef_mps=tuple(state[k, 3:].tolist()), a_ecef_mps2=(0.0, 0.0, 0.0),
                clk_bias_s=float(clk0[k] + gamma[k] * (toe - t_ref)), clk_rel_freq=float(gamma[k]),
                freq_slot=_GLO_CHANNEL[(slot - 1) % 24], health=0,
            ))
    return out


def nominal_ephemerides(t_start_gps_s: float, t_end_gps_s: float, rng: np.random.Generator,
                        systems: Sequence[str] = SYSTEMS) -> tuple[Ephemeris, ...]:
    """Broadcast records of nominal constellations covering ``[t_start, t_end]`` (GPS s).

    Returns records for every satellite of ``systems`` whose validity (see
    :data:`gnss_io.orbits.MAX_EPHEMERIS_AGE_S`) covers the whole interval, spaced as the
    real systems broadcast them (module docstring).
    """
    bad = set(systems) - set(SYSTEMS)
    if bad:
        raise InputError(f"unknown constellation(s) {sorted(bad)}: choose from {', '.join(SYSTEMS)}")
    t_ref = t_start_gps_s - 1800.0
    orbits = _nominal_orbits(rng, systems)
    recs: list[Ephemeris] = []
    for orb in orbits:
        system = orb.sat_id[0]
        if system == "R":
            continue
        spacing = _RECORD_SPACING_S[system]
        off = _BDT_OFFSET_S if system == "C" else 0.0
        k0 = math.floor((t_start_gps_s - off) / spacing) - 1
        k1 = math.ceil((t_end_gps_s - off) / spacing) + 1
        toes = np.arange(k0, k1 + 1) * spacing + off
        clk = (float(rng.uniform(-3e-4, 3e-4)), float(rng.normal(0.0, 3e-12)), float(rng.normal(0.0, 3e-9)))
        recs += _kepler_records(orb, t_ref, toes, clk)
    glo = [o for o in orbits if o.sat_id[0] == "R"]
    if glo:
        leap = leap_seconds_at(t_start_gps_s)
        # tb at hh:15 and hh:45 UTC: (t − leap) ≡ 900 (mod 1800)
        k0 = math.floor((t_start_gps_s - leap - 900.0) / 1800.0)
        k1 = math.ceil((t_end_gps_s - leap - 900.0) / 1800.0)
        toes = np.arange(k0, k1 + 1) * 1800.0 + 900.0 + leap
        recs += _glonass_records(glo, min(t_ref, float(toes[0])), toes, rng)
    return tuple(recs)


# --------------------------------------------------------------------------- real nav files

@dataclass(frozen=True)
class NavData:
    """Broadcast records from navigation files and the span they cover (GPS seconds)."""

    ephemerides: tuple[Ephemeris, ...]
    iono: KlobucharParams | None
    t_first_toe_gps_s: float
    t_last_toe_gps_s: float
    default_start_gps_s: float
    source_files: tuple[str, ...]


def load_nav(paths: Sequence[Path], systems: Sequence[str] = SYSTEMS) -> NavData:
    """Read RINEX navigation files (see :func:`gnss_io.readers.rinex_nav.read_rinex_nav`).

    Keeps records of ``systems``; the default start time is the median toe of the Keplerian
    records (the middle of a daily file), on a whole minute.
    """
    from gnss_io.readers.rinex_nav import read_rinex_nav

    recs, iono = read_rinex_nav([Path(p) for p in paths])
    recs = tuple(r for r in recs if r.sat_id[:1] in systems)
    if not recs:
        raise InputError(f"{', '.join(map(str, paths))}: no records of {', '.join(systems)}")
    toes = np.array([r.toe_gps_s for r in recs])
    kep = np.array([r.toe_gps_s for r in recs if isinstance(r, KeplerEphemeris)])
    mid = float(np.median(kep if len(kep) else toes))
    return NavData(recs, iono, float(toes.min()), float(toes.max()), math.floor(mid / 60.0) * 60.0,
                   tuple(str(p) for p in paths))


def records_for_window(recs: Sequence[Ephemeris], t_start_gps_s: float, t_end_gps_s: float,
                       margin_s: float = 7200.0) -> tuple[Ephemeris, ...]:
    """Records whose toe lies within ``margin_s`` of ``[t_start, t_end]`` (what a log needs)."""
    return tuple(r for r in recs if t_start_gps_s - margin_s <= r.toe_gps_s <= t_end_gps_s + margin_s)
