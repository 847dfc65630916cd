"""Android GnssLogger text logs: ``Raw`` rows -> :class:`~gnss_io.types.ObservationTable`.

GnssLogger writes one ``Raw,...`` row per tracked signal and measurement epoch; the comment
line ``# Raw,utcTimeMillis,TimeNanos,...`` gives the column order, which differs between
versions, so columns are found by name. Android does not report pseudoranges: they are formed
from the receiver and satellite times as the Android ``GnssMeasurement`` / ``GnssClock``
documentation and Google's GPS measurement tools (GnssAnalysis, ``ProcessGnssMeas.m``) define them:

- receive time in the GNSS time scale, ns: ``t_rx = TimeNanos + TimeOffsetNanos − (FullBiasNanos
  + BiasNanos)`` (Android: "measurement time = TimeNanos + TimeOffsetNanos"; TimeOffsetNanos is 0
  in every log seen so far, so the sign only matters for exotic chipsets);
- ``ReceivedSvTimeNanos`` is the satellite time within the period its ``State`` flags say it is
  known for: the GPS/QZSS/Galileo week (``TOW_DECODED`` or ``TOW_KNOWN``), the BeiDou week
  (BDT = GPST − 14 s), the GLONASS day in UTC(SU) = UTC + 3 h (``GLO_TOD_DECODED`` /
  ``GLO_TOD_KNOWN``; UTC = GPST − leap seconds), or for Galileo with only ``GAL_E1C_2ND_CODE_LOCK``
  the 100 ms of the E1-C secondary code (ranges are 23-29 Mm < 100 ms · c, so that is unambiguous);
- ``pr = (t_rx mod period − ReceivedSvTimeNanos) · c``, the difference wrapped into ±period/2 so a
  week or day rollover between transmission and reception does not add a period.

Rows whose ``State`` lacks code lock or a decoded/known time of the needed period are dropped,
as gnss_lib_py and GnssAnalysis do (their ReceivedSvTime is ambiguous by 1 ms to a week).
The integer nanosecond columns exceed float64's 2^53 ns and are kept as Python/NumPy int64 until
the difference is formed, so the pseudoranges keep sub-millimetre resolution.

Doppler is ``−PseudorangeRateMetersPerSecond / λ`` (RINEX sign: positive when approaching),
carrier phase ``AccumulatedDeltaRangeMeters / λ`` where ``AccumulatedDeltaRangeState`` has
VALID (RESET or CYCLE_SLIP set the loss-of-lock bit), uncertainties go to ``pr_std_m``,
``doppler_std_hz`` and ``cp_std_cyc``. Signals are named as RINEX 3 codes (``1C``, ``5Q``, ``5X``,
``2I``...) from the constellation, the band of ``CarrierFrequencyHz`` and ``CodeType``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from plumbing.errors import InputError
from gnss_io.signals import GLONASS_L1_BASE_HZ, GLONASS_L1_STEP_HZ, carrier_frequency_hz
from gnss_io.types import SPEED_OF_LIGHT_MPS, ObservationTable, gps_minus_utc_s

__all__ = ["AndroidRaw", "read_android_raw", "android_signals", "DEFAULT_LEAP_SECONDS"]

logger = logging.getLogger(__name__)

#: GPS − UTC since 2017-01-01; used when a log's LeapSecond column is empty (it usually is).
DEFAULT_LEAP_SECONDS = 18

_WEEK_NS = 604_800 * 1_000_000_000
_DAY_NS = 86_400 * 1_000_000_000
_GAL_CODE_NS = 100_000_000
_BDS_OFFSET_NS = 14 * 1_000_000_000
_GLO_OFFSET_NS = 3 * 3600 * 1_000_000_000

# GnssMeasurement.STATE_* bits (android.location.GnssMeasurement)
_CODE_LOCK = 1
_TOW_DECODED = 8
_GLO_TOD_DECODED = 128
_GAL_E1BC_CODE_LOCK = 1024
_GAL_E1C_2ND_CODE_LOCK = 2048
_TOW_KNOWN = 16384
_GLO_TOD_KNOWN = 32768
_2ND_CODE_LOCK = 65536

# GnssMeasurement.ADR_STATE_* bits
_ADR_VALID = 1
_ADR_RESET = 2
_ADR_CYCLE_SLIP = 4

# GnssStatus.CONSTELLATION_*: 1 GPS, 2 SBAS, 3 GLONASS, 4 QZSS, 5 BeiDou, 6 Galileo, 7 IRNSS
_SYSTEM_LETTER = {1: "G", 3: "R", 4: "J", 5: "C", 6: "E"}

#: Columns an Android importer cannot do without (the others are optional).
REQUIRED_COLUMNS = ("TimeNanos", "FullBiasNanos", "BiasNanos", "Svid", "State", "ReceivedSvTimeNanos",
                    "Cn0DbHz", "PseudorangeRateMetersPerSecond", "ConstellationType")
_INT_COLUMNS = ("TimeNanos", "FullBiasNanos", "ReceivedSvTimeNanos", "Svid", "State", "ConstellationType",
                "AccumulatedDeltaRangeState", "LeapSecond")
_FLOAT_COLUMNS = ("BiasNanos", "TimeOffsetNanos", "ReceivedSvTimeUncertaintyNanos", "Cn0DbHz",
                  "PseudorangeRateMetersPerSecond", "PseudorangeRateUncertaintyMetersPerSecond",
                  "AccumulatedDeltaRangeMeters", "AccumulatedDeltaRangeUncertaintyMeters",
                  "CarrierFrequencyHz", "utcTimeMillis")


@dataclass(frozen=True)
class AndroidRaw:
    """What a GnssLogger log holds for positioning.

    Attributes
    ----------
    obs : observations grouped into epochs by ``TimeNanos``; epoch time = the receive time in
        GPS seconds (receiver clock corrected by FullBiasNanos + BiasNanos, as GnssLogger's RINEX).
    leap_seconds : GPS − UTC used for GLONASS (the log's LeapSecond, else the table's at the log's date).
    receiver : ``Manufacturer Model (Platform N, GnssLogger version)`` from the header, or "".
    n_dropped : rows dropped (time not known for the needed period, no code lock, unsupported
        constellation, impossible pseudorange).
    """

    obs: ObservationTable
    leap_seconds: int
    receiver: str
    n_dropped: int


def _to_int(text: str) -> int | None:
    """Integer of a GnssLogger field; some exports (pandas) write large integers as ``1.38E+018``,
    which has lost the nanoseconds, so such fields count as missing in integer columns."""
    if text == "":
        return None
    try:
        return int(text)
    except ValueError:
        v = float(text)
        if v != v or abs(v) > 2**53:
            return None
        return int(v)


def read_android_raw(path: Path, *, accept_truncated: bool = False,
                     leap_seconds: int | None = None) -> AndroidRaw:
    """Read the ``Raw`` rows of a GnssLogger text log.

    Parameters
    ----------
    path : GnssLogger ``.txt`` log (comment header with ``# Raw,...`` column names).
    accept_truncated : a last line cut short (fewer fields than the header, no final newline)
        is an error by default; with this it is dropped with a warning.
    leap_seconds : GPS − UTC, s, for GLONASS; default the log's LeapSecond column, else the leap seconds
        in force at the log's GPS time (:func:`gnss_io.types.gps_minus_utc_s`).

    Returns
    -------
    AndroidRaw

    Raises
    ------
    InputError
        Missing file, no ``# Raw`` header or no ``Raw`` rows, required columns missing, a row with
        the wrong number of fields or unreadable numbers, or no usable measurement.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a GnssLogger text log (not UTF-8 text)") from None
    lines = text.split("\n")
    ends_with_newline = text.endswith("\n")
    if ends_with_newline:
        lines = lines[:-1]
    header: list[str] | None = None
    receiver = ""
    rows: list[tuple[int, list[str]]] = []
    for i, raw_line in enumerate(lines):
        line = raw_line.rstrip("\r")
        if line.startswith("#"):
            body = line[1:].strip()
            if body.startswith("Raw,"):
                header = [c.strip() for c in body.split(",")[1:]]
            elif body.startswith("Version:"):
                receiver = _receiver(body)
            continue
        if line.startswith("Raw,"):
            rows.append((i, line.split(",")[1:]))
    if header is None:
        raise InputError(f"{path}: no '# Raw,...' header line: not a GnssLogger text log "
                         "(or raw measurements were not enabled when it was recorded)")
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise InputError(f"{path}: the '# Raw' header lacks column(s) {', '.join(missing)}; "
                         f"it has: {', '.join(header[:12])}{' ...' if len(header) > 12 else ''}")
    if not rows:
        raise InputError(f"{path}: no Raw rows (raw GNSS measurements were not logged)")
    n_col = len(header)
    last_line = len(lines) - 1
    good_rows: list[list[str]] = []
    for i, fields in rows:
        if len(fields) != n_col:
            if i == last_line and not ends_with_newline and len(fields) < n_col:
                if not accept_truncated:
                    raise InputError(f"{path}: truncated: the last line ({i + 1}) has {len(fields)} of {n_col} "
                                     "fields (use --accept-truncated to keep the complete rows)")
                logger.warning("%s: truncated last line %d dropped", path, i + 1)
                continue
            raise InputError(f"{path}: line {i + 1}: {len(fields)} fields, the '# Raw' header names {n_col}")
        good_rows.append(fields)
    col = {name: k for k, name in enumerate(header)}
    ints: dict[str, NDArray[np.int64]] = {}
    floats: dict[str, NDArray[np.float64]] = {}
    try:
        for name in _INT_COLUMNS:
            if name in col:
                k = col[name]
                vals = [_to_int(f[k].strip()) for f in good_rows]
                ints[name + "_ok"] = np.array([v is not None for v in vals])  # type: ignore[assignment]
                ints[name] = np.array([0 if v is None else v for v in vals], dtype=np.int64)
        for name in _FLOAT_COLUMNS:
            if name in col:
                k = col[name]
                floats[name] = np.array([float(f[k]) if f[k].strip() else np.nan for f in good_rows])
    except (ValueError, OverflowError) as err:
        raise InputError(f"{path}: unreadable number in a Raw row: {err}") from None
    n = len(good_rows)

    def fcol(name: str, default: float = np.nan) -> NDArray[np.float64]:
        return floats[name] if name in floats else np.full(n, default)

    if leap_seconds is None:
        ls_ok = ints.get("LeapSecond_ok")
        if ls_ok is not None and ls_ok.any():
            leap_seconds = int(ints["LeapSecond"][ls_ok][0])
        else:  # the leap seconds in force at the log's own date, not a constant of today's
            leap_seconds = _leap_seconds_at(ints)
    code_type = (np.array([f[col["CodeType"]].strip() for f in good_rows]) if "CodeType" in col
                 else np.full(n, "", dtype="<U1"))
    obs, n_dropped = _observations(path, ints, fcol, code_type, leap_seconds)
    if n_dropped:
        logger.info("%s: %d of %d Raw rows dropped (time of week/day not known, no code lock, "
                    "unsupported constellation or impossible range)", path, n_dropped, n)
    if obs.n_obs == 0:
        raise InputError(f"{path}: none of the {n} Raw rows is usable (no satellite time decoded)")
    return AndroidRaw(obs=obs, leap_seconds=leap_seconds, receiver=receiver, n_dropped=n_dropped)


def _receiver(body: str) -> str:
    """``Version: v3.0.6.4 Platform: 14 Manufacturer: Google Model: Pixel 7`` -> readable name."""
    parts = {}
    for key in ("Version:", "Platform:", "Manufacturer:", "Model:"):
        if key in body:
            rest = body.split(key, 1)[1]
            nxt = min([rest.find(k) for k in ("Version:", "Platform:", "Manufacturer:", "Model:") if rest.find(k) >= 0]
                      + [len(rest)])
            parts[key[:-1]] = rest[:nxt].strip()
    name = " ".join(v for v in (parts.get("Manufacturer", ""), parts.get("Model", "")) if v and v != "null")
    extra = ", ".join(f"{k} {parts[k]}" for k in ("Platform", "Version") if parts.get(k) and parts[k] != "Not Available")
    return f"{name} ({extra})" if extra and name else name


def android_signals(system: NDArray[np.str_], carrier_hz: NDArray[np.float64],
                    code_type: NDArray[np.str_]) -> NDArray[np.str_]:
    """RINEX 3 signal codes (``1C``, ``5Q``, ``2I``...) of Android measurements, shape ``(N,)``.

    Parameters
    ----------
    system : (N,) constellation letters.
    carrier_hz : (N,) CarrierFrequencyHz (NaN: not reported, taken as the L1/E1/G1/B1I band).
    code_type : (N,) GnssMeasurement.getCodeType() letter ("" when the log has none): the RINEX
        attribute; without it GnssLogger's own choices are used (C on L1/E1/G1, Q on L5/E5a, I on B1I).

    Returns ``""`` for bands this reader does not name (such rows are dropped).
    """
    f = np.where(np.isfinite(carrier_hz), carrier_hz, 0.0)
    band = np.full(system.shape, "", dtype="<U1")
    near = lambda f0: np.abs(f - f0) < 2.0e6  # noqa: E731 — reported carriers are within kHz of nominal
    band[near(1575.42e6)] = "1"
    band[near(1176.45e6)] = "5"
    band[near(1227.60e6)] = "2"
    band[near(1207.14e6)] = "7"
    band[near(1268.52e6) | near(1278.75e6)] = "6"
    band[(system == "C") & near(1561.098e6)] = "2"
    band[(system == "R") & (f > 1597.0e6) & (f < 1607.0e6)] = "1"
    # Logs without CarrierFrequencyHz are single-band L1 (Android before 8 had no other band).
    band[~np.isfinite(carrier_hz)] = np.where(system[~np.isfinite(carrier_hz)] == "C", "2", "1")
    default = np.full(system.shape, "C", dtype="<U1")
    default[band == "5"] = "Q"
    default[(system == "C") & (band == "2")] = "I"
    default[(system == "C") & (band == "5")] = "P"
    default[(system == "C") & (band == "1")] = "P"
    code = np.asarray(code_type, dtype="<U1")
    attr = np.where((code != "") & (code != "U"), code, default)  # U: CODE_TYPE_UNKNOWN
    return np.where(band != "", np.char.add(band, attr), "")


def _observations(path: Path, ints: dict, fcol, code_type: NDArray[np.str_],
                  leap_s: int) -> tuple[ObservationTable, int]:
    ctype = ints["ConstellationType"]
    letter = np.array([_SYSTEM_LETTER.get(int(c), "") for c in ctype], dtype="<U1")
    svid = ints["Svid"]
    state = ints["State"]
    ok = ints["TimeNanos_ok"] & ints["FullBiasNanos_ok"] & ints["ReceivedSvTimeNanos_ok"] & (letter != "")
    ok &= np.isfinite(fcol("BiasNanos"))

    # Receive time: the integer part exactly in int64 ns, the sub-ns part (BiasNanos, TimeOffsetNanos)
    # as float, joined only after the large integers are differenced.
    t_int_ns = ints["TimeNanos"] - ints["FullBiasNanos"]
    frac_ns = np.nan_to_num(fcol("TimeOffsetNanos", 0.0)) - fcol("BiasNanos")

    week_known = (state & (_TOW_DECODED | _TOW_KNOWN)) != 0
    code_lock = (state & (_CODE_LOCK | _GAL_E1BC_CODE_LOCK | _2ND_CODE_LOCK)) != 0
    glo_known = (state & (_GLO_TOD_DECODED | _GLO_TOD_KNOWN)) != 0
    gal_100ms = (letter == "E") & ~week_known & ((state & _GAL_E1C_2ND_CODE_LOCK) != 0)

    period = np.zeros(ctype.shape, dtype=np.int64)
    shift = np.zeros(ctype.shape, dtype=np.int64)
    gps_like = np.isin(letter, ["G", "J", "E", "C"]) & week_known
    period[gps_like] = _WEEK_NS
    shift[letter == "C"] = -_BDS_OFFSET_NS
    glo = (letter == "R") & glo_known
    period[glo] = _DAY_NS
    shift[letter == "R"] = _GLO_OFFSET_NS - leap_s * 1_000_000_000
    period[gal_100ms] = _GAL_CODE_NS
    ok &= (period > 0) & code_lock
    p = np.where(period > 0, period, 1)
    t_rx_period_ns = np.mod(t_int_ns + shift, p)
    d_ns = t_rx_period_ns - ints["ReceivedSvTimeNanos"]
    # Rollover between transmission and reception: week/day differences into ±period/2; the
    # 100 ms Galileo code period is shorter than twice a range, so there into [0, 100 ms).
    d_ns = np.where(gal_100ms, np.mod(d_ns, p), np.mod(d_ns + p // 2, p) - p // 2)
    pr_m = (d_ns.astype(np.float64) + frac_ns) * (SPEED_OF_LIGHT_MPS * 1e-9)
    # A range from the ground to a GNSS satellite is 19-40 Mm plus clock offsets of at most a few ms
    # after FullBiasNanos; outside that the satellite time was wrong despite the flags.
    ok &= np.isfinite(pr_m) & (pr_m > 1.0e7) & (pr_m < 5.0e7)

    carrier = fcol("CarrierFrequencyHz")
    signal = android_signals(letter, carrier, code_type)
    ok &= signal != ""
    sat_id = np.char.add(letter, np.char.zfill(svid.astype(str), 2)).astype("<U3")
    # GLONASS: Svid is the orbital slot 1-24 (93-106 = frequency channel + 100 when the slot is unknown).
    ok &= ~((letter == "R") & ((svid < 1) | (svid > 24)))
    glo_k = np.where(letter == "R", np.round((carrier - GLONASS_L1_BASE_HZ) / GLONASS_L1_STEP_HZ), np.nan)
    freq_hz = carrier_frequency_hz(sat_id, signal, glo_k)
    freq_hz = np.where(np.isfinite(freq_hz), freq_hz, carrier)
    wavelength_m = SPEED_OF_LIGHT_MPS / freq_hz

    adr_state = ints.get("AccumulatedDeltaRangeState", np.zeros(ctype.shape, dtype=np.int64))
    adr_m = fcol("AccumulatedDeltaRangeMeters")
    adr_valid = ((adr_state & _ADR_VALID) != 0) & np.isfinite(adr_m)
    cp_cyc = np.where(adr_valid, adr_m / wavelength_m, np.nan)
    lli = np.where(adr_valid & ((adr_state & (_ADR_RESET | _ADR_CYCLE_SLIP)) != 0), 1, 0).astype(np.int32)
    adr_std_m = fcol("AccumulatedDeltaRangeUncertaintyMeters")
    # GnssLogger writes 3.4e38 (FLT_MAX) for "no uncertainty"
    cp_std_cyc = np.where(adr_valid & (adr_std_m < 1.0e3), adr_std_m / wavelength_m, np.nan)
    pr_std_m = fcol("ReceivedSvTimeUncertaintyNanos") * (SPEED_OF_LIGHT_MPS * 1e-9)
    doppler_hz = -fcol("PseudorangeRateMetersPerSecond") / wavelength_m
    doppler_std_hz = fcol("PseudorangeRateUncertaintyMetersPerSecond") / wavelength_m

    # Epochs by TimeNanos (one hardware clock reading per measurement event), in time order;
    # inside an epoch rows sorted by satellite and signal. A satellite signal reported twice in one
    # epoch keeps its first row (chipsets occasionally repeat one).
    idx = np.flatnonzero(ok)
    order = np.lexsort((signal[idx], sat_id[idx], ints["TimeNanos"][idx]))
    idx = idx[order]
    tn = ints["TimeNanos"][idx]
    dup = np.r_[False, (tn[1:] == tn[:-1]) & (sat_id[idx][1:] == sat_id[idx][:-1]) & (signal[idx][1:] == signal[idx][:-1])]
    if dup.any():
        logger.warning("%s: %d repeated satellite signals within an epoch dropped", path, int(dup.sum()))
        idx = idx[~dup]
        tn = tn[~dup]
    first = np.flatnonzero(np.r_[True, tn[1:] != tn[:-1]])
    # Epoch time: receive time in GPS seconds, the large integer split into whole seconds first.
    t_ep_ns = t_int_ns[idx[first]]
    t_ep_s = (t_ep_ns // 1_000_000_000).astype(np.float64) + (
        (t_ep_ns % 1_000_000_000).astype(np.float64) + frac_ns[idx[first]]) * 1e-9
    start = np.r_[first, idx.size].astype(np.int64)
    obs = ObservationTable(
        epoch_t_gps_s=t_ep_s, epoch_start=start, sat_id=sat_id[idx], signal=signal[idx].astype("<U3"),
        freq_hz=freq_hz[idx], pr_m=pr_m[idx], cp_cyc=cp_cyc[idx], doppler_hz=doppler_hz[idx],
        cn0_dbhz=fcol("Cn0DbHz")[idx], pr_std_m=pr_std_m[idx], cp_std_cyc=cp_std_cyc[idx],
        doppler_std_hz=doppler_std_hz[idx], lock_s=np.full(idx.size, np.nan), lli=lli[idx])
    return obs, int(ok.size - idx.size)


# --------------------------------------------------------------------------- Decimeter Challenge satellites

_MU_EARTH_M3PS2 = 3.986004418e14
_OMEGA_EARTH_RADPS = 7.2921151467e-5
#: Grid step of the re-gridded satellite states, s: 4 nodes per 1 s epoch, so the Lagrange window
#: of :func:`gnss_io.precise.interpolate_orbits` always brackets the transmit times (70-90 ms before
#: reception for MEO, ~130 ms for GEO/IGSO).
GSDC_GRID_STEP_S = 0.25
#: A node is propagated from the nearest reported state by at most this much, s (with the
#: acceleration of a point-mass Earth in the rotating frame: < 1 mm over 0.5 s, the neglected
#: J2 term being ~1e-3 of the 0.6 m/s² acceleration).
_GSDC_MAX_PROPAGATION_S = 0.6

_GSDC_COLUMNS = ("utcTimeMillis", "Svid", "ConstellationType", "SignalType", "RawPseudorangeMeters",
                 "SvPositionXEcefMeters", "SvPositionYEcefMeters", "SvPositionZEcefMeters",
                 "SvVelocityXEcefMetersPerSecond", "SvVelocityYEcefMetersPerSecond", "SvVelocityZEcefMetersPerSecond",
                 "SvClockBiasMeters", "SvClockDriftMetersPerSecond", "IsrbMeters", "IonosphericDelayMeters")
#: SignalType of the band-1 signals (what single-frequency positioning uses, see gnss_io.signals)
_GSDC_PRIMARY = ("GPS_L1_CA", "GLO_G1_CA", "GAL_E1_C_P", "GAL_E1_B_C", "GAL_E1", "BDS_B1I", "QZS_J1", "QZS_L1_CA")


def _ecef_acceleration(p: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Point-mass gravity + centrifugal + Coriolis acceleration in the rotating ECEF frame, (N, 3) m/s²."""
    w = np.array([0.0, 0.0, _OMEGA_EARTH_RADPS])
    r = np.linalg.norm(p, axis=1, keepdims=True)
    return -_MU_EARTH_M3PS2 * p / r**3 - 2.0 * np.cross(w, v) - np.cross(w, np.cross(w, p))


def _leap_seconds_at(ints: dict[str, NDArray[np.int64]]) -> int:
    """GPS − UTC at the first row whose GPS time is known (TimeNanos − FullBiasNanos), else
    :data:`DEFAULT_LEAP_SECONDS`. Looked up at the GPS instant: one second off only within
    seconds of a leap second."""
    ok = ints["TimeNanos_ok"] & ints["FullBiasNanos_ok"]
    if not ok.any():
        return DEFAULT_LEAP_SECONDS
    k = int(np.argmax(ok))
    t_gps_ns = int(ints["TimeNanos"][k] - ints["FullBiasNanos"][k])
    gpst = np.datetime64("1980-01-06T00:00:00", "ns") + np.timedelta64(t_gps_ns, "ns")
    return int(gps_minus_utc_s(np.array([gpst]))[0])


def read_gsdc_satellites(path: Path, obs: ObservationTable, *, leap_seconds: int = DEFAULT_LEAP_SECONDS):
    """Satellite states of a Smartphone Decimeter Challenge ``device_gnss.csv`` as precise orbits.

    The organisers give, per measurement, the satellite position/velocity (ECEF at the transmit
    time) and clock (``SvClockBiasMeters``: clock, relativistic term and hardware delay) at the
    transmit time ``t_tx = t_rx − RawPseudorangeMeters/c − SvClockBiasMeters/c``, and the
    inter-signal bias (``IsrbMeters``) and ionospheric delay (``IonosphericDelayMeters``) of the
    signal. The log's satellite clock is made the signal-specific one of the band-1 signal
    (L1 C/A, G1, E1, B1I — what single-frequency positioning uses):
    ``c·clk = SvClockBiasMeters − IsrbMeters − IonosphericDelayMeters``. The phone's log holds no
    broadcast ionosphere parameters, and this is how the organisers' ionosphere reaches the
    solution; so this clock is **not** valid for other bands (L5/E5a pseudoranges would carry
    0.79 I of unmodelled ionosphere) and the positioning's own ionosphere model must be off, which
    it is when the log has no Klobuchar parameters. The troposphere (``TroposphericDelayMeters``)
    is left to the positioning's own Saastamoinen model (they differ by centimetres to decimetres). The toolkit's precise-orbit
    source (:class:`gnss_io.precise.PreciseSource`) wants states on a time grid, so each reported
    state is propagated to the grid nodes within ±0.6 s of it (second order, point-mass Earth in
    the rotating frame) and the clock linearly with its drift; the stored clock has the relativistic
    term −2 r·v/c² taken out again, because the precise source adds it back.

    Parameters
    ----------
    path : ``device_gnss.csv`` (header line with the column names).
    obs : the observations of the same log (their epochs choose which rows are used).
    leap_seconds : GPS − UTC, s (the file's times are ``utcTimeMillis``).

    Returns
    -------
    PreciseOrbits on a 0.25 s grid covering the observation epochs.

    Raises
    ------
    InputError
        Missing file or columns, unreadable numbers, or no row at an observation epoch.
    """
    import csv

    from gnss_io.types import GPS_UNIX_OFFSET_S, PreciseOrbits

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    with open(path, newline="", encoding="utf-8", errors="replace") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise InputError(f"{path}: empty file")
        header = [h.strip() for h in header]
        missing = [c for c in _GSDC_COLUMNS if c not in header]
        if missing:
            raise InputError(f"{path}: not a Decimeter Challenge device_gnss.csv: no column(s) {', '.join(missing)}")
        idx = [header.index(c) for c in _GSDC_COLUMNS]
        rows = [r for r in reader if r]
    if not rows:
        raise InputError(f"{path}: no measurement rows")
    if any(len(r) != len(header) for r in rows):
        bad = next(i for i, r in enumerate(rows) if len(r) != len(header))
        raise InputError(f"{path}: line {bad + 2}: {len(rows[bad])} fields, the header names {len(header)} "
                         "(truncated or damaged file)")
    try:
        num = np.array([[float(r[k]) if r[k].strip() else np.nan for k in idx[:3] + idx[4:]] for r in rows])
    except ValueError as err:
        raise InputError(f"{path}: unreadable number: {err}") from None
    utc_ms, svid, ctype = num[:, 0], num[:, 1].astype(np.int64), num[:, 2].astype(np.int64)
    pr_m, p, v, clk_m, drift_mps = num[:, 3], num[:, 4:7], num[:, 7:10], num[:, 10], num[:, 11]
    isrb_m, iono_m = np.nan_to_num(num[:, 12]), num[:, 13]
    primary = np.isin(np.array([r[idx[3]].strip() for r in rows]), _GSDC_PRIMARY)
    letter = np.array([_SYSTEM_LETTER.get(int(c), "") for c in ctype], dtype="<U1")
    sat = np.char.add(letter, np.char.zfill(svid.astype(str), 2)).astype("<U3")
    t_rx_nominal = utc_ms * 1e-3 - GPS_UNIX_OFFSET_S + leap_seconds
    # The receive time of a row is its observation epoch (utcTimeMillis is that epoch rounded to ms).
    ep = np.clip(np.searchsorted(obs.epoch_t_gps_s, t_rx_nominal), 1, max(obs.n_epochs - 1, 1))
    ep = np.where(np.abs(obs.epoch_t_gps_s[ep - 1] - t_rx_nominal) <= np.abs(obs.epoch_t_gps_s[ep % obs.n_epochs]
                                                                               - t_rx_nominal), ep - 1, ep)
    ep = np.clip(ep, 0, obs.n_epochs - 1)
    matched = np.abs(obs.epoch_t_gps_s[ep] - t_rx_nominal) < 0.01
    ok = matched & (letter != "") & np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(v), axis=1) & np.isfinite(clk_m)
    ok &= np.isfinite(pr_m) & primary & np.isfinite(iono_m)
    if not ok.any():
        raise InputError(f"{path}: no satellite state at the log's epochs (GPS "
                         f"{obs.epoch_t_gps_s[0]:.0f}-{obs.epoch_t_gps_s[-1]:.0f} s): a file of another drive?")
    # One state per satellite and epoch: the band-1 row.
    key_order = np.lexsort((sat, ep))
    key_order = key_order[ok[key_order]]
    first = np.r_[True, (sat[key_order][1:] != sat[key_order][:-1]) | (ep[key_order][1:] != ep[key_order][:-1])]
    r = key_order[first]
    c = SPEED_OF_LIGHT_MPS
    t_tx = obs.epoch_t_gps_s[ep[r]] - pr_m[r] / c - clk_m[r] / c
    p_r, v_r = p[r], v[r]
    rel_s = -2.0 * np.einsum("ij,ij->i", p_r, v_r) / c**2
    clk_raw_s = (clk_m[r] - isrb_m[r] - iono_m[r]) / c - rel_s
    drift_sps = np.where(np.isfinite(drift_mps[r]), drift_mps[r] / c, 0.0)

    # Only nodes every state-holding satellite reaches: a NaN node would void the Lagrange windows
    # around it (the 10-node window spans 2.25 s), so satellites seen at 3+ consecutive epochs work.
    reach = _GSDC_MAX_PROPAGATION_S - 0.05
    t0 = np.ceil((t_tx.min() - reach) / GSDC_GRID_STEP_S) * GSDC_GRID_STEP_S
    t1 = np.floor((t_tx.max() + reach) / GSDC_GRID_STEP_S) * GSDC_GRID_STEP_S
    grid = np.arange(t0, t1 + GSDC_GRID_STEP_S / 2, GSDC_GRID_STEP_S)
    sats = np.unique(sat[r])
    s_col = np.searchsorted(sats, sat[r])
    pos = np.full((grid.size, sats.size, 3), np.nan)
    clk = np.full((grid.size, sats.size), np.nan)
    best = np.full((grid.size, sats.size), np.inf)
    acc = _ecef_acceleration(p_r, v_r)
    for k in range(grid.size):
        dt = grid[k] - t_tx
        near = np.abs(dt) <= _GSDC_MAX_PROPAGATION_S
        # nearest reported state per satellite wins
        for i in np.flatnonzero(near):
            if abs(dt[i]) < best[k, s_col[i]]:
                best[k, s_col[i]] = abs(dt[i])
                pos[k, s_col[i]] = p_r[i] + v_r[i] * dt[i] + 0.5 * acc[i] * dt[i] ** 2
                clk[k, s_col[i]] = clk_raw_s[i] + drift_sps[i] * dt[i]
    n_unmatched = int(np.sum(~matched))
    if n_unmatched:
        logger.warning("%s: %d rows at times without an observation epoch ignored", path, n_unmatched)
    return PreciseOrbits(t_gps_s=grid, sat_id=sats.astype("<U3"), p_ecef_m=pos, clk_s=clk)


# --------------------------------------------------------------------------- references of phone logs

def is_android_truth(path: Path) -> bool:
    """True for the references this module reads: a Decimeter Challenge ``ground_truth.csv``
    (``MessageType,Provider,LatitudeDegrees,...`` header with ``Fix,...`` rows) or NMEA sentences
    (plain ``$GPGGA,...`` lines or GnssLogger's ``NMEA,$GPGGA,...,unix_ms`` lines)."""
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            head = [fh.readline() for _ in range(5)]
    except OSError:
        return False
    first = next((ln.strip() for ln in head if ln.strip()), "")
    return (first.startswith("MessageType,Provider,LatitudeDegrees") or first.startswith("$")
            or first.startswith("NMEA,$"))


def read_android_truth(path: Path, *, leap_seconds: int = DEFAULT_LEAP_SECONDS, height_offset_m: float = 0.0):
    """Reference of a phone log: Decimeter Challenge ``ground_truth.csv`` or the phone's NMEA GGA.

    ``ground_truth.csv``: one ``Fix`` row per epoch with LatitudeDegrees, LongitudeDegrees,
    AltitudeMeters (WGS-84 ellipsoidal height, as the challenge defines it) and UnixTimeMillis (UTC).
    NMEA: GGA sentences parsed with pynmea2; the date comes from RMC sentences (or from the
    Unix-millisecond stamp GnssLogger appends); height = altitude above the geoid + geoid separation.
    Times are converted from UTC to GPS with ``leap_seconds``; ``height_offset_m`` is added to
    the heights (``--truth-height-offset``).

    Returns
    -------
    TruthSamples, times increasing.

    Raises
    ------
    InputError
        Missing file or columns, no fix, or NMEA without a date.
    """
    import datetime as dt

    import pymap3d

    from gnss_io.types import GPS_UNIX_OFFSET_S, TruthSamples

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    t_unix, llh = [], []
    first = next((ln.strip() for ln in lines if ln.strip()), "")
    if first.startswith("MessageType,"):
        head = [c.strip() for c in first.split(",")]
        need = ("LatitudeDegrees", "LongitudeDegrees", "AltitudeMeters", "UnixTimeMillis")
        if any(c not in head for c in need):
            raise InputError(f"{path}: the header lacks {', '.join(c for c in need if c not in head)}")
        k = [head.index(c) for c in need]
        for no, ln in enumerate(lines[1:], start=2):
            f = ln.split(",")
            if not ln.strip():
                continue
            if len(f) != len(head):
                raise InputError(f"{path}: line {no}: {len(f)} fields, the header names {len(head)} (truncated?)")
            try:
                lat, lon, h, ms = (float(f[i]) for i in k)
            except ValueError:
                raise InputError(f"{path}: line {no}: unreadable number") from None
            t_unix.append(ms * 1e-3)
            llh.append((lat, lon, h))
    else:
        import pynmea2

        date = None
        for no, ln in enumerate(lines, start=1):
            s = ln.strip()
            stamp_ms = None
            if s.startswith("NMEA,"):
                parts = s[5:].rsplit(",", 1)
                s = parts[0]
                stamp_ms = float(parts[1]) if len(parts) == 2 and parts[1].strip().isdigit() else None
            if not s.startswith("$"):
                continue
            try:
                msg = pynmea2.parse(s)
            except pynmea2.ParseError as err:
                raise InputError(f"{path}: line {no}: not an NMEA sentence ({err})") from None
            if msg.sentence_type == "RMC" and msg.datestamp is not None:
                date = msg.datestamp
            elif msg.sentence_type == "GGA" and int(msg.gps_qual or 0) > 0 and msg.timestamp is not None:
                if date is None and stamp_ms is not None:
                    date = dt.datetime.fromtimestamp(stamp_ms * 1e-3, tz=dt.timezone.utc).date()
                if date is None:
                    raise InputError(f"{path}: line {no}: GGA before any date (no RMC sentence, no time stamp)")
                when = dt.datetime.combine(date, msg.timestamp).replace(tzinfo=dt.timezone.utc)
                t_unix.append(when.timestamp())
                llh.append((msg.latitude, msg.longitude, float(msg.altitude) + float(msg.geo_sep or 0.0)))
    if not t_unix:
        raise InputError(f"{path}: no position fix (Fix rows or GGA sentences)")
    t = np.array(t_unix) - GPS_UNIX_OFFSET_S + leap_seconds
    a = np.array(llh, dtype=np.float64)
    order = np.argsort(t, kind="stable")
    t, a = t[order], a[order]
    keep = np.r_[True, np.diff(t) > 0]  # NMEA repeats a fix when the phone re-sends it
    p = np.column_stack(pymap3d.geodetic2ecef(a[keep, 0], a[keep, 1], a[keep, 2] + height_offset_m))
    return TruthSamples.from_positions(t[keep], p)
