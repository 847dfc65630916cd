"""Many logs × gates in one command: the local pool and Ray give the same results, failures are
retried once and reported, log lists (paths, globs, manifests) and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from evaluation.cli import compare_main
from evaluation.compare import GateSpec
from evaluation.fleet import FleetLog, comparable_summary, run_fleet
from gnss_io.log import read_log, write_log
from plumbing.errors import InputError
from plumbing.log_sets import expand_logs, log_names
from plumbing.pool import LocalExecutor

GATES = ("passthrough", "raim")
SEEDS = (601, 602, 603)


class ExplodingGate:
    """A plugin gate whose every decision raises (stands in for a bug that hits one gate)."""

    name = "exploding"
    window_s = 0.0
    needs_labels = False

    def decide(self, epoch, window, predicted):
        raise RuntimeError("boom in decide")


@pytest.fixture(scope="module")
def fleet_dir(tmp_path_factory) -> Path:
    """Three 30 s deep_urban drives at 1 Hz, GPS + Galileo (seeded; different cities and skies)."""
    from gnss_io.sim.scenario import SimConfig, simulate

    d = tmp_path_factory.mktemp("fleet")
    for s in SEEDS:
        write_log(d / f"drive_{s}.mcap", simulate(SimConfig(preset="deep_urban", duration_s=30.0, seed=s, rate_hz=1.0,
                                                             systems=("G", "E"))).log)
    return d


@pytest.fixture(scope="module")
def fleet(fleet_dir):
    paths = expand_logs([str(fleet_dir / "drive_*.mcap")])
    logs = {n: read_log(p) for n, p in zip(log_names(paths), paths)}
    entries = [FleetLog(n, p, tuple(GateSpec(g) for g in GATES)) for n, p in zip(logs, paths)]
    return entries, logs


@pytest.fixture(scope="module")
def local_result(fleet):
    entries, logs = fleet
    with LocalExecutor(2) as ex:
        return run_fleet(entries, logs, executor=ex)


@pytest.fixture(scope="module")
def ray_result(fleet):
    ray = pytest.importorskip("ray")
    from plumbing.ray_pool import RayExecutor

    entries, logs = fleet
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        with RayExecutor("auto") as ex:  # uses the in-process cluster, whatever the address
            assert ex.workers == 2
            res = run_fleet(entries, logs, executor=ex, executor_name="ray")
    finally:
        ray.shutdown()
    return res


# --------------------------------------------------------------------------- same results anywhere

def test_local_pool_and_ray_give_identical_runs(local_result, ray_result):
    assert not local_result.failed and not ray_result.failed
    assert list(local_result.comparisons) == list(ray_result.comparisons) == [f"drive_{s}" for s in SEEDS]
    for name, comp in local_result.comparisons.items():
        other = ray_result.comparisons[name]
        assert comp.keys == other.keys == GATES
        for a, b in zip(comp.runs, other.runs):
            # bit-identical trajectories and decisions: the same function on the same inputs
            np.testing.assert_array_equal(a.result.p_ecef_m, b.result.p_ecef_m)
            np.testing.assert_array_equal(a.result.keep, b.result.keep)
            assert comparable_summary(a.to_dict()) == comparable_summary(b.to_dict())


def test_the_pool_gives_what_one_process_gives(fleet, local_result):
    entries, logs = fleet
    one = run_fleet(entries[:1], {entries[0].name: logs[entries[0].name]}, executor=LocalExecutor(1))
    a, b = one.comparisons["drive_601"].run("raim"), local_result.comparisons["drive_601"].run("raim")
    np.testing.assert_array_equal(a.result.p_ecef_m, b.result.p_ecef_m)
    assert comparable_summary(a.to_dict()) == comparable_summary(b.to_dict())


def test_runs_differ_between_logs(local_result):
    # a guard against comparing one log with itself: three cities give three different errors
    rmse = {n: c.run("passthrough").summary.h_rmse_m for n, c in local_result.comparisons.items()}
    assert len({round(v, 6) for v in rmse.values()}) == 3


# --------------------------------------------------------------------------- failures

def test_a_failing_gate_is_retried_once_and_reported_while_the_others_finish(fleet, caplog):
    entries, logs = fleet
    bad = [FleetLog(f.name, f.path, (GateSpec("passthrough"), GateSpec("tests.test_fleet:ExplodingGate")))
           for f in entries[:2]]
    failed = []
    # in this process (the retry on worker processes: tests/test_pool.py)
    with LocalExecutor(1) as ex, caplog.at_level("WARNING"):
        res = run_fleet(bad, {f.name: logs[f.name] for f in bad}, executor=ex,
                        on_failed=lambda n, g, why: failed.append((n, g)))
    assert sorted(failed) == [(f.name, "tests.test_fleet:ExplodingGate") for f in bad]
    assert [(n, g) for n, g, _ in res.failed] == [(f.name, "tests.test_fleet:ExplodingGate") for f in bad]
    assert all("RuntimeError: boom in decide" in why for _n, _g, why in res.failed)
    retries = [r for r in caplog.records if "running it once more" in r.getMessage()]
    assert len(retries) == 2  # once per failing job, not more
    for f in bad:
        comp = res.comparisons[f.name]
        assert comp.keys == ("passthrough",)  # the other gate finished
        assert comp.run("passthrough").summary.h_rmse_m > 0


def test_cli_reports_failed_runs_and_writes_the_rest(fleet_dir, tmp_path, capsys, caplog):
    out = tmp_path / "o"
    with caplog.at_level("WARNING"):
        code = compare_main([str(fleet_dir / "drive_60[12].mcap"), "--gates",
                             "passthrough,tests.test_fleet:ExplodingGate", "--out", str(out), "--jobs", "1",
                             "--no-progress"])
    err = capsys.readouterr().err.splitlines()
    assert code == 1
    # reported: one retry warning per failing run (the log names it), then the command's one error line
    assert sum("exploding failed (RuntimeError: boom in decide); running it once more" in r.getMessage()
               for r in caplog.records) == 2
    assert sum("runs failed twice" in ln for ln in err) == 1 and "2 of 4 runs failed twice" in err[-1]
    md = (out / "fleet.md").read_text()
    assert md.count("failed |") == 2
    for n in ("drive_601", "drive_602"):
        assert (out / n / "passthrough" / "trajectory.csv").is_file()
        assert "Failed (twice" in (out / n / "comparison.md").read_text()


# --------------------------------------------------------------------------- command line

def test_cli_many_logs_writes_a_folder_and_a_recording_per_log(fleet_dir, tmp_path, capsys):
    manifest = tmp_path / "drives.txt"
    manifest.write_text(f"# three drives\n{fleet_dir / 'drive_601.mcap'}\n\n  {fleet_dir / 'drive_602.mcap'}\n")
    out = tmp_path / "fleet"
    code = compare_main(["--manifest", str(manifest), str(fleet_dir / "drive_603.mcap"), "--gates", ",".join(GATES),
                         "--out", str(out), "--jobs", "1"])
    cap = capsys.readouterr()
    assert code == 0
    data = json.loads((out / "fleet.json").read_text())
    # the logs named as arguments first, then the manifest's, in its order
    assert list(data["logs"]) == ["drive_603", "drive_601", "drive_602"] and data["jobs"] == 6 and data["failed_jobs"] == 0
    for n, entry in data["logs"].items():
        assert list(entry["gates"]) == list(GATES)
        per_log = json.loads((out / n / "comparison.json").read_text())
        assert per_log == entry["gates"]
        assert (out / n / "comparison.rrd").stat().st_size > 0 and (out / n / "error_cdf.png").is_file()
    rows = [ln for ln in cap.out.splitlines() if ln.startswith("| drive_")]
    assert len(rows) == 3
    # 6 runs and 3 log folders, counted together; one worker: each folder right after its log's runs
    progress = [ln for ln in cap.err.splitlines() if "/9] " in ln]
    assert [ln.split("]")[0].split("[")[1] for ln in progress] == [f"{k}/9" for k in range(1, 10)]
    assert [ln.split("] ")[1].split(":")[0] + (" written" if "outputs written" in ln else "") for ln in progress] == \
        [n for n in ("drive_603", "drive_601", "drive_602") for n in (n, n, f"{n} written")]


def test_no_progress_silences_the_job_lines(fleet_dir, tmp_path, capsys):
    code = compare_main([str(fleet_dir / "drive_60[13].mcap"), "--gates", "passthrough", "--out", str(tmp_path / "o"),
                         "--jobs", "1", "--no-progress"])
    assert code == 0
    assert "/2]" not in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["missing.mcap", "other.mcap"], "missing.mcap: no such log file"),
    (["nowhere/*.mcap"], "no log file matches this pattern"),
    (["{d}/drive_601.mcap", "{d}/drive_602.mcap", "--gates", "passthrough,bogus"], "unknown gate 'bogus'"),
    (["{d}/drive_601.mcap", "{d}/drive_602.mcap", "--gates", "passthrough", "--ray", "127.0.0.1:1"],
     "--ray 127.0.0.1:1: no Ray cluster reachable"),
    (["{d}/drive_601.mcap", "{d}/drive_602.mcap", "--gates", "passthrough", "--ray", "nonsense"],
     "expected auto, local, HOST:PORT"),
    (["{d}/drive_601.mcap", "{d}/drive_602.mcap", "--save", "x.rrd"], "--save names one file"),
    (["--manifest", "{d}/none.txt"], "no such manifest file"),
    # checked by a worker while the logs are read: the error still is this process's one line
    (["{d}/drive_601.mcap", "{d}/drive_602.mcap", "--gates", "passthrough,xgboost", "--model", "xgboost={d}/drive_601.mcap"],
     "gate xgboost cannot run: xgboost: "),
])
def test_bad_input_is_one_error_line(fleet_dir, tmp_path, capsys, argv, message):
    if "--ray" in argv:
        pytest.importorskip("ray")
    argv = [a.replace("{d}", str(fleet_dir)) for a in argv]
    out = tmp_path / "o"
    code = compare_main([*argv, "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()


# --------------------------------------------------------------------------- log lists

def test_paths_globs_and_manifests_expand_in_order_once(tmp_path):
    for n in ("b.mcap", "a.mcap", "c.mcap", "notes.txt"):
        (tmp_path / n).write_bytes(b"x")
    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "a.mcap").write_bytes(b"x")
    man = sub / "list.txt"
    man.write_text("# comment\n\n  a.mcap  \n../c.mcap\n# ../b.mcap\n")
    got = expand_logs([str(tmp_path / "c.mcap"), str(tmp_path / "*.mcap")], [man])
    assert got == [tmp_path / "c.mcap", tmp_path / "a.mcap", tmp_path / "b.mcap", sub / "a.mcap"]
    assert log_names(got) == ["c", f"{tmp_path.name}_a", "b", "sub_a"]
    assert expand_logs([str(tmp_path / "**" / "a.mcap")]) == [tmp_path / "a.mcap", sub / "a.mcap"]


@pytest.mark.parametrize("content, message", [
    ("# only comments\n\n", "manifest lists no logs"),
    ("missing.mcap\n", "missing.mcap: no such log file (manifest"),
    ("*.nothing\n", "no log file matches this pattern (manifest"),
])
def test_bad_manifests(tmp_path, content, message):
    man = tmp_path / "m.txt"
    man.write_text(content)
    with pytest.raises(InputError, match=message.replace("(", r"\(")):
        expand_logs([], [man])


def test_names_repeat_only_with_a_number():
    assert log_names([Path("x/a.mcap"), Path("x/a.mcap.mcap"), Path("y/a.mcap")]) == ["x_a", "a.mcap", "y_a"]
    assert log_names([Path("x/a b.mcap"), Path("x/a_b.mcap")]) == ["x_a_b", "x_a_b-2"]


# --------------------------------------------------------------------------- fgo-eval over many logs

def test_fgo_eval_many_logs_on_workers_equals_one_feature_set(fleet_dir, tmp_path, capsys):
    from gate.cli import eval_main
    from gate.evaluate import evaluate_model
    from gate.features import load_feature_sets
    from gate.learned import load_model

    man = tmp_path / "tests.txt"
    man.write_text(f"{fleet_dir}/drive_602.mcap\n")
    out = tmp_path / "ev"
    code = eval_main(["--model", "xgboost", str(fleet_dir / "drive_60[13].mcap"), "--manifest", str(man),
                      "--out", str(out), "--no-cache", "--jobs", "2"])
    assert code == 0
    got = json.loads((out / "metrics.json").read_text())
    model = load_model("xgboost")
    paths = [fleet_dir / f"drive_{s}.mcap" for s in (601, 603, 602)]
    ref = evaluate_model(model, load_feature_sets(paths, model.features, use_cache=False, require_labels=True)).metrics
    assert {k: got[k] for k in ref} == json.loads(json.dumps(ref))  # the union, whichever process extracted it
    assert list(got["per_log"]) == ["drive_601", "drive_603", "drive_602"]
    assert sum(m["n_obs"] for m in got["per_log"].values()) == got["n_obs"]
    assert "per log" in (out / "metrics.md").read_text()
