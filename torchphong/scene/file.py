"""Scene files: lights, cameras, materials, the ambient light, the model and the mesh files of one scene, in JSON.

One scene is one small JSON file, meant to be read and edited by hand as well as written by :func:`save`
(``torchphong render --save-scene``) and read by :func:`load` (``torchphong render --scene``). The format is
described field by field in ``docs/scene-file.md``; in brief::

    {
      "format": "torchphong-scene", "version": 1,
      "lights": [{"kind": "point", "position": [2, 3, 4], "diffuse": 1, "specular": 1}],
      "camera": {"eye": [0, 1, 5], "target": [0, 0, 0], "fov_degrees": 45, "height": 256, "width": 256},
      "materials": [{"ambient": 0.1, "diffuse": [0.8, 0.2, 0.2], "specular": 0.5, "shininess": 32}],
      "ambient_light": 0.1, "model": "phong", "meshes": ["bunny.obj"]
    }

A bad file raises one ``ValueError`` line that names the file and the field, such as
``scene.json: lights[2].diffuse: expected a number or 3 numbers, got "red"``.
"""

from __future__ import annotations

import difflib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from kornia.geometry.camera import PinholeCamera
from torch import Tensor

from .._paths import check_output_file
from ..camera import check_camera, look_at
from ..lights import Lights
from ..material import Material
from ..shading import MODELS

__all__ = ["SceneDescription", "load", "save", "FORMAT", "VERSION", "LIGHT_KINDS"]

FORMAT = "torchphong-scene"
VERSION = 1
LIGHT_KINDS = ("point", "directional", "spot")

# The dtypes of what load() makes: lights, materials and the ambient light in torch's usual float32; cameras in
# float64, as torchphong's ray casting works (so a camera written exactly casts exactly the same rays).
_DTYPE = torch.float32
_CAMERA_DTYPE = torch.float64
_FLOAT32_MAX = float(torch.finfo(torch.float32).max)


@dataclass(eq=False)
class SceneDescription:
    """What a scene file holds: everything needed to render a scene but the geometry, which it names.

    Attributes:
        lights: :class:`~torchphong.Lights` ``(1, M, ...)``, world frame (``M`` may be 0).
        materials: one :class:`~torchphong.Material` per material id (the index in the list); each field a float
            or a ``(3,)`` tensor. May be empty (the renderer's defaults).
        ambient_light: ``(3,)`` global ambient intensity, linear.
        camera: kornia ``PinholeCamera`` with ``B >= 1`` views (``B`` the number of cameras, one image size), or
            ``None`` (the file has no camera).
        meshes: the mesh files, one per material id, as absolute paths (a relative path in the file is resolved
            against the scene file's folder); or ``"default"``, the built-in scene's meshes
            (:func:`~torchphong.scene.default_meshes`); or ``[]``, none.
        model: the reflection model, ``"phong"``, ``"blinn-phong"`` or ``"phong-fast"``.
        material_names: ``[]``, or one name per material (``""`` for an unnamed one); only a label for people.

    Example:
        >>> d = SceneDescription(Lights.point(torch.ones(1, 1, 3), torch.ones(1, 1, 3), torch.ones(1, 1, 3)),
        ...                      [Material(0.1, 0.8, 0.3, 32.0)], torch.full((3,), 0.1), None, [])
        >>> d.lights.num_lights, d.model
        (1, 'phong')
    """

    lights: Lights
    materials: list[Material]
    ambient_light: Tensor
    camera: PinholeCamera | None
    meshes: list[Path] | str
    model: str = "phong"
    material_names: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------------- reading


class _Reader:
    """Checks of one file's values, each failure one ``ValueError`` naming the file and the field path."""

    def __init__(self, label: str) -> None:
        self.label = label

    def fail(self, where: str, message: str) -> ValueError:
        return ValueError(f"{self.label}: {where}: {message}" if where else f"{self.label}: {message}")

    def object(self, value: Any, where: str, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict:
        if not isinstance(value, dict):
            raise self.fail(where, f"expected an object {{...}}, got {_show(value)}")
        allowed = (*required, *optional)
        for key in value:
            if key not in allowed:
                raise self.fail(where, f"unknown key {_show(key)} (allowed: {', '.join(allowed)})")
        for key in required:
            if key not in value:
                raise self.fail(where, f"missing required key {_show(key)}")
        return value

    def number(self, value: Any, where: str, *, minimum: float | None = None, maximum: float | None = None,
               positive: bool = False) -> float:
        # bool is an int to Python, never a number in a scene file
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(where, f"expected a number, got {_show(value)}")
        x = float(value)
        if not math.isfinite(x):
            raise self.fail(where, f"expected a finite number, got {_show(value)}")
        if abs(x) > _FLOAT32_MAX:  # finite here, inf once in float32, the dtype lights and materials load in
            raise self.fail(where, f"expected a number within the float32 range (|x| <= 3.4e38), got {_show(value)}")
        if positive and x <= 0:
            raise self.fail(where, f"expected a number > 0, got {_show(value)}")
        if minimum is not None and x < minimum:
            raise self.fail(where, f"expected a number >= {minimum:g}, got {_show(value)}")
        if maximum is not None and x > maximum:
            raise self.fail(where, f"expected a number <= {maximum:g}, got {_show(value)}")
        return x

    def integer(self, value: Any, where: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise self.fail(where, f"expected a whole number > 0, got {_show(value)}")
        return value

    def numbers(self, value: Any, where: str, count: int) -> list[float]:
        if not isinstance(value, list) or len(value) != count:
            raise self.fail(where, f"expected {count} numbers, got {_show(value)}")
        return [self.number(v, f"{where}[{i}]") for i, v in enumerate(value)]

    def colour(self, value: Any, where: str) -> list[float] | float:
        """One number (grey) or three (RGB), each finite and >= 0; a list stays a list."""
        if isinstance(value, list) and len(value) == 3:
            xs = [self.number(v, f"{where}[{i}]") for i, v in enumerate(value)]
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            xs = [self.number(value, where)]
        else:
            raise self.fail(where, f"expected a number or 3 numbers, got {_show(value)}")
        if any(x < 0 for x in xs):
            raise self.fail(where, f"expected colour values >= 0, got {_show(value)}")
        return xs if isinstance(value, list) else xs[0]

    def direction(self, value: Any, where: str) -> list[float]:
        xs = self.numbers(value, where, 3)
        if all(x == 0 for x in xs):
            raise self.fail(where, "expected a non-zero direction, got [0, 0, 0]")
        return xs

    def matrix(self, value: Any, where: str, sizes: tuple[int, ...]) -> list[list[float]]:
        n = len(value) if isinstance(value, list) else 0
        if n not in sizes or not all(isinstance(row, list) and len(row) == n for row in value):
            shapes = " or ".join(f"{s}x{s}" for s in sizes)
            raise self.fail(where, f"expected a {shapes} matrix (a list of rows), got {_show(value)}")
        return [self.numbers(row, f"{where}[{i}]", n) for i, row in enumerate(value)]


def _show(value: Any, limit: int = 60) -> str:
    """A value as the file spells it, cut short: the error stays one line."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _rgb(value: list[float] | float) -> Tensor:
    return torch.tensor(value if isinstance(value, list) else [value] * 3, dtype=_DTYPE).view(1, 1, 3)


_LIGHT_KEYS = {
    "point": (("kind", "position", "diffuse", "specular"), ("ambient", "attenuation")),
    "directional": (("kind", "direction", "diffuse", "specular"), ("ambient",)),
    "spot": (("kind", "position", "direction", "cutoff_degrees", "exponent", "diffuse", "specular"),
             ("ambient", "attenuation")),
}


def _light(r: _Reader, value: Any, where: str) -> Lights:
    if not isinstance(value, dict):
        raise r.fail(where, f"expected an object {{...}}, got {_show(value)}")
    if "kind" not in value:
        raise r.fail(where, f"missing required key \"kind\" ({', '.join(LIGHT_KINDS)})")
    kind = value["kind"]
    if kind not in LIGHT_KINDS:
        raise r.fail(f"{where}.kind", f"expected one of {', '.join(LIGHT_KINDS)}, got {_show(kind)}")
    r.object(value, where, *_LIGHT_KEYS[kind])
    diffuse = _rgb(r.colour(value["diffuse"], f"{where}.diffuse"))
    specular = _rgb(r.colour(value["specular"], f"{where}.specular"))
    ambient = _rgb(r.colour(value["ambient"], f"{where}.ambient")) if "ambient" in value else None
    attenuation = None
    if "attenuation" in value:
        c = r.numbers(value["attenuation"], f"{where}.attenuation", 3)
        if any(x < 0 for x in c) or all(x == 0 for x in c):
            raise r.fail(f"{where}.attenuation", f"expected 3 numbers (c, l, q) >= 0, not all 0, got {_show(c)}")
        attenuation = torch.tensor(c, dtype=_DTYPE).view(1, 1, 3)
    if kind == "directional":
        d = torch.tensor(r.direction(value["direction"], f"{where}.direction"), dtype=_DTYPE).view(1, 1, 3)
        return Lights.directional(d, diffuse, specular, ambient)
    position = torch.tensor(r.numbers(value["position"], f"{where}.position", 3), dtype=_DTYPE).view(1, 1, 3)
    if kind == "point":
        return Lights.point(position, diffuse, specular, ambient, attenuation)
    axis = torch.tensor(r.direction(value["direction"], f"{where}.direction"), dtype=_DTYPE).view(1, 1, 3)
    cutoff = r.number(value["cutoff_degrees"], f"{where}.cutoff_degrees", minimum=0.0, maximum=180.0)
    exponent = r.number(value["exponent"], f"{where}.exponent", minimum=0.0)
    # Floats, not tensors: Lights.spot takes the cosine in float64 before rounding to the dtype, which is what
    # lets save() find a short number of degrees that gives back the very same cosine.
    return Lights.spot(position, axis, cutoff, exponent, diffuse, specular, ambient, attenuation)


def _lights(r: _Reader, value: Any) -> Lights:
    if not isinstance(value, list):
        raise r.fail("lights", f"expected a list of lights, got {_show(value)}")
    sets = [_light(r, v, f"lights[{i}]") for i, v in enumerate(value)]
    if not sets:
        return Lights(torch.zeros(1, 0, 4, dtype=_DTYPE), torch.zeros(1, 0, 3, dtype=_DTYPE),
                      torch.zeros(1, 0, 3, dtype=_DTYPE))
    return Lights.cat(sets)


def _material(r: _Reader, value: Any, where: str) -> tuple[Material, str]:
    r.object(value, where, ("ambient", "diffuse", "specular", "shininess"), ("name", "emission"))
    name = value.get("name", "")
    if not isinstance(name, str):
        raise r.fail(f"{where}.name", f"expected a string, got {_show(name)}")

    def colour(key: str) -> float | Tensor:
        c = r.colour(value[key], f"{where}.{key}")
        return torch.tensor(c, dtype=_DTYPE) if isinstance(c, list) else c

    emission = colour("emission") if "emission" in value else None
    shininess = r.number(value["shininess"], f"{where}.shininess", minimum=0.0)
    return Material(colour("ambient"), colour("diffuse"), colour("specular"), shininess, emission), name


_PINHOLE_KEYS = ("intrinsics", "extrinsics", "height", "width")
_LOOK_AT_KEYS = (("eye", "height", "width"), ("target", "up", "fov_degrees", "focal"))


def _camera_form(value: Any) -> str | None:
    """Which camera a file's object means, so that its own keys are checked: ``"look-at"`` (it has ``"eye"``),
    ``"pinhole"`` (``"intrinsics"`` or ``"extrinsics"``, or a key like them: a typo), ``"look-at"`` again for
    a key only a look-at camera has or one like ``"eye"``; ``None`` when nothing tells.

    Example:
        >>> _camera_form({"intrinsic": [], "extrinsics": []}), _camera_form({"intrinsic": []})
        ('pinhole', 'pinhole')
        >>> _camera_form({"eyes": [0, 0, 1]}), _camera_form({"position": [0, 0, 1]})
        ('look-at', None)
    """
    if not isinstance(value, dict):
        return None
    if "eye" in value:
        return "look-at"
    if "intrinsics" in value or "extrinsics" in value:
        return "pinhole"

    def like(names: tuple[str, ...]) -> bool:
        return any(difflib.get_close_matches(str(key).lower(), names, n=1, cutoff=0.75) for key in value)

    if like(_PINHOLE_KEYS[:2]) or any(str(key).lower().startswith(("intrin", "extrin")) for key in value):
        return "pinhole"
    if any(key in _LOOK_AT_KEYS[1] for key in value) or like(("eye",)):
        return "look-at"
    return None


def _one_camera(r: _Reader, value: Any, where: str) -> PinholeCamera:
    form = _camera_form(value)
    if form == "pinhole":
        r.object(value, where, _PINHOLE_KEYS)
        h, w = r.integer(value["height"], f"{where}.height"), r.integer(value["width"], f"{where}.width")
        k = torch.tensor(r.matrix(value["intrinsics"], f"{where}.intrinsics", (3, 4)), dtype=_CAMERA_DTYPE)
        if k.shape[0] == 3:  # kornia's intrinsics are 4x4: K in the upper left of an identity
            k = torch.block_diag(k, torch.ones(1, dtype=_CAMERA_DTYPE))
        e = torch.tensor(r.matrix(value["extrinsics"], f"{where}.extrinsics", (4,)), dtype=_CAMERA_DTYPE)
        size = (torch.tensor([float(h)], dtype=_CAMERA_DTYPE), torch.tensor([float(w)], dtype=_CAMERA_DTYPE))
        camera = PinholeCamera(k[None], e[None], *size)
    elif form == "look-at":
        r.object(value, where, *_LOOK_AT_KEYS)
        if "fov_degrees" in value and "focal" in value:
            raise r.fail(where, "expected \"fov_degrees\" or \"focal\", not both")
        kw: dict[str, Any] = {"height": r.integer(value["height"], f"{where}.height"),
                              "width": r.integer(value["width"], f"{where}.width")}
        if "focal" in value:
            kw["focal"] = r.number(value["focal"], f"{where}.focal", positive=True)
        if "fov_degrees" in value:
            kw["fov_degrees"] = r.number(value["fov_degrees"], f"{where}.fov_degrees", positive=True)
            if kw["fov_degrees"] >= 180:
                raise r.fail(f"{where}.fov_degrees", f"expected degrees in (0, 180), got {_show(value['fov_degrees'])}")
        points = {k: r.numbers(value[k], f"{where}.{k}", 3) for k in ("eye", "target", "up") if k in value}
        try:
            camera = look_at(points["eye"], points.get("target", (0.0, 0.0, 0.0)), points.get("up", (0.0, 1.0, 0.0)),
                             dtype=_CAMERA_DTYPE, **kw)
        except ValueError as exc:  # eye on the target, up along the view: look_at's message, under the field
            raise r.fail(where, str(exc)) from None
    else:
        # Short: the file's label and the field path come before it, and the line is read at a glance.
        raise r.fail(where, "expected a look-at camera (with \"eye\") or a pinhole camera (with \"intrinsics\" and "
                            f"\"extrinsics\"), got {_show(value, 40)}")
    try:
        check_camera(camera)
    except ValueError as exc:  # a zero focal length, non-rigid extrinsics: check_camera's words
        raise r.fail(where, str(exc)) from None
    return camera


def _cameras(r: _Reader, data: dict) -> PinholeCamera | None:
    if "camera" in data and "cameras" in data:
        raise r.fail("cameras", "expected \"camera\" (one) or \"cameras\" (a list), not both")
    if "camera" in data:
        return _one_camera(r, data["camera"], "camera")
    if "cameras" not in data:
        return None
    value = data["cameras"]
    if not isinstance(value, list) or not value:
        raise r.fail("cameras", f"expected a non-empty list of cameras, got {_show(value)}")
    cams = [_one_camera(r, v, f"cameras[{i}]") for i, v in enumerate(value)]
    for i, c in enumerate(cams[1:], 1):
        if (int(c.height[0]), int(c.width[0])) != (int(cams[0].height[0]), int(cams[0].width[0])):
            raise r.fail(f"cameras[{i}]", f"expected the image size of cameras[0] ({int(cams[0].height[0])} x "
                                          f"{int(cams[0].width[0])}: one batch), got {int(c.height[0])} x "
                                          f"{int(c.width[0])}")
    return PinholeCamera(*(torch.cat([getattr(c, n) for c in cams]) for n in ("intrinsics", "extrinsics", "height",
                                                                              "width")))


def _meshes(r: _Reader, value: Any, folder: Path) -> list[Path] | str:
    if value == "default":
        return "default"
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise r.fail("meshes", f"expected \"default\" or a list of mesh file paths, got {_show(value)}")
    return [Path(os.path.abspath(folder / v)) for v in value]


_TOP_KEYS = (("format", "version", "lights"), ("camera", "cameras", "materials", "ambient_light", "model", "meshes"))


def load(path: str | os.PathLike) -> SceneDescription:
    """Read a scene file (see the module docstring and ``docs/scene-file.md``).

    Args:
        path: the ``.json`` scene file; or a ``.gltf`` or ``.glb`` file, whose lights and camera are read by
            ``torchphong.scene.gltf.load_gltf`` (the ``[gltf]`` extra; ``docs/scene-file.md``, "glTF").

    Returns:
        A :class:`SceneDescription`: lights, materials and ambient light in float32, the camera in float64, mesh
        paths made absolute against the file's folder. Missing optional fields get their defaults: no camera, no
        materials, ambient light 0, model ``"phong"``, no meshes.

    Raises:
        FileNotFoundError: the file does not exist.
        OSError: a glTF file without pygltflib installed (one line naming the ``[gltf]`` extra).
        ValueError: the path is a folder, the file is not valid JSON (the line and column), or a
            field is bad: a missing required key, an unknown key, a wrong type, a non-finite number, a negative
            colour, an unknown light kind or model, an unsupported version. One line naming the file and the field
            path.
            (A file with no lights loads: whether lights are required is the caller's check.)

    Example:
        >>> import os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "scene.json")
        >>> with open(path, "w") as f:
        ...     _ = f.write('{"format": "torchphong-scene", "version": 1, "lights": ['
        ...                 '{"kind": "point", "position": [0, 2, 3], "diffuse": 1, "specular": 0.5}]}')
        >>> scene = load(path)
        >>> scene.lights.position, scene.camera, scene.meshes
        (tensor([[[0., 2., 3., 1.]]]), None, [])
    """
    file = Path(path)
    label = str(path)
    r = _Reader(label)
    if file.is_dir():
        raise ValueError(f"{label}: expected a scene file, got a folder")
    if file.suffix.lower() in (".gltf", ".glb"):
        # A glTF's lights (KHR_lights_punctual) and camera, read by pygltflib: torchphong.scene.gltf.
        from .gltf import load_gltf

        return load_gltf(path)
    try:
        text = file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{label}: scene file does not exist") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{label}: not a JSON scene file (not UTF-8 text: {exc.reason} at byte {exc.start})"
                         ) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{label}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    if not isinstance(data, dict):
        raise r.fail("", f"expected a JSON object {{\"format\": \"{FORMAT}\", ...}}, got {_show(data)}")
    if data.get("format") != FORMAT:
        raise r.fail("format", f"expected \"{FORMAT}\", got {_show(data.get('format'))}")
    if "version" not in data:
        raise r.fail("version", f"missing (expected {VERSION})")
    version = data["version"]
    if isinstance(version, bool) or version != VERSION:
        raise r.fail("version", f"expected {VERSION} (the version this torchphong reads), got {_show(version)}")
    r.object(data, "", *_TOP_KEYS)
    lights = _lights(r, data["lights"])
    materials, names = [], []
    value = data.get("materials", [])
    if not isinstance(value, list):
        raise r.fail("materials", f"expected a list of materials, got {_show(value)}")
    for i, v in enumerate(value):
        m, name = _material(r, v, f"materials[{i}]")
        materials.append(m)
        names.append(name)
    ambient = r.colour(data.get("ambient_light", 0.0), "ambient_light")
    model = data.get("model", "phong")
    if model not in MODELS:
        raise r.fail("model", f"expected one of {', '.join(MODELS)}, got {_show(model)}")
    meshes = _meshes(r, data.get("meshes", []), file.parent)
    if isinstance(meshes, list) and meshes and materials and len(meshes) != len(materials):
        raise r.fail("materials", f"expected one material per mesh ({len(meshes)}), got {len(materials)}")
    return SceneDescription(
        lights=lights,
        materials=materials,
        ambient_light=_rgb(ambient).view(3),
        camera=_cameras(r, data),
        meshes=meshes,
        model=model,
        material_names=names if any(names) else [],
    )


# ---------------------------------------------------------------------------------------------------- writing


def _short(x: float, dtype: torch.dtype) -> float:
    """``x`` as the shortest number that reads back to the same value in ``dtype``: what a person would type.

    A float32 value is written as float32's shortest decimal (0.8, not 0.800000011920929): read back as a double
    and rounded to float32, it is the same float32.
    """
    if dtype in (torch.float32, torch.float16, torch.bfloat16):
        return float(str(np.float32(x)))
    return float(x)


def _values(t: Tensor) -> list[float]:
    return [_short(v, t.dtype) for v in t.reshape(-1).tolist()]


def _colour_out(t: Tensor) -> list[float] | float:
    v = _values(t)
    return v[0] if len(set(v)) == 1 else v


def _degrees(cos_cutoff: float, dtype: torch.dtype) -> float:
    """A short number of degrees whose cosine, as :meth:`Lights.spot` takes it, is ``cos_cutoff`` again in
    ``dtype`` (28, not 27.99999938...), else the exact inverse."""
    exact = math.degrees(math.acos(max(-1.0, min(1.0, cos_cutoff))))
    target = torch.tensor(cos_cutoff, dtype=dtype)
    for digits in range(0, 12):
        d = round(exact, digits)
        if torch.equal(torch.tensor(math.cos(math.radians(d)), dtype=dtype), target):
            return d
    return exact


def _one_light_set(lights: Lights) -> Lights:
    """The light set of batch element 0, once every field is known to be the same for every batch element."""
    for name, t in lights.tensors():
        if t.shape[0] > 1 and not bool((t == t[:1]).all()):
            raise ValueError(f"scene.lights: a scene file holds one light set, got {name} that differs across the "
                             f"batch of {t.shape[0]}")
    return lights.apply(lambda t: t[:1])


def _light_entries(lights: Lights) -> list[dict]:
    full = _one_light_set(lights.detach().to("cpu")).resolved()
    dtype = full.dtype
    out = []
    for m in range(full.num_lights):
        pos = full.position[0, m]
        w = float(pos[3])
        entry: dict[str, Any] = {}
        axis = full.spot_direction[0, m]
        if w == 0:
            entry = {"kind": "directional", "direction": _values(pos[:3])}
        elif bool((axis != 0).any()):
            entry = {"kind": "spot", "position": _values(pos[:3]), "direction": _values(axis),
                     "cutoff_degrees": _degrees(float(full.spot_cos_cutoff[0, m]), dtype),
                     "exponent": _short(float(full.spot_exponent[0, m]), dtype)}
        else:  # a zero spot axis is no spot, whatever its cutoff and exponent (Lights): a point light
            entry = {"kind": "point", "position": _values(pos[:3])}
        entry["diffuse"] = _colour_out(full.diffuse[0, m])
        entry["specular"] = _colour_out(full.specular[0, m])
        entry["ambient"] = _colour_out(full.ambient[0, m])
        if w != 0:  # attenuation is not applied to directional lights, so not written for them
            entry["attenuation"] = _values(full.attenuation[0, m])
        out.append(entry)
    return out


def _material_value(value: Any, where: str) -> list[float] | float:
    if isinstance(value, Tensor):
        v = value.detach().cpu()
        if v.numel() == 1 and v.dim() <= 1:
            return _short(float(v.reshape(())), v.dtype)
        if v.shape == (3,):
            return _values(v)
        raise ValueError(f"scene.{where}: a scene file holds constants, expected a float or a (3,) tensor, got a "
                         f"tensor of shape {tuple(v.shape)}")
    return float(value)


def _material_entries(materials: list[Material], names: list[str]) -> list[dict]:
    if names and len(names) != len(materials):
        raise ValueError(f"scene.material_names: expected [] or one name per material ({len(materials)}), got "
                         f"{len(names)}")
    out = []
    for i, m in enumerate(materials):
        entry: dict[str, Any] = {"name": names[i]} if names and names[i] else {}
        for key in ("ambient", "diffuse", "specular", "shininess", "emission"):
            value = getattr(m, key)
            if value is not None:
                entry[key] = _material_value(value, f"materials[{i}].{key}")
        out.append(entry)
    return out


def _camera_entries(camera: PinholeCamera) -> list[dict]:
    check_camera(camera)
    out = []
    for b in range(camera.batch_size):
        # Doubles as they are, even for a float32 camera: rays are cast in float64, so the exact values matter.
        k = camera.intrinsics[b].detach().cpu().double()
        e = camera.extrinsics[b].detach().cpu().double()
        plain = torch.equal(k[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=k.dtype)) and not bool(k[:3, 3].any())
        intr = k[:3, :3] if plain else k
        out.append({"intrinsics": intr.tolist(), "extrinsics": e.tolist(), "height": int(camera.height[b]),
                    "width": int(camera.width[b])})
    return out


def _mesh_entries(meshes: list[Path] | str, folder: Path) -> list[str] | str:
    if isinstance(meshes, str):
        if meshes != "default":
            raise ValueError(f"scene.meshes: expected \"default\" or a list of paths, got {meshes!r}")
        return meshes
    out = []
    for p in meshes:
        p = Path(os.path.abspath(p))
        try:  # relative to the file: a scene file and its meshes move together
            out.append(Path(os.path.relpath(p, os.path.abspath(folder))).as_posix())
        except ValueError:  # another drive (Windows): no relative path exists
            out.append(p.as_posix())
    return out


def save(path: str | os.PathLike, scene: SceneDescription) -> Path:
    """Write ``scene`` as a scene file that :func:`load` reads back to the same values.

    Cameras are written in the pinhole form (intrinsics and extrinsics, exact doubles); light and material
    values as the shortest numbers that read back to the same float32 (``0.8``, not ``0.800000011920929``); mesh
    paths relative to the file's folder. Tensors with ``requires_grad`` are fine (their values are written).

    Args:
        path: the ``.json`` file to write (its folder must exist).
        scene: what to write.

    Returns:
        The path written.

    Raises:
        TypeError: a field of ``scene`` of the wrong type.
        ValueError: an output path that cannot be written (``check_output_file``) or named ``.gltf`` or ``.glb``
            (only JSON is written), lights
            with a batch size above 1 that differ across the batch (the file holds one light set), a material
            field that is a map rather than a constant, or an unknown model.

    Example:
        >>> import os, tempfile
        >>> from torchphong.scene import default_scene
        >>> path = save(os.path.join(tempfile.mkdtemp(), "scene.json"), default_scene(24, 32).description())
        >>> again = load(path)
        >>> again.lights.num_lights, again.camera.batch_size, again.meshes
        (3, 1, 'default')
    """
    out = check_output_file(path, "path")
    if out.suffix.lower() in (".gltf", ".glb"):  # load() would read it as glTF: only the JSON format is written
        raise ValueError(f"path: scene files are written as {FORMAT} JSON only, not glTF: got {str(path)!r} "
                         "(use a .json name)")
    if not isinstance(scene, SceneDescription):
        raise TypeError(f"scene: expected a SceneDescription, got {type(scene).__name__}")
    if not isinstance(scene.lights, Lights):
        raise TypeError(f"scene.lights: expected a torchphong Lights, got {type(scene.lights).__name__}")
    if not all(isinstance(m, Material) for m in scene.materials):
        raise TypeError("scene.materials: expected a list of torchphong Material, got "
                        f"{[type(m).__name__ for m in scene.materials]}")
    if scene.camera is not None and not isinstance(scene.camera, PinholeCamera):
        raise TypeError(f"scene.camera: expected a kornia PinholeCamera or None, got {type(scene.camera).__name__}")
    if scene.model not in MODELS:
        raise ValueError(f"scene.model: expected one of {', '.join(MODELS)}, got {scene.model!r}")
    data: dict[str, Any] = {"format": FORMAT, "version": VERSION, "lights": _light_entries(scene.lights)}
    if scene.camera is not None:
        cams = _camera_entries(scene.camera)
        if len(cams) == 1:
            data["camera"] = cams[0]
        else:
            data["cameras"] = cams
    data["materials"] = _material_entries(list(scene.materials), list(scene.material_names))
    ambient = torch.as_tensor(scene.ambient_light).detach().cpu()
    if ambient.numel() not in (1, 3):
        raise ValueError(f"scene.ambient_light: expected a (3,) tensor, got shape {tuple(ambient.shape)}")
    data["ambient_light"] = _colour_out(ambient)
    data["model"] = scene.model
    data["meshes"] = _mesh_entries(scene.meshes, out.parent)
    out.write_text(_dumps(data) + "\n", encoding="utf-8")
    return out


def _dumps(value: Any, indent: str = "") -> str:
    """JSON laid out for people: a list of numbers (a vector, a matrix row) on one line, every object key on its
    own line."""
    inner = indent + "  "
    if isinstance(value, dict):
        if not value:
            return "{}"
        items = [f"{inner}{json.dumps(k)}: {_dumps(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(value, list):
        if all(not isinstance(v, (dict, list)) for v in value):
            return "[" + ", ".join(json.dumps(v) for v in value) + "]"
        if not value:
            return "[]"
        return "[\n" + ",\n".join(inner + _dumps(v, inner) for v in value) + "\n" + indent + "]"
    return json.dumps(value)
