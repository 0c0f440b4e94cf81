"""The atomic writer (particlepred._atomic) on what an output path can name: a file, a symlink,
a FIFO, a device, a directory; every failure one OutputError line and no temp file left."""

import json
import os
import tempfile
import threading

import pytest

from particlepred._atomic import atomic_path
from particlepred.cli import main
from particlepred.cli.common import write_json
from particlepred.errors import OutputError, ParticlepredError


def temp_files(folder):
    return [p for p in os.listdir(folder) if p.startswith(".tmp-")]


def test_regular_file_is_replaced_atomically(tmp_path):
    target = tmp_path / "out.json"
    write_json({"a": 1}, target)
    assert json.loads(target.read_text()) == {"a": 1}
    # json.dump writes the first keys, then fails on the set: the old content must survive whole
    with pytest.raises(TypeError):
        write_json({"a": 2, "b": {1, 2}}, target)
    assert json.loads(target.read_text()) == {"a": 1}
    assert temp_files(tmp_path) == []


def test_symlink_stays_and_its_target_is_updated(tmp_path):
    (tmp_path / "real").mkdir()
    target = tmp_path / "real" / "report.json"
    target.write_text("old\n")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    write_json({"new": True}, link)
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert json.loads(target.read_text()) == {"new": True}
    assert temp_files(tmp_path) == [] and temp_files(tmp_path / "real") == []


def test_dangling_symlink_creates_its_target(tmp_path):
    link = tmp_path / "link.json"
    link.symlink_to(tmp_path / "made.json")
    write_json([1], link)
    assert link.is_symlink() and json.loads((tmp_path / "made.json").read_text()) == [1]


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
def test_fifo_is_written_through(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got = {}

    def read():
        with open(fifo) as fh:  # blocks until the writer opens its end
            got["text"] = fh.read()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    write_json({"through": "fifo"}, fifo)
    reader.join(timeout=30)
    assert not reader.is_alive()
    assert json.loads(got["text"]) == {"through": "fifo"}
    assert os.path.exists(fifo) and not os.path.isfile(fifo)  # still a FIFO, not replaced by a file
    assert temp_files(tmp_path) == []


def test_dev_null_stays_a_device():
    write_json({"x": 1}, os.devnull)
    assert not os.path.isfile(os.devnull)


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")
def test_dev_full_is_one_line_and_leaves_no_temp_file():
    before = set(temp_files(tempfile.gettempdir()))
    with pytest.raises(ParticlepredError) as err:
        write_json({"x": 1}, "/dev/full")
    msg = str(err.value)
    assert isinstance(err.value, OSError)  # an OutputError is also the OSError callers caught before
    assert "\n" not in msg and msg.startswith("/dev/full:") and "No space left" in msg
    assert not os.path.isfile("/dev/full")
    assert set(temp_files(tempfile.gettempdir())) <= before


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")
def test_cli_json_to_dev_full_exits_2_with_one_line(tmp_path, capsys):
    from particlepred.resources import data_dir

    rc = main(["scenes", "--data-dir", str(data_dir()), "--files", "033", "--out", str(tmp_path / "s.npz"),
               "--json", "/dev/full"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err == "particlepred scenes: error: /dev/full: cannot write (No space left on device)"


def test_directory_target_is_one_line(tmp_path):
    with pytest.raises(OutputError, match="is a directory"):
        write_json({}, tmp_path)
    link = tmp_path / "to-dir"
    link.symlink_to(tmp_path)
    with pytest.raises(OutputError, match="is a directory"):
        write_json({}, link)
    assert temp_files(tmp_path) == []


def test_unwritable_folder_names_the_output(tmp_path, monkeypatch):
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", refuse)  # the way a read-only folder fails, even for root
    with pytest.raises(OutputError) as err:
        write_json({}, tmp_path / "out.json")
    assert str(err.value) == f"{tmp_path / 'out.json'}: cannot write (Permission denied)"


def test_writer_oserror_names_the_output_not_the_temp_file(tmp_path):
    target = tmp_path / "fig.png"
    with pytest.raises(OutputError) as err:
        with atomic_path(target):
            raise OSError(28, "No space left on device")
    assert str(err.value) == f"{target}: cannot write (No space left on device)"
    assert not target.exists() and temp_files(tmp_path) == []
