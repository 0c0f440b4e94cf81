"""update(z) says what it did, typed: filter.status (an UpdateStatus with an UpdateReason) and
filter.flags (Flag entries, each its old message as a str). update's return value is unchanged."""

import dataclasses
import pickle
import subprocess
import sys

import numpy as np
import pytest

from particlepred.smc.filter import PredictionFilter, Prediction, StepResult
from particlepred.smc.status import STEPPED, Flag, UpdateReason, UpdateStatus

from test_smc import _recorded_stream

EGO, PRED = 60, 63
R = UpdateReason


@pytest.fixture(scope="module")
def clean():
    return _recorded_stream(EGO, PRED, 100)[:60]  # 10 Hz: a model step every other tick


def test_a_10_hz_stream_s_statuses(clean):
    f = PredictionFilter.from_pretrained(n_particles=50, seed=0).track(EGO, PRED)
    reasons = []
    for _, z in clean[:30]:
        r = f.update(z)
        s = f.status
        assert isinstance(s, UpdateStatus) and s.result is r and s.stepped == (r is not None)
        assert (s.reason in STEPPED) == s.stepped and s.n_steps == (1 if s.stepped else 0)
        if r is not None:
            assert s.t == r.t
        reasons.append(s.reason)
    # the history fills for 1 s, the stream starts, then a step every 0.2 s and none between
    k = reasons.index(R.STARTED)
    assert set(reasons[:k]) == {R.NOT_READY} and k >= 9
    assert set(reasons[k + 1:]) == {R.ASSIMILATED, R.BEFORE_NEXT_GRID_TIME}
    assert reasons[k + 1::2] == [R.BEFORE_NEXT_GRID_TIME] * len(reasons[k + 1::2])
    # nothing new: the same z again
    assert f.update(clean[29][1]) is None and f.status.reason in (R.NO_NEW_OBSERVATION, R.BEFORE_NEXT_GRID_TIME)


def test_faults_give_their_reasons_and_typed_flags(clean):
    f = PredictionFilter.from_pretrained(n_particles=50, seed=0).track(EGO, PRED)
    for _, z in clean[:21]:
        f.update(z)
    assert f.status.reason is R.ASSIMILATED
    # a NaN pred observation: dropped, flagged with its track and time; the ego is newer: wait
    t_ms, z = clean[21]
    bad = [dataclasses.replace(o, x=float("nan")) if o.track_id == PRED else o for o in z]
    assert f.update(bad) is None
    s = f.status
    assert s.reason is R.WAITING_FOR_PAIR and "waiting for both" in s.message
    rejected = [fl for fl in s.flags if fl.reason is R.OBSERVATION_REJECTED]
    assert len(rejected) == 1 and rejected[0].track_id == PRED and rejected[0].t == pytest.approx(t_ms / 1000)
    assert "not finite" in rejected[0] and isinstance(rejected[0], str) and rejected[0] in f.flags
    assert f.flags[-1].reason is R.WAITING_FOR_PAIR
    # nothing of the pair at all: an empty z
    assert f.update(clean[22][1]) is not None
    assert f.update([]) is None and f.status.reason is R.NO_NEW_OBSERVATION and f.status.flags == (f.flags[-1],)
    # a 1.5 s silence: the buffer cannot bridge it; the stream restarts once the history refills
    seen = []
    for _, z in clean[37:]:
        f.update(z)
        seen.append(f.status.reason)
    assert R.RESTARTED_AFTER_GAP in seen and seen.index(R.RESTARTED_AFTER_GAP) > 0
    assert set(seen[:seen.index(R.RESTARTED_AFTER_GAP)]) == {R.NOT_READY}
    assert any(fl.reason is R.RESTARTED_AFTER_GAP and "a gap" in fl for fl in f.flags)
    assert seen[-1] in (R.ASSIMILATED, R.BEFORE_NEXT_GRID_TIME)
    # a NaN plan: the ego's marginal stands in, flagged in the step's status too
    for _, z in _recorded_stream(EGO, PRED, 100)[60:63]:
        r = f.update(z, ego_plan=np.full((5, 2), np.nan))
        if r is not None:
            break
    assert r is not None and any(fl.reason is R.PLAN_REPLACED for fl in f.status.flags)


def test_a_heading_that_points_backwards_is_flagged_once_and_turned(clean):
    """The ego's tracker reports its heading off by pi (as vehicle_tracks_032's track 83 is
    recorded): flagged once, naming the track, to a single filter and to a multi-pair filter's
    pair; the stream's numbers are those of the true headings."""
    from particlepred.smc.multipair import MultiPairFilter

    turned = [[dataclasses.replace(o, heading=o.heading + np.pi) if o.track_id == EGO else o for o in z]
              for _, z in clean[:30]]
    f = PredictionFilter.from_pretrained(n_particles=50, seed=0).track(EGO, PRED)
    g = PredictionFilter.from_pretrained(n_particles=50, seed=0).track(EGO, PRED)
    m = MultiPairFilter.from_pretrained(n_particles=50, seed=0).track([(EGO, PRED)])
    for (_, z), zt in zip(clean[:30], turned):
        a, b = f.update(z), g.update(zt)
        m.update(zt)
        assert (a is None) == (b is None) and (a is None or np.array_equal(a.pred_xy, b.pred_xy))
    for flags in (g.flags, m.flags, m.filters[(EGO, PRED)].flags):
        yaw = [fl for fl in flags if fl.reason is R.YAW_TURNED]
        assert len(yaw) == 1 and yaw[0].track_id == EGO and "turned round" in yaw[0], list(flags)
    assert not any(fl.reason is R.YAW_TURNED for fl in f.flags)


def test_a_vehicle_never_seen_is_not_ready_and_track_resets_the_status(clean):
    f = PredictionFilter.from_pretrained(n_particles=50, seed=0).track(EGO, "nobody")
    assert f.status is None
    assert f.update(clean[0][1]) is None
    assert f.status.reason is R.NOT_READY and "'nobody'" in f.status.message and np.isnan(f.status.t)
    f.track(EGO, PRED)
    assert f.status is None


def test_flags_and_statuses_pickle_and_print():
    fl = Flag("track 7 at t=0.4: x is not finite", R.OBSERVATION_REJECTED, t=0.4, track_id=7)
    back = pickle.loads(pickle.dumps(fl))
    assert back == fl and back.reason is fl.reason and back.t == 0.4 and back.track_id == 7
    with pytest.raises(AttributeError):
        fl.t = 1.0
    s = UpdateStatus(R.BEFORE_NEXT_GRID_TIME, 1.1, "observed to t=1.1", flags=(fl,))
    assert pickle.loads(pickle.dumps(s)) == s and str(s).startswith("BEFORE_NEXT_GRID_TIME at t=1.1")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.t = 0.0


def test_the_types_are_exported_without_loading_torch():
    assert Prediction is StepResult
    code = ("import sys, particlepred as pp; assert 'torch' not in sys.modules and 'numba' not in sys.modules; "
            "assert {'UpdateStatus', 'UpdateReason', 'Flag', 'Prediction'} <= set(pp.__all__); "
            "assert pp.UpdateReason.ASSIMILATED.name == 'ASSIMILATED'; assert 'torch' not in sys.modules; "
            "from particlepred.smc.filter import StepResult; assert pp.Prediction is StepResult")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
