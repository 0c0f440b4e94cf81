"""numba kernels behind :mod:`particlepred.geometry.refpath`'s Frenet conversions and the DTW
route posterior.

Imported lazily (first conversion, first DTW) so that ``import particlepred`` never pays
numba's start-up. Where ``pip install`` compiled them ahead of time (:mod:`particlepred._aot`)
numba is not imported at all; elsewhere each ``kernel`` is ``numba.njit`` with ``cache=True``
(where no cache folder is writable at all, :mod:`particlepred._numba_cache` says to compile
uncached).

The reference path is a polyline ``P`` (M, 2) with cumulative arc length ``s`` (M,) and a
heading ``theta`` (M,) sampled at the same vertices (unwrapped, so it interpolates linearly).
The frame is

    x(s, d) = p(s) + d * n(s),   p linear between vertices,
    n(s) = (-sin theta(s), cos theta(s)),   theta linear between vertices.

Because ``theta(s)`` is continuous, the foot-point equation f(s) = (x - p(s)) . t(s) = 0 has
a root for every point closer to the path than its radius of curvature (no gaps behind a
vertex as with per-segment normals), and the inverse of x(s, d) is exact to the root
tolerance: the Cartesian error of a round trip equals |f| at the root.
Beyond the two ends the path continues as a straight line along its end headings.

What keeps the first call cheap on a fresh install (numba compiles every kernel once per
process until its cache is written, and that compilation was most of a cold start):

- every kernel has one explicit signature, so it compiles once, when this module is
  imported, and never again for another argument type. Arrays are C-contiguous float64 typed
  read-only, which writable arrays convert to: before, a read-only path with writable points,
  a read-only path with read-only points and the packed route set's writable arrays each
  compiled the Frenet kernel again;
- one Frenet kernel (:func:`_frenet_into`) serves a single path, a whole route set and the
  DTW's candidates; :func:`windowed_dtw_all` calls it, then one kernel for the DTWs of all
  candidates (:func:`_windowed_dtw_into`), which indexes the packed vertices in place instead
  of slicing them;
- the kernels allocate nothing: the public functions allocate the outputs with numpy and
  call a ``_..._into`` kernel, because every numpy allocation inside a kernel compiles an
  ``np.empty`` per dimension. Likewise no ``np.searchsorted``, ``min``, ``max``, reductions
  or whole-row assignments inside the kernels (each compiles a generic implementation, a row
  assignment its shape-mismatch error message): the few lines that replace them give the
  same values;
- scalar maths is ``math``'s rather than numpy's (the same instructions and C library
  calls, cheaper to type) and squares are products (numba computes ``x ** 2`` as ``x * x``).

Each of these leaves the results bit-identical to the kernels before them.
"""

import math

import numpy as np

from particlepred._aot import kernels_for

# compiled ahead of time at install where possible (particlepred._aot), else numba.njit with
# cache=True, settled before the first kernel (on a read-only install numba would refuse it)
kernel = kernels_for(__file__)

COARSE = 8


@kernel("f8", "f8", "f8", "f8", "f8", "f8", "f8", "f8", "f8", "f8")
def _seg_eval(x, y, p0x, p0y, cx, cy, th0, dth, h, u):
    """f(u) and f'(u) on one segment, u in [0, h] measured from its first vertex."""
    w = dth / h if h > 0.0 else 0.0
    a = th0 + w * u
    tx = math.cos(a)
    ty = math.sin(a)
    rx = x - (p0x + u * cx)
    ry = y - (p0y + u * cy)
    f = rx * tx + ry * ty
    # d/du of (r . t) = -c . t + w * (r . n), with n = (-ty, tx)
    fp = -(cx * tx + cy * ty) + w * (-rx * ty + ry * tx)
    return f, fp


@kernel("R2", "R1", "R1", "i8", "f8", "f8")
def _root_on_segment(P, S, TH, i, x, y):
    """(found, s, d) for the foot point of (x, y) on segment i, if it has one."""
    h = S[i + 1] - S[i]
    cx = (P[i + 1, 0] - P[i, 0]) / h
    cy = (P[i + 1, 1] - P[i, 1]) / h
    dth = TH[i + 1] - TH[i]
    fa, _ = _seg_eval(x, y, P[i, 0], P[i, 1], cx, cy, TH[i], dth, h, 0.0)
    fb, _ = _seg_eval(x, y, P[i, 0], P[i, 1], cx, cy, TH[i], dth, h, h)
    if not (fa >= 0.0 and fb <= 0.0):
        return False, 0.0, 0.0
    # safeguarded Newton: f decreases through the root, so keep a bracket [a, b]
    a = 0.0
    b = h
    u = h * fa / (fa - fb) if fa != fb else 0.5 * h
    for _ in range(60):
        f, fp = _seg_eval(x, y, P[i, 0], P[i, 1], cx, cy, TH[i], dth, h, u)
        if abs(f) < 1e-12:
            break
        if f > 0.0:
            a = u
        else:
            b = u
        un = u - f / fp if fp != 0.0 else 0.5 * (a + b)
        if un <= a or un >= b:
            un = 0.5 * (a + b)
        u = un
    ang = TH[i] + dth * (u / h)
    px = P[i, 0] + u * cx
    py = P[i, 1] + u * cy
    return True, S[i] + u, -(x - px) * math.sin(ang) + (y - py) * math.cos(ang)


@kernel("R2", "R1", "R1", "f8", "f8")
def _project_one(P, S, TH, x, y):
    M = P.shape[0]
    # Coarse-to-fine nearest vertex. Every vertex has a coarse vertex within COARSE // 2
    # vertices along the path, so within that arc length of it: scanning around each coarse
    # vertex no further than that arc length from the best coarse distance finds the true
    # nearest vertex, even where the path passes close to itself.
    step = COARSE if M > 4 * COARSE else 1
    reach = 0.5 * (S[step if step < M - 1 else M - 1] - S[0]) if step > 1 else 0.0
    bc = 1e300
    for k in range(0, M, step):
        ex = P[k, 0] - x
        ey = P[k, 1] - y
        dd = math.sqrt(ex * ex + ey * ey)
        if dd < bc:
            bc = dd
    best = 0
    bd = 1e300
    for k in range(0, M, step):
        ex = P[k, 0] - x
        ey = P[k, 1] - y
        dd = math.sqrt(ex * ex + ey * ey)
        if dd > bc + 2.0 * reach + 1e-9:
            continue
        # (conditionals rather than min() and max(): the same integers, nothing to compile)
        for j in range(k - step if k > step else 0, k + step + 1 if k + step + 1 < M else M):
            ex = P[j, 0] - x
            ey = P[j, 1] - y
            dj = ex * ex + ey * ey
            if dj < bd:
                bd = dj
                best = j
    # The foot point lies on a segment next to the nearest vertex; widen the search for
    # sharp curves, and keep the root closest to the path where several exist.
    for width in (1, 3, 8):
        lo = best - width if best > width else 0
        hi = best + width if best + width < M - 1 else M - 1
        found = False
        bs = 0.0
        bdd = 1e300
        bsd = 0.0
        for i in range(lo, hi):
            ok, si, di = _root_on_segment(P, S, TH, i, x, y)
            if ok and abs(di) < bdd:
                found = True
                bs = si
                bdd = abs(di)
                bsd = di
        if found:
            return bs, bsd
    # No root on the polyline: the point lies beyond an end; continue along the end heading.
    k = 0 if best < M - 1 - best else M - 1
    tx = math.cos(TH[k])
    ty = math.sin(TH[k])
    rx = x - P[k, 0]
    ry = y - P[k, 1]
    return S[k] + rx * tx + ry * ty, -rx * ty + ry * tx


@kernel("R2", "R1", "R1", "I1", "I1", "R2", "W2", "W2")
def _frenet_into(P, S, TH, lo, hi, xy, s, d):
    """Write the s and d of the (K, 2) points ``xy`` on R paths into row r of ``s`` and ``d``
    (R, K); path r is the vertices ``lo[r]:hi[r]`` of ``P``, ``S``, ``TH``.

    One kernel for a single path (``lo = [0], hi = [M]``), for every path of a route set
    packed end to end and for any subset of them: it compiles once, not once per use.
    """
    for r in range(lo.shape[0]):
        a, b = lo[r], hi[r]
        Pr, Sr, THr = P[a:b], S[a:b], TH[a:b]
        for k in range(xy.shape[0]):
            if math.isfinite(xy[k, 0]) and math.isfinite(xy[k, 1]):
                s[r, k], d[r, k] = _project_one(Pr, Sr, THr, xy[k, 0], xy[k, 1])
            else:
                s[r, k] = np.nan
                d[r, k] = np.nan


_WHOLE = np.zeros(1, dtype=np.int64)  # lo of a single path
_WHOLE.setflags(write=False)


def to_frenet(P, S, TH, xy):
    """(K, 2) Cartesian points -> (K,) s and (K,) d on the path."""
    s = np.empty((1, xy.shape[0]))
    d = np.empty((1, xy.shape[0]))
    _frenet_into(P, S, TH, _WHOLE, np.array([S.shape[0]], dtype=np.int64), xy, s, d)
    return s[0], d[0]


@kernel("R1", "f8")
def _bisect_right(S, v):
    """``np.searchsorted(S, v, side="right")`` for sorted ``S``, NaN ordered last."""
    lo = 0
    hi = S.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if S[mid] <= v or v != v:
            lo = mid + 1
        else:
            hi = mid
    return lo


@kernel("R2", "R1", "R1", "R1", "R1", "W2", "W1")
def _cartesian_into(P, S, TH, s, d, out, head):
    K = s.shape[0]
    M = P.shape[0]
    for k in range(K):
        sk = s[k]
        if not (math.isfinite(sk) and math.isfinite(d[k])):
            out[k, 0] = np.nan
            out[k, 1] = np.nan
            head[k] = np.nan
            continue
        if sk <= S[0]:
            ang = TH[0]
            px = P[0, 0] + (sk - S[0]) * math.cos(ang)
            py = P[0, 1] + (sk - S[0]) * math.sin(ang)
        elif sk >= S[M - 1]:
            ang = TH[M - 1]
            px = P[M - 1, 0] + (sk - S[M - 1]) * math.cos(ang)
            py = P[M - 1, 1] + (sk - S[M - 1]) * math.sin(ang)
        else:
            i = _bisect_right(S, sk) - 1
            if i >= M - 1:
                i = M - 2
            h = S[i + 1] - S[i]
            u = sk - S[i]
            px = P[i, 0] + u * (P[i + 1, 0] - P[i, 0]) / h
            py = P[i, 1] + u * (P[i + 1, 1] - P[i, 1]) / h
            ang = TH[i] + (TH[i + 1] - TH[i]) * (u / h)
        out[k, 0] = px - d[k] * math.sin(ang)
        out[k, 1] = py + d[k] * math.cos(ang)
        head[k] = ang


def to_cartesian(P, S, TH, s, d):
    """(K,) s, d -> (K, 2) Cartesian points and (K,) path heading at s."""
    out = np.empty((s.shape[0], 2))
    head = np.empty(s.shape[0])
    _cartesian_into(P, S, TH, s, d, out, head)
    return out, head


@kernel("R2", "R2", "i8", "i8", "W1", "W1")
def _dtw_rows(q, r, j0, j1, prev, cur):
    """:func:`subsequence_dtw` of ``q`` against the rows ``j0 .. j1 - 1`` of ``r`` (at least
    one), with scratch rows ``prev`` and ``cur`` (at least ``j1 - j0`` long)."""
    n = q.shape[0]
    m = j1 - j0
    for j in range(m):
        ex = q[0, 0] - r[j0 + j, 0]
        ey = q[0, 1] - r[j0 + j, 1]
        prev[j] = math.sqrt(ex * ex + ey * ey)
    for i in range(1, n):
        running = np.inf
        for j in range(m):
            if prev[j] < running:
                running = prev[j]
            ex = q[i, 0] - r[j0 + j, 0]
            ey = q[i, 1] - r[j0 + j, 1]
            cur[j] = math.sqrt(ex * ex + ey * ey) + running
        for j in range(m):
            prev[j] = cur[j]
    out = prev[0]
    for j in range(1, m):
        if prev[j] < out:
            out = prev[j]
    return out / n


@kernel("R2", "R2", "W1", "W1")
def _dtw_into(q, r, prev, cur):
    """:func:`subsequence_dtw` with scratch rows ``prev`` and ``cur`` (at least m long)."""
    return _dtw_rows(q, r, 0, r.shape[0], prev, cur)


@kernel("R1", "i8", "i8", "f8")
def _bisect_left_in(S, a, b, v):
    """``a + np.searchsorted(S[a:b], v)`` for sorted ``S[a:b]``, NaN ordered last."""
    lo = a
    hi = b
    while lo < hi:
        mid = (lo + hi) >> 1
        if S[mid] < v or v != v:
            lo = mid + 1
        else:
            hi = mid
    return lo


@kernel("R2", "R1", "I1", "I1", "R2", "R1", "R1", "R1", "W1", "W1", "W1", "W2")
def _windowed_dtw_into(P, S, lo, hi, q, start, stop, top, out, prev, cur, two):
    """out[k]: the DTW of ``q`` against path k's vertices ``P[lo[k]:hi[k]]`` whose arc lengths
    lie in [start[k], stop[k]], with one vertex more on each side (:func:`windowed_dtw_all`).
    Fewer than two such vertices: the path's ends if the query lies before it (``top[k]``,
    its largest arc length, < 0), else its last segment, written into the scratch ``two``."""
    for k in range(lo.shape[0]):
        a = lo[k]
        b = hi[k]
        i0 = _bisect_left_in(S, a, b, start[k]) - 1
        i1 = _bisect_left_in(S, a, b, stop[k]) + 1
        if i0 < a:
            i0 = a
        if i1 > b:
            i1 = b
        if i1 - i0 >= 2:
            out[k] = _dtw_rows(q, P, i0, i1, prev, cur)
        else:
            first = a if top[k] < 0 else b - 2
            two[0, 0] = P[first, 0]
            two[0, 1] = P[first, 1]
            two[1, 0] = P[b - 1, 0]
            two[1, 1] = P[b - 1, 1]
            out[k] = _dtw_rows(q, two, 0, 2, prev, cur)


def subsequence_dtw(q, r):
    """Open-begin, open-end, asymmetric DTW of a query q (n, 2) against a reference r (m, 2).

    Each query point (a history sample) is matched to one reference point (a path vertex),
    the matched indices never decrease, and the reference may skip vertices. So the query
    can align with any part of the reference, the cost does not depend on how densely the
    path is sampled, and a vehicle driving the path backwards is penalised. Returns the
    mean Euclidean distance along the best alignment.
    """
    q = np.ascontiguousarray(q, dtype=np.float64)
    r = np.ascontiguousarray(r, dtype=np.float64)
    return _dtw_into(q, r, np.empty(len(r)), np.empty(len(r)))


def project_all(P, S, TH, off, xy):
    """(K, 2) points -> s and d (R, K) on each of R paths packed end to end (``off`` (R + 1,)
    delimits path r's vertices): one call instead of R, for the route posterior."""
    shape = (off.shape[0] - 1, xy.shape[0])
    s = np.empty(shape)
    d = np.empty(shape)
    _frenet_into(P, S, TH, off[:-1], off[1:], xy, s, d)
    return s, d


def windowed_dtw_all(P, S, TH, off, q, cand, margin):
    """DTW of the query q (n, 2) against each candidate path's vertices within ``margin`` of
    the query's arc-length span; inf elsewhere (as :func:`~particlepred.geometry.
    route_posterior.dtw_distances`, which calls it).

    Two kernels: the query's projection on every candidate, then the windowed DTWs of all of
    them in one call (a Python loop over the ~10-20 candidates cost about 0.25 ms a call, two
    calls a filter step).
    """
    out = np.full(off.shape[0] - 1, np.inf)
    routes = np.flatnonzero(cand)
    if routes.size == 0:
        return out
    if len(q) == 0:
        raise ValueError("windowed_dtw_all: the query has no points")
    lo, hi = off[routes], off[routes + 1]
    sq = np.empty((routes.size, len(q)))
    _frenet_into(P, S, TH, lo, hi, q, sq, np.empty_like(sq))
    # the query's arc-length span on each path (NaN if any projection is), widened by the margin
    top = sq.max(1)
    got = np.empty(routes.size)
    n_scratch = max(int((hi - lo).max()), 2)  # fit any one path's vertices
    _windowed_dtw_into(P, S, lo, hi, q, sq.min(1) - margin, top + margin, top, got, np.empty(n_scratch),
                       np.empty(n_scratch), np.empty((2, 2)))
    out[routes] = got
    return out
