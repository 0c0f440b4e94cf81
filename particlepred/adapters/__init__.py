"""Observations from the trackers users already run (filterpy, INTERACTION rows)."""

from particlepred.adapters.observation import Observation, from_filterpy_ca, from_interaction_row, to_filterpy_ca

__all__ = ["Observation", "from_filterpy_ca", "from_interaction_row", "to_filterpy_ca"]
