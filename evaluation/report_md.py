"""The Markdown of ``fgo-report``: tables next to the paper's numbers, figures and verdicts.

:func:`findings` derives from :class:`~evaluation.experiments.Experiments` what the report
states beyond the raw results (data-set statistics, Table VII ratios, the acceptance check,
the paper's claims with computed verdicts), as a typed :class:`Findings`; :func:`render`
writes one section per heading of :data:`SECTIONS`. A section whose inputs are missing says
"not available: <reason>" instead of a number; a section that fails says so and the others
still report.
"""

from __future__ import annotations

import logging
import math
import os
import platform
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from evaluation.compare import comparison_table_md, entity_name
from evaluation.experiments import ABLATIONS, AC_MODELS, HK_MODELS, Experiments, TrainedModel
from evaluation.paper import PAPER, PAPER_NAMES
from plumbing.pool import MAX_WORKERS

__all__ = ["SECTIONS", "WALL_MIN", "WALL_S", "RENDER_S", "FigureDir", "DatasetStats", "AcceptanceRow", "Claim",
           "Findings", "findings", "render", "paper_table_md"]

logger = logging.getLogger(__name__)

#: Report headings, in order (tests check every one is present).
SECTIONS = (
    "## Summary",
    "## Data sets (Table I)",
    "## C/N0 of the data sets (Table IV)",
    "## NLOS classification in distribution: deep_urban (Table II)",
    "## NLOS classification in distribution: urban (Table III)",
    "## NLOS classification across data sets (Table V)",
    "## Pseudorange error prediction (Fig. 5)",
    "## Ablations of the network (Table VI)",
    "## Feature permutation importance (Fig. 6)",
    "## State estimation with NLOS exclusion (Sec. IV-E, Table VII)",
    "## Acceptance: attn_lstm against passthrough",
    "## Running time",
    "## How this differs from the paper",
)

#: Placeholders in the rendered text for figures known only after rendering (the running time).
WALL_MIN, WALL_S, RENDER_S = "\x00wall_min\x00", "\x00wall_s\x00", "\x00render_s\x00"

# --------------------------------------------------------------------------- formatting


def _f(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{float(v):.{digits}f}"


def paper_table_md(rows: Sequence[tuple[str, dict | str, dict | None]]) -> str:
    """The paper's metrics-table layout, ours next to the paper's.

    ``rows``: (model name, our metrics from :func:`gnss_io.metrics.classification_metrics`
    or a "not available" reason, the paper's metrics or None).
    """
    head = ("| Model | | Precision | Recall | F1-Score | Acc. | Bal. acc. | n obs "
            "| paper Precision | paper Recall | paper F1-Score | paper Acc. |")
    lines = [head, "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, m, p in rows:
        for cls in ("los", "nlos"):
            first = cls == "los"
            if isinstance(m, str):
                ours = [f"not available: {m}" if first else "", "", "", "", "", ""]
            else:
                ours = [_f(m[f"{cls}_precision"]), _f(m[f"{cls}_recall"]), _f(m[f"{cls}_f1"]),
                        _f(m["accuracy"]) if first else "", _f(m["balanced_accuracy"]) if first else "",
                        str(m["n_obs"]) if first else ""]
            theirs = (["—"] * 4 if p is None else
                      [_f(p[f"{cls}_precision"]), _f(p[f"{cls}_recall"]), _f(p[f"{cls}_f1"]),
                       _f(p["accuracy"]) if first else ""])
            lines.append(f"| {name if first else ''} | {cls.upper()} | " + " | ".join(ours) + " | "
                         + " | ".join(theirs) + " |")
    return "\n".join(lines) + "\n"


def _md_table(head: Sequence[str], rows: Sequence[Sequence[str]], align: str | None = None) -> str:
    align = align or ("---|" + "---:|" * (len(head) - 1))
    lines = ["| " + " | ".join(head) + " |", "|" + align]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _na(reason: str) -> str:
    return f"not available: {reason}\n"


class FigureDir:
    """The report's figures: ``figures/report_<name>.png`` under ``out``; remembers the ones made."""

    def __init__(self, out: Path):
        self.out = Path(out)
        self.dir = self.out / "figures"
        self.made: list[Path] = []

    def path(self, name: str) -> Path:
        p = self.dir / f"report_{name}.png"
        self.made.append(p)
        return p

    def rel(self, p: Path) -> str:
        return os.path.relpath(p, self.out)


# --------------------------------------------------------------------------- findings


@dataclass(frozen=True)
class DatasetStats:
    """Table I / IV figures of one data set's candidate observations.

    duration_s : summed span of its logs, s. n_avg_sat / n_max_sat : observations per epoch.
    sigma_max_m : largest labelled pseudorange error magnitude, m (None without).
    r_los_pct / r_nlos_pct : label shares, %. cn0_*_dbhz : C/N0 of the last window step, dB-Hz.
    """

    duration_s: float
    n_avg_sat: float
    n_max_sat: int
    sigma_max_m: float | None
    r_los_pct: float | None
    r_nlos_pct: float | None
    n_obs: int
    n_labelled: int
    cn0_max_dbhz: float | None
    cn0_min_dbhz: float | None
    cn0_avg_dbhz: float | None


def dataset_stats(fs) -> DatasetStats:
    """:class:`DatasetStats` of a :class:`gate.features.FeatureSet`."""
    lab = fs.labelled
    counts = np.bincount(np.unique(fs.group, return_inverse=True)[1])
    err = np.abs(fs.pr_error_m[lab])
    err = err[np.isfinite(err)]
    dur = 0.0
    for src in np.unique(fs.source):
        t = fs.t_gps_s[fs.source == src]
        dur += float(t.max() - t.min()) if t.size else 0.0
    cn0 = fs.X[:, -1, 2].astype(np.float64)
    cn0 = cn0[np.isfinite(cn0)]
    return DatasetStats(
        duration_s=dur, n_avg_sat=float(counts.mean()) if counts.size else float("nan"),
        n_max_sat=int(counts.max()) if counts.size else 0,
        sigma_max_m=float(err.max()) if err.size else None,
        r_los_pct=100.0 * float(np.mean(fs.nlos[lab] == 0)) if lab.any() else None,
        r_nlos_pct=100.0 * float(np.mean(fs.nlos[lab] == 1)) if lab.any() else None,
        n_obs=int(len(fs)), n_labelled=int(lab.sum()),
        cn0_max_dbhz=float(cn0.max()) if cn0.size else None,
        cn0_min_dbhz=float(cn0.min()) if cn0.size else None,
        cn0_avg_dbhz=float(cn0.mean()) if cn0.size else None)


@dataclass(frozen=True)
class AcceptanceRow:
    """Issue 6's criterion on one log: attn_lstm's h_rmse ≤ half of passthrough's
    (``rmse_ok``) and no divergence where passthrough diverges (``divergence_ok``)."""

    log: str
    passthrough_h_rmse_m: float
    attn_h_rmse_m: float
    ratio: float
    passthrough_diverged: bool
    attn_diverged: bool
    rmse_ok: bool
    divergence_ok: bool
    simulated_deep_urban: bool


@dataclass(frozen=True)
class Claim:
    """One of the paper's statements checked on this run: the paper's figure, ours, the verdict."""

    claim: str
    paper: str
    here: str
    verdict: str


@dataclass(frozen=True)
class Findings:
    """What the report derives from the experiments (``report.json``; None: the section failed
    or had no input). ``error_prediction``: model -> its MAE cell as printed (m, 2 decimals, or
    a reason); ``importance_spread``: model -> std / mean of its five drops; ``table7``: model ->
    log -> excluded fraction; ``acceptance``: gate label -> rows; ``errors``: heading -> the
    error of a section whose findings could not be derived."""

    datasets: dict[str, DatasetStats] | None
    error_prediction: dict[str, str] | None
    importance_spread: dict[str, float] | None
    table7: dict[str, dict[str, float]] | None
    acceptance: dict[str, list[AcceptanceRow]] | None
    errors: dict[str, str]
    claims: list[Claim]

    def to_json(self, section_errors: dict[str, str]) -> dict:
        """The findings' part of ``report.json``; ``section_errors``: of every failed section
        (:func:`render` returns them)."""
        out: dict[str, Any] = {}
        if self.datasets is not None:
            out["datasets"] = {k: asdict(v) for k, v in self.datasets.items()}
        for k in ("error_prediction", "importance_spread", "table7"):
            if getattr(self, k) is not None:
                out[k] = getattr(self, k)
        if self.acceptance is not None:
            out["acceptance"] = {k: [asdict(r) for r in rows] for k, rows in self.acceptance.items()}
        out["section_errors"] = section_errors
        out["claims"] = [asdict(c) for c in self.claims]
        return out


_DS_NAMES = {"hk": "deep_urban train (HK-like)", "hk_test": "deep_urban test (HK-like)",
             "ac": "urban train (AC-like)", "ac_test": "urban test (AC-like)",
             "se": "deep_urban GPS+Galileo, state estimation (DUS-like)", "berlin": "Berlin smartLoc labels (real)"}

_SE_NAMES = {"berlin_labels": "Berlin smartLoc, first 60 s (real, labelled)",
             "berlin_drive": "Berlin Potsdamer Platz, whole drive (real, unlabelled, RINEX + odometry)"}

_H_DATASETS = "## Data sets (Table I)"
_H_ERROR = "## Pseudorange error prediction (Fig. 5)"
_H_IMPORTANCE = "## Feature permutation importance (Fig. 6)"
_H_SE = "## State estimation with NLOS exclusion (Sec. IV-E, Table VII)"
_H_ACCEPTANCE = "## Acceptance: attn_lstm against passthrough"


def _dataset_findings(ex: Experiments) -> dict[str, DatasetStats]:
    return {ds: dataset_stats(ex.features[ds]) for ds in _DS_NAMES if ds not in ex.feature_errors}


def _error_rows(ex: Experiments) -> list[list[str]]:
    rows = []
    for m in ("lstm", "attn_lstm"):
        r = ex.eval(f"hk_{m}", "hk_test")
        cell = _na(r).strip() if isinstance(r, str) else _f(r.metrics["error_mae_m"])
        rows.append([PAPER_NAMES[m], cell, _f(PAPER["error_mae_m"][m])])
    return rows


def _importance_spread(ex: Experiments) -> dict[str, float] | None:
    if ex.importance.error is not None:
        return None
    return {m: float(np.std([v["mean"] for v in r.values()]) / (np.mean([abs(v["mean"]) for v in r.values()]) + 1e-12))
            for m, r in ex.importance.ok().items()}


def _table7(ex: Experiments) -> dict[str, dict[str, float]] | None:
    if not ex.comparisons:
        return None
    r7: dict[str, dict[str, float]] = {}
    for m in HK_MODELS:
        for name, comp in ex.comparisons.items():
            if m in comp.keys:
                r7.setdefault(m, {})[name] = comp.run(m).scores.excluded_fraction
    return r7


def _acceptance_rows(ex: Experiments, attn_key: str) -> list[AcceptanceRow]:
    out = []
    for name, comp in ex.comparisons.items():
        if "passthrough" not in comp.keys or attn_key not in comp.keys:
            continue
        pt, at = comp.run("passthrough").summary, comp.run(attn_key).summary
        if pt.h_rmse_m is None or at.h_rmse_m is None:
            continue
        ratio = at.h_rmse_m / pt.h_rmse_m if pt.h_rmse_m > 0 else float("nan")
        out.append(AcceptanceRow(
            log=name, passthrough_h_rmse_m=pt.h_rmse_m, attn_h_rmse_m=at.h_rmse_m, ratio=ratio,
            passthrough_diverged=bool(pt.diverged), attn_diverged=bool(at.diverged), rmse_ok=ratio <= 0.5,
            divergence_ok=not (pt.diverged and at.diverged), simulated_deep_urban=name not in _SE_NAMES))
    return out


def _acceptance(ex: Experiments) -> dict[str, list[AcceptanceRow]]:
    return {k: _acceptance_rows(ex, k) for k in ("attn_lstm", "attn_lstm (shipped)")}


def _best(metrics: dict, key: str = "nlos_f1") -> tuple[str, float] | None:
    ok = {m: v[key] for m, v in metrics.items() if isinstance(v, dict)}
    return max(ok.items(), key=lambda kv: kv[1]) if ok else None


def _claims(ex: Experiments, error_prediction: dict[str, str], spread: dict[str, float],
            r7: dict[str, dict[str, float]], acceptance: dict[str, list[AcceptanceRow]]) -> list[Claim]:
    """The paper's main statements, with this run's figures and a computed verdict."""
    out: list[Claim] = []
    cls = ex.classification()
    tie = 0.005  # F1 differences below half a percent point are not a ranking
    for table, label in (("table2", "Table II"), ("table5", "Table V")):
        res = {k.split("_", 1)[1]: v for k, v in cls.get(table, {}).items()}
        best = _best(res)
        at = res.get("attn_lstm")
        if best is None or not isinstance(at, dict):
            continue
        pb = max(PAPER[table].items(), key=lambda kv: kv[1]["nlos_f1"])
        verdict = ("agrees" if at["nlos_f1"] >= best[1] - tie else "differs")
        out.append(Claim(f"attn_lstm has the best NLOS F1 ({label})",
                         f"attn_lstm {PAPER[table]['attn_lstm']['nlos_f1']:.2f} (best: {pb[0]})",
                         f"attn_lstm {at['nlos_f1']:.3f}, best {best[0]} {best[1]:.3f}",
                         verdict + (" (tie within 0.005)" if verdict == "agrees" and best[0] != "attn_lstm" else "")))
    ab = cls.get("table6", {})
    full = ab.get("hk_attn_lstm")
    if isinstance(full, dict):
        for m in ABLATIONS:
            r = ab.get(f"hk_{m}")
            if isinstance(r, dict):
                p = PAPER["table6"][m]["nlos_recall"]
                out.append(Claim(f"{PAPER_NAMES[m]} lowers NLOS recall (Table VI)",
                                 f"{p:.2f} vs {PAPER['table2']['attn_lstm']['nlos_recall']:.2f}",
                                 f"{r['nlos_recall']:.3f} vs {full['nlos_recall']:.3f}",
                                 "agrees" if r["nlos_recall"] < full["nlos_recall"] - tie else "differs"))
    try:  # the MAE cells as printed (2 decimals): the verdict compares what the reader sees
        e_l, e_a = float(error_prediction[PAPER_NAMES["lstm"]]), float(error_prediction[PAPER_NAMES["attn_lstm"]])
        out.append(Claim("attn_lstm predicts pseudorange errors better than lstm (Sec. IV-B)", "5.68 m vs 6.53 m",
                         f"{e_a:.2f} m vs {e_l:.2f} m", "agrees" if e_a < e_l else "differs"))
    except (KeyError, ValueError, TypeError):
        pass
    if all(m in spread for m in HK_MODELS):
        dl = (spread["lstm"] + spread["attn_lstm"]) / 2
        cl = (spread["svm"] + spread["xgboost"]) / 2
        imp = ex.importance.ok()
        top = {m: max(imp[m].items(), key=lambda kv: kv[1]["mean"])[0] for m in HK_MODELS}
        out.append(Claim("networks weight the features more evenly than SVM/XGBoost (Fig. 6)", "qualitative (figure)",
                         f"unevenness networks {dl:.2f}, classical {cl:.2f}; top feature: "
                         + ", ".join(f"{m} {f}" for m, f in top.items()),
                         "agrees" if dl < 0.8 * cl else "differs"))
    sim = [n for n in ex.comparisons if n not in _SE_NAMES]
    if sim and all(m in r7 for m in HK_MODELS):
        mean = {m: float(np.mean([r7[m][n] for n in sim if n in r7[m]])) for m in HK_MODELS}
        dl, cl = (mean["lstm"] + mean["attn_lstm"]) / 2, (mean["svm"] + mean["xgboost"]) / 2
        out.append(Claim("the networks classify fewer observations NLOS than SVM/XGBoost (Table VII)",
                         "24 % vs 38 % (mean)", f"{100 * dl:.1f} % vs {100 * cl:.1f} % (simulated drives)",
                         "agrees" if dl < cl - 0.01 else "differs"))
    simacc = [r for r in acceptance.get("attn_lstm", []) if r.simulated_deep_urban]
    div = [r for r in simacc if r.passthrough_diverged]
    if div:
        fixed = sum(not r.attn_diverged for r in div)
        out.append(Claim("excluding the NLOS that attn_lstm detects avoids the divergence (Sec. IV-E)",
                         "qualitative (Fig. 7)", f"passthrough diverged on {len(div)} of {len(simacc)} drives; "
                         f"attn_lstm on {len(div) - fixed} of those", "agrees" if fixed == len(div) else "differs"))
    return out


def _guard(errors: dict[str, str], head: str, fn: Callable[[], Any]) -> Any:
    """``fn()``, or None with the error recorded under section ``head`` (the other sections go on)."""
    try:
        return fn()
    except Exception as err:
        logger.debug("section %s failed:\n%s", head, traceback.format_exc())
        errors[head] = f"{type(err).__name__}: {err}"
        return None


def findings(ex: Experiments) -> Findings:
    """The :class:`Findings` of ``ex``; a part that fails is recorded in ``errors``."""
    errors: dict[str, str] = {}
    datasets = _guard(errors, _H_DATASETS, lambda: _dataset_findings(ex))
    err_rows = _guard(errors, _H_ERROR, lambda: _error_rows(ex))
    error_prediction = None if err_rows is None else {r[0]: r[1] for r in err_rows}
    spread = _guard(errors, _H_IMPORTANCE, lambda: _importance_spread(ex))
    r7 = _guard(errors, _H_SE, lambda: _table7(ex))
    acceptance = _guard(errors, _H_ACCEPTANCE, lambda: _acceptance(ex))
    claims = _claims(ex, error_prediction or {}, spread or {}, r7 or {}, acceptance or {})
    return Findings(datasets, error_prediction, spread, r7, acceptance, errors, claims)


# --------------------------------------------------------------------------- sections


def _sec_datasets(ex: Experiments, fd: Findings, figs: FigureDir) -> str:
    rows = []
    for ds, name in _DS_NAMES.items():
        if ds in ex.feature_errors:
            rows.append([name] + [_na(ex.feature_errors[ds]).strip()] + [""] * 5)
            continue
        s = fd.datasets[ds]
        rows.append([name, f"{s.duration_s:.0f}", f"{s.n_avg_sat:.1f}", str(s.n_max_sat),
                     _f(s.sigma_max_m), _f(s.r_los_pct), _f(s.r_nlos_pct)])
    for k, v in PAPER["table1"].items():
        rows.append([f"paper: {k}", str(v[0]), str(v[1]), str(v[2]), _f(v[3]), _f(v[4]), _f(v[5])])
    return ("Candidate observations the gates are asked about (one signal per satellite with an ephemeris, above "
            "the 10° mask, epochs whose single-point fix solved); n sat per epoch; σ max: largest labelled "
            "pseudorange error magnitude (the simulator's truth; smartLoc has none); R: label shares.\n\n"
            + _md_table(["Dataset", "Duration s", "n_avg sat", "n_max sat", "σ_max^ρ m", "R_LOS %", "R_NLOS %"],
                        rows))


def _sec_cn0(ex: Experiments, fd: Findings, figs: FigureDir) -> str:
    rows = []
    for ds, name in _DS_NAMES.items():
        s = (fd.datasets or {}).get(ds)
        if s is None:
            continue
        rows.append([name, _f(s.cn0_max_dbhz, 1), _f(s.cn0_min_dbhz, 1), _f(s.cn0_avg_dbhz, 1)])
    for k, v in PAPER["table4"].items():
        rows.append([f"paper: {k}", _f(v[0], 1), _f(v[1], 1), _f(v[2], 1)])
    return _md_table(["Dataset", "max C/N0 dB-Hz", "min C/N0 dB-Hz", "avg C/N0 dB-Hz"], rows)


def _classification_section(ex: Experiments, figs: FigureDir, table: str, names: Sequence[str], prefix: str,
                            paper_key: str | None, fig: str, title: str) -> str:
    res = ex.classification()[table]
    rows, bars = [], []
    for m in names:
        key = f"{prefix}_{m}"
        ours = res[key]
        p = PAPER[paper_key].get(m) if paper_key else None
        rows.append((PAPER_NAMES.get(m, m), ours, p))
        if not isinstance(ours, str):
            bars.append((m, ours, p))
    text = paper_table_md(rows)
    if bars:
        from evaluation.plots import plot_paper_comparison

        path = plot_paper_comparison(bars, figs.path(fig), title=title)
        text += f"\n![{title}]({figs.rel(path)})\n"
    return text


def _train_note(ex: Experiments, prefix: str) -> str:
    trained = [(k, v) for k, v in ex.models.items() if k.startswith(prefix + "_") and isinstance(v, TrainedModel)]
    if not trained:
        return ""
    bits = [f"{k[len(prefix) + 1:]} {v.seconds:.0f} s" for k, v in trained]
    info = trained[0][1]
    return (f"Training: {info.n_train_obs} labelled observations ({100 * info.train_nlos_fraction:.1f} % NLOS), "
            f"validation {info.validation}; training time per model: {', '.join(bits)}.\n\n")


def _sec_table2(ex: Experiments, fd: Findings, figs: FigureDir) -> str:
    return (_train_note(ex, "hk") + "Trained on the deep_urban training drives, tested on the deep_urban test drives "
            "(different seeds: another city and route). Paper: Table II (HK→HK).\n\n"
            + _classification_section(ex, figs, "table2", HK_MODELS, "hk", "table2", "table2",
                                      "deep_urban → deep_urban vs paper Table II (NLOS class)"))


def _sec_table3(ex: Experiments, fd: Findings, figs: FigureDir) -> str:
    return (_train_note(ex, "ac") + "Trained on the urban training drives, tested on the urban test drives; SVM* "
            "trains on equally many LOS and NLOS observations. Paper: Table III (AC→AC).\n\n"
            + _classification_section(ex, figs, "table3", AC_MODELS, "ac", "table3", "table3",
                                      "urban → urban vs paper Table III (NLOS class)"))


def _sec_table5(ex: Experiments, fd: Findings, figs: FigureDir) -> str:
    text = ("Trained on deep_urban (HK-like), tested on urban (AC-like). Paper: Table V (HK→AC).\n\n"
            + _classification_section(ex, figs, "table5", HK_MODELS, "hk", "table5", "table5",
                                      "deep_urban → urban vs paper Table V (NLOS class)"))
    text += ("\n**Real data: the Berlin smartLoc labels** (first 60 s of the drive; the label is NLOS when a "
             "geodetic receiver on the same car did not track the satellite). No paper counterpart.\n\n")
    if "berlin" in ex.feature_errors:
        return text + _na(ex.feature_errors["berlin"])
    res = ex.classification()
    text += "Models trained on deep_urban (simulated) → Berlin (real):\n\n"
    text += paper_table_md([(PAPER_NAMES.get(m, m), res["table5_berlin_hk"][f"hk_{m}"], None) for m in HK_MODELS])
    text += "\nModels trained on urban (simulated) → Berlin (real):\n\n"
    text += paper_table_md([(PAPER_NAMES.get(m, m), res["table5_berlin_ac"][f"ac_{m}"], None) for m in AC_MODELS])
    return text


def _sec_error(ex: Experiments, fd: Findings, figs: FigureDir) -> str:
    from evaluation.plots import plot_error_prediction

    rows = _error_rows(ex)
    series = []
    for m in ("lstm", "attn_lstm"):
        r = ex.eval(f"hk_{m}", "hk_test")
        if not isinstance(r, str) and r.error_m is not None:
            series.append((m, ex.features["hk_test"].pr_error_m, r.error_m))
    text = ("Mean absolute difference between predicted and labelled pseudorange error over the labelled "
            "deep_urban test observations (the simulator's true error, both classes). Only the networks predict "
            "errors.\n\n" + _md_table(["Model", "MAE m (this toolkit)", "MAE m (paper)"], rows))
    if series:
        p = plot_error_prediction(series, figs.path("error_prediction"),
                                  title="predicted vs labelled pseudorange error, deep_urban test")
        text += f"\n![pseudorange error prediction]({figs.rel(p)})\n"
    return text


def _sec_table6(ex: Experiments, fd: Findings, figs: FigureDir) -> str:
    res = ex.classification()["table6"]
    rows = [(PAPER_NAMES["attn_lstm"] + ", full", res["hk_attn_lstm"], PAPER["table2"]["attn_lstm"])]
    rows += [(PAPER_NAMES[m], res[f"hk_{m}"], PAPER["table6"][m]) for m in ABLATIONS]
    return ("attn_lstm trained like Table II without the cross-satellite attention (w/o Att. Mecha.) or with a "
            "unidirectional LSTM header (w/o BiLSTM); the full network's row repeats Table II (its paper numbers are "
            "Table II's).\n\n" + paper_table_md(rows))


def _sec_importance(ex: Experiments, fd: Findings, figs: FigureDir) -> str:
    from gate.features import FEATURE_NAMES

    from evaluation.plots import plot_importance_grouped

    imp = ex.importance
    if imp.error is not None:
        return _na(imp.error)
    ok = imp.ok()
    rows = []
    for m in HK_MODELS:
        r = imp.per_model.get(m)
        if r is None or isinstance(r, str):
            reason = r if isinstance(r, str) else (ex.model_error(f"hk_{m}") or "not trained")
            rows.append([m, _na(reason).strip()] + [""] * (len(FEATURE_NAMES) - 1))
        else:
            rows.append([m] + [f"{r[f]['mean']:.3f} ± {r[f]['std']:.3f}" for f in FEATURE_NAMES])
    text = (f"Drop of balanced accuracy when one feature is shuffled across observations "
            f"(`gate.evaluate.permutation_importance`, {ex.cfg.importance_repeats} shuffles, "
            f"{imp.n_obs} labelled deep_urban test observations of whole epochs). "
            "The paper (Fig. 6) finds the classical models leaning on elevation and C/N0 and the networks "
            "weighting all features more evenly.\n\n" + _md_table(["Model", *FEATURE_NAMES], rows))
    if ok:
        p = plot_importance_grouped(ok, figs.path("importance"),
                                    title="feature permutation importance, deep_urban test")
        text += f"\n![feature permutation importance]({figs.rel(p)})\n"
    spread = fd.importance_spread
    if spread:
        text += ("\nUnevenness (std / mean of the five drops; higher = leans on fewer features): "
                 + ", ".join(f"{m} {v:.2f}" for m, v in spread.items()) + ".\n")
    return text


def _se_name(name: str) -> str:
    return _SE_NAMES.get(name, f"simulated {name.replace('_GE_s', ' GPS+Galileo, seed ')}")


def _sec_state_estimation(ex: Experiments, fd: Findings, figs: FigureDir) -> str:
    from evaluation.plots import plot_error_cdf, plot_error_over_time

    if not ex.comparisons:
        return _na("no state-estimation run")
    text = ["The gates in the smoother (`fgo-run` defaults: fixed-lag ISAM2, pseudorange + Doppler + IMU, "
            "odometry where the log has it): learned gates use the models trained on deep_urban (Table II); "
            "`(shipped)` rows use `gate/models/*.npz`. Observations a gate classifies NLOS are not used.", ""]
    # Table VII: predicted ratios
    rows = []
    for m in HK_MODELS:
        row = [PAPER_NAMES[m]]
        for name in ex.comparisons:
            frac = fd.table7.get(m, {}).get(name)
            row += ["—", "—"] if frac is None else [f"{100 * (1 - frac):.2f}", f"{100 * frac:.2f}"]
        p = PAPER["table7"][m]
        row += [f"{p[0]:.2f}", f"{p[1]:.2f}"]
        rows.append(row)
    truth_row = ["labels (truth)"]
    for comp in ex.comparisons.values():
        lab = comp.runs[0].nlos_label
        if np.any(lab >= 0):
            frac = float(np.mean(lab[lab >= 0] == 1))
            truth_row += [f"{100 * (1 - frac):.2f}", f"{100 * frac:.2f}"]
        else:
            truth_row += ["—", "—"]
    truth_row += ["—", "—"]
    rows.append(truth_row)
    head = ["Model"]
    for name in ex.comparisons:
        head += [f"{name} R̂_LOS %", f"{name} R̂_NLOS %"]
    head += ["paper DUS R̂_LOS %", "paper DUS R̂_NLOS %"]
    text += ["**Table VII: predicted LOS/NLOS ratios** of the candidate observations in the smoother, per log "
             "(paper: Düsseldorf, models pre-trained on HK and AC).", "", _md_table(head, rows)]
    for name, comp in ex.comparisons.items():
        text += [f"**{_se_name(name)}** (`{Path(comp.log_path).name}`, {comp.runs[0].result.n_epochs} epochs, "
                 f"{comp.runs[0].result.duration_s:.0f} s)", "", comparison_table_md(comp)]
        for key, why in comp.skipped:
            text += [f"{key}: not available: {why}", ""]
        series = [(r.key, r.result.t_gps_s - r.result.t_gps_s[0], r.h_err_m) for r in comp.runs]
        if any(np.any(np.isfinite(r.h_err_m)) for r in comp.runs):
            k = entity_name(name)
            p1 = plot_error_over_time(series, figs.path(f"se_{k}_error"), title=_se_name(name))
            p2 = plot_error_cdf(series, figs.path(f"se_{k}_cdf"), title=_se_name(name))
            text += [f"![horizontal error, {name}]({figs.rel(p1)}) ![CDF, {name}]({figs.rel(p2)})", ""]
    # aggregate over the simulated drives
    sim = [n for n in ex.comparisons if n not in _SE_NAMES]
    if len(sim) > 1:
        agg = []
        for k in ex.comparisons[sim[0]].keys:
            runs = [ex.comparisons[n].run(k) for n in sim if k in ex.comparisons[n].keys]
            rm = [r.summary.h_rmse_m for r in runs if r.summary.h_rmse_m is not None]
            agg.append([k, _f(float(np.mean(rm)) if rm else None),
                        f"{sum(bool(r.summary.diverged) for r in runs)}/{len(runs)}",
                        f"{100 * float(np.mean([r.scores.excluded_fraction for r in runs])):.1f}"])
        text += [f"**All {len(sim)} simulated GPS+Galileo drives**", "",
                 _md_table(["gate", "mean h_rmse m", "diverged drives", "mean excluded %"], agg)]
    return "\n".join(text)


def _sec_acceptance(ex: Experiments, fd: Findings, figs: FigureDir) -> str:
    text = ["Issue 6 asks: on a simulated deep_urban drive, attn_lstm with h_rmse ≤ half of passthrough's, and no "
            "divergence where passthrough diverges. Per log (ratio = attn_lstm h_rmse / passthrough h_rmse):", ""]
    for attn_key, what in (("attn_lstm", "attn_lstm trained here on deep_urban"),
                           ("attn_lstm (shipped)", "attn_lstm shipped in gate/models")):
        rows = fd.acceptance[attn_key]
        text.append(f"**{what}**")
        text.append("")
        if not rows:
            reason = ("no shipped model (gate/models/attn_lstm.npz missing)" if "shipped" in attn_key
                      else ex.model_error("hk_attn_lstm") or "no run")
            text += [_na(reason), ""]
            continue
        table = [[_se_name(r.log), _f(r.passthrough_h_rmse_m), _f(r.attn_h_rmse_m), _f(r.ratio),
                  "yes" if r.passthrough_diverged else "no", "yes" if r.attn_diverged else "no",
                  "met" if r.rmse_ok and r.divergence_ok else
                  ("not met: " + ", ".join(x for x, ok in (("h_rmse ratio > 0.5", r.rmse_ok),
                                                          ("diverges with passthrough", r.divergence_ok)) if not ok))]
                 for r in rows]
        text.append(_md_table(["log", "passthrough h_rmse m", "attn_lstm h_rmse m", "ratio", "passthrough diverged",
                               "attn_lstm diverged", "criterion"], table))
        sim = [r for r in rows if r.simulated_deep_urban]
        if sim:
            n_ok = sum(r.rmse_ok and r.divergence_ok for r in sim)
            n_div = sum(r.passthrough_diverged for r in sim)
            n_fixed = sum(r.passthrough_diverged and not r.attn_diverged for r in sim)
            text.append(f"Simulated deep_urban drives: criterion met on {n_ok} of {len(sim)}; passthrough diverged on "
                        f"{n_div}, attn_lstm avoided the divergence on {n_fixed} of those.")
            text.append("")
    return "\n".join(text)


def _sec_summary(ex: Experiments, fd: Findings, errors: dict[str, str]) -> str:
    lines = []
    cls = ex.classification()
    for table, key, what, paper in (("table2", "hk_attn_lstm", "deep_urban → deep_urban", "table2"),
                                    ("table3", "ac_attn_lstm", "urban → urban", "table3"),
                                    ("table5", "hk_attn_lstm", "deep_urban → urban", "table5")):
        m = cls.get(table, {}).get(key)
        if isinstance(m, dict):
            p = PAPER[paper]["attn_lstm"]
            lines.append(f"- attn_lstm, {what}: NLOS precision/recall/F1 {m['nlos_precision']:.2f}/"
                         f"{m['nlos_recall']:.2f}/{m['nlos_f1']:.2f}, accuracy {m['accuracy']:.2f} "
                         f"(paper {p['nlos_precision']:.2f}/{p['nlos_recall']:.2f}/{p['nlos_f1']:.2f}, {p['accuracy']:.2f}).")
    b = cls.get("table5_berlin_hk", {}).get("hk_attn_lstm")
    if isinstance(b, dict):
        lines.append(f"- attn_lstm trained on simulated deep_urban, on the real Berlin labels: NLOS precision/recall "
                     f"{b['nlos_precision']:.2f}/{b['nlos_recall']:.2f}, balanced accuracy "
                     f"{b['balanced_accuracy']:.2f} (0.5 = chance).")
    for attn_key, rows in (fd.acceptance or {}).items():
        sim = [r for r in rows if r.simulated_deep_urban]
        if sim:
            n_ok = sum(r.rmse_ok and r.divergence_ok for r in sim)
            lines.append(f"- Acceptance ({attn_key}): met on {n_ok} of {len(sim)} simulated deep_urban drives "
                         f"(h_rmse ratios {', '.join(_f(r.ratio) for r in sim)}).")
    if fd.claims:
        lines += ["", "The paper's claims, checked on this run's numbers (verdicts are computed, not written by hand):",
                  "", _md_table(["claim (paper section)", "paper", "this run", "verdict"],
                                [[c.claim, c.paper, c.here, c.verdict] for c in fd.claims],
                                align="---|---|---|---|").rstrip(), ""]
    if errors:
        lines.append("- Sections that failed: " + "; ".join(f"{k.lstrip('# ')}: {v}" for k, v in errors.items()))
    failed = {k: ex.model_error(k) for k in ex.models if ex.model_error(k) is not None}
    if failed:
        lines.append("- Models not available: " + "; ".join(f"{k}: {e}" for k, e in failed.items()))
    if ex.unavailable:
        lines.append("- Inputs not available: " + "; ".join(f"{k}: {v}" for k, v in ex.unavailable.items()))
    return "\n".join(lines) if lines else _na("no experiment produced results")


def _sec_timing(ex: Experiments, load_start, load_end) -> str:
    rows = [[k, f"{v:.1f}"] for k, v in ex.timings_s.items() if k != "total"]
    rows += [["tables and figures", RENDER_S], ["**total**", f"**{WALL_S}**"]]
    text = _md_table(["step", "wall s"], rows)
    if load_start is not None and load_end is not None:
        text += (f"\nLoad average (1 min) at start {load_start[0]:.2f}, at the end {load_end[0]:.2f} "
                 f"(other processes on the machine slow every step).\n")
    return text


def _sec_differences(ex: Experiments) -> str:
    cfg = ex.cfg
    return "\n".join([
        "- **Data.** The paper trains on real drives (Hong Kong, Aachen) labelled with 3D maps / lidar and the "
        "residuals of a multi-sensor estimator. Here the HK/AC stand-ins are drives through procedurally generated "
        "cities (`fgo-sim`, docs/simulator.md) whose labels are the ray caster's truth (NLOS = direct path blocked, "
        "signal received via a facade) and whose pseudorange errors are exact. Simulated NLOS is cleaner than real "
        "NLOS, so in-distribution scores are higher than the paper's; the real Berlin labels are the honest test.",
        "- **Splits.** Training and test logs are different simulator seeds (different city, route and sky); "
        "validation inside training uses whole time blocks of the training drives (`gate.train.time_block_split`, "
        f"{cfg.val_block_s:g} s blocks, {100 * cfg.val_fraction:.0f} %). The Berlin data are never trained on.",
        "- **Models.** Architectures and training as in `gate/nets.py`, `gate/classical.py` (paper Sec. III); "
        f"hyper-parameters of this run: networks {cfg.net_params}, SVM {cfg.svm_params or 'defaults'}, "
        f"XGBoost {cfg.xgb_params}. The features are the paper's five (elevation, azimuth, C/N0, LS residual, "
        f"RSS) over {cfg.feature_steps} steps of {cfg.feature_step_s:g} s.",
        "- **DUS.** The paper's Düsseldorf drive is unlabelled; its stand-ins are held-out simulated deep_urban "
        "drives restricted to GPS + Galileo (as the paper's estimator) and the real Berlin drive. The paper shows "
        "trajectories; here h_rmse and divergence against the reference quantify the same claim.",
        "- **Table VII** counts the share of candidate observations each gate excluded inside the smoother "
        "(the paper: the share each model classified NLOS).",
    ])


_SECTION_RENDERERS = {
    "## Data sets (Table I)": _sec_datasets,
    "## C/N0 of the data sets (Table IV)": _sec_cn0,
    "## NLOS classification in distribution: deep_urban (Table II)": _sec_table2,
    "## NLOS classification in distribution: urban (Table III)": _sec_table3,
    "## NLOS classification across data sets (Table V)": _sec_table5,
    "## Pseudorange error prediction (Fig. 5)": _sec_error,
    "## Ablations of the network (Table VI)": _sec_table6,
    "## Feature permutation importance (Fig. 6)": _sec_importance,
    "## State estimation with NLOS exclusion (Sec. IV-E, Table VII)": _sec_state_estimation,
    "## Acceptance: attn_lstm against passthrough": _sec_acceptance,
}


def render(ex: Experiments, fd: Findings, figs: FigureDir, *, command: str, commit: str, load_start,
           load_end) -> tuple[str, dict[str, str]]:
    """(the report's Markdown, heading -> error of each section that failed).

    The running time is not known yet: the text holds :data:`WALL_MIN`, :data:`WALL_S` and
    :data:`RENDER_S` where it goes. ``load_start`` / ``load_end``: ``os.getloadavg()`` or None.
    """
    body: dict[str, str] = {}
    errors = dict(fd.errors)
    for head, fn in _SECTION_RENDERERS.items():
        if head in fd.errors:
            body[head] = _na(fd.errors[head])
            continue
        try:
            body[head] = fn(ex, fd, figs)
        except Exception as err:  # a broken section says so; the others still report
            logger.debug("section %s failed:\n%s", head, traceback.format_exc())
            errors[head] = f"{type(err).__name__}: {err}"
            body[head] = _na(f"{type(err).__name__}: {err}")
    body["## Summary"] = _sec_summary(ex, fd, errors)
    body["## Running time"] = _sec_timing(ex, load_start, load_end)
    body["## How this differs from the paper"] = _sec_differences(ex)
    cfg = ex.cfg
    cores = os.cpu_count() or 1
    head = [
        "# Reproducing the paper's experiments (fgo-report)",
        "",
        f"Generated by `{command}` ({cfg.name} configuration) in **{WALL_MIN} min** wall time on "
        f"{cores} CPU cores with {min(ex.jobs, MAX_WORKERS, cores)} worker processes "
        f"({platform.processor() or platform.machine()}, Python {platform.python_version()}); "
        f"toolkit commit {commit}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.",
        "",
        "Paper: H. Zhang, Z. Wang, H. Vallery, *Learning-based NLOS Detection and Uncertainty Prediction of GNSS "
        "Observations with Transformer-Enhanced LSTM Network*, ITSC 2023. Every table shows this toolkit's numbers "
        "next to the paper's; the data are different (see the last section), so the comparison is of behaviour, "
        "not of digits.",
        "",
        "Data: HK → " + cfg.hk_train.describe() + " for training, " + cfg.hk_test.describe() + " for testing; "
        "AC → " + cfg.ac_train.describe() + " / " + cfg.ac_test.describe() + "; DUS (state estimation, out of "
        "distribution) → " + cfg.se.describe() + " and the real Berlin Potsdamer Platz drive (smartLoc).",
        "",
    ]
    parts = head
    for h in SECTIONS:
        parts += [h, "", body[h].rstrip(), ""]
    return "\n".join(parts), errors
