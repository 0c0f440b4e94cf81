"""Many (ego, pred) pairs of one scene, stepped together: :class:`MultiPairFilter`.

A vehicle tracks many pairs at once. Each pair is its own
:class:`~particlepred.smc.filter.PredictionFilter` (its own regime posterior, warm start, MPC
and random generators), but the scene is one:

- **one** buffer (a :class:`SceneBuffer`, an :class:`~particlepred.smc.stream.ObservationBuffer`
  that interpolates each track once per tick for all pairs) holds every track; ``update(z)``
  adds the tick's observations to it once, then advances every tracked pair on it;
- **one** CVAE pass per round of model steps: the windows of the pairs that step at this tick
  are stacked into one batch, normalised and decoded once over K windows × N particles, and
  turned into (s, d) and x, y in one pass
  (:meth:`~particlepred.learning.predictor.CVAEPredictor.futures`);
- **per pair**: each window's features and route posterior (by default: see
  ``batch_features``), its conditioning (a one-row pass through the condition network,
  ~0.1 ms), its latents drawn from its own torch generator, and everything after the CVAE
  (plan conditioning, the MPC and its Laplace density, rational draws, weights, resampling,
  collision checks): the pair's own arithmetic on its own particles.

**Bit-identity.** A pair's results are bit-identical to those of a single
:class:`~particlepred.smc.filter.PredictionFilter` seeded with :func:`pair_seed` that takes the
same observations, whichever other pairs are tracked and whenever they came or went
(``tests/test_multipair.py`` checks all three). Each pair draws its latents from its own
generator in the order a single filter would, every other random number from its own numpy
generator, and each step runs the single filter's own code (``PredictionFilter._advance``, a
generator that hands its CVAE request out to be answered). Only row-exact work is batched: the
decoder's matrix products over K·N rows give each row the bits of the one-window pass (its rows
do not mix), and so does the post-processing. Two parts are not row-exact and stay per window:
the condition network (a one-row float32 matrix product rounds differently from a K-row one)
and the features' KF prior (numpy's K-row matrix products likewise, ~1e-12 m);
``batch_features=True`` batches the latter anyway, for equality in distribution only. What a
pair's ``status.flags`` lists differs: a rejected observation is flagged to the pairs whose
track it is (and in :attr:`MultiPairFilter.flags`), where a single filter flags every rejected
observation it is given.

Examples
--------
>>> from particlepred.adapters import Observation
>>> m = MultiPairFilter.from_pretrained(n_particles=50, seed=0).track([(60, 63), (60, 64)])
>>> out = m.update([Observation(t=0.0, track_id=i, x=1000.0 + i, y=1000.0, vx=5.0, vy=0.0, heading=0.0,
...                             length=4.5, width=1.8) for i in (60, 63, 64)])
>>> out
{(60, 63): None, (60, 64): None}
>>> m.status[(60, 63)].reason
<UpdateReason.NOT_READY: 'not ready'>
"""

from __future__ import annotations

import dataclasses
import time
import zlib
from collections import deque

import numpy as np
import torch

from particlepred.errors import DataError
from particlepred.scenes.dataset import SceneSet
from particlepred.smc.filter import PredictionFilter
from particlepred.smc.model import check_plan
from particlepred.smc.status import Flag, UpdateReason
from particlepred.smc.stream import ObservationBuffer, track_key


def _id_entropy(tid):
    """A track id as a non-negative int for a SeedSequence: a non-negative int as itself,
    anything else (a string, a UUID, a negative int) as 2**32 + the CRC-32 of its repr (stable
    across runs and machines, unlike ``hash``)."""
    tid = track_key(tid)
    if isinstance(tid, int) and tid >= 0:
        return tid
    return 2**32 + zlib.crc32(repr(tid).encode("utf-8"))


def pair_seed(seed, ego_id, pred_id):
    """The seed of the pair's own generators: from ``numpy.random.SeedSequence([seed, ego,
    pred])`` (string ids through a stable hash), a 63-bit int.

    A :class:`~particlepred.smc.filter.PredictionFilter` with ``seed=pair_seed(seed, e, p)``
    reproduces the pair ``(e, p)`` of a :class:`MultiPairFilter` of ``seed`` bit for bit.

    Examples
    --------
    >>> pair_seed(0, 60, 63) == pair_seed(0, 60, 63) != pair_seed(0, 63, 60)
    True
    >>> pair_seed(0, "car-7", "car-9") == pair_seed(0, "car-7", "car-9")
    True
    """
    ss = np.random.SeedSequence([int(seed), _id_entropy(ego_id), _id_entropy(pred_id)])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def _pair_key(pair):
    try:
        ego, pred = pair
    except (TypeError, ValueError):
        raise ValueError(f"a pair is (ego_id, pred_id), got {pair!r}") from None
    key = (track_key(ego), track_key(pred))
    if key[0] == key[1]:
        raise ValueError(f"a pair needs two tracks, got ego = pred = {key[0]!r}")
    return key


def state_pair(state):
    """The ``(ego, pred)`` key a pair's :meth:`MultiPairFilter.state_dict` names; a one-line
    :class:`~particlepred.errors.DataError` where it names none."""
    import json

    pair = state.get("pair") if isinstance(state, dict) else None
    try:
        pair = json.loads(pair.item() if isinstance(pair, np.ndarray) else pair)
    except (TypeError, ValueError, AttributeError):
        pair = None
    if not (isinstance(pair, list) and len(pair) == 2):
        raise DataError("state_dict: names no pair (a MultiPairFilter restores one pair's state)")
    return _pair_key(pair)


def checked_plans(plans, tracked, n_future):
    """``plans`` (a dict pair -> (F, 2) plan or None) keyed by pair, every one checked before
    anything changes: a pair not in ``tracked`` or a misshapen plan raises a ValueError naming
    the pair (a non-finite plan passes: the pair's filter flags it)."""
    plans = {} if plans is None else {_pair_key(p): v for p, v in dict(plans).items()}
    unknown = [p for p in plans if p not in tracked]
    if unknown:
        raise ValueError(f"a plan for pair {unknown[0]}, which is not tracked")
    for key, plan in plans.items():
        try:
            check_plan(plan, n_future)
        except ValueError as exc:
            raise ValueError(f"pair {key}: {exc}") from None
    return plans


def retrack(filt, tracked, pairs):
    """Make ``filt`` (a multi-pair filter whose pairs are the keys of ``tracked``) track exactly
    ``pairs``, with its ``drop_pair`` and ``add_pair``: the others carry on. Returns ``filt``."""
    keys = [_pair_key(p) for p in pairs]
    for key in [k for k in tracked if k not in set(keys)]:
        filt.drop_pair(*key)
    for key in keys:
        filt.add_pair(*key)
    return filt


def _stack(batches):
    """One :class:`~particlepred.learning.features.Batch` of several (their windows in order)."""
    first = batches[0]
    return dataclasses.replace(first, **{f.name: None if getattr(first, f.name) is None
                                         else np.concatenate([getattr(b, f.name) for b in batches])
                                         for f in dataclasses.fields(first)})


def _window(batch, k):
    """Window ``k`` of a :class:`~particlepred.learning.features.Batch`, as a one-window batch (copies)."""
    return dataclasses.replace(batch, **{f.name: None if getattr(batch, f.name) is None
                                         else np.array(getattr(batch, f.name)[k:k + 1])
                                         for f in dataclasses.fields(batch)})


class SceneBuffer(ObservationBuffer):
    """The :class:`~particlepred.smc.stream.ObservationBuffer` of a scene many pairs read:
    a track's interpolation onto a grid is computed once between two :meth:`add` calls, not
    once per pair (every pair stepping at T interpolates every nearby track onto the same grid
    for its surrounding vehicles: K pairs x all tracks otherwise, the largest per-pair cost at
    K = 32). The answers are the plain buffer's, copied out, so results do not change.
    """

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self._memo = {}

    @classmethod
    def of(cls, buf):
        """A SceneBuffer holding ``buf``'s contents (``buf`` itself when it is one)."""
        if isinstance(buf, cls):
            return buf
        out = cls.__new__(cls)
        out.__dict__.update(buf.__dict__)
        out._memo = {}
        return out

    def add(self, ob):
        self._memo.clear()  # any observation may change a track's interpolation (or forget tracks)
        return super().add(ob)

    def _at(self, track_id, times, partial=False):
        key = (track_key(track_id), np.asarray(times, dtype=np.float64).tobytes(), bool(partial))
        if key not in self._memo:
            self._memo[key] = super()._at(track_id, times, partial)
        got = self._memo[key]
        return None if got is None else (got[0].copy(), got[1].copy(), got[2].copy(), list(got[3]))

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "_memo"}

    def __setstate__(self, state):
        self.__dict__.update(state, _memo={})


class MultiPairFilter:
    """The prediction filter for many (ego, pred) pairs of one scene (module docstring).

    Parameters
    ----------
    predictor, cost_model, routeset
        As :class:`~particlepred.smc.filter.PredictionFilter`'s, shared by every pair.
    n_particles : int
    seed : int
        Each pair's generators are seeded with :func:`pair_seed` ``(seed, ego, pred)``, so a
        pair's results do not depend on which other pairs are tracked, nor on when they came.
    buffer : ObservationBuffer, optional
        The scene's buffer (default: a new :class:`SceneBuffer` on the model's step; pass
        ``SceneBuffer.of(buf)`` to keep its per-tick interpolation cache).
    batch_features : bool
        Build the stepping windows' features and route posteriors in one
        :meth:`~particlepred.learning.predictor.CVAEPredictor.batch` call. About 0.4 ms a
        window faster, but the KF prior's matrix products round differently over K rows than
        over one (~1e-12 m), so a pair's results then equal its single filter's in
        distribution only, not bit for bit. Default False: each window's features on its own
        (as a single filter builds them), stacked for the one CVAE pass.
    **kw
        Passed to every pair's :class:`~particlepred.smc.filter.PredictionFilter`
        (``keep_tol_m``, ``weighting``...); not ``ratio``, an object each pair needs its own of.

    Attributes
    ----------
    filters : dict
        ``(ego, pred) -> PredictionFilter``, in the order the pairs were added.
    status : dict
        ``(ego, pred) ->`` :class:`~particlepred.smc.status.UpdateStatus` of the last ``update``.
    flags : deque of Flag
        Every observation the buffer dropped (each is also flagged to the pairs of its track).
    timings : dict
        Seconds per stage of the last ``update`` (``features``, ``cvae_pass``, ``futures``,
        ``pairs``: the per-pair rest, ``total``) and ``n_cvae_windows``.
    """

    def __init__(self, predictor, cost_model, routeset, n_particles=1000, seed=0, buffer=None, batch_features=False,
                 **kw):
        if "ratio" in kw:
            raise ValueError("ratio: every pair needs its own posterior; pass its settings (concentration=...) instead")
        if "seed" in kw:
            raise ValueError("seed: pass it once, MultiPairFilter(seed=...); each pair's is pair_seed(seed, ego, pred)")
        self.predictor, self.cost_model, self.routeset = predictor, cost_model, routeset
        self.n, self.seed, self._kw = int(n_particles), int(seed), dict(kw)
        self.batch_features = bool(batch_features)
        self.dt = float(cost_model.dt)
        self.buffer = SceneBuffer(dt=self.dt) if buffer is None else buffer
        if abs(self.buffer.dt - self.dt) > 1e-9:
            raise ValueError(f"the buffer's grid steps {self.buffer.dt} s, the model {self.dt} s")
        self.filters = {}
        self.status = {}
        self.flags = deque(maxlen=1000)
        self.timings = {}

    @classmethod
    def from_pretrained(cls, scenario="DR_USA_Roundabout_FT", horizon=1.0, n_particles=1000, seed=0, model=None,
                        cost=None, routes=None, batch_features=False, allow_modified=None, **kw):
        """A multi-pair filter with the shipped artifacts (see
        :meth:`PredictionFilter.from_pretrained <particlepred.smc.filter.PredictionFilter.from_pretrained>`;
        ``allow_modified`` is for loading them only, not a setting of each pair's filter)."""
        f = PredictionFilter.from_pretrained(scenario, horizon, n_particles=n_particles, model=model, cost=cost,
                                             routes=routes, allow_modified=allow_modified, **kw)
        return cls(f.predictor, f.cost_model, f.routeset, n_particles, seed, batch_features=batch_features, **kw)

    # -- the pairs ----------------------------------------------------------------------------
    @property
    def pairs(self):
        """The tracked pairs, in the order they were added."""
        return list(self.filters)

    def _new_filter(self, key):
        f = PredictionFilter(self.predictor, self.cost_model, self.routeset, self.n, seed=pair_seed(self.seed, *key),
                             **self._kw)
        return f.track(*key, buffer=self.buffer)

    def add_pair(self, ego_id, pred_id):
        """Track ``(ego_id, pred_id)`` from the next ``update`` on (a pair already tracked is
        left as it is). Its stream starts from what the shared buffer already holds, so a pair
        added mid-scene may step at once. Returns the filter."""
        key = _pair_key((ego_id, pred_id))
        if key not in self.filters:
            self.filters[key] = self._new_filter(key)
        return self

    def drop_pair(self, ego_id, pred_id):
        """Stop tracking the pair (its state is forgotten; the buffer keeps the tracks until
        they go stale). Returns the filter."""
        key = _pair_key((ego_id, pred_id))
        if key not in self.filters:
            raise KeyError(f"pair {key} is not tracked")
        del self.filters[key]
        self.status.pop(key, None)
        return self

    def track(self, pairs):
        """Track exactly ``pairs`` (an iterable of ``(ego_id, pred_id)``): new ones are added,
        those no longer listed dropped, the others carry on. Returns the filter."""
        return retrack(self, self.filters, pairs)

    def _plans(self, plans):
        """:func:`checked_plans` of this filter's pairs."""
        return checked_plans(plans, self.filters, self.predictor.n_future)

    def _share_buffer(self, buf):
        """Make ``buf`` the scene's buffer, the one every pair reads."""
        self.buffer = buf
        for f in self.filters.values():
            f.buffer = buf

    # -- the verbs ----------------------------------------------------------------------------
    def update(self, z, plans=None):
        """Assimilate this tick's observations once and advance every tracked pair.

        Parameters
        ----------
        z : Observation or iterable of Observation
            Everything the tracker reports at this time.
        plans : dict, optional
            ``(ego, pred) -> ego plan (F, 2)`` for the pairs that have one (the others: the
            ego's predicted marginal). Every plan's shape is checked before anything changes.

        Returns
        -------
        dict
            ``(ego, pred) ->`` the pair's :class:`~particlepred.smc.filter.StepResult` or None,
            as :meth:`PredictionFilter.update <particlepred.smc.filter.PredictionFilter.update>`
            returns it; why: ``self.status[pair]``, an
            :class:`~particlepred.smc.status.UpdateStatus`. An odd observation is dropped and
            flagged to the pairs of its track only; the others step as if it had not come.
        """
        plans = self._plans(plans)
        t0 = time.perf_counter()
        self.timings = {"features": 0.0, "cvae_pass": 0.0, "futures": 0.0, "n_cvae_windows": 0}
        filters = self.filters
        by_track = {}
        for key, f in filters.items():
            f._raised = []
            for tid in key:
                by_track.setdefault(tid, []).append(f)
        try:
            for ob in [z] if hasattr(z, "track_id") else list(z):
                problem = self.buffer.add(ob)
                raised = [] if problem is None else [Flag(problem, UpdateReason.OBSERVATION_REJECTED,
                                                          getattr(ob, "t", float("nan")), getattr(ob, "track_id", None))]
                raised += [Flag(msg, UpdateReason.YAW_TURNED, t, tid) for tid, t, msg in self.buffer.take_turned()]
                for fl in raised:
                    self.flags.append(fl)
                    try:
                        mine = by_track.get(track_key(fl.track_id), [])
                    except TypeError:  # an unhashable id names no pair
                        mine = []
                    for f in mine:
                        f.flags.append(fl)
                        f._raised.append(fl)
            results = self._run({key: f._advance(plans.get(key)) for key, f in filters.items()})
        finally:
            for f in filters.values():
                f._raised = None
        self.status = {key: f.status for key, f in filters.items()}
        self.timings["total"] = time.perf_counter() - t0
        self.timings["pairs"] = self.timings["total"] - sum(self.timings[k] for k in ("features", "cvae_pass",
                                                                                      "futures"))
        return {key: results[key] for key in filters}

    def _run(self, steps):
        """Drive every pair's step generator, answering each round of CVAE requests in one batch."""
        results, pending = {}, {}
        for key, g in steps.items():
            try:
                pending[key] = next(g)
            except StopIteration as stop:
                results[key] = stop.value
        while pending:  # one round per model step a pair owes (a slow feed may owe two)
            keys = list(pending)
            lrns = self._learned([(self.filters[k], *pending[k]) for k in keys])
            pending = {}
            for key, lrn in zip(keys, lrns):
                try:
                    pending[key] = steps[key].send(lrn)
                except StopIteration as stop:
                    results[key] = stop.value
        return results

    def _learned(self, requests):
        """:meth:`PairModel.learned <particlepred.smc.model.PairModel.learned>` for every
        ``(filter, one, plan)`` request, the CVAE batched: bit for bit what each filter would
        draw alone (module docstring)."""
        pred, rs, n = self.predictor, self.routeset, self.n
        tick = time.perf_counter()
        ones = [one for _, one, _ in requests]
        if self.batch_features:
            batch = pred.batch(ones[0] if len(ones) == 1 else SceneSet.concat(ones), rs, "posterior", targets=False)
            windows = [_window(batch, k) for k in range(len(ones))]
        else:  # per window (the KF prior's K-row matrix products would round differently), then stacked
            windows = [pred.batch(one, rs, "posterior", targets=False) for one in ones]
            batch = windows[0] if len(ones) == 1 else _stack(windows)
        x, surr, mask = pred.tensors(batch)
        t1 = time.perf_counter()
        model = pred.model
        with torch.no_grad():
            # one row at a time: a K-row matrix product rounds differently from the one-row
            # pass a single filter makes, and this part costs ~0.1 ms a window
            h = torch.cat([model.condition(x[k:k + 1], surr[k:k + 1], mask[k:k + 1]) for k in range(len(ones))])
            # each pair's latents from its own generator, exactly as CVAE.sample draws them
            z = torch.cat([torch.randn((1, n, model.config.z_dim), generator=f.torch_generator, dtype=h.dtype)
                           for f, _, _ in requests])
            raw = model.decode(h[:, None].expand(-1, n, -1), z)  # the network, once over K x N
        t2 = time.perf_counter()
        out = pred.futures(batch, rs, raw)
        lrns = [f.model.kept(windows[k], {name: v[k:k + 1] for name, v in out.items()}, plan)
                for k, (f, _, plan) in enumerate(requests)]
        t3 = time.perf_counter()
        self.timings["features"] += t1 - tick
        self.timings["cvae_pass"] += t2 - t1
        self.timings["futures"] += t3 - t2
        self.timings["n_cvae_windows"] += len(ones)
        return lrns

    def predict(self, plans=None):
        """Each pair's :meth:`PredictionFilter.predict <particlepred.smc.filter.PredictionFilter.predict>`
        (``plans`` as in :meth:`update`): ``(ego, pred) ->`` its particle set for the horizon
        after its newest observed time, or None before its first step."""
        plans = self._plans(plans)
        return {key: f.predict(plans.get(key)) for key, f in self.filters.items()}

    # -- checkpoints --------------------------------------------------------------------------
    def state_dict(self, pair):
        """One pair's stream state, as
        :meth:`PredictionFilter.state_dict <particlepred.smc.filter.PredictionFilter.state_dict>`
        writes it (with the scene's buffer): a single
        :class:`~particlepred.smc.filter.PredictionFilter` seeded with :func:`pair_seed` loads it
        and continues the pair, or :meth:`load_state_dict` here. Pickling the whole filter keeps
        every pair and the one shared buffer."""
        key = _pair_key(pair)
        if key not in self.filters:
            raise KeyError(f"pair {key} is not tracked")
        return self.filters[key].state_dict()

    def load_state_dict(self, state, buffer=False):
        """Restore (or add) the pair a :meth:`state_dict` names; returns the filter.

        ``buffer``: also make the checkpoint's buffer the scene's (every pair then reads the
        checkpoint's observations: what a fresh filter restoring a scene wants); without, the
        pair continues on the shared buffer as it is. The state is checked whole first (a
        one-line :class:`~particlepred.errors.DataError`), nothing changes on a bad one.
        """
        from particlepred.smc.state import apply_state, read_state

        key = state_pair(state)
        f = self.filters.get(key) or self._new_filter(key)
        new = read_state(f, state)  # raises before anything changes
        if not buffer:
            new["buffer"] = self.buffer
        apply_state(f, new)
        self.filters[key] = f
        if buffer:
            self._share_buffer(SceneBuffer.of(f.buffer))
        return self
