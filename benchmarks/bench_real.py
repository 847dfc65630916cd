"""Every real recording under the shared data folder, end to end (issue 10).

For each recording: ``fgo-convert`` (timed: reading the receiver files and writing the MCAP log),
``fgo-spp``, ``fgo-run`` behind every gate, and RTKLIB's single-point solution (pyrtklib, RTKLIB
2.4.3 with EX's chi-square rule, see ``benchmarks/rtklib_peer.py``) where RTKLIB can read the
files. Every step runs as its own process through the installed ``fgo-*`` commands, exactly as a
user would type it, so a failure of one step is a row of the table, never the end of the run.

Printed: one table (recording, solution, epochs solved / epochs, h_rmse, h_p95, status) and the
conversion throughput. Horizontal errors are matched in GPS time against the log's reference
(``summary.json`` of each command).

    python benchmarks/bench_real.py                      # everything (~5-10 min on 2 cores)
    python benchmarks/bench_real.py --only hk_tst_static --gates passthrough,raim
    python benchmarks/bench_real.py --json out/bench_real.json --workdir out/bench_real
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

GATES = ("passthrough", "raim", "svm", "xgboost", "lstm", "attn_lstm")


def shared_data_dir() -> Path:
    return Path(os.environ.get("FGO_SHARED_DATA", REPO.parent / "shared" / "data"))


@dataclass(frozen=True)
class Recording:
    """One real recording: how to convert it and what RTKLIB can read of it.

    ``convert_args(data_dir, out_mcap)`` gives the ``fgo-convert`` arguments; ``rtklib(data_dir,
    work_dir)`` gives (obs, nav files, systems) for RTKLIB's single-point solution, or None.
    ``labels``: the log carries NLOS labels (the oracle gate can run).
    """

    name: str
    folder: str
    description: str
    convert_args: Callable[[Path, Path], list[str]]
    rtklib: Callable[[Path, Path], tuple[Path, list[Path], tuple[str, ...]] | None] | None = None
    labels: bool = False
    fgo_args: tuple[str, ...] = ()


def _berlin(d: Path, out: Path) -> list[str]:
    b = d / "berlin_potsdamer_platz"
    return ["rinex", str(b / "Berlin_Potsdamer_Platz.obs"), str(b / "brdc1580.16n"), str(b / "brdc1580.16g"),
            "--truth", str(b / "ground_truth_librsf.txt"), "--truth-time-offset", "126641.7",
            "--odometry", str(b / "librsf_input_preprocessed.txt"), "-o", str(out)]


def _berlin_rtk(d: Path, work: Path):
    b = d / "berlin_potsdamer_platz"
    return b / "Berlin_Potsdamer_Platz.obs", [b / "brdc1580.16n", b / "brdc1580.16g"], ("G", "R")


def _smartloc(d: Path, out: Path) -> list[str]:
    b = d / "berlin_potsdamer_platz"
    return ["smartloc", str(b / "nlos_labels_rxm_rawx_first60s.csv"), "--nav", str(b / "brdc1580.16n"),
            "--nav", str(b / "brdc1580.16g"), "-o", str(out)]


def _walk(d: Path, out: Path) -> list[str]:
    w = d / "walk_0827"
    # The .pos heights are above sea level: N = -21.387 m there (the receiver's NAV-PVT).
    return ["ubx", str(w / "gnss_1730.ubx"), "--truth", str(w / "gnss_1730_sf.pos"),
            "--truth-height-offset", "-21.387", "--imu", str(w / "imu_1730_sf.csv"),
            "--imu-rpy-deg", "180,0,-90", "-o", str(out)]


def _walk_rtk(d: Path, work: Path):
    from benchmarks.rtklib_peer import convert_ubx_to_rinex

    obs, nav = convert_ubx_to_rinex(d / "walk_0827" / "gnss_1730.ubx", work / "walk_rtklib")
    return obs, [nav], ("G", "R", "E")


HK_POINT = "22.299915404,114.177707462,4.89"  # surveyed antenna position (hk_tst_static_2020/README.md)


def _hk_navs(d: Path) -> list[Path]:
    h = d / "hk_tst_static_2020"
    return [h / f"hksc155{hour}.20{kind}" for hour in "cd" for kind in "nglb"]


def _hk(d: Path, out: Path) -> list[str]:
    h = d / "hk_tst_static_2020"
    return ["rinex", str(h / "2020_06_03_TST_03.obs"), *map(str, _hk_navs(d)),
            "--truth-static", HK_POINT, "-o", str(out)]


def _hk_rtk(d: Path, work: Path):
    return d / "hk_tst_static_2020" / "2020_06_03_TST_03.obs", _hk_navs(d), ("G", "R", "E", "C", "J")


def _gsdc(d: Path, out: Path) -> list[str]:
    a = d / "android_gnsslogger" / "gsdc2023_pixel7pro"
    return ["android", str(a / "gnss_log.txt"), "--gsdc-satellites", str(a / "device_gnss.csv"),
            "--truth", str(a / "ground_truth.csv"), "-o", str(out)]


RECORDINGS = (
    Recording("berlin", "berlin_potsdamer_platz", "car, deep urban, RINEX 2.11 G+R, odometry",
              _berlin, _berlin_rtk),
    Recording("berlin_smartloc_60s", "berlin_potsdamer_platz", "first 60 s as smartLoc RXM-RAWX table, NLOS labels",
              _smartloc, None, labels=True),
    Recording("walk", "walk_0827", "hand-held u-blox UBX + IMU, backyard", _walk, _walk_rtk),
    Recording("hk_tst_static", "hk_tst_static_2020", "static F9P, street canyon, RINEX 3.02 G+R+E+C+J",
              _hk, _hk_rtk),
    Recording("gsdc2023_pixel7pro", "android_gnsslogger", "Pixel 7 Pro GnssLogger, 5 epochs, organisers' satellites",
              _gsdc),
)

#: Recordings in the shared folder that no command can solve, and why (shown in the table).
UNSUPPORTED = {
    "android_gnsslogger/pixel6_2023-11-07": "no navigation file for its day (the GnssLogger text and RINEX "
                                            "convert; nothing to compute satellites from)",
}


@dataclass
class Row:
    recording: str
    solution: str
    epochs: int | None = None
    epochs_solved: int | None = None
    h_rmse_m: float | None = None
    h_p95_m: float | None = None
    wall_s: float | None = None
    status: str = "ok"
    details: dict = field(default_factory=dict)


def _bin(name: str) -> str:
    here = Path(sys.executable).parent / name
    return str(here) if here.exists() else name


def _run(cmd: Sequence[str], timeout_s: float) -> tuple[int, str, float]:
    """Run one command; (exit code, the line that says why it failed or warned, wall seconds)."""
    code, msg, wall, _ = _run_full(cmd, timeout_s)
    return code, msg, wall


def _run_full(cmd: Sequence[str], timeout_s: float) -> tuple[int, str, float, str]:
    t0 = time.perf_counter()
    try:
        p = subprocess.run(list(cmd), capture_output=True, text=True, timeout=timeout_s,
                           env={**os.environ, "MPLBACKEND": "Agg"})
    except subprocess.TimeoutExpired:
        return -1, f"timed out after {timeout_s:.0f} s", time.perf_counter() - t0, ""
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    # The last error-looking line says why a command failed; a crash (negative code) says so.
    msg = next((ln for ln in reversed(err) if "error" in ln.lower()), err[-1] if err else "")
    if p.returncode < 0:
        msg = f"killed by signal {-p.returncode} {msg}".strip()
    return p.returncode, msg, time.perf_counter() - t0, p.stderr


def _summary_row(rec: str, solution: str, out: Path, code: int, msg: str, wall_s: float) -> Row:
    if code != 0:
        return Row(rec, solution, status=f"FAILED ({code}): {msg[:160]}", wall_s=wall_s)
    s = json.loads((out / "summary.json").read_text())
    n = s.get("epochs")
    solved = s.get("epochs_solved", None)
    if solved is None:  # fgo-run: every epoch with an estimate (any smoother state, or single point)
        solved = int(s.get("epochs_fgo_any", s.get("epochs_fgo", 0))) + int(s.get("epochs_spp", 0))
    keep = ("epochs_predicted", "epochs_reset", "epochs_restart", "epochs_spp", "epochs_duplicate", "epochs_none",
            "smoother_resets", "restarts_after_outage", "restarts_after_divergence", "clock_jumps", "diverged",
            "n_excluded", "n_obs")
    row = Row(rec, solution, epochs=n, epochs_solved=solved, h_rmse_m=s.get("h_rmse_m"), h_p95_m=s.get("h_p95_m"),
              wall_s=wall_s, details={k: s[k] for k in keep if k in s})
    if msg and "warning" in msg.lower():
        row.details["warning"] = msg
    return row


def _rtklib_rows(rec: Recording, data: Path, work: Path, truth) -> list[Row]:
    """RTKLIB's single point as shipped (elevation-only weights) and with a 35 dB-Hz SNR mask.

    RTKLIB 2.4.3 has no C/N0 term in its weights, so in a street canyon a few reflected
    low-C/N0 signals pull its fix (Hong Kong GPS: G09 at 28 dB-Hz, +126 m, keeps half weight);
    fgo-spp down-weights them by C/N0. The SNR mask is RTKLIB's nearest equivalent.
    """
    from benchmarks.rtklib_peer import ChiSquare, RtklibConfig, read_rinex, solve_single_point
    from gnss_io.metrics import error_stats_m, horizontal_errors_m

    t0 = time.perf_counter()
    try:
        obs, navs, systems = rec.rtklib(data, work)
        inp = read_rinex(obs, navs)
    except Exception as err:  # the peer is best effort: its failure is a row, not the end of the run
        return [Row(rec.name, "RTKLIB single point", status=f"FAILED: {type(err).__name__}: {err}"[:160])]
    read_s = time.perf_counter() - t0
    rows = []
    for mask, label in ((None, ""), (35.0, ", SNR mask 35 dB-Hz")):
        t1 = time.perf_counter()
        sol = solve_single_point(inp, RtklibConfig(systems=systems, chi_square=ChiSquare.REPORT,
                                                   snr_mask_dbhz=mask))
        stats = error_stats_m(horizontal_errors_m(sol.t_gps_s, sol.p_ecef_m, truth))
        rows.append(Row(rec.name, f"RTKLIB single point ({'+'.join(systems)}, chi2 reported{label})",
                        epochs=sol.n_epochs, epochs_solved=int(sol.valid.sum()), h_rmse_m=stats.h_rmse_m,
                        h_p95_m=stats.h_p95_m, wall_s=read_s + time.perf_counter() - t1))
    return rows


def bench_recording(rec: Recording, data: Path, work: Path, gates: Sequence[str], timeout_s: float,
                    with_rtklib: bool) -> tuple[list[Row], dict]:
    rows: list[Row] = []
    log = work / f"{rec.name}.mcap"
    code, msg, wall, stderr = _run_full([_bin("fgo-convert"), *rec.convert_args(data, log), "--force"], timeout_s)
    conv = {"recording": rec.name, "description": rec.description, "process_s": wall, "status": "ok"}
    if code != 0:
        conv["status"] = f"FAILED ({code}): {msg[:160]}"
        rows.append(Row(rec.name, "fgo-convert", status=conv["status"], wall_s=wall))
        return rows, conv
    from gnss_io.log import read_log

    lg = read_log(log, topics=("obs", "truth"))
    # fgo-convert reports its own time from reading the first file to the renamed MCAP
    # ("... in 0.41 s (2400 epochs/s; ..."); the process time adds Python's start-up and imports.
    m = re.search(r"\sin\s+([0-9.]+)\s+s\s+\(", stderr)
    work_s = float(m.group(1)) if m else float("nan")
    conv.update(epochs=lg.obs.n_epochs, observations=lg.obs.n_obs,
                obs_per_epoch=lg.obs.n_obs / max(lg.obs.n_epochs, 1), convert_s=work_s,
                epochs_per_s=lg.obs.n_epochs / work_s if work_s > 0 else float("nan"),
                process_epochs_per_s=lg.obs.n_epochs / wall)
    out = work / f"{rec.name}_spp"
    code, msg, wall = _run([_bin("fgo-spp"), str(log), "--out", str(out), "--force"], timeout_s)
    rows.append(_summary_row(rec.name, "fgo-spp", out, code, msg, wall))
    run_gates = list(gates) + (["oracle"] if rec.labels else [])
    for gate in run_gates:
        out = work / f"{rec.name}_{gate}"
        code, msg, wall = _run([_bin("fgo-run"), "--gate", gate, str(log), "--out", str(out), "--force",
                                "--no-viewer", "--no-progress", *rec.fgo_args], timeout_s)
        rows.append(_summary_row(rec.name, f"fgo-run --gate {gate}", out, code, msg, wall))
    if with_rtklib and rec.rtklib is not None and lg.truth is not None:
        rows += _rtklib_rows(rec, data, work, lg.truth)
    return rows, conv


def _fmt(v, digits: int = 1) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "—"
    return f"{v:,.{digits}f}" if isinstance(v, float) else str(v)


def print_tables(conversions: list[dict], rows: list[Row], header: str) -> None:
    print(header)
    print()
    print("| recording | what | epochs | obs/epoch | convert s | epochs/s | process s | status |")
    print("|---|---|---|---|---|---|---|---|")
    for c in conversions:
        print(f"| {c['recording']} | {c['description']} | {_fmt(c.get('epochs'))} | {_fmt(c.get('obs_per_epoch'))} "
              f"| {_fmt(c.get('convert_s'), 2)} | {_fmt(c.get('epochs_per_s'), 0)} | {_fmt(c.get('process_s'), 2)} "
              f"| {c['status']} |")
    print()
    print("| recording | solution | solved/epochs | h_rmse m | h_p95 m | wall s | status / notes |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        notes = r.status if r.status != "ok" else ", ".join(
            f"{k}={v}" for k, v in r.details.items() if k not in ("n_obs",) and v not in (0, False, None, {}))
        print(f"| {r.recording} | {r.solution} | {_fmt(r.epochs_solved)}/{_fmt(r.epochs)} | {_fmt(r.h_rmse_m)} "
              f"| {_fmt(r.h_p95_m)} | {_fmt(r.wall_s)} | {notes} |")
    failures = [r for r in rows if r.status != "ok"]
    print()
    print(f"{len(rows)} runs, {len(failures)} failures")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench_real", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="recordings: " + ", ".join(r.name for r in RECORDINGS))
    p.add_argument("--data", type=Path, default=None,
                   help="shared data folder (default $FGO_SHARED_DATA or ../shared/data)")
    p.add_argument("--only", default="", help="comma-separated recordings to run (default: all)")
    p.add_argument("--gates", default=",".join(GATES), help="comma-separated gates for fgo-run (default: all)")
    p.add_argument("--no-rtklib", action="store_true", help="skip RTKLIB's single-point solution")
    p.add_argument("--timeout", type=float, default=900.0, metavar="S", help="limit per command (default %(default)s s)")
    p.add_argument("--workdir", type=Path, default=None, help="keep logs and results here (default: a temp dir)")
    p.add_argument("--json", type=Path, default=None, help="also write the tables as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    data = args.data or shared_data_dir()
    if not data.is_dir():
        print(f"bench_real: error: shared data not found at {data} (set FGO_SHARED_DATA or --data)", file=sys.stderr)
        return 1
    names = [n for n in args.only.split(",") if n]
    unknown = set(names) - {r.name for r in RECORDINGS}
    if unknown:
        print(f"bench_real: error: unknown recording(s) {sorted(unknown)}", file=sys.stderr)
        return 1
    gates = [g for g in args.gates.split(",") if g]
    t0 = time.perf_counter()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_real_"))
    work.mkdir(parents=True, exist_ok=True)
    conversions, rows = [], []
    try:
        for rec in RECORDINGS:
            if names and rec.name not in names:
                continue
            if not (data / rec.folder).is_dir():
                conversions.append({"recording": rec.name, "description": rec.description,
                                    "status": f"missing: {data / rec.folder}"})
                continue
            print(f"bench_real: {rec.name} ...", file=sys.stderr, flush=True)
            r, c = bench_recording(rec, data, work, gates, args.timeout, not args.no_rtklib)
            rows += r
            conversions.append(c)
        if not names:
            for folder, why in UNSUPPORTED.items():
                if (data / folder).is_dir():
                    conversions.append({"recording": folder, "description": "", "status": f"not run: {why}"})
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    try:
        from benchmarks.rtklib_peer import rtklib_version
        rtk = f"RTKLIB {rtklib_version()} (pyrtklib)"
    except Exception:
        rtk = "RTKLIB not available"
    header = (f"bench_real: Python {platform.python_version()}, {os.cpu_count()} CPUs, {platform.machine()}, "
              f"{rtk}; total {time.perf_counter() - t0:.0f} s")
    print_tables(conversions, rows, header)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"conversions": conversions, "runs": [asdict(r) for r in rows]},
                                        indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
