"""numba kernels behind :mod:`particlepred.geometry.frenet` and the DTW route posterior.

Imported lazily (first conversion, first DTW) so that ``import particlepred`` never pays
numba's start-up. ``cache=CACHE`` keeps the compiled code between processes (where no cache
folder is writable at all, :mod:`particlepred._numba_cache` says to compile uncached).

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
"""

import numpy as np
from numba import njit

from particlepred._numba_cache import cache_for

# before the first @njit: on a read-only install numba would otherwise refuse cache=True
CACHE = cache_for(__file__)

COARSE = 8


@njit(cache=CACHE)
def _seg_eval(x, y, p0x, p0y, cx, cy, th0, dth, h, u):
    """f(u) and f'(u) on one segment, u in [0, h] measured from its first vertex."""
    w = dth / h if h > 0.0 else 0.0
    a = th0 + w * u
    tx = np.cos(a)
    ty = np.sin(a)
    rx = x - (p0x + u * cx)
    ry = y - (p0y + u * cy)
    f = rx * tx + ry * ty
    # d/du of (r . t) = -c . t + w * (r . n), with n = (-ty, tx)
    fp = -(cx * tx + cy * ty) + w * (-rx * ty + ry * tx)
    return f, fp


@njit(cache=CACHE)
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
    return True, S[i] + u, -(x - px) * np.sin(ang) + (y - py) * np.cos(ang)


@njit(cache=CACHE)
def _project_one(P, S, TH, x, y):
    M = P.shape[0]
    # Coarse-to-fine nearest vertex. Every vertex has a coarse vertex within COARSE // 2
    # vertices along the path, so within that arc length of it: scanning around each coarse
    # vertex no further than that arc length from the best coarse distance finds the true
    # nearest vertex, even where the path passes close to itself.
    step = COARSE if M > 4 * COARSE else 1
    reach = 0.5 * (S[min(step, M - 1)] - S[0]) if step > 1 else 0.0
    bc = 1e300
    for k in range(0, M, step):
        dd = np.sqrt((P[k, 0] - x) ** 2 + (P[k, 1] - y) ** 2)
        if dd < bc:
            bc = dd
    best = 0
    bd = 1e300
    for k in range(0, M, step):
        dd = np.sqrt((P[k, 0] - x) ** 2 + (P[k, 1] - y) ** 2)
        if dd > bc + 2.0 * reach + 1e-9:
            continue
        for j in range(max(k - step, 0), min(k + step + 1, M)):
            dj = (P[j, 0] - x) ** 2 + (P[j, 1] - y) ** 2
            if dj < bd:
                bd = dj
                best = j
    # The foot point lies on a segment next to the nearest vertex; widen the search for
    # sharp curves, and keep the root closest to the path where several exist.
    for width in (1, 3, 8):
        lo = max(best - width, 0)
        hi = min(best + width, M - 1)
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
    tx = np.cos(TH[k])
    ty = np.sin(TH[k])
    rx = x - P[k, 0]
    ry = y - P[k, 1]
    return S[k] + rx * tx + ry * ty, -rx * ty + ry * tx


@njit(cache=CACHE)
def to_frenet(P, S, TH, xy):
    """(K, 2) Cartesian points -> (K,) s and (K,) d on the path."""
    K = xy.shape[0]
    s = np.empty(K)
    d = np.empty(K)
    for k in range(K):
        if np.isfinite(xy[k, 0]) and np.isfinite(xy[k, 1]):
            s[k], d[k] = _project_one(P, S, TH, xy[k, 0], xy[k, 1])
        else:
            s[k] = np.nan
            d[k] = np.nan
    return s, d


@njit(cache=CACHE)
def to_cartesian(P, S, TH, s, d):
    """(K,) s, d -> (K, 2) Cartesian points and (K,) path heading at s."""
    K = s.shape[0]
    M = P.shape[0]
    out = np.empty((K, 2))
    head = np.empty(K)
    for k in range(K):
        sk = s[k]
        if not (np.isfinite(sk) and np.isfinite(d[k])):
            out[k, 0] = np.nan
            out[k, 1] = np.nan
            head[k] = np.nan
            continue
        if sk <= S[0]:
            ang = TH[0]
            px = P[0, 0] + (sk - S[0]) * np.cos(ang)
            py = P[0, 1] + (sk - S[0]) * np.sin(ang)
        elif sk >= S[M - 1]:
            ang = TH[M - 1]
            px = P[M - 1, 0] + (sk - S[M - 1]) * np.cos(ang)
            py = P[M - 1, 1] + (sk - S[M - 1]) * np.sin(ang)
        else:
            i = np.searchsorted(S, sk, side="right") - 1
            if i >= M - 1:
                i = M - 2
            h = S[i + 1] - S[i]
            u = sk - S[i]
            px = P[i, 0] + u * (P[i + 1, 0] - P[i, 0]) / h
            py = P[i, 1] + u * (P[i + 1, 1] - P[i, 1]) / h
            ang = TH[i] + (TH[i + 1] - TH[i]) * (u / h)
        out[k, 0] = px - d[k] * np.sin(ang)
        out[k, 1] = py + d[k] * np.cos(ang)
        head[k] = ang
    return out, head


@njit(cache=CACHE)
def subsequence_dtw(q, r):
    """Open-begin, open-end, asymmetric DTW of a query q (n, 2) against a reference r (m, 2).

    Each query point (a history sample) is matched to one reference point (a path vertex),
    the matched indices never decrease, and the reference may skip vertices. So the query
    can align with any part of the reference, the cost does not depend on how densely the
    path is sampled, and a vehicle driving the path backwards is penalised. Returns the
    mean Euclidean distance along the best alignment.
    """
    n = q.shape[0]
    m = r.shape[0]
    prev = np.empty(m)
    cur = np.empty(m)
    for j in range(m):
        prev[j] = np.sqrt((q[0, 0] - r[j, 0]) ** 2 + (q[0, 1] - r[j, 1]) ** 2)
    for i in range(1, n):
        running = np.inf
        for j in range(m):
            if prev[j] < running:
                running = prev[j]
            cur[j] = np.sqrt((q[i, 0] - r[j, 0]) ** 2 + (q[i, 1] - r[j, 1]) ** 2) + running
        for j in range(m):
            prev[j] = cur[j]
    out = prev[0]
    for j in range(1, m):
        if prev[j] < out:
            out = prev[j]
    return out / n


@njit(cache=CACHE)
def project_all(P, S, TH, off, xy):
    """(K, 2) points -> s and d (R, K) on each of R paths packed end to end (``off`` (R + 1,)
    delimits path r's vertices): one call instead of R, for the route posterior."""
    R = off.shape[0] - 1
    K = xy.shape[0]
    s = np.empty((R, K))
    d = np.empty((R, K))
    for r in range(R):
        a, b = off[r], off[r + 1]
        sr, dr = to_frenet(P[a:b], S[a:b], TH[a:b], xy)
        s[r] = sr
        d[r] = dr
    return s, d


@njit(cache=CACHE)
def windowed_dtw_all(P, S, TH, off, q, cand, margin):
    """DTW of the query q (n, 2) against each candidate path's vertices within ``margin`` of
    the query's arc-length span; inf elsewhere (as :func:`~particlepred.geometry.
    route_posterior.dtw_distances`, which calls it)."""
    R = off.shape[0] - 1
    out = np.full(R, np.inf)
    for r in range(R):
        if not cand[r]:
            continue
        a, b = off[r], off[r + 1]
        Sr = S[a:b]
        sq, _ = to_frenet(P[a:b], Sr, TH[a:b], q)
        lo = np.searchsorted(Sr, sq.min() - margin)
        hi = np.searchsorted(Sr, sq.max() + margin)
        i0 = max(lo - 1, 0)
        i1 = min(hi + 1, b - a)
        if i1 - i0 >= 2:
            ref = P[a + i0:a + i1].copy()
        else:
            ref = np.empty((2, 2))
            if sq.max() < 0:
                ref[0] = P[a]
                ref[1] = P[b - 1]
            else:
                ref[0] = P[b - 2]
                ref[1] = P[b - 1]
        out[r] = subsequence_dtw(q, ref)
    return out
