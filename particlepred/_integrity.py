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
