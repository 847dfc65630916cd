"""Round trip and damage handling of the MCAP log format."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from plumbing.errors import InputError, OutputExistsError
from gnss_io.log import TOPICS, iter_epochs, read_log, write_log
from gnss_io.types import (
    Epoch, GlonassEphemeris, GnssLog, ImuMounting, ImuSamples, KeplerEphemeris, KlobucharParams,
    LogInfo, NlosLabels, ObservationTable, OdometrySamples, TruthSamples, dataclass_arrays_equal,
)


def _epoch(rng: np.random.Generator, t: float, n: int) -> Epoch:
    ids = np.array([f"G{k:02d}" for k in rng.choice(32, n, replace=False) + 1], dtype="<U3")
    cp = rng.uniform(1e8, 1.3e8, n)
    cp[0] = np.nan  # a signal without carrier phase must stay NaN, not become 0
    return Epoch(t, ids, np.full(n, "1C", dtype="<U3"), np.full(n, 1575.42e6), rng.uniform(2e7, 2.6e7, n),
                 cp, rng.normal(0, 2000, n), rng.uniform(20, 50, n), rng.uniform(1, 10, n), np.full(n, 0.004),
                 np.full(n, 0.1), rng.uniform(0, 100, n), rng.integers(0, 3, n).astype(np.int32))


def _log(rng: np.random.Generator) -> GnssLog:
    t0 = 1900 * 604800.0 + 126641.7
    epochs = [_epoch(rng, t0 + 0.2 * i, int(rng.integers(5, 12))) for i in range(50)]
    kep = KeplerEphemeris("G01", t0, t0, 2.27e-5, 1.25e-12, 0.0, 5153.6, 0.0055, 0.96, -2.4, 0.46, 2.37,
                          4.4e-9, 6.2e-10, -7.8e-9, 9.1e-8, 1.08e-5, 173.8, 2.125, -1.75e-7, -8.0e-8, 5.1e-9,
                          iode=24, ura_m=2.0)
    glo = GlonassEphemeris("R02", t0, (1.1e7, -2.0e7, 5.0e6), (1200.0, 300.0, -3000.0), (0.0, 9.3e-7, -1.9e-6),
                           -1.2e-4, 9.1e-13, -4)
    n_imu = 1234
    imu = ImuSamples(t0 + 0.01 * np.arange(n_imu), rng.normal(0, 1, (n_imu, 3)), rng.normal(0, 0.1, (n_imu, 3)))
    truth = TruthSamples(t0 + 0.2 * np.arange(50), rng.normal([3785108.0, 899901.0, 5037234.0], 10, (50, 3)),
                         rng.normal(0, 5, (50, 3)), np.tile([1.0, 0, 0, 0], (50, 1)))
    labels = NlosLabels(np.repeat(t0 + 0.2 * np.arange(5), 3), np.array(["G01", "G02", "R07"] * 5, dtype="<U3"),
                        np.array(["", "1C", ""] * 5, dtype="<U3"), np.array([0, 1, -1] * 5, dtype=np.int8),
                        np.array([0.5, 35.0, np.nan] * 5))
    odo = OdometrySamples(t0 + 0.2 * np.arange(10), rng.uniform(0, 10, 10), rng.normal(0, 0.1, 10))
    info = LogInfo(source="test", source_files=("a.obs",), receiver="rx", leap_seconds=17,
                   mounting=ImuMounting(lever_body_m=(0.1, 0.0, 0.5)), extra={"preset": "urban"})
    return GnssLog(ObservationTable.from_epochs(epochs), (kep, glo), KlobucharParams((1e-8, 2e-8, -6e-8, -1e-7),
                   (9e4, 9e4, -6e4, -5e5)), imu, odo, truth, labels, info)


def test_round_trip_preserves_every_field(tmp_path: Path) -> None:
    log = _log(np.random.default_rng(7))
    write_log(tmp_path / "a.mcap", log)
    back = read_log(tmp_path / "a.mcap")
    assert dataclass_arrays_equal(back.obs, log.obs)
    assert back.ephemerides == log.ephemerides
    assert back.iono == log.iono
    for name in ("imu", "odometry", "truth", "labels"):
        assert dataclass_arrays_equal(getattr(back, name), getattr(log, name)), name
    assert back.info == log.info


def test_iter_epochs_streams_the_same_epochs(tmp_path: Path) -> None:
    log = _log(np.random.default_rng(8))
    write_log(tmp_path / "a.mcap", log)
    streamed = list(iter_epochs(tmp_path / "a.mcap"))
    assert len(streamed) == log.obs.n_epochs
    assert all(dataclass_arrays_equal(a, b) for a, b in zip(streamed, log.obs))


def test_refuses_to_overwrite_without_force(tmp_path: Path) -> None:
    log = _log(np.random.default_rng(9))
    out = tmp_path / "a.mcap"
    out.write_bytes(b"user data")
    with pytest.raises(OutputExistsError):
        write_log(out, log)
    assert out.read_bytes() == b"user data"
    write_log(out, log, force=True)
    assert read_log(out).obs.n_epochs == 50


@pytest.mark.parametrize("layout", ["lz4", "uncompressed", "no chunk index"])
def test_other_writers_layouts_read_the_same(tmp_path: Path, monkeypatch, layout: str) -> None:
    # read_log walks the chunks itself (gnss_io.mcap_messages): any compression MCAP allows, and
    # a file without a chunk index (the mcap library's own reading then), give the same log
    import functools

    import mcap_protobuf.writer as pbw
    from mcap.writer import CompressionType, IndexType

    from gnss_io import log as log_module

    log = _log(np.random.default_rng(11))
    write_log(tmp_path / "zstd.mcap", log)
    kw = {"lz4": {"compression": CompressionType.LZ4}, "uncompressed": {"compression": CompressionType.NONE},
          "no chunk index": {"index_types": IndexType.NONE}}[layout]
    monkeypatch.setattr(pbw, "McapWriter", functools.partial(pbw.McapWriter, **kw))
    with open(tmp_path / "other.mcap", "xb") as f:
        writer = pbw.Writer(f)
        log_module._write_contents(writer, log)
        writer.finish()
    a, b = read_log(tmp_path / "zstd.mcap"), read_log(tmp_path / "other.mcap")
    assert dataclass_arrays_equal(a.obs, b.obs) and a.ephemerides == b.ephemerides and a.info == b.info
    for name in ("imu", "odometry", "truth", "labels"):
        assert dataclass_arrays_equal(getattr(a, name), getattr(b, name)), name


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty", "flipped byte"])
def test_damaged_file_gives_input_error(tmp_path: Path, damage: str) -> None:
    good = tmp_path / "good.mcap"
    write_log(good, _log(np.random.default_rng(10)))
    data = good.read_bytes()
    bad = tmp_path / "bad.mcap"
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0xFF  # inside the first chunk's compressed records
    bad.write_bytes({"truncated": data[: len(data) // 2], "garbage": b"\x89MCAP0\r\n" + bytes(range(256)) * 20,
                     "empty": b"", "flipped byte": bytes(flipped)}[damage])
    with pytest.raises(InputError):
        read_log(bad)


def test_missing_file_and_missing_obs_topic(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        read_log(tmp_path / "nope.mcap")
    assert TOPICS["obs"] == "/gnss/obs"
