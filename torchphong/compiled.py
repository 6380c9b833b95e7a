"""The compiled path: :func:`~torchphong.shade` with its arithmetic fused by ``torch.compile`` (inductor).

Validation and flattening run eagerly, exactly as in :func:`torchphong.shade`; the arithmetic, all lights at
once, is compiled into one loop over pixels that keeps every per-light value in registers (the image is split
into tiles only beyond 16M elements per per-light plane, to bound memory). It is compiled once per combination
of model options and of which optional inputs are given, with dynamic shapes: changing B, H, W, M, shininess
values or any other tensor value does not recompile (torch specialises sizes 0 and 1, so B = 1 or M = 1
compile once more, and so may sizes that happen to be equal on the first call, which torch's duck sizing ties
together). The first call pays the compilation (10 to 20 s on 2 CPU cores); torch caches it for the
process.
"""

from __future__ import annotations

from typing import Any

import torch  # noqa: F401  (the docstring examples use it)
from torch import Tensor

from .lights import Lights
from .material import Material
from .shading import CallArguments, ShadingOptions, ShadingTerms, prepare_call, render_call, resolve_options

__all__ = ["shade_compiled", "shade_terms_compiled"]


def shade_compiled(
    normal: Tensor,
    position: Tensor,
    camera_position: Tensor | None,
    lights: Lights,
    material: Material,
    *,
    view_direction: Tensor | None = None,
    ambient_light: Tensor | None = None,
    mask: Tensor | None = None,
    background: Tensor | None = None,
    visibility: Tensor | None = None,
    options: ShadingOptions | None = None,
    **option_overrides: Any,
) -> Tensor:
    """:func:`torchphong.shade` through ``torch.compile``: same arguments, same result, same gradients.

    A backward pass with ``retain_graph=True`` (as ``torch.autograd.gradcheck`` makes) needs torch's
    ``torch._functorch.config.donated_buffer = False`` before the first call: compiled backward graphs
    otherwise reuse their saved buffers.

    Example:
        >>> n = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
        >>> lights = Lights.directional(torch.tensor([[[0.0, 1.0, 1.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        >>> image = shade_compiled(n, torch.zeros(1, 3, 1, 1), torch.tensor([0.0, 0.0, 5.0]), lights,
        ...                        Material(0.0, 1.0, 0.0, 1.0))  # doctest: +SKIP
    """
    opts = resolve_options(options, option_overrides, "shade_compiled")
    call = prepare_call(CallArguments(normal, position, camera_position, lights, material, view_direction,
                                   ambient_light, mask, background, opts, visibility))
    (image,) = render_call(call, split_terms=False, compiled=True)
    return image


def shade_terms_compiled(
    normal: Tensor,
    position: Tensor,
    camera_position: Tensor | None,
    lights: Lights,
    material: Material,
    *,
    view_direction: Tensor | None = None,
    ambient_light: Tensor | None = None,
    mask: Tensor | None = None,
    visibility: Tensor | None = None,
    options: ShadingOptions | None = None,
    **option_overrides: Any,
) -> ShadingTerms:
    """:func:`torchphong.shade_terms` through ``torch.compile``."""
    opts = resolve_options(options, option_overrides, "shade_terms_compiled")
    call = prepare_call(CallArguments(normal, position, camera_position, lights, material, view_direction,
                                   ambient_light, mask, None, opts, visibility))
    return ShadingTerms(*render_call(call, split_terms=True, compiled=True))
