"""Benchmarks of the smoother (issue 4, "What this must show").

``speed`` (default): 600 s of simulated 10 Hz GNSS (GPS + Galileo, ~20 satellites) with a
100 Hz IMU, open sky; times ``fgo-spp`` and ``fgo-run --gate passthrough`` on the same file in
one run and prints both real-time factors (log duration / wall time). Target: ≥ 100 for fgo-run.

``accuracy``: h_rmse of the acceptance scenarios: simulated open_sky with IMU (passthrough;
target ≤ 1.5 m), simulated deep_urban (passthrough / raim / oracle and --robust cauchy over
seeds), the Berlin drive (passthrough / raim / --robust cauchy next to fgo-spp) and the walk.

    python benchmarks/bench_fgo.py speed [--duration 600]
    python benchmarks/bench_fgo.py accuracy [--seeds 1,2,3] [--duration 300]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from evaluation.run_cli import main as fgo_run  # noqa: E402
from gnss_io.cli import spp_main  # noqa: E402
from gnss_io.log import write_log  # noqa: E402
from gnss_io.sim.scenario import SimConfig, simulate  # noqa: E402

SHARED = Path(os.environ.get("FGO_SHARED_DATA", REPO.parent / "shared" / "data"))


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _fgo(log: Path, out: Path, *args: str) -> dict:
    code = fgo_run([str(log), "--out", str(out), "--no-viewer", "--no-progress", "--force", *args])
    if code != 0:
        raise SystemExit(f"fgo-run failed on {log} {args}")
    return _summary(out)


def _spp(log: Path, out: Path) -> dict:
    if spp_main([str(log), "--out", str(out), "--force"]) != 0:
        raise SystemExit(f"fgo-spp failed on {log}")
    return _summary(out)


def speed(duration_s: float, work: Path) -> None:
    t0 = time.perf_counter()
    res = simulate(SimConfig(preset="open_sky", duration_s=duration_s, seed=1, systems=("G", "E")))
    log = work / "speed.mcap"
    write_log(log, res.log, force=True)
    n_sat = res.log.obs.n_obs / res.log.obs.n_epochs
    print(f"simulated {duration_s:g} s open_sky GE at 10 Hz + 100 Hz IMU: {res.log.obs.n_epochs} epochs, "
          f"{n_sat:.1f} observations/epoch ({time.perf_counter() - t0:.1f} s)")
    spp = _spp(log, work / "spp")
    spp_rtf = duration_s / spp["solve_s"]
    fgo = _fgo(log, work / "fgo", "--gate", "passthrough")
    print(f"{'command':<28} {'wall_s':>8} {'epochs/s':>9} {'realtime':>9} {'h_rmse_m':>9}")
    print(f"{'fgo-spp':<28} {spp['solve_s']:8.2f} {spp['epochs_per_s']:9.0f} {spp_rtf:9.0f} {spp.get('h_rmse_m', float('nan')):9.2f}")
    print(f"{'fgo-run --gate passthrough':<28} {fgo['wall_s']:8.2f} {fgo['epochs_per_s']:9.0f} "
          f"{fgo['realtime_factor']:9.0f} {fgo['h_rmse_m']:9.2f}")
    cpu = fgo["timings_s"].get("cpu_s", float("nan"))
    print(f"fgo-run timings: {fgo['timings_s']}; CPU-time real-time factor {duration_s / cpu:.0f}")
    print(f"target realtime_factor >= 100: {'met' if fgo['realtime_factor'] >= 100 else 'NOT met'}")
    try:
        print(f"load average during the run: {os.getloadavg()}")
    except OSError:
        pass


def accuracy(seeds: list[int], duration_s: float, work: Path) -> None:
    rows: list[tuple[str, str, float, float, bool | None]] = []

    def add(name: str, s: dict, config: str) -> None:
        rows.append((name, config, s.get("h_rmse_m", float("nan")), s.get("h_p95_m", float("nan")), s.get("diverged")))
        print(f"  {name:<34} {config:<40} h_rmse {rows[-1][2]:7.2f}  h_p95 {rows[-1][3]:7.2f}  diverged {rows[-1][4]}",
              flush=True)

    print("simulated open_sky with IMU (target h_rmse <= 1.5 m):")
    for seed in seeds:
        log = work / f"open_{seed}.mcap"
        write_log(log, simulate(SimConfig(preset="open_sky", duration_s=duration_s, seed=seed)).log, force=True)
        add(f"open_sky seed {seed}", _fgo(log, work / "o", "--gate", "passthrough"), "passthrough")
    print("simulated deep_urban with IMU (oracle << passthrough, raim between):")
    for seed in seeds:
        log = work / f"deep_{seed}.mcap"
        write_log(log, simulate(SimConfig(preset="deep_urban", duration_s=duration_s, seed=seed)).log, force=True)
        add(f"deep_urban seed {seed}", _spp(log, work / "s"), "fgo-spp")
        for gate in ("passthrough", "raim", "oracle"):
            add(f"deep_urban seed {seed}", _fgo(log, work / "d", "--gate", gate), gate)
        add(f"deep_urban seed {seed}", _fgo(log, work / "d", "--gate", "passthrough", "--robust", "cauchy"),
            "passthrough --robust cauchy")
        add(f"deep_urban seed {seed}", _fgo(log, work / "d", "--gate", "oracle", "--weighting", "predicted"),
            "oracle --weighting predicted")
    berlin = SHARED / "berlin_potsdamer_platz"
    if berlin.is_dir():
        from gnss_io.convert import SideInputs, from_rinex

        print("Berlin Potsdamer Platz (GNSS + odometry):")
        log = work / "berlin.mcap"
        write_log(log, from_rinex(berlin / "Berlin_Potsdamer_Platz.obs", [berlin / "brdc1580.16n", berlin / "brdc1580.16g"],
                                  SideInputs(truth=berlin / "ground_truth_librsf.txt", truth_time_offset_s=126641.7,
                                             odometry=berlin / "librsf_input_preprocessed.txt")), force=True)
        add("berlin", _spp(log, work / "s"), "fgo-spp")
        for args in (("--gate", "passthrough"), ("--gate", "raim"), ("--gate", "passthrough", "--robust", "cauchy"),
                     ("--gate", "raim", "--robust", "cauchy"),
                     ("--gate", "passthrough", "--robust", "cauchy", "--pr-sigma", "1.0"),
                     ("--gate", "raim", "--robust", "cauchy", "--pr-sigma", "1.0"),
                     # the shipped learned gates (trained on simulated drives only), alone and with Cauchy
                     *(a for g in ("attn_lstm", "lstm", "svm", "xgboost")
                       for a in (("--gate", g), ("--gate", g, "--robust", "cauchy")))):
            add("berlin", _fgo(log, work / "b", *args), " ".join(args[1:]))
    walk = SHARED / "walk_0827"
    if walk.is_dir():
        from gnss_io.convert import SideInputs, from_ubx

        print("walk (u-blox + IMU, RTK reference; the reference is offset ~8 m from all solutions):")
        log = work / "walk.mcap"
        write_log(log, from_ubx(walk / "gnss_1730.ubx", (), SideInputs(truth=walk / "gnss_1730_sf.pos",
                                                                       imu=walk / "imu_1730_sf.csv",
                                                                       imu_rpy_deg=(180.0, 0.0, -90.0))), force=True)
        add("walk", _spp(log, work / "s"), "fgo-spp")
        s = _fgo(log, work / "w", "--gate", "passthrough")
        add("walk", s, "passthrough")
        print(f"  walk h_p50_m {s['h_p50_m']:.2f} (epochs with the smoother: {s['epochs_fgo']}/{s['epochs']})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", nargs="?", choices=("speed", "accuracy"), default="speed")
    ap.add_argument("--duration", type=float, default=None, help="seconds (speed: 600, accuracy: 300)")
    ap.add_argument("--seeds", default="1,2,3")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_fgo_") as tmp:
        work = Path(tmp)
        if a.what == "speed":
            speed(a.duration or 600.0, work)
        else:
            accuracy([int(s) for s in a.seeds.split(",")], a.duration or 300.0, work)


if __name__ == "__main__":
    main()
