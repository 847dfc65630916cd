"""The smoother's position covariance (``RunResult.p_sd_enu_m``, ``FgoEstimator.pose_cov``).

Two checks that can fail for different reasons:

- the algebra of :meth:`FgoEstimator.position_sd_enu_m` (lever arm through the attitude,
  body tangent axes to the local ENU frame at the antenna) against a Monte-Carlo of the same
  pose covariance pushed through GTSAM's own ``Pose3.retract`` (seeded);
- the covariance itself on the physically generated circle drive of ``test_fgo_smoother``
  (white Gaussian pseudorange/Doppler noise of known sigma, the model the smoother assumes):
  the online error of each update's newest epoch, divided by the reported standard
  deviation, must have a mean square near 1 (a wrong unit, a frame mix-up or a covariance
  of the wrong state is off by far more).
"""

from __future__ import annotations

import gtsam
import numpy as np
import pymap3d

from fgo.config import FgoConfig, SmootherConfig
from fgo.engines import EpochState
from fgo.smoother import FgoEstimator
from gnss_io.frames import EnuFrame
from tests.test_fgo_smoother import NOISE, Scenario, run


def test_position_sd_matches_a_monte_carlo_of_the_pose_covariance():
    rng = np.random.default_rng(7)
    lever = np.array([1.2, -0.4, 1.5])  # m, body: large enough that attitude errors matter
    est = FgoEstimator(FgoConfig(), ("G",), lever_body_m=lever)
    est.frame = EnuFrame.from_lla((52.5046, 13.3737, 74.0))
    # a pose 3 km north-east of the origin: the local ENU axes there differ from the frame's
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(0.7, 0.05, -0.03), np.array([2100.0, 2200.0, 15.0]))
    state = EpochState(0.0, pose, np.zeros(3), None, np.zeros(1), 0.0)
    A = rng.normal(size=(6, 6))
    scale = np.array([0.01] * 3 + [0.5] * 3)  # rad, m: a correlated covariance of roughly these sigmas
    cov = scale[:, None] * (A @ A.T / 6.0) * scale[None, :]
    sd = est.position_sd_enu_m([state], cov[None])[0]

    n = 40_000
    L = np.linalg.cholesky(cov)
    p = np.empty((n, 3))
    for i, d in enumerate(rng.normal(size=(n, 6)) @ L.T):
        q = pose.retract(d)
        p[i] = est.frame.to_ecef(q.translation() + q.rotation().matrix() @ lever)
    p0 = est.frame.to_ecef(pose.translation() + pose.rotation().matrix() @ lever)
    lat, lon, _ = pymap3d.ecef2geodetic(*p0, deg=False)
    R_ecef_enu = np.array([[-np.sin(lon), -np.sin(lat) * np.cos(lon), np.cos(lat) * np.cos(lon)],
                           [np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat) * np.sin(lon)],
                           [0.0, np.cos(lat), np.sin(lat)]])
    enu = (p - p0) @ R_ecef_enu
    mc = enu.std(axis=0)
    # 40 000 samples: a sample std is good to 1/sqrt(2n) = 0.35 % (1 sigma); the retraction's
    # second-order terms are below 1e-3 relative at these sigmas (0.01 rad, 0.5 m). 2 % is >5 sigma.
    np.testing.assert_allclose(sd, mc, rtol=0.02)
    # and the frame rotation matters: the same covariance in the origin's axes differs
    J = np.hstack([-pose.rotation().matrix() @ np.array([[0, -lever[2], lever[1]], [lever[2], 0, -lever[0]],
                                                         [-lever[1], lever[0], 0]]), pose.rotation().matrix()])
    sd_nav = np.sqrt(np.diag(J @ cov @ J.T))
    assert np.all(np.isfinite(sd)) and not np.allclose(sd, sd_nav, rtol=1e-6)


def test_reported_sd_matches_the_online_error_on_white_noise():
    """Three seeds of the 20 s circle at 10 Hz, updates every 1 s: the newest epoch of each
    update (the state the covariance belongs to) has normalised errors of mean square ~1."""
    cfg = FgoConfig(smoother=SmootherConfig(lag_s=3.0, update_every_s=1.0), obs=NOISE)
    z2 = []
    for seed in (1, 2, 3):
        sc = Scenario(seed=seed)
        _p, est = run(sc, cfg)
        for k, cov in est.pose_cov.items():
            st = est.online.get(k)
            if st is None or k < 10:  # the first second: the start's prior dominates
                continue
            t = st.t_gps_s
            sd = est.position_sd_enu_m([st], cov[None])[0]
            # the update's own epoch only: its online state is the update's estimate, cov its own
            if est.pose_cov.get(k + 1) is not cov:  # the batch's epochs share their last one's
                truth = sc.frame.to_ecef(sc.pose(t).translation())
                err_enu = est.frame.vec_to_nav(est.antenna_ecef(st)[0] - truth)  # origin ENU ~ local ENU (< 100 m)
                z2.extend(((err_enu[:2] / sd[:2]) ** 2).tolist())
    z2 = np.array(z2)
    assert z2.size >= 100
    # Errors of consecutive updates are correlated (the smoother carries information), so the
    # sample is worth fewer than its size; [0.33, 3] still rejects a sigma off by a factor 1.7.
    assert 0.33 < float(np.mean(z2)) < 3.0, float(np.mean(z2))
