"""The numba kernels compiled ahead of time, at install, so that a fresh process compiles nothing.

The kernels of :mod:`particlepred.geometry._kernels` and :mod:`particlepred.planning._kernels`
are plain Python under numba's ``nopython`` rules, each with one explicit signature. Compiled
just in time they cost a fresh install about 5 s of its first step (numba compiles every kernel
once per process until its cache is written), most of a cold start. ``pip install`` therefore
also compiles them with ``numba.pycc`` into one extension module, ``particlepred._aot_kernels``
(``setup.py``, which exports :data:`EXPORTS` and ``_source_digest``); where that module is
importable, holds every export and was built from the current source (the kernel files and this
one), the kernel modules use it, and neither numba nor LLVM is imported.

Elsewhere, and always with ``PARTICLEPRED_AOT=0``, the kernels are ``numba.njit`` as before:
a build without a C compiler, a kernel source edited after the install (the module records
the SHA-256 of the files it was built from; ``pip install -e .`` again rebuilds it), a NumPy
the module's ABI does not fit. The two paths compile the same LLVM IR, for the architecture's
baseline CPU ahead of time (:func:`build_cpu`) and for this one just in time; without
fast-math neither contracts or reorders floating-point operations, so their results are
bit-identical (``tests/test_aot.py``).

An ahead-of-time function checks nothing about its arguments (a float32 array where float64
is declared reads garbage or crashes the interpreter), so each exported kernel is wrapped in a
check of every argument against its signature that raises ``TypeError`` as numba's dispatcher
would; it costs about 2 µs a call of 8 arguments.

Signatures are written as codes (``"R2"``: a C-contiguous read-only float64 2-D array; ``"W1"``:
a writable one; ``"I1"``: read-only int64 1-D; ``"f8"``, ``"i8"``: scalars) so that this module
and the kernel modules import numba only when they compile.
"""

from __future__ import annotations

import hashlib
import numbers
import operator
import os
from pathlib import Path

import numpy as np

_HERE = Path(__file__).resolve().parent
# the digest covers this file too: its export list and signature codes are part of the build
KERNEL_FILES = (_HERE / "geometry" / "_kernels.py", _HERE / "planning" / "_kernels.py", Path(__file__).resolve())
# the exported entry points (the kernels Python calls); the others are helpers they inline
EXPORTS = {"particlepred.geometry._kernels": ("_frenet_into", "_cartesian_into", "_dtw_into", "_windowed_dtw_into"),
           "particlepred.planning._kernels": ("_derivs_into", "_values_into")}

_STATE = {}


def source_digest():
    """The first 7 bytes of the SHA-256 of the kernel files, as an int (it fits an int64)."""
    h = hashlib.sha256()
    for f in KERNEL_FILES:
        h.update(f.read_bytes())
    return int.from_bytes(h.digest()[:7], "big")


def build_cpu():
    """The LLVM CPU model ``setup.py`` compiles for: ``"x86-64"``, the x86-64 baseline every such
    CPU runs, on x86-64; elsewhere pycc's default, LLVM's ``"generic"`` model of the architecture.

    On x86-64 the two models allow the same instructions, but the generic one's tuning made the
    kernels' branchy loops slower: 5,000 Cartesian conversions took 270-292 µs against 159-166 µs
    for ``"x86-64"`` and 148-151 µs just in time, run alternately; a 1 s filter step 7.7-7.8 ms
    against 6.9-7.0 ms, at the same CVAE pass. The baseline keeps the module portable: no
    instruction a CPU of the architecture may lack, unlike the build machine's own model.
    """
    import platform

    return "x86-64" if platform.machine().lower() in ("x86_64", "amd64") else ""


def module():
    """The compiled module, or None where the kernels must be compiled just in time."""
    if "module" not in _STATE:
        _STATE["module"] = _load()
    return _STATE["module"]


def _load():
    if os.environ.get("PARTICLEPRED_AOT", "1").strip() == "0":
        return None
    try:
        from particlepred import _aot_kernels as mod
    except ImportError:  # not built (no compiler at install), or an ABI the NumPy here refuses
        return None
    try:
        if int(mod._source_digest()) != source_digest():
            return None  # built from other kernel source: the source wins
    except (AttributeError, OSError, TypeError, ValueError):
        return None
    if not all(hasattr(mod, name) for names in EXPORTS.values() for name in names):
        return None  # all or nothing: in use, the helpers stay plain Python that only compiled code calls
    return mod


def numba_types(codes):
    """The numba types of signature codes (imports numba)."""
    from numba import types

    table = {"R1": types.Array(types.float64, 1, "C", readonly=True),
             "R2": types.Array(types.float64, 2, "C", readonly=True),
             "R3": types.Array(types.float64, 3, "C", readonly=True),
             "I1": types.Array(types.int64, 1, "C", readonly=True),
             "W1": types.float64[::1], "W2": types.float64[:, ::1], "W3": types.float64[:, :, ::1],
             "W4": types.float64[:, :, :, ::1], "f8": types.float64, "i8": types.int64}
    return tuple(table[c] for c in codes)


class _Refused(TypeError):
    """An argument a check refuses; :func:`guarded` turns it into the TypeError that names it
    (a TypeError itself, so that an argument refused once and passed on the second look, an
    object whose ``__float__`` changes between calls, still surfaces as one)."""


def _array_check(code):
    ndim, writable = int(code[1]), code[0] == "W"
    dtype = np.dtype(np.int64 if code[0] == "I" else np.float64)

    def check(a):
        # the common case in as few attribute reads as it takes (``a.flags`` builds an object)
        if isinstance(a, np.ndarray) and a.dtype == dtype and a.ndim == ndim:
            fl = a.flags
            if fl.c_contiguous and fl.aligned and (fl.writeable or not writable):
                return a
        got = (f"{'read-only ' if isinstance(a, np.ndarray) and not a.flags.writeable else ''}"
               f"{a.dtype}[{a.ndim}-D, {'C' if a.flags.c_contiguous else 'strided'}"
               f"{'' if a.flags.aligned else ', misaligned'}]"
               if isinstance(a, np.ndarray) else type(a).__name__)
        raise _Refused(f"expected a C-contiguous {'writable ' if writable else ''}{dtype} array "
                       f"of {ndim} dimension(s), got {got}")
    return check


def _scalar_check(code):
    want = "a real number" if code == "f8" else "an integer"

    def check(a):
        if isinstance(a, np.ndarray):
            raise _Refused(f"expected {want}, got an array of shape {a.shape}")
        try:
            if code == "i8":
                return operator.index(a)  # ints and numpy integers, not floats
            if isinstance(a, (numbers.Real, np.bool_)):  # not str, Decimal or complex, as numba
                return float(a)
        except (TypeError, ValueError, OverflowError):
            pass
        raise _Refused(f"expected {want}, got {type(a).__name__}")
    return check


def guarded(compiled, fn, codes):
    """``compiled`` (an ahead-of-time function) behind a check of its arguments against ``codes``."""
    checks = [_scalar_check(c) if c in ("f8", "i8") else _array_check(c) for c in codes]
    name, n = fn.__name__, len(checks)

    def call(*args):
        if len(args) != n:
            raise TypeError(f"{name}: takes {n} arguments, got {len(args)}")
        try:
            checked = [chk(a) for chk, a in zip(checks, args)]
        except _Refused:
            for i, (chk, a) in enumerate(zip(checks, args)):  # which one: only on the way to the error
                try:
                    chk(a)
                except _Refused as exc:
                    raise TypeError(f"{name} argument {i}: {exc}") from None
            raise
        return compiled(*checked)

    call.__name__, call.__qualname__, call.__doc__, call.__module__ = name, fn.__qualname__, fn.__doc__, fn.__module__
    call.py_func, call.codes, call.ahead_of_time = fn, tuple(codes), True
    return call


def kernels_for(module_file):
    """The ``kernel(*codes)`` decorator of one kernel module (``module_file``: its ``__file__``).

    A decorated function is, where the compiled module is in use, that module's function behind
    :func:`guarded` if it is an entry point, else the plain Python function (only compiled code
    calls the helpers); elsewhere ``numba.njit(signature, cache=...)``, compiled as it is
    decorated. The decorated function keeps its codes as ``.codes`` either way.
    """
    def kernel(*codes):
        def deco(fn):
            mod = module()
            if mod is not None:
                if fn.__name__ in EXPORTS.get(fn.__module__, ()):
                    return guarded(getattr(mod, fn.__name__), fn, codes)
                fn.codes = tuple(codes)
                return fn
            from numba import njit

            cache = _STATE.setdefault("cache", {})
            if module_file not in cache:
                # before the first @njit: on a read-only install numba would otherwise refuse cache=True
                from particlepred._numba_cache import cache_for

                cache[module_file] = os.environ.get("PARTICLEPRED_AOT_BUILD") != "1" and cache_for(module_file)
            out = njit(numba_types(codes), cache=cache[module_file])(fn)
            out.codes = tuple(codes)
            return out
        return deco
    return kernel
