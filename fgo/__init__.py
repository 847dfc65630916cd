"""Tightly coupled GNSS/INS factor-graph smoother (GTSAM) with pluggable observation gates.

:mod:`fgo.run` runs a log (``run_fgo``), :mod:`fgo.smoother` holds the estimator, :mod:`fgo.cli`
the ``fgo-run`` command; docs/fgo.md describes the model.
"""
