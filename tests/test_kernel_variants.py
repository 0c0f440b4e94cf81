"""The numba kernels compile once each (explicit signatures; a fresh install's cold start is
mostly their compilation), and the code that replaced numpy calls inside them gives numpy's
answers: bisection for ``np.searchsorted``, one Frenet kernel for single paths, route sets
and the DTW's candidates, the windowed DTW's Python loop.

All of it is about numba's just-in-time dispatchers: where the kernels compiled at install are in
use (particlepred._aot) this file is skipped here and ``tests/test_aot.py`` runs it in a child
process with ``PARTICLEPRED_AOT=0``."""

import numpy as np
import pytest
from numba.core import event
from numba.core.registry import CPUDispatcher

from particlepred import _aot
from particlepred.geometry import _kernels as G
from particlepred.planning import _kernels as K

pytestmark = pytest.mark.skipif(_aot.module() is not None,
                                reason="kernels compiled ahead of time: tests/test_aot.py runs this file just in time")


def _dispatchers():
    return {f"{m.__name__}.{name}": obj for m in (G, K) for name, obj in vars(m).items()
            if isinstance(obj, CPUDispatcher)}


class _Compiles(event.Listener):
    """Records the particlepred dispatchers numba compiles (or loads from its cache)."""

    def __init__(self):
        self.names = []

    def on_start(self, ev):
        func = ev.data["dispatcher"].py_func
        if func.__module__.startswith("particlepred"):
            self.names.append(f"{func.__module__}.{func.__qualname__} {ev.data['args']}")

    def on_end(self, ev):
        pass


def test_every_kernel_has_one_signature():
    found = _dispatchers()
    assert len(found) >= 10, sorted(found)
    many = {name: d.signatures for name, d in found.items() if len(d.signatures) != 1}
    assert not many, many


def test_the_first_filter_step_compiles_nothing():
    """Everything a step runs was compiled when the kernel modules were imported; a kernel
    without its signature, or a caller passing another layout, would compile here (or fail)."""
    from particlepred.resources import embedded_scenes
    from particlepred.smc.filter import PredictionFilter

    rs, sc = embedded_scenes()
    f = PredictionFilter.from_pretrained(n_particles=100, seed=0)
    seen = _Compiles()
    with event.install_listener("numba:compile", seen):
        f.step(sc, 0, ego_plan=sc.ego_xy[0, sc.n_hist:])
        f.step(sc, 1, ego_plan=sc.ego_xy[1, sc.n_hist:])
        path = rs.paths[0]
        xy = path.xy[::7] + 0.3
        path.to_frenet(xy)
        xy.setflags(write=False)
        path.to_frenet(xy)
        path.to_cartesian(np.linspace(-5.0, path.length + 5.0, 9), 1.5)  # a broadcast, read-only d
        rs.project(xy[:4])
    assert seen.names == []
    assert all(len(d.signatures) == 1 for d in _dispatchers().values())


def test_bisection_is_numpys_searchsorted():
    rng = np.random.default_rng(0)
    S = np.sort(np.round(rng.uniform(0.0, 10.0, 40), 1))  # ties included
    S.setflags(write=False)
    values = np.concatenate([S, rng.uniform(-1.0, 11.0, 200), [-np.inf, np.inf, np.nan, S[0], S[-1]]])
    right = [G._bisect_right(S, v) for v in values]
    np.testing.assert_array_equal(right, np.searchsorted(S, values, side="right"))
    seg = [K._segment(S, v) for v in values]
    np.testing.assert_array_equal(seg, np.clip(np.searchsorted(S, values) - 1, 0, len(S) - 2))


def test_one_frenet_kernel_for_a_path_and_a_route_set(ft_routes):
    rng = np.random.default_rng(1)
    xy = ft_routes.paths[3].xy[::25] + rng.normal(0.0, 2.0, (len(ft_routes.paths[3].xy[::25]), 2))
    xy[2] = np.nan
    s, d = ft_routes.project(xy)
    for r, path in enumerate(ft_routes.paths):
        sr, dr = path.to_frenet(xy)
        np.testing.assert_array_equal(s[r], sr)  # the same kernel, bit for bit
        np.testing.assert_array_equal(d[r], dr)
    ro = xy.copy()
    ro.setflags(write=False)
    np.testing.assert_array_equal(ft_routes.paths[0].to_frenet(ro)[0], ft_routes.paths[0].to_frenet(xy)[0])


def _windowed_reference(routeset, q, cand, margin):
    """The windowed DTW written out path by path with numpy."""
    out = np.full(len(routeset.paths), np.inf)
    for r, path in enumerate(routeset.paths):
        if not cand[r]:
            continue
        sq, _ = path.to_frenet(q)
        lo, hi = np.searchsorted(path.s, [sq.min() - margin, sq.max() + margin])
        i0, i1 = max(lo - 1, 0), min(hi + 1, len(path.s))
        ref = path.xy[i0:i1] if i1 - i0 >= 2 else np.array([path.xy[0] if sq.max() < 0 else path.xy[-2], path.xy[-1]])
        out[r] = G.subsequence_dtw(q, ref)
    return out


@pytest.mark.parametrize("margin", [5.0, 0.0, -1e4])  # -1e4: every window shrinks to two vertices
def test_windowed_dtw_is_the_path_by_path_definition(ft_routes, margin):
    rng = np.random.default_rng(2)
    P, S, TH, off = ft_routes.packed
    mask = np.zeros((len(ft_routes.paths), 2), bool)
    for trial in range(12):
        path = ft_routes.paths[trial % len(ft_routes.paths)]
        k = int(rng.integers(0, len(path.xy) - 20))
        q = path.xy[k:k + 20:2] + rng.normal(0.0, 0.5, (10, 2))
        if trial % 4 == 0:  # behind the path's start: the ends fallback's other branch
            q = path.xy[0] - 30.0 * np.array([np.cos(path.heading[0]), np.sin(path.heading[0])]) + q - q[0]
        mask[:, 0] = rng.random(len(ft_routes.paths)) < 0.5
        cand = mask[:, 0]  # a strided view, as a caller's mask may be
        got = G.windowed_dtw_all(P, S, TH, off, q, cand, margin)
        np.testing.assert_array_equal(got, _windowed_reference(ft_routes, q, cand, margin))
    assert np.all(np.isinf(G.windowed_dtw_all(P, S, TH, off, q, np.zeros(len(ft_routes.paths), bool), margin)))


def test_interaction_values_default_and_strided_input():
    S = np.linspace(0.0, 50.0, 101)
    P = np.column_stack([S, np.zeros_like(S)])
    TH = np.zeros_like(S)
    ego = np.stack([np.column_stack([np.full(3, 10.0 + t), [-1.5, 0.0, 1.5]]) for t in range(5)])
    offsets = np.array([-1.5, 0.0, 1.5])
    s = np.tile(np.linspace(8.0, 14.0, 5), (4, 1)) + np.arange(4.0)[:, None]
    d = np.zeros_like(s) + 1.0
    full = K.interaction_values(s, d, S, P, TH, offsets, ego, 2.0, 1.0)
    np.testing.assert_array_equal(full, K.interaction_values(s, d, S, P, TH, offsets, ego, 2.0, 1.0, -1.0))
    wide = np.repeat(s, 2, axis=1)[:, ::2]  # not C-contiguous
    np.testing.assert_array_equal(K.interaction_values(wide, d, S, P, TH, offsets, ego, 2.0, 1.0), full)
    phi, _, _ = K.interaction_derivs(s[0], d[0], S, P, TH, offsets, ego, 2.0, 1.0)
    np.testing.assert_allclose(phi.sum(0), full[0], rtol=1e-12)
