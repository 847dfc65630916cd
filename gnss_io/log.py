"""The fgo MCAP log: write a :class:`~gnss_io.types.GnssLog` to one file, read it back.

Topics (schemas in :mod:`gnss_io.log_schema`, prose in ``docs/log_format.md``):

==================== ========================= ==========================================
topic                schema                    one message per
==================== ========================= ==========================================
/gnss/obs            fgo.v1.GnssEpoch          receiver epoch
/gnss/ephemeris      fgo.v1.Ephemeris          broadcast record (Kepler or GLONASS)
/gnss/iono           fgo.v1.Klobuchar          ionosphere parameter set
/imu                 fgo.v1.ImuBatch           batch of up to IMU_BATCH samples
/odometry            fgo.v1.Odometry           sample
/ground_truth        foxglove.LocationFix      reference sample (for map panels)
/ground_truth/state  fgo.v1.TruthState         reference sample (full precision, ECEF)
/labels/nlos         fgo.v1.NlosLabels         labelled epoch
/gnss/precise_orbit  fgo.v1.PreciseOrbitEpoch  SP3 epoch (precise orbits and clocks)
/gnss/precise_clock  fgo.v1.PreciseClockEpoch  RINEX clock epoch (precise clocks)
==================== ========================= ==========================================

MCAP ``log_time`` is GPS time as nanoseconds after 1970-01-01 *in the GPS time scale*
(no leap seconds), so viewers show GPST; the messages carry GPS time explicitly as well.
Log-level metadata sits in the MCAP metadata record named ``fgo``.
"""

from __future__ import annotations

import itertools
import json
import logging
import struct
from dataclasses import asdict, fields
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import pymap3d
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.writer import Writer

from plumbing.errors import InputError
from plumbing.products import OutputSet
from gnss_io.log_schema import SCHEMA_VERSION, messages
from gnss_io.mcap_messages import iter_metadata, iter_topic_messages
from gnss_io.types import (
    GPS_UNIX_OFFSET_S,
    OBS_COLUMNS,
    Epoch,
    Ephemeris,
    GlonassEphemeris,
    GnssLog,
    ImuMounting,
    ImuSamples,
    KeplerEphemeris,
    KlobucharParams,
    LabelSource,
    LogInfo,
    NlosLabels,
    ObservationTable,
    OdometrySamples,
    PreciseClocks,
    PreciseOrbits,
    TruthSamples,
    gps_week_tow,
)

__all__ = ["TOPICS", "SATELLITE_TOPICS", "IMU_BATCH", "write_log", "read_log", "iter_epochs", "log_time_ns",
           "check_output_path", "write_log_with_estimates", "ESTIMATE_TOPIC_PREFIX"]

logger = logging.getLogger(__name__)

TOPICS = {
    "obs": "/gnss/obs",
    "ephemeris": "/gnss/ephemeris",
    "iono": "/gnss/iono",
    "imu": "/imu",
    "odometry": "/odometry",
    "truth_fix": "/ground_truth",
    "truth": "/ground_truth/state",
    "labels": "/labels/nlos",
    "precise_orbit": "/gnss/precise_orbit",
    "precise_clock": "/gnss/precise_clock",
}
#: Topics that give satellite states (what :func:`gnss_io.precise.orbit_source` needs).
SATELLITE_TOPICS = ("ephemeris", "iono", "precise_orbit", "precise_clock")
IMU_BATCH = 100
_METADATA_NAME = "fgo"


def log_time_ns(t_gps_s: float) -> int:
    """GPS seconds since 1980-01-06 -> MCAP log time (ns after 1970-01-01, GPS scale)."""
    return int(round((t_gps_s + GPS_UNIX_OFFSET_S) * 1e9))


def check_output_path(path: Path, *, force: bool) -> None:
    """Refuse to overwrite an existing file unless ``force``; the folder must exist and be writable,
    ``path`` must not be a folder (checked before the work, nothing is created)."""
    OutputSet(force=force).file(Path(path), what="output log")


# --------------------------------------------------------------------------- writing

def write_log(path: Path, log: GnssLog, *, force: bool = False) -> None:
    """Write ``log`` to ``path`` atomically (a temporary file renamed at the end).

    Raises :class:`OutputExistsError` when ``path`` exists and ``force`` is false.
    """
    path = Path(path)
    outs = OutputSet(force=force)
    outs.file(path, what="output log")
    if log.obs.n_epochs == 0:
        raise InputError(f"{path}: refusing to write a log without observation epochs")
    # Claimed exclusively, written to .NAME.<pid>.<random>.tmp.mcap, fsync'd, renamed; a
    # kill leaves the old file and a temporary that the next run into this path removes.
    with outs.writing():
        with open(outs.path(path), "xb") as f:
            writer = Writer(f)
            _write_contents(writer, log)
            writer.finish()


#: ``/estimate/<label>``: one estimated trajectory (:func:`write_log_with_estimates`)
ESTIMATE_TOPIC_PREFIX = "/estimate/"


def write_log_with_estimates(path: Path, log: GnssLog, estimates: dict[str, tuple[np.ndarray, ...]]) -> None:
    """Write ``log`` (every topic and the metadata, as :func:`write_log`) plus one
    ``/estimate/<label>`` topic of ``foxglove.LocationFix`` per estimated trajectory.

    Parameters
    ----------
    path : Path
        File to create (opened exclusively: callers pass ``OutputSet.path(final)``, which makes
        the write atomic and the overwrite check ``--force``'s).
    log : GnssLog
        The log the estimates were computed from (re-encoded; :func:`read_log` reads the result).
    estimates : dict[str, tuple]
        Topic label (a gate name) -> ``(t_gps_s (E,), p_ecef_m (E, 3)[, p_sd_enu_m (E, 3) | None])``:
        GPS seconds since 1980-01-06, antenna positions in ECEF (m) and, optionally, their
        standard deviations east/north/up in the local frame of each position (m; NaN where
        none, e.g. ``RunResult.p_sd_enu_m``). Rows with a NaN position are skipped.

    Notes
    -----
    Each message: ``frame_id`` "wgs84", ``timestamp`` and MCAP log time = the epoch's GPS time
    (:func:`log_time_ns`, as ``/ground_truth``), WGS-84 latitude/longitude (deg) and ellipsoidal
    altitude (m). With a finite standard deviation, ``position_covariance`` is the diagonal
    ENU covariance (m², row-major, as LocationFix defines it: a tangent plane at the position)
    and ``position_covariance_type`` DIAGONAL_KNOWN (2); otherwise UNKNOWN (0) with zeros.
    """
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix

    if log.obs.n_epochs == 0:
        raise InputError(f"{path}: refusing to write a log without observation epochs")
    with open(path, "xb") as f:
        writer = Writer(f)
        _write_contents(writer, log)
        for label, est in estimates.items():
            if len(est) not in (2, 3):
                raise ValueError(f"estimate {label!r}: (t_gps_s, p_ecef_m[, p_sd_enu_m]) expected")
            t = np.asarray(est[0], dtype=np.float64)
            p = np.asarray(est[1], dtype=np.float64).reshape(-1, 3)
            if t.shape != (p.shape[0],):
                raise ValueError(f"estimate {label!r}: {t.shape[0]} times for {p.shape[0]} positions")
            sd = est[2] if len(est) == 3 else None
            sd = np.full_like(p, np.nan) if sd is None else np.asarray(sd, dtype=np.float64).reshape(-1, 3)
            if sd.shape != p.shape:
                raise ValueError(f"estimate {label!r}: {sd.shape[0]} standard deviations for {p.shape[0]} positions")
            ok = np.isfinite(p).all(axis=1) & np.isfinite(t)
            lat, lon, h = pymap3d.ecef2geodetic(p[ok, 0], p[ok, 1], p[ok, 2])
            var = sd[ok] ** 2
            known = np.isfinite(var).all(axis=1)
            cov = np.zeros((int(ok.sum()), 9))
            cov[:, [0, 4, 8]] = np.where(known[:, None], var, 0.0)  # E, N, U on the diagonal
            kind = np.where(known, LocationFix.DIAGONAL_KNOWN, LocationFix.UNKNOWN)
            topic = ESTIMATE_TOPIC_PREFIX + label
            for ti, la, lo, hh, c, k in zip(t[ok].tolist(), np.atleast_1d(lat).tolist(), np.atleast_1d(lon).tolist(),
                                            np.atleast_1d(h).tolist(), cov.tolist(), kind.tolist()):
                ns = log_time_ns(ti)
                fix = LocationFix(frame_id="wgs84", latitude=la, longitude=lo, altitude=hh,
                                  position_covariance=c, position_covariance_type=k)
                fix.timestamp.FromNanoseconds(ns)
                writer.write_message(topic, fix, log_time=ns, publish_time=ns)
        writer.finish()


def _write_contents(writer: Writer, log: GnssLog) -> None:
    m = messages()
    t0_ns = log_time_ns(float(log.obs.epoch_t_gps_s[0]))
    writer.add_metadata(_METADATA_NAME, _info_to_metadata(log.info))

    if log.iono is not None:
        writer.write_message(TOPICS["iono"], m.Klobuchar(alpha=log.iono.alpha, beta=log.iono.beta),
                             log_time=t0_ns, publish_time=t0_ns)
    for rec in log.ephemerides:
        writer.write_message(TOPICS["ephemeris"], _ephemeris_to_msg(rec), log_time=t0_ns, publish_time=t0_ns)
    if log.precise_orbits is not None:
        _write_precise_orbits(writer, log.precise_orbits)
    if log.precise_clocks is not None:
        _write_precise_clocks(writer, log.precise_clocks)

    obs = log.obs
    week, tow = gps_week_tow(obs.epoch_t_gps_s)
    # Columns as Python lists once; per epoch only list slices (no per-epoch numpy round trips).
    columns = {c: getattr(obs, c).tolist() for c in OBS_COLUMNS}
    starts = obs.epoch_start.tolist()
    for i, (w, s, t) in enumerate(zip(week.tolist(), tow.tolist(), obs.epoch_t_gps_s.tolist())):
        a, b = starts[i], starts[i + 1]
        msg = m.GnssEpoch(gps_week=int(w), gps_tow_s=s, **{c: v[a:b] for c, v in columns.items()})
        ns = log_time_ns(t)
        writer.write_message(TOPICS["obs"], msg, log_time=ns, publish_time=ns)

    if log.imu is not None:
        _write_imu(writer, log.imu)
    if log.odometry is not None:
        od = log.odometry
        for t, v, w in zip(od.t_gps_s.tolist(), od.speed_mps.tolist(), od.yaw_rate_radps.tolist()):
            ns = log_time_ns(t)
            writer.write_message(TOPICS["odometry"], m.Odometry(t_gps_s=t, speed_mps=v, yaw_rate_radps=w),
                                 log_time=ns, publish_time=ns)
    if log.truth is not None:
        _write_truth(writer, log.truth)
    if log.labels is not None:
        _write_labels(writer, log.labels)


def _ephemeris_to_msg(rec: Ephemeris):
    m = messages()
    # Flat records of numbers and strings: a shallow field read (asdict deep-copies every value,
    # which was a fifth of writing a log).
    d = {f.name: getattr(rec, f.name) for f in fields(rec)}
    if isinstance(rec, KeplerEphemeris):
        return m.Ephemeris(kepler=m.KeplerEphemeris(**d))
    if isinstance(rec, GlonassEphemeris):
        return m.Ephemeris(glonass=m.GlonassEphemeris(**{k: list(v) if isinstance(v, tuple) else v
                                                          for k, v in d.items()}))
    raise TypeError(f"not an ephemeris record: {type(rec).__name__}")


def _write_precise_orbits(writer: Writer, orbits: PreciseOrbits) -> None:
    """One message per SP3 epoch with the satellites that have a position or a clock there."""
    m = messages()
    week, tow = gps_week_tow(orbits.t_gps_s)
    have = np.isfinite(orbits.p_ecef_m[..., 0]) | np.isfinite(orbits.clk_s)
    for i in range(len(orbits)):
        k = have[i]
        p = orbits.p_ecef_m[i, k]
        msg = m.PreciseOrbitEpoch(gps_week=int(week[i]), gps_tow_s=float(tow[i]), sat_id=orbits.sat_id[k].tolist(),
                                  x_ecef_m=p[:, 0].tolist(), y_ecef_m=p[:, 1].tolist(), z_ecef_m=p[:, 2].tolist(),
                                  clk_s=orbits.clk_s[i, k].tolist())
        ns = log_time_ns(float(orbits.t_gps_s[i]))
        writer.write_message(TOPICS["precise_orbit"], msg, log_time=ns, publish_time=ns)


def _write_precise_clocks(writer: Writer, clocks: PreciseClocks) -> None:
    """One message per clock epoch with the satellites that have a clock there."""
    m = messages()
    week, tow = gps_week_tow(clocks.t_gps_s)
    have = np.isfinite(clocks.clk_s)
    for i in range(len(clocks)):
        k = have[i]
        msg = m.PreciseClockEpoch(gps_week=int(week[i]), gps_tow_s=float(tow[i]), sat_id=clocks.sat_id[k].tolist(),
                                  clk_s=clocks.clk_s[i, k].tolist())
        ns = log_time_ns(float(clocks.t_gps_s[i]))
        writer.write_message(TOPICS["precise_clock"], msg, log_time=ns, publish_time=ns)


def _write_imu(writer: Writer, imu: ImuSamples) -> None:
    m = messages()
    for a in range(0, len(imu), IMU_BATCH):
        b = min(a + IMU_BATCH, len(imu))
        f, w = imu.f_body_mps2[a:b], imu.w_body_radps[a:b]
        msg = m.ImuBatch(t_gps_s=imu.t_gps_s[a:b].tolist(),
                         f_body_x_mps2=f[:, 0].tolist(), f_body_y_mps2=f[:, 1].tolist(), f_body_z_mps2=f[:, 2].tolist(),
                         w_body_x_radps=w[:, 0].tolist(), w_body_y_radps=w[:, 1].tolist(), w_body_z_radps=w[:, 2].tolist())
        ns = log_time_ns(float(imu.t_gps_s[a]))
        writer.write_message(TOPICS["imu"], msg, log_time=ns, publish_time=ns)


def _write_truth(writer: Writer, truth: TruthSamples) -> None:
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix

    m = messages()
    lat, lon, h = pymap3d.ecef2geodetic(truth.p_ecef_m[:, 0], truth.p_ecef_m[:, 1], truth.p_ecef_m[:, 2])
    rows = zip(truth.t_gps_s.tolist(), np.asarray(lat).tolist(), np.asarray(lon).tolist(), np.asarray(h).tolist(),
               truth.p_ecef_m.tolist(), truth.v_ecef_mps.tolist(), truth.q_enu_body_wxyz.tolist())
    for t, la, lo, hh, p, v, q in rows:
        ns = log_time_ns(t)
        fix = LocationFix(frame_id="wgs84", latitude=la, longitude=lo, altitude=hh)
        fix.timestamp.FromNanoseconds(ns)
        writer.write_message(TOPICS["truth_fix"], fix, log_time=ns, publish_time=ns)
        writer.write_message(TOPICS["truth"], m.TruthState(t_gps_s=t, p_ecef_m=p, v_ecef_mps=v, q_enu_body_wxyz=q),
                             log_time=ns, publish_time=ns)


def _write_labels(writer: Writer, labels: NlosLabels) -> None:
    m = messages()
    t = labels.t_gps_s
    if len(t) == 0:
        return
    order = np.argsort(t, kind="stable")
    t_sorted = t[order]
    cuts = np.flatnonzero(np.diff(t_sorted) != 0) + 1
    for group in np.split(order, cuts):
        t_i = float(t[group[0]])
        week, tow = gps_week_tow(t_i)
        msg = m.NlosLabels(gps_week=int(week), gps_tow_s=float(tow), sat_id=labels.sat_id[group].tolist(),
                           signal=labels.signal[group].tolist(), nlos=labels.nlos[group].astype(int).tolist(),
                           pr_error_m=labels.pr_error_m[group].tolist(), source=labels.source.value)
        ns = log_time_ns(t_i)
        writer.write_message(TOPICS["labels"], msg, log_time=ns, publish_time=ns)


def _info_to_metadata(info: LogInfo) -> dict[str, str]:
    meta = {
        "schema_version": SCHEMA_VERSION,
        "source": info.source,
        "source_files": json.dumps(list(info.source_files)),
        "receiver": info.receiver,
        "leap_seconds": str(info.leap_seconds),
        "simulated": "true" if info.simulated else "false",
        "time_scale": "GPST; log_time = ns after 1970-01-01 in GPS time (no leap seconds)",
        "frames": "positions ECEF (WGS84) metres; IMU body frame FLU; attitude body->ENU",
    }
    if info.mounting is not None:
        meta["imu_mounting"] = json.dumps(asdict(info.mounting))
    for k, v in info.extra.items():
        meta[f"x.{k}"] = v
    return meta


def _info_from_metadata(meta: dict[str, str]) -> LogInfo:
    mounting = None
    if "imu_mounting" in meta:
        d = json.loads(meta["imu_mounting"])
        R = np.asarray(d["R_body_imu"], dtype=np.float64)
        lever = np.asarray(d["lever_body_m"], dtype=np.float64)
        if R.shape != (3, 3) or lever.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(lever).all()):
            raise ValueError(f"imu_mounting needs a finite 3x3 R_body_imu and 3 lever_body_m, got {d!r:.80}")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
            raise ValueError("imu_mounting R_body_imu is not a rotation matrix")
        mounting = ImuMounting(R_body_imu=tuple(tuple(float(v) for v in r) for r in R),
                               lever_body_m=tuple(float(v) for v in lever))
    return LogInfo(
        schema_version=meta.get("schema_version", ""),
        source=meta.get("source", ""),
        source_files=tuple(json.loads(meta.get("source_files", "[]"))),
        receiver=meta.get("receiver", ""),
        leap_seconds=int(meta.get("leap_seconds", "-1")),
        mounting=mounting,
        simulated=meta.get("simulated") == "true",
        extra={k[2:]: v for k, v in meta.items() if k.startswith("x.")},
    )


# --------------------------------------------------------------------------- reading

def read_log(path: Path, *, topics: Iterable[str] | None = None) -> GnssLog:
    """Read a whole log into memory. ``topics`` (keys of :data:`TOPICS`) limits what is decoded.

    Raises :class:`InputError` for a missing, truncated or foreign file.
    """
    path = Path(path)
    wanted = set(TOPICS) if topics is None else set(topics)
    collected: dict[str, list] = {k: [] for k in TOPICS}
    meta: dict[str, str] = {}
    with _open(path) as f:
        try:
            reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
            for record in iter_metadata(f, reader):
                if record.name == _METADATA_NAME:
                    meta = dict(record.metadata)
            topic_names = [TOPICS[k] for k in wanted]
            by_topic = {v: k for k, v in TOPICS.items()}
            for topic, decoded in iter_topic_messages(f, reader, topic_names):
                collected[by_topic[topic]].append(decoded)
        except (McapError, EOFError, ValueError, KeyError, OSError, struct.error) as err:
            raise InputError(f"{path}: not a readable fgo MCAP log ({type(err).__name__}: {err})") from None
        except Exception as err:  # protobuf DecodeError and friends from a damaged chunk
            raise InputError(f"{path}: corrupt MCAP log ({type(err).__name__}: {err})") from None
    if not meta:
        raise InputError(f"{path}: MCAP file has no 'fgo' metadata record: not an fgo log")
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise InputError(f"{path}: log schema version {meta.get('schema_version')!r}, this toolkit reads {SCHEMA_VERSION!r}")
    if "obs" in wanted and not collected["obs"]:
        raise InputError(f"{path}: log has no {TOPICS['obs']} messages")
    try:
        info = _info_from_metadata(meta)
    except (ValueError, KeyError, TypeError, AttributeError) as err:  # json.JSONDecodeError is a ValueError
        raise InputError(f"{path}: damaged 'fgo' metadata record ({type(err).__name__}: {err})") from None
    try:
        log = _log_from_collected(collected, info)
    except (ValueError, TypeError, KeyError, IndexError) as err:  # fields of the wrong length or type
        raise InputError(f"{path}: inconsistent messages ({type(err).__name__}: {err})") from None
    _check_log_times(path, log)
    return log


#: GPS weeks a log can carry (1999-08-22 .. 2058); a time outside is damage, not data
_WEEK_BOUNDS = (1024, 4096)


def _check_log_times(path: Path, log: GnssLog) -> None:
    """InputError for epoch or sample times that are not finite or fall outside GPS weeks 1024-4095."""
    lo_s, hi_s = _WEEK_BOUNDS[0] * 604800.0, _WEEK_BOUNDS[1] * 604800.0
    series = {"observation epoch": log.obs.epoch_t_gps_s}
    for name in ("imu", "odometry", "truth", "labels"):
        item = getattr(log, name)
        if item is not None:
            series[f"{name} sample"] = item.t_gps_s
    for what, t in series.items():
        t = np.asarray(t, dtype=np.float64)
        if t.size and (not np.isfinite(t).all() or t.min() < lo_s or t.max() >= hi_s):
            bad = t[~np.isfinite(t) | (t < lo_s) | (t >= hi_s)][0]
            raise InputError(f"{path}: {what} time {bad!r} s is outside GPS weeks {_WEEK_BOUNDS[0]}-"
                             f"{_WEEK_BOUNDS[1] - 1} (damaged log)")


def _log_from_collected(collected: dict[str, list], info: LogInfo) -> GnssLog:
    iono = None
    if collected["iono"]:
        k = collected["iono"][-1]
        iono = KlobucharParams(tuple(k.alpha), tuple(k.beta))
    return GnssLog(
        obs=_obs_from_msgs(collected["obs"]),
        ephemerides=tuple(_ephemeris_from_msg(x) for x in collected["ephemeris"]),
        iono=iono,
        imu=_imu_from_msgs(collected["imu"]),
        odometry=_odometry_from_msgs(collected["odometry"]),
        truth=_truth_from_msgs(collected["truth"]),
        labels=_labels_from_msgs(collected["labels"]),
        info=info,
        precise_orbits=_precise_orbits_from_msgs(collected["precise_orbit"]),
        precise_clocks=_precise_clocks_from_msgs(collected["precise_clock"]),
    )


def iter_epochs(path: Path) -> Iterator[Epoch]:
    """Stream the observation epochs of a log in time order (constant memory)."""
    path = Path(path)
    with _open(path) as f:
        try:
            reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
            for _s, _c, _m, msg in reader.iter_decoded_messages(topics=[TOPICS["obs"]]):
                yield _obs_from_msgs([msg]).epoch(0)
        except (McapError, EOFError, ValueError, OSError) as err:
            raise InputError(f"{path}: not a readable fgo MCAP log ({type(err).__name__}: {err})") from None


class _open:
    def __init__(self, path: Path):
        self.path = path

    def __enter__(self):
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such file")
        self.f = open(self.path, "rb")
        return self.f

    def __exit__(self, *exc):
        self.f.close()


def _obs_from_msgs(msgs: list) -> ObservationTable:
    t = np.array([m.gps_week * 604800.0 + m.gps_tow_s for m in msgs], dtype=np.float64)
    counts = np.array([len(m.sat_id) for m in msgs], dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    cols = {}
    total = int(start[-1])
    for c in OBS_COLUMNS:
        # One C-level pass over the messages' repeated fields (a Python list of ~30 values
        # per epoch per column was a third of reading a 10 Hz log).
        flat = itertools.chain.from_iterable(getattr(m, c) for m in msgs)
        if c in ("sat_id", "signal"):
            cols[c] = np.fromiter(flat, dtype="<U3", count=total)
        elif c == "lli":
            cols[c] = np.fromiter(flat, dtype=np.int32, count=total)
        else:
            cols[c] = np.fromiter(flat, dtype=np.float64, count=total)
    order = np.argsort(t, kind="stable")
    table = ObservationTable(t, start, **cols)
    if np.all(order == np.arange(len(t))):
        return table
    return ObservationTable.from_epochs([table.epoch(int(i)) for i in order])


def _ephemeris_from_msg(msg) -> Ephemeris:
    kind = msg.WhichOneof("record")
    if kind == "kepler":
        k = msg.kepler
        return KeplerEphemeris(**{f.name: getattr(k, f.name) for f in fields(KeplerEphemeris)})
    if kind == "glonass":
        g = msg.glonass
        vals = {}
        for f in fields(GlonassEphemeris):
            v = getattr(g, f.name)
            vals[f.name] = tuple(v) if f.name.endswith(("_m", "_mps", "_mps2")) else v
        return GlonassEphemeris(**vals)
    raise InputError("ephemeris message holds neither a Kepler nor a GLONASS record")


def _imu_from_msgs(msgs: list) -> ImuSamples | None:
    if not msgs:
        return None
    def col(name: str) -> np.ndarray:  # one C-level pass over the repeated field (see _obs_from_msgs)
        return np.fromiter(itertools.chain.from_iterable(getattr(m, name) for m in msgs), dtype=np.float64)
    t = col("t_gps_s")
    f = np.column_stack([col("f_body_x_mps2"), col("f_body_y_mps2"), col("f_body_z_mps2")])
    w = np.column_stack([col("w_body_x_radps"), col("w_body_y_radps"), col("w_body_z_radps")])
    order = np.argsort(t, kind="stable")
    return ImuSamples(t[order], f[order], w[order])


def _odometry_from_msgs(msgs: list) -> OdometrySamples | None:
    if not msgs:
        return None
    a = np.array([(m.t_gps_s, m.speed_mps, m.yaw_rate_radps) for m in msgs], dtype=np.float64)
    a = a[np.argsort(a[:, 0], kind="stable")]
    return OdometrySamples(a[:, 0].copy(), a[:, 1].copy(), a[:, 2].copy())


def _truth_from_msgs(msgs: list) -> TruthSamples | None:
    if not msgs:
        return None
    t = np.array([m.t_gps_s for m in msgs], dtype=np.float64)
    p = np.array([list(m.p_ecef_m) for m in msgs], dtype=np.float64).reshape(-1, 3)
    v = np.array([list(m.v_ecef_mps) for m in msgs], dtype=np.float64).reshape(-1, 3)
    q = np.array([list(m.q_enu_body_wxyz) for m in msgs], dtype=np.float64).reshape(-1, 4)
    order = np.argsort(t, kind="stable")
    return TruthSamples(t[order], p[order], v[order], q[order])


def _labels_from_msgs(msgs: list) -> NlosLabels | None:
    if not msgs:
        return None
    counts = np.fromiter((len(m.sat_id) for m in msgs), dtype=np.int64, count=len(msgs))
    t = np.repeat(np.array([m.gps_week * 604800.0 + m.gps_tow_s for m in msgs], dtype=np.float64), counts)
    # One source per log. Messages of logs written before the field existed decode with their own
    # (older) schema, which has no such attribute: their source is "" (unknown).
    sources = sorted({getattr(m, "source", "") for m in msgs})
    if len(sources) > 1:
        raise InputError(f"{TOPICS['labels']}: labels of different sources in one log ({', '.join(map(repr, sources))})")
    try:
        source = LabelSource(sources[0])
    except ValueError:
        raise InputError(f"{TOPICS['labels']}: unknown label source {sources[0]!r} (known: "
                         f"{', '.join(repr(s.value) for s in LabelSource)})") from None
    return NlosLabels(
        t_gps_s=t,
        sat_id=np.fromiter(itertools.chain.from_iterable(m.sat_id for m in msgs), dtype="<U3"),
        signal=np.fromiter(itertools.chain.from_iterable(m.signal for m in msgs), dtype="<U3"),
        nlos=np.fromiter(itertools.chain.from_iterable(m.nlos for m in msgs), dtype=np.int8),
        pr_error_m=np.fromiter(itertools.chain.from_iterable(m.pr_error_m for m in msgs), dtype=np.float64),
        source=source,
    )


def _precise_grid(msgs: list, columns: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """(T,) epochs, (S,) satellites and one (T, S) NaN-filled grid per column of the messages."""
    t_msg = np.array([m.gps_week * 604800.0 + m.gps_tow_s for m in msgs], dtype=np.float64)
    counts = np.array([len(m.sat_id) for m in msgs], dtype=np.int64)
    sat_flat = np.array([s for m in msgs for s in m.sat_id], dtype="<U3")
    t_flat = np.repeat(t_msg, counts)
    t, ti = np.unique(t_flat if t_flat.size else t_msg, return_inverse=True)
    sats, si = np.unique(sat_flat, return_inverse=True)
    grids = []
    for c in columns:
        g = np.full((t.size, sats.size), np.nan)
        if sat_flat.size:
            g[ti.reshape(-1), si] = np.array([v for m in msgs for v in getattr(m, c)], dtype=np.float64)
        grids.append(g)
    return t, sats, grids


def _precise_orbits_from_msgs(msgs: list) -> PreciseOrbits | None:
    if not msgs:
        return None
    if any(not (len(m.sat_id) == len(m.x_ecef_m) == len(m.y_ecef_m) == len(m.z_ecef_m) == len(m.clk_s))
           for m in msgs):
        raise InputError(f"{TOPICS['precise_orbit']}: message columns of different lengths")
    t, sats, (x, y, z, clk) = _precise_grid(msgs, ("x_ecef_m", "y_ecef_m", "z_ecef_m", "clk_s"))
    return PreciseOrbits(t, sats, np.stack([x, y, z], axis=2), clk)


def _precise_clocks_from_msgs(msgs: list) -> PreciseClocks | None:
    if not msgs:
        return None
    if any(len(m.sat_id) != len(m.clk_s) for m in msgs):
        raise InputError(f"{TOPICS['precise_clock']}: message columns of different lengths")
    t, sats, (clk,) = _precise_grid(msgs, ("clk_s",))
    return PreciseClocks(t, sats, clk)
