"""Sphinx configuration of particlepred's API reference, built from the docstrings.

    pip install -e ".[docs]" && python -m sphinx -b html docs docs/_build/html

No network: no intersphinx, no remote theme. The Markdown pages beside this file (the
narrative documentation, read on GitHub) are not part of the Sphinx build.
"""

import os
import sys

sys.path.insert(0, os.path.abspath(".."))
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import particlepred  # noqa: E402

project = "particlepred"
author = "particlepred authors"
release = particlepred.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.autosummary",
]

source_suffix = {".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "*.md"]

# numpydoc-style docstrings
napoleon_numpy_docstring = True
napoleon_google_docstring = False
napoleon_use_rtype = False

# summary tables only: no stub pages generated into the source tree
autosummary_generate = False
autodoc_member_order = "bysource"
autodoc_typehints = "description"

html_theme = "alabaster"
html_static_path = []
