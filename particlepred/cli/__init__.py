"""The ``particlepred`` console command, one module per group of subcommands (``data``,
``models``, ``filtering``; the paper's experiments live in :mod:`particlepred.experiments`).

Every user error (a bad file, a missing map, a malformed ``--files``) ends as one line on
stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import os
import sys

from particlepred.cli.common import MAX_PARTICLES, MAX_SEED, _data_args, _engine_args, _float_in, _int_at_least, _png
from particlepred.cli.data import cmd_demo, cmd_refpaths, cmd_scenes
from particlepred.cli.filtering import cmd_fit_regime, cmd_stream
from particlepred.cli.models import cmd_calibrate, cmd_ensemble, cmd_evaluate, cmd_fit_irl, cmd_train
from particlepred.errors import ParticlepredError
from particlepred.resources import models_dir
from particlepred.smc.regime import MIN_SWITCH_RATE

OBS_SIGMA = _float_in(0.0, 10.0)  # m: an observation noise floor
TRACKER_NOISE = _float_in(0.0, 10.0)  # m: a tracker's position noise (0: none)


def build_parser():
    parser = argparse.ArgumentParser(
        prog="particlepred",
        description="Probabilistic trajectory prediction: a particle filter over learned and rational futures.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("refpaths", help="build and refine the reference paths of a roundabout")
    _data_args(p)
    p.add_argument("--out", required=True,
                   help="route set file (.npz); its descriptor (.json, with the file's SHA-256) is written beside it")
    p.add_argument("--json", help="write a JSON report here")
    p.set_defaults(func=cmd_refpaths)

    p = sub.add_parser("scenes", help="extract interactive (ego, pred) windows")
    _data_args(p)
    p.add_argument("--out", required=True, help="scene file (.npz)")
    p.add_argument("--json", help="write the JSON summary here")
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--future-s", type=float, default=1.0, choices=[1.0, 3.0], help="future horizon, s")
    _engine_args(p)
    p.set_defaults(func=cmd_scenes)

    p = sub.add_parser("train", help="train the CVAE")
    _data_args(p, files_required=True)
    p.add_argument("--out", required=True, help="model folder, e.g. models/cvae-ft-1s")
    p.add_argument("--val-files", help="validation recordings (default: the last 1/8 of --files)")
    p.add_argument("--horizon", type=float, default=1.0, choices=[1.0, 3.0], help="future, s")
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--exclude-entrance", type=int, help="leave out windows whose ego enters from this lanelet")
    p.add_argument("--seed", type=_int_at_least(0, MAX_SEED), default=0)
    p.add_argument("--data-seed", type=_int_at_least(0, MAX_SEED),
                   help="the seed of the data's random draws (the tracked copies, the velocity jitter; default --seed): "
                        "models with one --data-seed and other --seed differ in initialisation and minibatch order only")
    p.add_argument("--kf-from", metavar="MODEL",
                   help="take the prior KFs (and the noise prior) of this trained model instead of tuning them: "
                        "ensemble members trained on other draws of the data then share one prior")
    p.add_argument("--epochs", type=_int_at_least(1), default=400)
    p.add_argument("--beta", type=_float_in(0.0, 1e3), default=0.1, help="KL weight, in [0, 1000]")
    p.add_argument("--no-surr", action="store_true", help="ignore the surrounding vehicles")
    p.add_argument("--tracker-noise", type=TRACKER_NOISE, default=0.0,
                   help="also train on the windows as a KF tracker on positions with up to this noise (m) delivers them")
    p.add_argument("--copies", type=_int_at_least(1), default=1,
                   help="with --tracker-noise: training holds this many copies of the clean windows, each with its own tracked copy")
    p.add_argument("--noise-aware", action="store_true",
                   help="with --tracker-noise: a KF prior per reported position uncertainty, and that uncertainty as an input")
    p.add_argument("--prior-max-curvature", type=_float_in(1e-3, 10.0),
                   help="bound the prior's filtered turn to this path curvature (1/m; a car's is at most about 0.2), "
                        "in training and in the saved model (default: the plain KF-CA prior)")
    p.add_argument("--hist-velocity", action="store_true",
                   help="also give the model each vehicle's reported velocity at every history point")
    p.add_argument("--velocity-jitter", type=float, default=0.0, metavar="M_PER_S",
                   help="add N(0, this^2) noise to the clean training windows' history velocities, so the model "
                        "does not lean on how the recordings smoothed velocities and positions together (default 0)")
    p.add_argument("--linear-prior", action="store_true",
                   help="with --noise-aware: tracked histories decode on a least-squares map of their positions and "
                        "velocities, fitted per role and tracker level on the training windows, instead of their KF")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("ensemble", help="combine CVAEs of one prior (train --kf-from) into one equal-weight "
                                        "mixture; calibrate it afterwards")
    p.add_argument("--members", nargs="+", required=True, metavar="MODEL", help="two or more CVAE model folders")
    p.add_argument("--out", required=True, help="the ensemble's model folder")
    p.set_defaults(func=cmd_ensemble)

    p = sub.add_parser("calibrate", help="fit the CVAE's spread on validation recordings (writes calibration.json)")
    _data_args(p, files_required=True)
    p.add_argument("--model", required=True, help="CVAE model folder")
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--n-samples", type=_int_at_least(10), default=100)
    p.add_argument("--seed", type=_int_at_least(0, MAX_SEED), default=0)
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("fit-irl", help="fit the IRL cost (Laplace max-ent IRL) on the pred vehicles")
    _data_args(p, files_required=True)
    p.add_argument("--out", required=True, help="cost file (.json), e.g. models/irl-ft/cost.json")
    p.add_argument("--json", help="write the fit report here")
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--stride", type=_int_at_least(1), default=3, help="use every n-th window (they overlap)")
    p.add_argument("--horizon", type=float, default=1.0, choices=[1.0, 3.0], help="planning horizon, s (default 1)")
    p.add_argument("--nominal", choices=["kf", "ctra", "frenet"], default=None,
                   help="state-keeping future the controls deviate from (default: kf at 1 s, frenet at 3 s)")
    p.add_argument("--v-des", choices=["hist_max", "hist_mean", "current"], default=None,
                   help="the driver's desired speed from its history (default: current at 1 s, hist_max at 3 s)")
    p.add_argument("--features", default=None,
                   help="comma-separated feature names (default: all of particlepred.planning.features.ALL_FEATURES)")
    p.add_argument("--interaction-from", default=None,
                   help="fix the interaction's per-step weight to that of this cost file (e.g. the 3 s cost) "
                        "instead of fitting it")
    _engine_args(p)
    p.set_defaults(func=cmd_fit_irl)

    p = sub.add_parser("evaluate", help="score the CVAE and the baselines on the same windows")
    _data_args(p)
    p.add_argument("--model", help="model folder (default: models/cvae-ft-1s, or models/cvae-ft-3s with --horizon 3)")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--horizon", type=float, default=1.0, choices=[1.0, 3.0], help="future, s (default 1)")
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--entrance", type=int, help="only windows whose ego enters from this lanelet")
    p.add_argument("--n-samples", type=_int_at_least(6), default=100, help="CVAE samples (>= 6: minADE uses 6)")
    p.add_argument("--seed", type=_int_at_least(0, MAX_SEED), default=0)
    p.add_argument("--figure", type=_png, help="PNG of a few windows with their samples")
    p.add_argument("--card", action="store_true", help="write these results into the model card")
    p.add_argument("--irl", help="IRL cost file: adds the MPC as a method and the cost check")
    p.add_argument("--cost-figure", type=_png, help="PNG comparing optimal, recorded and colliding futures with their costs")
    p.add_argument("--filter", action="store_true", help="also stream the prediction filter along every pair (needs --irl)")
    p.add_argument("--tracker-noise", type=TRACKER_NOISE, default=0.0,
                   help="score on histories as a KF tracker on positions with this noise (m) delivers them")
    p.add_argument("--filter-particles", type=_int_at_least(10, MAX_PARTICLES), default=1000)
    p.add_argument("--pair-stride", type=_int_at_least(1), default=1, help="with --filter: every n-th pair")
    p.add_argument("--obs-sigma", type=OBS_SIGMA, default=None,
                   help="with --filter: observation noise floor, m, in [0, 10] (default: fitted)")
    p.add_argument("--plan", choices=["recorded", "constant-speed"], default="recorded",
                   help="with --filter: the ego's plan, its recorded future (default) or holding its velocity")
    _engine_args(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("stream", help="run the prediction filter along one pair of a recording")
    _data_args(p, files_required=True)
    p.add_argument("--model", default=os.fspath(models_dir() / "cvae-ft-1s"),
                   help="CVAE model folder (default: models/cvae-ft-1s)")
    p.add_argument("--irl", default=os.fspath(models_dir() / "irl-ft" / "cost.json"),
                   help="IRL cost file of the model's horizon (default: models/irl-ft/cost.json)")
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--pair", help="EGO,PRED track ids (default: the longest stream of the first recording)")
    p.add_argument("--n-particles", type=_int_at_least(10, MAX_PARTICLES), default=1000)
    p.add_argument("--seed", type=_int_at_least(0, MAX_SEED), default=0)
    p.add_argument("--json", help="per-step history")
    p.add_argument("--figure", type=_png, help="PNG of the rho posterior along the stream")
    p.add_argument("--forgetting", type=_float_in(0.0, 1.0, high_open=True), default=0.0,
                   help="forgetting of the propensity rho toward its prior per step, in [0, 1) (default 0)")
    p.add_argument("--obs-sigma", type=OBS_SIGMA, default=None,
                   help="observation noise floor added to each observation's covariance, m, in [0, 10] (default: fitted)")
    p.add_argument("--rho0", type=_float_in(0.0, 1.0, True, True), default=None,
                   help="prior mean of rho, in (0, 1) (default: fitted)")
    p.add_argument("--switch-rate", type=_float_in(MIN_SWITCH_RATE, 100.0), default=None,
                   help=f"mode switches per second, in [{MIN_SWITCH_RATE}, 100] (default: fitted)")
    p.add_argument("--concentration", type=_float_in(0.1, 1000.0), default=None,
                   help="a + b of the Beta prior on rho, in [0.1, 1000]; 2 with --rho0 0.5 is uniform (default: fitted)")
    p.add_argument("--weighting", choices=["mixture", "paper", "tempered", "copies"], default="mixture",
                   help="particle weights (default: target over proposal of the stated mixture)")
    p.add_argument("--pred-follows", choices=["recorded", "rational", "learned", "switch"], default="recorded",
                   help="closed loop: draw the pred's next observed position from this hypothesis")
    p.add_argument("--switch-every", type=_int_at_least(1), default=10,
                   help="with --pred-follows switch: steps per hypothesis, starting rational")
    p.add_argument("--separation", type=_int_at_least(0, 10000), default=0,
                   help="also report, per step, the log-likelihood ratio of N draws from each hypothesis "
                        "(its median and mean: how well the observation can tell them apart); 0: off")
    p.set_defaults(func=cmd_stream)

    p = sub.add_parser("fit-regime", help="fit rho0, the switching rate and the densities' widths on validation streams")
    _data_args(p, files_required=True)
    p.add_argument("--model", required=True, help="CVAE model folder")
    p.add_argument("--irl", required=True, help="IRL cost file of the same horizon")
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--out", required=True, help="settings file (.json), e.g. models/regime-ft/regime-1s.json")
    p.add_argument("--n-particles", type=_int_at_least(10, MAX_PARTICLES), default=1000)
    p.add_argument("--pair-stride", type=_int_at_least(1), default=1)
    p.add_argument("--seed", type=_int_at_least(0, MAX_SEED), default=0)
    p.add_argument("--keep-tol", type=_float_in(0.01, 50.0), default=0.2,
                   help="plan tolerance, m: learned samples whose ego ends this close to the plan are kept; "
                        "recorded in the settings as the filter's default")
    p.set_defaults(func=cmd_fit_regime)

    from particlepred.cli.experiments import add_parsers
    from particlepred.cli.predict import add_parser as add_predict

    add_parsers(sub, _data_args, _int_at_least)
    add_predict(sub, _data_args, _int_at_least, MAX_PARTICLES, MAX_SEED)

    p = sub.add_parser("demo", help="run on the embedded recordings and write figures")
    _data_args(p, required=False)
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--future-s", type=float, default=1.0, choices=[1.0, 3.0])
    p.add_argument("--out-dir", default="particlepred-demo", help="where figures and JSON go")
    p.add_argument("--model", help="1 s CVAE model folder (default: models/cvae-ft-1s)")
    p.add_argument("--irl", help="IRL cost file (default: models/irl-ft/cost.json)")
    p.add_argument("--json", help="also write the filter's per-step history here")
    p.set_defaults(func=cmd_demo)
    for p in sub.choices.values():
        p.add_argument("--threads", type=_int_at_least(1, 1024), default=None,
                       help="torch's intra-op threads (default: $OMP_NUM_THREADS, else 1: small CVAE passes "
                            "run fastest on one, and a second thread only contends with other processes)")
    return parser


def set_threads(n=None):
    """Give torch ``n`` threads (default: ``$OMP_NUM_THREADS``, else 1), before or after torch is
    imported. The filter's CVAE passes are small: on a 2-core machine with one other busy process
    one pass takes 1.6-1.8 ms on one thread and 90-134 ms on two. One thread is also what makes
    a run's numbers the same whatever the machine's core count."""
    if n is None:
        n = int(os.environ.get("OMP_NUM_THREADS", "1") or 1)
        if not 1 <= n <= 1024:
            raise ValueError(n)
    os.environ["OMP_NUM_THREADS"] = str(n)  # read by torch (and numpy's BLAS) when they load
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)
    return n


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # a bad argument (argparse printed its line) or --help: a return code, not an exit
        return exc.code if isinstance(exc.code, int) else 2
    args.argv = argv
    try:
        set_threads(args.threads)
    except ValueError:
        print(f"particlepred {args.command}: error: OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')!r} is not "
              "a positive integer; pass --threads", file=sys.stderr)
        return 2
    import warnings

    from particlepred._interrupt import handling
    from particlepred.cli.common import check_artifacts, check_outputs

    shown = warnings.formatwarning
    # a warning (a modified artifact loaded as asked) is one line, like an error
    warnings.formatwarning = lambda message, *a, **k: f"particlepred {args.command}: warning: {message}\n"
    warnings.simplefilter("once", UserWarning)  # a recording read twice (scenes, then scoring) warns once
    try:
        with handling(f"particlepred {args.command}: interrupted"):  # a real Ctrl-C: one line, exit 130
            check_outputs(args)  # before any work: a bad output path is refused in a moment
            check_artifacts(args)  # and a modified artifact, before torch is even imported
            args.func(args)
    except (ParticlepredError, OSError) as exc:
        print(f"particlepred {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: every file is written atomically, so none is left half-written
        print(f"particlepred {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        warnings.formatwarning = shown
    return 0


if __name__ == "__main__":
    sys.exit(main())
