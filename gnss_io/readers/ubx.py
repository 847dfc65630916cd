"""u-blox UBX binary logs -> observations, broadcast ephemerides, ionosphere and receiver fixes.

Messages used (u-blox F9/X20 interface description):

* ``UBX-RXM-RAWX`` → one :class:`~gnss_io.types.Epoch` per message (GPS receive time =
  week + rcvTow). Signals are renamed once, here, from (gnssId, sigId) to RINEX 3 codes.
* ``UBX-RXM-SFRBX`` → broadcast navigation words, decoded in :mod:`gnss_io.readers.navbits`.
* ``UBX-NAV-PVT`` → the receiver's own fixes as :class:`~gnss_io.types.TruthSamples` (for checks).

Framing and checksums are pyubx2's (``UBXReader``); NAV-PVT is parsed by pyubx2. RAWX and
SFRBX have fixed little-endian layouts and are decoded with numpy/struct straight from the
checksummed frames: one vectorised pass instead of ~70 named Python attributes per RAWX
message (the 1.5 MB walk_0827 log reads in ~0.2 s; pyubx2's full parse alone takes ~2.4 s).
tests/test_ubx.py checks the two decodings agree field by field.

Conventions converted here:

* Doppler: u-blox ``doMes`` is positive for approaching satellites, as RINEX and
  :class:`~gnss_io.types.Epoch` (checked on data: −λ·D equals the pseudorange rate).
* ``cp_cyc`` is NaN where trkStat says the carrier phase is not valid; rows whose
  pseudorange is not valid are dropped.
* ``lli`` (RINEX bits): bit 0 (1) = lock lost since the previous epoch that had this
  signal — locktime is 0, shorter than the previous locktime, shorter than the gap since the
  previous observation, or the "half cycle subtracted" flag changed (the phase jumps by
  ½ cycle); bit 1 (2) = half-cycle ambiguity unresolved (trkStat halfCyc not valid).
* Standard deviations: ``pr_std_m`` = 0.01·2^prStdev, ``cp_std_cyc`` = 0.004·cpStdev,
  ``doppler_std_hz`` = 0.002·2^doStdev; ``lock_s`` = locktime/1000 (u-blox caps it at 64.5 s).
* Satellite ids: SBAS PRN 120+ → ``S20`` (PRN − 100, as RINEX); QZSS → ``J01``…; GLONASS
  slot unknown (svId 255) rows are dropped.
* RAWX version 0 (u-blox M8) has no signal ids: every row is the L1 signal, and Galileo E1
  (tracked B+C) is ``1X``.
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pymap3d
from numpy.typing import NDArray
from pyubx2 import ERR_LOG, UBX_PROTOCOL, UBXReader, isvalid_checksum
from pyubx2.exceptions import UBXStreamError
from tqdm import tqdm

from plumbing.errors import InputError
from gnss_io.readers.navbits import NavFrame, decode_nav_frames
from gnss_io.signals import carrier_frequency_hz
from gnss_io.types import (
    SECONDS_PER_WEEK,
    Ephemeris,
    KlobucharParams,
    ObservationTable,
    TruthSamples,
)

__all__ = ["UbxContents", "read_ubx", "contents_from_records", "UBX_SIGNALS", "RAWX_HEAD_DTYPE", "RAWX_MEAS_DTYPE",
           "decode_rawx_payloads"]

logger = logging.getLogger(__name__)

_CLS_ID_RAWX = (0x02, 0x15)
_CLS_ID_SFRBX = (0x02, 0x13)
_CLS_ID_NAVPVT = (0x01, 0x07)

#: u-blox gnssId -> RINEX system letter ('' = not supported)
_GNSS_LETTER = np.array(["G", "S", "E", "C", "", "J", "R", "I"], dtype="<U1")

#: (gnssId, sigId) -> RINEX 3 signal code (band digit + attribute), u-blox F9/X20 interface
#: description, "Signal identifiers".
UBX_SIGNALS: dict[tuple[int, int], str] = {
    (0, 0): "1C", (0, 3): "2L", (0, 4): "2S", (0, 6): "5I", (0, 7): "5Q",  # GPS L1C/A L2CL L2CM L5I L5Q
    (1, 0): "1C",  # SBAS L1C/A
    (2, 0): "1C", (2, 1): "1B", (2, 3): "5I", (2, 4): "5Q", (2, 5): "7I", (2, 6): "7Q",  # Galileo E1 E5a E5b
    (2, 8): "6B", (2, 9): "6C", (2, 10): "6A",  # Galileo E6
    (3, 0): "2I", (3, 1): "2I", (3, 2): "7I", (3, 3): "7I", (3, 4): "6I", (3, 10): "6I",  # BeiDou B1I B2I B3I (D1/D2)
    (3, 5): "1P", (3, 6): "1D", (3, 7): "5P", (3, 8): "5D",  # BeiDou B1C pilot/data, B2a pilot/data
    (5, 0): "1C", (5, 1): "1Z", (5, 4): "2S", (5, 5): "2L", (5, 8): "5I", (5, 9): "5Q",  # QZSS
    (6, 0): "1C", (6, 2): "2C",  # GLONASS L1OF L2OF
    (7, 0): "5A",  # NavIC L5 A
}
_SIG_TABLE = np.full(8 * 16, "", dtype="<U2")
for (_g, _s), _code in UBX_SIGNALS.items():
    _SIG_TABLE[_g * 16 + _s] = _code

#: One RXM-RAWX measurement block (32 bytes, little-endian).
RAWX_MEAS_DTYPE = np.dtype([
    ("prMes", "<f8"), ("cpMes", "<f8"), ("doMes", "<f4"),
    ("gnssId", "u1"), ("svId", "u1"), ("sigId", "u1"), ("freqId", "u1"),
    ("locktime", "<u2"), ("cno", "u1"), ("prStdev", "u1"), ("cpStdev", "u1"), ("doStdev", "u1"),
    ("trkStat", "u1"), ("reserved3", "u1"),
])
_RAWX_HEAD = struct.Struct("<dHbBBB2x")  # rcvTow, week, leapS, numMeas, recStat, version
#: The RXM-RAWX header fields of one epoch, as :func:`decode_rawx_payloads` returns them.
RAWX_HEAD_DTYPE = np.dtype([("rcvTow", "<f8"), ("week", "<u2"), ("leapS", "i1"), ("numMeas", "u1"),
                            ("recStat", "u1"), ("version", "u1")])

_TRK_PR_VALID, _TRK_CP_VALID, _TRK_HALF_VALID, _TRK_HALF_SUB = 1, 2, 4, 8
_REC_LEAP_VALID = 1
LLI_SLIP, LLI_HALF_CYCLE = 1, 2


@dataclass(frozen=True)
class UbxContents:
    """Everything read from one UBX log.

    ``leap_seconds`` is GPS − UTC from RAWX (where its recStat marks it valid), else from GPS
    subframe 4 page 18, else −1. ``receiver_fix`` holds the NAV-PVT 3-D fixes (ECEF position
    and velocity) or None when the log has none.
    """

    obs: ObservationTable
    ephemerides: tuple[Ephemeris, ...]
    iono: KlobucharParams | None
    leap_seconds: int
    receiver_fix: TruthSamples | None
    receiver: str = "u-blox"


# --------------------------------------------------------------------------- framing

@dataclass
class _Frames:
    rawx: list[bytes]
    sfrbx: list[tuple[int, bytes]]  # (number of RAWX seen before it, payload)
    navpvt: list[tuple[int, bytes]]  # (number of RAWX seen before it, full frame)
    n_ubx: int
    n_bad: int
    truncated: bool


def _read_frames(path: Path, progress: bool) -> _Frames:
    errors: list[Exception] = []
    frames = _Frames([], [], [], 0, 0, False)
    size = path.stat().st_size
    # the bar only on a terminal (disable=None), and erased when done: a failing run's stderr
    # stays one error line
    with open(path, "rb") as stream, tqdm(total=size, unit="B", unit_scale=True, disable=None if progress else True,
                                          leave=False, desc=path.name) as bar:
        last_pos = 0
        while True:
            reader = UBXReader(stream, protfilter=UBX_PROTOCOL, parsing=0, quitonerror=ERR_LOG,
                               errorhandler=errors.append)
            try:
                for raw, _ in reader:
                    if raw is None:
                        break
                    frames.n_ubx += 1
                    if frames.n_ubx % 256 == 0:
                        pos = stream.tell()
                        bar.update(pos - last_pos)
                        last_pos = pos
                    _sort_frame(raw, frames)
                break
            except (UnicodeDecodeError, ValueError) as err:
                # pyubx2 lets some decode errors of garbage that looks like NMEA escape its own
                # error handling; count it as damage and resynchronise from where it stopped.
                errors.append(err)
        bar.update(size - last_pos)
    for err in errors:
        # pyubx2 reports a frame cut by the end of the file as a stream error
        if isinstance(err, UBXStreamError) and "terminated unexpectedly" in str(err):
            frames.truncated = True
        else:
            frames.n_bad += 1
    return frames


def _sort_frame(raw: bytes, frames: _Frames) -> None:
    """File one framed message: keep RAWX/SFRBX/NAV-PVT with a valid checksum."""
    cls_id = (raw[2], raw[3])
    if cls_id not in (_CLS_ID_RAWX, _CLS_ID_SFRBX, _CLS_ID_NAVPVT):
        return
    if not isvalid_checksum(raw):
        frames.n_bad += 1
    elif cls_id == _CLS_ID_RAWX:
        frames.rawx.append(raw[6:-2])
    elif cls_id == _CLS_ID_SFRBX:
        frames.sfrbx.append((len(frames.rawx), raw[6:-2]))
    else:
        frames.navpvt.append((len(frames.rawx), raw))


# --------------------------------------------------------------------------- RXM-RAWX

def decode_rawx_payloads(payloads: list[bytes]) -> tuple[NDArray, NDArray]:
    """RXM-RAWX payloads → (per-epoch header records (E,), measurement records (N,)).

    The header record has fields ``rcvTow week leapS numMeas recStat version``; the
    measurement records have :data:`RAWX_MEAS_DTYPE` plus ``epoch`` (index into the headers).
    Payloads whose length does not match their numMeas are skipped.
    """
    heads, blocks = [], []
    for p in payloads:
        if len(p) < 16:
            continue
        tow, week, leap, n, rec, ver = _RAWX_HEAD.unpack_from(p)
        if len(p) != 16 + 32 * n:
            continue
        heads.append((tow, week, leap, n, rec, ver))
        blocks.append(p[16:])
    head = np.array(heads, dtype=RAWX_HEAD_DTYPE)
    meas = np.frombuffer(b"".join(blocks), dtype=RAWX_MEAS_DTYPE)
    epoch = np.repeat(np.arange(head.shape[0], dtype=np.int64), head["numMeas"].astype(np.int64))
    out = np.empty(meas.shape, dtype=RAWX_MEAS_DTYPE.descr + [("epoch", "<i8")])
    for name in RAWX_MEAS_DTYPE.names:
        out[name] = meas[name]
    out["epoch"] = epoch
    return head, out


def _observation_table(head: NDArray, meas: NDArray, path: Path) -> ObservationTable:
    """Vectorised RAWX records → :class:`ObservationTable` (rows sorted by epoch, satellite, signal)."""
    epoch_t = head["week"].astype(np.float64) * SECONDS_PER_WEEK + head["rcvTow"]

    g = meas["gnssId"].astype(np.int64)
    sig = meas["sigId"].astype(np.int64)
    sv = meas["svId"].astype(np.int64)
    trk = meas["trkStat"]
    known = (g < 8) & (sig < 16)
    code = np.where(known, _SIG_TABLE[np.clip(g, 0, 7) * 16 + np.clip(sig, 0, 15)], "")
    version0 = head["version"][meas["epoch"]] == 0
    code = np.where(version0 & (g == 2), "1X", code)
    letter = _GNSS_LETTER[np.clip(g, 0, 7)]
    prn = np.where(g == 1, sv - 100, np.where((g == 5) & (sv > 192), sv - 192, sv))
    sat_ok = (prn >= 1) & (prn <= 99) & ~((g == 6) & (sv == 255))
    usable = known & (code != "") & (letter != "") & sat_ok
    n_unknown = int((~usable).sum())
    if n_unknown:
        logger.warning("%s: %d RAWX measurements of unknown signal or satellite dropped", path.name, n_unknown)
    keep = usable & ((trk & _TRK_PR_VALID) != 0)
    m = meas[keep]
    sat_id = np.char.add(letter[keep], np.char.zfill(prn[keep].astype("<U2"), 2)).astype("<U3")
    signal = code[keep].astype("<U3")
    epoch = m["epoch"]
    order = np.lexsort((signal, sat_id, epoch))
    m, sat_id, signal, epoch = m[order], sat_id[order], signal[order], epoch[order]

    trk = m["trkStat"]
    cp_valid = (trk & _TRK_CP_VALID) != 0
    lock_s = m["locktime"].astype(np.float64) * 1e-3
    t_obs = epoch_t[epoch]
    lli = _loss_of_lock(sat_id, signal, t_obs, lock_s, (trk & _TRK_HALF_SUB) != 0)
    lli |= np.where((trk & _TRK_HALF_VALID) == 0, LLI_HALF_CYCLE, 0).astype(np.int32)

    counts = np.bincount(epoch, minlength=head.shape[0])
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return ObservationTable(
        epoch_t_gps_s=epoch_t,
        epoch_start=start,
        sat_id=sat_id,
        signal=signal,
        freq_hz=carrier_frequency_hz(sat_id, signal, m["freqId"].astype(np.int64) - 7),
        pr_m=m["prMes"].astype(np.float64),
        cp_cyc=np.where(cp_valid, m["cpMes"], np.nan),
        doppler_hz=m["doMes"].astype(np.float64),
        cn0_dbhz=m["cno"].astype(np.float64),
        pr_std_m=0.01 * 2.0 ** (m["prStdev"] & 0x0F),
        cp_std_cyc=0.004 * (m["cpStdev"] & 0x0F).astype(np.float64),
        doppler_std_hz=0.002 * 2.0 ** (m["doStdev"] & 0x0F),
        lock_s=lock_s,
        lli=lli,
    )


def _loss_of_lock(sat_id: NDArray, signal: NDArray, t_s: NDArray, lock_s: NDArray,
                  half_sub: NDArray) -> NDArray[np.int32]:
    """RINEX LLI bit 0 per row (see the module docstring), vectorised over all rows.

    Rows are grouped per (satellite, signal) in time order; each is compared with the
    previous observation of the same signal.
    """
    key = np.unique(np.char.add(sat_id, signal), return_inverse=True)[1]
    order = np.lexsort((t_s, key))
    k, t, lock, half = key[order], t_s[order], lock_s[order], half_sub[order]
    same = np.zeros(k.shape, dtype=bool)
    same[1:] = k[1:] == k[:-1]
    dt = np.zeros_like(t)
    dt[1:] = t[1:] - t[:-1]
    prev_lock = np.zeros_like(lock)
    prev_lock[1:] = lock[:-1]
    prev_half = np.zeros_like(half)
    prev_half[1:] = half[:-1]
    # 10 ms: locktime has 1 ms resolution and epochs jitter by ~1 ms around their nominal spacing
    slip = (lock == 0.0) | (same & ((lock < prev_lock) | (lock < dt - 0.01) | (half != prev_half)))
    out = np.empty(k.shape, dtype=np.int32)
    out[order] = np.where(slip, LLI_SLIP, 0)
    return out


# --------------------------------------------------------------------------- RXM-SFRBX, NAV-PVT

def _ref_times(epoch_t: NDArray, n_rawx_before: NDArray) -> NDArray:
    """Receive time for messages that followed ``n_rawx_before`` RAWX (the first RAWX if none)."""
    idx = np.clip(np.asarray(n_rawx_before, dtype=np.int64) - 1, 0, len(epoch_t) - 1)
    return epoch_t[idx]


def _nav_frames(sfrbx: list[tuple[int, bytes]], t_ref: NDArray) -> list[NavFrame]:
    out = []
    for (_, p), t in zip(sfrbx, t_ref):
        if len(p) < 8:
            continue
        gnss, sv, sig, _freq, n_words = p[0], p[1], p[2], p[3], p[4]
        if len(p) < 8 + 4 * n_words:
            continue
        out.append(NavFrame(gnss, sv, sig, struct.unpack_from(f"<{n_words}I", p, 8), float(t)))
    return out


def _receiver_fix(navpvt: list[tuple[int, bytes]], t_ref: NDArray) -> TruthSamples | None:
    rows = []
    for (_, raw), t in zip(navpvt, t_ref):
        try:
            msg = UBXReader.parse(raw)
        except Exception as err:  # pyubx2 raises several types for malformed payloads
            logger.debug("NAV-PVT skipped: %s", err)
            continue
        if not msg.gnssFixOk or msg.fixType not in (3, 4) or getattr(msg, "invalidLlh", 0):
            continue
        tow_s = msg.iTOW * 1e-3
        t_gps = t + ((tow_s - t % SECONDS_PER_WEEK + SECONDS_PER_WEEK / 2) % SECONDS_PER_WEEK - SECONDS_PER_WEEK / 2)
        rows.append((t_gps, msg.lat, msg.lon, msg.height * 1e-3, msg.velN * 1e-3, msg.velE * 1e-3, msg.velD * 1e-3))
    if not rows:
        return None
    a = np.array(rows, dtype=np.float64)
    x, y, z = pymap3d.geodetic2ecef(a[:, 1], a[:, 2], a[:, 3])
    vx, vy, vz = pymap3d.enu2ecefv(a[:, 5], a[:, 4], -a[:, 6], a[:, 1], a[:, 2])
    n = a.shape[0]
    return TruthSamples(a[:, 0], np.column_stack([x, y, z]), np.column_stack([vx, vy, vz]), np.full((n, 4), np.nan))


# --------------------------------------------------------------------------- public API

#: GPS weeks a recording can carry (1999-08-22 .. 2058); RAWX weeks outside are damage
_WEEK_BOUNDS = (1024, 4096)


def read_ubx(path: Path, *, progress: bool = False, accept_truncated: bool = False) -> UbxContents:
    """Read a u-blox UBX log (RXM-RAWX, RXM-SFRBX, NAV-PVT; other messages are skipped).

    Parameters
    ----------
    path : UBX binary file.
    progress : show a tqdm progress bar over the file's bytes (on a terminal only).
    accept_truncated : use the complete messages of a file that ends inside a UBX frame (a
        log cut short: everything before the cut is intact, checksummed data) with a warning
        saying how much was read; without it such a file is an InputError.

    Returns
    -------
    UbxContents with one epoch per RAWX message (times in GPS seconds), the GPS LNAV,
    Galileo I/NAV and BeiDou D1 ephemerides found in SFRBX, the GPS Klobuchar parameters
    (None if subframe 4 page 18 was not received) and the NAV-PVT fixes.

    Raises
    ------
    InputError : the file is missing, holds no valid UBX frame, or no RXM-RAWX; it ends
        inside a frame (unless ``accept_truncated``); RAWX epochs go backwards in time or
        carry a week outside 1024-4095 or a time of week outside [0, 604800).
    Damaged frames (bad checksum) are skipped with a warning (the checksum makes them
    detectable, and the frames around them are intact).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    frames = _read_frames(path, progress)
    if frames.n_ubx == 0:
        raise InputError(f"{path}: not a u-blox UBX file (no UBX frame found)")
    head, meas = decode_rawx_payloads(frames.rawx)
    if frames.truncated:
        size = path.stat().st_size
        if not accept_truncated:
            raise InputError(f"{path}: file ends inside a UBX frame (log cut short after {size} bytes; "
                             f"{head.shape[0]} complete RXM-RAWX epochs before the cut); "
                             f"pass --accept-truncated to use them")
        logger.warning("%s: file ends inside a UBX frame (cut short after %d bytes): using the %d complete "
                       "RXM-RAWX epochs before it", path.name, size, head.shape[0])
    if frames.n_bad:
        logger.warning("%s: %d damaged UBX frames skipped (bad checksum or length)", path.name, frames.n_bad)
    return contents_from_records(head, meas, frames.sfrbx, frames.navpvt, path=path)


def contents_from_records(head: NDArray, meas: NDArray, sfrbx: list[tuple[int, bytes]],
                          navpvt: list[tuple[int, bytes]], *, path: Path) -> UbxContents:
    """Decoded RXM-RAWX records and SFRBX/NAV-PVT payloads -> :class:`UbxContents` (validated).

    ``head``/``meas`` as :func:`decode_rawx_payloads` returns them; ``sfrbx`` holds (number of
    RAWX messages before it, SFRBX payload), ``navpvt`` (number of RAWX before it, full frame).
    :func:`read_ubx` and the ROS bag importer (:mod:`gnss_io.readers.rosbag`, whose ``RxmRAWX`` /
    ``RxmSFRBX`` messages carry the same fields) share this path; ``path`` names the source in
    errors. Raises InputError as :func:`read_ubx` describes for the RAWX epochs.
    """
    if head.shape[0] == 0:
        raise InputError(f"{path}: no valid UBX-RXM-RAWX raw measurement messages")
    bad_time = (head["week"] < _WEEK_BOUNDS[0]) | (head["week"] >= _WEEK_BOUNDS[1]) | \
        ~np.isfinite(head["rcvTow"]) | (head["rcvTow"] < 0) | (head["rcvTow"] >= SECONDS_PER_WEEK)
    if bad_time.any():
        i = int(np.flatnonzero(bad_time)[0])
        raise InputError(f"{path}: RXM-RAWX epoch {i + 1} has week {int(head['week'][i])}, time of week "
                         f"{float(head['rcvTow'][i]):g} s: outside weeks {_WEEK_BOUNDS[0]}-{_WEEK_BOUNDS[1] - 1} "
                         f"or [0, 604800) s")

    obs = _observation_table(head, meas, path)
    if obs.n_obs == 0:
        raise InputError(f"{path}: the RXM-RAWX messages hold no valid pseudorange")
    epoch_t = obs.epoch_t_gps_s
    if np.any(np.diff(epoch_t) <= 0):
        i = int(np.flatnonzero(np.diff(epoch_t) <= 0)[0])
        raise InputError(f"{path}: RXM-RAWX epochs do not increase in time (epoch {i + 2}: "
                         f"{np.diff(epoch_t)[i]:+.3f} s)")

    sf_ref = _ref_times(epoch_t, np.array([n for n, _ in sfrbx], dtype=np.int64))
    nav = decode_nav_frames(_nav_frames(sfrbx, sf_ref))
    pvt_ref = _ref_times(epoch_t, np.array([n for n, _ in navpvt], dtype=np.int64))
    fix = _receiver_fix(navpvt, pvt_ref)

    leap_valid = (head["recStat"] & _REC_LEAP_VALID) != 0
    if leap_valid.any():
        leap = int(head["leapS"][leap_valid][-1])
    elif nav.leap_seconds is not None:
        leap = int(nav.leap_seconds)
    else:
        leap = -1

    logger.info("%s: %d epochs, %d observations; ephemerides %s (%d nav frames used, %d rejected, %d not decoded)",
                path.name, obs.n_epochs, obs.n_obs, nav.counts, nav.n_frames_used, nav.n_frames_rejected,
                nav.n_frames_skipped)
    return UbxContents(obs=obs, ephemerides=nav.ephemerides, iono=nav.iono, leap_seconds=leap,
                       receiver_fix=fix, receiver="u-blox")
