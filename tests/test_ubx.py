"""u-blox UBX reader on the real walk_0827 log, against RTKLIB (pyrtklib) as the peer decoder."""

from __future__ import annotations

import logging
import math
import struct
import time
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from plumbing.errors import InputError
from gnss_io.readers.navbits import (
    beidou_d1_subframe,
    crc24q,
    decode_gps_iono_utc,
    galileo_inav_word,
    gps_lnav_subframe,
)
from gnss_io.readers.ubx import UBX_SIGNALS, UbxContents, decode_rawx_payloads, read_ubx
from gnss_io.types import SECONDS_PER_WEEK, SPEED_OF_LIGHT_MPS, KeplerEphemeris

UBX_NAME = "gnss_1730.ubx"
GPS_UNIX_S = 315_964_800  # RTKLIB gtime_t counts GPS time from 1970 without leap seconds
SC = math.pi  # semicircle -> rad

# LSB of each broadcast field (scale factor, in the units of KeplerEphemeris), per ICD.
LSB = {
    "G": dict(sqrt_a=2.0**-19, e=2.0**-33, ang=2.0**-31 * SC, rate=2.0**-43 * SC, harm_rad=2.0**-29,
              harm_m=2.0**-5, af0=2.0**-31, af1=2.0**-43, af2=2.0**-55, tgd=2.0**-31),
    "E": dict(sqrt_a=2.0**-19, e=2.0**-33, ang=2.0**-31 * SC, rate=2.0**-43 * SC, harm_rad=2.0**-29,
              harm_m=2.0**-5, af0=2.0**-34, af1=2.0**-46, af2=2.0**-59, tgd=2.0**-32),
    "C": dict(sqrt_a=2.0**-19, e=2.0**-33, ang=2.0**-31 * SC, rate=2.0**-43 * SC, harm_rad=2.0**-31,
              harm_m=2.0**-6, af0=2.0**-33, af1=2.0**-50, af2=2.0**-66, tgd=0.1e-9),
}


# --------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def ubx_path(walk_dir: Path) -> Path:
    return walk_dir / UBX_NAME


@pytest.fixture(scope="module")
def contents(ubx_path: Path) -> UbxContents:
    return read_ubx(ubx_path)


def _rtk_time_s(gt) -> float:
    return gt.time + gt.sec - GPS_UNIX_S


def _rtk_sat_id(rk, sat: int) -> str:
    buf = rk.Arr1Dchar(8)
    rk.satno2id(sat, buf)
    sid = buf[0]  # the wrapper's item i is the C string starting at byte i
    return f"S{int(sid) - 100:02d}" if sid.isdigit() else sid  # RTKLIB names SBAS by PRN ("133")


def _rtk_eph_dict(rk, e) -> dict:
    """Copy an RTKLIB eph_t into plain numbers (the C struct is reused by the decoder)."""
    return dict(
        sat_id=_rtk_sat_id(rk, e.sat), iode=e.iode, iodc=e.iodc, svh=e.svh, sva=e.sva,
        toe=_rtk_time_s(e.toe), toc=_rtk_time_s(e.toc), A=e.A, e=e.e, i0=e.i0, OMG0=e.OMG0, omg=e.omg,
        M0=e.M0, deln=e.deln, idot=e.idot, OMGd=e.OMGd, cuc=e.cuc, cus=e.cus, crc=e.crc, crs=e.crs,
        cic=e.cic, cis=e.cis, f0=e.f0, f1=e.f1, f2=e.f2, tgd0=e.tgd[0], tgd1=e.tgd[1],
    )


@pytest.fixture(scope="module")
def rtklib(ubx_path: Path) -> dict:
    """RTKLIB's UBX decoder over the same file: observations and ephemerides."""
    rk = pytest.importorskip("pyrtklib")
    raw = rk.raw_t()
    assert rk.init_raw(raw, rk.STRFMT_UBX) == 1
    fp = rk.FileWrapper(str(ubx_path), "rb")
    obs, ephs = {}, []
    names = {getattr(rk, n): n[len("CODE_L"):] for n in dir(rk) if n.startswith("CODE_L")}
    while True:
        ret = rk.input_rawf(raw, rk.STRFMT_UBX, fp)
        if ret == -2:
            break
        if ret == 1:
            for i in range(raw.obs.n):
                d = raw.obs.data[i]
                sat, t = _rtk_sat_id(rk, d.sat), _rtk_time_s(d.time)
                for f in range(rk.NFREQ):
                    if d.code[f] and d.P[f] != 0.0:
                        obs[(round(t, 3), sat, names[d.code[f]])] = (d.P[f], d.D[f], d.SNR[f] * rk.SNR_UNIT)
        elif ret == 2:
            ephs.append(_rtk_eph_dict(rk, raw.nav.eph[raw.ephsat - 1]))
    rk.free_raw(raw)
    return {"obs": obs, "eph": ephs}


def _ours(contents: UbxContents, sat_id: str, iode: int) -> KeplerEphemeris:
    found = [e for e in contents.ephemerides if e.sat_id == sat_id and e.iode == iode]
    assert len(found) == 1, f"{sat_id} IODE {iode}: {len(found)} records"
    return found[0]


def _assert_matches_rtklib(ours: KeplerEphemeris, ref: dict, lsb: dict, tgd_key: str) -> None:
    """Each field within one LSB of its broadcast scale factor (A via sqrt(A))."""
    s = ref["sat_id"]
    assert ours.toe_gps_s == ref["toe"], s
    assert ours.toc_gps_s == ref["toc"], s
    assert ours.health == ref["svh"], s
    pairs = [
        ("sqrt_a_sqrtm", math.sqrt(ref["A"]), lsb["sqrt_a"]), ("e", ref["e"], lsb["e"]),
        ("i0_rad", ref["i0"], lsb["ang"]), ("omega0_rad", ref["OMG0"], lsb["ang"]),
        ("omega_rad", ref["omg"], lsb["ang"]), ("m0_rad", ref["M0"], lsb["ang"]),
        ("delta_n_radps", ref["deln"], lsb["rate"]), ("idot_radps", ref["idot"], lsb["rate"]),
        ("omega_dot_radps", ref["OMGd"], lsb["rate"]),
        ("cuc_rad", ref["cuc"], lsb["harm_rad"]), ("cus_rad", ref["cus"], lsb["harm_rad"]),
        ("cic_rad", ref["cic"], lsb["harm_rad"]), ("cis_rad", ref["cis"], lsb["harm_rad"]),
        ("crc_m", ref["crc"], lsb["harm_m"]), ("crs_m", ref["crs"], lsb["harm_m"]),
        ("af0_s", ref["f0"], lsb["af0"]), ("af1_sps", ref["f1"], lsb["af1"]), ("af2_sps2", ref["f2"], lsb["af2"]),
        ("tgd_s", ref[tgd_key], lsb["tgd"]),
    ]
    for name, want, tol in pairs:
        assert abs(getattr(ours, name) - want) <= tol, f"{s} {name}: {getattr(ours, name)!r} vs RTKLIB {want!r}"


def _first_pos_row(walk_dir: Path, undulation_m: float = 0.0) -> tuple[float, np.ndarray]:
    """First solution of the RTK .pos: (GPS seconds, ECEF position).

    The .pos heights are above mean sea level (they equal NAV-PVT hMSL to the millimetre), so
    the ellipsoidal height is ``height + undulation_m``.
    """
    with open(walk_dir / "gnss_1730_sf.pos") as f:
        line = next(ln for ln in f if ln.strip() and not ln.startswith("%"))
    d, hms, lat, lon, h = line.split()[:5]
    dt = np.datetime64(d.replace("/", "-") + "T" + hms, "ns") - np.datetime64("1980-01-06", "ns")
    t = dt.astype(np.int64) / 1e9
    return float(t), np.array(pymap3d.geodetic2ecef(float(lat), float(lon), float(h) + undulation_m))


def _geoid_undulation_m(ubx_path: Path) -> float:
    """Ellipsoidal minus MSL height of the receiver's first NAV-PVT (its geoid model)."""
    from pyubx2 import UBXReader

    with open(ubx_path, "rb") as f:
        for _, msg in UBXReader(f, protfilter=2):
            if msg.identity == "NAV-PVT":
                return (msg.height - msg.hMSL) * 1e-3
    raise AssertionError("no NAV-PVT")


# --------------------------------------------------------------------------- counts and time

def test_one_epoch_per_rawx_message(contents: UbxContents) -> None:
    # data/README: 536 RXM-RAWX in the file
    assert contents.obs.n_epochs == 536
    assert np.all(np.diff(contents.obs.epoch_t_gps_s) > 0)


def test_first_epoch_is_the_rtk_solution_time(contents: UbxContents, walk_dir: Path) -> None:
    # .pos starts at 2025/08/28 17:30:39.749 GPST; RAWX and RTK epochs are the same receiver's
    t_pos, _ = _first_pos_row(walk_dir)
    assert abs(contents.obs.epoch_t_gps_s[0] - t_pos) < 1.0


def test_leap_seconds_from_rawx(contents: UbxContents) -> None:
    assert contents.leap_seconds == 18  # GPS − UTC since 2017


def test_receiver_fix_is_at_the_rtk_reference(contents: UbxContents, walk_dir: Path, ubx_path: Path) -> None:
    # NAV-PVT comes from the same receiver in RTK mode: its first fix is within decimetres of
    # the post-processed RTK solution at the same instant.
    t_pos, p_pos = _first_pos_row(walk_dir, _geoid_undulation_m(ubx_path))
    fix = contents.receiver_fix
    assert fix is not None and len(fix) == 536
    k = int(np.argmin(np.abs(fix.t_gps_s - t_pos)))
    assert abs(fix.t_gps_s[k] - t_pos) < 0.01
    assert np.linalg.norm(fix.p_ecef_m[k] - p_pos) < 0.5


def test_whole_file_reads_in_a_few_seconds(ubx_path: Path) -> None:
    t0 = time.perf_counter()
    read_ubx(ubx_path)
    assert time.perf_counter() - t0 < 5.0


# --------------------------------------------------------------------------- observations

def test_rawx_numpy_decoding_equals_pyubx2(ubx_path: Path) -> None:
    from pyubx2 import UBXReader

    raws = []
    with open(ubx_path, "rb") as f:
        for raw, _ in UBXReader(f, protfilter=2, parsing=0):
            if raw[2:4] == b"\x02\x15":
                raws.append(raw)
            if len(raws) == 20:
                break
    head, meas = decode_rawx_payloads([r[6:-2] for r in raws])
    fields = {"prMes": "prMes", "cpMes": "cpMes", "doMes": "doMes", "gnssId": "gnssId", "svId": "svId",
              "sigId": "sigId", "freqId": "freqId", "locktime": "locktime", "cno": "cno"}
    row = 0
    for k, raw in enumerate(raws):
        msg = UBXReader.parse(raw)
        assert head["rcvTow"][k] == msg.rcvTow and head["week"][k] == msg.week and head["leapS"][k] == msg.leapS
        for i in range(1, msg.numMeas + 1):
            m = meas[row]
            for ours, theirs in fields.items():
                assert m[ours] == getattr(msg, f"{theirs}_{i:02d}"), (k, i, ours)
            assert m["prStdev"] & 15 == getattr(msg, f"prStd_{i:02d}")
            assert m["cpStdev"] & 15 == getattr(msg, f"cpStd_{i:02d}")
            assert m["doStdev"] & 15 == getattr(msg, f"doStd_{i:02d}")
            trk = m["trkStat"]
            assert (trk & 1, trk >> 1 & 1, trk >> 2 & 1, trk >> 3 & 1) == tuple(
                getattr(msg, f"{n}_{i:02d}") for n in ("prValid", "cpValid", "halfCyc", "subHalfCyc"))
            row += 1
    assert row == meas.shape[0]


def test_observations_equal_rtklib(contents: UbxContents, rtklib: dict) -> None:
    """Every pseudorange RTKLIB decodes (GPS L1C/L2L, Galileo E1C, SBAS) is ours, to the bit."""
    o = contents.obs
    t = np.round(o.t_gps_s, 3)
    ours = {(float(t[i]), str(o.sat_id[i]), str(o.signal[i])): i for i in range(o.n_obs)}
    ref = rtklib["obs"]
    assert len(ref) > 10_000
    missing = [k for k in ref if k not in ours]
    assert not missing, f"{len(missing)} RTKLIB observations not in ours, e.g. {missing[:3]}"
    idx = np.array([ours[k] for k in ref])
    pr, dop, snr = (np.array([v[j] for v in ref.values()]) for j in range(3))
    assert np.array_equal(o.pr_m[idx], pr)
    assert np.allclose(o.doppler_hz[idx], dop, rtol=0, atol=1e-3)  # RTKLIB stores D as float32
    assert np.array_equal(o.cn0_dbhz[idx], snr)


def test_doppler_is_positive_for_approaching_satellites(contents: UbxContents) -> None:
    """−λ·D equals the pseudorange rate (both carry the same receiver clock drift)."""
    o = contents.obs
    lam = SPEED_OF_LIGHT_MPS / o.freq_hz
    key = np.char.add(o.sat_id, o.signal)
    order = np.lexsort((o.t_gps_s, key))
    k, t, pr, rr = key[order], o.t_gps_s[order], o.pr_m[order], (-lam * o.doppler_hz)[order]
    pair = (k[1:] == k[:-1]) & (np.abs(np.diff(t) - 0.25) < 1e-3)
    pr_rate = np.diff(pr) / np.diff(t)
    diff = pr_rate - 0.5 * (rr[1:] + rr[:-1])
    # Range rates are ~±800 m/s: the wrong sign would leave ~2·|rate| ≈ 500 m/s typical.
    assert np.median(np.abs(rr)) > 100.0
    assert np.median(np.abs(diff[pair])) < 1.0


def test_carrier_phase_follows_the_doppler(contents: UbxContents) -> None:
    """λ·dΦ/dt = −λ·D on valid, slip-free phase: phase sign and NaN masking are right."""
    o = contents.obs
    assert np.isnan(o.cp_cyc).any() and np.isfinite(o.cp_cyc).mean() > 0.8
    lam = SPEED_OF_LIGHT_MPS / o.freq_hz
    key = np.char.add(o.sat_id, o.signal)
    order = np.lexsort((o.t_gps_s, key))
    k, t, cp, rr, lli = key[order], o.t_gps_s[order], o.cp_cyc[order], (-lam * o.doppler_hz)[order], o.lli[order]
    lam_o = lam[order]
    pair = (k[1:] == k[:-1]) & (np.abs(np.diff(t) - 0.25) < 1e-3) & ((lli[1:] & 1) == 0) & np.isfinite(np.diff(cp))
    diff = np.diff(cp) * lam_o[1:] / np.diff(t) - 0.5 * (rr[1:] + rr[:-1])
    assert pair.sum() > 20_000
    assert np.median(np.abs(diff[pair])) < 0.2  # m/s; walking dynamics within 0.25 s


def test_standard_deviations_and_lock_follow_the_interface_scales(contents: UbxContents) -> None:
    o = contents.obs
    # pr_std = 0.01·2^n, doppler_std = 0.002·2^n, cp_std = 0.004·n with n a 4-bit integer
    n_pr = np.log2(o.pr_std_m / 0.01)
    n_do = np.log2(o.doppler_std_hz / 0.002)
    assert np.allclose(n_pr, np.round(n_pr)) and np.allclose(n_do, np.round(n_do))
    assert np.allclose(o.cp_std_cyc / 0.004, np.round(o.cp_std_cyc / 0.004))
    assert o.lock_s.min() == 0.0 and o.lock_s.max() <= 64.5
    # a signal whose lock time is 0 has just been (re)acquired: LLI bit 0 must say so
    assert np.all(o.lli[o.lock_s == 0.0] & 1)


def test_signals_and_frequencies(contents: UbxContents) -> None:
    o = contents.obs
    assert set(np.unique(o.system)) == {"G", "E", "C", "S"}
    got = {(s, g) for s, g in zip(o.system.tolist(), o.signal.tolist())}
    # the X20-class receiver of this log: GPS L1C/A L2CL L5Q, Galileo E1C E5aQ E6B,
    # BeiDou B1Cp B2ap B3I, SBAS L1C/A
    assert got == {("G", "1C"), ("G", "2L"), ("G", "5Q"), ("E", "1C"), ("E", "5Q"), ("E", "6B"),
                   ("C", "1P"), ("C", "5P"), ("C", "6I"), ("S", "1C")}
    f = dict(zip(zip(o.system.tolist(), o.signal.tolist()), o.freq_hz.tolist()))
    assert f[("G", "2L")] == 1227.60e6 and f[("E", "6B")] == 1278.75e6 and f[("C", "6I")] == 1268.52e6
    assert all(s.startswith("S") and 20 <= int(s[1:]) <= 58 for s in np.unique(o.sat_id[o.system == "S"]))


@pytest.mark.parametrize(
    "gnss_id, sig_id, code",
    [(0, 0, "1C"), (0, 3, "2L"), (0, 4, "2S"), (0, 7, "5Q"), (2, 0, "1C"), (2, 1, "1B"), (2, 5, "7I"),
     (3, 0, "2I"), (3, 2, "7I"), (3, 4, "6I"), (3, 5, "1P"), (6, 0, "1C"), (6, 2, "2C"), (5, 0, "1C"), (1, 0, "1C")],
)
def test_signal_table(gnss_id: int, sig_id: int, code: str) -> None:
    # u-blox interface description, signal identifiers -> RINEX 3 codes
    assert UBX_SIGNALS[(gnss_id, sig_id)] == code


def _rawx_frame(meas: list[dict], *, tow_s: float = 100.25, week: int = 2381) -> bytes:
    from pyubx2 import UBXMessage

    kw = dict(rcvTow=tow_s, week=week, leapS=18, numMeas=len(meas), leapSec=1)
    for i, m in enumerate(meas, start=1):
        kw.update({f"{k}_{i:02d}": v for k, v in m.items()})
    return UBXMessage("RXM", "RXM-RAWX", 0, **kw).serialize()


def _meas(**over) -> dict:
    m = dict(prMes=2.2e7, cpMes=1.1e8, doMes=-321.5, gnssId=0, svId=7, sigId=0, freqId=0, locktime=4000,
             cno=42, prStd=3, cpStd=2, doStd=4, prValid=1, cpValid=1, halfCyc=1)
    m.update(over)
    return m


def test_synthetic_rawx_glonass_qzss_sbas(tmp_path: Path) -> None:
    """Messages built by pyubx2's encoder: ids, GLONASS FDMA frequency, validity masks."""
    meas = [
        _meas(gnssId=6, svId=12, sigId=0, freqId=2),  # GLONASS k = freqId − 7 = −5
        _meas(gnssId=6, svId=12, sigId=2, freqId=2),
        _meas(gnssId=5, svId=2, sigId=0),  # QZSS J02
        _meas(gnssId=1, svId=133, sigId=0),  # SBAS PRN 133 -> S33
        _meas(gnssId=0, svId=9, cpValid=0, halfCyc=0, locktime=0),
        _meas(gnssId=0, svId=11, prValid=0),  # dropped
        _meas(gnssId=6, svId=255, sigId=0, freqId=3),  # unknown GLONASS slot: dropped
    ]
    p = tmp_path / "synthetic.ubx"
    p.write_bytes(_rawx_frame(meas) + _rawx_frame(meas, tow_s=100.5))
    c = read_ubx(p)
    e = c.obs.epoch(0)
    assert c.obs.n_epochs == 2
    assert c.obs.epoch_t_gps_s[0] == 2381 * SECONDS_PER_WEEK + 100.25
    assert list(zip(e.sat_id.tolist(), e.signal.tolist())) == [
        ("G09", "1C"), ("J02", "1C"), ("R12", "1C"), ("R12", "2C"), ("S33", "1C")]
    assert e.freq_hz[2] == 1602.0e6 - 5 * 562.5e3 and e.freq_hz[3] == 1246.0e6 - 5 * 437.5e3
    assert np.isnan(e.cp_cyc[0]) and e.lli[0] == 3  # no phase lock: slip + half-cycle bits
    assert np.all(e.cp_cyc[1:] == 1.1e8) and np.all(e.lli[1:] == 0)
    assert e.pr_std_m[1] == 0.01 * 2**3 and e.doppler_std_hz[1] == 0.002 * 2**4 and e.cp_std_cyc[1] == 0.008
    assert e.lock_s[1] == 4.0 and e.doppler_hz[1] == -321.5 and e.cn0_dbhz[1] == 42
    assert c.ephemerides == () and c.iono is None and c.receiver_fix is None


def test_lock_time_reset_sets_lli(tmp_path: Path) -> None:
    frames = [_rawx_frame([_meas(locktime=lock)], tow_s=100.0 + 0.25 * k)
              for k, lock in enumerate([1000, 1250, 300, 550, 800])]
    p = tmp_path / "slip.ubx"
    p.write_bytes(b"".join(frames))
    lli = read_ubx(p).obs.lli
    assert lli.tolist() == [0, 0, 1, 0, 0]  # lock time fell from 1.25 s to 0.3 s: lost lock


# --------------------------------------------------------------------------- ephemerides

def test_systems_and_satellites_decoded(contents: UbxContents) -> None:
    sats = sorted({e.sat_id for e in contents.ephemerides})
    # GPS LNAV for the 4 satellites with subframes 1-3 in the log, Galileo I/NAV for all 7
    # E1-B satellites, BeiDou D1 (from B3I) for the 8 with subframes 1-3 of one hour.
    assert sats == ["C11", "C21", "C22", "C34", "C42", "C43", "C44", "C50",
                    "E07", "E08", "E13", "E14", "E26", "E29", "E33", "G10", "G23", "G27", "G32"]
    assert all(isinstance(e, KeplerEphemeris) for e in contents.ephemerides)


def test_gps_ephemerides_equal_rtklib(contents: UbxContents, rtklib: dict) -> None:
    gps = [r for r in rtklib["eph"] if r["sat_id"].startswith("G")]
    assert len(gps) == 4
    for ref in gps:
        ours = _ours(contents, ref["sat_id"], ref["iode"])
        _assert_matches_rtklib(ours, ref, LSB["G"], "tgd0")
        assert ours.ura_m == (2.4, 3.4, 4.85, 6.85)[ref["sva"]]


def test_beidou_ephemerides_equal_rtklib(contents: UbxContents, rtklib: dict) -> None:
    bds = [r for r in rtklib["eph"] if r["sat_id"].startswith("C")]
    assert len(bds) == 8
    for ref in bds:
        _assert_matches_rtklib(_ours(contents, ref["sat_id"], ref["iode"]), ref, LSB["C"], "tgd0")


def _galileo_words(ubx_path: Path) -> dict[str, dict[int, object]]:
    """Last CRC-valid I/NAV word of each type 0-6 per satellite, keeping words 1-4 of one IODnav."""
    from pyubx2 import UBXReader

    words: dict[str, dict[int, object]] = {}
    with open(ubx_path, "rb") as f:
        for raw, _ in UBXReader(f, protfilter=2, parsing=0):
            if raw[2:4] != b"\x02\x13" or raw[6] != 2 or raw[8] != 1:
                continue
            p = raw[6:-2]
            got = galileo_inav_word(struct.unpack_from(f"<{p[4]}I", p, 8))
            if got and got[0] <= 6:
                w = words.setdefault(f"E{p[1]:02d}", {})
                w[got[0]] = got[1]
    return {s: w for s, w in words.items() if all(k in w for k in range(7))
            and len({w[k].u(6, 10) for k in (1, 2, 3, 4)}) == 1}


def test_galileo_ephemerides_equal_rtklib_field_decoding(contents: UbxContents, ubx_path: Path) -> None:
    """RTKLIB 2.4.3 b34's UBX stream decoder emits no Galileo ephemeris for this log (its page
    buffer never completes), so RTKLIB's own ``decode_gal_inav`` gets the CRC-checked words
    0-6 our page layer extracted: this compares the field decoding, not the page assembly
    (which the CRC and the pseudorange test below cover)."""
    rk = pytest.importorskip("pyrtklib")
    words = _galileo_words(ubx_path)
    assert len(words) >= 5
    for sat, w in words.items():
        buf = getattr(rk, "Arr1Dunsigned char")(7 * 16)
        for k in range(7):
            for i, b in enumerate(w[k].value.to_bytes(16, "big")):
                buf[16 * k + i] = b
        eph = rk.eph_t()
        assert rk.decode_gal_inav(buf, eph, rk.Arr1Ddouble(4), rk.Arr1Ddouble(8)) == 1
        ref = _rtk_eph_dict(rk, eph)
        assert ref["sat_id"] == sat
        _assert_matches_rtklib(_ours(contents, sat, ref["iode"]), ref, LSB["E"], "tgd1")


# IS-GPS-200 Table 20-XIV (data bits of D25..D30), for building test subframes
_PARITY_BITS = (
    (1, 2, 3, 5, 6, 10, 11, 12, 13, 14, 17, 18, 20, 23), (2, 3, 4, 6, 7, 11, 12, 13, 14, 15, 18, 19, 21, 24),
    (1, 3, 4, 5, 7, 8, 12, 13, 14, 15, 16, 19, 20, 22), (2, 4, 5, 6, 8, 9, 13, 14, 15, 16, 17, 20, 21, 23),
    (1, 3, 5, 6, 7, 9, 10, 14, 15, 16, 17, 18, 21, 22, 24), (3, 5, 6, 8, 9, 10, 11, 13, 15, 19, 22, 23, 24),
)


def _lnav_dwords(words24: list[int]) -> list[int]:
    """u-blox SFRBX words from 24-bit LNAV data words (D29* = D30* = 0 before every word)."""
    out = []
    for d in words24:
        parity = 0
        for bits in _PARITY_BITS:
            parity = (parity << 1) | (sum((d >> (24 - b)) & 1 for b in bits) & 1)
        out.append((d << 6) | parity)
    return out


def _lnav_subframes(ubx_path: Path) -> dict[int, int]:
    """Last subframe 1-5 (240 data bits as an int) of the first GPS satellite with all five."""
    from pyubx2 import UBXReader

    per_sat: dict[int, dict[int, int]] = {}
    with open(ubx_path, "rb") as f:
        for raw, _ in UBXReader(f, protfilter=2, parsing=0):
            if raw[2:4] == b"\x02\x13" and raw[6] == 0 and raw[8] == 0:
                p = raw[6:-2]
                sf = gps_lnav_subframe(struct.unpack_from(f"<{p[4]}I", p, 8))
                if sf is not None:
                    per_sat.setdefault(p[1], {})[sf.subframe_id] = sf.bits.value
    return next(v for v in per_sat.values() if len(v) == 5)


def test_gps_iono_page_equals_rtklib(ubx_path: Path) -> None:
    """Subframe 4 page 18 is not in the walk log: a page with random content (real TLM and HOW)
    is decoded by us and by RTKLIB's decode_frame (which wants a whole frame, subframes 1-5)."""
    rk = pytest.importorskip("pyrtklib")
    frame = _lnav_subframes(ubx_path)
    rng = np.random.default_rng(18)
    words = [(frame[4] >> (24 * (9 - i))) & 0xFFFFFF for i in range(2)] + [int(w) for w in rng.integers(0, 1 << 24, 8)]
    words[2] = (words[2] & 0x00FFFF) | (1 << 22) | (56 << 16)  # data id 1, SV ID 56 (page 18)
    sf = gps_lnav_subframe(_lnav_dwords(words))
    assert sf is not None and sf.subframe_id == 4
    got = decode_gps_iono_utc(sf)
    assert got is not None
    frame[4] = sf.bits.value
    buf = getattr(rk, "Arr1Dunsigned char")(150)
    for k in range(1, 6):
        for i, b in enumerate(frame[k].to_bytes(30, "big")):
            buf[30 * (k - 1) + i] = b
    ion, utc, alm = rk.Arr1Ddouble(8), rk.Arr1Ddouble(8), rk.Arr1Dalm_t(64)
    assert rk.decode_frame(buf, rk.eph_t(), alm.ptr, ion, utc) == 1
    klob, leap = got
    assert klob.alpha == tuple(ion[i] for i in range(4)) and klob.beta == tuple(ion[i] for i in range(4, 8))
    assert leap == utc[4]  # RTKLIB utc[]: A0, A1, tot, WNt, dt_LS, ...


def test_corrupted_navigation_words_are_rejected(ubx_path: Path) -> None:
    """One flipped bit fails the GPS parity, the Galileo CRC or the BeiDou BCH check."""
    from pyubx2 import UBXReader

    samples = {}
    with open(ubx_path, "rb") as f:
        for raw, _ in UBXReader(f, protfilter=2, parsing=0):
            if raw[2:4] == b"\x02\x13" and (raw[6], raw[8]) in ((0, 0), (2, 1), (3, 4)):
                p = raw[6:-2]
                samples.setdefault((raw[6], raw[8]), list(struct.unpack_from(f"<{p[4]}I", p, 8)))
    decoders = {(0, 0): gps_lnav_subframe, (2, 1): galileo_inav_word, (3, 4): beidou_d1_subframe}
    assert set(samples) == set(decoders)
    for key, words in samples.items():
        decode = decoders[key]
        assert decode(words) is not None, key
        for word, bit in ((1, 9), (3, 17), (6, 2)):  # data bits of a few words
            bad = list(words)
            bad[word] ^= 1 << bit
            assert decode(bad) is None, (key, word, bit)


def test_crc24q_known_value() -> None:
    # CRC-24Q check value of the ASCII string "123456789" (RTCM 10403 / Galileo use this CRC)
    assert crc24q(b"123456789") == 0xCDE703


def test_orbits_are_plausible(contents: UbxContents) -> None:
    orbits = pytest.importorskip("gnss_io.orbits")
    table = orbits.EphemerisTable.from_records(list(contents.ephemerides))
    t = contents.obs.epoch_t_gps_s[0]
    radius = {"G": 26_560e3, "E": 29_600e3, "C": 27_906e3}  # MEO semi-major axes by design
    for e in contents.ephemerides:
        st = orbits.satellite_states(table, [e.sat_id], t, selection=None)
        if not st.valid[0]:
            assert e.health != 0, e.sat_id
            continue
        r = np.linalg.norm(st.p_ecef_m[0])
        a = e.sqrt_a_sqrtm**2
        assert a * (1 - e.e) - 1e3 < r < a * (1 + e.e) + 1e3, e.sat_id
        if e.e < 0.02:  # not E14/E18 (eccentric orbit)
            assert abs(r - radius[e.sat_id[0]]) < 200e3 + a * e.e, e.sat_id


@pytest.mark.parametrize("system, signal", [("G", "1C"), ("E", "1C"), ("C", "6I")])
def test_pseudoranges_fit_the_reference_position(contents: UbxContents, walk_dir: Path, ubx_path: Path,
                                                 system: str, signal: str) -> None:
    """pr − range(ephemeris, RTK reference) − c·clk_sat, less a per-epoch clock: std < 30 m.

    Ionosphere and troposphere are not modelled (a few m to ~15 m, elevation dependent); a
    wrong week, time scale or scale factor would give hundreds of metres to kilometres.
    """
    orbits = pytest.importorskip("gnss_io.orbits")
    from gnss_io.corrections import geometric_range_m

    _, p_rx = _first_pos_row(walk_dir, _geoid_undulation_m(ubx_path))
    o = contents.obs
    table = orbits.EphemerisTable.from_records(list(contents.ephemerides))
    first = o.epoch_start[20]  # the first 5 s: the receiver stands still (RTK fix, ~1 cm)
    m = (np.arange(o.n_obs) < first) & (o.system == system) & (o.signal == signal)
    st = orbits.transmit_states(table, o.sat_id[m], o.t_gps_s[m], o.pr_m[m])
    assert st.valid.sum() >= 4 * 20
    res = o.pr_m[m] - geometric_range_m(rx_ecef_m=p_rx, sat_ecef_m=st.p_ecef_m) + SPEED_OF_LIGHT_MPS * st.clk_s
    ep = o.epoch_index[m]
    ok = st.valid
    clock = {k: np.median(res[ok & (ep == k)]) for k in np.unique(ep[ok])}
    resid = res[ok] - np.array([clock[k] for k in ep[ok]])
    assert np.std(resid) < 30.0


# --------------------------------------------------------------------------- bad input

def test_missing_file_raises(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        read_ubx(tmp_path / "absent.ubx")


def test_random_bytes_raise(tmp_path: Path) -> None:
    rng = np.random.default_rng(1730)
    p = tmp_path / "noise.ubx"
    p.write_bytes(rng.integers(0, 256, 64 * 1024, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match="noise.ubx"):
        read_ubx(p)


def test_text_file_raises(tmp_path: Path, walk_dir: Path) -> None:
    p = tmp_path / "imu.ubx"
    p.write_bytes((walk_dir / "imu_1730_sf.csv").read_bytes()[:50_000])
    with pytest.raises(InputError, match="imu.ubx"):
        read_ubx(p)


def test_truncated_file_keeps_complete_frames(tmp_path: Path, ubx_path: Path, contents: UbxContents,
                                              caplog: pytest.LogCaptureFixture) -> None:
    data = ubx_path.read_bytes()
    cut = len(data) // 2 + 7  # in the middle of some frame
    p = tmp_path / "cut.ubx"
    p.write_bytes(data[:cut])
    with pytest.raises(InputError, match="--accept-truncated"):  # a cut log is refused by default
        read_ubx(p)
    with caplog.at_level(logging.WARNING, logger="gnss_io.readers.ubx"):
        c = read_ubx(p, accept_truncated=True)
    assert any("cut short" in r.getMessage() for r in caplog.records)
    n = c.obs.n_epochs
    assert 200 < n < 536
    assert np.array_equal(c.obs.epoch_t_gps_s, contents.obs.epoch_t_gps_s[:n])
    k = int(contents.obs.epoch_start[n])
    assert np.array_equal(c.obs.pr_m, contents.obs.pr_m[:k])


def test_only_a_partial_frame_raises(tmp_path: Path, ubx_path: Path) -> None:
    p = tmp_path / "stub.ubx"
    p.write_bytes(ubx_path.read_bytes()[:40])
    with pytest.raises(InputError, match="stub.ubx"):
        read_ubx(p)


def test_garbled_frames_are_skipped(tmp_path: Path, ubx_path: Path, contents: UbxContents,
                                    caplog: pytest.LogCaptureFixture) -> None:
    data = bytearray(ubx_path.read_bytes())
    # corrupt one payload byte inside each of three RAWX frames: their checksums fail
    starts = [i for i in range(len(data) - 4) if data[i:i + 4] == b"\xb5\x62\x02\x15"]
    for i in (starts[10], starts[200], starts[400]):
        data[i + 40] ^= 0xFF
    p = tmp_path / "garbled.ubx"
    p.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="gnss_io.readers.ubx"):
        c = read_ubx(p)
    assert any("damaged" in r.getMessage() for r in caplog.records)
    assert c.obs.n_epochs == 533
    kept = np.delete(contents.obs.epoch_t_gps_s, [10, 200, 400])
    assert np.array_equal(c.obs.epoch_t_gps_s, kept)
