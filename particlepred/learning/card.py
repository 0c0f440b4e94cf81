"""The model card (``README.md``) of a CVAE model folder, written from its own record."""

from __future__ import annotations

import json
import os

from particlepred._atomic import atomic_path
from particlepred.kinematics import TURN_MIN_SPEED


def _rmse_rows(result):
    m = result["methods"]
    F = len(m["cvae"]["rmse"]["ego"])
    steps = [f"{0.2 * (k + 1):.1f}" for k in range(F)]
    pick = list(range(F)) if F <= 5 else [4, 9, 14]
    head = "| method | ego RMSE (m) at " + " / ".join(steps[k] for k in pick) + " s | pred RMSE (m) | minADE6 ego / pred | collision rate |"
    rows = [head, "|---|---|---|---|---|"]
    for name in ("cvae", "kf_ca", "cv"):
        r = m[name]
        ego = " ".join(f"{r['rmse']['ego'][k]:.3f}" for k in pick)
        prd = " ".join(f"{r['rmse']['pred'][k]:.3f}" for k in pick)
        rows.append(f"| {name} | {ego} | {prd} | {r['min_ade']['ego']:.3f} / {r['min_ade']['pred']:.3f} | {r['collision_rate']:.4f} |")
    ratio = {v: m["cvae"]["rmse"][v][-1] / m["kf_ca"]["rmse"][v][-1] for v in ("ego", "pred")}
    rows.append("")
    rows.append(f"CVAE / KF-CA RMSE at {steps[-1]} s: ego {ratio['ego']:.3f}, pred {ratio['pred']:.3f}.")
    return rows


def _probabilistic_rows(result):
    m = result["methods"]
    cv = m["cvae"]
    if "coverage90" not in cv:
        return []
    gauss = m.get("kf_ca_gauss")
    f = lambda v: " ".join(f"{x:.3f}" for x in v)  # noqa: E731
    rows = ["", "| role | coverage of the 90 % region per step | energy score per step | KF-CA Gaussian's energy score "
            "| worse than the prior (> " + f"{cv['worse_than_prior_threshold_m']:g} m at the horizon) |",
            "|---|---|---|---|---|"]
    for role in ("ego", "pred"):
        ref = f(gauss["energy_score"][role]) if gauss else "(uncalibrated model)"
        rows.append(f"| {role} | {f(cv['coverage90'][role])} | {f(cv['energy_score'][role])} | {ref} "
                    f"| {cv['worse_than_prior_rate'][role]:.4f} |")
    rows += ["", "The 90 % region is the sample-covariance ellipse of the samples' positions at each step; the "
             "KF-CA Gaussian has the spread `particlepred calibrate` fitted on validation."]
    return rows


CHECKSUMS = "## Checksums\n\n`SHA256SUMS` beside this card holds the SHA-256 of each of the artifact's files (`sha256sum -c SHA256SUMS` checks them by hand). Loading checks it and refuses a modified file in one line; `PARTICLEPRED_ALLOW_MODIFIED=1` (or `allow_modified=True` in the API) loads it with a warning, the schema checks still in force. The savers keep it up to date.\n"


def _turn_bound_lines(predictor):
    """The card's line on the prior's turn bound, where the model has one."""
    k = predictor.prior_max_curvature
    if k is None:
        return []
    k_train = predictor.meta.get("train_config", {}).get("prior_max_curvature")
    how = ("in training and at inference" if k_train == k else
           "at inference: the weights were trained on the plain KF-CA prior, and `prior_max_curvature` was added to "
           "`config.json` afterwards" if k_train is None else
           f"at inference; the weights were trained with κ = {k_train:g} 1/m")
    return [f"- the prior's turn is bounded: each filtered state's acceleration across its velocity is clipped to "
            f"±κ v² with κ = {k:g} 1/m (a {1 / k:g} m turning radius) at {TURN_MIN_SPEED:g} m/s and faster "
            f"(`bound_turn` in `particlepred/kinematics.py`), {how}"
            + ("; at the levels that keep their KF" if predictor.linear_prior is not None else "")]


def write_card(folder, predictor, result=None, eval_command=None, name=None):
    """(Re)write ``folder/README.md``; with ``result`` (from ``evaluate``) it includes the metrics.
    ``name`` titles the card (default: the folder's name; a staged folder passes the final one)."""
    meta = predictor.meta
    c = predictor.model.config
    h = meta.get("history", {})
    members = meta.get("members") or []
    lines = [
        f"# {name or os.path.basename(os.path.normpath(folder))} — model card",
        "",
        f"CVAE over the joint (pred, ego) future, {meta.get('horizon_s', c.n_future * 0.2):g} s at 5 Hz from 1 s of history,"
        + " decoding Frenet residuals on filterpy's constant-acceleration KF"
        + (" (on a learned linear map for tracked histories)" if predictor.linear_prior is not None else "")
        + " (`particlepred/learning/`).",
        "",
        "## Data and split",
        "",
        f"- scenario: {meta.get('scenario')}; route set `models/refpaths/{meta.get('routeset')}`",
        f"- training recordings: {', '.join(meta.get('train_files', []))} ({meta.get('n_train_windows')} windows)",
        f"- validation recordings (early stopping): {', '.join(meta.get('val_files', []))} ({meta.get('n_val_windows')} windows)",
        f"- left-out entrance: {meta.get('exclude_entrance')}",
        *([f"- tracker noise: each split also holds a copy of its windows whose histories went through a filterpy "
           f"KF on positions with up to {meta['tracker_noise_m']:g} m of noise (`particlepred/learning/augment.py`)"]
          if meta.get("tracker_noise_m") else []),
        "- split by recording file, never by window; the test recordings were never used for fitting or choices.",
        "",
        "## Model and training",
        "",
        f"- config: `{json.dumps(c.as_dict())}`",
        *([f"- KF prior (pred, ego): `{json.dumps([k.__dict__ for k in predictor.kf])}` (tuned on the training windows)"]
          if predictor.noise_prior is None else []),
        *([f"- noise-aware prior: one KF per reported position std "
           f"({', '.join(f'{v:.3f}' for v in predictor.noise_prior.pos_std)} m), each tuned on the training windows "
           f"of its level (pred: {', '.join(f'q {k.q:g} r {k.r:g}' for k in predictor.noise_prior.kf[0])}); "
           "the std is an input, and the residuals are normalised per level (`NoisePrior` in "
           "`particlepred/learning/features.py`)"] if predictor.noise_prior is not None else []),
        *(["- learned linear prior at the tracked levels: those windows decode on a least-squares map from the "
           "history's positions and reported velocities (in the frame of its last velocity) to its future, fitted per "
           "role and level on the training windows, in place of the level's KF; the clean level keeps its KF "
           "(`LinearPrior` in `particlepred/learning/linear_prior.py`)"] if predictor.linear_prior is not None else []),
        *_turn_bound_lines(predictor),
        *(["- inputs also hold each vehicle's reported velocity at every history point, in the frame of its "
           "last velocity (`hist_velocity`, `velocity_history` in `particlepred/learning/features.py`)"]
          if predictor.hist_velocity else []),
        *([f"- the clean training windows' history velocities carried N(0, {jit:g}²) m/s of noise "
           "(`--velocity-jitter`, `jittered_velocities` in `particlepred/learning/augment.py`), so the model does "
           "not lean on how the recordings smoothed velocities and positions together"]
          if isinstance(jit := meta.get("train_config", {}).get("velocity_jitter", 0.0), (int, float)) and jit > 0
          else []),
        *([f"- {h.get('epochs_run')} epochs, best {h.get('best_epoch')}, {h.get('seconds', 0):.0f} s on this 2-core CPU",
           "", "Reproduce:", "", "```bash", f"{meta.get('command')}", "```"] if not members else
          [f"- an ensemble of {len(members)} CVAEs of this recipe, sampled as one equal-weight mixture (member k "
           "decodes every K-th of each window's samples from its k-th; `CVAEEnsemble` in "
           "`particlepred/learning/cvae.py`); each member was trained alone with its own seed (its own draws "
           "of the data), all on member 0's prior (`--kf-from` where a member's own tuning would differ), and "
           "keeps its own input and residual scales:",
           *(f"  - member {k}: {m.get('history', {}).get('epochs_run')} epochs, best "
             f"{m.get('history', {}).get('best_epoch')}, {m.get('history', {}).get('seconds', 0):.0f} s on this "
             f"2-core CPU" for k, m in enumerate(members)),
           "", "Reproduce (each member, then the ensemble):", "", "```bash",
           *(m.get("command", "") for m in members), f"{meta.get('command')}", "```"]),
    ]
    cal = predictor.calibration
    if cal is not None:
        f = lambda v: " ".join(f"{x:.2f}" for x in v)  # noqa: E731
        lines += ["", "## Calibration", "",
                  f"Spread factors on the samples' deviation from their mean (`calibration.json`), fitted on "
                  f"{cal.meta.get('n_windows')} windows of {', '.join(cal.meta.get('files', []))} so that their 90 % "
                  f"regions hold 90 % of the recorded futures: pred {f(cal.scale[0])}, ego {f(cal.scale[1])}.", "",
                  "```bash", f"{cal.meta.get('command')}", "```"]
    if result is not None:
        lines += ["", "## Metrics", "", f"On {result['n_windows']} windows of {', '.join(result['files'])}"
                  f" (N = 100 samples, mean as the point prediction):", ""]
        lines += _rmse_rows(result)
        lines += _probabilistic_rows(result)
        lines += ["", "```bash", f"{eval_command}", "```"]
    lines += ["", CHECKSUMS.rstrip("\n")]
    with atomic_path(os.path.join(folder, "README.md")) as tmp:
        with open(tmp, "w") as fh:
            fh.write("\n".join(lines) + "\n")
