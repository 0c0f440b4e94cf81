"""Where the shipped data (``data/``) and model artifacts (``models/``) live.

particlepred is used from a clone (``pip install -e .``): both folders sit beside the package.
``PARTICLEPRED_DATA`` and ``PARTICLEPRED_MODELS`` point elsewhere when set.
"""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def data_dir():
    """The small embedded dataset, laid out as INTERACTION ships (``maps/``, ``recorded_trackfiles/``)."""
    return Path(os.environ.get("PARTICLEPRED_DATA", ROOT / "data"))


def models_dir():
    """Trained artifacts: weights, configs, route sets."""
    return Path(os.environ.get("PARTICLEPRED_MODELS", ROOT / "models"))


def routeset_path(scenario):
    """Default route set of a scenario: ``models/refpaths/<scenario>.npz``."""
    return models_dir() / "refpaths" / f"{scenario}.npz"


def embedded_scenes(recording="vehicle_tracks_033", scenario="DR_USA_Roundabout_FT"):
    """The shipped route set and the interactive windows of one embedded recording.

    Returns
    -------
    (RouteSet, SceneSet)

    Examples
    --------
    >>> rs, scenes = embedded_scenes()
    >>> len(rs), scenes.n_windows
    (42, 249)
    """
    from particlepred.geometry.routeset import RouteSet
    from particlepred.scenes.build import build_scenes

    rs = RouteSet.load(routeset_path(scenario))
    return rs, build_scenes([str(data_dir() / "recorded_trackfiles" / scenario / f"{recording}.csv")], rs)
