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
positive. Each quantity is one function in :mod:`torchphong.reflection`, summed over lights by
:mod:`torchphong.kernel`; how a call is cut into tiles and how its gradients are formed is decided in
``torchphong/_execution.py``. This module checks the inputs, brings them to the flat layout ``(B, C, H * W)``
with every default resolved, and hands them over;
the checks themselves are in ``torchphong/_checks.py``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from ._checks import (
    LAMBDA_FORMS,
    MODELS,
    check_arguments,
    check_keyword_names,
    check_shading_options,
    compute_dtype,
    options_or_keywords,
)
from ._execution import choose_plan, execute
from .kernel import KernelOptions, LightSet, PixelInputs, SceneInputs
from .lights import Lights
from .material import Material, material_to_pixels
from .reflection import coordinate_scale

__all__ = ["MODELS", "LAMBDA_FORMS", "ShadingOptions", "ShadingTerms", "shade", "shade_terms", "PhongShading"]


class ShadingTerms(NamedTuple):
    """The four terms of the model, each ``(B, 3, H, W)``; their sum is the shaded image.

    ``ambient`` is :math:`k_a (i_a + \\sum_m f_m i_{m,a})`, ``diffuse`` and ``specular`` are the sums over
    lights, ``emission`` is :math:`k_e`. Background pixels (``mask == 0``) are 0 in every term.
    """

    ambient: Tensor
    diffuse: Tensor
    specular: Tensor
    emission: Tensor


@dataclasses.dataclass(frozen=True)
class ShadingOptions:
    r"""The shading model and its settings: everything about a call that is not a tensor.

    Args:
        model: ``"phong"``, ``"blinn-phong"`` or ``"phong-fast"`` (:data:`MODELS`).
        squarings: ``n`` in 0..16 for ``"phong-fast"``: :math:`\gamma = 2^n`.
        lambda_form: ``"dot"``, ``"difference"`` or ``"cross"`` for ``"phong-fast"`` (:data:`LAMBDA_FORMS`).
        two_sided: flip normals that face away from the viewer, so that both sides of a surface are lit.

    Checked when made: ``ValueError`` or ``TypeError`` naming the field.

    Example:
        >>> ShadingOptions(model="phong-fast", squarings=4)
        ShadingOptions(model='phong-fast', squarings=4, lambda_form='dot', two_sided=False)
        >>> ShadingOptions(model="phong").replace(two_sided=True).two_sided
        True
    """

    model: str = "phong"
    squarings: int = 3
    lambda_form: str = "dot"
    two_sided: bool = False

    def __post_init__(self) -> None:
        check_shading_options(self)

    def replace(self, **changes: Any) -> ShadingOptions:
        """A copy with ``changes`` applied (checked as a new one); ``TypeError`` for a name that is no field."""
        check_keyword_names(changes, _OPTION_FIELDS, "ShadingOptions.replace")
        return dataclasses.replace(self, **changes)


_OPTION_FIELDS = tuple(f.name for f in dataclasses.fields(ShadingOptions))


def resolve_options(options: ShadingOptions | None, overrides: dict[str, Any], caller: str) -> ShadingOptions:
    """The options of one call: ``options``, or the keywords given in its place (``model=``, ``squarings=``,
    ``lambda_form=``, ``two_sided=``), or the defaults; refused as :func:`torchphong.fit.fit_material` refuses
    them (:func:`~torchphong._checks.options_or_keywords`): one place for each setting."""
    return options_or_keywords(ShadingOptions, _OPTION_FIELDS, options, overrides, caller,
                               "torchphong.ShadingOptions", "options.replace({}=...)")


class _Call(NamedTuple):
    """One validated call: its inputs in the flat layout, its static options, and the output's shape and dtype."""

    pixels: PixelInputs
    scene: SceneInputs
    options: KernelOptions
    batch: int
    height: int
    width: int
    out_dtype: torch.dtype


class CallArguments(NamedTuple):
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
    options: ShadingOptions
    visibility: Tensor | None = None


def prepare_call(args: CallArguments) -> _Call:
    """Check every input (:func:`torchphong._checks.check_arguments`), flatten to ``(B, C, P)``, resolve defaults;
    shared by the eager and the compiled entry points."""
    batch = check_arguments(args)
    (normal, position, camera_position, lights, material, view_direction, ambient_light, mask, background,
     shading, visibility) = args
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
    options = KernelOptions(shading.model, shading.squarings, shading.lambda_form, shading.two_sided,
                            view_direction is not None, attenuated=lights.attenuation is not None,
                            spots=lights.spot_direction is not None, light_ambient=lights.ambient is not None)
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


def render_call(call: _Call, split_terms: bool, compiled: bool = False) -> tuple[Tensor, ...]:
    """Shade a validated call as the one planner decides (``compiled``: the entry point asks for the compiled
    kernel); images ``(B, 3, H, W)`` in the output dtype. Shared by the eager and the compiled entry points."""
    plan = choose_plan(call.pixels, call.scene, call.batch, split_terms, compiled)
    outs = execute(call.pixels, call.scene, call.options, plan)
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
    mask: Tensor | None = None,
    visibility: Tensor | None = None,
    options: ShadingOptions | None = None,
    **option_overrides: Any,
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
    opts = resolve_options(options, option_overrides, "shade_terms")
    call = prepare_call(CallArguments(normal, position, camera_position, lights, material, view_direction,
                                   ambient_light, mask, None, opts, visibility))
    return ShadingTerms(*render_call(call, split_terms=True))


def shade(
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
    r"""Shade a batched G-buffer with the Phong reflection model.

    All positions and directions are in one world frame (lights, camera and G-buffer alike). See
    ``docs/tensors.md`` for the rules every argument follows; in short, any batch size may be 1.

    Args:
        normal: ``(B, 3, H, W)`` surface normals, any length (normalised inside; zero-length normals get only
            ambient and emission).
        position: ``(B, 3, H, W)`` surface points.
        camera_position: ``(B, 3)`` or ``(3,)`` the eye; ``None`` when ``view_direction`` is given.
        lights: :class:`~torchphong.Lights` with ``M >= 0`` lights.
        material: :class:`~torchphong.Material`; fields broadcast to ``(B, 3, H, W)`` (shininess ``(B, 1, H, W)``).
        view_direction: ``(B, 3)`` or ``(B, 3, H, W)`` toward the viewer (orthographic / infinite viewer).
        ambient_light: ``(B, 3)`` or ``(3,)`` global ambient intensity :math:`i_a`; default 0.
        mask: ``(B, 1, H, W)`` bool or 0/1; 0 marks background pixels, which get ``background`` and exactly zero
            gradient. Other values are rejected where they can be read for free (``docs/tensors.md``).
        background: ``(3,)`` or ``(B, 3)`` colour of background pixels; default 0.
        visibility: ``(B, M, H, W)`` in [0, 1], how much of light ``m`` reaches each pixel (shadows, from
            :func:`torchphong.gbuffer.visibility` or predicted, soft or hard). It multiplies light ``m``'s
            diffuse and specular terms only: the lights' ambient and ``ambient_light`` stay unshadowed, as in
            OpenGL, so a pixel hidden from every light gets exactly ambient plus emission. Differentiable;
            read one light chunk at a time, so memory does not grow with ``M``. Default: every light visible.
        options: :class:`ShadingOptions`, the model and its settings; default ``ShadingOptions()`` (Phong,
            one-sided).
        **option_overrides: the fields of :class:`ShadingOptions` by keyword (``model=``, ``squarings=``,
            ``lambda_form=``, ``two_sided=``), in place of ``options`` (not together with it).

    Returns:
        ``(B, 3, H, W)`` linear radiance, not clamped, in the dtype of ``normal`` (float16 and bfloat16 are
        computed in float32). Differentiable with respect to every tensor input, twice as well (a backward with
        ``create_graph=True`` gives differentiable gradients).

    Example:
        >>> normal = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1).expand(1, 3, 2, 2)
        >>> position = torch.zeros(1, 3, 2, 2)
        >>> lights = Lights.point(torch.tensor([[[0.0, 0.0, 2.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        >>> image = shade(normal, position, torch.tensor([0.0, 0.0, 2.0]), lights, Material(0.1, 0.5, 0.5, 8.0))
        >>> image.shape, round(float(image[0, 0, 0, 0]), 4)
        (torch.Size([1, 3, 2, 2]), 1.0)
        >>> blinn = shade(normal, position, torch.tensor([0.0, 0.0, 2.0]), lights, Material(0.1, 0.5, 0.5, 8.0),
        ...               options=ShadingOptions(model="blinn-phong"))
        >>> bool(torch.equal(blinn, shade(normal, position, torch.tensor([0.0, 0.0, 2.0]), lights,
        ...                               Material(0.1, 0.5, 0.5, 8.0), model="blinn-phong")))
        True
    """
    opts = resolve_options(options, option_overrides, "shade")
    call = prepare_call(CallArguments(normal, position, camera_position, lights, material, view_direction,
                                   ambient_light, mask, background, opts, visibility))
    (image,) = render_call(call, split_terms=False)
    return image


class PhongShading(nn.Module):
    r"""``nn.Module`` form of :func:`shade`; it stores the model options only.

    Args:
        options: :class:`ShadingOptions`; default ``ShadingOptions()``.
        **option_overrides: its fields by keyword (``model=``, ``squarings=``, ``lambda_form=``,
            ``two_sided=``), in place of ``options``.

    Example:
        >>> layer = PhongShading(model="blinn-phong")
        >>> n = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
        >>> lights = Lights.directional(torch.tensor([[[0.0, 0.0, 1.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        >>> layer(n, torch.zeros(1, 3, 1, 1), torch.tensor([0.0, 0.0, 1.0]), lights,
        ...       Material(0.0, 0.5, 0.5, 10.0)).flatten()
        tensor([1., 1., 1.])
        >>> PhongShading(ShadingOptions(model="phong-fast", squarings=4))
        PhongShading(model='phong-fast', squarings=4, lambda_form='dot', two_sided=False)
    """

    def __init__(self, options: ShadingOptions | str | None = None, *positional: Any,
                 **option_overrides: Any) -> None:
        super().__init__()
        if isinstance(options, str):
            # PhongShading("phong-fast", 4): the fields by position, in ShadingOptions' order.
            if len(positional) >= len(_OPTION_FIELDS):
                raise TypeError(f"PhongShading() takes at most {len(_OPTION_FIELDS)} options by position")
            given = dict(zip(_OPTION_FIELDS, (options, *positional)))
            twice = sorted(set(given) & set(option_overrides))
            if twice:
                raise TypeError(f"PhongShading() got multiple values for argument {twice[0]!r}")
            options, option_overrides = None, {**given, **option_overrides}
        elif positional:
            raise TypeError("PhongShading() takes options by position only after a model name")
        self.options = resolve_options(options, option_overrides, "PhongShading")

    @property
    def model(self) -> str:
        return self.options.model

    @property
    def squarings(self) -> int:
        return self.options.squarings

    @property
    def lambda_form(self) -> str:
        return self.options.lambda_form

    @property
    def two_sided(self) -> bool:
        return self.options.two_sided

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
        """:func:`shade` with this module's options; ``visibility`` ``(B, M, H, W)`` as there."""
        return shade(normal, position, camera_position, lights, material, view_direction=view_direction,
                     ambient_light=ambient_light, mask=mask, background=background, visibility=visibility,
                     options=self.options)

    def extra_repr(self) -> str:
        extra = f", squarings={self.squarings}, lambda_form={self.lambda_form!r}" if self.model == "phong-fast" else ""
        return f"model={self.model!r}{extra}, two_sided={self.two_sided}"
