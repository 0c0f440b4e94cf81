"""A folder of extracted scenes, one file per recording, so a second run skips extraction.

An entry is one recording's :class:`~particlepred.scenes.dataset.SceneSet` (its windows'
``file`` index 0), named by the SHA-256 of everything that decides it: the recording's name
and bytes, the selection :class:`~particlepred.scenes.selection.Criteria`, the route set's content and the
source of the extraction code itself (``scenes/``, ``geometry/``, ``io/``,
``kinematics.py``), so an edit to any of them is a miss, never a stale hit. Writing is
atomic and best effort: an unwritable folder or a corrupt entry only means extracting again.

Examples
--------
>>> import tempfile
>>> from particlepred.resources import embedded_scenes
>>> rs, sc = embedded_scenes()
>>> folder = tempfile.mkdtemp()
>>> store(folder, "k" * 64, sc)
>>> load(folder, "k" * 64).n_windows == sc.n_windows, load(folder, "0" * 64)
(True, None)
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path

import numpy as np

from particlepred._integrity import sha256_file
from particlepred.errors import ParticlepredError
from particlepred.scenes.dataset import SceneSet

FORMAT = "particlepred-scene-cache-1"
_CODE = ("scenes", "geometry", "io")  # the packages whose source decides an extraction


def routeset_digest(routeset):
    """SHA-256 of what a route set's extraction reads: its scenario, names, prior, temperature,
    extrapolation and every path's vertices and lanelets (the arrays :meth:`RouteSet.save`
    writes)."""
    h = hashlib.sha256(json.dumps([routeset.scenario, list(routeset.names), np.asarray(routeset.prior).tolist(),
                                   float(routeset.tau), int(routeset.extrapolate_steps)]).encode())
    for p in routeset.paths:
        for arr in (p.xy, p.lanelets, p.lanelet_s, p.ring_lanelets):
            a = np.ascontiguousarray(np.asarray(arr, dtype=np.float64))
            h.update(str(a.shape).encode())
            h.update(a.tobytes())
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def code_digest():
    """SHA-256 of the extraction code's source (read once per process)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted([root / "kinematics.py"] + [p for d in _CODE for p in (root / d).glob("*.py")]):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def key(recording, routeset, criteria):
    """The entry's name for one recording (a path) under ``routeset`` and ``criteria``."""
    name = os.path.splitext(os.path.basename(os.fspath(recording)))[0]  # the entry records it (and seeds follow it)
    parts = [FORMAT, name, sha256_file(recording), routeset_digest(routeset),
             json.dumps(criteria.as_dict(), sort_keys=True), code_digest()]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def _entry(folder, name):
    return os.path.join(os.fspath(folder), f"scenes-{name}.npz")


def load(folder, name):
    """The entry ``name`` of ``folder``, or None (absent or unreadable)."""
    path = _entry(folder, name)
    if not os.path.isfile(path):
        return None
    try:
        return SceneSet.load(path)
    except (ParticlepredError, OSError):
        return None


def store(folder, name, scenes):
    """Write ``scenes`` as the entry ``name`` (the folder made where missing); any failure is
    silent: the cache only saves time."""
    try:
        os.makedirs(folder, exist_ok=True)
        scenes.save(_entry(folder, name))
    except (ParticlepredError, OSError):
        pass
