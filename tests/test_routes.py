"""Routes from the Lanelet2 graph, refinement, route sets on disk, DTW route posterior."""

import numpy as np
import pytest

from particlepred.errors import DataError
from particlepred.geometry.pairframe import PairFrame, cross_point
from particlepred.geometry.refine import offset_profile, refine_routes, route_sets
from particlepred.geometry.refpath import ReferencePath
from particlepred.geometry.route_posterior import fit_tau, route_posterior
from particlepred.geometry.routes import ring_lanelets, routes_from_map
from particlepred.geometry.routeset import RouteSet
from particlepred.io import load_map, routing_graph


def line(y=0.0, n=101, name="r"):
    x = np.linspace(0, 50, n)
    return ReferencePath(np.column_stack([x, np.full(n, y)]), name=name)


@pytest.fixture(scope="module")
def ft_graph(ft_map_path):
    m = load_map(ft_map_path)
    return m, routing_graph(m)


def test_ft_routes_from_graph(ft_graph):
    m, g = ft_graph
    rs = routes_from_map(m, g, "FT")
    # FT: 7 entries x 6 exits, all reachable through the single-lane ring.
    assert len(rs) == 42
    assert len(ring_lanelets(m, g)) == 15
    # every route but the S -> SE bypass runs through the ring
    on_ring = [np.isfinite(p.ring_span()[0]) for p in rs.paths]
    assert sum(on_ring) >= 41
    for p in rs.paths:
        assert p.lanelets[0] == int(p.name.split("->")[0]) and p.lanelets[-1] == int(p.name.split("->")[1])
        assert np.all(np.diff(p.lanelet_s) >= 0)


def test_shipped_ft_routes_are_refined_from_training_files_only(ft_routes):
    assert len(ft_routes) == 42
    train = ft_routes.meta["training_files"]
    assert train[0] == "vehicle_tracks_000" and train[-1] == "vehicle_tracks_027"
    assert ft_routes.tau > 0 and ft_routes.prior.sum() == pytest.approx(1.0)
    # smooth: curvature of a car path, never a kink
    assert max(np.abs(p.curvature).max() for p in ft_routes.paths) < 0.5


def test_refinement_moves_a_path_onto_its_tracks():
    rs = RouteSet("toy", (line(0.0, name="a"),))
    rng = np.random.default_rng(1)
    x = np.linspace(0, 50, 60)
    tracks = [np.column_stack([x, 1.5 + 0.05 * rng.standard_normal(60)]) for _ in range(40)]
    out = refine_routes(rs, tracks, stride=1)
    _, d = out.paths[0].to_frenet(np.column_stack([x[5:-5], np.full(50, 1.5)]))
    assert np.abs(d).max() < 0.1  # was 1.5 m before refinement


def test_offset_profile_shrinks_sparse_bins():
    grid, off = offset_profile(np.array([10.2]), np.array([2.0]), 20.0, n0=10.0, sigma_m=1e-6)
    assert off.max() == pytest.approx(2.0 / 11.0, rel=1e-3)


def test_route_sets_keep_ties_for_cut_tracks():
    a, b = line(0.0, name="a"), line(0.2, name="b")
    far = line(3.5, name="far")
    member, mean_d = route_sets(RouteSet("toy", (a, b, far)), [np.array([[5.0, 0.1], [9.0, 0.1], [20.0, 0.1]])])
    assert member.tolist() == [[True, True, False]]
    assert mean_d[0, 0] == pytest.approx(0.1)


def test_routeset_save_load_round_trip(tmp_path, ft_routes):
    path = tmp_path / "rs.npz"
    ft_routes.save(path)
    back = RouteSet.load(path)
    assert back.names == ft_routes.names and back.tau == ft_routes.tau
    np.testing.assert_array_equal(back.paths[3].xy, ft_routes.paths[3].xy)
    assert back.paths[3].lanelets == ft_routes.paths[3].lanelets


@pytest.mark.parametrize("content", [b"", b"not a zip file", None])
def test_corrupt_or_missing_routeset_names_the_file(tmp_path, content):
    path = tmp_path / "bad.npz"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(DataError, match="bad.npz"):
        RouteSet.load(path)


def test_route_posterior_prefers_the_path_the_history_follows():
    x = np.linspace(0, 60, 121)
    a = ReferencePath(np.column_stack([x, np.zeros_like(x)]), name="straight")
    b = ReferencePath(np.column_stack([x, 0.03 * np.maximum(x - 20, 0) ** 2]), name="bends")
    rs = RouteSet("toy", (a, b), prior=np.array([0.5, 0.5]), tau=0.3)
    hist_b = b.to_cartesian(np.linspace(22, 27, 6))[0]
    p, ok = route_posterior(rs, hist_b)
    assert ok and p[1] > 0.8 and p[1] > 3 * p[0]
    # before the split both fit equally: the prior decides
    p, _ = route_posterior(rs.with_(prior=np.array([0.8, 0.2])), np.column_stack([np.linspace(2, 8, 6), np.zeros(6)]))
    np.testing.assert_allclose(p, [0.8, 0.2], atol=1e-9)


def test_route_posterior_off_map_falls_back_and_flags():
    rs = RouteSet("toy", (line(0.0, name="a"), line(8.0, name="b")), tau=1.0)
    p, ok = route_posterior(rs, np.column_stack([np.linspace(10, 15, 6), np.full(6, 20.0)]))
    assert not ok and np.isfinite(p).all() and p.sum() == pytest.approx(1.0) and p[1] > p[0]


def test_fit_tau_sharpens_when_dtw_is_informative():
    x = np.linspace(0, 60, 121)
    a = ReferencePath(np.column_stack([x, np.zeros_like(x)]), name="a")
    b = ReferencePath(np.column_stack([x, np.full_like(x, 1.0)]), name="b")
    rs = RouteSet("toy", (a, b))
    rng = np.random.default_rng(0)
    hists, truth = [], []
    for k in range(60):
        on_b = k % 2 == 1
        y = (1.0 if on_b else 0.0) + 0.1 * rng.standard_normal(6)
        hists.append(np.column_stack([np.linspace(10, 20, 6), y]))
        truth.append([not on_b, on_b])
    tau, info = fit_tau(rs, hists, np.array(truth))
    assert info["n_informative"] == 60 and tau < 0.5


def test_cross_point_of_merging_paths():
    # an entry joining a straight ring tangentially from the right
    x = np.linspace(0, 40, 81)
    ring = ReferencePath(np.column_stack([x, np.zeros_like(x)]))
    entry_x = np.linspace(0, 40, 81)
    entry = ReferencePath(np.column_stack([entry_x, -np.maximum(20 - entry_x, 0) * 0.3]))
    sa, sb, xy = cross_point(entry, ring, tol=1.0)
    assert xy[1] > -1.0 and xy[0] == pytest.approx(20 - 1 / 0.3, abs=0.6)
    frame = PairFrame.from_paths(entry, ring)
    s, _ = frame.pred_to_frenet(np.array([[xy[0], 0.0]]))
    assert abs(s[0]) < 0.05


def test_no_cross_point_for_parallel_paths():
    assert cross_point(line(0.0), line(5.0)) is None
    assert PairFrame.from_paths(line(0.0), line(5.0)) is None


def test_query_extrapolates_a_turning_history_on_its_circle():
    from particlepred.geometry.route_posterior import query

    t = np.linspace(0.0, 0.5, 6)
    hist = np.column_stack([15 * np.cos(t), 15 * np.sin(t)])
    q = query(hist, 10)
    assert q.shape == (16, 2)
    np.testing.assert_allclose(np.hypot(*q.T), 15.0, atol=0.05)  # stays on the ring
    # a standing vehicle has no heading: its extrapolation stays put
    still = query(np.tile([3.0, 4.0], (6, 1)), 5)
    np.testing.assert_allclose(still, np.tile([3.0, 4.0], (11, 1)), atol=1e-12)


def test_route_posterior_rejects_nan_history(ft_routes):
    hist = np.full((6, 2), np.nan)
    with pytest.raises(ValueError, match="NaN"):
        route_posterior(ft_routes, hist)


def test_cached_point_projections_equal_fresh_ones_across_a_cache_overflow(ft_routes, monkeypatch):
    import pickle

    import particlepred.geometry.routeset as routeset_module

    rs = pickle.loads(pickle.dumps(ft_routes))  # a copy whose cache this test may fill
    monkeypatch.setattr(routeset_module, "POINT_CACHE", 7)
    rng = np.random.default_rng(0)
    centre = ft_routes.paths[0].xy[len(ft_routes.paths[0].xy) // 2]
    pts = centre + rng.normal(0.0, 5.0, (12, 2))
    pts[3] = np.nan  # a missing point projects to NaN, cached or not
    for window in (pts[:6], pts[4:10], pts[2:12], pts[[0, 0, 5, 5]], pts[:0]):
        s, d = rs.project_points(window)  # the 10-point window overflows the 7-point cache
        s_ref, d_ref = rs.project(window)
        assert s.shape == s_ref.shape == (len(rs), len(window))
        assert np.array_equal(s, s_ref, equal_nan=True) and np.array_equal(d, d_ref, equal_nan=True)
    assert 0 < len(rs._point_cache) <= 7
    assert "_point_cache" not in pickle.loads(pickle.dumps(rs)).__dict__  # pickles travel without it
