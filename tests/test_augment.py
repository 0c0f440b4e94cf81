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


def test_tracked_windows_record_the_std_the_tracker_reports_and_concat_keeps_it(scenes, tmp_path):
    """The tracked copy carries each window's reported position std (the steady-state
    tracker's own); a clean set concatenated with it reads 0; save/load keeps the key."""
    from particlepred.learning.augment import _steady_state, tracker_pos_std
    from particlepred.scenes.dataset import pos_std

    t = tracked_histories(scenes, 0.1, np.random.default_rng(0), exact=True)
    want = np.sqrt(_steady_state(0.1)[2][0, 0])
    np.testing.assert_allclose(pos_std(t, "pred"), want)
    assert float(tracker_pos_std(np.array([0.0]))[0]) == 0.0
    both = SceneSet.concat([scenes, t])
    np.testing.assert_array_equal(pos_std(both, "ego")[: scenes.n_windows], 0.0)
    np.testing.assert_allclose(pos_std(both, "ego")[scenes.n_windows :], want)
    both.save(tmp_path / "s.npz")
    np.testing.assert_array_equal(pos_std(SceneSet.load(tmp_path / "s.npz"), "ego"), pos_std(both, "ego"))
    assert not pos_std(scenes, "pred").any()  # the recordings are clean


def test_a_noise_prior_takes_each_window_s_level_and_adds_it_as_an_input(scenes, ft_routes):
    from particlepred.kinematics import KFConfig, kf_ca
    from particlepred.learning.features import NoisePrior, build_batch

    clean, noisy = KFConfig(q=30.0, r=0.005), KFConfig(q=0.3, r=0.2)
    prior = NoisePrior((0.0, 0.09), ((clean, noisy), (clean, noisy)))
    np.testing.assert_array_equal(prior.index(np.array([0.0, 0.004, 0.05, 0.2])), [0, 0, 1, 1])
    assert NoisePrior.from_dict(prior.as_dict()) == prior
    t = SceneSet.concat([scenes, tracked_histories(scenes, 0.1, np.random.default_rng(0), exact=True)])
    b0 = build_batch(t, ft_routes, (clean, clean), n_future=5, targets=False)
    b1 = build_batch(t, ft_routes, (clean, clean), n_future=5, targets=False, noise=prior)
    assert b1.x.shape[1] == b0.x.shape[1] + 2
    W, H = scenes.n_windows, scenes.n_hist
    np.testing.assert_array_equal(b1.prior_sd[:W], b0.prior_sd[:W])  # level 0: the clean KF
    assert not np.allclose(b1.prior_sd[W:], b0.prior_sd[W:])
    ref = kf_ca(t.pred_xy[W:, :H], t.pred_v[W:, 0], 5, noisy)  # the tracked half: the noisy KF
    got = b1.prior_sd[W:, 0]
    s, d = ft_routes.paths[int(b1.routes[W, 0])].to_frenet(ref[:1])
    np.testing.assert_allclose(got[0, :, 1], d[0], atol=1e-9)


def test_jittered_velocities_move_the_history_velocities_only(scenes):
    from particlepred.learning.augment import jittered_velocities

    j = jittered_velocities(scenes, 0.1, np.random.default_rng(0))
    H = scenes.n_hist
    for k, v in scenes.arrays.items():
        if k in ("ego_v", "pred_v"):
            np.testing.assert_array_equal(j.arrays[k][:, H:], v[:, H:])
            d = j.arrays[k][:, :H] - v[:, :H]
            assert 0.09 < np.std(d) < 0.11 and abs(np.mean(d)) < 0.01
        else:
            np.testing.assert_array_equal(j.arrays[k], v)
    np.testing.assert_array_equal(jittered_velocities(scenes, 0.1, np.random.default_rng(0)).pred_v, j.pred_v)
    with pytest.raises(ValueError, match="sigma_mps"):
        jittered_velocities(scenes, float("nan"), np.random.default_rng(0))
