"""Features of the learned NLOS gates (paper Sec. II-C): five per satellite, as time series.

Per observation (satellite k at epoch t) the paper's five features,

=====  ===================  =====================================================
index  name                 meaning
=====  ===================  =====================================================
0      ``el_rad``           elevation at the receiver (single-point fix), rad
1      ``az_rad``           azimuth, clockwise from north, rad
2      ``cn0_dbhz``         carrier-to-noise density ratio, dB-Hz
3      ``ls_residual_m``    residual of the epoch's single-point LS fix, m
4      ``rss_m``            root-sum-square of that satellite's LS residuals over the
                            window, sqrt(sum_tau r_tau^2) (paper eq. 4), m
=====  ===================  =====================================================

are sampled on a grid of ``n_steps`` times ``t - (n_steps - 1 - j) * step_s`` (j = 0 ...
n_steps-1, the last step is the observation itself): a ``(T, 5)`` sequence per
observation. Default T = 5 steps of 1 s (a 4 s history): at the 5–11 m/s of the urban
presets that spans 20–45 m of road, about one to two building lots, so the window sees a
satellite's transition from free to blocked while staying local; longer windows mostly
mix neighbouring lots and cost inference time (the attention network's LSTMs run over T).
The grid is in seconds, not epochs, so a model trained on 1 Hz logs reads 5 Hz or 10 Hz
logs the same way: each step takes the same satellite's observation nearest in time
within ``step_s / 2``.

Steps where the satellite was not observed are filled with its nearest earlier observed
step (and the first observed step before it), so every sequence looks like a satellite
that kept its values; ``step_valid`` says which steps were real. The RSS sums only real
steps with a residual. A missing residual (observation not used by the LS fix) reads 0.

One pure kernel, :func:`build_sequences`, does this for any flat set of observations; it
serves the whole-log extraction for training and evaluation (:func:`log_features`,
cached as ``.npz`` keyed by the log file's SHA-256 and the feature settings) and the
per-epoch inference of the gates (:func:`epoch_features` from a
:class:`~gate.base.GateEpoch` and its window). Both read the epoch stream
(:mod:`epochs.stream`): the training rows are its feature rows (the gates' candidates of the
epochs whose single-point fix solved), their labels its labels, and a window holds only
epochs whose fix solved, so a gate at run time sees exactly the features of its training
rows.

Normalisation (:class:`FeatureScaler`): the residual and the RSS are heavy-tailed (metres
to hundreds of metres), so they pass through ``asinh(x / 1 m)`` first (linear below a
metre, logarithmic above, sign kept); then every feature is standardised with mean and
standard deviation fitted on the training observations. The fitted statistics travel in
the model file.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import secrets
import zipfile
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from epochs.labels import LABEL_TOLERANCE_S
from epochs.stream import StreamConfig, epoch_stream
from plumbing.errors import InputError
from gnss_io.types import GnssLog

__all__ = [
    "FEATURE_NAMES",
    "N_FEATURES",
    "FEATURE_VERSION",
    "FeatureConfig",
    "FeatureSet",
    "FeatureScaler",
    "build_sequences",
    "stream_sequences",
    "StreamFeatures",
    "features_from_log",
    "log_features",
    "load_feature_sets",
    "epoch_features",
    "EpochFeatureBuilder",
    "pack_groups",
    "file_sha256",
    "default_cache_dir",
]

logger = logging.getLogger(__name__)

FEATURE_NAMES = ("el_rad", "az_rad", "cn0_dbhz", "ls_residual_m", "rss_m")
N_FEATURES = len(FEATURE_NAMES)
#: Bumped whenever the extraction changes what it computes (invalidates caches).
FEATURE_VERSION = "1"

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FeatureConfig:
    """How sequences are built; saved in every model file.

    n_steps : sequence length T (steps, the last one is the observation itself).
    step_s : spacing of the steps, seconds.
    elevation_mask_deg : observations below are not candidates (as the smoother's default).
    label_tolerance_s : labels match observations within this time difference, s.
    """

    n_steps: int = 5
    step_s: float = 1.0
    elevation_mask_deg: float = 10.0
    label_tolerance_s: float = LABEL_TOLERANCE_S

    def __post_init__(self) -> None:
        if int(self.n_steps) < 1:
            raise InputError(f"n_steps must be >= 1, got {self.n_steps}")
        if not float(self.step_s) > 0:
            raise InputError(f"step_s must be > 0, got {self.step_s}")

    @property
    def window_s(self) -> float:
        """How far back (s) a gate needs past epochs: the oldest step plus its tolerance."""
        return (self.n_steps - 1) * self.step_s + 0.5 * self.step_s

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "FeatureConfig":
        return FeatureConfig(**{k: d[k] for k in ("n_steps", "step_s", "elevation_mask_deg", "label_tolerance_s")
                                if k in d})


# --------------------------------------------------------------------------- kernel

def build_sequences(t_gps_s: NDArray, key: NDArray, el_rad: NDArray, az_rad: NDArray, cn0_dbhz: NDArray,
                    ls_residual_m: NDArray, query: NDArray | None = None, *, n_steps: int = 5,
                    step_s: float = 1.0) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Feature sequences of the ``query`` observations from a flat set of observations.

    Parameters
    ----------
    t_gps_s : (N,) observation times, GPS seconds.
    key : (N,) integer satellite identity (same satellite and signal = same key).
    el_rad, az_rad, cn0_dbhz, ls_residual_m : (N,) per-observation values (residual NaN
        where the LS fix did not use the observation).
    query : (Q,) rows to build sequences for (default: every row).
    n_steps, step_s : the time grid (see the module docstring).

    Returns
    -------
    X : (Q, n_steps, 5) float32 features in physical units, in :data:`FEATURE_NAMES` order.
    step_valid : (Q, n_steps) true where the satellite was observed within ``step_s / 2``
        of the step time (the last step always is).

    Notes
    -----
    Pure and vectorised: observations are sorted once by (key, time) and every (query,
    step) pair is one ``searchsorted``; cost O((N + Q·T) log N). Never looks past the
    query's own time.
    """
    t = np.asarray(t_gps_s, dtype=np.float64)
    n = t.shape[0]
    qry = np.arange(n) if query is None else np.asarray(query, dtype=np.int64)
    T = int(n_steps)
    if n == 0 or qry.size == 0:
        return np.zeros((qry.size, T, N_FEATURES), np.float32), np.zeros((qry.size, T), bool)
    key = np.asarray(key)
    if key.dtype.kind in "iu" and key.min() >= 0 and key.max() < 1 << 20:
        key_rank = key  # small non-negative codes (EpochFeatureBuilder's) are ranks already
    else:
        _, key_rank = np.unique(key, return_inverse=True)
    t0 = float(t.min())
    # One sortable number per observation: satellites are `span` seconds apart, more than
    # any time difference searched, so a match within the tolerance is the same satellite.
    span = float(t.max() - t0) + 4.0 * T * step_s + 10.0
    c = key_rank.astype(np.float64) * span + (t - t0)
    order = np.argsort(c, kind="stable")
    cs = c[order]
    offsets = (np.arange(T, dtype=np.float64) - (T - 1)) * step_s
    target = c[qry][:, None] + offsets[None, :]
    pos = np.searchsorted(cs, target, side="left")
    lo = np.clip(pos - 1, 0, n - 1)
    hi = np.clip(pos, 0, n - 1)
    d_lo = np.abs(target - cs[lo])
    d_hi = np.abs(cs[hi] - target)
    take_hi = d_hi <= d_lo
    best = np.where(take_hi, hi, lo)
    dist = np.where(take_hi, d_hi, d_lo)
    valid = dist <= 0.5 * step_s + 1e-6
    valid[:, -1] = True  # the observation itself (distance 0; guards float round-off)
    rows = order[best]
    rows[:, -1] = qry

    # Fill unobserved steps from the nearest earlier observed step, leading ones from the first.
    steps = np.arange(T)
    last = np.maximum.accumulate(np.where(valid, steps[None, :], -1), axis=1)
    first = np.argmax(valid, axis=1)
    src = np.where(last >= 0, last, first[:, None])
    rows_filled = np.take_along_axis(rows, src, axis=1)

    res = np.asarray(ls_residual_m, dtype=np.float64)
    res_real = np.where(valid, res[rows], np.nan)
    rss = np.sqrt(np.nansum(res_real**2, axis=1))  # all-NaN rows sum to 0
    X = np.empty((qry.size, T, N_FEATURES), dtype=np.float32)
    X[..., 0] = np.asarray(el_rad, dtype=np.float64)[rows_filled]
    X[..., 1] = np.asarray(az_rad, dtype=np.float64)[rows_filled]
    X[..., 2] = np.asarray(cn0_dbhz, dtype=np.float64)[rows_filled]
    X[..., 3] = np.nan_to_num(res[rows_filled], nan=0.0)
    X[..., 4] = rss[:, None]
    return X, valid


# --------------------------------------------------------------------------- whole logs

@dataclass(frozen=True)
class FeatureSet:
    """Feature sequences of many observations (M rows), from one or more logs.

    Attributes
    ----------
    X : (M, T, 5) float32 features in physical units (:data:`FEATURE_NAMES`).
    step_valid : (M, T) bool, which steps were observed.
    group : (M,) int64 epoch id, unique across the logs of the set (the satellites of one
        epoch share it: the attention network sees them together).
    t_gps_s : (M,) observation time, GPS seconds.
    sat_id : (M,) satellite ids.
    nlos : (M,) int8 label (1 NLOS, 0 LOS, −1 unknown).
    pr_error_m : (M,) labelled pseudorange error, m (NaN unknown).
    source : (M,) int index into ``sources``.
    sources : the log files (or names) the rows come from.
    config : the :class:`FeatureConfig` used.
    """

    X: NDArray[np.float32]
    step_valid: NDArray[np.bool_]
    group: NDArray[np.int64]
    t_gps_s: FloatArray
    sat_id: NDArray[np.str_]
    nlos: NDArray[np.int8]
    pr_error_m: FloatArray
    source: NDArray[np.int64]
    sources: tuple[str, ...]
    config: FeatureConfig = field(default_factory=FeatureConfig)

    def __len__(self) -> int:
        return int(self.X.shape[0])

    @property
    def labelled(self) -> NDArray[np.bool_]:
        """(M,) rows with a 0/1 label."""
        return self.nlos >= 0

    def select(self, mask: NDArray[np.bool_]) -> "FeatureSet":
        m = np.asarray(mask)
        return FeatureSet(self.X[m], self.step_valid[m], self.group[m], self.t_gps_s[m], self.sat_id[m],
                          self.nlos[m], self.pr_error_m[m], self.source[m], self.sources, self.config)

    @staticmethod
    def concat(sets: Sequence["FeatureSet"]) -> "FeatureSet":
        """Rows of all ``sets`` (same config); epoch ids and sources are renumbered."""
        if not sets:
            raise InputError("no feature sets to concatenate")
        cfg = sets[0].config
        if any(s.config != cfg for s in sets):
            raise InputError("feature sets built with different settings cannot be combined")
        groups, sources, src_idx = [], [], []
        g_off = 0
        for s in sets:
            groups.append(s.group + g_off)
            g_off += int(s.group.max()) + 1 if len(s) else 0
            src_idx.append(s.source + len(sources))
            sources.extend(s.sources)
        return FeatureSet(
            np.concatenate([s.X for s in sets]), np.concatenate([s.step_valid for s in sets]),
            np.concatenate(groups), np.concatenate([s.t_gps_s for s in sets]),
            np.concatenate([s.sat_id for s in sets]), np.concatenate([s.nlos for s in sets]),
            np.concatenate([s.pr_error_m for s in sets]), np.concatenate(src_idx), tuple(sources), cfg)


def stream_sequences(stream, rows: NDArray[np.int64], config: FeatureConfig,
                     query: NDArray[np.int64] | None = None) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Feature sequences (:func:`build_sequences`) of an epoch stream's feature ``rows``
    (indices into its flat arrays, time order), for the rows ``query`` (positions in ``rows``;
    default all). The one place where the stream's columns become a model's inputs."""
    sat = stream.sat_id[rows]
    # Key = satellite: the candidates hold one (primary) signal per satellite and epoch.
    _, key = np.unique(sat, return_inverse=True)
    return build_sequences(stream.t_gps_s[rows], key, stream.el_rad[rows], stream.az_rad[rows],
                           stream.table.cn0_dbhz[rows], stream.ls_residual_m[rows], query,
                           n_steps=config.n_steps, step_s=config.step_s)


def features_from_log(log: GnssLog, config: FeatureConfig = FeatureConfig(), *, name: str = "log") -> FeatureSet:
    """The sequences and labels of the epoch stream's feature rows (see the module docstring)."""
    stream = epoch_stream(log, StreamConfig(elevation_mask_deg=config.elevation_mask_deg,
                                            label_tolerance_s=config.label_tolerance_s), name=name)
    rows = np.flatnonzero(stream.feature_row)
    t = stream.t_gps_s[rows]
    sat = stream.sat_id[rows]
    X, valid = stream_sequences(stream, rows, config)
    if stream.nlos is None:
        nlos, err = np.full(rows.size, -1, dtype=np.int8), np.full(rows.size, np.nan)
    else:
        nlos, err = stream.nlos[rows], stream.label_pr_error_m[rows]
    epoch = stream.epoch[rows]
    logger.info("%s: %d candidate observations in %d epochs (%d labelled)", name, rows.size,
                np.unique(epoch).size, int(np.sum(nlos >= 0)))
    return FeatureSet(X, valid, epoch.astype(np.int64), t, sat.astype("<U3"), nlos, err,
                      np.zeros(rows.size, dtype=np.int64), (name,), config)


def file_sha256(path: Path, chunk_bytes: int = 1 << 22) -> str:
    """Hex SHA-256 of a file's contents."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk_bytes)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def default_cache_dir() -> Path:
    """``$FGO_CACHE_DIR/features`` or ``~/.cache/fgo/features``."""
    base = os.environ.get("FGO_CACHE_DIR")
    return Path(base) / "features" if base else Path.home() / ".cache" / "fgo" / "features"


_CACHE_FIELDS = ("X", "step_valid", "group", "t_gps_s", "sat_id", "nlos", "pr_error_m")


def log_features(path: Path, config: FeatureConfig = FeatureConfig(), *, cache_dir: Path | None = None,
                 use_cache: bool = True, require_labels: bool = False) -> FeatureSet:
    """Features of one MCAP log, from the cache when the same file was extracted before.

    The cache entry is keyed by the file's SHA-256, :data:`FEATURE_VERSION` and ``config``;
    ``cache_dir`` defaults to :func:`default_cache_dir`. ``require_labels`` raises
    :class:`InputError` for a log without ``/labels/nlos``.
    """
    from gnss_io.log import SATELLITE_TOPICS, read_log

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such log file")
    digest = file_sha256(path)
    cfg_key = json.dumps({"v": FEATURE_VERSION, **config.to_dict()}, sort_keys=True)
    entry = hashlib.sha256((digest + cfg_key).encode()).hexdigest()[:32]
    cache_file = (Path(cache_dir) if cache_dir is not None else default_cache_dir()) / f"{entry}.npz"
    if use_cache and cache_file.is_file():
        try:
            with np.load(cache_file, allow_pickle=False) as z:
                has_labels = bool(z["has_labels"])
                if require_labels and not has_labels:
                    raise InputError(f"{path}: log has no NLOS labels (/labels/nlos)")
                cols = {k: z[k] for k in _CACHE_FIELDS}
            n = cols["X"].shape[0]
            logger.info("%s: features from cache %s", path, cache_file)
            return FeatureSet(**cols, source=np.zeros(n, np.int64), sources=(str(path),), config=config)
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as err:
            # a damaged entry (a killed writer of an older version, a full disk): derived data,
            # so extract again and let the write below replace it
            logger.warning("%s: unreadable feature cache %s (%s: %s); extracting again", path, cache_file,
                           type(err).__name__, err)
    log = read_log(path, topics=("obs", *SATELLITE_TOPICS, "labels"))
    has_labels = log.labels is not None and len(log.labels) > 0
    if require_labels and not has_labels:
        raise InputError(f"{path}: log has no NLOS labels (/labels/nlos)")
    fs = features_from_log(log, config, name=str(path))
    if use_cache:
        try:
            cache_file.parent.mkdir(parents=True, exist_ok=True)
            # A name of this process's own (concurrent fgo-eval runs share the cache), with the
            # .npz suffix numpy would otherwise append; renamed over the cache file when complete.
            tmp = cache_file.with_name(f".{cache_file.name}.{os.getpid()}.{secrets.token_hex(6)}.tmp.npz")
            try:
                np.savez_compressed(tmp, has_labels=np.array(has_labels),
                                    **{k: getattr(fs, k) for k in _CACHE_FIELDS})
                os.replace(tmp, cache_file)
            finally:
                tmp.unlink(missing_ok=True)
        except OSError as err:  # a read-only cache must not stop the work
            logger.warning("could not write feature cache %s: %s", cache_file, err)
    return fs


def load_feature_sets(paths: Iterable[Path], config: FeatureConfig = FeatureConfig(), *,
                      cache_dir: Path | None = None, use_cache: bool = True,
                      require_labels: bool = False) -> FeatureSet:
    """:func:`log_features` of several logs, concatenated."""
    sets = [log_features(p, config, cache_dir=cache_dir, use_cache=use_cache, require_labels=require_labels)
            for p in paths]
    return FeatureSet.concat(sets)


# --------------------------------------------------------------------------- per epoch

def epoch_features(epoch, window: Sequence, config: FeatureConfig) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Sequences ``(n, T, 5)`` and step validity ``(n, T)`` of one :class:`~gate.base.GateEpoch`.

    ``window`` holds the past GateEpochs (oldest first; entries at or after the epoch's
    time, older than the window, or without a single-point fix, are ignored). Same kernel as the whole-log extraction,
    so a gate sees exactly the features its model was trained on. Stateless; a gate that is
    called epoch after epoch uses an :class:`EpochFeatureBuilder` (same result, cached).
    """
    return EpochFeatureBuilder(config)(epoch, window)


class EpochFeatureBuilder:
    """Per-epoch feature sequences for a stream of GateEpochs, with a cache per epoch.

    Each GateEpoch's columns (time, satellite code, el, az, C/N0, residual) are stacked
    once into an (n, 6) array and kept (keyed by the epoch object) while the epoch can
    still be in a window; satellite ids map to integer codes through one dictionary, so a
    10 Hz window of ~45 epochs costs one concatenation and one kernel call.
    """

    def __init__(self, config: FeatureConfig, *, max_cached: int = 1024):
        self.config = config
        self.max_cached = max_cached
        self._codes: dict[str, int] = {}
        self._stacks: dict[int, tuple[object, NDArray[np.float64]]] = {}
        self._usable: dict[int, tuple[object, bool]] = {}

    def _in_windows(self, e) -> bool:
        """Whether epoch ``e`` can be a window step: it has observations and its fix solved
        (cached per epoch object: the check is a numpy reduction, and each epoch is asked once
        per epoch of the ~45 whose window it sits in; half the builder's time at 10 Hz)."""
        hit = self._usable.get(id(e))
        if hit is not None and hit[0] is e:
            return hit[1]
        ok = bool(len(e)) and e.spp_solved
        if len(self._usable) >= self.max_cached:  # dicts keep insertion order: drop the oldest half
            for k in list(self._usable)[: self.max_cached // 2]:
                del self._usable[k]
        self._usable[id(e)] = (e, ok)
        return ok

    def _stack(self, e) -> NDArray[np.float64]:
        hit = self._stacks.get(id(e))
        if hit is not None and hit[0] is e:
            return hit[1]
        codes = self._codes
        sats = e.sat_id.tolist()
        for sat in sats:
            if sat not in codes:
                codes[sat] = len(codes)
        n = len(sats)
        arr = np.empty((n, 6))
        arr[:, 0] = e.t_gps_s
        arr[:, 1] = [codes[sat] for sat in sats]
        arr[:, 2] = e.el_rad
        arr[:, 3] = e.az_rad
        arr[:, 4] = e.cn0_dbhz
        arr[:, 5] = e.ls_residual_m
        if len(self._stacks) >= self.max_cached:  # dicts keep insertion order: drop the oldest half
            for k in list(self._stacks)[: self.max_cached // 2]:
                del self._stacks[k]
        self._stacks[id(e)] = (e, arr)
        return arr

    def __call__(self, epoch, window: Sequence) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        cfg = self.config
        n = len(epoch)
        if n == 0:
            return np.zeros((0, cfg.n_steps, N_FEATURES), np.float32), np.zeros((0, cfg.n_steps), bool)
        t_now = epoch.t_gps_s
        t_old = t_now - cfg.window_s - 1e-6
        # Only epochs whose fix solved: their geometry is what training saw (module docstring).
        parts = [self._stack(w) for w in window if t_old <= w.t_gps_s < t_now - 1e-6 and self._in_windows(w)]
        parts.append(self._stack(epoch))
        a = parts[0] if len(parts) == 1 else np.concatenate(parts)
        m = a.shape[0]
        return build_sequences(a[:, 0], a[:, 1].astype(np.int64), a[:, 2], a[:, 3], a[:, 4], a[:, 5],
                               np.arange(m - n, m), n_steps=cfg.n_steps, step_s=cfg.step_s)


class StreamFeatures:
    """The feature sequences of a run's epoch stream, built ``block_epochs`` epochs at a time.

    A learned gate called epoch after epoch builds each epoch's sequences from its window
    (:class:`EpochFeatureBuilder`: a concatenation and a kernel call per epoch, ~0.3 ms at
    10 Hz with ~27 satellites). The epochs with a fix are the stream's feature rows, and their
    sequences are those of the whole stream (``tests/test_epoch_stream.py``: element by
    element), so here they are built for a block of epochs in one kernel call, with the
    feature rows of the ``window_s`` before the block as the past. :meth:`get` gives an
    epoch's sequences when it is one of the stream's feature epochs, as the stream holds it
    (same candidate rows, same elevations), else None (an epoch without a fix is evaluated
    at the smoother's prediction, see :meth:`epochs.stream.EpochStream.at_position`; the
    caller builds it from its window). The past is the stream's: this is for
    :func:`fgo.run.run_fgo`'s own window, not for an arbitrary one.
    """

    def __init__(self, stream, config: FeatureConfig, *, block_epochs: int = 256,
                 predict: Callable[[NDArray[np.float32]], tuple[NDArray, NDArray | None]] | None = None):
        self.stream, self.config, self.block_epochs = stream, config, max(int(block_epochs), 1)
        #: ``predict(X) -> (p, err or None)`` per row of a block, for a model whose prediction
        #: of a sequence does not depend on the other rows it is called with (:meth:`predictions`)
        self.predict = predict
        self._p: NDArray | None = None
        self._err: NDArray | None = None
        s = stream
        # the stream's own rule (EpochStream.feature_row), per epoch
        self._is_feature = np.zeros(s.n_epochs, dtype=bool)
        self._is_feature[s.epoch[s.feature_row]] = True
        self._feature_epochs = np.flatnonzero(self._is_feature)
        self._t_feature = s.epoch_t_gps_s[self._feature_epochs]  # strictly increasing (new times)
        self._lo = self._hi = 0  # epochs [lo, hi) built
        self._row0 = 0
        self._X = np.zeros((0, config.n_steps, N_FEATURES), np.float32)

    def get(self, epoch) -> NDArray[np.float32] | None:
        """``(n, T, 5)`` sequences of ``epoch`` (a GateEpoch of this stream), or None."""
        sl = self._rows(epoch)
        return None if sl is None else self._X[sl]

    def predictions(self, epoch) -> tuple[NDArray, NDArray | None] | None:
        """``predict``'s (p, err) of ``epoch``'s rows, made for the whole block at once, or None
        (no ``predict``, or not a feature epoch of this stream)."""
        if self.predict is None:
            return None
        sl = self._rows(epoch)
        if sl is None:
            return None
        return self._p[sl], None if self._err is None else self._err[sl]

    @property
    def feature_epochs(self) -> NDArray[np.int64]:
        """The stream's feature epochs (indices, increasing): those :meth:`get` answers for."""
        return self._feature_epochs

    def feature_index(self, epoch) -> int | None:
        """``epoch``'s index in the stream if it is one of its feature epochs as the stream
        holds it (same candidate rows, same elevations), else None. Reads only the stream:
        safe beside a thread that builds (:meth:`sequences_at`)."""
        s = self.stream
        i = int(epoch.index)
        if not 0 <= i < s.n_epochs or not self._is_feature[i]:
            return None
        a, b = int(s.start[i]), int(s.start[i + 1])
        if (len(epoch) != b - a or not np.array_equal(epoch.obs_row, s.row[a:b])
                or not np.array_equal(epoch.el_rad, s.el_rad[a:b])):
            return None
        return i

    def sequences_at(self, i: int) -> NDArray[np.float32]:
        """``(n, T, 5)`` sequences of the stream's feature epoch ``i`` (built with its block)."""
        sl = self._slice(i)  # first: it may build the block, which replaces self._X
        return self._X[sl]

    def _rows(self, epoch) -> slice | None:
        i = self.feature_index(epoch)
        return None if i is None else self._slice(i)

    def _slice(self, i: int) -> slice:
        if not self._lo <= i < self._hi:
            self._build(i)
        s = self.stream
        return slice(int(s.start[i]) - self._row0, int(s.start[i + 1]) - self._row0)

    def _build(self, i: int) -> None:
        s, cfg = self.stream, self.config
        lo, hi = i, min(i + self.block_epochs, s.n_epochs)
        r0, r1 = int(s.start[lo]), int(s.start[hi])
        # the past: feature epochs from the oldest time a window of epoch `lo` holds
        first = np.searchsorted(self._t_feature, s.epoch_t_gps_s[lo] - cfg.window_s - 1e-6, side="left")
        past0 = int(s.start[self._feature_epochs[first]]) if first < self._feature_epochs.size else r0
        c0 = min(past0, r0)
        rows = c0 + np.flatnonzero(s.feature_row[c0:r1])
        query = np.flatnonzero(rows >= r0)
        X = np.zeros((r1 - r0, cfg.n_steps, N_FEATURES), np.float32)
        if query.size:
            Xq, _valid = stream_sequences(s, rows, cfg, query)
            X[rows[query] - r0] = Xq
        self._lo, self._hi, self._row0, self._X = lo, hi, r0, X
        if self.predict is not None:
            p = np.full(r1 - r0, np.nan)
            err = None
            if query.size:
                pq, eq = self.predict(Xq)
                p[rows[query] - r0] = pq
                if eq is not None:
                    err = np.full(r1 - r0, np.nan)
                    err[rows[query] - r0] = eq
            self._p, self._err = p, err


# --------------------------------------------------------------------------- normalisation

@dataclass(frozen=True)
class FeatureScaler:
    """Per-feature transform + standardisation, fitted on training rows.

    ``mean`` and ``std`` (5,) are of the transformed features (residual and RSS through
    ``asinh(x / 1 m)``). Non-finite inputs (an unknown C/N0) map to 0, the training mean.
    """

    mean: NDArray[np.float64]
    std: NDArray[np.float64]

    #: features passed through asinh(x / 1 m) before standardising
    ASINH = (3, 4)

    @staticmethod
    def _transform(X: NDArray) -> NDArray[np.float64]:
        Z = np.asarray(X, dtype=np.float64).copy()
        for j in FeatureScaler.ASINH:
            Z[..., j] = np.arcsinh(Z[..., j])
        return Z

    @staticmethod
    def fit(X: NDArray) -> "FeatureScaler":
        """Fit on ``X`` of shape (M, T, 5) or (M, 5)."""
        Z = FeatureScaler._transform(X).reshape(-1, N_FEATURES)
        mean = np.nanmean(Z, axis=0)
        std = np.nanstd(Z, axis=0)
        std = np.where(np.isfinite(std) & (std > 1e-9), std, 1.0)
        return FeatureScaler(np.nan_to_num(mean), std)

    def __call__(self, X: NDArray) -> NDArray[np.float32]:
        """Normalised copy of ``X`` (..., 5), float32."""
        Z = (self._transform(X) - self.mean) / self.std
        return np.nan_to_num(Z, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)

    def to_arrays(self, prefix: str = "scaler.") -> dict[str, NDArray]:
        return {prefix + "mean": self.mean, prefix + "std": self.std}

    @staticmethod
    def from_arrays(arrays: dict, prefix: str = "scaler.") -> "FeatureScaler":
        return FeatureScaler(np.asarray(arrays[prefix + "mean"], np.float64), np.asarray(arrays[prefix + "std"], np.float64))


# --------------------------------------------------------------------------- packing

def pack_groups(group: NDArray) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], int]:
    """Layout of rows into padded (G, S_max) epoch slots, keeping the rows' order per group.

    Returns ``(g, s, order, s_max)``: row i goes to slot ``(g[i], s[i])``; ``order`` lists
    the distinct group ids (``g`` indexes it).
    """
    grp = np.asarray(group)
    if grp.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), 0
    uniq, g = np.unique(grp, return_inverse=True)
    idx = np.argsort(g, kind="stable")
    counts = np.bincount(g, minlength=uniq.size)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    s = np.empty(grp.size, dtype=np.int64)
    s[idx] = np.arange(grp.size) - np.repeat(starts, counts)
    return g.astype(np.int64), s, uniq.astype(np.int64), int(counts.max())
