"""Shards of a command run in this process, on local worker processes or as Ray tasks, with the
same results whichever runs them.

A *task function* is a module-level function of one picklable argument (so a fresh process
can import it by name); a *shard* is one such argument, one recording for the commands.
:meth:`Runner.map` returns the results in the shards' order whatever the engine, so whatever
merges them sees the same sequence, and a failure surfaces as the error of the first failing
shard in that order: the one the serial run would have stopped at, with its message.

The engines (:class:`Engine`):

- ``workers=1`` (the default): every shard in this process, one after another;
- ``workers=N``: this process and ``N - 1`` local ones
  (:class:`concurrent.futures.ProcessPoolExecutor`, started with ``spawn``: no torch state
  forked half-initialised), each with the torch thread count of this process, Ctrl-C ignored
  (the parent handles it) and ended by the kernel if the parent dies; this process takes the
  shards from the back of the list, the others from the front;
- ``kind="ray"``: Ray tasks of one CPU each, on the cluster already initialised in this
  process, the one at ``address``, or a local one of ``workers`` CPUs started for the run
  (Ray is an optional extra: ``pip install -e ".[ray]"``).

Bit-identical results need the same arithmetic everywhere: the same torch thread count
(a matrix product splits its sums by thread) and seeds that belong to a shard's content
(a recording, a pair), never to a worker. A progress bar (stderr, only when it is a terminal)
counts the shards done and the windows they held.

Examples
--------
>>> with Runner(Engine()) as run:
...     run.map(abs, [-2, 3, -5])
[2, 3, 5]
"""

from __future__ import annotations

import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass

from particlepred.errors import ParticlepredError

ENGINES = ("local", "ray")
RAY_MISSING = '--engine ray needs Ray, an optional extra: pip install -e ".[ray]"'


@dataclass(frozen=True)
class Engine:
    """How to run shards.

    Parameters
    ----------
    workers : int or None
        Local processes, this one included (``kind="local"``; None or 1: this process alone), or
        the most Ray tasks in flight at once and the CPUs of a local Ray cluster started for the
        run (None: Ray's default, every core).
    kind : {"local", "ray"}
    address : str or None
        An existing Ray cluster (``ray.init(address=...)``; ``"auto"`` finds a local one).
    threads : int
        torch's intra-op threads in every worker; the serial run's count, for the same sums.
    progress : bool or None
        Draw the progress bar (None: when stderr is a terminal).
    """

    workers: int | None = None
    kind: str = "local"
    address: str | None = None
    threads: int = 1
    progress: bool | None = None

    def __post_init__(self):
        if self.kind not in ENGINES:
            raise ParticlepredError(f"--engine {self.kind!r}: choose from {', '.join(ENGINES)}")
        if self.workers is not None and (not isinstance(self.workers, int) or self.workers < 1):
            raise ParticlepredError(f"--workers {self.workers!r}: expected an integer >= 1")
        if self.address is not None and self.kind != "ray":
            raise ParticlepredError("--ray-address names a Ray cluster: add --engine ray")

    @property
    def serial(self):
        return self.kind == "local" and (self.workers or 1) == 1


def require_ray():
    """Import Ray, or one line naming the extra that installs it."""
    try:
        import ray
    except ImportError:
        raise ParticlepredError(RAY_MISSING) from None
    return ray


class Progress:
    """``label: 3/4 recordings, 812 windows`` redrawn in place on ``stream`` (default stderr),
    only when it is a terminal (or ``enabled``): a log or a test's captured stderr stays one
    line per message.

    Examples
    --------
    >>> import io
    >>> out = io.StringIO()
    >>> bar = Progress("scenes", 2, stream=out, enabled=True)
    >>> bar.advance(5); bar.advance(7); bar.close()
    >>> out.getvalue().split("\\r")[-1]
    'scenes: 2/2 recordings, 12 windows\\n'
    """

    def __init__(self, label, total, stream=None, enabled=None, unit="recordings"):
        self.stream = sys.stderr if stream is None else stream
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled, self.label, self.total, self.unit = enabled, label, total, unit
        self.done, self.windows, self._shown = 0, 0, 0.0
        self._draw(force=True)

    def advance(self, windows=0):
        self.done += 1
        self.windows += int(windows or 0)
        self._draw(force=self.done == self.total)

    def _draw(self, force=False):
        if not self.enabled or (not force and time.monotonic() - self._shown < 0.1):
            return
        self._shown = time.monotonic()
        self.stream.write(f"\r{self.label}: {self.done}/{self.total} {self.unit}, {self.windows} windows")
        self.stream.flush()

    def close(self):
        if self.enabled:
            self._draw(force=True)
            self.stream.write("\n")
            self.stream.flush()
            self.enabled = False


def _prepare(threads):
    """A worker's arithmetic set up as the parent's: torch's thread count (before torch loads,
    through the environment, and after it)."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)


def _init_worker(threads, warm=None):
    """The process pool's initializer: the parent's thread count, Ctrl-C left to the parent
    (its handler prints the one line and removes partial outputs), death with the parent
    (Linux: PR_SET_PDEATHSIG), so an interrupted run leaves no worker behind, and the warm-up
    ``warm = (fn, arg)``: ``fn(arg)``, the imports and loads its shards will need, done while the
    parent still prepares them (a failure there is left for the shard itself to report)."""
    from particlepred._interrupt import as_worker

    as_worker()
    import warnings

    # a data warning (a recorded yaw turned round) as one line, once per message, as the CLI
    # prints its own: a worker reads its recordings again and would repeat it in Python's format
    warnings.formatwarning = lambda message, *a, **k: f"particlepred: warning: {message}\n"
    warnings.simplefilter("once", UserWarning)
    _prepare(threads)
    if warm is not None:
        try:
            warm[0](warm[1])
        except Exception:  # noqa: BLE001 - the shard that needs it raises it, in order
            pass


def _noop(_):
    return None


def _quiet_resource_tracker():
    """Start multiprocessing's resource tracker (the pool's queues register their semaphores
    with it) with its leak warning off: after a Ctrl-C this process ends at once (``os._exit``,
    :mod:`particlepred._interrupt`), the tracker then frees the pool's semaphores as it should,
    and its warning would follow the command's one ``interrupted`` line on stderr."""
    from multiprocessing import resource_tracker

    quiet = "ignore::UserWarning:multiprocessing.resource_tracker"
    before = os.environ.get("PYTHONWARNINGS")
    os.environ["PYTHONWARNINGS"] = f"{before},{quiet}" if before else quiet  # read by the tracker at its start
    try:
        resource_tracker.ensure_running()
    finally:
        if before is None:
            os.environ.pop("PYTHONWARNINGS", None)
        else:
            os.environ["PYTHONWARNINGS"] = before


def call(fn, task, threads=None):
    """Run one shard in a worker: ``(True, result)``, or ``(False, error)`` for an error the
    user can cause (a :class:`ParticlepredError` or an :class:`OSError`), which the parent
    raises as the serial run would. Anything else is a bug and propagates with its traceback."""
    if threads is not None:
        _prepare(threads)
    try:
        return True, fn(task)
    except (ParticlepredError, OSError) as exc:
        return False, exc


class Runner:
    """Runs task functions over shards with one :class:`Engine`. The local processes start on
    entry (each runs ``warm = (fn, arg)``, ``fn(arg)``, first: the imports and loads its shards
    will need, while the caller prepares them), the Ray connection on the first :meth:`map`;
    both are kept for the next maps (the commands map twice: extraction, then scoring) and
    ended on exit.

    Examples
    --------
    >>> with Runner(Engine(workers=1)) as run:
    ...     run.map(len, ["ab", "c"], label="demo", count=lambda n: n)
    [2, 1]
    """

    def __init__(self, engine=None, warm=None):
        self.engine = engine or Engine()
        self.warm = warm
        self._pool = None
        self._warming = []
        self._ray = None
        self._ray_started = False

    def __enter__(self):
        self.start()
        return self

    def start(self):
        """Start the local processes now (they warm up while the caller loads its inputs); a
        no-op for the serial and the Ray engines."""
        if self._pool is None and not self.engine.serial and self.engine.kind == "local":
            from concurrent.futures import ProcessPoolExecutor
            import multiprocessing

            _quiet_resource_tracker()
            n = self.engine.workers - 1  # and this process (see _map_pool)
            self._pool = ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_init_worker, initargs=(self.engine.threads, self.warm))
            # the pool starts one process per submission; each no-op is done once its process is warm
            self._warming = [self._pool.submit(_noop, None) for _ in range(n)]

    def __exit__(self, kind, value, tb):
        self.close(abort=kind is not None)
        return False

    def close(self, abort=False):
        """End the workers at once: every map has returned (a worker writes nothing outside a
        shard), or (``abort``) the command failed and nobody will read the shards still
        running; a worker's own exit (freeing torch, numba, the loaded model) takes seconds
        this process need not wait for."""
        if self._pool is not None:
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                proc.terminate()
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._ray_started:
            self._ray.shutdown()
            self._ray_started = False

    def map(self, fn, tasks, label="shards", count=None, unit="recordings"):
        """``[fn(t) for t in tasks]`` on the engine, in the tasks' order.

        Parameters
        ----------
        fn : callable
            A module-level function (workers import it by name).
        tasks : sequence
            Picklable arguments, one per shard.
        label : str
            The progress bar's name.
        count : callable, optional
            The windows a result holds, for the progress bar.
        """
        tasks = list(tasks)
        bar = Progress(label, len(tasks), enabled=self.engine.progress, unit=unit)
        tick = lambda r: bar.advance(count(r) if count else 0)  # noqa: E731
        try:
            if self.engine.serial or not tasks:
                out = []
                for t in tasks:
                    out.append(fn(t))
                    tick(out[-1])
                return out
            if self.engine.kind == "ray":
                return self._map_ray(fn, tasks, tick)
            return self._map_pool(fn, tasks, tick)
        finally:
            bar.close()

    def wait_ready(self, timeout=None):
        """Wait until the local processes are warm (their ``warm`` done); True when they are."""
        self.start()
        return not wait(self._warming, timeout=timeout)[1]

    # -- local processes ------------------------------------------------------------------
    def _map_pool(self, fn, tasks, tick):
        """The shards on the pool's processes, taken from the front, and on this process, taken
        from the back: it is warm (its imports and artifacts loaded), where a new process pays
        seconds for them, so ``workers=N`` is this process and N - 1 others."""
        from concurrent.futures.process import BrokenProcessPool

        self.start()
        got = _Outcomes(len(tasks), tick)
        todo, running = list(range(len(tasks))), {}
        cap = 2 * (self.engine.workers - 1)  # one shard running and one queued per process
        record = got.record

        try:
            while todo or running:
                first = got.first
                if first is not None:  # the serial run stops at the first failure: only shards before it matter
                    todo = [i for i in todo if i < first]
                    for f in [f for f, i in running.items() if i > first]:
                        f.cancel()
                        running.pop(f)
                mine = todo.pop() if todo else None  # this process's next shard, before the others queue theirs
                # the others get shards once warm: until then this process may well do them all
                while todo and len(running) < cap and all(f.done() for f in self._warming):
                    i = todo.pop(0)
                    running[self._pool.submit(call, fn, tasks[i])] = i
                if mine is not None:
                    record(mine, *call(fn, tasks[mine]))
                    done = [f for f in running if f.done()]
                elif running:
                    done = wait(running, return_when=FIRST_COMPLETED)[0]
                else:
                    break
                for f in done:
                    i = running.pop(f)
                    if got.first is None or i < got.first:
                        record(i, *f.result())
        except BrokenProcessPool:
            self.close(abort=True)
            raise ParticlepredError("a worker process ended abruptly (out of memory, or killed); "
                                    "rerun with fewer --workers") from None
        return got.values()

    # -- Ray ----------------------------------------------------------------------------------
    def _map_ray(self, fn, tasks, tick):
        ray = self._connect()
        remote = ray.remote(num_cpus=1, max_retries=0)(call)
        limit = self.engine.workers or len(tasks)
        refs, pending, nxt = {}, set(), 0
        got = _Outcomes(len(tasks), tick)
        while nxt < len(tasks) or pending:
            while nxt < len(tasks) and len(pending) < limit and (got.first is None or nxt < got.first):
                ref = remote.remote(fn, tasks[nxt], self.engine.threads)
                refs[ref], nxt = nxt, nxt + 1
                pending.add(ref)
            if not pending:
                break
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                pending.discard(ref)
                got.record(refs[ref], *ray.get(ref))
        return got.values()

    def _connect(self):
        ray = self._ray or require_ray()
        self._ray = ray
        if not ray.is_initialized():
            _probe(self.engine.address)
            import logging

            kw = dict(address=self.engine.address, include_dashboard=False, logging_level=logging.ERROR,
                      log_to_driver=False, configure_logging=True)
            if self.engine.address is None and self.engine.workers:
                kw["num_cpus"] = self.engine.workers
            try:
                ray.init(**kw)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                where = self.engine.address or "a local cluster"
                raise ParticlepredError(f"--engine ray: cannot start or reach {where} "
                                        f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
            self._ray_started = True
        return ray


def _probe(address, timeout=3.0):
    """One line where ``address`` names a host and port nothing answers on: Ray itself would
    retry its connection for minutes, printing as it goes. ``auto`` and a missing address are
    Ray's to resolve (it fails at once where there is no cluster).

    Examples
    --------
    >>> _probe(None), _probe("auto")
    (None, None)
    """
    import re
    import socket

    m = re.fullmatch(r"(?:ray://)?\[?([^\]/]+?)\]?:(\d+)", address or "")
    if m is None:
        return None
    try:
        socket.create_connection((m.group(1), int(m.group(2))), timeout=timeout).close()
    except (OSError, ValueError) as exc:
        raise ParticlepredError(f"--ray-address {address}: no Ray cluster answers there "
                                f"({getattr(exc, 'strerror', None) or exc})") from None
    return None


class _Outcomes:
    """The shards' results in task order, and the first failure: the serial run stops at the
    first recording that fails, so of several failures the earliest in order is the one raised."""

    def __init__(self, n, tick):
        self.results, self.errors, self.first, self.tick = [None] * n, {}, None, tick

    def record(self, i, ok, value):
        """Shard ``i`` ended: ``ok`` and its value, or not and its exception."""
        if ok:
            self.results[i] = value
            self.tick(value)
        else:
            self.errors[i] = value
            self.first = i if self.first is None else min(self.first, i)

    def values(self):
        """The results, or the first failure raised."""
        if self.first is not None:
            raise self.errors[self.first]
        return self.results
