"""The compiled path: :func:`shade` with its arithmetic fused by ``torch.compile`` (inductor).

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

import torch
from torch import Tensor

from ._execution import shade_tile
from .lights import Lights
from .material import Material
from .shading import ShadingTerms, _Arguments, _prepare, _render

__all__ = ["shade_compiled", "shade_terms_compiled"]

_compiled_tile = None

# Inductor copies a pointwise value into its own buffer when several consumers read it and it costs more than
# about 30 ops: the per-light factors would then make a round trip through memory for each channel's sum.
# Raised, every per-light value stays in registers within the one loop over pixels that writes the output
# (the tile writes squares as square(): with everything inlined, x * x would evaluate x twice, 2^n times
# after n squarings, and compilation would take minutes).
_INDUCTOR_OPTIONS = {"realize_opcount_threshold": 10_000, "realize_reads_threshold": 100,
                     "realize_acc_reads_threshold": 100}

# Each combination of model options, of optional inputs given or not, of grad mode and of sizes 1 (which
# torch specialises) is a graph of its own: far more than dynamo's default limit of 8 per function.
_RECOMPILE_LIMIT = 256


def _config():
    return torch._dynamo.config.patch(recompile_limit=_RECOMPILE_LIMIT,
                                      accumulated_recompile_limit=4 * _RECOMPILE_LIMIT)


def _tile_kernel():
    global _compiled_tile
    if _compiled_tile is None:
        # Patched at creation and around each call (the limits are read when a call compiles).
        with _config():
            _compiled_tile = torch.compile(shade_tile, dynamic=True, fullgraph=True, options=_INDUCTOR_OPTIONS)
    return _compiled_tile


def _compiled_tile_call(*args):
    kernel = _tile_kernel()
    with _config():
        return kernel(*args)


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
    visibility: Tensor | None = None,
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
    call = _prepare(_Arguments(normal, position, camera_position, lights, material, view_direction, ambient_light,
                               mask, background, model, squarings, lambda_form, two_sided, visibility))
    (image,) = _render(call, split_terms=False, compiled=True, kernel=_compiled_tile_call)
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
    model: str = "phong",
    squarings: int = 3,
    lambda_form: str = "dot",
    two_sided: bool = False,
    mask: Tensor | None = None,
    visibility: Tensor | None = None,
) -> ShadingTerms:
    """:func:`torchphong.shade_terms` through ``torch.compile``."""
    call = _prepare(_Arguments(normal, position, camera_position, lights, material, view_direction, ambient_light,
                               mask, None, model, squarings, lambda_form, two_sided, visibility))
    return ShadingTerms(*_render(call, split_terms=True, compiled=True, kernel=_compiled_tile_call))
