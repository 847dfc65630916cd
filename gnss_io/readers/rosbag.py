"""ROS bags -> observations, broadcast ephemerides, IMU samples and a reference trajectory.

Reads ROS 1 bags (``.bag``) and ROS 2 bags (a folder with ``metadata.yaml``, or one ``.mcap``
or sqlite3 ``.db3`` storage file) with the pure-Python `rosbags` library; the message
definitions a bag carries are used, and :func:`rosbag_typestore` supplies them for ROS 2 bags
that carry none.

Topics are chosen by message type (:data:`MESSAGE_TYPES`); ``topics={"imu": "/imu/data"}``
(``fgo-convert rosbag --topic imu=/imu/data``) picks one of several topics of a type:

=============  =====================================  =======================================
kind           message type                           becomes
=============  =====================================  =======================================
``rawx``       ``ublox_msgs/msg/RxmRAWX``             observations (the UBX reader's decoding)
``sfrbx``      ``ublox_msgs/msg/RxmSFRBX``            ephemerides, ionosphere (navbits decoder)
``gnss_meas``  ``gnss_comm/msg/GnssMeasMsg``          observations (GVINS-style data sets)
``gnss_ephem`` ``gnss_comm/msg/GnssEphemMsg``         GPS/Galileo/BeiDou ephemerides
``glo_ephem``  ``gnss_comm/msg/GnssGloEphemMsg``      GLONASS ephemerides
``iono``       ``gnss_comm/msg/StampedFloat64Array``  Klobuchar alpha0-3, beta0-3 (GVINS iono_params)
``imu``        ``sensor_msgs/msg/Imu``                IMU samples (m/s², rad/s), mounted
``fix``        ``sensor_msgs/msg/NavSatFix``          reference (antenna; fixes with status ≥ 0)
=============  =====================================  =======================================

u-blox messages are turned into the records of the UBX reader (RAWX -> the arrays of
:func:`gnss_io.readers.ubx.decode_rawx_payloads`, SFRBX fields -> the SFRBX payload) and go
through :func:`gnss_io.readers.ubx.contents_from_records`: one decoding of observations and
navigation words for UBX files and bags. RAWX and Imu messages of the standard definitions
are cut from their serialised bytes (RAWX straight into UBX payloads), not deserialised: the
134-s walk (23k messages) reads in ~1 s instead of ~5 s; other definitions go field by field.
Field names are matched case- and underscore-insensitively, so the ROS 1 ``ublox_msgs``
(``rcvTOW``, ``gnssId``) and its ROS 2 port (``rcv_tow``, ``gnss_id``) read alike; definitions
without ``sigId``/``version`` (older drivers) are RAWX version 0. A SFRBX message's receive time is that of the last RAWX message
recorded before it (as in a UBX stream).

Times (converted once, here):

* ``sensor_msgs`` header stamps are ROS time, i.e. UTC (Unix seconds): GPS time =
  stamp − 315964800 s + (GPS − UTC), with the receiver's leap seconds (RAWX ``leapS`` where
  valid) or else :func:`gnss_io.types.gps_minus_utc_s` at the stamp's date.
* RAWX ``week``/``rcvTOW`` and gnss_comm ``GnssTimeMsg`` (``week``, ``tow``) are GPS time
  (gnss_comm keeps every system's times in GPST, BeiDou included).
* NavSatFix ``altitude`` is above the WGS-84 ellipsoid (the message's definition); fixes
  with ``status.status < 0`` (no fix) or non-finite coordinates are dropped.

gnss_comm definitions: the ``.msg`` texts in :data:`GNSS_COMM_MSGS` are written from
knowledge of the gnss_comm package (HKUST-Aerial-Robotics, used by GVINS), not copied from
its sources (no access to them here); so are the satellite numbering of its ``sat`` fields
(:data:`GNSS_COMM_PRN_RANGES`, RTKLIB-style, GPS/GLONASS/Galileo/BeiDou) and the ``code``
values (RTKLIB ``obscodes``). A bag's own definitions are used when it carries them; if a
real GVINS bag disagrees with the numbering, satellites are misnamed - check ``sat`` ranges.
gnss_comm carries no lock time: ``lock_s`` is NaN for those observations.
"""

from __future__ import annotations

import logging
import re
import struct
from dataclasses import dataclass
from functools import lru_cache
from operator import attrgetter
from pathlib import Path
from typing import Mapping

import numpy as np
import pymap3d
from numpy.typing import NDArray

from plumbing.errors import InputError
from gnss_io.readers.imu import ACCEL_MEDIAN_BOUNDS_MPS2
from gnss_io.readers.ubx import RAWX_HEAD_DTYPE, RAWX_MEAS_DTYPE, contents_from_records, decode_rawx_payloads
from gnss_io.types import (
    GPS_UNIX_OFFSET_S,
    Ephemeris,
    GlonassEphemeris,
    ImuMounting,
    ImuSamples,
    KeplerEphemeris,
    KlobucharParams,
    ObservationTable,
    TruthSamples,
    gps_minus_utc_s,
    gps_seconds,
)

__all__ = ["MESSAGE_TYPES", "UBLOX_MSGS", "GNSS_COMM_MSGS", "GNSS_COMM_PRN_RANGES", "RTKLIB_OBS_CODES",
           "RosbagContents", "rosbag_typestore", "read_rosbag"]

logger = logging.getLogger(__name__)

#: kind (``--topic KIND=NAME``) -> message type the topic must carry
MESSAGE_TYPES: dict[str, str] = {
    "rawx": "ublox_msgs/msg/RxmRAWX",
    "sfrbx": "ublox_msgs/msg/RxmSFRBX",
    "gnss_meas": "gnss_comm/msg/GnssMeasMsg",
    "gnss_ephem": "gnss_comm/msg/GnssEphemMsg",
    "glo_ephem": "gnss_comm/msg/GnssGloEphemMsg",
    "iono": "gnss_comm/msg/StampedFloat64Array",
    "imu": "sensor_msgs/msg/Imu",
    "fix": "sensor_msgs/msg/NavSatFix",
}

#: ``ublox_msgs`` definitions (KumarRobotics/ublox), ROS version -> type -> .msg text: ROS 1 here,
#: ROS 2 (snake_case) derived below
UBLOX_MSGS: dict[int, dict[str, str]] = {
    1: {
        "ublox_msgs/msg/RxmRAWX_Meas": """
float64 prMes
float64 cpMes
float32 doMes
uint8 gnssId
uint8 svId
uint8 sigId
uint8 freqId
uint16 locktime
uint8 cno
uint8 prStdev
uint8 cpStdev
uint8 doStdev
uint8 trkStat
uint8 reserved3
""",
        "ublox_msgs/msg/RxmRAWX": """
uint8 CLASS_ID = 2
uint8 MESSAGE_ID = 21
float64 rcvTOW
uint16 week
int8 leapS
uint8 numMeas
uint8 recStat
uint8 version
uint8[2] reserved1
ublox_msgs/RxmRAWX_Meas[] meas
""",
        "ublox_msgs/msg/RxmSFRBX": """
uint8 CLASS_ID = 2
uint8 MESSAGE_ID = 19
uint8 gnssId
uint8 svId
uint8 sigId
uint8 freqId
uint8 numWords
uint8 chn
uint8 version
uint8 reserved1
uint32[] dwrd
""",
    },
}


def _snake_case_fields(text: str) -> str:
    """ROS 1 camelCase field names -> snake_case (``rcvTOW`` -> ``rcv_tow``); types and constants kept."""
    lines = []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 2:  # "type name"; constants read "type NAME = value"
            parts[1] = re.sub(r"(?<=[a-z])(?=[A-Z])", "_", parts[1]).lower()
        lines.append(" ".join(parts))
    return "\n".join(lines).replace("RxmRAWX_Meas", "RxmRAWXMeas")


# The ROS 2 port of ublox_msgs: the same fields in snake_case (ROS 2 requires it), RxmRAWXMeas.
UBLOX_MSGS[2] = {name.replace("RxmRAWX_Meas", "RxmRAWXMeas"): _snake_case_fields(text)
                 for name, text in UBLOX_MSGS[1].items()}

#: gnss_comm definitions (see the module docstring: from knowledge of the package, not its files)
GNSS_COMM_MSGS: dict[str, str] = {
    "gnss_comm/msg/GnssTimeMsg": """
uint32 week
float64 tow
""",
    "gnss_comm/msg/GnssObsMsg": """
gnss_comm/GnssTimeMsg time
uint32 sat
float64[] freqs
float64[] CN0
uint8[] LLI
uint8[] code
float64[] psr
float64[] psr_std
float64[] cp
float64[] cp_std
float64[] dopp
float64[] dopp_std
uint8[] status
""",
    "gnss_comm/msg/GnssMeasMsg": """
gnss_comm/GnssObsMsg[] meas
""",
    "gnss_comm/msg/StampedFloat64Array": """
std_msgs/Header header
float64[] data
""",
    "gnss_comm/msg/GnssEphemMsg": """
uint32 sat
gnss_comm/GnssTimeMsg ttr
gnss_comm/GnssTimeMsg toe
gnss_comm/GnssTimeMsg toc
float64 toe_tow
uint32 week
uint32 iode
uint32 iodc
uint32 health
uint32 code
float64 ura
float64 A
float64 e
float64 i0
float64 omg
float64 OMG0
float64 M0
float64 delta_n
float64 OMG_dot
float64 i_dot
float64 cuc
float64 cus
float64 crc
float64 crs
float64 cic
float64 cis
float64 af0
float64 af1
float64 af2
float64 tgd0
float64 tgd1
""",
    "gnss_comm/msg/GnssGloEphemMsg": """
uint32 sat
gnss_comm/GnssTimeMsg ttr
gnss_comm/GnssTimeMsg toe
int32 freqo
uint32 iode
uint32 health
uint32 age
float64 ura
float64 pos_x
float64 pos_y
float64 pos_z
float64 vel_x
float64 vel_y
float64 vel_z
float64 acc_x
float64 acc_y
float64 acc_z
float64 tau_n
float64 gamma
float64 delta_tau_n
""",
}

#: gnss_comm ``sat`` numbering: system letter and number of PRNs, in order (sat = offset + prn)
GNSS_COMM_PRN_RANGES: tuple[tuple[str, int], ...] = (("G", 32), ("R", 27), ("E", 36), ("C", 63))

#: RTKLIB observation code index (gnss_comm ``code``) -> RINEX 3 signal (band + attribute)
RTKLIB_OBS_CODES: tuple[str, ...] = (
    "", "1C", "1P", "1W", "1Y", "1M", "1N", "1S", "1L", "1E",
    "1A", "1B", "1X", "1Z", "2C", "2D", "2S", "2L", "2X", "2P",
    "2W", "2Y", "2M", "2N", "5I", "5Q", "5X", "7I", "7Q", "7X",
    "6A", "6B", "6C", "6X", "6Z", "6S", "6L", "8L", "8Q", "8X",
    "2I", "2Q", "6I", "6Q", "3I", "3Q", "3X", "1I", "1Q", "5A",
    "5B", "5C", "9A", "9B", "9C", "9X", "1D", "5D", "5P", "5Z",
    "6E", "7D", "7P", "7Z", "8D", "8P", "4A", "4B", "4X",
)

#: Signal for a gnss_comm observation without a known code: (system, carrier Hz) -> RINEX signal
_BAND_SIGNALS: dict[tuple[str, float], str] = {
    ("G", 1575.42e6): "1C", ("G", 1227.60e6): "2L", ("G", 1176.45e6): "5Q",
    ("E", 1575.42e6): "1C", ("E", 1176.45e6): "5Q", ("E", 1207.14e6): "7Q", ("E", 1278.75e6): "6C",
    ("C", 1561.098e6): "2I", ("C", 1207.14e6): "7I", ("C", 1268.52e6): "6I", ("C", 1575.42e6): "1P",
    ("C", 1176.45e6): "5P",
}

_NS = 1_000_000_000


@dataclass(frozen=True)
class RosbagContents:
    """Everything read from one bag (times in GPS seconds, positions ECEF metres).

    ``imu`` is in the FLU body frame (``mounting.R_body_imu`` applied), ``truth`` the NavSatFix
    antenna positions; either is None when the bag has no such topic. ``topics`` maps each
    kind read to its topic name. ``leap_seconds`` is GPS − UTC as the receiver gave it, −1 if not.
    """

    obs: ObservationTable
    ephemerides: tuple[Ephemeris, ...]
    iono: KlobucharParams | None
    leap_seconds: int
    imu: ImuSamples | None
    truth: TruthSamples | None
    topics: dict[str, str]
    receiver: str


@lru_cache(maxsize=2)
def rosbag_typestore(ros_version: int = 2):
    """rosbags typestore (ROS 1 Noetic or ROS 2 Humble) with the u-blox and gnss_comm types added."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros_version == 1 else Stores.ROS2_HUMBLE)
    types = {}
    for name, text in {**UBLOX_MSGS[ros_version], **GNSS_COMM_MSGS}.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def read_rosbag(path: Path, *, topics: Mapping[str, str] | None = None,
                mounting: ImuMounting = ImuMounting()) -> RosbagContents:
    """Read a ROS 1 or ROS 2 bag (see the module docstring for types, topics and times).

    Parameters
    ----------
    path : ``.bag`` file, ROS 2 bag folder, or ``.mcap`` / ``.db3`` storage file.
    topics : kind -> topic name overrides (kinds of :data:`MESSAGE_TYPES`).
    mounting : IMU mounting; ``R_body_imu`` rotates the Imu message's axes into the FLU body.

    Raises
    ------
    InputError : not a readable bag (missing, damaged or cut short), an override naming an
        unknown kind or a topic the bag lacks or of another type, several candidate topics of
        one kind without an override, no GNSS observations (RxmRAWX / GnssMeasMsg), or
        observations the UBX path refuses (see :func:`gnss_io.readers.ubx.contents_from_records`).
    """
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.rosbag1 import ReaderError as Ros1ReaderError
    from rosbags.rosbag2 import ReaderError as Ros2ReaderError
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    # what a damaged or cut bag raises: rosbags' errors, and short or garbled records
    unreadable = (AnyReaderError, Ros1ReaderError, Ros2ReaderError, SerdeError, TypesysError, struct.error,
                  EOFError, OSError, ValueError, IndexError)
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    try:
        with AnyReader([path], default_typestore=rosbag_typestore(2)) as reader:
            chosen = _choose_topics(path, reader.connections, dict(topics or {}))
            by_topic = {topic: kind for kind, topic in chosen.items()}
            conns = [c for c in reader.connections if c.topic in by_topic]
            records: dict[str, list] = {kind: [] for kind in chosen}
            # messages of the standard layouts are cut from their bytes, not deserialised (~5x faster)
            rawx_bytes = _layout(reader.typestore, MESSAGE_TYPES["rawx"]) == _layout(rosbag_typestore(1),
                                                                                    MESSAGE_TYPES["rawx"])
            standard = rosbag_typestore(2 if reader.is2 else 1)
            imu_bytes = _layout(reader.typestore, MESSAGE_TYPES["imu"]) == _layout(standard, MESSAGE_TYPES["imu"])
            n_rawx = 0
            for conn, _t_ns, raw in reader.messages(connections=conns):
                kind = by_topic[conn.topic]
                if kind == "rawx" and rawx_bytes:
                    records[kind].append(_rawx_payload(raw, cdr=reader.is2))
                    n_rawx += 1
                    continue
                if kind == "imu" and imu_bytes:
                    records[kind].append(bytes(raw))
                    continue
                msg = reader.deserialize(raw, conn.msgtype)
                if kind == "sfrbx":
                    records[kind].append((n_rawx, msg))
                else:
                    records[kind].append(msg)
                    n_rawx += kind == "rawx"
    except unreadable as err:
        text = " ".join(str(err).split()) or type(err).__name__
        raise InputError(f"{path}: not a readable ROS bag ({text}); damaged or cut short?") from None

    try:
        return _contents(path, records, chosen, rawx_bytes=rawx_bytes, imu_bytes=imu_bytes, cdr=reader.is2,
                         mounting=mounting)
    except AttributeError as err:  # a definition without a field read here (another version of its package)
        raise InputError(f"{path}: a message lacks a field this reader needs ({err}); its package defines it "
                         "otherwise than gnss_io.readers.rosbag expects") from None


def _contents(path: Path, records: dict[str, list], chosen: dict[str, str], *, rawx_bytes: bool, imu_bytes: bool,
              cdr: bool, mounting: ImuMounting) -> RosbagContents:
    """The messages read, per kind -> RosbagContents (see :func:`read_rosbag`)."""
    source = "rawx" if "rawx" in chosen else "gnss_meas"
    if not records[source]:
        raise InputError(f"{path}: the observation topic {chosen[source]} holds no messages")
    if source == "rawx":
        head, meas = (decode_rawx_payloads(records["rawx"]) if rawx_bytes else _rawx_records(records["rawx"], path))
        if head.shape[0] < len(records["rawx"]):
            logger.warning("%s: %d RxmRAWX messages whose numMeas disagrees with their measurements skipped",
                           path.name, len(records["rawx"]) - head.shape[0])
        ubx = contents_from_records(head, meas, [(n, _sfrbx_payload(m)) for n, m in records.get("sfrbx", [])], [],
                                    path=path)
        obs, ephemerides, iono, leap, receiver = ubx.obs, list(ubx.ephemerides), ubx.iono, ubx.leap_seconds, "u-blox"
    else:
        obs = _gnss_comm_observations(records["gnss_meas"], path)
        ephemerides, iono, leap, receiver = [], None, -1, "gnss_comm"
    ephemerides += [_kepler_record(m, path) for m in records.get("gnss_ephem", [])]
    ephemerides += [_glonass_record(m, path) for m in records.get("glo_ephem", [])]
    if records.get("iono"):
        iono = iono or _klobuchar(records["iono"][-1], path)
    imu = None
    if records.get("imu"):
        arrays = (_imu_from_bytes(records["imu"], cdr=cdr, path=path) if imu_bytes
                  else _imu_from_messages(records["imu"]))
        imu = _imu_samples(*arrays, path=path, mounting=mounting, leap_seconds=leap)
    truth = _fix_samples(records["fix"], path, leap) if records.get("fix") else None
    logger.info("%s: %d epochs, %d observations, %d ephemerides; topics %s", path.name, obs.n_epochs, obs.n_obs,
                len(ephemerides), chosen)
    return RosbagContents(obs=obs, ephemerides=tuple(ephemerides), iono=iono, leap_seconds=leap, imu=imu,
                          truth=truth, topics=chosen, receiver=f"{receiver} (ROS bag)")


# --------------------------------------------------------------------------- topics

def _choose_topics(path: Path, connections, overrides: dict[str, str]) -> dict[str, str]:
    """kind -> topic: the overrides (checked) plus, for other kinds, the one topic of the type."""
    types = {c.topic: c.msgtype for c in connections}
    listing = ", ".join(f"{t} ({m})" for t, m in sorted(types.items())) or "none"
    chosen = {}
    for kind, topic in overrides.items():
        if kind not in MESSAGE_TYPES:
            raise InputError(f"--topic {kind}={topic}: unknown kind {kind!r} (kinds: {', '.join(MESSAGE_TYPES)})")
        if topic not in types:
            raise InputError(f"{path}: --topic {kind}={topic}: no such topic in the bag (topics: {listing})")
        if types[topic] != MESSAGE_TYPES[kind]:
            raise InputError(f"{path}: --topic {kind}={topic}: the topic carries {types[topic]}, "
                             f"not {MESSAGE_TYPES[kind]}")
        chosen[kind] = topic
    for kind, msgtype in MESSAGE_TYPES.items():
        if kind in chosen:
            continue
        candidates = sorted(t for t, m in types.items() if m == msgtype)
        if len(candidates) > 1:
            raise InputError(f"{path}: several {msgtype} topics ({', '.join(candidates)}): choose one with "
                             f"--topic {kind}=NAME")
        if candidates:
            chosen[kind] = candidates[0]
    if "rawx" in chosen and "gnss_meas" in chosen:
        if "gnss_meas" in overrides and "rawx" not in overrides:
            del chosen["rawx"]
        else:
            logger.warning("%s: both RxmRAWX (%s) and GnssMeasMsg (%s) observations: using RxmRAWX "
                           "(--topic gnss_meas=NAME for the other)", path.name, chosen["rawx"], chosen["gnss_meas"])
            del chosen["gnss_meas"]
    if "rawx" not in chosen and "gnss_meas" not in chosen:
        raise InputError(f"{path}: no GNSS observations ({MESSAGE_TYPES['rawx']} or {MESSAGE_TYPES['gnss_meas']}) "
                         f"in the bag (topics: {listing})")
    if "rawx" not in chosen:
        chosen.pop("sfrbx", None)  # navigation words without the u-blox observations they go with
    return chosen


def _fields(msg, *wanted: str) -> list[str | None]:
    """Attribute names of ``msg`` for field names compared without case and underscores
    (``rcvTOW`` = ``rcv_tow``; None if absent); an entry may list alternatives as ``a|b``."""
    have = {name.replace("_", "").lower(): name for name in msg.__dataclass_fields__}
    return [next((have[a] for a in w.split("|") if a in have), None) for w in wanted]


# --------------------------------------------------------------------------- u-blox

_RAWX_MEAS_FIELDS = ("prmes", "cpmes", "domes", "gnssid", "svid", "sigid", "freqid", "locktime", "cno",
                     "prstdev", "cpstdev", "dostdev", "trkstat")  # the order of RAWX_MEAS_DTYPE


def _layout(store, typename: str) -> list | None:
    """The fields and types of ``typename`` as ``store`` defines them (names without case and
    underscores, nested types by their fields); None if the store lacks the type."""
    if typename not in store.fielddefs:
        return None
    out = []
    for name, (node, detail) in store.fielddefs[typename][1]:
        if node == 2:  # a nested message
            detail = _layout(store, detail)
        elif node in (3, 4) and detail[0][0] == 2:  # an array / a sequence of messages
            detail = (_layout(store, detail[0][1]), detail[1])
        out.append((name.replace("_", "").lower(), int(node), detail))
    return out


def _rawx_payload(raw: bytes | memoryview, *, cdr: bool) -> bytes:
    """A serialised RxmRAWX of the standard layout -> its UBX-RXM-RAWX payload, without decoding.

    The message's 16 header bytes and 32-byte measurement blocks are the UBX payload's, field for
    field and little-endian; ROS 1 puts a uint32 count between them, CDR (ROS 2) a 4-byte
    encapsulation header before, the count and 4 bytes of padding (8-byte alignment) between; the
    length, 28 + 32·n, needs no end padding."""
    raw = bytes(raw)
    if not cdr:
        return raw[:16] + raw[20:]
    if raw[1] != 1:  # the encapsulation: 0x0001 = little-endian CDR (every ROS 2 writer's default)
        raise ValueError("big-endian CDR RxmRAWX messages are not supported")
    return raw[4:20] + raw[28:]


def _rawx_records(msgs: list, path: Path) -> tuple[NDArray, NDArray]:
    """RxmRAWX messages of another definition (field names, no sigId) -> the records
    decode_rawx_payloads returns, field by field."""
    """RxmRAWX messages -> (header records, measurement records) as decode_rawx_payloads returns."""
    head_names = _fields(msgs[0], "rcvtow", "week", "leaps", "recstat", "version")
    first = next((m.meas[0] for m in msgs if m.meas), None)
    meas_names = _fields(first, *_RAWX_MEAS_FIELDS) if first is not None else list(_RAWX_MEAS_FIELDS)
    missing = [w for w, n in zip(("rcvTOW", "week", "leapS", "recStat"), head_names) if n is None]
    missing += [w for w, n in zip(RAWX_MEAS_DTYPE.names, meas_names) if n is None and w != "sigId"]
    if missing:
        raise InputError(f"{path}: the bag's RxmRAWX definition lacks the fields {', '.join(missing)}")
    head = np.zeros(len(msgs), dtype=RAWX_HEAD_DTYPE)
    values = np.array([attrgetter(*head_names[:4])(m) for m in msgs],
                      dtype=[(n, RAWX_HEAD_DTYPE[n]) for n in ("rcvTow", "week", "leapS", "recStat")])
    for n in values.dtype.names:
        head[n] = values[n]
    counts = np.array([len(m.meas) for m in msgs], dtype=np.int64)
    head["numMeas"] = np.minimum(counts, 255)
    # definitions without sigId (older drivers) are RAWX version 0: no signal ids, every row L1
    has_sig = meas_names[5] is not None
    version = head_names[4]
    head["version"] = [getattr(m, version) for m in msgs] if version is not None else int(has_sig)
    present = [(dst, src) for dst, src in zip(RAWX_MEAS_DTYPE.names, meas_names) if src is not None]
    get = attrgetter(*[src for _, src in present])
    rows = np.array([get(x) for m in msgs for x in m.meas], dtype=[(d, RAWX_MEAS_DTYPE[d]) for d, _ in present])
    meas = np.zeros(rows.shape[0], dtype=RAWX_MEAS_DTYPE.descr + [("epoch", "<i8")])
    for d, _ in present:
        meas[d] = rows[d]
    meas["epoch"] = np.repeat(np.arange(len(msgs), dtype=np.int64), counts)
    return head, meas


def _sfrbx_payload(msg) -> bytes:
    """RxmSFRBX message -> the UBX-RXM-SFRBX payload (8 header bytes + little-endian words)."""
    gnss, sv, sig, freq, version = _fields(msg, "gnssid", "svid", "sigid|reserved0", "freqid", "version")
    words = np.asarray(msg.dwrd, dtype="<u4")
    # a missing gnssId/svId/freqId is an AttributeError naming it (read_rosbag's error line)
    head = struct.pack("<8B", getattr(msg, gnss or "gnssId"), getattr(msg, sv or "svId"),
                       getattr(msg, sig) if sig else 0, getattr(msg, freq or "freqId"), words.size, 0,
                       getattr(msg, version) if version else 0, 0)
    return head + words.tobytes()


# --------------------------------------------------------------------------- gnss_comm

def _gnss_comm_sat_ids(sat: NDArray) -> NDArray:
    """gnss_comm ``sat`` numbers -> ``G01``-style ids ('' where out of range)."""
    sat = np.asarray(sat, dtype=np.int64)
    out = np.full(sat.shape, "", dtype="<U3")
    offset = 0
    for letter, n in GNSS_COMM_PRN_RANGES:
        inside = (sat > offset) & (sat <= offset + n)
        if inside.any():
            out[inside] = np.char.add(letter, np.char.zfill((sat[inside] - offset).astype("<U2"), 2))
        offset += n
    return out


def _time_s(t) -> float:
    """gnss_comm GnssTimeMsg (GPS week, time of week) -> GPS seconds."""
    return float(gps_seconds(int(t.week), float(t.tow)))


def _gnss_comm_observations(msgs: list, path: Path) -> ObservationTable:
    """GnssMeasMsg messages (one epoch each) -> ObservationTable, rows by epoch, satellite, signal.

    Per satellite the message holds one entry per frequency; entries with no pseudorange (0)
    are empty slots. Carrier phase 0 = not tracked (NaN). ``status`` bit 0 (if the definition
    has it) = pseudorange valid, bit 1 = carrier phase valid, as u-blox trkStat."""
    msgs = [m for m in msgs if m.meas]
    if not msgs:
        raise InputError(f"{path}: the GnssMeasMsg messages hold no observation")
    has_status = "status" in msgs[0].meas[0].__dataclass_fields__
    epoch_t = np.array([_time_s(m.meas[0].time) for m in msgs])
    cols = {k: [] for k in ("epoch", "sat", "freqs", "CN0", "LLI", "code", "psr", "psr_std", "cp", "cp_std",
                            "dopp", "dopp_std", "status")}
    for i, m in enumerate(msgs):
        for o in m.meas:
            n = len(o.psr)
            cols["epoch"].append(np.full(n, i))
            cols["sat"].append(np.full(n, o.sat))
            for k in ("freqs", "CN0", "LLI", "code", "psr", "psr_std", "cp", "cp_std", "dopp", "dopp_std"):
                cols[k].append(np.asarray(getattr(o, k), dtype=np.float64)[:n])
            cols["status"].append(np.asarray(o.status, dtype=np.float64)[:n] if has_status else np.full(n, 3.0))
    c = {k: np.concatenate(v) for k, v in cols.items()}
    epoch = c["epoch"].astype(np.int64)
    sat_id = _gnss_comm_sat_ids(c["sat"])
    code = c["code"].astype(np.int64)
    table = np.array(RTKLIB_OBS_CODES, dtype="<U3")
    signal = np.where((code > 0) & (code < table.size), table[np.clip(code, 0, table.size - 1)], "")
    system = sat_id.astype("<U1")
    # no (known) code: the signal from the carrier, looked up per distinct (system, carrier) pair
    band = np.flatnonzero(signal == "")
    pairs, inverse = np.unique(np.char.add(system[band], np.round(c["freqs"][band] * 1e-3).astype(np.int64)
                                           .astype("<U12")), return_inverse=True)
    by_pair = np.array([_BAND_SIGNALS.get((p[0], float(p[1:]) * 1e3), "") for p in pairs], dtype="<U3")
    signal = signal.astype("<U3")
    signal[band] = by_pair[inverse] if band.size else signal[band]
    glo = (system == "R") & (signal == "")  # GLONASS FDMA: G1 1598-1606 MHz, G2 1243-1249 MHz
    signal[glo & (c["freqs"] > 1.5e9)] = "1C"
    signal[glo & (c["freqs"] > 1.2e9) & (c["freqs"] < 1.5e9)] = "2C"
    status = c["status"].astype(np.int64)
    keep = (c["psr"] > 0) & ((status & 1) != 0)
    unknown = keep & ((sat_id == "") | (signal == ""))
    if unknown.any():
        logger.warning("%s: %d gnss_comm observations of unknown satellite or signal dropped", path.name,
                       int(unknown.sum()))
    keep &= ~unknown
    if not keep.any():
        raise InputError(f"{path}: the GnssMeasMsg messages hold no valid pseudorange")
    if np.any(np.diff(epoch_t) <= 0):
        i = int(np.flatnonzero(np.diff(epoch_t) <= 0)[0])
        raise InputError(f"{path}: GnssMeasMsg epochs do not increase in time (message {i + 2}: "
                         f"{np.diff(epoch_t)[i]:+.3f} s)")
    idx = np.flatnonzero(keep)
    idx = idx[np.lexsort((signal[idx], sat_id[idx], epoch[idx]))]
    counts = np.bincount(epoch[idx], minlength=len(msgs))
    cp_ok = (c["cp"][idx] != 0) & ((status[idx] & 2) != 0)
    return ObservationTable(
        epoch_t_gps_s=epoch_t,
        epoch_start=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        sat_id=sat_id[idx], signal=signal[idx], freq_hz=c["freqs"][idx], pr_m=c["psr"][idx],
        cp_cyc=np.where(cp_ok, c["cp"][idx], np.nan), doppler_hz=c["dopp"][idx], cn0_dbhz=c["CN0"][idx],
        pr_std_m=c["psr_std"][idx], cp_std_cyc=c["cp_std"][idx], doppler_std_hz=c["dopp_std"][idx],
        lock_s=np.full(idx.size, np.nan), lli=c["LLI"][idx].astype(np.int32) & 3)


def _kepler_record(m, path: Path) -> KeplerEphemeris:
    """GnssEphemMsg -> KeplerEphemeris (``A`` is the semi-major axis in m; TGD: GPS/BeiDou
    ``tgd0`` (TGD, TGD1), Galileo ``tgd1`` (BGD E1/E5b), as RTKLIB's tgd[])."""
    sat_id = str(_gnss_comm_sat_ids(np.array([m.sat]))[0])
    if sat_id[:1] not in ("G", "E", "C"):
        raise InputError(f"{path}: GnssEphemMsg of satellite number {m.sat}: not a GPS, Galileo or BeiDou "
                         "satellite")
    return KeplerEphemeris(
        sat_id=sat_id, toc_gps_s=_time_s(m.toc), toe_gps_s=_time_s(m.toe), af0_s=m.af0, af1_sps=m.af1,
        af2_sps2=m.af2, sqrt_a_sqrtm=float(np.sqrt(m.A)), e=m.e, i0_rad=m.i0, omega0_rad=m.OMG0, omega_rad=m.omg,
        m0_rad=m.M0, delta_n_radps=m.delta_n, idot_radps=m.i_dot, omega_dot_radps=m.OMG_dot, cuc_rad=m.cuc,
        cus_rad=m.cus, crc_m=m.crc, crs_m=m.crs, cic_rad=m.cic, cis_rad=m.cis,
        tgd_s=m.tgd1 if sat_id[0] == "E" else m.tgd0, iode=int(m.iode), health=int(m.health), ura_m=m.ura)


def _glonass_record(m, path: Path) -> GlonassEphemeris:
    """GnssGloEphemMsg -> GlonassEphemeris (clock: −τn + γn·(t − toe), as RINEX)."""
    sat_id = str(_gnss_comm_sat_ids(np.array([m.sat]))[0])
    if sat_id[:1] != "R":
        raise InputError(f"{path}: GnssGloEphemMsg of satellite number {m.sat}: not a GLONASS satellite")
    return GlonassEphemeris(
        sat_id=sat_id, toe_gps_s=_time_s(m.toe), p_ecef_m=(m.pos_x, m.pos_y, m.pos_z),
        v_ecef_mps=(m.vel_x, m.vel_y, m.vel_z), a_ecef_mps2=(m.acc_x, m.acc_y, m.acc_z), clk_bias_s=-m.tau_n,
        clk_rel_freq=m.gamma, freq_slot=int(m.freqo), health=int(m.health))


def _klobuchar(m, path: Path) -> KlobucharParams:
    """StampedFloat64Array of GVINS' ``iono_params``: GPS alpha0-3 (s, s/sc, ...), beta0-3 (s, ...)."""
    v = np.asarray(m.data, dtype=np.float64)
    if v.size != 8 or not np.isfinite(v).all():
        raise InputError(f"{path}: the ionosphere message holds {v.size} values; 8 finite ones (Klobuchar "
                         "alpha0-3, beta0-3) expected")
    return KlobucharParams(alpha=tuple(float(x) for x in v[:4]), beta=tuple(float(x) for x in v[4:]))


# --------------------------------------------------------------------------- sensor_msgs

def _stamps_gps_s(sec: NDArray, nsec: NDArray, leap_seconds: int) -> NDArray:
    """Header stamps (ROS time = UTC; whole seconds, nanoseconds) -> GPS seconds; the integer
    seconds are shifted before the float is formed, so no precision is lost."""
    sec = np.asarray(sec, dtype=np.int64)
    if leap_seconds >= 0:
        leap = np.full(sec.shape, leap_seconds, dtype=np.int64)
    else:
        leap = gps_minus_utc_s(sec.astype("datetime64[s]"))
    return (sec - int(GPS_UNIX_OFFSET_S) + leap).astype(np.float64) + np.asarray(nsec, dtype=np.int64) * 1e-9


def _header_stamps(msgs: list) -> tuple[NDArray, NDArray]:
    return (np.array([m.header.stamp.sec for m in msgs], dtype=np.int64),
            np.array([m.header.stamp.nanosec for m in msgs], dtype=np.int64))


def _sorted_unique(t: NDArray, path: Path, what: str) -> NDArray[np.int64]:
    """Indices that put ``t`` in time order without duplicate stamps (dropped with a warning)."""
    order = np.argsort(t, kind="stable")
    dup = np.concatenate([[False], np.diff(t[order]) == 0])
    if dup.any():
        logger.warning("%s: %d duplicate %s stamps dropped", path.name, int(dup.sum()), what)
    return order[~dup]


#: sensor_msgs/Imu ends in 37 float64: orientation (4), its covariance (9), angular_velocity (3),
#: covariance (9), linear_acceleration (3), covariance (9); any padding comes before them
_IMU_TAIL_BYTES = 37 * 8


def _imu_from_bytes(raws: list[bytes], *, cdr: bool, path: Path) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Serialised Imu messages of the standard layout -> (stamp s, stamp ns, accel (N, 3), gyro (N, 3)).

    The stamp sits at bytes 4-12 in both serialisations (after ROS 1's ``seq``, after CDR's
    encapsulation header); the 37 doubles end the message (little-endian in both; they end on an
    8-byte boundary, so CDR adds no end padding)."""
    if cdr and any(r[1] != 1 for r in raws):
        raise InputError(f"{path}: big-endian CDR Imu messages are not supported")
    stamp = np.frombuffer(b"".join(r[4:12] for r in raws), dtype=[("sec", "<i4"), ("nsec", "<u4")])
    tail = np.frombuffer(b"".join(r[-_IMU_TAIL_BYTES:] for r in raws), dtype="<f8").reshape(-1, 37)
    return stamp["sec"], stamp["nsec"], tail[:, 25:28], tail[:, 13:16]


def _imu_from_messages(msgs: list) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Deserialised Imu messages -> (stamp s, stamp ns, accel (N, 3), gyro (N, 3))."""
    sec, nsec = _header_stamps(msgs)
    acc = np.array([(m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z) for m in msgs])
    gyr = np.array([(m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z) for m in msgs])
    return sec, nsec, acc, gyr


def _imu_samples(sec: NDArray, nsec: NDArray, acc: NDArray, gyr: NDArray, *, path: Path, mounting: ImuMounting,
                 leap_seconds: int) -> ImuSamples:
    """Imu stamps and readings (linear_acceleration m/s², angular_velocity rad/s, REP 103) ->
    ImuSamples in the FLU body (``mounting.R_body_imu`` applied), in time order."""
    t = _stamps_gps_s(sec, nsec, leap_seconds)
    if not (np.isfinite(acc).all() and np.isfinite(gyr).all()):
        raise InputError(f"{path}: Imu messages with NaN or infinite values")
    f_median = float(np.median(np.linalg.norm(acc, axis=1)))
    lo, hi = ACCEL_MEDIAN_BOUNDS_MPS2
    if not lo <= f_median <= hi:
        raise InputError(f"{path}: median specific force of the Imu messages {f_median:.2f} m/s² is not gravity "
                         f"({lo:g}-{hi:g} m/s²): linear_acceleration must be in m/s² and include gravity")
    keep = _sorted_unique(t, path, "IMU")
    R = np.asarray(mounting.R_body_imu, dtype=np.float64)
    return ImuSamples(t[keep], acc[keep] @ R.T, gyr[keep] @ R.T)


def _fix_samples(msgs: list, path: Path, leap_seconds: int) -> TruthSamples | None:
    """NavSatFix messages -> reference positions (ECEF, from latitude/longitude deg and
    altitude m above the ellipsoid), fixes with status < 0 or non-finite values dropped."""
    t = _stamps_gps_s(*_header_stamps(msgs), leap_seconds)
    llh = np.array([(m.latitude, m.longitude, m.altitude) for m in msgs], dtype=np.float64)
    ok = np.array([m.status.status >= 0 for m in msgs]) & np.isfinite(llh).all(axis=1)
    if not ok.any():
        return None
    t, llh = t[ok], llh[ok]
    keep = _sorted_unique(t, path, "NavSatFix")
    x, y, z = pymap3d.geodetic2ecef(llh[keep, 0], llh[keep, 1], llh[keep, 2])
    return TruthSamples.from_positions(t[keep], np.column_stack([x, y, z]))
