"""Tightly coupled GNSS/INS factor-graph smoother (GTSAM) with pluggable observation gates.

:mod:`fgo.run` runs a log (``run_fgo``), :mod:`fgo.smoother` holds the estimator (on the engines of
:mod:`fgo.engines`, configured by :mod:`fgo.config`), :mod:`fgo.cli` the smoother's command-line
options; the ``fgo-run`` command is :mod:`evaluation.run_cli`. docs/fgo.md describes the model.
"""
