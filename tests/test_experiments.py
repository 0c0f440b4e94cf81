"""The paper's experiments: the corner-case construction, the sweep and the commands' JSON."""

import json

import numpy as np
import pytest

from particlepred.cli import main
from particlepred.experiments.corner import SPEEDS, constant_speed_ego, corner_candidates, feasibility
from particlepred.experiments.run import corner_cases, ratio_sweep
from particlepred.resources import data_dir, models_dir
from particlepred.smc.filter import PredictionFilter
from particlepred.smc.ratio import FixedRatio


@pytest.fixture(scope="module")
def setup(ft_files, ft_routes):
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.planning.irl import CostModel
    from particlepred.scenes.build import build_scenes

    scenes = build_scenes(ft_files, ft_routes)
    return (scenes, ft_routes, CVAEPredictor.load(models_dir() / "cvae-ft-1s"),
            CostModel.load(models_dir() / "irl-ft" / "cost.json"))


def test_constant_speed_ego_keeps_the_pred_and_the_ego_start(setup):
    scenes, rs, _, _ = setup
    for v in SPEEDS:
        one, plan = constant_speed_ego(scenes, 3, v, rs)
        a = one.arrays
        step = np.hypot(*np.diff(a["ego_xy"][0], axis=0).T)
        np.testing.assert_allclose(step, v * 0.2, atol=0.05)  # chords of a curved path are a bit shorter
        np.testing.assert_allclose(a["ego_xy"][0, 0], scenes.ego_xy[3, 0], atol=0.6)  # on its path near the start
        np.testing.assert_array_equal(a["pred_xy"], scenes.pred_xy[3:4])
        np.testing.assert_array_equal(plan, a["ego_xy"][0, scenes.n_hist:])
    with pytest.raises(ValueError, match="speed"):
        constant_speed_ego(scenes, 3, float("nan"), rs)


def test_candidates_follow_their_rule(setup):
    scenes, rs, _, _ = setup
    cands = corner_candidates(scenes, rs)
    assert len(cands) >= 4
    gaps = [abs(c.t_ego_at_mid - c.t_pred) for c in cands]
    assert gaps == sorted(gaps)
    for c in cands[:3]:
        assert 0 < c.t_pred <= 1.5
        for v in SPEEDS:
            assert feasibility(constant_speed_ego(scenes, c.window, v, rs)[0], v, rs).b_brakes_ok


def test_the_optimum_removes_collisions_with_a_parked_ego(setup):
    """The ego parked on the pred's path v·1 s + 3 m ahead (centre to centre). Keeping its
    speed, the pred's front reaches the ego's rear within 1 s (the half-lengths sum to about
    4.4 m); braking at 4 m/s² it stops 2 m shorter, clear of it. The CVAE (which sees the real
    ego history) drives the pred into it; the MPC optimum brakes, and from r = 1 the filter's
    set is safe."""
    scenes, rs, pred, cost = setup
    w = 3
    path = rs.paths[int(scenes.pred_route[w])]
    s_now = path.to_frenet(scenes.pred_xy[w, scenes.n_hist - 1:scenes.n_hist])[0][0]
    v = float(np.hypot(*scenes.pred_v[w, scenes.n_hist - 1]))
    xy, _ = path.to_cartesian(np.full(5, s_now + v * 1.0 + 3.0))
    rates = {}
    for r in (0.0, 0.5, 1.0, 2.0):
        f = PredictionFilter(pred, cost, rs, n_particles=300, ratio=FixedRatio(r), seed=1)
        st = f.step(scenes, w, xy)
        rates[r] = st.collision_rate
        learned = st.collision_rate_learned
    assert learned > 0.5  # the learned samples do collide
    assert rates[0.0] == pytest.approx(learned, abs=0.1)  # r = 0: the pure-learning rate
    assert rates[1.0] <= 0.05 and rates[2.0] <= 0.05
    # non-increasing within the rational draws' own spread (a few of them touch the parked car)
    assert all(a >= b - 0.02 for a, b in zip([rates[0.0], rates[0.5], rates[1.0]], [rates[0.5], rates[1.0], rates[2.0]]))


def test_sweep_is_seeded_and_equals_pure_learning_at_zero(setup):
    scenes, rs, pred, cost = setup
    kw = dict(r_grid=(0.0, 1.0), n_particles=200, seed=3, max_windows=2)
    a = ratio_sweep(scenes, rs, pred, cost, **kw)
    b = ratio_sweep(scenes, rs, pred, cost, **kw)
    assert a == b and a["n_scenes"] == 2 * len(SPEEDS) and len(a["collision_rate"]) == 2
    assert a["collision_rate"][0] == pytest.approx(a["collision_rate_learned"], abs=0.05)
    assert all(0.0 <= c <= 1.0 for c in a["collision_rate"])
    with pytest.raises(ValueError, match="ego"):
        ratio_sweep(scenes, rs, pred, cost, ego="fast", **kw)


def test_corner_cases_rank_beyond_the_candidates_is_refused(setup):
    scenes, rs, pred, cost = setup
    with pytest.raises(ValueError, match="qualify"):
        corner_cases(scenes, rs, pred, cost, rank=10_000, n_particles=50, all_candidates=False)


def test_ratio_sweep_and_corner_cases_json_contracts(tmp_path):
    js, png = tmp_path / "sweep.json", tmp_path / "sweep.png"
    rc = main(["ratio-sweep", "--data-dir", str(data_dir()), "--files", "033", "--n-particles", "100",
               "--max-windows", "1", "--json", str(js), "--figure", str(png)])
    assert rc == 0 and png.exists()
    out = json.loads(js.read_text())
    assert len(out["r"]) == len(out["collision_rate"]) == 21 and out["r"][0] == 0.0 and out["r"][-1] == 2.0
    assert out["n_scenes"] == len(SPEEDS)
    js, png = tmp_path / "corner.json", tmp_path / "corner.png"
    rc = main(["corner-cases", "--files", "034", "--n-particles", "100", "--one-scene", "--json", str(js),
               "--figure", str(png)])
    assert rc == 0 and png.exists()
    cases = json.loads(js.read_text())["cases"]
    assert [c["ego_speed"] for c in cases] == list(SPEEDS)
    for c in cases:
        assert {"ego_speed", "feasible", "collision_rate_cvae", "collision_rate_filter"} <= set(c)
        assert isinstance(c["feasible"], bool) and 0 <= c["collision_rate_filter"] <= 1


def test_experiment_commands_refuse_a_cost_of_another_horizon(tmp_path, capsys):
    rc = main(["corner-cases", "--files", "034", "--model", str(models_dir() / "cvae-ft-3s")])
    assert rc == 2 and "cost plans 1 s" in capsys.readouterr().err


def test_sweep_names_the_scene_where_the_cvae_collides_most(setup):
    scenes, rs, pred, cost = setup
    out = ratio_sweep(scenes, rs, pred, cost, r_grid=(0.0, 1.0), n_particles=200, seed=3, max_windows=2)
    h = out["hardest_scene"]
    assert h["ego_speed"] in SPEEDS and len(h["collision_rate"]) == 2
    assert h["collision_rate"][0] == pytest.approx(h["collision_rate_learned"], abs=0.05)


def test_real_cases_keep_the_windows_that_come_close(setup):
    from particlepred.experiments.run import real_cases

    scenes, rs, pred, cost = setup
    sub = scenes.take(np.arange(40))
    out = real_cases(sub, rs, pred, cost, r_values=(0.0, 1.0), gap_m=6.0, n_particles=100)
    assert 0 < out["n_cases"] == len(out["cases"]) and out["n_cases_cvae_collides"] <= out["n_cases"]
    for c in out["cases"]:
        assert c["recorded_gap_m"] < 6.0 and set(c["collision_rate_filter_by_r"]) == {"0", "1"}
        assert c["collision_rate_filter_by_r"]["0"] == pytest.approx(c["collision_rate_cvae"], abs=0.05)
    wider = real_cases(sub, rs, pred, cost, r_values=(0.0,), gap_m=12.0, n_particles=50)
    assert wider["n_cases"] >= out["n_cases"]


def test_recorded_ego_sweep_scores_the_set_against_the_recorded_future(setup):
    scenes, rs, pred, cost = setup
    out = ratio_sweep(scenes, rs, pred, cost, r_grid=(0.0, 2.0), ego="recorded", n_particles=200, max_windows=3)
    assert out["n_scenes"] == 3
    for key in ("ade_mean_prediction_m", "expected_ade_m"):
        assert len(out[key]) == 2 and all(0.0 < x < 5.0 for x in out[key])
    # the set's mean ADE is at least the ADE of its mean (Jensen: the norm is convex)
    assert all(e >= m - 1e-12 for e, m in zip(out["expected_ade_m"], out["ade_mean_prediction_m"]))
    assert "ade_mean_prediction_m" not in ratio_sweep(scenes, rs, pred, cost, r_grid=(0.0,), n_particles=50, max_windows=1)
