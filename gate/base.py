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

The returned :class:`GateDecision` arrays are aligned with ``epoch``'s rows.

Gates register under a name with :func:`register_gate`; :func:`make_gate` builds one by
name (``fgo-run --gate NAME [--model PATH]``). The rule gates live in :mod:`gate.rules`,
learned gates in ``gate.learned``; both modules are imported on first use of the registry.

Plugins (docs/python_api.md): ``make_gate`` also takes

- ``package.module:Class``: the module is imported (from the current directory first, then
  ``sys.path``), the class must have ``decide`` and build with the given parameters;
- the name of an entry point in the group ``fgo.gates`` (:data:`ENTRY_POINT_GROUP`) of an
  installed distribution, e.g. ``[project.entry-points."fgo.gates"] my_gate =
  "my_package.gates:MyGate"``; built-in names take precedence.

A plugin keeps its class's ``name`` attribute as its name in outputs, or else gets the text it
was asked for by. Either way it is code the user chose to run, with the user's rights.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import logging
import os
import sys
from typing import Callable, Protocol, Sequence, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from plumbing.errors import FgoError, InputError
from epochs.types import GateDecision, GateEpoch, PredictedState, PredictionSource

__all__ = [
    "GateEpoch",
    "GateDecision",
    "PredictionSource",
    "PredictedState",
    "ObservationGate",
    "register_gate",
    "make_gate",
    "available_gates",
    "check_decision",
    "is_gate_path",
    "is_known_gate",
    "GATE_MODULES",
    "ENTRY_POINT_GROUP",
]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Modules that register gates when imported (in this order); missing ones are skipped.
GATE_MODULES = ("gate.rules", "gate.learned")
#: Entry-point group through which installed distributions offer gates (``name = "pkg.mod:Class"``).
ENTRY_POINT_GROUP = "fgo.gates"


@runtime_checkable
class ObservationGate(Protocol):
    """Decides which observations of an epoch the smoother uses.

    Attributes every gate has: ``name`` (its registry name, set by :func:`register_gate`),
    ``window_s`` (how many seconds of past epochs it wants in ``window``; 0 for none) and
    ``needs_labels`` (true if it reads :attr:`GateEpoch.nlos_label`: the run then refuses
    logs without ``/labels/nlos``).

    Optional: ``prepare(stream)``, called by :func:`fgo.run.run_fgo` once before the first
    epoch with the run's :class:`epochs.stream.EpochStream`, for work a gate can do for many
    epochs at once; its decisions must stay those of ``decide`` alone (the learned gates build
    their inputs per block of epochs, :class:`gate.features.StreamFeatures`).
    """

    name: str
    window_s: float
    needs_labels: bool

    def decide(self, epoch: GateEpoch, window: Sequence[GateEpoch], predicted: PredictedState) -> GateDecision:
        """Return keep (and optionally p_nlos, sigma_m), each ``(len(epoch),)``."""
        ...


_REGISTRY: dict[str, type] = {}
_loaded_modules: set[str] = set()
_PLUGINS: set[str] = set()  # registry names that are plugins (module:Class or entry points)
#: Protocol members a plugin must have (``name`` is given to it when missing).
_PLUGIN_MEMBERS = ("decide", "window_s", "needs_labels")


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
    rule gates never imports the learned gates' heavy dependencies); an ``until`` they do not
    register is then loaded as a plugin (:func:`_load_plugin`), into the registry under the
    text it was given. InputError when that plugin cannot be loaded."""
    if until is not None and is_gate_path(until):
        _load_plugin(until)  # never a built-in name: the gate modules are not needed
        return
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
    if until is not None and until not in _REGISTRY:
        _load_plugin(until)


def is_gate_path(name: str) -> bool:
    """True when ``name`` is a ``package.module:Class`` gate (imported, not looked up)."""
    return ":" in name


def is_known_gate(name: str) -> bool:
    """True when :func:`make_gate` will find ``name`` (building it may still fail): a
    registered gate, an ``fgo.gates`` entry point or a ``package.module:Class`` text. Imports
    only the gate modules up to the one registering ``name`` (no learned-gate dependencies
    for a rule gate)."""
    if is_gate_path(name):
        return True
    try:
        _load_gate_modules(until=name)
    except FgoError:  # an entry point that fails to load: make_gate reports why
        return True
    return name in _REGISTRY


def _entry_points() -> dict[str, object]:
    """The ``fgo.gates`` entry points of the installed distributions by name (the first of
    two with one name is used, with a warning). Reads metadata only: nothing is imported."""
    from importlib.metadata import entry_points

    found: dict[str, object] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in found:
            if found[ep.name].value != ep.value:
                logger.warning("two %s entry points named %r (%s, %s): using the first", ENTRY_POINT_GROUP,
                               ep.name, found[ep.name].value, ep.value)
            continue
        found[ep.name] = ep
    return found


def _one_line(err: BaseException) -> str:
    return f"{type(err).__name__}: {' '.join(str(err).split())}"


def _import_object(path: str, what: str) -> object:
    """The object ``package.module:Attr[.Attr]`` names; InputError (starting with ``what``) if
    the text is malformed, the module cannot be imported or the attribute is missing.

    The current directory is searched first, as ``python -m`` would, so a plugin next to the
    user's files works from a console script too (whose ``sys.path`` starts at its own
    folder); it is taken off ``sys.path`` again afterwards.
    """
    module_name, _sep, attr = (part.strip() for part in path.partition(":"))
    names = [*module_name.split("."), *attr.split(".")]
    if not module_name or not attr or not all(n.isidentifier() for n in names):
        raise InputError(f"{what}: expected package.module:Class, got {path!r}")
    cwd = os.getcwd()
    sys.path.insert(0, cwd)
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name and (module_name == err.name or module_name.startswith(err.name + ".")):
            raise InputError(f"{what}: no module named {err.name!r} (a plugin module must be importable: "
                             f"in the current directory or on PYTHONPATH)") from None
        raise InputError(f"{what}: importing {module_name} failed: {_one_line(err)}") from None
    except Exception as err:  # the plugin's own code failed: its message, not a traceback
        raise InputError(f"{what}: importing {module_name} failed: {_one_line(err)}") from None
    finally:
        with contextlib.suppress(ValueError):
            sys.path.remove(cwd)  # the first occurrence: the one inserted above
    obj: object = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise InputError(f"{what}: module {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def _load_plugin(name: str) -> None:
    """Register the plugin gate ``name`` (``package.module:Class`` or an entry-point name)
    under ``name``; nothing happens for a name that is neither (``make_gate`` reports it)."""
    if name in _REGISTRY:
        return
    if is_gate_path(name):
        what = f"gate {name!r}"
        cls = _import_object(name, what)
    else:
        ep = _entry_points().get(name)
        if ep is None:
            return
        dist = getattr(getattr(ep, "dist", None), "name", None)
        what = f"gate {name!r} (entry point {ep.value!r}{f' of {dist}' if dist else ''})"
        if not ep.attr:
            raise InputError(f"{what}: the entry point must name a class (package.module:Class)")
        cls = _import_object(f"{ep.module}:{ep.attr}", what)
    if not isinstance(cls, type):
        raise InputError(f"{what}: {cls!r} is not a class (a gate is a class with a decide() method)")
    if not callable(getattr(cls, "decide", None)):
        raise InputError(f"{what}: {cls.__name__} is not an observation gate: it has no decide(epoch, window, "
                         f"predicted) method (see gate.base.ObservationGate)")
    if not isinstance(getattr(cls, "name", None), str) or not cls.name:
        cls.name = name  # the text the user gave is its name in outputs, as a registry name would be
    _REGISTRY[name] = cls
    _PLUGINS.add(name)


def available_gates() -> tuple[str, ...]:
    """Names of every registered gate and of the ``fgo.gates`` entry points, sorted
    (``package.module:Class`` gates are not listed, even once loaded)."""
    _load_gate_modules()
    names = {n for n in _REGISTRY if not is_gate_path(n)}
    names.update(n for n in _entry_points() if not is_gate_path(n))
    return tuple(sorted(names))


def make_gate(name: str, **params: object) -> ObservationGate:
    """Build the gate registered as ``name`` with keyword ``params`` (e.g. ``model=PATH``).

    ``name`` may also be a plugin: ``package.module:Class`` or an ``fgo.gates`` entry point
    (module docstring).

    Raises :class:`~plumbing.errors.FgoError` for an unknown name (listing the known ones) or
    parameters the gate does not take; :class:`~plumbing.errors.InputError` for a plugin that
    cannot be imported, is not a gate, or fails to build.
    """
    _load_gate_modules(until=name)
    cls = _REGISTRY.get(name)
    if cls is None:
        raise FgoError(f"unknown gate {name!r}; known gates: {', '.join(available_gates())} "
                       f"(or a plugin: package.module:Class)")
    try:
        gate = cls(**params)
    except TypeError as err:
        raise FgoError(f"gate {name!r}: bad parameters {sorted(params)}: {err}") from None
    except Exception as err:
        if name not in _PLUGINS:
            raise
        raise InputError(f"gate {name!r}: building {cls.__name__} failed: {_one_line(err)}") from None
    if name in _PLUGINS:
        missing = [m for m in _PLUGIN_MEMBERS if not hasattr(gate, m)]
        if missing:
            raise InputError(f"gate {name!r}: {cls.__name__} is not an observation gate: it lacks "
                             f"{', '.join(missing)} (see gate.base.ObservationGate)")
    return gate


def check_decision(decision: GateDecision, n: int, gate_name: str) -> GateDecision:
    """Validate a gate's output for an epoch of ``n`` observations; FgoError if malformed."""
    keep = np.asarray(decision.keep)
    if keep.shape != (n,) or keep.dtype != np.bool_:
        raise FgoError(f"gate {gate_name!r} returned keep of shape {keep.shape} dtype {keep.dtype}, "
                       f"expected ({n},) bool")
    for field_name in ("p_nlos", "sigma_m", "bias_m", "extra_sigma_m"):
        v = getattr(decision, field_name)
        if v is not None and np.shape(v) != (n,):
            raise FgoError(f"gate {gate_name!r} returned {field_name} of shape {np.shape(v)}, expected ({n},)")
    # the two fields the run applies to the factors: a number that reaches the smoother must be finite
    # (NaN means "none"), a std must not be negative
    if decision.bias_m is not None and np.any(np.isinf(np.asarray(decision.bias_m, dtype=np.float64))):
        raise FgoError(f"gate {gate_name!r} returned an infinite bias_m")
    if decision.extra_sigma_m is not None:
        extra = np.asarray(decision.extra_sigma_m, dtype=np.float64)
        if np.any(np.isinf(extra) | (extra < 0)):
            raise FgoError(f"gate {gate_name!r} returned extra_sigma_m that is negative or infinite")
    return decision
