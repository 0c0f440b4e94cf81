"""Each artifact folder's SHA256SUMS: shipped files match it, an edit is refused in one line
before it is parsed, PARTICLEPRED_ALLOW_MODIFIED / allow_modified turn that into one warning
with the schema checks still in force, and every saver keeps the manifest true."""

import json
import shutil
import subprocess
import sys
import warnings

import pytest

from particlepred import _manifest
from particlepred.errors import DataError
from particlepred.learning.predictor import CVAEPredictor
from particlepred.planning.costmodel import CostModel
from particlepred.resources import data_dir, models_dir

SHIPPED = ["cvae-ft-1s", "cvae-ft-1s-clean", "cvae-ft-1s-robust", "cvae-ft-1s-tracked", "cvae-ft-3s", "cvae-ft-3s-clean", "irl-ft",
           "irl-ft-3s", "refpaths", "regime-ft"]


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_artifact_file_is_in_its_manifest_and_matches(name):
    folder = models_dir() / name
    entries = _manifest.read(folder)
    artifacts = {p.name for p in folder.iterdir() if p.suffix in (".json", ".pt", ".npz")}
    assert entries is not None and set(entries) == artifacts
    for f in artifacts:
        _manifest.check(folder / f)  # raises on a mismatch


@pytest.fixture
def model_copy(tmp_path):
    folder = tmp_path / "m"
    shutil.copytree(models_dir() / "cvae-ft-1s", folder)
    return folder


def _retune(folder):
    cfg = json.loads((folder / "config.json").read_text())
    cfg["kf"][0]["q"] = 31.0  # valid, so no schema can tell
    (folder / "config.json").write_text(json.dumps(cfg, indent=2))


def test_an_edited_file_is_refused_in_one_line_naming_it(model_copy):
    _retune(model_copy)
    with pytest.raises(DataError) as err:
        CVAEPredictor.load(model_copy)
    msg = str(err.value)
    assert "\n" not in msg and "config.json" in msg and "SHA256SUMS" in msg and _manifest.ENV in msg


def test_allow_modified_warns_once_and_keeps_the_schema_checks(model_copy, monkeypatch):
    _retune(model_copy)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        pred = CVAEPredictor.load(model_copy, allow_modified=True)
    assert pred.kf[0].q == 31.0
    assert [x.category for x in w] == [_manifest.ModifiedArtifactWarning]
    monkeypatch.setenv(_manifest.ENV, "1")  # the environment's flag does the same
    cfg = json.loads((model_copy / "config.json").read_text())
    cfg["cvae"]["hidden"] = "abc"
    (model_copy / "config.json").write_text(json.dumps(cfg))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", _manifest.ModifiedArtifactWarning)
        with pytest.raises(DataError, match="hidden must be int"):
            CVAEPredictor.load(model_copy)


def test_savers_keep_the_manifest_true(model_copy, tmp_path):
    pred = CVAEPredictor.load(model_copy)
    pred.kf = tuple(pred.kf)
    pred.save(model_copy)  # a retrained model saved into the folder: loads without the flag
    CVAEPredictor.load(model_copy)
    cost = CostModel.load(models_dir() / "irl-ft" / "cost.json")
    out = tmp_path / "cost" / "cost.json"
    out.parent.mkdir()
    cost.save(out)
    assert set(_manifest.read(out.parent)) == {"cost.json"}
    CostModel.load(out)


def test_the_cli_refuses_an_edited_copy_before_any_heavy_import_and_warns_in_one_line(model_copy, tmp_path):
    _retune(model_copy)
    cmd = [sys.executable, "-m", "particlepred.cli", "evaluate", "--data-dir", str(data_dir()), "--files", "033",
           "--model", str(model_copy), "--n-samples", "10", "--json", str(tmp_path / "e.json")]
    probe = ("import sys, runpy; sys.argv = ['particlepred'] + sys.argv[1:]\n"
             "try:\n    runpy.run_module('particlepred.cli', run_name='__main__')\n"
             "except SystemExit as e:\n    print('torch' in sys.modules, file=sys.stderr); raise\n")
    r = subprocess.run([sys.executable, "-c", probe, *cmd[3:]], capture_output=True, text=True)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and "SHA256SUMS" in lines[0] and lines[1] == "False", r.stderr  # torch never loaded
    r = subprocess.run(cmd, capture_output=True, text=True, env={**__import__("os").environ, _manifest.ENV: "1"})
    err = r.stderr.strip().splitlines()
    assert r.returncode == 0, r.stderr
    assert len(err) == 1 and err[0].startswith("particlepred evaluate: warning:") and "config.json" in err[0]


def test_a_saver_refuses_a_field_its_loader_would_refuse(tmp_path):
    """Unknown fields are refused at load; so a saver refuses them before writing."""
    cost = CostModel.load(models_dir() / "irl-ft" / "cost.json")
    cost.meta["note"] = "x"
    with pytest.raises(ValueError, match="unknown field 'note'"):
        cost.save(tmp_path / "cost.json")
    pred = CVAEPredictor.load(models_dir() / "cvae-ft-1s")
    pred.meta["note"] = "x"
    with pytest.raises(DataError, match="unknown field 'note'"):
        pred.save(tmp_path / "m")
    assert not list(tmp_path.iterdir())  # nothing written
