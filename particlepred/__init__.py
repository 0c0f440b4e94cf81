"""particlepred: probabilistic prediction of interacting drivers as a particle filter.

Subpackages, one per role:

- :mod:`particlepred.io` -- INTERACTION recordings and Lanelet2 maps, validated.
- :mod:`particlepred.geometry` -- reference paths, Frenet frames, DTW route posterior,
  footprints and the constant-deceleration feasibility check.
- :mod:`particlepred.scenes` -- interactive (ego, pred) pair selection and windows.

Heavy dependencies (numba, torch, lanelet2) are imported by the modules that need them, never
here, so ``import particlepred`` stays cheap.

Layers, lowest first (:data:`LAYERS`): a module imports only from its own layer or those below,
at module level or inside a function (``tests/test_layering.py``), and only ``particlepred.cli``
imports the CLI.

0. ``errors``, ``limits``, ``stats``, ``_atomic``, ``_integrity``, ``_interrupt``, ``_numba_cache``, ``_aot``, ``_manifest``
1. ``io``: recordings and maps
2. ``geometry``: paths, frames, footprints
3. ``kinematics``: the KF baselines
4. ``scenes``: pairs and windows
5. ``resources``: the shipped data and models (above ``scenes``: ``embedded_scenes()`` builds a set)
6. ``learning``, ``planning``: the CVAE; the IRL cost and the MPC
7. ``smc``: the filter, and the :class:`Observation` a stream carries
8. ``adapters``: the trackers' conversions to and from observations and predictions
9. ``evaluation``; 10. ``experiments``; 11. ``viz``; 12. ``cli``
"""

__version__ = "0.1.0"

from particlepred.errors import DataError, MapError, OutputError, ParticlepredError

# the filter and its parts, loaded on first use (PEP 562) so that ``import particlepred`` does
# not pull torch or numba in
_LAZY = {
    "PredictionFilter": "particlepred.smc.filter",
    "StepResult": "particlepred.smc.filter",
    "Prediction": "particlepred.smc.filter",  # the public name of StepResult (the same class)
    "UpdateStatus": "particlepred.smc.status",
    "UpdateReason": "particlepred.smc.status",
    "Flag": "particlepred.smc.status",
    "RegimePosterior": "particlepred.smc.regime",
    "FixedRatio": "particlepred.smc.ratio",
    "Recorder": "particlepred.smc.recorder",
    "PairHistory": "particlepred.scenes.history",
    "MultiPairFilter": "particlepred.smc.multipair",
    "ParallelMultiPairFilter": "particlepred.smc.parallel",
    "Observation": "particlepred.smc.observation",
    "CostModel": "particlepred.planning.costmodel",
    "CVAEPredictor": "particlepred.learning.predictor",
    "RouteSet": "particlepred.geometry.routeset",
}

__all__ = ["DataError", "MapError", "OutputError", "ParticlepredError", "__version__", *_LAZY]

#: The package's layers, lowest first (see the docstring above); tests/test_layering.py holds them.
LAYERS = (
    ("errors", "limits", "stats", "_atomic", "_integrity", "_interrupt", "_numba_cache", "_aot", "_manifest"),
    ("io",),
    ("geometry",),
    ("kinematics",),
    ("scenes",),
    ("resources",),
    ("learning", "planning"),
    ("smc",),
    ("adapters",),
    ("evaluation",),
    ("experiments",),
    ("viz",),
    ("cli",),
)


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'particlepred' has no attribute {name!r}")
