"""MultiPairFilter: many pairs of one scene per tick, the CVAE batched, each pair bit-identical to
its own PredictionFilter (seeded with pair_seed) whatever the other pairs tracked."""

import copy
import dataclasses
import pickle

import numpy as np
import pytest

from particlepred.smc.filter import PredictionFilter, StepResult
from particlepred.smc.multipair import MultiPairFilter, pair_seed
from particlepred.smc.status import STEPPED, UpdateReason

N = 100
# three interacting pairs of recording 033 alive together from 92 s to 98 s, and one pair with
# the roles of the first swapped
PAIRS = [(61, 68), (66, 68), (70, 77), (68, 61)]
FIELDS = [f.name for f in dataclasses.fields(StepResult)]


def _multi(artifacts, pairs, seed=0):
    return MultiPairFilter(*artifacts, n_particles=N, seed=seed).track(pairs)


def _single(artifacts, pair, seed=0, buffer=None):
    return PredictionFilter(*artifacts, n_particles=N, seed=pair_seed(seed, *pair)).track(*pair, buffer=buffer)


def _same(a, b):
    """Two results (StepResult or None) equal bit for bit."""
    if a is None or b is None:
        return a is None and b is None
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not np.array_equal(x, y, equal_nan=True):
                return False
        elif x != y and not (x != x and y != y):  # NaN == NaN here
            if not (isinstance(x, tuple) and np.array_equal(x, y, equal_nan=True)):
                return False
    return True


def _same_status(s, t):
    return (s.reason, s.message, s.n_steps, _same(s.result, t.result)) == (t.reason, t.message, t.n_steps, True) \
        and (s.t == t.t or (s.t != s.t and t.t != t.t))


def test_pair_seed_is_stable_and_per_pair():
    assert pair_seed(0, 60, 63) == pair_seed(0, np.int64(60), 63)
    assert len({pair_seed(0, 60, 63), pair_seed(0, 63, 60), pair_seed(1, 60, 63), pair_seed(0, "60", 63)}) == 4
    assert pair_seed(7, "car-1", "car-2") == pair_seed(7, "car-1", "car-2")
    assert 0 <= pair_seed(0, -1, "x") < 2**63


def test_every_pair_is_its_single_filter_bit_for_bit(frames, artifacts):
    m = _multi(artifacts, PAIRS)
    singles = {p: _single(artifacts, p) for p in PAIRS}
    n_stepped = 0
    for z in frames:
        out = m.update(z)
        assert list(out) == PAIRS
        for p, f in singles.items():
            r = f.update(z)
            assert _same(out[p], r) and _same_status(m.status[p], f.status), (p, m.status[p], f.status)
            n_stepped += r is not None
            if r is not None:  # no NaN in what a step returns
                assert np.isfinite(r.pred_xy).all() and np.isfinite(r.weights).all() and np.isfinite(r.rho_mean)
        assert m.timings["n_cvae_windows"] == sum(s.n_steps for s in m.status.values())
    assert n_stepped >= 4 * 12  # every pair stepped along the stream
    pr = m.predict()
    for p, f in singles.items():
        assert _same(pr[p], f.predict())


def test_pairs_come_and_go_without_disturbing_the_others(frames, artifacts):
    base = _multi(artifacts, PAIRS[:2])
    moving = _multi(artifacts, PAIRS[:2])
    late = None
    for k, z in enumerate(frames):
        if k == 15:  # a pair comes: it starts from what the shared buffer already holds
            late = _single(artifacts, PAIRS[2], buffer=copy.deepcopy(moving.buffer))
            moving.add_pair(*PAIRS[2])
        if k == 25:  # and one goes
            moving.drop_pair(*PAIRS[1])
        a, b = base.update(z), moving.update(z)
        assert _same(a[PAIRS[0]], b[PAIRS[0]])
        if k < 25:
            assert _same(a[PAIRS[1]], b[PAIRS[1]])
        else:
            assert PAIRS[1] not in b
        if late is not None:
            r = late.update(z)
            assert _same(b[PAIRS[2]], r) and _same_status(moving.status[PAIRS[2]], late.status)
            if k == 15:  # the buffer already covered its history: it starts at once
                assert moving.status[PAIRS[2]].reason is UpdateReason.STARTED
    assert moving.pairs == [PAIRS[0], PAIRS[2]]
    moving.track([PAIRS[3], PAIRS[0]])
    assert moving.pairs == [PAIRS[0], PAIRS[3]]
    with pytest.raises(KeyError):
        moving.drop_pair(*PAIRS[1])
    with pytest.raises(ValueError, match="two tracks"):
        moving.add_pair(5, 5)


def test_a_pair_does_not_depend_on_the_others_tracked(frames, artifacts):
    alone, crowd = _multi(artifacts, [PAIRS[2]]), _multi(artifacts, PAIRS[::-1])
    for z in frames[:25]:
        a, b = alone.update(z), crowd.update(z)
        assert _same(a[PAIRS[2]], b[PAIRS[2]])


def test_a_checkpoint_continues_bit_for_bit(frames, artifacts):
    m = _multi(artifacts, PAIRS[:3])
    for z in frames[:18]:
        m.update(z)
    blob = pickle.dumps(m)
    sd = m.state_dict(PAIRS[1])
    g = pickle.loads(blob)
    assert g.buffer is g.filters[PAIRS[0]].buffer is g.filters[PAIRS[2]].buffer  # still one shared buffer
    single = PredictionFilter(*artifacts, n_particles=N, seed=0).load_state_dict(sd)
    restored = MultiPairFilter(*artifacts, n_particles=N, seed=0).load_state_dict(sd, buffer=True)
    assert restored.pairs == [PAIRS[1]] and single.pair == PAIRS[1]
    for z in frames[18:30]:
        a, b = m.update(z), g.update(z)
        r, c = single.update(z), restored.update(z)[PAIRS[1]]
        assert all(_same(a[p], b[p]) for p in PAIRS[:3])
        assert _same(a[PAIRS[1]], r) and _same(r, c)
    from particlepred.errors import DataError

    with pytest.raises(DataError, match="names no pair"):
        restored.load_state_dict({k: v for k, v in sd.items() if k != "pair"})


def test_an_odd_observation_is_flagged_to_its_pair_only(frames, artifacts):
    clean, odd = _multi(artifacts, PAIRS[:3]), _multi(artifacts, PAIRS[:3])
    k_bad, bad_track = 20, PAIRS[2][1]  # the pred of the third pair
    for k, z in enumerate(frames[:28]):
        if k == k_bad:
            bad = [dataclasses.replace(o, x=float("nan")) if o.track_id == bad_track else o for o in z]
            a = clean.update([o for o in z if o.track_id != bad_track])  # as if it never came
            b = odd.update(bad)
            s = odd.status[PAIRS[2]]
            assert [fl.reason for fl in s.flags][0] is UpdateReason.OBSERVATION_REJECTED
            assert s.flags[0].track_id == bad_track and "not finite" in s.flags[0]
            assert s.reason not in STEPPED  # its pred is not observed now: it waits
            assert odd.flags[-1] is s.flags[0]
            for p in PAIRS[:2]:  # the others step as if it had not come, and are not flagged
                assert odd.status[p].reason in STEPPED and odd.status[p].flags == ()
        else:
            a, b = clean.update(z), odd.update(z)
        for p in PAIRS[:3]:
            assert _same(a[p], b[p]) and _same_status(clean.status[p], odd.status[p])


def test_plans_are_checked_before_anything_changes(frames, artifacts):
    m = _multi(artifacts, PAIRS[:2])
    for z in frames[:12]:
        m.update(z)
    before = pickle.dumps(m.state_dict(PAIRS[0]))
    with pytest.raises(ValueError, match="shape"):
        m.update(frames[12], plans={PAIRS[1]: np.zeros((3, 2))})
    with pytest.raises(ValueError, match="not tracked"):
        m.update(frames[12], plans={(1, 2): None})
    assert pickle.dumps(m.state_dict(PAIRS[0])) == before
    out = m.update(frames[12], plans={PAIRS[0]: np.full((5, 2), np.nan)})  # non-finite: flagged, marginal stands in
    assert out[PAIRS[0]] is not None
    assert any(fl.reason is UpdateReason.PLAN_REPLACED for fl in m.status[PAIRS[0]].flags)


def test_batched_features_run_equal_in_distribution_only(frames, artifacts):
    m = MultiPairFilter(*artifacts, n_particles=N, seed=0, batch_features=True).track(PAIRS[:3])
    exact = _multi(artifacts, PAIRS[:3])
    for z in frames[:16]:
        a, b = m.update(z), exact.update(z)
        for p in PAIRS[:3]:
            assert (a[p] is None) == (b[p] is None) and m.status[p].reason is exact.status[p].reason
            if a[p] is not None:
                assert np.isfinite(a[p].pred_xy).all() and np.isfinite(a[p].weights).all()
                # the same window's samples: within a few cm of the exact ones on average
                assert np.abs(a[p].pred_xy.mean(0) - b[p].pred_xy.mean(0)).max() < 0.5


def test_allow_modified_loads_the_artifacts_and_is_not_a_pair_setting(frames):
    """``from_pretrained(allow_modified=True)`` is for loading the artifacts; it used to reach each
    pair's PredictionFilter and raise a TypeError at the first add_pair."""
    m = MultiPairFilter.from_pretrained(n_particles=20, seed=0, allow_modified=True).track([PAIRS[0]])
    ref = MultiPairFilter.from_pretrained(n_particles=20, seed=0).track([PAIRS[0]])
    for z in frames[:12]:
        assert _same(m.update(z)[PAIRS[0]], ref.update(z)[PAIRS[0]])
    assert "allow_modified" not in m._kw
