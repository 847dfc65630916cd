"""The paper's experiments, run (the work ``fgo-report`` does before it writes anything).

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

:func:`run_experiments` runs the steps in order (simulate, real data, features, training,
evaluation, importance, state estimation) on a :class:`plumbing.pool.Executor` and returns
one :class:`Experiments`: every result typed, nothing rendered. Everything numeric comes from
:mod:`gate.train` (training), :mod:`gate.evaluate` (classification metrics, permutation
importance) and :mod:`evaluation.compare` (smoother runs). An input that is missing (e.g. no
real data) or a model that failed to train is recorded with its reason, and the other
experiments go on.
"""

from __future__ import annotations

import logging
import os
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence, TypeVar

import numpy as np

from evaluation.compare import Comparison, GateRun, GateSpec, compare_many
from plumbing.errors import FgoError, InputError
from plumbing.pool import Executor, JobFailure

if TYPE_CHECKING:  # imported where the work runs: the report's start-up stays light
    from gate.evaluate import EvalResult
    from gate.features import FeatureSet

__all__ = [
    "DriveSet",
    "ReportConfig",
    "WorkDirs",
    "TrainedModel",
    "ModelFailure",
    "Importance",
    "Experiments",
    "HK_MODELS",
    "AC_MODELS",
    "ABLATIONS",
    "EVAL_PLAN",
    "run_experiments",
    "default_shared_data",
]

logger = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[1]
BERLIN = "berlin_potsdamer_platz"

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


@dataclass(frozen=True)
class WorkDirs:
    """Where the experiments keep simulated logs, the feature cache and trained models."""

    logs: Path
    cache: Path
    models: Path

    @staticmethod
    def under(work: Path) -> "WorkDirs":
        """``logs/``, ``cache/`` and ``models/`` in ``work`` (created)."""
        dirs = WorkDirs(Path(work) / "logs", Path(work) / "cache", Path(work) / "models")
        for d in (dirs.logs, dirs.cache, dirs.models):
            d.mkdir(parents=True, exist_ok=True)
        return dirs


HK_MODELS = ("svm", "xgboost", "lstm", "attn_lstm")
AC_MODELS = ("svm", "svm_balanced", "xgboost", "lstm", "attn_lstm")
ABLATIONS = ("no_attention", "no_bilstm")

#: Which trained model is evaluated on which data set, per table: (model key, data set).
EVAL_PLAN = {"table2": [(f"hk_{m}", "hk_test") for m in HK_MODELS],
             "table3": [(f"ac_{m}", "ac_test") for m in AC_MODELS],
             "table5": [(f"hk_{m}", "ac_test") for m in HK_MODELS],
             "table5_berlin_hk": [(f"hk_{m}", "berlin") for m in HK_MODELS],
             "table5_berlin_ac": [(f"ac_{m}", "berlin") for m in AC_MODELS],
             "table6": [(f"hk_{m}", "hk_test") for m in ("attn_lstm",) + ABLATIONS]}

# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class TrainedModel:
    """A model the training step fitted and saved (``path``), with its training figures."""

    key: str
    kind: str
    params: dict
    path: str
    seconds: float
    n_train_obs: int
    n_val_obs: int
    train_nlos_fraction: float
    validation: str
    val_metrics: dict | None

    def to_json(self) -> dict:
        """``report.json`` ``models`` entry (the path is a temporary file: left out)."""
        return {k: v for k, v in asdict(self).items() if k != "path"}


@dataclass(frozen=True)
class ModelFailure:
    """A model that could not be trained: its ``error`` (``kind`` None when it never started)."""

    key: str
    error: str
    kind: str | None = None

    def to_json(self) -> dict:
        return {"key": self.key, "error": self.error} if self.kind is None else \
            {"key": self.key, "kind": self.kind, "error": self.error}


ModelInfo = TrainedModel | ModelFailure


@dataclass(frozen=True)
class Importance:
    """Feature permutation importance on the deep_urban test set (paper Fig. 6).

    ``per_model``: model -> ``{feature: {"mean": drop, "std": spread}}`` or the reason it
    failed; ``n_obs``: observations it was computed on; ``error``: why the whole step could
    not run (then ``per_model`` is empty).
    """

    per_model: dict[str, dict[str, dict[str, float]] | str]
    n_obs: int = 0
    error: str | None = None

    def ok(self) -> dict[str, dict[str, dict[str, float]]]:
        """The models whose importance was computed."""
        return {m: r for m, r in self.per_model.items() if not isinstance(r, str)}

    def to_json(self) -> dict:
        if self.error is not None:
            return {"error": self.error}
        return {m: {"error": r} if isinstance(r, str) else {"importance": r} for m, r in self.per_model.items()}


@dataclass(frozen=True)
class Experiments:
    """Every result of :func:`run_experiments`.

    ``features`` / ``feature_errors``: data set -> FeatureSet, or why it is not available;
    ``unavailable``: inputs (real data) that are missing, with the reason; ``models``: key
    (``hk_attn_lstm``) -> :class:`TrainedModel` or :class:`ModelFailure`; ``evals``:
    (model key, data set) -> :class:`gate.evaluate.EvalResult` or a reason; ``comparisons``:
    log name -> the gates in the smoother on it; ``timings_s``: wall time per step, s.
    """

    cfg: ReportConfig
    jobs: int
    simulation_s: float
    unavailable: dict[str, str]
    features: dict[str, FeatureSet]
    feature_errors: dict[str, str]
    models: dict[str, ModelInfo]
    evals: dict[tuple[str, str], EvalResult | str]
    importance: Importance
    shipped_models: tuple[str, ...]
    comparisons: dict[str, Comparison]
    timings_s: dict[str, float]

    def eval(self, key: str, ds: str) -> EvalResult | str:
        """EvalResult of model ``key`` on data set ``ds``, or a reason string."""
        return self.evals.get((key, ds), f"model {key} was not evaluated on {ds}")

    def metrics(self, key: str, ds: str) -> dict | str:
        r = self.eval(key, ds)
        return r if isinstance(r, str) else r.metrics

    def classification(self) -> dict[str, dict[str, dict | str]]:
        """Per table of :data:`EVAL_PLAN`: model key -> metrics or reason."""
        return {table: {key: self.metrics(key, ds) for key, ds in ps} for table, ps in EVAL_PLAN.items()}

    def model_error(self, key: str) -> str | None:
        info = self.models.get(key)
        return info.error if isinstance(info, ModelFailure) else None

    def to_json(self) -> dict:
        """The experiments' part of ``report.json``."""
        out: dict[str, Any] = {"simulation_s": self.simulation_s,
                               "models": {k: v.to_json() for k, v in self.models.items()},
                               "classification": self.classification(),
                               "importance": self.importance.to_json()}
        if self.importance.error is None:
            out["importance_n_obs"] = self.importance.n_obs
        out["shipped_models"] = list(self.shipped_models)
        out["state_estimation"] = {name: c.summaries() for name, c in self.comparisons.items()}
        return out


# --------------------------------------------------------------------------- worker jobs

def _simulate_item(preset: str, seed: int, duration_s: float, rate_hz: float, systems, path: str) -> float:
    """Simulate one drive into ``path``; returns the seconds it took."""
    from gnss_io.log import write_log
    from gnss_io.sim.scenario import SimConfig, simulate

    t0 = time.perf_counter()
    kw = {} if systems is None else {"systems": tuple(systems)}
    res = simulate(SimConfig(preset=preset, duration_s=duration_s, seed=seed, rate_hz=rate_hz, **kw))
    write_log(Path(path), res.log, force=True)
    return time.perf_counter() - t0


def _train_item(key: str, kind: str, params: dict, paths: Sequence[str], steps: int, step_s: float, cache_dir: str,
                model_path: str, seed: int, val_fraction: float, val_block_s: float) -> ModelInfo:
    try:
        from gate.features import FeatureConfig, load_feature_sets
        from gate.learned import save_model
        from gate.train import train_model

        fs = load_feature_sets([Path(p) for p in paths], FeatureConfig(n_steps=steps, step_s=step_s),
                               cache_dir=Path(cache_dir), require_labels=True)
        model, rep = train_model(kind, fs, params=params, seed=seed, val_fraction=val_fraction,
                                 val_block_s=val_block_s)
        save_model(model, Path(model_path), force=True)
        return TrainedModel(key, kind, dict(params), model_path, rep.seconds, rep.n_train_obs, rep.n_val_obs,
                            rep.train_nlos_fraction, rep.validation, rep.val_metrics)
    except Exception as err:  # one failed model must not sink the report: its rows say why
        logger.debug("training %s failed:\n%s", key, traceback.format_exc())
        return ModelFailure(key, f"{type(err).__name__}: {err}", kind)


def _evaluate_item(model_path: str, fs):
    try:
        from gate.evaluate import evaluate_model
        from gate.learned import load_model

        return evaluate_model(load_model(model_path), fs)
    except Exception as err:
        return f"{type(err).__name__}: {err}"


def _importance_item(model_path: str, fs, repeats: int, seed: int) -> dict[str, dict[str, float]] | str:
    try:
        from gate.evaluate import permutation_importance
        from gate.learned import load_model

        return permutation_importance(load_model(model_path), fs, n_repeats=repeats, seed=seed)
    except Exception as err:
        return f"{type(err).__name__}: {err}"


# --------------------------------------------------------------------------- steps

def _simulate(cfg: ReportConfig, dirs: WorkDirs, ex: Executor) -> float:
    items = []
    for d in (cfg.hk_train, cfg.hk_test, cfg.ac_train, cfg.ac_test, cfg.se):
        for s in d.seeds:
            p = d.path(dirs.logs, s)
            if not p.is_file():  # a kept work folder: the same seed gives the same file
                items.append((d.preset, s, d.duration_s, d.rate_hz, d.systems, str(p)))
    res = ex.map(_simulate_item, items)
    crashed = [it[-1] for it, r in zip(items, res) if isinstance(r, JobFailure)]
    if crashed:
        reason = next(r.reason for r in res if isinstance(r, JobFailure))
        raise FgoError(f"simulation of {', '.join(crashed)} failed: {reason}")
    return sum(res)


def _real_data(cfg: ReportConfig, shared: Path, dirs: WorkDirs) -> dict[str, str]:
    """Convert the real Berlin data into logs; returns what is not available, with the reason."""
    from gnss_io.convert import SideInputs, from_rinex, from_smartloc
    from gnss_io.log import write_log

    unavailable: dict[str, str] = {}
    d = shared / BERLIN
    nav = [d / "brdc1580.16n", d / "brdc1580.16g"]
    csv = d / "nlos_labels_rxm_rawx_first60s.csv"
    if not csv.is_file():
        unavailable["berlin_labels"] = f"real data not found ({csv})"
    else:
        try:
            write_log(dirs.logs / "berlin_labels.mcap", from_smartloc(csv, nav), force=True)
        except FgoError as err:
            unavailable["berlin_labels"] = str(err)
    if not cfg.berlin_drive:
        unavailable["berlin_drive"] = "skipped in --quick"
        return unavailable
    obs = d / "Berlin_Potsdamer_Platz.obs"
    if not obs.is_file():
        unavailable["berlin_drive"] = f"real data not found ({obs})"
        return unavailable
    try:
        side = SideInputs(truth=d / "ground_truth_librsf.txt", truth_time_offset_s=126641.7,
                          odometry=d / "librsf_input_preprocessed.txt")
        write_log(dirs.logs / "berlin_drive.mcap", from_rinex(obs, nav, side), force=True)
    except FgoError as err:
        unavailable["berlin_drive"] = str(err)
    return unavailable


def _features(cfg: ReportConfig, dirs: WorkDirs, unavailable: dict[str, str]
              ) -> tuple[dict[str, FeatureSet], dict[str, str]]:
    """(data set -> FeatureSet, data set -> why it is not available)."""
    from gate.features import FeatureConfig, load_feature_sets

    fc = FeatureConfig(n_steps=cfg.feature_steps, step_s=cfg.feature_step_s)
    sets = {"hk": cfg.hk_train.paths(dirs.logs), "hk_test": cfg.hk_test.paths(dirs.logs),
            "ac": cfg.ac_train.paths(dirs.logs), "ac_test": cfg.ac_test.paths(dirs.logs),
            "se": cfg.se.paths(dirs.logs)}
    if "berlin_labels" not in unavailable:
        sets["berlin"] = [dirs.logs / "berlin_labels.mcap"]
    features, errors = {}, {}
    for name, paths in sets.items():
        try:
            features[name] = load_feature_sets(paths, fc, cache_dir=dirs.cache, require_labels=True)
        except FgoError as err:
            errors[name] = str(err)
    if "berlin_labels" in unavailable:
        errors["berlin"] = unavailable["berlin_labels"]
    return features, errors


def _train(cfg: ReportConfig, dirs: WorkDirs, feature_errors: dict[str, str], ex: Executor,
           say: Callable[[str], None]) -> dict[str, ModelInfo]:
    net = dict(cfg.net_params, n_threads=1)
    base = {"svm": ("svm", dict(cfg.svm_params)), "svm_balanced": ("svm", dict(cfg.svm_params, balanced=True)),
            "xgboost": ("xgboost", dict(cfg.xgb_params, n_jobs=1)), "lstm": ("lstm", dict(net)),
            "attn_lstm": ("attn_lstm", dict(net)), "no_attention": ("attn_lstm", dict(net, attention=False)),
            "no_bilstm": ("attn_lstm", dict(net, bilstm=False))}
    models: dict[str, ModelInfo] = {}
    jobs = []
    for ds, names, drives in (("hk", HK_MODELS + ABLATIONS, cfg.hk_train), ("ac", AC_MODELS, cfg.ac_train)):
        if ds in feature_errors:
            for n in names:
                models[f"{ds}_{n}"] = ModelFailure(f"{ds}_{n}", feature_errors[ds])
            continue
        for n in names:
            kind, params = base[n]
            key = f"{ds}_{n}"
            jobs.append((key, kind, params, [str(p) for p in drives.paths(dirs.logs)], cfg.feature_steps,
                         cfg.feature_step_s, str(dirs.cache), str(dirs.models / f"{key}.npz"), cfg.train_seed,
                         cfg.val_fraction, cfg.val_block_s))
    # longest first, so the two workers finish together
    cost = {"lstm": 0, "attn_lstm": 1, "xgboost": 2, "svm": 3}
    jobs.sort(key=lambda j: cost.get(j[1], 9))

    def as_info(i: int, r) -> ModelInfo:
        return ModelFailure(jobs[i][0], r.reason, jobs[i][1]) if isinstance(r, JobFailure) else r

    def done(i: int, r) -> None:
        r = as_info(i, r)
        msg = f"error: {r.error}" if isinstance(r, ModelFailure) else f"{r.seconds:.1f} s"
        say(f"  trained {r.key} ({msg})")

    for i, r in enumerate(ex.map(_train_item, jobs, on_done=done)):
        r = as_info(i, r)
        models[r.key] = r
    return models


def _evaluate(models: dict[str, ModelInfo], features: dict[str, FeatureSet], feature_errors: dict[str, str],
              ex: Executor) -> dict[tuple[str, str], EvalResult | str]:
    pairs = list(dict.fromkeys(p for ps in EVAL_PLAN.values() for p in ps))
    evals: dict[tuple[str, str], EvalResult | str] = {}
    items, todo = [], []
    for key, ds in pairs:
        info = models.get(key)
        if not isinstance(info, TrainedModel):
            evals[(key, ds)] = f"training failed: {info.error}" if info is not None else "not trained"
        elif ds in feature_errors:
            evals[(key, ds)] = feature_errors[ds]
        else:
            items.append((info.path, features[ds]))
            todo.append((key, ds))
    for k, r in zip(todo, ex.map(_evaluate_item, items)):
        evals[k] = r.reason if isinstance(r, JobFailure) else r
    return evals


def _group_subset(fs, max_epochs: int, seed: int):
    groups = np.unique(fs.group[fs.labelled])
    if groups.size <= max_epochs:
        return fs.select(fs.labelled)
    rng = np.random.default_rng(seed)
    keep = rng.choice(groups, max_epochs, replace=False)
    return fs.select(fs.labelled & np.isin(fs.group, keep))


def _importance(cfg: ReportConfig, models: dict[str, ModelInfo], features: dict, feature_errors: dict[str, str],
                ex: Executor) -> Importance:
    if "hk_test" in feature_errors:
        return Importance({}, error=feature_errors["hk_test"])
    sub = _group_subset(features["hk_test"], cfg.importance_max_epochs, cfg.train_seed)
    items, keys = [], []
    for m in HK_MODELS:
        info = models.get(f"hk_{m}")
        if isinstance(info, TrainedModel):
            items.append((info.path, sub, cfg.importance_repeats, cfg.train_seed))
            keys.append(m)
    res = ex.map(_importance_item, items)
    return Importance({k: r.reason if isinstance(r, JobFailure) else r for k, r in zip(keys, res)}, len(sub))


def _state_estimation(cfg: ReportConfig, dirs: WorkDirs, unavailable: dict[str, str], models: dict[str, ModelInfo],
                      ex: Executor, say: Callable[[str], None]) -> tuple[tuple[str, ...], dict[str, Comparison]]:
    """(shipped model kinds, log name -> comparison of the gates on it)."""
    from gate.learned import MODEL_KINDS, SHIPPED_MODEL_DIR
    from gnss_io.log import read_log

    logs: dict[str, tuple[str, Any]] = {}
    for s in cfg.se.seeds:
        p = cfg.se.path(dirs.logs, s)
        logs[f"deep_urban_GE_s{s}"] = (str(p), read_log(p))
    for name in ("berlin_labels", "berlin_drive"):
        if name not in unavailable:
            p = dirs.logs / f"{name}.mcap"
            logs[name] = (str(p), read_log(p))
    specs = [GateSpec("passthrough"), GateSpec("raim")]
    for m in HK_MODELS:
        info = models.get(f"hk_{m}")
        if isinstance(info, TrainedModel):
            specs.append(GateSpec(m, (("model", Path(info.path)),), m))
    shipped = tuple(k for k in MODEL_KINDS if (SHIPPED_MODEL_DIR / f"{k}.npz").is_file())
    for k in shipped:
        specs.append(GateSpec(k, (), f"{k} (shipped)"))
    plan = {}
    for name, (path, log) in logs.items():
        has_labels = log.labels is not None and len(log.labels) > 0
        plan[name] = (log, specs + ([GateSpec("oracle")] if has_labels else []), path)

    def done(name: str, run: GateRun) -> None:
        h, d = run.summary.h_rmse_m, run.summary.diverged
        say(f"  {name}: {run.key} h_rmse {'—' if h is None or not np.isfinite(h) else f'{h:.2f}'} m, diverged {d}")

    return shipped, compare_many(plan, executor=ex, on_done=done)


T = TypeVar("T")


def run_experiments(cfg: ReportConfig, dirs: WorkDirs, *, shared: Path, executor: Executor,
                    progress: Callable[[str], None] | None = None) -> Experiments:
    """Every experiment of ``cfg``, its jobs on ``executor``; ``progress`` gets one line per step."""
    say = progress or (lambda msg: logger.info("%s", msg))
    timings: dict[str, float] = {}

    def step(name: str, fn: Callable[[], T]) -> T:
        say(f"{name} ...")
        t0 = time.perf_counter()
        out = fn()
        timings[name] = time.perf_counter() - t0
        say(f"{name}: {timings[name]:.1f} s")
        return out

    ex = executor
    simulation_s = step("simulate", lambda: _simulate(cfg, dirs, ex))
    unavailable = step("real data", lambda: _real_data(cfg, shared, dirs))
    features, feature_errors = step("features", lambda: _features(cfg, dirs, unavailable))
    models = step("training", lambda: _train(cfg, dirs, feature_errors, ex, say))
    evals = step("evaluation", lambda: _evaluate(models, features, feature_errors, ex))
    importance = step("importance", lambda: _importance(cfg, models, features, feature_errors, ex))
    shipped, comparisons = step("state estimation",
                                lambda: _state_estimation(cfg, dirs, unavailable, models, ex, say))
    return Experiments(cfg=cfg, jobs=ex.workers, simulation_s=simulation_s, unavailable=unavailable,
                       features=features, feature_errors=feature_errors, models=models, evals=evals,
                       importance=importance, shipped_models=shipped, comparisons=comparisons, timings_s=timings)
