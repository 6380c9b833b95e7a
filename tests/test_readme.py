"""Every Python block of README.md and of every page of docs/ (subfolders included) runs as pasted, and what the
blocks and the text say they print is what they print.

Each block runs in its own subprocess, in an empty temporary working folder (so a block must make every file it
reads, as it would in a reader's fresh folder), with the worktree's package first on the path. A block that
cannot run as pasted is marked on the line before its fence with ``<!-- not run: REASON -->``; the reason is
required. Cheap shell blocks are covered by the CLI tests (``tests/test_cli.py``, ``tests/test_render_cli.py``,
``tests/test_deploy.py``).

Printed figures: a comment on a line of a block that says ``prints "TEXT"`` states what the block prints. Some
stretch of its output must read TEXT, with each number within a factor of 2 of the one printed in its place
(0 only as 0), every other character the same. The factor lets float32 rounding errors differ between CPUs
and libraries and still catches a figure of the wrong order. The parity figures of the "Deploying" table of
``docs/onnx.md`` are checked the same way against what ``torchphong check`` prints for the files
``torchphong export`` writes.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted(p for p in (ROOT / "docs").rglob("*.md") if "_build" not in p.parts)]
DEPLOYING = ROOT / "docs" / "onnx.md"  # the page with the "Deploying" table
NUMBER = r"(?<![\w.])[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
NOT_RUN = re.compile(r"<!--\s*not run:(.*?)-->")
PRINTS = re.compile(r'#.*?\bprints\s+"([^"]+)"')


def python_blocks() -> list[tuple[str, str, str | None]]:
    """``(id, code, not-run reason or None)`` of every ```python block in :data:`DOCS`."""
    blocks = []
    for doc in DOCS:
        text = doc.read_text()
        for m in re.finditer(r"^```python\n(.*?)^```", text, flags=re.S | re.M):
            before = text[: m.start()].rstrip("\n").rsplit("\n", 1)[-1]
            marker = NOT_RUN.search(before)
            line = text[: m.start()].count("\n") + 2
            blocks.append((f"{doc.relative_to(ROOT)}:{line}", m.group(1), marker.group(1).strip() if marker else None))
    return blocks


def close(stated: float, printed: float) -> bool:
    """The tolerance of the module docstring: within a factor of 2, and 0 only as 0."""
    return stated == printed or (stated * printed > 0 and 0.5 <= printed / stated <= 2.0)


def printed(expected: str, output: str) -> bool:
    """Whether ``output`` holds ``expected``'s text with its numbers within :func:`close` of the printed ones."""
    parts = re.split(f"({NUMBER})", expected)
    pattern = "".join(re.escape(p) if i % 2 == 0 else f"({NUMBER})" for i, p in enumerate(parts))
    stated = [float(p) for p in parts[1::2]]
    return any(all(close(s, float(g)) for s, g in zip(stated, m.groups())) for m in re.finditer(pattern, output))


BLOCKS = python_blocks()


def test_blocks_found():
    assert any(b[0].startswith("README.md") for b in BLOCKS), "the README's quickstart block was not found"
    pages = {b[0].rsplit(":", 1)[0] for b in BLOCKS}
    for page in ("getting-started", "training", "onnx", "fitting", "shadows", "meshes"):
        assert f"docs/{page}.md" in pages, f"docs/{page}.md has no python block"


def test_not_run_markers_give_a_reason():
    assert all(reason is None or reason for _, _, reason in BLOCKS), "a <!-- not run: --> marker without a reason"


def test_set_up():
    """"Set up" gives the CPU-torch hint before its two commands (read top to bottom, the first command would
    otherwise pull the CUDA build), and ``.ci/run`` runs the second, the test command, exactly as written."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Set up\n"):]
    section = section[: section.index("\n## ")]
    commands = re.findall(r"^```bash\n(.*?)^```", section, flags=re.S | re.M)
    assert len(commands) == 2 and all(c.count("\n") == 1 for c in commands), commands
    assert section.index("download.pytorch.org/whl/cpu") < section.index("```bash"), "the CPU-torch hint comes later"
    assert (ROOT / ".ci" / "run").read_text().rstrip("\n").rsplit("\n", 1)[-1] == commands[1].strip()


def test_printed_rule():
    # The block that printed 4.9e-6 beside the text "about 1e-7": the rule tells them apart.
    assert printed("4.9e-06", "tensor(4.8876e-06)")
    assert not printed("1e-07", "tensor(4.8876e-06)")
    assert printed("max abs err 1.67e-06, max rel err", "PASS: 8/8; max abs err 1.67e-06, max rel err 3.04e-06")
    assert not printed("max abs err 1.67e-06", "max rel err 1.67e-06")
    assert not printed("0 float16", "1e-05 float16") and printed("0 float16", "0.00e+00 float16")
    assert not printed("2.5", "12.5") and not printed("-3", "3")


@pytest.mark.parametrize("block,reason", [(b, r) for _, b, r in BLOCKS], ids=[i for i, _, _ in BLOCKS])
def test_block_runs(block, reason, tmp_path):
    if reason is not None:
        pytest.skip(f"marked not run: {reason}")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    r = subprocess.run([sys.executable, "-c", block], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, f"block failed:\n{block}\n--- stderr ---\n{r.stderr[-3000:]}"
    for expected in PRINTS.findall(block):
        assert printed(expected, r.stdout), f"the block says it prints {expected!r}; it printed:\n{r.stdout[-3000:]}"
    for png in tmp_path.glob("*.png"):
        from PIL import Image

        with Image.open(png) as im:
            lo, hi = im.convert("L").getextrema()
        assert hi > lo, f"{png.name} is one flat colour"


def _deploying_row(runtime: str) -> tuple[str, str]:
    """The float32 and float16 parity figures of a row of the "Deploying" table (``docs/onnx.md``)."""
    row = re.search(rf"^\| {runtime}[^|]*\| `torchphong check phong\.onnx[^|]*` \| ({NUMBER}) float32, "
                    rf"({NUMBER}) float16 \|", DEPLOYING.read_text(), flags=re.M)
    assert row, f"the Deploying table's {runtime} row was not found"
    return row.group(1), row.group(2)


def test_parity_mentions_agree():
    """Every max abs error the docs state for the float32 graph, and every parity cell of the "Deploying" table, is
    the Python row's figure for its dtype: the same number, rounded to the digits shown (within 5%)."""
    f32, f16 = (float(v) for v in _deploying_row("Python onnxruntime"))
    for runtime in ("onnxruntime-node", "onnxruntime-web"):
        row = [float(v) for v in _deploying_row(runtime)]
        assert row[1] == f16 and abs(row[0] - f32) <= 0.05 * f32, f"{runtime}: {row}, Python: {f32}, {f16}"
    for doc in DOCS:
        for m in re.finditer(rf"max\s+abs\s+err(?:or)?\s+(?:of\s+)?\(?({NUMBER})", doc.read_text()):
            assert abs(float(m.group(1)) - f32) <= 0.05 * f32, (
                f"{doc.name}: max abs error {m.group(1)} where the Deploying table says {f32:g}")


def test_deploying_parity_figures(tmp_path, capsys):
    """The Python row of the "Deploying" table states what ``torchphong check`` prints for ``torchphong export``'s
    float32 and float16 files (the node and web rows are measured by the same command with ``--runtime``)."""
    pytest.importorskip("onnxruntime")
    from torchphong.cli import main

    for stated, extra in zip(_deploying_row("Python onnxruntime"), ([], ["--dtype", "float16"])):
        path = tmp_path / ("phong.onnx" if not extra else "phong-f16.onnx")
        assert main(["export", str(path), *extra]) == 0
        capsys.readouterr()
        assert main(["check", str(path)]) == 0
        out = capsys.readouterr().out
        assert printed(f"max abs err {stated}", out), (
            f"docs/onnx.md: {stated} {extra}; torchphong check printed:\n{out}")
