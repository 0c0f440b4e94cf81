"""From scene windows to the CVAE's inputs, kinematic prior and targets.

For each window the pair frame is chosen first:

- ``routes="truth"`` (training): the routes each vehicle drove (from its full recorded track);
- ``routes="posterior"`` (evaluation, inference): the most probable pair of routes from the
  1 s histories (:func:`~particlepred.geometry.route_posterior.route_posterior`) whose paths
  meet, so nothing from the future is used.

The kinematic prior is filterpy's constant-acceleration Kalman filter run over the history and
extrapolated (:func:`particlepred.kinematics.kf_ca`), expressed in the frame. On the
validation recordings it is far closer to the truth than constant acceleration along the
reference path (1 s RMSE 0.24 / 0.25 m against 0.43 / 0.58 m for ego / pred): the vehicles'
own paths are smoother than any shared reference path, so CA in (s, d) inherits the path's
small curvature wiggles. The network decodes (s, d) residuals on top of that prior, so it never
starts below physics, and the Frenet residual does not depend on where the map lies.

Inputs are map-agnostic: each vehicle's history and prior in its own local frame (origin at its
current position, x along its heading), its Frenet state relative to the cross point, the
curvature of its path ahead, its size, the other vehicle's relative state, and the surrounding
vehicles' relative states (a separate set input).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

from particlepred.kinematics import KFConfig, kf_ca
from particlepred.geometry.heading import velocity_heading
from particlepred.geometry.route_posterior import route_posterior
from particlepred.scenes.dataset import pos_std

ROLES = ("pred", "ego")
CURV_AHEAD_M = (0.0, 5.0, 10.0, 20.0, 30.0, 45.0)
N_SURR_FEAT = 10


@dataclass
class Batch:
    """Model-ready arrays for W windows (float64 here; the model casts to float32).

    Attributes
    ----------
    x : (W, D) conditioning features
    surr : (W, K, N_SURR_FEAT) surrounding-vehicle features, zero where absent
    surr_mask : (W, K) True where a surrounding vehicle is present
    prior_sd : (W, 2, F, 2) kinematic prior in the pair frame, roles (pred, ego)
    target : (W, 2, F, 2) or None, ground-truth residual (s, d) on top of the prior
    routes : (W, 2) route index of (pred, ego) used for the frame
    s0 : (W, 2) arc length of the cross point on those routes
    route_probs : (W, 2, R) or None, the route posteriors of (pred, ego) behind the frames
        (``routes="posterior"`` only)
    s_now : (W, 2) or None, each vehicle's current arc length relative to the cross point
    levels : (W, 2) or None, each vehicle's uncertainty level (with a :class:`NoisePrior`)
    """

    x: np.ndarray
    surr: np.ndarray
    surr_mask: np.ndarray
    prior_sd: np.ndarray
    target: np.ndarray | None
    routes: np.ndarray
    s0: np.ndarray
    route_probs: np.ndarray | None = None
    s_now: np.ndarray | None = None
    levels: np.ndarray | None = None

    def take(self, idx):
        """The windows ``idx`` (an index array), every per-window array indexed (copies)."""
        return Batch(**{f.name: None if getattr(self, f.name) is None else getattr(self, f.name)[idx]
                        for f in fields(self)})


@dataclass(frozen=True)
class NoisePrior:
    """The KF prior as a function of the history's position uncertainty.

    A tracker's successive estimates are themselves filtered, so their errors are correlated
    in time: fed to the prior's KF as independent measurements with the tracker's own variance,
    they make it overconfident. Instead the prior's noise (q, r) is tuned on training windows
    at each uncertainty level, as the tracker delivered them (:mod:`~particlepred.learning.augment`),
    and a window takes the level nearest its own reported std (in log(std + 1 cm)). The
    network also sees log(std + 1 cm), and its residuals are normalised per level (a clean
    window's residual is 5–100× smaller than a tracked one's, and normalised together the clean
    windows would hardly count in the loss), so one model serves clean and tracked histories.

    Attributes
    ----------
    pos_std : tuple of float
        The levels, m (0 is the smoothed recordings).
    kf : tuple of (tuple of KFConfig)
        Per role (pred, ego), one config per level.
    """

    pos_std: tuple
    kf: tuple

    def index(self, std):
        lv = np.log(np.asarray(self.pos_std) + 0.01)
        return np.abs(np.log(np.asarray(std, dtype=np.float64)[:, None] + 0.01) - lv[None]).argmin(1)

    def as_dict(self):
        return {"pos_std": list(self.pos_std), "kf": [[asdict(k) for k in role] for role in self.kf]}

    @classmethod
    def from_dict(cls, obj):
        return cls(tuple(float(v) for v in obj["pos_std"]), tuple(tuple(KFConfig(**k) for k in role) for role in obj["kf"]))


def _rot(xy, psi):
    c, s = np.cos(psi), np.sin(psi)
    x, y = c * xy[..., 0] + s * xy[..., 1], -s * xy[..., 0] + c * xy[..., 1]
    out = np.empty(x.shape + (2,), dtype=np.result_type(x, y))  # np.stack's numbers, in fewer numpy calls
    out[..., 0], out[..., 1] = x, y
    return out


N_HIST = 6  # history points of a window (1 s at 5 Hz, t0 included), as the scenes are built


def n_inputs(n_future, noise_aware=False, hist_velocity=False, n_hist=N_HIST):
    """How many inputs :func:`build_batch` gives a window: per vehicle its history and prior in
    its local frame, speed, s, d, the path's curvature ahead and its dimensions (and the
    reported position std, the history's velocities), then the pair's relative position and
    velocity. A model config is checked against it on load.

    Examples
    --------
    >>> n_inputs(5, noise_aware=True), n_inputs(5, noise_aware=True, hist_velocity=True)
    (68, 92)
    """
    per = 2 * (n_hist - 1) + 2 * n_future + 3 + len(CURV_AHEAD_M) + 2
    per += int(bool(noise_aware)) + (2 * n_hist if hist_velocity else 0)
    return 2 * per + 4


def velocity_history(v, psi):
    """Each window's reported velocities (W, H, 2) in the frame of its last one: the x axis along
    the last velocity (:func:`~particlepred.geometry.heading.velocity_heading`: along the
    reported heading ``psi`` (W,) where the vehicle barely moves), so the inputs are the speeds and the velocity's turn over
    the history, whatever a tracker reports as heading (a box's orientation, a filter's
    course). In the frame of the heading, a recording's last velocity has no sideways part at
    all (its yaw follows its velocity), and a tracker whose heading is 1° off would put that
    input tens of training standard deviations out.

    Examples
    --------
    >>> v = np.array([[[0.0, 4.0], [0.0, 5.0]]])  # northward, speeding up
    >>> velocity_history(v, np.array([0.0])).round(6).tolist()  # the heading says east: ignored
    [[[4.0, 0.0], [5.0, 0.0]]]
    """
    v = np.asarray(v, dtype=np.float64)
    return _rot(v, velocity_heading(v[:, -1], psi)[:, None])


def choose_frames(scenes, routeset, routes="truth"):
    """(W, 2) routes of (pred, ego), (W, 2) cross-point arc lengths, one frame per window, and the
    (W, 2, R) route posteriors they came from (None with ``routes="truth"``)."""
    a = scenes.arrays
    W, H = scenes.n_windows, scenes.n_hist
    rts = np.zeros((W, 2), np.int64)
    s0 = np.zeros((W, 2))
    probs = None if routes == "truth" else np.zeros((W, 2, len(routeset)))
    frame = routeset.pair_frame

    for w in range(W):
        if routes == "truth":
            rp, re = int(a["pred_route"][w]), int(a["ego_route"][w])
            fr = frame(re, rp)
        else:
            pp, _ = route_posterior(routeset, a["pred_xy"][w, :H])
            pe, _ = route_posterior(routeset, a["ego_xy"][w, :H])
            probs[w] = pp, pe
            joint = np.outer(pp, pe)
            fr, rp, re = None, int(np.argmax(pp)), int(np.argmax(pe))
            for k in np.argsort(joint.ravel())[::-1][:12]:
                cand_p, cand_e = divmod(int(k), len(pe))
                if joint.ravel()[k] <= 0:
                    break
                fr = frame(cand_e, cand_p)
                if fr is not None:
                    rp, re = cand_p, cand_e
                    break
        rts[w] = (rp, re)
        if fr is not None:
            s0[w] = (fr.s0_pred, fr.s0_ego)
        else:  # paths that never meet: the origin at each vehicle's current position
            for j, (role, r) in enumerate(zip(ROLES, (rp, re))):
                s0[w, j] = routeset.paths[r].to_frenet(a[f"{role}_xy"][w, H - 1 : H])[0][0]
    return rts, s0, probs


def kf_prior(scenes, j, n_future, kf, noise=None, max_curvature=None, linear=None):
    """The prior of role ``j`` (0 pred, 1 ego) in x, y (W, F, 2), and each window's
    uncertainty level (W,) (None without a :class:`NoisePrior`): the one KF ``kf[j]``, or the
    level's own. ``max_curvature`` bounds each filtered state's turn before it is extrapolated
    (:func:`~particlepred.kinematics.bound_turn`: a model's prior,
    :attr:`~particlepred.learning.predictor.CVAEPredictor.prior_max_curvature`); None gives the
    KF-CA baseline. With a ``linear`` prior
    (:class:`~particlepred.learning.linear_prior.LinearPrior`, which needs ``noise``) a window of
    a level the map is used at takes the map instead of its KF (and so has no state to bound)."""
    role = ROLES[j]
    a, H = scenes.arrays, scenes.n_hist
    xy, v0 = a[f"{role}_xy"][:, :H], a[f"{role}_v"][:, 0]
    if noise is None:
        return kf_ca(xy, v0, n_future, kf[j], max_curvature), None
    level = noise.index(pos_std(scenes, role))
    prior = np.zeros((len(xy), n_future, 2))
    mapped = np.zeros(len(xy), bool) if linear is None else np.asarray(linear.used)[level]
    if mapped.any():  # one call: the map groups its windows by level itself
        prior[mapped] = linear.predict(scenes, j, n_future, level)[mapped]
    for lv in np.unique(level[~mapped]):
        m = level == lv
        prior[m] = kf_ca(xy[m], v0[m], n_future, noise.kf[j][lv], max_curvature)
    return prior, level


def build_batch(scenes, routeset, kf=(KFConfig(), KFConfig()), routes="truth", n_future=None, targets=True,
                surroundings=True, noise=None, max_curvature=None, hist_velocity=False, linear=None):
    """Features, prior and (if the future is in ``scenes``) targets for every window.

    Parameters
    ----------
    scenes : SceneSet
    routeset : RouteSet
    kf : (KFConfig, KFConfig)
        Prior KF of (pred, ego), tuned on training windows.
    routes : {"truth", "posterior"}
    n_future : int, optional
        Prediction steps; defaults to the future the scenes hold.
    targets : bool
        Also compute the training targets when the scenes hold the future (inference
        does not need them).
    surroundings : bool
        Build the surrounding-vehicle features (a model without them gets empty ones).
    noise : NoisePrior, optional
        A prior per uncertainty level (in place of ``kf``) and the uncertainty as an input.
    max_curvature : float, optional
        The prior's bound on each state's turn (:func:`kf_prior`).
    hist_velocity : bool
        Also give each vehicle's reported velocity at every history point, in the frame of its
        last velocity (:func:`velocity_history`; H × 2 inputs per vehicle): a second reading of
        the motion beside the positions the KF prior filters.
    linear : LinearPrior, optional
        The tracked levels' prior as a learned linear map of the history (:func:`kf_prior`), in
        place of their KFs.
    """
    a = scenes.arrays
    H = scenes.n_hist
    F = n_future or (a["ego_xy"].shape[1] - H)
    W = scenes.n_windows
    rts, s0, probs = choose_frames(scenes, routeset, routes)
    feats, prior_sd, s_rel = [], np.zeros((W, 2, F, 2)), np.zeros((W, 2))
    levels = None if noise is None else np.zeros((W, 2), np.int64)
    target = np.zeros((W, 2, F, 2)) if targets and a["ego_xy"].shape[1] >= H + F else None
    for j, role in enumerate(ROLES):
        xy, psi = a[f"{role}_xy"], a[f"{role}_psi"]
        now, psi0 = xy[:, H - 1], psi[:, H - 1]
        prior, level = kf_prior(scenes, j, F, kf, noise, max_curvature, linear)
        if noise is not None:
            levels[:, j], std = level, pos_std(scenes, role)
        s_now = np.zeros(W)
        d_now = np.zeros(W)
        curv = np.zeros((W, len(CURV_AHEAD_M)))
        for r in np.unique(rts[:, j]):
            m = rts[:, j] == r
            path = routeset.paths[r]
            # along the path from the vehicle's position: an extrapolation that leaves the ring
            # must not be read on another part of the route (ReferencePath.to_frenet_along)
            sn, dn = path.to_frenet(now[m])
            s, d = path.to_frenet_along(prior[m], now[m], start_s=sn)
            prior_sd[m, j] = np.stack([s - s0[m, j, None], d], -1)
            s_now[m], d_now[m] = sn - s0[m, j], dn
            curv[m] = path.curvature_at(sn[:, None] + np.array(CURV_AHEAD_M))
            if target is not None:
                gs, gd = path.to_frenet_along(xy[m, H : H + F], now[m], start_s=sn)
                target[m, j] = np.stack([gs - s0[m, j, None], gd], -1) - prior_sd[m, j]
        s_rel[:, j] = s_now
        hist_local = _rot(xy[:, : H - 1] - now[:, None], psi0[:, None])
        prior_local = _rot(prior - now[:, None], psi0[:, None])
        speed = np.hypot(*a[f"{role}_v"][:, H - 1].T)
        feats += [hist_local.reshape(W, -1), prior_local.reshape(W, -1), speed[:, None], s_now[:, None],
                  d_now[:, None], curv * 10.0, a[f"{role}_dims"]]
        if hist_velocity:
            feats.append(velocity_history(a[f"{role}_v"][:, :H], psi0).reshape(W, -1))
        if noise is not None:
            feats.append(np.log(std + 0.01)[:, None])
    # the pred relative to the ego, in the ego's frame
    e_now, e_psi = a["ego_xy"][:, H - 1], a["ego_psi"][:, H - 1]
    rel = _rot(a["pred_xy"][:, H - 1] - e_now, e_psi)
    relv = _rot(a["pred_v"][:, H - 1] - a["ego_v"][:, H - 1], e_psi)
    feats += [rel, relv]
    if surroundings:
        surr, mask = surround_features(scenes)
    else:
        K = a["surr_xy"].shape[1]
        surr, mask = np.zeros((W, K, N_SURR_FEAT)), np.zeros((W, K), bool)
    return Batch(np.concatenate(feats, 1), surr, mask, prior_sd, target, rts, s0, probs, s_rel, levels)


def surround_features(scenes):
    """(W, K, 10) relative positions and velocities of surrounding vehicles in both local frames."""
    a = scenes.arrays
    H = scenes.n_hist
    sxy = a["surr_xy"]
    mask = np.isfinite(sxy[:, :, H - 1, 0]) & np.isfinite(sxy[:, :, H - 2, 0])
    cur = np.nan_to_num(sxy[:, :, H - 1])
    vel = np.nan_to_num((sxy[:, :, H - 1] - sxy[:, :, H - 2]) / 0.2)
    out = []
    for role in ("ego", "pred"):
        now, psi0 = a[f"{role}_xy"][:, H - 1], a[f"{role}_psi"][:, H - 1]
        vnow = a[f"{role}_v"][:, H - 1]
        out += [_rot(cur - now[:, None], psi0[:, None]) / 10.0, _rot(vel - vnow[:, None], psi0[:, None]) / 5.0]
    out.append(np.nan_to_num(a["surr_dims"]) / 5.0)
    feat = np.concatenate(out, -1)
    return np.where(mask[..., None], feat, 0.0), mask
