"""The gradients of the compiled path and of tp.shade on one phong image, for the tests that compare them
(test_compiled on ordinary inputs, test_numeric_edges on short normals and values past the float range)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

import torchphong as tp

__all__ = ["gradients_by_path", "phong_of"]


def phong_of(cam: torch.Tensor, lights: tp.Lights, mat: tp.Material) -> Callable[..., torch.Tensor]:
    """``fn(shade, n, p, light_diffuse, kd, shininess)``: the phong image that ``shade`` (tp.shade or the compiled
    path) makes of the scene with those five inputs in place of its own, the leaves the gradients are taken of."""

    def fn(shade, n, p, light_diffuse, kd, shininess):
        lt = tp.Lights(lights.position, light_diffuse, lights.specular, lights.ambient, lights.attenuation,
                       lights.spot_direction, lights.spot_cos_cutoff, lights.spot_exponent)
        return shade(n, p, cam, lt, tp.Material(mat.ambient, kd, mat.specular, shininess, mat.emission),
                     model="phong")

    return fn


def gradients_by_path(fn: Callable[..., torch.Tensor], values: Sequence[torch.Tensor]) -> list[list[torch.Tensor]]:
    """The gradients of ``fn(shade, *values).square().sum()`` with respect to each of ``values``, by the compiled
    path and then by tp.shade: ``[compiled, eager]``, each a list in the order of ``values``."""
    from torchphong.compiled import shade_compiled

    grads = []
    for shade in (shade_compiled, tp.shade):
        leaves = [t.clone().requires_grad_() for t in values]
        fn(shade, *leaves).square().sum().backward()
        grads.append([t.grad for t in leaves])
    return grads
