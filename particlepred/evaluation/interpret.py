"""The INTERPRET challenge's conditional single-agent track: its submission format and metrics.

The INTERACTION dataset's own benchmark predicts one target vehicle's next 3 s at the
recording's 10 Hz, six modalities per case, optionally given the future of an "interesting
agent" (the conditional track). particlepred's setting is exactly that: the target is the pred,
the interesting agent is the ego, and with ``conditional`` the ego's recorded future is its plan.

**Cases.** A case is one window of one (ego, pred) pair of
:func:`~particlepred.scenes.build.build_scenes`: 1 s of history ending at frame t0, and the
recording's frames t0 + 1 … t0 + 10·H (30 for H = 3 s, 10 for 1 s), each of which must hold the
target (:func:`case_frames`). ``case_id`` numbers a recording's cases from 0 in window order.

**Modalities.** The models predict at 5 Hz. Each trajectory is put on the 10 Hz frames by linear
interpolation (the frame between t0 and the first 5 Hz step from the last observed position,
:func:`to_10hz`). The six modalities are the centres of a weighted k-means with k-means++
seeding over the whole trajectories (:func:`select_modes`), ordered by the weight each holds, so
modality 1 is the most probable. Fewer distinct trajectories than six repeat the heaviest.

**Metrics**, as the challenge ranks them, on the target's recorded positions: minADE (the mean
displacement over the frames, of the best modality), minFDE (the final displacement of the best
modality) and MR, the share of cases where no modality's final position is within a lateral
threshold of 1 m and a longitudinal one of 1 m (v < 1.4 m/s) to 2 m (v ≥ 11 m/s), linear in
between, both in the ground truth's final heading frame (:func:`miss`). The challenge's text says
the "ego agent"'s speed; here heading and speed are the *target's* recorded ``psi_rad`` and
hypot(vx, vy) at its final frame (``psi_rad`` as :func:`~particlepred.io.read_tracks` returns it: a
yaw that points backwards is turned by π, which leaves the miss box, symmetric in both axes,
the same). The challenge's cases come from dataset v1.2's own split, so
these numbers are comparable in kind, not in value.
"""

from __future__ import annotations

import csv
import os

import numpy as np

from particlepred._atomic import atomic_path
from particlepred.errors import DataError

MODES = 6
LAT_M = 1.0
LON_M = (1.0, 2.0)  # at v < 1.4 m/s and at v >= 11 m/s
LON_V = (1.4, 11.0)
COLUMNS = ["recording", "case_id", "track_id", "frame_id", "timestamp_ms", "ego_id"] + [
    f"{c}{k}" for k in range(1, MODES + 1) for c in ("x", "y")]


def to_10hz(traj, last):
    """5 Hz futures (..., F, 2) after the last observed position ``last`` (..., 2) -> the 10 Hz
    frames (..., 2F, 2): each odd frame halfway between its two 5 Hz neighbours.

    Examples
    --------
    >>> to_10hz(np.array([[2.0, 0.0], [4.0, 0.0]]), np.zeros(2))[:, 0].tolist()
    [1.0, 2.0, 3.0, 4.0]
    """
    traj = np.asarray(traj, dtype=np.float64)
    prev = np.concatenate([np.broadcast_to(np.asarray(last, dtype=np.float64)[..., None, :],
                                           traj[..., :1, :].shape), traj[..., :-1, :]], -2)
    out = np.empty(traj.shape[:-2] + (2 * traj.shape[-2], 2))
    out[..., 0::2, :] = 0.5 * (prev + traj)
    out[..., 1::2, :] = traj
    return out


def select_modes(trajs, weights, rng, k=MODES, n_iter=30):
    """k modalities of a weighted trajectory set: weighted k-means (k-means++ seeding) over the
    whole trajectories, the centres ordered by the weight they hold.

    Parameters
    ----------
    trajs : ndarray (N, T, 2)
    weights : ndarray (N,)
        Non-negative, not all zero (a resampled set: equal).
    rng : numpy.random.Generator

    Returns
    -------
    modes : ndarray (k, T, 2)
    probs : ndarray (k,)
        Each modality's share of the weight (a repeated one, for want of distinct
        trajectories, holds 0).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> a = np.zeros((30, 2, 2)); b = np.ones((10, 2, 2)) * 5.0
    >>> modes, p = select_modes(np.concatenate([a, b]), np.ones(40), rng, k=2)
    >>> modes[:, -1, 0].tolist(), p.round(2).tolist()
    ([0.0, 5.0], [0.75, 0.25])
    """
    x = np.asarray(trajs, dtype=np.float64).reshape(len(trajs), -1)
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    uniq, inv = np.unique(x, axis=0, return_inverse=True)
    wu = np.bincount(inv.ravel(), weights=w, minlength=len(uniq))
    kk = min(k, len(uniq))
    centres = [uniq[rng.choice(len(uniq), p=wu)]]
    for _ in range(1, kk):  # k-means++: the next seed far from those chosen, in proportion to weight
        d2 = np.min([((uniq - c) ** 2).sum(1) for c in centres], 0) * wu
        centres.append(uniq[rng.choice(len(uniq), p=d2 / d2.sum())] if d2.sum() > 0 else uniq[np.argmax(wu)])
    c = np.array(centres)
    for _ in range(n_iter):
        lab = np.argmin(((uniq[:, None] - c[None]) ** 2).sum(-1), 1)
        mass = np.bincount(lab, weights=wu, minlength=kk)
        new = np.array([(wu[lab == j, None] * uniq[lab == j]).sum(0) / mass[j] if mass[j] > 0 else c[j]
                        for j in range(kk)])
        if np.allclose(new, c, atol=1e-9, rtol=0):
            break
        c = new
    lab = np.argmin(((uniq[:, None] - c[None]) ** 2).sum(-1), 1)
    mass = np.bincount(lab, weights=wu, minlength=kk)
    order = np.argsort(-mass, kind="stable")
    c, mass = c[order], mass[order]
    if kk < k:  # too few distinct trajectories: the heaviest repeated, holding no weight
        c = np.concatenate([c, np.repeat(c[:1], k - kk, 0)])
        mass = np.concatenate([mass, np.zeros(k - kk)])
    return c.reshape((k,) + np.shape(trajs)[1:]), mass


def cover_modes(trajs, weights, k=MODES, dt=0.1):
    """k modalities that maximise the predicted chance of a hit: greedy weighted coverage of the
    set's endpoints by the challenge's miss box (:func:`miss`).

    Each distinct trajectory is a candidate; it covers the trajectories whose endpoint lies in
    its box, the box set by the candidate's own final heading and speed (its last step), since
    the recorded ones are unknown when predicting. The candidate covering the most weight not yet
    covered is taken, k times (a submodular maximisation: greedy is within 1 − 1/e of the best
    set), and each modality is the weighted mean of the trajectories its candidate covers, which
    keeps its endpoint in the box. The order is the greedy order: modality 1 covers the most
    weight alone. A Bayes decision for MR; minFDE benefits as a side effect.

    Parameters
    ----------
    trajs : ndarray (N, T, 2), T >= 2
    weights : ndarray (N,)
    dt : float
        The frames' spacing, s (the speed of the last step).

    Returns
    -------
    modes : ndarray (k, T, 2)
    probs : ndarray (k,)
        The weight each modality newly covers, in greedy order (the rest is uncovered).

    Examples
    --------
    >>> t = np.linspace(0.1, 1.0, 10)
    >>> a = np.stack([8 * t, 0 * t], -1)[None].repeat(30, 0)  # 30 going east at 8 m/s
    >>> b = np.stack([0 * t, 8 * t], -1)[None].repeat(10, 0)  # 10 going north
    >>> modes, p = cover_modes(np.concatenate([a, b]), np.ones(40), k=2)
    >>> modes[:, -1].round(1).tolist(), p.round(2).tolist()
    ([[8.0, 0.0], [0.0, 8.0]], [0.75, 0.25])
    """
    x = np.asarray(trajs, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    uniq, inv = np.unique(x.reshape(len(x), -1), axis=0, return_inverse=True)
    wu = np.bincount(inv.ravel(), weights=w, minlength=len(uniq))
    wu = wu / wu.sum()
    u = uniq.reshape((len(uniq),) + x.shape[1:])
    end, step = u[:, -1], u[:, -1] - u[:, -2]
    head = np.arctan2(step[:, 1], step[:, 0])
    thr = lon_threshold(np.hypot(*step.T) / dt)
    e = end[None, :, :] - end[:, None, :]  # (candidate, covered, 2)
    c, s = np.cos(head)[:, None], np.sin(head)[:, None]
    hit = (np.abs(e[..., 0] * c + e[..., 1] * s) <= thr[:, None]) & (np.abs(-e[..., 0] * s + e[..., 1] * c) <= LAT_M)
    left = wu.copy()
    modes, probs = [], []
    for _ in range(k):
        gain = hit.astype(np.float64) @ left
        i = int(np.argmax(gain))
        m = hit[i]
        modes.append((wu[m, None, None] * u[m]).sum(0) / wu[m].sum())
        probs.append(float(gain[i]))
        left = np.where(m, 0.0, left)
    return np.array(modes), np.array(probs)


def lon_threshold(v):
    """The challenge's longitudinal miss threshold (m) at speed ``v`` (m/s)."""
    frac = np.clip((np.asarray(v, dtype=np.float64) - LON_V[0]) / (LON_V[1] - LON_V[0]), 0.0, 1.0)
    return LON_M[0] + frac * (LON_M[1] - LON_M[0])


def miss(final_modes, gt_final, psi, v):
    """Whether no modality's final point (K, 2) is within the thresholds of ``gt_final`` (2,), in
    the frame of the recorded heading ``psi`` at speed ``v``."""
    e = np.asarray(final_modes, dtype=np.float64) - np.asarray(gt_final, dtype=np.float64)
    c, s = np.cos(psi), np.sin(psi)
    lon, lat = e[:, 0] * c + e[:, 1] * s, -e[:, 0] * s + e[:, 1] * c
    return not bool(((np.abs(lon) <= lon_threshold(v)) & (np.abs(lat) <= LAT_M)).any())


def case_metrics(modes, gt, psi, v):
    """(ADE of the best modality, FDE of the best modality, miss) of one case: modes (K, T, 2)
    against the recorded positions ``gt`` (T, 2), heading ``psi`` and speed ``v`` at the final frame."""
    err = np.hypot(*(np.asarray(modes) - np.asarray(gt)[None]).transpose(2, 0, 1))  # (K, T)
    return float(err.mean(1).min()), float(err[:, -1].min()), miss(np.asarray(modes)[:, -1], gt[-1], psi, v)


def summarise(per_case):
    """Mean minADE, minFDE and MR over cases [(ade, fde, miss), ...]."""
    if not per_case:
        return {"minADE": None, "minFDE": None, "MR": None, "n_cases": 0}
    a = np.array(per_case, dtype=np.float64)
    return {"minADE": float(a[:, 0].mean()), "minFDE": float(a[:, 1].mean()), "MR": float(a[:, 2].mean()),
            "n_cases": int(len(a))}


def case_frames(track, t0, n_frames):
    """Rows (indices into ``track``) of frames t0 + 1 … t0 + n_frames, or None unless the track
    holds t0 and every one of them (a 10 Hz :class:`~particlepred.io.tracks.Track`)."""
    want = np.arange(int(t0), int(t0) + n_frames + 1)
    idx = np.searchsorted(track.frame, want)
    if idx[-1] >= len(track.frame) or not np.array_equal(track.frame[np.minimum(idx, len(track.frame) - 1)], want):
        return None
    return idx[1:]


def write_csv(rows, path):
    """Write the submission rows (dicts keyed by :data:`COLUMNS`) atomically."""
    with atomic_path(path, suffix=".csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=COLUMNS)
            wr.writeheader()
            for r in rows:
                wr.writerow({k: (f"{r[k]:.3f}" if isinstance(r[k], float) else r[k]) for k in COLUMNS})


def read_csv(path):
    """A submission back as ``{(recording, case_id): (track_id, frames (T,), modes (6, T, 2))}``;
    a malformed file raises one line naming it and the problem."""
    cases = {}
    try:
        with open(path, newline="") as fh:
            rd = csv.DictReader(fh)
            if rd.fieldnames != COLUMNS:
                raise DataError(f"{path}: columns must be {', '.join(COLUMNS)}")
            for n, r in enumerate(rd, start=2):
                key = (r["recording"], int(r["case_id"]))
                xy = np.array([[float(r[f"x{k}"]), float(r[f"y{k}"])] for k in range(1, MODES + 1)])
                if not np.isfinite(xy).all():
                    raise DataError(f"{path}:{n}: a modality is not finite")
                cases.setdefault(key, (int(r["track_id"]), [], []))
                cases[key][1].append(int(r["frame_id"]))
                cases[key][2].append(xy)
    except (ValueError, KeyError) as exc:
        if isinstance(exc, DataError):
            raise
        raise DataError(f"{path}: malformed submission ({exc})") from None
    return {k: (tid, np.array(fr), np.stack(m, 1)) for k, (tid, fr, m) in cases.items()}


def score_csv(path, recordings):
    """minADE, minFDE and MR of a submission, recomputed from the CSV alone and the recordings
    (``{name: Recording}`` at 10 Hz, :func:`~particlepred.io.read_tracks`)."""
    per_case = []
    for (rec, _), (tid, frames, modes) in sorted(read_csv(path).items()):
        if rec not in recordings or tid not in recordings[rec].tracks:
            raise DataError(f"{path}: no track {tid} in recording {rec!r}")
        tr = recordings[rec].tracks[tid]
        idx = np.searchsorted(tr.frame, frames)
        if idx.max() >= len(tr.frame) or not np.array_equal(tr.frame[idx], frames):
            raise DataError(f"{path}: recording {rec!r} does not hold track {tid} at every frame of its case")
        per_case.append(case_metrics(modes, tr.xy[idx], tr.psi[idx[-1]], float(np.hypot(*tr.vxy[idx[-1]]))))
    return summarise(per_case)


def recording_name(path):
    """``vehicle_tracks_033`` for ``.../vehicle_tracks_033.csv``."""
    return os.path.splitext(os.path.basename(path))[0]
