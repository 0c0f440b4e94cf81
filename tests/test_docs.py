"""The documentation holds together: every relative link resolves, and the API reference builds.

The docstring examples themselves run under ``--doctest-modules`` (setup.cfg), not here.
"""

import os
import re
import subprocess
import sys
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

_FENCE = re.compile(r"^```.*?^```", re.S | re.M)
_CODE = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _prose(text):
    """The page without its code blocks and code spans (whose brackets are not links)."""
    return _CODE.sub("", _FENCE.sub("", text))


def _anchors(path):
    """GitHub's heading anchors of a Markdown page: lower case, punctuation dropped, spaces to
    hyphens, a repeated heading numbered -1, -2, ..."""
    seen, out = {}, set()
    for line in _FENCE.sub("", path.read_text()).splitlines():
        m = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        slug = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def _links(path):
    return [t for t in _LINK.findall(_prose(path.read_text()))
            if not re.match(r"[a-z][a-z0-9+.-]*:", t)]  # http:, https:, mailto: ...


def test_there_are_pages_with_links():
    assert len(PAGES) > 1
    assert _links(ROOT / "README.md")


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_every_relative_link_and_image_resolves(page):
    bad = []
    for target in _links(page):
        file_part, _, anchor = target.partition("#")
        dest = (page.parent / unquote(file_part)).resolve() if file_part else page
        if not dest.exists():
            bad.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and unquote(anchor).lower() not in _anchors(dest):
            bad.append(f"{target}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    assert not bad, f"{page.relative_to(ROOT)}: " + "; ".join(bad)


def test_the_readme_keeps_the_ci_s_test_command():
    """``.ci/run`` runs exactly the README's test command."""
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci in (ROOT / "README.md").read_text()


def test_the_api_reference_builds(tmp_path):
    pytest.importorskip("sphinx", reason="the API reference needs the docs extra: pip install -e \".[docs]\"")
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    run = subprocess.run([sys.executable, "-m", "sphinx", "-b", "html", "-E", "-q",
                          str(ROOT / "docs"), str(tmp_path / "html")],
                         capture_output=True, text=True, env=env, timeout=600)
    assert run.returncode == 0, run.stderr[-4000:]
    api = (tmp_path / "html" / "api.html").read_text()
    for name in ["PredictionFilter", "StepResult", "Observation", "RegimePosterior", "FixedRatio",
                 "Recorder", "CostModel", "CVAEPredictor", "RouteSet", "ParticlepredError",
                 "DataError", "MapError"]:
        assert f'id="particlepred.{name}"' in api, name
    for module in ["adapters.stonesoup", "viz", "io", "geometry", "scenes", "learning", "planning",
                   "smc", "evaluation"]:
        assert f'id="module-particlepred.{module}"' in api, module
