"""Observation gates: decide which GNSS observations the smoother uses (see docs/fgo.md).

The interface and the registry are in :mod:`gate.base` (``make_gate``, ``register_gate``,
``GateEpoch``, ``PredictedState``); the rule gates in :mod:`gate.rules`.
"""
