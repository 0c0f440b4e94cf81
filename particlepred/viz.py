"""matplotlib figures. The backend is Agg: figures are written to files, never shown."""

from __future__ import annotations

import numpy as np

from particlepred._atomic import atomic_path


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path):
    """Write ``fig`` to ``path`` atomically (temp file, then rename), then close it."""
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=130, bbox_inches="tight")
    finally:
        _plt().close(fig)


def draw_map(ax, lanelet_map):
    """Lanelet boundaries in light grey."""
    for ll in lanelet_map.laneletLayer:
        for bound in (ll.leftBound, ll.rightBound):
            pts = np.array([[p.x, p.y] for p in bound])
            ax.plot(pts[:, 0], pts[:, 1], color="0.8", lw=0.6, zorder=1)


def _circles(ax, xy, psi, length, width, color):
    from matplotlib.patches import Circle

    from particlepred.geometry.footprint import circle_centres, circle_radius

    r = float(circle_radius(length, width))
    for c in circle_centres(np.asarray(xy), np.asarray(psi), length):
        ax.add_patch(Circle(c, r, fill=False, ec=color, lw=1.0, zorder=4))


def plot_roundabout_scene(lanelet_map, routeset, scenes=None, window=0, title=None):
    """The roundabout with every reference path, and one window of a scene set.

    Parameters
    ----------
    lanelet_map : lanelet2.core.LaneletMap or None
    routeset : RouteSet
    scenes : SceneSet, optional
    window : int
        Which window to draw: ego (red) and pred (green) history solid, future dashed,
        three-circle footprints at t0, the cross point, surrounding vehicles in grey.

    Returns
    -------
    matplotlib.figure.Figure
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 8))
    if lanelet_map is not None:
        draw_map(ax, lanelet_map)
    cmap = plt.get_cmap("tab20")
    for i, p in enumerate(routeset.paths):
        ax.plot(p.xy[:, 0], p.xy[:, 1], color=cmap(i % 20), lw=0.8, alpha=0.6, zorder=2)
    if scenes is not None and scenes.n_windows:
        a = scenes.arrays
        H = scenes.n_hist
        for role, color in (("ego", "tab:red"), ("pred", "tab:green")):
            xy = a[f"{role}_xy"][window]
            path = routeset.paths[int(a[f"{role}_route"][window])]
            ax.plot(path.xy[:, 0], path.xy[:, 1], color=color, lw=2.0, alpha=0.35, zorder=3)
            ax.plot(xy[:H, 0], xy[:H, 1], "-o", color=color, ms=3, zorder=5, label=f"{role} history")
            ax.plot(xy[H - 1 :, 0], xy[H - 1 :, 1], "--", color=color, lw=1.5, zorder=5, label=f"{role} future")
            L, W = a[f"{role}_dims"][window]
            _circles(ax, xy[H - 1], a[f"{role}_psi"][window, H - 1], L, W, color)
        for k in range(a["surr_xy"].shape[1]):
            sxy = a["surr_xy"][window, k]
            if np.isfinite(sxy[-1]).all():
                ax.plot(sxy[:, 0], sxy[:, 1], "-", color="0.4", lw=1.0, zorder=4)
                _circles(ax, sxy[-1], a["surr_psi"][window, k, -1], *a["surr_dims"][window, k], "0.4")
        cx, cy = a["cross_xy"][window]
        ax.plot(cx, cy, "*", color="magenta", ms=14, zorder=6, label="cross point")
        ax.legend(loc="upper right", fontsize=8)
        centre = a["cross_xy"][window]
        ax.set_xlim(centre[0] - 45, centre[0] + 45)
        ax.set_ylim(centre[1] - 45, centre[1] + 45)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"{routeset.scenario}: {len(routeset)} reference paths")
    return fig


def plot_samples(routeset, scenes, samples, windows, n_show=20, title=""):
    """A grid of windows with CVAE samples (thin), history (solid) and the truth (dashed).

    ``samples`` is the output of :meth:`particlepred.learning.predictor.CVAEPredictor.sample`.
    """
    plt = _plt()
    n = len(windows)
    cols = min(n, 3)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 5 * rows), squeeze=False)
    a, H = scenes.arrays, scenes.n_hist
    F = samples["xy"].shape[3]
    for ax, w in zip(axes.ravel(), windows):
        for j, (role, color) in enumerate((("pred", "tab:green"), ("ego", "tab:red"))):
            path = routeset.paths[int(samples["routes"][w, j])]
            ax.plot(path.xy[:, 0], path.xy[:, 1], color=color, lw=1.0, alpha=0.3)
            for k in range(min(n_show, samples["xy"].shape[1])):
                ax.plot(samples["xy"][w, k, j, :, 0], samples["xy"][w, k, j, :, 1], color=color, lw=0.5, alpha=0.35)
            xy = a[f"{role}_xy"][w]
            ax.plot(xy[:H, 0], xy[:H, 1], "-o", color=color, ms=2.5, label=f"{role} history")
            ax.plot(xy[H - 1 : H + F, 0], xy[H - 1 : H + F, 1], "k--", lw=1.2)
        c = a["cross_xy"][w]
        ax.plot(*c, "*", color="magenta", ms=10)
        ax.set_xlim(c[0] - 30, c[0] + 30)
        ax.set_ylim(c[1] - 30, c[1] + 30)
        ax.set_aspect("equal")
        ax.set_title(f"{scenes.meta['files'][a['file'][w]]} ego {a['ego_id'][w]} pred {a['pred_id'][w]}", fontsize=9)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=7, loc="upper right")
    fig.suptitle(title or "CVAE samples (thin), truth (dashed)")
    return fig


def plot_cost_check(scenes, examples):
    """Like the paper's Fig. 8: the MPC optimum, the recorded (rational) future and a colliding
    (irrational) one for a few windows, each labelled with its cost C."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(examples), figsize=(5 * len(examples), 5), squeeze=False)
    a, H = scenes.arrays, scenes.n_hist
    for ax, ex in zip(axes[0], examples):
        w = ex["window"]
        F = len(ex["optimum"])
        ax.plot(*a["ego_xy"][w, : H + F].T, "-", color="tab:red", lw=1.5, label="ego (plan = recorded)")
        ax.plot(*a["pred_xy"][w, :H].T, "-o", color="0.3", ms=2.5, label="pred history")
        for xy, color, name, c in ((ex["optimum"], "tab:blue", "optimal", ex["optimum_cost"]),
                                   (a["pred_xy"][w, H : H + F], "tab:green", "recorded (rational)", ex["truth_cost"]),
                                   (ex["colliding"], "tab:orange", "colliding (irrational)", ex["colliding_cost"])):
            ax.plot(*np.vstack([a["pred_xy"][w, H - 1], xy]).T, "-", color=color, lw=2, label=f"{name}: C = {c:.2f}")
        c = a["pred_xy"][w, H - 1]
        ax.set_xlim(c[0] - 20, c[0] + 20)
        ax.set_ylim(c[1] - 20, c[1] + 20)
        ax.set_aspect("equal")
        ax.legend(fontsize=7)
    fig.suptitle("IRL cost of optimal, rational and irrational futures of the pred")
    return fig


def plot_rho_history(steps, rho_grid=None, posteriors=None, title=""):
    """ρ = P(rational) along a stream: the propensity's mean and 90 % interval over its grid
    posterior (grey image), the current mode's probability, and (closed loop) green bands where
    the observation was drawn from the rational hypothesis."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4))
    t = np.array([s["t"] for s in steps])
    if posteriors is not None and len(posteriors):
        P = np.array(posteriors).T
        ax.imshow(P, origin="lower", aspect="auto", cmap="Greys", extent=[t[0] - 0.1, t[-1] + 0.1, 0, 1], alpha=0.6)
    lo = [s["rho_ci90"][0] for s in steps]
    hi = [s["rho_ci90"][1] for s in steps]
    ax.fill_between(t, lo, hi, color="tab:blue", alpha=0.2, label="90 % credible interval")
    ax.plot(t, [s["rho_mean"] for s in steps], "-o", color="tab:blue", ms=3, label="propensity ρ, posterior mean")
    if all("p_rational_now" in s for s in steps):
        ax.plot(t, [s["p_rational_now"] for s in steps], "-", color="tab:orange", lw=1.5,
                label="current mode, P(rational now)")
    if any(s.get("follows") for s in steps):
        for s in steps:
            if s.get("follows") == "rational":
                ax.axvspan(s["t"] - 0.1, s["t"] + 0.1, color="tab:green", alpha=0.08, lw=0)
    return _rho_axes(fig, ax, title or "posterior of ρ, r = ρ / (1 − ρ)")


def _rho_axes(fig, ax, title):
    """The axes, legend and title every ρ figure shares."""
    ax.set_ylim(0, 1)
    ax.set_xlabel("time in the stream [s]")
    ax.set_ylabel("ρ = P(rational)")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(title)
    return fig


def plot_rho(recorder, title=""):
    """The ρ posterior along a stream, from a :class:`~particlepred.smc.recorder.Recorder`.

    The propensity's posterior mean and 90 % credible interval over time (``rho_mean``,
    ``rho_ci90``), the current mode's probability (``p_rational_now``), and the grid posterior
    p(ρ) as a grey image behind them (``rho_posterior``); each drawn where the recorder holds it
    (``rho_mean`` is required).

    Parameters
    ----------
    recorder : Recorder
        At least two steps recorded.
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    ValueError
        The recorder does not record ``rho_mean``, or holds fewer than two steps.

    Examples
    --------
    >>> from particlepred.smc.recorder import Recorder
    >>> rec = Recorder(["rho_mean", "rho_ci90", "p_rational_now", "rho_posterior"])
    >>> grid = (np.arange(101) + 0.5) / 101
    >>> class Step:
    ...     def __init__(self, m):
    ...         self.rho_mean, self.rho_ci90, self.p_rational_now = m, (m - 0.1, m + 0.1), m
    ...         p = np.exp(-0.5 * ((grid - m) / 0.05) ** 2)
    ...         self.rho_posterior = p / p.sum()
    >>> for k, m in enumerate(np.linspace(0.5, 0.8, 10)):
    ...     rec.record(0.2 * k, Step(m))
    >>> fig = plot_rho(rec)
    >>> [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    ['90 % credible interval', 'propensity ρ, posterior mean', 'current mode, P(rational now)']
    >>> len(fig.axes[0].images)  # the grid posterior
    1
    >>> _plt().close(fig)
    """
    vals = recorder.values
    if "rho_mean" not in vals:
        raise ValueError("the recorder does not record rho_mean: Recorder([..., 'rho_mean', ...])")
    t = np.asarray(recorder.t, dtype=np.float64)
    if len(t) < 2:
        raise ValueError(f"the recorder holds {len(t)} step(s); plot_rho needs at least 2")
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4))
    if "rho_posterior" in vals and all(p is not None for p in vals["rho_posterior"]):
        P = np.array([np.asarray(p, dtype=np.float64) for p in vals["rho_posterior"]])
        if P.ndim == 2 and P.shape[1] > 1:  # a fixed r's one-point 'grid' says nothing an image would show
            # the grid's equal cells tile [0, 1] (cell k is [k / G, (k + 1) / G]); each column is one step
            half = 0.5 * np.median(np.diff(t)) if len(t) > 1 else 0.1
            ax.imshow(P.T, origin="lower", aspect="auto", cmap="Greys", extent=[t[0] - half, t[-1] + half, 0, 1],
                      alpha=0.6, interpolation="nearest")
    if "rho_ci90" in vals:
        ci = np.array(vals["rho_ci90"], dtype=np.float64)
        ax.fill_between(t, ci[:, 0], ci[:, 1], color="tab:blue", alpha=0.2, label="90 % credible interval")
    ax.plot(t, np.array(vals["rho_mean"], dtype=np.float64), "-o", color="tab:blue", ms=3,
            label="propensity ρ, posterior mean")
    if "p_rational_now" in vals:
        ax.plot(t, np.array(vals["p_rational_now"], dtype=np.float64), "-", color="tab:orange", lw=1.5,
                label="current mode, P(rational now)")
    return _rho_axes(fig, ax, title or "posterior of ρ along the stream")


def plot_ratio_sweep(result, title=""):
    """Collision rate of the resampled set against r (paper Fig. 6), with the pure-learning rate."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(result["r"], result["collision_rate"], "-o", ms=3, label="prediction filter (fixed r)")
    if result.get("collision_rate_learned") is not None:
        ax.axhline(result["collision_rate_learned"], color="tab:red", ls="--", lw=1, label="pure learning (CVAE)")
    ax.set_xlabel("r = N_opt / N_s")
    ax.set_ylabel("collision rate")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    ax.set_title(title or f"ratio sweep over {result['n_scenes']} scenes")
    return fig


def plot_corner_cases(result, title=""):
    """Pure-CVAE and filter collision rates for each constant ego speed."""
    plt = _plt()
    cases = result["cases"]
    x = np.arange(len(cases))
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.bar(x - 0.2, [c["collision_rate_cvae"] for c in cases], 0.4, label="pure CVAE", color="tab:red")
    ax.bar(x + 0.2, [c["collision_rate_filter"] for c in cases], 0.4, label=f"filter, r = {result['r'][0]:g}", color="tab:blue")
    ax.set_xticks(x, [f"{c['ego_speed']:g} m/s" + ("" if c["feasible"] else "\n(unavoidable)") for c in cases])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("collision rate against the ego plan")
    ax.legend(fontsize=8)
    sc = result["scene"]
    ax.set_title(title or f"corner cases: {sc['file']}, ego {sc['ego_id']}, pred {sc['pred_id']}")
    return fig


def plot_rho_study(result):
    """The ρ study: end-of-stream ρ over pairs as recorded against learned-model streams (the
    null), and against the recorded time gap at the cross point, by who went first."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    rows = result["pairs"]
    bins = np.linspace(0, 1, 26)
    a1.hist([r["recorded"]["rho_final"] for r in rows], bins=bins, alpha=0.6, label="recorded streams")
    a1.hist([r["learned"]["rho_final"] for r in rows], bins=bins, alpha=0.6, label="streams from the learned model (null)")
    a1.set_xlabel("ρ at the end of the stream (posterior mean)")
    a1.set_ylabel("pairs")
    a1.legend(fontsize=8)
    for yielded, c, lab in ((True, "tab:blue", "pred first (ego yielded)"), (False, "tab:red", "ego first")):
        sel = [r for r in rows if r["yielded"] == yielded]
        a2.scatter([r["time_gap_s"] for r in sel], [r["recorded"]["p_rational_mean"] for r in sel], s=10, c=c,
                   alpha=0.7, label=lab)
    a2.set_xlabel("t_ego − t_pred at the cross point [s]")
    a2.set_ylabel("mean P(rational now) along the stream")
    a2.set_ylim(0, 1)
    a2.legend(fontsize=8)
    fig.suptitle(f"the ρ study over {len(rows)} pairs")
    fig.tight_layout()
    return fig
