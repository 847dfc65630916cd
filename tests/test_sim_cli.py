"""``fgo-sim`` command line: help, a full run to a readable log, one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gnss_io.log import read_log
from gnss_io.sim.cli import main


def test_help_explains_every_preset_and_gives_examples(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in ("open_sky", "suburban", "urban", "deep_urban"):
        assert f"  {name}" in out
    assert "examples:" in out and "fgo-sim --preset" in out


def test_run_writes_a_complete_labelled_log(tmp_path, capsys):
    out = tmp_path / "u.mcap"
    assert main(["--preset", "urban", "--duration", "8", "--seed", "4", "-o", str(out), "--no-progress"]) == 0
    log = read_log(out)
    assert log.obs.n_epochs == 81 and log.obs.n_obs > 500
    assert len(log.imu) == 801
    assert len(log.truth) == 81 and np.isfinite(log.truth.q_enu_body_wxyz).all()
    assert len(log.labels) == log.obs.n_obs and set(np.unique(log.labels.nlos)) <= {-1, 0, 1}
    assert log.info.source == "fgo-sim" and log.info.simulated
    assert log.info.extra["preset"] == "urban" and log.info.extra["seed"] == "4"
    assert len(json.loads(log.info.extra["origin_lla"])) == 3
    assert log.info.mounting.lever_body_m == (0.3, 0.0, 0.9)
    assert log.ephemerides and log.iono is not None
    assert "wrote" in capsys.readouterr().err
    assert log.odometry is None


def test_refuses_to_overwrite_without_force(tmp_path, capsys):
    out = tmp_path / "x.mcap"
    out.write_bytes(b"keep me")
    assert main(["--duration", "2", "-o", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists" in err[0]
    assert out.read_bytes() == b"keep me"
    assert main(["--duration", "2", "-o", str(out), "--no-progress", "--force"]) == 0


@pytest.mark.parametrize("args, words", [
    (["--duration", "-5"], "duration"),
    (["--rate", "3"], "rate"),
    (["--origin", "52.5,13.4"], "--origin"),
    (["--origin", "152.5,13.4,10"], "out of range"),
    (["--start", "1900"], "--start"),
    (["--systems", "GX"], "--systems"),
    (["--nav", "/nonexistent/brdc.16n"], "no such"),
    (["--buildings", "/nonexistent/city.geojson"], "no such"),
])
def test_bad_input_is_one_error_line_and_exit_1(tmp_path, capsys, args, words):
    code = main(args + ["-o", str(tmp_path / "o.mcap"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and err[0].startswith("fgo-sim: error:") and words in err[0]
    assert "Traceback" not in err[0]
    assert not (tmp_path / "o.mcap").exists()


def test_malformed_geojson_is_one_error_line(tmp_path, capsys):
    bad = tmp_path / "c.geojson"
    bad.write_text("{not json")
    assert main(["--buildings", str(bad), "--origin", "50,6,0", "-o", str(tmp_path / "o.mcap"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "GeoJSON" in err[0]
