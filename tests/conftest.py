"""Shared fixtures. Default tests use only the repository's own data/ and models/."""

import pytest

from particlepred.resources import data_dir, routeset_path

FT = "DR_USA_Roundabout_FT"


@pytest.fixture(scope="session")
def ft_routes():
    from particlepred.geometry.routeset import RouteSet

    return RouteSet.load(routeset_path(FT))


@pytest.fixture(scope="session")
def ft_map_path():
    return str(data_dir() / "maps" / f"{FT}.osm")


@pytest.fixture(scope="session")
def ft_files():
    return sorted(str(p) for p in (data_dir() / "recorded_trackfiles" / FT).glob("vehicle_tracks_*.csv"))
