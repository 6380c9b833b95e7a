"""Pinhole cameras for the G-buffer sources: kornia's :class:`~kornia.geometry.camera.PinholeCamera`, built
from a look-at or a camera-to-world pose, and checked.

torchphong does not define a camera type of its own: :func:`torchphong.gbuffer.from_mesh` and
:func:`torchphong.gbuffer.from_depth` take kornia's ``PinholeCamera`` as it is, in kornia's convention
(OpenCV axes: camera ``x`` right, ``y`` down, ``z`` forward; ``(B, 4, 4)`` intrinsics; ``(B, 4, 4)``
world-to-camera extrinsics; integer pixel centres, so a centred principal point is ``((W - 1) / 2, (H - 1) / 2)``).
The helpers here only build such cameras from the two descriptions users usually have; their checks, and
:func:`check_camera` (named here too), are in ``torchphong._checks``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.linalg import inverse_transformation
from torch import Tensor

from ._checks import check_camera, check_focal, check_image_size, check_look_at, check_pose, check_vectors

__all__ = ["look_at", "from_pose", "camera_position", "camera_size", "check_camera"]

_Vec = Tensor | Sequence[float]


def _as_batch(v: _Vec, name: str, dtype: torch.dtype, device: torch.device | str | None) -> Tensor:
    t = v.to(dtype=dtype, device=device) if isinstance(v, Tensor) else torch.tensor(v, dtype=dtype, device=device)
    if t.dim() == 1:
        t = t[None]
    check_vectors(t, name, dtype)
    return t


def _intrinsics(focal: Tensor, height: int, width: int) -> Tensor:
    b = focal.shape[0]
    k = torch.eye(4, dtype=focal.dtype, device=focal.device).repeat(b, 1, 1)
    k[:, 0, 0] = focal
    k[:, 1, 1] = focal
    # kornia's pixel centres are integers: the image centre is at (W - 1) / 2, (H - 1) / 2.
    k[:, 0, 2] = (width - 1) / 2
    k[:, 1, 2] = (height - 1) / 2
    return k


def _focal(fov_degrees: float | None, focal: float | None, height: int) -> float:
    check_focal(fov_degrees, focal)
    if focal is not None:
        return float(focal)
    return 0.5 * height / math.tan(math.radians(fov_degrees) / 2)


def look_at(
    eye: _Vec,
    target: _Vec = (0.0, 0.0, 0.0),
    up: _Vec = (0.0, 1.0, 0.0),
    *,
    height: int = 256,
    width: int = 256,
    fov_degrees: float = 45.0,
    focal: float | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> PinholeCamera:
    """Cameras at ``eye`` looking at ``target``, with ``up`` toward the top of the image.

    Args:
        eye: ``(3,)`` or ``(B, 3)`` camera centres, world frame.
        target: ``(3,)`` or ``(B, 3)`` points the cameras look at.
        up: ``(3,)`` or ``(B, 3)`` world direction that appears upward in the image; must not be parallel to
            ``target - eye``.
        height, width: image size in pixels, > 0.
        fov_degrees: vertical field of view in degrees, in (0, 180); ignored when ``focal`` is given.
        focal: focal length in pixels (``fx = fy``), > 0.

    Returns:
        A batch of ``B`` kornia ``PinholeCamera`` (the largest batch among ``eye``, ``target``, ``up``).

    Example:
        >>> cam = look_at((0.0, 0.0, 3.0), height=32, width=48)
        >>> cam.batch_size, cam.project(torch.zeros(1, 1, 3))
        (1, tensor([[[23.5000, 15.5000]]]))
    """
    check_image_size(height, width)
    f = _focal(fov_degrees, focal, height)
    eye_t, target_t, up_t = (_as_batch(v, n, dtype, device) for v, n in ((eye, "eye"), (target, "target"),
                                                                       (up, "up")))
    b = max(eye_t.shape[0], target_t.shape[0], up_t.shape[0])
    eye_t, target_t, up_t = (v.expand(b, 3) for v in (eye_t, target_t, up_t))
    forward = target_t - eye_t
    right = torch.linalg.cross(forward, up_t, dim=-1)
    check_look_at(eye_t, target_t, up_t, forward, right, dtype)
    forward = forward / forward.norm(dim=-1, keepdim=True)
    right = right / right.norm(dim=-1, keepdim=True)
    down = torch.linalg.cross(forward, right, dim=-1)
    # Rows of R are the camera axes in world coordinates (OpenCV: x right, y down, z forward).
    rot = torch.stack([right, down, forward], dim=1)
    ext = torch.eye(4, dtype=dtype, device=device).repeat(b, 1, 1)
    ext[:, :3, :3] = rot
    ext[:, :3, 3] = -(rot @ eye_t[..., None])[..., 0]
    size = torch.full((b,), float(height), dtype=dtype, device=device), torch.full((b,), float(width), dtype=dtype,
                                                                                    device=device)
    return PinholeCamera(_intrinsics(torch.full((b,), f, dtype=dtype, device=device), height, width), ext, *size)


def from_pose(
    pose: Tensor,
    *,
    height: int = 256,
    width: int = 256,
    fov_degrees: float = 45.0,
    focal: float | None = None,
    convention: str = "opencv",
) -> PinholeCamera:
    """Cameras from ``(B, 4, 4)`` or ``(4, 4)`` camera-to-world poses.

    Args:
        pose: camera-to-world transform: its columns are the camera axes and centre in world coordinates.
        height, width: image size in pixels, > 0.
        fov_degrees: vertical field of view in degrees, in (0, 180); ignored when ``focal`` is given.
        focal: focal length in pixels, > 0.
        convention: the camera axes of ``pose``: ``"opencv"`` (x right, y down, z forward, as kornia) or
            ``"opengl"`` (x right, y up, looking down -z, as trimesh's ``scene.camera_transform`` and Blender).

    Returns:
        A batch of kornia ``PinholeCamera`` whose extrinsics are the inverse of ``pose`` (in OpenCV axes).

    Example:
        >>> pose = torch.eye(4)
        >>> pose[2, 3] = 3.0  # at z = 3, looking down -z (OpenGL camera)
        >>> cam = from_pose(pose, height=32, width=48, convention="opengl")
        >>> cam.project(torch.zeros(1, 1, 3))
        tensor([[[23.5000, 15.5000]]])
    """
    check_pose(pose, convention)
    if pose.dim() == 2:
        pose = pose[None]
    check_image_size(height, width)
    f = _focal(fov_degrees, focal, height)
    if convention == "opengl":
        flip = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=pose.dtype, device=pose.device))
        pose = pose @ flip
    b = pose.shape[0]
    kw = {"dtype": pose.dtype, "device": pose.device}
    return PinholeCamera(_intrinsics(torch.full((b,), f, **kw), height, width), inverse_transformation(pose),
                         torch.full((b,), float(height), **kw), torch.full((b,), float(width), **kw))


def camera_position(camera: PinholeCamera) -> Tensor:
    """``(B, 3)`` camera centres in the world frame, differentiable in the extrinsics.

    Example:
        >>> camera_position(look_at((1.0, 2.0, 3.0)))
        tensor([[1.0000, 2.0000, 3.0000]])
    """
    return inverse_transformation(camera.extrinsics)[:, :3, 3]


def camera_size(camera: PinholeCamera) -> tuple[int, int]:
    """The one ``(H, W)`` every camera of the batch shares (see :func:`check_camera`)."""
    return int(camera.height[0]), int(camera.width[0])
