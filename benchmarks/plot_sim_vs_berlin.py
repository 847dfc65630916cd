"""Simulated ``urban``/``deep_urban`` observations side by side with the real Berlin drive.

    python benchmarks/plot_sim_vs_berlin.py [--out docs/figures] [--seeds 4]

Real: smartLoc Berlin Potsdamer Platz (u-blox, GPS + GLONASS, 5 Hz, 284 s), read with the
toolkit's RINEX readers. Simulated: the same broadcast sky (brdc1580.16n/.16g), place, start
time, rate and constellations, ``--seeds`` drives of 284 s each per preset. Both go through
the same single-point solver (:func:`gnss_io.spp.solve_spp`, 5° mask) and the same
"error at the reference position" computation (per-epoch, per-system median clock removed).

Writes ``sim_vs_berlin.png`` (distributions) and ``sim_vs_berlin_skyplot.png`` (sky plots
of the first 60 s with NLOS labels: smartLoc's and the simulator's) and prints the numbers
quoted in docs/simulator.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gnss_io.convert import SideInputs, from_rinex, from_smartloc  # noqa: E402
from gnss_io.corrections import geometric_range_m  # noqa: E402
from gnss_io.orbits import EphemerisTable  # noqa: E402
from gnss_io.frames import EnuFrame  # noqa: E402
from gnss_io.sim.scenario import SimConfig, simulate  # noqa: E402
from gnss_io.spp import SppConfig, solve_spp  # noqa: E402
from gnss_io.types import gps_seconds  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "berlin_potsdamer_platz"
T0_TOW = 126641.7
ORIGIN = (52.5046, 13.3737, 74.0)
SPP = SppConfig(elevation_mask_deg=5.0, systems=("G", "R"))


def _products(log, antenna_ecef_at_epoch):
    """Per used observation: C/N0, elevation, SPP residual, error at the reference position."""
    table = EphemerisTable.from_records(list(log.ephemerides))
    sol = solve_spp(log.obs, table, log.iono, SPP)
    cand = sol.sat_valid & np.isfinite(sol.el_rad) & (sol.el_rad > np.radians(5.0))
    ep = log.obs.epoch_index
    err = np.full(log.obs.n_obs, np.nan)
    if antenna_ecef_at_epoch is not None:
        p_rx = antenna_ecef_at_epoch[ep]
        ok = cand & np.all(np.isfinite(p_rx), axis=1)
        rho = sol.pr_corrected_m - geometric_range_m(rx_ecef_m=p_rx, sat_ecef_m=sol.sat_p_ecef_m)
        # per epoch and system remove the median (the receiver clock), robust to NLOS
        key = ep * 4 + np.searchsorted(np.array(["C", "E", "G", "R"]), log.obs.system)
        for k in np.unique(key[ok]):
            m = ok & (key == k)
            err[m] = rho[m] - np.median(rho[m])
    n_per_epoch = np.bincount(ep[cand], minlength=log.obs.n_epochs)
    return {"cn0": log.obs.cn0_dbhz[cand], "el": np.degrees(sol.el_rad[cand]), "az": np.degrees(sol.az_rad[cand]),
            "res": sol.residual_m[cand & sol.used], "err": err[cand], "nsat": n_per_epoch,
            "t": log.obs.t_gps_s[cand], "sat": log.obs.sat_id[cand], "cand": cand}


def berlin():
    log = from_rinex(DATA / "Berlin_Potsdamer_Platz.obs", [DATA / "brdc1580.16n", DATA / "brdc1580.16g"],
                     SideInputs(truth=DATA / "ground_truth_librsf.txt", truth_time_offset_s=T0_TOW))
    keep = np.isin(log.obs.system, ("G", "R")) & (log.obs.signal == "1C")
    from dataclasses import replace

    log = replace(log, obs=log.obs.select(keep))
    tr = log.truth
    t = log.obs.epoch_t_gps_s
    p = np.column_stack([np.interp(t, tr.t_gps_s, tr.p_ecef_m[:, i], left=np.nan, right=np.nan) for i in range(3)])
    return log, _products(log, p)


def simulated(preset: str, seeds: int):
    out = []
    for seed in range(seeds):
        cfg = SimConfig(preset=preset, duration_s=284.0, seed=seed, rate_hz=5.0, systems=("G", "R"),
                        nav_paths=(DATA / "brdc1580.16n", DATA / "brdc1580.16g"), origin_lla=ORIGIN,
                        start_gps_s=float(gps_seconds(1900, T0_TOW)))
        res = simulate(cfg)
        log = res.log
        frame = EnuFrame.from_lla(tuple(json.loads(log.info.extra["origin_lla"])))
        lever = np.array(log.info.mounting.lever_body_m)
        R = res.trajectory.R_nav_body(np.arange(0, len(res.trajectory), 20))
        ant = log.truth.p_ecef_m + frame.vec_to_ecef(R @ lever)
        prod = _products(log, ant)
        prod["nlos"] = log.labels.nlos[prod["cand"]]
        out.append(prod)
    return {k: np.concatenate([o[k] for o in out]) for k in out[0]}, out[0]


def _summary(name: str, d: dict) -> None:
    def q(x, p):
        x = x[np.isfinite(x)]
        return np.percentile(x, p) if len(x) else np.nan
    print(f"{name:>20}: C/N0 median {q(d['cn0'], 50):.1f} dB-Hz (5–95 %: {q(d['cn0'], 5):.1f}–{q(d['cn0'], 95):.1f}), "
          f"elevation median {q(d['el'], 50):.1f}°, satellites/epoch {np.mean(d['nsat']):.1f}, "
          f"|SPP residual| median {q(np.abs(d['res']), 50):.1f} m (95 %: {q(np.abs(d['res']), 95):.1f} m), "
          f"|error at reference| median {q(np.abs(d['err']), 50):.1f} m (95 %: {q(np.abs(d['err']), 95):.1f} m)")


def _cdf(ax, x, label, **kw):
    x = np.sort(np.abs(x[np.isfinite(x)]))
    ax.plot(x, np.linspace(0, 1, len(x)), label=label, **kw)


def plot_distributions(real, sims, out: Path) -> None:
    styles = {"Berlin (real, u-blox)": dict(color="k", lw=2.0)}
    colors = {"urban": "tab:blue", "deep_urban": "tab:red"}
    data = {"Berlin (real, u-blox)": real} | {f"sim {k}": v for k, v in sims.items()}
    for k in sims:
        styles[f"sim {k}"] = dict(color=colors.get(k, None), lw=1.5)
    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    bins_cn0 = np.arange(10, 56, 1.0)
    bins_el = np.arange(0, 91, 5.0)
    for name, d in data.items():
        st = styles[name]
        axes[0, 0].hist(d["cn0"], bins=bins_cn0, density=True, histtype="step", label=name, **st)
        axes[0, 1].hist(d["el"], bins=bins_el, density=True, histtype="step", label=name, **st)
        idx = np.digitize(d["el"], bins_el)
        centers, med = [], []
        for i in range(1, len(bins_el)):
            m = idx == i
            if m.sum() > 20:
                centers.append(0.5 * (bins_el[i - 1] + bins_el[i]))
                med.append(np.median(d["cn0"][m]))
        axes[0, 2].plot(centers, med, marker="o", ms=3, label=name, **st)
        axes[1, 0].hist(d["nsat"], bins=np.arange(0, 25) - 0.5, density=True, histtype="step", label=name, **st)
        _cdf(axes[1, 1], d["res"], name, **st)
        _cdf(axes[1, 2], d["err"], name, **st)
    axes[0, 0].set(xlabel="C/N0 [dB-Hz]", ylabel="density", title="C/N0 of tracked signals")
    axes[0, 1].set(xlabel="elevation [°]", ylabel="density", title="elevation of tracked signals")
    axes[0, 2].set(xlabel="elevation [°]", ylabel="median C/N0 [dB-Hz]", title="C/N0 against elevation")
    axes[1, 0].set(xlabel="GPS+GLONASS satellites per epoch (≥ 5°)", ylabel="density", title="tracked satellites")
    axes[1, 1].set(xscale="log", xlim=(0.05, 300), xlabel="|SPP residual| [m]", ylabel="CDF",
                   title="least-squares residuals (gnss_io.spp)")
    axes[1, 2].set(xscale="log", xlim=(0.05, 300), xlabel="|pseudorange error at reference| [m]", ylabel="CDF",
                   title="error at the true position (median clock removed)")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper left", fontsize=8)
    fig.suptitle("fgo-sim vs the smartLoc Berlin Potsdamer Platz drive — same sky (brdc1580), place, time, 5 Hz, GPS+GLONASS")
    fig.tight_layout()
    fig.savefig(out / "sim_vs_berlin.png", dpi=110)
    plt.close(fig)


def plot_skyplots(sim: dict, out: Path) -> None:
    log = from_smartloc(DATA / "nlos_labels_rxm_rawx_first60s.csv", [DATA / "brdc1580.16n", DATA / "brdc1580.16g"])
    prod = _products(log, None)
    lab = log.labels
    # labels are per (time, satellite): match to the observations
    key_obs = np.char.add(np.round(prod["t"], 1).astype(str), prod["sat"])
    key_lab = np.char.add(np.round(lab.t_gps_s, 1).astype(str), lab.sat_id)
    lut = dict(zip(key_lab.tolist(), lab.nlos.tolist()))
    real_nlos = np.array([lut.get(k, -1) for k in key_obs.tolist()])
    t_end = sim["t"].min() + 60.0
    first = sim["t"] < t_end
    fig, axes = plt.subplots(1, 2, subplot_kw={"projection": "polar"}, figsize=(13, 6.2))
    sc = None
    for ax, az, el, sat, nl, title in (
            (axes[0], prod["az"], prod["el"], prod["sat"], real_nlos, "Berlin, smartLoc labels (first 60 s)"),
            (axes[1], sim["az"][first], sim["el"][first], sim["sat"][first], sim["nlos"][first],
             "fgo-sim deep_urban on the same sky, seed 0 (first 60 s)")):
        # one marker per satellite at its mean position, coloured by the share of NLOS labels
        for s_id in np.unique(sat):
            m = (sat == s_id) & (nl >= 0)
            if not m.any():
                continue
            sc = ax.scatter(np.radians(az[m].mean()), 90 - el[m].mean(), s=60 + 2 * m.sum() ** 0.5,
                            c=[nl[m].mean()], cmap="RdYlGn_r", vmin=0, vmax=1, edgecolors="k")
            ax.annotate(s_id, (np.radians(az[m].mean()), 90 - el[m].mean()), fontsize=7,
                        xytext=(5, 5), textcoords="offset points")
        ax.set_theta_zero_location("N")
        ax.set_theta_direction(-1)
        ax.set_rlim(0, 90)
        ax.set_yticks([0, 30, 60, 90], ["90°", "60°", "30°", "0°"])
        share = 100 * np.mean(nl[nl >= 0] == 1)
        ax.set_title(f"{title}\nNLOS share {share:.0f} %")
    fig.colorbar(sc, ax=axes, shrink=0.7, label="share of epochs labelled NLOS")
    fig.savefig(out / "sim_vs_berlin_skyplot.png", dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=REPO / "docs" / "figures")
    p.add_argument("--seeds", type=int, default=4)
    args = p.parse_args(argv)
    if not DATA.is_dir():
        print(f"shared data not found at {DATA}", file=sys.stderr)
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    _, real = berlin()
    runs = {name: simulated(name, args.seeds) for name in ("urban", "deep_urban")}
    sims = {name: merged for name, (merged, _) in runs.items()}
    _summary("Berlin (real)", real)
    for name, d in sims.items():
        _summary(f"sim {name}", d)
        print(f"{'':>20}  NLOS-labelled: {100 * np.mean(d['nlos'] == 1):.1f} %")
    plot_distributions(real, sims, args.out)
    plot_skyplots(runs["deep_urban"][1], args.out)  # seed 0, its first 60 s
    print(f"wrote {args.out / 'sim_vs_berlin.png'} and {args.out / 'sim_vs_berlin_skyplot.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
