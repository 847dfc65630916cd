"""The ENU navigation frame (gnss_io.frames) and row-wise linear interpolation (gnss_io.interpolation)."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from gnss_io.frames import EnuFrame
from gnss_io.interpolation import interp_rows

ORIGIN_LLA = (52.5046, 13.3737, 74.0)  # Potsdamer Platz, Berlin
MM = 1e-3  # 1 millimetre


@pytest.fixture()
def frame() -> EnuFrame:
    return EnuFrame.from_ecef(np.array(pymap3d.geodetic2ecef(*ORIGIN_LLA)))


def test_frame_agrees_with_pymap3d_enu(frame):
    p_nav = np.random.default_rng(0).uniform(-2000, 2000, (50, 3))
    e, n, u = pymap3d.ecef2enu(*frame.to_ecef(p_nav).T, *ORIGIN_LLA)
    np.testing.assert_allclose(np.column_stack([e, n, u]), p_nav, atol=MM)


def test_frame_round_trip(frame):
    p_nav = np.random.default_rng(1).uniform(-2000, 2000, (50, 3))
    np.testing.assert_allclose(frame.to_nav(frame.to_ecef(p_nav)), p_nav, atol=MM)


def test_frame_from_lla_is_the_frame_from_its_ecef_point(frame):
    other = EnuFrame.from_lla(ORIGIN_LLA)
    np.testing.assert_allclose(other.origin_ecef_m, frame.origin_ecef_m, atol=MM)
    np.testing.assert_allclose(other.R_ecef_nav, frame.R_ecef_nav, atol=1e-12)
    assert other.h0_m == pytest.approx(frame.h0_m, abs=MM)


def test_interp_rows_is_exact_on_a_constant_velocity_track():
    # 1 Hz samples of a car at 12 m/s east, 3 m/s north: linear in time, so exact in between.
    t = 1.2e9 + np.arange(10.0)
    v = np.array([12.0, 3.0, 0.0])
    p = np.arange(10.0)[:, None] * v
    tq = 1.2e9 + np.array([0.25, 4.5, 8.999])
    np.testing.assert_allclose(interp_rows(t, p, tq), (tq - t[0])[:, None] * v, atol=1e-6)


def test_interp_rows_holds_the_end_samples_outside_the_span():
    t = np.array([0.0, 1.0, 2.0])
    values = np.array([[0.0, 5.0], [10.0, 6.0], [30.0, 7.0]])
    np.testing.assert_array_equal(interp_rows(t, values, np.array([-3.0, 9.0])), values[[0, -1]])


def test_interp_rows_of_one_sample_is_that_sample():
    values = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(interp_rows(np.array([5.0]), values, np.array([0.0, 5.0, 7.0])),
                                  np.repeat(values, 3, axis=0))
