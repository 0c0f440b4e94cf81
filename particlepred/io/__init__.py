"""INTERACTION recordings and Lanelet2 maps, validated on load.

:func:`read_tracks` turns a ``vehicle_tracks_NNN.csv`` into a :class:`Recording` of
:class:`Track` arrays; :func:`load_map` and :func:`routing_graph` wrap lanelet2, which is only
imported when a map is actually loaded.
"""

from particlepred.io.maps import load_map, routing_graph, scenario_paths, select_files
from particlepred.io.tracks import Recording, Track, read_tracks

__all__ = ["Track", "Recording", "read_tracks", "load_map", "routing_graph", "scenario_paths",
           "select_files"]
