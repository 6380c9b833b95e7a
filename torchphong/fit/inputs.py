"""Checks of the inputs of the fits, before any work: shapes, options, masks and non-finite observations."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .._checks import check_shape, check_tensor
from ..shading import check_visibility_values

__all__ = ["check_choice", "check_observed", "check_mask", "check_visibility", "finite_weight", "check_steps"]

NAN_POLICIES = ("raise", "mask")


def check_choice(value: object, name: str, choices: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name}: expected one of {', '.join(repr(c) for c in choices)}, got {value!r}")
    return value


def check_steps(steps: object, name: str = "steps") -> None:
    if isinstance(steps, bool) or not isinstance(steps, int):
        raise TypeError(f"{name}: expected an int, got {type(steps).__name__}")
    if steps < 0:
        raise ValueError(f"{name}: expected >= 0, got {steps}")


def check_observed(observed: object, normal: object, position: object) -> tuple[int, int, int, int]:
    """``observed`` ``(B, 3, H, W)`` against the G-buffer ``(Bg, 3, H, W)`` with ``Bg`` 1 or ``B``.

    Returns ``(B, Bg, H, W)``.
    """
    check_tensor(observed, "observed")
    check_shape(observed, "observed", ["B", 3, "H", "W"])
    check_tensor(normal, "normal")
    check_shape(normal, "normal", ["B", 3, "H", "W"])
    check_tensor(position, "position")
    b, _, h, w = observed.shape
    bg, _, hg, wg = normal.shape
    if (hg, wg) != (h, w) or bg not in (1, b):
        raise ValueError(
            f"observed, normal: the images and the G-buffer must have the same shape: observed is "
            f"{tuple(observed.shape)}, normal is {tuple(normal.shape)} (expected ({b} or 1, 3, {h}, {w}))"
        )
    if tuple(position.shape) != tuple(normal.shape):
        raise ValueError(f"position: expected shape {tuple(normal.shape)} (that of normal), "
                         f"got {tuple(position.shape)}")
    if observed.dtype != normal.dtype or observed.device != normal.device:
        raise TypeError(f"observed: expected dtype {normal.dtype} on {normal.device} (those of normal), got "
                        f"{observed.dtype} on {observed.device}")
    return b, bg, h, w


def check_mask(mask: object, batch: int, height: int, width: int, device: torch.device) -> Tensor | None:
    """``(1 or B, 1, H, W)`` bool or 0/1 -> bool expanded to ``(B, 1, H, W)``."""
    if mask is None:
        return None
    if not isinstance(mask, Tensor):
        raise TypeError(f"mask: expected a torch.Tensor, got {type(mask).__name__}")
    if mask.dim() != 4 or mask.shape[1] != 1 or tuple(mask.shape[2:]) != (height, width) or \
            mask.shape[0] not in (1, batch):
        raise ValueError(f"mask: expected shape ({batch} or 1, 1, {height}, {width}), got {tuple(mask.shape)}")
    if mask.device != device:
        raise ValueError(f"mask: expected device {device}, got {mask.device}")
    return (mask != 0).expand(batch, 1, height, width)


def check_visibility(visibility: object, batch: int, num_lights: int, height: int, width: int, like: Tensor,
                     name: str = "visibility") -> Tensor | None:
    """``(1 or B, M, H, W)`` per-light visibility in [0, 1] against ``batch`` images lit by ``num_lights`` lights,
    in the dtype and on the device of ``like`` (the G-buffer); returned as given (not detached, not copied).

    Raises:
        TypeError: not a floating point tensor, or another dtype than ``like``'s.
        ValueError: another shape or device, or values outside [0, 1] (NaN included).
    """
    if visibility is None:
        return None
    check_tensor(visibility, name)
    shape = (batch, num_lights, height, width)
    if visibility.dim() != 4 or tuple(visibility.shape[1:]) != shape[1:] or visibility.shape[0] not in (1, batch):
        first = f"{batch} or 1" if batch > 1 else "1"
        raise ValueError(f"{name}: expected shape ({first}, {num_lights}, {height}, {width}) (batch of the images "
                         f"or 1, one channel per light, the images' H and W), got {tuple(visibility.shape)}")
    if visibility.device != like.device:
        raise ValueError(f"{name}: expected device {like.device}, got {visibility.device}")
    if visibility.dtype != like.dtype:
        raise TypeError(f"{name}: expected dtype {like.dtype} (that of the G-buffer), got {visibility.dtype}")
    check_visibility_values(visibility)
    return visibility


def finite_weight(observed: Tensor, valid: Tensor, nan_policy: str, name: str = "observed") -> Tensor:
    """``valid`` without the pixels whose observation is NaN or Inf in any channel; raises unless asked to mask.

    ``observed`` ``(N, C, H, W)``, ``valid`` ``(N, 1, H, W)`` bool.
    """
    finite = torch.isfinite(observed).all(1, keepdim=True)
    bad = int((valid & ~finite).sum())
    if bad and nan_policy == "raise":
        raise ValueError(
            f"{name}: {bad} pixel(s) to fit hold NaN or Inf; pass nan_policy='mask' to leave them out "
            f"(or exclude them with mask)"
        )
    return valid & finite
