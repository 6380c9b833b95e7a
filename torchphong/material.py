"""Phong materials: ambient, diffuse, specular and emission constants, and the shininess exponent."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from ._checks import check_material

__all__ = ["Material"]

MaterialValue = float | Tensor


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
    ``torchphong._checks.check_constant_range``).
    Tensor values are data (a network's prediction, a fit's parameters) and are not checked: NaN in them gives
    NaN in the pixels they reach, on every path (``docs/tensors.md``).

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
        check_material(self)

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
    broadcasts without being expanded in memory. The shape was checked by
    :func:`torchphong._checks.check_map_shapes`.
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
