"""3D city model of the simulator: buildings as vertical prisms, roads as a graph.

The world is flat: a local East-North-Up frame at the scenario origin (metres, ground at
``z = 0``), the same frame the IMU navigation equations use (see :mod:`gnss_io.sim.trajectory`).
A building is a prism over a simple polygon footprint with one roof height. The ray caster
(:mod:`gnss_io.sim.raycast`) only needs the building *walls*: a ray that leaves a point
outside every building upwards can enter a prism only through a wall, never through its
flat roof, so "blocked" means "crosses a wall below the wall's height".

Two sources of cities:

- :func:`procedural_city`: a street grid of rectangular blocks, each split into lots that are
  built with a given probability; building heights drawn from a log-normal distribution.
- :func:`load_geojson_city`: footprints (``Polygon``/``MultiPolygon`` features with a
  height property) and road centre lines (``LineString``/``MultiLineString`` features), in
  WGS84 longitude/latitude as RFC 7946 prescribes.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pymap3d
from numpy.typing import NDArray

from plumbing.errors import InputError

__all__ = [
    "RoadGraph",
    "WallGrid",
    "City",
    "CityParams",
    "procedural_city",
    "city_from_footprints",
    "load_geojson_city",
    "geojson_centroid_lla",
]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Storey height used when a GeoJSON feature gives only a number of levels.
STOREY_HEIGHT_M = 3.0


# --------------------------------------------------------------------------- road graph

@dataclass(frozen=True)
class RoadGraph:
    """Undirected road network: node positions ``(n, 2)`` ENU metres, edges ``(m, 2)`` node ids.

    Edges are straight; curved roads are chains of short edges.
    """

    nodes_enu_m: FloatArray
    edges: IntArray

    def neighbours(self) -> list[list[int]]:
        """Adjacency lists (built once per route, not per observation)."""
        adj: list[list[int]] = [[] for _ in range(len(self.nodes_enu_m))]
        for a, b in self.edges.tolist():
            adj[a].append(b)
            adj[b].append(a)
        return adj


# --------------------------------------------------------------------------- spatial index

@dataclass(frozen=True)
class WallGrid:
    """Uniform 2D grid over the walls: cell ``c`` holds ``walls[start[c]:start[c + 1]]``.

    Each wall is registered in every cell its bounding box, grown by ``margin_m``, touches.
    A query point within ``margin_m`` of a wall therefore finds that wall in its own cell —
    the property the ray sampler relies on to be exact (see :mod:`gnss_io.sim.raycast`).
    """

    x0_m: float
    y0_m: float
    cell_m: float
    nx: int
    ny: int
    margin_m: float
    start: IntArray
    walls: IntArray

    @staticmethod
    def build(a_xy_m: FloatArray, b_xy_m: FloatArray, *, cell_m: float, margin_m: float) -> "WallGrid":
        if len(a_xy_m) == 0:
            return WallGrid(0.0, 0.0, cell_m, 1, 1, margin_m, np.zeros(2, np.int64), np.zeros(0, np.int64))
        lo = np.minimum(a_xy_m, b_xy_m) - margin_m
        hi = np.maximum(a_xy_m, b_xy_m) + margin_m
        x0, y0 = lo.min(axis=0) - cell_m
        nx = int(math.ceil((hi[:, 0].max() - x0) / cell_m)) + 2
        ny = int(math.ceil((hi[:, 1].max() - y0) / cell_m)) + 2
        ix0 = np.floor((lo[:, 0] - x0) / cell_m).astype(np.int64)
        ix1 = np.floor((hi[:, 0] - x0) / cell_m).astype(np.int64)
        iy0 = np.floor((lo[:, 1] - y0) / cell_m).astype(np.int64)
        iy1 = np.floor((hi[:, 1] - y0) / cell_m).astype(np.int64)
        wx, wy = ix1 - ix0 + 1, iy1 - iy0 + 1
        n_cells = wx * wy
        wall = np.repeat(np.arange(len(a_xy_m), dtype=np.int64), n_cells)
        k = np.arange(n_cells.sum()) - np.repeat(np.cumsum(n_cells) - n_cells, n_cells)
        cx = ix0[wall] + k % wx[wall]
        cy = iy0[wall] + k // wx[wall]
        cell = cy * nx + cx
        order = np.argsort(cell, kind="stable")
        counts = np.bincount(cell, minlength=nx * ny)
        start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        return WallGrid(float(x0), float(y0), float(cell_m), nx, ny, float(margin_m), start, wall[order])

    def cell_of(self, xy_m: FloatArray) -> IntArray:
        """Cell id of each point ``(N, 2)``; ``-1`` outside the grid."""
        ix = np.floor((xy_m[..., 0] - self.x0_m) / self.cell_m).astype(np.int64)
        iy = np.floor((xy_m[..., 1] - self.y0_m) / self.cell_m).astype(np.int64)
        inside = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        return np.where(inside, iy * self.nx + ix, -1)


# --------------------------------------------------------------------------- city

@dataclass(frozen=True)
class City:
    """Walls of all buildings, a road graph and two wall indexes.

    Attributes
    ----------
    wall_a_xy_m, wall_b_xy_m : (W, 2) wall end points, ENU metres; the footprint polygon runs
        counter-clockwise, so the outward normal is the right-hand normal of ``b − a``.
    wall_normal_xy : (W, 2) outward unit normal (horizontal).
    wall_height_m : (W,) height of the wall (the building's roof), metres above ground.
    wall_building : (W,) building number.
    wall_loss_db : (W,) power lost in one specular reflection off this facade (material).
    footprints_enu_m : one ``(k, 2)`` counter-clockwise polygon per building.
    building_height_m : (B,) roof heights.
    roads : the road graph the vehicle drives on.
    drive_bounds_m : ``(xmin, ymin, xmax, ymax)`` the route stays inside.
    """

    wall_a_xy_m: FloatArray
    wall_b_xy_m: FloatArray
    wall_normal_xy: FloatArray
    wall_height_m: FloatArray
    wall_building: IntArray
    wall_loss_db: FloatArray
    footprints_enu_m: tuple[FloatArray, ...]
    building_height_m: FloatArray
    roads: RoadGraph
    drive_bounds_m: tuple[float, float, float, float]
    #: fine index for ray marching (cell 16 m) and coarse index for neighbourhood queries.
    ray_index: WallGrid = field(repr=False, default=None)  # type: ignore[assignment]
    near_index: WallGrid = field(repr=False, default=None)  # type: ignore[assignment]

    @property
    def n_walls(self) -> int:
        return int(self.wall_a_xy_m.shape[0])

    @property
    def max_height_m(self) -> float:
        return float(self.wall_height_m.max()) if self.n_walls else 0.0


def _polygon_area_m2(poly: FloatArray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def city_from_footprints(
    footprints: list[FloatArray],
    heights_m: FloatArray,
    roads: RoadGraph,
    *,
    wall_loss_db: FloatArray | None = None,
    drive_bounds_m: tuple[float, float, float, float] | None = None,
    rng: np.random.Generator | None = None,
    loss_range_db: tuple[float, float] = (3.0, 9.0),
) -> City:
    """Build a :class:`City` from building footprints ``(k, 2)`` and roof heights ``(B,)``.

    Footprints may be given in either orientation and with or without a repeated closing
    vertex; they are made counter-clockwise here. Per-building reflection loss is drawn
    uniformly from ``loss_range_db`` with ``rng`` unless ``wall_loss_db`` ``(B,)`` is given.
    """
    polys: list[FloatArray] = []
    for poly in footprints:
        p = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
        if len(p) > 1 and np.allclose(p[0], p[-1]):
            p = p[:-1]
        keep = np.concatenate([[True], np.any(np.abs(np.diff(p, axis=0)) > 1e-9, axis=1)])
        p = p[keep]
        if len(p) < 3:
            raise InputError("building footprint with fewer than 3 distinct vertices")
        if _polygon_area_m2(p) < 0:
            p = p[::-1].copy()
        polys.append(p)
    heights = np.asarray(heights_m, dtype=np.float64)
    if heights.shape != (len(polys),):
        raise ValueError("one height per footprint")
    if wall_loss_db is None:
        rng = rng if rng is not None else np.random.default_rng(0)
        wall_loss_db = rng.uniform(*loss_range_db, size=len(polys))
    nverts = np.array([len(p) for p in polys], dtype=np.int64)
    if polys:
        a = np.concatenate(polys)
        b = np.concatenate([np.roll(p, -1, axis=0) for p in polys])
    else:
        a = b = np.zeros((0, 2))
    bid = np.repeat(np.arange(len(polys), dtype=np.int64), nverts)
    e = b - a
    length = np.hypot(e[:, 0], e[:, 1])
    ok = length > 1e-6
    a, b, e, length, bid = a[ok], b[ok], e[ok], length[ok], bid[ok]
    normal = np.column_stack([e[:, 1], -e[:, 0]]) / length[:, None] if len(a) else np.zeros((0, 2))
    if drive_bounds_m is None:
        n = roads.nodes_enu_m
        drive_bounds_m = (float(n[:, 0].min()), float(n[:, 1].min()), float(n[:, 0].max()), float(n[:, 1].max()))
    return City(
        wall_a_xy_m=a, wall_b_xy_m=b, wall_normal_xy=normal,
        wall_height_m=heights[bid], wall_building=bid, wall_loss_db=np.asarray(wall_loss_db, np.float64)[bid],
        footprints_enu_m=tuple(polys), building_height_m=heights, roads=roads, drive_bounds_m=drive_bounds_m,
        ray_index=WallGrid.build(a, b, cell_m=16.0, margin_m=4.5),
        near_index=WallGrid.build(a, b, cell_m=50.0, margin_m=0.0),
    )


# --------------------------------------------------------------------------- procedural

@dataclass(frozen=True)
class CityParams:
    """Procedural street grid.

    The city is a square of side ``extent_m`` centred on the origin; the vehicle drives the
    inner square of side ``drive_extent_m`` so that low satellites still see a built-up
    horizon. Blocks between streets are ``block_m`` long (uniform range); each street has a
    width drawn from ``street_width_m``. A block is cut into lots of ``lot_m`` frontage, two
    rows deep; each lot is built with probability ``density``, set back from the street by
    ``setback_m``, with a height drawn log-normally (median ``height_median_m``, log-σ
    ``height_log_sigma``) clipped to ``height_range_m``.
    """

    extent_m: float = 1600.0
    drive_extent_m: float = 900.0
    block_m: tuple[float, float] = (70.0, 110.0)
    street_width_m: tuple[float, float] = (16.0, 24.0)
    lot_m: tuple[float, float] = (15.0, 35.0)
    density: float = 0.9
    setback_m: tuple[float, float] = (0.0, 1.5)
    gap_m: tuple[float, float] = (0.0, 1.0)
    height_median_m: float = 18.0
    height_log_sigma: float = 0.35
    height_range_m: tuple[float, float] = (4.0, 80.0)
    reflection_loss_db: tuple[float, float] = (3.0, 9.0)
    rotation_deg: float | None = None
    buildings: bool = True


def _street_layout(rng: np.random.Generator, p: CityParams) -> tuple[FloatArray, FloatArray]:
    """Street centre coordinates and widths along one axis, covering ``±extent/2``."""
    half = p.extent_m / 2
    centres = [-half]
    while centres[-1] < half:
        centres.append(centres[-1] + rng.uniform(*p.block_m))
    c = np.array(centres)
    c -= c[np.argmin(np.abs(c))]  # a street through the origin: the drive starts near it
    widths = rng.uniform(*p.street_width_m, size=len(c))
    return c, widths


def procedural_city(p: CityParams, rng: np.random.Generator) -> City:
    """A rectangular street grid with buildings on every block (see :class:`CityParams`)."""
    xs, wx = _street_layout(rng, p)
    ys, wy = _street_layout(rng, p)
    footprints: list[FloatArray] = []
    heights: list[float] = []
    if p.buildings:
        for i in range(len(xs) - 1):
            for j in range(len(ys) - 1):
                bx0, bx1 = xs[i] + wx[i] / 2, xs[i + 1] - wx[i + 1] / 2
                by0, by1 = ys[j] + wy[j] / 2, ys[j + 1] - wy[j + 1] / 2
                _fill_block(rng, p, bx0, bx1, by0, by1, footprints, heights)
    # Road graph: every street crossing is a node, neighbours along a street are edges.
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    nodes = np.column_stack([gx.ravel(), gy.ravel()])
    nid = np.arange(len(nodes)).reshape(len(xs), len(ys))
    edges = np.concatenate([
        np.column_stack([nid[:-1, :].ravel(), nid[1:, :].ravel()]),
        np.column_stack([nid[:, :-1].ravel(), nid[:, 1:].ravel()]),
    ])
    half = p.drive_extent_m / 2
    inside = (np.abs(nodes[:, 0]) <= half) & (np.abs(nodes[:, 1]) <= half)
    edges = edges[inside[edges[:, 0]] & inside[edges[:, 1]]]
    theta = math.radians(p.rotation_deg if p.rotation_deg is not None else float(rng.uniform(0.0, 90.0)))
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    footprints = [f @ rot.T for f in footprints]
    nodes = nodes @ rot.T
    used = np.unique(edges)
    remap = -np.ones(len(nodes), np.int64)
    remap[used] = np.arange(len(used))
    roads = RoadGraph(nodes[used], remap[edges])
    bounds = (-half * 1.5, -half * 1.5, half * 1.5, half * 1.5)  # rotated inner square fits inside
    return city_from_footprints(footprints, np.array(heights), roads, rng=rng,
                                loss_range_db=p.reflection_loss_db, drive_bounds_m=bounds)


def _split(rng: np.random.Generator, length: float, lot: tuple[float, float]) -> FloatArray:
    """Cut ``[0, length]`` into lots of random frontage; returns the cut positions."""
    cuts = [0.0]
    while length - cuts[-1] > lot[1]:
        cuts.append(cuts[-1] + rng.uniform(*lot))
    cuts.append(length)
    return np.array(cuts)


def _fill_block(rng, p: CityParams, x0, x1, y0, y1, footprints, heights) -> None:
    """Two rows of lots per block (a perimeter block), split along the longer side."""
    if x1 - x0 < 4 or y1 - y0 < 4:
        return
    along_x = (x1 - x0) >= (y1 - y0)
    length, depth = (x1 - x0, y1 - y0) if along_x else (y1 - y0, x1 - x0)
    rows = [(0.0, depth / 2), (depth / 2, depth)] if depth > 24 else [(0.0, depth)]
    for r0, r1 in rows:
        cuts = _split(rng, length, p.lot_m)
        for c0, c1 in zip(cuts[:-1], cuts[1:]):
            if rng.random() > p.density:
                continue
            gap = rng.uniform(*p.gap_m) / 2
            sb = rng.uniform(*p.setback_m)
            u0, u1 = c0 + gap + (sb if c0 == 0.0 else 0.0), c1 - gap - (sb if c1 == length else 0.0)
            v0 = r0 + (sb if r0 == 0.0 else gap)
            v1 = r1 - (sb if r1 == depth else gap)
            if u1 - u0 < 3 or v1 - v0 < 3:
                continue
            if along_x:
                poly = np.array([[x0 + u0, y0 + v0], [x0 + u1, y0 + v0], [x0 + u1, y0 + v1], [x0 + u0, y0 + v1]])
            else:
                poly = np.array([[x0 + v0, y0 + u0], [x0 + v1, y0 + u0], [x0 + v1, y0 + u1], [x0 + v0, y0 + u1]])
            h = math.exp(math.log(p.height_median_m) + p.height_log_sigma * rng.standard_normal())
            footprints.append(poly)
            heights.append(float(np.clip(h, *p.height_range_m)))


# --------------------------------------------------------------------------- GeoJSON

_HEIGHT_KEYS = ("height_m", "height", "building:height")
_LEVEL_KEYS = ("levels", "building:levels")


def _feature_height_m(props: dict, path: Path, k: int) -> float:
    for key in _HEIGHT_KEYS:
        if key in props and props[key] is not None:
            raw = props[key]
            try:
                return float(str(raw).replace("m", "").strip())
            except ValueError:
                raise InputError(f"{path}: feature {k}: height {raw!r} is not a number") from None
    for key in _LEVEL_KEYS:
        if key in props and props[key] is not None:
            try:
                return STOREY_HEIGHT_M * float(props[key])
            except (TypeError, ValueError):
                raise InputError(f"{path}: feature {k}: {key} {props[key]!r} is not a number") from None
    raise InputError(f"{path}: feature {k}: polygon without a height "
                     f"(give one of {', '.join(_HEIGHT_KEYS + _LEVEL_KEYS)})")


def _read_feature_collection(path: Path) -> dict:
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(f"{path}: not a readable GeoJSON file ({err})") from None
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise InputError(f"{path}: expected a GeoJSON FeatureCollection")
    return doc


def geojson_centroid_lla(path: Path) -> tuple[float, float, float]:
    """Mean longitude/latitude of all polygon vertices of a GeoJSON file, height 0 m."""
    doc = _read_feature_collection(path)
    pts: list[list[float]] = []
    for feat in doc.get("features") or []:
        geom = (feat or {}).get("geometry") or {}
        coords = geom.get("coordinates")
        if geom.get("type") == "Polygon" and coords:
            pts += [c[:2] for c in coords[0]]
        elif geom.get("type") == "MultiPolygon" and coords:
            pts += [c[:2] for poly in coords if poly for c in poly[0]]
    if not pts:
        raise InputError(f"{path}: no building polygons to place the origin at (give --origin)")
    try:
        arr = np.asarray(pts, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{path}: malformed polygon coordinates") from None
    return float(arr[:, 1].mean()), float(arr[:, 0].mean()), 0.0


def load_geojson_city(path: Path, origin_lla: tuple[float, float, float], *,
                      rng: np.random.Generator, reflection_loss_db: tuple[float, float] = (3.0, 9.0)) -> City:
    """Buildings and roads from a GeoJSON ``FeatureCollection`` (WGS84 lon/lat, RFC 7946).

    ``Polygon``/``MultiPolygon`` features are buildings and need a height property (metres:
    ``height_m``, ``height``, ``building:height``; or storeys: ``levels``,
    ``building:levels`` × 3 m). Holes are ignored (courtyards are not streets the car uses).
    ``LineString``/``MultiLineString`` features are road centre lines; vertices shared by
    several lines (to 0.5 m) become junctions.
    """
    path = Path(path)
    doc = _read_feature_collection(path)
    lat0, lon0, h0 = origin_lla
    footprints: list[FloatArray] = []
    heights: list[float] = []
    lines: list[FloatArray] = []

    def to_enu(coords, k: int) -> FloatArray:
        try:
            c = np.asarray(coords, dtype=np.float64)[:, :2]
        except (ValueError, IndexError, TypeError):
            raise InputError(f"{path}: feature {k}: malformed coordinates") from None
        e, n, _u = pymap3d.geodetic2enu(c[:, 1], c[:, 0], h0, lat0, lon0, h0)
        return np.column_stack([e, n])

    for k, feat in enumerate(doc.get("features") or []):
        geom = (feat or {}).get("geometry") or {}
        gtype, coords = geom.get("type"), geom.get("coordinates")
        props = (feat or {}).get("properties") or {}
        if gtype in ("Polygon", "MultiPolygon"):
            h = _feature_height_m(props, path, k)
            polys = [coords] if gtype == "Polygon" else coords
            for poly in polys:
                if poly:
                    footprints.append(to_enu(poly[0], k))
                    heights.append(h)
        elif gtype in ("LineString", "MultiLineString"):
            for line in ([coords] if gtype == "LineString" else coords):
                if line and len(line) >= 2:
                    lines.append(to_enu(line, k))
    if not lines:
        raise InputError(f"{path}: no LineString road centre lines: the vehicle needs roads to drive on")
    if not footprints:
        logger.warning("%s: no building polygons: open-sky scene", path)
    verts = np.concatenate(lines)
    key = np.round(verts / 0.5).astype(np.int64)
    _, node_of_vert = np.unique(key, axis=0, return_inverse=True)
    node_of_vert = node_of_vert.ravel()
    n_nodes = int(node_of_vert.max()) + 1
    nodes = np.zeros((n_nodes, 2))
    np.add.at(nodes, node_of_vert, verts)
    nodes /= np.bincount(node_of_vert, minlength=n_nodes)[:, None]
    lens = np.array([len(l) for l in lines])
    starts = np.concatenate([[0], np.cumsum(lens)])
    edge_list = [np.column_stack([node_of_vert[s:e - 1], node_of_vert[s + 1:e]]) for s, e in zip(starts[:-1], starts[1:])]
    edges = np.concatenate(edge_list)
    edges = edges[edges[:, 0] != edges[:, 1]]
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    if len(edges) == 0:
        raise InputError(f"{path}: road lines are shorter than 0.5 m")
    roads = RoadGraph(nodes, edges)
    return city_from_footprints(footprints, np.array(heights), roads, rng=rng, loss_range_db=reflection_loss_db)
