"""Light sets: point, directional and spot lights, batched as ``(B, M, ...)`` tensors.

A :class:`Lights` holds ``M`` lights for each of ``B`` batch elements, any mix of kinds in one object. Every
field is a tensor the user passed in, kept as given (never copied or detached), so gradients reach it.
A field's batch size may be 1 (shared by the whole batch). Positions and directions are in the same world
frame as the G-buffer positions and the camera.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ._checks import (
    check_finite_number,
    check_lights,
    check_lights_to_join,
    check_shape,
    check_spot_exponent,
    check_tensor,
)

__all__ = ["Lights"]


@dataclass(eq=False)
class Lights:
    r"""A batch of ``M`` lights per scene.

    Args:
        position: ``(B, M, 4)`` homogeneous position, world frame. ``w = 1``: a point (or spot) light at
            ``xyz``. ``w = 0``: a directional light; ``xyz`` points from the surface toward the light, as
            OpenGL's ``GL_POSITION`` with ``w = 0`` (any length; normalised when shading). Other ``w`` are
            rejected.
        diffuse: ``(B, M, 3)`` diffuse intensity :math:`i_{m,d}` per RGB channel, linear, usually >= 0.
        specular: ``(B, M, 3)`` specular intensity :math:`i_{m,s}`.
        ambient: ``(B, M, 3)`` the light's own ambient contribution :math:`i_{m,a}`; default 0.
        attenuation: ``(B, M, 3)`` coefficients ``(c, l, q)`` of :math:`f = 1 / (c + l d + q d^2)` with ``d``
            the distance to the light; default ``(1, 0, 0)``. Not applied to directional lights. Each ``>= 0``,
            not all zero for ``w = 1`` (the denominator must stay positive).
        spot_direction: ``(B, M, 3)`` the axis a spot light shines along (any length); default: no spot. A zero
            axis (length at most eps) is no spot either, whatever the cutoff and exponent.
        spot_cos_cutoff: ``(B, M)`` cosine of the cone's half-angle, in ``[-1, 1]``; outside the cone the light
            contributes 0. Default -1 (a full sphere: no cone).
        spot_exponent: ``(B, M)`` inside the cone the light is scaled by :math:`\max(0, -\hat L \cdot \hat S)^e`;
            default 0. Spot and attenuation apply to lights with ``w = 1`` only.

    Every field's batch size is ``B`` or 1. A light whose intensities are all zero contributes nothing, so
    scenes with different light counts batch together by padding with such lights.

    Raises:
        TypeError, ValueError: bad shapes, dtypes or devices, or batch sizes that do not broadcast (always);
            ``w`` other than 0 and 1, attenuation coefficients that are negative or NaN or (for ``w = 1``) all
            zero, or a ``spot_cos_cutoff`` outside ``[-1, 1]`` or NaN, where the values can be read for free
            (CPU tensors outside a trace: see ``docs/tensors.md``). Elsewhere such values
            are not checked and their result is unspecified.

    Example:
        >>> pos = torch.tensor([[[0.0, 0.0, 5.0, 1.0], [1.0, 1.0, 1.0, 0.0]]])
        >>> lights = Lights(pos, diffuse=torch.ones(1, 2, 3), specular=torch.ones(1, 2, 3))
        >>> lights.batch_size, lights.num_lights
        (1, 2)
    """

    position: Tensor
    diffuse: Tensor
    specular: Tensor
    ambient: Tensor | None = None
    attenuation: Tensor | None = None
    spot_direction: Tensor | None = None
    spot_cos_cutoff: Tensor | None = None
    spot_exponent: Tensor | None = None

    def __post_init__(self) -> None:
        check_lights(self)

    @classmethod
    def _checked(cls, **fields: Tensor | None) -> Lights:
        """A :class:`Lights` of fields that are already known to pass :func:`~torchphong._checks.check_lights`
        together (a checked set and defaults made to match it), built without running the checks again."""
        lights = cls.__new__(cls)
        for name in _FIELD_NAMES:  # a plain tuple: torch.compile traces it, where dataclasses.fields breaks the graph
            setattr(lights, name, fields.get(name))
        return lights

    # ------------------------------------------------------------------ properties
    @property
    def batch_size(self) -> int:
        """The largest batch size among the fields (the others are 1)."""
        return max(t.shape[0] for _, t in self.tensors())

    @property
    def num_lights(self) -> int:
        """``M``, the number of lights per scene."""
        return self.position.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        return self.position.dtype

    @property
    def device(self) -> torch.device:
        return self.position.device

    def tensors(self) -> list[tuple[str, Tensor]]:
        """``(name, tensor)`` for the fields that are set."""
        return [(f"lights.{f.name}", v) for f in dataclasses.fields(self) if (v := getattr(self, f.name)) is not None]

    # ------------------------------------------------------------------ transforms
    def apply(self, fn: Callable[[Tensor], Tensor]) -> Lights:
        """A new :class:`Lights` with ``fn`` applied to every tensor field (``None`` fields stay ``None``)."""
        return Lights(**{f.name: (None if (v := getattr(self, f.name)) is None else fn(v))
                         for f in dataclasses.fields(self)})

    def to(self, *args, **kwargs) -> Lights:
        """Same as :meth:`torch.Tensor.to`, applied to every field (differentiable)."""
        return self.apply(lambda t: t.to(*args, **kwargs))

    def detach(self) -> Lights:
        return self.apply(Tensor.detach)

    def resolved(self) -> Lights:
        """A copy with every optional field filled with its default (for code that needs all eight).

        The defaults are made in the shape, dtype and device of ``position``, and are valid values, so the copy
        passes every check this one passed: it is not checked again.
        """
        pos = self.position
        b, m = pos.shape[:2]
        kw = {"dtype": pos.dtype, "device": pos.device}
        return Lights._checked(
            position=pos,
            diffuse=self.diffuse,
            specular=self.specular,
            ambient=self.ambient if self.ambient is not None else torch.zeros(b, m, 3, **kw),
            attenuation=self.attenuation
            if self.attenuation is not None
            else torch.tensor([1.0, 0.0, 0.0], **kw).expand(b, m, 3),
            spot_direction=self.spot_direction
            if self.spot_direction is not None
            else torch.zeros(b, m, 3, **kw),
            spot_cos_cutoff=self.spot_cos_cutoff
            if self.spot_cos_cutoff is not None
            else torch.full((b, m), -1.0, **kw),
            spot_exponent=self.spot_exponent if self.spot_exponent is not None else torch.zeros(b, m, **kw),
        )

    # ------------------------------------------------------------------ constructors
    @classmethod
    def point(
        cls,
        position: Tensor,
        diffuse: Tensor,
        specular: Tensor,
        ambient: Tensor | None = None,
        attenuation: Tensor | None = None,
    ) -> Lights:
        """Point lights at ``position`` ``(B, M, 3)`` (world frame).

        Example:
            >>> lights = Lights.point(torch.zeros(2, 3, 3), torch.ones(2, 3, 3), torch.ones(2, 3, 3))
            >>> lights.position.shape
            torch.Size([2, 3, 4])
        """
        check_tensor(position, "position")
        check_shape(position, "position", ["B", "M", 3])
        return cls(_homogeneous(position, 1.0), diffuse, specular, ambient, attenuation)

    @classmethod
    def directional(
        cls, direction: Tensor, diffuse: Tensor, specular: Tensor, ambient: Tensor | None = None
    ) -> Lights:
        """Directional lights; ``direction`` ``(B, M, 3)`` points from the surface toward the light.

        Example:
            >>> d = torch.tensor([[[0.0, 0.0, 1.0]]])
            >>> Lights.directional(d, torch.ones(1, 1, 3), torch.ones(1, 1, 3)).position
            tensor([[[0., 0., 1., 0.]]])
        """
        check_tensor(direction, "direction")
        check_shape(direction, "direction", ["B", "M", 3])
        return cls(_homogeneous(direction, 0.0), diffuse, specular, ambient)

    @classmethod
    def spot(
        cls,
        position: Tensor,
        direction: Tensor,
        cutoff_degrees: float | Tensor,
        exponent: float | Tensor,
        diffuse: Tensor,
        specular: Tensor,
        ambient: Tensor | None = None,
        attenuation: Tensor | None = None,
    ) -> Lights:
        """Spot lights at ``position`` ``(B, M, 3)`` shining along ``direction`` ``(B, M, 3)``.

        Args:
            cutoff_degrees: half-angle of the cone in degrees, a float or a ``(B, M)`` tensor.
            exponent: fall-off exponent inside the cone, a float or a ``(B, M)`` tensor, >= 0.

        Example:
            >>> p = torch.tensor([[[0.0, 0.0, 3.0]]])
            >>> s = Lights.spot(p, -p, 60.0, 2.0, torch.ones(1, 1, 3), torch.ones(1, 1, 3))
            >>> round(float(s.spot_cos_cutoff), 4)
            0.5
        """
        check_tensor(position, "position")
        check_shape(position, "position", ["B", "M", 3])
        b, m = position.shape[:2]
        kw = {"dtype": position.dtype, "device": position.device}
        if isinstance(cutoff_degrees, Tensor):
            cos_cutoff = torch.cos(torch.deg2rad(cutoff_degrees))
        else:
            check_finite_number(cutoff_degrees, "cutoff_degrees")
            cos_cutoff = torch.full((b, m), math.cos(math.radians(float(cutoff_degrees))), **kw)
        if not isinstance(exponent, Tensor):
            exponent = torch.full((b, m), check_spot_exponent(exponent, position.dtype), **kw)
        return cls(_homogeneous(position, 1.0), diffuse, specular, ambient, attenuation,
                   direction, cos_cutoff, exponent)

    @staticmethod
    def cat(lights: Sequence[Lights]) -> Lights:
        """Join light sets along ``M``. Batch sizes must agree (or be 1); missing fields get defaults.

        Example:
            >>> a = Lights.point(torch.zeros(1, 2, 3), torch.ones(1, 2, 3), torch.ones(1, 2, 3))
            >>> b = Lights.directional(torch.ones(1, 1, 3), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
            >>> Lights.cat([a, b]).num_lights
            3
        """
        batch = check_lights_to_join(lights, Lights)
        if len(lights) == 1:
            return lights[0]
        full = [item.resolved() for item in lights]
        out = {}
        for f in dataclasses.fields(Lights):
            parts = [getattr(item, f.name) for item in full]
            parts = [p.expand(batch, *p.shape[1:]) for p in parts]
            out[f.name] = torch.cat(parts, dim=1)
        return Lights(**out)


_FIELD_NAMES = tuple(f.name for f in dataclasses.fields(Lights))


def _homogeneous(xyz: Tensor, w: float) -> Tensor:
    return torch.cat([xyz, torch.full_like(xyz[..., :1], w)], dim=-1)


torch.utils._pytree.register_dataclass(Lights)
