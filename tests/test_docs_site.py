"""The documentation site builds, offline, with warnings as errors.

``sphinx-build -W --keep-going -b html docs OUT`` over the Markdown pages of ``docs/`` (myst-parser) and the API
reference that autodoc and napoleon generate from the docstrings. Any warning fails: a broken cross-reference
(``nitpicky``: every name of this project must resolve), a docstring that does not render, a page missing from
the navigation, a link to a heading that does not exist. The build runs in a fresh process into a temporary
folder, so nothing is left in the checkout.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.xdist_group("docs")  # one build per run, in one worker


def test_site_builds_without_warnings(tmp_path):
    out, doctrees = tmp_path / "html", tmp_path / "doctrees"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-E", "-b", "html",
                        "-d", str(doctrees), str(ROOT / "docs"), str(out)],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"the docs build failed or warned:\n{r.stderr[-6000:]}"
    for page in ("index", "getting-started", "model", "api/torchphong", "api/scene", "benchmarks/benchmark"):
        assert (out / f"{page}.html").is_file(), f"{page}.html was not built"
    # The reference is generated, not empty: the entry points have their own anchors.
    api = (out / "api" / "torchphong.html").read_text()
    assert 'id="torchphong.shade"' in api and 'id="torchphong.Lights"' in api

