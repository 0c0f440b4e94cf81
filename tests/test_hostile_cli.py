"""A hostile battery: corrupted artifacts and wild arguments against the console command.

Every case must end with exit status 2, one line on stderr (after argparse's usage line, where
it prints one), no traceback and no output written. The commands run in-process
(:func:`particlepred.cli.main`), so the whole battery costs seconds; each case is built from a
fresh copy of the shipped artifact it corrupts (``models/`` itself is never touched).

The families: CVAE ``config.json``, ``weights.pt``, ``calibration.json``, the IRL ``cost.json``,
the route set (``.npz`` and its ``.json`` descriptor), the regime settings
(``regime-ft/regime-1s.json``, reached through ``PARTICLEPRED_MODELS``), the dataset (maps and
recordings), command-line values, output paths and mismatched combinations of artifacts.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import hand_made

REPO = Path(__file__).resolve().parents[1]
MODELS, DATA = REPO / "models", REPO / "data"
FT = "DR_USA_Roundabout_FT"
NAN, INF = float("nan"), float("inf")


# ----------------------------------------------------------------------------- helpers
def _sha(path):
    from particlepred._integrity import sha256_file

    return sha256_file(path)


def _read(path):
    return json.loads(Path(path).read_text())


def _write(path, obj):
    Path(path).write_text(json.dumps(obj))  # json.dumps writes NaN and Infinity, as a hostile file may


def _flip(path, where):
    """Flip one bit of the byte at the fraction ``where`` of the file."""
    b = bytearray(Path(path).read_bytes())
    b[int(len(b) * where)] ^= 0x01
    Path(path).write_bytes(bytes(b))


def _edit(path, fn):
    obj = _read(path)
    out = fn(obj)
    _write(path, obj if out is None else out)


def _set(obj, keys, value):
    *head, last = keys
    for k in head:
        obj = obj[k]
    obj[last] = value


def _del(obj, keys):
    *head, last = keys
    for k in head:
        obj = obj[k]
    del obj[last]


def _loop(path):
    """A symlink loop where ``path`` was."""
    path = Path(path)
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()
    other = path.with_name(path.name + ".loop")
    os.symlink(other, path)
    os.symlink(path, other)


def _as_dir(path):
    """A directory where the file ``path`` was."""
    Path(path).unlink()
    Path(path).mkdir()


class WS:
    """A case's workspace: copies of the artifacts it corrupts, and an empty ``out/``."""

    def __init__(self, root):
        self.root = Path(root)
        self.out = self.root / "out"
        self.out.mkdir(parents=True, exist_ok=True)
        self.env = {}

    # The copies drop their folder's SHA256SUMS (hand_made), so that a corrupted copy reaches
    # the schema checks these cases probe; with ``manifest=True`` they keep it, and any edit is
    # refused by its digest first (the MANIFEST_CASES).
    def model(self, name="cvae-ft-1s", manifest=False):
        dst = self.root / name
        if not dst.exists():
            shutil.copytree(MODELS / name, dst)
            if not manifest:
                hand_made(dst)
        return dst

    def cost(self, name="irl-ft", manifest=False):
        dst = self.root / name / "cost.json"
        if not dst.exists():
            dst.parent.mkdir()
            shutil.copy(MODELS / name / "cost.json", dst)
            if manifest:
                shutil.copy(MODELS / name / "SHA256SUMS", dst.parent / "SHA256SUMS")
        return dst

    def routes(self, scenario=FT):
        dst = self.root / "refpaths" / f"{scenario}.npz"
        if not dst.exists():
            dst.parent.mkdir(exist_ok=True)
            for ext in (".npz", ".json"):
                shutil.copy(MODELS / "refpaths" / f"{scenario}{ext}", dst.with_suffix(ext))
        return dst

    def models_dir(self):
        """A ``PARTICLEPRED_MODELS`` of links to the shipped artifacts but a real copy of
        ``regime-ft/``; returns the regime file of 1 s."""
        root = self.root / "models"
        if not root.exists():
            root.mkdir()
            for p in MODELS.iterdir():
                if p.name == "regime-ft":
                    shutil.copytree(p, root / p.name)
                    hand_made(root / p.name)
                else:
                    os.symlink(p, root / p.name)
            self.env["PARTICLEPRED_MODELS"] = str(root)
        return root / "regime-ft" / "regime-1s.json"

    def data(self):
        dst = self.root / "data"
        if not dst.exists():
            shutil.copytree(DATA, dst)
        return dst


def resha_model(folder):
    _edit(Path(folder) / "config.json", lambda c: _set(c, ["weights_sha256"], _sha(Path(folder) / "weights.pt")))


def resha_routes(npz):
    _edit(Path(npz).with_suffix(".json"), lambda c: _set(c, ["npz_sha256"], _sha(npz)))


def _torch_edit(folder, fn):
    import torch

    w = Path(folder) / "weights.pt"
    state = torch.load(w, weights_only=True)
    fn(state)
    torch.save(state, w)
    resha_model(folder)


def _npz_edit(npz, fn, resha=True):
    with np.load(npz, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    fn(arrays)
    with open(npz, "wb") as fh:
        np.savez(fh, **arrays)
    if resha:
        resha_routes(npz)


def _header_edit(fn):
    def edit(arrays):
        h = json.loads(str(arrays["header"]))
        out = fn(h)
        arrays["header"] = np.array(json.dumps(h if out is None else out))

    return _rs(lambda npz: _npz_edit(npz, edit))


# ----------------------------------------------------------------------------- the runner
def _snapshot(root):
    return sorted((str(p.relative_to(root)), p.lstat().st_size, p.lstat().st_mtime_ns)
                  for p in Path(root).rglob("*"))


def refuse(ws, argv, monkeypatch, capsys):
    """Run ``argv`` in ``ws``: exit 2, one error line, nothing written."""
    from particlepred.cli import main

    for k, v in ws.env.items():
        monkeypatch.setenv(k, v)
    monkeypatch.chdir(ws.root)
    before = _snapshot(ws.root)
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    captured = capsys.readouterr()
    lines = [ln for ln in captured.err.splitlines() if ln.strip()]
    while lines and (lines[0].startswith("usage:") or lines[0].startswith(" ")):
        lines.pop(0)  # argparse's usage line, wrapped
    assert rc == 2, (rc, captured.err, captured.out[-2000:])
    assert len(lines) == 1 and lines[0].startswith("particlepred"), captured.err
    assert "Traceback" not in captured.err
    assert _snapshot(ws.root) == before, "an output was written"
    return lines[0]


# base commands: the ones that load the artifact first and fail before any work
def EVAL(ws, model):
    return ["evaluate", "--data-dir", DATA, "--files", "033", "--model", model, "--json", ws.out / "r.json"]


def STREAM_COST(ws, cost):
    return ["stream", "--data-dir", DATA, "--files", "033", "--irl", cost, "--json", ws.out / "s.json"]


def SCENES(ws, routes, data=DATA):
    return ["scenes", "--data-dir", data, "--files", "033", "--routes", routes, "--out", ws.out / "s.npz"]


def STREAM(ws):
    return ["stream", "--data-dir", DATA, "--files", "033", "--json", ws.out / "s.json"]


def _setter(family):
    """``(keys, value) -> case``: the family's artifact with one field set."""
    return lambda keys, value: family(lambda p: _edit(p, lambda c: _set(c, keys, value)))


def _deleter(family):
    """``keys -> case``: the family's artifact with one field removed."""
    return lambda keys: family(lambda p: _edit(p, lambda c: _del(c, keys)))


# ----------------------------------------------------------------------------- config.json
def _family(artifact, run, name=None):
    """``fn -> case``: a case copies one artifact into the workspace (``artifact(ws)``, its
    path), lets ``fn`` corrupt it (or its file ``name``) and runs ``run(ws, path)`` on it."""
    def make(fn):
        def case(ws):
            a = artifact(ws)
            fn(a / name if name else a)
            return run(ws, a)
        return case
    return make


_cfg = _family(lambda ws: ws.model(), EVAL, "config.json")
_cfg_set, _cfg_del = _setter(_cfg), _deleter(_cfg)


CONFIG_CASES = {
    "top-level-unknown-key": _cfg_set(["bogus"], 1),
    "not-json": _cfg(lambda p: p.write_text("{ not json")),
    "empty": _cfg(lambda p: p.write_text("")),
    "binary": _cfg(lambda p: p.write_bytes(b"\xff\xfe\x00garbage")),
    "a-list": _cfg(lambda p: p.write_text("[1, 2]")),
    "null": _cfg(lambda p: p.write_text("null")),
    "format-missing": _cfg_del(["format"]),
    "format-other": _cfg_set(["format"], "particlepred-cvae-0"),
    "cvae-missing": _cfg_del(["cvae"]),
    "cvae-a-list": _cfg_set(["cvae"], [1, 2]),
    "kf-missing": _cfg_del(["kf"]),
    "kf-a-dict": _cfg_set(["kf"], {"q": 1.0}),
    "kf-three": _cfg(lambda p: _edit(p, lambda c: c["kf"].append(c["kf"][0]))),
    "kf-entry-a-list": _cfg_set(["kf", 0], [1, 2, 3]),
    "kf-unknown-key": _cfg_set(["kf", 1, "gain"], 1.0),
    "kf-missing-q": _cfg_del(["kf", 0, "q"]),
    "cvae-missing-n_x": _cfg_del(["cvae", "n_x"]),
    "cvae-missing-hidden": _cfg_del(["cvae", "hidden"]),
    "cvae-unknown-key": _cfg_set(["cvae", "layers"], 3),
    "n_x-nan": _cfg_set(["cvae", "n_x"], NAN),
    "n_x-string": _cfg_set(["cvae", "n_x"], "68"),
    "n_x-null": _cfg_set(["cvae", "n_x"], None),
    "n_x-bool": _cfg_set(["cvae", "n_x"], True),
    "n_x-list": _cfg_set(["cvae", "n_x"], [68]),
    "n_x-zero": _cfg_set(["cvae", "n_x"], 0),
    "n_x-1e308": _cfg_set(["cvae", "n_x"], 1e308),
    "n_x-huge-int": _cfg_set(["cvae", "n_x"], 10**30),
    "n_future-zero": _cfg_set(["cvae", "n_future"], 0),
    "n_future-negative": _cfg_set(["cvae", "n_future"], -5),
    "hidden-differs-from-weights": _cfg_set(["cvae", "hidden"], 64),
    "z_dim-differs-from-weights": _cfg_set(["cvae", "z_dim"], 16),
    "n_x-differs-from-weights": _cfg_set(["cvae", "n_x"], 60),
    "hidden-huge": _cfg_set(["cvae", "hidden"], 10**6),
    "dropout-inf": _cfg_set(["cvae", "dropout"], INF),
    "dropout-one": _cfg_set(["cvae", "dropout"], 1.0),
    "beta-negative": _cfg_set(["cvae", "beta"], -1.0),
    "use_surr-string": _cfg_set(["cvae", "use_surr"], "yes"),
    "use_surr-null": _cfg_set(["cvae", "use_surr"], None),
    "use_surr-int": _cfg_set(["cvae", "use_surr"], 1),
    "use_surr-flipped": _cfg_set(["cvae", "use_surr"], True),
    "kf-q-nan": _cfg_set(["kf", 0, "q"], NAN),
    "kf-q-inf": _cfg_set(["kf", 0, "q"], INF),
    "kf-q-negative": _cfg_set(["kf", 0, "q"], -1.0),
    "kf-q-zero": _cfg_set(["kf", 0, "q"], 0.0),
    "kf-q-1e308": _cfg_set(["kf", 0, "q"], 1e308),
    "kf-r-string": _cfg_set(["kf", 1, "r"], "0.2"),
    "kf-p_vel-zero": _cfg_set(["kf", 0, "p_vel"], 0.0),
    "kf-p_acc-nan": _cfg_set(["kf", 1, "p_acc"], NAN),
    "kf-dt-zero": _cfg_set(["kf", 0, "dt"], 0.0),
    "kf-dt-null": _cfg_set(["kf", 0, "dt"], None),
    "kf-dt-not-the-sampling-step": _cfg_set(["kf", 0, "dt"], 0.1),
    "sha-malformed": _cfg_set(["weights_sha256"], "abc"),
    "sha-of-other-bytes": _cfg_set(["weights_sha256"], "0" * 64),
    "noise_prior-a-string": _cfg_set(["noise_prior"], "x"),
    "noise_prior-empty": _cfg_set(["noise_prior"], {}),
    "noise_prior-nan": _cfg(lambda p: _edit(p, lambda c: _set(c, ["noise_prior", "pos_std"],
                                                              [NAN] * len(c["noise_prior"]["pos_std"])))),
    "noise_prior-unknown-key": _cfg_set(["noise_prior", "extra"], 1),
    "horizon_s-string": _cfg_set(["horizon_s"], "one"),
    "horizon_s-nan": _cfg_set(["horizon_s"], NAN),
    "horizon_s-disagrees-with-n_future": _cfg_set(["horizon_s"], 3.0),
    "scenario-a-number": _cfg_set(["scenario"], 5),
    "train_files-a-string": _cfg_set(["train_files"], "vehicle_tracks_000"),
    "train_files-numbers": _cfg_set(["train_files"], [1, 2]),
    "config-is-a-directory": _cfg(_as_dir),
    "config-symlink-loop": _cfg(_loop),
    "config-missing": _cfg(lambda p: p.unlink()),
    "folder-is-a-file": lambda ws: EVAL(ws, DATA / "maps" / f"{FT}.osm"),
    "folder-missing": lambda ws: EVAL(ws, ws.root / "nope"),
    "folder-symlink-loop": lambda ws: (_loop(ws.root / "m"), EVAL(ws, ws.root / "m"))[1],
    "folder-empty-string": lambda ws: EVAL(ws, ""),
}


# ----------------------------------------------------------------------------- weights.pt
_w = _family(lambda ws: ws.model(), EVAL)


def _truncate(m, resha):
    w = m / "weights.pt"
    w.write_bytes(w.read_bytes()[: w.stat().st_size // 2])
    if resha:
        resha_model(m)


def _foreign(m, name="cvae-ft-3s"):
    shutil.copy(MODELS / name / "weights.pt", m / "weights.pt")
    resha_model(m)


WEIGHTS_CASES = {
    "truncated": _w(lambda m: _truncate(m, False)),
    "truncated-with-its-sha": _w(lambda m: _truncate(m, True)),
    "empty-with-its-sha": _w(lambda m: ((m / "weights.pt").write_bytes(b""), resha_model(m))),
    "garbage-with-its-sha": _w(lambda m: ((m / "weights.pt").write_bytes(b"PK\x03\x04" + b"x" * 100), resha_model(m))),
    "json-instead-with-its-sha": _w(lambda m: ((m / "weights.pt").write_text("{}"), resha_model(m))),
    "flipped-byte": _w(lambda m: (m / "weights.pt").write_bytes(
        (lambda b: b[:5000] + bytes([b[5000] ^ 1]) + b[5001:])((m / "weights.pt").read_bytes()))),
    "of-the-3s-model": _w(_foreign),
    "missing": _w(lambda m: (m / "weights.pt").unlink()),
    "is-a-directory": _w(lambda m: _as_dir(m / "weights.pt")),
    "symlink-loop": _w(lambda m: _loop(m / "weights.pt")),
    "nan-in-x_std": _w(lambda m: _torch_edit(m, lambda s: s["x_std"].__setitem__(0, NAN))),
    "zero-in-y_std": _w(lambda m: _torch_edit(m, lambda s: s["y_std"].view(-1).__setitem__(0, 0.0))),
    "inf-in-a-layer": _w(lambda m: _torch_edit(m, lambda s: next(v for k, v in s.items() if k.startswith("model."))
                                                .view(-1).__setitem__(0, INF))),
    "no-x_mean": _w(lambda m: _torch_edit(m, lambda s: s.pop("x_mean"))),
    "x_mean-too-short": _w(lambda m: _torch_edit(m, lambda s: s.__setitem__("x_mean", s["x_mean"][..., :10]))),
    "a-layer-missing": _w(lambda m: _torch_edit(m, lambda s: s.pop(next(k for k in s if k.startswith("model."))))),
    "an-extra-layer": _w(lambda m: _torch_edit(m, lambda s: s.__setitem__("model.extra.weight", s["x_mean"]))),
    "a-non-tensor-entry": _w(lambda m: _torch_edit(m, lambda s: s.__setitem__("note", 3))),
    "integer-x_std": _w(lambda m: _torch_edit(m, lambda s: s.__setitem__("x_std", s["x_std"].long() + 1))),
}


# ----------------------------------------------------------------------------- calibration.json
_cal = _family(lambda ws: ws.model(), EVAL, "calibration.json")
_cal_set = _setter(_cal)


CALIBRATION_CASES = {
    "not-json": _cal(lambda p: p.write_text("{")),
    "empty": _cal(lambda p: p.write_text("")),
    "a-list": _cal(lambda p: p.write_text("[]")),
    "format-missing": _cal(lambda p: _edit(p, lambda c: _del(c, ["format"]))),
    "scale-missing": _cal(lambda p: _edit(p, lambda c: _del(c, ["scale"]))),
    "scale-a-list": _cal_set(["scale"], [1.0] * 5),
    "scale-pred-missing": _cal(lambda p: _edit(p, lambda c: _del(c, ["scale", "pred"]))),
    "scale-extra-role": _cal_set(["scale", "cyclist"], [1.0] * 5),
    "scale-three-steps": _cal_set(["scale", "pred"], [1.0] * 3),
    "scale-of-the-3s-model": _cal_set(["scale", "pred"], [1.0] * 15),
    "scale-nan": _cal_set(["scale", "pred", 0], NAN),
    "scale-inf": _cal_set(["scale", "ego", 4], INF),
    "scale-zero": _cal_set(["scale", "pred", 2], 0.0),
    "scale-negative": _cal_set(["scale", "pred", 2], -1.0),
    "scale-1e308": _cal_set(["scale", "pred", 1], 1e308),
    "scale-string": _cal_set(["scale", "pred", 1], "1.0"),
    "scale-null": _cal_set(["scale", "pred", 1], None),
    "scale-bool": _cal_set(["scale", "pred", 1], True),
    "scale-nested": _cal_set(["scale", "pred", 1], [1.0, 1.0]),
    "kf_sigma-zero": _cal_set(["kf_sigma", "ego", 0], 0.0),
    "kf_sigma-1e308": _cal_set(["kf_sigma", "ego", 0], 1e308),
    "kf_sigma-missing": _cal(lambda p: _edit(p, lambda c: _del(c, ["kf_sigma"]))),
    "unknown-key": _cal_set(["scales"], {}),
    "n_windows-negative": _cal_set(["n_windows"], -3),
    "is-a-directory": _cal(_as_dir),
    "symlink-loop": _cal(_loop),
}


# ----------------------------------------------------------------------------- cost.json
_cost = _family(lambda ws: ws.cost(), STREAM_COST)
_cost_set, _cost_del = _setter(_cost), _deleter(_cost)


COST_CASES = {
    "top-level-unknown-key": _cost_set(["bogus"], 1),
    "not-json": _cost(lambda p: p.write_text("theta = 1")),
    "empty": _cost(lambda p: p.write_text("")),
    "a-list": _cost(lambda p: p.write_text("[{}]")),
    "format-old": _cost_set(["format"], "particlepred-irl-1"),
    "format-missing": _cost_del(["format"]),
    "features-missing": _cost_del(["features"]),
    "features-unknown-name": _cost(lambda p: _edit(p, lambda c: (c["features"].append("teleport"),
                                                                 c["theta"].update(teleport=1.0),
                                                                 c["scales"].update(teleport=1.0)) and None)),
    "features-duplicated": _cost(lambda p: _edit(p, lambda c: c["features"].append(c["features"][0]))),
    "features-empty": _cost_set(["features"], []),
    "features-a-string": _cost_set(["features"], "jerk"),
    "theta-missing": _cost_del(["theta"]),
    "theta-a-list": _cost_set(["theta"], [1.0] * 10),
    "theta-feature-missing": _cost_del(["theta", "jerk"]),
    "theta-unknown-key": _cost_set(["theta", "teleport"], 1.0),
    "theta-nan": _cost_set(["theta", "jerk"], NAN),
    "theta-inf": _cost_set(["theta", "snap"], INF),
    "theta-negative": _cost_set(["theta", "jerk"], -1.0),
    "theta-1e308": _cost_set(["theta", "jerk"], 1e308),
    "theta-string": _cost_set(["theta", "jerk"], "0.7"),
    "theta-null": _cost_set(["theta", "jerk"], None),
    "theta-bool": _cost_set(["theta", "jerk"], True),
    "theta-nested": _cost_set(["theta", "jerk"], [0.7]),
    "scales-zero": _cost_set(["scales", "jerk"], 0.0),
    "scales-negative": _cost_set(["scales", "jerk"], -0.1),
    "scales-nan": _cost_set(["scales", "lateral"], NAN),
    "scales-1e308": _cost_set(["scales", "lateral"], 1e308),
    "scales-1e-308": _cost_set(["scales", "lateral"], 1e-308),
    "scales-unknown-key": _cost_set(["scales", "teleport"], 1.0),
    "n_steps-zero": _cost_set(["n_steps"], 0),
    "n_steps-negative": _cost_set(["n_steps"], -5),
    "n_steps-float": _cost_set(["n_steps"], 5.0),
    "n_steps-string": _cost_set(["n_steps"], "5"),
    "n_steps-1e308": _cost_set(["n_steps"], 1e308),
    "n_steps-huge-int": _cost_set(["n_steps"], 10**12),
    "n_steps-of-3s": _cost_set(["n_steps"], 15),
    "dt-zero": _cost_set(["dt"], 0.0),
    "dt-negative": _cost_set(["dt"], -0.2),
    "dt-nan": _cost_set(["dt"], NAN),
    "dt-1e308": _cost_set(["dt"], 1e308),
    "dt-not-the-sampling-step": _cost_set(["dt"], 0.1),
    "dt-missing": _cost_del(["dt"]),
    "kf-missing": _cost_del(["kf"]),
    "kf-a-list": _cost_set(["kf"], [30.0, 0.005]),
    "kf-q-nan": _cost_set(["kf", "q"], NAN),
    "kf-q-1e308": _cost_set(["kf", "q"], 1e308),
    "kf-r-zero": _cost_set(["kf", "r"], 0.0),
    "kf-p_vel-negative": _cost_set(["kf", "p_vel"], -1.0),
    "kf-p_acc-zero": _cost_set(["kf", "p_acc"], 0.0),
    "kf-dt-zero": _cost_set(["kf", "dt"], 0.0),
    "kf-dt-negative": _cost_set(["kf", "dt"], -0.2),
    "kf-unknown-key": _cost_set(["kf", "gain"], 2.0),
    "kf-q-missing": _cost_del(["kf", "q"]),
    "nominal-unknown": _cost_set(["nominal"], "bicycle"),
    "nominal-null": _cost_set(["nominal"], None),
    "v_des-number": _cost_set(["v_des"], 5),
    "scenario-another": _cost_set(["scenario"], "DR_USA_Roundabout_SR"),
    "is-a-directory": _cost(_as_dir),
    "symlink-loop": _cost(_loop),
    "missing": lambda ws: STREAM_COST(ws, ws.root / "nope.json"),
}


# ----------------------------------------------------------------------------- route set
_rs = _family(lambda ws: ws.routes(), SCENES)


def _desc_set(keys, value):
    return _rs(lambda r: _edit(r.with_suffix(".json"), lambda c: _set(c, keys, value)))


def _drop_array(name):
    return _rs(lambda r: _npz_edit(r, lambda a: a.pop(name)))


ROUTES_CASES = {
    "descriptor-not-json": _rs(lambda r: r.with_suffix(".json").write_text("{")),
    "descriptor-empty": _rs(lambda r: r.with_suffix(".json").write_text("")),
    "descriptor-a-list": _rs(lambda r: r.with_suffix(".json").write_text("[]")),
    "descriptor-sha-malformed": _desc_set(["npz_sha256"], "xyz"),
    "descriptor-sha-null": _desc_set(["npz_sha256"], None),
    "descriptor-sha-other": _desc_set(["npz_sha256"], "1" * 64),
    "descriptor-tau-nan": _desc_set(["tau"], NAN),
    "descriptor-tau-string": _desc_set(["tau"], "0.5"),
    "descriptor-tau-disagrees": _desc_set(["tau"], 2.0),
    "descriptor-n_routes-disagrees": _desc_set(["n_routes"], 41),
    "descriptor-scenario-disagrees": _desc_set(["scenario"], "DR_USA_Roundabout_SR"),
    "descriptor-unknown-key": _desc_set(["npz_sha512"], "0"),
    "descriptor-is-a-directory": _rs(lambda r: _as_dir(r.with_suffix(".json"))),
    "descriptor-symlink-loop": _rs(lambda r: _loop(r.with_suffix(".json"))),
    "npz-truncated": _rs(lambda r: r.write_bytes(r.read_bytes()[:1000])),
    "npz-truncated-with-its-sha": _rs(lambda r: (r.write_bytes(r.read_bytes()[:1000]), resha_routes(r))),
    "npz-text-with-its-sha": _rs(lambda r: (r.write_text("hello"), resha_routes(r))),
    "npz-an-array-missing": _drop_array("xy_3"),
    "npz-header-missing": _drop_array("header"),
    "npz-nan-vertices": _rs(lambda r: _npz_edit(r, lambda a: a["xy_0"].__setitem__((5, 0), NAN))),
    "npz-inf-vertices": _rs(lambda r: _npz_edit(r, lambda a: a["xy_2"].__setitem__((0, 1), INF))),
    "npz-vertices-1d": _rs(lambda r: _npz_edit(r, lambda a: a.__setitem__("xy_0", a["xy_0"].ravel()))),
    "npz-vertices-strings": _rs(lambda r: _npz_edit(r, lambda a: a.__setitem__("xy_0", a["xy_0"].astype(str)))),
    "npz-lanelet_s-nan": _rs(lambda r: _npz_edit(r, lambda a: a.__setitem__("lanelet_s_0", a["lanelet_s_0"] * NAN))),
    "npz-lanelet_s-wrong-length": _rs(lambda r: _npz_edit(
        r, lambda a: a.__setitem__("lanelet_s_0", np.append(a["lanelet_s_0"], 1.0)))),
    "header-not-json": _rs(lambda r: _npz_edit(r, lambda a: a.__setitem__("header", np.array("{")))),
    "header-a-list": _header_edit(lambda h: [h]),
    "header-tau-nan": _header_edit(lambda h: _set(h, ["tau"], NAN)),
    "header-tau-negative": _header_edit(lambda h: _set(h, ["tau"], -1.0)),
    "header-tau-zero": _header_edit(lambda h: _set(h, ["tau"], 0.0)),
    "header-tau-string": _header_edit(lambda h: _set(h, ["tau"], "0.5")),
    "header-tau-1e308": _header_edit(lambda h: _set(h, ["tau"], 1e308)),
    "header-prior-short": _header_edit(lambda h: _set(h, ["prior"], h["prior"][:-1])),
    "header-prior-negative": _header_edit(lambda h: _set(h, ["prior", 0], -1.0)),
    "header-prior-nan": _header_edit(lambda h: _set(h, ["prior", 0], NAN)),
    "header-prior-strings": _header_edit(lambda h: _set(h, ["prior"], ["a"] * len(h["prior"]))),
    "header-names-too-many": _header_edit(lambda h: h["names"].append("x->y")),
    "header-names-a-string": _header_edit(lambda h: _set(h, ["names"], "a->b")),
    "header-scenario-missing": _header_edit(lambda h: _del(h, ["scenario"])),
    "header-scenario-a-number": _header_edit(lambda h: _set(h, ["scenario"], 7)),
    "header-extrapolate-huge": _header_edit(lambda h: _set(h, ["extrapolate_steps"], 10**9)),
    "header-extrapolate-negative": _header_edit(lambda h: _set(h, ["extrapolate_steps"], -1)),
    "header-extrapolate-float": _header_edit(lambda h: _set(h, ["extrapolate_steps"], 2.5)),
    "header-unknown-key": _header_edit(lambda h: _set(h, ["bogus"], 1)),
    "npz-is-a-directory": _rs(lambda r: _as_dir(r)),
    "npz-symlink-loop": _rs(_loop),
    "missing": lambda ws: SCENES(ws, ws.root / "nope.npz"),
    "of-the-sr-roundabout": lambda ws: SCENES(ws, MODELS / "refpaths" / "DR_USA_Roundabout_SR.npz"),
}


# ----------------------------------------------------------------------------- regime settings
_reg = _family(lambda ws: ws.models_dir(), lambda ws, _: STREAM(ws))
_reg_set = _setter(_reg)


REGIME_CASES = {
    "not-json": _reg(lambda p: p.write_text("{")),
    "empty": _reg(lambda p: p.write_text("")),
    "a-list": _reg(lambda p: p.write_text("[]")),
    "format-other": _reg_set(["format"], "particlepred-regime-0"),
    "horizon-disagrees": _reg_set(["horizon_s"], 3.0),
    "bandwidth-nan": _reg_set(["bandwidth_m"], NAN),
    "bandwidth-zero": _reg_set(["bandwidth_m"], 0.0),
    "bandwidth-negative": _reg_set(["bandwidth_m"], -0.01),
    "bandwidth-string": _reg_set(["bandwidth_m"], "0.001"),
    "bandwidth-1e308": _reg_set(["bandwidth_m"], 1e308),
    "obs_floor-nan": _reg_set(["obs_floor_m"], NAN),
    "obs_floor-negative": _reg_set(["obs_floor_m"], -1.0),
    "null_sigma-short": _reg(lambda p: _edit(p, lambda c: _set(c, ["null_sigma_m"], c["null_sigma_m"][:3]))),
    "null_sigma-nan": _reg_set(["null_sigma_m", 0], NAN),
    "null_sigma-zero": _reg_set(["null_sigma_m", 0], 0.0),
    "null_sigma-a-number": _reg_set(["null_sigma_m"], 0.1),
    "rational_scale-flat": _reg(lambda p: _edit(p, lambda c: _set(c, ["rational_scale"],
                                                                  sum(c["rational_scale"], [])))),
    "rational_scale-inf": _reg_set(["rational_scale", 0, 0], INF),
    "rational_scale-negative": _reg_set(["rational_scale", 0, 1], -1.0),
    "rational_scale-of-3s": _reg(lambda p: _edit(p, lambda c: _set(c, ["rational_scale"],
                                                                   c["rational_scale"] * 3))),
    "irl-a-list": _reg_set(["irl"], [0.5, 0.5]),
    "irl-rho0-above-one": _reg_set(["irl", "rho0"], 1.5),
    "irl-rho0-zero": _reg_set(["irl", "rho0"], 0.0),
    "irl-rho0-nan": _reg_set(["irl", "rho0"], NAN),
    "irl-rho0-string": _reg_set(["irl", "rho0"], "half"),
    "irl-switch_rate-negative": _reg_set(["irl", "switch_rate"], -1.0),
    "irl-switch_rate-1e308": _reg_set(["irl", "switch_rate"], 1e308),
    "irl-concentration-zero": _reg_set(["irl", "concentration"], 0.0),
    "irl-concentration-inf": _reg_set(["irl", "concentration"], INF),
    "irl-unknown-key": _reg_set(["irl", "rho"], 0.5),
    "null-rho0-negative": _reg_set(["null", "rho0"], -0.1),
    "unknown-key": _reg_set(["bandwith_m"], 0.01),
    "is-a-directory": _reg(_as_dir),
    "symlink-loop": _reg(_loop),
}


# ----------------------------------------------------------------------------- dataset
def _ds(fn, command="scenes"):
    def case(ws):
        d = ws.data()
        fn(d)
        if command == "refpaths":  # the command that reads the map
            return ["refpaths", "--data-dir", d, "--files", "033", "--out", ws.out / "r.npz"]
        return SCENES(ws, MODELS / "refpaths" / f"{FT}.npz", d)
    return case


def _csv(d):
    return d / "recorded_trackfiles" / FT / "vehicle_tracks_033.csv"


def _osm(d):
    return d / "maps" / f"{FT}.osm"


DATA_CASES = {
    "csv-empty": _ds(lambda d: _csv(d).write_text("")),
    "csv-binary": _ds(lambda d: _csv(d).write_bytes(b"\x00\xff" * 100)),
    "csv-header-only": _ds(lambda d: _csv(d).write_text(_csv(d).read_text().splitlines()[0] + "\n")),
    "csv-truncated-mid-line": _ds(lambda d: _csv(d).write_text(_csv(d).read_text()[:5000])),
    "csv-is-a-directory": _ds(lambda d: _as_dir(_csv(d))),
    "csv-symlink-loop": _ds(lambda d: _loop(_csv(d))),
    "csv-nan-position": _ds(lambda d: _csv(d).write_text(_nan_row(_csv(d)))),
    "map-empty": _ds(lambda d: _osm(d).write_text(""), "refpaths"),
    "map-not-xml": _ds(lambda d: _osm(d).write_text("<osm><node"), "refpaths"),
    "map-missing": _ds(lambda d: _osm(d).unlink(), "refpaths"),
    "map-is-a-directory": _ds(lambda d: _as_dir(_osm(d)), "refpaths"),
    "map-symlink-loop": _ds(lambda d: _loop(_osm(d)), "refpaths"),
    "tracks-folder-is-a-file": _ds(lambda d: (shutil.rmtree(_csv(d).parent), _csv(d).parent.write_text("x"))),
    "data-dir-is-a-file": lambda ws: SCENES(ws, MODELS / "refpaths" / f"{FT}.npz", DATA / "README.md"),
    "data-dir-missing-with-unicode-and-spaces": lambda ws: SCENES(ws, MODELS / "refpaths" / f"{FT}.npz",
                                                                  ws.root / "dätä sèt"),
}


def _nan_row(csv):
    lines = csv.read_text().splitlines()
    cols = lines[1].split(",")
    cols[4] = "nan"  # x
    lines[1] = ",".join(cols)
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- arguments
def _args(*argv):
    return lambda ws: [a(ws) if callable(a) else a for a in argv]


def O(name):  # noqa: E743 - an output path in the case's out/
    return lambda ws: ws.out / name


D = str(DATA)
EV = ("evaluate", "--data-dir", D)
ST = ("stream", "--data-dir", D)
PR = ("predict", "--data-dir", D)

ARG_CASES = {
    "files-reversed-range": _args(*EV, "--files", "5-3", "--json", O("r.json")),
    "files-letters": _args(*EV, "--files", "abc", "--json", O("r.json")),
    "files-into-missing-recordings": _args(*EV, "--files", "033-040", "--json", O("r.json")),
    "files-missing-one": _args(*EV, "--files", "999", "--json", O("r.json")),
    "files-empty": _args(*EV, "--files", "", "--json", O("r.json")),
    "files-commas-only": _args(*EV, "--files", ",,", "--json", O("r.json")),
    "files-negative": _args(*EV, "--files", "-33", "--json", O("r.json")),
    "files-huge-range": _args(*EV, "--files", "0-999999999999", "--json", O("r.json")),
    "files-unicode": _args(*EV, "--files", "０３３", "--json", O("r.json")),
    "seed-negative": _args(*EV, "--files", "033", "--seed", "-1"),
    "seed-float": _args(*EV, "--files", "033", "--seed", "1.5"),
    "seed-huge": _args(*EV, "--files", "033", "--seed", str(10**30)),
    "n-samples-float": _args(*EV, "--files", "033", "--n-samples", "10.0"),
    "n-samples-empty": _args(*EV, "--files", "033", "--n-samples", ""),
    "horizon-2": _args(*EV, "--files", "033", "--horizon", "2"),
    "horizon-nan": _args(*EV, "--files", "033", "--horizon", "nan"),
    "horizon-3-with-the-1s-model": _args(*EV, "--files", "033", "--horizon", "3",
                                         "--model", str(MODELS / "cvae-ft-1s"), "--json", O("r.json")),
    "tracker-noise-nan": _args(*EV, "--files", "033", "--tracker-noise", "nan", "--json", O("r.json")),
    "tracker-noise-negative": _args(*EV, "--files", "033", "--tracker-noise", "-1", "--json", O("r.json")),
    "tracker-noise-inf": _args(*EV, "--files", "033", "--tracker-noise", "inf", "--json", O("r.json")),
    "entrance-letters": _args(*EV, "--files", "033", "--entrance", "north"),
    "entrance-unknown": _args(*EV, "--files", "033", "--entrance", "5", "--json", O("r.json")),
    "filter-without-irl": _args(*EV, "--files", "033", "--filter", "--json", O("r.json")),
    "obs-sigma-nan": _args(*EV, "--files", "033", "--obs-sigma", "nan"),
    "filter-particles-zero": _args(*EV, "--files", "033", "--filter-particles", "0"),
    "figure-jpg": _args(*EV, "--files", "033", "--figure", O("f.jpg")),
    "figure-empty": _args(*EV, "--files", "033", "--figure", ""),
    "cost-figure-svg": _args(*EV, "--files", "033", "--cost-figure", O("c.svg")),
    "json-into-a-missing-folder": _args(*EV, "--files", "033", "--json", O("no/such/r.json")),
    "json-onto-a-directory": _args(*EV, "--files", "033", "--json", lambda ws: ws.out),
    "json-under-a-file": _args(*EV, "--files", "033", "--json", DATA / "README.md" / "r.json"),
    "json-empty": _args(*EV, "--files", "033", "--json", ""),
    "figure-into-a-missing-folder": _args(*EV, "--files", "033", "--figure", O("no/f.png")),
    "card-with-tracker-noise": _args(*EV, "--files", "033", "--card", "--tracker-noise", "0.5"),
    "scenario-empty": _args(*EV, "--files", "033", "--scenario", ""),
    "scenario-path-escape": _args(*EV, "--files", "033", "--scenario", "../../etc"),
    "scenario-unknown": _args(*EV, "--files", "033", "--scenario", "DR_NOWHERE", "--json", O("r.json")),
    "data-dir-empty": _args("evaluate", "--data-dir", "", "--files", "033", "--json", O("r.json")),
    "stream-n-particles-zero": _args(*ST, "--files", "033", "--n-particles", "0"),
    "stream-n-particles-float": _args(*ST, "--files", "033", "--n-particles", "1e3"),
    "stream-n-particles-huge": _args(*ST, "--files", "033", "--n-particles", str(10**12)),
    "stream-pair-three-ids": _args(*ST, "--files", "033", "--pair", "1,2,3", "--json", O("s.json")),
    "stream-pair-letters": _args(*ST, "--files", "033", "--pair", "a,b", "--json", O("s.json")),
    "stream-pair-unknown": _args(*ST, "--files", "033", "--pair", "99999,99998", "--json", O("s.json")),
    "stream-forgetting-one": _args(*ST, "--files", "033", "--forgetting", "1"),
    "stream-rho0-zero": _args(*ST, "--files", "033", "--rho0", "0"),
    "stream-switch-rate-1e308": _args(*ST, "--files", "033", "--switch-rate", "1e308"),
    "stream-concentration-inf": _args(*ST, "--files", "033", "--concentration", "inf"),
    "stream-switch-every-zero": _args(*ST, "--files", "033", "--switch-every", "0"),
    "stream-figure-pdf": _args(*ST, "--files", "033", "--figure", O("r.pdf")),
    "stream-json-onto-a-directory": _args(*ST, "--files", "033", "--json", lambda ws: ws.out),
    "stream-files-missing": _args("stream", "--data-dir", D),
    "predict-horizon-2": _args(*PR, "--files", "033", "--horizon", "2", "--out", O("x.csv")),
    "predict-out-not-csv": _args(*PR, "--files", "033", "--horizon", "1", "--out", O("x.txt")),
    "predict-out-onto-a-directory": _args(*PR, "--files", "033", "--horizon", "1", "--out", lambda ws: ws.out),
    "predict-out-into-a-missing-folder": _args(*PR, "--files", "033", "--horizon", "1", "--out", O("no/x.csv")),
    "predict-json-onto-a-directory": _args(*PR, "--files", "033", "--horizon", "1", "--out", O("x.csv"),
                                           "--json", lambda ws: ws.out),
    "predict-json-into-a-missing-folder": _args(*PR, "--files", "033", "--horizon", "1", "--out", O("x.csv"),
                                                "--json", O("no/s.json")),
    "predict-routes-missing": _args(*PR, "--files", "033", "--horizon", "1", "--out", O("x.csv"),
                                    "--routes", O("none.npz")),
    "predict-pair-stride-zero": _args(*PR, "--files", "033", "--pair-stride", "0", "--out", O("x.csv")),
    "predict-modes-unknown": _args(*PR, "--files", "033", "--modes", "all", "--out", O("x.csv")),
    "predict-ratio-negative": _args(*PR, "--files", "033", "--ratio", "-1", "--out", O("x.csv")),
    "predict-ratio-nan": _args(*PR, "--files", "033", "--ratio", "nan", "--out", O("x.csv")),
    "predict-ratio-word": _args(*PR, "--files", "033", "--ratio", "fixed", "--out", O("x.csv")),
    "train-epochs-float": _args("train", "--data-dir", D, "--files", "033-034", "--epochs", "1.5", "--out", O("m")),
    "train-beta-nan": _args("train", "--data-dir", D, "--files", "033-034", "--beta", "nan", "--out", O("m")),
    "train-beta-negative": _args("train", "--data-dir", D, "--files", "033-034", "--beta", "-1", "--out", O("m")),
    "train-tracker-noise-nan": _args("train", "--data-dir", D, "--files", "033-034", "--tracker-noise", "nan",
                                     "--out", O("m")),
    "train-val-files-letters": _args("train", "--data-dir", D, "--files", "033-034", "--val-files", "xyz",
                                     "--out", O("m")),
    "train-out-is-a-file": _args("train", "--data-dir", D, "--files", "033-034", "--out", DATA / "README.md"),
    "fit-irl-features-unknown": _args("fit-irl", "--data-dir", D, "--files", "033-034", "--features", "teleport",
                                      "--out", O("c.json")),
    "fit-irl-features-empty": _args("fit-irl", "--data-dir", D, "--files", "033-034", "--features", "",
                                    "--out", O("c.json")),
    "fit-irl-interaction-from-missing": _args("fit-irl", "--data-dir", D, "--files", "033-034",
                                              "--interaction-from", O("none.json"), "--out", O("c.json")),
    "fit-irl-one-recording": _args("fit-irl", "--data-dir", D, "--files", "033", "--out", O("c.json")),
    "fit-irl-out-onto-a-directory": _args("fit-irl", "--data-dir", D, "--files", "033-034", "--out",
                                          lambda ws: ws.out),
    "fit-regime-out-onto-a-directory": _args("fit-regime", "--data-dir", D, "--files", "033",
                                             "--model", MODELS / "cvae-ft-1s", "--irl", MODELS / "irl-ft" / "cost.json",
                                             "--out", lambda ws: ws.out),
    "fit-regime-n-particles-zero": _args("fit-regime", "--data-dir", D, "--files", "033", "--model", "m",
                                         "--irl", "c", "--out", O("r.json"), "--n-particles", "0"),
    "calibrate-n-samples-five": _args("calibrate", "--data-dir", D, "--files", "033",
                                      "--model", MODELS / "cvae-ft-1s", "--n-samples", "5"),
    "calibrate-model-missing": _args("calibrate", "--data-dir", D, "--files", "033", "--model", O("none")),
    "scenes-future-2": _args("scenes", "--data-dir", D, "--files", "033", "--future-s", "2", "--out", O("s.npz")),
    "scenes-out-onto-a-directory": _args("scenes", "--data-dir", D, "--files", "033", "--out", lambda ws: ws.out),
    "scenes-json-into-a-missing-folder": _args("scenes", "--data-dir", D, "--files", "033", "--out", O("s.npz"),
                                               "--json", O("no/s.json")),
    "refpaths-out-onto-a-directory": _args("refpaths", "--data-dir", D, "--files", "033", "--out", lambda ws: ws.out),
    "refpaths-out-into-a-missing-folder": _args("refpaths", "--data-dir", D, "--files", "033",
                                                "--out", O("no/r.npz")),
    "demo-model-missing": _args("demo", "--out-dir", O("demo"), "--model", O("none")),
    "demo-irl-missing": _args("demo", "--out-dir", O("demo"), "--irl", O("none.json")),
    "demo-out-dir-is-a-file": _args("demo", "--out-dir", DATA / "README.md"),
    "demo-json-onto-a-directory": _args("demo", "--out-dir", O("demo"), "--json", lambda ws: ws.out),
    "ratio-sweep-stride-without-recorded": _args("ratio-sweep", "--stride", "2"),
    "ratio-sweep-max-windows-zero": _args("ratio-sweep", "--max-windows", "0"),
    "corner-cases-rank-negative": _args("corner-cases", "--rank", "-1"),
    "rho-study-figure-gif": _args("rho-study", "--figure", O("r.gif")),
    "rho-study-json-into-a-missing-folder": _args("rho-study", "--files", "033", "--json", O("no/r.json")),
    "unknown-command": _args("predikt"),
    "unknown-option": _args(*EV, "--files", "033", "--fast"),
}


# ----------------------------------------------------------------------------- combinations
COMBO_CASES = {
    "stream-3s-model-with-1s-cost": _args(*ST, "--files", "033", "--model", MODELS / "cvae-ft-3s",
                                          "--irl", MODELS / "irl-ft" / "cost.json", "--json", O("s.json")),
    "stream-1s-model-with-3s-cost": _args(*ST, "--files", "033", "--irl", MODELS / "irl-ft-3s" / "cost.json",
                                          "--json", O("s.json")),
    "evaluate-3s-model-with-1s-cost": _args(*EV, "--files", "033", "--horizon", "3", "--irl",
                                            MODELS / "irl-ft" / "cost.json", "--json", O("r.json")),
    "evaluate-3s-model-at-1s": _args(*EV, "--files", "033", "--model", MODELS / "cvae-ft-3s", "--json", O("r.json")),
    "evaluate-sr-routes-with-ft-data": _args(*EV, "--files", "033", "--routes",
                                             MODELS / "refpaths" / "DR_USA_Roundabout_SR.npz", "--json", O("r.json")),
    "stream-sr-routes-with-ft-data": _args(*ST, "--files", "033", "--routes",
                                           MODELS / "refpaths" / "DR_USA_Roundabout_SR.npz", "--json", O("s.json")),
    "predict-3s-model-at-1s": _args(*PR, "--files", "033", "--horizon", "1", "--model", MODELS / "cvae-ft-3s",
                                    "--out", O("x.csv")),
    "predict-1s-with-3s-cost": _args(*PR, "--files", "033", "--horizon", "1", "--irl",
                                     MODELS / "irl-ft-3s" / "cost.json", "--out", O("x.csv")),
    "predict-sr-routes-with-ft-data": _args(*PR, "--files", "033", "--horizon", "1", "--routes",
                                            MODELS / "refpaths" / "DR_USA_Roundabout_SR.npz", "--out", O("x.csv")),
    "fit-regime-3s-model-with-1s-cost": _args("fit-regime", "--data-dir", D, "--files", "033",
                                              "--model", MODELS / "cvae-ft-3s", "--irl", MODELS / "irl-ft" / "cost.json",
                                              "--out", O("r.json")),
    "demo-3s-model-with-1s-cost": _args("demo", "--out-dir", O("demo"), "--model", MODELS / "cvae-ft-3s"),
    "ratio-sweep-3s-model-with-1s-cost": _args("ratio-sweep", "--model", MODELS / "cvae-ft-3s", "--json", O("r.json")),
    "scenes-sr-data-with-ft-routes": _args("scenes", "--data-dir", D, "--scenario", "DR_USA_Roundabout_SR",
                                           "--routes", MODELS / "refpaths" / f"{FT}.npz", "--out", O("s.npz")),
    "calibrate-with-sr-routes": _args("calibrate", "--data-dir", D, "--files", "033",
                                               "--model", MODELS / "cvae-ft-1s", "--routes",
                                               MODELS / "refpaths" / "DR_USA_Roundabout_SR.npz"),
}


# ----------------------------------------------------------------------------- manifests
_shipped_model_edit = _family(lambda ws: ws.model(manifest=True), EVAL)
_shipped_cost_edit = _family(lambda ws: ws.cost(manifest=True), STREAM_COST)


MANIFEST_CASES = {  # a copy of a shipped artifact, edited: refused by its SHA-256 before it is parsed
    "config-one-weight-changed": _shipped_model_edit(
        lambda m: _edit(m / "config.json", lambda c: _set(c, ["cvae", "dropout"], 0.2))),
    "config-valid-but-retuned-kf": _shipped_model_edit(
        lambda m: _edit(m / "config.json", lambda c: _set(c, ["kf", 0, "q"], 31.0))),
    "weights-one-byte": _shipped_model_edit(lambda m: _flip(m / "weights.pt", 0.6)),
    "calibration-one-scale": _shipped_model_edit(
        lambda m: _edit(m / "calibration.json", lambda c: _set(c, ["scale", "pred", 0], 1.01))),
    "manifest-garbled": _shipped_model_edit(lambda m: (m / "SHA256SUMS").write_text("not a manifest\n")),
    "cost-theta-nudged": _shipped_cost_edit(lambda c: _edit(c, lambda o: _set(o, ["theta", "jerk"], 0.74))),
}


# each family of cases, and the file its message must name (None: any one line will do)
FAMILIES = {"config": (CONFIG_CASES, None), "weights": (WEIGHTS_CASES, None),
            "calibration": (CALIBRATION_CASES, "calibration.json"), "cost": (COST_CASES, None),
            "routes": (ROUTES_CASES, None), "regime": (REGIME_CASES, "regime-1s.json"), "data": (DATA_CASES, None),
            "argument": (ARG_CASES, None), "combination": (COMBO_CASES, None),
            "manifest": (MANIFEST_CASES, "SHA256SUMS")}
CASES = [pytest.param(build, names, id=f"{family}-{name}")
         for family, (cases, names) in FAMILIES.items() for name, build in cases.items()]


@pytest.mark.parametrize("build, names", CASES)
def test_a_hostile_case_is_refused_in_one_line(build, names, tmp_path, monkeypatch, capsys):
    """A corrupt artifact, a wild argument or mismatched artifacts: exit 2, one line, no
    traceback, nothing written (``refuse``)."""
    ws = WS(tmp_path)
    line = refuse(ws, build(ws), monkeypatch, capsys)
    if names:
        assert names in line
