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


@pytest.fixture(scope="session")
def frames():
    """Recording 033's 10 Hz Observation frames from 92.0 s to 95.9 s, every vehicle seen then
    (three interacting pairs alive together: the multi-pair filters' tests)."""
    import csv

    from particlepred.adapters import from_interaction_row

    path = data_dir() / "recorded_trackfiles" / FT / "vehicle_tracks_033.csv"
    out = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            t = int(row["timestamp_ms"])
            if 92000 <= t < 96000:
                out.setdefault(t, []).append(from_interaction_row(row))
    return [out[t] for t in sorted(out)]


@pytest.fixture(scope="session")
def artifacts():
    """The shipped 1 s predictor, cost model and route set."""
    from particlepred.smc.filter import PredictionFilter

    f = PredictionFilter.from_pretrained(n_particles=100)
    return f.predictor, f.cost_model, f.routeset


def hand_made(folder):
    """Drop the manifest of a copied or saved artifact folder, as if the artifact were made or
    edited by hand: the loaders then run the schema checks these tests probe, instead of
    refusing the edit by its SHA-256 first (particlepred._manifest; tests/test_manifest.py
    tests that refusal)."""
    from particlepred import _manifest

    p = __import__("pathlib").Path(folder) / _manifest.NAME
    if p.exists():
        p.unlink()
    return folder
