"""Example scripts; a package so that ``--gate examples.custom_gate:MyGate`` imports from the repository root."""
