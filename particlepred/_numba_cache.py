"""Where numba keeps the compiled kernels when the install is read-only.

The kernels are ``@njit(signature, cache=True)``: with an explicit signature numba compiles
(or loads from its cache) as it decorates, when the kernel module is imported, so the cache
folder has to be settled before the first decorator runs. numba stores them in the
``__pycache__`` beside the module, else in the user's cache folder (``~/.cache/numba``);
where neither can be written (a read-only install run with a read-only ``HOME``: a container,
a CI sandbox) it refuses to decorate the function at all (``RuntimeError: cannot cache
function ... no locator available``), so the first Frenet conversion would fail. :func:`cache_for` is called by each
kernel module before its first ``@njit``: when ``NUMBA_CACHE_DIR`` is unset and numba would find
no place of its own, it points ``numba.config.CACHE_DIR`` at a private per-user folder in the
temp directory, and where even that is impossible it says to compile uncached.

``numba.config.CACHE_DIR`` is process-wide: once set here, other packages' cached kernels
compiled later in the process are kept there too. It is set only where numba would otherwise
have refused to cache particlepred's kernels, i.e. where nothing of numba's own is writable.

Only the kernel modules import this (they load lazily), so ``import particlepred`` stays free
of numba.
"""

from __future__ import annotations

import atexit
import os
import shutil
import stat
import tempfile

_DIR_PREFIX = "particlepred-numba-cache-"


def _writable(folder):
    """True if files can be created in ``folder`` (made if missing), tested the way numba
    tests its own cache folders: by creating one, since ``os.access`` is wrong for root and
    for read-only mounts."""
    try:
        os.makedirs(folder, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
    except OSError:
        return False
    return True


def _private_dir(path):
    """``path`` as a folder that only this user can write, or None.

    numba's cache index is a pickle: a folder in a shared temp directory that someone else made
    (or can write to) could hand this process code to run, so such a folder is never used.
    """
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    except OSError:
        return None
    try:
        st = os.lstat(path)
    except OSError:
        return None
    getuid = getattr(os, "getuid", None)
    if not stat.S_ISDIR(st.st_mode) or (getuid is not None and st.st_uid != getuid()) or \
            st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return None
    return path if _writable(path) else None


def _temp_cache_dir():
    """A writable per-user cache folder in the temp directory, or None where there is none.

    The shared name (``particlepred-numba-cache-<uid>``) keeps the compiled code between
    processes; where that name is taken by someone else, a fresh folder for this process alone
    (removed at exit) still lets numba compile, only without reuse.
    """
    try:
        tmp = tempfile.gettempdir()  # raises where no temp directory is writable
    except OSError:
        return None
    user = os.getuid() if hasattr(os, "getuid") else os.environ.get("USERNAME", "user")
    shared = _private_dir(os.path.join(tmp, f"{_DIR_PREFIX}{user}"))
    if shared is not None:
        return shared
    try:
        own = tempfile.mkdtemp(prefix=_DIR_PREFIX, dir=tmp)
    except OSError:
        return None
    atexit.register(shutil.rmtree, own, ignore_errors=True)
    return own


def cache_for(module_file):
    """Make numba's ``cache=True`` work for the kernels of ``module_file``; return whether to cache.

    Parameters
    ----------
    module_file : str
        ``__file__`` of the kernel module about to define its ``@njit`` functions.

    Returns
    -------
    bool
        True where numba has a writable cache folder (its own, ``NUMBA_CACHE_DIR`` or the one
        set here); False where none exists, so the kernels compile uncached instead of failing.
    """
    import numba  # the kernel module imports it next anyway

    if numba.config.CACHE_DIR:  # NUMBA_CACHE_DIR, the user's choice, or set here before
        return True
    if _writable(os.path.join(os.path.dirname(os.path.abspath(module_file)), "__pycache__")):
        return True
    from numba.misc.appdirs import AppDirs

    if _writable(AppDirs(appname="numba", appauthor=False).user_cache_dir):
        return True
    folder = _temp_cache_dir()
    if folder is None:
        return False
    # numba read NUMBA_CACHE_DIR at its import; setting the config value is what its locators
    # read at decoration time (os.environ would only be seen on numba's next reload)
    numba.config.CACHE_DIR = folder
    return True
