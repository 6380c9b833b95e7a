"""Hard shadows: :func:`visibility`, which lights each pixel of a G-buffer sees, by shadow rays through meshes.

The rays are cast with the same mesh loading and ray casting as :func:`~torchphong.gbuffer.from_mesh`; the
result is :func:`torchphong.shade`'s ``visibility`` argument.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from .._checks import check_bias, check_shadow_inputs
from ..lights import Lights
from .buffer import GBuffer
from .mesh import MAX_COORDINATE, _check_backend, _PackedScene, _scene_groups

if TYPE_CHECKING:  # trimesh is the optional ``[mesh]`` extra: imported when a mesh is used
    import trimesh

__all__ = ["visibility", "SHADOW_BIAS"]

# The default shadow-ray offset, relative to the scene's size (see visibility): float32 ray casting places a hit
# within about 1e-7 of the coordinates' magnitude, so 1e-4 clears that with a wide margin while staying far
# below any feature a shadow should resolve.
SHADOW_BIAS = 1e-4


def _scene_size(scenes: list[list[list[trimesh.Trimesh]]], positions: np.ndarray) -> float:
    """The largest of the meshes' bounding-box diagonal and the magnitude of any coordinate (meshes and pixels)."""
    vertices = [np.asarray(m.vertices, dtype=np.float64) for scene in scenes for g in scene for m in g]
    points = np.concatenate([v[np.isfinite(v).all(1) & (np.abs(v) <= MAX_COORDINATE).all(1)] for v in vertices]
                            + [positions.reshape(-1, 3)])
    if len(points) == 0:
        return 1.0
    size = max(float(np.linalg.norm(points.max(0) - points.min(0))), float(np.abs(points).max()))
    return size if size > 0 else 1.0


def visibility(
    gbuffer: GBuffer,
    lights: Lights,
    meshes: Any,
    *,
    bias: float | None = None,
    backend: str = "auto",
    progress: bool = False,
) -> Tensor:
    r"""Hard shadows: which lights each pixel of a G-buffer sees, by casting shadow rays through the meshes.

    For every foreground pixel and light with :math:`\hat N\cdot\hat L > 0` (the others get no direct light,
    so no ray is cast for them) one ray leaves the surface point, offset by ``bias`` along the normal, toward
    the light: for a point or spot light (``w = 1``) the segment up to the light's position, for a directional
    light (``w = 0``) the half-line along its direction. The light is visible (1) if no triangle of ``meshes``
    crosses it, else 0. The result is ``tp.shade``'s ``visibility`` argument.

    Args:
        gbuffer: a :class:`GBuffer` ``(B, ., H, W)``, for instance from :func:`~torchphong.gbuffer.from_mesh`
            on the same meshes.
        lights: :class:`~torchphong.Lights` with batch 1 or ``B`` (spot lights use their position, as point
            lights do; their cone is the shading's business).
        meshes: the occluders, in any form :func:`~torchphong.gbuffer.from_mesh` takes: a path, a
            ``trimesh.Trimesh`` or ``Scene``, a sequence of those, or one such scene per batch element.
        bias: how far shadow rays start off the surface, along its normal, in world units, so that a surface
            does not shadow itself through the rounding of its own hit point (shadow acne). Default
            ``1e-4 * size``, with ``size`` the larger of the meshes' bounding-box diagonal and the largest
            coordinate magnitude of meshes and pixels: it scales with the scene, and with its distance from the
            origin, where float32 rounding grows. Raise it if a curved, coarsely tessellated mesh shows acne near
            its terminator; contact shadows thinner than ``bias`` are lost.
        backend: ``"embree"``, ``"numpy"`` or ``"auto"``, as for :func:`~torchphong.gbuffer.from_mesh`.
        progress: show a progress bar (tqdm) over batch elements and lights.

    Returns:
        ``(B', M, H, W)`` in ``{0, 1}``, in the dtype and on the device of ``gbuffer.position``, with ``B'`` the
        broadcast of the G-buffer's and the lights' batch sizes; 1 on background pixels and where
        :math:`\hat N\cdot\hat L \le 0` (no ray needed: those pixel-lights get no direct light anyway).

    Raises:
        TypeError: a ``gbuffer`` or ``lights`` of the wrong type.
        ValueError: batch sizes that do not broadcast, a negative or non-finite ``bias``, an unknown backend,
            or meshes :func:`~torchphong.gbuffer.from_mesh` would refuse.

    Note:
        Not differentiable (a ray test); the shading with it is, in every input including the visibility.

    Example:
        >>> import trimesh
        >>> import torchphong as tp
        >>> from torchphong.camera import look_at
        >>> from torchphong.gbuffer import from_mesh
        >>> scene = [trimesh.creation.box((4.0, 4.0, 0.1)), trimesh.creation.icosphere(radius=0.5)]
        >>> _ = scene[0].apply_translation((0.0, 0.0, -0.55))  # a floor under the ball
        >>> g = from_mesh(scene, look_at((0.0, -3.0, 3.0), height=32, width=32))
        >>> sun = tp.Lights.directional(torch.tensor([[[0.0, 0.0, 1.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        >>> vis = visibility(g, sun, scene)
        >>> vis.shape, bool((vis == 0).any())
        (torch.Size([1, 1, 32, 32]), True)
    """
    batch = check_shadow_inputs(gbuffer, lights, GBuffer, Lights)
    _check_backend(backend)
    b_g, _, height, width = gbuffer.position.shape
    b_l = lights.batch_size
    num = lights.num_lights
    scenes = _scene_groups(meshes, batch)
    dtype, device = gbuffer.position.dtype, gbuffer.position.device
    position = gbuffer.position.detach().double().cpu().permute(0, 2, 3, 1).reshape(b_g, -1, 3).numpy()
    normal = gbuffer.normal.detach().double().cpu().permute(0, 2, 3, 1).reshape(b_g, -1, 3).numpy()
    mask = gbuffer.mask.detach().cpu().reshape(gbuffer.mask.shape[0], -1).numpy() != 0
    light_pos = lights.position.detach().double().cpu().numpy()  # (b, M, 4)
    if bias is None:
        rows = max(b_g, mask.shape[0])
        fg_points = np.broadcast_to(position, (rows, *position.shape[1:]))[np.broadcast_to(mask, (rows, mask.shape[1]))]
        bias = SHADOW_BIAS * _scene_size(scenes, fg_points)
    else:
        bias = check_bias(bias)
    out = np.ones((batch, num, height * width))
    if num == 0:
        return torch.from_numpy(out.reshape(batch, 0, height, width)).to(dtype=dtype, device=device)
    # Only the occluders' geometry is needed: flat normals are the cheapest to prepare.
    packed = [_PackedScene(s, ["flat"] * len(s), backend) for s in scenes]
    steps: Any = [(b, m) for b in range(batch) for m in range(num)]
    if progress:
        from tqdm.auto import tqdm
        steps = tqdm(steps, desc="shadow rays", unit="light")
    for b, m in steps:
        p, n = position[b if b_g > 1 else 0], normal[b if b_g > 1 else 0]
        fg = mask[b if mask.shape[0] > 1 else 0]
        xyz, w = light_pos[b if b_l > 1 else 0, m, :3], light_pos[b if b_l > 1 else 0, m, 3]
        to_light = (xyz[None] - p) if w != 0 else np.broadcast_to(xyz, p.shape)
        length = np.linalg.norm(to_light, axis=1)
        direction = to_light / np.maximum(length, 1e-300)[:, None]
        ray = np.flatnonzero(fg & (np.einsum("nc,nc->n", n, direction) > 0) & (length > 0))
        if len(ray) == 0:
            continue
        origin = p[ray] + bias * n[ray]
        if w != 0:
            # Re-aim from the offset origin so the segment still ends exactly at the light.
            seg = xyz[None] - origin
            reach = np.linalg.norm(seg, axis=1)
            dirs = seg / np.maximum(reach, 1e-300)[:, None]
        else:
            reach, dirs = np.full(len(ray), np.inf), direction[ray]
        hit = packed[b if len(packed) > 1 else 0].cast(origin, dirs)
        distance = np.linalg.norm(hit["position"] - origin, axis=1)
        blocked = (hit["face"] >= 0) & (distance < reach)
        out[b, m, ray[blocked]] = 0.0
    return torch.from_numpy(out.reshape(batch, num, height, width)).to(dtype=dtype, device=device)

