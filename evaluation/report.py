"""The paper's experiments as one reproducible Markdown report (what ``fgo-report`` does).

Data (paper → here):

- Hong Kong (HK, 39 % NLOS) → simulated ``deep_urban`` drives; Aachen (AC, 19 % NLOS) →
  simulated ``urban`` drives. Training and test drives are different simulator seeds (a
  different city and route each: split by drive), and the training itself validates on
  time blocks of the training drives (:func:`gate.train.time_block_split`). The seeds are
  named in :class:`ReportConfig` and printed in the report.
- Düsseldorf (DUS, unlabelled, out of distribution, GPS + Galileo) → held-out simulated
  ``deep_urban`` drives with GPS + Galileo only, and the real Berlin Potsdamer Platz drive
  (smartLoc, TU Chemnitz): its first 60 s with per-observation NLOS labels and, in the
  full run, the whole 284 s RINEX drive (no labels, with the reference trajectory).

Experiments: data-set statistics (Tables I, IV); NLOS classification in distribution
(Tables II, III) and across data sets (Table V, plus the real Berlin labels); pseudorange
error prediction (Fig. 5); ablations of the network (Table VI); feature permutation
importance (Fig. 6); NLOS exclusion in the smoother (Sec. IV-E): predicted NLOS ratios
(Table VII) and accuracy/divergence per gate with :mod:`evaluation.compare`.

Everything numeric comes from :mod:`gate.train` (training), :mod:`gate.evaluate`
(classification metrics, permutation importance) and :mod:`evaluation.compare` (smoother
runs); this module only schedules the work, on up to two worker processes, and writes the
tables next to the paper's numbers. A section whose inputs are missing (e.g. no real data)
says "not available: <reason>" instead of a number.
"""

from __future__ import annotations

import logging
import math
import os
import platform
import shutil
import subprocess
import tempfile
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from evaluation.compare import (MAX_JOBS, GateSpec, WorkerCrash, comparison_table_md, compare_many, entity_name,
                                parallel_map, worker_pool)
from plumbing.errors import FgoError, InputError
from plumbing.products import write_json

__all__ = [
    "DriveSet",
    "ReportConfig",
    "REPORT_PRODUCTS",
    "SECTIONS",
    "PAPER",
    "run_report",
    "paper_table_md",
    "default_shared_data",
]

logger = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[1]
BERLIN = "berlin_potsdamer_platz"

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

REPORT_PRODUCTS = ["report.md", "report.json"]

# --------------------------------------------------------------------------- the paper's numbers


def _pm(lp, lr, lf, np_, nr, nf, acc):
    return {"los_precision": lp, "los_recall": lr, "los_f1": lf, "nlos_precision": np_, "nlos_recall": nr,
            "nlos_f1": nf, "accuracy": acc}


#: Numbers transcribed from the paper (Zhang, Wang, Vallery, ITSC 2023), by table.
PAPER: dict[str, Any] = {
    "table1": {  # duration s, n_avg, n_max, sigma_max m, R_LOS %, R_NLOS %
        "HK": (10573, 17, 25, 1058.13, 60.62, 39.38), "AC": (2366, 6, 8, 640.32, 81.13, 18.87),
        "DUS": (810, 7, 11, 355.74, None, None)},
    "table2": {"svm": _pm(.87, .86, .86, .72, .74, .73, .82), "xgboost": _pm(.90, .88, .89, .77, .80, .78, .85),
               "lstm": _pm(.80, .96, .87, .85, .51, .64, .81), "attn_lstm": _pm(.90, .91, .90, .80, .79, .80, .87)},
    "table3": {"svm": _pm(.80, 1.00, .89, .39, .01, .01, .80), "svm_balanced": _pm(.91, .72, .80, .38, .70, .49, .72),
               "xgboost": _pm(.86, .88, .87, .47, .42, .45, .79), "lstm": _pm(.86, .83, .84, .40, .47, .43, .76),
               "attn_lstm": _pm(.86, .90, .88, .51, .42, .46, .81)},
    "table4": {"HK": (49.0, 7.0, 34.0), "AC": (57.0, 22.0, 49.0)},
    "table5": {"svm": _pm(.88, .82, .85, .42, .54, .47, .77), "xgboost": _pm(.87, .74, .80, .32, .54, .40, .70),
               "lstm": _pm(.86, .81, .84, .35, .45, .39, .74), "attn_lstm": _pm(.89, .79, .84, .40, .60, .48, .75)},
    "table6": {"no_attention": _pm(.83, .91, .87, .76, .63, .69, .82),
               "no_bilstm": _pm(.81, .91, .86, .76, .57, .65, .80)},
    "table7": {"svm": (64.83, 35.17), "xgboost": (58.68, 41.32), "lstm": (76.74, 23.26), "attn_lstm": (74.76, 25.24)},
    "error_mae_m": {"lstm": 6.53, "attn_lstm": 5.68},
}

#: Model names as the paper writes them.
PAPER_NAMES = {"svm": "SVM", "svm_balanced": "SVM*", "xgboost": "XGBoost", "lstm": "DL [Zhang 2021] (lstm)",
               "attn_lstm": "DL (ours) (attn_lstm)", "no_attention": "w/o Att. Mecha.", "no_bilstm": "w/o BiLSTM"}

# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class DriveSet:
    """Simulated drives of one preset: one log per seed."""

    preset: str
    seeds: tuple[int, ...]
    duration_s: float
    rate_hz: float = 1.0
    systems: tuple[str, ...] | None = None  # None: the simulator's default (GPS, GLONASS, Galileo, BeiDou)

    def path(self, logs_dir: Path, seed: int) -> Path:
        sys_ = "" if self.systems is None else "_" + "".join(self.systems)
        return Path(logs_dir) / f"{self.preset}_s{seed}_{self.duration_s:g}s_{self.rate_hz:g}hz{sys_}.mcap"

    def paths(self, logs_dir: Path) -> list[Path]:
        return [self.path(logs_dir, s) for s in self.seeds]

    def describe(self) -> str:
        sys_ = "all constellations" if self.systems is None else "+".join(self.systems)
        return (f"`{self.preset}`, seeds {', '.join(map(str, self.seeds))}, {self.duration_s:g} s each at "
                f"{self.rate_hz:g} Hz, {sys_}")


@dataclass(frozen=True)
class ReportConfig:
    """What the report runs. ``full_config()`` is the documented experiment, ``quick_config()``
    the CI variant (short drives, few training epochs, small classical models)."""

    name: str
    hk_train: DriveSet
    hk_test: DriveSet
    ac_train: DriveSet
    ac_test: DriveSet
    se: DriveSet
    net_params: dict = field(default_factory=dict)
    svm_params: dict = field(default_factory=dict)
    xgb_params: dict = field(default_factory=dict)
    feature_steps: int = 5
    feature_step_s: float = 1.0
    train_seed: int = 0
    val_fraction: float = 0.15
    val_block_s: float = 60.0
    importance_repeats: int = 3
    importance_max_epochs: int = 600
    berlin_drive: bool = True

    def __post_init__(self) -> None:
        train = {(d.preset, s) for d in (self.hk_train, self.ac_train) for s in d.seeds}
        test = {(d.preset, s) for d in (self.hk_test, self.ac_test, self.se) for s in d.seeds}
        if train & test:
            raise InputError(f"training and test drives overlap: {sorted(train & test)}")

    @staticmethod
    def full_config() -> "ReportConfig":
        return ReportConfig(
            name="full",
            hk_train=DriveSet("deep_urban", (101, 102, 103, 104, 105, 106), 600.0),
            hk_test=DriveSet("deep_urban", (201, 202), 600.0),
            ac_train=DriveSet("urban", (301, 302, 303, 304, 305, 306), 600.0),
            ac_test=DriveSet("urban", (401, 402), 600.0),
            se=DriveSet("deep_urban", (501, 502, 503), 300.0, systems=("G", "E")),
            net_params={"epochs": 20, "batch_size": 64},
            svm_params={}, xgb_params={"n_estimators": 200, "learning_rate": 1.0},
            importance_repeats=3, importance_max_epochs=600, berlin_drive=True)

    @staticmethod
    def quick_config() -> "ReportConfig":
        return ReportConfig(
            name="quick",
            hk_train=DriveSet("deep_urban", (101, 102), 90.0),
            hk_test=DriveSet("deep_urban", (201,), 90.0),
            ac_train=DriveSet("urban", (301, 302), 90.0),
            ac_test=DriveSet("urban", (401,), 90.0),
            se=DriveSet("deep_urban", (501,), 60.0, systems=("G", "E")),
            net_params={"epochs": 6, "batch_size": 8, "hidden_size": 16, "mlp_hidden": 32},
            svm_params={"max_train_samples": 1500, "calibration_samples": 400},
            xgb_params={"n_estimators": 20, "learning_rate": 1.0},
            val_block_s=30.0, importance_repeats=1, importance_max_epochs=60, berlin_drive=False)

    def to_dict(self) -> dict:
        return asdict(self)


def default_shared_data() -> Path:
    """``$FGO_SHARED_DATA`` or ``../shared/data`` next to the repository."""
    env = os.environ.get("FGO_SHARED_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


# --------------------------------------------------------------------------- worker jobs

def _simulate_item(preset: str, seed: int, duration_s: float, rate_hz: float, systems, path: str) -> dict:
    from gnss_io.log import write_log
    from gnss_io.sim.scenario import SimConfig, simulate

    t0 = time.perf_counter()
    kw = {} if systems is None else {"systems": tuple(systems)}
    res = simulate(SimConfig(preset=preset, duration_s=duration_s, seed=seed, rate_hz=rate_hz, **kw))
    write_log(Path(path), res.log, force=True)
    return {"path": path, "seconds": time.perf_counter() - t0}


def _train_item(key: str, kind: str, params: dict, paths: Sequence[str], steps: int, step_s: float, cache_dir: str,
                model_path: str, seed: int, val_fraction: float, val_block_s: float) -> dict:
    try:
        from gate.features import FeatureConfig, load_feature_sets
        from gate.learned import save_model
        from gate.train import train_model

        fs = load_feature_sets([Path(p) for p in paths], FeatureConfig(n_steps=steps, step_s=step_s),
                               cache_dir=Path(cache_dir), require_labels=True)
        model, rep = train_model(kind, fs, params=params, seed=seed, val_fraction=val_fraction,
                                 val_block_s=val_block_s)
        save_model(model, Path(model_path), force=True)
        return {"key": key, "kind": kind, "params": {k: v for k, v in params.items()}, "path": model_path,
                "seconds": rep.seconds, "n_train_obs": rep.n_train_obs, "n_val_obs": rep.n_val_obs,
                "train_nlos_fraction": rep.train_nlos_fraction, "validation": rep.validation,
                "val_metrics": rep.val_metrics}
    except Exception as err:  # one failed model must not sink the report: its rows say why
        logger.debug("training %s failed:\n%s", key, traceback.format_exc())
        return {"key": key, "kind": kind, "error": f"{type(err).__name__}: {err}"}


def _evaluate_item(model_path: str, fs):
    try:
        from gate.evaluate import evaluate_model
        from gate.learned import load_model

        return evaluate_model(load_model(model_path), fs)
    except Exception as err:
        return f"{type(err).__name__}: {err}"


def _importance_item(model_path: str, fs, repeats: int, seed: int) -> dict:
    try:
        from gate.evaluate import permutation_importance
        from gate.learned import load_model

        return {"importance": permutation_importance(load_model(model_path), fs, n_repeats=repeats, seed=seed)}
    except Exception as err:
        return {"error": f"{type(err).__name__}: {err}"}


# --------------------------------------------------------------------------- formatting

def _f(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{float(v):.{digits}f}"


def paper_table_md(rows: Sequence[tuple[str, dict | str, dict | None]]) -> str:
    """The paper's metrics-table layout, ours next to the paper's.

    ``rows``: (model name, our metrics from :func:`gate.evaluate.classification_metrics`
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


# --------------------------------------------------------------------------- the report

@dataclass
class _State:
    """Everything the sections need; filled step by step (mutable on purpose: a work list)."""

    cfg: ReportConfig
    out: Path
    fig_dir: Path
    work: Path
    logs_dir: Path
    cache_dir: Path
    models_dir: Path
    shared: Path
    jobs: int
    results: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    features: dict = field(default_factory=dict)     # dataset -> FeatureSet
    feature_errors: dict = field(default_factory=dict)
    models: dict = field(default_factory=dict)       # key -> training info (path or error)
    evals: dict = field(default_factory=dict)        # (model key, dataset) -> EvalResult or error str
    comparisons: dict = field(default_factory=dict)  # log name -> Comparison
    logs: dict = field(default_factory=dict)         # log name -> (path, GnssLog) for compare
    unavailable: dict = field(default_factory=dict)  # dataset/log -> reason
    commit: str = ""                                 # toolkit commit when the run started
    figures: list = field(default_factory=list)

    def fig(self, name: str) -> Path:
        p = self.fig_dir / f"report_{name}.png"
        self.figures.append(p)
        return p

    def rel(self, p: Path) -> str:
        return os.path.relpath(p, self.out)


HK_MODELS = ("svm", "xgboost", "lstm", "attn_lstm")
AC_MODELS = ("svm", "svm_balanced", "xgboost", "lstm", "attn_lstm")
ABLATIONS = ("no_attention", "no_bilstm")


def _model_jobs(st: _State) -> list[tuple]:
    cfg = st.cfg
    net = dict(cfg.net_params, n_threads=1)
    base = {"svm": ("svm", dict(cfg.svm_params)), "svm_balanced": ("svm", dict(cfg.svm_params, balanced=True)),
            "xgboost": ("xgboost", dict(cfg.xgb_params, n_jobs=1)), "lstm": ("lstm", dict(net)),
            "attn_lstm": ("attn_lstm", dict(net)), "no_attention": ("attn_lstm", dict(net, attention=False)),
            "no_bilstm": ("attn_lstm", dict(net, bilstm=False))}
    jobs = []
    for ds, names, drives in (("hk", HK_MODELS + ABLATIONS, cfg.hk_train), ("ac", AC_MODELS, cfg.ac_train)):
        if ds in st.feature_errors:
            for n in names:
                st.models[f"{ds}_{n}"] = {"key": f"{ds}_{n}", "error": st.feature_errors[ds]}
            continue
        for n in names:
            kind, params = base[n]
            key = f"{ds}_{n}"
            jobs.append((key, kind, params, [str(p) for p in drives.paths(st.logs_dir)], cfg.feature_steps,
                         cfg.feature_step_s, str(st.cache_dir), str(st.models_dir / f"{key}.npz"), cfg.train_seed,
                         cfg.val_fraction, cfg.val_block_s))
    # longest first, so the two workers finish together
    cost = {"lstm": 0, "attn_lstm": 1, "xgboost": 2, "svm": 3}
    jobs.sort(key=lambda j: cost.get(j[1], 9))
    return jobs


def run_report(cfg: ReportConfig, out_dir: Path, *, work_dir: Path | None = None, keep_work: bool = False,
               shared_data: Path | None = None, jobs: int = MAX_JOBS, command: str = "fgo-report",
               progress: Callable[[str], None] | None = None) -> Path:
    """Run every experiment of ``cfg`` and write ``report.md``, ``report.json`` and
    ``figures/report_*.png`` to ``out_dir`` (which must exist). Returns the report path.

    ``work_dir`` keeps the simulated logs, the feature cache and the trained models (default:
    a temporary folder, removed at the end unless ``keep_work``).
    """
    t_start = time.perf_counter()
    load_start = _loadavg()
    commit = _git_commit()  # now: the run itself writes into out_dir, which may be a tracked docs/
    say = progress or (lambda msg: logger.info("%s", msg))
    out = Path(out_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    tmp = None
    if work_dir is None:
        tmp = Path(tempfile.mkdtemp(prefix="fgo_report_"))
        work = tmp
    else:
        work = Path(work_dir)
        work.mkdir(parents=True, exist_ok=True)
    st = _State(cfg=cfg, out=out, fig_dir=fig_dir, work=work, logs_dir=work / "logs", cache_dir=work / "cache",
                models_dir=work / "models", shared=Path(shared_data) if shared_data else default_shared_data(),
                jobs=jobs, commit=commit)
    for d in (st.logs_dir, st.cache_dir, st.models_dir):
        d.mkdir(parents=True, exist_ok=True)
    try:
        with worker_pool(jobs) as pool:
            _step(st, "simulate", say, lambda: _simulate(st, pool))
            _step(st, "real data", say, lambda: _real_data(st))
            _step(st, "features", say, lambda: _features(st))
            _step(st, "training", say, lambda: _train(st, pool, say))
            _step(st, "evaluation", say, lambda: _evaluate(st, pool))
            _step(st, "importance", say, lambda: _importance(st, pool))
            _step(st, "state estimation", say, lambda: _state_estimation(st, pool, say))
        t_render = time.perf_counter()
        md = _render(st, command, load_start, _loadavg())
        st.timings["tables and figures"] = time.perf_counter() - t_render
        wall = time.perf_counter() - t_start
        st.timings["total"] = wall
        # the running time is known only now: the rendered text carries placeholders for it
        md = (md.replace(_WALL_MIN, f"{wall / 60:.1f}").replace(_WALL_S, f"{wall:.1f}")
              .replace(_RENDER_S, f"{st.timings['tables and figures']:.1f}"))
        (out / "report.md").write_text(md)
        made = {p.resolve() for p in st.figures}
        for old_fig in fig_dir.glob("report_*.png"):  # figures of an earlier report this one replaces
            if old_fig.resolve() not in made:
                old_fig.unlink()
        write_json(out / "report.json", {"command": command, "config": cfg.to_dict(), "wall_s": wall,
                                         "timings_s": st.timings, **st.results})
    finally:
        if tmp is not None and not keep_work:
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp is not None:
            say(f"work folder kept: {tmp}")
    return out / "report.md"


def _loadavg() -> tuple[float, float, float] | None:
    try:
        return os.getloadavg()
    except OSError:
        return None


def _step(st: _State, name: str, say, fn) -> None:
    say(f"{name} ...")
    t0 = time.perf_counter()
    fn()
    st.timings[name] = time.perf_counter() - t0
    say(f"{name}: {st.timings[name]:.1f} s")


# --------------------------------------------------------------------------- steps

def _simulate(st: _State, pool) -> None:
    cfg = st.cfg
    items = []
    for d in (cfg.hk_train, cfg.hk_test, cfg.ac_train, cfg.ac_test, cfg.se):
        for s in d.seeds:
            p = d.path(st.logs_dir, s)
            if not p.is_file():  # a kept work folder: the same seed gives the same file
                items.append((d.preset, s, d.duration_s, d.rate_hz, d.systems, str(p)))
    res = parallel_map(_simulate_item, items, jobs=st.jobs, pool=pool)
    crashed = [it[-1] for it, r in zip(items, res) if isinstance(r, WorkerCrash)]
    if crashed:
        reason = next(r.reason for r in res if isinstance(r, WorkerCrash))
        raise FgoError(f"simulation of {', '.join(crashed)} failed: {reason}")
    st.results["simulation_s"] = sum(r["seconds"] for r in res)


def _real_data(st: _State) -> None:
    from gnss_io.convert import SideInputs, from_rinex, from_smartloc
    from gnss_io.log import write_log

    d = st.shared / BERLIN
    nav = [d / "brdc1580.16n", d / "brdc1580.16g"]
    csv = d / "nlos_labels_rxm_rawx_first60s.csv"
    if not csv.is_file():
        st.unavailable["berlin_labels"] = f"real data not found ({csv})"
    else:
        try:
            p = st.logs_dir / "berlin_labels.mcap"
            write_log(p, from_smartloc(csv, nav), force=True)
        except FgoError as err:
            st.unavailable["berlin_labels"] = str(err)
    if not st.cfg.berlin_drive:
        st.unavailable["berlin_drive"] = "skipped in --quick"
        return
    obs = d / "Berlin_Potsdamer_Platz.obs"
    if not obs.is_file():
        st.unavailable["berlin_drive"] = f"real data not found ({obs})"
        return
    try:
        side = SideInputs(truth=d / "ground_truth_librsf.txt", truth_time_offset_s=126641.7,
                          odometry=d / "librsf_input_preprocessed.txt")
        write_log(st.logs_dir / "berlin_drive.mcap", from_rinex(obs, nav, side), force=True)
    except FgoError as err:
        st.unavailable["berlin_drive"] = str(err)


def _features(st: _State) -> None:
    from gate.features import FeatureConfig, load_feature_sets

    cfg = st.cfg
    fc = FeatureConfig(n_steps=cfg.feature_steps, step_s=cfg.feature_step_s)
    sets = {"hk": cfg.hk_train.paths(st.logs_dir), "hk_test": cfg.hk_test.paths(st.logs_dir),
            "ac": cfg.ac_train.paths(st.logs_dir), "ac_test": cfg.ac_test.paths(st.logs_dir),
            "se": cfg.se.paths(st.logs_dir)}
    if "berlin_labels" not in st.unavailable:
        sets["berlin"] = [st.logs_dir / "berlin_labels.mcap"]
    for name, paths in sets.items():
        try:
            st.features[name] = load_feature_sets(paths, fc, cache_dir=st.cache_dir, require_labels=True)
        except FgoError as err:
            st.feature_errors[name] = str(err)
    if "berlin_labels" in st.unavailable:
        st.feature_errors["berlin"] = st.unavailable["berlin_labels"]


def _train(st: _State, pool, say) -> None:
    jobs = _model_jobs(st)

    def as_info(i: int, r) -> dict:
        return {"key": jobs[i][0], "kind": jobs[i][1], "error": r.reason} if isinstance(r, WorkerCrash) else r

    def done(i: int, r) -> None:
        r = as_info(i, r)
        msg = f"error: {r['error']}" if "error" in r else f"{r['seconds']:.1f} s"
        say(f"  trained {r['key']} ({msg})")

    res = parallel_map(_train_item, jobs, jobs=st.jobs, pool=pool, on_done=done)
    for i, r in enumerate(res):
        r = as_info(i, r)
        st.models[r["key"]] = r
    st.results["models"] = {k: {kk: vv for kk, vv in v.items() if kk != "path"} for k, v in st.models.items()}


def _eval(st: _State, key: str, ds: str):
    """EvalResult of model ``key`` on data set ``ds`` (from :func:`_evaluate`), or a reason string."""
    return st.evals.get((key, ds), f"model {key} was not evaluated on {ds}")


def _metrics(st: _State, key: str, ds: str) -> dict | str:
    r = _eval(st, key, ds)
    return r if isinstance(r, str) else r.metrics


_EVAL_PLAN = {"table2": [(f"hk_{m}", "hk_test") for m in HK_MODELS],
              "table3": [(f"ac_{m}", "ac_test") for m in AC_MODELS],
              "table5": [(f"hk_{m}", "ac_test") for m in HK_MODELS],
              "table5_berlin_hk": [(f"hk_{m}", "berlin") for m in HK_MODELS],
              "table5_berlin_ac": [(f"ac_{m}", "berlin") for m in AC_MODELS],
              "table6": [(f"hk_{m}", "hk_test") for m in ("attn_lstm",) + ABLATIONS]}


def _evaluate(st: _State, pool) -> None:
    pairs = list(dict.fromkeys(p for ps in _EVAL_PLAN.values() for p in ps))
    items, todo = [], []
    for key, ds in pairs:
        info = st.models.get(key, {"error": "not trained"})
        if "error" in info:
            st.evals[(key, ds)] = f"training failed: {info['error']}" if key in st.models else "not trained"
        elif ds in st.feature_errors:
            st.evals[(key, ds)] = st.feature_errors[ds]
        else:
            items.append((info["path"], st.features[ds]))
            todo.append((key, ds))
    for k, r in zip(todo, parallel_map(_evaluate_item, items, jobs=st.jobs, pool=pool)):
        st.evals[k] = r.reason if isinstance(r, WorkerCrash) else r
    st.results["classification"] = {table: {key: _metrics(st, key, ds) for key, ds in ps}
                                    for table, ps in _EVAL_PLAN.items()}


def _group_subset(fs, max_epochs: int, seed: int):
    groups = np.unique(fs.group[fs.labelled])
    if groups.size <= max_epochs:
        return fs.select(fs.labelled)
    rng = np.random.default_rng(seed)
    keep = rng.choice(groups, max_epochs, replace=False)
    return fs.select(fs.labelled & np.isin(fs.group, keep))


def _importance(st: _State, pool) -> None:
    if "hk_test" in st.feature_errors:
        st.results["importance"] = {"error": st.feature_errors["hk_test"]}
        return
    sub = _group_subset(st.features["hk_test"], st.cfg.importance_max_epochs, st.cfg.train_seed)
    items, keys = [], []
    for m in HK_MODELS:
        info = st.models.get(f"hk_{m}", {})
        if "path" in info:
            items.append((info["path"], sub, st.cfg.importance_repeats, st.cfg.train_seed))
            keys.append(m)
    res = parallel_map(_importance_item, items, jobs=st.jobs, pool=pool)
    st.results["importance"] = {k: {"error": r.reason} if isinstance(r, WorkerCrash) else r for k, r in zip(keys, res)}
    st.results["importance_n_obs"] = len(sub)


def _state_estimation(st: _State, pool, say) -> None:
    from gate.learned import MODEL_KINDS, SHIPPED_MODEL_DIR
    from gnss_io.log import read_log

    logs: dict[str, tuple[str, Any]] = {}
    for s in st.cfg.se.seeds:
        p = st.cfg.se.path(st.logs_dir, s)
        logs[f"deep_urban_GE_s{s}"] = (str(p), read_log(p))
    for name in ("berlin_labels", "berlin_drive"):
        if name not in st.unavailable:
            p = st.logs_dir / f"{name}.mcap"
            logs[name] = (str(p), read_log(p))
    specs = [GateSpec("passthrough"), GateSpec("raim")]
    for m in HK_MODELS:
        info = st.models.get(f"hk_{m}", {})
        if "path" in info:
            specs.append(GateSpec(m, (("model", Path(info["path"])),), m))
    shipped = [k for k in MODEL_KINDS if (SHIPPED_MODEL_DIR / f"{k}.npz").is_file()]
    st.results["shipped_models"] = shipped
    for k in shipped:
        specs.append(GateSpec(k, (), f"{k} (shipped)"))
    plan = {}
    for name, (path, log) in logs.items():
        has_labels = log.labels is not None and len(log.labels) > 0
        plan[name] = (log, specs + ([GateSpec("oracle")] if has_labels else []), path)
    st.logs = logs

    def done(name: str, run) -> None:
        s = run.summary
        say(f"  {name}: {run.key} h_rmse {_f(s.get('h_rmse_m'))} m, diverged {s.get('diverged')}")

    st.comparisons = compare_many(plan, jobs=st.jobs, pool=pool, on_done=done)
    st.results["state_estimation"] = {name: c.summaries() for name, c in st.comparisons.items()}


# --------------------------------------------------------------------------- rendering

_WALL_MIN, _WALL_S, _RENDER_S = "\x00wall_min\x00", "\x00wall_s\x00", "\x00render_s\x00"


def _render(st: _State, command: str, load_start, load_end) -> str:
    sections = {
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
    body: dict[str, str] = {}
    errors = {}
    for head, fn in sections.items():
        try:
            body[head] = fn(st)
        except Exception as err:  # a broken section says so; the others still report
            logger.debug("section %s failed:\n%s", head, traceback.format_exc())
            errors[head] = f"{type(err).__name__}: {err}"
            body[head] = _na(f"{type(err).__name__}: {err}")
    st.results["section_errors"] = errors
    body["## Summary"] = _sec_summary(st)
    body["## Running time"] = _sec_timing(st, load_start, load_end)
    body["## How this differs from the paper"] = _sec_differences(st)
    cfg = st.cfg
    cores = os.cpu_count() or 1
    head = [
        "# Reproducing the paper's experiments (fgo-report)",
        "",
        f"Generated by `{command}` ({cfg.name} configuration) in **{_WALL_MIN} min** wall time on "
        f"{cores} CPU cores with {min(st.jobs, MAX_JOBS, cores)} worker processes "
        f"({platform.processor() or platform.machine()}, Python {platform.python_version()}); "
        f"toolkit commit {st.commit or _git_commit()}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.",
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
    return "\n".join(parts)


def _git_commit() -> str:
    try:
        r = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                           text=True, timeout=5)
        if r.returncode == 0 and r.stdout.strip():
            dirty = subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=5).stdout.strip()
            return f"`{r.stdout.strip()}`" + (" (with uncommitted changes)" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return "unknown"


def _dataset_stats(fs) -> dict:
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
    return {"duration_s": dur, "n_avg_sat": float(counts.mean()) if counts.size else float("nan"),
            "n_max_sat": int(counts.max()) if counts.size else 0,
            "sigma_max_m": float(err.max()) if err.size else None,
            "r_los_pct": 100.0 * float(np.mean(fs.nlos[lab] == 0)) if lab.any() else None,
            "r_nlos_pct": 100.0 * float(np.mean(fs.nlos[lab] == 1)) if lab.any() else None,
            "n_obs": int(len(fs)), "n_labelled": int(lab.sum()),
            "cn0_max_dbhz": float(cn0.max()) if cn0.size else None,
            "cn0_min_dbhz": float(cn0.min()) if cn0.size else None,
            "cn0_avg_dbhz": float(cn0.mean()) if cn0.size else None}


_DS_NAMES = {"hk": "deep_urban train (HK-like)", "hk_test": "deep_urban test (HK-like)",
             "ac": "urban train (AC-like)", "ac_test": "urban test (AC-like)",
             "se": "deep_urban GPS+Galileo, state estimation (DUS-like)", "berlin": "Berlin smartLoc labels (real)"}


def _sec_datasets(st: _State) -> str:
    rows = []
    stats = {}
    for ds, name in _DS_NAMES.items():
        if ds in st.feature_errors:
            rows.append([name] + [_na(st.feature_errors[ds]).strip()] + [""] * 5)
            continue
        s = _dataset_stats(st.features[ds])
        stats[ds] = s
        rows.append([name, f"{s['duration_s']:.0f}", f"{s['n_avg_sat']:.1f}", str(s["n_max_sat"]),
                     _f(s["sigma_max_m"]), _f(s["r_los_pct"]), _f(s["r_nlos_pct"])])
    for k, v in PAPER["table1"].items():
        rows.append([f"paper: {k}", str(v[0]), str(v[1]), str(v[2]), _f(v[3]), _f(v[4]), _f(v[5])])
    st.results["datasets"] = stats
    return ("Candidate observations the gates are asked about (one signal per satellite with an ephemeris, above "
            "the 10° mask, epochs whose single-point fix solved); n sat per epoch; σ max: largest labelled "
            "pseudorange error magnitude (the simulator's truth; smartLoc has none); R: label shares.\n\n"
            + _md_table(["Dataset", "Duration s", "n_avg sat", "n_max sat", "σ_max^ρ m", "R_LOS %", "R_NLOS %"],
                        rows))


def _sec_cn0(st: _State) -> str:
    rows = []
    for ds, name in _DS_NAMES.items():
        s = st.results.get("datasets", {}).get(ds)
        if s is None:
            continue
        rows.append([name, _f(s["cn0_max_dbhz"], 1), _f(s["cn0_min_dbhz"], 1), _f(s["cn0_avg_dbhz"], 1)])
    for k, v in PAPER["table4"].items():
        rows.append([f"paper: {k}", _f(v[0], 1), _f(v[1], 1), _f(v[2], 1)])
    return _md_table(["Dataset", "max C/N0 dB-Hz", "min C/N0 dB-Hz", "avg C/N0 dB-Hz"], rows)


def _classification_section(st: _State, table: str, names: Sequence[str], prefix: str, paper_key: str | None,
                            fig: str, title: str) -> str:
    res = st.results["classification"][table]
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

        path = plot_paper_comparison(bars, st.fig(fig), title=title)
        text += f"\n![{title}]({st.rel(path)})\n"
    return text


def _train_note(st: _State, prefix: str) -> str:
    bits = []
    for k, v in st.models.items():
        if k.startswith(prefix + "_") and "seconds" in v:
            bits.append(f"{k[len(prefix) + 1:]} {v['seconds']:.0f} s")
    if not bits:
        return ""
    info = next(v for k, v in st.models.items() if k.startswith(prefix + "_") and "seconds" in v)
    return (f"Training: {info['n_train_obs']} labelled observations ({100 * info['train_nlos_fraction']:.1f} % NLOS), "
            f"validation {info['validation']}; training time per model: {', '.join(bits)}.\n\n")


def _sec_table2(st: _State) -> str:
    return (_train_note(st, "hk") + "Trained on the deep_urban training drives, tested on the deep_urban test drives "
            "(different seeds: another city and route). Paper: Table II (HK→HK).\n\n"
            + _classification_section(st, "table2", HK_MODELS, "hk", "table2", "table2",
                                      "deep_urban → deep_urban vs paper Table II (NLOS class)"))


def _sec_table3(st: _State) -> str:
    return (_train_note(st, "ac") + "Trained on the urban training drives, tested on the urban test drives; SVM* "
            "trains on equally many LOS and NLOS observations. Paper: Table III (AC→AC).\n\n"
            + _classification_section(st, "table3", AC_MODELS, "ac", "table3", "table3",
                                      "urban → urban vs paper Table III (NLOS class)"))


def _sec_table5(st: _State) -> str:
    text = ("Trained on deep_urban (HK-like), tested on urban (AC-like). Paper: Table V (HK→AC).\n\n"
            + _classification_section(st, "table5", HK_MODELS, "hk", "table5", "table5",
                                      "deep_urban → urban vs paper Table V (NLOS class)"))
    text += ("\n**Real data: the Berlin smartLoc labels** (first 60 s of the drive; the label is NLOS when a "
             "geodetic receiver on the same car did not track the satellite). No paper counterpart.\n\n")
    if "berlin" in st.feature_errors:
        return text + _na(st.feature_errors["berlin"])
    res = st.results["classification"]
    text += "Models trained on deep_urban (simulated) → Berlin (real):\n\n"
    text += paper_table_md([(PAPER_NAMES.get(m, m), res["table5_berlin_hk"][f"hk_{m}"], None) for m in HK_MODELS])
    text += "\nModels trained on urban (simulated) → Berlin (real):\n\n"
    text += paper_table_md([(PAPER_NAMES.get(m, m), res["table5_berlin_ac"][f"ac_{m}"], None) for m in AC_MODELS])
    return text


def _sec_error(st: _State) -> str:
    from evaluation.plots import plot_error_prediction

    rows, series = [], []
    for m in ("lstm", "attn_lstm"):
        r = _eval(st, f"hk_{m}", "hk_test")
        if isinstance(r, str):
            rows.append([PAPER_NAMES[m], _na(r).strip(), _f(PAPER["error_mae_m"][m])])
            continue
        rows.append([PAPER_NAMES[m], _f(r.metrics["error_mae_m"]), _f(PAPER["error_mae_m"][m])])
        if r.error_m is not None:
            series.append((m, st.features["hk_test"].pr_error_m, r.error_m))
    text = ("Mean absolute difference between predicted and labelled pseudorange error over the labelled "
            "deep_urban test observations (the simulator's true error, both classes). Only the networks predict "
            "errors.\n\n" + _md_table(["Model", "MAE m (this toolkit)", "MAE m (paper)"], rows))
    if series:
        p = plot_error_prediction(series, st.fig("error_prediction"),
                                  title="predicted vs labelled pseudorange error, deep_urban test")
        text += f"\n![pseudorange error prediction]({st.rel(p)})\n"
    st.results["error_prediction"] = {r[0]: r[1] for r in rows}
    return text


def _sec_table6(st: _State) -> str:
    res = st.results["classification"]["table6"]
    rows = [(PAPER_NAMES["attn_lstm"] + ", full", res["hk_attn_lstm"], PAPER["table2"]["attn_lstm"])]
    rows += [(PAPER_NAMES[m], res[f"hk_{m}"], PAPER["table6"][m]) for m in ABLATIONS]
    return ("attn_lstm trained like Table II without the cross-satellite attention (w/o Att. Mecha.) or with a "
            "unidirectional LSTM header (w/o BiLSTM); the full network's row repeats Table II (its paper numbers are "
            "Table II's).\n\n" + paper_table_md(rows))


def _sec_importance(st: _State) -> str:
    from gate.features import FEATURE_NAMES

    from evaluation.plots import plot_importance_grouped

    imp = st.results.get("importance", {})
    if "error" in imp:
        return _na(imp["error"])
    ok = {m: r["importance"] for m, r in imp.items() if isinstance(r, dict) and "importance" in r}
    rows = []
    for m in HK_MODELS:
        r = imp.get(m)
        if r is None:
            info = st.models.get(f"hk_{m}", {})
            rows.append([m, _na(info.get("error", "not trained")).strip()] + [""] * (len(FEATURE_NAMES) - 1))
        elif "error" in r:
            rows.append([m, _na(r["error"]).strip()] + [""] * (len(FEATURE_NAMES) - 1))
        else:
            rows.append([m] + [f"{r['importance'][f]['mean']:.3f} ± {r['importance'][f]['std']:.3f}"
                               for f in FEATURE_NAMES])
    text = (f"Drop of balanced accuracy when one feature is shuffled across observations "
            f"(`gate.evaluate.permutation_importance`, {st.cfg.importance_repeats} shuffles, "
            f"{st.results.get('importance_n_obs', 0)} labelled deep_urban test observations of whole epochs). "
            "The paper (Fig. 6) finds the classical models leaning on elevation and C/N0 and the networks "
            "weighting all features more evenly.\n\n" + _md_table(["Model", *FEATURE_NAMES], rows))
    if ok:
        p = plot_importance_grouped(ok, st.fig("importance"), title="feature permutation importance, deep_urban test")
        text += f"\n![feature permutation importance]({st.rel(p)})\n"
    spread = {m: float(np.std([v["mean"] for v in r.values()]) / (np.mean([abs(v["mean"]) for v in r.values()]) + 1e-12))
              for m, r in ok.items()}
    st.results["importance_spread"] = spread
    if spread:
        text += ("\nUnevenness (std / mean of the five drops; higher = leans on fewer features): "
                 + ", ".join(f"{m} {v:.2f}" for m, v in spread.items()) + ".\n")
    return text


_SE_NAMES = {"berlin_labels": "Berlin smartLoc, first 60 s (real, labelled)",
             "berlin_drive": "Berlin Potsdamer Platz, whole drive (real, unlabelled, RINEX + odometry)"}


def _se_name(name: str) -> str:
    return _SE_NAMES.get(name, f"simulated {name.replace('_GE_s', ' GPS+Galileo, seed ')}")


def _sec_state_estimation(st: _State) -> str:
    from evaluation.plots import plot_error_cdf, plot_error_over_time

    if not st.comparisons:
        return _na("no state-estimation run")
    text = ["The gates in the smoother (`fgo-run` defaults: fixed-lag ISAM2, pseudorange + Doppler + IMU, "
            "odometry where the log has it): learned gates use the models trained on deep_urban (Table II); "
            "`(shipped)` rows use `gate/models/*.npz`. Observations a gate classifies NLOS are not used.", ""]
    # Table VII: predicted ratios
    rows = []
    r7: dict = {}
    labels = [k for k in HK_MODELS]
    for m in labels:
        row = [PAPER_NAMES[m]]
        for name, comp in st.comparisons.items():
            try:
                s = comp.run(m).summary
                frac = s["excluded_fraction"]
                row += [f"{100 * (1 - frac):.2f}", f"{100 * frac:.2f}"]
                r7.setdefault(m, {})[name] = frac
            except KeyError:
                row += ["—", "—"]
        p = PAPER["table7"][m]
        row += [f"{p[0]:.2f}", f"{p[1]:.2f}"]
        rows.append(row)
    truth_row = ["labels (truth)"]
    for name, comp in st.comparisons.items():
        g = comp.runs[0]
        lab = g.nlos_label
        if np.any(lab >= 0):
            frac = float(np.mean(lab[lab >= 0] == 1))
            truth_row += [f"{100 * (1 - frac):.2f}", f"{100 * frac:.2f}"]
        else:
            truth_row += ["—", "—"]
    truth_row += ["—", "—"]
    rows.append(truth_row)
    head = ["Model"]
    for name in st.comparisons:
        head += [f"{name} R̂_LOS %", f"{name} R̂_NLOS %"]
    head += ["paper DUS R̂_LOS %", "paper DUS R̂_NLOS %"]
    text += ["**Table VII: predicted LOS/NLOS ratios** of the candidate observations in the smoother, per log "
             "(paper: Düsseldorf, models pre-trained on HK and AC).", "", _md_table(head, rows)]
    st.results["table7"] = r7
    for name, comp in st.comparisons.items():
        text += [f"**{_se_name(name)}** (`{Path(comp.log_path).name}`, {comp.runs[0].result.n_epochs} epochs, "
                 f"{comp.runs[0].result.duration_s:.0f} s)", "", comparison_table_md(comp)]
        for key, why in comp.skipped:
            text += [f"{key}: not available: {why}", ""]
        series = [(r.key, r.result.t_gps_s - r.result.t_gps_s[0], r.h_err_m) for r in comp.runs]
        if any(np.any(np.isfinite(r.h_err_m)) for r in comp.runs):
            k = entity_name(name)
            p1 = plot_error_over_time(series, st.fig(f"se_{k}_error"), title=_se_name(name))
            p2 = plot_error_cdf(series, st.fig(f"se_{k}_cdf"), title=_se_name(name))
            text += [f"![horizontal error, {name}]({st.rel(p1)}) ![CDF, {name}]({st.rel(p2)})", ""]
    # aggregate over the simulated drives
    sim = [n for n in st.comparisons if n not in _SE_NAMES]
    if len(sim) > 1:
        keys = st.comparisons[sim[0]].keys
        agg = []
        for k in keys:
            vals = [st.comparisons[n].run(k).summary for n in sim if k in st.comparisons[n].keys]
            rm = [v["h_rmse_m"] for v in vals if v.get("h_rmse_m") is not None]
            agg.append([k, _f(float(np.mean(rm)) if rm else None), f"{sum(bool(v.get('diverged')) for v in vals)}/{len(vals)}",
                        f"{100 * float(np.mean([v['excluded_fraction'] for v in vals])):.1f}"])
        text += [f"**All {len(sim)} simulated GPS+Galileo drives**", "",
                 _md_table(["gate", "mean h_rmse m", "diverged drives", "mean excluded %"], agg)]
    return "\n".join(text)


def _acceptance_rows(st: _State, attn_key: str) -> list[dict]:
    out = []
    for name, comp in st.comparisons.items():
        if "passthrough" not in comp.keys or attn_key not in comp.keys:
            continue
        pt, at = comp.run("passthrough").summary, comp.run(attn_key).summary
        if pt.get("h_rmse_m") is None or at.get("h_rmse_m") is None:
            continue
        ratio = at["h_rmse_m"] / pt["h_rmse_m"] if pt["h_rmse_m"] > 0 else float("nan")
        rmse_ok = ratio <= 0.5
        div_ok = not (pt.get("diverged") and at.get("diverged"))
        out.append({"log": name, "passthrough_h_rmse_m": pt["h_rmse_m"], "attn_h_rmse_m": at["h_rmse_m"],
                    "ratio": ratio, "passthrough_diverged": bool(pt.get("diverged")),
                    "attn_diverged": bool(at.get("diverged")), "rmse_ok": rmse_ok, "divergence_ok": div_ok,
                    "simulated_deep_urban": name not in _SE_NAMES})
    return out


def _sec_acceptance(st: _State) -> str:
    text = ["Issue 6 asks: on a simulated deep_urban drive, attn_lstm with h_rmse ≤ half of passthrough's, and no "
            "divergence where passthrough diverges. Per log (ratio = attn_lstm h_rmse / passthrough h_rmse):", ""]
    acc = {}
    for attn_key, what in (("attn_lstm", "attn_lstm trained here on deep_urban"),
                           ("attn_lstm (shipped)", "attn_lstm shipped in gate/models")):
        rows = _acceptance_rows(st, attn_key)
        acc[attn_key] = rows
        text.append(f"**{what}**")
        text.append("")
        if not rows:
            reason = ("no shipped model (gate/models/attn_lstm.npz missing)" if "shipped" in attn_key
                      else st.models.get("hk_attn_lstm", {}).get("error", "no run"))
            text += [_na(reason), ""]
            continue
        table = [[_se_name(r["log"]), _f(r["passthrough_h_rmse_m"]), _f(r["attn_h_rmse_m"]), _f(r["ratio"]),
                  "yes" if r["passthrough_diverged"] else "no", "yes" if r["attn_diverged"] else "no",
                  "met" if r["rmse_ok"] and r["divergence_ok"] else
                  ("not met: " + ", ".join(x for x, ok in (("h_rmse ratio > 0.5", r["rmse_ok"]),
                                                          ("diverges with passthrough", r["divergence_ok"])) if not ok))]
                 for r in rows]
        text.append(_md_table(["log", "passthrough h_rmse m", "attn_lstm h_rmse m", "ratio", "passthrough diverged",
                               "attn_lstm diverged", "criterion"], table))
        sim = [r for r in rows if r["simulated_deep_urban"]]
        if sim:
            n_ok = sum(r["rmse_ok"] and r["divergence_ok"] for r in sim)
            n_div = sum(r["passthrough_diverged"] for r in sim)
            n_fixed = sum(r["passthrough_diverged"] and not r["attn_diverged"] for r in sim)
            text.append(f"Simulated deep_urban drives: criterion met on {n_ok} of {len(sim)}; passthrough diverged on "
                        f"{n_div}, attn_lstm avoided the divergence on {n_fixed} of those.")
            text.append("")
    st.results["acceptance"] = acc
    return "\n".join(text)


def _sec_summary(st: _State) -> str:
    lines = []
    cls = st.results.get("classification", {})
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
    for attn_key, rows in st.results.get("acceptance", {}).items():
        sim = [r for r in rows if r["simulated_deep_urban"]]
        if sim:
            n_ok = sum(r["rmse_ok"] and r["divergence_ok"] for r in sim)
            lines.append(f"- Acceptance ({attn_key}): met on {n_ok} of {len(sim)} simulated deep_urban drives "
                         f"(h_rmse ratios {', '.join(_f(r['ratio']) for r in sim)}).")
    claims = _claims(st)
    st.results["claims"] = [dict(zip(("claim", "paper", "here", "verdict"), c)) for c in claims]
    if claims:
        lines += ["", "The paper's claims, checked on this run's numbers (verdicts are computed, not written by hand):",
                  "", _md_table(["claim (paper section)", "paper", "this run", "verdict"], claims,
                                align="---|---|---|---|").rstrip(), ""]
    errs = st.results.get("section_errors", {})
    if errs:
        lines.append("- Sections that failed: " + "; ".join(f"{k.lstrip('# ')}: {v}" for k, v in errs.items()))
    failed = [k for k, v in st.models.items() if "error" in v]
    if failed:
        lines.append("- Models not available: " + "; ".join(f"{k}: {st.models[k]['error']}" for k in failed))
    if st.unavailable:
        lines.append("- Inputs not available: " + "; ".join(f"{k}: {v}" for k, v in st.unavailable.items()))
    return "\n".join(lines) if lines else _na("no experiment produced results")


def _best(metrics: dict, key: str = "nlos_f1") -> tuple[str, float] | None:
    ok = {m: v[key] for m, v in metrics.items() if isinstance(v, dict)}
    return max(ok.items(), key=lambda kv: kv[1]) if ok else None


def _claims(st: _State) -> list[list[str]]:
    """(claim, paper's figure, this run's figure, verdict) for the paper's main statements."""
    out: list[list[str]] = []
    cls = st.results.get("classification", {})
    tie = 0.005  # F1 differences below half a percent point are not a ranking
    for table, label in (("table2", "Table II"), ("table5", "Table V")):
        res = {k.split("_", 1)[1]: v for k, v in cls.get(table, {}).items()}
        best = _best(res)
        at = res.get("attn_lstm")
        if best is None or not isinstance(at, dict):
            continue
        pb = max(PAPER[table].items(), key=lambda kv: kv[1]["nlos_f1"])
        verdict = ("agrees" if at["nlos_f1"] >= best[1] - tie else "differs")
        out.append([f"attn_lstm has the best NLOS F1 ({label})", f"attn_lstm {PAPER[table]['attn_lstm']['nlos_f1']:.2f} "
                    f"(best: {pb[0]})", f"attn_lstm {at['nlos_f1']:.3f}, best {best[0]} {best[1]:.3f}",
                    verdict + (" (tie within 0.005)" if verdict == "agrees" and best[0] != "attn_lstm" else "")])
    ab = cls.get("table6", {})
    full = ab.get("hk_attn_lstm")
    if isinstance(full, dict):
        for m in ABLATIONS:
            r = ab.get(f"hk_{m}")
            if isinstance(r, dict):
                p = PAPER["table6"][m]["nlos_recall"]
                out.append([f"{PAPER_NAMES[m]} lowers NLOS recall (Table VI)",
                            f"{p:.2f} vs {PAPER['table2']['attn_lstm']['nlos_recall']:.2f}",
                            f"{r['nlos_recall']:.3f} vs {full['nlos_recall']:.3f}",
                            "agrees" if r["nlos_recall"] < full["nlos_recall"] - tie else "differs"])
    err = st.results.get("error_prediction", {})
    try:
        e_l, e_a = float(err[PAPER_NAMES["lstm"]]), float(err[PAPER_NAMES["attn_lstm"]])
        out.append(["attn_lstm predicts pseudorange errors better than lstm (Sec. IV-B)", "5.68 m vs 6.53 m",
                    f"{e_a:.2f} m vs {e_l:.2f} m", "agrees" if e_a < e_l else "differs"])
    except (KeyError, ValueError, TypeError):
        pass
    spread = st.results.get("importance_spread", {})
    if all(m in spread for m in HK_MODELS):
        dl = (spread["lstm"] + spread["attn_lstm"]) / 2
        cl = (spread["svm"] + spread["xgboost"]) / 2
        imp = st.results["importance"]
        top = {m: max(imp[m]["importance"].items(), key=lambda kv: kv[1]["mean"])[0] for m in HK_MODELS}
        out.append(["networks weight the features more evenly than SVM/XGBoost (Fig. 6)", "qualitative (figure)",
                    f"unevenness networks {dl:.2f}, classical {cl:.2f}; top feature: "
                    + ", ".join(f"{m} {f}" for m, f in top.items()),
                    "agrees" if dl < 0.8 * cl else "differs"])
    r7 = st.results.get("table7", {})
    sim = [n for n in st.comparisons if n not in _SE_NAMES]
    if sim and all(m in r7 for m in HK_MODELS):
        mean = {m: float(np.mean([r7[m][n] for n in sim if n in r7[m]])) for m in HK_MODELS}
        dl, cl = (mean["lstm"] + mean["attn_lstm"]) / 2, (mean["svm"] + mean["xgboost"]) / 2
        out.append(["the networks classify fewer observations NLOS than SVM/XGBoost (Table VII)",
                    "24 % vs 38 % (mean)", f"{100 * dl:.1f} % vs {100 * cl:.1f} % (simulated drives)",
                    "agrees" if dl < cl - 0.01 else "differs"])
    acc = st.results.get("acceptance", {}).get("attn_lstm", [])
    simacc = [r for r in acc if r["simulated_deep_urban"]]
    div = [r for r in simacc if r["passthrough_diverged"]]
    if div:
        fixed = sum(not r["attn_diverged"] for r in div)
        out.append(["excluding the NLOS that attn_lstm detects avoids the divergence (Sec. IV-E)",
                    "qualitative (Fig. 7)", f"passthrough diverged on {len(div)} of {len(simacc)} drives; "
                    f"attn_lstm on {len(div) - fixed} of those", "agrees" if fixed == len(div) else "differs"])
    return out


def _sec_timing(st: _State, load_start, load_end) -> str:
    rows = [[k, f"{v:.1f}"] for k, v in st.timings.items() if k != "total"]
    rows += [["tables and figures", _RENDER_S], ["**total**", f"**{_WALL_S}**"]]
    text = _md_table(["step", "wall s"], rows)
    if load_start is not None and load_end is not None:
        text += (f"\nLoad average (1 min) at start {load_start[0]:.2f}, at the end {load_end[0]:.2f} "
                 f"(other processes on the machine slow every step).\n")
    return text


def _sec_differences(st: _State) -> str:
    return "\n".join([
        "- **Data.** The paper trains on real drives (Hong Kong, Aachen) labelled with 3D maps / lidar and the "
        "residuals of a multi-sensor estimator. Here the HK/AC stand-ins are drives through procedurally generated "
        "cities (`fgo-sim`, docs/simulator.md) whose labels are the ray caster's truth (NLOS = direct path blocked, "
        "signal received via a facade) and whose pseudorange errors are exact. Simulated NLOS is cleaner than real "
        "NLOS, so in-distribution scores are higher than the paper's; the real Berlin labels are the honest test.",
        "- **Splits.** Training and test logs are different simulator seeds (different city, route and sky); "
        "validation inside training uses whole time blocks of the training drives (`gate.train.time_block_split`, "
        f"{st.cfg.val_block_s:g} s blocks, {100 * st.cfg.val_fraction:.0f} %). The Berlin data are never trained on.",
        "- **Models.** Architectures and training as in `gate/nets.py`, `gate/classical.py` (paper Sec. III); "
        f"hyper-parameters of this run: networks {st.cfg.net_params}, SVM {st.cfg.svm_params or 'defaults'}, "
        f"XGBoost {st.cfg.xgb_params}. The features are the paper's five (elevation, azimuth, C/N0, LS residual, "
        f"RSS) over {st.cfg.feature_steps} steps of {st.cfg.feature_step_s:g} s.",
        "- **DUS.** The paper's Düsseldorf drive is unlabelled; its stand-ins are held-out simulated deep_urban "
        "drives restricted to GPS + Galileo (as the paper's estimator) and the real Berlin drive. The paper shows "
        "trajectories; here h_rmse and divergence against the reference quantify the same claim.",
        "- **Table VII** counts the share of candidate observations each gate excluded inside the smoother "
        "(the paper: the share each model classified NLOS).",
    ])
