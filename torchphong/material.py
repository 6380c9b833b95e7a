"""Phong materials: ambient, diffuse, specular and emission constants, and the shininess exponent."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from ._checks import one_or

__all__ = ["Material"]

MaterialValue = float | Tensor

_COLOUR_FIELDS = ("ambient", "diffuse", "specular", "emission")
_FLOAT64_MAX = torch.finfo(torch.float64).max


@dataclass(eq=False)
class Material:
    r"""Material constants of the Phong model, per RGB channel, per batch element or per pixel.

    Args:
        ambient: :math:`k_a`.
        diffuse: :math:`k_d`.
        specular: :math:`k_s`.
        shininess: :math:`\alpha`, >= 0: a float, a 0-d tensor, or a 4-D tensor broadcastable to
            ``(B, 1, H, W)``. Negative tensor values are treated as 0.
        emission: :math:`k_e`, added to the result unlit; default 0.

    Each colour constant is a float (grey), a ``(3,)`` tensor (one value per RGB channel), or a 4-D tensor
    broadcastable to ``(B, 3, H, W)``: ``(B, 3, 1, 1)`` for one material per batch element, ``(B, 3, H, W)``
    for texture maps. Tensors are kept as given, so gradients reach them.

    Python numbers are checked: NaN and infinite constants, and a negative shininess, raise ``ValueError``; so
    does, when the material is shaded, a constant beyond the range of the dtype the shading computes in (the
    largest finite value of float32 for float32, float16 and bfloat16 inputs, about 3.4e38; see
    :func:`check_constant_range`).
    Tensor values are data (a network's prediction, a fit's parameters) and are not checked: NaN in them gives
    NaN in the pixels they reach, on every path (README, "Layouts and broadcasting").

    Example:
        >>> m = Material(0.1, torch.tensor([0.8, 0.2, 0.2]), 0.5, 32.0)
        >>> m.shininess
        32.0
    """

    ambient: MaterialValue
    diffuse: MaterialValue
    specular: MaterialValue
    shininess: MaterialValue
    emission: MaterialValue | None = None

    def __post_init__(self) -> None:
        for name in _COLOUR_FIELDS:
            value = getattr(self, name)
            if value is None and name == "emission":
                continue
            _check_value(value, f"material.{name}", channels=3)
        _check_value(self.shininess, "material.shininess", channels=1)
        if not isinstance(self.shininess, Tensor) and float(self.shininess) < 0:
            raise ValueError(f"material.shininess: expected >= 0, got {self.shininess}")

    def apply(self, fn: Callable[[Tensor], Tensor]) -> Material:
        """A new :class:`Material` with ``fn`` applied to every tensor field (floats stay floats)."""
        return Material(**{f.name: (fn(v) if isinstance(v := getattr(self, f.name), Tensor) else v)
                           for f in dataclasses.fields(self)})

    def to(self, *args, **kwargs) -> Material:
        """Same as :meth:`torch.Tensor.to`, applied to every tensor field (differentiable)."""
        return self.apply(lambda t: t.to(*args, **kwargs))

    def detach(self) -> Material:
        return self.apply(Tensor.detach)

    def tensors(self) -> list[tuple[str, Tensor]]:
        """``(name, tensor)`` for the fields given as tensors."""
        return [(f"material.{f.name}", v) for f in dataclasses.fields(self)
                if isinstance(v := getattr(self, f.name), Tensor)]


def _check_value(value: object, name: str, channels: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, Tensor)):
        raise TypeError(f"{name}: expected a float or a tensor, got {type(value).__name__}")
    if not isinstance(value, Tensor):
        # An int beyond the float64 range would overflow math.isfinite itself.
        if isinstance(value, int) and abs(value) > _FLOAT64_MAX:
            raise ValueError(f"{name}: expected a finite float, got an int beyond the float64 range")
        if not math.isfinite(value):
            raise ValueError(f"{name}: expected a finite float, got {value}")
        return
    if not value.is_floating_point():
        raise TypeError(f"{name}: expected a floating point tensor, got dtype {value.dtype}")
    layout = "(3,)" if channels == 3 else "()"
    ok = value.dim() == 0 or (value.dim() == 1 and channels == 3 and one_or(value.shape[0], 3))
    ok = ok or (value.dim() == 4 and one_or(value.shape[1], channels))
    if not ok:
        raise ValueError(
            f"{name}: expected a float, a {layout} tensor or a 4-D tensor broadcastable to "
            f"(B, {channels}, H, W), got shape {tuple(value.shape)}"
        )


def check_constant_range(material: Material, dtype: torch.dtype) -> None:
    """Raise ``ValueError`` naming the field for a Python number beyond ``dtype``'s finite range.

    ``dtype`` is the one the values are computed in (:func:`torchphong._checks.compute_dtype` of the inputs, or an
    exported graph's): a constant such as ``1e39`` fits a Python float but not float32, where it would become
    infinite or fail inside torch. A tensor field is data and is not checked.

    Example:
        >>> check_constant_range(Material(0.1, 1e39, 0.5, 8.0), torch.float64)
        >>> check_constant_range(Material(0.1, 1e39, 0.5, 8.0), torch.float32)
        Traceback (most recent call last):
        ...
        ValueError: material.diffuse: expected a float of magnitude at most 3.40282e+38 (the float32 range), got 1e+39
    """
    largest = torch.finfo(dtype).max
    for f in dataclasses.fields(material):
        value = getattr(material, f.name)
        if value is not None and not isinstance(value, Tensor) and abs(value) > largest:
            raise ValueError(f"material.{f.name}: expected a float of magnitude at most {largest:.6g} (the "
                             f"{str(dtype).removeprefix('torch.')} range), got {value:.6g}")


def check_map_shapes(material: Material, batch: int, height: int, width: int) -> None:
    """Raise ``ValueError`` naming the field for a 4-D field that does not broadcast to ``(batch, C, height, width)``.

    Example:
        >>> check_map_shapes(Material(0.1, torch.rand(1, 3, 4, 5), 0.5, 8.0), 2, 4, 5)
        >>> check_map_shapes(Material(0.1, torch.rand(1, 3, 4, 6), 0.5, 8.0), 2, 4, 5)
        Traceback (most recent call last):
        ...
        ValueError: material.diffuse: expected a 4-D tensor broadcastable to ... = (2, 3, 4, 5), got shape (1, 3, 4, 6)
    """
    for f in dataclasses.fields(material):
        value = getattr(material, f.name)
        if not isinstance(value, Tensor) or value.dim() != 4:
            continue
        b, _, h, w = value.shape
        if not (one_or(h, height) and one_or(w, width) and one_or(b, batch)):
            channels = 1 if f.name == "shininess" else 3
            raise ValueError(
                f"material.{f.name}: expected a 4-D tensor broadcastable to (B, {channels}, H, W) = "
                f"({batch}, {channels}, {height}, {width}), got shape {tuple(value.shape)}"
            )


def material_to_pixels(
    value: MaterialValue | None,
    name: str,
    channels: int,
    batch: int,
    height: int,
    width: int,
    like: Tensor,
) -> Tensor:
    """Bring one material field to the flat pixel layout ``(b, c, P)`` or ``(b, c, 1)`` used by the shader.

    ``b`` is 1 or ``batch``; ``c`` is 1 or ``channels``; a spatially constant value keeps ``P = 1`` so it
    broadcasts without being expanded in memory. The shape was checked by :func:`check_map_shapes`.
    """
    if value is None:
        return like.new_zeros(1, 1, 1)
    if not isinstance(value, Tensor):
        return like.new_full((1, 1, 1), float(value))
    if value.dim() == 0:
        return value.reshape(1, 1, 1)
    if value.dim() == 1:
        return value.reshape(1, -1, 1)
    b, c, h, w = value.shape
    if h == 1 and w == 1:
        return value.reshape(b, c, 1)
    return value.expand(b, c, height, width).reshape(b, c, height * width)


torch.utils._pytree.register_dataclass(Material)
