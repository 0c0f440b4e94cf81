"""The :class:`Observation` a stream delivers: one vehicle at one time.

Position, velocity, heading, size, and optionally a position covariance. Bad values are not
raised mid-stream: :meth:`Observation.problem` names what is wrong, so a filter can flag the
observation and carry on. It lives with the filter that consumes it; the trackers' conversions
(:mod:`particlepred.adapters`) build it and re-export it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from particlepred.limits import MAX_COORD_M, MAX_SIZE_M, MAX_SPEED_MPS


@dataclass(frozen=True)
class Observation:
    """One vehicle at one time (SI units, radians).

    Examples
    --------
    >>> ob = Observation(t=0.2, track_id=7, x=1.0, y=2.0, vx=3.0, vy=0.0, heading=0.0, length=4.5, width=1.8)
    >>> ob.speed, ob.problem() is None
    (3.0, True)
    """

    t: float
    track_id: int
    x: float
    y: float
    vx: float
    vy: float
    heading: float
    length: float
    width: float
    covariance: np.ndarray | None = None  # (2, 2) position covariance, m^2

    @property
    def xy(self):
        return np.array([self.x, self.y])

    @property
    def speed(self):
        return math.hypot(self.vx, self.vy)

    def problem(self):
        """None for a usable observation, else a short description of what is wrong."""
        for name in ("t", "x", "y", "vx", "vy", "heading", "length", "width"):
            if not math.isfinite(getattr(self, name)):
                return f"{name} is not finite"
        if self.length <= 0 or self.width <= 0:
            return "non-positive vehicle size"
        if max(abs(self.x), abs(self.y)) > MAX_COORD_M:
            return f"position beyond {MAX_COORD_M:g} m of the map's origin"
        if math.hypot(self.vx, self.vy) > MAX_SPEED_MPS or max(self.length, self.width) > MAX_SIZE_M:
            return f"speed above {MAX_SPEED_MPS:g} m/s or size above {MAX_SIZE_M:g} m"
        if self.covariance is not None:
            c = np.asarray(self.covariance, dtype=np.float64)
            if c.shape != (2, 2) or not np.isfinite(c).all() or np.linalg.eigvalsh(0.5 * (c + c.T)).min() < 0:
                return "covariance is not a finite 2x2 positive semi-definite matrix"
        return None
