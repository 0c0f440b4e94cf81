"""Artifacts that do not belong together are refused in the API, in one line, before any step."""

import copy

import pytest

from particlepred.errors import DataError
from particlepred.geometry.routeset import RouteSet
from particlepred.learning.predictor import CVAEPredictor
from particlepred.planning.costmodel import CostModel
from particlepred.resources import models_dir, routeset_path
from particlepred.smc.filter import PredictionFilter


@pytest.fixture(scope="module")
def parts():
    return (CVAEPredictor.load(models_dir() / "cvae-ft-1s"), CostModel.load(models_dir() / "irl-ft" / "cost.json"),
            RouteSet.load(routeset_path("DR_USA_Roundabout_FT")))


def test_the_sr_route_set_under_the_ft_model_is_refused(parts):
    pred, cost, _ = parts
    sr = RouteSet.load(routeset_path("DR_USA_Roundabout_SR"))
    with pytest.raises(DataError) as err:
        PredictionFilter(pred, cost, sr, n_particles=50)
    msg = str(err.value)
    assert "\n" not in msg and "'DR_USA_Roundabout_SR'" in msg and "'DR_USA_Roundabout_FT'" in msg


def test_a_cost_of_another_scenario_or_time_step_is_refused(parts):
    pred, cost, rs = parts
    other = copy.deepcopy(cost)
    other.meta["scenario"] = "DR_CHN_Roundabout_LN"
    with pytest.raises(DataError, match="the cost is for 'DR_CHN_Roundabout_LN'"):
        PredictionFilter(pred, other, rs, n_particles=50)
    slow = copy.deepcopy(cost)
    slow.dt = 0.1
    with pytest.raises(DataError, match="time steps differ"):
        PredictionFilter(pred, slow, rs, n_particles=50)


def test_the_3s_cost_under_the_1s_model_is_refused(parts):
    pred, _, rs = parts
    with pytest.raises(DataError, match="the cost plans 15 steps, the CVAE predicts 5"):
        PredictionFilter(pred, CostModel.load(models_dir() / "irl-ft-3s" / "cost.json"), rs, n_particles=50)


def test_matching_artifacts_pass(parts):
    pred, cost, rs = parts
    assert PredictionFilter(pred, cost, rs, n_particles=50).model.predictor is pred


def test_the_time_step_comes_from_the_model(parts):
    """The stream's grid and the regime's switching follow the model's own step, not a constant."""
    import dataclasses

    from particlepred.smc.stream import ObservationBuffer

    pred, cost, rs = parts
    fast_pred, fast_cost = copy.deepcopy(pred), copy.deepcopy(cost)
    fast_pred.kf = tuple(dataclasses.replace(k, dt=0.1) for k in pred.kf)
    fast_cost.dt = 0.1
    f = PredictionFilter(fast_pred, fast_cost, rs, n_particles=50).track(1, 2)
    assert f.dt == 0.1 and f.buffer.dt == 0.1 and f.ratio.dt == 0.1
    assert f.buffer.grid(1.0).round(6).tolist() == [0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
    with pytest.raises(ValueError, match="grid steps 0.2 s, the model 0.1 s"):
        f.track(1, 2, buffer=ObservationBuffer())
    assert PredictionFilter(pred, cost, rs, n_particles=50).track(1, 2).buffer.dt == 0.2


def test_the_plan_tolerance_comes_from_the_regime_settings(parts):
    """The fitted keep_tol_m of each horizon's settings is the filter's default (and an explicit
    value wins)."""
    import json

    from particlepred.smc.regime import settings_path

    pred, cost, rs = parts
    shipped = json.loads(settings_path(pred.n_future).read_text())["keep_tol_m"]
    assert PredictionFilter(pred, cost, rs, n_particles=50).model.keep_tol_m == shipped == 0.5
    assert PredictionFilter(pred, cost, rs, n_particles=50, keep_tol_m=0.3).model.keep_tol_m == 0.3
    three = PredictionFilter.from_pretrained(horizon=3.0, n_particles=50)
    assert three.model.keep_tol_m == json.loads(settings_path(15).read_text())["keep_tol_m"] == 1.0
