"""G-buffers from depth maps: :func:`from_depth`, with kornia's own depth geometry.

Points come from :func:`kornia.geometry.depth.depth_to_3d_v2` and normals from
:func:`kornia.geometry.depth.depth_to_normals`; unlike ray casting, the result is differentiable in the depth.
"""

from __future__ import annotations

import torch
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.depth import depth_to_3d_v2, depth_to_normals
from kornia.geometry.linalg import inverse_transformation
from torch import Tensor

from .._checks import check_depth, check_depth_camera, check_depth_mask, check_focal_lengths, values_readable
from ..material import Material
from .buffer import GBuffer

__all__ = ["from_depth"]


def from_depth(
    depth: Tensor,
    camera: PinholeCamera | Tensor,
    *,
    mask: Tensor | None = None,
    material: Material | None = None,
) -> GBuffer:
    r"""Positions and normals from a depth map, with kornia's depth geometry; differentiable in ``depth``.

    Points come from :func:`kornia.geometry.depth.depth_to_3d_v2` and normals from
    :func:`kornia.geometry.depth.depth_to_normals` (Sobel tangents of the point map), flipped to face the camera
    and, for a ``PinholeCamera``, rotated into the world frame.

    Args:
        depth: ``(B, 1, H, W)`` camera-frame z (kornia's convention), ``H, W >= 2``. Pixels with depth
            ``<= 0`` or not finite are background.
        camera: a kornia ``PinholeCamera`` (results in its world frame; batch 1 or ``B``), or ``(B, 3, 3)`` /
            ``(B, 4, 4)`` intrinsics (results in the camera frame: x right, y down, z forward). Focal lengths
            must be positive; intrinsics tensors are checked where their values are free to read (on CPU,
            outside a trace).
        mask: ``(B, 1, H, W)`` bool; ``False`` marks more background pixels (for instance a segmentation).
        material: material to attach as ``gbuffer.material`` (for ``gbuffer.shade``).

    Returns:
        A :class:`GBuffer` with ``(B, 3, H, W)`` ``position`` and unit ``normal`` facing the camera (0 on
        background), ``(B, 1, H, W)`` bool ``mask`` and ``depth`` (0 on background), in ``depth.dtype``.

    Note:
        Sobel normals mix the neighbours of a pixel: within one pixel of a depth discontinuity (a silhouette)
        they are not the surface's. Gradients are exactly 0 on background pixels and finite elsewhere.

    Example:
        >>> K = torch.tensor([[[20.0, 0.0, 7.5], [0.0, 20.0, 7.5], [0.0, 0.0, 1.0]]])
        >>> g = from_depth(torch.full((1, 1, 16, 16), 2.0), K)
        >>> g.normal[0, :, 8, 8].tolist()  # a fronto-parallel plane faces the camera (-z in the camera frame)
        [-0.0, -0.0, -1.0]
    """
    check_depth(depth)
    b, _, h, w = depth.shape
    check_depth_camera(camera, b, h, w)
    check_depth_mask(mask, depth)
    extrinsics = None
    if isinstance(camera, PinholeCamera):
        intrinsics, extrinsics = camera.intrinsics[:, :3, :3], camera.extrinsics
    else:
        intrinsics = camera[:, :3, :3]
        # A value check, so only where reading the values is free (CPU, no trace): on an accelerator it would
        # wait for the device, and in a trace the values are symbolic.
        if values_readable(intrinsics):
            check_focal_lengths(intrinsics[:, 0, 0], intrinsics[:, 1, 1], "camera")
    intrinsics = intrinsics.to(depth.dtype).expand(b, 3, 3)

    valid = torch.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid = valid & mask.bool()
    # Background depth becomes 0 *before* the geometry, so NaN/Inf never reach it (nor its gradient).
    d = torch.where(valid, depth, torch.zeros_like(depth))
    points = depth_to_3d_v2(d[:, 0], intrinsics).permute(0, 3, 1, 2)  # (B, 3, H, W), camera frame
    normal = -depth_to_normals(d, intrinsics)  # kornia's normals point away from the camera
    if extrinsics is not None:
        cam_to_world = inverse_transformation(extrinsics.to(depth.dtype)).expand(b, 4, 4)
        rot, trans = cam_to_world[:, :3, :3], cam_to_world[:, :3, 3]
        points = torch.einsum("bij,bjhw->bihw", rot, points) + trans[:, :, None, None]
        normal = torch.einsum("bij,bjhw->bihw", rot, normal)
    zero = torch.zeros((), dtype=depth.dtype, device=depth.device)
    return GBuffer(position=torch.where(valid, points, zero), normal=torch.where(valid, normal, zero), mask=valid,
                   depth=d, material=material)
