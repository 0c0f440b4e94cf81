"""Training windows as a noisy tracker delivers them."""

import numpy as np
import pytest

from particlepred.learning.augment import tracked_histories
from particlepred.scenes.dataset import SceneSet


@pytest.fixture(scope="module")
def scenes(ft_files, ft_routes):
    from particlepred.scenes.build import build_scenes

    return build_scenes(ft_files[:1], ft_routes)


def test_histories_change_by_about_the_noise_and_futures_do_not(scenes):
    H = scenes.n_hist
    t = tracked_histories(scenes, 0.1, np.random.default_rng(0), exact=True)
    for role in ("ego", "pred"):
        np.testing.assert_array_equal(t.arrays[f"{role}_xy"][:, H:], scenes.arrays[f"{role}_xy"][:, H:])
        dev = np.hypot(*(t.arrays[f"{role}_xy"][:, :H] - scenes.arrays[f"{role}_xy"][:, :H]).transpose(2, 0, 1))
        assert 0.03 < np.median(dev) < 0.15  # filtered 10 cm noise: a few cm to a decimetre
        assert np.isfinite(t.arrays[f"{role}_v"][:, :H]).all()
    a = tracked_histories(scenes, 0.1, np.random.default_rng(3))
    b = tracked_histories(scenes, 0.1, np.random.default_rng(3))
    np.testing.assert_array_equal(a.pred_xy, b.pred_xy)


def test_zero_noise_leaves_the_windows_as_they_are(scenes):
    t = tracked_histories(scenes, 0.0, np.random.default_rng(0))
    for k in ("ego_xy", "pred_xy", "ego_v", "pred_v"):
        np.testing.assert_array_equal(t.arrays[k], scenes.arrays[k])
    with pytest.raises(ValueError, match="max_sigma_m"):
        tracked_histories(scenes, -0.1, np.random.default_rng(0))


def test_concat_keeps_every_window_and_refuses_other_recordings(scenes):
    both = SceneSet.concat([scenes, scenes])
    assert both.n_windows == 2 * scenes.n_windows
    np.testing.assert_array_equal(both.pred_xy[scenes.n_windows:], scenes.pred_xy)
    other = SceneSet(scenes.arrays, {**scenes.meta, "files": ["elsewhere"]})
    with pytest.raises(ValueError, match="different recordings"):
        SceneSet.concat([scenes, other])


def test_tracker_errors_match_its_steady_state_covariance(scenes):
    from particlepred.learning.augment import _steady_state

    H = scenes.n_hist
    t = tracked_histories(scenes, 0.1, np.random.default_rng(1), exact=True)
    _, _, P = _steady_state(0.1)
    e = (t.pred_xy[:, :H] - scenes.pred_xy[:, :H]).reshape(-1)
    ev = (t.pred_v[:, :H] - scenes.pred_v[:, :H]).reshape(-1)
    # model mismatch (real motion is not white-noise acceleration) may add a little
    assert 0.7 < e.std() / np.sqrt(P[0, 0]) < 1.5 and 0.7 < ev.std() / np.sqrt(P[1, 1]) < 1.5
    moving = np.hypot(*scenes.pred_v[:, H - 1].T) > 2.0
    dpsi = np.angle(np.exp(1j * (t.pred_psi[moving, H - 1] - scenes.pred_psi[moving, H - 1])))
    assert 0 < np.abs(dpsi).mean() < 0.3  # the heading now comes from the tracker's velocity


def test_a_vehicle_that_appears_inside_the_window_is_tracked_from_then_on():
    from particlepred.learning.augment import _track

    T = 6
    xy = np.stack([np.arange(T) * 1.0, np.zeros(T)], -1)[None].repeat(2, 0)
    xy[1, :2] = np.nan  # the second vehicle appears at step 2
    v = np.zeros((2, T, 2))
    v[..., 0] = 5.0
    out, vel = _track(xy, v, np.array([0.05, 0.05]), np.random.default_rng(0))
    assert np.isfinite(out[0]).all() and np.isnan(out[1, :2]).all() and np.isfinite(out[1, 2:]).all()
    assert np.abs(out[1, 2:] - xy[1, 2:]).max() < 0.5
