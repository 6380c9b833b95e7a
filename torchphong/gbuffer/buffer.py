"""The G-buffer type: :class:`GBuffer`, the per-pixel surface description every source returns.

A :class:`GBuffer` unpacks into :func:`torchphong.shade` (``tp.shade(**gbuffer, ...)``) and shades itself
(:meth:`GBuffer.shade`); :func:`~torchphong.gbuffer.from_mesh` and :func:`~torchphong.gbuffer.from_depth` build
one.

Example:
    >>> g = GBuffer(position=torch.zeros(2, 3, 4, 5), normal=torch.zeros(2, 3, 4, 5),
    ...             mask=torch.ones(2, 1, 4, 5, dtype=torch.bool))
    >>> g.shape, list(g)
    ((2, 4, 5), ['normal', 'position', 'mask'])
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import Tensor

from ..lights import Lights
from ..material import Material
from ..shading import shade

__all__ = ["GBuffer"]

# The fields that tp.shade takes by name, in the order ``**gbuffer`` yields them.
_SHADE_KEYS = ("normal", "position", "mask", "material")


@dataclass(eq=False)
class GBuffer:
    """A batch of G-buffers, NCHW, all in one world frame.

    Attributes:
        position: ``(B, 3, H, W)`` surface points, world frame.
        normal: ``(B, 3, H, W)`` unit surface normals (0 on background pixels).
        mask: ``(B, 1, H, W)`` bool, ``True`` where a surface was hit.
        depth: ``(B, 1, H, W)`` camera-space z of the hit (0 on background), or ``None``.
        face_index: ``(B, 1, H, W)`` int64 index of the face hit (-1 on background), or ``None``.
        material_id: ``(B, 1, H, W)`` int64 material group of the hit (-1 on background), or ``None``.
        material: per-pixel :class:`~torchphong.Material` maps, or ``None``.
        barycentric: ``(B, 3, H, W)`` barycentric coordinates of the hit in its face (0 on background), or
            ``None`` (meshes only).

    ``tp.shade(**gbuffer, camera_position=..., lights=...)`` passes normal, position, mask and material.
    """

    position: Tensor
    normal: Tensor
    mask: Tensor
    depth: Tensor | None = None
    face_index: Tensor | None = None
    material_id: Tensor | None = None
    material: Material | None = None
    barycentric: Tensor | None = None

    # Mapping protocol, so that ``**gbuffer`` unpacks into tp.shade.
    def keys(self) -> list[str]:
        return [k for k in _SHADE_KEYS if getattr(self, k) is not None]

    def __getitem__(self, key: str):
        if key not in _SHADE_KEYS:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(self.keys())

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(B, H, W)``."""
        b, _, h, w = self.position.shape
        return b, h, w

    def apply(self, fn) -> GBuffer:
        """A new GBuffer with ``fn`` applied to every tensor (materials included)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.apply(fn) if isinstance(v, Material) else (fn(v) if isinstance(v, Tensor) else v)
        return GBuffer(**out)

    def to(self, *args, **kwargs) -> GBuffer:
        """:meth:`torch.Tensor.to` on every floating point tensor; integer and bool maps keep their dtype."""
        def move(t: Tensor) -> Tensor:
            if t.is_floating_point():
                return t.to(*args, **kwargs)
            device = kwargs.get("device") or next((a for a in args if isinstance(a, (str, torch.device))), None)
            return t if device is None else t.to(device)
        return self.apply(move)

    def shade(self, camera_position: Tensor | None, lights: Lights, material: Material | None = None,
              **kwargs) -> Tensor:
        """Shade this G-buffer: :func:`torchphong.shade` with its normal, position and mask.

        ``material`` defaults to the G-buffer's own material maps. Other keyword arguments go to ``shade``.
        """
        material = material if material is not None else self.material
        if material is None:
            raise ValueError("material: this GBuffer has no material maps; pass material=")
        return shade(self.normal, self.position, camera_position, lights, material, mask=self.mask, **kwargs)
