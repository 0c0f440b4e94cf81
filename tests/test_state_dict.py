"""state_dict() / load_state_dict(): a stream saved as plain arrays and JSON values, restored
without pickle into a fresh filter, continues bit-identically; a bad state changes nothing."""

import io
import json

import numpy as np
import pytest

from particlepred.errors import DataError
from particlepred.smc.filter import PredictionFilter

from test_smc import _recorded_stream

EGO, PRED = 60, 63  # the demo pair of the embedded recording 033


@pytest.fixture(scope="module")
def stream():
    """10 Hz (model steps and forecasts between them), with a surrounding vehicle of a string id
    driving beside the pred, carrying a covariance."""
    import dataclasses

    out = []
    for t_ms, z in _recorded_stream(EGO, PRED, 100)[:40]:
        p = next(o for o in z if o.track_id == PRED)
        out.append((t_ms, z + [dataclasses.replace(p, track_id="car-x", x=p.x + 6.0, covariance=np.eye(2) * 0.01)]))
    return out


def _plan(f):
    """The ego holding its newest velocity for the horizon."""
    e = f.buffer.tracks[EGO][-1]
    return np.array([e.x, e.y]) + np.outer(0.2 * np.arange(1, f.predictor.n_future + 1), [e.vx, e.vy])


def _as_json(sd):
    text = json.dumps({k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in sd.items()})
    return json.loads(text)


def _as_npz(sd):
    buf = io.BytesIO()
    np.savez(buf, **sd)
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as z:  # no pickle needed to restore
        return {k: z[k] for k in z.files}


def _same(a, b):
    assert (a is None) == (b is None)
    if a is not None:
        for name in ("pred_xy", "pred_sd", "weights", "route_probs", "rho_posterior"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert a.rho_mean == b.rho_mean and a.t == b.t and a.ratio_updated == b.ratio_updated
        assert np.array_equal(a.log_evidence, b.log_evidence, equal_nan=True)


@pytest.mark.parametrize("via", ["json", "npz"])
def test_a_restored_stream_continues_bit_identically(stream, via):
    """Stream 20 ticks (about 8 model steps, a surrounding vehicle in the buffer, a warm start
    and a scored prediction to carry), save, restore into a fresh from_pretrained filter of
    another seed, then feed both the same 20 ticks: every update and predict is bitwise equal."""
    f = PredictionFilter.from_pretrained(n_particles=100, seed=1).track(EGO, PRED)
    for _, z in stream[:20]:
        f.update(z)
        f.predict()
    assert f.last is not None and f._previous is not None and f._last_u and "car-x" in f.buffer.tracks
    sd = f.state_dict()
    assert all(isinstance(k, str) for k in sd)
    assert all(isinstance(v, (np.ndarray, int, float, str)) for v in sd.values())
    g = PredictionFilter.from_pretrained(n_particles=100, seed=99)
    g.load_state_dict(_as_json(sd) if via == "json" else _as_npz(sd))
    assert g.pair == f.pair and g._stepped == f._stepped
    _same(f.last, g.last)
    n = 0
    for k, (_, z) in enumerate(stream[20:]):
        a, b = f.update(z), g.update(z)
        _same(a, b)
        n += a is not None
        plan = None if k % 3 else _plan(f)
        _same(f.predict(plan), g.predict(plan))
        assert f.status.reason == g.status.reason
    assert n >= 8
    assert np.array_equal(f.ratio.p, g.ratio.p)


def test_the_buffers_heading_counts_round_trip(stream):
    """The per-track counts behind a turned heading survive a state dict (they outlive the 1.6 s
    of observations the buffer keeps), and a state saved without them loads with none."""
    f = PredictionFilter.from_pretrained(n_particles=50, seed=0).track(EGO, PRED)
    for _, z in stream[:14]:
        f.update(z)
    sd = f.state_dict()
    assert f.buffer.yaw_counts and len(json.loads(sd["buffer.yaw_ids"])) == len(f.buffer.yaw_counts)
    g = PredictionFilter.from_pretrained(n_particles=50, seed=1).load_state_dict(_as_npz(sd))
    assert g.buffer.yaw_counts == f.buffer.yaw_counts
    old = {k: v for k, v in sd.items() if not k.startswith("buffer.yaw")}
    h = PredictionFilter.from_pretrained(n_particles=50, seed=1).load_state_dict(old)
    assert h.buffer.yaw_counts == {}


def test_a_state_before_any_step_and_without_a_pair_round_trips():
    f = PredictionFilter.from_pretrained(n_particles=50, seed=2)
    g = PredictionFilter.from_pretrained(n_particles=50, seed=3).load_state_dict(_as_npz(f.state_dict()))
    assert g.pair is None and g.buffer is None and g.last is None
    assert g.rng.random() == f.rng.random()


@pytest.mark.parametrize("break_it, match", [
    (lambda sd: sd.pop("ratio.p"), "missing key 'ratio.p'"),
    (lambda sd: sd.update(extra=1), "unknown key 'extra'"),
    (lambda sd: sd.update({"buffer.obs": sd["buffer.obs"][:-1]}), "'buffer.obs' has shape"),
    (lambda sd: sd.update(n_particles=7), "n_particles is 7"),
    (lambda sd: sd.update(rng="{not json"), "'rng' is not JSON"),
    (lambda sd: sd.update(torch_rng=np.zeros(3, np.uint8)), "'torch_rng' is not a torch generator state"),
    (lambda sd: sd.update(format="something else"), "format"),
    (lambda sd: sd.update({"ratio.config": json.dumps({"r": 1.0})}), "settings"),
    # a state saved under another prior (or before stop 26, whose config had no rho0): its joint
    # p is on another grid of cell values, so it is refused rather than read on this one
    (lambda sd: sd.update({"ratio.config": json.dumps({k: v for k, v in json.loads(sd["ratio.config"]).items()
                                                       if k != "rho0"}, sort_keys=True)}), "settings"),
    (lambda sd: sd.update({"ratio.config": json.dumps({**json.loads(sd["ratio.config"]), "rho0": 0.5},
                                                      sort_keys=True)}), "settings"),
    (lambda sd: sd.update({"buffer.yaw_counts": np.array([[1, 2]] * len(json.loads(sd["buffer.yaw_ids"])))}),
     "backwards <= moving"),
])
def test_a_bad_state_raises_one_line_and_changes_nothing(stream, break_it, match):
    f = PredictionFilter.from_pretrained(n_particles=50, seed=0).track(EGO, PRED)
    for _, z in stream[:14]:
        f.update(z)
    g = PredictionFilter.from_pretrained(n_particles=50, seed=5).track(EGO, PRED)
    for _, z in stream[:12]:
        g.update(z)
    before = g.state_dict()
    sd = f.state_dict()
    break_it(sd)
    with pytest.raises(DataError, match=match) as exc:
        g.load_state_dict(sd)
    assert "\n" not in str(exc.value)
    after = g.state_dict()
    assert set(after) == set(before)
    for k in before:
        a, b = before[k], after[k]
        assert (np.array_equal(a, b, equal_nan=True) if isinstance(a, np.ndarray) else
                (a == b or (isinstance(a, float) and np.isnan(a) and np.isnan(b)))), k
