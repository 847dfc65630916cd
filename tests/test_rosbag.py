"""fgo-convert rosbag: bags written here from the walk's data and a simulated log round-trip to the
observations, ephemerides, IMU samples and reference of the direct path."""

from __future__ import annotations

import re
import struct
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
from pyubx2 import UBX_PROTOCOL, UBXReader

from gnss_io.cli import convert_main
from gnss_io.log import read_log
from gnss_io.readers.rosbag import RTKLIB_OBS_CODES, read_rosbag, rosbag_typestore
from gnss_io.readers.ubx import RAWX_MEAS_DTYPE
from gnss_io.readers.imu import mounting_from_rpy
from gnss_io.types import (GPS_UNIX_OFFSET_S, OBS_COLUMNS, GlonassEphemeris, GnssLog, KeplerEphemeris,
                           dataclass_arrays_equal)

LEAP_S = 18  # GPS - UTC on the walk's day (2025-08-28) and the simulator's
WALK_EPOCHS = 120  # 30 s of the 4 Hz walk: enough subframes for 13 ephemerides
HEIGHT_OFFSET_M = -21.387  # the walk's .pos heights are above sea level (see fgo-convert --help)
_RAWX, _SFRBX = (0x02, 0x15), (0x02, 0x13)


# --------------------------------------------------------------------------- bag writing

def _field(ros_version: int, name: str) -> str:
    """ublox_msgs field name in the ROS 1 (camelCase) or ROS 2 (snake_case) definitions."""
    return name if ros_version == 1 else re.sub(r"(?<=[a-z])(?=[A-Z])", "_", name).lower()


def _msg(store, ros_version: int, msgtype: str, **values):
    return store.types[msgtype](**{_field(ros_version, k): v for k, v in values.items()})


def _header(store, ros_version: int, t_utc_ns: int):
    stamp = store.types["builtin_interfaces/msg/Time"](sec=t_utc_ns // 10**9, nanosec=t_utc_ns % 10**9)
    if ros_version == 1:
        return store.types["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="imu")
    return store.types["std_msgs/msg/Header"](stamp=stamp, frame_id="imu")


def _write_bag(path: Path, ros_version: int, messages: list[tuple[int, str, str, object]], *, storage: str = "mcap"):
    """(record time ns, topic, type, message) -> a ROS 1 .bag or a ROS 2 bag folder, rosbags' writers."""
    store = rosbag_typestore(ros_version)
    if ros_version == 1:
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer(path, version=9, storage_plugin=plugin), store.serialize_cdr
    with writer:
        conns = {}
        for t_ns, topic, msgtype, msg in sorted(messages, key=lambda m: m[0]):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(conns[topic], t_ns, serialize(msg, msgtype))
    return path


def _ubx_frames(path: Path) -> list[bytes]:
    with open(path, "rb") as f:
        return [raw for raw, _ in UBXReader(f, protfilter=UBX_PROTOCOL, parsing=0) if raw is not None]


def _ublox_messages(frames: list[bytes], ros_version: int) -> list[tuple[int, str, str, object]]:
    """RXM-RAWX / RXM-SFRBX frames -> ublox_msgs messages, recorded at the receive time (UTC);
    a SFRBX 1 ms (+ 1 µs per message) after the RAWX it follows, as a driver publishes them."""
    store = rosbag_typestore(ros_version)
    meas_type = "ublox_msgs/msg/RxmRAWX_Meas" if ros_version == 1 else "ublox_msgs/msg/RxmRAWXMeas"
    out, t_ns, k = [], None, 0
    first_rawx = next(r for r in frames if (r[2], r[3]) == _RAWX)
    for raw in frames:
        p = raw[6:-2]
        if (raw[2], raw[3]) == _RAWX:
            tow, week, leap, n, rec, ver = struct.unpack_from("<dHbBBB2x", p)
            blocks = np.frombuffer(p[16:16 + 32 * n], dtype=RAWX_MEAS_DTYPE)
            meas = [_msg(store, ros_version, meas_type, **{name: b[name].item() for name in RAWX_MEAS_DTYPE.names})
                    for b in blocks]
            msg = _msg(store, ros_version, "ublox_msgs/msg/RxmRAWX", rcvTOW=tow, week=week, leapS=leap, numMeas=n,
                       recStat=rec, version=ver, reserved1=np.zeros(2, np.uint8), meas=meas)
            t_ns = (week * 604800 + int(GPS_UNIX_OFFSET_S) - LEAP_S) * 10**9 + round(tow * 1e9)
            k = 0
            out.append((t_ns, "/ublox/rxmraw", "ublox_msgs/msg/RxmRAWX", msg))
        elif (raw[2], raw[3]) == _SFRBX:
            gnss, sv, sig, freq, n, chn, ver, _ = struct.unpack_from("<8B", p)
            msg = _msg(store, ros_version, "ublox_msgs/msg/RxmSFRBX", gnssId=gnss, svId=sv, sigId=sig, freqId=freq,
                       numWords=n, chn=chn, version=ver, reserved1=0,
                       dwrd=np.frombuffer(p[8:8 + 4 * n], dtype="<u4").astype(np.uint32))
            k += 1
            base = t_ns if t_ns is not None else _rawx_utc_ns(first_rawx) - 2 * 10**6
            out.append((base + 10**6 + 1000 * k, "/ublox/rxmsfrb", "ublox_msgs/msg/RxmSFRBX", msg))
    return out


def _rawx_utc_ns(raw: bytes) -> int:
    tow, week = struct.unpack_from("<dH", raw, 6)
    return (week * 604800 + int(GPS_UNIX_OFFSET_S) - LEAP_S) * 10**9 + round(tow * 1e9)


def _utc_ns(text: str) -> int:
    """Decimal seconds (GPST since 1970, as text) -> UTC ns, exactly (no float in between)."""
    sec, _, frac = text.partition(".")
    return (int(sec) - LEAP_S) * 10**9 + int((frac + "000000000")[:9])


def _imu_messages(lines: list[str], ros_version: int) -> list[tuple[int, str, str, object]]:
    """imu_*_sf.csv rows (GPST s since 1970, accel g, gyro rad/s) -> sensor_msgs/Imu (m/s², rad/s)."""
    store = rosbag_typestore(ros_version)
    T = store.types
    out = []
    for line in lines:
        v = line.split(",")
        t_ns = _utc_ns(v[0])
        acc = [float(x) * 9.80665 for x in v[1:4]]  # the CSV reader's standard gravity
        gyr = [float(x) for x in v[4:7]]
        msg = T["sensor_msgs/msg/Imu"](
            header=_header(store, ros_version, t_ns),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.r_[-1.0, np.zeros(8)],
            angular_velocity=T["geometry_msgs/msg/Vector3"](x=gyr[0], y=gyr[1], z=gyr[2]),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=T["geometry_msgs/msg/Vector3"](x=acc[0], y=acc[1], z=acc[2]),
            linear_acceleration_covariance=np.zeros(9))
        out.append((t_ns, "/imu/data", "sensor_msgs/msg/Imu", msg))
    return out


def _fix_messages(lines: list[str], ros_version: int) -> list[tuple[int, str, str, object]]:
    """RTKLIB .pos rows (GPST, lat, lon, height above sea level) -> sensor_msgs/NavSatFix (ellipsoid)."""
    store = rosbag_typestore(ros_version)
    T = store.types
    out = []
    for line in lines:
        v = line.split()
        t = np.datetime64(v[0].replace("/", "-") + "T" + v[1], "ns") - np.datetime64("1970-01-01", "ns")
        t_ns = int(t.astype(np.int64)) - LEAP_S * 10**9
        msg = T["sensor_msgs/msg/NavSatFix"](
            header=_header(store, ros_version, t_ns), status=T["sensor_msgs/msg/NavSatStatus"](status=2, service=1),
            latitude=float(v[2]), longitude=float(v[3]), altitude=float(v[4]) + HEIGHT_OFFSET_M,
            position_covariance=np.zeros(9), position_covariance_type=0)
        out.append((t_ns, "/fix", "sensor_msgs/msg/NavSatFix", msg))
    return out


# --------------------------------------------------------------------------- the walk

@pytest.fixture(scope="module")
def walk_slice(walk_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The walk's first 30 s as UBX, IMU CSV and .pos files (the direct path's inputs) and their lines."""
    d = tmp_path_factory.mktemp("walk")
    frames = _ubx_frames(walk_dir / "gnss_1730.ubx")
    rawx = [i for i, r in enumerate(frames) if (r[2], r[3]) == _RAWX]
    frames = frames[:rawx[WALK_EPOCHS]]
    (d / "walk.ubx").write_bytes(b"".join(frames))
    t0 = _rawx_utc_ns(frames[rawx[0]]) * 1e-9 + LEAP_S - 1.0  # GPST s since 1970
    t1 = _rawx_utc_ns(frames[rawx[WALK_EPOCHS - 1]]) * 1e-9 + LEAP_S + 1.0
    imu = [ln for ln in (walk_dir / "imu_1730_sf.csv").read_text().splitlines()
           if t0 <= float(ln.split(",")[0]) <= t1]
    (d / "imu.csv").write_text("\n".join(imu) + "\n")
    pos_all = (walk_dir / "gnss_1730_sf.pos").read_text().splitlines()
    head = [ln for ln in pos_all if ln.startswith("%")]
    pos = [ln for ln in pos_all if not ln.startswith("%")][:4 * 30]
    (d / "ref.pos").write_text("\n".join(head + pos) + "\n")
    out = d / "direct.mcap"
    assert convert_main(["ubx", str(d / "walk.ubx"), "--truth", str(d / "ref.pos"), "--truth-height-offset",
                         str(HEIGHT_OFFSET_M), "--imu", str(d / "imu.csv"), "--imu-rpy-deg", "180,0,-90",
                         "-o", str(out)]) == 0
    return {"dir": d, "frames": frames, "imu": imu, "pos": pos, "direct": read_log(out)}


def _assert_same_log(bag: GnssLog, direct: GnssLog) -> None:
    for name in ("epoch_t_gps_s", "epoch_start", *OBS_COLUMNS):
        a, b = getattr(bag.obs, name), getattr(direct.obs, name)
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), name
    assert bag.ephemerides == direct.ephemerides and len(bag.ephemerides) >= 10
    assert bag.iono == direct.iono and bag.info.leap_seconds == direct.info.leap_seconds == LEAP_S
    # IMU: the stamps went through integer UTC ns (the CSV's GPST float is rounded to 0.24 µs)
    np.testing.assert_allclose(bag.imu.t_gps_s, direct.imu.t_gps_s, rtol=0, atol=1e-6)
    assert np.array_equal(bag.imu.f_body_mps2, direct.imu.f_body_mps2)
    assert np.array_equal(bag.imu.w_body_radps, direct.imu.w_body_radps)
    assert bag.info.mounting == direct.info.mounting
    np.testing.assert_allclose(bag.truth.t_gps_s, direct.truth.t_gps_s, rtol=0, atol=1e-6)
    np.testing.assert_allclose(bag.truth.p_ecef_m, direct.truth.p_ecef_m, rtol=0, atol=1e-6)  # 1 µm


@pytest.fixture(scope="module")
def walk_bags(walk_slice: dict) -> dict[int, Path]:
    """The walk slice as a ROS 2 bag (MCAP storage) and a ROS 1 bag."""
    bags = {}
    for v, name in ((2, "walk_ros2"), (1, "walk.bag")):
        messages = (_ublox_messages(walk_slice["frames"], v) + _imu_messages(walk_slice["imu"], v)
                    + _fix_messages(walk_slice["pos"], v))
        bags[v] = _write_bag(walk_slice["dir"] / name, v, messages)
    return bags


@pytest.mark.parametrize("ros_version", [2, 1], ids=["ros2_mcap", "ros1_bag"])
def test_walk_bag_converts_to_the_direct_path(ros_version: int, walk_slice: dict, walk_bags: dict) -> None:
    bag, d = walk_bags[ros_version], walk_slice["dir"]
    out = d / f"bag{ros_version}.mcap"
    assert convert_main(["rosbag", str(bag), "--imu-rpy-deg", "180,0,-90", "-o", str(out)]) == 0
    log = read_log(out)
    _assert_same_log(log, walk_slice["direct"])
    assert log.info.source == "rosbag" and "imu=/imu/data" in log.info.extra["rosbag_topics"]


def test_other_definitions_decode_field_by_field_to_the_same(walk_bags: dict, monkeypatch) -> None:
    # RxmRAWX and Imu of the standard layouts are cut from their bytes; a bag whose definitions
    # differ (older drivers, other ports) is deserialised and read by field name: same result
    from gnss_io.readers import rosbag

    mounting = mounting_from_rpy((180.0, 0.0, -90.0), (0.0, 0.0, 0.0))
    fast = read_rosbag(walk_bags[2], mounting=mounting)
    monkeypatch.setattr(rosbag, "_layout", lambda store, typename: id(store))  # no store matches the standard
    slow = read_rosbag(walk_bags[2], mounting=mounting)
    assert dataclass_arrays_equal(slow.obs, fast.obs) and slow.ephemerides == fast.ephemerides
    assert dataclass_arrays_equal(slow.imu, fast.imu) and len(fast.imu) > 1000


# --------------------------------------------------------------------------- gnss_comm (GVINS)

_SAT_OFFSET = {"G": 0, "R": 32, "E": 59, "C": 95}  # gnss_comm sat = offset + PRN (GPS 32, GLO 27, GAL 36)


def _gnss_time(store, t_gps_s: float):
    week = int(t_gps_s // 604800)
    return store.types["gnss_comm/msg/GnssTimeMsg"](week=week, tow=t_gps_s - week * 604800)


def _gnss_comm_messages(log: GnssLog, ros_version: int, *, codes: bool = True) -> list[tuple[int, str, str, object]]:
    """A log -> gnss_comm GnssMeasMsg (one per epoch), ephemeris and ionosphere messages;
    ``codes=False``: every ``code`` 0 (unknown), the signal known only by its carrier."""
    store = rosbag_typestore(ros_version)
    T = store.types
    obs, out = log.obs, []
    code = {c: i for i, c in enumerate(RTKLIB_OBS_CODES) if c}
    for k in range(obs.n_epochs):
        rows = np.arange(obs.epoch_start[k], obs.epoch_start[k + 1])
        t = _gnss_time(store, float(obs.epoch_t_gps_s[k]))
        meas = []
        for sat in dict.fromkeys(obs.sat_id[rows]):
            r = rows[obs.sat_id[rows] == sat]
            meas.append(T["gnss_comm/msg/GnssObsMsg"](
                time=t, sat=_SAT_OFFSET[sat[0]] + int(sat[1:]), freqs=obs.freq_hz[r], CN0=obs.cn0_dbhz[r],
                LLI=obs.lli[r].astype(np.uint8),
                code=np.array([code[s] if codes else 0 for s in obs.signal[r]], np.uint8),
                psr=obs.pr_m[r], psr_std=obs.pr_std_m[r], cp=np.nan_to_num(obs.cp_cyc[r], nan=0.0),
                cp_std=obs.cp_std_cyc[r], dopp=obs.doppler_hz[r], dopp_std=obs.doppler_std_hz[r],
                status=np.where(np.isfinite(obs.cp_cyc[r]), 7, 5).astype(np.uint8)))
        t_ns = round((obs.epoch_t_gps_s[k] + GPS_UNIX_OFFSET_S - LEAP_S) * 1e9)
        out.append((t_ns, "/ublox_driver/range_meas", "gnss_comm/msg/GnssMeasMsg",
                    T["gnss_comm/msg/GnssMeasMsg"](meas=meas)))
    t_ns = out[0][0]
    iono = T["gnss_comm/msg/StampedFloat64Array"](header=_header(store, ros_version, t_ns),
                                                   data=np.array([*log.iono.alpha, *log.iono.beta]))
    out.append((t_ns, "/ublox_driver/iono_params", "gnss_comm/msg/StampedFloat64Array", iono))
    for e in log.ephemerides:
        sat = _SAT_OFFSET[e.sat_id[0]] + int(e.sat_id[1:])
        if isinstance(e, GlonassEphemeris):
            msg = T["gnss_comm/msg/GnssGloEphemMsg"](
                sat=sat, ttr=_gnss_time(store, e.toe_gps_s), toe=_gnss_time(store, e.toe_gps_s), freqo=e.freq_slot,
                iode=0, health=e.health, age=0, ura=0.0, pos_x=e.p_ecef_m[0], pos_y=e.p_ecef_m[1],
                pos_z=e.p_ecef_m[2], vel_x=e.v_ecef_mps[0], vel_y=e.v_ecef_mps[1], vel_z=e.v_ecef_mps[2],
                acc_x=e.a_ecef_mps2[0], acc_y=e.a_ecef_mps2[1], acc_z=e.a_ecef_mps2[2], tau_n=-e.clk_bias_s,
                gamma=e.clk_rel_freq, delta_tau_n=0.0)
            out.append((t_ns, "/ublox_driver/glo_ephem", "gnss_comm/msg/GnssGloEphemMsg", msg))
            continue
        msg = T["gnss_comm/msg/GnssEphemMsg"](
            sat=sat, ttr=_gnss_time(store, e.toe_gps_s), toe=_gnss_time(store, e.toe_gps_s),
            toc=_gnss_time(store, e.toc_gps_s), toe_tow=e.toe_gps_s % 604800, week=int(e.toe_gps_s // 604800),
            iode=e.iode, iodc=e.iode, health=e.health, code=0, ura=e.ura_m, A=e.sqrt_a_sqrtm ** 2, e=e.e,
            i0=e.i0_rad, omg=e.omega_rad, OMG0=e.omega0_rad, M0=e.m0_rad, delta_n=e.delta_n_radps,
            OMG_dot=e.omega_dot_radps, i_dot=e.idot_radps, cuc=e.cuc_rad, cus=e.cus_rad, crc=e.crc_m, crs=e.crs_m,
            cic=e.cic_rad, cis=e.cis_rad, af0=e.af0_s, af1=e.af1_sps, af2=e.af2_sps2, tgd0=e.tgd_s, tgd1=e.tgd_s)
        out.append((t_ns, "/ublox_driver/ephem", "gnss_comm/msg/GnssEphemMsg", msg))
    return out


@pytest.fixture(scope="module")
def sim_log() -> GnssLog:
    from gnss_io.sim.scenario import SimConfig, simulate

    return simulate(SimConfig(preset="open_sky", duration_s=3, seed=3)).log


@pytest.mark.parametrize("codes", [True, False], ids=["rtklib_codes", "carriers_only"])
def test_gnss_comm_bag_round_trips_observations_and_ephemerides(codes: bool, sim_log: GnssLog, tmp_path: Path) -> None:
    bag = _write_bag(tmp_path / "gvins", 2, _gnss_comm_messages(sim_log, 2, codes=codes), storage="sqlite3")
    got = read_rosbag(bag)
    assert got.topics == {"gnss_meas": "/ublox_driver/range_meas", "gnss_ephem": "/ublox_driver/ephem",
                          "glo_ephem": "/ublox_driver/glo_ephem", "iono": "/ublox_driver/iono_params"}
    assert got.iono == sim_log.iono
    assert set(np.unique([s[0] for s in got.obs.sat_id])) == {"G", "R", "E", "C"}
    for name in ("epoch_t_gps_s", "epoch_start", *OBS_COLUMNS):
        if name != "lock_s":  # gnss_comm has no lock time
            a, b = getattr(got.obs, name), getattr(sim_log.obs, name)
            assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), name
    assert np.isnan(got.obs.lock_s).all()
    assert len(got.ephemerides) == len(sim_log.ephemerides)
    for a, b in zip(got.ephemerides, sim_log.ephemerides):
        assert type(a) is type(b) and a.sat_id == b.sat_id
        for f in fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            # sqrt(A) of A = sqrt_a**2: the last bit may differ
            assert x == pytest.approx(y, rel=1e-15, abs=0) if f.name == "sqrt_a_sqrtm" else x == y, f.name
    assert all(isinstance(e, (KeplerEphemeris, GlonassEphemeris)) for e in got.ephemerides)


def test_help_names_every_topic_kind() -> None:
    from gnss_io.cli import build_convert_parser
    from gnss_io.readers.rosbag import MESSAGE_TYPES

    sub = next(a for a in build_convert_parser()._actions if a.dest == "format").choices["rosbag"]
    text = next(a.help for a in sub._actions if a.dest == "topic")
    assert all(f"{kind} ({msgtype.split('/')[-1]})" in text for kind, msgtype in MESSAGE_TYPES.items())


# --------------------------------------------------------------------------- bad input: one error line

def _one_error_line(capsys: pytest.CaptureFixture) -> str:
    text = capsys.readouterr().err
    assert "Traceback" not in text
    err = [ln for ln in text.splitlines() if ln.startswith("fgo-convert:")]
    assert len(err) == 1 and err[0].startswith("fgo-convert: error: "), text
    return err[0]


@pytest.fixture(scope="module")
def gvins_bag(sim_log: GnssLog, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _write_bag(tmp_path_factory.mktemp("bad") / "gvins.bag", 1, _gnss_comm_messages(sim_log, 1))


def test_bag_without_gnss_observations(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    lines = ["1756402240.9610000,-0.0170050,-0.0070006,1.0109805,0.0006601,-0.0028012,0.0027935",
             "1756402240.9670007,-0.0173355,-0.0065735,1.0110895,0.0011786,-0.0027377,0.0027161"]
    bag = _write_bag(tmp_path / "imu_only.bag", 1, _imu_messages(lines, 1))
    assert convert_main(["rosbag", str(bag), "-o", str(tmp_path / "x.mcap")]) == 1
    assert "no GNSS observations" in _one_error_line(capsys)


def test_other_gnss_comm_definition(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    # a bag carries its own definitions; one whose GnssObsMsg names the pseudorange otherwise
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from gnss_io.readers.rosbag import GNSS_COMM_MSGS

    store = get_typestore(Stores.ROS1_NOETIC)
    for name, text in GNSS_COMM_MSGS.items():
        store.register(get_types_from_msg(text.replace("float64[] psr\n", "float64[] pseudorange\n"), name))
    T = store.types
    obs = T["gnss_comm/msg/GnssObsMsg"](
        time=T["gnss_comm/msg/GnssTimeMsg"](week=2382, tow=300.0), sat=5, freqs=np.array([1575.42e6]),
        CN0=np.array([45.0]), LLI=np.zeros(1, np.uint8), code=np.ones(1, np.uint8), pseudorange=np.array([2.2e7]),
        psr_std=np.ones(1), cp=np.zeros(1), cp_std=np.zeros(1), dopp=np.zeros(1), dopp_std=np.zeros(1),
        status=np.ones(1, np.uint8))
    bag = tmp_path / "other.bag"
    with Writer(bag) as w:
        conn = w.add_connection("/gnss", "gnss_comm/msg/GnssMeasMsg", typestore=store)
        w.write(conn, 10**18, store.serialize_ros1(T["gnss_comm/msg/GnssMeasMsg"](meas=[obs]),
                                                   "gnss_comm/msg/GnssMeasMsg"))
    assert convert_main(["rosbag", str(bag), "-o", str(tmp_path / "x.mcap")]) == 1
    assert "lacks a field this reader needs" in _one_error_line(capsys)


def test_unknown_topic_override(gvins_bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert convert_main(["rosbag", str(gvins_bag), "--topic", "imu=/imu/absent", "-o", str(tmp_path / "x.mcap")]) == 1
    assert "/imu/absent: no such topic" in _one_error_line(capsys)


@pytest.mark.parametrize("storage", ["bag", "mcap", "db3"])
def test_truncated_bag(storage: str, sim_log: GnssLog, gvins_bag: Path, tmp_path: Path,
                       capsys: pytest.CaptureFixture) -> None:
    if storage == "bag":
        whole = gvins_bag
    else:
        folder = _write_bag(tmp_path / "ros2", 2, _gnss_comm_messages(sim_log, 2),
                            storage="mcap" if storage == "mcap" else "sqlite3")
        whole = next(folder.glob(f"*.{storage}"))
    cut = tmp_path / f"cut.{storage}"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    assert convert_main(["rosbag", str(cut), "-o", str(tmp_path / "x.mcap")]) == 1
    assert "not a readable ROS bag" in _one_error_line(capsys)
