"""smartLoc (TU Chemnitz) RXM-RAWX tables: observations, NLOS labels and the reference.

One ``;``-separated row per observation, holding the u-blox RXM-RAWX fields, the reference
position/velocity/heading of the epoch and the NLOS label. Vendor column names are mapped
to ours once, in :data:`_COLUMNS`; the heading (0 = East, counter-clockwise, per the dataset)
becomes an ENU velocity and a body-to-ENU quaternion here.
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pymap3d

from plumbing.errors import InputError
from gnss_io.signals import carrier_frequency_hz
from gnss_io.types import LabelSource, NlosLabels, ObservationTable, TruthSamples, gps_seconds

__all__ = ["SmartLocContents", "read_smartloc"]

logger = logging.getLogger(__name__)

# our name -> prefix of the smartLoc column header (units in the headers: deg, m, m/s, rad, Hz, dBHz)
_COLUMNS = {
    "week": "GPSWeek [weeks]",
    "tow_ref_s": "GPSSecondsOfWeek [s]",
    "lon_deg": "Longitude (GT Lon) [deg]",
    "lat_deg": "Latitude (GT Lat) [deg]",
    "h_m": "Height above ellipsoid (GT Height) [m]",
    "heading_east_ccw_rad": "Heading (0° = East, counterclockwise) - (GT Heading) [rad]",
    "speed_mps": "Velocity (GT Velocity) [m/s]",
    "rcv_tow_s": "Measurement time of week (rcvTow) [s]",
    "rcv_week": "GPS week number (week) [weeks]",
    "leap_s": "GPS leap seconds (leapS) [s]",
    "pr_m": "Pseudorange measurement (prMes) [m]",
    "cp_cyc": "Carrier phase measurement (cpMes) [cycles]",
    "doppler_hz": "Doppler measurement (doMes) [Hz]",
    "gnss": "GNSS identifier (gnssId) []",
    "sv": "Satellite identifier (svId) []",
    "freq_id": "Frequency slot - only Glonass (freqId) []",
    "lock_ms": "Carrier phase locktime counter (locktime) [ms]",
    "cn0_dbhz": "Carrier-to-noise density ratio (cno) [dbHz]",
    "pr_std_m": "Estimated pseudorange measurement standard deviation (prStdev) [m]",
    "cp_std_cyc": "Estimated carrier phase measurement standard deviation (cpStdev) [cycles]",
    "doppler_std_hz": "Estimated Doppler measurement standard deviation (doStdev) [Hz]",
    "trk_stat": "Tracking status (trkStat) []",
    "nlos": "NLOS (0 == no, 1 == yes",
}
_SYSTEM_LETTER = {"GPS": "G", "Glonass": "R", "GLONASS": "R", "SBAS": "S", "Galileo": "E", "BeiDou": "C", "QZSS": "J"}


#: plausible ranges of the columns read (NaN: an empty or ``#`` cell, allowed where noted)
_RANGES = {
    "week": (1024, 4095), "rcv_week": (1024, 4095), "tow_ref_s": (0.0, 604800.0), "rcv_tow_s": (0.0, 604800.0),
    "lat_deg": (-90.0, 90.0), "lon_deg": (-180.0, 360.0), "h_m": (-1000.0, 20000.0), "cn0_dbhz": (0.0, 100.0),
    "heading_east_ccw_rad": (-10.0, 10.0), "speed_mps": (-100.0, 100.0),
}


def _check_values(path: Path, cols: dict[str, np.ndarray]) -> None:
    """InputError for a value outside :data:`_RANGES` or a missing time/position."""
    for name, v in cols.items():
        lo, hi = _RANGES[name]
        if name in ("week", "rcv_week", "tow_ref_s", "rcv_tow_s", "lat_deg", "lon_deg", "h_m") and \
                not np.isfinite(v).all():
            raise InputError(f"{path}: column {_COLUMNS[name]!r} has empty, NaN or infinite values")
        finite = v[np.isfinite(v)]
        if np.isinf(v).any() or (finite.size and (finite.min() < lo or finite.max() > hi)):
            raise InputError(f"{path}: column {_COLUMNS[name]!r} has values outside [{lo:g}, {hi:g}]")


@dataclass(frozen=True)
class SmartLocContents:
    obs: ObservationTable
    truth: TruthSamples
    labels: NlosLabels
    leap_seconds: int


def read_smartloc(path: Path) -> SmartLocContents:
    """Read a smartLoc RXM-RAWX CSV (e.g. ``nlos_labels_rxm_rawx_first60s.csv``).

    Validates the table (InputError naming the file and row): every row has the header's
    fields and a label 0, 1 or ``#`` (the published files end without a newline, so a row cut
    short shows as missing fields or an empty label), times, weeks (1024-4095), positions
    and C/N0 are finite and in range, receiver times do not go backwards.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    with open(path, newline="", errors="replace") as f:
        rows = list(csv.reader(f, delimiter=";"))
    if len(rows) < 2:
        raise InputError(f"{path}: no data rows")
    header = [h.strip() for h in rows[0]]
    idx = {}
    for ours, prefix in _COLUMNS.items():
        hits = [i for i, h in enumerate(header) if h.startswith(prefix)]
        if not hits:
            raise InputError(f"{path}: not a smartLoc RXM-RAWX table (column {prefix!r} missing)")
        idx[ours] = hits[0]
    body = [r for r in rows[1:] if any(c.strip() for c in r)]
    if not body:
        raise InputError(f"{path}: no data rows")
    # every row of the table has the header's fields; a shorter (last) row is a file cut short
    short = [i for i, r in enumerate(body) if len(r) != len(header)]
    if short:
        raise InputError(f"{path}: {len(short)} rows without the header's {len(header)} fields (first: data row "
                         f"{short[0] + 1}; file cut short?)")
    bad_label = [i for i, r in enumerate(body) if r[idx["nlos"]].strip() not in ("0", "1", "#")]
    if bad_label:
        raise InputError(f"{path}: NLOS label not 0, 1 or # in {len(bad_label)} rows (first: data row "
                         f"{bad_label[0] + 1}; file cut short?)")

    def num(name: str) -> np.ndarray:
        try:
            return np.array([float(r[idx[name]]) if r[idx[name]].strip() not in ("", "#") else np.nan
                             for r in body], dtype=np.float64)
        except ValueError:
            raise InputError(f"{path}: non-numeric value in column {_COLUMNS[name]!r}") from None

    gnss = [r[idx["gnss"]].strip() for r in body]
    unknown = sorted(set(gnss) - set(_SYSTEM_LETTER))
    if unknown:
        raise InputError(f"{path}: unknown gnssId values {unknown}")
    sv = num("sv").astype(int)
    letters = np.array([_SYSTEM_LETTER[g] for g in gnss])
    prn = np.where(letters == "S", sv - 100, sv)
    sat_id = np.char.add(letters, np.char.zfill(prn.astype(str), 2)).astype("<U3")

    _check_values(path, {name: num(name) for name in ("week", "tow_ref_s", "rcv_week", "rcv_tow_s", "lat_deg",
                                                      "lon_deg", "h_m", "cn0_dbhz", "heading_east_ccw_rad",
                                                      "speed_mps")})
    t_obs = np.asarray(gps_seconds(num("rcv_week"), num("rcv_tow_s")))
    if np.any(np.diff(t_obs) < 0):
        i = int(np.flatnonzero(np.diff(t_obs) < 0)[0])
        raise InputError(f"{path}: receiver times (rcvTow) go backwards at data row {i + 2}")
    # rcvTow carries the receiver's sub-microsecond offset from the nominal epoch; epochs are
    # grouped on it exactly, as the receiver reported them.
    order = np.lexsort((sat_id, t_obs))
    t_sorted = t_obs[order]
    cuts = np.flatnonzero(np.diff(t_sorted) != 0) + 1
    epoch_t = t_sorted[np.concatenate([[0], cuts])]
    start = np.concatenate([[0], cuts, [len(order)]]).astype(np.int64)

    trk = num("trk_stat").astype(int)
    pr_valid = (trk & 1) == 1
    cp = np.where((trk & 2) == 2, num("cp_cyc"), np.nan)
    freq_id = num("freq_id")
    slot = np.where(letters == "R", freq_id - 7, 0)
    signal = np.full(len(body), "1C", dtype="<U3")
    freq = carrier_frequency_hz(sat_id, signal, slot)
    lli = np.where((trk & 4) == 4, 0, 2).astype(np.int32)  # half-cycle unresolved -> RINEX bit 1

    obs = ObservationTable(
        epoch_t_gps_s=epoch_t, epoch_start=start, sat_id=sat_id[order], signal=signal[order],
        freq_hz=freq[order], pr_m=np.where(pr_valid, num("pr_m"), np.nan)[order], cp_cyc=cp[order],
        doppler_hz=num("doppler_hz")[order], cn0_dbhz=num("cn0_dbhz")[order], pr_std_m=num("pr_std_m")[order],
        cp_std_cyc=num("cp_std_cyc")[order], doppler_std_hz=num("doppler_std_hz")[order],
        lock_s=(num("lock_ms") / 1000.0)[order], lli=lli[order],
    )
    if not pr_valid.all():
        obs = obs.select(np.isfinite(obs.pr_m))

    nlos_raw = [r[idx["nlos"]].strip() for r in body]
    nlos = np.array([1 if v == "1" else 0 if v == "0" else -1 for v in nlos_raw], dtype=np.int8)
    labels = NlosLabels(t_obs[order], sat_id[order], np.full(len(body), "", dtype="<U3"), nlos[order],
                        np.full(len(body), np.nan), LabelSource.RECEIVER_TRACKING)

    # One reference sample per epoch (the rows of an epoch repeat it).
    t_ref = np.asarray(gps_seconds(num("week"), num("tow_ref_s")))
    _, first = np.unique(t_ref, return_index=True)
    lat, lon, h = num("lat_deg")[first], num("lon_deg")[first], num("h_m")[first]
    x, y, z = pymap3d.geodetic2ecef(lat, lon, h)
    heading = num("heading_east_ccw_rad")[first]
    speed = num("speed_mps")[first]
    vx, vy, vz = pymap3d.enu2uvw(speed * np.cos(heading), speed * np.sin(heading), np.zeros_like(speed), lat, lon)
    q = np.column_stack([np.cos(heading / 2), np.zeros_like(heading), np.zeros_like(heading), np.sin(heading / 2)])
    truth = TruthSamples(t_ref[first], np.column_stack([x, y, z]), np.column_stack([vx, vy, vz]), q)
    leap = num("leap_s")
    logger.info("%s: %d epochs, %d observations, %d NLOS labels", path.name, obs.n_epochs, obs.n_obs,
                int((nlos == 1).sum()))
    return SmartLocContents(obs, truth, labels, int(np.nanmax(leap)) if np.isfinite(leap).any() else -1)
