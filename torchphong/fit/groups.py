"""Parameter groups: which pixels of which images share one fitted value.

A fitted quantity (``k_d``, ``alpha`` ...) is a table of ``G`` rows, one per group. A :class:`Grouping` maps
the table to per-pixel maps that :func:`torchphong.shade` takes (``gather``) and sums per-pixel values back
into the table's rows (``reduce``), the two operations every fitting step is made of.

Images are ``N = Bg * repeat`` observations of ``Bg`` G-buffers: observation ``n`` shows G-buffer
``n // repeat``. ``fit_material`` has ``repeat = B`` (one shared G-buffer) or ``repeat = 1``;
``recover_normals`` has ``repeat = K`` (K lightings of each view).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["Grouping"]

KINDS = ("global", "object", "pixel", "ids")


@dataclass(eq=False)
class Grouping:
    """How one fitted quantity is shared.

    Attributes:
        kind: ``"global"`` (one row for every image), ``"object"`` (one row per G-buffer), ``"pixel"`` (one row
            per pixel of each G-buffer) or ``"ids"`` (one row per material id).
        size: ``G``, the number of rows.
        bg, repeat, height, width: the layout of the observations, ``N = bg * repeat``.
        ids: ``(N, P)`` int64 row of every observed pixel for ``"ids"`` (``size`` where the pixel has no
            group, a row that is dropped), else ``None``.
        labels: ``(G,)`` int64 for ``"ids"``: the material id of each row, ascending, else ``None``. Rows are
            the distinct ids that occur, not ``0..max``, so that sparse ids (one pixel with id 1e9) cost what
            their number does.
    """

    kind: str
    size: int
    bg: int
    repeat: int
    height: int
    width: int
    ids: Tensor | None = None
    labels: Tensor | None = None

    @property
    def pixels(self) -> int:
        return self.height * self.width

    @classmethod
    def make(cls, kind: str, bg: int, repeat: int, height: int, width: int) -> Grouping:
        if kind not in KINDS[:3]:
            raise ValueError(f"kind: expected one of {KINDS[:3]}, got {kind!r}")
        size = {"global": 1, "object": bg, "pixel": bg * height * width}[kind]
        return cls(kind, size, bg, repeat, height, width)

    @classmethod
    def from_ids(cls, ids: Tensor, labels: Tensor, bg: int, repeat: int) -> Grouping:
        """``ids``: ``(N, 1, H, W)`` int64 material ids; ``labels``: ``(G,)`` the distinct ids that get a row,
        ascending. A pixel whose id is not among them (a negative one) has no group."""
        n, _, h, w = ids.shape
        flat = ids.reshape(n, h * w)
        size = int(labels.numel())
        # Binary search: O(P log G), whatever the ids' values are.
        row = torch.searchsorted(labels, flat).clamp_max(max(size - 1, 0))
        found = labels[row] == flat if size else torch.zeros_like(flat, dtype=torch.bool)
        flat = torch.where(found, row, torch.full_like(flat, size))
        return cls("ids", size, bg, repeat, h, w, flat, labels)

    def gather(self, table: Tensor) -> Tensor:
        """Rows ``(G, C)`` to maps that broadcast against the ``N`` observations.

        Returns ``(1, C, 1, 1)`` (global), ``(N, C, 1, 1)`` (object), ``(N or 1, C, H, W)`` (pixel, ids).
        """
        c = table.shape[1]
        if self.kind == "global":
            return table.reshape(1, c, 1, 1)
        if self.kind == "object":
            return self._per_observation(table.reshape(self.bg, c, 1, 1))
        if self.kind == "pixel":
            maps = table.reshape(self.bg, self.pixels, c).permute(0, 2, 1)
            return self._per_observation(maps.reshape(self.bg, c, self.height, self.width))
        assert self.ids is not None
        # One padding row for pixels without a group; its value never reaches the loss (they are masked).
        padded = torch.cat([table, table.new_zeros(1, c)], 0)
        n = self.ids.shape[0]
        return padded[self.ids].permute(0, 2, 1).reshape(n, c, self.height, self.width)

    def _per_observation(self, maps: Tensor) -> Tensor:
        if self.repeat == 1 or maps.shape[0] == 1:
            return maps  # broadcasts over the observations of the one G-buffer
        return maps.repeat_interleave(self.repeat, dim=0)

    def reduce(self, values: Tensor) -> Tensor:
        """Sum per-pixel values ``(N, C, H, W)`` (zero where they must not count) into rows ``(G, C)``."""
        n, c = values.shape[:2]
        values = values.reshape(n, c, self.pixels)
        if self.kind == "global":
            return values.sum((0, 2)).reshape(1, c)
        if self.kind == "object":
            return values.reshape(self.bg, self.repeat, c, self.pixels).sum((1, 3))
        if self.kind == "pixel":
            per = values.reshape(self.bg, self.repeat, c, self.pixels).sum(1)
            return per.permute(0, 2, 1).reshape(self.bg * self.pixels, c)
        assert self.ids is not None
        out = values.new_zeros(self.size + 1, c)
        index = self.ids[:, None, :].expand(n, c, self.pixels).permute(0, 2, 1).reshape(-1, c)
        out.scatter_add_(0, index, values.permute(0, 2, 1).reshape(-1, c))
        return out[: self.size]
