"""Ctrl-C for the command line: exit 130 with one line, wherever the interrupt lands, and leave
no partial output behind.

Python's default SIGINT handler raises ``KeyboardInterrupt`` at whatever bytecode runs next.
Inside numba's compiler, torch or a library's ``except Exception`` that exception can be
swallowed or turned into another one (a numba ``SystemError`` was seen), so the command would
carry on or end in a traceback. While :func:`handling` is active the handler does not raise:
it removes the temporary files and folders that are being written (every writer registers
them, :func:`register`), prints one line and ends the process with ``os._exit(130)``. A commit
(the renames that put finished outputs in place) runs inside :func:`deferred`: an interrupt
that arrives then waits for the commit to finish, so an output is either complete or absent.

Outside :func:`handling` (the library used from Python) nothing changes: registering is a
set insertion, and Ctrl-C raises ``KeyboardInterrupt`` as usual.
"""

from __future__ import annotations

import os
import shutil
import signal
import sys
import threading
from contextlib import contextmanager

EXIT_CODE = 130  # 128 + SIGINT, the shells' convention

_temps: set = set()
_state = {"message": None, "critical": 0, "pending": False}


def register(path):
    """Note a temporary file or folder that an interrupt must remove."""
    _temps.add(os.fspath(path))


def release(path):
    """Forget ``path`` (it was renamed into place or removed)."""
    _temps.discard(os.fspath(path))


@contextmanager
def deferred():
    """Run a commit without being cut in half: an interrupt waits for its end."""
    _state["critical"] += 1
    try:
        yield
    finally:
        _state["critical"] -= 1
        if _state["critical"] == 0 and _state["pending"]:
            _exit()


def _cleanup():
    for path in list(_temps):
        try:
            if os.path.isdir(path) and not os.path.islink(path):
                shutil.rmtree(path, ignore_errors=True)
            elif os.path.lexists(path):
                os.remove(path)
        except OSError:  # best effort: the process is ending
            pass
        _temps.discard(path)


def _exit():
    _cleanup()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    try:
        os.write(2, (_state["message"] + "\n").encode())
    finally:
        os._exit(EXIT_CODE)


def _handler(signum, frame):
    if _state["critical"]:
        _state["pending"] = True
        return
    _exit()


@contextmanager
def handling(message):
    """Within this block, SIGINT removes the registered temporaries, prints ``message`` and
    exits 130. Installed only from the main thread (signal handlers can only be set there);
    the previous handler is restored on the way out."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, _handler)
    _state["message"], _state["pending"] = message, False
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        _state["message"] = None


@contextmanager
def staged_dir(path):
    """Yield a temporary folder beside ``path``; on success its files replace those of ``path``
    (created if absent), on error or interrupt it is removed. A multi-file output (a model
    folder, the demo's figures) is then either all there or not written at all.

    Examples
    --------
    >>> import pathlib, tempfile
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "run"
    >>> with staged_dir(out) as tmp:
    ...     _ = (pathlib.Path(tmp) / "a.json").write_text("{}")
    >>> sorted(p.name for p in out.iterdir())
    ['a.json']
    """
    import tempfile

    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path) and not os.path.isdir(path):
        raise NotADirectoryError(f"{path}: exists and is not a folder")
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(dir=parent, prefix=".tmp-" + os.path.basename(path) + "-")
    register(tmp)
    try:
        yield tmp
        with deferred():
            if not os.path.exists(path):
                os.chmod(tmp, 0o755)  # mkdtemp makes folders private; outputs are meant to be shared
                os.replace(tmp, path)  # one rename: the whole folder appears at once
            else:  # a re-run into an existing folder: each file replaced atomically, others kept
                for name in os.listdir(tmp):
                    os.replace(os.path.join(tmp, name), os.path.join(path, name))
    finally:
        if os.path.exists(tmp):
            shutil.rmtree(tmp, ignore_errors=True)
        release(tmp)


def as_worker():
    """In a worker process: Ctrl-C is left to the parent (a terminal sends it to the whole
    process group; the parent decides what an interrupt ends), and the worker dies with the
    parent (Linux: PR_SET_PDEATHSIG), so an interrupted or killed parent leaves none behind."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # another libc: the parent's own shutdown still ends them
            pass
