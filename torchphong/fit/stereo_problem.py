"""The data of a photometric-stereo fit (:func:`~torchphong.fit.recover_normals`): the observations fitted and
the renders of their views, built by :mod:`.normal_recovery` and read by its refinements there and in
:mod:`.levenberg_marquardt`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

from torch import Tensor

from ..lights import Lights
from ..material import Material
from .groups import Grouping
from .parameterization import to_alpha, to_positive

__all__ = ["Observations", "Views"]


class Observations(NamedTuple):
    """The images as ``B * K`` single-light observations, those fitted, and how the processes add up."""

    target: Tensor  # (B * K, 3, H, W) the images, 0 outside ``valid``
    weight: Tensor  # ``valid`` as 0/1 in the images' dtype
    valid: Tensor  # (B * K, 1, H, W) bool, the observations fitted
    pixels: Tensor  # (B, 1, H, W) bool, the pixels asked for (``mask``); after the start, those solved among them
    k_images: int
    count: float  # fitted values over all processes; known once the Lambertian solve has chosen the pixels
    sync: Callable[[Tensor], Tensor]
    world: int
    rank: int


class Views(NamedTuple):
    """The renders of the refinement: each observation lit by its own light, seen by an orthographic camera."""

    per_image: Lights  # B * K sets of one directional light
    position: Tensor  # (1, 3, H, W) zeros: directional lights and an orthographic view need no surface points
    shade_kw: dict[str, Any]
    pixel: Grouping  # k_d: one row per pixel of a view
    per_view: Grouping  # k_s and alpha: one row per view

    def images(self, per_view_map: Tensor) -> Tensor:
        """A ``(B, C, H, W)`` map of the views -> ``(B * K, C, H, W)``, one per observation."""
        return per_view_map.repeat_interleave(self.pixel.repeat, 0)

    def material(self, theta: Mapping[str, Tensor]) -> Material:
        """The material of the parameters: ``k_d`` per pixel, ``k_s`` and alpha per view, no ambient term."""
        return Material(0.0, to_positive(theta["diffuse"]), self.per_view.gather(to_positive(theta["specular"])),
                        self.per_view.gather(to_alpha(theta["shininess"])))
