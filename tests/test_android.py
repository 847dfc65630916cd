"""Android GnssLogger importer (gnss_io.readers.android) against GnssLogger's own RINEX.

``pixel6.txt`` (Raw rows every 18 s) and ``pixel6.23o`` (GnssLogger's RINEX of the same session,
every 12 s) share no epoch: 812 + 18 k = 795 + 12 m has no solution. So the pseudoranges are
compared with the RINEX ones Hermite-interpolated (pseudorange and its rate −D·λ at both
neighbouring RINEX epochs) to the Android epoch. The phone steers its clock between epochs
(FullBiasNanos changes by ~127 ns/s, ~450 m per 12 s, common to all satellites), so the
comparison is made after removing each epoch's median difference: what remains is phone code
noise across 12 s (p50 1.8 m, max 43 m measured), while every mistake in the time
arithmetic is a multiple of 1 ms of range (300 km: millisecond ambiguity), 100 ms (Galileo),
1 s (GLONASS leap seconds, 300 Mm) or 14 s (BeiDou).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gnss_io.cli import convert_main
from plumbing.errors import InputError
from gnss_io.readers.android import read_android_raw
from gnss_io.readers.rinex_obs import read_rinex_obs
from gnss_io.types import SPEED_OF_LIGHT_MPS

#: Above phone code noise over a 12 s interpolation (43 m worst measured), far below 1 ms of range.
PR_TOL_M = 100.0


@pytest.fixture(scope="module")
def pixel6(shared_data: Path) -> Path:
    d = shared_data / "android_gnsslogger" / "pixel6_2023-11-07"
    if not d.is_dir():
        pytest.skip(f"{d} absent")
    return d


def _hermite_to(rinex, t: float, sat: str, sig: str, freq_hz: float) -> tuple[float, float] | None:
    """RINEX pseudorange (m) and Doppler (Hz) of (sat, sig) interpolated to time ``t``; ``freq_hz``
    is the carrier (the RINEX reader knows GLONASS channels only from navigation records)."""
    te = rinex.epoch_t_gps_s
    k = int(np.searchsorted(te, t))
    if k == 0 or k >= te.size:
        return None
    rows = []
    for tk in (te[k - 1], te[k]):
        m = np.flatnonzero((rinex.t_gps_s == tk) & (rinex.sat_id == sat) & (rinex.signal == sig))
        if m.size != 1:
            return None
        rows.append(int(m[0]))
    j0, j1 = rows
    h = te[k] - te[k - 1]
    u = (t - te[k - 1]) / h
    lam0 = SPEED_OF_LIGHT_MPS / freq_hz
    v0, v1 = -rinex.doppler_hz[j0] * lam0, -rinex.doppler_hz[j1] * lam0
    pr = ((2 * u**3 - 3 * u**2 + 1) * rinex.pr_m[j0] + (u**3 - 2 * u**2 + u) * h * v0
          + (-2 * u**3 + 3 * u**2) * rinex.pr_m[j1] + (u**3 - u**2) * h * v1)
    return float(pr), float((1 - u) * rinex.doppler_hz[j0] + u * rinex.doppler_hz[j1])


def test_pixel6_pseudoranges_match_gnsslogger_rinex(pixel6: Path) -> None:
    obs = read_android_raw(pixel6 / "pixel6.txt").obs
    rinex = read_rinex_obs(pixel6 / "pixel6.23o")
    assert not set(np.round(obs.epoch_t_gps_s, 3)) & set(np.round(rinex.epoch_t_gps_s, 3))
    t_obs, diff = [], []
    t_all = obs.t_gps_s
    for i in range(obs.n_obs):
        got = _hermite_to(rinex, float(t_all[i]), str(obs.sat_id[i]), str(obs.signal[i]), float(obs.freq_hz[i]))
        if got is not None and np.isfinite(got[0]):
            t_obs.append(t_all[i])
            diff.append(obs.pr_m[i] - got[0])
    t_obs, diff = np.array(t_obs), np.array(diff)
    # nearly every observation has RINEX neighbours (not those of the last epochs or new satellites)
    assert diff.size > 0.9 * obs.n_obs
    resid = np.concatenate([diff[t_obs == t] - np.median(diff[t_obs == t]) for t in np.unique(t_obs)])
    assert np.max(np.abs(resid)) < PR_TOL_M, np.sort(np.abs(resid))[-5:]


def test_pixel6_signals_and_doppler(pixel6: Path) -> None:
    obs = read_android_raw(pixel6 / "pixel6.txt").obs
    rinex = read_rinex_obs(pixel6 / "pixel6.23o")
    # the same signal names GnssLogger's RINEX uses for the same tracking (C1C, C5Q)
    assert set(zip(obs.system.tolist(), obs.signal.tolist())) == set(zip(rinex.system.tolist(), rinex.signal.tolist()))
    got = []
    for i in range(obs.n_obs):
        r = _hermite_to(rinex, float(obs.t_gps_s[i]), str(obs.sat_id[i]), str(obs.signal[i]), float(obs.freq_hz[i]))
        if r is not None and np.isfinite(r[1]):
            got.append(obs.doppler_hz[i] - r[1])
    # Doppler changes by < 1 Hz/s for a phone at rest; a sign error would give 2·|D| (hundreds to
    # thousands of Hz); 20 Hz bounds the interpolation over 12 s plus the phone's frequency noise.
    assert len(got) > 0.9 * obs.n_obs
    assert np.max(np.abs(got)) < 20.0, np.percentile(np.abs(got), [50, 90, 100])


def _write_log(path: Path, src: Path, *, n_raw: int | None = None, cut: int = 0,
               drop_column: str | None = None) -> Path:
    lines = src.read_text().splitlines(keepends=True)
    out, raws = [], 0
    for ln in lines:
        if ln.startswith("Raw,"):
            raws += 1
            if n_raw is not None and raws > n_raw:
                continue
        if drop_column is not None and ln.startswith("# Raw,"):
            ln = ln.replace(f",{drop_column},", ",Unknown,")
        out.append(ln)
    text = "".join(out)
    path.write_text(text[:len(text) - cut] if cut else text)
    return path


def test_bad_logs_give_one_clear_error(pixel6: Path, tmp_path: Path) -> None:
    src = pixel6 / "pixel6.txt"
    with pytest.raises(InputError, match="no Raw rows"):
        read_android_raw(_write_log(tmp_path / "a.txt", src, n_raw=0))
    with pytest.raises(InputError, match="lacks column"):
        read_android_raw(_write_log(tmp_path / "b.txt", src, drop_column="ReceivedSvTimeNanos"))
    with pytest.raises(InputError, match="no '# Raw"):
        (tmp_path / "c.txt").write_text("Fix,GPS,1,2\n")
        read_android_raw(tmp_path / "c.txt")


def test_truncated_last_line(pixel6: Path, tmp_path: Path) -> None:
    src = pixel6 / "pixel6.txt"
    path = tmp_path / "cut.txt"
    lines = src.read_text().splitlines(keepends=True)
    raw = [ln for ln in lines if ln.startswith("Raw,")]
    path.write_text("".join(ln for ln in lines if ln.startswith("#")) + "".join(raw[:40]) + raw[40][:60])
    with pytest.raises(InputError, match="truncated"):
        read_android_raw(path)
    kept = read_android_raw(path, accept_truncated=True).obs
    full = read_android_raw(_write_log(tmp_path / "first40.txt", src, n_raw=40)).obs
    assert kept.n_obs == full.n_obs and np.array_equal(kept.pr_m, full.pr_m)


def test_cli_without_orbits_is_one_error_line(pixel6: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture) -> None:
    rc = convert_main(["android", str(pixel6 / "pixel6.txt"), "-o", str(tmp_path / "p.mcap")])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("fgo-convert:")]
    assert rc == 1 and len(err) == 1 and err[0].startswith("fgo-convert: error: ") and "--nav" in err[0]
    assert not (tmp_path / "p.mcap").exists()


# --------------------------------------------------------------------------- Decimeter Challenge sample

@pytest.fixture(scope="module")
def gsdc(shared_data: Path) -> Path:
    d = shared_data / "android_gnsslogger" / "gsdc2023_pixel7pro"
    if not d.is_dir():
        pytest.skip(f"{d} absent")
    return d


def _device_rows(gsdc: Path) -> dict[str, np.ndarray]:
    import csv

    with open(gsdc / "device_gnss.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["SvPositionXEcefMeters"] and r["IonosphericDelayMeters"]]
    out = {k: np.array([r[k] for r in rows]) for k in ("SignalType", "ConstellationType", "Svid", "utcTimeMillis")}
    for k in ("RawPseudorangeMeters", "SvClockBiasMeters", "IsrbMeters", "IonosphericDelayMeters",
              "TroposphericDelayMeters", "SvPositionXEcefMeters", "SvPositionYEcefMeters", "SvPositionZEcefMeters",
              "Cn0DbHz"):
        out[k] = np.array([float(r[k]) for r in rows])
    letter = {"1": "G", "3": "R", "6": "E"}
    out["sat_id"] = np.array([letter[c] + f"{int(s):02d}" for c, s in zip(out["ConstellationType"], out["Svid"])])
    return out


def test_gsdc_pseudoranges_equal_organisers_raw_pseudoranges(gsdc: Path) -> None:
    """Our pseudoranges vs the organisers' RawPseudorangeMeters, same epochs, satellites and signals.

    The organisers form them with one FullBiasNanos for the whole drive (a constant clock offset
    per epoch, −18.6 m at the first one); after removing each epoch's median the rest must vanish:
    0.1 mm bounds the csv's 15 significant digits (2.2e7 m → ~1e-8 m) and float64 nanoseconds."""
    obs = read_android_raw(gsdc / "gnss_log.txt").obs
    dev = _device_rows(gsdc)
    names = {"GPS_L1_CA": "1C", "GPS_L5_Q": "5Q", "GLO_G1_CA": "1C", "GAL_E1_C_P": "1C", "GAL_E5A_Q": "5Q"}
    sig = np.array([names[s] for s in dev["SignalType"]])
    t_obs = np.round(obs.t_gps_s)  # epochs are whole GPS seconds + sub-ms receiver bias
    t_dev = np.round(dev["utcTimeMillis"].astype(np.int64) * 1e-3 - 315_964_800.0 + 18)
    ours = {(t, s, g): p for t, s, g, p in zip(t_obs, obs.sat_id, obs.signal, obs.pr_m)}
    pairs = [(t, ours[(t, s, g)] - p) for t, s, g, p in zip(t_dev, dev["sat_id"], sig, dev["RawPseudorangeMeters"])
             if (t, s, g) in ours]
    assert len(pairs) >= 150  # 170 of ours, 180 rows of theirs (theirs keep 10 rows without code lock)
    t, d = np.array(pairs).T
    resid = np.concatenate([d[t == e] - np.median(d[t == e]) for e in np.unique(t)])
    assert np.max(np.abs(resid)) < 1e-4, np.max(np.abs(resid))


def _wls_reference(dev: dict[str, np.ndarray], t_ms: str, x0: np.ndarray) -> np.ndarray:
    """Weighted least-squares fix from the organisers' corrected band-1 pseudoranges
    (Raw + SvClockBias − Isrb − Iono − Tropo), one clock per constellation, Sagnac by rotating the
    satellite positions; the same weights (elevation and C/N0, gnss_io.obs_model.elevation_cn0_sigma)
    and 10° mask as fgo-spp, so the comparison tests the inputs, not the estimator's settings."""
    import pymap3d

    from gnss_io.obs_model import elevation_cn0_sigma

    m = (dev["utcTimeMillis"] == t_ms) & np.isin(dev["SignalType"], ["GPS_L1_CA", "GLO_G1_CA", "GAL_E1_C_P"])
    ps = np.column_stack([dev["SvPositionXEcefMeters"][m], dev["SvPositionYEcefMeters"][m],
                          dev["SvPositionZEcefMeters"][m]])
    pc = (dev["RawPseudorangeMeters"] + dev["SvClockBiasMeters"] - dev["IsrbMeters"] - dev["IonosphericDelayMeters"]
          - dev["TroposphericDelayMeters"])[m]
    sys_ = np.array([s[0] for s in dev["sat_id"][m]])
    x = np.r_[x0, 0.0, 0.0, 0.0]
    for _ in range(10):
        th = 7.2921151467e-5 * np.linalg.norm(ps - x[:3], axis=1) / SPEED_OF_LIGHT_MPS
        pr = np.column_stack([ps[:, 0] * np.cos(th) + ps[:, 1] * np.sin(th),
                              -ps[:, 0] * np.sin(th) + ps[:, 1] * np.cos(th), ps[:, 2]])
        los = pr - x[:3]
        rng = np.linalg.norm(los, axis=1)
        lat, lon, _h = pymap3d.ecef2geodetic(*x[:3])
        e, n, u = pymap3d.ecef2enu(*pr.T, lat, lon, _h)
        el = np.arctan2(u, np.hypot(e, n))
        use = el > np.radians(10.0)
        w = 1.0 / elevation_cn0_sigma(el, dev["Cn0DbHz"][m], sigma_zenith=3.0)
        H = np.column_stack([-los / rng[:, None], sys_ == "G", sys_ == "R", sys_ == "E"]).astype(float)
        dx = np.linalg.lstsq((H * w[:, None])[use], ((pc - rng - H[:, 3:] @ x[3:]) * w)[use], rcond=None)[0]
        x = x + dx
    return x[:3]


def test_gsdc_sample_converts_and_spp_matches_organisers_fix(gsdc: Path, tmp_path: Path) -> None:
    from gnss_io.cli import spp_main
    from gnss_io.log import read_log

    out = tmp_path / "phone.mcap"
    assert convert_main(["android", str(gsdc / "gnss_log.txt"), "--gsdc-satellites", str(gsdc / "device_gnss.csv"),
                         "--truth", str(gsdc / "ground_truth.csv"), "-o", str(out)]) == 0
    log = read_log(out)
    assert log.truth is not None and len(log.truth) == 5
    assert spp_main([str(out), "--out", str(tmp_path / "spp")]) == 0
    traj = np.genfromtxt(tmp_path / "spp" / "trajectory.csv", delimiter=",", names=True)
    assert traj.size == 5  # every epoch solved
    dev = _device_rows(gsdc)
    for k, t_ms in enumerate(np.unique(dev["utcTimeMillis"])):
        ours = np.array([traj["x_ecef_m"][k], traj["y_ecef_m"][k], traj["z_ecef_m"][k]])
        ref = _wls_reference(dev, t_ms, ours)
        # 0.13-0.15 m measured: Saastamoinen vs the organisers' troposphere (<= 0.2 m per satellite,
        # PDOP 1.3); the issue asks for 2 m, a wrong clock, ionosphere or Sagnac term costs metres.
        assert np.linalg.norm(ours - ref) < 0.5, (k, np.linalg.norm(ours - ref))


def test_phone_nmea_reference_times_are_gps_time(pixel6: Path) -> None:
    """The phone's GGA fixes (UTC time of day, date from RMC) land on GnssLogger's RINEX epochs
    (GPS time) once the 18 leap seconds are added: one epoch per fix, to the RINEX receive-time
    offset (< 1 ms); a missing or doubled leap-second step would be 18 s off."""
    from gnss_io.readers.android import read_android_truth

    truth = read_android_truth(pixel6 / "pixel6.nmea")
    rinex = read_rinex_obs(pixel6 / "pixel6.23o")
    assert len(truth) == rinex.n_epochs == 48
    assert np.max(np.abs(truth.t_gps_s - rinex.epoch_t_gps_s)) < 1e-3


def test_columns_are_found_by_name(pixel6: Path, tmp_path: Path) -> None:
    """Another GnssLogger version with the columns in another order reads the same."""
    src = (pixel6 / "pixel6.txt").read_text().splitlines(keepends=True)
    hdr = next(ln for ln in src if ln.startswith("# Raw,")).rstrip("\n").split(",")
    a, b = hdr.index("ReceivedSvTimeNanos"), hdr.index("Cn0DbHz")

    def swap(ln: str) -> str:
        f = ln.rstrip("\n").split(",")
        f[a], f[b] = f[b], f[a]
        return ",".join(f) + "\n"

    out = [swap(ln) if ln.startswith(("# Raw,", "Raw,")) else ln for ln in src]
    (tmp_path / "swapped.txt").write_text("".join(out))
    x, y = read_android_raw(pixel6 / "pixel6.txt").obs, read_android_raw(tmp_path / "swapped.txt").obs
    assert np.array_equal(x.pr_m, y.pr_m) and np.array_equal(x.cn0_dbhz, y.cn0_dbhz)


def test_galileo_100ms_ambiguous_rows_give_the_same_ranges(pixel6: Path, tmp_path: Path) -> None:
    """Galileo rows reduced to what a receiver knows before decoding the time of week (State
    with E1-C secondary-code lock only, ReceivedSvTimeNanos modulo 100 ms) must give the ranges
    of the decoded rows: a Galileo range (23-29 Mm) is shorter than 100 ms of light (30 Mm)."""
    src = (pixel6 / "pixel6.txt").read_text().splitlines(keepends=True)
    hdr = next(ln for ln in src if ln.startswith("# Raw,")).rstrip("\n").split(",")
    i_state, i_sv, i_const = hdr.index("State"), hdr.index("ReceivedSvTimeNanos"), hdr.index("ConstellationType")
    out = []
    for ln in src:
        if ln.startswith("Raw,"):
            f = ln.rstrip("\n").split(",")
            if f[i_const] == "6" and int(f[i_state]) & 2048:
                f[i_state] = str(int(f[i_state]) & ~(8 | 16384))
                f[i_sv] = str(int(f[i_sv]) % 100_000_000)
            ln = ",".join(f) + "\n"
        out.append(ln)
    (tmp_path / "gal100ms.txt").write_text("".join(out))
    x, y = read_android_raw(pixel6 / "pixel6.txt").obs, read_android_raw(tmp_path / "gal100ms.txt").obs
    e1 = (x.system == "E") & (x.signal == "1C")
    assert e1.sum() > 50 and x.n_obs == y.n_obs
    np.testing.assert_allclose(y.pr_m[e1], x.pr_m[e1], rtol=0, atol=1e-6)


def test_without_a_leapsecond_column_the_logs_own_date_decides(pixel6: Path, tmp_path: Path) -> None:
    log = pixel6 / "pixel6.txt"
    # pixel6.txt leaves LeapSecond empty: 2023 gives 18 s. The same rows moved back 364 whole weeks
    # (times of week unchanged) fall in late 2016, when GPS - UTC was 17 s, not today's 18.
    assert read_android_raw(log).leap_seconds == 18
    names = next(ln for ln in log.read_text().splitlines() if ln.startswith("# Raw,"))[2:].split(",")
    k = names.index("FullBiasNanos")
    weeks_ns = 364 * 604800 * 10**9
    lines = []
    for ln in log.read_text().splitlines():
        if ln.startswith("Raw,"):
            f = ln.split(",")
            f[k] = str(int(f[k]) + weeks_ns)  # FullBiasNanos is negative: GPS time = TimeNanos - FullBiasNanos
            ln = ",".join(f)
        lines.append(ln)
    moved = tmp_path / "pixel6_2016.txt"
    moved.write_text("\n".join(lines) + "\n")
    assert read_android_raw(moved).leap_seconds == 17
