"""Gate interface, registry and the rule gates (passthrough, raim, oracle) on generated epochs.

Epochs are physically generated: GPS-like satellites (orbit radius 26 560 km) spread over the
sky above 10°, a receiver on the WGS84 ellipsoid, pseudoranges = range + Sagnac + receiver
clock + seeded Gaussian noise with the sigma the gate is told.
"""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from gate.base import GateEpoch, PredictedState, PredictionSource, available_gates, check_decision, make_gate
from gate.rules import raim_exclusion
from gnss_io.corrections import geometric_range_m
from plumbing.errors import FgoError
from gate.base import GateDecision
from gnss_io.types import Epoch

RX_LLA = (52.5, 13.37, 40.0)
ORBIT_RADIUS_M = 26_560e3


def _sky(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) satellite ECEF positions at elevations 10-85° around the receiver."""
    az = rng.uniform(0, 360, n)
    el = rng.uniform(10, 85, n)
    # Range to a sphere of ORBIT_RADIUS_M along each line of sight.
    p_rx = np.array(pymap3d.geodetic2ecef(*RX_LLA))
    e, nn, u = pymap3d.aer2enu(az, el, 1.0)
    los = np.column_stack(pymap3d.enu2uvw(e, nn, u, RX_LLA[0], RX_LLA[1]))
    b = los @ p_rx
    rng_m = -b + np.sqrt(b**2 - (p_rx @ p_rx - ORBIT_RADIUS_M**2))
    return p_rx + los * rng_m[:, None]


def _epoch(n: int, rng: np.random.Generator, *, sigma_m: float = 2.0, fault_m: dict[int, float] | None = None,
           systems: str = "G", labels: np.ndarray | None = None) -> GateEpoch:
    p_rx = np.array(pymap3d.geodetic2ecef(*RX_LLA))
    sat = _sky(n, rng)
    clk = np.array([3.0e4 if s == "G" else 3.0e4 + 25.0 for s in (systems * n)[:n]])
    pr = geometric_range_m(rx_ecef_m=p_rx, sat_ecef_m=sat) + clk + rng.normal(0, sigma_m, n)
    for i, f in (fault_m or {}).items():
        pr[i] += f
    sys_ = np.array(list((systems * n)[:n]), dtype="<U1")
    ids = np.array([f"{s}{i + 1:02d}" for i, s in enumerate(sys_)], dtype="<U3")
    nan = np.full(n, np.nan)
    ep = Epoch(1.2e9, ids, np.full(n, "1C", dtype="<U3"), np.full(n, 1575.42e6), pr, nan, nan, np.full(n, 45.0),
               nan, nan, nan, nan, np.zeros(n, dtype=np.int32))
    el, az = np.full(n, 0.5), np.zeros(n)
    return GateEpoch(epoch=ep, index=0, obs_row=np.arange(n), clock_system=sys_, sat_p_ecef_m=sat,
                     sat_v_ecef_mps=np.zeros((n, 3)), sat_clk_s=np.zeros(n), sat_clk_drift_sps=np.zeros(n), el_rad=el,
                     az_rad=az, pr_corrected_m=pr, pr_sigma_m=np.full(n, sigma_m), ls_residual_m=nan,
                     spp_p_ecef_m=p_rx + 3.0, nlos_label=labels)


def _known(p_ecef_m: np.ndarray) -> PredictedState:
    return PredictedState(1.2e9, PredictionSource.SMOOTHER, p_ecef_m, np.zeros(3), ("G",), np.array([3.0e4]))


# --------------------------------------------------------------------------- registry

def test_unknown_gate_lists_known_names():
    with pytest.raises(FgoError) as err:
        make_gate("no_such_gate")
    for name in ("passthrough", "raim", "oracle"):
        assert name in str(err.value)


def test_rule_gates_are_registered():
    assert {"passthrough", "raim", "oracle"} <= set(available_gates())


def test_gate_rejects_unknown_parameter():
    with pytest.raises(FgoError, match="passthrough"):
        make_gate("passthrough", model="x.pt")


def test_passthrough_keeps_everything():
    rng = np.random.default_rng(1)
    ep = _epoch(8, rng)
    d = make_gate("passthrough").decide(ep, (), PredictedState.unknown(ep.t_gps_s))
    assert d.keep.all() and d.keep.shape == (8,)


def test_check_decision_rejects_misaligned_output():
    with pytest.raises(FgoError, match="shape"):
        check_decision(GateDecision(keep=np.ones(3, dtype=bool)), 4, "x")


# --------------------------------------------------------------------------- raim

def test_raim_false_alarm_rate_matches_its_setting():
    # 400 consistent epochs of 9 satellites: exclusions happen only as false alarms, at rate p_fa.
    rng = np.random.default_rng(7)
    gate = make_gate("raim", p_false_alarm=0.05)
    alarms = 0
    for _ in range(400):
        ep = _epoch(9, rng)
        alarms += int(not gate.decide(ep, (), PredictedState.unknown(ep.t_gps_s)).keep.all())
    # Binomial(400, 0.05): mean 20, sd 4.4; the band is ±3 sd.
    assert 7 <= alarms <= 33


@pytest.mark.parametrize("fault_m", [40.0, -40.0, 150.0])
def test_raim_excludes_a_faulty_satellite(fault_m):
    # 10 satellites, sigma 2 m: a 40 m fault is 20 sigma, found whatever its sign.
    rng = np.random.default_rng(3)
    found = 0
    for _ in range(20):
        ep = _epoch(10, rng, fault_m={4: fault_m})
        keep = make_gate("raim").decide(ep, (), PredictedState.unknown(ep.t_gps_s)).keep
        found += int(not keep[4] and keep.sum() >= 8)
    assert found >= 19


def test_raim_excludes_two_faults_iteratively():
    rng = np.random.default_rng(5)
    ep = _epoch(12, rng, fault_m={2: 60.0, 7: 90.0})
    keep = make_gate("raim").decide(ep, (), PredictedState.unknown(ep.t_gps_s)).keep
    assert not keep[2] and not keep[7] and keep.sum() == 10


def test_raim_keeps_all_below_five_satellites():
    rng = np.random.default_rng(2)
    ep = _epoch(4, rng, fault_m={1: 500.0})
    assert make_gate("raim").decide(ep, (), PredictedState.unknown(ep.t_gps_s)).keep.all()


def test_raim_needs_redundancy_per_clock():
    # Five satellites over two constellations: 3 + 2 clocks = 5 unknowns, no redundancy.
    rng = np.random.default_rng(2)
    ep = _epoch(5, rng, fault_m={1: 500.0}, systems="GR")
    assert make_gate("raim").decide(ep, (), PredictedState.unknown(ep.t_gps_s)).keep.all()


def test_raim_predicted_reference_adds_redundancy():
    # Six satellites, three clocks: no redundancy for a snapshot fix (6 unknowns), but a 3 m
    # position prior from the prediction adds three degrees of freedom.
    rng = np.random.default_rng(2)
    ep = _epoch(6, rng, fault_m={1: 500.0}, systems="GRE")
    p_rx = np.array(pymap3d.geodetic2ecef(*RX_LLA))
    assert make_gate("raim", reference="ls").decide(ep, (), _known(p_rx)).keep.all()
    keep = make_gate("raim", reference="predicted", prediction_sigma_m=3.0).decide(ep, (), _known(p_rx)).keep
    assert not keep[1] and keep.sum() == 5


def test_raim_never_excludes_below_min_satellites():
    rng = np.random.default_rng(11)
    ep = _epoch(7, rng, fault_m={0: 80.0, 1: 120.0, 2: 200.0, 3: 300.0})
    keep = raim_exclusion(ep.sat_p_ecef_m, ep.pr_corrected_m, ep.pr_sigma_m, ep.clock_system, ep.spp_p_ecef_m,
                          min_satellites=5)
    assert keep.sum() >= 5


def test_raim_rejects_bad_settings():
    rng = np.random.default_rng(1)
    ep = _epoch(8, rng)
    with pytest.raises(FgoError, match="p_false_alarm"):
        make_gate("raim", p_false_alarm=2.0).decide(ep, (), PredictedState.unknown(ep.t_gps_s))
    with pytest.raises(FgoError, match="min_satellites"):
        make_gate("raim", min_satellites=3).decide(ep, (), PredictedState.unknown(ep.t_gps_s))


# --------------------------------------------------------------------------- oracle

def test_oracle_excludes_labelled_nlos_only():
    rng = np.random.default_rng(4)
    labels = np.array([0, 1, -1, 1, 0, 0], dtype=np.int8)
    ep = _epoch(6, rng, labels=labels)
    d = make_gate("oracle").decide(ep, (), PredictedState.unknown(ep.t_gps_s))
    np.testing.assert_array_equal(d.keep, labels != 1)
    np.testing.assert_array_equal(d.p_nlos, [0.0, 1.0, np.nan, 1.0, 0.0, 0.0])


def test_oracle_without_labels_is_an_error():
    rng = np.random.default_rng(4)
    ep = _epoch(6, rng)
    gate = make_gate("oracle")
    assert gate.needs_labels
    with pytest.raises(FgoError, match="labels"):
        gate.decide(ep, (), PredictedState.unknown(ep.t_gps_s))
