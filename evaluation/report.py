"""The paper's experiments as one reproducible Markdown report (what ``fgo-report`` does).

:func:`run_report` runs :func:`evaluation.experiments.run_experiments` (data, training,
evaluation, smoother runs) on local worker processes, derives the findings and renders them
(:mod:`evaluation.report_md`, next to the paper's numbers in :mod:`evaluation.paper`), and
writes ``report.md``, ``report.json`` and ``figures/report_*.png``.

Experiments: data-set statistics (Tables I, IV); NLOS classification in distribution
(Tables II, III) and across data sets (Table V, plus the real Berlin labels); pseudorange
error prediction (Fig. 5); ablations of the network (Table VI); feature permutation
importance (Fig. 6); NLOS exclusion in the smoother (Sec. IV-E): predicted NLOS ratios
(Table VII) and accuracy/divergence per gate with :mod:`evaluation.compare`.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Callable

from evaluation.experiments import REPO_ROOT, ReportConfig, WorkDirs, default_shared_data, run_experiments
from evaluation.report_md import RENDER_S, WALL_MIN, WALL_S, FigureDir, findings, render
from plumbing.pool import MAX_WORKERS, local_executor
from plumbing.products import write_json

__all__ = ["REPORT_PRODUCTS", "run_report"]

logger = logging.getLogger(__name__)

REPORT_PRODUCTS = ["report.md", "report.json"]


def run_report(cfg: ReportConfig, out_dir: Path, *, work_dir: Path | None = None, keep_work: bool = False,
               shared_data: Path | None = None, jobs: int = MAX_WORKERS, command: str = "fgo-report",
               progress: Callable[[str], None] | None = None) -> Path:
    """Run every experiment of ``cfg`` and write ``report.md``, ``report.json`` and
    ``figures/report_*.png`` to ``out_dir`` (which must exist). Returns the report path.

    ``work_dir`` keeps the simulated logs, the feature cache and the trained models (default:
    a temporary folder, removed at the end unless ``keep_work``).
    """
    t_start = time.perf_counter()
    load_start = _loadavg()
    commit = _git_commit()  # now: the run itself writes into out_dir, which may be a tracked docs/
    say = progress or (lambda msg: logger.info("%s", msg))
    out = Path(out_dir)
    figs = FigureDir(out)
    figs.dir.mkdir(parents=True, exist_ok=True)
    tmp = None
    if work_dir is None:
        tmp = Path(tempfile.mkdtemp(prefix="fgo_report_"))
        work = tmp
    else:
        work = Path(work_dir)
        work.mkdir(parents=True, exist_ok=True)
    try:
        with local_executor(jobs) as ex:
            exp = run_experiments(cfg, WorkDirs.under(work),
                                  shared=Path(shared_data) if shared_data else default_shared_data(),
                                  executor=ex, progress=say)
        t_render = time.perf_counter()
        fd = findings(exp)
        md, section_errors = render(exp, fd, figs, command=command, commit=commit, load_start=load_start,
                                    load_end=_loadavg())
        timings = dict(exp.timings_s)
        timings["tables and figures"] = time.perf_counter() - t_render
        wall = time.perf_counter() - t_start
        timings["total"] = wall
        # the running time is known only now: the rendered text carries placeholders for it
        md = (md.replace(WALL_MIN, f"{wall / 60:.1f}").replace(WALL_S, f"{wall:.1f}")
              .replace(RENDER_S, f"{timings['tables and figures']:.1f}"))
        (out / "report.md").write_text(md)
        made = {p.resolve() for p in figs.made}
        for old_fig in figs.dir.glob("report_*.png"):  # figures of an earlier report this one replaces
            if old_fig.resolve() not in made:
                old_fig.unlink()
        write_json(out / "report.json", {"command": command, "config": cfg.to_dict(), "wall_s": wall,
                                         "timings_s": timings, **exp.to_json(), **fd.to_json(section_errors)})
    finally:
        if tmp is not None and not keep_work:
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp is not None:
            say(f"work folder kept: {tmp}")
    return out / "report.md"


def _loadavg() -> tuple[float, float, float] | None:
    try:
        return os.getloadavg()
    except OSError:
        return None


def _git_commit() -> str:
    try:
        r = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                           text=True, timeout=5)
        if r.returncode == 0 and r.stdout.strip():
            dirty = subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=5).stdout.strip()
            return f"`{r.stdout.strip()}`" + (" (with uncommitted changes)" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return "unknown"
