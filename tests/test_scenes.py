"""Scene selection and summary on the embedded recordings (data/), split by file."""

import json

import numpy as np
import pytest

from particlepred.errors import DataError
from particlepred.scenes.build import build_scenes
from particlepred.scenes.dataset import SceneSet
from particlepred.scenes.selection import Criteria
from particlepred.scenes.summary import summarize


@pytest.fixture(scope="module")
def scenes(ft_files, ft_routes):
    return build_scenes(ft_files, ft_routes)


def test_embedded_recordings_yield_interactive_pairs(scenes):
    assert scenes.meta["files"] == ["vehicle_tracks_033", "vehicle_tracks_034"]
    # measured when the shipped route set was fitted: 23 + 58 pairs, 249 + 561 windows
    assert scenes.n_pairs() == 81 and scenes.n_windows == 810


def test_window_shapes_and_criteria_hold(scenes):
    a = scenes.arrays
    W = scenes.n_windows
    assert a["ego_xy"].shape == (W, 11, 2) and a["surr_xy"].shape == (W, 6, 6, 2)
    assert np.isfinite(a["ego_xy"]).all() and np.isfinite(a["pred_xy"]).all()
    H = scenes.n_hist
    # ego before the cross point, pred within 4 s of it, arrival gap <= 3 s, both within 20 m
    assert (a["ego_sd"][:, H - 1, 0] < 0).all()
    assert ((a["t_pred"] >= 0) & (a["t_pred"] <= 4.0 + 1e-9)).all()
    assert (np.abs(a["t_ego"] - a["t_pred"]) <= 3.0 + 1e-9).all()
    for role in ("ego", "pred"):
        dist = np.hypot(*(a[f"{role}_xy"][:, H - 1] - a["cross_xy"]).T)
        assert (dist <= 20.0 + 1e-9).all()
    # 5 Hz: consecutive points 0.2 s apart on the 10 Hz frame numbering
    assert (a["t0"] % 2 == 0).all()
    # the representative route is one of the vehicle's consistent routes
    assert a["ego_routes"][np.arange(W), a["ego_route"]].all()


def test_surrounding_vehicles_are_other_tracks_within_radius(scenes):
    a = scenes.arrays
    present = np.isfinite(a["surr_dims"][:, :, 0])
    assert present.any()
    H = scenes.n_hist
    cur = a["surr_xy"][:, :, H - 1]
    ok = np.isfinite(cur[..., 0])
    d_ego = np.hypot(*(cur - a["ego_xy"][:, None, H - 1]).transpose(2, 0, 1))
    d_pred = np.hypot(*(cur - a["pred_xy"][:, None, H - 1]).transpose(2, 0, 1))
    assert (np.minimum(d_ego, d_pred)[ok] <= 30.0 + 1e-9).all()


def test_three_second_future(ft_files, ft_routes):
    s3 = build_scenes(ft_files[:1], ft_routes, Criteria(n_future=15))
    assert s3.arrays["pred_xy"].shape[1] == 21 and 0 < s3.n_windows < 249


def test_summary_on_embedded_data(scenes, ft_routes):
    s = summarize(scenes, ft_routes)
    for key in ("n_pairs", "n_windows", "per_file", "frenet_roundtrip_max_m", "route_top1_accuracy", "refpath_offset_m"):
        assert key in s
    json.dumps(s)
    assert s["per_file"] == {"vehicle_tracks_033": 23, "vehicle_tracks_034": 58}
    assert s["frenet_roundtrip_max_m"] < 1e-3
    assert 0.0 <= s["route_top1_accuracy"]["pred"] <= 1.0
    assert 0.0 < s["refpath_offset_m"]["p50"] < s["refpath_offset_m"]["p95"] < 3.0
    # the recorded futures never overlap: a collision among predictions is a prediction property
    assert s["gt_min_gap_m"] > 0


def test_split_by_file_and_save_load(scenes, tmp_path):
    test = scenes.subset_files(["vehicle_tracks_034"])
    assert set(np.unique(test.file)) == {1} and test.n_windows == 561
    with pytest.raises(DataError, match="vehicle_tracks_999"):
        scenes.subset_files(["vehicle_tracks_999"])
    path = tmp_path / "s.npz"
    test.save(path)
    back = SceneSet.load(path)
    assert back.n_windows == 561 and back.meta["files"] == scenes.meta["files"]
    np.testing.assert_array_equal(back.pred_sd, test.pred_sd)


def test_corrupt_scene_file(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    with pytest.raises(DataError, match="bad.npz"):
        SceneSet.load(bad)


def test_pair_windows_are_one_pair_in_time_order(ft_files, ft_routes):
    from particlepred.scenes.build import build_scenes

    scenes = build_scenes(ft_files[:1], ft_routes)
    keys = scenes.pair_keys()
    for key in np.unique(keys, axis=0)[:5]:
        ws = scenes.pair_windows(key)
        assert len(ws) == int((keys == key).all(1).sum()) and (keys[ws] == key).all()
        assert (np.diff(scenes.t0[ws]) > 0).all()
