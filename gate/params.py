"""Checks of a gate's parameters (``--gate-arg KEY=VALUE``) before the gate is built.

Ranges by parameter name (:data:`PARAMETER_CONSTRAINTS`), overridden by a gate class's own
``_parameter_constraints``; otherwise the kind of the constructor's default decides.
"""

from __future__ import annotations

import inspect

from gate.base import _REGISTRY, _load_gate_modules
from plumbing.cli_types import check_value

__all__ = ["PARAMETER_CONSTRAINTS", "check_gate_params"]

#: (kind, low, high, low open, high open) per parameter name, for every gate that has it.
PARAMETER_CONSTRAINTS: dict[str, tuple] = {
    "p_false_alarm": ("float", 0.0, 1.0, True, True),
    "threshold": ("float", 0.0, 1.0, False, False),
    "min_sigma_m": ("float", 0.0, None, True, False),
    "prediction_sigma_m": ("float", 0.0, None, True, False),
    "sigma_scale": ("float", 0.0, None, True, False),
    "min_satellites": ("int", 4, 200, False, False),
    "threads": ("int", 1, 256, False, False),
    "min_cn0_dbhz": ("float", 0.0, 100.0, False, False),
}


def _default_kind(default: object) -> str | None:
    if isinstance(default, bool):
        return "bool"
    if isinstance(default, int):
        return "int"
    if isinstance(default, float):
        return "float"
    if isinstance(default, str):
        return "str"
    return None


def check_gate_params(gate: str, params: dict[str, object]) -> dict[str, object]:
    """Check ``--gate-arg`` values of gate ``gate`` before the gate is built.

    Unknown keys are left to the gate's constructor (which reports them as bad parameters);
    ``model`` (a path or a shipped name) is left to the model loader. Raises InputError with
    the option, the key and the allowed range.
    """
    _load_gate_modules(gate)
    cls = _REGISTRY.get(gate)
    if cls is None:
        return dict(params)
    own = dict(getattr(cls, "_parameter_constraints", {}) or {})
    try:
        sig = inspect.signature(cls.__init__).parameters
    except (TypeError, ValueError):  # pragma: no cover - every gate is a plain class
        sig = {}
    checked: dict[str, object] = {}
    for key, value in params.items():
        if key == "model":
            checked[key] = value
            continue
        constraint = own.get(key) or PARAMETER_CONSTRAINTS.get(key)
        if constraint is None and key in sig:
            kind = _default_kind(sig[key].default)
            constraint = (kind,) if kind else None
        checked[key] = check_value(key, value, constraint) if constraint else value
    return checked
