"""The per-pixel trust picture of a :class:`~torchphong.fit.NormalFit`: which recovered normals to rely on.

Two panels: each pixel's class (trusted, not trusted, ambiguous, misfit, unsolved: see
:class:`~torchphong.fit.NormalFit`) with a legend naming every class (below the panel, where it covers no pixel),
and the angular standard deviation in degrees (the larger of ``angle_sigma`` and ``profile_sigma``) with its colour
bar. The background is white and the
title says so. Drawn with matplotlib (the ``[fit]`` extra); ``torchphong normals`` and
``examples/photometric_stereo.py`` write it.

Example:
    >>> import os, tempfile
    >>> import torch
    >>> import torchphong as tp
    >>> from torchphong.synthetic import sphere_gbuffer
    >>> g = sphere_gbuffer(24, 24)
    >>> dirs = torch.tensor([[[0.5, 0.0, 1.0], [-0.5, 0.3, 1.0], [0.0, -0.6, 1.0], [0.2, 0.5, 1.0]]])
    >>> lights = tp.Lights.directional(dirs, torch.ones(1, 4, 3), torch.zeros(1, 4, 3))
    >>> view = torch.tensor([[0.0, 0.0, 1.0]])
    >>> images = torch.stack([tp.shade(g.normal, g.position, None, tp.Lights.directional(
    ...     dirs[:, k:k + 1], torch.ones(1, 1, 3), torch.zeros(1, 1, 3)), tp.Material(0.0, 0.6, 0.0, 1.0),
    ...     view_direction=view, mask=g.mask) for k in range(4)], 1)
    >>> fit = tp.fit.recover_normals(images, lights, view, mask=g.mask, steps=0, progress=False)
    >>> path = save_trust_picture(fit, g.mask, os.path.join(tempfile.mkdtemp(), "trust.png"))
    >>> path.stat().st_size > 0
    True
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
from torch import Tensor

from .normal_recovery import NormalFit

__all__ = ["CLASSES", "trust_classes", "trust_figure", "save_trust_picture", "panel_row"]

# The classes of the picture, in the order a pixel is sorted into them (a later one wins), with their colours.
CLASSES = (("unsolved (< 3 lit)", (0.55, 0.55, 0.55)), ("misfit", (0.85, 0.2, 0.15)),
           ("ambiguous", (0.95, 0.7, 0.1)), ("not trusted", (0.35, 0.45, 0.85)), ("trusted", (0.2, 0.7, 0.3)))


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise OSError("the trust picture needs matplotlib, the [fit] extra: pip install 'torchphong[fit]'") from None
    if "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")  # files only: no window, and no display needed; a caller's own choice stands
    import matplotlib.pyplot as plt

    return plt


def trust_classes(fit: NormalFit, mask: Tensor, view: int = 0) -> np.ndarray:
    """``(H, W)`` int: each pixel's index into :data:`CLASSES` for view ``view`` (-1 outside ``mask``).

    Example:
        >>> import torch
        >>> from types import SimpleNamespace
        >>> m = torch.tensor([[[[True, True, True, False]]]])
        >>> f = SimpleNamespace(solved=torch.tensor([[[[False, True, True, False]]]]),
        ...                     ambiguous=torch.tensor([[[[False, True, False, False]]]]),
        ...                     misfit=torch.zeros(1, 1, 1, 4, dtype=torch.bool),
        ...                     trusted=torch.tensor([[[[False, False, True, False]]]]))
        >>> trust_classes(f, m).tolist()
        [[0, 2, 4, -1]]
    """
    inside = mask[view, 0].cpu().numpy().astype(bool)
    solved = fit.solved[view, 0].cpu().numpy()
    classes = np.full(inside.shape, -1)
    classes[inside & ~solved] = 0
    classes[solved] = 3
    classes[solved & fit.ambiguous[view, 0].cpu().numpy()] = 2
    classes[solved & fit.misfit[view, 0].cpu().numpy()] = 1
    classes[fit.trusted[view, 0].cpu().numpy()] = 4
    return classes


def panel_row(plt: Any, panels: int, size: int, bar: bool = False):
    """A figure with a row of ``panels`` square panels of at least 256 pixels, no ticks: ``(fig, axes)``."""
    side = max(size, 256) / 100
    fig, axes = plt.subplots(1, panels, figsize=(panels * side + (1.2 if bar else 0.2), side + 0.9), dpi=100,
                             squeeze=False, layout="constrained")
    for ax in axes[0]:
        ax.set_xticks([])
        ax.set_yticks([])
    return fig, axes[0]


def trust_figure(fit: NormalFit, mask: Tensor, *, view: int = 0, plt: Any = None):
    """The matplotlib figure of the per-pixel report of view ``view`` (see the module docstring).

    Args:
        fit: from :func:`~torchphong.fit.recover_normals`.
        mask: ``(B, 1, H, W)`` bool, the pixels that were to be solved (the others are background).
        view: which view of the batch.
        plt: ``matplotlib.pyplot``; default imported here (the Agg backend when none is set).

    Raises:
        OSError: matplotlib is not installed.
    """
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    plt = plt or _pyplot()
    classes = trust_classes(fit, mask, view)
    solved = fit.solved[view, 0].cpu().numpy()
    fig, axes = panel_row(plt, 2, max(classes.shape), bar=True)
    fig.set_figheight(fig.get_figheight() + 0.5)  # room for the legend below the first panel
    cmap = ListedColormap([c for _, c in CLASSES]).with_extremes(bad=(1.0, 1.0, 1.0))
    axes[0].imshow(np.ma.masked_where(classes < 0, classes), cmap=cmap, vmin=-0.5, vmax=len(CLASSES) - 0.5,
                   interpolation="nearest")
    trusted = int(fit.trusted[view].sum())
    # Titles on two lines, so that neither runs into the other panel's; the legend below the panel, outside the
    # picture, so that it covers no pixel.
    axes[0].set_title(f"per-pixel report:\n{trusted} trusted of {int(solved.sum())} solved", fontsize=9)
    axes[0].legend(handles=[Patch(color=c, label=n) for n, c in CLASSES], loc="upper center",
                   bbox_to_anchor=(0.5, -0.02), ncol=3, fontsize=7, frameon=False, handlelength=1.2,
                   columnspacing=1.0)
    sigma = fit.angle_sigma[view, 0].cpu().double().numpy()
    if fit.profile_sigma is not None:
        sigma = np.maximum(sigma, fit.profile_sigma[view, 0].cpu().double().numpy())
    # The top of the scale: the 95th percentile, so that a few hopeless pixels do not wash out the rest.
    top = max(2.0, float(np.nanpercentile(sigma[solved], 95))) if solved.any() else 2.0
    if not np.isfinite(top):
        top = 2.0
    shown = axes[1].imshow(np.ma.masked_where(~solved, sigma), cmap=plt.get_cmap("viridis").with_extremes(
        bad=(1.0, 1.0, 1.0)), vmin=0.0, vmax=top, interpolation="nearest")
    axes[1].set_title("angular standard deviation\n(angle_sigma, profile_sigma)", fontsize=9)
    bar = fig.colorbar(shown, ax=list(axes), fraction=0.04, pad=0.02, extend="max")
    bar.set_label("degrees", fontsize=9)
    bar.ax.tick_params(labelsize=7)
    fig.suptitle(f"which normals to rely on (noise {fit.noise:.2g} per value); white: background", fontsize=9)
    return fig


def save_trust_picture(fit: NormalFit, mask: Tensor, path: str | os.PathLike, *, view: int = 0) -> Path:
    """Write :func:`trust_figure` to ``path`` (PNG, or any format matplotlib infers from the name).

    Returns:
        The path written.
    """
    plt = _pyplot()
    fig = trust_figure(fit, mask, view=view, plt=plt)
    fig.savefig(path)
    plt.close(fig)
    return Path(path)
