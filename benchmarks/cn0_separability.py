"""How well C/N0 alone separates LOS from NLOS: simulated presets (with and without the
near-receiver shadowing) next to the real smartLoc Berlin labels.

    python benchmarks/cn0_separability.py                 # urban + deep_urban, seeds 1-2, 600 s at 1 Hz
    python benchmarks/cn0_separability.py --seeds 1 2 3 --duration 300

For every set it takes exactly the observations the learned gates see (the gate candidates of
:func:`gate.features.features_from_log`: primary signal, 10° mask, solved epochs, label 0 or
1) and prints the NLOS share, the mean C/N0 of LOS and NLOS, and the ROC AUC of C/N0 as a
LOS score (1 = C/N0 separates perfectly, 0.5 = not at all). The simulator's shadowing model
(``gnss_io.sim.signal``) was tuned with this table so that the city presets are no easier
than the real drive by C/N0 alone; docs/simulator.md quotes it.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from sklearn.metrics import roc_auc_score

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gate.features import FeatureConfig, features_from_log  # noqa: E402
from gnss_io.convert import from_smartloc  # noqa: E402
from gnss_io.sim.presets import get_preset  # noqa: E402
from gnss_io.sim.scenario import SimConfig, simulate  # noqa: E402

CN0 = 2  # column of C/N0 in the feature sequences (gate.features.FEATURE_NAMES)


def scores(cn0_dbhz: np.ndarray, nlos: np.ndarray) -> dict:
    """NLOS share, LOS/NLOS mean C/N0 and ROC AUC of C/N0 for LOS, labelled rows only."""
    m = nlos >= 0
    c, y = cn0_dbhz[m], nlos[m]
    return {"n": int(m.sum()), "nlos_share": float(np.mean(y == 1)), "los_cn0": float(c[y == 0].mean()),
            "nlos_cn0": float(c[y == 1].mean()), "auc": float(roc_auc_score(y == 0, c))}


def simulated(preset: str, shadowing: bool, seeds: list[int], duration_s: float) -> dict:
    sig = get_preset(preset).signal
    if not shadowing:
        sig = replace(sig, shadow_share_horizon=0.0, shadow_share_zenith=0.0)
    cn0, lab = [], []
    for s in seeds:
        log = simulate(SimConfig(preset=preset, duration_s=duration_s, seed=s, rate_hz=1.0, signal=sig)).log
        fs = features_from_log(log, FeatureConfig())
        cn0.append(fs.X[:, -1, CN0])
        lab.append(fs.nlos)
    return scores(np.concatenate(cn0), np.concatenate(lab))


def berlin(data: Path) -> dict | None:
    d = data / "berlin_potsdamer_platz"
    if not d.is_dir():
        return None
    log = from_smartloc(d / "nlos_labels_rxm_rawx_first60s.csv", [d / "brdc1580.16n", d / "brdc1580.16g"])
    fs = features_from_log(log, FeatureConfig())
    return scores(fs.X[:, -1, CN0], fs.nlos)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["urban", "deep_urban"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--duration", type=float, default=600.0, help="seconds per simulated drive (1 Hz)")
    args = ap.parse_args(argv)
    rows = []
    for p in args.presets:
        for shadow in (False, True):
            rows.append((f"sim {p}, shadowing {'on' if shadow else 'off'}",
                         simulated(p, shadow, args.seeds, args.duration)))
    data = Path(os.environ.get("FGO_SHARED_DATA", REPO.parent / "shared" / "data"))
    b = berlin(data)
    if b is not None:
        rows.append(("real smartLoc Berlin (first 60 s)", b))
    print(f"C/N0 alone as a LOS/NLOS separator (gate candidates, 10° mask; simulated: seeds "
          f"{', '.join(map(str, args.seeds))}, {args.duration:g} s at 1 Hz)\n")
    print("| set | labelled obs | NLOS share | LOS mean C/N0 | NLOS mean C/N0 | ROC AUC of C/N0 |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, r in rows:
        print(f"| {name} | {r['n']} | {100 * r['nlos_share']:.1f} % | {r['los_cn0']:.1f} dB-Hz | "
              f"{r['nlos_cn0']:.1f} dB-Hz | {r['auc']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
