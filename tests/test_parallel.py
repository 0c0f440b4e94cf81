"""ParallelMultiPairFilter: the pairs of a MultiPairFilter over worker processes, every pair's
results bit-identical to the one-process filter's (and so to its own PredictionFilter's)."""

import dataclasses
import os
import pickle
import signal

import numpy as np
import pytest
from test_multipair import N, PAIRS, _same, _same_status

from particlepred.errors import ParticlepredError
from particlepred.smc.filter import PredictionFilter
from particlepred.smc.multipair import MultiPairFilter
from particlepred.smc.parallel import ParallelMultiPairFilter
from particlepred.smc.status import UpdateReason


def _both(artifacts, pairs, workers=2):
    return (ParallelMultiPairFilter(*artifacts, n_particles=N, seed=0, workers=workers).track(pairs),
            MultiPairFilter(*artifacts, n_particles=N, seed=0).track(pairs))


def _agree(a, b, par, ser):
    assert list(a) == list(b) == par.pairs == ser.pairs
    for p in a:
        assert _same(a[p], b[p]) and _same_status(par.status[p], ser.status[p]), (p, par.status[p], ser.status[p])


def test_pairs_over_workers_are_the_one_process_filter_bit_for_bit(frames, artifacts):
    par, ser = _both(artifacts, PAIRS[:2])
    with par:
        assert sorted(par.owner.values()) == [0, 1]  # one pair on each worker
        n_stepped = 0
        for k, z in enumerate(frames):
            if k == 12:  # a pair comes mid-stream, to the least-loaded worker
                par.add_pair(*PAIRS[2])
                ser.add_pair(*PAIRS[2])
            if k == 22:  # one goes, and another comes on the worker it leaves
                par.drop_pair(*PAIRS[0])
                ser.drop_pair(*PAIRS[0])
                par.add_pair(*PAIRS[3])
                ser.add_pair(*PAIRS[3])
            plans = {PAIRS[1]: z_plan} if (z_plan := _plan(z, PAIRS[1][0])) is not None else None
            a, b = par.update(z, plans), ser.update(z, plans)
            _agree(a, b, par, ser)
            n_stepped += sum(r is not None for r in a.values())
            assert len(par.timings["workers"]) == 2 and par.timings["total"] > 0
        assert n_stepped >= 40  # the pairs stepped along the stream (5 Hz, after their first second)
        assert par.owner == {PAIRS[1]: 1, PAIRS[2]: 0, PAIRS[3]: 0}  # each new pair to the least loaded
        pa, pb = par.predict(), ser.predict()
        assert all(_same(pa[p], pb[p]) for p in pa)
        with pytest.raises(KeyError):
            par.drop_pair(*PAIRS[0])


def _plan(z, ego):
    """A plan for the ego: its reported position held for 1 s (any finite (5, 2) plan will do)."""
    ob = [o for o in z if o.track_id == ego]
    return None if not ob else np.repeat([[ob[0].x, ob[0].y]], 5, 0)


def test_bad_plans_change_nothing_and_odd_observations_are_flagged_to_their_pair(frames, artifacts):
    par, ser = _both(artifacts, PAIRS[:3])
    with par:
        for z in frames[:12]:
            _agree(par.update(z), ser.update(z), par, ser)
        with pytest.raises(ValueError, match="shape"):
            par.update(frames[12], plans={PAIRS[1]: np.zeros((3, 2))})
        with pytest.raises(ValueError, match="not tracked"):
            par.update(frames[12], plans={(1, 2): None})
        bad_track = PAIRS[2][1]
        for k, z in enumerate(frames[12:26], 12):
            if k == 20:
                z = [dataclasses.replace(o, x=float("nan")) if o.track_id == bad_track else o for o in z]
            # any array-like plan is taken, as the one-process filter takes it (a memoryview too:
            # it is sent as an array, so no worker's request can fail to pickle after another's)
            plans = None if (p0 := _plan(z, PAIRS[1][0])) is None else {PAIRS[1]: memoryview(p0)}
            a, b = par.update(z, plans), ser.update(z, plans)
            _agree(a, b, par, ser)  # as if the refused plans had never been given
            if k == 20:
                s = par.status[PAIRS[2]]
                assert s.flags[0].reason is UpdateReason.OBSERVATION_REJECTED and s.flags[0].track_id == bad_track
                assert par.status[PAIRS[0]].flags == () and par.flags[-1].track_id == bad_track
                assert len(par.flags) == len(ser.flags)


def test_checkpoints_and_pickles_carry_on_bit_for_bit(frames, artifacts):
    par, ser = _both(artifacts, PAIRS[:3])
    with par:
        for z in frames[:18]:
            par.update(z), ser.update(z)
        sd = par.state_dict(PAIRS[1])
        with pickle.loads(pickle.dumps(par)) as again, \
                ParallelMultiPairFilter(*artifacts, n_particles=N, seed=0, workers=2) as restored:
            assert again.owner == par.owner and list(again.status) == list(par.status)
            assert all(_same_status(again.status[p], par.status[p]) for p in par.status)
            restored.load_state_dict(sd, buffer=True)  # on worker 0; worker 1 is given the buffer
            restored.add_pair(*PAIRS[3])  # on worker 1: it reads the checkpoint's observations
            mirror = MultiPairFilter(*artifacts, n_particles=N, seed=0).load_state_dict(sd, buffer=True)
            mirror.add_pair(*PAIRS[3])
            assert restored.owner == {PAIRS[1]: 0, PAIRS[3]: 1}
            single = PredictionFilter(*artifacts, n_particles=N, seed=0).load_state_dict(sd)
            n_late = 0
            for z in frames[18:30]:
                a, b, c = par.update(z), again.update(z), ser.update(z)
                r, d, e = single.update(z), restored.update(z), mirror.update(z)
                _agree(a, c, par, ser)
                _agree(d, e, restored, mirror)
                n_late += d[PAIRS[3]] is not None
                assert all(_same(a[p], b[p]) for p in PAIRS[:3])
                assert _same(a[PAIRS[1]], r) and _same(r, d[PAIRS[1]])
            assert n_late >= 4  # the pair on worker 1 stepped on the checkpoint's buffer
            from particlepred.errors import DataError

            with pytest.raises(DataError, match="names no pair"):
                restored.load_state_dict({k: v for k, v in sd.items() if k != "pair"})
            # refused in the worker (the pair is named, the rest is not a state): raised here,
            # nothing changed, and the next tick is in step
            broken = dict(sd, **{k: np.zeros(3) for k in sd if k not in ("pair", "format")})
            with pytest.raises(DataError):
                restored.load_state_dict(broken)
            with pytest.raises(DataError):
                mirror.load_state_dict(broken)
            _agree(restored.update(frames[30]), mirror.update(frames[30]), restored, mirror)


def test_a_lost_worker_and_a_closed_filter_say_so(frames, artifacts):
    with pytest.raises(ValueError, match="workers"):
        ParallelMultiPairFilter(*artifacts, n_particles=N, workers=0)
    with pytest.raises(TypeError):
        ParallelMultiPairFilter(*artifacts, n_particles=N, workers=1, no_such_setting=1)  # refused before a start
    par = ParallelMultiPairFilter(*artifacts, n_particles=N, seed=0, workers=2).track(PAIRS[:2])
    par.update(frames[0])
    os.kill(par._procs[1].pid, signal.SIGKILL)
    par._procs[1].join(10)
    with pytest.raises(ParticlepredError, match="pair worker 1 .* is gone"):
        par.update(frames[1])
    with pytest.raises(ParticlepredError, match="pair worker 1 .* is gone"):  # every later call says so
        par.state_dict(PAIRS[0])
    procs = list(par._procs)
    par.close()
    par.close()  # idempotent
    assert not any(p.is_alive() for p in procs)
    with pytest.raises(ParticlepredError, match="closed"):
        par.update(frames[2])
    with pytest.raises(ValueError, match="buffer"):
        ParallelMultiPairFilter(*artifacts, n_particles=N, workers=1, buffer=None)


def test_an_error_in_a_tick_stops_the_filter_and_ctrl_c_spares_the_workers(frames, artifacts):
    par = ParallelMultiPairFilter(*artifacts, n_particles=N, seed=0, workers=2).track(PAIRS[:2])
    with par:
        for z in frames[:12]:
            par.update(z)
        for p in par._procs:  # a terminal's Ctrl-C goes to the whole process group
            os.kill(p.pid, signal.SIGINT)
        r = par.update(frames[12])
        assert all(p.is_alive() for p in par._procs) and set(r) == set(PAIRS[:2])
        conn = par._conns[1]  # a Ctrl-C in this process between the two workers' requests
        conn.send = _interrupt
        with pytest.raises(KeyboardInterrupt):
            par.update(frames[13])
        del conn.send
        with pytest.raises(ParticlepredError, match="state is unknown"):  # worker 0 stepped, worker 1 did not
            par.update(frames[14])


def _interrupt(*args):
    raise KeyboardInterrupt


def test_from_pretrained_takes_allow_modified_for_loading_only(frames):
    """As for MultiPairFilter: ``allow_modified`` loads the artifacts and is not passed to the
    pairs' filters (it used to raise a TypeError at the first add_pair)."""
    with ParallelMultiPairFilter.from_pretrained(n_particles=20, seed=0, workers=1, allow_modified=True) as par:
        par.track([PAIRS[0]])
        ser = MultiPairFilter.from_pretrained(n_particles=20, seed=0).track([PAIRS[0]])
        for z in frames[:12]:
            assert _same(par.update(z)[PAIRS[0]], ser.update(z)[PAIRS[0]])
