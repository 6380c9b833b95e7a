"""The built-in default scene: trimesh primitives on a ground plane, three coloured lights, one camera.

A sphere (shiny red), a torus (matte gold) and a box (semi-gloss blue) stand on a grey matte ground plane, lit
by a warm point light, a cool directional light and a green spot light. World frame: y up, the ground is the
plane y = 0, the camera looks at the objects from +z. ``torchphong render`` with no arguments renders it; the
tests and the fitting examples use it as a scene with known ground-truth materials.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from kornia.geometry.camera import PinholeCamera
from torch import Tensor

from ..camera import camera_position, look_at
from ..gbuffer import GBuffer, from_mesh, visibility
from ..gbuffer.mesh import _trimesh
from ..lights import Lights
from ..material import Material
from .file import SceneDescription

__all__ = ["Scene", "default_scene", "default_meshes", "default_materials", "default_lights", "DEFAULT_EYE",
           "DEFAULT_TARGET", "DEFAULT_FOV"]

# Where the default camera sits and looks (world frame).
DEFAULT_EYE = (0.0, 2.3, 7.0)
DEFAULT_TARGET = (0.0, 0.5, -0.2)
DEFAULT_FOV = 40.0


@dataclass(eq=False)
class Scene:
    """A G-buffer together with what shades it: lights, camera and ground-truth materials.

    Attributes:
        gbuffer: the :class:`~torchphong.GBuffer` (``B = 1``), per-pixel material maps in ``gbuffer.material``
            and ``gbuffer.material_id`` ``(B, 1, H, W)`` int64, the index into ``materials`` (-1 on background).
        lights: :class:`~torchphong.Lights`, ``(B, M, ...)``, world frame.
        camera: kornia ``PinholeCamera`` the G-buffer was cast from.
        camera_position: ``(B, 3)`` camera centre, world frame.
        materials: one :class:`~torchphong.Material` per material id (each field a float or a ``(3,)`` tensor).
        ambient_light: ``(3,)`` global ambient intensity.
        meshes: the ``trimesh.Trimesh`` objects, one per material id (world frame), to cast other views.
    """

    gbuffer: GBuffer
    lights: Lights
    camera: PinholeCamera
    camera_position: Tensor
    materials: list[Material]
    ambient_light: Tensor
    meshes: list[Any] = field(default_factory=list)

    def render(self, model: str = "phong", *, lights: Lights | None = None, material: Material | None = None,
               background: Tensor | None = None, shadows: bool = False, **kwargs) -> Tensor:
        """The shaded ``(B, 3, H, W)`` linear image: :func:`torchphong.shade` of this scene.

        Args:
            model: ``"phong"``, ``"blinn-phong"`` or ``"phong-fast"``.
            lights: other lights than the scene's (for instance moved ones).
            material: other per-pixel materials than the G-buffer's maps (for instance ones being fitted).
            background: ``(3,)`` colour of background pixels; default a dark blue-grey.
            shadows: cast shadow rays through :attr:`meshes` (:func:`~torchphong.gbuffer.visibility`) and shade
                with them (ignored when ``kwargs`` has a ``visibility`` of its own).
            kwargs: more :func:`torchphong.shade` options (``squarings``, ``lambda_form``, ``two_sided``,
                ``visibility``).
        """
        g = self.gbuffer
        lights = self.lights if lights is None else lights
        if background is None:
            background = torch.tensor([0.02, 0.022, 0.03], dtype=g.position.dtype, device=g.position.device)
        if shadows and kwargs.get("visibility") is None:
            if not self.meshes:
                raise ValueError("shadows: this scene has no meshes to cast shadow rays through")
            kwargs["visibility"] = visibility(g, lights, self.meshes)
        return g.shade(self.camera_position, lights, material, ambient_light=self.ambient_light, model=model,
                       background=background, **kwargs)

    def description(self) -> SceneDescription:
        """What :func:`torchphong.scene.save` writes for this scene: its lights, camera, materials and ambient light.

        The meshes are described as ``"default"`` (the built-in scene's, :func:`default_meshes`): a scene file
        names mesh files, and this scene holds ``trimesh`` objects, not files.

        Returns:
            A :class:`~torchphong.scene.SceneDescription` with the model ``"phong"`` (the model is not part of a
            :class:`Scene`; set ``model`` on the result for another).

        Example:
            >>> d = default_scene(24, 32).description()
            >>> d.lights.num_lights, len(d.materials), d.camera.batch_size, d.meshes
            (3, 4, 1, 'default')
        """
        return SceneDescription(lights=self.lights, materials=list(self.materials), ambient_light=self.ambient_light,
                                camera=self.camera, meshes="default")


def default_meshes() -> list[Any]:
    """The default scene's meshes, world frame: sphere, torus, box, ground (material ids 0..3).

    Example:
        >>> [len(m.faces) for m in default_meshes()]
        [5120, 2048, 12, 12]
    """
    trimesh = _trimesh()  # the [mesh] extra: a missing trimesh is one ImportError that names it
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.75)
    sphere.apply_translation((-1.35, 0.75, 0.3))
    # A torus leaning back 60 degrees from upright, resting on the ground.
    torus = trimesh.creation.torus(major_radius=0.6, minor_radius=0.24, major_sections=64, minor_sections=16)
    torus.apply_transform(trimesh.transformations.rotation_matrix(math.radians(30.0), (1.0, 0.0, 0.0)))
    torus.apply_translation((1.35, -torus.bounds[0, 1], 0.5))
    box = trimesh.creation.box(extents=(0.9, 0.9, 0.9))
    box.apply_transform(trimesh.transformations.rotation_matrix(math.radians(30.0), (0.0, 1.0, 0.0)))
    box.apply_translation((0.1, 0.45, -1.1))
    ground = trimesh.creation.box(extents=(12.0, 0.1, 12.0))
    ground.apply_translation((0.0, -0.05, 0.0))
    return [sphere, torus, box, ground]


def default_materials(dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> list[Material]:
    """Ground truth for the default scene's material ids: shiny red, matte gold, semi-gloss blue, matte grey.

    The ambient constant equals the diffuse colour (an object's colour under ambient light).
    """
    def rgb(*v: float) -> Tensor:
        return torch.tensor(v, dtype=dtype, device=device)

    red, gold, blue, grey = rgb(0.8, 0.08, 0.06), rgb(0.85, 0.6, 0.15), rgb(0.12, 0.3, 0.8), rgb(0.3, 0.3, 0.3)
    return [
        Material(ambient=red, diffuse=red, specular=0.9, shininess=80.0),
        Material(ambient=gold, diffuse=gold, specular=0.03, shininess=4.0),
        Material(ambient=blue, diffuse=blue, specular=0.4, shininess=20.0),
        Material(ambient=grey, diffuse=grey, specular=0.05, shininess=8.0),
    ]


def default_lights(center: Sequence[float] = (0.0, 0.45, 0.0), scale: float = 1.0, *,
                   dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> Lights:
    """Three coloured lights of three kinds around ``center``: a warm point light above right, a cool
    directional light from the left and a green spot light from above aimed at ``center``.

    ``scale`` multiplies the light distances (the rig is laid out for objects about 1 unit in size).

    Example:
        >>> default_lights().num_lights
        3
    """
    kw = {"dtype": dtype, "device": device}
    c = torch.tensor(center, **kw)

    def t(*v: float) -> Tensor:
        return torch.tensor(v, **kw).view(1, 1, -1)

    point_pos = c + scale * torch.tensor([2.5, 3.5, 3.0], **kw)
    spot_pos = c + scale * torch.tensor([-0.5, 4.5, -0.5], **kw)
    return Lights.cat([
        Lights.point(point_pos.view(1, 1, 3), t(1.0, 0.86, 0.7), t(1.0, 0.95, 0.85)),
        Lights.directional(t(-1.0, 1.2, 0.6), t(0.22, 0.28, 0.45), t(0.2, 0.25, 0.4)),
        Lights.spot(spot_pos.view(1, 1, 3), (c - spot_pos).view(1, 1, 3), 28.0, 6.0, t(0.3, 0.7, 0.35),
                    t(0.3, 0.6, 0.3)),
    ])


def default_scene(height: int = 256, width: int = 256, *, device: torch.device | str | None = None,
                  dtype: torch.dtype = torch.float32, backend: str = "auto") -> Scene:
    """Ray cast the built-in default scene (see the module docstring) into a :class:`Scene`.

    Args:
        height, width: image size in pixels, > 0.
        device, dtype: of every tensor in the scene.
        backend: ray casting backend for :func:`~torchphong.gbuffer.from_mesh`.

    Returns:
        A :class:`Scene` with ``B = 1``; ``scene.render()`` is the picture ``torchphong render`` writes.

    Example:
        >>> scene = default_scene(48, 64)
        >>> image = scene.render()
        >>> image.shape, sorted(scene.gbuffer.material_id.unique().tolist())
        (torch.Size([1, 3, 48, 64]), [-1, 0, 1, 2, 3])
    """
    camera = look_at(DEFAULT_EYE, DEFAULT_TARGET, height=height, width=width, fov_degrees=DEFAULT_FOV,
                     dtype=torch.float64)
    meshes = default_meshes()
    materials = default_materials(dtype, device)
    gbuffer = from_mesh(meshes, camera, materials=materials, normals="auto",
                        backend=backend, device=device, dtype=dtype)
    cam = PinholeCamera(*(x.to(device=device, dtype=dtype) for x in (camera.intrinsics, camera.extrinsics,
                                                                      camera.height, camera.width)))
    return Scene(
        gbuffer=gbuffer,
        lights=default_lights(DEFAULT_TARGET, dtype=dtype, device=device),
        camera=cam,
        camera_position=camera_position(camera).to(device=device, dtype=dtype),
        materials=materials,
        ambient_light=torch.tensor([0.1, 0.1, 0.12], dtype=dtype, device=device),
        meshes=meshes,
    )

