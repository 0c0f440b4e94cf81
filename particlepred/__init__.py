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

__all__ = ["DataError", "MapError", "ParticlepredError", "__version__"]
