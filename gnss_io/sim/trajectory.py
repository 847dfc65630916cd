"""Vehicle motion on the road graph and the exact inertial inputs that produce it.

Navigation frame: flat-earth East-North-Up at the scenario origin, gravity
``g_nav = [0, 0, −9.81] m/s²``, no Earth rotation — what GTSAM's
``PreintegrationCombinedParams.MakeSharedU(9.81)`` assumes. Body frame FLU (x forward,
y left, z up); the body origin is the IMU. The car moves on flat ground (roll = pitch = 0).

Construction:

1. A random walk on the road graph (straight on / left / right at junctions, U-turns only at
   dead ends) gives a centre-line polyline; the car keeps to the right lane (``lane_offset_m``),
   so left turns are wider and right turns tighter; corners are filleted with circular arcs
   and the curvature is smoothed over ``transition_m`` (a clothoid-like steering ramp).
2. A speed profile along the path: a cruise speed per street, the lateral-acceleration limit
   in curves, stops at some junctions ("traffic lights") and at the start, and accelerate /
   brake limits (forward-backward pass).
3. Sampled at the IMU rate: yaw ``ψ_k`` and speed ``v_k``. The IMU inputs over
   ``[t_k, t_{k+1})`` are *defined* as constant: ``ω_k = (ψ_{k+1} − ψ_k)/Δt`` about body z and
   ``f_k = R_kᵀ((v_{k+1} − v_k)/Δt − g)``; the truth is their exact integral
   (``p_{k+1} = p_k + v_kΔt + ½ R_k(f_k)Δt² + ½gΔt²``). That is the discretisation of GTSAM's
   preintegration, so a noise-free IMU reproduces the truth to rounding error.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from plumbing.errors import InputError
from gnss_io.sim.city import RoadGraph

__all__ = ["G_NAV_MPS2", "DriveParams", "Trajectory", "plan_route", "drive"]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Gravity in the navigation frame (ENU), m/s².
G_NAV_MPS2 = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True)
class DriveParams:
    """How the car drives (speeds m/s, accelerations m/s², lengths m, times s)."""

    cruise_mps: tuple[float, float] = (7.0, 13.0)
    accel_mps2: float = 1.5
    brake_mps2: float = 2.5
    lateral_mps2: float = 2.0
    stop_probability: float = 0.3
    stop_s: tuple[float, float] = (4.0, 20.0)
    start_still_s: float = 5.0
    lane_offset_m: float = 2.5
    turn_radius_m: float = 7.0
    transition_m: float = 5.0
    p_straight: float = 0.5
    body_height_m: float = 0.8


@dataclass(frozen=True)
class Trajectory:
    """Ground truth sampled at the IMU rate, ``(K,)``/``(K, 3)``/``(K, 4)``.

    ``f_body_mps2`` and ``w_body_radps`` are the noise-free IMU samples; sample ``k`` holds over
    ``[t_k, t_{k+1})``. ``p_nav_m``, ``v_nav_mps`` are the body origin in the ENU navigation frame,
    ``q_nav_body_wxyz`` the attitude (body → nav).
    """

    t_gps_s: FloatArray
    p_nav_m: FloatArray
    v_nav_mps: FloatArray
    yaw_rad: FloatArray
    q_nav_body_wxyz: FloatArray
    f_body_mps2: FloatArray
    w_body_radps: FloatArray

    def __len__(self) -> int:
        return int(self.t_gps_s.shape[0])

    def R_nav_body(self, idx: NDArray[np.int64] | slice = slice(None)) -> FloatArray:
        """(K, 3, 3) rotation matrices body → nav."""
        psi = self.yaw_rad[idx]
        c, s = np.cos(psi), np.sin(psi)
        R = np.zeros((len(psi), 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
        return R


# --------------------------------------------------------------------------- route

def _heading(v: FloatArray) -> float:
    return math.atan2(float(v[1]), float(v[0]))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def plan_route(roads: RoadGraph, rng: np.random.Generator, length_m: float, *,
               p_straight: float = 0.5, start_near: tuple[float, float] = (0.0, 0.0)) -> list[int]:
    """Random walk on the road graph of at least ``length_m`` metres: a list of node ids.

    Starts at a junction near ``start_near``. At each node: straight on (|turn| < 35°) with
    probability ``p_straight`` where possible, else left or right uniformly; a U-turn only
    where the road ends.
    """
    nodes = roads.nodes_enu_m
    adj = roads.neighbours()
    deg = np.array([len(a) for a in adj])
    if len(roads.edges) == 0 or deg.max() == 0:
        raise InputError("road graph has no edges")
    dist = np.hypot(nodes[:, 0] - start_near[0], nodes[:, 1] - start_near[1])
    cand = np.flatnonzero(deg >= min(3, deg.max()))
    cand = cand[np.argsort(dist[cand])][: max(1, min(5, len(cand)))]
    cur = int(rng.choice(cand))
    route = [cur]
    prev = -1
    total = 0.0
    guard = 0
    while total < length_m:
        guard += 1
        if guard > 1_000_000:
            raise InputError("road graph too small for the requested drive")
        options = [n for n in adj[cur] if n != prev] or [prev]
        if prev >= 0 and len(options) > 1:
            h_in = _heading(nodes[cur] - nodes[prev])
            turns = np.array([_wrap(_heading(nodes[n] - nodes[cur]) - h_in) for n in options])
            straight = np.abs(turns) < math.radians(35)
            if straight.any() and rng.random() < p_straight:
                pool = [options[i] for i in np.flatnonzero(straight)]
            else:
                pool = [options[i] for i in np.flatnonzero(~straight)] or options
            nxt = int(pool[int(rng.integers(len(pool)))])
        else:
            nxt = int(options[int(rng.integers(len(options)))])
        total += float(np.hypot(*(nodes[nxt] - nodes[cur])))
        route.append(nxt)
        prev, cur = cur, nxt
    return route


# --------------------------------------------------------------------------- path

@dataclass(frozen=True)
class _Path:
    s_m: FloatArray          # (S,) arc length grid
    kappa_radpm: FloatArray  # (S,) smoothed curvature
    psi_rad: FloatArray      # (S,) heading, math angle from east
    xy_m: FloatArray         # (S, 2)
    leg_speed_mps: FloatArray  # (S,) cruise speed of the street at s
    stop_s_m: FloatArray     # (n_stops,) positions of stops
    vertex_s_m: FloatArray   # (V,) arc length at each route vertex (mid-turn)


_DS_M = 0.25


def _build_path(nodes: FloatArray, route: list[int], deg: NDArray, p: DriveParams,
                rng: np.random.Generator) -> _Path:
    pts = nodes[route]
    seg = np.diff(pts, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    keep = seg_len > 1e-6
    pts = np.vstack([pts[:1], pts[1:][keep]])
    ids = [route[0]] + [r for r, k in zip(route[1:], keep) if k]
    seg = np.diff(pts, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    head = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.array([_wrap(float(x)) for x in np.diff(head)])  # at interior vertices
    o = p.lane_offset_m
    uturn = np.abs(turn) > math.radians(170)
    turn = np.where(uturn, math.pi, turn)
    # right-lane path: legs grow by o·tan(θ/2) at left turns, shrink at right turns
    ext = np.where(uturn, 0.0, o * np.tan(turn / 2))
    leg = seg_len.copy()
    leg[:-1] += ext
    leg[1:] += ext
    radius = np.where(np.abs(turn) < math.radians(30), 6 * p.turn_radius_m,
                      np.where(turn > 0, p.turn_radius_m + o, max(p.turn_radius_m - o, 3.0)))
    radius = np.where(uturn, max(o, 2.5), radius)
    tangent = np.where(uturn, 0.0, radius * np.tan(np.abs(turn) / 2))
    # fillets must fit: each takes at most 45 % of the adjacent legs
    room = 0.45 * np.minimum(leg[:-1], leg[1:])
    scale = np.minimum(1.0, room / np.maximum(tangent, 1e-9))
    radius, tangent = radius * scale, tangent * scale
    # piecewise curvature: straight, arc, straight, arc, ...
    lines = leg.copy()
    lines[:-1] -= tangent
    lines[1:] -= tangent
    arc_len = radius * np.abs(turn)
    kinds_len = np.empty(2 * len(lines) - 1)
    kinds_len[0::2] = lines
    kinds_len[1::2] = arc_len
    kinds_k = np.zeros_like(kinds_len)
    kinds_k[1::2] = np.sign(turn) / radius
    piece_end = np.cumsum(kinds_len)
    total = float(piece_end[-1])
    s = np.arange(0.0, total, _DS_M)
    piece = np.minimum(np.searchsorted(piece_end, s, side="right"), len(kinds_len) - 1)
    # exact heading along the piecewise path (per-sample curvature sums would drift by up to
    # ds·κ per turn), then a moving average over transition_m: a steering ramp that keeps
    # every turn's total heading change exactly
    piece_start = piece_end - kinds_len
    psi_start = head[0] + np.concatenate([[0.0], np.cumsum(kinds_k * kinds_len)[:-1]])
    psi = psi_start[piece] + kinds_k[piece] * (s - piece_start[piece])
    w = max(1, int(round(p.transition_m / _DS_M)))
    if w > 1:
        padded = np.concatenate([np.full(w, psi[0]), psi, np.full(w, psi[-1])])
        psi = np.convolve(padded, np.ones(w) / w, mode="same")[w:-w]
    kappa = np.gradient(psi, _DS_M)
    xy = np.empty((len(s), 2))
    start = pts[0] + o * np.array([math.sin(head[0]), -math.cos(head[0])])
    xy[0] = start
    heading_xy = np.column_stack([np.cos(psi), np.sin(psi)])
    step = 0.5 * (heading_xy[1:] + heading_xy[:-1]) * _DS_M
    xy[1:] = start + np.cumsum(step, axis=0)
    # street cruise speed per leg
    v_leg = rng.uniform(*p.cruise_mps, size=len(lines))
    piece_leg = piece // 2 + (piece % 2)  # an arc belongs to the following street
    leg_speed = v_leg[np.minimum(piece_leg, len(v_leg) - 1)]
    vertex_s = piece_end[0::2][:-1] + arc_len / 2  # middle of each turn
    junction = np.array([deg[i] >= 3 for i in ids[1:-1]], dtype=bool)
    stop_here = junction & (rng.random(len(junction)) < p.stop_probability)
    stop_s = np.maximum(vertex_s[stop_here] - (tangent[stop_here] + 8.0), 1.0)
    return _Path(s, kappa, psi, xy, leg_speed, stop_s, vertex_s)


def _speed_profile(path: _Path, p: DriveParams) -> FloatArray:
    """Forward-backward pass: speed at every path sample, honouring all limits."""
    with np.errstate(divide="ignore"):
        v_curve = np.sqrt(p.lateral_mps2 / np.abs(path.kappa_radpm))
    vmax = np.minimum(path.leg_speed_mps, v_curve)
    stop_idx = np.clip(np.round(path.stop_s_m / _DS_M).astype(np.int64), 0, len(vmax) - 1)
    vmax[stop_idx] = 0.0
    vmax[0] = 0.0
    vm = vmax.tolist()
    acc2, brk2 = 2 * p.accel_mps2 * _DS_M, 2 * p.brake_mps2 * _DS_M
    v = [0.0] * len(vm)
    for i in range(1, len(vm)):  # per path sample (0.25 m), once per scenario
        v[i] = min(vm[i], math.sqrt(v[i - 1] * v[i - 1] + acc2))
    for i in range(len(vm) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] * v[i + 1] + brk2))
    return np.array(v)


def drive(roads: RoadGraph, p: DriveParams, rng: np.random.Generator, *, t0_gps_s: float, duration_s: float,
          imu_rate_hz: float) -> Trajectory:
    """Drive ``duration_s`` seconds on ``roads``: ground truth and exact IMU inputs at ``imu_rate_hz``.

    The car stands still for ``p.start_still_s`` (the stop at the path start), then follows a
    random route (see module docstring).
    """
    dt = 1.0 / imu_rate_hz
    n = int(round(duration_s * imu_rate_hz)) + 1
    deg = np.array([len(a) for a in roads.neighbours()])
    length = p.cruise_mps[1] * duration_s + 200.0
    route = plan_route(roads, rng, length, p_straight=p.p_straight)
    path = _build_path(roads.nodes_enu_m, route, deg, p, rng)
    v_s = _speed_profile(path, p)
    vm = 0.5 * (v_s[1:] + v_s[:-1])
    t_s = np.concatenate([[0.0], np.cumsum(_DS_M / np.maximum(vm, 1e-9))])
    # dwell at the start and at each stop: duplicate the zero-speed sample later in time
    stops = np.unique(np.clip(np.round(path.stop_s_m / _DS_M).astype(np.int64), 1, len(v_s) - 1))
    dwell = rng.uniform(*p.stop_s, size=len(stops))
    idx = np.concatenate([[0], stops])
    dw = np.concatenate([[p.start_still_s], dwell])
    order = np.argsort(idx, kind="stable")
    idx, dw = idx[order], dw[order]
    shift = np.zeros(len(t_s))
    np.add.at(shift, idx, dw)
    t_after = t_s + np.cumsum(shift)
    t_tab = np.insert(t_after, idx, t_after[idx] - dw)
    s_tab = np.insert(path.s_m, idx, path.s_m[idx])
    v_tab = np.insert(v_s, idx, 0.0)
    if t_tab[-1] < duration_s:
        raise InputError("route too short for the requested duration (road graph too small?)")
    tk = np.arange(n) * dt
    s_k = np.interp(tk, t_tab, s_tab)
    speed_k = np.interp(tk, t_tab, v_tab)
    psi_k = np.interp(s_k, path.s_m, path.psi_rad)
    v = np.column_stack([speed_k * np.cos(psi_k), speed_k * np.sin(psi_k), np.zeros(n)])
    a_nav = np.zeros((n, 3))
    a_nav[:-1] = np.diff(v, axis=0) / dt
    w_z = np.zeros(n)
    w_z[:-1] = np.diff(psi_k) / dt
    pos = np.empty((n, 3))
    pos[0, :2] = np.interp(s_k[0], path.s_m, path.xy_m[:, 0]), np.interp(s_k[0], path.s_m, path.xy_m[:, 1])
    pos[0, 2] = p.body_height_m
    pos[1:] = pos[0] + np.cumsum(0.5 * (v[1:] + v[:-1]) * dt, axis=0)
    c, s = np.cos(psi_k), np.sin(psi_k)
    f_nav = a_nav - G_NAV_MPS2
    f_body = np.column_stack([c * f_nav[:, 0] + s * f_nav[:, 1], -s * f_nav[:, 0] + c * f_nav[:, 1], f_nav[:, 2]])
    w_body = np.column_stack([np.zeros(n), np.zeros(n), w_z])
    q = np.column_stack([np.cos(psi_k / 2), np.zeros(n), np.zeros(n), np.sin(psi_k / 2)])
    return Trajectory(t0_gps_s + tk, pos, v, psi_k, q, f_body, w_body)
