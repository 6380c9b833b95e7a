"""Every Python block of the README runs as written, pasted into a fresh interpreter.

Each block runs in its own subprocess, in a temporary working folder holding the files blocks name (a
``bunny.obj``, made with trimesh), with the worktree's package first on the path. Cheap shell blocks are
covered by the CLI tests (``tests/test_cli.py``, ``tests/test_render_cli.py``, ``tests/test_deploy.py``).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def python_blocks() -> list[tuple[int, str]]:
    """The README's ```python blocks with the line each starts on."""
    text = README.read_text()
    blocks = []
    for m in re.finditer(r"^```python\n(.*?)^```", text, flags=re.S | re.M):
        blocks.append((text[: m.start()].count("\n") + 2, m.group(1)))
    return blocks


BLOCKS = python_blocks()


def test_blocks_found():
    assert len(BLOCKS) >= 4


@pytest.mark.parametrize("block", [b for _, b in BLOCKS], ids=[f"line-{line}" for line, _ in BLOCKS])
def test_block_runs(block, tmp_path):
    # Mesh files a block names: a small sphere stands in for the bunny.
    trimesh.creation.icosphere(subdivisions=2, radius=0.6).apply_translation((0.0, 0.1, 0.0)).export(
        tmp_path / "bunny.obj")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    r = subprocess.run([sys.executable, "-c", block], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, f"README block failed:\n{block}\n--- stderr ---\n{r.stderr[-3000:]}"
    for png in tmp_path.glob("*.png"):
        from PIL import Image

        with Image.open(png) as im:
            lo, hi = im.convert("L").getextrema()
        assert hi > lo, f"{png.name} is one flat colour"
