"""Scenes: the built-in default scene (:mod:`torchphong.scene.default`) and scene files
(:mod:`torchphong.scene.file`), JSON files of lights, cameras, materials and mesh paths.

Example:
    >>> import torchphong as tp
    >>> tp.scene.default_scene(24, 32).render().shape
    torch.Size([1, 3, 24, 32])
"""

from .default import (
    DEFAULT_EYE,
    DEFAULT_FOV,
    DEFAULT_TARGET,
    Scene,
    default_lights,
    default_materials,
    default_meshes,
    default_scene,
)
from .file import SceneDescription, load, save

__all__ = [
    "Scene",
    "default_scene",
    "default_meshes",
    "default_materials",
    "default_lights",
    "DEFAULT_EYE",
    "DEFAULT_TARGET",
    "DEFAULT_FOV",
    "SceneDescription",
    "load",
    "save",
]
