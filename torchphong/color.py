"""Colour output: linear radiance to display sRGB (through kornia), exposure, clamping, and PNG files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from kornia.color import linear_rgb_to_rgb, rgb_to_linear_rgb
from PIL import Image
from torch import Tensor

from ._checks import check_shape, check_tensor

__all__ = ["to_srgb", "from_srgb", "to_uint8", "image_grid", "difference_image", "save_png", "load_png"]


def to_srgb(image: Tensor, exposure: float = 1.0) -> Tensor:
    """Linear radiance ``(B, 3, H, W)`` to sRGB in ``[0, 1]``: scale by ``exposure``, clamp, encode.

    The encoding is kornia's :func:`kornia.color.linear_rgb_to_rgb` (the sRGB transfer function).

    Example:
        >>> to_srgb(torch.tensor([0.0, 0.18, 1.0, 4.0]).view(1, 1, 2, 2).expand(1, 3, 2, 2))[0, 0]
        tensor([[0.0000, 0.4614],
                [1.0000, 1.0000]])
    """
    check_tensor(image, "image")
    check_shape(image, "image", ["B", 3, "H", "W"])
    _check_exposure(exposure)
    return linear_rgb_to_rgb((image * exposure).clamp(0.0, 1.0))


def _check_exposure(exposure: float) -> None:
    if isinstance(exposure, bool) or not isinstance(exposure, (int, float)) or not (
            math.isfinite(exposure) and exposure > 0):
        raise ValueError(f"exposure: expected a positive finite number, got {exposure!r}")


def from_srgb(image: Tensor) -> Tensor:
    """sRGB-encoded ``(B, 3, H, W)`` in ``[0, 1]`` to linear values (kornia's :func:`~kornia.color.rgb_to_linear_rgb`).

    The inverse of :func:`to_srgb` on ``[0, 1]``: use it for photographs or textures before comparing them with
    shaded (linear) images.

    Example:
        >>> from_srgb(torch.tensor([0.0, 0.5, 1.0]).view(1, 1, 1, 3).expand(1, 3, 1, 3))[0, 0]
        tensor([[0.0000, 0.2140, 1.0000]])
    """
    check_tensor(image, "image")
    check_shape(image, "image", ["B", 3, "H", "W"])
    return rgb_to_linear_rgb(image)


def difference_image(a: Tensor, b: Tensor, gain: float = 1.0) -> Tensor:
    """A grey ``(B, 3, H, W)`` picture of ``gain * max_c |a - b|`` (the largest channel difference), clamped to 1.

    Example:
        >>> a = torch.zeros(1, 3, 1, 2)
        >>> difference_image(a, a + torch.tensor([0.1, 0.0, 0.0]).view(1, 3, 1, 1), gain=4.0)[0, :, 0, 0]
        tensor([0.4000, 0.4000, 0.4000])
    """
    check_tensor(a, "a")
    check_shape(a, "a", ["B", 3, "H", "W"])
    check_tensor(b, "b")
    if b.shape != a.shape:
        raise ValueError(f"b: expected shape {tuple(a.shape)} (the shape of a), got {tuple(b.shape)}")
    if not (math.isfinite(gain) and gain > 0):
        raise ValueError(f"gain: expected a positive finite number, got {gain!r}")
    return ((a - b).abs().amax(dim=1, keepdim=True) * gain).clamp(0.0, 1.0).expand(-1, 3, -1, -1)


def to_uint8(image: Tensor) -> np.ndarray:
    """``(3, H, W)`` values in ``[0, 1]`` to an ``(H, W, 3)`` uint8 array (rounded)."""
    check_shape(image, "image", [3, "H", "W"])
    return (image.detach().float().clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(1, 2, 0).cpu().numpy()


def image_grid(images: Tensor, columns: int | None = None, pad: int = 2) -> Tensor:
    """Tile a batch ``(B, 3, H, W)`` into one ``(3, H', W')`` image, row-major, with ``pad`` pixels between."""
    check_shape(images, "images", ["B", 3, "H", "W"])
    b, _, h, w = images.shape
    cols = columns or min(b, math.ceil(math.sqrt(b)))
    rows = math.ceil(b / cols)
    out = images.new_zeros(3, rows * h + (rows - 1) * pad, cols * w + (cols - 1) * pad)
    for i in range(b):
        r, c = divmod(i, cols)
        out[:, r * (h + pad): r * (h + pad) + h, c * (w + pad): c * (w + pad) + w] = images[i]
    return out


def save_png(image: Tensor, path: str | Path, *, exposure: float = 1.0, linear: bool = True,
             columns: int | None = None) -> Path:
    """Write ``(3, H, W)`` or ``(B, 3, H, W)`` (a grid) to a PNG file.

    Args:
        image: linear radiance (``linear=True``, encoded with :func:`to_srgb`) or display values in [0, 1].
        path: the file to write; its folder must exist.
        exposure: multiplies linear radiance before encoding.
        columns: grid columns for a batch.

    Returns:
        The path written.
    """
    check_tensor(image, "image")
    batch = image if image.dim() == 4 else image.unsqueeze(0)
    check_shape(batch, "image", ["B", 3, "H", "W"])
    _check_exposure(exposure)
    batch = to_srgb(batch.detach().float(), exposure) if linear else batch.detach().float().clamp(0, 1)
    path = Path(path)
    if not path.parent.exists():
        raise ValueError(f"path: folder {str(path.parent)!r} does not exist")
    Image.fromarray(to_uint8(image_grid(batch, columns) if batch.shape[0] > 1 else batch[0])).save(path)
    return path


def load_png(path: str | Path, *, linear: bool = True, dtype: torch.dtype = torch.float32) -> Tensor:
    """Read an image file (PNG or anything Pillow opens) as ``(1, 3, H, W)``.

    Args:
        path: the file.
        linear: decode sRGB to linear values with :func:`from_srgb` (as :func:`save_png` encodes them);
            ``False`` returns the stored values in ``[0, 1]``.

    Raises:
        ValueError: the file does not exist or Pillow cannot read it.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path: image file {str(path)!r} does not exist")
    try:
        with Image.open(path) as im:
            array = np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
    except OSError as exc:
        raise ValueError(f"path: Pillow cannot read {str(path)!r}: {exc}") from exc
    image = torch.from_numpy(array).permute(2, 0, 1)[None].to(dtype)
    return from_srgb(image) if linear else image
