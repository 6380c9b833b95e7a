"""The compiled path: :func:`shade` with its arithmetic fused by ``torch.compile`` (inductor).

Validation and flattening run eagerly, exactly as in :func:`torchphong.shade`; only the arithmetic on the
flat tensors is compiled, once per combination of model options and of which optional inputs are given, with
dynamic shapes: changing B, H, W, M, shininess values or any other tensor value does not recompile (torch
specialises sizes 0 and 1, so B = 1 or M = 1 compile once more). The first call pays the compilation
(seconds on CPU); the compiled code is cached by torch for the process.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .lights import Lights
from .material import Material
from .shading import ShadingTerms, _prepare, _shade_flat, _to_image, check_options

__all__ = ["shade_compiled", "shade_terms_compiled"]

_compiled_flat = None


def _flat_kernel():
    global _compiled_flat
    if _compiled_flat is None:
        _compiled_flat = torch.compile(_shade_flat, dynamic=True, fullgraph=True)
    return _compiled_flat


# Each combination of model options, of optional inputs given or not, of grad mode and of sizes 1 (which
# torch specialises) is a graph of its own: far more than dynamo's default limit of 8 per function.
_RECOMPILE_LIMIT = 256


def _run(x, *options):
    # Duck sizing would tie any two sizes that happen to be equal on the first call (say B == M == 2, or a
    # size 3 to the RGB channels) and recompile when they part; without it the first graph is general.
    with torch.fx.experimental._config.patch(use_duck_shape=False), torch._dynamo.config.patch(
            recompile_limit=_RECOMPILE_LIMIT, accumulated_recompile_limit=4 * _RECOMPILE_LIMIT):
        return _flat_kernel()(x, *options)


def shade_compiled(
    normal: Tensor,
    position: Tensor,
    camera_position: Tensor | None,
    lights: Lights,
    material: Material,
    *,
    view_direction: Tensor | None = None,
    ambient_light: Tensor | None = None,
    model: str = "phong",
    squarings: int = 3,
    lambda_form: str = "dot",
    two_sided: bool = False,
    mask: Tensor | None = None,
    background: Tensor | None = None,
) -> Tensor:
    """:func:`torchphong.shade` through ``torch.compile``: same arguments, same result, same gradients.

    Example:
        >>> n = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
        >>> lights = Lights.directional(torch.tensor([[[0.0, 1.0, 1.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        >>> image = shade_compiled(n, torch.zeros(1, 3, 1, 1), torch.tensor([0.0, 0.0, 5.0]), lights,
        ...                        Material(0.0, 1.0, 0.0, 1.0))  # doctest: +SKIP
    """
    check_options(model, squarings, lambda_form)
    x = _prepare(normal, position, camera_position, lights, material, view_direction, ambient_light, mask,
                 background)
    (image,) = _run(x, model, squarings, lambda_form, two_sided, False)
    return _to_image(image, x)


def shade_terms_compiled(
    normal: Tensor,
    position: Tensor,
    camera_position: Tensor | None,
    lights: Lights,
    material: Material,
    *,
    view_direction: Tensor | None = None,
    ambient_light: Tensor | None = None,
    model: str = "phong",
    squarings: int = 3,
    lambda_form: str = "dot",
    two_sided: bool = False,
    mask: Tensor | None = None,
) -> ShadingTerms:
    """:func:`torchphong.shade_terms` through ``torch.compile``."""
    check_options(model, squarings, lambda_form)
    x = _prepare(normal, position, camera_position, lights, material, view_direction, ambient_light, mask, None)
    terms = _run(x, model, squarings, lambda_form, two_sided, True)
    return ShadingTerms(*(_to_image(t, x) for t in terms))
