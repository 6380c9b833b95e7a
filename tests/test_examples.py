"""The examples' figures say what they show: every panel titled, colour-mapped panels with a colour bar and its
unit, the scale on the figure itself.

Each example runs in-process at a small size, with ``Figure.savefig`` wrapped to keep the figures it writes.
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _run_example(name: str, args: list[str], monkeypatch, tmp_path) -> dict[str, object]:
    """Run ``examples/<name>`` as ``__main__``; the figures it saved, by file name."""
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    saved = {}
    original = Figure.savefig

    def savefig(self, path, *a, **k):
        saved[Path(path).name] = self
        return original(self, path, *a, **k)

    monkeypatch.setattr(Figure, "savefig", savefig)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", [name, *args])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny images: more threads only wait for each other, on a busy machine for long
    try:
        runpy.run_path(str(ROOT / "examples" / name), run_name="__main__")
    finally:
        torch.set_num_threads(threads)
    return saved


def test_photometric_stereo_figures(monkeypatch, tmp_path):
    args = ["--size", "24", "--lights", "4", "--out", "n.png", "--error-out", "e.png", "--trust-out", "t.png"]
    figures = _run_example("photometric_stereo.py", args, monkeypatch, tmp_path)
    assert set(figures) == {"n.png", "e.png", "t.png"}
    assert all((tmp_path / name).stat().st_size > 0 for name in figures)
    for name, fig in figures.items():
        panels = [ax for ax in fig.axes if ax.images and ax.get_label() != "<colorbar>"]
        assert len(panels) == {"n.png": 3, "e.png": 2, "t.png": 2}[name], name
        assert all(ax.get_title().strip() for ax in panels), f"{name}: a panel without a title"
        assert "background" in fig.get_suptitle(), f"{name}: the figure does not say what the background is"
    error = figures["e.png"]
    bars = [ax for ax in error.axes if ax.get_label() == "<colorbar>"]
    assert len(bars) == 1 and "degrees" in bars[0].get_ylabel(), "the error figure needs a colour bar in degrees"
    # The scale is on the figure, not only in --help: the bar ends at 5 degrees and the title says so.
    assert [im.get_clim() for ax in error.axes if ax.images for im in ax.images][:2] == [(0.0, 5.0)] * 2
    # The report's picture names every class in its legend, and its uncertainty map has a bar in degrees.
    trust = figures["t.png"]
    legend = [t.get_text() for t in trust.axes[0].get_legend().get_texts()]
    assert {"trusted", "ambiguous", "misfit", "unsolved (< 3 lit)"} <= set(legend), legend
    assert any(ax.get_label() == "<colorbar>" and "degrees" in ax.get_ylabel() for ax in trust.axes)
    assert "5 degrees" in error.get_suptitle()
    assert all("mean error" in ax.get_title() for ax in error.axes if ax.images and ax not in bars)
