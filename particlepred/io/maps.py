"""Lanelet2 maps and the INTERACTION dataset's directory layout.

lanelet2 is imported inside the functions that use it so ``import particlepred.io`` stays
cheap for code that only reads track files.
"""

from __future__ import annotations

import os
import re

from particlepred.errors import DataError, MapError

__all__ = ["load_map", "routing_graph", "scenario_paths", "select_files"]

_TRACK_FILE = re.compile(r"vehicle_tracks_(\d+)\.csv")
_SPEC_ITEM = re.compile(r"([0-9]+)(?:-([0-9]+))?")  # ASCII digits: int() would take "０３３" too
MAX_FILE_NUMBER = 99_999  # a range past this is a typo, not a selection (and would take minutes to list)
#: How many of lanelet2's per-primitive errors to quote in a one-line message.
_MAX_QUOTED = 2


def load_map(path: str | os.PathLike):
    """Load a Lanelet2 ``.osm`` map in the coordinates of the INTERACTION track files.

    The maps are stored with fake lat/lon around (0, 0); projecting them with a UTM
    projector at origin (0, 0) reproduces the metric x/y used in the CSVs.

    Parameters
    ----------
    path : str or path-like
        The ``.osm`` file.

    Returns
    -------
    lanelet2.core.LaneletMap

    Raises
    ------
    MapError
        If the file is missing, cannot be parsed, has dangling references or contains
        no lanelets.

    Examples
    --------
    >>> load_map("no/such/map.osm")
    Traceback (most recent call last):
    ...
    particlepred.errors.MapError: no/such/map.osm: map file not found
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise MapError(f"{path}: map file not found")
    # lanelet2 reports a directory as "Could not allocate memory"; say what it is instead.
    if not os.path.isfile(path):
        raise MapError(f"{path}: map path is not a file")
    import lanelet2
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    # loadRobust hands back per-primitive errors (e.g. a lanelet pointing at a missing way)
    # as a list instead of one multi-line exception, so they can be summarised on one line.
    try:
        lanelet_map, errors = lanelet2.io.loadRobust(path, UtmProjector(Origin(0, 0)))
    except RuntimeError as exc:
        raise MapError(f"{path}: cannot parse map ({_one_line(str(exc))})") from None
    details = [e.strip() for e in errors if e.strip().startswith("-")]
    if errors:
        quoted = "; ".join(d.lstrip("- ") for d in details[:_MAX_QUOTED]) or _one_line(errors[0])
        more = f" (+{len(details) - _MAX_QUOTED} more)" if len(details) > _MAX_QUOTED else ""
        raise MapError(f"{path}: map has {max(len(details), 1)} error(s): {quoted}{more}")
    # A well-formed OSM file without lanelet relations loads without complaint but is
    # useless for routing, so it is rejected here rather than failing later.
    if len(lanelet_map.laneletLayer) == 0:
        raise MapError(f"{path}: map contains no lanelets")
    return lanelet_map


def _one_line(text: str) -> str:
    return " ".join(text.split())


def routing_graph(lanelet_map):
    """Build a vehicle routing graph over ``lanelet_map``.

    The INTERACTION maps used here are Californian, but lanelet2 only ships German traffic
    rules. For routing on these maps the difference does not matter: lane connectivity,
    direction of travel and lane changes come from the map itself.

    Parameters
    ----------
    lanelet_map : lanelet2.core.LaneletMap

    Returns
    -------
    lanelet2.routing.RoutingGraph
    """
    import lanelet2
    from lanelet2.traffic_rules import Locations, Participants

    rules = lanelet2.traffic_rules.create(Locations.Germany, Participants.Vehicle)
    return lanelet2.routing.RoutingGraph(lanelet_map, rules)


def scenario_paths(data_dir: str | os.PathLike, scenario: str) -> tuple[str, str]:
    """Locate a scenario in the dataset's own folder layout.

    The layout is ``DIR/maps/<scenario>.osm`` and ``DIR/recorded_trackfiles/<scenario>/``.

    Raises
    ------
    DataError
        If neither the map nor the track-file folder of ``scenario`` exists (the message
        lists the scenarios that do), or only the track-file folder is missing.
    MapError
        If the track files exist but the map does not.

    Examples
    --------
    >>> import os, tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     os.makedirs(os.path.join(d, "recorded_trackfiles", "S1"))
    ...     os.makedirs(os.path.join(d, "maps"))
    ...     open(os.path.join(d, "maps", "S1.osm"), "w").close()
    ...     m, t = scenario_paths(d, "S1")
    ...     print(os.path.relpath(m, d), os.path.relpath(t, d))
    maps/S1.osm recorded_trackfiles/S1
    """
    data_dir = os.fspath(data_dir)
    map_path = os.path.join(data_dir, "maps", f"{scenario}.osm")
    track_dir = os.path.join(data_dir, "recorded_trackfiles", scenario)
    has_map, has_tracks = os.path.isfile(map_path), os.path.isdir(track_dir)
    if not has_map and not has_tracks:
        maps_dir = os.path.join(data_dir, "maps")
        known = sorted(f[:-4] for f in os.listdir(maps_dir) if f.endswith(".osm")) \
            if os.path.isdir(maps_dir) else []
        raise DataError(f"{data_dir}: unknown scenario {scenario!r} (available: "
                        f"{', '.join(known) if known else 'none'})")
    if not has_map:
        raise MapError(f"{map_path}: map file not found")
    if not has_tracks:
        raise DataError(f"{track_dir}: track-file folder not found")
    return map_path, track_dir


def select_files(trackfile_dir: str | os.PathLike, spec: str | None = None) -> list[str]:
    """Pick ``vehicle_tracks_NNN.csv`` files by number.

    Parameters
    ----------
    trackfile_dir : str or path-like
        A scenario's ``recorded_trackfiles/<scenario>`` folder.
    spec : str or None
        Comma-separated numbers and inclusive ranges, e.g. ``"000-029"``, ``"036,040"``,
        ``"000-003,010"``. ``None`` selects every track file in the folder.

    Returns
    -------
    list of str
        Paths, sorted by file number, without duplicates.

    Raises
    ------
    DataError
        If the folder is missing, ``spec`` is malformed, a selected file does not exist or
        nothing is selected.

    Examples
    --------
    >>> import os, tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     for i in range(4):
    ...         open(os.path.join(d, f"vehicle_tracks_{i:03d}.csv"), "w").close()
    ...     [os.path.basename(p) for p in select_files(d, "002-003,000")]
    ['vehicle_tracks_000.csv', 'vehicle_tracks_002.csv', 'vehicle_tracks_003.csv']
    """
    trackfile_dir = os.fspath(trackfile_dir)
    if not os.path.isdir(trackfile_dir):
        raise DataError(f"{trackfile_dir}: track-file folder not found")
    if spec is None:
        found = {int(m.group(1)): os.path.join(trackfile_dir, f)
                 for f in os.listdir(trackfile_dir) if (m := _TRACK_FILE.fullmatch(f))}
        if not found:
            raise DataError(f"{trackfile_dir}: no vehicle_tracks_NNN.csv files")
        return [found[k] for k in sorted(found)]
    numbers: set[int] = set()
    for item in spec.split(","):
        item = item.strip()
        if not item:
            continue
        m = _SPEC_ITEM.fullmatch(item)
        if m is None:
            raise DataError(f"file selection {spec!r}: malformed item {item!r} "
                            f"(expected NNN or NNN-MMM)")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        if hi < lo:
            raise DataError(f"file selection {spec!r}: malformed range {item!r} (end < start)")
        if hi > MAX_FILE_NUMBER:
            raise DataError(f"file selection {spec!r}: {item!r} goes past file number {MAX_FILE_NUMBER}")
        numbers.update(range(lo, hi + 1))
    if not numbers:
        raise DataError(f"file selection {spec!r} selects no files")
    paths = [os.path.join(trackfile_dir, f"vehicle_tracks_{k:03d}.csv") for k in sorted(numbers)]
    missing = [p for p in paths if not os.path.isfile(p)]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise DataError(f"{missing[0]}: selected track file does not exist{more}")
    return paths
