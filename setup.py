"""The build's one step beyond setup.cfg: the numba kernels compiled ahead of time.

``particlepred._aot_kernels`` is the kernels of ``particlepred/geometry/_kernels.py`` and
``particlepred/planning/_kernels.py`` compiled by ``numba.pycc`` (see ``particlepred/_aot.py``),
so that a fresh install's first prediction compiles nothing (about 5 s less cold start). The
module targets the architecture's baseline CPU, so it runs on any machine of that architecture
(:func:`particlepred._aot.build_cpu`). The
compilation runs in a child process; where it fails (no C compiler, an unusual platform) the
install goes on without the module, says why (pip shows it with ``pip install -v``), and the
kernels compile just in time on first use, as they did before. Everything else is declared in
setup.cfg.
"""

import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

ROOT = Path(__file__).resolve().parent
NAME = "particlepred._aot_kernels"

# run as ``python -c BUILD ROOT OUT``: the kernel modules imported from the source tree,
# compiled just in time and uncached (PARTICLEPRED_AOT_BUILD), then exported with their own
# signatures, plus the digest of the source they were built from
BUILD = r"""
import importlib, os, sys
sys.path.insert(0, sys.argv[1])
os.environ["PARTICLEPRED_AOT"] = "0"
os.environ["PARTICLEPRED_AOT_BUILD"] = "1"
from numba import types
from numba.pycc import CC
from particlepred import _aot

cc = CC("_aot_kernels")
cc.output_dir = sys.argv[2]
cc.verbose = False
cc.target_cpu = _aot.build_cpu()
for modname, names in _aot.EXPORTS.items():
    mod = importlib.import_module(modname)
    for name in names:
        kernel = getattr(mod, name)
        cc.export(name, kernel.nopython_signatures[0])(kernel.py_func)
scope = {}
exec("def _source_digest():\n    return %d\n" % _aot.source_digest(), scope)
cc.export("_source_digest", types.int64())(scope["_source_digest"])
cc.compile()
"""


class BuildKernels(build_ext):
    """build_ext that makes ``particlepred._aot_kernels`` with numba.pycc, and never fails the install."""

    def build_extension(self, ext):
        if ext.name != NAME:
            return super().build_extension(ext)
        target = Path(self.get_ext_fullpath(ext.name))
        target.unlink(missing_ok=True)  # a failed rebuild must not leave (or package) an older module
        with tempfile.TemporaryDirectory() as tmp:
            try:
                env = dict(os.environ, NUMBA_DISABLE_PERFORMANCE_WARNINGS="1", PYTHONWARNINGS="ignore")
                run = subprocess.run([sys.executable, "-c", BUILD, str(ROOT), tmp], capture_output=True, text=True,
                                     env=env, timeout=900)
                built = sorted(Path(tmp).glob("_aot_kernels*"))
                if run.returncode != 0 or not built:
                    lines = (run.stderr or run.stdout).strip().splitlines()
                    # the exception's own line, not what follows it (numba appends advice to some)
                    errs = [ln for ln in lines if re.match(r"^[\w.]+(Error|Exception)\b", ln)]
                    raise RuntimeError(f"exit status {run.returncode}: {(errs or lines or ['no output'])[-1]}")
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(built[0], target)
            except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
                print(f"particlepred: the numba kernels were not compiled ahead of time ({exc}); "
                      "they will compile just in time on first use", file=sys.stderr)


# optional: where the module could not be built, an editable install must not look for it to copy
setup(ext_modules=[Extension(NAME, sources=[], optional=True)], cmdclass={"build_ext": BuildKernels})
