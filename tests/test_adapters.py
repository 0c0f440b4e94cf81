"""Observations and tracker adapters; the step recorder."""

import numpy as np
import pytest

from particlepred.adapters import Observation, from_filterpy_ca, from_interaction_row, to_filterpy_ca
from particlepred.kinematics import KFConfig, _kalman
from particlepred.smc.recorder import Recorder


def test_filterpy_round_trip():
    kf = _kalman(KFConfig())
    ob = Observation(1.0, 5, 1000.0, 990.0, 3.0, -4.0, 0.0, 4.6, 1.8, np.diag([0.04, 0.09]))
    to_filterpy_ca(ob, kf)
    back = from_filterpy_ca(kf, ob.t, ob.track_id, ob.length, ob.width)
    assert (back.x, back.y, back.vx, back.vy) == (ob.x, ob.y, ob.vx, ob.vy)
    np.testing.assert_array_equal(back.covariance, ob.covariance)
    assert back.heading == pytest.approx(np.arctan2(-4.0, 3.0))
    # after a filterpy predict the adapter reads the moved state
    kf.predict()
    moved = from_filterpy_ca(kf, 1.2, 5, 4.6, 1.8)
    assert moved.x == pytest.approx(1000.0 + 3.0 * 0.2) and moved.y == pytest.approx(990.0 - 4.0 * 0.2)


def test_wrong_filter_shape_is_refused():
    from filterpy.kalman import KalmanFilter

    with pytest.raises(ValueError, match="6-state"):
        from_filterpy_ca(KalmanFilter(dim_x=4, dim_z=2), 0.0, 1, 4.0, 2.0)


def test_interaction_row_matches_the_reader(ft_files):
    import csv

    from particlepred.io import read_tracks

    with open(ft_files[0]) as fh:
        row = next(csv.DictReader(fh))
    ob = from_interaction_row(row)
    tr = read_tracks(ft_files[0]).tracks[ob.track_id]
    assert ob.t == pytest.approx(tr.t[0]) and (ob.x, ob.y) == (tr.xy[0, 0], tr.xy[0, 1]) and ob.length == tr.length


@pytest.mark.parametrize("change, word", [({"x": float("nan")}, "x"), ({"width": 0.0}, "size"),
                                          ({"covariance": np.array([[1.0, 0.0], [0.0, -1.0]])}, "covariance")])
def test_odd_observations_are_described_not_raised(change, word):
    base = dict(t=0.0, track_id=1, x=0.0, y=0.0, vx=1.0, vy=0.0, heading=0.0, length=4.0, width=2.0)
    base.update(change)
    assert word in Observation(**base).problem()


def test_recorder_exports():
    class R:
        rho_mean, rho_ci90, n_s, p_rational_now = 0.3, (0.1, 0.6), 50, 0.9
        pred_xy = np.ones((4, 5, 2))
        rho_posterior = np.full(101, 1 / 101)

    rec = Recorder(["rho_mean", "rho_ci90", "n_s", "p_rational_now", "rho_posterior", "mean_prediction"])
    for k in range(3):
        rec.record(0.2 * k, R())
    out = rec.to_numpy()
    assert out["rho_ci90"].shape == (3, 2) and out["mean_prediction"].shape == (3, 5, 2)
    assert out["rho_posterior"].shape == (3, 101) and out["p_rational_now"].tolist() == [0.9] * 3
    with pytest.raises(ValueError, match="unknown"):
        Recorder(["nope"])
    import pandas as pd  # in the test extra; the library itself only needs it for to_pandas()

    df = rec.to_pandas()
    assert len(df) == 3 and "rho_ci90_1" in df.columns and isinstance(df, pd.DataFrame)
    assert df["n_s"].tolist() == [50, 50, 50]


def test_one_import_exposes_the_filter_without_loading_torch_or_numba():
    import subprocess
    import sys

    code = ("import sys, particlepred as pp; assert 'torch' not in sys.modules and 'numba' not in sys.modules; "
            "from particlepred.smc.filter import PredictionFilter; from particlepred.smc.regime import RegimePosterior; "
            "assert pp.PredictionFilter is PredictionFilter and pp.RegimePosterior is RegimePosterior; "
            "assert {'Observation', 'Recorder', 'FixedRatio', 'CostModel', 'StepResult'} <= set(pp.__all__)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0
    import particlepred as pp

    with pytest.raises(AttributeError, match="no attribute"):
        pp.not_a_name  # noqa: B018


def test_the_stream_window_carries_the_reported_position_std():
    """An Observation's covariance becomes the window's position std (the mean of
    sqrt(trace / 2) over the history); without covariances it is 0, as for the recordings."""
    from particlepred.adapters import Observation
    from particlepred.smc.stream import ObservationBuffer

    buf = ObservationBuffer()
    for k in range(6):
        for tid, cov in ((1, np.eye(2) * 0.01), (2, None)):
            buf.add(Observation(t=0.2 * k, track_id=tid, x=2.0 * k + 10 * tid, y=0.0, vx=10.0, vy=0.0, heading=0.0,
                                length=4.5, width=1.8, covariance=cov))
    w = buf.window(1, 2)
    assert abs(float(w.arrays["ego_pos_std"][0]) - 0.1) < 1e-12 and float(w.arrays["pred_pos_std"][0]) == 0.0


def test_the_stream_window_turns_a_heading_that_points_backwards():
    """A tracker whose heading for one vehicle is off by pi (as vehicle_tracks_032's track 83 is
    recorded): once 5 of its observations moving at >= 1 m/s point backwards, its windows'
    heading is turned to the direction of travel, and stays turned while it waits; a vehicle
    that reverses for a moment, or one seen moving too few times, keeps its reported heading."""
    from particlepred.adapters import Observation
    from particlepred.smc.stream import ObservationBuffer

    def ob(t, tid, x, y, vx, heading):
        return Observation(t=t, track_id=tid, x=x, y=y, vx=vx, vy=0.0, heading=heading, length=4.5, width=1.8)

    buf = ObservationBuffer()
    for k in range(6):
        buf.add(ob(0.2 * k, 1, -2.0 * k, 0.0, -10.0, 0.05))  # driving west, heading reported east
        buf.add(ob(0.2 * k, 2, 2.0 * k, 5.0, 10.0 if k != 3 else -2.0, 0.05))  # one reversing moment
    w = buf.window(1, 2).arrays
    np.testing.assert_allclose(np.cos(w["ego_psi"][0]), -np.cos(0.05), atol=1e-12)
    np.testing.assert_allclose(w["pred_psi"][0], 0.05, atol=1e-12)
    for k in range(6, 12):  # vehicle 1 waits: nothing moving to decide by, the decision stands
        buf.add(ob(0.2 * k, 1, -10.0, 0.0, 0.0, 0.05))
        buf.add(ob(0.2 * k, 2, 2.0 * k, 5.0, 10.0, 0.05))
    np.testing.assert_allclose(np.cos(buf.window(1, 2).arrays["ego_psi"][0]), -np.cos(0.05), atol=1e-12)
    few = ObservationBuffer()
    for k in range(6):  # moving backwards only in its first 4 observations: too few to decide
        few.add(ob(0.2 * k, 1, -0.5 * k, 0.0, -10.0 if k < 4 else 0.0, 0.05))
        few.add(ob(0.2 * k, 2, 2.0 * k, 5.0, 10.0, 0.05))
    np.testing.assert_allclose(few.window(1, 2).arrays["ego_psi"][0], 0.05, atol=1e-12)
    assert buf.yaw_turned(1) and not buf.yaw_turned(2) and not few.yaw_turned(1)


def test_the_buffer_forgets_tracks_it_no_longer_sees():
    """New surrounding ids all the time: the buffer holds only the recently seen ones."""
    from particlepred.adapters import Observation
    from particlepred.smc.stream import FORGET_S, ObservationBuffer

    buf = ObservationBuffer()
    for k in range(500):
        t = 0.2 * k
        for tid in (1, 2, 1000 + k):  # ego, pred, and a vehicle seen once
            assert buf.add(Observation(t=t, track_id=tid, x=float(tid % 50), y=0.2 * k, vx=1.0, vy=0.0, heading=0.0,
                                       length=4.5, width=1.8)) is None
    assert len(buf.tracks) <= 2 + FORGET_S / 0.2 + 1
    assert {1, 2} <= set(buf.tracks) and buf.window(1, 2) is not None


def test_stone_soup_tracks_become_observations_and_predictions_particle_states():
    """Real Stone Soup types: a track of GaussianStates with its metadata gives an Observation
    (position, velocity, the position block of covar, the size; a missing size is flagged), in
    the CV and the CA layouts; a result becomes one ParticleState per future step."""
    import datetime

    pytest.importorskip("stonesoup")
    from stonesoup.types.state import GaussianState
    from stonesoup.types.track import Track

    from particlepred.adapters.stonesoup import CA_MAPPING, observations, particle_states, to_seconds

    t0 = datetime.datetime(2024, 5, 1, 12, 0, 0)
    cv = Track(id="ego", states=[GaussianState([[1.0], [2.0], [3.0], [0.0]], np.diag([0.04, 1.0, 0.09, 1.0]), timestamp=t0)])
    cv.metadata.update(length=4.4, width=1.9)
    ca = Track(id="pred", states=[GaussianState([[5.0], [0.0], [0.0], [6.0], [0.1], [0.0]], np.eye(6) * 0.01,
                                                timestamp=t0 + datetime.timedelta(seconds=0.2))])
    flags = []
    with pytest.raises(ValueError, match="needs an explicit mapping"):
        observations({"p": ca})  # 6-D could be 3-D constant velocity: not guessed
    a, = observations({"e": cv}, flags=flags)
    b, = observations({"p": ca}, mapping=CA_MAPPING, flags=flags)
    assert (a.track_id, a.x, a.y, a.vx, a.length, a.width) == ("e", 1.0, 3.0, 2.0, 4.4, 1.9)
    np.testing.assert_allclose(a.covariance, np.diag([0.04, 0.09]))
    assert (b.x, b.y, b.vx, b.vy) == (5.0, 6.0, 0.0, 0.1) and b.t - a.t == pytest.approx(0.2)
    assert len(flags) == 2 and all("'p'" in f for f in flags)  # length and width assumed
    assert a.problem() is None and b.problem() is None and a.t == to_seconds(t0)
    assert observations([cv], timestamp=t0 - datetime.timedelta(seconds=1)) == []  # no state yet then

    class R:
        pred_xy = np.random.default_rng(0).normal(size=(50, 5, 2))

    ps = particle_states(R(), t0)
    assert len(ps) == 5 and ps[0].state_vector.shape == (2, 50) and ps[-1].timestamp == t0 + datetime.timedelta(seconds=1.0)
    np.testing.assert_allclose(np.asarray(ps[2].mean).ravel(), R.pred_xy[:, 2].mean(0))
