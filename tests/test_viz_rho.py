"""viz.plot_rho draws the ρ posterior a Recorder collected from a real stream."""

import numpy as np
import pytest

from particlepred.smc.filter import PredictionFilter
from particlepred.smc.recorder import Recorder

from test_smc import _recorded_stream


def test_plot_rho_draws_a_recorded_stream(tmp_path):
    from particlepred.viz import plot_rho, save_figure

    f = PredictionFilter.from_pretrained(n_particles=100, seed=0).track(60, 63)
    rec = Recorder(["rho_mean", "rho_ci90", "p_rational_now", "rho_posterior", "n_s"])
    for _, z in _recorded_stream(60, 63, 200)[:16]:
        r = f.update(z)
        if r is not None:
            rec.record(None, r)  # None: the step's own time
    n = len(rec.t)
    assert n >= 8 and np.allclose(np.diff(rec.t), 0.2)
    post = rec.to_numpy()["rho_posterior"]
    assert post.shape == (n, len(f.ratio.rho)) and np.allclose(post.sum(1), 1.0)
    assert not np.shares_memory(post, f.ratio.p)  # plain copies, never the filter's own arrays
    fig = plot_rho(rec, title="demo pair")
    ax = fig.axes[0]
    (img,) = ax.images
    assert img.get_array().shape == (len(f.ratio.rho), n)  # rho up, one column per step
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    np.testing.assert_allclose(lines["propensity ρ, posterior mean"].get_ydata(), rec.values["rho_mean"])
    np.testing.assert_allclose(lines["current mode, P(rational now)"].get_ydata(), rec.values["p_rational_now"])
    assert ax.get_title() == "demo pair"
    save_figure(fig, tmp_path / "rho.png")
    assert (tmp_path / "rho.png").stat().st_size > 1000


def test_plot_rho_needs_the_mean_and_two_steps():
    from particlepred.viz import plot_rho

    with pytest.raises(ValueError, match="rho_mean"):
        plot_rho(Recorder(["n_s"]))
    rec = Recorder(["rho_mean"])

    class R:
        rho_mean = 0.5

    rec.record(0.0, R())
    with pytest.raises(ValueError, match="at least 2"):
        plot_rho(rec)
    rec.record(0.2, R())
    fig = plot_rho(rec)  # the mean alone: no interval, no mode, no image
    assert len(fig.axes[0].get_lines()) == 1 and not fig.axes[0].images
