"""The local navigation frame: East-North-Up axes at an origin on the WGS-84 ellipsoid.

One class for the smoother's navigation frame (origin: the first single-point fix, given in
ECEF) and the simulator's (origin: a geodetic point, the city's ground level):
``p_ecef = origin_ecef_m + R_ecef_nav @ p_nav``. The frame is a rigid transform (no flat-earth
approximation): the columns of ``R_ecef_nav`` are the east, north and up unit vectors at the
origin, in ECEF.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

__all__ = ["EnuFrame", "r_ecef_enu"]


def r_ecef_enu(sin_lat: ArrayLike, cos_lat: ArrayLike, sin_lon: ArrayLike, cos_lon: ArrayLike) -> NDArray[np.float64]:
    """Rotation ENU -> ECEF at a geodetic latitude/longitude given by their sines and cosines:
    columns east, north, up. Scalars give (3, 3); arrays of shape (N,) give (N, 3, 3)."""
    sin_lat, cos_lat, sin_lon, cos_lon = (np.asarray(a, dtype=np.float64) for a in (sin_lat, cos_lat, sin_lon, cos_lon))
    zero = np.zeros_like(sin_lat)
    return np.stack([np.stack([-sin_lon, -sin_lat * cos_lon, cos_lat * cos_lon], axis=-1),
                     np.stack([cos_lon, -sin_lat * sin_lon, cos_lat * sin_lon], axis=-1),
                     np.stack([zero, cos_lat, sin_lat], axis=-1)], axis=-2)


@dataclass(frozen=True)
class EnuFrame:
    """ENU navigation frame at ``origin_ecef_m`` (geodetic ``lat0_rad``, ``lon0_rad``, ``h0_m``).

    Attributes
    ----------
    origin_ecef_m : (3,) the origin, ECEF metres.
    lat0_rad, lon0_rad, h0_m : the origin's WGS-84 latitude and longitude (rad) and ellipsoidal
        height (m).
    R_ecef_nav : (3, 3) rotation from the frame's axes (east, north, up) to ECEF.
    """

    origin_ecef_m: NDArray[np.float64]
    lat0_rad: float
    lon0_rad: float
    h0_m: float
    R_ecef_nav: NDArray[np.float64]

    @staticmethod
    def from_ecef(origin_ecef_m: ArrayLike) -> "EnuFrame":
        """The frame at an ECEF point (m), e.g. a single-point fix."""
        o = np.asarray(origin_ecef_m, dtype=np.float64).reshape(3)
        lat, lon, h = pymap3d.ecef2geodetic(o[0], o[1], o[2], deg=False)
        R = r_ecef_enu(np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon))
        return EnuFrame(o, float(lat), float(lon), float(h), R)

    @staticmethod
    def from_lla(origin_lla: tuple[float, float, float]) -> "EnuFrame":
        """The frame at a geodetic point ``(lat_deg, lon_deg, h_m)`` (WGS-84, h ellipsoidal)."""
        lat, lon, h = math.radians(origin_lla[0]), math.radians(origin_lla[1]), float(origin_lla[2])
        o = np.array(pymap3d.geodetic2ecef(origin_lla[0], origin_lla[1], h), dtype=np.float64)
        R = r_ecef_enu(math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon))
        return EnuFrame(o, lat, lon, h, R)

    def to_ecef(self, p_nav_m: ArrayLike) -> NDArray[np.float64]:
        """(N, 3) or (3,) navigation-frame points -> ECEF, m."""
        return np.asarray(p_nav_m) @ self.R_ecef_nav.T + self.origin_ecef_m

    def to_nav(self, p_ecef_m: ArrayLike) -> NDArray[np.float64]:
        """(N, 3) or (3,) ECEF points -> navigation frame (ENU at the origin), m."""
        return (np.asarray(p_ecef_m) - self.origin_ecef_m) @ self.R_ecef_nav

    def vec_to_ecef(self, v_nav: ArrayLike) -> NDArray[np.float64]:
        """(N, 3) or (3,) navigation-frame vectors (e.g. velocities) -> ECEF axes."""
        return np.asarray(v_nav) @ self.R_ecef_nav.T

    def vec_to_nav(self, v_ecef: ArrayLike) -> NDArray[np.float64]:
        """(N, 3) or (3,) ECEF vectors -> navigation-frame axes."""
        return np.asarray(v_ecef) @ self.R_ecef_nav
