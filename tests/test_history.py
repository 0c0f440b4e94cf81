"""PairHistory: the input a prediction needs, and no more; no prediction reads the fields only a
recorded window has."""

import numpy as np
import pytest

from particlepred.resources import embedded_scenes
from particlepred.scenes.history import PairHistory
from particlepred.smc.filter import PredictionFilter


def _history(sc, w):
    a, H = sc.arrays, sc.n_hist
    kw = {f"{r}_{k}": a[f"{r}_{k}"][w, :H] for r in ("ego", "pred") for k in ("xy", "v", "psi")}
    return PairHistory(t=0.1 * a["t0"][w], ego_dims=a["ego_dims"][w], pred_dims=a["pred_dims"][w],
                       surr_xy=a["surr_xy"][w], surr_psi=a["surr_psi"][w], surr_dims=a["surr_dims"][w],
                       ego_id=int(a["ego_id"][w]), pred_id=int(a["pred_id"][w]), **kw)


def test_a_history_predicts_exactly_as_the_recorded_window_it_came_from():
    """The recorded window carries its future, true routes, cross point and arrival times; the
    history carries none of them, and every output of a stream of steps is bitwise the same."""
    rs, sc = embedded_scenes()
    pair = sc.pair_keys()[0]
    ws = sc.pair_windows(pair)[:4]
    a, H = sc.arrays, sc.n_hist
    f1 = PredictionFilter.from_pretrained(n_particles=200, seed=3)
    f2 = PredictionFilter.from_pretrained(n_particles=200, seed=3)
    for w in ws:
        plan = a["ego_xy"][w, H : H + 5]
        r1, r2 = f1.step(sc, w, ego_plan=plan), f2.step_history(_history(sc, w), ego_plan=plan)
        for k in ("pred_xy", "pred_sd", "weights", "route_probs", "rho_posterior"):
            np.testing.assert_array_equal(getattr(r1, k), getattr(r2, k), err_msg=k)
        assert (r1.rho_mean, r1.n_s, r1.n_opt) == (r2.rho_mean, r2.n_s, r2.n_opt)
        np.testing.assert_array_equal(r1.log_l, r2.log_l)  # NaN where nothing was scored yet


def test_a_history_copies_and_checks_its_inputs():
    rs, sc = embedded_scenes()
    h = _history(sc, 0)
    assert h.n_hist == sc.n_hist and h.to_scenes().n_windows == 1
    assert h.to_scenes(n_surr=2).arrays["surr_xy"].shape == (1, 2, sc.n_hist, 2)
    src = sc.arrays["pred_xy"][0, : sc.n_hist].copy()
    kw = dict(t=0.0, ego_xy=src, pred_xy=src, ego_v=np.zeros_like(src), pred_v=np.zeros_like(src),
              ego_psi=np.zeros(len(src)), pred_psi=np.zeros(len(src)), ego_dims=[4.0, 2.0], pred_dims=[4.0, 2.0])
    h = PairHistory(**kw)
    src[0] = 1e9
    assert h.pred_xy[0, 0] != 1e9  # a copy, not a view
    for bad, match in ((dict(pred_xy=src[:3]), "pred_xy must have shape"), (dict(ego_psi=np.full(len(src), np.nan)), "finite"),
                       (dict(pred_dims=[4.0, 0.0]), "> 0"), (dict(ego_pos_std=-1.0), ">= 0"), (dict(dt=0.0), "dt"),
                       (dict(surr_xy=np.zeros((2, 3, 2))), "surr_xy")):
        with pytest.raises(ValueError, match=match):
            PairHistory(**{**kw, **bad})
