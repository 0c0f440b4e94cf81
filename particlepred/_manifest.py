"""Each artifact folder's ``SHA256SUMS``: the SHA-256 of every file of its artifacts, checked
when a file is loaded.

The shipped models, costs, route sets and regime settings each carry one, in ``sha256sum``'s
own format (``<64 hex digits>  <file name>`` per line; ``sha256sum -c SHA256SUMS`` checks it by
hand). A file whose digest differs is refused with one line before it is parsed: a flipped
byte in a JSON file can keep it valid (a weight of 0.57 read as 0.67), so a schema alone cannot
tell. ``PARTICLEPRED_ALLOW_MODIFIED=1`` in the environment, or ``allow_modified=True`` where the
API loads an artifact, turns the refusal into one warning line; the schema checks run in full
either way. That is how a user loads an artifact they edited by hand. Every saver records the
files it writes, so a model retrained into a folder loads without the flag. A file the
manifest does not list, or a folder without one (an artifact made by hand or by an older
particlepred), is not checked.
"""

from __future__ import annotations

import os
import re
import warnings

from particlepred.errors import DataError

NAME = "SHA256SUMS"
ENV = "PARTICLEPRED_ALLOW_MODIFIED"
_LINE = re.compile(r"([0-9a-f]{64}) [ *](\S(?:.*\S)?)")


class ModifiedArtifactWarning(UserWarning):
    """An artifact whose digest differs from its manifest was loaded, as asked."""


def allowed(allow_modified=None):
    """Whether a modified artifact may load: ``allow_modified`` if given, else ``$PARTICLEPRED_ALLOW_MODIFIED``."""
    if allow_modified is not None:
        return bool(allow_modified)
    return os.environ.get(ENV, "").strip() not in ("", "0")


def read(folder):
    """``{file name: digest}`` of ``folder``'s manifest, or None where it has none."""
    path = os.path.join(folder, NAME)
    if not os.path.isfile(path):
        return None
    entries = {}
    try:
        with open(path, encoding="utf-8") as fh:
            for n, line in enumerate(fh, start=1):
                if not line.strip():
                    continue
                m = _LINE.fullmatch(line.rstrip("\n"))
                if m is None:
                    raise DataError(f"{path}:{n}: not a '<sha256>  <file>' line")
                entries[m.group(2)] = m.group(1)
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read the manifest ({type(exc).__name__})") from None
    return entries


def check(path, allow_modified=None):
    """Refuse ``path`` (DataError, one line) if its folder's manifest lists another digest for it;
    with ``allow_modified`` (or the environment's flag), warn once instead."""
    from particlepred._integrity import sha256_file

    real = os.path.realpath(path)
    entries = read(os.path.dirname(real))
    name = os.path.basename(real)
    if not entries or name not in entries:
        return
    try:
        actual = sha256_file(real)
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or type(exc).__name__})") from None
    if actual == entries[name]:
        return
    msg = (f"{path}: SHA-256 differs from the one in {os.path.join(os.path.dirname(path) or '.', NAME)} "
           f"(modified or corrupt)")
    if not allowed(allow_modified):
        raise DataError(f"{msg}; set {ENV}=1 to load it anyway")
    warnings.warn(f"{msg}; loaded anyway ({ENV})", ModifiedArtifactWarning, stacklevel=3)


def record(*paths):
    """Put the digests of the files ``paths`` (all in one folder) in that folder's manifest,
    atomically, keeping its other entries. A path that is not a regular file (a device, a FIFO
    the output was written through) is skipped."""
    from particlepred._atomic import atomic_path
    from particlepred._integrity import sha256_file

    files = [os.path.realpath(p) for p in paths if os.path.isfile(p)]
    if not files:
        return
    folder = os.path.dirname(files[0])
    if any(os.path.dirname(f) != folder for f in files):
        raise ValueError("record: the files must share one folder")
    try:
        entries = read(folder) or {}
    except DataError:  # an unreadable manifest is rewritten from what is recorded now
        entries = {}
    for f in files:
        entries[os.path.basename(f)] = sha256_file(f)
    with atomic_path(os.path.join(folder, NAME)) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.writelines(f"{d}  {n}\n" for n, d in sorted(entries.items()))
