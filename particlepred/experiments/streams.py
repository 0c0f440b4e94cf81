"""Streams of one pair through the filter, as recorded or closed-loop, and the ρ study.

Closed loop (``follows`` other than ``"recorded"``): after the first window, the pred's next
observed position is drawn from the named hypothesis of the filter's own last prediction (the
rational density, or the learned samples' kernel density); the ego stays as recorded. With
``"switch"`` the hypothesis alternates every ``switch_every`` steps, starting rational. This
checks identifiability: a filter whose ρ cannot tell its own hypotheses apart cannot tell
drivers apart either.
"""

from __future__ import annotations

import numpy as np

from particlepred.geometry.heading import velocity_heading

FOLLOWS = ("recorded", "rational", "learned", "switch")


def hypothesis_at(follows, k, every):
    """Which hypothesis draws the observation assimilated at step k (k >= 1)."""
    if follows == "switch":
        return "rational" if ((k - 1) // every) % 2 == 0 else "learned"
    return follows


def draws(densities, hypothesis, n, rng):
    """n positions (n, 2) at the first predicted step drawn from the component ``hypothesis`` of
    a prediction's (rational, learned) densities: the rational mixture's own sampler (bounds
    applied), or a kernel of the learned density (a sample by its weight, plus the kernel's
    spread)."""
    rat, lrn = densities
    if hypothesis == "rational":
        draw = rat.sample(n, rng)
        return (draw[0] if isinstance(draw, tuple) else draw)[:, 0]
    k = rng.choice(len(lrn.weights), size=n, p=lrn.weights)
    return lrn.xy[k, 0] + lrn.bandwidth_m * rng.standard_normal((n, 2))


def draw_next(filt, hypothesis, rng):
    """The pred's next position drawn from the last prediction's component ``hypothesis``."""
    return draws(filt._previous, hypothesis, 1, rng)[0]


def separation(densities, n, rng, obs_cov=None, floor_m=0.0):
    """How well the next observation can tell the two hypotheses apart.

    For ``n`` draws of the next observed position from each hypothesis (:func:`draws`, plus
    observation noise of covariance floor² I + ``obs_cov``), the log-likelihood ratio
    log p_own − log p_other, each density scored as the filter scores an observation. Its mean
    is the evidence an observation drawn as the closed loop draws it brings on average (the
    Kullback–Leibler divergence where the sampler is the density scored; the rational sampler
    applies the bounds, which its density does not, so the mean can even be negative); its
    median is what a typical one brings. Where the two differ much, the evidence comes from rare
    draws in one density's tails. The closed loop (:func:`stream_pair`) draws without the
    observation noise; at the 1 mm floor the difference is nil.

    Returns
    -------
    dict
        ``{"rational": {...}, "learned": {...}}``, each with ``mean``, ``median``, ``q10``, ``q90``
        (nats) and ``p_own_wins`` (the share of draws whose own density is the higher).

    Examples
    --------
    >>> from particlepred.smc.densities import LearnedDensity, NullDensity
    >>> class Rat(NullDensity):  # a rational stand-in: a Gaussian 1 cm to the side
    ...     def sample(self, n, rng):
    ...         return super().sample(n, rng), None, 0.0
    >>> rat = Rat(np.array([[0.01, 0.0]]), np.array([0.005]))
    >>> lrn = LearnedDensity(np.zeros((1, 1, 2)), np.ones(1), 0.005)
    >>> out = separation((rat, lrn), 4000, np.random.default_rng(0))
    >>> round(out["rational"]["mean"], 1), round(out["learned"]["mean"], 1)  # KL = 0.01² / (2 · 0.005²)
    (2.0, 2.0)
    """
    S = floor_m**2 * np.eye(2) + (0.0 if obs_cov is None else np.asarray(obs_cov, dtype=np.float64))
    L = np.linalg.cholesky(S) if np.any(S) else np.zeros((2, 2))
    rat, lrn = densities
    out = {}
    for own in ("rational", "learned"):
        x = draws(densities, own, n, rng) + rng.standard_normal((n, 2)) @ L.T
        lr, ll = rat.logpdf_xy(0, x, S), lrn.logpdf_xy(0, x, S)
        r = lr - ll if own == "rational" else ll - lr
        q10, med, q90 = np.quantile(r, [0.1, 0.5, 0.9])
        out[own] = {"mean": float(r.mean()), "median": float(med), "q10": float(q10), "q90": float(q90),
                    "p_own_wins": float(np.mean(r > 0))}
    return out


def _with_history(one, hist, vel):
    """``one`` (a 1-window SceneSet copy) with the pred's history replaced by ``hist`` (H, 2)
    and its velocities by ``vel`` (H, 2)."""
    a = one.arrays
    a["pred_xy"][0, : len(hist)] = hist
    a["pred_v"][0, : len(vel)] = vel
    t = len(hist) - 1
    a["pred_psi"][0, t] = velocity_heading(vel[-1], a["pred_psi"][0, t], moving=0.2)
    return one


def stream_pair(filt, scenes, windows, follows="recorded", switch_every=10, rng=None, after_step=None):
    """Step ``filt`` along ``windows`` of one pair; returns (StepResults, who generated each
    step's observation (None for recorded ones)). ``after_step(filt, k)``, if given, is called
    after step k, while ``filt`` still holds that step's prediction."""
    if follows not in FOLLOWS:
        raise ValueError(f"follows must be one of {FOLLOWS}, got {follows!r}")
    rng = np.random.default_rng(0) if rng is None else rng
    H = scenes.n_hist
    dt = filt.predictor.kf[0].dt  # the model's step: a drawn point's velocity is its difference over it
    hist, vel, results, who = None, None, [], []
    for k, w in enumerate(windows):
        one = scenes.take(np.array([w]))
        h = None
        if follows != "recorded":
            if k:
                h = hypothesis_at(follows, k, switch_every)
                nxt = draw_next(filt, h, rng)
                # a drawn point's velocity is its backward difference; the recorded points that
                # are still in the history keep their reported velocities
                vel = np.concatenate([vel[1:], ((nxt - hist[-1]) / dt)[None]], 0)
                hist = np.concatenate([hist[1:], nxt[None]], 0)
                one = _with_history(one, hist, vel)
            else:
                hist = one.arrays["pred_xy"][0, :H].copy()
                vel = one.arrays["pred_v"][0, :H].copy()
        results.append(filt.step(one, 0, ego_plan=scenes.ego_xy[w, H : H + filt.predictor.n_future]))
        who.append(h)
        if after_step is not None:
            after_step(filt, k)
    return results, who


def rho_study(make_filter, scenes, follows=("recorded", "learned"), seed=0):
    """The end-of-stream ρ of every pair of ``scenes``, streamed as recorded and closed-loop.

    Parameters
    ----------
    make_filter : callable
        ``seed -> PredictionFilter`` (a fresh filter per pair and mode).
    follows : tuple of str
        The modes to run (``"learned"`` is the null: streams the learned model generates).

    Returns
    -------
    list of dict
        Per pair: file, ego and pred ids, ``n_steps``, ``yielded`` (the pred reaches the cross
        point first in the recording), ``time_gap_s`` (t_ego − t_pred at the cross point, first
        window), and per mode ``rho_final``, ``p_rational_mean``.
    """
    from particlepred.evaluation.filter_eval import pair_seed

    a = scenes.arrays
    out = []
    for pk in np.unique(scenes.pair_keys(), axis=0):
        ws = scenes.pair_windows(pk)
        w0 = ws[0]
        row = {"file": scenes.meta["files"][int(pk[0])], "ego_id": int(pk[1]), "pred_id": int(pk[2]),
               "n_steps": int(len(ws)), "yielded": bool(a["t_pred"][w0] < a["t_ego"][w0]),
               "time_gap_s": float(a["t_ego"][w0] - a["t_pred"][w0])}
        for mode in follows:
            s = pair_seed(seed, pk)
            res, _ = stream_pair(make_filter(s), scenes, ws, mode, rng=np.random.default_rng(s + 1))
            row[mode] = {"rho_final": float(res[-1].rho_mean),
                         "p_rational_mean": float(np.mean([r.p_rational_now for r in res]))}
        out.append(row)
    return out
