"""City model, ray casting, reflections, driving and constellations of the simulator."""

from __future__ import annotations

import json
import math

import numpy as np
import pymap3d
import pytest
from matplotlib.path import Path as MplPath

from gnss_io.corrections import elevation_azimuth_rad
from plumbing.errors import InputError
from gnss_io.orbits import EphemerisSelection, EphemerisTable, satellite_states
from gnss_io.sim.city import CityParams, RoadGraph, city_from_footprints, load_geojson_city, procedural_city
from gnss_io.sim.constellation import nominal_ephemerides
from gnss_io.sim.raycast import find_reflections, ray_wall_hits, rays_blocked, sky_length_m
from gnss_io.sim.trajectory import DriveParams, drive
from gnss_io.types import GlonassEphemeris, KeplerEphemeris, gps_seconds

T0 = float(gps_seconds(2400, 300000.0))


@pytest.fixture(scope="module")
def city():
    return procedural_city(CityParams(height_median_m=25.0), np.random.default_rng(1))


def _one_wall_city(height_m: float = 20.0):
    """A 100 m × 10 m building whose south facade is the line y = 0, x ∈ [−50, 50]."""
    fp = np.array([[-50.0, 0.0], [50.0, 0.0], [50.0, 10.0], [-50.0, 10.0]])
    roads = RoadGraph(np.array([[-100.0, -20.0], [100.0, -20.0]]), np.array([[0, 1]]))
    return city_from_footprints([fp], np.array([height_m]), roads, wall_loss_db=np.array([6.0]))


def test_broad_phase_finds_exactly_the_brute_force_hits(city):
    rng = np.random.default_rng(2)
    m = 3000
    nodes = city.roads.nodes_enu_m
    o = np.zeros((m, 3))
    o[:, :2] = nodes[rng.integers(0, len(nodes), m)] + rng.uniform(-4, 4, (m, 2))
    o[:, 2] = rng.uniform(1.0, 3.0, m)
    az = rng.uniform(0, 2 * np.pi, m)
    tan_el = np.tan(np.radians(rng.uniform(3.0, 85.0, m)))
    u = np.column_stack([np.sin(az), np.cos(az)])
    t_max = sky_length_m(city, o[:, 2], tan_el)
    fast = rays_blocked(city, o, u, tan_el, t_max)
    w = np.arange(city.n_walls)
    brute = np.array([ray_wall_hits(city, np.repeat(o[i:i + 1, :2], len(w), 0), np.full(len(w), o[i, 2]),
                                    np.repeat(u[i:i + 1], len(w), 0), np.full(len(w), tan_el[i]),
                                    np.full(len(w), t_max[i]), w).any() for i in range(m)])
    assert 0.2 < brute.mean() < 0.9  # both outcomes are well represented
    np.testing.assert_array_equal(fast, brute)


@pytest.mark.parametrize("el_deg, expect_blocked", [(30.0, True), (60.0, True), (62.5, False), (80.0, False)])
def test_ray_over_a_wall_is_blocked_only_below_its_top(el_deg, expect_blocked):
    # antenna 1.5 m high, 10 m south of a 20 m facade, looking north: the ray passes the
    # facade at 1.5 + 10·tan(el), so it clears the roof for el > atan(1.85) = 61.6°
    c = _one_wall_city(20.0)
    o = np.array([[0.0, -10.0, 1.5]])
    tan_el = np.array([math.tan(math.radians(el_deg))])
    blocked = rays_blocked(c, o, np.array([[0.0, 1.0]]), tan_el, sky_length_m(c, o[:, 2], tan_el))
    assert bool(blocked[0]) == expect_blocked


def test_single_facade_reflection_matches_the_image_formula():
    c = _one_wall_city(30.0)
    d_m = 12.0
    rx = np.array([[5.0, -d_m, 1.5]])
    el, az = math.radians(25.0), math.radians(200.0)  # satellite behind the antenna, facade faces it
    r_sat = 2.2e7
    sat = rx + r_sat * np.array([[math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)]])
    refl = find_reflections(c, rx, sat, np.array([0]), np.array([100.0]))
    assert refl.wall[0] >= 0
    n_dot_d = -math.cos(el) * math.cos(az)  # facade normal is −y
    # plane-wave limit 2·D·cos(el)·cos(Δaz), exact to ~D²/r_sat
    assert refl.extra_delay_m[0] == pytest.approx(2 * d_m * n_dot_d, abs=1e-4)
    q = refl.q_enu_m[0]
    assert q[1] == pytest.approx(0.0, abs=1e-9)
    assert q[2] == pytest.approx(1.5 + d_m / n_dot_d * math.sin(el), abs=1e-4)


def test_no_reflection_when_the_satellite_is_behind_the_facade():
    c = _one_wall_city(30.0)
    rx = np.array([[5.0, -12.0, 1.5]])
    el, az = math.radians(25.0), math.radians(20.0)  # north: behind the building, not in front of the facade
    sat = rx + 2.2e7 * np.array([[math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)]])
    refl = find_reflections(c, rx, sat, np.array([0]), np.array([100.0]))
    assert refl.wall[0] == -1


def test_no_reflection_above_the_roof():
    c = _one_wall_city(8.0)
    rx = np.array([[5.0, -40.0, 1.5]])
    el, az = math.radians(30.0), math.radians(180.0)  # specular point 40/cos·sin above ground > 8 m
    sat = rx + 2.2e7 * np.array([[math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)]])
    assert find_reflections(c, rx, sat, np.array([0]), np.array([100.0])).wall[0] == -1


def test_geojson_buildings_heights_and_roads(tmp_path):
    origin = (50.7753, 6.0839, 170.0)

    def ll(e, n):
        lat, lon, _ = pymap3d.enu2geodetic(e, n, 0.0, *origin)
        return [float(lon), float(lat)]

    def square(x0, y0, s):
        return [[ll(x0, y0), ll(x0 + s, y0), ll(x0 + s, y0 + s), ll(x0, y0 + s), ll(x0, y0)]]

    def feature(props, geometry):
        return {"type": "Feature", "properties": props, "geometry": geometry}

    doc = {"type": "FeatureCollection", "features": [
        feature({"height": 21.0}, {"type": "Polygon", "coordinates": square(10, 10, 20)}),
        feature({"building:levels": "4"}, {"type": "Polygon", "coordinates": square(-40, 10, 20)}),
        feature({"highway": "residential"}, {"type": "LineString", "coordinates": [ll(-100, 0), ll(0, 0), ll(100, 0)]}),
        feature({}, {"type": "LineString", "coordinates": [ll(0, 0), ll(0, -100)]}),
    ]}
    path = tmp_path / "c.geojson"
    path.write_text(json.dumps(doc))
    c = load_geojson_city(path, origin, rng=np.random.default_rng(0))
    assert sorted(c.building_height_m.tolist()) == [12.0, 21.0]
    assert c.n_walls == 8
    assert len(c.roads.nodes_enu_m) == 4 and len(c.roads.edges) == 3  # the shared vertex is one junction
    np.testing.assert_allclose(c.footprints_enu_m[0].min(axis=0), [10.0, 10.0], atol=0.05)


def test_geojson_without_roads_is_an_input_error(tmp_path):
    path = tmp_path / "c.geojson"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"height": 5},
         "geometry": {"type": "Polygon", "coordinates": [[[6.0, 50.0], [6.001, 50.0], [6.001, 50.001], [6.0, 50.0]]]}}]}))
    with pytest.raises(InputError, match="road"):
        load_geojson_city(path, (50.0, 6.0, 0.0), rng=np.random.default_rng(0))


def test_drive_stays_on_the_streets_within_the_limits(city):
    p = DriveParams()
    tr = drive(city.roads, p, np.random.default_rng(4), t0_gps_s=T0, duration_s=300.0, imu_rate_hz=100.0)
    inside = np.zeros(len(tr), dtype=bool)
    for fp in city.footprints_enu_m:
        inside |= MplPath(fp).contains_points(tr.p_nav_m[::5, :2]).repeat(5)[: len(tr)]
    assert not inside.any()
    speed = np.linalg.norm(tr.v_nav_mps, axis=1)
    assert speed.max() <= p.cruise_mps[1] + 1e-9
    assert (speed < 1e-6).mean() > 0.02  # it stops (start and traffic lights)
    # lateral acceleration v·ψ̇ within the limit (plus the steering ramp's sampling)
    assert np.max(np.abs(tr.f_body_mps2[:-1, 1])) < p.lateral_mps2 * 1.1
    turn = np.abs(np.unwrap(tr.yaw_rad)[-1] - tr.yaw_rad[0]) + np.abs(np.diff(tr.yaw_rad)).sum()
    assert turn > np.pi  # it turns at junctions


@pytest.fixture(scope="module")
def sky():
    recs = nominal_ephemerides(T0, T0 + 3 * 3600.0, np.random.default_rng(3))
    return recs, EphemerisTable.from_records(list(recs))


def test_nominal_records_hand_over_without_jumps(sky):
    """Consecutive records of a satellite describe one orbit: at the midpoint between their
    reference times both give the same position (< 1 mm; GLONASS: our RK4 vs the receiver's)."""
    _, table = sky
    worst = 0.0
    for kind in ("kepler", "glonass"):
        cols = getattr(table, kind)
        same = cols.sat_id[1:] == cols.sat_id[:-1]
        a = np.flatnonzero(same)
        b = a + 1
        t_mid = 0.5 * (cols.toe_gps_s[a] + cols.toe_gps_s[b])
        none = np.full(len(a), -1)
        def sel(rows):
            return EphemerisSelection(rows if kind == "kepler" else none, rows if kind == "glonass" else none,
                                      np.ones(len(a), dtype=bool))
        sa = satellite_states(table, cols.sat_id[a], t_mid, selection=sel(a))
        sb = satellite_states(table, cols.sat_id[b], t_mid, selection=sel(b))
        worst = max(worst, float(np.linalg.norm(sa.p_ecef_m - sb.p_ecef_m, axis=1).max()))
        assert np.abs(sa.clk_s - sb.clk_s).max() * 299792458.0 < 1e-3
    assert worst < 1e-3


def test_nominal_constellations_size_and_visibility(sky):
    recs, table = sky
    sats = sorted({r.sat_id for r in recs})
    counts = {s: sum(x[0] == s for x in sats) for s in "GECR"}
    assert counts == {"G": 31, "E": 24, "C": 32, "R": 24}
    assert {r.freq_slot for r in recs if isinstance(r, GlonassEphemeris)} <= set(range(-7, 7))
    rx = np.array(pymap3d.geodetic2ecef(52.5, 13.4, 80.0))
    for t in T0 + np.array([0.0, 3600.0, 7200.0]):
        st = satellite_states(table, sats, np.full(len(sats), t))
        assert st.valid.all()
        el, _ = elevation_azimuth_rad(rx_ecef_m=rx, sat_ecef_m=st.p_ecef_m)
        assert 28 <= int(np.sum(el > np.radians(5.0))) <= 48


def test_beidou_geo_satellites_are_geostationary(sky):
    _, table = sky
    geo = np.array(["C01", "C02", "C03", "C04", "C05"])
    lons = []
    for t in (T0 + 600.0, T0 + 5400.0):
        st = satellite_states(table, geo, np.full(5, t))
        lat, lon, h = pymap3d.ecef2geodetic(*st.p_ecef_m.T)
        assert np.abs(lat).max() < 1e-6
        assert np.linalg.norm(st.v_ecef_mps, axis=1).max() < 1e-3
        lons.append(lon)
    np.testing.assert_allclose(lons[0], [140.0, 80.0, 110.5, 160.0, 58.75], atol=1e-6)
    np.testing.assert_allclose(lons[1], lons[0], atol=1e-6)


def test_kepler_records_are_valid_broadcast_values(sky):
    recs, _ = sky
    kep = [r for r in recs if isinstance(r, KeplerEphemeris)]
    assert all(-np.pi <= r.omega0_rad <= np.pi and -np.pi <= r.m0_rad <= np.pi for r in kep)
    assert all(0 <= r.e < 0.02 and r.health == 0 for r in kep)
    gps_toes = sorted({r.toe_gps_s for r in kep if r.sat_id[0] == "G"})
    assert np.all(np.mod(gps_toes, 7200.0) == 0)  # even hours, as the control segment uploads
    bds_toes = sorted({r.toe_gps_s for r in kep if r.sat_id[0] == "C"})
    assert np.all(np.mod(np.array(bds_toes) - 14.0, 3600.0) == 0)  # whole BDT hours
