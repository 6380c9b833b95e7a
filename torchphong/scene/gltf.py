"""glTF scene files: a ``.gltf`` or ``.glb`` read as a :class:`~torchphong.scene.SceneDescription`.

:func:`torchphong.scene.load` sends a ``.gltf`` or ``.glb`` path here. The file is read with pygltflib (the
``[gltf]`` extra) for what trimesh does not read: the ``KHR_lights_punctual`` lights and the camera, each placed by
its node's world transform. The geometry is the file itself, which trimesh reads when the scene is rendered, with
the base colours it carries. The mapping, field by field, is in ``docs/scene-file.md`` (section "glTF"); in brief:

- a light shines along its node's local ``-Z``; ``diffuse = specular = color * intensity``, the numbers taken as
  they are (glTF's candela and lux become torchphong's unitless intensities); point and spot lights fall off with
  the inverse square of the distance, attenuation ``(0, 0, 1)``, and ``range`` is ignored;
- a spot light's cutoff is ``outerConeAngle`` with exponent 0: a hard edge at the outer cone (the smooth falloff
  from ``innerConeAngle`` has no Phong counterpart, and the inner angle is ignored);
- the first node with a camera gives the camera: a perspective camera's ``yfov`` and the node's pose, ``256``
  pixels high (:data:`DEFAULT_HEIGHT`) and ``aspectRatio`` times that wide;
- no materials (``[]``): the meshes are shaded with the renderer's defaults times the base colours trimesh reads;
  ambient light 0; model ``"phong"``.

A bad file raises one ``ValueError`` line that names the file and the field, such as
``scene.glb: extensions.KHR_lights_punctual.lights[1].spot.outerConeAngle: expected a number <= 1.5708, got 2``.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from kornia.geometry.camera import PinholeCamera

from ..camera import from_pose
from ..lights import Lights
from .file import _CAMERA_DTYPE, _DTYPE, SceneDescription, _Reader, _show

__all__ = ["load_gltf", "SUFFIXES", "DEFAULT_HEIGHT", "EXTENSION", "LIGHT_TYPES"]

SUFFIXES = (".gltf", ".glb")
EXTENSION = "KHR_lights_punctual"
LIGHT_TYPES = ("point", "spot", "directional")

#: The image height of a glTF camera, which has an aspect ratio but no size in pixels (``render --size`` overrides).
DEFAULT_HEIGHT = 256

# glTF's defaults (KHR_lights_punctual): white, intensity 1, a spot's cone from 0 to pi / 4.
_DEFAULT_COLOR = (1.0, 1.0, 1.0)
_DEFAULT_OUTER = math.pi / 4
# The inverse-square law glTF prescribes for point and spot lights: 1 / (0 + 0 d + 1 d^2).
_INVERSE_SQUARE = (0.0, 0.0, 1.0)
# A spot's exponent: 0, full intensity up to a hard edge at the outer cone (see the module docstring).
_SPOT_EXPONENT = 0.0
# Where a node's transform squeezes an axis to (almost) nothing, no direction or camera orientation is left.
_DEGENERATE = 1e-12


def _pygltflib():
    try:
        import pygltflib
    except ImportError:  # an OSError, as for torchphong's other extras: the command line prints it in one line
        raise OSError("reading glTF scene files needs pygltflib, the [gltf] extra: "
                          "pip install 'torchphong[gltf]'") from None
    return pygltflib


def _index(r: _Reader, value: Any, where: str, count: int, what: str) -> int:
    """An index into a list of ``count`` ``what``."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < count:
        raise r.fail(where, f"expected the index of one of the {count} {what}, got {_show(value)}")
    return value


def _local_matrix(r: _Reader, node: Any, where: str) -> np.ndarray:
    """The node's local transform, ``4 x 4``: its ``matrix`` (column-major in the file), else ``T * R * S``."""
    if node.matrix is not None:
        return np.array(r.numbers(list(node.matrix), f"{where}.matrix", 16), dtype=np.float64).reshape(4, 4).T
    t = r.numbers(list(node.translation), f"{where}.translation", 3) if node.translation is not None else [0.0] * 3
    q = r.numbers(list(node.rotation), f"{where}.rotation", 4) if node.rotation is not None else [0.0, 0.0, 0.0, 1.0]
    s = r.numbers(list(node.scale), f"{where}.scale", 3) if node.scale is not None else [1.0] * 3
    norm = math.sqrt(sum(v * v for v in q))
    if norm == 0:
        raise r.fail(f"{where}.rotation", f"expected a unit quaternion [x, y, z, w], got {_show(q)}")
    x, y, z, w = (v / norm for v in q)  # exporters round: a quaternion of length 0.9999 is meant as a unit one
    rotation = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    m = np.eye(4)
    m[:3, :3] = rotation * np.array(s)[None, :]  # R @ diag(s): the scale first, then the rotation
    m[:3, 3] = t
    return m


def _roots(r: _Reader, gltf: Any, count: int) -> tuple[list[int], str]:
    """The root nodes of the scene shown (``scene``, else the first of ``scenes``, else every node that is no
    node's child), and the field that lists them."""
    scenes = gltf.scenes or []
    if gltf.scene is not None or scenes:
        i = _index(r, gltf.scene, "scene", len(scenes), "scenes") if gltf.scene is not None else 0
        nodes = scenes[i].nodes or []
        return [_index(r, n, f"scenes[{i}].nodes[{k}]", count, "nodes") for k, n in enumerate(nodes)], f"scenes[{i}]"
    children = {c for node in gltf.nodes or [] for c in node.children or []}
    return [i for i in range(count) if i not in children], "nodes"


def _world_nodes(r: _Reader, gltf: Any) -> list[tuple[int, np.ndarray]]:
    """``(node index, world matrix)`` for every node of the scene shown, parents before children, in file order."""
    nodes = gltf.nodes or []
    roots, where = _roots(r, gltf, len(nodes))
    out: list[tuple[int, np.ndarray]] = []
    seen: set[int] = set()
    stack = [(i, np.eye(4), where) for i in reversed(roots)]
    while stack:
        i, parent, named_by = stack.pop()
        if i in seen:  # glTF's nodes form trees: a second parent or a cycle would place a node twice, or forever
            raise r.fail(named_by, f"node {i} is reached twice (a node has one parent and no cycles in glTF)")
        seen.add(i)
        world = parent @ _local_matrix(r, nodes[i], f"nodes[{i}]")
        if not np.isfinite(world).all():
            raise r.fail(f"nodes[{i}]", "the world transform (the product of the node's and its parents') overflows")
        out.append((i, world))
        children = nodes[i].children or []
        for k in reversed(range(len(children))):
            c = _index(r, children[k], f"nodes[{i}].children[{k}]", len(nodes), "nodes")
            stack.append((c, world, f"nodes[{i}].children[{k}]"))
    return out


def _light_defs(r: _Reader, gltf: Any) -> list[dict]:
    """The file's ``KHR_lights_punctual`` lights, checked: ``type``, ``rgb`` (color * intensity) and ``cutoff``."""
    root = (gltf.extensions or {}).get(EXTENSION)
    where = f"extensions.{EXTENSION}"
    if root is None:
        return []
    if not isinstance(root, dict):
        raise r.fail(where, f"expected an object {{\"lights\": [...]}}, got {_show(root)}")
    lights = root.get("lights", [])
    if not isinstance(lights, list):
        raise r.fail(f"{where}.lights", f"expected a list of lights, got {_show(lights)}")
    out = []
    for i, light in enumerate(lights):
        at = f"{where}.lights[{i}]"
        if not isinstance(light, dict):
            raise r.fail(at, f"expected an object {{\"type\": ...}}, got {_show(light)}")
        kind = light.get("type")
        if kind not in LIGHT_TYPES:
            raise r.fail(f"{at}.type", f"expected one of {', '.join(LIGHT_TYPES)}, got {_show(kind)}")
        color = r.numbers(light.get("color", list(_DEFAULT_COLOR)), f"{at}.color", 3)
        if any(c < 0 for c in color):
            raise r.fail(f"{at}.color", f"expected colour values >= 0, got {_show(light['color'])}")
        intensity = r.number(light.get("intensity", 1.0), f"{at}.intensity", minimum=0.0)
        if "range" in light:  # checked as glTF defines it, then ignored: the inverse-square law is applied in full
            r.number(light["range"], f"{at}.range", positive=True)
        entry = {"type": kind, "rgb": [c * intensity for c in color]}
        if kind == "spot":
            spot = light.get("spot")
            if not isinstance(spot, dict):
                raise r.fail(f"{at}.spot", f"expected an object {{\"outerConeAngle\": ...}} (required for a spot "
                                           f"light), got {_show(spot)}")
            outer = r.number(spot.get("outerConeAngle", _DEFAULT_OUTER), f"{at}.spot.outerConeAngle",
                             positive=True, maximum=math.pi / 2)
            inner = r.number(spot.get("innerConeAngle", 0.0), f"{at}.spot.innerConeAngle", minimum=0.0)
            if inner >= outer:
                raise r.fail(f"{at}.spot.innerConeAngle", f"expected an angle < outerConeAngle ({outer:g}), got "
                                                          f"{_show(spot.get('innerConeAngle'))}")
            entry["cutoff"] = math.degrees(outer)
        out.append(entry)
    return out


def _axis(r: _Reader, world: np.ndarray, local: tuple[float, float, float], where: str) -> list[float]:
    """The unit world direction of the node's local axis ``local`` (scaled, rotated: not translated)."""
    v = world[:3, :3] @ np.array(local)
    n = float(np.linalg.norm(v))
    if not n > _DEGENERATE:
        raise r.fail(where, "the node's world transform squeezes the light's axis (local Z) to zero: no direction")
    return (v / n).tolist()


def _light(r: _Reader, light: dict, world: np.ndarray, where: str) -> Lights:
    rgb = torch.tensor(light["rgb"], dtype=_DTYPE).view(1, 1, 3)
    if light["type"] == "directional":
        # torchphong's direction points from the surface toward the light: the opposite of the -Z it shines along.
        toward = torch.tensor(_axis(r, world, (0.0, 0.0, 1.0), where), dtype=_DTYPE).view(1, 1, 3)
        return Lights.directional(toward, rgb, rgb)
    position = torch.tensor(world[:3, 3].tolist(), dtype=_DTYPE).view(1, 1, 3)
    attenuation = torch.tensor(_INVERSE_SQUARE, dtype=_DTYPE).view(1, 1, 3)
    if light["type"] == "point":
        return Lights.point(position, rgb, rgb, None, attenuation)
    axis = torch.tensor(_axis(r, world, (0.0, 0.0, -1.0), where), dtype=_DTYPE).view(1, 1, 3)
    return Lights.spot(position, axis, light["cutoff"], _SPOT_EXPONENT, rgb, rgb, None, attenuation)


def _camera(r: _Reader, gltf: Any, index: int, world: np.ndarray, where: str) -> PinholeCamera:
    cameras = gltf.cameras or []
    i = _index(r, index, f"{where}.camera", len(cameras), "cameras")
    cam, at = cameras[i], f"cameras[{i}]"
    if cam.type == "orthographic":
        raise r.fail(f"{at}.type", "orthographic cameras are not read (torchphong's cameras are pinhole): give the "
                                   "camera with --eye, --target and --fov, or make it perspective")
    if cam.type != "perspective":
        raise r.fail(f"{at}.type", f"expected \"perspective\", got {_show(cam.type)}")
    if cam.perspective is None:
        raise r.fail(f"{at}.perspective", "missing (required for a perspective camera)")
    yfov = r.number(cam.perspective.yfov, f"{at}.perspective.yfov", positive=True)
    if yfov >= math.pi:
        raise r.fail(f"{at}.perspective.yfov", f"expected radians in (0, pi), got {_show(cam.perspective.yfov)}")
    aspect = cam.perspective.aspectRatio
    if aspect is not None:
        aspect = r.number(aspect, f"{at}.perspective.aspectRatio", positive=True)
    height = DEFAULT_HEIGHT
    width = max(1, round(height * aspect)) if aspect is not None else height
    # The camera's orientation without the node's scale (a scaled camera node is allowed, and means no zoom):
    # the rotation nearest to the matrix (polar decomposition).
    u, s, vt = np.linalg.svd(world[:3, :3])
    if not s[-1] > _DEGENERATE * max(1.0, s[0]):
        raise r.fail(where, "the node's world transform squeezes an axis to zero: no camera orientation")
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:
        raise r.fail(where, "the node's world transform mirrors the camera (a negative scale): no camera pose")
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, world[:3, 3]
    # glTF cameras look along -Z with +Y up, as OpenGL's: from_pose turns that into kornia's OpenCV axes.
    return from_pose(torch.tensor(pose, dtype=_CAMERA_DTYPE), height=height, width=width,
                     fov_degrees=math.degrees(yfov), convention="opengl")


def load_gltf(path: str | os.PathLike) -> SceneDescription:
    """Read a glTF file's lights (``KHR_lights_punctual``) and camera as a scene (``docs/scene-file.md``, "glTF").

    :func:`torchphong.scene.load` calls this for a ``.gltf`` or ``.glb`` path.

    Args:
        path: the ``.gltf`` or ``.glb`` file.

    Returns:
        A :class:`~torchphong.scene.SceneDescription`: the lights of the scene shown (glTF's ``scene``, else its
        first), in float32, world frame, in node order; the camera of the first node that has one (float64,
        ``DEFAULT_HEIGHT`` pixels high, ``aspectRatio`` times as wide), or ``None``; no materials (the meshes keep
        the renderer's defaults and the base colours trimesh reads); ambient light 0; model ``"phong"``; meshes
        ``[path]`` (absolute) when a node of the scene has a mesh, else ``[]``.

    Raises:
        FileNotFoundError: the file does not exist.
        OSError: pygltflib is not installed (one line naming the ``[gltf]`` extra).
        ValueError: a folder, a file pygltflib cannot read, or a bad field: a light type other than point, spot or
            directional, a negative colour or intensity, a cone angle out of range, an index to no node, camera or
            light, a camera that is not perspective, a node transform that leaves no direction. One line naming
            the file and the field path. (A file with no lights loads with none: the caller decides.)

    Example:
        >>> import json, os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "scene.gltf")
        >>> lights = {"lights": [{"type": "point", "color": [1, 0.5, 0.5], "intensity": 2}]}
        >>> gltf = {"asset": {"version": "2.0"}, "extensions": {"KHR_lights_punctual": lights}, "scene": 0,
        ...         "scenes": [{"nodes": [0]}],
        ...         "nodes": [{"translation": [0, 3, 0], "extensions": {"KHR_lights_punctual": {"light": 0}}}]}
        >>> with open(path, "w") as f:
        ...     json.dump(gltf, f)
        >>> scene = load_gltf(path)
        >>> scene.lights.position, scene.lights.diffuse, scene.camera, scene.meshes
        (tensor([[[0., 3., 0., 1.]]]), tensor([[[2., 1., 1.]]]), None, [])
    """
    file = Path(path)
    label = str(path)
    r = _Reader(label)
    if file.is_dir():
        raise ValueError(f"{label}: expected a scene file, got a folder")
    if not file.is_file():
        raise FileNotFoundError(f"{label}: scene file does not exist")
    pygltflib = _pygltflib()
    try:
        with warnings.catch_warnings():  # the reason goes into the one error line, not into warnings beside it
            warnings.simplefilter("ignore")
            gltf = pygltflib.GLTF2.load(str(file))
    except Exception as exc:  # pygltflib raises what its parsers raise (JSON, struct, dataclass): report them alike
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise ValueError(f"{label}: pygltflib cannot read it as glTF: {reason}") from None
    if gltf is None:
        raise ValueError(f"{label}: pygltflib cannot read it as glTF")
    version = getattr(gltf.asset, "version", None)
    if not isinstance(version, str) or not version.startswith("2."):
        raise r.fail("asset.version", f"expected a glTF 2.x version such as \"2.0\", got {_show(version)}")
    defs = _light_defs(r, gltf)
    nodes = gltf.nodes or []
    lights: list[Lights] = []
    camera: PinholeCamera | None = None
    has_mesh = False
    for i, world in _world_nodes(r, gltf):
        node, where = nodes[i], f"nodes[{i}]"
        has_mesh = has_mesh or node.mesh is not None
        if camera is None and node.camera is not None:
            camera = _camera(r, gltf, node.camera, world, where)
        ext = (node.extensions or {}).get(EXTENSION)
        if ext is None:
            continue
        at = f"{where}.extensions.{EXTENSION}"
        if not isinstance(ext, dict) or "light" not in ext:
            raise r.fail(at, f"expected an object {{\"light\": index}}, got {_show(ext)}")
        k = _index(r, ext["light"], f"{at}.light", len(defs), f"lights of extensions.{EXTENSION}.lights")
        lights.append(_light(r, defs[k], world, where))
    if lights:
        light_set = Lights.cat(lights)
    else:  # the JSON format's empty light set: whether lights are required is the caller's check
        light_set = Lights(torch.zeros(1, 0, 4, dtype=_DTYPE), torch.zeros(1, 0, 3, dtype=_DTYPE),
                           torch.zeros(1, 0, 3, dtype=_DTYPE))
    return SceneDescription(
        lights=light_set,
        materials=[],
        ambient_light=torch.zeros(3, dtype=_DTYPE),
        camera=camera,
        meshes=[Path(os.path.abspath(file))] if has_mesh else [],
        model="phong",
    )
