"""The classical NLOS classifiers of the paper: SVM (RBF, C = 1) and XGBoost (200 trees, lr 1.0).

Both see each observation on its own: its (T, 5) feature sequence, normalised with the
training statistics (:class:`~gate.features.FeatureScaler`) and flattened to T·5 inputs,
the same information the networks get per satellite. They classify only (paper Sec.
III-C); ``predict_error_m`` returns None.

``svm``: :class:`sklearn.svm.SVC` with an RBF kernel, C = 1 and ``gamma="scale"``. Kernel
SVMs train in O(n²)–O(n³), so at most ``max_train_samples`` rows (default 20 000, drawn at
random with the seed) train it; the fit logs how many it used. ``balanced=True`` first
undersamples the majority class to the size of the minority class (the paper's SVM*).
p(NLOS) is Platt's sigmoid of the decision function, fitted on ``calibration_samples``
further training rows the SVM did not see. The model file keeps the support vectors,
dual coefficients, intercept, gamma and the sigmoid: the decision function is evaluated
with numpy (no pickle).

``xgboost``: :class:`xgboost.XGBClassifier` with 200 trees, learning rate 1.0 and the
library's other defaults (depth 6, histogram trees); stored in XGBoost's own portable
UBJSON format inside the model file.
"""

from __future__ import annotations

import inspect
import logging
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from gate.features import N_FEATURES, FeatureScaler
from plumbing.errors import FgoError, InputError

__all__ = ["SvmClassifier", "XgbClassifier", "rbf_decision_function"]

logger = logging.getLogger(__name__)


def _flatten(scaler: FeatureScaler, X: NDArray) -> NDArray[np.float32]:
    X = np.asarray(X)
    if X.ndim == 2:
        X = X[:, None, :]
    if X.ndim != 3 or X.shape[2] != N_FEATURES:
        raise InputError(f"X must have shape (n, T, {N_FEATURES}), got {X.shape}")
    Z = scaler(X)
    return Z.reshape(Z.shape[0], -1)


def rbf_decision_function(Z: NDArray, support_vectors: NDArray, dual_coef: NDArray, intercept: float,
                          gamma: float, *, chunk_rows: int = 1024) -> NDArray[np.float64]:
    """SVC decision function ``sum_i a_i exp(-gamma |z - sv_i|^2) + b`` for rows of ``Z`` (n, d).

    ``support_vectors`` (m, d), ``dual_coef`` (m,). Evaluated in row chunks so memory stays
    at ``chunk_rows × m`` floats.
    """
    Z = np.asarray(Z, dtype=np.float64)
    sv = np.asarray(support_vectors, dtype=np.float64)
    a = np.asarray(dual_coef, dtype=np.float64).ravel()
    sv_sq = np.einsum("ij,ij->i", sv, sv)
    out = np.empty(Z.shape[0])
    for i in range(0, Z.shape[0], chunk_rows):
        z = Z[i:i + chunk_rows]
        d2 = np.einsum("ij,ij->i", z, z)[:, None] + sv_sq[None, :] - 2.0 * (z @ sv.T)
        out[i:i + chunk_rows] = np.exp(-gamma * np.maximum(d2, 0.0)) @ a + intercept
    return out


class _Classical:
    kind = "classical"
    predicts_error = False

    def get_params(self) -> dict:
        names = [p for p in inspect.signature(type(self).__init__).parameters if p != "self"]
        return {k: getattr(self, k) for k in names}

    def _check_fitted(self) -> None:
        if not hasattr(self, "scaler_"):
            raise FgoError(f"{type(self).__name__} is not fitted")

    def predict(self, X: NDArray, *, groups: NDArray | None = None, threshold: float = 0.5) -> NDArray[np.int8]:
        """(n,) 1 where p(NLOS) > ``threshold``."""
        return (self.predict_proba(X, groups=groups)[:, 1] > threshold).astype(np.int8)

    def predict_error_m(self, X: NDArray, *, groups: NDArray | None = None) -> None:
        """Classical models predict no pseudorange error."""
        return None

    def learned_meta(self) -> dict:
        return dict(getattr(self, "fit_info_", {}))

    def restore_learned_meta(self, learned: dict) -> None:
        """Inverse of :meth:`learned_meta` (a loaded model keeps its training record)."""
        self.fit_info_ = dict(learned)


class SvmClassifier(_Classical):
    """RBF support-vector classifier (``svm``; ``balanced=True`` is the paper's SVM*).

    Parameters
    ----------
    C : penalty (paper: 1.0).
    gamma : RBF width, ``"scale"`` (1 / (d · var(Z))) or a number.
    balanced : undersample the majority class to equal classes before training.
    max_train_samples : the most rows the SVM trains on (random subsample).
    calibration_samples : rows (not used for training) fitting the probability sigmoid.
    seed : subsampling seed.
    """

    kind = "svm"

    def __init__(self, *, C: float = 1.0, gamma: str | float = "scale", balanced: bool = False,
                 max_train_samples: int = 20000, calibration_samples: int = 5000, seed: int = 0):
        self.C = C
        self.gamma = gamma
        self.balanced = balanced
        self.max_train_samples = max_train_samples
        self.calibration_samples = calibration_samples
        self.seed = seed

    def fit(self, X: NDArray, y: NDArray, *, groups: NDArray | None = None, error_m: NDArray | None = None,
            sample_weight: NDArray | None = None, progress: Callable[[int, int, dict], None] | None = None,
            **_: object) -> "SvmClassifier":
        """Train on labelled rows of ``X`` (n, T, 5) / ``y`` (n,) (rows with y < 0 are ignored).

        ``sample_weight`` (n,) ≥ 0: per-row weight of the SVM's penalty and of the Platt fit
        (checked by :func:`gate.train.row_weights`)."""
        from sklearn.linear_model import LogisticRegression
        from sklearn.svm import SVC

        y = np.asarray(y)
        lab = np.flatnonzero(y >= 0)
        if lab.size == 0 or np.unique(y[lab]).size < 2:
            raise InputError("SVM training needs labelled rows of both classes")
        rng = np.random.default_rng(int(self.seed))
        self.scaler_ = FeatureScaler.fit(np.asarray(X)[lab])
        pool = lab
        if self.balanced:
            pos, neg = lab[y[lab] == 1], lab[y[lab] == 0]
            k = min(pos.size, neg.size)
            pool = np.concatenate([rng.choice(pos, k, replace=False), rng.choice(neg, k, replace=False)])
        pool = rng.permutation(pool)
        n_fit = min(int(self.max_train_samples), pool.size)
        fit_rows, rest = pool[:n_fit], pool[n_fit:]
        if rest.size < 200:  # small sets: calibrate on the training rows themselves
            rest = fit_rows
        cal_rows = rest[: int(self.calibration_samples)]
        Z = _flatten(self.scaler_, np.asarray(X)[fit_rows])
        logger.info("svm: training on %d of %d labelled rows%s", n_fit, lab.size,
                    " (balanced classes)" if self.balanced else "")
        if n_fit < lab.size:
            logger.warning("svm: kernel SVM training is O(n^2): subsampled %d of %d labelled rows", n_fit, lab.size)
        svc = SVC(C=float(self.C), kernel="rbf", gamma=self.gamma, random_state=int(self.seed))
        w = None if sample_weight is None else np.asarray(sample_weight, np.float64)
        svc.fit(Z, y[fit_rows].astype(np.int64), sample_weight=None if w is None else w[fit_rows])
        if list(svc.classes_) != [0, 1]:
            raise InputError(f"SVM classes must be 0/1, got {svc.classes_}")
        self.support_vectors_ = svc.support_vectors_.astype(np.float32)
        self.dual_coef_ = svc.dual_coef_.ravel().astype(np.float64)
        self.intercept_ = float(svc.intercept_[0])
        self.gamma_ = float(svc._gamma)
        f_cal = self.decision_function(np.asarray(X)[cal_rows])
        lr = LogisticRegression(C=1e6).fit(f_cal[:, None], y[cal_rows].astype(np.int64),
                                           sample_weight=None if w is None else w[cal_rows])
        self.platt_a_ = float(lr.coef_[0, 0])
        self.platt_b_ = float(lr.intercept_[0])
        self.fit_info_ = {"n_train_rows": int(n_fit), "n_labelled_rows": int(lab.size),
                          "n_calibration_rows": int(cal_rows.size), "n_support_vectors": int(self.dual_coef_.size)}
        if progress is not None:
            progress(1, 1, {"support_vectors": float(self.dual_coef_.size)})
        return self

    def decision_function(self, X: NDArray) -> NDArray[np.float64]:
        """(n,) signed distance to the boundary (positive: NLOS)."""
        self._check_fitted()
        return rbf_decision_function(_flatten(self.scaler_, X), self.support_vectors_, self.dual_coef_,
                                     self.intercept_, self.gamma_)

    def predict_proba(self, X: NDArray, *, groups: NDArray | None = None) -> NDArray[np.float64]:
        """(n, 2) probabilities of LOS and NLOS (Platt's sigmoid of the decision function)."""
        if np.asarray(X).shape[0] == 0:
            return np.zeros((0, 2))
        f = self.decision_function(X)
        p = 1.0 / (1.0 + np.exp(-(self.platt_a_ * f + self.platt_b_)))
        return np.stack([1.0 - p, p], axis=1)

    def to_arrays(self) -> dict[str, NDArray]:
        self._check_fitted()
        return {**self.scaler_.to_arrays(), "svm.support_vectors": self.support_vectors_,
                "svm.dual_coef": self.dual_coef_,
                "svm.scalars": np.array([self.intercept_, self.gamma_, self.platt_a_, self.platt_b_])}

    @classmethod
    def from_arrays(cls, params: dict, arrays: dict) -> "SvmClassifier":
        est = cls(**params)
        est.scaler_ = FeatureScaler.from_arrays(arrays)
        est.support_vectors_ = np.asarray(arrays["svm.support_vectors"], np.float32)
        est.dual_coef_ = np.asarray(arrays["svm.dual_coef"], np.float64)
        est.intercept_, est.gamma_, est.platt_a_, est.platt_b_ = (float(v) for v in arrays["svm.scalars"])
        return est


class XgbClassifier(_Classical):
    """Gradient-boosted trees (``xgboost``).

    Parameters
    ----------
    n_estimators : trees (paper: 200).
    learning_rate : shrinkage (paper: 1.0).
    max_depth : tree depth (XGBoost's default 6).
    n_jobs : threads.
    seed : random state.
    """

    kind = "xgboost"

    def __init__(self, *, n_estimators: int = 200, learning_rate: float = 1.0, max_depth: int = 6, n_jobs: int = 2,
                 seed: int = 0):
        self.n_estimators = n_estimators
        self.learning_rate = learning_rate
        self.max_depth = max_depth
        self.n_jobs = n_jobs
        self.seed = seed

    def fit(self, X: NDArray, y: NDArray, *, groups: NDArray | None = None, error_m: NDArray | None = None,
            sample_weight: NDArray | None = None, progress: Callable[[int, int, dict], None] | None = None,
            **_: object) -> "XgbClassifier":
        """Train on labelled rows of ``X`` (n, T, 5) / ``y`` (n,) (rows with y < 0 are ignored);
        ``sample_weight`` (n,) ≥ 0: per-row weight in the boosting loss."""
        import xgboost as xgb

        y = np.asarray(y)
        lab = np.flatnonzero(y >= 0)
        if lab.size == 0 or np.unique(y[lab]).size < 2:
            raise InputError("XGBoost training needs labelled rows of both classes")
        self.scaler_ = FeatureScaler.fit(np.asarray(X)[lab])
        clf = xgb.XGBClassifier(n_estimators=int(self.n_estimators), learning_rate=float(self.learning_rate),
                                max_depth=int(self.max_depth), n_jobs=int(self.n_jobs), random_state=int(self.seed),
                                tree_method="hist")
        w = None if sample_weight is None else np.asarray(sample_weight, np.float64)
        clf.fit(_flatten(self.scaler_, np.asarray(X)[lab]), y[lab].astype(np.int64),
                sample_weight=None if w is None else w[lab])
        self.booster_ = clf.get_booster()
        self.booster_.set_param({"nthread": int(self.n_jobs)})
        self.fit_info_ = {"n_train_rows": int(lab.size)}
        if progress is not None:
            progress(1, 1, {"trees": float(self.n_estimators)})
        return self

    def predict_proba(self, X: NDArray, *, groups: NDArray | None = None) -> NDArray[np.float64]:
        """(n, 2) probabilities of LOS and NLOS."""
        self._check_fitted()
        if np.asarray(X).shape[0] == 0:
            return np.zeros((0, 2))
        p = np.asarray(self.booster_.inplace_predict(_flatten(self.scaler_, X)), dtype=np.float64)
        return np.stack([1.0 - p, p], axis=1)

    def to_arrays(self) -> dict[str, NDArray]:
        self._check_fitted()
        raw = self.booster_.save_raw(raw_format="ubj")
        return {**self.scaler_.to_arrays(), "xgb.ubj": np.frombuffer(bytes(raw), dtype=np.uint8)}

    @classmethod
    def from_arrays(cls, params: dict, arrays: dict) -> "XgbClassifier":
        import xgboost as xgb

        est = cls(**params)
        est.scaler_ = FeatureScaler.from_arrays(arrays)
        booster = xgb.Booster()
        booster.load_model(bytearray(np.asarray(arrays["xgb.ubj"], np.uint8).tobytes()))
        booster.set_param({"nthread": int(est.n_jobs)})
        est.booster_ = booster
        return est
