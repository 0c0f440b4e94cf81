"""Atomic file output: write to a temp file in the target folder, then rename over the target.

A crash or an error mid-write never leaves a half-written artifact behind, and no temp file is
left behind either. What the target path names decides how it is written:

- a regular file, or nothing yet: written to a temp file beside it, then renamed over it;
- a symlink: resolved (:func:`os.path.realpath`), and the file it points to is replaced as
  above, so the link stays a link (a rename over the link itself would turn it into a plain
  file and leave its target stale);
- a FIFO, a character device, a socket (``/dev/null``, a named pipe, a shell's ``>(...)``),
  or a path naming a file some process holds open (``/dev/stdout``, ``/dev/fd/N``,
  ``/proc/...``): written through, the finished content copied into it (truncating it where
  it is a regular file, as ``open(path, "w")`` would). Replacing such a node would destroy it
  (run as root: swap a device for a plain file) and its reader would never see the output.
  This is not atomic, but nothing reaches the node before the content is complete;
- a directory: refused.

Every failure (a directory, ``/dev/full``, no permission, a full disk) is an
:class:`~particlepred.errors.OutputError`: one line naming the path and the problem.
"""

from __future__ import annotations

import os
import shutil
import stat
import tempfile
from contextlib import contextmanager, suppress

from particlepred._interrupt import deferred, register, release
from particlepred.errors import OutputError

_CHUNK = 1 << 20


def _reason(exc):
    return exc.strerror or str(exc) or type(exc).__name__


def writes_through(path):
    """True where ``path`` is written into rather than replaced (see the module docstring); a
    directory raises OutputError."""
    try:
        st = os.stat(path)  # follows links: what the writer would reach
    except FileNotFoundError:
        return False
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({_reason(exc)})") from None
    if stat.S_ISDIR(st.st_mode):
        raise OutputError(f"{path}: is a directory, not a file to write")
    return not stat.S_ISREG(st.st_mode) or _names_open_file(path)


def _names_open_file(path):
    """True for a path into ``/proc`` or a ``/dev`` link out of ``/dev`` (``/dev/stdout``,
    ``/dev/fd/N``): it names a file some process holds open, which a rename would detach it
    from, even where that is a regular file (``> out.txt``)."""
    path = os.path.abspath(path)
    return path.startswith("/proc/") or (path.startswith("/dev/") and not os.path.realpath(path).startswith("/dev/"))


@contextmanager
def atomic_path(path, suffix=""):
    """Yield a temporary path to write; on success its content lands in ``path``, on error it is removed.

    Parameters
    ----------
    path : str or os.PathLike
        The output. A symlink is followed; a FIFO or device is written through (module docstring).
    suffix : str
        Of the temp file (default: that of ``path``), for writers that go by the extension
        (``np.savez`` appends ``.npz`` to a name without it).

    Raises
    ------
    OutputError
        ``path`` is a directory or cannot be written; the message names ``path``.

    Examples
    --------
    >>> import pathlib, tempfile
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "out.txt"
    >>> with atomic_path(target) as tmp:
    ...     _ = pathlib.Path(tmp).write_text("done")
    >>> target.read_text()
    'done'
    """
    path = os.fspath(path)
    suffix = suffix or os.path.splitext(path)[1]
    through = writes_through(path)
    if through:
        real, folder = path, tempfile.gettempdir()  # the node's own folder (/dev) is no place for a temp file
    else:
        real = os.path.realpath(path)  # through symlinks: the link stays, the file it names is replaced
        if os.path.isdir(real):
            raise OutputError(f"{path}: is a directory, not a file to write")
        folder = os.path.dirname(real)
    where = path if real in (path, os.path.abspath(path)) else f"{path} (-> {real})"
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=suffix)
        os.close(fd)
    except OSError as exc:
        raise OutputError(f"{where}: cannot write ({_reason(exc)})") from None
    register(tmp)  # a Ctrl-C in the CLI exits at once: it removes the temp file, not this finally
    try:
        try:
            yield tmp
        except OutputError:
            raise
        except OSError as exc:  # the writer's own error names the temp file, not the output
            raise OutputError(f"{where}: cannot write ({_reason(exc)})") from None
        try:
            if through:  # not deferred: a FIFO without a reader blocks, and Ctrl-C must still end it
                _copy_into(tmp, path)
            else:
                with deferred():  # an interrupt waits for the rename: the output is whole or untouched
                    os.chmod(tmp, 0o644)  # mkstemp makes files private; artifacts are meant to be shared
                    os.replace(tmp, real)
        except OSError as exc:
            raise OutputError(f"{where}: cannot write ({_reason(exc)})") from None
    finally:
        with suppress(OSError):  # gone where it was renamed into place; best effort otherwise
            os.remove(tmp)
        release(tmp)


def _copy_into(src, path):
    """Copy ``src`` into the existing node ``path``, opened without O_CREAT: should the node
    vanish meanwhile, a plain file is not quietly made in its place."""
    fd = os.open(path, os.O_WRONLY | os.O_TRUNC | getattr(os, "O_BINARY", 0))
    with open(src, "rb") as fin, open(fd, "wb", closefd=True) as fout:
        shutil.copyfileobj(fin, fout, _CHUNK)
