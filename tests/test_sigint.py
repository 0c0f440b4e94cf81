"""A real Ctrl-C (SIGINT) sent to long commands mid-run: exit 130, one line, no partial output.

Each command runs in its own process, as a user's shell runs it, and gets SIGINT after a
delay that lands inside its work (after the imports; the commands take several times longer).
Where the signal lands is a matter of timing, which is the point: the handler of
:mod:`particlepred._interrupt` must give the same answer wherever that is (numba's compiler,
torch, a write in progress).
"""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from particlepred.resources import data_dir

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "interaction"


def _commands(tmp):
    # the handler is in place within about 0.25 s of the start (the CLI's first lines), so an
    # interrupt after that lands in the work as long as the work lasts: scenes on the embedded
    # pair of recordings took 1.5 s in all on a fast moment of this machine, hence 0.7 s there;
    # the shared recordings, where CI has them, give it 30 of them to chew on
    big = SHARED if (SHARED / "recorded_trackfiles" / "DR_USA_Roundabout_FT").is_dir() else None
    emb = str(data_dir())
    return {
        "scenes": (["scenes", "--data-dir", str(big or emb), "--files", "000-031" if big else "033,034",
                    "--out", str(tmp / "s.npz")], [tmp / "s.npz"], 4.0 if big else 0.7),
        # on the embedded pair early stopping can end a run within 5 s on a fast moment of the
        # machine: the shared recordings, where there, give it eight to extract and fit
        "train": (["train", "--data-dir", str(big or emb), "--files", "000-007" if big else "033,034",
                   "--val-files", "007" if big else "034", "--epochs", "100000", "--quiet", "--out", str(tmp / "model")],
                  [tmp / "model"], 5.0 if big else 2.0),
        "evaluate": (["evaluate", "--data-dir", emb, "--files", "033,034", "--irl", str(Path(__file__).resolve().parents[1] / "models" / "irl-ft" / "cost.json"), "--filter", "--json", str(tmp / "e.json")],
                     [tmp / "e.json"], 5.0),
        # the handler is in place from the CLI's first lines; the demo's whole run takes about 4.4 s
        # on a fast moment of this machine, so 3.5 s could land after it, in the interpreter's exit
        "demo": (["demo", "--out-dir", str(tmp / "demo"), "--json", str(tmp / "d.json")], [tmp / "demo", tmp / "d.json"], 2.0),
    }


@pytest.mark.parametrize("command", ["scenes", "train", "evaluate", "demo"])
def test_sigint_mid_run_exits_130_in_one_line_and_leaves_nothing(tmp_path, command):
    argv, outputs, delay = _commands(tmp_path)[command]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "particlepred.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=env, cwd=tmp_path, text=True)
    time.sleep(delay)
    assert proc.poll() is None, f"{command} finished before the interrupt: make it longer ({proc.returncode})"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    lines = err.strip().splitlines()
    assert proc.returncode == 130, err
    assert len(lines) == 1 and re.fullmatch(rf"particlepred( {command})?: interrupted", lines[0]), err
    for out in outputs:
        assert not out.exists(), f"{out} left behind"
    assert not list(tmp_path.rglob(".tmp-*")), sorted(tmp_path.rglob(".tmp-*"))
