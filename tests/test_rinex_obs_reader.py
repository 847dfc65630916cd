"""The vectorised RINEX observation reader: same table as the georinex-based reader it replaced
(on the three real recordings), the format's corner cases on small files written here, and one
clear InputError for each kind of bad input."""

from __future__ import annotations

import bz2
import dataclasses
import gzip
import logging
import re
from pathlib import Path

import numpy as np
import pytest

from plumbing.errors import InputError
from gnss_io.readers.compression import read_bytes
from gnss_io.readers.rinex_obs import read_rinex_obs, read_rinex_obs_georinex
from gnss_io.rinex_export import write_rinex3_obs
from gnss_io.types import OBS_COLUMNS, ObservationTable

HK_OBS = "hk_tst_static_2020/2020_06_03_TST_03.obs"
# georinex reads RINEX 3 at ~0.3-0.6 s per epoch on this 2-core machine (one xarray merge per
# system and epoch): the reference reads of HK and of the walk export keep to their first epochs.
N_HK_REFERENCE_EPOCHS = 20
N_WALK_EPOCHS = 15


# --------------------------------------------------------------------------- writers of small files

def _label(content: str, label: str) -> str:
    return f"{content:<60.60}{label:<20}\n"


def _first_obs(time_system: str) -> str:
    return _label(f"{2020:6d}{6:6d}{3:6d}{3:6d}{2:6d}{27.004:13.7f}{'':5}{time_system:<3}", "TIME OF FIRST OBS")


def _v3_header(types: dict[str, list[str]], *, version: str = "3.04", system: str = "M",
               time_system: str = "GPS", extra: tuple[str, ...] = ()) -> str:
    out = [_label(f"{version:>9}{'':11}{'OBSERVATION DATA':<20}{system:<20}", "RINEX VERSION / TYPE"),
           _label("test", "PGM / RUN BY / DATE")]
    for s, codes in types.items():
        for i in range(0, len(codes), 13):
            head = f"{s}  {len(codes):3d}" if i == 0 else " " * 6
            out.append(_label(head + "".join(f" {c}" for c in codes[i:i + 13]), "SYS / # / OBS TYPES"))
    out.append(_first_obs(time_system))
    out.extend(extra)
    out.append(_label("", "END OF HEADER"))
    return "".join(out)


def _v2_header(codes: list[str], *, system: str = "M", time_system: str = "GPS") -> str:
    out = [_label(f"{'2.11':>9}{'':11}{'OBSERVATION DATA':<20}{system:<20}", "RINEX VERSION / TYPE"),
           _label("test", "PGM / RUN BY / DATE")]
    for i in range(0, len(codes), 9):
        head = f"{len(codes):6d}" if i == 0 else " " * 6
        out.append(_label(head + "".join(f"{c:>6}" for c in codes[i:i + 9]), "# / TYPES OF OBSERV"))
    out.append(_first_obs(time_system))
    out.append(_label("", "END OF HEADER"))
    return "".join(out)


def _field(v: float | None, lli: int | None = None, ssi: int | None = None) -> str:
    value = " " * 14 if v is None else f"{v:14.3f}"
    return value + (" " if lli is None else str(lli)) + (" " if ssi is None else str(ssi))


def _v3_epoch(sec: float, n: int, flag: int = 0, minute: int = 2) -> str:
    return f"> 2020 06 03 03 {minute:02d}{sec:11.7f}  {flag:1d}{n:3d}\n"


def _v2_epoch(sec: float, sats: list[str], flag: int = 0) -> str:
    line = f" 20  6  3  3  2{sec:11.7f}  {flag:1d}{len(sats):3d}"
    out = line + "".join(sats[:12]) + "\n"
    for i in range(12, len(sats), 12):
        out += " " * 32 + "".join(sats[i:i + 12]) + "\n"
    return out


def _v2_record(fields: list[str]) -> str:
    return "".join("".join(fields[i:i + 5]).rstrip() + "\n" for i in range(0, len(fields), 5))


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode("ascii"))
    return p


def _t_gps_s(minute: int, sec: float) -> float:
    """GPS seconds of 2020-06-03 03:mm:ss (day 14,759 after 1980-01-06)."""
    return 14759 * 86400.0 + 3 * 3600.0 + minute * 60.0 + sec


# --------------------------------------------------------------------------- equality with georinex

def _assert_same_table(new: ObservationTable, ref: ObservationTable, *, lli_bands: tuple[str, ...],
                       time_atol_s: float = 0.0) -> None:
    """Same epochs, rows and values; both readers turn the same decimal text into the nearest
    double, so values must be bit-identical (far inside the brief's 1 mm / 1e-3 cycle)."""
    np.testing.assert_allclose(new.epoch_t_gps_s, ref.epoch_t_gps_s, rtol=0, atol=time_atol_s)
    np.testing.assert_array_equal(new.epoch_start, ref.epoch_start)
    np.testing.assert_array_equal(new.sat_id, ref.sat_id)
    np.testing.assert_array_equal(new.signal, ref.signal)
    for column in ("pr_m", "cp_cyc", "doppler_hz", "cn0_dbhz", "freq_hz"):
        np.testing.assert_array_equal(getattr(new, column), getattr(ref, column), err_msg=column)
    # georinex keeps loss-of-lock indicators of a few bands only (see read_rinex_obs_georinex)
    band = new.signal.astype("<U1")
    compared = np.isin(band, lli_bands)
    np.testing.assert_array_equal(new.lli[compared], ref.lli[compared])


def test_berlin_rinex2_equals_the_georinex_reader(berlin_dir: Path) -> None:
    path = berlin_dir / "Berlin_Potsdamer_Platz.obs"
    new = read_rinex_obs(path, glonass_slots={"R01": 1, "R02": -4})
    ref = read_rinex_obs_georinex(path, glonass_slots={"R01": 1, "R02": -4})
    assert new.n_epochs == 1375
    _assert_same_table(new, ref, lli_bands=("1", "2", "5"))


def _beidou_b1i_as_rinex303(table: ObservationTable) -> ObservationTable:
    """georinex keeps RINEX 3.02's band-1 name for BeiDou B1I ("1I"); the reader renames it to
    3.03's "2I" (band 1 is B1C from 3.03 on), so B1I gets its own carrier, 1561.098 MHz."""
    b1 = (table.system == "C") & (table.signal.astype("<U1") == "1")
    signal = table.signal.copy()
    signal[b1] = np.char.add("2", np.array([s[1:] for s in signal[b1]], dtype="<U2"))
    freq_hz = table.freq_hz.copy()
    freq_hz[b1] = 1561.098e6
    return dataclasses.replace(table, signal=signal, freq_hz=freq_hz)


def test_hk_rinex302_equals_the_georinex_reader(shared_data: Path, tmp_path: Path) -> None:
    path = shared_data / HK_OBS
    if not path.is_file():
        pytest.skip(f"{path} not present")
    cut = tmp_path / "hk_cut.obs"
    text = path.read_bytes()
    starts = [m.start() for m in re.finditer(rb"\n>", text)][:N_HK_REFERENCE_EPOCHS + 1]
    cut.write_bytes(text[: starts[-1] + 1])
    new = read_rinex_obs(cut)
    ref = _beidou_b1i_as_rinex303(read_rinex_obs_georinex(cut))
    assert new.n_epochs == N_HK_REFERENCE_EPOCHS
    assert set(new.signal[new.system == "C"]) == {"2I", "7I"}
    assert {"G", "R", "E", "J", "C"} <= set(np.unique(new.system))
    # the old reader kept georinex's microsecond-truncated times for this file (its epoch-line
    # pattern wanted zero-padded months): up to 1 µs off, the new one has the line's own value
    _assert_same_table(new, ref, lli_bands=("1", "2"), time_atol_s=1.01e-6)
    tags = [(int(ln[16:18]), float(ln[18:29])) for ln in cut.read_bytes().split(b"\n") if ln.startswith(b">")]
    np.testing.assert_array_equal(new.epoch_t_gps_s, [_t_gps_s(m, sec) for m, sec in tags])
    # the whole file: every epoch, and the first epochs identical to the cut copy
    full = read_rinex_obs(path)
    assert full.n_epochs == 986
    k = int(new.epoch_start[-1])
    np.testing.assert_array_equal(full.pr_m[:k], new.pr_m)


def test_walk_rinex304_export_equals_the_georinex_reader(walk_dir: Path, tmp_path: Path) -> None:
    from gnss_io.readers.ubx import read_ubx

    obs = read_ubx(walk_dir / "gnss_1730.ubx").obs
    keep = np.arange(obs.n_obs) < obs.epoch_start[N_WALK_EPOCHS]
    sub = obs.select(keep)
    sub = ObservationTable(sub.epoch_t_gps_s[:N_WALK_EPOCHS], sub.epoch_start[: N_WALK_EPOCHS + 1],
                           **{c: getattr(sub, c) for c in OBS_COLUMNS})
    path = tmp_path / "walk.rnx"
    write_rinex3_obs(path, sub)
    new = read_rinex_obs(path)
    ref = read_rinex_obs_georinex(path)
    assert new.n_epochs == N_WALK_EPOCHS
    _assert_same_table(new, ref, lli_bands=("1", "2"))


# --------------------------------------------------------------------------- format corner cases

def test_rinex2_continuation_lines_and_six_obs_types(tmp_path: Path) -> None:
    codes = ["C1", "L1", "D1", "S1", "P2", "L2"]  # > 5 types: two lines per satellite
    sats = [f"G{k:02d}" for k in range(1, 11)] + [f"R{k:02d}" for k in range(1, 5)] + [" 30"]  # 15 > 12
    body = _v2_epoch(27.004, sats)
    expect = {}
    for n, s in enumerate(sats):
        pr, cp, pr2 = 2.0e7 + 1000.123 * n, 1.05e8 + 0.5 * n, 2.0e7 + 1003.456 * n
        body += _v2_record([_field(pr, None, 7), _field(cp, 1 if n == 3 else None, 7), _field(-100.25 * n),
                            _field(40.0 + n), _field(pr2), _field(cp * 0.78, 2 if n == 4 else None)])
        expect[s.replace(" ", "G")] = (pr, cp, pr2, -100.25 * n, 40.0 + n)
    path = _write(tmp_path, "cont.obs", _v2_header(codes) + body)
    obs = read_rinex_obs(path)
    assert obs.n_epochs == 1 and obs.n_obs == 30
    assert "G30" in set(obs.sat_id)  # blank system letter = GPS in a mixed RINEX 2 file
    for s, (pr, cp, pr2, dop, cn0) in expect.items():
        one = obs.sat_id == s
        np.testing.assert_array_equal(obs.signal[one], ["1C", "2P"])
        np.testing.assert_array_equal(obs.pr_m[one], [pr, pr2])
        assert obs.cp_cyc[one][0] == pytest.approx(cp, abs=5e-4)
        assert obs.doppler_hz[one][0] == pytest.approx(dop, abs=5e-4)
        assert obs.cn0_dbhz[one][0] == cn0
    assert obs.lli[(obs.sat_id == "G04") & (obs.signal == "1C")][0] == 1
    assert obs.lli[(obs.sat_id == "G05") & (obs.signal == "2P")][0] == 2
    _assert_same_table(obs, read_rinex_obs_georinex(path), lli_bands=("1", "2"))


@pytest.mark.parametrize("header_system", ["G", "R", "E", "S", "M"])
def test_rinex2_header_systems(tmp_path: Path, header_system: str) -> None:
    letter = "G" if header_system == "M" else header_system
    sats = [f"{letter}05", " 07" if header_system in ("G", "M") else f"{letter}07"]
    body = _v2_epoch(1.0, sats) + "".join(_v2_record([_field(2.1e7 + k), _field(40.0)]) for k in range(2))
    path = _write(tmp_path, "sys.obs", _v2_header(["C1", "S1"], system=header_system) + body)
    obs = read_rinex_obs(path)
    np.testing.assert_array_equal(obs.sat_id, [f"{letter}05", f"{letter}07"])
    np.testing.assert_array_equal(obs.pr_m, [2.1e7, 2.1e7 + 1])


def test_epoch_flags_events_and_cycle_slip_records_are_skipped(tmp_path: Path) -> None:
    types = {"G": ["C1C", "L1C", "S1C"]}
    sat = "G01" + _field(2.2e7) + _field(1.1e8) + _field(45.0) + "\n"
    slip = "G01" + _field(None) + _field(1.0) + "\n"
    body = (_v3_epoch(1.0, 1) + sat
            + _v3_epoch(1.5, 2, flag=4) + _label("a comment inside the data", "COMMENT")
            + _label("           1.0000     1.0000     1.0000", "ANTENNA: DELTA H/E/N")
            + _v3_epoch(2.0, 1, flag=1) + sat          # power failure before: still an epoch
            + _v3_epoch(2.0, 1, flag=6) + slip          # cycle-slip records of that epoch
            + _v3_epoch(2.5, 0, flag=5)                 # external event, no records
            + _v3_epoch(2.7, 1, flag=2) + _label("moving", "COMMENT")
            + _v3_epoch(3.0, 1) + sat)
    obs = read_rinex_obs(_write(tmp_path, "events.rnx", _v3_header(types) + body))
    np.testing.assert_array_equal(obs.epoch_t_gps_s, [_t_gps_s(2, s) for s in (1.0, 2.0, 3.0)])
    np.testing.assert_array_equal(obs.pr_m, [2.2e7] * 3)


def test_header_change_event_redeclares_the_observation_types(tmp_path: Path) -> None:
    body = (_v3_epoch(1.0, 1) + "G01" + _field(2.2e7) + _field(45.0) + "\n"
            + _v3_epoch(1.5, 1, flag=4) + _label("G    2 S1C C1C", "SYS / # / OBS TYPES")
            + _v3_epoch(2.0, 1) + "G01" + _field(46.0) + _field(2.3e7) + "\n")
    obs = read_rinex_obs(_write(tmp_path, "change.rnx", _v3_header({"G": ["C1C", "S1C"]}) + body))
    np.testing.assert_array_equal(obs.pr_m, [2.2e7, 2.3e7])
    np.testing.assert_array_equal(obs.cn0_dbhz, [45.0, 46.0])


def test_blank_and_missing_trailing_fields(tmp_path: Path) -> None:
    types = {"G": ["C1C", "L1C", "D1C", "S1C", "C5Q", "L5Q"], "E": ["C1C", "L1C", "C7Q"]}
    body = (_v3_epoch(1.0, 4)
            + "G01" + _field(2.2e7) + _field(None) + _field(-5.5) + _field(44.0) + _field(2.2e7 + 3) + "\n"
            + "G02" + _field(None) + _field(1.2e8) + _field(1.0) + _field(30.0) + _field(2.3e7) + _field(9.9e7, 1)
            + "\n"
            + "E11" + _field(2.4e7) + "\n"   # trailing fields missing altogether
            + "E12" + _field(2.5e7)[:14] + "\n")  # ... even the indicators of the last one
    obs = read_rinex_obs(_write(tmp_path, "blank.rnx", _v3_header(types) + body))
    rows = list(zip(obs.sat_id.tolist(), obs.signal.tolist()))
    assert rows == [("E11", "1C"), ("E12", "1C"), ("G01", "1C"), ("G01", "5Q"), ("G02", "5Q")]
    assert np.isnan(obs.cp_cyc[2]) and obs.doppler_hz[2] == -5.5 and obs.cn0_dbhz[2] == 44.0
    assert np.isnan(obs.cp_cyc[3]) and np.isnan(obs.cn0_dbhz[3])  # G01 L5Q blank
    assert obs.cp_cyc[4] == 9.9e7 and obs.lli[4] == 1              # LLI of a band-5 phase kept
    assert np.isnan(obs.cp_cyc[:2]).all()


def test_rinex4_header_and_time_systems(tmp_path: Path) -> None:
    extra = (_label("G L1C", "SYS / PHASE SHIFT"), _label("DBHZ", "SIGNAL STRENGTH UNIT"))
    body = _v3_epoch(1.0, 1) + "C19" + _field(2.2e7) + "\n"
    v4 = read_rinex_obs(_write(tmp_path, "v4.rnx", _v3_header({"C": ["C2I"]}, version="4.00", extra=extra) + body))
    assert v4.epoch_t_gps_s[0] == _t_gps_s(2, 1.0)
    bdt = read_rinex_obs(_write(tmp_path, "bdt.rnx", _v3_header({"C": ["C2I"]}, time_system="BDT") + body))
    assert bdt.epoch_t_gps_s[0] == _t_gps_s(2, 1.0) + 14.0  # BDT = GPST - 14 s
    with pytest.raises(InputError, match="time system 'GLO'"):
        read_rinex_obs(_write(tmp_path, "glo.rnx", _v3_header({"C": ["C2I"]}, time_system="GLO") + body))
    # a GLONASS-only RINEX 2 file without a time system is in GLONASS (UTC) time
    glo2 = _v2_header(["C1"], system="R", time_system="   ") + _v2_epoch(1.0, ["R01"]) + _v2_record([_field(2e7)])
    with pytest.raises(InputError, match="time system 'GLO'"):
        read_rinex_obs(_write(tmp_path, "glo2.obs", glo2))


def test_scale_factor_divides_the_stored_values(tmp_path: Path) -> None:
    extra = (_label("G   10   1 L1C", "SYS / SCALE FACTOR"),)
    body = _v3_epoch(1.0, 1) + "G01" + _field(2.2e7) + _field(1.1e9) + "\n"
    obs = read_rinex_obs(_write(tmp_path, "scale.rnx", _v3_header({"G": ["C1C", "L1C"]}, extra=extra) + body))
    assert obs.pr_m[0] == 2.2e7 and obs.cp_cyc[0] == 1.1e8


@pytest.mark.parametrize("suffix,pack", [(".crx", None), (".crx.gz", gzip.compress), (".20d.Z", "Z"),
                                         (".crx.bz2", bz2.compress), (".obs.gz", "plain-gz")])
def test_compressed_files_read_like_the_plain_one(berlin_dir: Path, tmp_path: Path, suffix: str, pack) -> None:
    import hatanaka
    import ncompress

    plain_path = berlin_dir / "Berlin_Potsdamer_Platz.obs"
    lines = plain_path.read_bytes().split(b"\n")
    epochs = [i for i, ln in enumerate(lines) if ln.startswith(b" 16  6  6")]
    small = b"\n".join(lines[: epochs[40]]) + b"\n"  # 40 epochs keep the test fast
    plain = tmp_path / "small.obs"
    plain.write_bytes(small)
    if pack == "plain-gz":
        data = gzip.compress(small)
    else:
        data = hatanaka.rnx2crx(small)
        data = ncompress.compress(data) if pack == "Z" else (pack(data) if pack else data)
    packed = tmp_path / f"small{suffix}"
    packed.write_bytes(data)
    a, b = read_rinex_obs(plain), read_rinex_obs(packed)
    assert b.n_epochs == a.n_epochs == 40
    for column in ("epoch_t_gps_s", "epoch_start", "sat_id", "signal", "pr_m", "cp_cyc", "cn0_dbhz", "lli"):
        np.testing.assert_array_equal(getattr(b, column), getattr(a, column), err_msg=column)


def test_compression_checks_the_name_against_the_content(tmp_path: Path) -> None:
    fake = tmp_path / "x.crx.gz"
    fake.write_bytes(bytes(range(256)) * 4)  # binary, but neither gzip nor Compact RINEX
    with pytest.raises(InputError, match="gzip"):
        read_bytes(fake)
    renamed = tmp_path / "z.20o.gz"  # already gunzipped by a download tool, name kept
    renamed.write_bytes(_v3_header({"G": ["C1C"]}).encode() + _GOOD_BODY.encode())
    assert read_rinex_obs(renamed).pr_m.tolist() == [2.2e7]
    broken = tmp_path / "y.obs.gz"
    packed = gzip.compress(bytes(range(256)) * 64)
    broken.write_bytes(packed[: len(packed) // 2])
    with pytest.raises(InputError, match="corrupt or truncated gzip"):
        read_bytes(broken)


# --------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.99])
@pytest.mark.parametrize("recording,epoch_tag", [("berlin_potsdamer_platz/Berlin_Potsdamer_Platz.obs", b" 16  6  6"),
                                                 (HK_OBS, b"> 2020")])
def test_truncated_file_names_the_last_complete_epoch(shared_data: Path, tmp_path: Path, fraction: float,
                                                      recording: str, epoch_tag: bytes) -> None:
    source = shared_data / recording
    if not source.is_file():
        pytest.skip(f"{source} not present")
    text = source.read_bytes()
    cut = text[: int(len(text) * fraction)]
    path = tmp_path / "cut.obs"
    path.write_bytes(cut)
    with pytest.raises(InputError, match="truncated inside the epoch at line .*the last complete epoch is at line"):
        read_rinex_obs(path)
    # explicitly accepted: the complete epochs, the incomplete one dropped
    n_epoch_lines = sum(1 for ln in cut.split(b"\n") if ln.startswith(epoch_tag))
    obs = read_rinex_obs(path, accept_truncated=True)
    assert obs.n_epochs == n_epoch_lines - 1


def test_truncated_hatanaka_file(berlin_dir: Path, tmp_path: Path) -> None:
    import hatanaka

    crx = hatanaka.rnx2crx((berlin_dir / "Berlin_Potsdamer_Platz.obs").read_bytes())
    path = tmp_path / "cut.crx"
    path.write_bytes(crx[: len(crx) // 2])
    with pytest.raises(InputError, match="truncated Hatanaka"):
        read_rinex_obs(path)


_GOOD_BODY = _v3_epoch(1.0, 1) + "G01" + _field(2.2e7) + "\n"


@pytest.mark.parametrize("text,message", [
    ("", "empty file"),
    ("garbage\n" * 20, "not a RINEX file"),
    (_v3_header({"G": ["C1C"]}).replace(_label("", "END OF HEADER"), "") + _GOOD_BODY, "no END OF HEADER"),
    (_v3_header({"G": ["C1C"]}).replace("OBSERVATION DATA", "N: GNSS NAV DATA"), "not a RINEX observation file"),
    (_v2_header(["C1"]).replace("     1    C1", " 99999    C1") + _v2_epoch(1.0, ["G01"]), "99999 observation types"),
    (_v3_header({"G": ["C1C"]}).replace("G    1 C1C", "G  999 C1C"), "999 observation types"),
    (_v3_header({"G": ["C1C", "L1C"]}).replace("G    2 C1C L1C", "G    3 C1C L1C"),
     "3 observation types declared but 2"),
    (_v3_header({"G": ["C1C"]}) + _v3_epoch(2.0, 1) + "G01" + _field(2.2e7) + "\n" + _GOOD_BODY,
     "epoch times go backwards: line 8 is earlier than line 6"),
    (_v3_header({"G": ["C1C"]}) + _v3_epoch(1.0, 1) + "G01    2204x000.000\n", "line 7: garbage in the numeric field"),
    (_v3_header({"G": ["C1C"]}) + _v3_epoch(1.0, 1) + "G01" + _field(2.2e7)[:14] + "x\n", "loss-of-lock"),
    (_v3_header({"G": ["C1C"]}) + _v3_epoch(1.0, 1).replace(" 06 ", " 13 ") + "G01" + _field(2.2e7) + "\n",
     "line 6: impossible epoch date"),
    (_v3_header({"G": ["C1C"]}) + _v3_epoch(1.0, 1) + "X01" + _field(2.2e7) + "\n", "line 7: bad satellite id"),
    (_v3_header({"G": ["C1C"]}) + "G01" + _field(2.2e7) + "\n", "line 6: expected an epoch line"),
    (_v3_header({"G": ["C1C"]}), "no observation epochs"),
])
def test_bad_input_is_one_clear_error(tmp_path: Path, text: str, message: str) -> None:
    path = _write(tmp_path, "bad.rnx", text)
    with pytest.raises(InputError, match=message):
        read_rinex_obs(path)


def test_a_repeated_epoch_keeps_its_first_copy_with_one_warning(tmp_path: Path, caplog) -> None:
    # Loggers sometimes write an epoch twice: hard but valid data, not a reason to refuse the file.
    body = (_v3_epoch(1.0, 1) + "G01" + _field(2.2e7) + "\n" + _v3_epoch(1.0, 1) + "G01" + _field(2.3e7) + "\n"
            + _v3_epoch(2.0, 1) + "G01" + _field(2.4e7) + "\n")
    path = _write(tmp_path, "twice.rnx", _v3_header({"G": ["C1C"]}) + body)
    with caplog.at_level(logging.WARNING, logger="gnss_io.readers.rinex_obs"):
        table = read_rinex_obs(path)
    assert table.n_epochs == 2
    assert table.pr_m.tolist() == [2.2e7, 2.4e7]
    assert [m for m in caplog.messages if "repeated epochs" in m] == [
        "twice.rnx: 1 repeated epochs ignored (the first copy is kept; e.g. line 8)"]


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        read_rinex_obs(tmp_path / "missing.obs")


def test_truncation_warning_is_one_line(berlin_dir: Path, tmp_path: Path, caplog) -> None:
    text = (berlin_dir / "Berlin_Potsdamer_Platz.obs").read_bytes()
    path = tmp_path / "cut.obs"
    path.write_bytes(text[:200_000])
    with caplog.at_level(logging.WARNING, logger="gnss_io.readers.rinex_obs"):
        read_rinex_obs(path, accept_truncated=True)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "\n" not in warnings[0].getMessage()


def test_damaged_files_give_a_table_or_an_input_error(berlin_dir: Path, tmp_path: Path) -> None:
    """Seeded damage (bytes changed, lines dropped or repeated, cuts) of a real file: every read
    ends in a table or an InputError of one line, never another exception."""
    lines = (berlin_dir / "Berlin_Potsdamer_Platz.obs").read_bytes().split(b"\n")
    epochs = [i for i, ln in enumerate(lines) if ln.startswith(b" 16  6  6")]
    good = lines[: epochs[30]]
    rng = np.random.default_rng(7)
    path = tmp_path / "damaged.obs"
    outcomes = {"table": 0, "error": 0}
    for _ in range(120):
        damaged = list(good)
        kind = rng.integers(0, 4)
        i = int(rng.integers(0, len(damaged)))
        if kind == 0:
            ln = bytearray(damaged[i] or b" ")
            ln[int(rng.integers(0, len(ln)))] = int(rng.choice(list(b" 0123456789.-GRx>")))
            damaged[i] = bytes(ln)
        elif kind == 1:
            del damaged[i]
        elif kind == 2:
            damaged.insert(i, damaged[int(rng.integers(0, len(damaged)))])
        text = b"\n".join(damaged) + b"\n"
        if kind == 3:
            text = text[: int(rng.integers(0, len(text)))]
        path.write_bytes(text)
        try:
            read_rinex_obs(path)
            outcomes["table"] += 1
        except InputError as err:
            assert "\n" not in str(err)
            outcomes["error"] += 1
    assert outcomes["table"] > 0 and outcomes["error"] > 0  # both kinds of damage occurred


def test_epochs_without_satellites(tmp_path: Path) -> None:
    body = (_v2_epoch(1.0, []) + _v2_epoch(2.0, ["G01"]) + _v2_record([_field(2.2e7)]) + _v2_epoch(3.0, []))
    obs = read_rinex_obs(_write(tmp_path, "empty_epochs.obs", _v2_header(["C1"]) + body))
    np.testing.assert_array_equal(obs.epoch_t_gps_s, [_t_gps_s(2, 2.0)])


def test_crlf_line_endings_read_like_lf(berlin_dir: Path, tmp_path: Path) -> None:
    lines = (berlin_dir / "Berlin_Potsdamer_Platz.obs").read_bytes().split(b"\n")
    epochs = [i for i, ln in enumerate(lines) if ln.startswith(b" 16  6  6")]
    lf = b"\n".join(lines[: epochs[20]]) + b"\n"
    a = read_rinex_obs(_write(tmp_path, "lf.obs", lf.decode()))
    crlf = tmp_path / "crlf.obs"
    crlf.write_bytes(lf.replace(b"\n", b"\r\n"))
    b = read_rinex_obs(crlf)
    for column in ("epoch_t_gps_s", "sat_id", "signal", "pr_m", "cp_cyc", "cn0_dbhz", "lli"):
        np.testing.assert_array_equal(getattr(b, column), getattr(a, column), err_msg=column)
