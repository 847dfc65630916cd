"""How well ``fgo-label`` (epochs.labelling) agrees with labels made independently.

Prints, with the labeller's default settings (fixed on the simulator's tuning seeds, never on
Berlin):

- the simulator (ray-traced labels, true ``pr_error_m``): tuning seeds (deep_urban 1 and 2,
  urban 3; 60 s each) and an unseen deep_urban seed (701, 120 s): balanced accuracy and Cohen's
  κ on the observations both label, coverage (share of the reference's LOS/NLOS rows that the
  labeller labels too), the error of the estimated pseudorange error against the true one
  (median / p95 absolute; also with each epoch's common offset removed, which no method can
  separate from the receiver clock: the simulator's atmosphere errors have a common part), and
  the fitted clock against the simulator's receiver clock;
- smartLoc Berlin, first 60 s (labels from a second receiver that did not track the satellite):
  balanced accuracy, κ, coverage; satellites from the day's precise orbits and clocks
  (``gbm19001.sp3``, as ``fgo-label --sp3``), and for comparison the broadcast records of the
  first evaluation (0.786) and, for information, ``--nlos-sigma-factor 3``;
- hk_tst_static_2020 (surveyed point) and the walk (RTK reference): NLOS rate and clock fit.

Run: ``FGO_SHARED_DATA=../shared/data .venv/bin/python benchmarks/bench_labeller.py``
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from sklearn.metrics import balanced_accuracy_score, cohen_kappa_score

from epochs.labelling import LabelConfig, ResidualLabels, label_log
from gnss_io.types import SPEED_OF_LIGHT_MPS, GnssLog, NlosLabels

TUNING_SEEDS = (("deep_urban", 1, 60.0), ("deep_urban", 2, 60.0), ("urban", 3, 60.0))
UNSEEN = ("deep_urban", 701, 120.0)  # no training or test set of the gates uses 701
HK_POINT = (22.299915404, 114.177707462, 4.89)  # surveyed antenna (hk_tst_static_2020/README.md)


@dataclass(frozen=True)
class Agreement:
    balanced_accuracy: float
    kappa: float
    coverage: float
    n_both: int
    confusion: list


def _row_keys(t_gps_s: np.ndarray, sat_id: np.ndarray) -> np.ndarray:
    return np.char.add(np.char.add(np.round(t_gps_s * 1000.0).astype(np.int64).astype(str), ":"), sat_id.astype(str))


def agreement(reference: NlosLabels, labels: NlosLabels) -> tuple[Agreement, np.ndarray, np.ndarray]:
    """Agreement on the (time to 1 ms, satellite) rows both sets hold; also the matched row
    indices (into ``reference``, into ``labels``)."""
    k_ref, k_lab = _row_keys(reference.t_gps_s, reference.sat_id), _row_keys(labels.t_gps_s, labels.sat_id)
    order = np.argsort(k_ref)
    pos = np.clip(np.searchsorted(k_ref[order], k_lab), 0, k_ref.size - 1)
    hit = k_ref[order][pos] == k_lab
    i_ref, i_lab = order[pos[hit]], np.flatnonzero(hit)
    y, p = reference.nlos[i_ref], labels.nlos[i_lab]
    both = (y >= 0) & (p >= 0)
    cm = [[int(np.sum((y[both] == a) & (p[both] == b))) for b in (0, 1)] for a in (0, 1)]
    return (Agreement(float(balanced_accuracy_score(y[both], p[both])), float(cohen_kappa_score(y[both], p[both])),
                      float(both.sum() / max(np.sum(reference.nlos >= 0), 1)), int(both.sum()), cm), i_ref, i_lab)


def _fmt_agreement(a: Agreement) -> str:
    return (f"balanced accuracy {a.balanced_accuracy:.3f}, kappa {a.kappa:.3f}, coverage {a.coverage:.3f} "
            f"({a.n_both} rows; confusion [[LOS->LOS, LOS->NLOS], [NLOS->LOS, NLOS->NLOS]] {a.confusion})")


def _fmt_clock(r: ResidualLabels, labels: NlosLabels) -> str:
    c = r.clock
    nlos = np.sum(labels.nlos == 1) / max(len(labels), 1)
    unknown = np.sum(labels.nlos == -1) / max(len(labels), 1)
    bias = ", ".join(f"{g} {b:+.2f}" for g, b in zip(c.groups.tolist(), c.isb_m.tolist()) if np.isfinite(b))
    return (f"NLOS {100 * nlos:.1f} %, unknown {100 * unknown:.1f} % of {len(labels)}; clock at "
            f"{c.epochs_with_clock}/{c.clock_m.size} epochs, scatter {c.scatter_m:.2f} m, {c.n_jumps} jumps, "
            f"biases [m] {bias}; errors below -{LabelConfig().los_below_m:g} m: {100 * r.negative_share:.1f} %")


def simulated(preset: str, seed: int, duration_s: float, config: LabelConfig) -> str:
    from gnss_io.sim.scenario import SimConfig, simulate

    sim = simulate(SimConfig(preset=preset, seed=seed, duration_s=duration_s))
    log: GnssLog = sim.log
    t0 = time.perf_counter()
    result, labels = label_log(log, config=config)
    dt = time.perf_counter() - t0
    agree, i_ref, i_lab = agreement(log.labels, labels)
    e_true, e_est = log.labels.pr_error_m[i_ref], labels.pr_error_m[i_lab]
    ok = np.isfinite(e_true) & np.isfinite(e_est)
    d = e_est[ok] - e_true[ok]
    # each epoch's common offset (the clock cannot be told from a common atmosphere error)
    ep = np.searchsorted(log.obs.epoch_t_gps_s, labels.t_gps_s[i_lab][ok] - 1e-6)
    med = np.array([np.median(d[ep == k]) if np.any(ep == k) else np.nan for k in range(log.obs.n_epochs)])
    d_rel = d - med[ep]
    clk_true = SPEED_OF_LIGHT_MPS * sim.details.clock_bias_s
    c_err = np.abs(result.clock.clock_m - clk_true)
    c_err = c_err[np.isfinite(c_err)]
    return (f"sim {preset} seed {seed} ({duration_s:g} s): {_fmt_agreement(agree)}\n"
            f"    |estimated - true pr error| median {np.median(np.abs(d)):.2f} m, p95 {np.percentile(np.abs(d), 95):.2f} m "
            f"({d.size} obs); per-epoch common offset removed: median {np.median(np.abs(d_rel)):.2f} m, "
            f"p95 {np.percentile(np.abs(d_rel), 95):.2f} m\n"
            f"    clock vs the simulator's: median {np.median(c_err):.2f} m, p95 {np.percentile(c_err, 95):.2f} m; "
            f"{_fmt_clock(result, labels)}; labelling {dt:.2f} s")


def _reference_check(log: GnssLog, reference) -> str:
    """Median ENU offset of the single-point fixes from the reference: a few metres of scatter is
    the fixes' own error; a constant offset of many metres is the reference's."""
    import pymap3d

    from gnss_io.precise import orbit_source
    from gnss_io.reference import reference_antenna_ecef_m
    from gnss_io.spp import solve_spp

    sol = solve_spp(log.obs, orbit_source(log), log.iono)
    ref = reference_antenna_ecef_m(reference if reference is not None else log.truth, sol.t_gps_s)
    ok = sol.solved & np.all(np.isfinite(ref), axis=1)
    lat, lon, _h = pymap3d.ecef2geodetic(ref[ok, 0], ref[ok, 1], ref[ok, 2])
    d = sol.p_ecef_m[ok] - ref[ok]
    enu = np.column_stack(pymap3d.uvw2enu(d[:, 0], d[:, 1], d[:, 2], lat, lon))
    med = np.median(enu, axis=0)
    return (f"single-point fix - reference: median E {med[0]:+.1f} N {med[1]:+.1f} U {med[2]:+.1f} m "
            f"(std E {enu[:, 0].std():.1f} N {enu[:, 1].std():.1f} m, {int(ok.sum())} epochs)")


def real(name: str, log: GnssLog, config: LabelConfig, *, static_llh=None, sp3=()) -> str:
    """One real log: labels (with precise orbits and clocks ``sp3`` for the satellites, as
    ``fgo-label --sp3``), the reference check, agreement with the log's own labels."""
    from gnss_io.convert import SideInputs, attach_precise
    from gnss_io.readers.truth import static_truth

    ref = static_truth(*static_llh, log.obs.epoch_t_gps_s) if static_llh is not None else None
    if sp3:
        log = attach_precise(log, SideInputs(sp3=tuple(sp3)))
        name += f" [satellites: {', '.join(p.name for p in sp3)}]"
    t0 = time.perf_counter()
    result, labels = label_log(log, config=config, reference=ref, name=name)
    dt = time.perf_counter() - t0
    line = f"{name}: {_fmt_clock(result, labels)}; labelling {dt:.2f} s\n    {_reference_check(log, ref)}"
    if log.labels is not None:
        agree, _, _ = agreement(log.labels, labels)
        line += f"\n    vs its own labels ({log.labels.source.value}): {_fmt_agreement(agree)}"
    return line


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-only", action="store_true", help="only the simulated logs")
    args = ap.parse_args()
    config = LabelConfig()
    print(f"settings: {config}")
    for preset, seed, dur in TUNING_SEEDS:
        print("[tuning] " + simulated(preset, seed, dur, config))
    print("[unseen] " + simulated(*UNSEEN, config))
    if args.sim_only:
        return
    from gnss_io import convert
    from gnss_io.convert import SideInputs

    data = Path(os.environ.get("FGO_SHARED_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
    b = data / "berlin_potsdamer_platz"
    navs, sp3 = [b / "brdc1580.16n", b / "brdc1580.16g"], [b / "gbm19001.sp3"]
    smartloc = convert.from_smartloc(b / "nlos_labels_rxm_rawx_first60s.csv", navs)
    print(real("berlin smartLoc first 60 s", smartloc, config, sp3=sp3))
    print("  [first evaluation, broadcast satellites] " + real("berlin smartLoc first 60 s", smartloc, config))
    sigma = replace(config, nlos_sigma_factor=3.0)
    print(f"  [information only, --nlos-sigma-factor {sigma.nlos_sigma_factor:g}] "
          + real("berlin smartLoc first 60 s", smartloc, sigma, sp3=sp3))
    print(real("berlin whole drive (libRSF reference)", convert.from_rinex(
        b / "Berlin_Potsdamer_Platz.obs", navs, SideInputs(truth=b / "ground_truth_librsf.txt",
                                                           truth_time_offset_s=126641.7)), config, sp3=sp3))
    h = data / "hk_tst_static_2020"
    print(real("hk_tst_static_2020 (surveyed point)", convert.from_rinex(
        h / "2020_06_03_TST_03.obs", [h / f"hksc155{hr}.20{k}" for hr in "cd" for k in "nglb"]), config,
        static_llh=HK_POINT))
    w = data / "walk_0827"
    print(real("walk_0827 (RTK reference)", convert.from_ubx(
        w / "gnss_1730.ubx", (), SideInputs(truth=w / "gnss_1730_sf.pos", truth_height_offset_m=-21.387)), config))


if __name__ == "__main__":
    main()
