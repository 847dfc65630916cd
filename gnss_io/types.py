"""Shared value types of the toolkit: observations, ephemerides, sensors, labels, decisions.

Everything downstream (orbits, SPP, gates, smoother, evaluation) speaks these types.
They hold data only; the little logic here is slicing and validation of shapes.

Conventions (stated once, used everywhere):

- Time is GPS time in seconds since the GPS epoch 1980-01-06 00:00:00 GPST, named
  ``t_gps_s`` (float64; resolution ~0.2 µs at today's epoch, far below what matters
  for a receiver clock that is estimated anyway). Week and time of week are derived.
- Positions are ECEF metres unless the name says ``enu``/``lla``.
- Satellite ids are RINEX 3 style strings: ``G07``, ``R12``, ``E05``, ``C11``, ``J02``, ``S20``.
- Missing numeric values are NaN (never 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from enum import Enum
from typing import Iterator

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "SECONDS_PER_WEEK",
    "SPEED_OF_LIGHT_MPS",
    "GPS_UNIX_OFFSET_S",
    "gps_seconds",
    "gps_minus_utc_s",
    "gps_week_tow",
    "Epoch",
    "ObservationTable",
    "concat_starts",
    "KeplerEphemeris",
    "GlonassEphemeris",
    "Ephemeris",
    "KlobucharParams",
    "PreciseOrbits",
    "PreciseClocks",
    "ImuSamples",
    "ImuMounting",
    "OdometrySamples",
    "TruthSamples",
    "LabelSource",
    "NlosLabels",
    "LogInfo",
    "GnssLog",
]

SECONDS_PER_WEEK = 604800.0
SPEED_OF_LIGHT_MPS = 299_792_458.0
#: GPS epoch (1980-01-06) in seconds after the Unix epoch, *without* leap seconds.
GPS_UNIX_OFFSET_S = 315_964_800.0

FloatArray = NDArray[np.float64]
StrArray = NDArray[np.str_]


def gps_seconds(week: int | NDArray, tow_s: float | NDArray) -> float | FloatArray:
    """GPS week and time of week (s) -> seconds since the GPS epoch."""
    return np.asarray(week, dtype=np.float64) * SECONDS_PER_WEEK + np.asarray(tow_s, dtype=np.float64)


#: GPS − UTC leap seconds, (first UTC day in force, seconds). IERS Bulletin C; none since 2017.
_LEAP_TABLE = (
    ("1999-01-01", 13), ("2006-01-01", 14), ("2009-01-01", 15),
    ("2012-07-01", 16), ("2015-07-01", 17), ("2017-01-01", 18),
)


def gps_minus_utc_s(utc: NDArray[np.datetime64]) -> NDArray[np.int64]:
    """GPS − UTC in whole seconds for UTC instants (table from 1999 on), shape like ``utc``."""
    starts = np.array([np.datetime64(d, "ns") for d, _ in _LEAP_TABLE])
    values = np.array([v for _, v in _LEAP_TABLE], dtype=np.int64)
    i = np.searchsorted(starts, np.asarray(utc, dtype="datetime64[ns]"), side="right") - 1
    return values[np.clip(i, 0, values.size - 1)]


def gps_week_tow(t_gps_s: float | NDArray) -> tuple[NDArray, NDArray]:
    """Seconds since the GPS epoch -> (week, time of week in s)."""
    t = np.asarray(t_gps_s, dtype=np.float64)
    week = np.floor(t / SECONDS_PER_WEEK).astype(np.int64)
    return week, t - week * SECONDS_PER_WEEK


# --------------------------------------------------------------------------- observations

#: Per-observation columns shared by :class:`Epoch` and :class:`ObservationTable`.
OBS_COLUMNS = (
    "sat_id", "signal", "freq_hz", "pr_m", "cp_cyc", "doppler_hz", "cn0_dbhz",
    "pr_std_m", "cp_std_cyc", "doppler_std_hz", "lock_s", "lli",
)


@dataclass(frozen=True)
class Epoch:
    """All signals a receiver reported at one receive time.

    Arrays are aligned, shape ``(n,)``, one row per satellite signal.

    Attributes
    ----------
    t_gps_s : receive time, GPS seconds since the GPS epoch.
    sat_id : satellite ids (``G07``).
    signal : RINEX 3 observation code without the type letter (``1C``, ``2I``, ``1X``).
    freq_hz : carrier frequency (GLONASS FDMA slot applied).
    pr_m : pseudorange, metres.
    cp_cyc : carrier phase, cycles (NaN when not tracked).
    doppler_hz : Doppler, Hz; positive when the satellite approaches (RINEX sign).
    cn0_dbhz : carrier-to-noise density ratio, dB-Hz.
    pr_std_m, cp_std_cyc, doppler_std_hz : receiver's standard deviations where given.
    lock_s : carrier lock time, seconds (NaN when unknown).
    lli : loss-of-lock indicator bits (RINEX), 0 when unknown.
    """

    t_gps_s: float
    sat_id: StrArray
    signal: StrArray
    freq_hz: FloatArray
    pr_m: FloatArray
    cp_cyc: FloatArray
    doppler_hz: FloatArray
    cn0_dbhz: FloatArray
    pr_std_m: FloatArray
    cp_std_cyc: FloatArray
    doppler_std_hz: FloatArray
    lock_s: FloatArray
    lli: NDArray[np.int32]

    def __len__(self) -> int:
        return int(self.sat_id.shape[0])

    @property
    def system(self) -> StrArray:
        """Constellation letter per observation (``G``, ``R``, ``E``, ``C``, ``J``, ``S``)."""
        return self.sat_id.astype("<U1")


def concat_starts(starts: list[NDArray[np.int64]], sizes: list[int]) -> NDArray[np.int64]:
    """The ``(E + 1,)`` group starts of consecutive parts joined: each part's ``starts`` (its
    groups' first rows, and its row count last) shifted by the ``sizes`` (rows) of the parts
    before it."""
    offset = np.cumsum([0] + list(sizes))
    return np.concatenate([st[:-1] + k for st, k in zip(starts, offset)] + [offset[-1:]]).astype(np.int64)


@dataclass(frozen=True)
class ObservationTable:
    """Columnar store of many epochs: every observation of a log in flat arrays.

    ``epoch_t_gps_s`` has shape ``(E,)``; ``epoch_start`` has shape ``(E + 1,)`` and the
    observations of epoch ``i`` are rows ``epoch_start[i]:epoch_start[i + 1]``. The
    per-observation columns (see :data:`OBS_COLUMNS`) have shape ``(N,)``. Batch kernels
    (SPP, features) work on the flat arrays; :meth:`epoch` gives the per-epoch view.
    """

    epoch_t_gps_s: FloatArray
    epoch_start: NDArray[np.int64]
    sat_id: StrArray
    signal: StrArray
    freq_hz: FloatArray
    pr_m: FloatArray
    cp_cyc: FloatArray
    doppler_hz: FloatArray
    cn0_dbhz: FloatArray
    pr_std_m: FloatArray
    cp_std_cyc: FloatArray
    doppler_std_hz: FloatArray
    lock_s: FloatArray
    lli: NDArray[np.int32]

    def __post_init__(self) -> None:
        n = self.sat_id.shape[0]
        if self.epoch_start.shape != (self.epoch_t_gps_s.shape[0] + 1,):
            raise ValueError("epoch_start must have one more entry than epoch_t_gps_s")
        if int(self.epoch_start[-1]) != n:
            raise ValueError("epoch_start[-1] must equal the number of observations")
        for name in OBS_COLUMNS:
            if getattr(self, name).shape != (n,):
                raise ValueError(f"column {name} must have shape ({n},)")

    @property
    def n_epochs(self) -> int:
        return int(self.epoch_t_gps_s.shape[0])

    @property
    def n_obs(self) -> int:
        return int(self.sat_id.shape[0])

    @property
    def epoch_index(self) -> NDArray[np.int64]:
        """Epoch number of every observation, shape ``(N,)``."""
        counts = np.diff(self.epoch_start)
        return np.repeat(np.arange(self.n_epochs, dtype=np.int64), counts)

    @property
    def t_gps_s(self) -> FloatArray:
        """Receive time of every observation, shape ``(N,)``."""
        return self.epoch_t_gps_s[self.epoch_index]

    @property
    def system(self) -> StrArray:
        return self.sat_id.astype("<U1")

    def epoch(self, i: int) -> Epoch:
        a, b = int(self.epoch_start[i]), int(self.epoch_start[i + 1])
        return Epoch(float(self.epoch_t_gps_s[i]), **{c: getattr(self, c)[a:b] for c in OBS_COLUMNS})

    def __iter__(self) -> Iterator[Epoch]:
        return (self.epoch(i) for i in range(self.n_epochs))

    def epochs(self, a: int, b: int) -> "ObservationTable":
        """Epochs ``a`` to ``b - 1`` (views of the columns)."""
        lo, hi = int(self.epoch_start[a]), int(self.epoch_start[b])
        return ObservationTable(self.epoch_t_gps_s[a:b], self.epoch_start[a:b + 1] - lo,
                                **{c: getattr(self, c)[lo:hi] for c in OBS_COLUMNS})

    @staticmethod
    def concat(tables: list["ObservationTable"]) -> "ObservationTable":
        """Consecutive tables (e.g. parts from :meth:`epochs`) as one."""
        start = concat_starts([tb.epoch_start for tb in tables], [tb.n_obs for tb in tables])
        return ObservationTable(np.concatenate([tb.epoch_t_gps_s for tb in tables]), start,
                                **{c: np.concatenate([getattr(tb, c) for tb in tables]) for c in OBS_COLUMNS})

    def select(self, mask: NDArray[np.bool_]) -> "ObservationTable":
        """Keep observations where ``mask`` (shape ``(N,)``) is true; empty epochs stay."""
        mask = np.asarray(mask, dtype=bool)
        kept_before = np.concatenate([[0], np.cumsum(mask)])
        return ObservationTable(
            self.epoch_t_gps_s, kept_before[self.epoch_start].astype(np.int64),
            **{c: getattr(self, c)[mask] for c in OBS_COLUMNS},
        )

    @staticmethod
    def from_epochs(epochs: list[Epoch]) -> "ObservationTable":
        counts = np.array([len(e) for e in epochs], dtype=np.int64)
        start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        t = np.array([e.t_gps_s for e in epochs], dtype=np.float64)
        cols = {}
        for c in OBS_COLUMNS:
            parts = [getattr(e, c) for e in epochs]
            cols[c] = np.concatenate(parts) if parts else _empty_column(c)
        return ObservationTable(t, start, **cols)


def _empty_column(name: str) -> NDArray:
    if name in ("sat_id", "signal"):
        return np.zeros(0, dtype="<U3")
    if name == "lli":
        return np.zeros(0, dtype=np.int32)
    return np.zeros(0, dtype=np.float64)


# --------------------------------------------------------------------------- navigation data

@dataclass(frozen=True)
class KeplerEphemeris:
    """One broadcast Keplerian ephemeris (GPS LNAV, QZSS, Galileo I/NAV or F/NAV, BeiDou D1/D2).

    Reference times are converted to GPS seconds at parse time (BeiDou BDT = GPST − 14 s),
    so ``t − toe`` is formed directly in GPS seconds for every constellation.
    Angles in radians, rates in rad/s, harmonic corrections in rad or m.
    ``tgd_s`` is the group delay applied to single-frequency L1/E1/B1I pseudoranges:
    GPS TGD, Galileo BGD(E1,E5b), BeiDou TGD1.
    """

    sat_id: str
    toc_gps_s: float
    toe_gps_s: float
    af0_s: float
    af1_sps: float
    af2_sps2: float
    sqrt_a_sqrtm: float
    e: float
    i0_rad: float
    omega0_rad: float
    omega_rad: float
    m0_rad: float
    delta_n_radps: float
    idot_radps: float
    omega_dot_radps: float
    cuc_rad: float
    cus_rad: float
    crc_m: float
    crs_m: float
    cic_rad: float
    cis_rad: float
    tgd_s: float
    iode: int = 0
    health: int = 0
    ura_m: float = float("nan")
    fit_interval_s: float = 4 * 3600.0


@dataclass(frozen=True)
class GlonassEphemeris:
    """One GLONASS broadcast record: PZ-90 state at ``toe_gps_s`` (tb converted to GPS time).

    Satellite clock offset: ``clk_bias_s + clk_rel_freq * (t - toe)`` (RINEX's −τn and +γn).
    """

    sat_id: str
    toe_gps_s: float
    p_ecef_m: tuple[float, float, float]
    v_ecef_mps: tuple[float, float, float]
    a_ecef_mps2: tuple[float, float, float]
    clk_bias_s: float
    clk_rel_freq: float
    freq_slot: int
    health: int = 0


Ephemeris = KeplerEphemeris | GlonassEphemeris


@dataclass(frozen=True)
class KlobucharParams:
    """GPS broadcast ionosphere model: alpha (s, s/sc, s/sc², s/sc³), beta (s, ...)."""

    alpha: tuple[float, float, float, float]
    beta: tuple[float, float, float, float]


@dataclass(frozen=True)
class PreciseOrbits:
    """Precise orbits and clocks (SP3) on their grid of epochs.

    Attributes
    ----------
    t_gps_s : (T,) epochs, GPS seconds, increasing.
    sat_id : (S,) satellite ids, sorted.
    p_ecef_m : (T, S, 3) centre-of-mass positions, ECEF (ITRF/IGS frame), m; NaN where missing.
    clk_s : (T, S) satellite clock offsets, s (IGS convention: ionosphere-free signal pair,
        without the periodic relativistic term); NaN where missing.
    """

    t_gps_s: FloatArray
    sat_id: StrArray
    p_ecef_m: FloatArray
    clk_s: FloatArray

    def __len__(self) -> int:
        return int(self.t_gps_s.shape[0])


@dataclass(frozen=True)
class PreciseClocks:
    """Precise satellite clocks (RINEX clock ``AS`` records) on their grid of epochs.

    Attributes
    ----------
    t_gps_s : (T,) epochs, GPS seconds, increasing.
    sat_id : (S,) satellite ids, sorted.
    clk_s : (T, S) clock offsets, s (same convention as :class:`PreciseOrbits`); NaN where missing.
    """

    t_gps_s: FloatArray
    sat_id: StrArray
    clk_s: FloatArray

    def __len__(self) -> int:
        return int(self.t_gps_s.shape[0])


# --------------------------------------------------------------------------- other sensors

@dataclass(frozen=True)
class ImuSamples:
    """IMU samples in the body frame (x forward, y left, z up: FLU), shape ``(N,)``/``(N, 3)``.

    ``f_body_mps2`` is specific force (an IMU at rest reads ``+g`` upward), ``w_body_radps``
    angular rate. Readers rotate the sensor axes into the body frame once, at parse time.
    """

    t_gps_s: FloatArray
    f_body_mps2: FloatArray
    w_body_radps: FloatArray

    def __len__(self) -> int:
        return int(self.t_gps_s.shape[0])


@dataclass(frozen=True)
class ImuMounting:
    """How the IMU and the antenna sit on the body.

    ``R_body_imu`` rotates IMU-frame vectors into the body frame (already applied to
    :class:`ImuSamples`; kept as a record). ``lever_body_m`` is the GNSS antenna phase
    centre relative to the body origin (the IMU), in body axes.
    """

    R_body_imu: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    lever_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class OdometrySamples:
    """Wheel odometry: forward speed (m/s) and yaw rate (rad/s, positive counter-clockwise)."""

    t_gps_s: FloatArray
    speed_mps: FloatArray
    yaw_rate_radps: FloatArray

    def __len__(self) -> int:
        return int(self.t_gps_s.shape[0])


@dataclass(frozen=True)
class TruthSamples:
    """Reference trajectory: ECEF position ``(N, 3)``, optional ECEF velocity ``(N, 3)`` and
    attitude quaternion ``q_enu_body_wxyz`` ``(N, 4)`` (body-to-local-ENU); NaN where unknown."""

    t_gps_s: FloatArray
    p_ecef_m: FloatArray
    v_ecef_mps: FloatArray
    q_enu_body_wxyz: FloatArray

    def __len__(self) -> int:
        return int(self.t_gps_s.shape[0])

    @staticmethod
    def from_positions(t_gps_s: NDArray, p_ecef_m: NDArray) -> "TruthSamples":
        n = len(t_gps_s)
        return TruthSamples(np.asarray(t_gps_s, np.float64), np.asarray(p_ecef_m, np.float64).reshape(n, 3),
                            np.full((n, 3), np.nan), np.full((n, 4), np.nan))


class LabelSource(str, Enum):
    """Where a log's NLOS labels come from (``/labels/nlos`` ``source``); labels of different
    sources mean different things and are never mixed silently.

    ``UNKNOWN`` ("") is what logs written before the field existed read as.
    """

    UNKNOWN = ""
    #: the simulator's ray tracing: the 3D model blocks the direct ray (gnss_io.sim)
    SIMULATOR_RAYTRACE = "simulator-raytrace"
    #: a second receiver did not track the satellite (smartLoc: a geodetic NovAtel on the same car)
    RECEIVER_TRACKING = "receiver-tracking"
    #: pseudorange residual against a reference trajectory (epochs.labelling, ``fgo-label``)
    REFERENCE_RESIDUAL = "reference-residual"


@dataclass(frozen=True)
class NlosLabels:
    """Per-observation labels, one row per (time, satellite), shape ``(M,)``.

    ``nlos``: 1 NLOS, 0 LOS, −1 no information. ``pr_error_m``: true pseudorange error
    (measured minus geometric, after the modelled corrections) where known, else NaN.
    ``signal`` lets labels name a band; empty string means "any signal of that satellite".
    ``source``: how the labels were made (one source per set).
    """

    t_gps_s: FloatArray
    sat_id: StrArray
    signal: StrArray
    nlos: NDArray[np.int8]
    pr_error_m: FloatArray
    source: LabelSource = LabelSource.UNKNOWN

    def __len__(self) -> int:
        return int(self.t_gps_s.shape[0])


@dataclass(frozen=True)
class LogInfo:
    """Log-level metadata (MCAP metadata record ``fgo``)."""

    schema_version: str = "1"
    source: str = ""
    source_files: tuple[str, ...] = ()
    receiver: str = ""
    leap_seconds: int = -1
    mounting: ImuMounting | None = None
    simulated: bool = False
    extra: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class GnssLog:
    """Everything one log holds, in memory."""

    obs: ObservationTable
    ephemerides: tuple[Ephemeris, ...] = ()
    iono: KlobucharParams | None = None
    imu: ImuSamples | None = None
    odometry: OdometrySamples | None = None
    truth: TruthSamples | None = None
    labels: NlosLabels | None = None
    info: LogInfo = field(default_factory=LogInfo)
    #: precise orbits/clocks (``--sp3``) and clocks (``--clk``) covering the observations
    precise_orbits: PreciseOrbits | None = None
    precise_clocks: PreciseClocks | None = None


def dataclass_arrays_equal(a: object, b: object) -> bool:
    """Field-wise equality for the array dataclasses above (NaN equals NaN); for tests."""
    if type(a) is not type(b):
        return False
    for f in fields(a):  # type: ignore[arg-type]
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if x.shape != y.shape:
                return False
            if x.dtype.kind == "f":
                if not np.array_equal(x, y, equal_nan=True):
                    return False
            elif not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True
