"""The CLI sets torch's thread count deliberately: --threads, else $OMP_NUM_THREADS, else 1."""

import torch

from particlepred.cli import main, set_threads
from particlepred.resources import data_dir


def test_threads_come_from_the_flag_then_the_environment_then_one(tmp_path, monkeypatch):
    before = torch.get_num_threads()
    try:
        monkeypatch.setenv("OMP_NUM_THREADS", "3")
        assert set_threads(None) == 3 and torch.get_num_threads() == 3
        monkeypatch.delenv("OMP_NUM_THREADS")
        assert set_threads(None) == 1 and torch.get_num_threads() == 1
        rc = main(["scenes", "--data-dir", str(data_dir()), "--files", "033", "--out", str(tmp_path / "s.npz"),
                   "--threads", "2"])
        assert rc == 0 and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_a_bad_thread_count_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("OMP_NUM_THREADS", "many")
    assert main(["scenes", "--data-dir", str(data_dir()), "--files", "033", "--out", str(tmp_path / "s.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "OMP_NUM_THREADS" in err[0] and not (tmp_path / "s.npz").exists()
