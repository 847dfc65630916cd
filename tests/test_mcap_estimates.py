"""``--mcap-out``: the log plus per-gate estimated trajectories as ``foxglove.LocationFix``
topics, read back with the ``mcap`` reader and the protobuf decoder (issue 13)."""

from __future__ import annotations

import csv
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pymap3d
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from evaluation.cli import compare_main
from evaluation.export_cli import main as export_main
from evaluation.run_cli import main
from fgo.config import FgoConfig
from fgo.run import run_fgo
from fgo.summary import summarize, write_outputs
from gate.base import make_gate
from gnss_io.log import read_log, write_log, write_log_with_estimates
from gnss_io.sim.scenario import SimConfig, simulate
from gnss_io.types import OBS_COLUMNS


@pytest.fixture(scope="module")
def log_file(tmp_path_factory) -> Path:
    # 20 s of open sky at 1 Hz: enough epochs for the smoother to start, fast to run twice.
    p = tmp_path_factory.mktemp("logs") / "open_sky.mcap"
    write_log(p, simulate(SimConfig(preset="open_sky", duration_s=20.0, seed=3)).log)
    return p


def read_mcap(path: Path) -> tuple[dict[str, str], Counter, dict[str, list]]:
    """(topic -> schema name, topic -> message count, topic -> decoded LocationFix messages)."""
    schemas: dict[str, str] = {}
    counts: Counter = Counter()
    fixes: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            schemas[channel.topic] = schema.name
            counts[channel.topic] += 1
            if schema.name == "foxglove.LocationFix":
                fixes.setdefault(channel.topic, []).append((message.log_time, decoded))
    return schemas, counts, fixes


@pytest.fixture(scope="module")
def run_out(log_file, tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("run")
    mc = d / "with_estimates.mcap"
    assert main(["--gate", "passthrough", str(log_file), "--out", str(d / "out"), "--mcap-out", str(mc),
                 "--no-viewer", "--no-progress"]) == 0
    return d / "out", mc


def test_estimate_and_reference_are_location_fixes(run_out):
    _, mc = run_out
    schemas, _, _ = read_mcap(mc)
    assert schemas["/estimate/passthrough"] == "foxglove.LocationFix"
    assert schemas["/ground_truth"] == "foxglove.LocationFix"


def test_estimate_positions_equal_the_trajectory_csv(run_out):
    out, mc = run_out
    with open(out / "trajectory.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["x_ecef_m"] != ""]
    assert rows, "the run produced no position"
    _, counts, fixes = read_mcap(mc)
    assert counts["/estimate/passthrough"] == len(rows)  # one message per epoch with a position
    csv_ecef = np.array([[float(r[k]) for k in ("x_ecef_m", "y_ecef_m", "z_ecef_m")] for r in rows])
    msgs = sorted(fixes["/estimate/passthrough"], key=lambda m: m[0])
    lat = np.array([m.latitude for _, m in msgs])
    lon = np.array([m.longitude for _, m in msgs])
    alt = np.array([m.altitude for _, m in msgs])
    mcap_ecef = np.column_stack(pymap3d.geodetic2ecef(lat, lon, alt))
    # Both sides are the same float64 positions through WGS-84 conversions (~1e-9 m round trip);
    # 1 mm is the brief's bar and far below any real difference (an epoch off by one moves metres).
    assert np.abs(mcap_ecef - csv_ecef).max() < 1e-3
    # UNKNOWN covariance unless the run computed a standard deviation for the row (trajectory.csv
    # sdn_m; the smoother's rows have one, single-point rows before it started none)
    kinds = [2 if r.get("sdn_m", "") != "" else 0 for r in rows]
    assert [m.frame_id for _, m in msgs] == ["wgs84"] * len(rows)
    assert [m.position_covariance_type for _, m in msgs] == kinds
    # the message timestamp and the MCAP log time are the same GPS-scale instant
    assert all(m.timestamp.ToNanoseconds() == t for t, m in msgs)


def test_original_topics_kept_and_log_still_reads(log_file, run_out):
    _, mc = run_out
    _, orig, _ = read_mcap(log_file)
    _, new, _ = read_mcap(mc)
    assert {t: n for t, n in new.items() if not t.startswith("/estimate/")} == dict(orig)
    a, b = read_log(log_file), read_log(mc)
    assert np.array_equal(a.obs.epoch_t_gps_s, b.obs.epoch_t_gps_s)
    for c in OBS_COLUMNS:  # every observation column decoded back bit for bit
        x, y = getattr(a.obs, c), getattr(b.obs, c)
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), c
    assert np.array_equal(a.truth.p_ecef_m, b.truth.p_ecef_m)
    assert a.info == b.info


def test_compare_writes_one_estimate_topic_per_gate(log_file, tmp_path):
    mc = tmp_path / "cmp.mcap"
    assert compare_main([str(log_file), "--gates", "passthrough,raim", "--out", str(tmp_path / "cmp"),
                         "--mcap-out", str(mc), "--jobs", "1"]) == 0
    schemas, _, _ = read_mcap(mc)
    est = sorted(t for t in schemas if t.startswith("/estimate/"))
    assert est == ["/estimate/passthrough", "/estimate/raim"]
    assert all(schemas[t] == "foxglove.LocationFix" for t in est)


def test_mcap_out_a_folder_is_one_error_line(log_file, tmp_path, capsys):
    code = main(["--gate", "passthrough", str(log_file), "--out", str(tmp_path / "o"), "--mcap-out", str(tmp_path),
                 "--no-viewer", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and err[0].startswith("fgo-run: error:") and "is a folder" in err[0]


def test_position_sigmas_reach_trajectory_csv_pos_and_location_fix(log_file, tmp_path):
    """``RunResult.p_sd_enu_m`` (filled here: the smoother does not fill it yet) goes to
    trajectory.csv ``sdn_m/sde_m/sdu_m``, to fgo-export's ``.pos`` sdn/sde/sdu columns and to the
    LocationFix ``position_covariance`` (ENU, DIAGONAL_KNOWN); single-point rows stay unknown."""
    log = read_log(log_file)
    res = run_fgo(log, make_gate("passthrough"), FgoConfig())
    fgo_rows = res.source == "fgo"
    assert fgo_rows.any() and (~fgo_rows).any()
    # distinct sigmas per axis and epoch, so a swapped axis or a shifted row shows
    i = np.arange(res.n_epochs, dtype=np.float64)
    sd = np.column_stack([0.20 + 0.01 * i, 0.35 + 0.002 * i, 0.9 + 0.03 * i])
    sd[~fgo_rows] = np.nan
    res = replace(res, p_sd_enu_m=sd)
    out = tmp_path / "run"
    out.mkdir()
    write_outputs(out, res, log, summarize(res, log).to_dict())

    with open(out / "trajectory.csv") as f:
        rows = list(csv.DictReader(f))
    got = np.array([[float(r[k]) if r[k] != "" else np.nan for k in ("sde_m", "sdn_m", "sdu_m")] for r in rows])
    np.testing.assert_allclose(got, sd, rtol=1e-9)  # the CSV's digits; NaN rows empty
    assert np.array_equal(np.isnan(got), np.isnan(sd))

    assert export_main([str(out), "--format", "pos", "--out", str(tmp_path / "exp")]) == 0
    lines = [ln.split() for ln in (tmp_path / "exp" / "trajectory.pos").read_text().splitlines() if not ln.startswith("%")]
    pos_sd = np.array([[float(ln[8]), float(ln[7]), float(ln[9])] for ln in lines])  # sde, sdn, sdu columns
    has_p = np.isfinite(res.p_ecef_m).all(axis=1)
    want = np.nan_to_num(sd[has_p], nan=0.0)  # RTKLIB writes 0 for what it did not estimate
    assert pos_sd.shape == want.shape
    assert np.abs(pos_sd - want).max() <= 0.5e-4  # %8.4f: half the last digit (0.05 mm)

    mc = tmp_path / "sd.mcap"
    write_log_with_estimates(mc, log, {"passthrough": (res.t_gps_s, res.p_ecef_m, res.p_sd_enu_m)})
    _, _, fixes = read_mcap(mc)
    msgs = sorted(fixes["/estimate/passthrough"], key=lambda m: m[0])
    assert len(msgs) == int(has_p.sum())
    cov = np.array([list(m.position_covariance) for _, m in msgs]).reshape(-1, 3, 3)
    kinds = np.array([m.position_covariance_type for _, m in msgs])
    known = fgo_rows[has_p]
    assert np.array_equal(kinds, np.where(known, 2, 0))  # DIAGONAL_KNOWN / UNKNOWN
    np.testing.assert_allclose(np.sqrt(np.diagonal(cov[known], axis1=1, axis2=2)), sd[has_p][known], rtol=1e-12)
    assert not cov[known][:, ~np.eye(3, dtype=bool)].any()  # diagonal only
    assert not cov[~known].any()
