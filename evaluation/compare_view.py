"""One Rerun recording with every gate of a comparison side by side (``fgo-compare --save``).

The recording is :func:`evaluation.rerun_view.log_runs` of the comparison's runs (the same code
path as ``fgo-run --save``, which is the comparison of one run): entity tree, timelines
(``gps_time`` on the GPS scale, ``elapsed``) and blueprint are documented there.
"""

from __future__ import annotations

from pathlib import Path

from evaluation.compare import Comparison
from evaluation.rerun_view import ViewRun, gate_entities, log_runs
from gnss_io.types import GnssLog

__all__ = ["gate_entities", "log_comparison"]


def log_comparison(comp: Comparison, log: GnssLog, *, save: Path | None = None, spawn: bool = False,
                   app_id: str = "fgo-compare", recording_id: str | None = None) -> None:
    """Send every run of ``comp`` to one Rerun recording (``save``: an ``.rrd`` file; else a
    viewer when ``spawn``), each labelled with its gate's label."""
    log_runs([ViewRun(r.key, r.result, r.h_err_m) for r in comp.runs], log, save=save, spawn=spawn,
             app_id=app_id, recording_id=recording_id or f"{app_id}-{Path(comp.log_path).stem or 'log'}")
