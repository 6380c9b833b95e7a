"""Colour output: linear radiance to display sRGB (through kornia), exposure, clamping, and PNG files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from kornia.color import linear_rgb_to_rgb, rgb_to_linear_rgb
from PIL import Image, ImageDraw
from torch import Tensor

from ._checks import check_shape, check_tensor

__all__ = ["to_srgb", "from_srgb", "to_uint8", "image_grid", "difference_image", "colormap", "annotate_grid",
           "save_png", "load_png"]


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


# Control points of a perceptually ordered dark-to-bright colour map (sampled from matplotlib's "inferno"), so that
# small differences stay visible against black and the order of values reads without a legend.
_INFERNO = torch.tensor([[0.001, 0.000, 0.014], [0.258, 0.039, 0.406], [0.578, 0.148, 0.404],
                         [0.865, 0.317, 0.226], [0.988, 0.645, 0.040], [0.988, 0.998, 0.645]])


def colormap(values: Tensor) -> Tensor:
    """Map ``(B, 1, H, W)`` values in ``[0, 1]`` (clamped) to ``(B, 3, H, W)`` display colours, dark to bright.

    Args:
        values: e.g. a difference image's one channel.

    Returns:
        Display (sRGB) values in ``[0, 1]``, piecewise linear through an "inferno"-like colour map.

    Example:
        >>> colormap(torch.tensor([0.0, 1.0]).view(1, 1, 1, 2))[0, :, 0, 1]
        tensor([0.9880, 0.9980, 0.6450])
    """
    check_tensor(values, "values")
    check_shape(values, "values", ["B", 1, "H", "W"])
    stops = _INFERNO.to(device=values.device, dtype=torch.float32)
    x = values.float().clamp(0, 1)[:, 0] * (len(stops) - 1)
    i = x.floor().long().clamp(max=len(stops) - 2)
    t = (x - i)[..., None]
    return (stops[i] * (1 - t) + stops[i + 1] * t).permute(0, 3, 1, 2).to(values.dtype)


def annotate_grid(grid: Tensor, labels: list[str], panel_width: int, *, pad: int = 2,
                  scale: tuple[float, float] | None = None) -> Tensor:
    """Add a row of column labels above an :func:`image_grid`, and a colour bar of :func:`colormap` below it.

    Args:
        grid: ``(3, H, W)`` display values, columns ``panel_width`` wide with ``pad`` pixels between.
        labels: one per column, drawn with Pillow's default font.
        panel_width: width of one column.
        pad: the grid's padding.
        scale: ``(low, high)``: the values the colour map's ends stand for, written at the bar's ends under the
            last column; ``None``: no bar.

    Returns:
        ``(3, H', W)``, the grid with a label strip on top (and the bar strip at the bottom).

    Example:
        >>> out = annotate_grid(torch.zeros(3, 20, 42), ["a", "b"], panel_width=20, scale=(0.0, 0.25))
        >>> out.shape[0], out.shape[2], out.shape[1] > 20
        (3, 42, True)
    """
    check_shape(grid, "grid", [3, "H", "W"])
    _, h, w = grid.shape
    strip = 14
    top = Image.new("RGB", (w, strip), (255, 255, 255))
    draw = ImageDraw.Draw(top)
    for c, text in enumerate(labels):
        draw.text((c * (panel_width + pad) + 2, 2), text, fill=(0, 0, 0))
    rows = [torch.from_numpy(np.asarray(top, dtype=np.float32) / 255).permute(2, 0, 1), grid.float().cpu()]
    if scale is not None:
        x0 = (len(labels) - 1) * (panel_width + pad)
        bar = Image.new("RGB", (w, 2 * strip), (255, 255, 255))
        ramp = colormap(torch.linspace(0, 1, panel_width).view(1, 1, 1, -1))[0]
        ramp = (ramp.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
        bar.paste(Image.fromarray(np.repeat(ramp, strip // 2, axis=0)), (x0, 1))
        draw = ImageDraw.Draw(bar)
        draw.text((x0, strip // 2 + 2), f"{scale[0]:.3g}", fill=(0, 0, 0))
        high = f"{scale[1]:.3g}"
        draw.text((x0 + panel_width - 6 * len(high) - 1, strip // 2 + 2), high, fill=(0, 0, 0))
        draw.text((2, strip // 2 + 2), "colour bar: |difference| in sRGB", fill=(0, 0, 0))
        rows.append(torch.from_numpy(np.asarray(bar, dtype=np.float32) / 255).permute(2, 0, 1))
    return torch.cat(rows, dim=1).to(device=grid.device, dtype=grid.dtype)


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
