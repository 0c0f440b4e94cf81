"""SHA-256 of the binary artifacts (particlepred._integrity): recorded by the savers and in the
shipped models, checked by the loaders before the payload is parsed, one line on a mismatch."""

import json
import os
import shutil
import subprocess
import sys

import pytest

from particlepred._integrity import sha256_file
from particlepred.cli import main
from conftest import hand_made
from particlepred.errors import DataError
from particlepred.geometry.routeset import RouteSet, descriptor_path
from particlepred.learning.predictor import CVAEPredictor
from particlepred.resources import data_dir, models_dir, routeset_path

FT = "DR_USA_Roundabout_FT"


def flip_byte(path, where=0.5):
    """Flip one bit of the byte at fraction ``where`` of the file: the smallest corruption."""
    data = bytearray(path.read_bytes())
    data[int(len(data) * where)] ^= 0x01
    path.write_bytes(bytes(data))


@pytest.fixture
def model_copy(tmp_path):
    folder = tmp_path / "cvae"
    shutil.copytree(models_dir() / "cvae-ft-1s", folder)
    return hand_made(folder)  # the weights' own digest is what these tests probe (the manifest: test_manifest.py)


@pytest.fixture
def routes_copy(tmp_path):
    src = routeset_path(FT)
    path = tmp_path / "routes.npz"
    shutil.copy(src, path)
    shutil.copy(descriptor_path(src), descriptor_path(path))
    return path


def test_every_shipped_payload_carries_its_checksum():
    folders = sorted(models_dir().glob("cvae-ft-*"))
    assert folders
    for folder in folders:
        cfg = json.loads((folder / "config.json").read_text())
        assert cfg["weights_sha256"] == sha256_file(folder / "weights.pt"), folder
    sets = sorted((models_dir() / "refpaths").glob("*.npz"))
    assert sets
    for path in sets:
        desc = json.loads(open(descriptor_path(path)).read())
        assert desc["npz_sha256"] == sha256_file(path), path


def test_a_flipped_byte_in_the_weights_is_one_line(model_copy):
    CVAEPredictor.load(model_copy)  # the intact copy loads
    flip_byte(model_copy / "weights.pt")
    with pytest.raises(DataError) as err:
        CVAEPredictor.load(model_copy)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{model_copy / 'weights.pt'}: SHA-256 checksum does not match")
    assert "config.json" in msg and "corrupt or was modified" in msg


def test_a_config_without_a_checksum_still_loads(model_copy):
    cfg = json.loads((model_copy / "config.json").read_text())
    del cfg["weights_sha256"]  # a model saved before the key existed
    (model_copy / "config.json").write_text(json.dumps(cfg))
    assert CVAEPredictor.load(model_copy).n_future == 5


@pytest.mark.parametrize("value", ["abc", 12, "E" * 64])
def test_a_malformed_recorded_checksum_is_one_line(model_copy, value):
    cfg = json.loads((model_copy / "config.json").read_text())
    cfg["weights_sha256"] = value
    (model_copy / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(DataError, match="config.json: weights_sha256 must be 64") as err:
        CVAEPredictor.load(model_copy)
    assert "\n" not in str(err.value)


def test_model_save_records_the_checksum_and_drops_a_stale_one(model_copy, tmp_path):
    pred = CVAEPredictor.load(model_copy)
    out = tmp_path / "resaved"
    pred.save(out)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["weights_sha256"] == sha256_file(out / "weights.pt")
    assert "weights_sha256" not in CVAEPredictor.load(out).meta  # kept out of meta: never saved twice


def test_a_flipped_byte_in_a_route_set_is_one_line(routes_copy):
    RouteSet.load(routes_copy)
    flip_byte(routes_copy)
    with pytest.raises(DataError) as err:
        RouteSet.load(routes_copy)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{routes_copy}: SHA-256 checksum does not match")
    assert "routes.json" in msg


def test_a_route_set_without_a_descriptor_still_loads(routes_copy):
    os.remove(descriptor_path(routes_copy))  # a hand-made or older set: accepted as before
    assert len(RouteSet.load(routes_copy)) == 42


def test_a_corrupt_route_set_descriptor_is_one_line(routes_copy):
    open(descriptor_path(routes_copy), "w").write("{ truncated")
    with pytest.raises(DataError, match="routes.json: corrupt route set descriptor"):
        RouteSet.load(routes_copy)


def test_route_set_save_writes_the_descriptor(ft_routes, tmp_path):
    path = tmp_path / "rs.npz"
    report = ft_routes.save(path)
    desc = json.loads((tmp_path / "rs.json").read_text())
    assert desc == report and desc["npz_sha256"] == sha256_file(path) and desc["n_routes"] == len(ft_routes)
    assert list(desc) == ["scenario", "n_routes", "tau", "npz_sha256", "meta"]  # the shipped descriptors' order
    assert RouteSet.load(path).names == ft_routes.names


def test_route_set_save_to_a_device_writes_no_descriptor(ft_routes, tmp_path):
    ft_routes.save(os.devnull)
    assert not os.path.exists(os.devnull + ".json")
    if not os.path.isdir("/proc/self/fd"):
        return
    out = tmp_path / "stdout.txt"
    with open(out, "wb") as fh:  # /dev/stdout on a regular file: written through, no /dev/stdout.json
        node = f"/proc/self/fd/{fh.fileno()}"
        ft_routes.save(node)
        assert not os.path.exists(node + ".json")
    assert out.stat().st_size > 0
    assert RouteSet.load(out.rename(tmp_path / "back.npz")).names == ft_routes.names


def test_cli_corrupt_model_exits_2_with_one_line(model_copy, tmp_path):
    flip_byte(model_copy / "weights.pt")
    r = subprocess.run([sys.executable, "-m", "particlepred.cli", "evaluate", "--data-dir", str(data_dir()),
                        "--files", "033", "--model", str(model_copy), "--json", str(tmp_path / "e.json")],
                       capture_output=True, text=True)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "checksum does not match" in lines[0], r.stderr
    assert not (tmp_path / "e.json").exists()


def test_cli_corrupt_route_set_exits_2_with_one_line(routes_copy, tmp_path, capsys):
    flip_byte(routes_copy)
    rc = main(["evaluate", "--data-dir", str(data_dir()), "--files", "033", "--routes", str(routes_copy),
               "--json", str(tmp_path / "e.json")])
    lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and f"{routes_copy}: SHA-256 checksum does not match" in lines[0]
