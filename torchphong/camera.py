"""Pinhole cameras for the G-buffer sources: kornia's :class:`~kornia.geometry.camera.PinholeCamera`, built
from a look-at or a camera-to-world pose, and checked.

torchphong does not define a camera type of its own: :func:`torchphong.gbuffer.from_mesh` and
:func:`torchphong.gbuffer.from_depth` take kornia's ``PinholeCamera`` as it is, in kornia's convention
(OpenCV axes: camera ``x`` right, ``y`` down, ``z`` forward; ``(B, 4, 4)`` intrinsics; ``(B, 4, 4)``
world-to-camera extrinsics; integer pixel centres, so a centred principal point is ``((W - 1) / 2, (H - 1) / 2)``).
The helpers here only build such cameras from the two descriptions users usually have.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.linalg import inverse_transformation
from torch import Tensor

__all__ = ["look_at", "from_pose", "camera_position", "camera_size", "check_camera"]

_Vec = Tensor | Sequence[float]


def _as_batch(v: _Vec, name: str, dtype: torch.dtype, device: torch.device | str | None) -> Tensor:
    t = v.to(dtype=dtype, device=device) if isinstance(v, Tensor) else torch.tensor(v, dtype=dtype, device=device)
    if t.dim() == 1:
        t = t[None]
    if t.dim() != 2 or t.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (3,) or (B, 3), got {tuple(t.shape)}")
    # Checked after the cast: a float64 value beyond the float32 range becomes inf here, and a NaN would
    # otherwise give a camera that silently sees nothing.
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: expected finite coordinates in {dtype}, got {t.tolist()}")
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
    if focal is not None:
        if not focal > 0:
            raise ValueError(f"focal: expected a positive focal length in pixels, got {focal}")
        return float(focal)
    if fov_degrees is None or not 0 < fov_degrees < 180:
        raise ValueError(f"fov_degrees: expected a vertical field of view in (0, 180) degrees, got {fov_degrees}")
    return 0.5 * height / math.tan(math.radians(fov_degrees) / 2)


def _check_size(height: int, width: int) -> None:
    if int(height) <= 0 or int(width) <= 0:
        raise ValueError(f"height, width: expected a positive image size, got {height}x{width}")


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
    _check_size(height, width)
    f = _focal(fov_degrees, focal, height)
    eye_t, target_t, up_t = (_as_batch(v, n, dtype, device) for v, n in ((eye, "eye"), (target, "target"),
                                                                       (up, "up")))
    b = max(eye_t.shape[0], target_t.shape[0], up_t.shape[0])
    eye_t, target_t, up_t = (v.expand(b, 3) for v in (eye_t, target_t, up_t))
    forward = target_t - eye_t
    right = torch.linalg.cross(forward, up_t, dim=-1)
    if bool((up_t.norm(dim=-1) == 0).any()):
        raise ValueError(f"up: expected a non-zero direction, got {up_t.tolist()}")
    if bool((forward.norm(dim=-1) == 0).any()):
        raise ValueError(f"eye, target: expected target != eye, got eye {eye_t.tolist()} and target "
                         f"{target_t.tolist()}")
    lengths = torch.stack([forward.norm(dim=-1), up_t.norm(dim=-1), right.norm(dim=-1)])
    if not bool(torch.isfinite(lengths).all()):
        raise ValueError(f"eye, target, up: the camera axes overflow {dtype} (coordinates too large), got eye "
                         f"{eye_t.tolist()}, target {target_t.tolist()} and up {up_t.tolist()}")
    # The sine of the angle between up and the view: below 1e-6 the right axis is rounding noise.
    if bool((lengths[2] <= 1e-6 * lengths[0] * lengths[1]).any()):
        raise ValueError(f"eye, target, up: expected up not parallel to target - eye, got up {up_t.tolist()} "
                         f"and target - eye {forward.tolist()}")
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
    if not isinstance(pose, Tensor) or not pose.is_floating_point():
        raise TypeError(f"pose: expected a floating point tensor, got {type(pose).__name__}")
    if pose.dim() == 2:
        pose = pose[None]
    if pose.dim() != 3 or pose.shape[-2:] != (4, 4):
        raise ValueError(f"pose: expected shape (4, 4) or (B, 4, 4), got {tuple(pose.shape)}")
    if convention not in ("opencv", "opengl"):
        raise ValueError(f"convention: expected 'opencv' or 'opengl', got {convention!r}")
    _check_size(height, width)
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


def check_camera(camera: object, name: str = "camera") -> tuple[int, int]:
    """Check a kornia ``PinholeCamera`` for use as a G-buffer source and return its image size ``(H, W)``.

    Raises ``TypeError`` for another type and ``ValueError`` for a batch whose image sizes differ, a zero-size
    image, a non-positive focal length, non-finite intrinsics or extrinsics, or extrinsics that are not a
    world-to-camera rigid transform (a 3x3 rotation, so also not singular and not a reflection, which would
    mirror the image, and the bottom row ``(0, 0, 0, 1)``:
    :func:`camera_position` and kornia's unprojection rely on it). It reads values of the small camera tensors
    (a host sync), so it runs once per G-buffer, not per pixel.

    Example:
        >>> check_camera(look_at((0.0, 0.0, 3.0), height=32, width=48))
        (32, 48)
    """
    if not isinstance(camera, PinholeCamera):
        raise TypeError(f"{name}: expected a kornia.geometry.camera.PinholeCamera, got {type(camera).__name__}")
    if camera.intrinsics.dim() != 3:
        raise ValueError(f"{name}: expected (B, 4, 4) intrinsics, got {tuple(camera.intrinsics.shape)}")
    heights, widths = camera.height.round().long(), camera.width.round().long()
    if bool((heights != heights[0]).any()) or bool((widths != widths[0]).any()):
        raise ValueError(f"{name}: expected one image size for the whole batch, got heights "
                         f"{heights.tolist()} and widths {widths.tolist()}")
    h, w = int(heights[0]), int(widths[0])
    if h <= 0 or w <= 0:
        raise ValueError(f"{name}: expected a positive image size, got {h}x{w}")
    fx, fy = camera.fx, camera.fy
    if not bool(torch.isfinite(fx).all() and torch.isfinite(fy).all() and (fx > 0).all() and (fy > 0).all()):
        raise ValueError(f"{name}: expected positive focal lengths, got fx={fx.tolist()} fy={fy.tolist()}")
    _check_extrinsics(camera, name)
    return h, w




def _rigid_tolerance(dtype: torch.dtype) -> float:
    """How far ``R R^T`` may be from the identity: lenient (a rotation once stored in bfloat16 passes), since the
    check is there for singular, scaled and garbage matrices, not to police rounding."""
    return max(2e-2, 32 * torch.finfo(dtype).eps)


def _check_extrinsics(camera: PinholeCamera, name: str) -> None:
    """Finite intrinsics, and extrinsics that are a rigid world-to-camera transform (see :func:`check_camera`)."""
    if not bool(torch.isfinite(camera.intrinsics).all()):
        raise ValueError(f"{name}: expected finite intrinsics, got {camera.intrinsics.tolist()}")
    ext = camera.extrinsics
    if ext.dim() != 3 or ext.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected (B, 4, 4) extrinsics, got {tuple(ext.shape)}")
    if not bool(torch.isfinite(ext).all()):
        raise ValueError(f"{name}: expected finite extrinsics, got {ext.tolist()}")
    tol = _rigid_tolerance(ext.dtype)
    ext = ext.detach().double()
    rot = ext[:, :3, :3]
    eye = torch.eye(3, dtype=ext.dtype, device=ext.device)
    off = (rot @ rot.transpose(-1, -2) - eye).abs().amax((-2, -1))
    bottom = ext[:, 3] - torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=ext.dtype, device=ext.device)
    if bool((off > tol).any()) or bool((bottom.abs() > tol).any()):
        raise ValueError(f"{name}: expected world-to-camera extrinsics [R | t; 0 0 0 1] with R a rotation, got "
                         f"singular values of R {torch.linalg.svdvals(rot).tolist()} and bottom row "
                         f"{ext[:, 3].tolist()}")
    # R R^T = I holds for reflections too; det R = -1 would render the scene mirrored. Past the check above,
    # det R is within a few per cent of +1 or -1, so its sign alone decides.
    det = torch.linalg.det(rot)
    if bool((det < 0).any()):
        raise ValueError(f"{name}: expected world-to-camera extrinsics with R a rotation (det R = +1), got a "
                         f"reflection: det R = {[round(d, 4) for d in det.tolist()]}")
