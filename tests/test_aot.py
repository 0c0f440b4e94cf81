"""The kernels compiled at install (particlepred._aot): the same bits as numba's just-in-time
kernels, a clear TypeError instead of a crash on arguments the compiled code cannot read, and
the just-in-time path wherever the compiled module is missing, stale or switched off.

Where the install could not compile them (no C compiler) the comparisons skip, unless
``PARTICLEPRED_REQUIRE_AOT=1`` (``.ci/run`` sets it) makes that a failure.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from particlepred import _aot
from particlepred.geometry import _kernels as G
from particlepred.planning import _kernels as K

ROOT = Path(__file__).resolve().parents[1]
BUILT = _aot.module() is not None


def _need_built():
    if BUILT:
        return
    if os.environ.get("PARTICLEPRED_REQUIRE_AOT") == "1":
        pytest.fail("PARTICLEPRED_REQUIRE_AOT=1, but particlepred._aot_kernels is not in use "
                    "(not built at install, or built from other kernel source)")
    pytest.skip("the kernels were not compiled at install: the just-in-time path is the only one here")


def _inputs(ft_routes):
    rng = np.random.default_rng(0)
    P, S, TH, off = ft_routes.packed
    path = ft_routes.paths[3]
    xy = path.xy[::9] + rng.normal(0.0, 3.0, (len(path.xy[::9]), 2))
    xy[1] = np.nan
    xy[2] = path.xy[0] - 40.0  # behind the path's start
    q = path.xy[40:60:2] + rng.normal(0.0, 0.4, (10, 2))
    cand = rng.random(len(ft_routes.paths)) < 0.6
    s_c = np.concatenate([np.linspace(-8.0, path.length + 8.0, 60), [np.nan]])
    d_c = rng.normal(0.0, 1.5, len(s_c))
    F = 5
    s0 = 0.3 * path.length
    s = s0 + np.cumsum(rng.uniform(0.5, 2.0, (40, F)), 1)
    d = rng.normal(0.0, 0.8, (40, F))
    ego_pts = path.to_cartesian(s0 + 6.0 + 1.2 * np.arange(F), 0.4)[0]
    head = path.to_cartesian(s0 + 6.0 + 1.2 * np.arange(F))[1]
    t = np.stack([np.cos(head), np.sin(head)], -1)
    ego = ego_pts[:, None, :] + np.array([-1.5, 0.0, 1.5])[None, :, None] * t[:, None, :]
    return dict(P=P, S=S, TH=TH, off=off, Pp=path.xy, Sp=path.s, THp=path.heading, xy=xy, q=q,
                cand=cand, s_c=s_c, d_c=d_c, s=s, d=d, ego=np.ascontiguousarray(ego), offsets=np.array([-1.5, 0.0, 1.5]))


# every exported kernel through its public wrapper; the child runs the same lines just in time
RUN = """
def run(G, K, a):
    out = {}
    out["frenet_s"], out["frenet_d"] = G.project_all(a["P"], a["S"], a["TH"], a["off"], a["xy"])
    out["cart_xy"], out["cart_h"] = G.to_cartesian(a["Pp"], a["Sp"], a["THp"], a["s_c"], a["d_c"])
    out["dtw"] = G.windowed_dtw_all(a["P"], a["S"], a["TH"], a["off"], a["q"], a["cand"], 5.0)
    args = (a["Sp"], a["Pp"], a["THp"], a["offsets"], a["ego"], 2.0, 1.0)
    out["phi"], out["g"], out["h"] = K.interaction_derivs(a["s"][0], a["d"][0], *args)
    out["values"] = K.interaction_values(a["s"], a["d"], *args)
    out["values_cut"] = K.interaction_values(a["s"], a["d"], *args, 3.0)
    return out
"""
CHILD = RUN + """
import sys
import numpy as np
from particlepred import _aot
from particlepred.geometry import _kernels as G
from particlepred.planning import _kernels as K
assert _aot.module() is None
a = dict(np.load(sys.argv[1]))
np.savez(sys.argv[2], **run(G, K, a))
"""


def test_compiled_kernels_give_the_just_in_time_bits(ft_routes, tmp_path):
    _need_built()
    a = _inputs(ft_routes)
    scope = {}
    exec(RUN, scope)
    got = scope["run"](G, K, a)
    np.savez(tmp_path / "in.npz", **a)
    env = dict(os.environ, PARTICLEPRED_AOT="0", OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path / "in.npz"), str(tmp_path / "out.npz")],
                       env=env, capture_output=True, text=True, cwd=str(ROOT))
    assert r.returncode == 0, r.stderr[-3000:]
    want = np.load(tmp_path / "out.npz")
    assert sorted(want.files) == sorted(got)
    for k in got:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert np.isfinite(got["values"]).all() and np.isnan(got["frenet_s"][:, 1]).all()
    assert (got["values"] > 0).any()  # the ego is close enough for the interaction to count


def test_the_guard_refuses_what_compiled_code_cannot_read():
    _need_built()
    assert G._frenet_into.ahead_of_time and K._values_into.ahead_of_time
    P = np.zeros((3, 2))
    S, TH = np.arange(3.0), np.zeros(3)
    lo, hi = np.zeros(1, np.int64), np.array([3])
    xy, s, d = np.zeros((2, 2)), np.zeros((1, 2)), np.zeros((1, 2))
    G._frenet_into(P, S, TH, lo, hi, xy, s, d)  # the right arguments pass
    ro = s.copy()
    ro.setflags(write=False)
    bad = {
        "float32": (P.astype(np.float32), S, TH, lo, hi, xy, s, d),
        "strided": (np.zeros((3, 4))[:, ::2], S, TH, lo, hi, xy, s, d),
        "ndim": (P, S[None], TH, lo, hi, xy, s, d),
        "int index as float": (P, S, TH, lo.astype(float), hi, xy, s, d),
        "read-only output": (P, S, TH, lo, hi, xy, ro, d),
        "a list": (P.tolist(), S, TH, lo, hi, xy, s, d),
        "too few": (P, S, TH, lo, hi, xy, s),
        "misaligned": (np.frombuffer(np.zeros(49, np.uint8).tobytes(), np.float64, 6, 1).reshape(3, 2), S, TH, lo, hi,
                       xy, s, d),
    }
    for why, args in bad.items():
        with pytest.raises(TypeError, match="_frenet_into"):
            G._frenet_into(*args)
    # the shapes the kernel indexes (out (N, 2), scratch (F, 2) and (F,)): neither path checks
    # bounds, and a short scratch array is written past its end
    P = np.column_stack([S, np.zeros(3)])
    args = [np.zeros((1, 5)), np.zeros((1, 5)), S, P, TH, np.zeros(3), np.zeros((5, 3, 2)), 2.0, 1.0, -1.0,
            np.zeros((1, 2)), np.zeros((5, 2)), np.zeros(5)]
    K._values_into(*args)
    for cutoff in (np.zeros(2), np.array(1.0), "2.0", 1 + 2j, None):  # argument 9, a float
        with pytest.raises(TypeError, match="_values_into argument 9: expected a real number"):
            K._values_into(*args[:9], cutoff, *args[10:])
    K._values_into(*args[:9], np.float32(-1.0), *args[10:])  # numpy reals and ints are floats, as in numba
    K._values_into(*args[:9], -1, *args[10:])


def test_just_in_time_where_switched_off_or_built_from_other_source(monkeypatch):
    monkeypatch.setenv("PARTICLEPRED_AOT", "0")
    assert _aot._load() is None
    monkeypatch.delenv("PARTICLEPRED_AOT")
    monkeypatch.setattr(_aot, "source_digest", lambda: -1)  # the kernel files changed since the build
    assert _aot._load() is None
    monkeypatch.undo()
    assert (_aot._load() is not None) == BUILT


def test_a_module_without_every_kernel_is_not_used(monkeypatch):
    _need_built()
    extra = dict(_aot.EXPORTS)
    extra["particlepred.planning._kernels"] = extra["particlepred.planning._kernels"] + ("_segment",)
    monkeypatch.setattr(_aot, "EXPORTS", extra)  # a kernel exported since the module was built
    assert _aot._load() is None


def test_the_digest_follows_the_kernel_source(tmp_path, monkeypatch):
    assert Path(_aot.__file__).resolve() in _aot.KERNEL_FILES  # its export list and codes are the build's too
    files = [tmp_path / "a.py", tmp_path / "b.py"]
    for f in files:
        f.write_text("x = 1\n")
    monkeypatch.setattr(_aot, "KERNEL_FILES", tuple(files))
    before = _aot.source_digest()
    assert 0 <= before < 2**63
    files[1].write_text("x = 2\n")
    assert _aot.source_digest() != before


def test_the_just_in_time_kernels_compile_once_each():
    """tests/test_kernel_variants.py is about numba's dispatchers: where the compiled module is in
    use here it is skipped in this process, so run it just in time in a child."""
    if not BUILT:
        pytest.skip("the just-in-time path is this process's own: test_kernel_variants.py runs here")
    env = dict(os.environ, PARTICLEPRED_AOT="0", OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_kernel_variants.py"],
                       env=env, capture_output=True, text=True, cwd=str(ROOT))
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert " passed" in r.stdout and "skipped" not in r.stdout.splitlines()[-1], r.stdout[-500:]


def test_the_build_targets_the_architecture_baseline():
    """A named baseline model, not pycc's "generic" one (slower loops on x86-64) nor the build
    machine's own (instructions another CPU of the architecture may lack)."""
    import platform

    cpu = _aot.build_cpu()
    assert cpu == ("x86-64" if platform.machine().lower() in ("x86_64", "amd64") else "")
    assert "cc.target_cpu = _aot.build_cpu()" in (ROOT / "setup.py").read_text()
