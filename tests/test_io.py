"""Tests of particlepred.io: track-file validation, resampling, maps and file selection."""

import os

import numpy as np
import pytest

from particlepred.errors import DataError, MapError
from particlepred.resources import data_dir
from particlepred.io import (Recording, Track, load_map, read_tracks, routing_graph,
                             scenario_paths, select_files)

# the embedded real subset (data/), so these tests never depend on a machine-specific path
DATA = str(data_dir())
SCENARIO = "DR_USA_Roundabout_FT"
HEADER = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"


def row(tid, frame, x=0.0, y=0.0, vx=1.0, vy=0.0, psi=0.0, length=4.5, width=1.8,
        agent="car", ts=None):
    ts = 100 * frame if ts is None else ts
    return f"{tid},{frame},{ts},{agent},{x},{y},{vx},{vy},{psi},{length},{width}"


def write(tmp_path, lines, name="vehicle_tracks_000.csv"):
    path = tmp_path / name
    path.write_text("\n".join(lines) + ("\n" if lines else ""))
    return path


def raises(path, *words):
    """Read ``path`` expecting a one-line DataError that names the file and all ``words``."""
    with pytest.raises(DataError) as info:
        read_tracks(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert os.path.basename(path) in msg
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"
    return msg


# ---------------------------------------------------------------- good files


def test_two_track_file_gives_typed_arrays(tmp_path):
    p = write(tmp_path, [HEADER,
                         row(1, 1, x=1.0, y=2.0, vx=3.0, vy=4.0, psi=0.5),
                         row(1, 2, x=1.5, y=2.5, vx=3.0, vy=4.0, psi=0.6),
                         row(7, 2, x=-1.0, vx=0.1, psi=1.25, length=4.0, width=1.7)])
    rec = read_tracks(p)
    assert isinstance(rec, Recording)
    assert rec.name == "vehicle_tracks_000" and rec.path == str(p) and rec.dt == 0.1
    assert list(rec.tracks) == [1, 7]
    a, b = rec.tracks[1], rec.tracks[7]
    assert isinstance(a, Track) and a.track_id == 1 and a.agent_type == "car"
    assert a.frame.dtype == np.int64 and a.frame.tolist() == [1, 2]
    for arr, shape in ((a.t, (2,)), (a.xy, (2, 2)), (a.vxy, (2, 2)), (a.psi, (2,))):
        assert arr.dtype == np.float64 and arr.shape == shape
    np.testing.assert_allclose(a.t, [0.1, 0.2])
    np.testing.assert_allclose(a.xy, [[1.0, 2.0], [1.5, 2.5]])
    np.testing.assert_allclose(a.speed, [5.0, 5.0])
    np.testing.assert_allclose(a.heading(), np.arctan2(4.0, 3.0))
    assert a.n == 2 and b.n == 1
    assert (b.length, b.width) == (4.0, 1.7)
    assert b.heading().tolist() == [1.25]  # 0.1 m/s: too slow to trust the velocity direction
    assert rec.frame_range() == (1, 2)
    with pytest.raises(ValueError):
        a.xy[0, 0] = 9.0  # arrays are read-only


def test_columns_by_name_extra_columns_crlf_and_median_footprint(tmp_path):
    cols = HEADER.split(",")
    order = cols[::-1] + ["note"]
    lines = [",".join(order)]
    for frame, length in ((3, 4.5), (4, 4.5), (5, 4.9)):
        values = dict(zip(cols, row(2, frame, x=frame, length=length).split(",")))
        lines.append(",".join([values[c] for c in cols[::-1]] + ["hi"]))
    p = tmp_path / "t.csv"
    p.write_bytes(("\r\n".join(lines) + "\r\n\r\n").encode())
    tr = read_tracks(p).tracks[2]
    assert tr.frame.tolist() == [3, 4, 5]
    assert tr.xy[:, 0].tolist() == [3.0, 4.0, 5.0]
    assert tr.length == 4.5 and tr.width == 1.8


def test_heading_switches_at_threshold():
    f = np.arange(3)
    vxy = np.array([[0.0, 0.19], [0.0, 0.21], [-2.0, 0.0]])
    tr = Track(1, "car", f, f / 10.0, np.zeros((3, 2)), vxy, np.full(3, 0.3), 4.0, 2.0)
    np.testing.assert_allclose(tr.heading(), [0.3, np.pi / 2, np.pi])


# ---------------------------------------------------------------- bad files


def test_a_yaw_that_points_backwards_is_turned_and_reported(tmp_path):
    """A track whose psi_rad is 180° from its velocity in most moving rows has every row's yaw
    turned by pi (vehicle_tracks_032's track 83, below); one backwards row among moving rows, or a
    vehicle too slow to tell, is left as recorded."""
    lines = [HEADER]
    lines += [row(1, f, x=-0.5 * f, vx=-5.0, vy=0.1, psi=0.0) for f in range(1, 5)]  # moving west, yaw east
    lines += [row(1, 5, x=-2.5, vx=0.0, vy=0.0, psi=0.2)]  # at rest: turned with its track
    lines += [row(2, f, y=0.4 * f, vx=0.0, vy=4.0, psi=np.pi / 2 if f != 2 else -np.pi / 2) for f in range(1, 5)]
    lines += [row(3, f, vx=0.5, vy=0.0, psi=np.pi) for f in range(1, 4)]  # 0.5 m/s: psi decides
    with pytest.warns(UserWarning, match=r"track\(s\) 1 \(4 of 4 moving rows\): their yaw was turned"):
        rec = read_tracks(write(tmp_path, lines))
    assert rec.turned_yaw == (1,)
    np.testing.assert_allclose(np.cos(rec.tracks[1].psi), [-1, -1, -1, -1, -np.cos(0.2)], atol=1e-12)
    np.testing.assert_allclose(np.sin(rec.tracks[1].psi)[-1], -np.sin(0.2), atol=1e-12)
    assert (np.abs(rec.tracks[1].psi) <= np.pi).all()
    np.testing.assert_array_equal(rec.tracks[2].psi, [np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2])
    np.testing.assert_array_equal(rec.tracks[3].psi, np.pi)
    assert rec.resample(2).turned_yaw == (1,)


def test_the_one_backwards_yaw_of_the_ft_recordings():
    path = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "interaction", "recorded_trackfiles",
                        SCENARIO, "vehicle_tracks_032.csv")
    if not os.path.exists(path):
        pytest.skip("the full INTERACTION recordings (../shared) are not here")
    with pytest.warns(UserWarning, match="track\\(s\\) 83 \\(144 of 144 moving rows\\)"):
        rec = read_tracks(path)
    tr = rec.tracks[83]
    moving = tr.speed >= 1.0
    assert rec.turned_yaw == (83,) and (np.cos(tr.psi - np.arctan2(tr.vxy[:, 1], tr.vxy[:, 0]))[moving] > 0.9).all()


def test_missing_file(tmp_path):
    raises(tmp_path / "nope.csv", "not found")


def test_directory_is_unreadable(tmp_path):
    d = tmp_path / "dir.csv"
    d.mkdir()
    raises(d, "cannot read")


def test_empty_file(tmp_path):
    raises(write(tmp_path, []), "empty")


def test_header_without_rows(tmp_path):
    raises(write(tmp_path, [HEADER]), "no data rows")


def test_renamed_column_names_missing_and_unexpected(tmp_path):
    p = write(tmp_path, [HEADER.replace("psi_rad", "yaw"), row(1, 1)])
    msg = raises(p, "line 1", "missing", "psi_rad", "unexpected", "yaw")
    assert "x," not in msg.split("missing")[1]  # only the absent column is listed


def test_dropped_column(tmp_path):
    p = write(tmp_path, [HEADER.replace(",width", ""), row(1, 1).rsplit(",", 1)[0]])
    raises(p, "missing", "width")


@pytest.mark.parametrize("value, word", [("abc", "non-numeric"), ("", "empty"),
                                         ("1_0", "non-numeric"), ("0x1", "non-numeric")])
def test_non_numeric_value(tmp_path, value, word):
    p = write(tmp_path, [HEADER, row(1, 1), row(1, 2, y=value), row(1, 3)])
    msg = raises(p, "line 3", "column y", word)
    if value:
        assert repr(value) in msg


@pytest.mark.parametrize("col, kw", [("x", "x"), ("vy", "vy"), ("psi_rad", "psi"),
                                     ("length", "length")])
@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_non_finite_value(tmp_path, col, kw, bad):
    p = write(tmp_path, [HEADER, row(1, 1), row(1, 2, **{kw: bad})])
    raises(p, "line 3", f"column {col}", "non-finite")


def test_non_finite_frame_id(tmp_path):
    p = write(tmp_path, [HEADER, row(1, 1), row(1, "nan", ts=200)])
    raises(p, "line 3", "column frame_id", "non-finite")


def test_non_integer_track_id(tmp_path):
    raises(write(tmp_path, [HEADER, row(1, 1), row(1.5, 2)]), "line 3", "track_id", "integer")


@pytest.mark.parametrize("line, found", [(row(1, 2) + ",9", "12"), (row(1, 2)[:-4], "10")])
def test_wrong_number_of_fields(tmp_path, line, found):
    p = write(tmp_path, [HEADER, row(1, 1), line])
    raises(p, "line 3", "number of fields", "expected 11", found)


def test_blank_line_inside_file(tmp_path):
    raises(write(tmp_path, [HEADER, row(1, 1), "", row(1, 2)]), "line 3", "blank line")


def test_duplicate_track_frame_names_both_lines(tmp_path):
    p = write(tmp_path, [HEADER, row(1, 1), row(1, 2), row(2, 2), row(1, 2, x=5.0)])
    raises(p, "line 5", "duplicate", "(1, 2)", "line 3")


def test_non_monotonic_frames(tmp_path):
    p = write(tmp_path, [HEADER, row(1, 3), row(1, 4), row(1, 2), row(1, 5)])
    raises(p, "line 4", "track 1", "non-monotonic", "frame 2", "line 3")


def test_frame_gap_names_track_and_frames(tmp_path):
    p = write(tmp_path, [HEADER, row(4, 1), row(9, 1), row(9, 2), row(9, 4)])
    raises(p, "track 9", "gap", "frame 2", "frame 4")


@pytest.mark.parametrize("kw", ["length", "width"])
@pytest.mark.parametrize("value", ["0", "-1.2"])
def test_non_positive_footprint(tmp_path, kw, value):
    p = write(tmp_path, [HEADER, row(1, 1), row(1, 2, **{kw: value})])
    raises(p, "line 3", f"column {kw}", "non-positive")


def test_timestamp_inconsistent_with_frame(tmp_path):
    raises(write(tmp_path, [HEADER, row(1, 1), row(1, 2, ts=250)]), "line 3", "timestamp_ms")


def test_agent_type_changing_within_track(tmp_path):
    p = write(tmp_path, [HEADER, row(1, 1), row(1, 2, agent="truck")])
    raises(p, "track 1", "agent_type", "truck")


def test_not_utf8(tmp_path):
    p = tmp_path / "bin.csv"
    p.write_bytes(b"\xff\xfe\x00\x81garbage")
    raises(p, "UTF-8")


# ---------------------------------------------------------------- resampling


def test_resample_keeps_a_global_even_grid(tmp_path):
    lines = [HEADER] + [row(1, f) for f in range(1, 6)] + [row(2, f) for f in range(2, 8)]
    lines += [row(3, 3)]  # a one-row track on an odd frame vanishes
    rec = read_tracks(write(tmp_path, lines))
    half = rec.resample()
    assert half.dt == pytest.approx(0.2) and half.name == rec.name
    assert sorted(half.tracks) == [1, 2]
    a, b = half.tracks[1], half.tracks[2]
    assert a.frame.tolist() == [2, 4] and b.frame.tolist() == [2, 4, 6]
    np.testing.assert_allclose(a.t, b.t[:2])  # same time stamps, so the tracks pair up
    np.testing.assert_allclose(b.xy, rec.tracks[2].xy[[0, 2, 4]])
    assert half.frame_range() == (2, 6)
    third = rec.resample(3)
    assert third.tracks[1].frame.tolist() == [3] and third.dt == pytest.approx(0.3)
    assert rec.tracks[1].n == 5  # the original is untouched
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError):
            rec.resample(bad)


# ---------------------------------------------------------------- real recording


@pytest.fixture(scope="module")
def real_csv():
    return os.path.join(DATA, "recorded_trackfiles", SCENARIO, "vehicle_tracks_033.csv")


@pytest.fixture(scope="module")
def real_map_path():
    return os.path.join(DATA, "maps", f"{SCENARIO}.osm")


def test_real_recording(real_csv):
    # read speed is measured in benchmarks/bench_geometry.py, not asserted here
    rec = read_tracks(real_csv)
    assert len(rec.tracks) == 90
    assert sum(tr.n for tr in rec.tracks.values()) == 17907
    tr = rec.tracks[1]
    assert tr.frame[0] == 1 and np.all(np.diff(tr.frame) == 1)
    np.testing.assert_allclose(tr.xy[0], [1013.76, 1012.136])
    assert (tr.length, tr.width) == (4.75, 1.82)
    half = rec.resample(2)
    assert all(np.all(t.frame % 2 == 0) for t in half.tracks.values())


# ---------------------------------------------------------------- maps


def test_load_real_map_matches_track_coordinates(real_map_path, real_csv):
    m = load_map(real_map_path)
    assert len(m.laneletLayer) == 48
    pts = np.array([(p.x, p.y) for p in m.pointLayer])
    xy = read_tracks(real_csv).tracks[1].xy
    assert np.all(xy.min(0) > pts.min(0) - 5.0) and np.all(xy.max(0) < pts.max(0) + 5.0)
    graph = routing_graph(m)
    assert sum(len(graph.following(ll)) > 0 for ll in m.laneletLayer) > 24


def test_map_missing(tmp_path):
    with pytest.raises(MapError, match=r"nope\.osm: map file not found"):
        load_map(tmp_path / "nope.osm")


@pytest.mark.parametrize("text", ["garbage, not xml", "", "<?xml version='1.0'?>\n<osm><node"])
def test_map_garbage(tmp_path, text):
    p = tmp_path / "bad.osm"
    p.write_text(text)
    with pytest.raises(MapError, match=r"bad\.osm: cannot parse"):
        load_map(p)


def test_map_truncated(tmp_path, real_map_path):
    text = open(real_map_path).read()
    p = tmp_path / "cut.osm"
    p.write_text(text[: len(text) // 2])
    with pytest.raises(MapError, match=r"cut\.osm: cannot parse"):
        load_map(p)


def osm(body):
    return f'<?xml version="1.0"?>\n<osm version="0.6" generator="test">\n{body}</osm>\n'


def test_map_without_lanelets(tmp_path):
    p = tmp_path / "empty.osm"
    p.write_text(osm('<node id="1" visible="true" version="1" lat="0.0" lon="0.0" />\n'))
    with pytest.raises(MapError, match=r"empty\.osm: map contains no lanelets"):
        load_map(p)


def test_map_with_dangling_reference(tmp_path):
    p = tmp_path / "dangling.osm"
    p.write_text(osm('<relation id="3" visible="true" version="1">\n'
                     '<member type="way" ref="11" role="left" />\n'
                     '<member type="way" ref="12" role="right" />\n'
                     '<tag k="type" v="lanelet" /><tag k="subtype" v="road" />\n'
                     '</relation>\n'))
    with pytest.raises(MapError, match=r"dangling\.osm: map has \d+ error.*nonexistent") as info:
        load_map(p)
    assert "\n" not in str(info.value)


def test_map_path_is_directory(tmp_path):
    with pytest.raises(MapError, match="not a file"):
        load_map(tmp_path)


# ---------------------------------------------------------------- dataset layout


@pytest.fixture
def track_dir(tmp_path):
    for i in (0, 1, 2, 3, 10, 36, 40):
        (tmp_path / f"vehicle_tracks_{i:03d}.csv").write_text(HEADER + "\n")
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "vehicle_tracks_004.csv.bak").write_text("x")
    return tmp_path


def names(paths):
    return [os.path.basename(p) for p in paths]


@pytest.mark.parametrize("spec, expected", [
    (None, [0, 1, 2, 3, 10, 36, 40]),
    ("000-003", [0, 1, 2, 3]),
    ("036,040", [36, 40]),
    ("000-003,010", [0, 1, 2, 3, 10]),
    (" 010 , 001-002,1 ", [1, 2, 10]),
])
def test_select_files(track_dir, spec, expected):
    assert names(select_files(track_dir, spec)) == [f"vehicle_tracks_{i:03d}.csv" for i in expected]


def test_select_files_missing_file_is_named(track_dir):
    with pytest.raises(DataError, match=r"vehicle_tracks_004\.csv: .*does not exist .*2 more"):
        select_files(track_dir, "000-006")
    with pytest.raises(DataError, match=r"vehicle_tracks_011\.csv: .*does not exist$"):
        select_files(track_dir, "010,011")


@pytest.mark.parametrize("spec", ["abc", "3-1", "1-2-3", "0x1", "-3"])
def test_select_files_malformed(track_dir, spec):
    with pytest.raises(DataError, match="malformed"):
        select_files(track_dir, spec)


@pytest.mark.parametrize("spec", ["", " , "])
def test_select_files_nothing_selected(track_dir, spec):
    with pytest.raises(DataError, match="selects no files"):
        select_files(track_dir, spec)


def test_select_files_bad_folder(tmp_path):
    with pytest.raises(DataError, match="folder not found"):
        select_files(tmp_path / "nope", None)
    with pytest.raises(DataError, match="no vehicle_tracks"):
        select_files(tmp_path, None)


def test_scenario_paths(tmp_path):
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "A.osm").write_text("")
    (tmp_path / "maps" / "B.osm").write_text("")
    (tmp_path / "recorded_trackfiles" / "A").mkdir(parents=True)
    (tmp_path / "recorded_trackfiles" / "C").mkdir()
    m, t = scenario_paths(tmp_path, "A")
    assert m == str(tmp_path / "maps" / "A.osm")
    assert t == str(tmp_path / "recorded_trackfiles" / "A")
    with pytest.raises(DataError, match="unknown scenario 'Z'.*A, B"):
        scenario_paths(tmp_path, "Z")
    with pytest.raises(MapError, match="C.osm: map file not found"):
        scenario_paths(tmp_path, "C")
    with pytest.raises(DataError, match="track-file folder not found"):
        scenario_paths(tmp_path, "B")


def test_scenario_paths_real_dataset():
    m, t = scenario_paths(DATA, SCENARIO)
    assert os.path.isfile(m) and len(select_files(t, "033-034")) == 2
