"""Learned NLOS gates (``attn_lstm``, ``lstm``, ``svm``, ``xgboost``) and their model files.

A model file is one ``.npz`` archive (read with ``allow_pickle=False``: no code runs on
load) holding the learned arrays (network weights, support vectors, the XGBoost booster
in its own UBJSON format), the feature normalisation, and a JSON record ``__meta__``:
model kind, hyper-parameters, feature settings (window length and step), the versions of
this toolkit and of numpy/torch/scikit-learn/xgboost that wrote it, and what it was
trained on. Loading warns (:class:`ModelVersionWarning`) when the toolkit, the feature
extraction or the model's backend library differs from the writer's.

``--model`` / ``model=`` takes a shipped model's name (``attn_lstm``, ``lstm``, ``svm``,
``xgboost``: ``gate/models/<name>.npz``, trained on simulated data only, see
``examples/train_models.py``) or a path.

Each model is an :class:`~gate.base.ObservationGate`: it excludes an observation when
p(NLOS) > ``threshold``, reports ``p_nlos``, and for the networks ``sigma_m`` = |predicted
pseudorange error| floored at ``min_sigma_m`` (used by ``--weighting predicted``).
``window_s`` is the model's feature window.

The networks' predicted error can also act on the observations they keep (gate options, so
``fgo-compare`` can put them side by side with exclusion and the robust kernels):
``deweight=K`` adds K·|predicted error| in quadrature to each kept observation's sigma
(``GateDecision.extra_sigma_m``), ``correct_bias=true`` subtracts the predicted error from
its pseudorange (``GateDecision.bias_m``). ``threshold=1`` turns exclusion off.
"""

from __future__ import annotations

import functools
import json
import logging
import platform
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from gate.base import GateEpoch, PredictedState, register_gate
from gate.onnx_graph import onnx_session, run_epoch_graph, stored_graph_problem
from gate.prefetch import EpochPrefetch, prefetch_enabled
from gate.features import (FEATURE_NAMES, FEATURE_VERSION, EpochFeatureBuilder, FeatureConfig, FeatureScaler, FeatureSet,
                           StreamFeatures)
from gnss_io import __version__ as TOOLKIT_VERSION
from plumbing.errors import FgoError, InputError, OutputExistsError
from epochs.types import GateDecision

__all__ = [
    "MODEL_KINDS",
    "SHIPPED_MODEL_DIR",
    "MODEL_FORMAT_VERSION",
    "ModelVersionWarning",
    "NlosModel",
    "make_estimator",
    "resolve_model_path",
    "shipped_model_names",
    "save_model",
    "load_model",
    "library_versions",
    "LearnedGate",
    "AttnLstmGate",
    "LstmGate",
    "SvmGate",
    "XgboostGate",
]

logger = logging.getLogger(__name__)

#: model kind -> (module, class) of its estimator; imported on first use (torch alone takes 4-5 s of a
#: cold process on the busy 2-core machine, and a gate running a stored ONNX graph never needs it)
_ESTIMATOR_HOMES = {"attn_lstm": ("gate.nets", "AttnLstmClassifier"), "lstm": ("gate.nets", "LstmClassifier"),
                    "svm": ("gate.classical", "SvmClassifier"), "xgboost": ("gate.classical", "XgbClassifier")}
MODEL_KINDS = tuple(_ESTIMATOR_HOMES)


def _estimator_class(kind: str):
    import importlib

    module, name = _ESTIMATOR_HOMES[kind]
    return getattr(importlib.import_module(module), name)


def __getattr__(name: str):
    # ESTIMATORS (kind -> estimator class) is built on first access: it imports torch and xgboost
    if name == "ESTIMATORS":
        return {kind: _estimator_class(kind) for kind in MODEL_KINDS}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

SHIPPED_MODEL_DIR = Path(__file__).resolve().parent / "models"
MODEL_FORMAT = "fgo-nlos-model"
MODEL_FORMAT_VERSION = 1
_BACKEND = {"attn_lstm": "torch", "lstm": "torch", "svm": "numpy", "xgboost": "xgboost"}


class ModelVersionWarning(UserWarning):
    """A model file was written by another version of the toolkit or of its backend library."""


def _installed_version(module: str, *distributions: str) -> str:
    """A library's version from its installed metadata (no import: torch and scikit-learn take
    seconds to import), else from the imported module's ``__version__``."""
    from importlib import metadata

    for dist in distributions:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    import importlib

    return str(importlib.import_module(module).__version__)


def library_versions() -> dict[str, str]:
    """Versions of the toolkit and the libraries a model depends on."""
    return {"fgo_toolkit": TOOLKIT_VERSION, "feature_version": FEATURE_VERSION, "numpy": np.__version__,
            "torch": _installed_version("torch", "torch").split("+")[0],
            "scikit_learn": _installed_version("sklearn", "scikit-learn"),
            "xgboost": _installed_version("xgboost", "xgboost", "xgboost-cpu"), "python": platform.python_version()}


def make_estimator(kind: str, **params: object):
    """A fresh estimator of ``kind`` (one of :data:`MODEL_KINDS`) with ``params``."""
    if kind not in _ESTIMATOR_HOMES:
        raise InputError(f"unknown model kind {kind!r}; choose one of {', '.join(MODEL_KINDS)}")
    cls = _estimator_class(kind)
    try:
        return cls(**params)
    except TypeError as err:
        raise InputError(f"{kind}: bad parameters {sorted(params)}: {err}") from None


@dataclass(frozen=True)
class NlosModel:
    """A trained estimator with the feature settings it needs and its file record.

    Attributes
    ----------
    kind : one of :data:`MODEL_KINDS`.
    estimator : the fitted estimator (``predict_proba``, ``predict_error_m``).
    features : the :class:`FeatureConfig` of its inputs (window length, step).
    meta : the model file's record (versions, hyper-parameters, training data).
    """

    kind: str
    estimator: object
    features: FeatureConfig
    meta: dict = field(default_factory=dict)

    @property
    def predicts_error(self) -> bool:
        return bool(getattr(self.estimator, "predicts_error", False))

    def predict(self, fs: FeatureSet) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """p(NLOS) ``(M,)`` and predicted error ``(M,)`` (None for classifiers) of a feature set."""
        if fs.config.n_steps != self.features.n_steps or fs.config.step_s != self.features.step_s:
            raise InputError(f"features built with {fs.config.n_steps} steps of {fs.config.step_s} s, the {self.kind} "
                             f"model needs {self.features.n_steps} of {self.features.step_s} s")
        p = self.estimator.predict_proba(fs.X, groups=fs.group)[:, 1]
        e = self.estimator.predict_error_m(fs.X, groups=fs.group) if self.predicts_error else None
        return p, e

    def predict_epoch(self, X: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """p(NLOS) and error (or None) of one receiver epoch's sequences ``X`` (n, T, 5)."""
        est = self.estimator
        if hasattr(est, "predict_epoch"):
            return est.predict_epoch(est.scaler_(X))
        return est.predict_proba(X)[:, 1], None


# --------------------------------------------------------------------------- files

def shipped_model_names() -> tuple[str, ...]:
    """Names of the models in ``gate/models``: the sim-only defaults (:data:`MODEL_KINDS`) and
    the real-trained ones (``<kind>_sim_hk``, ... see ``examples/train_real_models.py``)."""
    return tuple(sorted(p.stem for p in SHIPPED_MODEL_DIR.glob("*.npz")))


def resolve_model_path(name_or_path: str | Path) -> Path:
    """A shipped model's name -> its file in ``gate/models``; otherwise the path itself.

    Raises :class:`InputError` when the file does not exist.
    """
    text = str(name_or_path)
    named = "/" not in text and Path(text).suffix == "" and not Path(text).exists()
    if named and (text in MODEL_KINDS or (SHIPPED_MODEL_DIR / f"{text}.npz").is_file()):
        path = SHIPPED_MODEL_DIR / f"{text}.npz"
        if not path.is_file():
            raise InputError(f"shipped model {text!r} is missing ({path}); "
                             f"rebuild it with examples/train_models.py")
        return path
    path = Path(text)
    if not path.is_file():
        hint = f"; shipped models: {', '.join(shipped_model_names())}" if path.suffix == "" else ""
        raise InputError(f"{path}: no such model file{hint}")
    return path


def save_model(model: NlosModel, path: Path, *, force: bool = False) -> Path:
    """Write ``model`` to ``path`` (``.npz``; the suffix is added if missing)."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    if path.exists() and not force:
        raise OutputExistsError(f"{path}: exists (use --force to overwrite)")
    est = model.estimator
    meta = {
        "format": MODEL_FORMAT, "format_version": MODEL_FORMAT_VERSION, "kind": model.kind,
        "params": _jsonable(est.get_params()), "features": model.features.to_dict(),
        "feature_names": list(FEATURE_NAMES), "predicts_error": model.predicts_error,
        "versions": library_versions(), "written_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **{k: v for k, v in model.meta.items() if k not in ("format", "format_version", "kind", "params", "features",
                                                            "feature_names", "versions", "written_utc")},
        "learned": _jsonable(est.learned_meta()),
    }
    arrays = est.to_arrays()
    if "__meta__" in arrays:
        raise FgoError("estimator arrays may not use the name __meta__")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, __meta__=np.array(json.dumps(meta)), **arrays)
    tmp.replace(path)
    logger.info("wrote %s (%s, %.0f kB)", path, model.kind, path.stat().st_size / 1024)
    return path


#: bounds on what a model file may make the loader allocate: the whole archive uncompressed
#: (the shipped models are 0.3-0.5 MB compressed, ~1 MB uncompressed) and one array
MAX_MODEL_BYTES = 256 * 2**20
MAX_ARRAY_BYTES = 128 * 2**20
#: hyper-parameters that size allocations (network widths, tree counts), with their ranges;
#: every other numeric parameter must merely be finite
PARAM_BOUNDS: dict[str, tuple[float, float]] = {
    "hidden_size": (1, 4096), "mlp_hidden": (1, 8192), "n_heads": (1, 64), "epochs": (1, 100_000),
    "batch_size": (1, 100_000), "n_threads": (1, 256), "n_jobs": (1, 256), "n_estimators": (1, 100_000),
    "max_depth": (1, 64), "max_train_samples": (2, 10_000_000), "seed": (0, 2**32 - 1),
}
#: feature windows a model may declare (steps of the sequence, their spacing in s)
N_STEPS_BOUNDS = (1, 600)
STEP_S_BOUNDS = (1e-3, 600.0)


def _check_archive(path: Path) -> None:
    """Bound every array of the ``.npz`` by its header before numpy allocates it.

    ``np.load`` allocates each member's array from the shape in its ``.npy`` header; a crafted
    header (or a damaged one) could ask for terabytes. Here every member must be a ``.npy``
    whose header parses, holds no object dtype, claims no more bytes than the member holds
    uncompressed and at most :data:`MAX_ARRAY_BYTES`; the archive at most :data:`MAX_MODEL_BYTES`.
    """
    import zipfile

    from numpy.lib import format as npy

    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            total = sum(i.file_size for i in infos)
            if total > MAX_MODEL_BYTES:
                raise InputError(f"{path}: model archive unpacks to {total / 2**20:.0f} MB, more than "
                                 f"{MAX_MODEL_BYTES / 2**20:.0f} MB")
            for info in infos:
                if not info.filename.endswith(".npy"):
                    raise InputError(f"{path}: model archive member {info.filename!r} is not a .npy array")
                with zf.open(info) as f:
                    version = npy.read_magic(f)
                    if version == (1, 0):
                        shape, _fortran, dtype = npy.read_array_header_1_0(f, max_header_size=10_000)
                    elif version in ((2, 0), (3, 0)):
                        shape, _fortran, dtype = npy.read_array_header_2_0(f, max_header_size=10_000)
                    else:
                        raise InputError(f"{path}: {info.filename}: unknown .npy version {version}")
                    header_len = f.tell()
                if dtype.hasobject:
                    raise InputError(f"{path}: {info.filename}: object arrays are not allowed in a model file")
                nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
                if nbytes > MAX_ARRAY_BYTES or nbytes > info.file_size - header_len:
                    raise InputError(f"{path}: {info.filename}: header claims {shape} {dtype} ({nbytes} bytes) "
                                     f"but the member holds {info.file_size - header_len}")
    except InputError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError, KeyError) as err:
        raise InputError(f"{path}: not a readable model file ({type(err).__name__}: {err})") from None
    except Exception as err:  # noqa: BLE001 - zlib.error and friends from a damaged member
        raise InputError(f"{path}: damaged model file ({type(err).__name__}: {err})") from None


def _check_meta(path: Path, meta: object) -> dict:
    """The ``__meta__`` record's fields that shape the model, checked before anything is built."""
    if not isinstance(meta, dict):
        raise InputError(f"{path}: damaged model record (not a JSON object)")
    params = meta.get("params", {})
    features = meta.get("features", {})
    if not isinstance(params, dict) or not isinstance(features, dict):
        raise InputError(f"{path}: damaged model record (params/features are not objects)")
    for key, value in params.items():
        if isinstance(value, bool) or value is None or isinstance(value, str):
            continue
        values = value if isinstance(value, list) else [value]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in values):
            raise InputError(f"{path}: model parameter {key}={value!r} is not a finite number")
        if key in PARAM_BOUNDS:
            lo, hi = PARAM_BOUNDS[key]
            if not all(lo <= v <= hi for v in values):
                raise InputError(f"{path}: model parameter {key}={value!r} is outside [{lo}, {hi}]")
    n_steps, step_s = features.get("n_steps", 5), features.get("step_s", 1.0)
    if not (isinstance(n_steps, int) and not isinstance(n_steps, bool)
            and N_STEPS_BOUNDS[0] <= n_steps <= N_STEPS_BOUNDS[1]):
        raise InputError(f"{path}: model feature window n_steps={n_steps!r} is outside {list(N_STEPS_BOUNDS)}")
    if not (isinstance(step_s, (int, float)) and STEP_S_BOUNDS[0] <= step_s <= STEP_S_BOUNDS[1]):
        raise InputError(f"{path}: model feature step_s={step_s!r} is outside {list(STEP_S_BOUNDS)}")
    return meta


def _check_arrays(path: Path, kind: str, arrays: dict, features: FeatureConfig) -> None:
    """Every learned number finite; the networks' sequence length the feature window's."""
    for name, a in arrays.items():
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise InputError(f"{path}: model array {name!r} holds NaN or infinite values")
        if a.dtype.kind not in "fiub":
            raise InputError(f"{path}: model array {name!r} has dtype {a.dtype}, not numbers")
    if kind in ("attn_lstm", "lstm") and "n_steps" in arrays:
        n = arrays["n_steps"]
        if n.shape != () or int(n) != features.n_steps:
            raise InputError(f"{path}: network sequence length {n.tolist()} differs from the feature window "
                             f"{features.n_steps}")


#: Model kinds whose prediction of one satellite's sequence does not depend on the other rows
#: of the call: many epochs can be predicted at once with the same numbers (measured
#: bit-identical: XGBoost's trees; ONNX Runtime's LSTM, each sequence alone). Not attn_lstm
#: (its attention looks across the epoch's satellites) nor the SVM (its kernel sums round
#: differently in a larger call, ~1e-13, and are no faster).
ROW_INDEPENDENT_KINDS = frozenset({"xgboost", "lstm"})


class OnnxEpochNet:
    """Inference-only form of a network (``attn_lstm``, ``lstm``) for the gates: the model file's
    per-epoch ONNX graph on ONNX Runtime, its feature scaler and error scale; no torch.

    Built by :func:`load_model` with ``inference_only=True`` when the file's graph is the
    project exporter's graph of the file's weights (:func:`gate.onnx_graph.stored_graph_problem`).
    The numbers are those of :meth:`gate.nets.NetEstimator.predict_epoch` on its ONNX Runtime path
    (same graph, same session settings, same arithmetic after it), which the full estimator
    checks against the eager network when it opens the session; this form does not repeat that
    check (it needs torch). Only :meth:`predict_epoch` (one receiver epoch); whole feature sets
    (``predict_proba`` over groups) need the full estimator.
    """

    predicts_error = True

    def __init__(self, kind: str, scaler: FeatureScaler, n_steps: int, error_scale_m: float, blob: bytes):
        self.kind = kind
        self.scaler_ = scaler
        self.n_steps_ = int(n_steps)
        self.error_scale_m = float(error_scale_m)
        self.onnx_epoch_ = blob
        self._ort = onnx_session(blob)

    def predict_epoch(self, Z: NDArray[np.float32]) -> tuple[NDArray, NDArray]:
        """Normalised ``Z`` (n, T, 5) -> p(NLOS) (n,) and pseudorange error (n,), m."""
        return run_epoch_graph(self._ort, Z, self.error_scale_m)

    def compile_epoch_path(self) -> str:
        return "onnxruntime (stored graph, no torch)"


def _onnx_only(kind: str, params: dict, arrays: dict) -> OnnxEpochNet | None:
    """The torch-free :class:`OnnxEpochNet` of a network's arrays, or None when the file has no
    per-epoch graph, the graph is not the exporter's graph of these weights, or ONNX Runtime
    cannot open it (the caller then builds the full estimator)."""
    if kind not in ("attn_lstm", "lstm") or "onnx_epoch" not in arrays:
        return None
    blob = np.asarray(arrays["onnx_epoch"], dtype=np.uint8).tobytes()
    problem = stored_graph_problem(blob, [v for k, v in arrays.items() if k.startswith("net.")])
    if problem is not None:
        logger.info("%s: stored ONNX graph not used without torch (%s)", kind, problem)
        return None
    if not isinstance(params.get("error_scale_m"), (int, float)):  # saved files record it (get_params)
        return None
    try:
        return OnnxEpochNet(kind, FeatureScaler.from_arrays(arrays), int(arrays["n_steps"]),
                            float(params["error_scale_m"]), blob)
    except Exception as err:  # noqa: BLE001 - a graph ORT cannot open leaves the torch path
        logger.info("%s: ONNX Runtime cannot open the stored graph (%s)", kind, err)
        return None


def load_model(name_or_path: str | Path, *, inference_only: bool = False) -> NlosModel:
    """Read a model file (or a shipped model by name); warns on version mismatches.

    ``inference_only``: a network whose file holds the exporter's per-epoch ONNX graph of its
    weights comes back as an :class:`OnnxEpochNet` (per-epoch prediction only, torch not
    imported); what the gates use. Otherwise, and for every other file, the full estimator.

    Nothing in the file is trusted: the archive's array headers are bounded before numpy
    allocates (:func:`_check_archive`), ``allow_pickle=False``, hyper-parameters and the
    feature window are range-checked before a network is built, every learned number must be
    finite, and the model must predict finite probabilities on a probe input. A stored ONNX
    graph is used only if it is the project exporter's graph of these weights
    (:func:`gate.nets.stored_graph_problem`). Every failure is an :class:`InputError`.

    With ``inference_only`` the model is read once per process and file version (path, size,
    modification time, inode): every gate built on the same file shares it and must not change
    it (a gate only sets XGBoost's thread count, which does not change a prediction).
    A run of many logs builds each gate once per run (``fgo-compare``: 12 logs × xgboost
    reload a 0.1 s booster 12 times otherwise).
    """
    path = resolve_model_path(name_or_path)
    if inference_only:
        try:
            st = path.stat()
        except OSError as err:
            raise InputError(f"{path}: cannot read the model file ({err.strerror or err})") from None
        return _load_shared(str(path.resolve()), st.st_mtime_ns, st.st_size, st.st_ino)
    return _load(path, inference_only=False)


@functools.lru_cache(maxsize=8)
def _load_shared(path: str, _mtime_ns: int, _size: int, _inode: int) -> NlosModel:
    """:func:`load_model` with ``inference_only``, once per file version (the key's stat fields)."""
    return _load(Path(path), inference_only=True)


def _load(path: Path, *, inference_only: bool) -> NlosModel:
    _check_archive(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, KeyError) as err:
        raise InputError(f"{path}: not a readable model file ({type(err).__name__}: {err})") from None
    except Exception as err:  # noqa: BLE001 - BadZipFile, zlib.error from a damaged archive
        raise InputError(f"{path}: damaged model file ({type(err).__name__}: {err})") from None
    if "__meta__" not in arrays:
        raise InputError(f"{path}: not an fgo NLOS model file (no __meta__ record)")
    try:
        meta = _check_meta(path, json.loads(str(arrays.pop("__meta__"))))
    except (json.JSONDecodeError, RecursionError) as err:
        raise InputError(f"{path}: damaged model record: {err}") from None
    if meta.get("format") != MODEL_FORMAT:
        raise InputError(f"{path}: not an fgo NLOS model file (format {meta.get('format')!r})")
    if not isinstance(meta.get("format_version"), int) or meta["format_version"] > MODEL_FORMAT_VERSION:
        raise InputError(f"{path}: model file format {meta.get('format_version')} is newer than this toolkit reads "
                         f"({MODEL_FORMAT_VERSION})")
    kind = meta.get("kind")
    if kind not in _ESTIMATOR_HOMES:
        raise InputError(f"{path}: unknown model kind {kind!r}")
    versions = meta.get("versions", {})
    _check_versions(path, kind, versions if isinstance(versions, dict) else {})
    try:
        features = FeatureConfig.from_dict(meta.get("features", {}))
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"{path}: damaged feature settings ({type(err).__name__}: {err})") from None
    _check_arrays(path, kind, arrays, features)
    params = _params_from_json(meta.get("params", {}))
    try:
        est = _onnx_only(kind, params, arrays) if inference_only else None
        if est is None:
            est = _estimator_class(kind).from_arrays(params, arrays)
        if hasattr(est, "restore_learned_meta"):
            learned = meta.get("learned", {})
            est.restore_learned_meta(learned if isinstance(learned, dict) else {})
        model = NlosModel(kind, est, features, meta)
        # a probe epoch of three satellites: shapes that do not fit and degenerate numbers show here
        p, _ = model.predict_epoch(np.zeros((3, features.n_steps, len(FEATURE_NAMES)), dtype=np.float32))
    except FgoError:
        raise
    except KeyError as err:
        raise InputError(f"{path}: model file lacks array {err}") from None
    except TypeError as err:
        raise InputError(f"{path}: model parameters do not fit {kind}: {err}") from None
    except Exception as err:  # noqa: BLE001 - torch/xgboost/numpy raise many types on arrays that do not fit
        raise InputError(f"{path}: model arrays do not fit a {kind} model ({type(err).__name__}: "
                         f"{' '.join(str(err).split())[:200]})") from None
    if np.shape(p) != (3,) or not np.all((np.asarray(p) >= 0) & (np.asarray(p) <= 1)):
        raise InputError(f"{path}: the {kind} model does not give probabilities in [0, 1] (damaged model?)")
    return model


def _check_versions(path: Path, kind: str, written: dict) -> None:
    now = library_versions()
    checks = ["fgo_toolkit", "feature_version"]
    backend = _BACKEND[kind]
    if backend != "numpy":
        checks.append(backend)
    for key in checks:
        if key in written and written[key] != now[key]:
            warnings.warn(f"{path}: written by {key} {written[key]}, running {now[key]}; predictions may differ "
                          f"(retrain with fgo-train)", ModelVersionWarning, stacklevel=3)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


def _params_from_json(params: dict) -> dict:
    # JSON turns tuples into lists; the estimators' tuple parameters go back to tuples
    return {k: tuple(v) if isinstance(v, list) else v for k, v in params.items()}


# --------------------------------------------------------------------------- gates

class LearnedGate:
    """Excludes observations whose p(NLOS) from a trained model exceeds ``threshold``.

    Parameters
    ----------
    model : a shipped model's name or a model file path (default: the shipped model of
        this gate's kind). The file must hold a model of this gate's kind.
    threshold : exclusion threshold on p(NLOS).
    min_sigma_m : floor of the predicted error magnitude reported as ``sigma_m``.
    deweight : K ≥ 0; with K > 0 (networks only) each observation's sigma grows by K·|predicted
        error| in quadrature (``extra_sigma_m``).
    correct_bias : (networks only) report the predicted error as ``bias_m``: the run subtracts it
        from the pseudorange.
    threads : CPU threads of the per-epoch inference (torch's intra-op threads for the
        networks, XGBoost's ``nthread``). One epoch is ~20 sequences: splitting that work
        across threads costs more in synchronisation than it saves (XGBoost: 0.3 ms with
        one thread, 17 ms with two on a busy 2-core machine), and it leaves the other core
        to the smoother. For the networks this sets ``torch.set_num_threads`` for the process.

    The model is loaded when the gate is built (a bad path fails at once, not mid-run).
    """

    kind = ""
    needs_labels = False
    #: ranges of the parameters (``--gate-arg``), checked by :func:`gate.params.check_gate_params`
    #: before the gate is built: (kind, lo, hi, lo_open, hi_open)
    _parameter_constraints = {
        "threshold": ("float", 0.0, 1.0, False, False),
        "min_sigma_m": ("float", 0.0, None, True, False),
        "threads": ("int", 1, 256, False, False),
        "deweight": ("float", 0.0, None, False, False),
        "correct_bias": ("bool",),
        "model": ("str",),
    }

    def __init__(self, *, model: str | Path | None = None, threshold: float = 0.5, min_sigma_m: float = 0.5,
                 deweight: float = 0.0, correct_bias: bool = False, threads: int = 1):
        self.model = model
        self.threshold = threshold
        self.min_sigma_m = min_sigma_m
        self.deweight = deweight
        self.correct_bias = correct_bias
        self.threads = threads
        if not 0.0 <= float(threshold) <= 1.0:
            raise FgoError(f"{self.kind}: threshold must be in [0, 1], got {threshold}")
        if not float(deweight) >= 0.0:
            raise FgoError(f"{self.kind}: deweight must be >= 0, got {deweight}")
        self.model_ = load_model(self.kind if model is None else model, inference_only=True)
        #: the model file load_model read (the prefetch worker reads the same one)
        self.model_ref_ = str(resolve_model_path(self.kind if model is None else model).resolve())
        if self.model_.kind != self.kind:
            raise FgoError(f"{model}: holds a model of kind {self.model_.kind!r}, not {self.kind!r} "
                           f"(use --gate {self.model_.kind})")
        if (float(deweight) > 0 or correct_bias) and not self.model_.predicts_error:
            raise FgoError(f"{self.kind}: deweight and correct_bias need a model that predicts the pseudorange "
                           f"error (attn_lstm, lstm)")
        self.window_s = self.model_.features.window_s
        self._features = EpochFeatureBuilder(self.model_.features)
        self._stream_features: StreamFeatures | None = None
        self._prefetch: EpochPrefetch | None = None
        if isinstance(self.model_.estimator, OnnxEpochNet):
            logger.info("%s: per-epoch inference on %s", self.kind, self.model_.estimator.compile_epoch_path())
        elif self.kind in ("attn_lstm", "lstm"):
            import torch

            torch.set_num_threads(max(1, int(threads)))
            logger.info("%s: per-epoch inference on %s", self.kind, self.model_.estimator.compile_epoch_path())
        elif self.kind == "xgboost":
            self.model_.estimator.booster_.set_param({"nthread": max(1, int(threads))})

    def prepare(self, stream) -> None:
        """Gate hook (:func:`fgo.run.run_fgo` calls it once, before the first epoch, with the
        run's epoch stream): the sequences of the epochs with a fix are then built for blocks
        of epochs at once (:class:`gate.features.StreamFeatures`; the same numbers as from each
        epoch's window), and for the models of :data:`ROW_INDEPENDENT_KINDS` predicted for the
        block in one call too."""
        predict = self.model_.predict_epoch if self.model_.kind in ROW_INDEPENDENT_KINDS else None
        self._stream_features = StreamFeatures(stream, self.model_.features, predict=predict)
        if self._prefetch is not None:
            self._prefetch.close()
        self._prefetch = None
        if (predict is None and isinstance(self.model_.estimator, OnnxEpochNet)
                and prefetch_enabled(self._stream_features.feature_epochs.size)):
            # one ONNX call per epoch: made ahead in a worker process, on the other core
            self._prefetch = EpochPrefetch(stream, self.model_ref_, self._stream_features)

    def decide(self, epoch: GateEpoch, window: Sequence[GateEpoch], predicted: PredictedState) -> GateDecision:
        n = len(epoch)
        if n == 0:
            err = np.zeros(0) if self.model_.predicts_error else None
            p = np.zeros(0)
        else:
            sf = self._stream_features
            made = self._prefetch.get(epoch) if self._prefetch is not None else None
            if made is None and sf is not None:
                made = sf.predictions(epoch)
            if made is not None:
                p, err = made
            else:
                X = sf.get(epoch) if sf is not None else None
                if X is None:
                    X, _ = self._features(epoch, window)
                p, err = self.model_.predict_epoch(X)
        keep = ~(p > float(self.threshold))
        if err is None:
            return GateDecision(keep=keep, p_nlos=p)
        extra = float(self.deweight) * np.abs(err) if float(self.deweight) > 0 else None
        return GateDecision(keep=keep, p_nlos=p, sigma_m=np.maximum(np.abs(err), float(self.min_sigma_m)),
                            bias_m=err.copy() if self.correct_bias else None, extra_sigma_m=extra)


@register_gate("attn_lstm")
class AttnLstmGate(LearnedGate):
    """The paper's attention-enhanced LSTM as a gate (p(NLOS) and predicted error)."""

    kind = "attn_lstm"


@register_gate("lstm")
class LstmGate(LearnedGate):
    """The LSTM baseline (G. Zhang et al. 2021) as a gate (p(NLOS) and predicted error)."""

    kind = "lstm"


@register_gate("svm")
class SvmGate(LearnedGate):
    """The RBF SVM as a gate (p(NLOS) only)."""

    kind = "svm"


@register_gate("xgboost")
class XgboostGate(LearnedGate):
    """XGBoost as a gate (p(NLOS) only)."""

    kind = "xgboost"
