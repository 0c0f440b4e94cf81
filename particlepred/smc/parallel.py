"""Many pairs of one scene over several processes: :class:`ParallelMultiPairFilter`.

:class:`~particlepred.smc.multipair.MultiPairFilter` runs the CVAE once per tick for every pair,
but the rest of each pair's step (plan conditioning, the MPC and its Laplace density, rational
draws, weights, resampling) is the pair's own small-array arithmetic. It is bound by Python's
per-call cost, so a tick grows about linearly with the pairs in one process, whatever the
batching. A vehicle's computer has cores to spare; this filter spreads the pairs over
``workers`` processes:

- each worker holds a :class:`~particlepred.smc.multipair.MultiPairFilter` of its share of the
  pairs, and every worker is given every observation, so each holds the whole scene (a pair's
  surrounding vehicles may be any track);
- a new pair goes to the worker with the fewest pairs (the lowest index on a tie) and stays there
  until it is dropped;
- ``update`` sends the tick's observations and plans to every worker at once and gathers the
  results: one round trip per worker and tick. What comes back is the pairs' particle sets, about
  0.2 MB a pair at N = 1000.

**Bit-identity.** A pair's results are those of a single
:class:`~particlepred.smc.filter.PredictionFilter` seeded with
:func:`~particlepred.smc.multipair.pair_seed`, whatever the number of workers and whichever
worker holds it: a MultiPairFilter's pair does not depend on the other pairs it tracks
(:mod:`~particlepred.smc.multipair`), and every worker sees the same observations in the same
order. ``tests/test_parallel.py`` checks it. Two conditions: ``batch_features=False`` (the
default; batched features round with the number of pairs a worker holds), and a comparison
filter that runs torch on one thread, as the workers do (torch's sums round with its thread
count).

**Failures.** An error a worker raises comes back and is raised here, the worker carrying on
(a bad checkpoint changes nothing). Three things leave the workers out of step with each other
and make every later call raise, in one line, that the filter must be closed and started
again: a worker that dies (killed, out of memory: it takes its pairs with it), an error in any
worker during a tick (the others went on), and a call cut short (Ctrl-C) after a request that
changes a worker's state was sent. Ctrl-C itself reaches only this process: the workers ignore
it, and die with this process.

**Processes.** The workers are started with the ``spawn`` method, because torch's and OpenMP's
thread pools do not survive a ``fork``. Each runs torch on one thread: two threads on a busy
core make the CVAE pass up to 50× slower (``docs/filter.md``). They are daemons, so they end with
this process; :meth:`~ParallelMultiPairFilter.close` (or a ``with`` block) ends them earlier.
Starting them costs a few seconds (each imports torch and loads the models), once. Give at most
one worker per free core: this process only waits while they step. A script that builds one
does so under ``if __name__ == "__main__":``, as ``spawn`` re-imports the main module in every
worker.

Examples
--------
>>> from particlepred.adapters import Observation
>>> with ParallelMultiPairFilter.from_pretrained(n_particles=50, seed=0, workers=2) as m:
...     out = m.track([(60, 63), (60, 64)]).update(
...         [Observation(t=0.0, track_id=i, x=1000.0 + i, y=1000.0, vx=5.0, vy=0.0, heading=0.0,
...                      length=4.5, width=1.8) for i in (60, 63, 64)])
...     sorted(m.owner.values()), m.status[(60, 63)].reason
([0, 1], <UpdateReason.NOT_READY: 'not ready'>)
"""

from __future__ import annotations

import multiprocessing
import pickle
import time
from collections import deque

import numpy as np

from particlepred.errors import ParticlepredError
from particlepred.smc.filter import PredictionFilter
from particlepred.smc.multipair import MultiPairFilter, _pair_key, checked_plans, retrack, state_pair


def _update(m, z, plans):
    m.flags.clear()  # what this tick raised: every worker raises the same, the first's are kept
    out = m.update(z, plans)
    return out, m.status, list(m.flags), m.timings


# the requests that change a worker's state
_CHANGES = ("add", "drop", "update", "load_state_dict", "set_buffer")
# what a worker does for each request: (its MultiPairFilter, *arguments) -> the reply
_OPS = {
    "add": lambda m, key: m.add_pair(*key) and None,
    "drop": lambda m, key: m.drop_pair(*key) and None,
    "update": _update,
    "predict": lambda m, plans: m.predict(plans),
    "state_dict": lambda m, key: m.state_dict(key),
    "load_state_dict": lambda m, state, buffer: m.load_state_dict(state, buffer) and None,
    "buffer": lambda m: m.buffer,
    "set_buffer": lambda m, buf: m._share_buffer(buf),
    "pickle": lambda m: pickle.dumps(m),
}


START_TIMEOUT_S = 300.0  # a worker that has not loaded its filter by then is refused


def _serve(conn, blob):
    """A worker's loop: load its MultiPairFilter, then answer requests until told to close.
    Every reply carries its request's sequence number, so that the parent can drop a reply
    it stopped waiting for (an interrupted call) instead of taking it for the next one's."""
    from particlepred._interrupt import as_worker

    as_worker()
    import torch

    torch.set_num_threads(1)  # one per process: the workers already share the cores
    try:
        m = pickle.loads(blob)
    except Exception as exc:  # said to the parent, in one line, rather than only on stderr
        conn.send((0, "err", ParticlepredError(f"pair worker: could not load its filter: {type(exc).__name__}: {exc}")))
        return
    conn.send((0, "ok", None))  # ready
    while True:
        try:
            seq, op, args = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if op == "close":
            conn.send((seq, "ok", None))
            return
        try:
            reply = (seq, "ok", _OPS[op](m, *args))
        except Exception as exc:  # sent back and raised there, the worker carries on
            reply = (seq, "err", exc)
        try:
            conn.send(reply)
        except Exception as exc:  # an exception (or a result) that does not pickle
            conn.send((seq, "err", ParticlepredError(f"pair worker: its reply to {op} cannot be sent back: {exc}")))


class ParallelMultiPairFilter:
    """A :class:`~particlepred.smc.multipair.MultiPairFilter` whose pairs are spread over worker
    processes (module docstring): the same verbs (``add_pair``, ``drop_pair``, ``track``,
    ``update``, ``predict``, ``state_dict``, ``load_state_dict``, pickling), the same results.
    The pairs' filters and the buffers live in the workers, so there is no ``filters`` or
    ``buffer`` attribute here; :attr:`owner` says which worker holds a pair.

    Parameters
    ----------
    predictor, cost_model, routeset, n_particles, seed, batch_features, **kw
        As :class:`~particlepred.smc.multipair.MultiPairFilter`'s (checked here, in this process).
    workers : int
        Worker processes, >= 1.

    Attributes
    ----------
    owner : dict
        ``(ego, pred) ->`` the index of the worker that holds the pair, in the order the pairs were added.
    status : dict
        ``(ego, pred) ->`` :class:`~particlepred.smc.status.UpdateStatus` of the last ``update``.
    flags : deque of Flag
        Every observation the buffers dropped (each is also flagged to the pairs of its track).
    timings : dict
        Of the last ``update``: ``total`` (seconds, this process's wall time) and ``workers``,
        each worker's :attr:`MultiPairFilter.timings <particlepred.smc.multipair.MultiPairFilter>`.
    """

    def __init__(self, predictor, cost_model, routeset, n_particles=1000, seed=0, workers=2, batch_features=False,
                 **kw):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        if "buffer" in kw:
            raise ValueError("buffer: every worker holds its own copy of the scene's buffer; restore a "
                             "checkpoint's with load_state_dict(state, buffer=True)")
        template = MultiPairFilter(predictor, cost_model, routeset, n_particles, seed, batch_features=batch_features,
                                   **kw)
        # a pair's own filter, built and thrown away: its settings are refused here, before
        # any process starts, and not at the first add_pair in a worker
        PredictionFilter(predictor, cost_model, routeset, n_particles, seed=0, **kw)
        self._start(int(predictor.n_future), [pickle.dumps(template)] * workers, {})

    @classmethod
    def from_pretrained(cls, scenario="DR_USA_Roundabout_FT", horizon=1.0, n_particles=1000, seed=0, workers=2,
                        model=None, cost=None, routes=None, batch_features=False, allow_modified=None, **kw):
        """A parallel multi-pair filter with the shipped artifacts (see
        :meth:`PredictionFilter.from_pretrained <particlepred.smc.filter.PredictionFilter.from_pretrained>`;
        ``allow_modified`` is for loading them only)."""
        m = MultiPairFilter.from_pretrained(scenario, horizon, n_particles, seed, model, cost, routes, batch_features,
                                            allow_modified=allow_modified, **kw)
        return cls(m.predictor, m.cost_model, m.routeset, n_particles, seed, workers, batch_features, **kw)

    def _start(self, n_future, blobs, owner, status=None, flags=(), timings=None):
        self.n_future, self.owner = n_future, dict(owner)
        self.status, self.flags, self.timings = dict(status or {}), deque(flags, maxlen=1000), dict(timings or {})
        ctx = multiprocessing.get_context("spawn")
        self._conns, self._procs, self._lost, self._seq = [], [], None, 0
        try:
            for blob in blobs:
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_serve, args=(child, blob), daemon=True, name="particlepred-pairs")
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
            for i, conn in enumerate(self._conns):  # every worker ready, or its start-up error raised here
                if not conn.poll(START_TIMEOUT_S):
                    raise ParticlepredError(f"pair worker {i} did not start within {START_TIMEOUT_S:g} s")
                try:
                    _, status_i, value = conn.recv()
                except (EOFError, OSError):
                    status_i, value = "err", self._dead(i)
                if status_i == "err":
                    raise value
        except BaseException:
            self.close(timeout=1.0)
            raise

    @property
    def workers(self):
        """The number of worker processes."""
        return len(self._conns)

    @property
    def pairs(self):
        """The tracked pairs, in the order they were added."""
        return list(self.owner)

    # -- talking to the workers -----------------------------------------------------------
    def _dead(self, i):
        p = self._procs[i]
        p.join(0.1)
        self._lost = ParticlepredError(f"pair worker {i} (pid {p.pid}) is gone (exit code {p.exitcode}); "
                                       "its pairs are lost: close this filter and start a new one")
        return self._lost

    def _ask(self, requests, in_step=False):
        """Send ``{worker: (op, args)}`` to every listed worker, then gather their replies in
        that order; the first error is raised once every reply is in.

        Some states leave the workers out of step with each other, and the filter unusable
        (every later call says why, in one line): a worker gone; an exchange cut short (a
        request that cannot be sent, Ctrl-C) while a request that changes a worker's state may
        have been carried out; and, with ``in_step`` (a verb every worker carries out: a tick),
        an error in any one worker while the others went on.
        """
        if not self._conns:
            raise ParticlepredError("this ParallelMultiPairFilter is closed")
        if self._lost is not None:
            raise self._lost
        self._seq += 1
        seq, sent, replies, error = self._seq, [], [], None
        try:
            for i, (op, args) in requests.items():
                try:
                    self._conns[i].send((seq, op, args))  # pickled whole before anything is written
                except (BrokenPipeError, OSError):
                    error = error or self._dead(i)
                    break
                sent.append(i)
            else:
                for i in sent:
                    while True:
                        try:
                            got, status, value = self._conns[i].recv()
                        except (EOFError, OSError):
                            got, status, value = seq, "err", self._dead(i)
                        if got == seq:
                            break  # else the reply to a call that was cut short: dropped
                    replies.append(value)
                    if status == "err" and error is None:
                        error = value
                        if in_step:
                            self._lost = ParticlepredError(
                                f"pair worker {i} failed in {requests[i][0]} while the others went on "
                                f"({type(value).__name__}: {value}): close this filter and start a new one")
        except BaseException as exc:
            if sent and any(requests[i][0] in _CHANGES for i in sent):
                self._lost = ParticlepredError(f"a call to the pair workers was cut short ({type(exc).__name__}); "
                                               "their state is unknown: close this filter and start a new one")
            raise
        if error is not None:
            raise error
        return replies

    def _all(self, op, *args, per=None):
        """The same request to every worker (``per``: each its own last argument); the replies."""
        return self._ask({i: (op, (*args, per[i]) if per is not None else args) for i in range(self.workers)})

    def _call(self, i, op, *args):
        return self._ask({i: (op, args)})[0]

    # -- the pairs ------------------------------------------------------------------------
    def _least_loaded(self):
        """The worker a new pair goes to: the one with the fewest pairs, the lowest index on a tie."""
        load = [0] * self.workers
        for i in self.owner.values():
            load[i] += 1
        return load.index(min(load))

    def add_pair(self, ego_id, pred_id):
        """Track the pair from the next ``update`` on, on the worker with the fewest pairs (a
        pair already tracked is left as it is). Returns the filter."""
        key = _pair_key((ego_id, pred_id))
        if key not in self.owner:
            i = self._least_loaded()
            self._call(i, "add", key)
            self.owner[key] = i
        return self

    def drop_pair(self, ego_id, pred_id):
        """Stop tracking the pair (its state is forgotten). Returns the filter."""
        key = _pair_key((ego_id, pred_id))
        if key not in self.owner:
            raise KeyError(f"pair {key} is not tracked")
        self._call(self.owner[key], "drop", key)
        del self.owner[key]
        self.status.pop(key, None)
        return self

    def track(self, pairs):
        """Track exactly ``pairs``: new ones are added, those no longer listed dropped, the
        others carry on. Returns the filter."""
        return retrack(self, self.owner, pairs)

    def _plans(self, plans):
        """Per worker, the plans of its pairs, every one checked before anything changes."""
        per = [{} for _ in range(self.workers)]
        for key, plan in checked_plans(plans, self.owner, self.n_future).items():
            # as an array (non-finite values kept, for the worker's filter to flag): what is
            # sent cannot then fail to pickle after another worker has been given its plans
            per[self.owner[key]][key] = None if plan is None else np.asarray(plan, dtype=np.float64)
        return per

    # -- the verbs ------------------------------------------------------------------------
    def update(self, z, plans=None):
        """Assimilate this tick's observations and advance every tracked pair, the workers in
        parallel: as :meth:`MultiPairFilter.update <particlepred.smc.multipair.MultiPairFilter.update>`.

        Returns
        -------
        dict
            ``(ego, pred) ->`` the pair's :class:`~particlepred.smc.filter.StepResult` or None,
            in the order the pairs were added; why: ``self.status[pair]``.
        """
        per = self._plans(plans)
        z = [z] if hasattr(z, "track_id") else list(z)  # an iterator goes to every worker
        t0 = time.perf_counter()
        replies = self._ask({i: ("update", (z, per[i])) for i in range(self.workers)}, in_step=True)
        results, status = {}, {}
        for out, st, _, _ in replies:
            results.update(out)
            status.update(st)
        self.flags.extend(replies[0][2])
        self.status = {key: status[key] for key in self.owner}
        self.timings = {"total": time.perf_counter() - t0, "workers": [r[3] for r in replies]}
        return {key: results[key] for key in self.owner}

    def predict(self, plans=None):
        """Each pair's particle set for the horizon after its newest observed time, or None
        before its first step (``plans`` as in :meth:`update`)."""
        out = {}
        for r in self._all("predict", per=self._plans(plans)):
            out.update(r)
        return {key: out[key] for key in self.owner}

    # -- checkpoints ----------------------------------------------------------------------
    def state_dict(self, pair):
        """One pair's stream state, as :meth:`MultiPairFilter.state_dict
        <particlepred.smc.multipair.MultiPairFilter.state_dict>` writes it."""
        key = _pair_key(pair)
        if key not in self.owner:
            raise KeyError(f"pair {key} is not tracked")
        return self._call(self.owner[key], "state_dict", key)

    def load_state_dict(self, state, buffer=False):
        """Restore (or add) the pair a :meth:`state_dict` names, as :meth:`MultiPairFilter.load_state_dict
        <particlepred.smc.multipair.MultiPairFilter.load_state_dict>`; with ``buffer`` every
        worker then reads the checkpoint's observations. Returns the filter."""
        key = state_pair(state)
        i = self.owner[key] if key in self.owner else self._least_loaded()
        self._call(i, "load_state_dict", state, buffer)  # checked whole there first: a bad one changes nothing
        self.owner[key] = i
        if buffer:
            buf = self._call(i, "buffer")
            self._ask({j: ("set_buffer", (buf,)) for j in range(self.workers) if j != i})
        return self

    def __getstate__(self):
        """Every worker's MultiPairFilter (its pairs and its buffer) and who holds which pair:
        unpickling starts new workers that carry on bit for bit."""
        return {"n_future": self.n_future, "blobs": self._all("pickle"), "owner": self.owner, "status": self.status,
                "flags": list(self.flags), "timings": self.timings}

    def __setstate__(self, state):
        self._start(state["n_future"], state["blobs"], state["owner"], state.get("status"), state.get("flags", ()),
                    state.get("timings"))

    # -- the processes --------------------------------------------------------------------
    def close(self, timeout=5.0):
        """End the workers (their pairs are lost): asked to, then terminated, then killed, all
        within about ``timeout`` + 2 s. Idempotent."""
        conns, procs = getattr(self, "_conns", []), getattr(self, "_procs", [])
        self._conns, self._procs = [], []
        for c in conns:
            try:
                c.send((-1, "close", ()))
            except (BrokenPipeError, OSError):
                pass
        deadline = time.monotonic() + timeout
        for p in procs:
            p.join(max(deadline - time.monotonic(), 0.0))
        for stop in ("terminate", "kill"):
            alive = [p for p in procs if p.is_alive()]
            for p in alive:
                getattr(p, stop)()
            for p in alive:
                p.join(1.0)
        for c in conns:
            c.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close(timeout=1.0)
        except Exception:  # interpreter shutdown: the daemons end with it anyway
            pass
