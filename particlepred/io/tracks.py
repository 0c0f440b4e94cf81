"""INTERACTION vehicle track files, read into typed, validated arrays.

A track file is a CSV with one row per (track, frame) at 10 Hz. :func:`read_tracks` returns
data obeying what downstream code relies on (frames strictly increasing without gaps, finite
values, positive footprint) or raises a one-line ``DataError`` naming file, line or track.

A recorded yaw that points backwards is turned round (:func:`oriented_yaw`): in FT's 36
recordings one track (vehicle_tracks_032, track 83) has ``psi_rad`` 180° from its velocity in all
of its 144 moving rows. Every local frame built on it is mirrored, which put the CVAE's inputs
five standard deviations out and its 1 s prediction 1.1–1.3 m off where the KF prior, which
reads positions only, was within 0.25 m (the six test windows above the tail threshold at 1 s).
Such a track is reported in :attr:`Recording.turned_yaw` and warned about once.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field, replace

import numpy as np

from particlepred.errors import DataError

__all__ = ["Track", "Recording", "read_tracks"]

#: Raw INTERACTION sampling period [s].
RAW_DT = 0.1
#: Below this speed [m/s] the measured velocity direction is noise, so the heading is psi.
HEADING_MIN_SPEED = 0.2
#: From this speed [m/s] the velocity's direction decides which way a recorded yaw points.
YAW_CHECK_MIN_SPEED = 1.0


def yaw_votes(psi, vxy, min_speed=YAW_CHECK_MIN_SPEED):
    """(n_against, n_moving) of rows ``psi`` (...) with velocities ``vxy`` (..., 2): the rows
    moving at ``min_speed`` or faster, and those of them whose yaw is more than 90° from their
    velocity's direction."""
    psi, vxy = np.asarray(psi, dtype=np.float64), np.asarray(vxy, dtype=np.float64)
    moving = np.hypot(vxy[..., 0], vxy[..., 1]) >= min_speed
    against = moving & (np.cos(psi - np.arctan2(vxy[..., 1], vxy[..., 0])) < 0)
    return int(against.sum()), int(moving.sum())


def points_backwards(n_against, n_moving, min_moving=1):
    """The decision on :func:`yaw_votes`: at least ``min_moving`` moving rows, more than half
    of them against their velocity."""
    return n_moving >= min_moving and 2 * n_against > n_moving


def turned_round(psi):
    """``psi`` + π, in [−π, π)."""
    return np.mod(np.asarray(psi, dtype=np.float64) + 2 * np.pi, 2 * np.pi) - np.pi


def warn_turned_yaw(path, tracks, note=""):
    """The one warning of the tracks (descriptions, e.g. ``"83 (144 of 144 moving rows)"``) of
    recording ``path`` whose yaw was turned round; ``note`` is appended."""
    warnings.warn(f"{path}: psi_rad points against the velocity for track(s) {', '.join(tracks)}: their yaw "
                  f"was turned by pi{note}", stacklevel=3)


def oriented_yaw(psi, vxy, min_speed=YAW_CHECK_MIN_SPEED):
    """``psi`` turned by π where it points backwards: where more than half of the rows moving at
    ``min_speed`` or faster have a yaw more than 90° from their velocity's direction, every row's
    yaw is turned (a vehicle on a roundabout does not reverse at 1 m/s; a yaw estimate can be
    off by π for a whole track).

    Returns
    -------
    (psi, n_against, n_moving) : the yaw (the same array where nothing is turned), the rows that
        point against their velocity, the moving rows.

    Examples
    --------
    >>> v = np.array([[-5.0, 0.0], [-5.0, 0.1], [0.0, 0.0]])
    >>> psi, against, moving = oriented_yaw(np.zeros(3), v)
    >>> np.round(np.abs(psi), 3).tolist(), against, moving  # ±π, the same direction
    ([3.142, 3.142, 3.142], 2, 2)
    >>> oriented_yaw(np.full(3, np.pi), v)[1:]
    (0, 2)
    """
    psi = np.asarray(psi, dtype=np.float64)
    n_against, n_moving = yaw_votes(psi, vxy, min_speed)
    return (turned_round(psi) if points_backwards(n_against, n_moving) else psi), n_against, n_moving


_NUMERIC = ("track_id", "frame_id", "timestamp_ms", "x", "y", "vx", "vy",
            "psi_rad", "length", "width")
_REQUIRED = _NUMERIC[:3] + ("agent_type",) + _NUMERIC[3:]


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Track:
    """One agent's trajectory, sampled on the recording's frame grid.

    ``frame`` (T,) int64 frame ids; ``t`` (T,) time [s]; ``xy`` (T, 2) position [m]; ``vxy``
    (T, 2) velocity [m/s]; ``psi`` (T,) yaw [rad]; ``length``, ``width`` footprint [m]. Arrays
    are float64 and read-only when built by :func:`read_tracks`. ``eq`` is identity, since
    element-wise array comparison has no single truth value.
    """

    track_id: int
    agent_type: str
    frame: np.ndarray
    t: np.ndarray
    xy: np.ndarray
    vxy: np.ndarray
    psi: np.ndarray
    length: float
    width: float

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.frame.shape[0])

    @property
    def speed(self) -> np.ndarray:
        """Speed ``|v|`` [m/s], shape (T,)."""
        return np.hypot(self.vxy[:, 0], self.vxy[:, 1])

    def heading(self) -> np.ndarray:
        """Direction of travel [rad]: velocity direction, or ``psi`` when nearly stopped."""
        moving = np.arctan2(self.vxy[:, 1], self.vxy[:, 0])
        return np.where(self.speed < HEADING_MIN_SPEED, self.psi, moving)

    def _take(self, keep: np.ndarray) -> Track:
        rows = {k: _readonly(getattr(self, k)[keep]) for k in ("frame", "t", "xy", "vxy", "psi")}
        return replace(self, **rows)


@dataclass(frozen=True, eq=False)
class Recording:
    """All tracks of one track file, keyed by track id (ascending)."""

    name: str
    path: str
    dt: float
    tracks: dict[int, Track] = field(default_factory=dict)
    #: ids of the tracks whose recorded yaw pointed backwards and was turned (:func:`oriented_yaw`)
    turned_yaw: tuple = ()

    def resample(self, step: int = 2) -> Recording:
        """Keep the rows with ``frame_id % step == 0``.

        The grid is global rather than per-track, so any two tracks sampled at the same
        time stay paired after resampling. Tracks left without rows are dropped.

        Examples
        --------
        >>> f, z = np.arange(1, 6), np.zeros((5, 2))
        >>> tr = Track(1, "car", f, f / 10, z, z, f * 0.0, length=4.0, width=2.0)
        >>> r = Recording("demo", "demo.csv", 0.1, {1: tr}).resample(2)
        >>> r.tracks[1].frame.tolist(), round(r.dt, 3)
        ([2, 4], 0.2)
        """
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
            raise ValueError(f"resample step must be a positive integer, got {step!r}")
        tracks = {}
        for tid, tr in self.tracks.items():
            keep = tr.frame % step == 0
            if keep.any():
                tracks[tid] = tr._take(keep)
        return Recording(self.name, self.path, self.dt * step, tracks, self.turned_yaw)

    def frame_range(self) -> tuple[int, int]:
        """First and last frame id over all tracks (inclusive)."""
        if not self.tracks:
            raise DataError(f"{self.path}: recording has no tracks")
        return (min(int(tr.frame[0]) for tr in self.tracks.values()),
                max(int(tr.frame[-1]) for tr in self.tracks.values()))


def _fail(path: str, where: str | int | None, problem: str):
    """Raise the one-line DataError; ``where`` is a file line number or e.g. 'track 3'."""
    loc = f" line {where}:" if isinstance(where, (int, np.integer)) else f" {where}:" * bool(where)
    raise DataError(f"{path}:{loc} {problem}")


def _read_lines(path: str) -> list[str]:
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except FileNotFoundError:
        _fail(path, None, "track file not found")
    except OSError as exc:
        _fail(path, None, f"cannot read track file ({exc.strerror or exc})")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        _fail(path, None, f"not UTF-8 text (byte offset {exc.start})")
    # Split on '\n' only: str.splitlines also breaks on form feeds etc., which would make
    # the reported line numbers disagree with what an editor shows.
    lines = text.replace("\r\n", "\n").split("\n")
    while lines and not lines[-1].strip():
        lines.pop()
    return lines


def _columns(path: str, header: str) -> dict[str, int]:
    names = [h.strip() for h in header.split(",")]
    missing = [c for c in _REQUIRED if c not in names]
    if missing:
        unexpected = [c for c in names if c not in _REQUIRED]
        _fail(path, 1, f"missing column(s) {', '.join(missing)}; unexpected column(s) found: "
                       f"{', '.join(unexpected) if unexpected else 'none'}")
    dup = sorted({c for c in _REQUIRED if names.count(c) > 1})
    if dup:
        _fail(path, 1, f"duplicate column(s) {', '.join(dup)}")
    return {c: names.index(c) for c in _REQUIRED}


def _locate_bad_number(path: str, rows: list[str], cols: dict[str, int], exc: Exception):
    # Slow path, only reached after the fast parser failed: find the first offending cell.
    for i, line in enumerate(rows):
        cells = line.split(",")
        for name in _NUMERIC:
            cell = cells[cols[name]]
            try:
                if "_" in cell:  # Python's float() accepts '1_0'; numpy's parser does not
                    raise ValueError
                float(cell)
            except ValueError:
                what = "empty value" if not cell.strip() else f"non-numeric value {cell.strip()!r}"
                _fail(path, i + 2, f"column {name}: {what}")
    _fail(path, None, f"cannot parse numbers ({' '.join(str(exc).split())})")


def _parse(path: str, lines: list[str]):
    if not lines or not lines[0].strip():
        _fail(path, 1 if lines else None, "blank header" if lines else "empty file (no header)")
    cols = _columns(path, lines[0])
    rows = lines[1:]
    if not rows:
        _fail(path, None, "header but no data rows")
    n_fields = lines[0].count(",") + 1
    counts = np.fromiter((ln.count(",") for ln in rows), np.int64, len(rows)) + 1
    bad = np.flatnonzero(counts != n_fields)
    if bad.size:
        i = int(bad[0])
        what = "blank line" if not rows[i].strip() else f"found {counts[i]} fields"
        _fail(path, i + 2, f"wrong number of fields: expected {n_fields}, {what}")
    use = [cols[c] for c in _NUMERIC]
    try:
        num = np.loadtxt(rows, delimiter=",", usecols=use, comments=None, ndmin=2)
    except ValueError as exc:
        _locate_bad_number(path, rows, cols, exc)
    data = {c: num[:, k] for k, c in enumerate(_NUMERIC)}
    checks = ((_NUMERIC, lambda v: ~np.isfinite(v), "non-finite value"),
              (_NUMERIC[:3], lambda v: v != np.round(v), "not an integer:"),
              (("length", "width"), lambda v: v <= 0, "non-positive value"))
    for names, is_bad, what in checks:
        for c in names:
            bad = np.flatnonzero(is_bad(data[c]))
            if bad.size:
                _fail(path, int(bad[0]) + 2, f"column {c}: {what} {float(data[c][bad[0]])}")
    k = cols["agent_type"]
    agent = np.array([ln.split(",")[k].strip() for ln in rows], dtype=object)
    bad = np.flatnonzero(agent == "")
    if bad.size:
        _fail(path, int(bad[0]) + 2, "column agent_type: empty value")
    return data, agent


def _check_order(path: str, tid: np.ndarray, frame: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """Return row order grouped by track (file order within a track), or raise."""
    line = np.arange(tid.size) + 2
    by_key = np.lexsort((line, frame, tid))
    same = (tid[by_key][1:] == tid[by_key][:-1]) & (frame[by_key][1:] == frame[by_key][:-1])
    if same.any():
        pairs = np.flatnonzero(same)
        j = pairs[np.argmin(line[by_key][pairs + 1])]
        a, b = line[by_key][j], line[by_key][j + 1]
        _fail(path, int(b), f"duplicate (track_id, frame_id) = ({tid[by_key][j]}, "
                            f"{frame[by_key][j]}), first seen on line {a}")
    order = np.argsort(tid, kind="stable")
    t_o, f_o, l_o = tid[order], frame[order], line[order]
    within, step = t_o[1:] == t_o[:-1], np.diff(f_o)
    back = np.flatnonzero(within & (step < 0))
    if back.size:
        j = back[0]
        _fail(path, int(l_o[j + 1]), f"track {t_o[j]}: non-monotonic frame ids: frame "
              f"{f_o[j + 1]} follows frame {f_o[j]} (line {l_o[j]}); frames must strictly increase")
    gap = np.flatnonzero(within & (step > 1))
    if gap.size:
        j = gap[0]
        _fail(path, f"track {t_o[j]}", f"gap in frame ids: frame {f_o[j]} (line {l_o[j]}) is "
                                       f"followed by frame {f_o[j + 1]} (line {l_o[j + 1]})")
    # The pipeline takes time from frame ids on a fixed 10 Hz grid, so a timestamp column
    # that disagrees would mean the time axis is not what we assume.
    bad = np.flatnonzero(ts != 100 * frame)
    if bad.size:
        _fail(path, int(bad[0]) + 2, f"timestamp_ms {ts[bad[0]]:.0f} != 100 * frame_id "
                                     f"({frame[bad[0]]}); expected a 10 Hz recording")
    return order


def read_tracks(path: str | os.PathLike) -> Recording:
    """Read and validate one INTERACTION ``vehicle_tracks_NNN.csv`` file.

    Parameters
    ----------
    path : str or path-like
        CSV with at least the columns ``track_id, frame_id, timestamp_ms, agent_type, x, y,
        vx, vy, psi_rad, length, width`` (any order; extra columns are ignored).

    Returns
    -------
    Recording
        Raw 10 Hz recording (``dt == 0.1``), tracks keyed by id in ascending order.

    Raises
    ------
    DataError
        On any malformed content, with one line naming the file and line or track.

    Examples
    --------
    >>> import os, tempfile
    >>> rows = ["track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width",
    ...         "1,1,100,car,0,0,1,0,0,4.5,1.8", "1,2,200,car,0.1,0,1,0,0,4.5,1.8",
    ...         "2,2,200,car,5,5,0,0.1,1.2,4.0,1.7"]
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = os.path.join(d, "vehicle_tracks_000.csv")
    ...     with open(p, "w") as fh:
    ...         _ = fh.write("\\n".join(rows) + "\\n")
    ...     rec = read_tracks(p)
    >>> rec.name, sorted(rec.tracks), rec.tracks[1].xy.shape, rec.tracks[1].t.tolist()
    ('vehicle_tracks_000', [1, 2], (2, 2), [0.1, 0.2])
    >>> rec.tracks[2].heading().tolist()  # 0.1 m/s is below the heading threshold: psi
    [1.2]
    """
    path = os.fspath(path)
    data, agent = _parse(path, _read_lines(path))
    tid = data["track_id"].astype(np.int64)
    frame = data["frame_id"].astype(np.int64)
    order = _check_order(path, tid, frame, data["timestamp_ms"])
    starts = np.flatnonzero(np.r_[True, tid[order][1:] != tid[order][:-1]])
    tracks, turned = {}, []
    for rows in np.split(order, starts[1:]):
        track_id = int(tid[rows[0]])
        kinds = set(agent[rows])
        if len(kinds) > 1:
            _fail(path, f"track {track_id}", f"agent_type changes within the track "
                                             f"({', '.join(sorted(kinds))})")
        col = {c: data[c][rows] for c in ("x", "y", "vx", "vy")}
        psi, against, moving = oriented_yaw(data["psi_rad"][rows], np.column_stack((col["vx"], col["vy"])))
        if points_backwards(against, moving):
            turned.append((track_id, against, moving))
        tracks[track_id] = Track(
            track_id=track_id,
            agent_type=str(agent[rows[0]]),
            frame=_readonly(frame[rows]),
            t=_readonly(data["timestamp_ms"][rows] / 1000.0),
            xy=_readonly(np.column_stack((col["x"], col["y"]))),
            vxy=_readonly(np.column_stack((col["vx"], col["vy"]))),
            psi=_readonly(np.ascontiguousarray(psi, dtype=np.float64)),
            length=float(np.median(data["length"][rows])),
            width=float(np.median(data["width"][rows])),
        )
    name = os.path.splitext(os.path.basename(path))[0]
    if turned:
        warn_turned_yaw(path, [f"{t} ({a} of {m} moving rows)" for t, a, m in turned])
    return Recording(name=name, path=path, dt=RAW_DT, tracks=tracks, turned_yaw=tuple(t for t, _, _ in turned))
