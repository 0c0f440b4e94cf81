"""particlepred: probabilistic prediction of interacting drivers as a particle filter.

Subpackages, one per role:

- :mod:`particlepred.io` -- INTERACTION recordings and Lanelet2 maps, validated.
- :mod:`particlepred.geometry` -- reference paths, Frenet frames, DTW route posterior,
  footprints and the constant-deceleration feasibility check.
- :mod:`particlepred.scenes` -- interactive (ego, pred) pair selection and windows.

Heavy dependencies (numba, torch, lanelet2) are imported by the modules that need them, never
here, so ``import particlepred`` stays cheap.
"""

__version__ = "0.1.0"

from particlepred.errors import DataError, MapError, ParticlepredError

# the filter and its parts, loaded on first use (PEP 562) so that ``import particlepred`` does
# not pull torch or numba in
_LAZY = {
    "PredictionFilter": "particlepred.smc.filter",
    "StepResult": "particlepred.smc.filter",
    "RegimePosterior": "particlepred.smc.regime",
    "FixedRatio": "particlepred.smc.ratio",
    "Recorder": "particlepred.smc.recorder",
    "Observation": "particlepred.adapters",
    "CostModel": "particlepred.planning.costmodel",
    "CVAEPredictor": "particlepred.learning.predictor",
    "RouteSet": "particlepred.geometry.routeset",
}

__all__ = ["DataError", "MapError", "ParticlepredError", "__version__", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'particlepred' has no attribute {name!r}")
