r"""Image files in and out, as the linear ``(1, 3, H, W)`` radiance the shading and the fits work in.

How a file is decoded depends on what it stores, not on its name:

- 8-bit PNG, JPEG and the other 8-bit formats Pillow reads: display (sRGB) values, decoded to linear with
  kornia's :func:`kornia.color.rgb_to_linear_rgb` (what cameras and :func:`torchphong.color.save_png` write);
- 16-bit PNG: linear values ``v / 65535`` (read with ``pypng``: Pillow truncates 16-bit RGB PNGs to 8 bits);
- OpenEXR (``.exr``): linear float values as stored (the ``OpenEXR`` package, the ``[exr]`` extra).

Grey images are broadcast to 3 channels. An alpha channel is dropped: which pixels count is the G-buffer's mask
(or the command's threshold), not the file's transparency. Other high-depth images (16-bit TIFF, float TIFF) are
refused rather than read truncated.

:func:`write_png16` and :func:`write_exr` write linear images losslessly enough to fit from (1/65535 steps, or
float32), for instance synthetic observations.

Example:
    >>> import os, tempfile, torch
    >>> path = write_png16(torch.tensor([0.0, 0.25, 1.0]).view(1, 3, 1, 1).expand(1, 3, 2, 2),
    ...                    os.path.join(tempfile.mkdtemp(), "linear.png"))
    >>> image_encoding(path)
    '16-bit linear'
    >>> read_image(path)[0, :, 0, 0]
    tensor([0.0000, 0.2500, 1.0000])
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from kornia.color import rgb_to_linear_rgb
from torch import Tensor

from ._checks import check_shape, check_tensor

__all__ = ["read_image", "image_encoding", "write_png16", "write_exr", "saturated", "ENCODINGS"]

# What image_encoding returns, and how read_image decodes each.
ENCODINGS = {"8-bit sRGB": "sRGB, decoded to linear (kornia rgb_to_linear_rgb)",
             "16-bit linear": "linear, v / 65535",
             "float linear": "linear, as stored (OpenEXR)"}

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_EXR_MAGIC = b"\x76\x2f\x31\x01"
# Pillow modes that hold 8 bits per channel (or fewer): decoded as sRGB.
_EIGHT_BIT_MODES = {"1", "L", "P", "RGB", "RGBA", "LA", "PA", "CMYK", "YCbCr", "La", "RGBa", "RGBX"}


def _kind(path: Path) -> str:
    """``"png16"``, ``"png"``, ``"exr"`` or ``"other"`` from the file's first bytes (its IHDR for PNG)."""
    with open(path, "rb") as f:
        head = f.read(33)
    if head.startswith(_PNG_SIGNATURE):
        # The IHDR chunk comes first: length, "IHDR", width, height, then the bit depth at byte 24.
        if len(head) >= 25 and head[12:16] == b"IHDR" and head[24] == 16:
            return "png16"
        return "png"
    if head.startswith(_EXR_MAGIC):
        return "exr"
    return "other"


def _check_file(path: str | os.PathLike) -> Path:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{str(path)!r}: no such image file")
    if not path.is_file():
        raise ValueError(f"{str(path)!r}: expected an image file, got a folder")
    return path


def image_encoding(path: str | os.PathLike) -> str:
    """How :func:`read_image` decodes ``path``: one of the keys of :data:`ENCODINGS`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a folder, or a file that is neither PNG, EXR nor an 8-bit image Pillow reads.
    """
    path = _check_file(path)
    kind = _kind(path)
    if kind == "png16":
        return "16-bit linear"
    if kind == "exr":
        return "float linear"
    _pillow_rgb(path, decode=False)
    return "8-bit sRGB"


def _pillow_rgb(path: Path, decode: bool = True) -> np.ndarray | None:
    """The ``(H, W, 3)`` uint8 pixels of an 8-bit image Pillow reads, ``(H, W, 1)`` for a grey one (``None``
    without ``decode``)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            if im.mode not in _EIGHT_BIT_MODES:
                raise ValueError(f"{str(path)!r}: a {im.format} image of mode {im.mode} (more than 8 bits per "
                                 "channel): only 16-bit PNG and EXR are read as high-depth images")
            if not decode:
                return None
            grey = im.mode in ("1", "L", "LA", "La")
            return np.asarray(im.convert("L"))[..., None] if grey else np.asarray(im.convert("RGB"))
    except UnidentifiedImageError:
        raise ValueError(f"{str(path)!r}: not an image file (expected PNG, JPEG or EXR)") from None
    except OSError as exc:
        raise ValueError(f"{str(path)!r}: cannot decode the image ({exc})") from None


def _png16(path: Path) -> np.ndarray:
    """The ``(H, W, C)`` uint16 pixels of a 16-bit PNG, alpha dropped."""
    import png

    try:
        width, height, rows, info = png.Reader(filename=str(path)).asDirect()
        array = np.vstack([np.asarray(row, dtype=np.uint16) for row in rows])
    except (png.Error, ValueError, EOFError) as exc:
        raise ValueError(f"{str(path)!r}: cannot decode the 16-bit PNG ({exc})") from None
    planes = int(info["planes"])
    array = array.reshape(height, width, planes)
    return array[..., : 3 if planes >= 3 else 1]


def _openexr():
    try:
        import OpenEXR
    except ImportError:
        raise OSError("reading or writing EXR needs the OpenEXR package, the [exr] extra: "
                      "pip install 'torchphong[exr]'") from None
    return OpenEXR


def _exr(path: Path) -> np.ndarray:
    """The ``(H, W, C)`` float32 values of an EXR file's RGB (or Y) channels."""
    openexr = _openexr()
    try:
        with openexr.File(str(path)) as f:
            channels = {name: np.asarray(c.pixels) for name, c in f.channels().items()}
    except RuntimeError as exc:
        raise ValueError(f"{str(path)!r}: cannot read the EXR file ({str(exc).splitlines()[0]})") from None
    for name in ("RGB", "RGBA"):
        if name in channels:
            return channels[name][..., :3].astype(np.float32)
    if "Y" in channels:
        return channels["Y"][..., None].astype(np.float32)
    if all(c in channels for c in "RGB"):
        return np.stack([channels[c] for c in "RGB"], -1).astype(np.float32)
    raise ValueError(f"{str(path)!r}: expected RGB or Y channels in the EXR file, got {', '.join(sorted(channels))}")


def read_image(path: str | os.PathLike, *, dtype: torch.dtype = torch.float32) -> Tensor:
    r"""Read an image file as linear ``(1, 3, H, W)`` values (see the module docstring for the decoding).

    Args:
        path: an 8-bit image Pillow reads (PNG, JPEG, ...: sRGB), a 16-bit PNG (linear) or an EXR (linear).
        dtype: of the result.

    Returns:
        Linear radiance, ``[0, 1]`` for 8- and 16-bit files, as stored for EXR. Grey files give three equal
        channels; alpha is dropped.

    Raises:
        FileNotFoundError: no such file (the message names it).
        ValueError: a folder, a file that is no image, a corrupt one, a high-depth format other than 16-bit PNG
            and EXR; each message names the file.
        OSError: an EXR file without the OpenEXR package.

    Example:
        >>> import os, tempfile
        >>> from kornia.color import rgb_to_linear_rgb
        >>> from PIL import Image
        >>> path = os.path.join(tempfile.mkdtemp(), "srgb.png")
        >>> Image.fromarray(np.array([[[0, 128, 255]]], dtype=np.uint8)).save(path)
        >>> image = read_image(path)
        >>> image.shape, torch.equal(image, rgb_to_linear_rgb(torch.tensor([0.0, 128.0, 255.0]).view(1, 3, 1, 1) / 255))
        (torch.Size([1, 3, 1, 1]), True)
    """
    path = _check_file(path)
    kind = _kind(path)
    # Codes to [0, 1] in float64, then ``dtype``: a float64 result holds k / 65535 exactly rounded.
    if kind == "png16":
        array = _png16(path).astype(np.float64) / 65535.0
    elif kind == "exr":
        array = _exr(path)
    else:
        array = _pillow_rgb(path).astype(np.float64) / 255.0
    image = torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1)[None].to(dtype)
    grey = image.shape[1] == 1
    if kind in ("other", "png"):
        # kornia decodes RGB; a grey image is decoded once and then broadcast, so its channels are equal exactly.
        image = rgb_to_linear_rgb(image.expand(1, 3, -1, -1).contiguous())
        image = image[:, :1] if grey else image
    return image.expand(1, 3, -1, -1).contiguous().to(dtype)


def saturated(path: str | os.PathLike, image: Tensor) -> Tensor:
    """``(1, 1, H, W)`` bool: pixels of ``image`` (read from ``path``) with a channel at the file's largest value.

    For 8- and 16-bit files those pixels were clipped by the camera or the encoder: their true radiance is
    unknown (at least 1), so a fit should leave them out. An EXR stores no such ceiling: none are saturated.

    Example:
        >>> import os, tempfile
        >>> path = write_png16(torch.tensor([0.5, 1.0]).view(1, 1, 1, 2).expand(1, 3, 1, 2),
        ...                    os.path.join(tempfile.mkdtemp(), "clip.png"))
        >>> saturated(path, read_image(path))[0, 0]
        tensor([[False,  True]])
    """
    if image_encoding(path) == "float linear":
        return torch.zeros_like(image[:, :1], dtype=torch.bool)
    # 1.0 decodes to 1 - 6e-8 through the sRGB curve in float32; the next code down is 1/65535 (or 1/255) lower.
    return (image >= 1.0 - 1e-6).any(1, keepdim=True)


def _as_hwc(image: Tensor, name: str) -> np.ndarray:
    check_tensor(image, name)
    batch = image if image.dim() == 4 else image.unsqueeze(0)
    check_shape(batch, name, [1, 3, "H", "W"])
    return batch[0].detach().permute(1, 2, 0).cpu().double().numpy()


def write_png16(image: Tensor, path: str | os.PathLike) -> Path:
    """Write linear ``(1, 3, H, W)`` or ``(3, H, W)`` values as a 16-bit RGB PNG, ``round(65535 v)``, clamped to
    ``[0, 1]``: what :func:`read_image` reads back within ``1 / 131070``.

    Raises:
        ValueError: another shape, or a folder that does not exist.

    Example:
        >>> import os, tempfile
        >>> x = torch.rand(1, 3, 4, 5)
        >>> path = write_png16(x, os.path.join(tempfile.mkdtemp(), "x.png"))
        >>> bool((read_image(path) - x).abs().max() <= 0.5 / 65535 + 1e-7)
        True
    """
    import png

    array = _as_hwc(image, "image")
    path = Path(path)
    if not path.parent.is_dir():
        raise ValueError(f"path: folder {str(path.parent)!r} does not exist")
    height, width, _ = array.shape
    codes = np.round(np.clip(np.nan_to_num(array), 0.0, 1.0) * 65535).astype(np.uint16)
    with open(path, "wb") as f:
        png.Writer(width, height, greyscale=False, bitdepth=16).write(f, codes.reshape(height, width * 3).tolist())
    return path


def write_exr(image: Tensor, path: str | os.PathLike) -> Path:
    """Write linear ``(1, 3, H, W)`` or ``(3, H, W)`` values to a float32 EXR file (ZIP compressed, lossless).

    Raises:
        OSError: without the OpenEXR package (the ``[exr]`` extra).
        ValueError: another shape, or a folder that does not exist.
    """
    openexr = _openexr()
    array = _as_hwc(image, "image").astype(np.float32)
    path = Path(path)
    if not path.parent.is_dir():
        raise ValueError(f"path: folder {str(path.parent)!r} does not exist")
    header = {"compression": openexr.ZIP_COMPRESSION, "type": openexr.scanlineimage}
    with openexr.File(header, {"RGB": np.ascontiguousarray(array)}) as f:
        f.write(str(path))
    return path
