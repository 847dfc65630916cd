"""Single-point positioning against the peer (RTKLIB via pyrtklib): speed and accuracy.

Run from the repository root::

    python -m benchmarks.bench_spp [--json out/bench_spp.json] [--repeat 3]

For the Berlin drive (RINEX) and the walk (UBX) it measures, best of ``--repeat`` runs
(``time.perf_counter``):

* ``fgo-convert``: receiver files -> MCAP log, through the CLI function (read + write);
* ``fgo-spp``: :func:`gnss_io.spp.solve_spp` alone, and with :func:`gnss_io.log.read_log` first;
* RTKLIB 2.4.3 (pyrtklib): ``pntpos`` over every epoch (RINEX already read), ``postpos``
  (RTKLIB's C driver: read RINEX, solve, write ``.pos``) and, for the walk, ``convrnx``
  (RTKLIB's UBX -> RINEX decoder);

and the horizontal error of every solution against the reference, matched in GPS time with
:mod:`gnss_io.metrics`. Settings: single point, broadcast ephemerides, Klobuchar,
Saastamoinen, 10° mask, GPS + GLONASS (the walk has no GLONASS, so also GPS + Galileo).
See benchmarks/README.md for what the RTKLIB rows mean.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pymap3d

from benchmarks.rtklib_peer import (
    ChiSquare,
    RtklibConfig,
    convert_ubx_to_rinex,
    log_to_rinex,
    read_rinex,
    rtklib_version,
    run_postpos,
    solve_single_point,
)
from gnss_io.metrics import error_stats_m, horizontal_errors_m
from gnss_io.cli import convert_main
from gnss_io.log import read_log
from gnss_io.orbits import EphemerisTable
from gnss_io.spp import SppConfig, solve_spp
from gnss_io.types import GnssLog, TruthSamples

REPO_ROOT = Path(__file__).resolve().parents[1]
_SPP_TOPICS = ("obs", "ephemeris", "iono", "truth")


def shared_data_dir() -> Path:
    return Path(os.environ.get("FGO_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


def best_time_s(fn: Callable[[], object], repeat: int) -> tuple[float, object]:
    """Smallest wall time of ``repeat`` calls and the last call's result."""
    best, result = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


@dataclass(frozen=True)
class AccuracyRow:
    """Horizontal error of one solution against the reference (m); bias = mean east/north error."""

    solver: str
    systems: str
    epochs: int
    epochs_solved: int
    n_matched: int
    h_rmse_m: float
    h_p50_m: float
    h_p95_m: float
    h_max_m: float
    bias_e_m: float
    bias_n_m: float


@dataclass
class DatasetResult:
    """Figures of one dataset; ``throughput_epochs_per_s[systems][what]``."""

    name: str
    epochs: int
    throughput_epochs_per_s: dict[str, dict[str, float]] = field(default_factory=dict)
    accuracy: list[AccuracyRow] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def speed(self, systems: Sequence[str], what: str, epochs_per_s: float) -> None:
        self.throughput_epochs_per_s.setdefault("+".join(systems), {})[what] = epochs_per_s


def accuracy_row(solver: str, systems: Sequence[str], t_gps_s: np.ndarray, p_ecef_m: np.ndarray,
                 truth: TruthSamples) -> AccuracyRow:
    err = horizontal_errors_m(t_gps_s, p_ecef_m, truth)
    stats = error_stats_m(err)
    # Mean east/north error at the reference's mean position: a constant offset shared by
    # every solver points at the reference's frame rather than at the solvers.
    ok = np.isfinite(err)
    lat0, lon0, _ = pymap3d.ecef2geodetic(*truth.p_ecef_m.mean(axis=0))
    ref = np.column_stack([np.interp(t_gps_s[ok], truth.t_gps_s, truth.p_ecef_m[:, k]) for k in range(3)])
    d = p_ecef_m[ok] - ref
    e, n, _ = pymap3d.uvw2enu(d[:, 0], d[:, 1], d[:, 2], lat0, lon0)
    solved = int(np.all(np.isfinite(p_ecef_m), axis=1).sum())
    return AccuracyRow(solver, "+".join(systems), int(t_gps_s.shape[0]), solved, stats.n_matched,
                       stats.h_rmse_m, stats.h_p50_m, stats.h_p95_m, stats.h_max_m,
                       float(np.mean(e)) if e.size else float("nan"), float(np.mean(n)) if n.size else float("nan"))


def run_convert(argv: list[str]) -> None:
    """fgo-convert through its CLI function; its progress output is swallowed."""
    buf = io.StringIO()
    with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(buf):
        code = convert_main(argv)
    if code != 0:
        raise RuntimeError(f"fgo-convert {' '.join(argv)} failed ({code}): {buf.getvalue().strip()}")


def fgo_spp(log_path: Path, log: GnssLog, systems: Sequence[str], repeat: int,
            result: DatasetResult) -> tuple[np.ndarray, np.ndarray]:
    """Time fgo-spp (solve only, read + solve); return its times and positions."""
    config = SppConfig(elevation_mask_deg=10.0, systems=tuple(systems))

    def solve(lg: GnssLog):
        return solve_spp(lg.obs, EphemerisTable.from_records(lg.ephemerides), lg.iono, config)

    solve_s, sol = best_time_s(lambda: solve(log), repeat)
    e2e_s, _ = best_time_s(lambda: solve(read_log(log_path, topics=_SPP_TOPICS)), repeat)
    n = log.obs.n_epochs
    result.speed(systems, "fgo-spp solve", n / solve_s)
    result.speed(systems, "fgo-spp read+solve", n / e2e_s)
    return sol.t_gps_s, sol.p_ecef_m


def rtklib_speed(inp, systems: Sequence[str], repeat: int, result: DatasetResult, read_s: float | None = None) -> None:
    """Time the pntpos loop under the REJECT rule: the same C work as REPORT without the
    Python-side GDOP check that emulating EX adds (~60 µs per chi-square failure)."""
    config = RtklibConfig(systems=tuple(systems), chi_square=ChiSquare.REJECT)
    solve_s, _ = best_time_s(lambda: solve_single_point(inp, config), repeat)
    n = inp.epoch_t_gps_s.shape[0]
    result.speed(systems, "RTKLIB pntpos", n / solve_s)
    if read_s is not None:
        result.speed(systems, "RTKLIB read+pntpos", n / (read_s + solve_s))


def bench_berlin(data: Path, work: Path, repeat: int) -> DatasetResult:
    d = data / "berlin_potsdamer_platz"
    obs, navs = d / "Berlin_Potsdamer_Platz.obs", [d / "brdc1580.16n", d / "brdc1580.16g"]
    log_path = work / "berlin.mcap"
    argv = ["rinex", str(obs), *map(str, navs), "--truth", str(d / "ground_truth_librsf.txt"),
            "--truth-time-offset", "126641.7", "-o", str(log_path), "--force"]
    convert_s, _ = best_time_s(lambda: run_convert(argv), repeat)
    log = read_log(log_path, topics=_SPP_TOPICS)
    res = DatasetResult("berlin", log.obs.n_epochs)
    systems = ("G", "R")
    res.speed(systems, "fgo-convert", log.obs.n_epochs / convert_s)
    t, p = fgo_spp(log_path, log, systems, repeat, res)
    res.accuracy.append(accuracy_row("fgo-spp", systems, t, p, log.truth))

    read_s, inp = best_time_s(lambda: read_rinex(obs, navs), repeat)
    rtklib_speed(inp, systems, repeat, res, read_s)
    n_rtk = inp.epoch_t_gps_s.shape[0]
    pos_s, _ = best_time_s(lambda: run_postpos(obs, navs, work / "berlin.pos", RtklibConfig(systems=systems)), repeat)
    res.speed(systems, "RTKLIB postpos", n_rtk / pos_s)
    strict = solve_single_point(inp, RtklibConfig(systems=systems, chi_square=ChiSquare.REJECT))
    res.accuracy.append(accuracy_row("RTKLIB 2.4.3 (chi2 rejects)", systems, strict.t_gps_s, strict.p_ecef_m,
                                     log.truth))
    sol = solve_single_point(inp, RtklibConfig(systems=systems, chi_square=ChiSquare.REPORT))
    res.accuracy.append(accuracy_row("RTKLIB chi2 reported (as EX)", systems, sol.t_gps_s, sol.p_ecef_m, log.truth))
    res.notes.append(f"RTKLIB's chi-square test failed on {int(sol.chi_square_failed.sum())} of {n_rtk} epochs")
    return res


def bench_walk(data: Path, work: Path, repeat: int) -> DatasetResult:
    d = data / "walk_0827"
    ubx, ref = d / "gnss_1730.ubx", d / "gnss_1730_sf.pos"
    log_path = work / "walk.mcap"
    argv = ["ubx", str(ubx), "--truth", str(ref), "-o", str(log_path), "--force"]
    convert_s, _ = best_time_s(lambda: run_convert(argv), repeat)
    log = read_log(log_path, topics=_SPP_TOPICS)
    res = DatasetResult("walk", log.obs.n_epochs)

    # RTKLIB's own UBX decoder, then RTKLIB on its RINEX.
    conv_s, (rtk_obs, rtk_nav) = best_time_s(lambda: convert_ubx_to_rinex(ubx, work / "rtklib"), repeat)
    inp_rtk = read_rinex(rtk_obs, [rtk_nav])
    # Our decoded log as RINEX, so RTKLIB solves the same observations and orbits as we do.
    ours_obs, ours_nav = log_to_rinex(log, work / "ours", "walk")
    inp_ours = read_rinex(ours_obs, [ours_nav])

    for systems, inp, source in ((("G", "R"), inp_rtk, "RTKLIB's UBX decoder"),
                                 (("G", "E"), inp_ours, "our log as RINEX")):
        res.speed(systems, "fgo-convert", log.obs.n_epochs / convert_s)
        t, p = fgo_spp(log_path, log, systems, repeat, res)
        res.accuracy.append(accuracy_row("fgo-spp", systems, t, p, log.truth))
        rtklib_speed(inp, systems, repeat, res)
        sol = solve_single_point(inp, RtklibConfig(systems=systems, chi_square=ChiSquare.REPORT))
        res.accuracy.append(accuracy_row(f"RTKLIB chi2 reported, {source}", systems, sol.t_gps_s, sol.p_ecef_m,
                                         log.truth))
    gr = ("G", "R")
    res.speed(gr, "RTKLIB convrnx", log.obs.n_epochs / conv_s)
    pos_s, _ = best_time_s(lambda: run_postpos(rtk_obs, [rtk_nav], work / "walk.pos", RtklibConfig(systems=gr)),
                           repeat)
    res.speed(gr, "RTKLIB postpos", inp_rtk.epoch_t_gps_s.shape[0] / pos_s)
    n_gps_eph = len({e.sat_id for e in log.ephemerides if e.sat_id.startswith("G")})
    res.notes.append(f"no GLONASS tracked, so G+R is GPS only: {n_gps_eph} GPS satellites have ephemerides "
                     "in the stream; RTKLIB's decoder gives no Galileo ephemerides, hence G+E from our log")
    return res


def _fmt(v: float, digits: int = 1) -> str:
    return "—" if v is None or not np.isfinite(v) else f"{v:,.{digits}f}"


def print_tables(results: list[DatasetResult], header: str) -> None:
    from rich import box
    from rich.console import Console
    from rich.table import Table

    console = Console(width=200)
    console.print(header)
    keys = ["fgo-convert", "fgo-spp solve", "fgo-spp read+solve", "RTKLIB convrnx", "RTKLIB pntpos",
            "RTKLIB read+pntpos", "RTKLIB postpos"]
    t = Table(title="Throughput (epochs/s, best of repeats)", box=box.MARKDOWN)
    for col in ("dataset", "systems", "epochs", *keys):
        t.add_column(col, justify="left" if col in ("dataset", "systems") else "right")
    for r in results:
        for systems, figures in r.throughput_epochs_per_s.items():
            t.add_row(r.name, systems, str(r.epochs), *[_fmt(figures.get(k, np.nan), 0) for k in keys])
    console.print(t)
    a = Table(title="Horizontal error vs reference (m), matched in GPS time", box=box.MARKDOWN)
    for col in ("dataset", "solver", "systems", "solved/epochs", "matched", "h_rmse", "h_p50", "h_p95", "h_max",
                "mean E,N"):
        a.add_column(col, justify="left" if col in ("dataset", "solver", "systems") else "right")
    for r in results:
        for row in r.accuracy:
            a.add_row(r.name, row.solver, row.systems, f"{row.epochs_solved}/{row.epochs}", str(row.n_matched),
                      _fmt(row.h_rmse_m), _fmt(row.h_p50_m), _fmt(row.h_p95_m), _fmt(row.h_max_m),
                      f"{_fmt(row.bias_e_m)},{_fmt(row.bias_n_m)}")
    console.print(a)
    for r in results:
        for note in r.notes:
            console.print(f"{r.name}: {note}")


def _finite_or_none(x):
    """NaN/inf -> None so the JSON file is strict JSON."""
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite_or_none(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench_spp", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    p.add_argument("--repeat", type=int, default=3, help="timing repeats, best taken (default %(default)s)")
    p.add_argument("--data", type=Path, default=None, help="shared data folder (default $FGO_SHARED_DATA or ../shared/data)")
    p.add_argument("--workdir", type=Path, default=None, help="keep intermediate logs/RINEX here (default: a temp dir)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    data = args.data or shared_data_dir()
    if not (data / "berlin_potsdamer_platz").is_dir() or not (data / "walk_0827").is_dir():
        print(f"bench_spp: error: shared data not found at {data} (set FGO_SHARED_DATA or --data)", file=sys.stderr)
        return 1
    if args.repeat < 1:
        print("bench_spp: error: --repeat must be at least 1", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        if args.workdir is None:
            work = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench_spp_")))
        else:
            work = args.workdir
            work.mkdir(parents=True, exist_ok=True)
        results = [bench_berlin(data, work, args.repeat), bench_walk(data, work, args.repeat)]
    header = (f"bench_spp: RTKLIB {rtklib_version()} (pyrtklib), Python {platform.python_version()}, "
              f"{os.cpu_count()} CPUs, {platform.machine()}; best of {args.repeat}; "
              f"total {time.perf_counter() - t0:.0f} s")
    print_tables(results, header)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {"rtklib_version": rtklib_version(), "python": platform.python_version(),
                   "cpus": os.cpu_count(), "repeat": args.repeat,
                   "datasets": {r.name: {"epochs": r.epochs, "throughput_epochs_per_s": r.throughput_epochs_per_s,
                                         "accuracy": [asdict(x) for x in r.accuracy], "notes": r.notes}
                                for r in results}}
        args.json.write_text(json.dumps(_finite_or_none(payload), indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
