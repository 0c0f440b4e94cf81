"""``train``, ``evaluate`` and ``fit-irl``: the learned and the planning models."""

from __future__ import annotations

import os

import numpy as np

from particlepred.cli.common import (EVAL_MODULES, SCENE_MODULES, _check_entrance, _load_routes, _scenes_for, check_horizons,
                                     primed, routes_path, runner, scene_parts, sharded_scenes, write_json)
from particlepred.errors import ParticlepredError


def cmd_train(args):
    from particlepred.evaluation.evaluate import entrance_mask
    from particlepred.io import scenario_paths, select_files
    from particlepred.learning.card import write_card
    from particlepred.learning.train import MAX_VELOCITY_JITTER, TrainConfig, train_cvae

    rs = _load_routes(args)
    _check_entrance(rs, args.exclude_entrance)
    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    if args.val_files:
        val = select_files(track_dir, args.val_files)
        files = [f for f in files if f not in val]
    else:  # the last recordings of the selection, never windows of the same recordings
        n_val = max(1, round(0.125 * len(files)))
        files, val = files[:-n_val], files[-n_val:]
    if not files:
        raise ParticlepredError("no training recordings left after the validation split")
    if args.copies > 1 and not args.tracker_noise:
        raise ParticlepredError("--copies repeats the clean and the tracked windows: add --tracker-noise")
    if not (np.isfinite(args.velocity_jitter) and 0 <= args.velocity_jitter <= MAX_VELOCITY_JITTER):
        raise ParticlepredError(f"--velocity-jitter must be in [0, {MAX_VELOCITY_JITTER:g}] m/s, got {args.velocity_jitter}")
    if args.linear_prior and not args.noise_aware:
        raise ParticlepredError("--linear-prior maps tracked histories, one map per tracker level: add --noise-aware")
    if args.noise_aware and not args.tracker_noise:
        raise ParticlepredError("--noise-aware needs tracked windows to tune on: add --tracker-noise")
    n_future = int(round(args.horizon / 0.2))
    prior_from = None
    if args.kf_from:
        from particlepred.learning.predictor import CVAEPredictor

        prior_from = CVAEPredictor.load(args.kf_from)
        if prior_from.n_future != n_future:
            raise ParticlepredError(f"--kf-from {args.kf_from}: it predicts {prior_from.n_future * 0.2:g} s, not {args.horizon:g} s")
        if (prior_from.noise_prior is not None) != bool(args.noise_aware):
            raise ParticlepredError(f"--kf-from {args.kf_from}: " + ("it has a noise prior: add --noise-aware" if not args.noise_aware
                                                                   else "it has no noise prior: drop --noise-aware"))
        if args.linear_prior or prior_from.linear_prior is not None:
            raise ParticlepredError("--kf-from takes KFs; a linear prior is fitted on the data: use one or the other")
        # what the ensemble would refuse later, refused before minutes of training
        for what, theirs, ours in (("scenario", prior_from.meta.get("scenario"), args.scenario),
                                   ("--prior-max-curvature", prior_from.prior_max_curvature, args.prior_max_curvature),
                                   ("--hist-velocity", prior_from.hist_velocity, bool(args.hist_velocity)),
                                   ("--tracker-noise", prior_from.meta.get("tracker_noise_m", 0.0), args.tracker_noise)):
            if theirs != ours:
                raise ParticlepredError(f"--kf-from {args.kf_from}: its {what} is {theirs!r}, this run's {ours!r}: "
                                        "members of an ensemble share one recipe")
    data_seed = args.seed if args.data_seed is None else args.data_seed
    tr, va = _scenes_for(files, rs, n_future), _scenes_for(val, rs, n_future)
    if args.exclude_entrance is not None:
        tr = tr.take(~entrance_mask(tr, rs, args.exclude_entrance))
        va = va.take(~entrance_mask(va, rs, args.exclude_entrance))
    if tr.n_windows == 0 or va.n_windows == 0:
        raise ParticlepredError("no training or validation windows in the selected recordings")
    if not (np.isfinite(args.tracker_noise) and args.tracker_noise >= 0):
        raise ParticlepredError(f"--tracker-noise must be >= 0 metres, got {args.tracker_noise}")
    if args.tracker_noise:
        from particlepred.learning.augment import tracked_histories
        from particlepred.scenes.dataset import SceneSet

        # the clean windows plus a copy as a noisy tracker would deliver them, in both splits;
        # --copies repeats both in training, each tracked copy with its own noise
        rng = np.random.default_rng(data_seed)
        tr = SceneSet.concat([part for _ in range(args.copies) for part in (tr, tracked_histories(tr, args.tracker_noise, rng))])
        va = SceneSet.concat([va, tracked_histories(va, args.tracker_noise, rng)])
    cfg = TrainConfig(seed=args.seed, epochs=args.epochs, use_surr=not args.no_surr, beta=args.beta,
                      noise_aware=args.noise_aware, prior_max_curvature=args.prior_max_curvature,
                      hist_velocity=args.hist_velocity, linear_prior=args.linear_prior,
                      velocity_jitter=args.velocity_jitter, data_seed=data_seed)
    pred, hist = train_cvae(tr, va, rs, cfg, progress=not args.quiet, prior_from=prior_from)
    pred.meta.update(
        scenario=args.scenario, horizon_s=args.horizon, routeset=os.path.basename(str(args.routes or "")) or
        f"{args.scenario}.npz", train_files=[os.path.basename(f)[:-4] for f in files],
        val_files=[os.path.basename(f)[:-4] for f in val], n_train_windows=tr.n_windows,
        n_val_windows=va.n_windows, exclude_entrance=args.exclude_entrance, tracker_noise_m=args.tracker_noise,
        command="particlepred " + " ".join(args.argv),
    )
    from particlepred._interrupt import staged_dir

    with staged_dir(args.out) as tmp:  # the model folder appears whole, or not at all
        pred.save(tmp)
        write_card(tmp, pred, name=os.path.basename(os.path.normpath(args.out)))
    print(f"trained {hist['epochs_run']} epochs in {hist['seconds']:.0f} s (best {hist['best_epoch']}), "
          f"{tr.n_windows} train / {va.n_windows} val windows -> {args.out}")


def cmd_ensemble(args):
    """Combine trained members into one model folder (uncalibrated: run ``calibrate`` on it)."""
    from particlepred._interrupt import staged_dir
    from particlepred.learning.card import write_card
    from particlepred.learning.ensemble import MAX_MEMBERS, combine
    from particlepred.learning.predictor import CVAEPredictor

    if not 2 <= len(args.members) <= MAX_MEMBERS:
        raise ParticlepredError(f"--members: an ensemble takes 2 to {MAX_MEMBERS} models, got {len(args.members)}")
    preds = [CVAEPredictor.load(m) for m in args.members]
    pred = combine(preds, names=args.members, command="particlepred " + " ".join(args.argv))
    with staged_dir(args.out) as tmp:  # the model folder appears whole, or not at all
        pred.save(tmp)
        write_card(tmp, pred, name=os.path.basename(os.path.normpath(args.out)))
    print(f"an ensemble of {len(preds)} -> {args.out} (uncalibrated: particlepred calibrate --model {args.out} ...)")


def cmd_calibrate(args):
    """Fit the model's spread on validation recordings and write ``calibration.json`` into its folder."""
    from particlepred.io import scenario_paths, select_files
    from particlepred.learning.calibration import fit_calibration
    from particlepred.learning.predictor import CVAEPredictor

    pred = CVAEPredictor.load(args.model)
    rs = _load_routes(args)
    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    train = set(pred.meta.get("train_files", []))
    used = [os.path.basename(f)[:-4] for f in files if os.path.basename(f)[:-4] in train]
    if used:
        raise ParticlepredError(f"--files: {', '.join(used)} trained {args.model}; calibrate on recordings it never fitted")
    scenes = _scenes_for(files, rs, pred.n_future)
    if scenes.n_windows == 0:
        raise ParticlepredError("no interacting pairs in the selected recordings")
    cal = fit_calibration(pred, scenes, rs, n_samples=args.n_samples, seed=args.seed)
    cal.meta.update(scenario=args.scenario, command="particlepred " + " ".join(args.argv))
    cal.save(args.model)
    fmt = lambda v: " ".join(f"{x:.2f}" for x in v)  # noqa: E731
    print(f"spread factors pred {fmt(cal.scale[0])}, ego {fmt(cal.scale[1])} on {scenes.n_windows} windows "
          f"-> {os.path.join(str(args.model), 'calibration.json')}")


def cmd_evaluate(args):
    from particlepred.evaluation.shards import Artifacts

    if args.model is None:  # the shipped default of the horizon
        from particlepred.resources import models_dir

        args.model = os.fspath(models_dir() / f"cvae-ft-{args.horizon:g}s")
    art = Artifacts(model=args.model, irl=args.irl, routes=routes_path(args))
    with runner(args, art, EVAL_MODULES) as run:  # its workers warm up while this process loads
        _evaluate(args, run, art)


def _evaluate(args, run, art):
    from particlepred.evaluation.evaluate import check_scenes, cvae_summary, entrance_mask
    from particlepred.evaluation.shards import evaluate_shard
    from particlepred.io import scenario_paths, select_files
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.viz import plot_samples, save_figure

    pred = CVAEPredictor.load(args.model)
    horizon = args.horizon
    if int(round(horizon / 0.2)) != pred.n_future:
        raise ParticlepredError(
            f"{args.model}: the model predicts {pred.n_future * 0.2:g} s, not {horizon:g} s "
            f"(pass --horizon {pred.n_future * 0.2:g})"
        )
    cost_model = None
    if args.irl:
        from particlepred.planning.irl import CostModel

        cost_model = CostModel.load(args.irl)
        check_horizons(cost_model, pred, args)
    if args.filter and not args.irl:
        raise ParticlepredError("--filter needs the IRL cost: add --irl")
    if args.card and args.tracker_noise:
        raise ParticlepredError("--card records the model's clean-track metrics: drop --tracker-noise")
    rs = _load_routes(args)
    _check_entrance(rs, args.entrance)
    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    with primed(art, predictor=pred, cost_model=cost_model, routeset=rs):
        scenes = sharded_scenes(run, args, files, rs, pred.n_future)
        if args.entrance is not None:
            scenes = scenes.take(entrance_mask(scenes, rs, args.entrance))
        if args.tracker_noise:
            from particlepred.learning.augment import tracked_histories

            if not (np.isfinite(args.tracker_noise) and args.tracker_noise > 0):
                raise ParticlepredError(f"--tracker-noise must be > 0 metres, got {args.tracker_noise}")
            # histories as a KF tracker on noisy positions delivers them (one generator over
            # all windows, here in the parent); the futures stay recorded
            scenes = tracked_histories(scenes, args.tracker_noise, np.random.default_rng(args.seed), exact=True)
        check_scenes(pred, scenes)
        parts = run.map(evaluate_shard, _eval_shards(args, art, pred, scenes), label="particlepred evaluate",
                        count=lambda p: p["n_windows"])
    result, samples = cvae_summary(pred, scenes, [p["cvae"] for p in parts])
    result.update(scenario=args.scenario, files=scenes.meta["files"], model=str(args.model), entrance=args.entrance,
                  tracker_noise_m=args.tracker_noise)
    if args.irl:
        from particlepred.evaluation.planning_eval import mpc_summary
        from particlepred.planning.fit import references
        from particlepred.viz import plot_cost_check

        planning = mpc_summary([p["mpc"] for p in parts])
        result["methods"]["mpc"] = planning["method"]
        result["cost_check"] = planning["cost_check"]
        result["rational_density"] = planning["density"]
        # the demonstrations' future positions on their driven routes, per demonstration
        result["irl_loglik"] = references(cost_model, scenes, rs)
        if args.cost_figure and planning["examples"]:
            save_figure(plot_cost_check(scenes, planning["examples"]), args.cost_figure)
    if args.filter:
        from particlepred.evaluation.filter_eval import METHODS, filter_summary

        fe = filter_summary([p["filter"] for p in parts], args.seed)
        for name in METHODS:
            result["methods"][name] = fe[name]
        result["filter_streams"] = {"n_pairs": fe["n_pairs"], "n_windows": fe["n_windows"], "obs_sigma_m": args.obs_sigma,
                                    "plan": args.plan,
                                    "evidence_gain": fe["evidence_gain"]}
    if args.json:
        write_json(result, args.json)
    if args.card:
        from particlepred.learning.card import write_card

        write_card(args.model, pred, result, "particlepred " + " ".join(args.argv))
    if args.figure:
        rng = np.random.default_rng(args.seed)
        windows = sorted(rng.choice(scenes.n_windows, size=min(6, scenes.n_windows), replace=False).tolist())
        save_figure(plot_samples(rs, scenes, samples, windows), args.figure)
    m = result["methods"]
    for name in ("cvae", "kf_ca", "cv"):
        print(f"{name:>6}: RMSE at {horizon:g} s ego {m[name]['rmse']['ego'][-1]:.3f} m, pred {m[name]['rmse']['pred'][-1]:.3f} m; "
              f"collision rate {m[name]['collision_rate']:.3f}")
    if "mpc" in m:
        cc = result["cost_check"]
        print(f"   mpc: RMSE at {horizon:g} s pred {m['mpc']['rmse']['pred'][-1]:.3f} m; collision-free {cc['optimum_collision_free']:.4f}, "
              f"C(opt) <= C(gt) {cc['optimum_cost_le_truth']:.4f}, C(gt) < C(colliding) {cc['truth_lt_colliding']}, "
              f"median solve {cc['median_solve_ms']:.1f} ms")
    for name in ("filter", "filter_learned_only", "filter_null_rational"):
        if name in m:
            f = m[name]
            print(f"{name}: RMSE at {horizon:g} s pred {f['rmse']['pred'][-1]:.3f} m, expected ADE {f['expected_ade']:.3f} m, "
                  f"minADE6 {f['min_ade']['pred']:.3f} m, collision rate {f['collision_rate']:.4f}, mean rho {f['rho_mean']:.3f}, "
                  f"log evidence {f['log_evidence_per_step']}")
    print(f"{result['n_windows']} windows")


def _eval_shards(args, art, pred, scenes):
    """One :class:`~particlepred.evaluation.shards.EvalShard` per recording of ``scenes``: the
    filter's pairs are every ``--pair-stride``-th of all recordings' pairs, chosen here."""
    from particlepred.evaluation.shards import EvalShard, by_recording, split_pairs

    mpc = None
    if args.irl:
        from particlepred.smc.regime import pretrained_settings

        # the pred's path is the route posterior's choice, as for the CVAE
        mpc = {"examples": 3, "scale": pretrained_settings(pred.n_future).get("rational_scale")}
    subs = by_recording(scenes)
    pairs = [None] * len(subs)
    if args.filter:
        from particlepred.evaluation.filter_eval import stride_pairs

        pairs = split_pairs(stride_pairs(scenes, args.pair_stride), scenes)
    return [EvalShard(art, sub, args.n_samples, args.seed, mpc,
                      None if p is None else {"pairs": p, "n_particles": args.filter_particles, "plan": args.plan,
                                              "obs_sigma_m": args.obs_sigma})
            for sub, p in zip(subs, pairs)]


def cmd_fit_irl(args):
    from particlepred.io import scenario_paths, select_files
    from particlepred.planning.features import ALL_FEATURES
    from particlepred.planning.fit import fit_irl

    three = args.horizon == 3.0
    nominal = args.nominal or ("frenet" if three else "kf")
    v_des = args.v_des or ("hist_max" if three else "current")
    names = ALL_FEATURES if args.features is None else tuple(k.strip() for k in args.features.split(","))
    bad = [k for k in names if k not in ALL_FEATURES]
    if bad or not names:
        raise ParticlepredError(f"--features: unknown {bad}; choose from {', '.join(ALL_FEATURES)}")
    n_steps = int(round(args.horizon / 0.2))
    rs = _load_routes(args)
    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    n_held = max(1, round(0.125 * len(files)))
    train_f, held_f = files[:-n_held], files[-n_held:]
    if not train_f:
        raise ParticlepredError("fit-irl needs at least two recordings (training and held-out)")
    from particlepred.evaluation.shards import Artifacts, merge_scenes
    from particlepred.scenes.selection import Criteria

    # the extraction is sharded by recording; the fit itself runs here
    art = Artifacts(routes=routes_path(args))
    with runner(args, art, SCENE_MODULES) as run, primed(art, routeset=rs):
        parts = scene_parts(run, args, train_f + held_f, routes_path(args), n_steps)
    crit = Criteria(n_future=n_steps)
    tr, he = merge_scenes(parts[: len(train_f)], rs, crit), merge_scenes(parts[len(train_f) :], rs, crit)
    w_int = None
    if args.interaction_from:
        from particlepred.planning.irl import CostModel

        w_int = CostModel.load(args.interaction_from).weight("interaction")
    model = fit_irl(tr, he, rs, names=names, n_steps=n_steps, nominal=nominal, v_des=v_des, stride=args.stride,
                    interaction_weight=w_int)
    if args.interaction_from:
        model.meta["interaction_fixed_from"] = f"{args.interaction_from} ({model.meta['interaction_fixed_from']})"
    model.meta.update(scenario=args.scenario, train_files=[os.path.basename(f)[:-4] for f in train_f],
                      heldout_files=[os.path.basename(f)[:-4] for f in held_f], command="particlepred " + " ".join(args.argv))
    model.save(args.out)
    out = {"theta": dict(zip(model.names, map(float, model.theta))), "scales": dict(zip(model.names, model.scales.tolist())),
           "n_steps": model.n_steps, "nominal": model.nominal, "v_des": model.v_des, **model.meta}
    if args.json:
        write_json(out, args.json)
    print(f"theta {out['theta']}; held-out log-lik {model.meta['heldout_loglik']:.3f} "
          f"(hand-set {model.meta['heldout_loglik_handset']:.3f}, shuffled {model.meta['heldout_loglik_shuffled']:.3f}) -> {args.out}")
