"""Vectorised ray casting against building walls, and specular facade reflections.

Rays go upwards (satellites are above the elevation mask), so a ray from a point outside
every building is blocked exactly when it crosses some wall segment, in the horizontal
plane, at a distance ``t`` where the ray's height ``z0 + t·tan(el)`` is still below the
wall top (see :mod:`gnss_io.sim.city`).

Broad phase: each ray is sampled every :data:`STEP_M` metres of horizontal distance and
looks up the walls of the grid cells it passes (:class:`~gnss_io.sim.city.WallGrid`, walls
registered with a margin of ``STEP_M / 2`` or more). Any wall the ray crosses has a sample
within ``STEP_M / 2`` of the crossing, and that sample's cell lists the wall, so the broad
phase never misses a wall. Narrow phase: exact 2D segment intersection plus the height test.
Distance bands (:data:`BANDS_M`) give an early exit: a ray blocked nearby is not marched
further, which is where most urban rays end.

Reflections (image method): a facade with outward normal ``n`` at distance ``D`` in front of
the antenna ``R`` mirrors it to ``R' = R − 2Dn``. The specular path satellite → ``Q`` →
``R`` has the length of the straight path satellite → ``R'``; ``Q`` is where that line meets
the facade plane. The path exists when ``Q`` lies on the wall (inside the segment, below the
roof) and neither leg (``R``–``Q`` and ``Q``–satellite) is blocked by another wall.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gnss_io.sim.city import City, WallGrid

__all__ = ["STEP_M", "BANDS_M", "rays_blocked", "Reflections", "find_reflections", "ray_wall_hits"]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Broad-phase sample spacing along a ray (horizontal metres); must be ≤ 2 × index margin.
STEP_M = 8.0
#: Horizontal distance bands of the early exit.
BANDS_M = (0.0, 40.0, 150.0, np.inf)
#: Pair budget per vectorised batch (memory: ~15 float64 temporaries per pair).
_MAX_PAIRS = 3_000_000
#: Crossings closer than this to the ray origin are ignored (a ray leaving a facade).
_T_EPS_M = 1e-6


def ray_wall_hits(city: City, o_xy: FloatArray, z0_m: FloatArray, u_xy: FloatArray, tan_el: FloatArray,
                  t_max_m: FloatArray, wall: IntArray) -> NDArray[np.bool_]:
    """Exact narrow phase for ray/wall pairs, all arrays ``(P,)``/``(P, 2)``.

    True where the ray ``o + t·u`` (horizontal unit ``u``, height ``z0 + t·tan_el``) crosses
    wall ``wall`` at ``_T_EPS_M < t ≤ t_max_m`` below the wall's top.
    """
    a = city.wall_a_xy_m[wall]
    e = city.wall_b_xy_m[wall] - a
    ao = a - o_xy
    den = u_xy[:, 0] * e[:, 1] - u_xy[:, 1] * e[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ao[:, 0] * e[:, 1] - ao[:, 1] * e[:, 0]) / den
        s = (ao[:, 0] * u_xy[:, 1] - ao[:, 1] * u_xy[:, 0]) / den
        return ((np.abs(den) > 1e-12) & (t > _T_EPS_M) & (t <= t_max_m) & (s >= 0.0) & (s <= 1.0)
                & (z0_m + t * tan_el < city.wall_height_m[wall]))


def _csr_expand(counts: IntArray) -> tuple[IntArray, IntArray]:
    """For counts ``(K,)``: owner index and rank within owner of every expanded element."""
    owner = np.repeat(np.arange(len(counts), dtype=np.int64), counts)
    rank = np.arange(int(counts.sum()), dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)
    return owner, rank


def _band_candidates(grid: WallGrid, o_xy, u_xy, t_lo, t_hi) -> tuple[IntArray, IntArray]:
    """Broad phase for rays ``(M,)`` over ``[t_lo, t_hi]``: (ray, wall) candidate pairs."""
    n = (np.ceil((t_hi - t_lo) / STEP_M).astype(np.int64) + 1)
    ray, k = _csr_expand(n)
    t = np.minimum(t_lo[ray] + k * STEP_M, t_hi[ray])
    cell = grid.cell_of(o_xy[ray] + t[:, None] * u_xy[ray])
    keep = cell >= 0
    # consecutive samples of one ray in one cell give the same walls
    keep[1:] &= ~((ray[1:] == ray[:-1]) & (cell[1:] == cell[:-1]))
    ray, cell = ray[keep], cell[keep]
    cnt = grid.start[cell + 1] - grid.start[cell]
    owner, rank = _csr_expand(cnt)
    return ray[owner], grid.walls[grid.start[cell[owner]] + rank]


def rays_blocked(city: City, o_enu_m: FloatArray, u_xy: FloatArray, tan_el: FloatArray, t_max_m: FloatArray,
                 exclude_wall: IntArray | None = None) -> NDArray[np.bool_]:
    """Whether each upward ray hits a building wall within horizontal distance ``t_max_m``.

    Parameters
    ----------
    o_enu_m : (M, 3) ray origins, ENU metres.
    u_xy : (M, 2) horizontal unit direction (east, north).
    tan_el : (M,) tangent of the ray's elevation (> 0).
    t_max_m : (M,) horizontal length of the ray; pass ``(H_max − z0)/tan_el`` for "to the sky".
    exclude_wall : (M,) a wall each ray ignores (the facade it starts or ends on), or -1.

    Returns
    -------
    (M,) bool
    """
    m = len(o_enu_m)
    blocked = np.zeros(m, dtype=bool)
    if m == 0 or city.n_walls == 0:
        return blocked
    o_xy = np.ascontiguousarray(o_enu_m[:, :2])
    z0 = o_enu_m[:, 2]
    excl = np.full(m, -1, np.int64) if exclude_wall is None else np.asarray(exclude_wall, np.int64)
    for b0, b1 in zip(BANDS_M[:-1], BANDS_M[1:]):
        todo = np.flatnonzero(~blocked & (t_max_m > b0))
        if len(todo) == 0:
            break
        t_lo = np.full(len(todo), b0)
        t_hi = np.minimum(t_max_m[todo], b1)
        # rays per batch so that ~_MAX_PAIRS candidates result (≈ 3 walls per sample)
        n_samp = np.ceil((t_hi - t_lo) / STEP_M) + 1
        cum = np.cumsum(n_samp * 3.0)
        batch_id = (cum // _MAX_PAIRS).astype(np.int64)
        for bid in np.unique(batch_id):
            sel = np.flatnonzero(batch_id == bid)
            idx = todo[sel]
            pr, pw = _band_candidates(city.ray_index, o_xy[idx], u_xy[idx], t_lo[sel], t_hi[sel])
            ok = pw != excl[idx][pr]
            pr, pw = pr[ok], pw[ok]
            gi = idx[pr]
            hit = ray_wall_hits(city, o_xy[gi], z0[gi], u_xy[gi], tan_el[gi], t_max_m[gi], pw)
            blocked[gi[hit]] = True
    return blocked


def sky_length_m(city: City, z0_m: FloatArray, tan_el: FloatArray) -> FloatArray:
    """Horizontal distance beyond which an upward ray clears the tallest building."""
    return np.maximum(city.max_height_m - z0_m, 0.0) / np.maximum(tan_el, 1e-9) + 1.0


@dataclass(frozen=True)
class Reflections:
    """One facade reflection per ray (or none), arrays ``(M,)``/``(M, 3)``.

    ``wall`` is -1 where no path exists; other fields are NaN there. ``q_enu_m`` is the point
    on the facade the signal comes from, ``specular`` tells a mirror reflection (``q`` is the
    specular point, ``image_enu_m`` the mirrored antenna) from facade scattering (``q`` is the
    point of the facade nearest to its specular point, off the wall: an edge or corner).
    ``extra_delay_m`` = ``|S − Q| + |Q − R| − |S − R|`` (> 0), ``loss_db`` the power lost
    against the direct signal in the reflection itself (material, plus scattering).
    """

    wall: IntArray
    q_enu_m: FloatArray
    image_enu_m: FloatArray
    extra_delay_m: FloatArray
    loss_db: FloatArray
    specular: NDArray[np.bool_]

    @staticmethod
    def none(m: int) -> "Reflections":
        return Reflections(np.full(m, -1, np.int64), np.full((m, 3), np.nan), np.full((m, 3), np.nan),
                           np.full(m, np.nan), np.full(m, np.nan), np.zeros(m, dtype=bool))


def _near_walls(city: City, rx_xy: FloatArray, d_max_m: FloatArray) -> tuple[IntArray, IntArray]:
    """(receiver, wall) pairs with the wall's grid cells within ``d_max_m`` of each receiver."""
    g = city.near_index
    ix0 = np.clip(np.floor((rx_xy[:, 0] - d_max_m - g.x0_m) / g.cell_m), 0, g.nx - 1).astype(np.int64)
    ix1 = np.clip(np.floor((rx_xy[:, 0] + d_max_m - g.x0_m) / g.cell_m), 0, g.nx - 1).astype(np.int64)
    iy0 = np.clip(np.floor((rx_xy[:, 1] - d_max_m - g.y0_m) / g.cell_m), 0, g.ny - 1).astype(np.int64)
    iy1 = np.clip(np.floor((rx_xy[:, 1] + d_max_m - g.y0_m) / g.cell_m), 0, g.ny - 1).astype(np.int64)
    wx, wy = ix1 - ix0 + 1, iy1 - iy0 + 1
    owner, k = _csr_expand(wx * wy)
    cell = (iy0[owner] + k // wx[owner]) * g.nx + ix0[owner] + k % wx[owner]
    cnt = g.start[cell + 1] - g.start[cell]
    o2, rank = _csr_expand(cnt)
    rx = owner[o2]
    wall = g.walls[g.start[cell[o2]] + rank]
    key = np.unique(rx * np.int64(city.n_walls) + wall)
    return key // city.n_walls, key % city.n_walls


def _path_excess_m(S: FloatArray, Q: FloatArray, R: FloatArray) -> FloatArray:
    """``|S − Q| + |Q − R| − |S − R|`` without cancelling two 2e7 m distances."""
    sq, sr = np.linalg.norm(S - Q, axis=1), np.linalg.norm(S - R, axis=1)
    diff = np.einsum("ij,ij->i", R - Q, 2.0 * S - Q - R) / (sq + sr)  # = |S−Q| − |S−R|
    return diff + np.linalg.norm(Q - R, axis=1)


def find_reflections(city: City, rx_enu_m: FloatArray, sat_enu_m: FloatArray, rx_group: IntArray,
                     d_max_m: FloatArray, *, scatter: NDArray[np.bool_] | None = None,
                     scatter_max_deg: float = 20.0, scatter_loss_db: float = 4.0,
                     scatter_loss_dbpdeg: float = 0.3, max_rounds: int = 4) -> Reflections:
    """Strongest single-bounce facade path for each (receiver, satellite) ray.

    Candidates are the facades within ``d_max_m`` whose front faces both the antenna and the
    satellite. A facade whose specular point lies on it gives a mirror reflection (loss: the
    facade's material loss). Where ``scatter`` is true for a ray, a facade whose specular point
    misses it — but by less than ``scatter_max_deg`` as seen from the antenna — scatters from
    its point nearest to the specular point (edge diffraction / diffuse scattering), with
    ``scatter_loss_db + scatter_loss_dbpdeg·offset°`` more loss. Candidates are tried in order
    of increasing loss (then delay); the first whose two legs are free wins.

    Parameters
    ----------
    rx_enu_m : (M, 3) antenna positions, ENU metres.
    sat_enu_m : (M, 3) satellite positions in the same ENU frame.
    rx_group : (M,) rays with the same group id share the antenna position (one epoch); the
        neighbourhood query runs once per group.
    d_max_m : (M,) largest antenna-to-facade distance considered.
    scatter : (M,) allow facade scattering for this ray (default: no ray).
    max_rounds : at most this many candidates per ray are checked for blocked legs.

    Returns
    -------
    Reflections
    """
    m = len(rx_enu_m)
    out = Reflections.none(m)
    if m == 0 or city.n_walls == 0:
        return out
    allow_scatter = np.zeros(m, dtype=bool) if scatter is None else np.asarray(scatter, dtype=bool)
    groups, first = np.unique(rx_group, return_index=True)
    g_of_ray = np.searchsorted(groups, rx_group)
    g_rx = rx_enu_m[first]
    g_dmax = np.zeros(len(groups))
    np.maximum.at(g_dmax, g_of_ray, d_max_m)
    gw_g, gw_w = _near_walls(city, g_rx[:, :2], g_dmax)
    # facades whose front side faces the antenna, within reach
    n = city.wall_normal_xy[gw_w]
    dist = np.einsum("ij,ij->i", n, g_rx[gw_g, :2] - city.wall_a_xy_m[gw_w])
    ok = (dist > 0.05) & (dist <= g_dmax[gw_g])
    gw_g, gw_w, dist = gw_g[ok], gw_w[ok], dist[ok]
    # walls of each group by increasing distance: a ray takes the prefix within its own reach
    o = np.lexsort((dist, gw_g))
    gw_g, gw_w, dist = gw_g[o], gw_w[o], dist[o]
    g_start = np.searchsorted(gw_g, np.arange(len(groups) + 1))
    key = gw_g * 1e6 + dist  # distances < 1e6 m keep groups apart in one sorted key
    cnt = np.searchsorted(key, g_of_ray * 1e6 + d_max_m, side="right") - g_start[g_of_ray]
    ray, rank = _csr_expand(cnt)
    j = g_start[g_of_ray[ray]] + rank
    wall, D = gw_w[j], dist[j]

    d_ray = sat_enu_m - rx_enu_m
    d_ray /= np.linalg.norm(d_ray, axis=1)[:, None]
    # the satellite must be in front of the facade; this cheap test removes half the pairs
    nw = city.wall_normal_xy[wall]
    cosf = nw[:, 0] * d_ray[ray, 0] + nw[:, 1] * d_ray[ray, 1]
    keep = cosf > 1e-6
    ray, wall, D, nw, cosf = ray[keep], wall[keep], D[keep], nw[keep], cosf[keep]
    R = rx_enu_m[ray]
    d = d_ray[ray]
    tq = D / cosf
    qx = R[:, 0] - 2.0 * D * nw[:, 0] + tq * d[:, 0]
    qy = R[:, 1] - 2.0 * D * nw[:, 1] + tq * d[:, 1]
    qz = R[:, 2] + tq * d[:, 2]
    a = city.wall_a_xy_m[wall]
    ex = city.wall_b_xy_m[wall, 0] - a[:, 0]
    ey = city.wall_b_xy_m[wall, 1] - a[:, 1]
    s = ((qx - a[:, 0]) * ex + (qy - a[:, 1]) * ey) / (ex * ex + ey * ey)
    h = city.wall_height_m[wall]
    on_wall = (s >= 0.0) & (s <= 1.0) & (qz < h) & (qz > 0.0)

    # -- mirror reflections: exact specular point on the line from the image R' to the satellite
    # (the plane-wave direction above is off by ~2D/|S| ≈ 1e-6 rad)
    i_sp = np.flatnonzero(on_wall)
    S = sat_enu_m[ray[i_sp]]
    img = R[i_sp].copy()
    img[:, :2] -= 2.0 * D[i_sp, None] * nw[i_sp]
    d_sp = S - img
    d_sp /= np.linalg.norm(d_sp, axis=1)[:, None]
    Q_sp = img + (D[i_sp] / np.einsum("ij,ij->i", nw[i_sp], d_sp[:, :2]))[:, None] * d_sp
    s_sp = np.einsum("ij,ij->i", Q_sp[:, :2] - a[i_sp], np.column_stack([ex[i_sp], ey[i_sp]])) / (
        ex[i_sp] ** 2 + ey[i_sp] ** 2)
    ok_sp = (s_sp >= 0.0) & (s_sp <= 1.0) & (Q_sp[:, 2] < h[i_sp]) & (Q_sp[:, 2] > 0.0)
    i_sp, Q_sp, img = i_sp[ok_sp], Q_sp[ok_sp], img[ok_sp]
    loss_sp = city.wall_loss_db[wall[i_sp]]

    # -- facade scattering: the point of the facade nearest to its specular point
    i_sc = np.flatnonzero(~on_wall & allow_scatter[ray] & (h > 1.0))
    sc_c = np.clip(s[i_sc], 0.0, 1.0)
    Q_sc = np.column_stack([a[i_sc, 0] + sc_c * ex[i_sc], a[i_sc, 1] + sc_c * ey[i_sc],
                            np.clip(qz[i_sc], 0.5, h[i_sc] - 0.5)])
    q_spec = np.column_stack([qx[i_sc], qy[i_sc], qz[i_sc]])
    u_p = Q_sc - R[i_sc]
    u_q = q_spec - R[i_sc]
    cosang = np.einsum("ij,ij->i", u_p, u_q) / (np.linalg.norm(u_p, axis=1) * np.linalg.norm(u_q, axis=1))
    off_deg = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    near = off_deg <= scatter_max_deg
    i_sc, Q_sc, off_deg = i_sc[near], Q_sc[near], off_deg[near]
    loss_sc = city.wall_loss_db[wall[i_sc]] + scatter_loss_db + scatter_loss_dbpdeg * off_deg

    idx = np.concatenate([i_sp, i_sc])
    if len(idx) == 0:
        return out
    ray, wall = ray[idx], wall[idx]
    R, d = R[idx], d[idx]
    Q = np.concatenate([Q_sp, Q_sc])
    img = np.concatenate([img, np.full((len(i_sc), 3), np.nan)])
    spec = np.concatenate([np.ones(len(i_sp), bool), np.zeros(len(i_sc), bool)])
    loss = np.concatenate([loss_sp, loss_sc])
    S = sat_enu_m[ray]
    delay = _path_excess_m(S, Q, R)
    order = np.lexsort((delay, loss, ray))
    ray, wall, R, Q, S, img, spec, delay, loss = (x[order] for x in (ray, wall, R, Q, S, img, spec, delay, loss))
    first_of_ray = np.concatenate([[True], ray[1:] != ray[:-1]])
    seg_start = np.maximum.accumulate(np.where(first_of_ray, np.arange(len(ray)), 0))
    cand_rank = np.arange(len(ray)) - seg_start

    found = np.zeros(m, dtype=bool)
    res_idx = np.full(m, -1, np.int64)
    for r in range(max_rounds):
        c = np.flatnonzero((cand_rank == r) & ~found[ray])
        if len(c) == 0:
            break
        # leg antenna -> Q and leg Q -> satellite, both ignoring the facade of Q itself
        hq = Q[c, :2] - R[c, :2]
        lq = np.linalg.norm(hq, axis=1)
        u1 = hq / lq[:, None]
        tan1 = (Q[c, 2] - R[c, 2]) / lq
        d2 = S[c] - Q[c]
        dh = np.linalg.norm(d2[:, :2], axis=1)
        u2 = d2[:, :2] / dh[:, None]
        tan2 = d2[:, 2] / dh
        blocked = rays_blocked(
            city, np.concatenate([R[c], Q[c]]), np.concatenate([u1, u2]), np.concatenate([tan1, tan2]),
            np.concatenate([lq - 1e-3, sky_length_m(city, Q[c, 2], tan2)]),
            exclude_wall=np.concatenate([wall[c], wall[c]]),
        )
        good = ~blocked[: len(c)] & ~blocked[len(c):]
        acc = c[good]
        found[ray[acc]] = True
        res_idx[ray[acc]] = acc
    hit = np.flatnonzero(found)
    k = res_idx[hit]
    w = out.wall.copy()
    q, im, dl, ls, sp = (out.q_enu_m.copy(), out.image_enu_m.copy(), out.extra_delay_m.copy(), out.loss_db.copy(),
                         out.specular.copy())
    w[hit], q[hit], im[hit], dl[hit], ls[hit], sp[hit] = wall[k], Q[k], img[k], delay[k], loss[k], spec[k]
    return Reflections(w, q, im, dl, ls, sp)
