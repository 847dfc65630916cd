"""Gates as plugins: ``--gate package.module:Class``, the ``fgo.gates`` entry-point group, the examples.

The log is a seeded simulated deep-urban drive (GPS + Galileo, 1 Hz, 40 s): about a third of
its observations are NLOS and weakened, so the C/N0 rule of ``examples/custom_gate.py`` has
real work to do. The expected exclusions are computed from a passthrough run of the same log:
the candidates, their elevations (from each epoch's single-point fix, the same for every gate)
and their C/N0 do not depend on the gate.
"""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import gate.base as gate_base
from evaluation.cli import compare_main
from examples.custom_gate import MyGate
from evaluation.run_cli import main as run_main
from fgo.run import run_fgo
from fgo.config import FgoConfig
from gate.base import available_gates, make_gate
from plumbing.errors import FgoError
from gnss_io.log import read_log, write_log

REPO = Path(__file__).resolve().parents[1]
SPEC = "examples.custom_gate:MyGate"
ELEVATION_MASK_DEG = FgoConfig().obs.elevation_mask_deg  # the smoother drops these whatever the gate says


@pytest.fixture(scope="module")
def log_path(tmp_path_factory) -> Path:
    from gnss_io.sim.scenario import SimConfig, simulate

    path = tmp_path_factory.mktemp("plugin") / "deep.mcap"
    write_log(path, simulate(SimConfig(preset="deep_urban", duration_s=40.0, seed=501, rate_hz=1.0,
                                       systems=("G", "E"))).log)
    return path


@pytest.fixture(scope="module")
def candidates(log_path):
    """Every candidate observation of the log: (gps_tow_s, sat_id, el_rad, cn0_dbhz) arrays."""
    log = read_log(log_path)
    result = run_fgo(log, make_gate("passthrough"))
    rows = result.obs_row
    tow = np.round(np.mod(log.obs.t_gps_s[rows], 604800.0), 3)
    return tow, log.obs.sat_id[rows], result.el_rad, log.obs.cn0_dbhz[rows]


def expected_excluded(candidates, gate: MyGate) -> set[tuple[float, str]]:
    tow, sat, el, cn0 = candidates
    out = (cn0 < gate.threshold_dbhz(el)) | (el < np.deg2rad(ELEVATION_MASK_DEG))
    return {(float(t), str(s)) for t, s in zip(tow[out], sat[out])}


def excluded_csv(path: Path) -> set[tuple[float, str]]:
    with open(path, newline="") as f:
        return {(round(float(r["gps_tow_s"]), 3), r["sat_id"]) for r in csv.DictReader(f)}


def one_error_line(err: str, prog: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), err
    return lines[0]


# --------------------------------------------------------------------------- fgo-run --gate module:Class

@pytest.fixture(scope="module")
def plugin_run(log_path, tmp_path_factory) -> tuple[int, Path]:
    out = tmp_path_factory.mktemp("run") / "out"
    return run_main(["--gate", SPEC, str(log_path), "--out", str(out), "--no-viewer", "--no-progress"]), out


def test_fgo_run_reports_the_plugin_under_its_name(plugin_run):
    code, out = plugin_run
    assert code == 0
    assert json.loads((out / "summary.json").read_text())["gate"] == MyGate.name


def test_fgo_run_excludes_exactly_what_the_rule_says(plugin_run, candidates):
    code, out = plugin_run
    expected = expected_excluded(candidates, MyGate())
    assert len(expected) > 0.1 * candidates[0].size  # deep urban: the rule must have work to do
    assert code == 0 and excluded_csv(out / "excluded.csv") == expected


def test_fgo_run_passes_gate_args_to_the_plugin(log_path, candidates, tmp_path):
    out = tmp_path / "run"
    assert run_main(["--gate", SPEC, "--gate-arg", "zenith_min_cn0_dbhz=42", str(log_path), "--out", str(out),
                     "--no-viewer", "--no-progress"]) == 0
    expected = expected_excluded(candidates, MyGate(zenith_min_cn0_dbhz=42.0))
    assert len(expected) > len(expected_excluded(candidates, MyGate()))  # a stricter rule excludes more
    assert excluded_csv(out / "excluded.csv") == expected


def test_module_path_gates_do_not_import_torch():
    # The learned gates' dependencies stay out of a run that only needs a plugin.
    code = (f"import sys; from gate.base import make_gate; make_gate({SPEC!r}); "
            "print('torch' in sys.modules, 'gate.learned' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["False", "False"]


# --------------------------------------------------------------------------- fgo-compare

def test_fgo_compare_runs_the_plugin_beside_passthrough(log_path, candidates, tmp_path):
    out = tmp_path / "cmp"
    assert compare_main([str(log_path), "--gates", f"passthrough,{SPEC}", "--gate-arg",
                         f"{SPEC}:zenith_min_cn0_dbhz=42", "--out", str(out), "--jobs", "1"]) == 0
    comp = json.loads((out / "comparison.json").read_text())
    assert set(comp) == {"passthrough", MyGate.name}
    n_expected = len(expected_excluded(candidates, MyGate(zenith_min_cn0_dbhz=42.0)))
    assert comp[MyGate.name]["n_excluded"] == n_expected


@pytest.mark.slow  # ~9 s: two spawned workers import the toolkit
def test_compare_workers_import_the_plugin(log_path, candidates):
    # Spawned worker processes resolve the gate again from its module path.
    from evaluation.compare import compare_gates, resolve_gates

    log = read_log(log_path)
    specs, _ = resolve_gates(("passthrough", SPEC), explicit=True, log=log)
    comp = compare_gates(log, specs, jobs=2, log_path=str(log_path), min_parallel_epochs=0)
    assert comp.jobs == 2
    assert comp.run(MyGate.name).summary.n_excluded == len(expected_excluded(candidates, MyGate()))


# --------------------------------------------------------------------------- entry points

@pytest.fixture()
def installed_plugin(tmp_path, monkeypatch):
    """A fake installed distribution offering ``drop_galileo`` through the ``fgo.gates`` group."""
    (tmp_path / "fgo_fake_plugin.py").write_text(textwrap.dedent("""
        import numpy as np
        from gate.base import GateDecision

        class DropGalileo:
            window_s = 0.0
            needs_labels = False

            def decide(self, epoch, window, predicted):
                return GateDecision(keep=epoch.epoch.system != "E")
        """))
    dist = tmp_path / "fgo_fake_plugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: fgo-fake-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[fgo.gates]\ndrop_galileo = fgo_fake_plugin:DropGalileo\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(gate_base, "_REGISTRY", dict(gate_base._REGISTRY))
    monkeypatch.setattr(gate_base, "_PLUGINS", set(gate_base._PLUGINS))
    # listing gates imports the learned gates' module (torch, ~3 s); not what these tests are about
    monkeypatch.setattr(gate_base, "GATE_MODULES", ("gate.rules",))
    yield "drop_galileo"
    sys.modules.pop("fgo_fake_plugin", None)


def test_entry_point_gate_is_listed(installed_plugin):
    assert installed_plugin in available_gates()


def test_entry_point_gate_runs_under_its_entry_point_name(installed_plugin, log_path, candidates, tmp_path):
    out = tmp_path / "run"
    assert run_main(["--gate", installed_plugin, str(log_path), "--out", str(out), "--no-viewer",
                     "--no-progress"]) == 0
    assert json.loads((out / "summary.json").read_text())["gate"] == installed_plugin
    tow, sat, el, _cn0 = candidates
    drop = (np.char.startswith(sat.astype(str), "E")) | (el < np.deg2rad(ELEVATION_MASK_DEG))
    assert drop.any()
    assert excluded_csv(out / "excluded.csv") == {(float(t), str(s)) for t, s in zip(tow[drop], sat[drop])}


# --------------------------------------------------------------------------- errors

BAD_MODULES = {
    "fgo_plugin_raises": "raise RuntimeError('no licence server')\n",
    "fgo_plugin_ctor": textwrap.dedent("""
        class Gate:
            window_s = 0.0
            needs_labels = False
            def __init__(self):
                raise ValueError('threshold table missing')
            def decide(self, epoch, window, predicted):
                raise AssertionError
        """),
    "fgo_plugin_nodecide": "class Gate:\n    window_s = 0.0\n    needs_labels = False\n",
}


@pytest.fixture()
def bad_modules(tmp_path, monkeypatch):
    for name, text in BAD_MODULES.items():
        (tmp_path / f"{name}.py").write_text(text)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(gate_base, "_REGISTRY", dict(gate_base._REGISTRY))
    monkeypatch.setattr(gate_base, "_PLUGINS", set(gate_base._PLUGINS))
    # listing gates imports the learned gates' module (torch, ~3 s); not what these tests are about
    monkeypatch.setattr(gate_base, "GATE_MODULES", ("gate.rules",))
    yield
    for name in BAD_MODULES:
        sys.modules.pop(name, None)


@pytest.mark.parametrize("spec, args, message", [
    ("examples.no_such_module:MyGate", [], r"no module named 'examples\.no_such_module'"),
    ("examples.custom_gate:NoSuchGate", [], r"has no attribute 'NoSuchGate'"),
    ("examples.custom_gate:GateDecision", [], r"not an observation gate.*decide"),
    ("fgo_plugin_nodecide:Gate", [], r"not an observation gate.*decide"),
    ("fgo_plugin_raises:Gate", [], r"importing fgo_plugin_raises failed: RuntimeError: no licence server"),
    ("fgo_plugin_ctor:Gate", [], r"ValueError: threshold table missing"),
    ("examples.custom_gate:", [], r"package\.module:Class"),
    (SPEC, ["--gate-arg", "no_such_option=1"], r"bad parameters \['no_such_option'\]"),
    ("no_such_gate", [], r"unknown gate 'no_such_gate'; known gates: .*oracle"),
])
def test_fgo_run_plugin_errors_are_one_line(bad_modules, log_path, tmp_path, capsys, spec, args, message):
    code = run_main(["--gate", spec, *args, str(log_path), "--out", str(tmp_path / "o"), "--no-viewer",
                     "--no-progress"])
    line = one_error_line(capsys.readouterr().err, "fgo-run")
    assert code == 1 and re.search(message, line), line
    assert not (tmp_path / "o").exists()


def test_fgo_compare_plugin_error_is_one_line(log_path, tmp_path, capsys):
    code = compare_main([str(log_path), "--gates", "passthrough,examples.no_such_module:MyGate", "--out",
                         str(tmp_path / "c"), "--jobs", "1"])
    line = one_error_line(capsys.readouterr().err, "fgo-compare")
    assert code == 1 and "no module named 'examples.no_such_module'" in line, line


def test_make_gate_error_is_an_fgo_error():
    with pytest.raises(FgoError, match="has no attribute"):
        make_gate("examples.custom_gate:Nope")


# --------------------------------------------------------------------------- examples/python_api.py

def test_python_api_example_prints_h_rmse():
    # 60 s of simulated 'urban' driving with IMU behind RAIM: the smoother is at the ~1 m level
    # (0.54 m measured); 2 m still separates a working pipeline from single-point errors.
    done = subprocess.run([sys.executable, "examples/python_api.py"], cwd=REPO, capture_output=True, text=True,
                          timeout=120, env={**os.environ, "PYTHONPATH": ""})
    assert done.returncode == 0, done.stderr
    m = re.search(r"h_rmse_m (\d+\.\d+)", done.stdout)
    assert m is not None, done.stdout
    assert float(m.group(1)) < 2.0
