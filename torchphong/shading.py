r"""Phong, Blinn-Phong and the fast Phong approximation on batched G-buffers: the public entry points.

The model is written out in ``docs/model.md``; in short, per pixel and per RGB channel, with hats meaning unit
vectors, :math:`\hat V` toward the viewer, :math:`\hat L_m` toward light ``m``,
:math:`\hat R_m = 2(\hat L_m\cdot\hat N)\hat N - \hat L_m` and :math:`f_m` the light's attenuation times its
spot factor:

.. math::

    I = k_e + k_a \big(i_a + \sum_m f_m i_{m,a}\big)
        + \sum_m f_m \big(k_d \max(0, \hat L_m\cdot\hat N)\, i_{m,d} + k_s S_m i_{m,s}\big)

with :math:`S` the specular factor of the chosen model (``"phong"``, ``"blinn-phong"`` or ``"phong-fast"``
with its three forms of lambda), 0 unless :math:`\hat L\cdot\hat N > 0` and the model's own dot product is
positive. Each quantity is one function in :mod:`torchphong.reflection`; how a call is cut into tiles and how
its gradients are formed is in ``torchphong/_execution.py``. This module checks the inputs, brings them to
the flat layout ``(B, C, H * W)`` with every default resolved, and hands them over.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from ._checks import (
    check_same_dtype_device,
    check_shape,
    check_tensor,
    common_batch,
    compute_dtype,
    first_bad,
    values_readable,
)
from ._execution import LightSet, PixelInputs, SceneInputs, ShadingOptions, choose_plan, execute, shade_tile
from .lights import Lights
from .material import Material, check_constant_range, check_map_shapes, material_to_pixels
from .reflection import coordinate_scale

__all__ = ["MODELS", "LAMBDA_FORMS", "ShadingTerms", "shade", "shade_terms", "PhongShading"]

MODELS = ("phong", "blinn-phong", "phong-fast")
LAMBDA_FORMS = ("dot", "difference", "cross")
MAX_SQUARINGS = 16


class ShadingTerms(NamedTuple):
    """The four terms of the model, each ``(B, 3, H, W)``; their sum is the shaded image.

    ``ambient`` is :math:`k_a (i_a + \\sum_m f_m i_{m,a})`, ``diffuse`` and ``specular`` are the sums over
    lights, ``emission`` is :math:`k_e`. Background pixels (``mask == 0``) are 0 in every term.
    """

    ambient: Tensor
    diffuse: Tensor
    specular: Tensor
    emission: Tensor


def check_two_sided(two_sided: object) -> None:
    """``TypeError`` unless ``two_sided`` is a bool (a string such as ``"no"`` would otherwise count as True)."""
    if not isinstance(two_sided, bool):
        raise TypeError(f"two_sided: expected a bool, got {type(two_sided).__name__}")


def check_mask_values(mask: Tensor) -> None:
    """A mask that is not bool must hold only 0 and 1, where its values can be read for free.

    A soft mask (coverage 0.5) or NaN would otherwise be taken as foreground in full; on accelerators and
    under tracing the values are not read and every non-zero value counts as foreground (README, "Layouts and
    broadcasting").
    """
    if mask.dtype == torch.bool or not values_readable(mask):
        return
    bad = first_bad((mask != 0) & (mask != 1), mask)
    if bad is not None:
        raise ValueError(f"mask: expected a bool mask or the values 0 and 1, got {bad}")


def check_options(model: str, squarings: int, lambda_form: str) -> None:
    """Validate the model options; raises ``ValueError`` naming the option."""
    if model not in MODELS:
        raise ValueError(f"model: expected one of {', '.join(repr(m) for m in MODELS)}, got {model!r}")
    if lambda_form not in LAMBDA_FORMS:
        raise ValueError(
            f"lambda_form: expected one of {', '.join(repr(m) for m in LAMBDA_FORMS)}, got {lambda_form!r}"
        )
    if isinstance(squarings, bool) or not isinstance(squarings, int):
        raise TypeError(f"squarings: expected an int, got {type(squarings).__name__}")
    if not 0 <= squarings <= MAX_SQUARINGS:
        raise ValueError(f"squarings: expected an int in 0..{MAX_SQUARINGS}, got {squarings}")


class _Call(NamedTuple):
    """One validated call: its inputs in the flat layout, its static options, and the output's shape and dtype."""

    pixels: PixelInputs
    scene: SceneInputs
    options: ShadingOptions
    batch: int
    height: int
    width: int
    out_dtype: torch.dtype


class _Arguments(NamedTuple):
    """The arguments of one public call, as the user gave them."""

    normal: Tensor
    position: Tensor
    camera_position: Tensor | None
    lights: Lights
    material: Material
    view_direction: Tensor | None
    ambient_light: Tensor | None
    mask: Tensor | None
    background: Tensor | None
    model: str
    squarings: int
    lambda_form: str
    two_sided: bool
    visibility: Tensor | None = None


def check_visibility_values(visibility: Tensor) -> None:
    """Visibility must lie in [0, 1] (NaN rejected), where its values can be read for free (as for the mask)."""
    if not values_readable(visibility):
        return
    bad = first_bad(~((visibility >= 0) & (visibility <= 1)), visibility)
    if bad is not None:
        raise ValueError(f"visibility: expected values in [0, 1], got {bad}")


def check_arguments(args: _Arguments) -> int:
    """Check every input of one call (metadata, Python numbers and the values that are free to read), before any
    arithmetic; the broadcast batch size.

    The one copy of the checks behind :func:`shade`, :func:`shade_terms`, the compiled path and
    :func:`torchphong.onnx.inputs`, so that all of them refuse the same inputs with the same messages.
    """
    (normal, position, camera_position, lights, material, view_direction, ambient_light, mask, background,
     model, squarings, lambda_form, two_sided, visibility) = args
    check_options(model, squarings, lambda_form)
    check_two_sided(two_sided)
    check_tensor(normal, "normal")
    check_shape(normal, "normal", ["B", 3, "H", "W"])
    _, _, height, width = normal.shape
    check_tensor(position, "position")
    check_shape(position, "position", ["B", 3, height, width])
    if not isinstance(lights, Lights):
        raise TypeError(f"lights: expected torchphong.Lights, got {type(lights).__name__}")
    if not isinstance(material, Material):
        raise TypeError(f"material: expected torchphong.Material, got {type(material).__name__}")
    if (camera_position is None) == (view_direction is None):
        raise ValueError(
            "camera_position, view_direction: expected exactly one of them, got "
            + ("both" if camera_position is not None else "neither")
        )
    batches = {"normal": normal.shape[0], "position": position.shape[0], "lights": lights.batch_size}
    others: list[tuple[str, Tensor]] = [("position", position), *lights.tensors(), *material.tensors()]
    if camera_position is not None:
        check_tensor(camera_position, "camera_position")
        if camera_position.dim() == 1:
            check_shape(camera_position, "camera_position", [3])
        else:
            check_shape(camera_position, "camera_position", ["B", 3])
            batches["camera_position"] = camera_position.shape[0]
        others.append(("camera_position", camera_position))
    else:
        assert view_direction is not None
        check_tensor(view_direction, "view_direction")
        if view_direction.dim() == 2:
            check_shape(view_direction, "view_direction", ["B", 3])
        else:
            check_shape(view_direction, "view_direction", ["B", 3, height, width])
        batches["view_direction"] = view_direction.shape[0]
        others.append(("view_direction", view_direction))
    for name, value in (("ambient_light", ambient_light), ("background", background)):
        if value is None:
            continue
        check_tensor(value, name)
        if value.dim() == 1:
            check_shape(value, name, [3])
        else:
            check_shape(value, name, ["B", 3])
            batches[name] = value.shape[0]
        others.append((name, value))
    if mask is not None:
        if not isinstance(mask, Tensor):
            raise TypeError(f"mask: expected a torch.Tensor, got {type(mask).__name__}")
        check_shape(mask, "mask", ["B", 1, height, width])
        if mask.device != normal.device:
            raise ValueError(f"mask: expected device {normal.device} (the device of normal), got {mask.device}")
        check_mask_values(mask)
        batches["mask"] = mask.shape[0]
    for name, t in material.tensors():
        if t.dim() == 4:
            batches[name] = t.shape[0]
    if visibility is not None:
        check_tensor(visibility, "visibility")
        check_shape(visibility, "visibility", ["B", lights.num_lights, height, width])
        check_visibility_values(visibility)
        batches["visibility"] = visibility.shape[0]
        others.append(("visibility", visibility))
    check_same_dtype_device(others, "normal", normal.dtype, normal.device)
    batch = common_batch(batches)
    check_map_shapes(material, batch, height, width)
    check_constant_range(material, compute_dtype(normal.dtype))
    return batch


def _prepare(args: _Arguments) -> _Call:
    """Check every input (:func:`check_arguments`), flatten to ``(B, C, P)``, resolve defaults."""
    batch = check_arguments(args)
    (normal, position, camera_position, lights, material, view_direction, ambient_light, mask, background,
     model, squarings, lambda_form, two_sided, visibility) = args
    _, _, height, width = normal.shape
    cdt = compute_dtype(normal.dtype)
    pixels = height * width

    def flat(t: Tensor) -> Tensor:
        return t.to(cdt).reshape(t.shape[0], t.shape[1], pixels)

    def constant(t: Tensor | None) -> Tensor:
        return normal.new_zeros(1, 3, 1, dtype=cdt) if t is None else t.to(cdt).reshape(-1, 3, 1)

    if camera_position is not None:
        view = camera_position.to(cdt).reshape(-1, 3, 1)
    else:
        vd = view_direction.to(cdt)
        view = vd.reshape(vd.shape[0], 3, 1) if vd.dim() == 2 else flat(vd)
    n = flat(normal)
    ka, kd, ks, ke, alpha = (
        material_to_pixels(getattr(material, name), f"material.{name}", ch, batch, height, width, n).to(cdt)
        for name, ch in (("ambient", 3), ("diffuse", 3), ("specular", 3), ("emission", 3), ("shininess", 1)))
    m = None if mask is None else (mask != 0).reshape(mask.shape[0], 1, pixels)
    options = ShadingOptions(model, squarings, lambda_form, two_sided, view_direction is not None,
                             attenuated=lights.attenuation is not None, spots=lights.spot_direction is not None,
                             light_ambient=lights.ambient is not None)
    light_set = _light_set(lights, cdt)
    pos = flat(position)
    # One scale per batch element for the whole call (1 up to coordinates of 2^60), so that tiles agree.
    scale = coordinate_scale(pos, None if view_direction is not None else view, light_set.position)
    vis = None if visibility is None else flat(visibility)  # (b, M, P): read per light chunk, never expanded
    return _Call(PixelInputs(n, pos, view, ka, kd, ks, ke, torch.relu(alpha), m, vis),
                 SceneInputs(light_set, constant(ambient_light), constant(background), scale),
                 options, batch, height, width, normal.dtype)


def _light_set(lights: Lights, dtype: torch.dtype) -> LightSet:
    """The light tensors in the compute dtype, with the neutral value for every field not given.

    Defaults are built at the batch size of 1, so that they cost no memory per batch element.
    """
    r = lights.resolved()
    return LightSet(*(getattr(r, name).to(dtype) for name in LightSet._fields))


def _render(call: _Call, split_terms: bool, compiled: bool = False, kernel=shade_tile) -> tuple[Tensor, ...]:
    """Shade a validated call as the one planner decides; images ``(B, 3, H, W)`` in the output dtype."""
    plan = choose_plan(call.pixels, call.scene, call.batch, split_terms, compiled)
    outs = execute(call.pixels, call.scene, call.options, plan, kernel)
    return tuple(t.reshape(call.batch, 3, call.height, call.width).to(call.out_dtype) for t in outs)


def shade_terms(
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
    """The ambient, diffuse, specular and emission terms separately; see :func:`shade` for the arguments.

    Returns:
        :class:`ShadingTerms`, each field ``(B, 3, H, W)`` in the dtype of ``normal``, 0 on background pixels.
        ``sum(terms)`` equals :func:`shade` on foreground pixels.

    Example:
        >>> n = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
        >>> lights = Lights.directional(torch.tensor([[[0.0, 1.0, 1.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        >>> terms = shade_terms(n, torch.zeros(1, 3, 1, 1), torch.tensor([0.0, 0.0, 5.0]), lights,
        ...                     Material(0.0, 1.0, 0.0, 1.0))
        >>> round(float(terms.diffuse[0, 0, 0, 0]), 4)  # cos(45 deg)
        0.7071
    """
    call = _prepare(_Arguments(normal, position, camera_position, lights, material, view_direction, ambient_light,
                               mask, None, model, squarings, lambda_form, two_sided, visibility))
    return ShadingTerms(*_render(call, split_terms=True))


def shade(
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
    r"""Shade a batched G-buffer with the Phong reflection model.

    All positions and directions are in one world frame (lights, camera and G-buffer alike). See the README's
    "Layouts and broadcasting" for the rules every argument follows; in short, any batch size may be 1.

    Args:
        normal: ``(B, 3, H, W)`` surface normals, any length (normalised inside; zero-length normals get only
            ambient and emission).
        position: ``(B, 3, H, W)`` surface points.
        camera_position: ``(B, 3)`` or ``(3,)`` the eye; ``None`` when ``view_direction`` is given.
        lights: :class:`~torchphong.Lights` with ``M >= 0`` lights.
        material: :class:`~torchphong.Material`; fields broadcast to ``(B, 3, H, W)`` (shininess ``(B, 1, H, W)``).
        view_direction: ``(B, 3)`` or ``(B, 3, H, W)`` toward the viewer (orthographic / infinite viewer).
        ambient_light: ``(B, 3)`` or ``(3,)`` global ambient intensity :math:`i_a`; default 0.
        model: ``"phong"``, ``"blinn-phong"`` or ``"phong-fast"``.
        squarings: ``n`` in 0..16 for ``"phong-fast"``: :math:`\gamma = 2^n`.
        lambda_form: ``"dot"``, ``"difference"`` or ``"cross"`` for ``"phong-fast"``.
        two_sided: flip normals that face away from the viewer.
        mask: ``(B, 1, H, W)`` bool or 0/1; 0 marks background pixels, which get ``background`` and exactly zero
            gradient. Other values are rejected where they can be read for free (README, "Layouts and
            broadcasting").
        background: ``(3,)`` or ``(B, 3)`` colour of background pixels; default 0.
        visibility: ``(B, M, H, W)`` in [0, 1], how much of light ``m`` reaches each pixel (shadows, from
            :func:`torchphong.gbuffer.visibility` or predicted, soft or hard). It multiplies light ``m``'s
            diffuse and specular terms only: the lights' ambient and ``ambient_light`` stay unshadowed, as in
            OpenGL, so a pixel hidden from every light gets exactly ambient plus emission. Differentiable;
            read one light chunk at a time, so memory does not grow with ``M``. Default: every light visible.

    Returns:
        ``(B, 3, H, W)`` linear radiance, not clamped, in the dtype of ``normal`` (float16 and bfloat16 are
        computed in float32). Differentiable once: the backward recomputes tile by tile and is not itself
        differentiable (no double backward).

    Example:
        >>> normal = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1).expand(1, 3, 2, 2)
        >>> position = torch.zeros(1, 3, 2, 2)
        >>> lights = Lights.point(torch.tensor([[[0.0, 0.0, 2.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        >>> image = shade(normal, position, torch.tensor([0.0, 0.0, 2.0]), lights, Material(0.1, 0.5, 0.5, 8.0))
        >>> image.shape, round(float(image[0, 0, 0, 0]), 4)
        (torch.Size([1, 3, 2, 2]), 1.0)
    """
    call = _prepare(_Arguments(normal, position, camera_position, lights, material, view_direction, ambient_light,
                               mask, background, model, squarings, lambda_form, two_sided, visibility))
    (image,) = _render(call, split_terms=False)
    return image


class PhongShading(nn.Module):
    r"""``nn.Module`` form of :func:`shade`; it stores the model options only.

    Args:
        model: ``"phong"``, ``"blinn-phong"`` or ``"phong-fast"``.
        squarings: ``n`` for ``"phong-fast"`` (:math:`\gamma = 2^n`), 0..16.
        lambda_form: ``"dot"``, ``"difference"`` or ``"cross"``.
        two_sided: flip normals that face away from the viewer.

    Example:
        >>> layer = PhongShading(model="blinn-phong")
        >>> n = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
        >>> lights = Lights.directional(torch.tensor([[[0.0, 0.0, 1.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        >>> layer(n, torch.zeros(1, 3, 1, 1), torch.tensor([0.0, 0.0, 1.0]), lights,
        ...       Material(0.0, 0.5, 0.5, 10.0)).flatten()
        tensor([1., 1., 1.])
    """

    def __init__(self, model: str = "phong", squarings: int = 3, lambda_form: str = "dot",
                 two_sided: bool = False) -> None:
        super().__init__()
        check_options(model, squarings, lambda_form)
        check_two_sided(two_sided)
        self.model = model
        self.squarings = squarings
        self.lambda_form = lambda_form
        self.two_sided = two_sided

    def forward(
        self,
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
    ) -> Tensor:
        """:func:`shade` with this module's model options; ``visibility`` ``(B, M, H, W)`` as there."""
        return shade(normal, position, camera_position, lights, material, view_direction=view_direction,
                     ambient_light=ambient_light, model=self.model, squarings=self.squarings,
                     lambda_form=self.lambda_form, two_sided=self.two_sided, mask=mask, background=background,
                     visibility=visibility)

    def extra_repr(self) -> str:
        extra = f", squarings={self.squarings}, lambda_form={self.lambda_form!r}" if self.model == "phong-fast" else ""
        return f"model={self.model!r}{extra}, two_sided={self.two_sided}"
