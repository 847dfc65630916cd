"""The observation-gate interface: what a gate sees, what it returns, and the registry by name.

A gate decides, for every candidate pseudorange of one receiver epoch, whether the smoother
uses it, and may say how likely it is NLOS and how large its error probably is:

    decision = gate.decide(epoch, window, predicted)

- ``epoch`` (:class:`GateEpoch`): the epoch's candidate observations (one primary signal per
  satellite with a valid ephemeris) with their geometry: satellite states, elevation/azimuth,
  corrected pseudorange, the model sigma and the single-point least-squares residual.
- ``window``: the :class:`GateEpoch` s of the past ``gate.window_s`` seconds, oldest first
  (learned gates build time series from it, e.g. the RSS of LS residuals per satellite).
- ``predicted`` (:class:`PredictedState`): the smoother's prediction for this epoch (antenna
  position, velocity, receiver clock per constellation), or the epoch's single-point fix
  before the smoother has started.

The returned :class:`~gnss_io.types.GateDecision` arrays are aligned with ``epoch``'s rows.

Gates register under a name with :func:`register_gate`; :func:`make_gate` builds one by
name (``fgo-run --gate NAME [--model PATH]``). The rule gates live in :mod:`gate.rules`,
learned gates in ``gate.learned``; both modules are imported on first use of the registry.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
from dataclasses import dataclass
from enum import Enum
from typing import Callable, Protocol, Sequence, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from gnss_io.errors import FgoError
from gnss_io.types import Epoch, GateDecision

__all__ = [
    "GateEpoch",
    "PredictionSource",
    "PredictedState",
    "ObservationGate",
    "register_gate",
    "make_gate",
    "available_gates",
    "check_decision",
    "GATE_MODULES",
]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Modules that register gates when imported (in this order); missing ones are skipped.
GATE_MODULES = ("gate.rules", "gate.learned")


@dataclass(frozen=True)
class GateEpoch:
    """One receiver epoch as the gates see it: candidate observations ``(n,)`` with geometry.

    Attributes
    ----------
    epoch : the candidate observations themselves (a row subset of the log's epoch).
    index : epoch number in the log (0-based).
    obs_row : (n,) row of each observation in the log's :class:`~gnss_io.types.ObservationTable`.
    clock_system : (n,) receiver-clock constellation of each row (``J`` uses ``G``).
    sat_p_ecef_m : (n, 3) satellite position at transmit time, ECEF of that time, m.
    sat_v_ecef_mps : (n, 3) satellite velocity, m/s.
    sat_clk_s : (n,) satellite clock offset (incl. relativity and group delay), s.
    sat_clk_drift_sps : (n,) satellite clock drift, s/s.
    el_rad, az_rad : (n,) elevation and azimuth (clockwise from north) at the receiver, rad.
    pr_corrected_m : (n,) ρ + c·dt_sat − iono − tropo: geometric range + Sagnac + receiver clock.
    pr_sigma_m : (n,) pseudorange sigma of the noise model (elevation and C/N0), m.
    ls_residual_m : (n,) residual of the epoch's single-point LS fix, m (NaN when not used).
    spp_p_ecef_m : (3,) the epoch's single-point fix, NaN when not solved.
    nlos_label : (n,) int8 labels from ``/labels/nlos`` (1 NLOS, 0 LOS, −1 unknown), or None
        when the log has no labels (only the oracle reads them).
    label_pr_error_m : (n,) labelled true pseudorange error, m (NaN unknown), or None.
    """

    epoch: Epoch
    index: int
    obs_row: NDArray[np.int64]
    clock_system: NDArray[np.str_]
    sat_p_ecef_m: FloatArray
    sat_v_ecef_mps: FloatArray
    sat_clk_s: FloatArray
    sat_clk_drift_sps: FloatArray
    el_rad: FloatArray
    az_rad: FloatArray
    pr_corrected_m: FloatArray
    pr_sigma_m: FloatArray
    ls_residual_m: FloatArray
    spp_p_ecef_m: FloatArray
    nlos_label: NDArray[np.int8] | None = None
    label_pr_error_m: FloatArray | None = None

    def __len__(self) -> int:
        return len(self.epoch)

    @property
    def t_gps_s(self) -> float:
        return self.epoch.t_gps_s

    @property
    def sat_id(self) -> NDArray[np.str_]:
        return self.epoch.sat_id

    @property
    def cn0_dbhz(self) -> FloatArray:
        return self.epoch.cn0_dbhz

    @property
    def spp_solved(self) -> bool:
        return bool(np.all(np.isfinite(self.spp_p_ecef_m)))


class PredictionSource(Enum):
    """Where a :class:`PredictedState` comes from."""

    NONE = "none"            # nothing known yet: the gate must work from the epoch alone
    SPP = "spp"              # the epoch's own single-point fix (smoother not started)
    SMOOTHER = "smoother"    # the smoother's estimate at the previous epoch, propagated


@dataclass(frozen=True)
class PredictedState:
    """The receiver state expected at an epoch, before its observations are used.

    Attributes
    ----------
    t_gps_s : epoch time, GPS seconds.
    source : what the prediction is based on.
    p_ecef_m : (3,) antenna phase-centre position, ECEF m (NaN when ``source`` is NONE).
    v_ecef_mps : (3,) antenna velocity, ECEF m/s (NaN when unknown).
    systems : constellation letters naming the entries of ``clk_m``.
    clk_m : (S,) receiver clock bias c·dt_rx per constellation, m (NaN when unknown).
    clk_drift_mps : receiver clock drift c·d(dt_rx)/dt, m/s (NaN when unknown).
    p_sigma_m : one-sigma uncertainty of each position coordinate, m (NaN when unknown).
    """

    t_gps_s: float
    source: PredictionSource
    p_ecef_m: FloatArray
    v_ecef_mps: FloatArray
    systems: tuple[str, ...]
    clk_m: FloatArray
    clk_drift_mps: float = float("nan")
    p_sigma_m: float = float("nan")

    @staticmethod
    def unknown(t_gps_s: float, systems: tuple[str, ...] = ()) -> "PredictedState":
        nan3 = np.full(3, np.nan)
        return PredictedState(t_gps_s, PredictionSource.NONE, nan3, nan3.copy(), systems,
                              np.full(len(systems), np.nan))

    @property
    def known(self) -> bool:
        return self.source is not PredictionSource.NONE and bool(np.all(np.isfinite(self.p_ecef_m)))

    def clock_of(self, clock_system: NDArray[np.str_]) -> FloatArray:
        """Receiver clock (m) for each row's constellation, shape ``(n,)``; NaN if not predicted."""
        out = np.full(np.shape(clock_system), np.nan)
        for j, s in enumerate(self.systems):
            out[clock_system == s] = self.clk_m[j]
        return out


@runtime_checkable
class ObservationGate(Protocol):
    """Decides which observations of an epoch the smoother uses.

    Attributes every gate has: ``name`` (its registry name, set by :func:`register_gate`),
    ``window_s`` (how many seconds of past epochs it wants in ``window``; 0 for none) and
    ``needs_labels`` (true if it reads :attr:`GateEpoch.nlos_label`: the run then refuses
    logs without ``/labels/nlos``).
    """

    name: str
    window_s: float
    needs_labels: bool

    def decide(self, epoch: GateEpoch, window: Sequence[GateEpoch], predicted: PredictedState) -> GateDecision:
        """Return keep (and optionally p_nlos, sigma_m), each ``(len(epoch),)``."""
        ...


_REGISTRY: dict[str, type] = {}
_loaded_modules: set[str] = set()


def register_gate(name: str) -> Callable[[type], type]:
    """Class decorator: register a gate class under ``name`` (sets ``cls.name``)."""
    def deco(cls: type) -> type:
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise ValueError(f"gate name {name!r} registered twice ({_REGISTRY[name].__name__}, {cls.__name__})")
        cls.name = name
        _REGISTRY[name] = cls
        return cls
    return deco


def _load_gate_modules(until: str | None = None) -> None:
    """Import the gate modules in order, stopping once ``until`` is registered (so running the
    rule gates never imports the learned gates' heavy dependencies)."""
    for mod in GATE_MODULES:
        if until is not None and until in _REGISTRY:
            return
        if mod in _loaded_modules:
            continue
        _loaded_modules.add(mod)
        if mod == "gate.rules" or importlib.util.find_spec(mod) is not None:
            try:
                importlib.import_module(mod)
            except ImportError as err:  # e.g. a learned-gate dependency missing: rule gates still work
                logger.warning("gates from %s unavailable: %s", mod, err)


def available_gates() -> tuple[str, ...]:
    """Names of every registered gate, sorted."""
    _load_gate_modules()
    return tuple(sorted(_REGISTRY))


def make_gate(name: str, **params: object) -> ObservationGate:
    """Build the gate registered as ``name`` with keyword ``params`` (e.g. ``model=PATH``).

    Raises :class:`~gnss_io.errors.FgoError` for an unknown name (listing the known ones) or
    parameters the gate does not take.
    """
    _load_gate_modules(until=name)
    cls = _REGISTRY.get(name)
    if cls is None:
        raise FgoError(f"unknown gate {name!r}; known gates: {', '.join(available_gates())}")
    try:
        return cls(**params)
    except TypeError as err:
        raise FgoError(f"gate {name!r}: bad parameters {sorted(params)}: {err}") from None


def check_decision(decision: GateDecision, n: int, gate_name: str) -> GateDecision:
    """Validate a gate's output for an epoch of ``n`` observations; FgoError if malformed."""
    keep = np.asarray(decision.keep)
    if keep.shape != (n,) or keep.dtype != np.bool_:
        raise FgoError(f"gate {gate_name!r} returned keep of shape {keep.shape} dtype {keep.dtype}, "
                       f"expected ({n},) bool")
    for field_name in ("p_nlos", "sigma_m"):
        v = getattr(decision, field_name)
        if v is not None and np.shape(v) != (n,):
            raise FgoError(f"gate {gate_name!r} returned {field_name} of shape {np.shape(v)}, expected ({n},)")
    return decision
