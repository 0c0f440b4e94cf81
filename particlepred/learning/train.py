"""Training: Adam on the negative ELBO, validation split by recording, early stopping.

The same seed gives the same model: the seed fixes torch's generator for initialisation,
dropout, the reparameterisation noise and the batch order (training is an entry point, so it
seeds torch's global generator once, here).
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from particlepred.kinematics import tune_kf
from particlepred.learning.cvae import CVAE, CVAEConfig
from particlepred.learning.features import ROLES, build_batch
from particlepred.learning.predictor import CVAEPredictor


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings."""

    epochs: int = 400
    batch_size: int = 128
    lr: float = 2e-3
    weight_decay: float = 1e-4
    patience: int = 25
    seed: int = 0
    # the model's own settings default to the model's defaults (one place to change them)
    z_dim: int = CVAEConfig.z_dim
    hidden: int = CVAEConfig.hidden
    beta: float = CVAEConfig.beta
    dropout: float = CVAEConfig.dropout
    use_surr: bool = CVAEConfig.use_surr
    frames: str = "posterior"
    noise_aware: bool = False  # a prior per tracker uncertainty level, and the level as an input
    # the prior's bound on a filtered state's turn (1/m, kinematics.bound_turn); None: the plain
    # KF-CA (the 3 s default was trained so, and got the bound afterwards)
    prior_max_curvature: float | None = None
    # each vehicle's reported velocity at every history point as inputs (features.build_batch)
    hist_velocity: bool = False
    # with noise_aware: the tracked levels' prior as a least-squares map of the history's positions
    # and velocities (learning.linear_prior), fitted on their training windows, in place of their KFs
    linear_prior: bool = False
    # m/s: N(0, this^2) on the clean training windows' history velocities, after the KFs are tuned
    # on them as recorded (learning.augment.jittered_velocities); 0 leaves them as recorded
    velocity_jitter: float = 0.0
    # the seed of the velocity jitter's draws (the CLI's tracked copies take it too); None: ``seed``.
    # Two models of one data_seed and other seeds differ in initialisation and minibatch order only
    data_seed: int | None = None


def _tune_kfs(scenes, n_future):
    a, H = scenes.arrays, scenes.n_hist
    out = []
    for role in ROLES:
        cfg, _ = tune_kf(a[f"{role}_xy"][:, :H], a[f"{role}_v"][:, 0], a[f"{role}_xy"][:, H : H + n_future])
        out.append(cfg)
    return tuple(out)


NOISE_GRID_R = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5)  # m: tracked histories want more than clean ones


def _noise_prior(scenes, n_future, fallback):
    """A KF per role and uncertainty level, each tuned on the training windows of its level; a
    level too rare for a role takes the nearest tuned one, and a role with none tuned takes its
    ``fallback`` (the one KF tuned on all its windows)."""
    from particlepred.learning.features import NoisePrior
    from particlepred.scenes.dataset import pos_std

    a, H = scenes.arrays, scenes.n_hist
    stds = [np.round(pos_std(scenes, r), 6) for r in ROLES]
    levels = tuple(float(v) for v in np.unique(np.concatenate(stds)))
    kfs = []
    for j, role in enumerate(ROLES):
        per = []
        for lv in levels:
            m = stds[j] == lv
            if m.sum() < 50:  # too few windows of this level for this role
                per.append(None)
                continue
            cfg, _ = tune_kf(a[f"{role}_xy"][m, :H], a[f"{role}_v"][m, 0], a[f"{role}_xy"][m, H : H + n_future],
                             grid_r=NOISE_GRID_R)
            per.append(cfg)
        done = [k for k, c in enumerate(per) if c is not None]
        kfs.append(tuple(c if c is not None else per[min(done, key=lambda i: abs(i - k))] if done else fallback[j]
                         for k, c in enumerate(per)))
    return NoisePrior(levels, tuple(kfs))


MAX_VELOCITY_JITTER = 10.0  # m/s: more is no longer a velocity's noise


def _jittered(scenes, sigma, seed):
    """``scenes`` with every clean history's velocities jittered, role by role (a tracked copy can
    hold one role tracked and the other clean; a tracked history's velocities are its tracker's
    already); the validation windows are not passed here and stay as recorded."""
    from particlepred.learning.augment import jittered_velocities
    from particlepred.scenes.dataset import SceneSet, pos_std

    jit = jittered_velocities(scenes, sigma, np.random.default_rng([seed, 1]))
    out = dict(scenes.arrays)
    for role in ("ego", "pred"):
        clean = pos_std(scenes, role) == 0
        out[f"{role}_v"] = np.where(clean[:, None, None], jit.arrays[f"{role}_v"], scenes.arrays[f"{role}_v"])
    return SceneSet(out, scenes.meta)


FRAME_FAILURE_SCALES = 30.0  # a residual this many robust scales from its median is a frame failure


def frame_failures_dropped(batch, like=None):
    """``batch`` without its windows whose training target is a frame failure, and how many went.

    A target is the recorded future's residual on the prior in the frame of a route. Where the
    route posterior's frame route crosses itself, or the vehicle is read on another branch of
    it, that residual can be tens of metres at 0.2 s (one training window of the 1 s default:
    −96.9 m, among 4,485 of its noise level within ±0.6 m). One such window set its level's
    residual scale (a std) 21× its neighbours'. Every prediction at that level then decoded its
    samples that much too wide: the stop-22 default, behind a 12 cm tracker, missed the ego by
    more than 1 m at 0.2 s in 203 validation windows. A window is dropped when any residual lies
    more than :data:`FRAME_FAILURE_SCALES` robust scales (1.4826 × the median absolute deviation,
    what a Gaussian's std would be, unmoved by a few gross outliers; per role, noise level, step
    and axis) from its median. The scales are this batch's own, or ``like``'s, the
    training batch's, for a validation batch. Nothing is dropped from a batch without targets.
    """
    if batch.target is None:
        return batch, 0
    ref = batch if like is None else like
    bad = np.zeros(len(batch.x), bool)
    for j in range(batch.target.shape[1]):
        g_ref = np.zeros(len(ref.x), int) if ref.levels is None else ref.levels[:, j]
        g = np.zeros(len(batch.x), int) if batch.levels is None else batch.levels[:, j]
        for lv in np.unique(g):
            m, r_ref = g == lv, ref.target[g_ref == lv, j]
            if not len(r_ref):
                continue
            med = np.median(r_ref, 0)
            sc = 1.4826 * np.median(np.abs(r_ref - med), 0) + 1e-3
            bad[m] |= (np.abs(batch.target[m, j] - med) > FRAME_FAILURE_SCALES * sc).any((1, 2))
    if not bad.any():
        return batch, 0
    return batch.take(np.flatnonzero(~bad)), int(bad.sum())


def train_cvae(train_scenes, val_scenes, routeset, config=TrainConfig(), progress=True, max_seconds=None, prior_from=None):
    """Fit a CVAE on ``train_scenes``, stopping early on ``val_scenes`` (other recordings).

    ``prior_from``, a trained :class:`~particlepred.learning.predictor.CVAEPredictor`, gives its
    prior KFs and noise prior instead of tuning them on ``train_scenes``: an ensemble member
    trained on other draws of the data (``particlepred train --kf-from``) then decodes on the
    same prior as the others, and the members share one batch of inputs.

    Returns
    -------
    predictor : CVAEPredictor
    history : dict
        Per-epoch train and validation losses, the best epoch and the wall time.
    """
    if not (np.isfinite(config.velocity_jitter) and 0.0 <= config.velocity_jitter <= MAX_VELOCITY_JITTER):
        # refused before the KFs are tuned, not minutes later where the jitter is applied
        raise ValueError(f"velocity_jitter must be in [0, {MAX_VELOCITY_JITTER:g}] m/s, got {config.velocity_jitter!r}")
    torch.manual_seed(config.seed)
    H = train_scenes.n_hist
    F = train_scenes.arrays["ego_xy"].shape[1] - H
    if prior_from is not None:
        if (prior_from.noise_prior is not None) != bool(config.noise_aware) or prior_from.linear_prior is not None \
                or prior_from.n_future != F:
            raise ValueError("prior_from must be a model of this horizon with a noise prior exactly when noise_aware, "
                             "and no linear prior")
        kf, noise = tuple(prior_from.kf), prior_from.noise_prior
    else:
        kf = _tune_kfs(train_scenes, F)
        noise = _noise_prior(train_scenes, F, kf) if config.noise_aware else None
    # The frames of inference (routes from the 1 s history), not the driven routes: the
    # network then learns to absorb the route posterior's mistakes instead of meeting them
    # for the first time at test time.
    k_max = config.prior_max_curvature  # a value out of range is refused by kinematics.bound_turn, here
    hv = bool(config.hist_velocity)
    linear = None
    if config.linear_prior:
        from particlepred.learning.linear_prior import fit_linear_prior

        linear = fit_linear_prior(train_scenes, noise, F)
    kw = dict(noise=noise, max_curvature=k_max, hist_velocity=hv, linear=linear)
    if config.velocity_jitter:
        train_scenes = _jittered(train_scenes, config.velocity_jitter,
                                 config.seed if config.data_seed is None else config.data_seed)
    tr = build_batch(train_scenes, routeset, kf, config.frames, **kw)
    va = build_batch(val_scenes, routeset, kf, config.frames, **kw)
    tr, dropped = frame_failures_dropped(tr)
    va, dropped_va = frame_failures_dropped(va, like=tr)
    x_mean, x_std = tr.x.mean(0), tr.x.std(0) + 1e-6
    if noise is None:
        y_std = tr.target.std(0) + 1e-3
    else:  # per level (see NoisePrior): a level a role never has gets that role's overall scale
        y_std = np.stack([np.stack([tr.target[tr.levels[:, j] == lv, j].std(0) if (tr.levels[:, j] == lv).sum() > 1
                                    else tr.target[:, j].std(0) for j in range(len(ROLES))])
                          for lv in range(len(noise.pos_std))]) + 1e-3
    cvae_cfg = CVAEConfig(n_x=tr.x.shape[1], n_future=F, z_dim=config.z_dim, hidden=config.hidden,
                          beta=config.beta, dropout=config.dropout, use_surr=config.use_surr)
    model = CVAE(cvae_cfg)
    extra = {} if noise is None else {"noise_prior": noise.as_dict()}
    extra["frame_failures_dropped"] = {"train": dropped, "val": dropped_va}
    if k_max is not None:
        extra["prior_max_curvature"] = float(k_max)
    if hv:
        extra["hist_velocity"] = True
    if linear is not None:
        extra["linear_prior"] = linear.as_dict()
    pred = CVAEPredictor(model, x_mean, x_std, y_std, kf, extra)
    Xt, St, Mt = pred.tensors(tr)
    Yt = torch.as_tensor(tr.target / pred.y_scale(tr), dtype=torch.float32)
    Xv, Sv, Mv = pred.tensors(va)
    Yv = torch.as_tensor(va.target / pred.y_scale(va), dtype=torch.float32)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=8)
    gen = torch.Generator().manual_seed(config.seed)
    best, best_state, bad, hist = np.inf, None, 0, {"train": [], "val": [], "val_recon": []}
    t0 = time.time()
    bar = range(config.epochs)
    if progress:
        from tqdm import tqdm

        bar = tqdm(bar, desc="train cvae", unit="epoch")
    for epoch in bar:
        model.train()
        perm = torch.randperm(len(Xt), generator=gen)
        tot = 0.0
        for i in range(0, len(perm), config.batch_size):
            idx = perm[i : i + config.batch_size]
            loss, _, _ = model.loss(Xt[idx], St[idx], Mt[idx], Yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(idx)
        model.eval()
        with torch.no_grad():
            vl, vr, _ = model.loss(Xv, Sv, Mv, Yv)
        vl = float(vl)
        sched.step(vl)
        hist["train"].append(tot / len(Xt))
        hist["val"].append(vl)
        hist["val_recon"].append(float(vr))
        if progress:
            bar.set_postfix(train=f"{tot / len(Xt):.3f}", val=f"{vl:.3f}")
        if vl < best - 1e-4:
            best, best_state, bad = vl, copy.deepcopy(model.state_dict()), 0
            hist["best_epoch"] = epoch
        else:
            bad += 1
        if bad >= config.patience or (max_seconds and time.time() - t0 > max_seconds):
            break
    if best_state is None:
        from particlepred.errors import ParticlepredError

        raise ParticlepredError("training never reached a finite validation loss (check the data and --epochs)")
    model.load_state_dict(best_state)
    hist["seconds"] = time.time() - t0
    hist["epochs_run"] = len(hist["val"])
    meta = {"train_config": asdict(config), "history": hist, **extra}
    return CVAEPredictor(model, x_mean, x_std, y_std, kf, meta), hist
