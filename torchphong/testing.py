r"""Test-data helpers: seeded random G-buffers, lights, materials and ONNX graph inputs.

These build the scenes of torchphong's own tests, of :func:`torchphong.onnx.validate` and of the benchmarks, in
one place so that all of them shade the same kind of data. They are public so that code built on torchphong can
test itself the same way, but they are test data, not a scene API: the distributions may change between
releases (the numbers for a given seed are stable within one).

Every builder draws from a private ``torch.Generator`` seeded with ``seed``, in float64, and converts at the end,
so the global RNG is untouched and a seed gives the same values at every dtype and on every device.

Example:
    >>> import torchphong as tp
    >>> normal, position = random_gbuffer(2, 4, 5)
    >>> image = tp.shade(normal, position, torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64),
    ...                  random_lights(2, 3), random_material(2, 4, 5))
    >>> image.shape
    torch.Size([2, 3, 4, 5])
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from ._graph_ports import INPUT_NAMES, dtype_name
from .lights import Lights
from .material import Material

__all__ = ["random_gbuffer", "random_lights", "random_material", "example_inputs"]


def _gbuffer(g: torch.Generator, b: int, h: int, w: int, zero_normals: int = 0) -> tuple[Tensor, Tensor]:
    normal = torch.randn(b, 3, h, w, generator=g, dtype=torch.float64)
    normal[:, 2] = normal[:, 2].abs() + 0.3
    normal = normal * (0.5 + torch.rand(b, 1, h, w, generator=g, dtype=torch.float64))
    if zero_normals:
        normal.view(b, 3, -1)[:, :, :zero_normals] = 0
    position = torch.rand(b, 3, h, w, generator=g, dtype=torch.float64) * 2 - 1
    position[:, 2] *= 0.5
    return normal, position


def _light_geometry(g: torch.Generator, b: int, m: int, kinds: Sequence[str]
                    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Positions, spot directions, cone cosines and exponents: the draws random_lights and example_inputs share."""
    xyz = torch.randn(b, m, 3, generator=g, dtype=torch.float64)
    xyz[..., 2] = xyz[..., 2].abs() + 1.0
    xyz = xyz * 2.5
    kind = [kinds[i % len(kinds)] for i in range(m)]
    w = torch.tensor([0.0 if k == "directional" else 1.0 for k in kind], dtype=torch.float64)
    position = torch.cat([xyz, w.expand(b, m)[..., None]], -1)
    spot_dir = -xyz + 0.3 * torch.randn(b, m, 3, generator=g, dtype=torch.float64)
    is_spot = torch.tensor([k == "spot" for k in kind], dtype=torch.bool)  # bool also when m = 0
    cutoff = torch.where(is_spot, torch.cos(torch.deg2rad(20 + 50 * torch.rand(b, m, generator=g,
                                                                              dtype=torch.float64))),
                         torch.full((b, m), -1.0, dtype=torch.float64))
    exponent = torch.where(is_spot, 4 * torch.rand(b, m, generator=g, dtype=torch.float64),
                           torch.zeros(b, m, dtype=torch.float64))
    return position, spot_dir, cutoff, exponent


def random_gbuffer(b: int, h: int, w: int, *, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float64,
                   seed: int = 0, zero_normals: int = 0) -> tuple[Tensor, Tensor]:
    """Normals facing +z on average (any length), positions in ``[-1, 1]^2 x [-0.5, 0.5]``.

    Args:
        b, h, w: batch, height and width.
        device, dtype: of the results.
        seed: seed of the private generator.
        zero_normals: this many pixels (the first, in raster order) get a zero-length normal.

    Returns:
        ``normal`` and ``position``, each ``(b, 3, h, w)``.

    Example:
        >>> normal, position = random_gbuffer(1, 2, 3, zero_normals=1)
        >>> normal.shape, float(normal[0, :, 0, 0].abs().sum()), bool((normal[:, 2] > 0).flatten()[1:].all())
        (torch.Size([1, 3, 2, 3]), 0.0, True)
    """
    normal, position = _gbuffer(torch.Generator().manual_seed(seed), b, h, w, zero_normals)
    return normal.to(device, dtype), position.to(device, dtype)


def random_lights(b: int, m: int, *, kinds: Sequence[str] = ("point", "directional", "spot"),
                  device: torch.device | str = "cpu", dtype: torch.dtype = torch.float64, seed: int = 1,
                  attenuation: bool = True, ambient: bool = True) -> Lights:
    """A mixed light set: kinds cycle over ``kinds``; spots point roughly at the origin.

    Args:
        b, m: batch and number of lights (``m >= 1``).
        kinds: ``"point"``, ``"directional"``, ``"spot"``: light ``i`` is ``kinds[i % len(kinds)]``. Without
            ``"spot"`` the lights have no spot fields.
        device, dtype: of the light tensors.
        seed: seed of the private generator.
        attenuation, ambient: set those fields (else ``None``).

    Returns:
        :class:`~torchphong.Lights` with ``(b, m, 4)`` positions above the surface (``z >= 2.5``), intensities in
        ``[0.2, 1.2)``, cones of 20 to 70 degrees.

    Example:
        >>> lights = random_lights(2, 4, kinds=("point", "directional"))
        >>> lights.position.shape, lights.position[0, :, 3].tolist(), lights.spot_direction
        (torch.Size([2, 4, 4]), [1.0, 0.0, 1.0, 0.0], None)
    """
    g = torch.Generator().manual_seed(seed)

    def r(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    position, spot_dir, cutoff, exponent = _light_geometry(g, b, m, kinds)
    lights = Lights(
        position=position,
        diffuse=0.2 + r(b, m, 3),
        specular=0.2 + r(b, m, 3),
        ambient=0.2 * r(b, m, 3) if ambient else None,
        attenuation=torch.cat([1 + r(b, m, 1), 0.2 * r(b, m, 1), 0.05 * r(b, m, 1)], -1) if attenuation else None,
        spot_direction=spot_dir if "spot" in kinds else None,
        spot_cos_cutoff=cutoff if "spot" in kinds else None,
        spot_exponent=exponent if "spot" in kinds else None,
    )
    return lights.to(device=device, dtype=dtype)


def random_material(b: int, h: int, w: int, *, per_pixel: bool = True, device: torch.device | str = "cpu",
                    dtype: torch.dtype = torch.float64, seed: int = 2, max_shininess: float = 64.0) -> Material:
    """Random RGB material maps (per pixel) or colours (per batch element), with emission.

    Args:
        b, h, w: batch, height and width.
        per_pixel: ``(b, C, h, w)`` maps; else ``(b, C, 1, 1)``.
        device, dtype: of the material tensors.
        seed: seed of the private generator.
        max_shininess: shininess is uniform in ``[1, 1 + max_shininess)``.

    Returns:
        :class:`~torchphong.Material`: ambient in ``[0, 0.3)``, diffuse and specular in ``[0, 1)``, emission in
        ``[0, 0.05)``.

    Example:
        >>> mat = random_material(2, 3, 4, per_pixel=False)
        >>> mat.diffuse.shape, mat.shininess.shape
        (torch.Size([2, 3, 1, 1]), torch.Size([2, 1, 1, 1]))
    """
    g = torch.Generator().manual_seed(seed)
    sh = (b, 3, h, w) if per_pixel else (b, 3, 1, 1)
    sh1 = (b, 1, h, w) if per_pixel else (b, 1, 1, 1)

    def r(shape: tuple[int, ...]) -> Tensor:
        return torch.rand(*shape, generator=g, dtype=torch.float64).to(device, dtype)

    return Material(0.3 * r(sh), r(sh), r(sh), 1 + max_shininess * r(sh1), emission=0.05 * r(sh))


_MATERIAL_LAYOUTS = ("per-pixel", "per-batch", "shared")


def example_inputs(
    batch: int = 2,
    height: int = 5,
    width: int = 7,
    num_lights: int = 3,
    *,
    materials: str = "per-pixel",
    edge_cases: bool = False,
    dtype: torch.dtype = torch.float32,
    seed: int = 0,
    max_shininess: float = 256.0,
    visibility: bool = False,
) -> dict[str, Tensor]:
    r"""Random inputs of the ONNX graph interface, in :data:`~torchphong.onnx.INPUT_NAMES` order.

    Scenes mix point, directional and spot lights (with attenuation and ambient), place the camera in front
    of the surface and mask about a fifth of the pixels. All draws come from one generator: the G-buffer as
    :func:`.random_gbuffer` draws it, the camera, the light geometry as :func:`.random_lights` draws it, then
    the rest.

    Args:
        batch, height, width, num_lights: ``B``, ``H``, ``W`` (>= 1) and ``M`` (>= 0).
        materials: ``"per-pixel"`` (``(B, 3, H, W)`` maps), ``"per-batch"`` (``(B, 3, 1, 1)``) or ``"shared"``
            (batch 1, grey ``(1, 1, 1, 1)`` ambient and specular, ``(1, 3, H, W)`` diffuse, mask ``(1, 1, H, W)``).
        edge_cases: add the cases where the maths has guards: zero-length and back-facing normals, a light on a
            surface point, the camera on a surface point, grazing light, shininess 0, in (0, 1) and at the
            maximum, a spot exponent 0, an empty mask for one batch element (``B >= 2``).
        dtype: float32 or float16.
        seed: seed of a private generator (the global RNG is untouched).
        max_shininess: shininess is drawn log-uniformly in ``[0, max_shininess]``.
        visibility: add ``light_visibility`` ``(B, M, H, W)`` (the input of a graph exported with
            ``visibility=True``): about a third of the pixel-lights 0 (shadowed), a third 1, the rest soft.
            Drawn after everything else, so the other inputs are those of ``visibility=False``.

    Returns:
        A dict name -> tensor, ready for :class:`~torchphong.onnx.ShadingGraph` (``graph(**inputs)``) and
        :func:`~torchphong.onnx.run`.

    Example:
        >>> x = example_inputs(batch=3, height=4, width=6, num_lights=8, materials="per-batch")
        >>> x["light_position"].shape, x["material_diffuse"].shape
        (torch.Size([3, 8, 4]), torch.Size([3, 3, 1, 1]))
    """
    for name, value, low in (("batch", batch, 1), ("height", height, 1), ("width", width, 1),
                             ("num_lights", num_lights, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name}: expected an int >= {low}, got {value!r}")
    if materials not in _MATERIAL_LAYOUTS:
        raise ValueError(f"materials: expected 'per-pixel', 'per-batch' or 'shared', got {materials!r}")
    dtype_name(dtype)
    b, h, w, m = batch, height, width, num_lights
    g = torch.Generator().manual_seed(seed)

    def rand(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    def randn(*shape: int) -> Tensor:
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    normal, position = _gbuffer(g, b, h, w)
    camera = torch.cat([randn(b, 2) * 0.5, 3 + rand(b, 1)], dim=1)
    light_position, spot_direction, cos_cutoff, exponent = _light_geometry(g, b, m, ("point", "directional", "spot"))
    attenuation = torch.cat([1 + rand(b, m, 1), 0.2 * rand(b, m, 1), 0.05 * rand(b, m, 1)], dim=-1)

    if materials == "per-pixel":
        c3, c1 = (b, 3, h, w), (b, 1, h, w)
        shapes = {"material_ambient": c3, "material_diffuse": c3, "material_specular": c3,
                  "material_emission": c3, "material_shininess": c1}
        mask_shape = (b, 1, h, w)
    elif materials == "per-batch":
        c3, c1 = (b, 3, 1, 1), (b, 1, 1, 1)
        shapes = {"material_ambient": c3, "material_diffuse": c3, "material_specular": c3,
                  "material_emission": c3, "material_shininess": c1}
        mask_shape = (b, 1, h, w)
    else:
        shapes = {"material_ambient": (1, 1, 1, 1), "material_diffuse": (1, 3, h, w),
                  "material_specular": (1, 1, 1, 1), "material_emission": (1, 3, 1, w),
                  "material_shininess": (1, 1, h, 1)}
        mask_shape = (1, 1, h, w)
    scale = {"material_ambient": 0.3, "material_diffuse": 1.0, "material_specular": 1.0,
             "material_emission": 0.05}
    mats = {k: scale[k] * rand(*s) for k, s in shapes.items() if k != "material_shininess"}
    # Log-uniform shininess, so that broad and tight highlights are both common.
    mats["material_shininess"] = torch.expm1(rand(*shapes["material_shininess"]) * math.log1p(max_shininess))
    mask = (rand(*mask_shape) > 0.2).to(torch.float64)

    x = {
        "normal": normal, "position": position, "camera_position": camera,
        "light_position": light_position, "light_diffuse": 0.2 + rand(b, m, 3),
        "light_specular": 0.2 + rand(b, m, 3), "light_ambient": 0.2 * rand(b, m, 3),
        "light_attenuation": attenuation, "light_spot_direction": spot_direction,
        "light_spot_cos_cutoff": cos_cutoff, "light_spot_exponent": exponent,
        **mats, "ambient_light": 0.1 * rand(b, 3), "mask": mask,
    }
    if edge_cases:
        _add_edge_cases(x)
    names = INPUT_NAMES
    if visibility:
        u = rand(b, m, h, w)
        # Hard shadows (0), lit (1) and soft values in between: exact 0 and 1 are what ray casting gives.
        x["light_visibility"] = torch.where(u < 1 / 3, 0.0, torch.where(u > 2 / 3, 1.0, rand(b, m, h, w)))
        names = (*INPUT_NAMES, "light_visibility")
    return {k: x[k].to(dtype).contiguous() for k in names}


def _add_edge_cases(x: dict[str, Tensor]) -> None:
    """Overwrite a few pixels and lights of ``x`` (float64, in place) with the guarded cases of the maths."""
    n, p = x["normal"].flatten(2), x["position"].flatten(2)  # views: (B, 3, P)
    b, _, pixels = n.shape
    m = x["light_position"].shape[1]
    k = 0

    def pixel() -> int:
        nonlocal k
        k += 1
        return (k - 1) % pixels

    n[:, :, pixel()] = 0.0                                     # zero-length normal
    n[:, :, pixel()] = torch.tensor([0.0, 0.0, -1.0])          # faces away from the camera
    i = pixel()                                                # camera exactly on a surface point
    if b >= 1:
        p[0, :, i] = x["camera_position"][0]
    i = pixel()                                                # light 0 exactly on a surface point
    if m >= 1:
        x["light_position"][:, 0, :3] = p[:, :, i]
        x["light_position"][:, 0, 3] = 1.0
    if m >= 2:                                                 # grazing directional light (L.N = 0 exactly)
        i = pixel()
        n[:, :, i] = torch.tensor([0.0, 0.0, 1.0])
        x["light_position"][:, 1] = torch.tensor([1.0, 0.0, 0.0, 0.0])
    if m >= 3:                                                 # spot with exponent 0 and a 45 degree cone
        x["light_spot_exponent"][:, 2] = 0.0
        x["light_spot_cos_cutoff"][:, 2] = math.cos(math.pi / 4)
    shin = x["material_shininess"].flatten(2)
    cols = shin.shape[-1]
    shin[..., 0] = 0.0                                         # shininess 0: 0^0 must not light the back
    shin[..., min(1, cols - 1)] = 0.5                          # below 1: the pow's derivative is unbounded at 0
    shin[..., min(2, cols - 1)] = 256.0
    if x["mask"].shape[0] >= 2:                                # a batch element with no foreground at all
        x["mask"][1] = 0.0
