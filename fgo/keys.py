"""GTSAM keys of the smoother's states, made in one place (no key arithmetic elsewhere).

Per GNSS epoch ``k``:

========= ======== ===================================================================
symbol    type     state
========= ======== ===================================================================
``x`` k   Pose3    ``T_nav_body``: body (IMU) pose in the ENU navigation frame
``v`` k   Vector3  body velocity in the navigation frame, m/s
``b`` k   Bias     IMU accelerometer/gyroscope bias (only with an IMU)
``d`` k   double   receiver clock drift, s/s (common to all constellations)
``G`` k … double   receiver clock bias of constellation G/R/E/C, s (GTSAM's unit)

========= ======== ===================================================================

plus two constant keys: ``z`` 0, the zero IMU bias of the constant-velocity motion model (no
IMU), and ``w`` 0 (``ZERO_CLOCK_KEY``), a zero "clock" held at 0 by a tight prior that lets
GTSAM's Doppler factor read the drift state directly (its drift is (b_curr − b_prev)/Δt;
with b_prev = w0 = 0, b_curr = d_k and Δt = 1 s it is d_k), see
:func:`fgo.factors.add_doppler_factors`.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam

__all__ = ["EpochKeys", "ZERO_BIAS_KEY", "ZERO_CLOCK_KEY", "CLOCK_SYMBOLS", "STATE_SYMBOLS", "clock_symbol"]

#: Receiver-clock constellations and the symbol character of their clock keys.
CLOCK_SYMBOLS = {"G": "G", "R": "R", "E": "E", "C": "C"}
#: Symbol characters of the states other than clocks (per epoch, and the two constants).
STATE_SYMBOLS = {"pose": "x", "velocity": "v", "bias": "b", "drift": "d", "zero_bias": "z", "zero_clock": "w"}
ZERO_BIAS_KEY: int = gtsam.symbol(STATE_SYMBOLS["zero_bias"], 0)
ZERO_CLOCK_KEY: int = gtsam.symbol(STATE_SYMBOLS["zero_clock"], 0)


def clock_symbol(system: str) -> str:
    """Symbol character of the clock of receiver-clock constellation ``system``."""
    try:
        return CLOCK_SYMBOLS[system]
    except KeyError:
        raise ValueError(f"no receiver clock for constellation {system!r}") from None


@dataclass(frozen=True)
class EpochKeys:
    """The keys of epoch ``k`` (``k`` counts smoother epochs from 0)."""

    k: int

    @property
    def pose(self) -> int:
        return gtsam.symbol(STATE_SYMBOLS["pose"], self.k)

    @property
    def velocity(self) -> int:
        return gtsam.symbol(STATE_SYMBOLS["velocity"], self.k)

    @property
    def bias(self) -> int:
        return gtsam.symbol(STATE_SYMBOLS["bias"], self.k)

    @property
    def drift(self) -> int:
        return gtsam.symbol(STATE_SYMBOLS["drift"], self.k)

    def clock(self, system: str) -> int:
        return gtsam.symbol(clock_symbol(system), self.k)

    def clocks(self, systems: tuple[str, ...]) -> tuple[int, ...]:
        return tuple(self.clock(s) for s in systems)
