"""The fault battery: a real stream (the demo pair of the embedded recording, 10 Hz) with one
fault injected per case, fed through the public verbs update(z) then predict(). Each case keeps
streaming, never emits NaN, raises nothing but a library or argument error where a call is
refused (then the state is unchanged), and predicts again once good data returns."""

import dataclasses

import numpy as np
import pytest

from particlepred.smc.filter import PredictionFilter

from test_smc import _recorded_stream

EGO, PRED = 60, 63
N_TICKS = 45  # 4.5 s at 10 Hz: the history fills after 1 s, then about 17 model steps


@pytest.fixture(scope="module")
def clean():
    return _recorded_stream(EGO, PRED, 100)[:N_TICKS]


def _run(stream, fault=None, plan_at=None):
    """Stream ``stream`` (list of (t_ms, [Observation])) through a fresh filter; ``fault(k, z)``
    returns the (possibly altered) z of tick k. Returns the filter and the predictions."""
    f = PredictionFilter.from_pretrained(n_particles=100, seed=0).track(EGO, PRED)
    preds = []
    for k, (_, z) in enumerate(stream):
        z = fault(k, z) if fault else z
        f.update(z)
        p = f.predict()
        if p is not None:
            assert np.isfinite(p.pred_xy).all() and np.isfinite(p.rho_mean)
            preds.append((k, p))
    return f, preds


def _recovers(preds, after_tick):
    """Predictions resume after the fault: some made for times after the fault's last tick."""
    return any(k > after_tick + 12 for k, _ in preds)


def _drop(ticks, who=(EGO, PRED)):
    return lambda k, z: [o for o in z if not (k in ticks and o.track_id in who)]


def _edit(tick, who, **change):
    return lambda k, z: [dataclasses.replace(o, **change) if k == tick and o.track_id == who else o for o in z]


CASES = {
    "dropped 1 step": _drop({20}),
    "dropped 2 steps": _drop({20, 21, 22, 23}),
    "dropped 5 steps": _drop(set(range(20, 30))),
    "a vehicle missing from z": _drop({20, 21, 22}, who=(PRED,)),
    "duplicates": lambda k, z: z + z if k == 20 else z,
    "out of order": lambda k, z: list(reversed(z)),
    "an older time again": lambda k, z: z + [dataclasses.replace(o, t=o.t - 0.3) for o in z] if k == 20 else z,
    "NaN x": _edit(20, PRED, x=float("nan")),
    "inf vx": _edit(20, PRED, vx=float("inf")),
    "NaN heading": _edit(20, EGO, heading=float("nan")),
    "NaN time": _edit(20, PRED, t=float("nan")),
    "huge y": _edit(20, PRED, y=1e300),
    "size 0": _edit(20, PRED, length=0.0),
    "negative width": _edit(20, EGO, width=-1.0),
    "NaN covariance": _edit(20, PRED, covariance=np.full((2, 2), np.nan)),
    "non-PSD covariance": _edit(20, PRED, covariance=np.array([[1.0, 0.0], [0.0, -1.0]])),
    "a 1 km one-step jump": _edit(20, PRED, x=1e3 + 1e3),
    "one Observation per call": None,  # below
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_a_fault_is_survived_and_the_stream_recovers(clean, name):
    if name == "one Observation per call":
        f = PredictionFilter.from_pretrained(n_particles=100, seed=0).track(EGO, PRED)
        n = 0
        for _, z in clean:
            for ob in z:
                f.update(ob)  # a single Observation, not a list
            p = f.predict()
            n += p is not None
            assert p is None or np.isfinite(p.pred_xy).all()
        assert n > 20
        return
    f, preds = _run(clean, CASES[name])
    assert preds and _recovers(preds, 29), f"{name}: no prediction after the fault"


def test_a_jump_of_a_kilometre_is_not_assimilated(clean):
    """A one-step jump no car can make is flagged and dropped: the set stays near the road."""
    f, preds = _run(clean, _edit(20, PRED, x=clean[20][1][1].x + 1000.0 if clean[20][1][1].track_id == PRED
                                 else clean[20][1][0].x + 1000.0))
    assert any("implausible" in m for m in f.flags)
    truth = np.array([[o.x, o.y] for _, z in clean for o in z if o.track_id == PRED])
    for k, p in preds:
        assert np.hypot(*(p.pred_xy.mean(0)[0] - truth[min(k, len(truth) - 1)])).max() < 50.0


@pytest.mark.parametrize("plan", ["misshapen", "nan", "far"])
def test_a_bad_plan_is_refused_or_flagged_and_changes_nothing(clean, plan):
    f, _ = _run(clean[:25])
    before = f.last
    bad = {"misshapen": np.zeros((3, 2)), "nan": np.full((5, 2), np.nan),
           "far": np.full((5, 2), 1e3) + before.pred_xy.mean(0)}[plan]
    if plan == "misshapen":
        with pytest.raises(ValueError, match="ego_plan"):
            f.predict(bad)
        assert f.last is before
    else:
        p = f.predict(bad)
        assert np.isfinite(p.pred_xy).all()
        assert plan != "nan" or any("NaN" in m for m in f.flags)


def test_a_track_id_that_switches_mid_stream_restarts_that_vehicle(clean):
    """The tracker renumbers the pred: the filter, still tracking the old id, stops predicting
    for it (no NaN, no crash); tracking the new id starts a stream that predicts."""
    relabel = lambda k, z: [dataclasses.replace(o, track_id="pred-b") if k >= 20 and o.track_id == PRED else o for o in z]  # noqa: E731
    f, preds = _run(clean, relabel)
    t_switch = clean[20][0] / 1000.0
    # the old id went quiet: the last set stands, and its time says how old it is
    assert preds and max(p.t for _, p in preds) < t_switch + 1e-6
    f.track(EGO, "pred-b")
    n = 0
    for k, (_, z) in enumerate(clean):
        if k >= 20:
            f.update(relabel(k, z))
            n += f.predict() is not None
    assert n > 5


@pytest.mark.parametrize("jitter_ms", [10.0, 30.0])
def test_jittered_timestamps_keep_the_stream_predicting(jitter_ms):
    stream = _recorded_stream(EGO, PRED, 100, jitter_ms=jitter_ms, seed=3)[:N_TICKS]
    f = PredictionFilter.from_pretrained(n_particles=100, seed=0).track(EGO, PRED)
    steps, preds = [], 0
    for _, z in stream:
        r = f.update(z)
        if r is not None:
            steps.append(r)
        p = f.predict()
        if p is not None:
            preds += 1
            assert np.isfinite(p.pred_xy).all()
    assert preds > 0.6 * N_TICKS and len(steps) >= 10
    assert np.mean([r.ratio_updated for r in steps[1:]]) > 0.9
    np.testing.assert_allclose(np.diff([r.t for r in steps]), 0.2, atol=1e-9)
