"""RINEX 2.11 / 3.x observation files -> :class:`~gnss_io.types.ObservationTable` (via georinex).

Observation codes are renamed once, here: RINEX 2 ``C1``/``P1``/``C2``/``P2``/``C5``/``C7``
become the RINEX 3 signals ``1C``/``1P``/``2C``/``2P``/``5X``/``7X``; RINEX 3 codes
(``C1C``, ``L2W``, ``D7I`` ...) keep their band and attribute. One row per
(epoch, satellite, signal) that has a pseudorange.
"""

from __future__ import annotations

import logging
import re
import warnings
from pathlib import Path

import numpy as np

from gnss_io.errors import InputError
from gnss_io.signals import carrier_frequency_hz
from gnss_io.types import GPS_UNIX_OFFSET_S, ObservationTable

__all__ = ["read_rinex_obs", "RINEX2_SIGNALS"]

# Epoch lines: RINEX 2 (1X,I2.2,4(1X,I2),F11.7,2X,I1) and RINEX 3 ("> " I4, 4(1X,I2.2), F11.7, 2X, I1)
_EPOCH_V2 = re.compile(rb"^ (\d\d) ([ \d]\d) ([ \d]\d) ([ \d]\d) ([ \d]\d) ?([ \d]\d\.\d{7})  [01]", re.M)
_EPOCH_V3 = re.compile(rb"^> (\d{4}) (\d\d) (\d\d) (\d\d) (\d\d) ?([ \d]\d\.\d{7})  [01]", re.M)

logger = logging.getLogger(__name__)

#: RINEX 2 pseudorange code -> RINEX 3 signal (band + attribute)
RINEX2_SIGNALS = {"C1": "1C", "P1": "1P", "C2": "2C", "P2": "2P", "C5": "5X", "C6": "6X", "C7": "7X", "C8": "8X"}
_RINEX2_COMPANIONS = {"1C": ("L1", "D1", "S1"), "1P": ("L1", "D1", "S1"), "2C": ("L2", "D2", "S2"),
                      "2P": ("L2", "D2", "S2"), "5X": ("L5", "D5", "S5"), "6X": ("L6", "D6", "S6"),
                      "7X": ("L7", "D7", "S7"), "8X": ("L8", "D8", "S8")}


def read_rinex_obs(path: Path, *, glonass_slots: dict[str, int] | None = None) -> ObservationTable:
    """Read a RINEX observation file.

    Parameters
    ----------
    path : RINEX 2.11 or 3.x observation file (plain text; georinex also reads Hatanaka/gz).
    glonass_slots : GLONASS FDMA channel per satellite id (``{"R01": 1, ...}``), e.g. from the
        navigation records; GLONASS carrier frequencies stay NaN for satellites without one.

    Returns
    -------
    ObservationTable with times in GPS seconds. RINEX files in another time system
    (``GLO``/``UTC``) are rejected rather than silently shifted.
    """
    import georinex

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = georinex.load(path, useindicators=True)
    except Exception as err:  # georinex raises bare ValueError/IndexError/KeyError on bad text
        raise InputError(f"{path}: not a readable RINEX observation file ({type(err).__name__}: {err})") from None
    if ds is None or ds.attrs.get("rinextype") != "obs":
        raise InputError(f"{path}: not a RINEX observation file")
    if ds.sizes.get("time", 0) == 0 or ds.sizes.get("sv", 0) == 0:
        raise InputError(f"{path}: RINEX file holds no observation epochs")
    time_system = str(ds.attrs.get("time_system", "GPS")).strip() or "GPS"
    if time_system not in ("GPS", "GAL", "BDT", "QZS"):
        raise InputError(f"{path}: time system {time_system!r} is not supported (GPS time expected)")

    # datetime64 of GPS calendar time -> GPS seconds (no leap seconds: it is already GPST)
    t_unix_ns = ds["time"].values.astype("datetime64[ns]").astype(np.int64)
    epoch_t = _exact_epoch_times(path, (t_unix_ns - int(GPS_UNIX_OFFSET_S) * 1_000_000_000) / 1e9)
    if time_system == "BDT":
        epoch_t = epoch_t + 14.0
    sv = ds["sv"].values.astype("<U3")
    is_v2 = float(ds.attrs.get("version", 3.0)) < 3.0

    per_signal = []  # (signal, pr, cp, dop, cn0, lli) arrays of shape (T, S)
    names = set(ds.data_vars)
    for code in sorted(names):
        if is_v2:
            if code not in RINEX2_SIGNALS:
                continue
            signal = RINEX2_SIGNALS[code]
            lcode, dcode, scode = _RINEX2_COMPANIONS[signal]
        else:
            m = re.fullmatch(r"C(\d[A-Z])", code)
            if m is None:
                continue
            signal = m.group(1)
            lcode, dcode, scode = f"L{signal}", f"D{signal}", f"S{signal}"
        pr = ds[code].values
        shape = pr.shape
        def get(name: str) -> np.ndarray:
            return ds[name].values if name in names else np.full(shape, np.nan)
        lli = get(f"{lcode}lli")
        per_signal.append((signal, pr, get(lcode), get(dcode), get(scode), np.nan_to_num(lli, nan=0.0)))
    if not per_signal:
        raise InputError(f"{path}: no pseudorange observation types found")

    # Flatten to rows ordered by (epoch, satellite, signal): stack signals on a last axis.
    n_t, n_s = len(epoch_t), len(sv)
    n_g = len(per_signal)
    pr = np.stack([p[1] for p in per_signal], axis=-1)
    cp = np.stack([p[2] for p in per_signal], axis=-1)
    dop = np.stack([p[3] for p in per_signal], axis=-1)
    cn0 = np.stack([p[4] for p in per_signal], axis=-1)
    lli = np.stack([p[5] for p in per_signal], axis=-1)
    sig = np.broadcast_to(np.array([p[0] for p in per_signal], dtype="<U3"), (n_t, n_s, n_g))
    sat = np.broadcast_to(sv[None, :, None], (n_t, n_s, n_g))
    valid = np.isfinite(pr) & (pr > 0)
    counts = valid.reshape(n_t, -1).sum(axis=1)
    keep_epoch = counts > 0
    if not keep_epoch.any():
        raise InputError(f"{path}: no valid pseudoranges")
    start = np.concatenate([[0], np.cumsum(counts[keep_epoch])]).astype(np.int64)
    sat_flat = sat[valid]
    sig_flat = sig[valid]
    slots = None
    if glonass_slots:
        slots = np.array([glonass_slots.get(s, np.nan) if s.startswith("R") else 0 for s in sat_flat], dtype=float)
    freq = carrier_frequency_hz(sat_flat, sig_flat, slots)
    n = int(valid.sum())
    nan = np.full(n, np.nan)
    table = ObservationTable(
        epoch_t_gps_s=epoch_t[keep_epoch].astype(np.float64),
        epoch_start=start,
        sat_id=sat_flat.astype("<U3"),
        signal=sig_flat.astype("<U3"),
        freq_hz=freq,
        pr_m=pr[valid].astype(np.float64),
        cp_cyc=cp[valid].astype(np.float64),
        doppler_hz=dop[valid].astype(np.float64),
        cn0_dbhz=cn0[valid].astype(np.float64),
        pr_std_m=nan.copy(),
        cp_std_cyc=nan.copy(),
        doppler_std_hz=nan.copy(),
        lock_s=nan.copy(),
        lli=lli[valid].astype(np.int32),
    )
    logger.info("%s: %d epochs, %d observations", path.name, table.n_epochs, table.n_obs)
    return table


def _exact_epoch_times(path: Path, t_georinex_gps_s: np.ndarray) -> np.ndarray:
    """Replace georinex's epoch times (it truncates them to whole milliseconds) with the
    epoch lines' own seconds (0.1 µs resolution), matched within that millisecond.

    A 5 Hz receiver reports epochs such as 42.3999998 s: truncated to 42.399 s the satellites
    would be placed 1 ms early (up to ~1.6 m of position error at 800 m/s range rate).
    """
    try:
        text = path.read_bytes()
    except OSError:
        return t_georinex_gps_s
    rows = _EPOCH_V3.findall(text) or _EPOCH_V2.findall(text)
    if not rows:
        return t_georinex_gps_s
    a = np.array([[float(v) for v in r] for r in rows], dtype=np.float64)
    year = a[:, 0].astype(int)
    year = np.where(year < 80, year + 2000, np.where(year < 100, year + 1900, year))
    days = (np.array([f"{y:04d}-{int(m):02d}-{int(d):02d}" for y, m, d in zip(year, a[:, 1], a[:, 2])],
                     dtype="datetime64[D]") - np.datetime64("1980-01-06", "D")).astype(np.int64)
    t_exact = np.unique(days * 86400.0 + a[:, 3] * 3600.0 + a[:, 4] * 60.0 + a[:, 5])
    idx = np.clip(np.searchsorted(t_exact, t_georinex_gps_s - 1e-6), 0, len(t_exact) - 1)
    d = t_exact[idx] - t_georinex_gps_s
    match = (d > -1e-6) & (d < 1e-3 + 1e-6)
    return np.where(match, t_exact[idx], t_georinex_gps_s)
