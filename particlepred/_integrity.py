"""SHA-256 of the binary artifacts (model weights, route sets), recorded in the JSON that
describes each and checked before the payload is parsed.

A weights file with one byte flipped still loads with torch (a float changes), and a route set
whose zip stays well-formed still loads with numpy; the digest turns either into one line
naming the file. It is checked before ``torch.load`` / ``np.load`` so that a modified file is
never parsed at all. An artifact without a recorded digest (made by an older particlepred) is
accepted as before; every saver records one.
"""

from __future__ import annotations

import hashlib
import math
import re

from particlepred.errors import DataError

_CHUNK = 1 << 20
_HEX64 = re.compile(r"[0-9a-f]{64}")


def sha256_file(path):
    """Hex SHA-256 of the file at ``path``, read in chunks (a payload never sits in memory twice)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(_CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def checked_digest(value, key, where):
    """``value`` (a recorded ``key``) if it is 64 lower-case hex digits; DataError naming ``where`` if not."""
    if not (isinstance(value, str) and _HEX64.fullmatch(value)):
        raise DataError(f"{where}: {key} must be 64 lower-case hexadecimal digits, got {value!r}")
    return value


def verify_sha256(path, expected, recorded_in):
    """Raise DataError unless the file at ``path`` hashes to ``expected`` (recorded in ``recorded_in``)."""
    try:
        actual = sha256_file(path)
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or type(exc).__name__})") from None
    if actual != expected:
        raise DataError(f"{path}: SHA-256 checksum does not match the one in {recorded_in} "
                        f"(the file is corrupt or was modified)")


# -- schema checks shared by the artifact loaders: types, ranges, finiteness, known keys. Light
# on purpose (no torch, no scipy): the loaders run them before anything is allocated, and each
# failure is one DataError line naming the file and the field.

# KF noise (kinematics.KFConfig): every field, in range
KF_SCHEMA = {"q": (float, 1e-9, 1e6), "r": (float, 1e-9, 1e3), "p_vel": (float, 1e-9, 1e6), "p_acc": (float, 1e-9, 1e6),
             "dt": (float, 1e-3, 10.0)}


def checked_object(obj, where, what, fmt, known):
    """``obj`` if it is a JSON object of format ``fmt`` with no field outside ``known``; else one
    DataError line naming ``where`` (``what``: the artifact's kind, for the message)."""
    if not isinstance(obj, dict):
        raise DataError(f"{where}: corrupt {what} (expected an object, got {type(obj).__name__})")
    if obj.get("format") != fmt:
        raise DataError(f"{where}: not a {fmt} {what} (format {obj.get('format')!r})")
    unknown = sorted(set(obj) - set(known))
    if unknown:
        raise DataError(f"{where}: corrupt {what} (unknown field {unknown[0]!r})")
    return obj


def is_number(v, lo=-math.inf, hi=math.inf):
    """A finite int or float (not a bool) in [lo, hi]."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and lo <= v <= hi


def is_int(v, lo, hi):
    return isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi


def checked_fields(obj, schema, where, required=False):
    """``obj`` (a dict) against ``schema`` {key: (type, low, high)}: known keys only, each of its
    type and within range; with ``required``, every key of the schema present."""
    if not isinstance(obj, dict):
        raise DataError(f"{where}: expected an object, got {type(obj).__name__}")
    unknown = sorted(set(obj) - set(schema))
    if unknown:
        raise DataError(f"{where}: unknown field {unknown[0]!r}")
    for key, (kind, lo, hi) in schema.items():
        if key not in obj:
            if required:
                raise DataError(f"{where}: missing field {key!r}")
            continue
        v = obj[key]
        if kind is bool:
            ok = isinstance(v, bool)
        elif kind is int:
            ok = is_int(v, lo, hi)
        elif kind is str:
            ok = isinstance(v, str)
        else:
            ok = is_number(v, lo, hi)
        if not ok:
            rng = {bool: "true or false", str: "a string"}.get(kind) or f"{kind.__name__} in [{lo:g}, {hi:g}]"
            raise DataError(f"{where}: {key} must be {rng}, got {v!r}")
    return obj


def number_list(v, n, where, lo=-math.inf, hi=math.inf):
    """``v`` as a list of ``n`` finite numbers in [lo, hi] (``n`` None: any length >= 1)."""
    if not (isinstance(v, list) and (len(v) == n if n is not None else len(v) >= 1)
            and all(is_number(x, lo, hi) for x in v)):
        size = f"{n}" if n is not None else "one or more"
        raise DataError(f"{where} must be a list of {size} finite numbers in [{lo:g}, {hi:g}], got {_short(v)}")
    return [float(x) for x in v]


def str_list(v, where):
    if not (isinstance(v, list) and all(isinstance(x, str) for x in v)):
        raise DataError(f"{where} must be a list of strings, got {_short(v)}")
    return v


def _short(v):
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."
