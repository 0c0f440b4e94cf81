"""numba's ``cache=True`` kernels on a read-only install with a read-only HOME
(particlepred._numba_cache): the first Frenet conversion works instead of raising
``cannot cache function ... no locator available``."""

import os
import shutil
import stat
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numba
import pytest

import particlepred
from particlepred import _numba_cache

PACKAGE = Path(particlepred.__file__).parent
NOBODY = 65534

FRENET = textwrap.dedent("""
    import sys
    import numpy as np
    import particlepred
    from particlepred.planning import _kernels

    assert particlepred.__file__.startswith(sys.argv[1]), particlepred.__file__  # the read-only copy
    # the planning kernels first: each kernel module must find its cache on its own
    assert abs(_kernels._pair_terms(1.0, 1.0)[0] - np.exp(-1.0)) < 1e-12
    from particlepred.geometry.refpath import ReferencePath

    path = ReferencePath(np.column_stack([np.linspace(0, 50, 101), np.zeros(101)]))
    s, d = path.to_frenet(np.array([[5.0, 1.0]]))
    assert abs(s[0] - 5.0) < 1e-9 and abs(d[0] - 1.0) < 1e-9, (s, d)
    import numba
    print(numba.config.CACHE_DIR)
""")


def _as_unprivileged():
    """The command prefix that runs a process without root's power to write anywhere, or None.

    Root ignores file modes, so a chmod alone makes nothing read-only for it: as root the
    subprocess runs as ``nobody`` (setpriv drops every capability with the uid).
    """
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        return None
    prefix = [setpriv, f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups"]
    probe = subprocess.run(prefix + [sys.executable, "-c", "import numba"], capture_output=True, cwd="/")
    return prefix if probe.returncode == 0 else None


def _make_read_only(root):
    for folder, dirs, files in os.walk(root):
        for name in files:
            os.chmod(os.path.join(folder, name), 0o444)
        os.chmod(folder, 0o555)


def _make_writable(root):
    for folder, dirs, files in os.walk(root):
        os.chmod(folder, 0o755)
        for name in dirs + files:
            p = os.path.join(folder, name)
            if not os.path.islink(p):
                os.chmod(p, 0o755 if os.path.isdir(p) else 0o644)


@pytest.fixture
def sandbox():
    # not pytest's tmp_path: as root it sits in a folder (0700) that nobody cannot enter
    root = Path(tempfile.mkdtemp(prefix="pp-readonly-"))
    os.chmod(root, 0o755)
    try:
        yield root
    finally:
        _make_writable(root)
        shutil.rmtree(root, ignore_errors=True)


def test_frenet_on_a_read_only_install_with_a_read_only_home(sandbox):
    prefix = _as_unprivileged()
    if prefix is None:
        pytest.skip("running as root without setpriv (or nobody cannot run this interpreter): "
                    "no way to make a folder unwritable for the subprocess")
    site = sandbox / "site"
    shutil.copytree(PACKAGE, site / "particlepred", ignore=shutil.ignore_patterns("__pycache__"))
    home, tmp = sandbox / "home", sandbox / "tmp"
    home.mkdir()
    tmp.mkdir()
    if prefix:
        os.chown(tmp, NOBODY, NOBODY)  # the subprocess's own temp directory, as /tmp would be
    _make_read_only(site)
    _make_read_only(home)
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.update(HOME=str(home), PYTHONPATH=str(site), TMPDIR=str(tmp), XDG_CACHE_HOME=str(home / ".cache"),
               OMP_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1",
               PARTICLEPRED_AOT="0")  # the just-in-time path: the kernels compiled at install need no cache
    cmd = prefix + [sys.executable, "-c", FRENET, str(site)]
    for run in ("compiles", "reuses the cache"):
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=str(sandbox))
        assert r.returncode == 0, f"{run}: {r.stderr[-2000:]}"
        cache = Path(r.stdout.strip().splitlines()[-1])
        assert cache == tmp / f"particlepred-numba-cache-{NOBODY if prefix else os.getuid()}", run
        assert list(cache.rglob("*.nbi")), f"{run}: nothing cached in {cache}"
    assert stat.S_IMODE(cache.stat().st_mode) == 0o700  # numba's index is a pickle: private to the user


def test_a_writable_pycache_is_left_to_numba(tmp_path, monkeypatch):
    monkeypatch.setattr(numba.config, "CACHE_DIR", "")
    assert _numba_cache.cache_for(str(tmp_path / "kernels.py")) is True
    assert numba.config.CACHE_DIR == ""  # numba's own __pycache__ locator works: nothing set


def test_nowhere_writable_compiles_uncached(tmp_path, monkeypatch):
    monkeypatch.setattr(numba.config, "CACHE_DIR", "")
    monkeypatch.setattr(_numba_cache, "_writable", lambda folder: False)

    def no_temp_dir():
        raise FileNotFoundError(2, "No usable temporary directory found")

    monkeypatch.setattr(tempfile, "gettempdir", no_temp_dir)
    assert _numba_cache.cache_for(str(tmp_path / "kernels.py")) is False
    assert numba.config.CACHE_DIR == ""


def test_a_shared_cache_folder_others_can_write_is_never_used(tmp_path, monkeypatch):
    monkeypatch.setattr(numba.config, "CACHE_DIR", "")
    monkeypatch.setattr(_numba_cache, "_writable", lambda folder: str(folder).startswith(str(tmp_path / "t")))
    monkeypatch.setattr(tempfile, "gettempdir", lambda: str(tmp_path / "t"))
    (tmp_path / "t").mkdir()
    planted = tmp_path / "t" / f"particlepred-numba-cache-{os.getuid()}"
    planted.mkdir()
    os.chmod(planted, 0o777)  # as if someone else had made it for us
    assert _numba_cache.cache_for(str(tmp_path / "ro" / "kernels.py")) is True
    chosen = Path(numba.config.CACHE_DIR)
    assert chosen != planted and chosen.parent == tmp_path / "t"
    assert stat.S_IMODE(chosen.stat().st_mode) == 0o700


def test_import_particlepred_stays_free_of_numba():
    r = subprocess.run([sys.executable, "-c", "import sys, particlepred; print('numba' in sys.modules)"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "False"
