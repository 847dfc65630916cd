"""Faults: kills at any moment, concurrent runs, stale temporaries, orphans, Ctrl-C during imports.

The kill trials run the real commands on a 20 s simulated drive with the product writer's
test hook ``FGO_FAULT_DELAY_S`` (it sleeps before each temporary and between renames, so the
seeded kill times land in the write and commit phase too); ``benchmarks/reliability_faults.py``
runs 30 of them, here a fast subset.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the benchmarks folder (not installed)

from benchmarks.reliability_faults import (FAULT_DELAY_S, _tool_args, compare_orphan_trial,  # noqa: E402
                                           make_fixture, run_fault_trials)
from plumbing.errors import OutputBusyError, OutputExistsError  # noqa: E402
from plumbing.products import OutputSet, is_temporary  # noqa: E402

BIN = Path(sys.executable).parent
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="signals, flock and /proc: Linux")


@pytest.fixture(scope="module")
def fx(tmp_path_factory):
    return make_fixture(tmp_path_factory.mktemp("faults"), tools=("spp",), in_process=True)


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".")) if folder.is_dir() else []


# --------------------------------------------------------------------------- kill trials

def test_kill_trials_leave_old_or_new_products(fx, tmp_path):
    # SIGTERM, SIGKILL, SIGINT in turn at seeded times, with --force over an old set, into a
    # new folder without --force, over an old set without --force, and one MCAP log.
    # seed 32: sim_force + SIGTERM, spp_force + SIGKILL in the write phase, spp_new + SIGINT
    res = run_fault_trials(3, seed=32, workdir=tmp_path, compare_every=0, fixture=fx,
                           kinds=("spp_force", "spp_new", "spp_noforce_old", "sim_force"))
    bad = [d for d in res["details"] if not d["ok"]]
    assert res["trials"] == 3
    assert res["old_or_new_ok"] == 3, bad


def _writer_script(folder: Path, content: str) -> list[str]:
    code = f"""
import sys
from pathlib import Path
from plumbing.products import OutputSet
out = Path({str(folder)!r})
outs = OutputSet(force=True)
outs.folder(out, ["a.txt", "b.txt", "c.txt"])
with outs.writing():
    for n in ("a.txt", "b.txt", "c.txt"):
        outs.path(out / n).write_text({content!r} + n)
"""
    return [sys.executable, "-c", code]


def test_sigkill_between_renames_is_completed_by_the_next_run(tmp_path):
    # The one window plain renames cannot close: SIGKILL after the first of three renames.
    out = tmp_path / "out"
    out.mkdir()
    for n in ("a.txt", "b.txt", "c.txt"):
        (out / n).write_text("old " + n)
    env = {**os.environ, "FGO_FAULT_DELAY_S": "1.0"}
    proc = subprocess.Popen(_writer_script(out, "new "), env=env)
    t_end = time.monotonic() + 30
    while not any(p.name.startswith(".fgo-commit.") for p in out.iterdir()) and time.monotonic() < t_end:
        time.sleep(0.005)
    time.sleep(0.5)  # first rename done, the writer sleeps 1 s before the second (and 1 s before the third)
    proc.kill()
    proc.wait()
    texts = {n: (out / n).read_text() for n in ("a.txt", "b.txt", "c.txt")}
    assert all(t in ("old " + n, "new " + n) for n, t in texts.items())  # each file whole
    assert sorted(set(t.split()[0] for t in texts.values())) == ["new", "old"]  # mixed until repaired
    with pytest.raises(OutputExistsError):
        OutputSet(force=False).folder(out, ["a.txt", "b.txt", "c.txt"])  # what the next run does first
    assert {n: (out / n).read_text() for n in texts} == {n: "new " + n for n in texts}
    assert _hidden(out) == []


def test_interrupted_run_leaves_no_folder_and_no_temporaries(fx, tmp_path):
    out = tmp_path / "new" / "deeper"
    # 1.5 s before each temporary: after the first one appears the kill has >= 3 s to land in
    # the write phase even on a loaded machine.
    env = {**os.environ, "FGO_FAULT_DELAY_S": "1.5"}
    proc = subprocess.Popen(_tool_args("spp", fx.log, out, [], force=False), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    t_end = time.monotonic() + 60
    seen: list[str] = []
    while not seen and time.monotonic() < t_end and proc.poll() is None:
        seen = [n for n in (os.listdir(out) if out.is_dir() else []) if is_temporary(n)]
        time.sleep(0.005)
    status = [ln for ln in Path(f"/proc/{proc.pid}/status").read_text().splitlines() if ln.startswith("Sig")]
    proc.send_signal(signal.SIGTERM)  # while it writes: the folders it made go again
    _, err = proc.communicate(timeout=30)
    assert (proc.returncode, err.strip().splitlines()) == (143, ["fgo-spp: interrupted"]), (seen, status)
    assert not (tmp_path / "new").exists()


# --------------------------------------------------------------------------- claims

def test_two_runs_into_one_new_folder_exactly_one_succeeds(fx, tmp_path):
    out = tmp_path / "shared_out"
    env = {**os.environ, "FGO_FAULT_DELAY_S": str(2 * FAULT_DELAY_S)}  # widen the overlap of the writes
    procs = [subprocess.Popen(_tool_args("spp", fx.log, out, [], force=False), env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(timeout=120), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 1], results
    loser = next(err for rc, err in results if rc == 1).strip().splitlines()
    assert len(loser) == 1 and loser[0].startswith("fgo-spp: error: "), loser
    for n in ("trajectory.csv", "residuals.csv"):  # the winner's set, whole
        assert (out / n).read_bytes() == fx.new_sets["spp"][n]
    assert _hidden(out) == []


def test_claim_is_exclusive_while_another_process_writes(tmp_path):
    out = tmp_path / "busy"
    outs = OutputSet(force=False)
    outs.folder(out, ["x.txt"])
    with outs.writing():
        outs.path(out / "x.txt").write_text("first")
        other = OutputSet(force=False)
        other.folder(out, ["x.txt"])  # nothing written yet: the check passes
        with pytest.raises(OutputBusyError):
            with other.writing():
                pass
    assert (out / "x.txt").read_text() == "first"


def test_force_replaces_the_whole_set_and_drops_products_it_does_not_write(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep_me.txt").write_text("the user's")
    for n in ("a.csv", "b.png"):
        (out / n).write_text("old")
    outs = OutputSet(force=True)
    outs.folder(out, ["a.csv", "b.png"])
    with outs.writing():
        outs.path(out / "a.csv").write_text("new")  # this run makes no b.png (e.g. no loss curve)
    assert sorted(p.name for p in out.iterdir()) == ["a.csv", "keep_me.txt"]
    assert (out / "a.csv").read_text() == "new"


def test_stale_temporaries_of_our_products_are_removed_others_kept(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    dead_pid = 2 ** 22 + 12345  # above the default pid_max: never a live process
    stale = out / f".a.csv.{dead_pid}.0123456789ab.tmp.csv"
    stale.write_text("half")
    stage = out / f".fgo-stage.{dead_pid}.0123456789ab.tmp"
    stage.mkdir()
    (stage / "a.csv").write_text("half")
    foreign = out / ".other.csv.123.0123456789ab.tmp.csv"  # a product of someone else's set
    foreign.write_text("not ours")
    outs = OutputSet(force=False)
    outs.folder(out, ["a.csv"])
    assert not stale.exists() and not stage.exists() and foreign.exists()
    with outs.writing():
        outs.path(out / "a.csv").write_text("new")
    assert _hidden(out) == [foreign.name]


def test_staged_folder_takes_patterned_products_and_refuses_undeclared_ones(tmp_path):
    # fgo-report's shape: a whole folder written under final names, figures named at write time.
    out = tmp_path / "report"
    (out / "figures").mkdir(parents=True)
    (out / "figures" / "report_old.png").write_text("old figure")
    (out / "report.md").write_text("old report")
    outs = OutputSet(force=True)
    outs.folder(out, ["report.md"], patterns=["figures/report_*.png"])
    with outs.writing():
        stage = outs.staging(out)
        (stage / "figures").mkdir()
        (stage / "figures" / "report_new.png").write_text("new figure")
        (stage / "report.md").write_text("new report")
    assert sorted(p.name for p in (out / "figures").iterdir()) == ["report_new.png"]  # the old one is not this set's
    assert (out / "report.md").read_text() == "new report" and _hidden(out) == []
    fresh = tmp_path / "fresh"  # figures/ exists only in the staging folder
    outs = OutputSet(force=False)
    outs.folder(fresh, ["report.md"], patterns=["figures/report_*.png"])
    with outs.writing():
        stage = outs.staging(fresh)
        (stage / "figures").mkdir()
        (stage / "figures" / "report_a.png").write_text("a")
        (stage / "report.md").write_text("r")
    assert sorted(p.relative_to(fresh).as_posix() for p in fresh.rglob("*")) == [
        "figures", "figures/report_a.png", "report.md"]
    outs = OutputSet(force=True)
    outs.folder(out, ["report.md"], patterns=["figures/report_*.png"])
    with pytest.raises(RuntimeError, match="undeclared"):
        with outs.writing():
            (outs.staging(out) / "surprise.txt").write_text("?")
    assert (out / "report.md").read_text() == "new report" and _hidden(out) == []


# --------------------------------------------------------------------------- checked before the work

def _err_lines(capsys) -> list[str]:
    return capsys.readouterr().err.strip().splitlines()


def test_failing_runs_create_nothing(tmp_path, capsys):
    from gnss_io.cli import spp_main

    out = tmp_path / "o" / "deeper"
    assert spp_main([str(tmp_path / "missing.mcap"), "--out", str(out)]) == 1
    assert not (tmp_path / "o").exists()
    assert _err_lines(capsys)[0].startswith("fgo-spp: error: ")


def test_unwritable_output_is_one_error_line_before_the_work(fx, capsys):
    from gnss_io.cli import spp_main

    # /proc takes no new files, not even from root (for whom os.access always says yes)
    assert spp_main([str(fx.log), "--out", "/proc/fgo_no_such_out"]) == 1
    lines = _err_lines(capsys)
    assert len(lines) == 1 and "cannot write" in lines[0], lines


def test_save_to_a_folder_fails_before_the_work(fx, tmp_path, capsys):
    from evaluation.run_cli import main

    (tmp_path / "rec.rrd").mkdir()
    assert main(["--gate", "passthrough", str(fx.log), "--out", str(tmp_path / "o"), "--no-progress",
                 "--save", str(tmp_path / "rec.rrd")]) == 1
    lines = _err_lines(capsys)
    assert len(lines) == 1 and "is a folder" in lines[0], lines
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- signals

def _handler_installed(pid: int) -> bool:
    """SIGTERM among the caught signals: our handler is in place (Python does not catch it itself)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigCgt:"):
                return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    except FileNotFoundError:
        pass
    return False


@pytest.mark.parametrize("offset_s", [0.0, 0.25])
def test_ctrl_c_while_the_command_imports_is_one_line(fx, tmp_path, offset_s):
    proc = subprocess.Popen([str(BIN / "fgo-run"), "--gate", "passthrough", str(fx.log), "--out", str(tmp_path / "o"),
                             "--no-viewer"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t_end = time.monotonic() + 30
    while not _handler_installed(proc.pid) and time.monotonic() < t_end and proc.poll() is None:
        time.sleep(0.002)
    time.sleep(offset_s)  # evaluation.run_cli, then numpy, GTSAM and the gate load for about a second
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert (proc.returncode, err.strip().splitlines()) == (130, ["fgo-run: interrupted"])
    assert not (tmp_path / "o").exists()


def test_failing_ubx_conversion_prints_no_progress_bar(tmp_path):
    bad = tmp_path / "noise.ubx"
    bad.write_bytes(np.random.default_rng(0).integers(0, 256, 50_000, dtype=np.uint8).tobytes())
    r = subprocess.run([str(BIN / "fgo-convert"), "ubx", str(bad), "-o", str(tmp_path / "x.mcap")],
                       capture_output=True, text=True)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1 and lines[0].startswith("fgo-convert: error: "), lines


# --------------------------------------------------------------------------- orphans

@pytest.fixture(scope="module")
def compare_log(fx):
    # 70 s at 10 Hz x 3 gates = 2103 epoch-gates: fgo-compare uses its worker processes from 2000.
    log = fx.root / "urban70.mcap"
    from gnss_io.sim.cli import main

    assert main(["--preset", "urban", "--duration", "70", "--seed", "2", "-o", str(log), "--no-progress"]) == 0
    return log


@pytest.mark.parametrize("sig", [signal.SIGKILL])  # SIGTERM/SIGINT: benchmarks/reliability_faults.py
def test_killed_compare_leaves_no_workers(compare_log, tmp_path, sig):
    res = compare_orphan_trial(compare_log, tmp_path / "cmp", sig, gates="passthrough,raim,oracle")
    assert res["children"] >= 2, res  # the workers did start
    assert res["orphans"] == 0, res
    assert not res["traceback"], res
    if sig == signal.SIGTERM:
        assert res["rc"] == 143 and res["stderr"][-1:] == ["fgo-compare: interrupted"], res
