"""Image losses for fitting: L2, L1 or Huber, in linear radiance or in sRGB.

The sRGB encoding is kornia's :func:`kornia.color.linear_rgb_to_rgb`, which already floors the base of its power
(finite gradients at 0) and does not clip values above 1, so highlights brighter than white still pull on the
fit. (:func:`torchphong.color.to_srgb` clamps to [0, 1] for display and would cut those gradients.)
"""

from __future__ import annotations

import torch.nn.functional as F
from kornia.color import linear_rgb_to_rgb
from torch import Tensor

__all__ = ["LOSSES", "pixel_loss"]

LOSSES = ("l2", "l1", "huber")


def pixel_loss(prediction: Tensor, target: Tensor, kind: str, *, srgb: bool = False, delta: float = 0.01) -> Tensor:
    """Per-element loss, ``(B, 3, H, W)``; the caller masks and averages it.

    Args:
        prediction, target: ``(B, 3, H, W)`` linear radiance.
        kind: ``"l2"`` (squared error), ``"l1"`` (absolute error) or ``"huber"`` (quadratic below ``delta``,
            linear above; as :func:`torch.nn.functional.huber_loss`).
        srgb: compare sRGB-encoded values instead of linear ones (closer to what a person sees).

    Example:
        >>> import torch
        >>> pixel_loss(torch.full((1, 3, 1, 1), 0.5), torch.zeros(1, 3, 1, 1), "l2").flatten()
        tensor([0.2500, 0.2500, 0.2500])
    """
    if srgb:
        prediction, target = linear_rgb_to_rgb(prediction), linear_rgb_to_rgb(target)
    if kind == "l2":
        return (prediction - target) ** 2
    if kind == "l1":
        return (prediction - target).abs()
    return F.huber_loss(prediction, target, reduction="none", delta=delta)
