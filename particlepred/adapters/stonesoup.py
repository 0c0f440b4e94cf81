"""Stone Soup in and out: tracks to :class:`~particlepred.adapters.Observation`, predictions to
``ParticleState``.

Needs the optional extra: ``pip install -e ".[stonesoup]"`` (stonesoup 1.9.1). The module
imports Stone Soup only when :func:`particle_states` is called; :func:`observations` reads any
object with Stone Soup's ``state_vector``, ``covar``, ``timestamp`` and ``metadata``.

- :func:`observations` turns each track's latest state (or its latest at or before a time) into
  an ``Observation``: position and velocity through ``mapping`` (Stone Soup's usual
  (x, vx, y, vy) layout by default; :data:`CA_MAPPING` for (x, vx, ax, y, vy, ay); any other
  size needs its mapping, since a 6-D state may as well be 3-D constant velocity), the
  position covariance from the state's ``covar``, length and width from the track's metadata
  keys ``length`` and ``width`` (which Stone Soup carries over from the detections), else
  :data:`DEFAULT_SIZE`, flagged. Times are seconds since :data:`EPOCH` for ``datetime``
  timestamps, as they are for numbers.
- :func:`particle_states` turns a filter result back into one ``ParticleState`` per future
  step: the resampled pred particles, equally weighted, with their timestamps.
"""

from __future__ import annotations

import datetime
import math

import numpy as np

from particlepred.adapters.observation import Observation

DEFAULT_SIZE = (4.5, 1.8)  # m, length and width of a passenger car, where a track carries none
EPOCH = datetime.datetime(1970, 1, 1)
LAYOUTS = {4: ((0, 2), (1, 3))}  # state dimension -> (position, velocity) indices: Stone Soup's 2-D CV
CA_MAPPING = ((0, 3), (1, 4))  # a 2-D constant-acceleration state (x, vx, ax, y, vy, ay): pass it as mapping
MOVING_MPS = 0.5  # below this speed the heading comes from the metadata, not the velocity


def to_seconds(timestamp):
    """A Stone Soup timestamp (``datetime``, naive or aware, or a number) in seconds since
    :data:`EPOCH` (UTC for aware ones).

    Examples
    --------
    >>> to_seconds(datetime.datetime(1970, 1, 1, 0, 0, 1, 500000))
    1.5
    """
    if isinstance(timestamp, datetime.datetime):
        if timestamp.tzinfo is not None:
            timestamp = timestamp.astimezone(datetime.timezone.utc).replace(tzinfo=None)
        return (timestamp - EPOCH).total_seconds()
    return float(timestamp)


def _items(tracks):
    if hasattr(tracks, "items"):
        return list(tracks.items())
    return [(tr.id, tr) for tr in tracks]


def _state_at(track, timestamp):
    if timestamp is None:
        return track.state
    t = to_seconds(timestamp)
    states = [s for s in track.states if to_seconds(s.timestamp) <= t + 1e-9]
    return states[-1] if states else None


def observations(tracks, timestamp=None, mapping=None, flags=None):
    """One :class:`~particlepred.adapters.Observation` per track.

    Parameters
    ----------
    tracks : mapping of id -> Track, or iterable of Track
        Without a mapping the tracks' own ``id`` names them.
    timestamp : datetime or float, optional
        Take each track's latest state at or before this time (default: its latest state);
        a track with none is left out.
    mapping : ((int, int), (int, int)), optional
        Indices of (x, y) and (vx, vy) in the state vector (default for 4-D states,
        :data:`LAYOUTS`; :data:`CA_MAPPING` for 2-D constant acceleration).
    flags : list, optional
        Receives one line per track whose size was missing.

    Returns
    -------
    list of Observation

    Examples
    --------
    >>> class S:  # any object shaped like a Stone Soup GaussianState
    ...     state_vector = np.array([[10.0], [2.0], [5.0], [0.0]]); covar = np.eye(4) * 0.01; timestamp = 0.2
    >>> class T:
    ...     id, state, states, metadata = "car-7", S(), [S()], {"length": 4.2, "width": 1.9}
    >>> ob, = observations([T()])
    >>> ob.track_id, ob.x, ob.vx, ob.length, ob.covariance.shape
    ('car-7', 10.0, 2.0, 4.2, (2, 2))
    """
    out = []
    for tid, track in _items(tracks):
        state = _state_at(track, timestamp)
        if state is None:
            continue
        sv = np.asarray(state.state_vector, dtype=np.float64).ravel()
        pos, vel = mapping or LAYOUTS.get(len(sv), (None, None))
        if pos is None:
            raise ValueError(f"track {tid!r}: a {len(sv)}-D state needs an explicit mapping of (x, y) and (vx, vy)")
        x, y, vx, vy = sv[pos[0]], sv[pos[1]], sv[vel[0]], sv[vel[1]]
        covar = getattr(state, "covar", None)
        cov = None if covar is None else np.asarray(covar, dtype=np.float64)[np.ix_(pos, pos)]
        meta = getattr(track, "metadata", {}) or {}
        size = []
        for key, default in zip(("length", "width"), DEFAULT_SIZE):
            try:
                size.append(float(meta[key]))
            except (KeyError, TypeError, ValueError):
                size.append(default)
                if flags is not None:
                    flags.append(f"track {tid!r}: no {key} in its metadata, {default} m assumed")
        moving = math.hypot(vx, vy) > MOVING_MPS
        heading = math.atan2(vy, vx) if moving else float(meta.get("heading", math.atan2(vy, vx)))
        out.append(Observation(t=to_seconds(state.timestamp), track_id=tid, x=float(x), y=float(y), vx=float(vx),
                               vy=float(vy), heading=heading, length=size[0], width=size[1], covariance=cov))
    return out


def particle_states(result, timestamp, dt=0.2):
    """Stone Soup ``ParticleState`` per future step of a filter result (the pred's resampled set).

    Parameters
    ----------
    result : StepResult
        From :meth:`~particlepred.smc.filter.PredictionFilter.update` or ``step``.
    timestamp : datetime or float
        The time the prediction was made at; step k is at ``timestamp + (k + 1) dt``.
    dt : float
        The model step, s.

    Returns
    -------
    list of ParticleState
        State vectors (x, y) (2, N), equal weights (the set is resampled).
    """
    from stonesoup.types.state import ParticleState, StateVectors

    xy = np.asarray(result.pred_xy, dtype=np.float64)
    n = len(xy)
    out = []
    for k in range(xy.shape[1]):
        step = (k + 1) * dt
        t = timestamp + datetime.timedelta(seconds=step) if isinstance(timestamp, datetime.datetime) else timestamp + step
        out.append(ParticleState(StateVectors(xy[:, k].T), weight=np.full(n, 1.0 / n), timestamp=t))
    return out
