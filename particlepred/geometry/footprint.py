"""Vehicle footprints as three equal circles, and the gaps between them.

A vehicle of length ``L`` and width ``W`` is cut along its length into three ``L/3 x W``
parts, each covered by its circumscribed circle (paper Fig. 1): centres at ``-L/3, 0, +L/3``
along the heading from the vehicle centre, common radius ``r = sqrt((L/6)**2 + (W/2)**2)``.

The gap between two footprints is the smallest ``|c_a - c_b| - r_a - r_b`` over the 3 x 3
circle pairs. One vehicle's circles share a radius, so the minimum is taken on squared centre
distances, expanded as ``|rel|^2 + i^2 h_a^2 + j^2 h_b^2 + 2 i h_a rel.u_a - 2 j h_b rel.u_b
- 2 i j h_a h_b u_a.u_b`` (``rel`` the centre offset, ``h = L/3``, ``u`` the heading unit
vector, ``i, j`` in -1, 0, 1). The minimum over ``j`` is closed-form, leaving 3 rows per step
instead of 9 vector differences (~4x faster for 1000 particles); cancellation costs ~1e-13 m
near contact, up to ~1e-8 m only in deep overlaps where circle centres nearly coincide.

Conventions: metres, radians counter-clockwise from +x, float64. Time is the second-to-last
axis of ``xy (..., T, 2)`` and the last of ``heading (..., T)``; lengths and widths are per
vehicle, ``(...)`` or scalar. The two vehicles broadcast over the leading axes, e.g. one ego
trajectory ``(1, T, 2)`` against ``N`` particles ``(N, T, 2)``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["circle_centres", "circle_radius", "min_gap", "overlaps", "per_step_gap", "reach"]

# Offsets of the three circle centres along the heading, in units of L/3.
_OFFSETS = np.array([-1.0, 0.0, 1.0])


def _finite(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got NaN or inf")
    return arr


def _positive(name: str, value) -> np.ndarray:
    arr = _finite(name, value)
    if (arr <= 0.0).any():
        raise ValueError(f"{name} must be > 0 m, got a minimum of {arr.min()!r}")
    return arr


def circle_radius(length, width) -> np.ndarray:
    """Radius of the three equal circles that cover a ``length x width`` rectangle.

    Parameters
    ----------
    length, width : array_like
        Vehicle length and width in metres, > 0, broadcast against each other.

    Returns
    -------
    numpy.ndarray
        ``sqrt((length/6)**2 + (width/2)**2)`` in metres, the broadcast shape (0-d for scalars).

    Raises
    ------
    ValueError
        If a dimension is not finite or not positive.

    Examples
    --------
    >>> float(circle_radius(4.5, 2.0))
    1.25
    >>> circle_radius([4.5, 3.0], 2.0).round(4)
    array([1.25 , 1.118])
    """
    length = _positive("length", length)
    width = _positive("width", width)
    return np.hypot(length / 6.0, width / 2.0)


def reach(length, width) -> np.ndarray:
    """How far a footprint's circles reach from the vehicle's centre, m: L/3 + r. Two vehicles
    whose centres are farther apart than the sum of their reaches cannot touch.

    Examples
    --------
    >>> round(float(reach(4.5, 2.0)), 4)
    2.75
    """
    return np.asarray(length, dtype=np.float64) / 3.0 + circle_radius(length, width)


def circle_centres(xy, heading, length) -> np.ndarray:
    """Centres of the three footprint circles of a vehicle.

    Parameters
    ----------
    xy : array_like, shape (..., 2)
        Vehicle centre in metres.
    heading : array_like, shape (...)
        Heading in radians; broadcast against ``xy[..., 0]``.
    length : array_like, shape (...)
        Vehicle length in metres, > 0; broadcast against ``heading``.

    Returns
    -------
    numpy.ndarray, shape (..., 3, 2)
        Rear, middle and front centre, at ``-length/3, 0, +length/3`` along the heading.

    Raises
    ------
    ValueError
        If ``xy`` does not end in an axis of size 2 or an input is not finite.

    Examples
    --------
    >>> circle_centres([1.0, 2.0], 0.0, 4.5)
    array([[-0.5,  2. ],
           [ 1. ,  2. ],
           [ 2.5,  2. ]])
    >>> circle_centres([[0.0, 0.0]], [np.pi / 2], 3.0).round(12) + 0.0  # + 0.0 drops -0.
    array([[[ 0., -1.],
            [ 0.,  0.],
            [ 0.,  1.]]])
    """
    xy = _finite("xy", xy)
    if xy.ndim == 0 or xy.shape[-1] != 2:
        raise ValueError(f"xy must have shape (..., 2), got {xy.shape}")
    heading = _finite("heading", heading)
    length = _positive("length", length)
    # Dividing by 3 (not multiplying by 1/3) keeps e.g. 4.5 m -> 1.5 m exact.
    step = (length / 3.0)[..., None] * _OFFSETS  # (..., 3)
    unit = np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # (..., 2)
    return xy[..., None, :] + step[..., :, None] * unit[..., None, :]


def _vehicle(tag: str, xy, psi, length, width):
    """Validate one vehicle; return xy (..., T, 2), psi (..., T), length and width (..., 1)."""
    xy = _finite(f"xy_{tag}", xy)
    if xy.ndim < 2 or xy.shape[-1] != 2:
        raise ValueError(f"xy_{tag} must have shape (..., T, 2), got {xy.shape}")
    psi = _finite(f"psi_{tag}", psi)
    length = _positive(f"len_{tag}", length)
    width = _positive(f"wid_{tag}", width)
    # Dimensions are per vehicle, so they gain a unit time axis to line up with psi (..., T).
    return xy, psi, length[..., None], width[..., None]


def per_step_gap(xy_a, psi_a, len_a, wid_a, xy_b, psi_b, len_b, wid_b) -> np.ndarray:
    """Gap between two footprints at every time step.

    Parameters
    ----------
    xy_a, xy_b : array_like, shape (..., T, 2)
        Centre trajectories in metres; leading axes broadcast against each other.
    psi_a, psi_b : array_like, shape (..., T)
        Headings in radians.
    len_a, wid_a, len_b, wid_b : array_like, shape (...) or scalar
        Length and width of each vehicle in metres, > 0.

    Returns
    -------
    numpy.ndarray, shape (..., T)
        ``min over the 3 x 3 circle pairs of (centre distance - r_a - r_b)`` in metres.
        Negative means the footprints overlap, zero means they touch.

    Raises
    ------
    ValueError
        Naming the argument whose shape is wrong, that is NaN/inf, or that is not positive.

    Examples
    --------
    Two 4.5 m x 2 m cars (r = 1.25 m) in line, the second one 1 m further each step:

    >>> xy_b = np.array([[5.0, 0.0], [6.0, 0.0], [7.0, 0.0]])
    >>> per_step_gap([[0.0, 0.0]], [0.0], 4.5, 2.0, xy_b, np.zeros(3), 4.5, 2.0)
    array([-0.5,  0.5,  1.5])
    """
    xy_a, psi_a, len_a, wid_a = _vehicle("a", xy_a, psi_a, len_a, wid_a)
    xy_b, psi_b, len_b, wid_b = _vehicle("b", xy_b, psi_b, len_b, wid_b)
    named = {"xy_a": xy_a.shape[:-1], "psi_a": psi_a.shape, "len_a": len_a.shape,
             "wid_a": wid_a.shape, "xy_b": xy_b.shape[:-1], "psi_b": psi_b.shape,
             "len_b": len_b.shape, "wid_b": wid_b.shape}
    try:
        shape = np.broadcast_shapes(*named.values())
    except ValueError:
        msg = f"(..., T) shapes do not broadcast (len/wid gain a T axis): {named}"
        raise ValueError(msg) from None
    rx, ry = xy_a[..., 0] - xy_b[..., 0], xy_a[..., 1] - xy_b[..., 1]
    ha, hb = len_a / 3.0, len_b / 3.0
    ca, sa, cb, sb = np.cos(psi_a), np.sin(psi_a), np.cos(psi_b), np.sin(psi_b)
    p, q = 2.0 * ha * (rx * ca + ry * sa), 2.0 * hb * (rx * cb + ry * sb)
    c = 2.0 * ha * hb * (ca * cb + sa * sb)
    # a's circle index i goes on a new leading axis, so each operation runs on contiguous slabs.
    i = _OFFSETS[(slice(None),) + (None,) * len(shape)]
    # b's index j enters as j^2 h_b^2 - j (q + i c); over j in {-1, 0, 1} its minimum is
    # min(0, h_b^2 - |q + i c|), so 3 rows are evaluated instead of 9 pairs.
    d2 = np.minimum(hb * hb - np.abs(q + i * c), 0.0)
    d2 += (rx * rx + ry * ry) + (i * p + (i * i) * (ha * ha))
    # Coincident centres can round to a tiny negative square.
    d2 = np.maximum(d2.min(axis=0), 0.0)
    return np.sqrt(d2) - (np.hypot(len_a / 6.0, wid_a / 2.0) + np.hypot(len_b / 6.0, wid_b / 2.0))


def min_gap(xy_a, psi_a, len_a, wid_a, xy_b, psi_b, len_b, wid_b) -> np.ndarray:
    """Smallest footprint gap over the whole trajectory.

    Parameters
    ----------
    xy_a, psi_a, len_a, wid_a, xy_b, psi_b, len_b, wid_b
        As in :func:`per_step_gap`.

    Returns
    -------
    numpy.ndarray, shape (...)
        Minimum over the T steps of :func:`per_step_gap`, in metres; <= 0 means the
        footprints touch or overlap at some step.

    Raises
    ------
    ValueError
        As in :func:`per_step_gap`, or if T is 0.

    Examples
    --------
    One parked car against three particles passing at 3 m, 2.5 m and 2 m laterally:

    >>> ego = np.zeros((1, 1, 2))
    >>> pred = np.array([[[0.0, 3.0]], [[0.0, 2.5]], [[0.0, 2.0]]])
    >>> min_gap(ego, np.zeros((1, 1)), 4.5, 2.0, pred, np.zeros((3, 1)), 4.5, 2.0)
    array([ 0.5,  0. , -0.5])
    """
    gaps = per_step_gap(xy_a, psi_a, len_a, wid_a, xy_b, psi_b, len_b, wid_b)
    if gaps.shape[-1] == 0:
        raise ValueError("xy_a and xy_b must hold at least one time step, got T = 0")
    return gaps.min(axis=-1)


def overlaps(xy_a, psi_a, len_a, wid_a, xy_b, psi_b, len_b, wid_b) -> np.ndarray:
    """Whether two footprints overlap at any time step.

    Parameters
    ----------
    xy_a, psi_a, len_a, wid_a, xy_b, psi_b, len_b, wid_b
        As in :func:`per_step_gap`.

    Returns
    -------
    numpy.ndarray of bool, shape (...)
        True where :func:`min_gap` is strictly negative: footprints that only touch (gap
        exactly 0) do NOT overlap. No tolerance is applied, so a gap that rounds to -1e-16
        counts as overlapping; callers needing slack should threshold :func:`min_gap`.

    Raises
    ------
    ValueError
        As in :func:`min_gap`.

    Examples
    --------
    >>> ego = np.zeros((1, 1, 2))
    >>> pred = np.array([[[0.0, 3.0]], [[0.0, 2.5]], [[0.0, 2.0]]])
    >>> overlaps(ego, np.zeros((1, 1)), 4.5, 2.0, pred, np.zeros((3, 1)), 4.5, 2.0)
    array([False, False,  True])
    """
    return min_gap(xy_a, psi_a, len_a, wid_a, xy_b, psi_b, len_b, wid_b) < 0.0
