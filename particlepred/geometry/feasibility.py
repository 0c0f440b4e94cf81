"""Constant-deceleration feasibility check between two vehicles (paper Sec. IV-B-3).

A scene is *feasible* if at least one of the two drivers can still avoid the collision on its
own: one vehicle brakes at a constant deceleration until it stands still while the other keeps
its speed, both following their own reference paths with zero lateral offset and the path's
heading. The check is run twice, once with each vehicle braking, and each case is
collision-free if the smallest footprint gap (:mod:`particlepred.geometry.footprint`) over
the horizon is strictly positive.

A *path* is any object with ``to_cartesian(s, d) -> (xy, heading)``: ``s``, ``d`` and
``heading`` of shape ``(...)``, ``xy`` of shape ``(..., 2)``. SI units, radians, float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from particlepred.geometry.footprint import min_gap

__all__ = ["Feasibility", "braking_profile", "check_feasibility", "constant_speed_profile"]


def _check(name: str, value, *, low: float, strict: bool) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got {value!r}")
    if (arr <= low if strict else arr < low).any():
        raise ValueError(f"{name} must be {'>' if strict else '>='} {low:g}, got {value!r}")
    return arr


def _times(dt, n_steps) -> np.ndarray:
    dt = float(_check("dt", dt, low=0.0, strict=True))
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 0:
        raise ValueError(f"n_steps must be an integer >= 0, got {n_steps!r}")
    return np.arange(int(n_steps) + 1) * dt


def braking_profile(s0, v0, decel, dt, n_steps) -> np.ndarray:
    """Arc length of a vehicle braking at constant deceleration, then standing still.

    Exact piecewise solution: ``s0 + v0*t - decel*t**2/2`` up to ``t = v0/decel``, then
    ``s0 + v0**2/(2*decel)``, so the vehicle never reverses.

    Parameters
    ----------
    s0 : array_like, shape (...)
        Initial arc length in metres.
    v0 : array_like, shape (...)
        Initial speed in m/s, >= 0.
    decel : array_like, shape (...)
        Deceleration magnitude in m/s^2, > 0.
    dt : float
        Time step in seconds, > 0.
    n_steps : int
        Number of steps after the initial one, >= 0.

    Returns
    -------
    numpy.ndarray, shape (..., n_steps + 1)
        ``s`` at ``t = 0, dt, ..., n_steps*dt``; ``(n_steps + 1,)`` for scalar inputs.

    Raises
    ------
    ValueError
        Naming the argument that is NaN/inf or out of range.

    Examples
    --------
    10 m/s braking at 4 m/s^2 stops after 2.5 s and 12.5 m:

    >>> braking_profile(-20.0, 10.0, 4.0, 0.5, 6)
    array([-20. , -15.5, -12. ,  -9.5,  -8. ,  -7.5,  -7.5])
    """
    s0 = _check("s0", s0, low=-np.inf, strict=False)
    v0 = _check("v0", v0, low=0.0, strict=False)
    decel = _check("decel", decel, low=0.0, strict=True)
    t = _times(dt, n_steps)
    # Freezing the clock at the stop time gives the standstill branch without a mask.
    tc = np.minimum(t, (v0 / decel)[..., None])
    return s0[..., None] + v0[..., None] * tc - 0.5 * decel[..., None] * tc**2


def constant_speed_profile(s0, v0, dt, n_steps) -> np.ndarray:
    """Arc length of a vehicle keeping its speed.

    Parameters
    ----------
    s0 : array_like, shape (...)
        Initial arc length in metres.
    v0 : array_like, shape (...)
        Speed in m/s, >= 0.
    dt : float
        Time step in seconds, > 0.
    n_steps : int
        Number of steps after the initial one, >= 0.

    Returns
    -------
    numpy.ndarray, shape (..., n_steps + 1)
        ``s0 + v0 * t`` at ``t = 0, dt, ..., n_steps*dt``.

    Raises
    ------
    ValueError
        Naming the argument that is NaN/inf or out of range.

    Examples
    --------
    >>> constant_speed_profile(-20.0, 10.0, 0.5, 4)
    array([-20., -15., -10.,  -5.,   0.])
    """
    s0 = _check("s0", s0, low=-np.inf, strict=False)
    v0 = _check("v0", v0, low=0.0, strict=False)
    return s0[..., None] + v0[..., None] * _times(dt, n_steps)


@dataclass(frozen=True)
class Feasibility:
    """Outcome of :func:`check_feasibility`.

    Attributes
    ----------
    a_brakes_ok, b_brakes_ok : bool
        Whether the case "a (resp. b) brakes, the other keeps its speed" is collision-free.
    min_gap_a_brakes, min_gap_b_brakes : float
        Smallest footprint gap over the horizon in that case, in metres.

    Examples
    --------
    >>> Feasibility(False, True, -0.3, 2.0).feasible
    True
    """

    a_brakes_ok: bool
    b_brakes_ok: bool
    min_gap_a_brakes: float
    min_gap_b_brakes: float

    @property
    def feasible(self) -> bool:
        """True if either vehicle can avoid the collision by braking alone."""
        return self.a_brakes_ok or self.b_brakes_ok


def _scalar(name: str, value, *, low: float, strict: bool) -> float:
    arr = _check(name, value, low=low, strict=strict)
    if arr.ndim != 0:
        raise ValueError(f"{name} must be a scalar, got shape {arr.shape}")
    return float(arr)


def _dims(name: str, dims) -> tuple[float, float]:
    arr = np.asarray(dims, dtype=np.float64)
    if arr.shape != (2,):
        raise ValueError(f"{name} must be (length, width) in metres, got {dims!r}")
    _check(name, dims, low=0.0, strict=True)
    return float(arr[0]), float(arr[1])


def _pose(name: str, path, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if not callable(getattr(path, "to_cartesian", None)):
        raise TypeError(f"{name} must have a to_cartesian(s, d) method, got {type(path)!r}")
    xy, heading = path.to_cartesian(s, np.zeros_like(s))
    xy, heading = np.asarray(xy, dtype=np.float64), np.asarray(heading, dtype=np.float64)
    if xy.shape != s.shape + (2,) or heading.shape != s.shape:
        raise ValueError(
            f"{name}.to_cartesian returned xy {xy.shape} and heading {heading.shape} for "
            f"s {s.shape}; expected {s.shape + (2,)} and {s.shape}"
        )
    if not (np.isfinite(xy).all() and np.isfinite(heading).all()):
        raise ValueError(f"{name}.to_cartesian returned NaN or inf for s in [{s[0]}, {s[-1]}] m")
    return xy, heading


def _case_gap(path_a, s_a, dims_a, path_b, s_b, dims_b) -> float:
    pose_a, pose_b = _pose("path_a", path_a, s_a), _pose("path_b", path_b, s_b)
    return float(min_gap(*pose_a, *dims_a, *pose_b, *dims_b))


def check_feasibility(
    path_a, s_a, v_a, dims_a, path_b, s_b, v_b, dims_b, decel=4.0, horizon=6.0, dt=0.05
) -> Feasibility:
    """Whether either of two vehicles can avoid a collision by braking alone.

    Parameters
    ----------
    path_a, path_b : object
        Reference paths with ``to_cartesian(s, d) -> (xy, heading)``.
    s_a, s_b : float
        Current arc length on each path in metres.
    v_a, v_b : float
        Current speed in m/s, >= 0.
    dims_a, dims_b : tuple of float
        ``(length, width)`` of each vehicle in metres, > 0.
    decel : float, default 4.0
        Braking deceleration in m/s^2, > 0 (the paper's maximum deceleration).
    horizon : float, default 6.0
        Look-ahead in seconds, > 0; rounded up to a whole number of ``dt`` steps.
    dt : float, default 0.05
        Time step in seconds, > 0.

    Returns
    -------
    Feasibility
        Case a: a brakes, b keeps its speed; case b: the reverse. A case is ok if its minimum
        gap over ``t = 0, dt, ..., horizon`` is strictly positive (touching is not ok).

    Raises
    ------
    ValueError
        Naming the argument that is NaN/inf or out of range, or a path whose output is bad.
    TypeError
        If a path has no ``to_cartesian`` method.

    Examples
    --------
    Two straight roads crossing at right angles at the origin:

    >>> class Line:
    ...     def __init__(self, heading):
    ...         self.u, self.psi = np.array([np.cos(heading), np.sin(heading)]), heading
    ...     def to_cartesian(self, s, d):
    ...         n = np.array([-self.u[1], self.u[0]])
    ...         return s[..., None] * self.u + d[..., None] * n, np.full(s.shape, self.psi)
    >>> res = check_feasibility(Line(0.0), -20.0, 10.0, (4.5, 2.0),
    ...                         Line(np.pi / 2), -20.0, 10.0, (4.5, 2.0))
    >>> res.feasible, res.a_brakes_ok, round(res.min_gap_a_brakes, 3)
    (True, True, 3.7)
    """
    s_a = _scalar("s_a", s_a, low=-np.inf, strict=False)
    s_b = _scalar("s_b", s_b, low=-np.inf, strict=False)
    v_a = _scalar("v_a", v_a, low=0.0, strict=False)
    v_b = _scalar("v_b", v_b, low=0.0, strict=False)
    dims_a, dims_b = _dims("dims_a", dims_a), _dims("dims_b", dims_b)
    decel = _scalar("decel", decel, low=0.0, strict=True)
    horizon = _scalar("horizon", horizon, low=0.0, strict=True)
    dt = _scalar("dt", dt, low=0.0, strict=True)
    # The slack keeps 6.0 / 0.05 = 120.00000000000001 from adding a spurious 121st step.
    n = math.ceil(horizon / dt - 1e-9)

    brake_a, brake_b = (braking_profile(s, v, decel, dt, n) for s, v in ((s_a, v_a), (s_b, v_b)))
    keep_a, keep_b = (constant_speed_profile(s, v, dt, n) for s, v in ((s_a, v_a), (s_b, v_b)))
    gap_a = _case_gap(path_a, brake_a, dims_a, path_b, keep_b, dims_b)
    gap_b = _case_gap(path_a, keep_a, dims_a, path_b, brake_b, dims_b)
    return Feasibility(bool(gap_a > 0.0), bool(gap_b > 0.0), gap_a, gap_b)
