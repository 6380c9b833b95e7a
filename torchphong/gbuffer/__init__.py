"""G-buffers: the per-pixel surface description that :func:`torchphong.shade` consumes, and where they come from.

- :class:`GBuffer`, the dataclass every source returns (``gbuffer.buffer``);
- :func:`from_mesh`: ray casting triangle meshes (trimesh: Embree through ``embreex`` when installed, its
  pure-numpy intersector otherwise) seen by kornia ``PinholeCamera`` s, and :func:`load_meshes`
  (``gbuffer.mesh``);
- :func:`from_depth`: depth maps unprojected with kornia's own depth geometry
  (:func:`kornia.geometry.depth.depth_to_3d_v2`, :func:`kornia.geometry.depth.depth_to_normals`;
  ``gbuffer.depth``);
- :func:`visibility`: hard shadows, by shadow rays through the same meshes (``gbuffer.shadows``).

Every source returns world-frame positions and unit normals facing the side the camera sees, so that
``gbuffer.shade(camera_position, lights)`` or ``tp.shade(**gbuffer, ...)`` needs nothing else.
"""

from __future__ import annotations

from .buffer import GBuffer
from .depth import from_depth
from .mesh import BACKENDS, DEFAULT_MATERIAL, NORMALS, available_backends, from_mesh, load_meshes
from .shadows import SHADOW_BIAS, visibility

__all__ = ["GBuffer", "from_mesh", "from_depth", "visibility", "load_meshes", "BACKENDS", "NORMALS",
           "DEFAULT_MATERIAL", "SHADOW_BIAS", "available_backends"]
