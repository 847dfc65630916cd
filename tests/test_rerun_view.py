"""The Rerun recording of a run, read back from the ``.rrd`` (rerun.chunk.RrdReader): one code
path for one run and for a comparison, satellites labelled, series named, no p(NLOS) view for a
rule gate, and a ``gps_time`` timeline that holds GPS time (issue 13)."""

from __future__ import annotations

from decimal import Decimal
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from evaluation.rerun_view import ViewRun, gate_entities, log_run, log_runs
from fgo.config import FgoConfig
from fgo.run import run_fgo
from fgo.summary import run_errors_m
from gate.base import make_gate
from gnss_io.sim.scenario import SimConfig, simulate


@pytest.fixture(scope="module")
def sim_log():
    # 20 s of deep urban canyon at 1 Hz: the simulator's labels make the oracle exclude
    # satellites (so both sky lists fill) and give it a p(NLOS); passthrough gives none.
    return simulate(SimConfig(preset="deep_urban", duration_s=20.0, seed=3)).log


@pytest.fixture(scope="module")
def runs(sim_log):
    out = {}
    for g in ("passthrough", "oracle"):
        res = run_fgo(sim_log, make_gate(g), FgoConfig())
        out[g] = (res, run_errors_m(res, sim_log)[0])
    return out


@pytest.fixture(scope="module")
def rrds(runs, sim_log, tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("rrd")
    paths = {}
    for g, (res, err) in runs.items():
        paths[g] = d / f"{g}.rrd"
        log_run(res, sim_log, err, save=paths[g], spawn=False)
    paths["both"] = d / "both.rrd"
    log_runs([ViewRun(g, res, err) for g, (res, err) in runs.items()], sim_log, save=paths["both"])
    return paths


def _chunks(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    for c in RrdReader(path).stream().to_chunks():
        out.setdefault(str(c.entity_path), []).append(c.to_record_batch())
    return out


def _column(batches: list, name: str) -> list:
    vals = []
    for b in batches:
        if name in b.schema.names:
            vals += b.column(name).to_pylist()
    return vals


def _views(path: Path) -> dict[str, str]:
    """Blueprint view name -> its origin."""
    r = RrdReader(path)
    names, origins = {}, {}
    for c in r.stream(store=r.blueprints()[0]).to_chunks():
        b = c.to_record_batch()
        if "ViewBlueprint:display_name" in b.schema.names:
            names[str(c.entity_path)] = b.column("ViewBlueprint:display_name").to_pylist()[0][0]
        if "ViewBlueprint:space_origin" in b.schema.names:
            origins[str(c.entity_path)] = b.column("ViewBlueprint:space_origin").to_pylist()[0][0]
    return {names[k]: origins[k] for k in names}


def test_a_single_run_is_the_comparison_of_one_run(rrds):
    one = _chunks(rrds["passthrough"])
    both = _chunks(rrds["both"])
    for e in gate_entities("passthrough"):
        assert "/" + e in one, e
    # every entity of the single-run recording is in the comparison, with the same data
    for path, batches in one.items():
        assert path in both, path
        for col in ("Scalars:scalars", "Points2D:positions", "Points2D:labels", "GeoPoints:positions"):
            assert _column(batches, col) == _column(both[path], col), (path, col)
    # and the comparison holds the other gate's entities too
    assert all("/" + e in both for e in gate_entities("oracle"))


def test_sky_plot_satellites_are_labelled_with_their_ids(rrds, runs, sim_log):
    res, _ = runs["oracle"]
    ents = _chunks(rrds["oracle"])
    for name, sel in (("used", res.keep), ("excluded", ~res.keep)):
        labels = [s for per_epoch in _column(ents[f"/sky/oracle/{name}"], "Points2D:labels") for s in per_epoch or []]
        fin = sel & np.isfinite(res.el_rad) & np.isfinite(res.az_rad)
        assert sorted(labels) == sorted(sim_log.obs.sat_id[res.obs_row[fin]].astype(str).tolist()), name
    assert int((~res.keep).sum()) > 0  # the deep canyon makes the oracle exclude some


def test_error_and_per_satellite_series_are_named(rrds, runs, sim_log):
    ents = _chunks(rrds["both"])
    for g in runs:
        assert _column(ents[f"/error/{g}"], "SeriesLines:names") == [[g]]
    res, _ = runs["passthrough"]
    sats = set(sim_log.obs.sat_id[res.obs_row[np.isfinite(res.residual_m)]].astype(str).tolist())
    series = {p.rsplit("/", 1)[1] for p in ents if p.startswith("/residuals/passthrough/")}
    assert series == sats
    for s in sats:
        assert _column(ents[f"/residuals/passthrough/{s}"], "SeriesLines:names") == [[s]]


def test_no_p_nlos_view_or_entity_for_a_rule_gate(rrds):
    one = _chunks(rrds["passthrough"])
    assert not any(p.startswith("/p_nlos") for p in one)
    views = _views(rrds["passthrough"])
    assert not any(o.startswith("p_nlos") for o in views.values())
    assert views["residuals (m): passthrough"] == "residuals/passthrough"


def test_the_oracle_has_its_p_nlos_view_and_series(rrds, runs):
    views = _views(rrds["oracle"])
    assert views["p(NLOS): oracle"] == "p_nlos/oracle"
    ents = _chunks(rrds["oracle"])
    values = [v for p, b in ents.items() if p.startswith("/p_nlos/oracle/") for v in _column(b, "Scalars:scalars")]
    assert values and all(0.0 <= v[0] <= 1.0 for v in values)
    # in the comparison only the gate with a p(NLOS) gets the view
    both = _views(rrds["both"])
    assert not any(o == "p_nlos/passthrough" for o in both.values())


def test_gps_time_is_a_gps_timestamp_and_elapsed_a_duration(rrds, runs):
    res, err = runs["passthrough"]
    ents = _chunks(rrds["passthrough"])
    batch = ents["/error/passthrough"][0]
    m = np.isfinite(err)
    # exact reference: GPS seconds since 1980-01-06 + 315 964 800 s (1970 -> 1980, no leap
    # seconds: the GPS scale, as the MCAP log time) in nanoseconds, computed in decimal
    expect_ns = [int((Decimal(repr(t)) + 315_964_800) * 1_000_000_000) for t in res.t_gps_s[m].tolist()]
    got = batch.column("gps_time").cast("int64").to_pylist()
    # within 1 µs: the timeline is rounded to the microsecond, below float64's 0.24 µs at 1.45e9 s
    assert np.abs(np.array(got) - np.array(expect_ns)).max() <= 1000
    assert str(batch.schema.field("gps_time").type).startswith("timestamp")
    elapsed_s = np.array(batch.column("elapsed").cast("int64").to_pylist()) * 1e-9
    np.testing.assert_allclose(elapsed_s, res.t_gps_s[m] - res.t_gps_s[0], atol=1e-9)
    assert str(batch.schema.field("elapsed").type).startswith("duration")
    # a real date: the simulated drive's year, not seconds since the first epoch
    first = np.datetime64(got[0], "ns").astype("datetime64[Y]").astype(int) + 1970
    assert first >= 2000
