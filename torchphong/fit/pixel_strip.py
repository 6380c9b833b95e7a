"""Some pixels of every view packed side by side into a ``(.., 1, P)`` strip, so that per-pixel work (a screen of
candidate normals, a polish of restarts) renders only those pixels, and the results go back into the image.

Views with fewer chosen pixels than the most are padded with copies of their first one, left out of every sum
(``real``) and never written back.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from .stereo_problem import Observations, Views

__all__ = ["Strip"]


class Strip(NamedTuple):
    """The chosen pixels of ``B`` views: ``order`` ``(B, P)`` their flat indices (row-major ``H * W``), ``real``
    ``(B, P)`` bool, False on padding; ``height``, ``width`` of the image."""

    order: Tensor
    real: Tensor
    height: int
    width: int

    @classmethod
    def of(cls, chosen: Tensor) -> Strip:
        """The pixels ``chosen`` ``(B, H, W)`` bool, in row-major order."""
        b, h, w = chosen.shape
        flat = chosen.reshape(b, h * w)
        count = flat.sum(1)
        p = max(int(count.max()), 1) if b else 1
        # The chosen pixels first in each view (a stable sort keeps their order), the rest padding.
        order = torch.sort((~flat).to(torch.int8), dim=1, stable=True).indices[:, :p]
        real = torch.arange(p, device=chosen.device)[None] < count[:, None]
        order = torch.where(real, order, order[:, :1])
        return cls(order, real, h, w)

    @property
    def size(self) -> int:
        return self.order.shape[1]

    def pack(self, x: Tensor, per: int = 1) -> Tensor:
        """``(per * B, C, H, W)`` -> ``(per * B, C, 1, P)``; ``per`` images of each view (its ``K`` observations)."""
        index = self.order.repeat_interleave(per, 0)[:, None].expand(-1, x.shape[1], -1)
        return x.flatten(2).gather(2, index)[:, :, None]

    def unpack(self, values: Tensor, into: Tensor) -> Tensor:
        """Write ``values`` ``(B, C, 1, P)`` (or ``(B, C, P)``) over the pixels of ``into`` ``(B, C, H, W)``: a copy."""
        b, c = into.shape[:2]
        values = values.reshape(b, c, -1).to(into.dtype)
        # Padding goes to one slot past the image, dropped after: a scatter with repeated indices keeps an
        # arbitrary one of their values.
        index = torch.where(self.real, self.order, self.height * self.width)[:, None].expand(b, c, -1)
        flat = torch.cat([into.flatten(2), into.new_zeros(b, c, 1)], 2)
        flat.scatter_(2, index, values)
        return flat[..., :-1].reshape(into.shape)

    def problem(self, views: Views, obs: Observations) -> tuple[Views, Observations]:
        """The fit's views and observations on the strip's pixels only (padding has no observation)."""
        k = obs.k_images
        valid = self.pack(obs.valid, k) & self.real.repeat_interleave(k, 0)[:, None, None]
        strip = obs._replace(target=self.pack(obs.target, k), weight=valid.to(obs.weight.dtype), valid=valid,
                             pixels=self.real[:, None, None])
        kw = {**views.shade_kw, "mask": valid}
        if kw["visibility"] is not None:
            kw["visibility"] = self.pack(kw["visibility"], k)
        return views._replace(position=views.position[..., :1, :1].expand(1, 3, 1, self.size), shade_kw=kw), strip
