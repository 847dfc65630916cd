"""fgo-convert and fgo-spp as a user runs them: outputs, and one clear line for bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gnss_io.cli import convert_main, spp_main
from gnss_io.log import read_log


@pytest.fixture(scope="module")
def berlin_log(berlin_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = berlin_dir
    out = tmp_path_factory.mktemp("conv") / "berlin.mcap"
    rc = convert_main(["rinex", str(d / "Berlin_Potsdamer_Platz.obs"), str(d / "brdc1580.16n"),
                       str(d / "brdc1580.16g"), "--truth", str(d / "ground_truth_librsf.txt"),
                       "--truth-time-offset", "126641.7", "--odometry", str(d / "librsf_input_preprocessed.txt"),
                       "-o", str(out)])
    assert rc == 0
    return out


def _one_error_line(capsys: pytest.CaptureFixture, prog: str) -> str:
    text = capsys.readouterr().err
    assert "Traceback" not in text
    # progress bars may share stderr; the diagnosis itself is exactly one line
    err = [ln for ln in text.splitlines() if ln.startswith(f"{prog}:")]
    assert len(err) == 1, text
    assert err[0].startswith(f"{prog}: error: ")
    return err[0]


def test_convert_then_spp_writes_products(berlin_log: Path, tmp_path: Path) -> None:
    log = read_log(berlin_log)
    assert log.obs.n_epochs == 1375 and log.truth is not None and log.odometry is not None
    assert log.info.source == "rinex"
    out = tmp_path / "spp"
    assert spp_main([str(berlin_log), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("epochs", "epochs_solved", "epochs_per_s", "h_rmse_m", "h_p50_m", "h_p95_m", "h_max_m"):
        assert key in summary
    assert summary["epochs"] == 1375
    traj = np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True)
    assert len(traj) == 1375
    # Berlin Potsdamer Platz: 52.50 N, 13.37 E
    assert np.nanmedian(traj["lat_deg"]) == pytest.approx(52.505, abs=0.01)
    assert np.nanmedian(traj["lon_deg"]) == pytest.approx(13.374, abs=0.01)
    res = np.genfromtxt(out / "residuals.csv", delimiter=",", names=True, dtype=None, encoding=None)
    assert len(res) == log.obs.n_obs


def test_spp_refuses_to_overwrite(berlin_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "spp"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    assert spp_main([str(berlin_log), "--out", str(out)]) == 1
    assert "--force" in _one_error_line(capsys, "fgo-spp")
    assert (out / "summary.json").read_text() == "{}"


def test_convert_refuses_to_overwrite(berlin_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "x.mcap"
    out.write_bytes(b"keep me")
    rc = convert_main(["rinex", str(berlin_dir / "Berlin_Potsdamer_Platz.obs"), str(berlin_dir / "brdc1580.16n"),
                       "-o", str(out)])
    assert rc == 1
    _one_error_line(capsys, "fgo-convert")
    assert out.read_bytes() == b"keep me"


@pytest.mark.parametrize("case", ["missing_obs", "garbage_obs", "truncated_nav", "bad_truth_offset", "missing_truth"])
def test_convert_bad_input(case: str, berlin_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    d = berlin_dir
    obs, nav = d / "Berlin_Potsdamer_Platz.obs", d / "brdc1580.16n"
    extra: list[str] = []
    if case == "missing_obs":
        obs = tmp_path / "nope.obs"
    elif case == "garbage_obs":
        obs = tmp_path / "garbage.obs"
        obs.write_bytes(bytes(range(256)) * 50)
    elif case == "truncated_nav":
        text = nav.read_text()
        nav = tmp_path / "trunc.16n"
        nav.write_text(text[: len(text) // 3 + 17])  # cut inside a record
    elif case == "bad_truth_offset":
        extra = ["--truth", str(d / "ground_truth_librsf.txt"), "--truth-time-offset", "0"]
    elif case == "missing_truth":
        extra = ["--truth", str(tmp_path / "none.txt")]
    out = tmp_path / "out.mcap"
    rc = convert_main(["rinex", str(obs), str(nav), *extra, "-o", str(out)])
    assert rc == 1
    _one_error_line(capsys, "fgo-convert")
    assert not out.exists(), "no partial output"
    assert not list(tmp_path.glob(".out.mcap.*")), "no temporary file left behind"


@pytest.mark.parametrize("case", ["missing", "truncated", "not_mcap"])
def test_spp_bad_log(case: str, berlin_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.mcap"
    if case == "truncated":
        data = berlin_log.read_bytes()
        bad.write_bytes(data[: len(data) // 2])
    elif case == "not_mcap":
        bad.write_text("hello")
    out = tmp_path / "spp"
    assert spp_main([str(bad), "--out", str(out)]) == 1
    _one_error_line(capsys, "fgo-spp")
    assert not (out / "summary.json").exists()


def test_help_has_examples(capsys: pytest.CaptureFixture) -> None:
    for main in (convert_main, spp_main):
        with pytest.raises(SystemExit) as e:
            main(["--help"])
        assert e.value.code == 0
        assert "examples:" in capsys.readouterr().out


@pytest.mark.parametrize("case", ["garbage", "truncated_header", "empty"])
def test_convert_bad_ubx(case: str, walk_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.ubx"
    data = (walk_dir / "gnss_1730.ubx").read_bytes()
    bad.write_bytes({"garbage": bytes(range(256)) * 100, "truncated_header": data[:5], "empty": b""}[case])
    out = tmp_path / "out.mcap"
    assert convert_main(["ubx", str(bad), "-o", str(out)]) == 1
    _one_error_line(capsys, "fgo-convert")
    assert not out.exists()


@pytest.mark.parametrize("case", ["truncated_rows", "not_smartloc"])
def test_convert_bad_smartloc(case: str, berlin_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    text = (berlin_dir / "nlos_labels_rxm_rawx_first60s.csv").read_text()
    bad = tmp_path / "bad.csv"
    if case == "truncated_rows":
        cut = text[: len(text) // 2]
        bad.write_text(cut[: cut.rfind(";", 0, len(cut) - 50)])  # last row cut in the middle
    else:
        bad.write_text("a;b;c\n1;2;3\n")
    out = tmp_path / "out.mcap"
    assert convert_main(["smartloc", str(bad), "--nav", str(berlin_dir / "brdc1580.16n"), "-o", str(out)]) == 1
    _one_error_line(capsys, "fgo-convert")
    assert not out.exists()


def test_smartloc_converts_with_labels(berlin_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "labels.mcap"
    assert convert_main(["smartloc", str(berlin_dir / "nlos_labels_rxm_rawx_first60s.csv"), "--nav",
                         str(berlin_dir / "brdc1580.16n"), "--nav", str(berlin_dir / "brdc1580.16g"),
                         "-o", str(out)]) == 0
    log = read_log(out)
    assert log.labels is not None and len(log.labels) == 4355
    assert int((log.labels.nlos == 1).sum()) == 2574
    assert log.truth is not None and len(log.truth) == 285
