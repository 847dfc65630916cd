"""RINEX navigation reader on the Berlin broadcast files, and its failure modes."""

from __future__ import annotations

import collections
import datetime as dt
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from plumbing.errors import InputError
from gnss_io.readers.rinex_nav import read_rinex_nav
from gnss_io.types import GlonassEphemeris, KeplerEphemeris, gps_seconds

MIXED_NAV = "BRDC00WRD_U_20161580000_01D_MN.rnx"
GPS_EPOCH = dt.datetime(1980, 1, 6)


def _body(path: Path) -> list[str]:
    lines = path.read_text().splitlines()
    end = next(i for i, ln in enumerate(lines) if "END OF HEADER" in ln)
    return lines[end + 1:]


def _text_record_counts(path: Path, rinex3: bool, system: str = "") -> collections.Counter:
    """Records per system counted from the text itself: record lines start in column 1."""
    counts: collections.Counter = collections.Counter()
    for ln in _body(path):
        if rinex3 and ln[:1].isalpha():
            counts[ln[0]] += 1
        elif not rinex3 and ln[:2].strip():
            counts[system] += 1
    return counts


def _v3_fields(lines: list[str], start: int, n_lines: int) -> list[float]:
    """Numbers of a RINEX 3 record (4 columns of 19 characters after the first line's epoch)."""
    text = [lines[start][23:80]] + [ln[4:80] for ln in lines[start + 1:start + n_lines]]
    vals = []
    for part in text:
        part = part.ljust(76)
        vals += [float(part[i:i + 19].replace("D", "E")) if part[i:i + 19].strip() else np.nan
                 for i in range(0, len(part.rstrip()), 19)]
    return vals


@pytest.fixture(scope="module")
def mixed(berlin_dir):
    """Records of the RINEX 3 mixed file (read once: georinex needs ~1.3 s for it)."""
    return read_rinex_nav([berlin_dir / MIXED_NAV])


# --------------------------------------------------------------------------- content

@pytest.mark.parametrize(("name", "rinex3", "system"), [
    ("brdc1580.16n", False, "G"), ("brdc1580.16g", False, "R"), (MIXED_NAV, True, ""),
])
def test_every_record_of_the_file_is_read(berlin_dir, name, rinex3, system):
    records, _ = read_rinex_nav([berlin_dir / name])
    got = collections.Counter(r.sat_id[0] for r in records)
    assert got == _text_record_counts(berlin_dir / name, rinex3, system)


def test_mixed_rinex3_file_has_all_four_systems(mixed):
    records, _ = mixed
    kinds = {(r.sat_id[0], type(r)) for r in records}
    assert kinds == {("G", KeplerEphemeris), ("E", KeplerEphemeris), ("C", KeplerEphemeris), ("R", GlonassEphemeris)}


def test_records_shared_by_two_files_are_kept_once(berlin_dir, mixed):
    a, _ = read_rinex_nav([berlin_dir / "brdc1580.16n"])
    b, _ = mixed
    both, _ = read_rinex_nav([berlin_dir / "brdc1580.16n", berlin_dir / MIXED_NAV])
    def ident(r):  # the same broadcast, whatever number of digits the writer used
        return (r.sat_id, r.toe_gps_s, getattr(r, "iode", None), round(getattr(r, "tgd_s", 0.0) * 1e12))

    shared = {ident(r) for r in a} & {ident(r) for r in b}
    assert len(shared) > 200  # the two files overlap for most of the day
    assert len(both) == len(a) + len(b) - len(shared)
    twice, _ = read_rinex_nav([berlin_dir / "brdc1580.16n"] * 2)
    assert twice == a


def test_klobuchar_parameters_come_from_the_rinex2_header(berlin_dir):
    _, iono = read_rinex_nav([berlin_dir / "brdc1580.16n"])
    header = (berlin_dir / "brdc1580.16n").read_text().splitlines()[:10]
    alpha = [float(x.replace("D", "E")) for x in next(h for h in header if "ION ALPHA" in h)[:60].split()]
    beta = [float(x.replace("D", "E")) for x in next(h for h in header if "ION BETA" in h)[:60].split()]
    assert iono is not None
    assert iono.alpha == tuple(alpha) and iono.beta == tuple(beta)


def test_mixed_file_without_ionosphere_header_gives_none(mixed):
    _, iono = mixed
    assert iono is None


def test_glonass_tb_is_utc_plus_leap_seconds_and_state_in_metres(berlin_dir):
    records, _ = read_rinex_nav([berlin_dir / "brdc1580.16g"])
    r01 = min((r for r in records if r.sat_id == "R01"), key=lambda r: r.toe_gps_s)
    # First R01 record: epoch 2016-06-06 00:15:00 UTC; GPS − UTC = 17 s (header LEAP SECONDS).
    assert r01.toe_gps_s == gps_seconds(1900, 86400.0 + 900.0 + 17.0)
    # RINEX: X = -0.655342626953D+04 km, clock bias (−τn) -0.142809003591D-03 s, slot 1.
    assert r01.p_ecef_m[0] == pytest.approx(-6553426.26953, abs=1e-3)
    assert r01.clk_bias_s == pytest.approx(-0.142809003591e-03, rel=1e-11)
    assert r01.freq_slot == 1
    assert 25.0e6 < np.linalg.norm(r01.p_ecef_m) < 26.0e6


def test_beidou_times_are_bdt_plus_14_s(mixed):
    records, _ = mixed
    c01 = min((r for r in records if r.sat_id == "C01"), key=lambda r: r.toe_gps_s)
    # "C01 2016 06 06 16 00 00" in BDT, toe 1.44e5 s of BDT week 544 (= GPS week 1900):
    # 14 s later in GPS time.
    assert c01.toc_gps_s == gps_seconds(1900, 144014.0)
    assert c01.toe_gps_s == gps_seconds(1900, 144014.0)


def test_galileo_group_delay_matches_the_clock_of_each_message(berlin_dir, mixed):
    # I/NAV clocks refer to E1/E5b (use BGD(E1,E5b)), F/NAV to E1/E5a (use BGD(E1,E5a)).
    records, _ = mixed
    ours = {(r.sat_id, r.toc_gps_s, r.af0_s): r.tgd_s for r in records if r.sat_id[0] == "E"}
    lines = _body(berlin_dir / MIXED_NAV)
    n_checked = collections.Counter()
    for i, ln in enumerate(lines):
        if ln[:1] != "E":
            continue
        v = _v3_fields(lines, i, 8)
        y, mo, d, h, mi, s = (int(x) for x in ln[4:23].split())
        toc = (dt.datetime(y, mo, d, h, mi, s) - GPS_EPOCH).total_seconds()
        fnav = int(v[20]) & 0x100 != 0
        assert ours[(ln[:3], toc, v[0])] == (v[25] if fnav else v[26])
        n_checked[fnav] += 1
    assert n_checked[True] > 10 and n_checked[False] > 10


def test_toe_in_the_next_week_than_toc_is_rolled_over(berlin_dir, tmp_path):
    # A record sent just before the week boundary: toc Sat 23:59:44 (week 1900), toe = 0 s of
    # week 1901, but the writer put toc's week (1900) in the record. Built from a real record.
    lines = (berlin_dir / "brdc1580.16n").read_text().splitlines()
    end = next(i for i, ln in enumerate(lines) if "END OF HEADER" in ln)
    rec = lines[end + 1:end + 9]
    rec[0] = " 1 16  6 11 23 59 44.0" + rec[0][22:]
    rec[3] = rec[3][:3] + " 0.000000000000D+00" + rec[3][22:]
    assert float(rec[5][41:60].replace("D", "E")) == 1900.0
    path = tmp_path / "rollover.16n"
    path.write_text("\n".join(lines[:end + 1] + rec) + "\n")
    (r,), _ = read_rinex_nav([path])
    assert r.toc_gps_s == gps_seconds(1900, 604784.0)
    assert r.toe_gps_s == gps_seconds(1901, 0.0)


def test_repeated_rinex2_record_keeps_its_satellite(berlin_dir, tmp_path):
    # Receiver-written RINEX 2 files repeat ephemerides; georinex alone would drop G01 entirely.
    lines = (berlin_dir / "brdc1580.16n").read_text().splitlines()
    end = next(i for i, ln in enumerate(lines) if "END OF HEADER" in ln) + 1
    g01, g02 = lines[end:end + 8], lines[end + 8:end + 16]
    path = tmp_path / "repeat.16n"
    path.write_text("\n".join(lines[:end] + g01 + g02 + g01) + "\n")
    records, _ = read_rinex_nav([path])
    assert [r.sat_id for r in records] == ["G01", "G02"]


# --------------------------------------------------------------------------- failures

def _truncate(src: Path, dst: Path, n_records: int, lines_per_record: int) -> Path:
    """Copy the header and ``n_records`` records, then half a record cut inside a line."""
    lines = src.read_text().splitlines()
    end = next(i for i, ln in enumerate(lines) if "END OF HEADER" in ln) + 1
    cut = end + n_records * lines_per_record + 2
    dst.write_text("\n".join(lines[:cut] + [lines[cut][:31]]) + "\n")
    return dst


@pytest.mark.parametrize(("src", "lines_per_record"), [
    ("brdc1580.16n", 8), ("brdc1580.16g", 4), (MIXED_NAV, 8),
])
def test_truncated_file_is_refused_or_keeps_the_whole_records_on_request(berlin_dir, tmp_path, caplog, src, lines_per_record):
    path = _truncate(berlin_dir / src, tmp_path / f"t_{src}", 20, lines_per_record)
    n_text = sum(_text_record_counts(path, src == MIXED_NAV, "X").values())  # the cut one included
    with pytest.raises(InputError, match="ends inside a record"):
        read_rinex_nav([path])
    with caplog.at_level("WARNING", logger="gnss_io.readers.rinex_nav"):
        records, _ = read_rinex_nav([path], accept_truncated=True)
    full, _ = read_rinex_nav([berlin_dir / src])
    assert len(records) == n_text - 1
    assert set(records) <= set(full)  # the whole records read exactly as from the full file
    assert [m for m in caplog.messages if "skipped (damaged" in m] == [f"{path}: 1 of {n_text} records skipped (damaged; the file ends inside a record: cut short?), {n_text - 1} kept"]


def test_a_number_that_is_not_one_skips_only_its_record(berlin_dir, tmp_path, caplog):
    lines = (berlin_dir / MIXED_NAV).read_text().splitlines()
    end = next(i for i, ln in enumerate(lines) if "END OF HEADER" in ln) + 1
    lines[end + 2] = lines[end + 2][:4] + "   not-a-number!!!" + lines[end + 2][22:]
    path = tmp_path / "bad.rnx"
    path.write_text("\n".join(lines) + "\n")
    with caplog.at_level("WARNING", logger="gnss_io.readers.rinex_nav"):
        records, _ = read_rinex_nav([path])
    full, _ = read_rinex_nav([berlin_dir / MIXED_NAV])
    assert len(records) == len(full) - 1
    n_text = sum(_text_record_counts(berlin_dir / MIXED_NAV, True).values())
    assert caplog.messages == [f"{path}: 1 of {n_text} records skipped (damaged), {len(full) - 1} kept"]


@pytest.mark.parametrize("case", ["garbage_text", "empty_file", "observation_file", "missing_file", "header_only"])
def test_bad_input_raises_input_error_with_one_line_naming_the_file(berlin_dir, tmp_path, case):
    if case == "garbage_text":
        path = tmp_path / "garbage.16n"
        path.write_text("this is not\na navigation file\n")
    elif case == "empty_file":
        path = tmp_path / "empty.16n"
        path.write_text("")
    elif case == "observation_file":
        path = berlin_dir / "Berlin_Potsdamer_Platz.obs"
    elif case == "header_only":
        lines = (berlin_dir / MIXED_NAV).read_text().splitlines()
        end = next(i for i, ln in enumerate(lines) if "END OF HEADER" in ln) + 1
        path = tmp_path / "header_only.rnx"
        path.write_text("\n".join(lines[:end]) + "\n")
    else:
        path = tmp_path / "does_not_exist.16n"
    with pytest.raises(InputError) as info:
        read_rinex_nav([path])
    msg = str(info.value)
    assert path.name in msg and "\n" not in msg


# --------------------------------------------------------------------------- the old reader as reference

def _georinex_reference(path: Path) -> list:
    """Records as the georinex-based reader (before the own parser) gave them; test-only."""
    import io
    import warnings

    georinex = pytest.importorskip("georinex")  # the old reader's parser, kept only as this reference

    def sv_load(src):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # xarray FutureWarnings in georinex's merge
            return georinex.load(src)

    header = georinex.rinexheader(path)
    ds = sv_load(path)
    if float(header["version"]) < 3:  # georinex drops satellites with repeated epochs
        lines = path.read_text().splitlines(keepends=True)
        end = next(i for i, ln in enumerate(lines) if "END OF HEADER" in ln) + 1
        out, seen, keep = lines[:end], set(), True
        for ln in lines[end:]:
            if ln[:2].strip().isdigit():
                keep = ln[:22].replace(" ", "") not in seen
                seen.add(ln[:22].replace(" ", ""))
            if keep:
                out.append(ln)
        ds = sv_load(io.StringIO("".join(out)))
    sv = np.asarray(ds["sv"].values).astype(str)
    sat = np.array([s[:3] for s in sv.tolist()])
    present = np.isfinite(np.asarray(ds["SVclockBias"].values, dtype=np.float64))
    ti, si = np.nonzero(present)
    times = np.asarray(ds["time"].values)[ti]
    ns = (times.astype("datetime64[ns]") - np.datetime64("1980-01-06", "ns")).astype(np.int64)
    t_s = (ns // 1_000_000_000).astype(np.float64) + (ns % 1_000_000_000) * 1e-9

    def c(name):
        return np.asarray(ds[name].values, dtype=np.float64)[ti, si] if name in ds else np.full(ti.size, np.nan)

    out = []
    leap = int(str(header["LEAP SECONDS"])[:6]) if header.get("LEAP SECONDS") else 17  # 2016: 17 s
    kepler_vars = {"af0_s": "SVclockBias", "af1_sps": "SVclockDrift", "af2_sps2": "SVclockDriftRate",
                   "sqrt_a_sqrtm": "sqrtA", "e": "Eccentricity", "i0_rad": "Io", "omega0_rad": "Omega0",
                   "omega_rad": "omega", "m0_rad": "M0", "delta_n_radps": "DeltaN", "idot_radps": "IDOT",
                   "omega_dot_radps": "OmegaDot", "cuc_rad": "Cuc", "cus_rad": "Cus", "crc_m": "Crc",
                   "crs_m": "Crs", "cic_rad": "Cic", "cis_rad": "Cis"}
    col = {f: c(v) for f, v in kepler_vars.items()}
    sats = sat[si]
    is_c, is_e = np.char.startswith(sats, "C"), np.char.startswith(sats, "E")
    src = c("DataSrc")
    fnav = is_e & np.isfinite(src) & ((np.nan_to_num(src).astype(np.int64) & 0x100) != 0)
    tgd = np.select([is_c, fnav, is_e], [c("TGD1"), c("BGDe5a"), c("BGDe5b")], c("TGD"))
    health = np.where(is_c, c("SatH1"), c("health"))
    offset = np.where(is_c, 14.0, 0.0)
    toc = t_s + offset
    week = np.select([is_c, is_e], [c("BDTWeek") + 1356, c("GALWeek")], c("GPSWeek"))
    toe = week * 604800.0 + c("Toe") + offset
    toe = toe + np.rint((toc - toe) / 604800.0) * 604800.0
    iode = np.select([is_c, is_e], [c("AODE"), c("IODnav")], c("IODE"))
    ura = np.where(is_e, c("SISA"), c("SVacc"))
    fit_raw = c("FitIntvl")
    is_g, is_j = np.char.startswith(sats, "G"), np.char.startswith(sats, "J")
    fit_h = np.select([is_g, is_j], [np.where(np.isfinite(fit_raw) & (fit_raw >= 4), fit_raw, 4.0),
                                     np.where(fit_raw == 1, 4.0, 2.0)], 4.0)
    gl = {n: c(n) for n in ("X", "Y", "Z", "dX", "dY", "dZ", "dX2", "dY2", "dZ2", "SVrelFreqBias", "FreqNum")}
    for i, s in enumerate(sats.tolist()):
        if s[0] in "GJEC":
            out.append(KeplerEphemeris(
                sat_id=s, toc_gps_s=toc[i], toe_gps_s=toe[i], tgd_s=tgd[i], iode=int(iode[i]),
                health=int(health[i]), ura_m=ura[i], fit_interval_s=fit_h[i] * 3600.0,
                **{f: col[f][i] for f in kepler_vars}))
        elif s[0] == "R":
            out.append(GlonassEphemeris(
                sat_id=s, toe_gps_s=t_s[i] + leap, p_ecef_m=(gl["X"][i], gl["Y"][i], gl["Z"][i]),
                v_ecef_mps=(gl["dX"][i], gl["dY"][i], gl["dZ"][i]),
                a_ecef_mps2=(gl["dX2"][i], gl["dY2"][i], gl["dZ2"][i]), clk_bias_s=col["af0_s"][i],
                clk_rel_freq=gl["SVrelFreqBias"][i], freq_slot=int(gl["FreqNum"][i]), health=int(health[i])))
    return out


def _as_numbers(rec) -> tuple[tuple, NDArray]:
    """(identity fields, every float field flattened) of a record."""
    import dataclasses

    ident, nums = [], []
    for f in dataclasses.fields(rec):
        v = getattr(rec, f.name)
        if isinstance(v, str) or isinstance(v, int) and not isinstance(v, bool) and f.name != "toe_gps_s":
            ident.append(v)
        else:
            nums.extend(np.ravel(v).astype(np.float64).tolist())
    return tuple(ident), np.array(nums)


@pytest.mark.parametrize("name", ["brdc1580.16n", "brdc1580.16g", MIXED_NAV])
def test_berlin_records_equal_what_the_georinex_reader_gave(berlin_dir, name):
    from gnss_io.readers.rinex_nav import _dedup_key

    ref_all = _georinex_reference(berlin_dir / name)
    ref = {}
    for r in ref_all:
        ref.setdefault(_dedup_key(r), r)
    ours, _ = read_rinex_nav([berlin_dir / name])
    ref_sorted = sorted(ref.values(), key=lambda r: (r.sat_id, r.toe_gps_s))
    assert len(ours) == len(ref_sorted)
    for a, b in zip(ours, ref_sorted):
        ia, na = _as_numbers(a)
        ib, nb = _as_numbers(b)
        assert ia == ib
        # Both parse the same text: differences can only be float formatting noise.
        np.testing.assert_allclose(na, nb, rtol=1e-12, atol=0.0, equal_nan=True)
