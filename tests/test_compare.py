"""fgo-compare: several gates on one simulated (and one real) log, tables, plots, the Rerun recording."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from evaluation.cli import compare_main
from evaluation.compare import GateSpec, compare_gates, exclusion_scores, parse_gate_list, resolve_gates
from gnss_io.metrics import divergence
from plumbing.errors import InputError
from gnss_io.log import read_log, write_log

RULE_GATES = ("passthrough", "raim", "oracle")


@pytest.fixture(scope="module")
def deep_log_path(tmp_path_factory) -> Path:
    """60 s of high-rise driving, GPS + Galileo only (few satellites: NLOS hurts), 1 Hz, seeded."""
    from gnss_io.sim.scenario import SimConfig, simulate

    path = tmp_path_factory.mktemp("cmp") / "deep.mcap"
    write_log(path, simulate(SimConfig(preset="deep_urban", duration_s=60.0, seed=501, rate_hz=1.0,
                                       systems=("G", "E"))).log)
    return path


@pytest.fixture(scope="module")
def deep_log(deep_log_path):
    return read_log(deep_log_path)


@pytest.fixture(scope="module")
def comparison(deep_log):
    specs, _ = resolve_gates(RULE_GATES, explicit=True, log=deep_log)
    return compare_gates(deep_log, specs, jobs=2, log_path="deep.mcap", min_parallel_epochs=0)


@pytest.fixture(scope="module")
def cli_out(tmp_path_factory, deep_log_path):
    out = tmp_path_factory.mktemp("cli") / "cmp"
    rrd = out.parent / "cmp.rrd"
    code = compare_main([str(deep_log_path), "--gates", ",".join(RULE_GATES), "--out", str(out), "--save", str(rrd),
                         "--jobs", "2"])
    return code, out, rrd


# --------------------------------------------------------------------------- scores

@pytest.mark.parametrize("err, expect", [
    ([0, 40, 40, 40, 40, 40, 0], 1.0),       # 5 s above 30 m at 1 Hz: diverged at t = 1 s
    ([0, 40, 40, 40, 0, 0, 0], None),        # exactly 3 s: not longer than 3 s
    ([0, 40, 40, np.nan, 40, 40, 0], None),  # a missing reference ends an excursion
    ([40, 40, 0, 50, 50, 50, 50], 3.0),      # the first long one counts, even at the end of the log
    ([10, 20, 29.9, 20, 10, 0, 0], None),
])
def test_first_divergence_edge_cases(err, expect):
    t = 1000.0 + np.arange(len(err), dtype=float)
    assert divergence(t, np.asarray(err, dtype=float)).first_s == expect


def test_first_divergence_exists_exactly_when_diverged():
    rng = np.random.default_rng(7)
    for _ in range(200):
        n = int(rng.integers(2, 60))
        t = np.cumsum(rng.uniform(0.1, 1.0, n))
        err = rng.choice([5.0, 35.0, np.nan], size=n, p=[0.4, 0.5, 0.1])
        d = divergence(t, err)
        assert (d.first_s is not None) == d.diverged


@pytest.mark.parametrize("keep, label, expect", [
    ([False, False, True, True], [1, 1, 0, 0], (1.0, 1.0, 4)),      # perfect exclusion
    ([False, False, False, False], [1, 0, 0, 0], (0.25, 1.0, 4)),   # exclude all: precision = NLOS share
    ([True, True, True, True], [1, 0, 0, 0], (None, 0.0, 4)),       # nothing excluded: precision undefined
    ([False, True, False], [1, -1, -1], (1.0, 1.0, 1)),             # unknown labels are not scored
    ([False, True], [-1, -1], (None, None, 0)),                     # no labels at all
])
def test_exclusion_scores(keep, label, expect):
    assert exclusion_scores(np.array(keep), np.array(label, dtype=np.int8)) == expect


def test_parse_gate_list():
    assert parse_gate_list(" passthrough, raim ,") == ("passthrough", "raim")
    with pytest.raises(InputError, match="no gate names"):
        parse_gate_list(" , ")
    with pytest.raises(InputError, match="raim given twice"):
        parse_gate_list("raim,passthrough,raim")


# --------------------------------------------------------------------------- gate resolution

def test_unknown_gate_lists_known_ones():
    with pytest.raises(InputError, match=r"unknown gate 'nope'; known gates: .*passthrough.*raim"):
        resolve_gates(("passthrough", "nope"), explicit=False)


def test_explicit_gate_that_cannot_run_is_an_error(deep_log):
    no_labels = replace(deep_log, labels=None)
    with pytest.raises(InputError, match="oracle cannot run: oracle: needs NLOS labels"):
        resolve_gates(("passthrough", "oracle"), explicit=True, log=no_labels)


def test_default_gate_that_cannot_run_is_skipped(deep_log):
    no_labels = replace(deep_log, labels=None)
    specs, skipped = resolve_gates(("passthrough", "oracle"), explicit=False, log=no_labels)
    assert [s.name for s in specs] == ["passthrough"]
    assert [n for n, _ in skipped] == ["oracle"]


def test_parameters_for_a_gate_not_run_are_refused():
    with pytest.raises(InputError, match="parameters given for raim"):
        resolve_gates(("passthrough",), explicit=True, params={"raim": {"p_false_alarm": 1e-4}})


# --------------------------------------------------------------------------- runs

def test_every_gate_runs_on_the_same_epochs(comparison, deep_log):
    assert comparison.keys == RULE_GATES
    for r in comparison.runs:
        np.testing.assert_array_equal(r.result.t_gps_s, deep_log.obs.epoch_t_gps_s)


def test_oracle_exclusions_are_the_labels(comparison):
    s = comparison.run("oracle").scores
    # the oracle excludes exactly the observations labelled NLOS: both scores are 1 by construction
    assert s.exclusion_precision == 1.0 and s.exclusion_recall == 1.0
    assert s.n_labelled > 500


def test_passthrough_excludes_nothing(comparison):
    run = comparison.run("passthrough")
    assert run.scores.excluded_fraction == 0.0 and run.summary.n_excluded == 0
    assert run.scores.exclusion_recall == 0.0


def test_removing_nlos_beats_keeping_it(comparison):
    # NLOS delays in the high-rise preset are tens of metres, the LOS noise about a metre:
    # without them the error must shrink several-fold (measured 16.9 m vs 1.6 m on this drive).
    pt = comparison.run("passthrough").summary.h_rmse_m
    orc = comparison.run("oracle").summary.h_rmse_m
    assert orc < 0.5 * pt


def test_worker_processes_give_the_same_result_as_one_process(comparison, deep_log):
    specs, _ = resolve_gates(("raim",), explicit=True, log=deep_log)
    one = compare_gates(deep_log, specs, jobs=1)
    np.testing.assert_array_equal(one.run("raim").result.keep, comparison.run("raim").result.keep)
    np.testing.assert_allclose(one.run("raim").h_err_m, comparison.run("raim").h_err_m, rtol=0, atol=1e-9)


def test_log_without_reference_gives_exclusions_only(deep_log, tmp_path):
    from evaluation.compare import comparison_table_md, write_comparison

    log = replace(deep_log, truth=None)
    comp = compare_gates(log, [GateSpec("raim")], jobs=1)
    run = comp.run("raim")
    assert run.summary.accuracy is None and run.scores.t_first_divergence_s is None
    header = comparison_table_md(comp).splitlines()[0]
    assert "h_rmse" not in header and "excluded %" in header
    write_comparison(tmp_path, comp, log)  # plots say "no reference" instead of failing
    assert (tmp_path / "error_over_time.png").stat().st_size > 0


def test_duplicate_labels_are_refused(deep_log):
    with pytest.raises(InputError, match="given twice"):
        compare_gates(deep_log, [GateSpec("raim"), GateSpec("raim")], jobs=1)


# --------------------------------------------------------------------------- command line

def test_cli_writes_every_product(cli_out):
    code, out, _ = cli_out
    assert code == 0
    for f in ("comparison.json", "comparison.md", "error_over_time.png", "error_cdf.png"):
        assert (out / f).stat().st_size > 0, f
    for g in RULE_GATES:
        assert (out / g / "trajectory.csv").is_file() and (out / g / "summary.json").is_file()
    assert (out / "error_cdf.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_json_holds_the_fgo_run_summary_per_gate(cli_out):
    _, out, _ = cli_out
    data = json.loads((out / "comparison.json").read_text())
    assert tuple(data) == RULE_GATES
    for g, s in data.items():
        assert s["gate"] == g
        for k in ("h_rmse_m", "h_p95_m", "h_max_m", "diverged", "t_first_divergence_s", "excluded_fraction",
                  "exclusion_precision", "exclusion_recall", "epochs", "wall_s", "n_obs", "n_excluded"):
            assert k in s, (g, k)


def test_cli_markdown_table_has_a_row_per_gate(cli_out):
    _, out, _ = cli_out
    md = (out / "comparison.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| gate"))
    for col in ("h_rmse m", "h_p95 m", "h_max m", "diverged", "first divergence s", "excluded %",
                "excl. precision", "excl. recall"):
        assert col in header
    rows = [line for line in md.splitlines() if line.startswith("| ") and not line.startswith("| gate")]
    assert [r.split("|")[1].strip() for r in rows] == list(RULE_GATES)
    for r in rows:  # numbers parse
        float(r.split("|")[2])


def _rrd_entities(path: Path) -> dict[str, list]:
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for c in RrdReader(path).stream().to_chunks():
        out.setdefault(str(c.entity_path), []).append(c)
    return out


def test_rrd_has_every_gates_entities(cli_out):
    from evaluation.compare_view import gate_entities

    _, _, rrd = cli_out
    ents = _rrd_entities(rrd)
    for g in RULE_GATES:
        for e in gate_entities(g):
            assert "/" + e in ents, e
    for e in ("map/reference/path", "map/reference/position", "enu/reference/path"):
        assert "/" + e in ents


def test_rrd_carries_one_recording_and_its_blueprint(cli_out):
    from rerun.chunk import RrdReader

    _, _, rrd = cli_out
    r = RrdReader(rrd)
    assert len(r.recordings()) == 1 and len(r.blueprints()) == 1


def test_rrd_sky_plot_shows_each_gates_exclusions(cli_out):
    _, out, rrd = cli_out
    summaries = json.loads((out / "comparison.json").read_text())
    ents = _rrd_entities(rrd)
    for g in RULE_GATES:
        n = 0
        for c in ents[f"/sky/{g}/excluded"]:
            col = c.to_record_batch().column("Points2D:positions")
            n += sum(len(v) for v in col.to_pylist() if v)
        assert n == summaries[g]["n_excluded"], g


def test_cli_default_gates_skip_the_unavailable(deep_log_path, tmp_path):
    from evaluation.compare import DEFAULT_GATES
    from gate.learned import MODEL_KINDS, SHIPPED_MODEL_DIR

    missing = [g for g in DEFAULT_GATES if g in MODEL_KINDS and not (SHIPPED_MODEL_DIR / f"{g}.npz").is_file()]
    out = tmp_path / "default"
    assert compare_main([str(deep_log_path), "--out", str(out), "--jobs", "1"]) == 0
    ran = list(json.loads((out / "comparison.json").read_text()))
    assert ran == [g for g in DEFAULT_GATES if g not in missing]
    md = (out / "comparison.md").read_text()
    for g in missing:
        assert f"{g}: shipped model" in md


def test_cli_unknown_gate_is_one_error_line(deep_log_path, tmp_path, capsys):
    code = compare_main([str(deep_log_path), "--gates", "passthrough,bogus", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and "unknown gate 'bogus'" in err[0] and "known gates:" in err[0]
    assert not (tmp_path / "o").exists()


def test_cli_refuses_to_overwrite(cli_out, deep_log_path, capsys):
    _, out, _ = cli_out
    code = compare_main([str(deep_log_path), "--gates", "passthrough", "--out", str(out)])
    assert code == 1
    assert "use --force" in capsys.readouterr().err


def test_cli_bad_model_argument(deep_log_path, tmp_path, capsys):
    code = compare_main([str(deep_log_path), "--gates", "svm", "--model", f"svm={tmp_path / 'none.npz'}",
                         "--out", str(tmp_path / "o")])
    assert code == 1
    assert "model file not found" in capsys.readouterr().err


# --------------------------------------------------------------------------- real data

def test_real_berlin_labels(berlin_dir, tmp_path):
    from gnss_io.convert import from_smartloc

    log = from_smartloc(berlin_dir / "nlos_labels_rxm_rawx_first60s.csv",
                        [berlin_dir / "brdc1580.16n", berlin_dir / "brdc1580.16g"])
    comp = compare_gates(log, [GateSpec("passthrough"), GateSpec("oracle")], jobs=1, log_path="berlin")
    o = comp.run("oracle")
    assert o.scores.exclusion_precision == 1.0 and o.scores.exclusion_recall == 1.0
    lab = o.nlos_label
    # the oracle excludes the labelled-NLOS share of the candidates (smartLoc: 2574 of 4355 rows NLOS)
    assert o.scores.excluded_fraction == pytest.approx(np.mean(lab == 1), abs=1e-12)
    assert 0.5 < np.mean(lab[lab >= 0] == 1) < 0.65
