"""``torchphong render``: ray cast meshes (or the built-in default scene) into a G-buffer, shade it, write a PNG.

With no MESH it renders the default scene: a sphere, a torus and a box on a ground plane under three coloured
lights. Each stage's time is printed, and a stage that runs over a second shows a progress bar over all of it
(the time printed is the bar's). ``--views N`` renders an orbit of N cameras as one batch and ``--compare``
shows Phong, Blinn-Phong and the fast approximation side by side with a difference image (labelled columns, a
colour-mapped difference and a colour bar with its scale; ``--plain`` for the bare panels). ``--save-gbuffer
FILE.npz`` writes the scene as the ONNX graph's inputs for ``export/run_numpy.py``; with ``--shadows`` also the
visibility, as ``light_visibility``, the input of a graph exported with ``--visibility``; and the material id of
each pixel, as ``material_id`` (an extra array that the graph does not read).

``--scene FILE`` renders a scene file (JSON: lights, cameras, materials, ambient light, model and meshes; see
docs/scene-file.md); ``--save-scene FILE`` writes the scene rendered as one, so that ``--scene`` renders the
same picture again.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..camera import camera_position, camera_size, look_at
from ..color import annotate_grid, colormap, difference_image, image_grid, save_png, to_srgb
from ..gbuffer import BACKENDS, DEFAULT_MATERIAL, GBuffer, available_backends, from_mesh, visibility
from ..lights import Lights
from ..material import Material
from ..onnx.feed import inputs, save_inputs
from ..scene import (
    DEFAULT_EYE,
    DEFAULT_FOV,
    DEFAULT_TARGET,
    SceneDescription,
    default_lights,
    default_materials,
    default_meshes,
)
from ..scene import load as load_scene
from ..scene import save as save_scene
from ..shading import MODELS
from ._output import (
    cast_bytes_per_pixel,
    check_device,
    check_image_memory,
    check_output_file,
    require_mesh_extra,
    size_text,
    stage,
)

# The image size when --size is not given (and no --scene camera gives one), (H, W).
DEFAULT_SIZE = (256, 384)
DEFAULT_UP = (0.0, 1.0, 0.0)
DEFAULT_AMBIENT_LIGHT = "0.1,0.1,0.12"

_EPILOG = """\
light SPEC is KIND:X,Y,Z[:R,G,B]: a point or spot light at X,Y,Z (a spot aims at the camera target) or a
directional light shining from direction X,Y,Z; R,G,B is its colour (default 1,1,1). Repeat --light for more.

examples:
  torchphong render                                   the default scene
  torchphong render bunny.obj --out bunny.png --size 512 512 --model blinn-phong
  torchphong render a.glb b.ply --light point:2,3,4:1,0.8,0.6 --light directional:-1,1,1:0.2,0.3,0.5
  torchphong render --compare --views 4               an orbit, three models and |phong - phong-fast|
  torchphong render --save-scene s.json               the scene rendered, as a scene file
  torchphong render --scene s.json --model blinn-phong  the file's scene, another model

with --scene, an option given on the command line wins over the file: MESH arguments over "meshes"; any of
--eye, --target, --up, --fov, --focal, --views over the file's camera(s) (the camera then comes from these
options alone, as without --scene); --size rescales the file's camera to that size; --light or --lights over
"lights"; --ambient-light over "ambient_light"; --model over "model"; --diffuse, --specular, --ambient and
--shininess replace that field of every material of the file.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="ray cast meshes (or the built-in scene), shade them and write a PNG",
                       description=__doc__, epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("meshes", nargs="*", metavar="MESH", help="mesh files trimesh reads (OBJ, PLY, GLB, STL, ...); "
                   "none: the default scene")
    p.add_argument("--out", default="torchphong-render.png", help="PNG file to write (default: %(default)s)")
    p.add_argument("--size", type=int, nargs=2, metavar=("H", "W"),
                   help=f"image height and width in pixels (default: {DEFAULT_SIZE[0]} {DEFAULT_SIZE[1]}); with "
                        "--scene, the size of the file's camera, which a --size given rescales")
    sc = p.add_argument_group("scene file (JSON; options given on the command line win over it, see below)")
    sc.add_argument("--scene", metavar="FILE", help="take lights, camera(s), materials, ambient light, model and "
                    "meshes from a scene file (torchphong.scene.load)")
    sc.add_argument("--save-scene", metavar="FILE", help="also write the scene rendered (lights, the cameras used, "
                    "materials, ambient light, model, meshes) as a scene file, which --scene renders the same")
    cam = p.add_argument_group("camera (default: framing the meshes from the front, slightly above)")
    cam.add_argument("--eye", type=float, nargs=3, metavar=("X", "Y", "Z"), help="camera centre, world frame")
    cam.add_argument("--target", type=float, nargs=3, metavar=("X", "Y", "Z"), help="point looked at")
    cam.add_argument("--up", type=float, nargs=3, metavar=("X", "Y", "Z"),
                     help="world direction that is up in the picture, not parallel to the view (default: 0 1 0)")
    cam.add_argument("--fov", type=float, help=f"vertical field of view, degrees (default: {DEFAULT_FOV:g})")
    cam.add_argument("--focal", type=float, help="focal length in pixels (instead of --fov)")
    cam.add_argument("--views", type=int, help="N cameras orbiting the target, one batch (default: 1)")
    lit = p.add_argument_group("lights (default: a warm point, a cool directional and a green spot light)")
    lit.add_argument("--light", action="append", default=[], metavar="SPEC", help="KIND:X,Y,Z[:R,G,B]; repeatable")
    lit.add_argument("--lights", type=int, metavar="N", help="N lights of --light-kind on a ring above the scene")
    lit.add_argument("--light-kind", choices=("point", "directional", "spot"), default="point",
                     help="kind of the --lights ring (default: %(default)s)")
    lit.add_argument("--light-color", default="1,1,1", metavar="R,G,B", help="colour of the --lights ring")
    lit.add_argument("--ambient-light", metavar="R,G,B",
                     help=f"global ambient intensity, linear (default: {DEFAULT_AMBIENT_LIGHT})")
    mat = p.add_argument_group("material (applies to every mesh; default: the mesh colours, or the scene's)")
    mat.add_argument("--diffuse", metavar="R,G,B", help="k_d, one value or three")
    mat.add_argument("--specular", metavar="R,G,B", help="k_s")
    mat.add_argument("--ambient", metavar="R,G,B", help="k_a")
    mat.add_argument("--shininess", type=float, help="alpha >= 0")
    normals = p.add_mutually_exclusive_group()
    normals.add_argument("--flat", action="store_const", const="flat", dest="normals", default="auto",
                         help="flat face normals (default: smooth, sharp at edges over 30 degrees)")
    normals.add_argument("--smooth", action="store_const", const="smooth", dest="normals",
                         help="smooth vertex normals everywhere, as stored in the mesh")
    p.add_argument("--model", choices=MODELS,
                   help="reflection model; phong-fast is the squaring approximation (default: phong)")
    p.add_argument("--compare", action="store_true", help="phong, blinn-phong, phong-fast and |phong - phong-fast|")
    p.add_argument("--diff-gain", default="auto", metavar="GAIN",
                   help="the --compare difference image shows GAIN x |phong - phong-fast| in sRGB, clamped to 1; "
                        "auto: the largest difference maps to 1 (default: %(default)s)")
    p.add_argument("--plain", dest="annotate", action="store_false",
                   help="the --compare grid without column labels, colour map and colour bar: the bare panels, "
                        "the difference in grey")
    p.add_argument("--exposure", type=float, default=1.0,
                   help="multiplies the linear image before sRGB encoding (default: %(default)s)")
    p.add_argument("--background", default="0.02,0.022,0.03", metavar="R,G,B",
                   help="colour of pixels no surface covers, linear (not sRGB), one value or three "
                        "(default: %(default)s)")
    p.add_argument("--shadows", action="store_true", help="cast shadow rays toward every light "
                   "(tp.gbuffer.visibility) and shade with them")
    p.add_argument("--backend", choices=BACKENDS, default="auto", help="ray casting: embree, numpy or auto")
    p.add_argument("--device", default="cpu",
                   help="torch device for shading: cpu, cuda, cuda:1, mps, ... (default: %(default)s)")
    p.add_argument("--save-gbuffer", metavar="FILE.npz",
                   help="also write the G-buffer, materials, camera and lights as the ONNX graph's 18 inputs "
                        "(one array each), for export/run_numpy.py; background and two-sided shading are not "
                        "inputs: the graph writes 0 outside the mask. With --shadows also light_visibility "
                        "(B, M, H, W), the 19th input of a graph exported with --visibility; and material_id "
                        "(B, 1, H, W) int64, the index of each pixel's mesh (-1 on background), which the graph "
                        "does not read")
    p.add_argument("--quiet", action="store_true", help="no progress bars or timings")
    p.set_defaults(run=run)


# ---------------------------------------------------------------------------------------------------- parsing


def _floats(text: str, name: str, counts: Sequence[int] = (1, 3)) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"{name}: expected {' or '.join(map(str, counts))} comma-separated numbers, got {text!r}"
                         ) from None
    if len(values) not in counts or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name}: expected {' or '.join(map(str, counts))} finite comma-separated numbers, "
                         f"got {text!r}")
    return values * 3 if len(values) == 1 and 3 in counts else values


def _colour(text: str, name: str) -> torch.Tensor:
    values = _floats(text, name)
    if any(v < 0 for v in values):
        raise ValueError(f"{name}: expected non-negative colour values, got {text!r}")
    if any(v > torch.finfo(torch.float32).max for v in values):  # finite here, inf once shaded in float32
        raise ValueError(f"{name}: expected colour values within the float32 range, got {text!r}")
    return torch.tensor(values)


def _parse_light(spec: str, target: torch.Tensor) -> Lights:
    parts = spec.split(":")
    if len(parts) not in (2, 3) or parts[0] not in ("point", "directional", "spot"):
        raise ValueError(f"--light: expected KIND:X,Y,Z[:R,G,B] with KIND point, directional or spot, got {spec!r}")
    xyz = torch.tensor(_floats(parts[1], f"--light {spec!r} position", (3,))).view(1, 1, 3)
    colour = (_colour(parts[2], f"--light {spec!r} colour") if len(parts) == 3 else torch.ones(3)).view(1, 1, 3)
    return _light(parts[0], xyz, colour, target)


def _light(kind: str, xyz: torch.Tensor, colour: torch.Tensor, target: torch.Tensor) -> Lights:
    if kind == "point":
        return Lights.point(xyz, colour, colour)
    if kind == "directional":
        if float(xyz.norm()) == 0:
            raise ValueError("--light: a directional light needs a non-zero direction")
        return Lights.directional(xyz, colour, colour)
    return Lights.spot(xyz, target.view(1, 1, 3) - xyz, 30.0, 4.0, colour, colour)


def _lights(args: argparse.Namespace, center: torch.Tensor, radius: float, target: torch.Tensor) -> Lights:
    sets = [_parse_light(s, target) for s in args.light]
    if args.lights is not None:
        if args.lights <= 0:
            raise ValueError(f"--lights: expected a positive count, got {args.lights}")
        colour = _colour(args.light_color, "--light-color").view(1, 1, 3) / args.lights ** 0.5
        for i in range(args.lights):
            a = 2 * math.pi * (i + 0.5) / args.lights
            offset = torch.tensor([math.cos(a), 1.0, math.sin(a)]) * 3.0 * radius
            xyz = offset.view(1, 1, 3) if args.light_kind == "directional" else (center + offset).view(1, 1, 3)
            sets.append(_light(args.light_kind, xyz, colour, target))
    if not sets:
        return default_lights(center.tolist(), scale=radius / 1.6)
    return Lights.cat(sets)


def _material_overrides(args: argparse.Namespace) -> dict[str, object]:
    out: dict[str, object] = {}
    for field in ("diffuse", "specular", "ambient"):
        text = getattr(args, field)
        if text is not None:
            out[field] = _colour(text, f"--{field}")
    if args.shininess is not None:
        if not (math.isfinite(args.shininess) and args.shininess >= 0):
            raise ValueError(f"--shininess: expected a finite number >= 0, got {args.shininess}")
        out["shininess"] = args.shininess
    return out


def _orbit(eye: np.ndarray, target: np.ndarray, up: np.ndarray, views: int) -> np.ndarray:
    """``views`` eyes rotated about the ``up`` axis through ``target`` (Rodrigues' rotation)."""
    k = up / np.linalg.norm(up)
    v = eye - target
    eyes = []
    for i in range(views):
        a = 2 * math.pi * i / views
        eyes.append(target + v * math.cos(a) + np.cross(k, v) * math.sin(a) + k * np.dot(k, v) * (1 - math.cos(a)))
    return np.stack(eyes)


def _point(values: Sequence[float] | None, option: str) -> np.ndarray | None:
    if values is None:
        return None
    point = np.array(values, dtype=np.float64)
    if not np.isfinite(point).all():
        raise ValueError(f"{option}: expected finite X Y Z, got {' '.join(f'{v:g}' for v in values)}")
    return point


def _check_view(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> None:
    """The camera options make a camera: target away from the eye, up not along the view (every orbit view
    keeps the first one's angle to up, so one check covers them)."""
    view = target - eye
    with np.errstate(over="ignore", invalid="ignore"):  # an overflowing length is what is checked for
        length, up_length = float(np.linalg.norm(view)), float(np.linalg.norm(up))
    if not math.isfinite(length) or not math.isfinite(up_length):
        raise ValueError(f"--eye, --target: expected coordinates whose distance is finite, got eye {eye.tolist()} "
                         f"and target {target.tolist()}")
    if length == 0:
        raise ValueError(f"--eye, --target: expected different points, got {eye.tolist()} for both")
    if float(np.linalg.norm(np.cross(view / length, up / up_length))) <= 1e-6:
        raise ValueError(f"--up: expected a direction not parallel to the view direction --target - --eye, got "
                         f"up {up.tolist()} and view {view.tolist()}")


# Measured peak memory of a render of the default scene: about 360 bytes per pixel and view with Embree (the
# G-buffer, shading and PNG), rounded up: the estimate is there to refuse impossible sizes in one line, before
# allocating. The ray caster's working memory (cast_bytes_per_pixel) comes on top, once.
_BYTES_PER_PIXEL = 400
_COMPARE_BYTES_PER_PIXEL = 3 * 4 * 4  # --compare: three more images and a grid


@dataclasses.dataclass
class _Meshes:
    """What ``render`` casts rays at: the meshes (one per geometry), the index of the mesh source (a MESH file, or
    a default-scene object: the material id) each geometry comes from, one material per geometry, and what a
    scene file names them by (``"default"``, or the files)."""

    meshes: list
    source: list[int]
    materials: list[Material]
    source_materials: list[Material]
    described: list[Path] | str
    what: str


def _with(material: Material, overrides: dict) -> Material:
    return Material(**{**{f.name: getattr(material, f.name) for f in dataclasses.fields(material)}, **overrides})


def _scene_meshes(args: argparse.Namespace, overrides: dict, scene: SceneDescription | None) -> _Meshes:
    """The MESH files, else the --scene file's meshes, else the default scene; with the file's materials (when it
    has them) or the defaults, ``overrides`` (--diffuse, ...) replacing their fields."""
    from ..gbuffer.mesh import _load_groups

    paths: list | str = list(args.meshes) if args.meshes else ("default" if scene is None else scene.meshes)
    if not paths:
        raise ValueError(f"--scene: {args.scene} has no meshes (\"meshes\": []): give MESH files, or write "
                         "\"meshes\": \"default\" in the file for the built-in scene")
    if paths == "default":
        groups, what, base = [[m] for m in default_meshes()], "the default scene", default_materials()
    else:
        groups = _quietly(_load_groups, [str(p) for p in paths])
        what, base = ", ".join(map(str, args.meshes or [Path(p).name for p in paths])), [DEFAULT_MATERIAL] * len(paths)
    if scene is not None and scene.materials:
        if len(scene.materials) not in (1, len(groups)):
            raise ValueError(f"--scene: {args.scene}: materials: expected 1 (for every mesh) or {len(groups)} (one "
                             f"per mesh), got {len(scene.materials)}")
        base = scene.materials * (len(groups) if len(scene.materials) == 1 else 1)
    per_source = [_with(m, overrides) for m in base]
    source = [i for i, g in enumerate(groups) for _ in g]
    described = "default" if paths == "default" else [Path(os.path.abspath(p)) for p in paths]
    return _Meshes([m for g in groups for m in g], source, [per_source[i] for i in source], per_source, described,
                   what)


def _framing(args: argparse.Namespace, meshes: list, default_scene: bool, h: int, w: int):
    """The bounding sphere (centre, radius) and the default camera (eye, target): the default scene's, or the
    meshes framed from the front."""
    if default_scene:
        return np.array(DEFAULT_TARGET), 1.6, np.array(DEFAULT_EYE), np.array(DEFAULT_TARGET)
    # Framed by the faces from_mesh keeps: a dropped NaN or huge vertex must not move the camera.
    lo, hi = _usable_bounds(meshes)
    center, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2) or 1.0
    # Frame the bounding sphere: at this distance it just fits the narrower field of view.
    focal = args.focal or 0.5 * h / math.tan(math.radians(args.fov) / 2)
    half_fov = math.atan(0.5 * min(h, w) / focal)
    direction = np.array([0.0, 0.35, 1.0]) / np.linalg.norm([0.0, 0.35, 1.0])
    return center, radius, center + direction * radius / math.tan(half_fov), center


def _read_scene(text: str) -> SceneDescription:
    try:
        return load_scene(text)
    except (ValueError, OSError) as exc:  # the message names the file and the field already
        raise ValueError(f"--scene: {exc}") from None


def _resized(camera, h: int, w: int):
    """``camera`` for an image of ``h x w`` pixels: the same view, its intrinsics scaled (pixel centres are
    integers in kornia, so a principal point at ``c`` moves to ``(c + 0.5) * s - 0.5``)."""
    from kornia.geometry.camera import PinholeCamera

    old_h, old_w = camera_size(camera)
    if (old_h, old_w) == (h, w):
        return camera
    k = camera.intrinsics.clone()
    sx, sy = w / old_w, h / old_h
    k[:, 0, :2] *= sx
    k[:, 1, 1] *= sy
    k[:, 0, 2] = (k[:, 0, 2] + 0.5) * sx - 0.5
    k[:, 1, 2] = (k[:, 1, 2] + 0.5) * sy - 0.5
    size = torch.full_like(camera.height, float(h)), torch.full_like(camera.width, float(w))
    return PinholeCamera(k, camera.extrinsics, *size)


def _gbuffer(meshes: list, camera, done, **kwargs) -> list[GBuffer]:
    """:func:`~torchphong.gbuffer.from_mesh` one camera at a time (rays never interact: the same G-buffers as one
    batched call), with ``done.step()`` after each view; one single-view G-buffer per camera."""
    from kornia.geometry.camera import PinholeCamera

    parts = []
    for i in range(camera.batch_size):
        one = PinholeCamera(camera.intrinsics[i:i + 1], camera.extrinsics[i:i + 1], camera.height[i:i + 1],
                            camera.width[i:i + 1])
        parts.append(from_mesh(meshes, one, **kwargs))
        done.step()
    return parts


def _cat_gbuffers(parts: list[GBuffer]) -> GBuffer:
    """One batched :class:`GBuffer` from single-view ones (their material maps too; constants stay as they are)."""
    if len(parts) == 1:
        return parts[0]
    def cat(values: list):
        first = values[0]
        if isinstance(first, torch.Tensor):
            return torch.cat(values)
        if isinstance(first, Material):
            return Material(**{f.name: cat([getattr(v, f.name) for v in values]) for f in dataclasses.fields(first)})
        return first  # None, or a constant that every view shares
    return GBuffer(**{f.name: cat([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(GBuffer)})


def _shadows(g: GBuffer, lights: Lights, meshes: list, done, backend: str) -> torch.Tensor:
    """:func:`~torchphong.gbuffer.visibility` one light at a time (its default bias depends on the G-buffer and
    meshes only: the same visibility as one call), with ``done.step()`` after each light."""
    parts = []
    for m in range(lights.num_lights):
        parts.append(visibility(g, lights.apply(lambda t, m=m: t[:, m:m + 1]), meshes, backend=backend))
        done.step()
    if not parts:
        return visibility(g, lights, meshes, backend=backend)
    return torch.cat(parts, dim=1)


# ---------------------------------------------------------------------------------------------------- command


def run(args: argparse.Namespace) -> int:
    if args.size is not None and (args.size[0] <= 0 or args.size[1] <= 0):
        raise ValueError(f"--size: expected a positive H W, got {args.size[0]} {args.size[1]}")
    if args.views is not None and args.views <= 0:
        raise ValueError(f"--views: expected a positive count, got {args.views}")
    # Before any work: where the picture goes, the extra that casts rays, the device and the memory.
    out = check_output_file(args.out, "--out")
    scene_out = check_output_file(args.save_scene, "--save-scene") if args.save_scene else None
    if scene_out is not None and scene_out.suffix.lower() in (".gltf", ".glb"):
        raise ValueError(f"--save-scene: scene files are written as torchphong-scene JSON, not glTF, got "
                         f"{str(scene_out)!r}")
    scene = _read_scene(args.scene) if args.scene else None
    # The file's camera unless a camera option is given: those options make the camera together, as without --scene.
    camera_options = (args.eye, args.target, args.up, args.fov, args.focal, args.views)
    file_camera = scene.camera if scene is not None and all(o is None for o in camera_options) else None
    if file_camera is not None:
        h, w = args.size if args.size is not None else camera_size(file_camera)
        file_camera = _resized(file_camera, h, w)
        args.views = file_camera.batch_size
    else:
        h, w = args.size if args.size is not None else DEFAULT_SIZE
        args.views = 1 if args.views is None else args.views
    args.fov = DEFAULT_FOV if args.fov is None else args.fov
    args.up = DEFAULT_UP if args.up is None else args.up
    args.model = args.model if args.model is not None else (scene.model if scene is not None else "phong")
    require_mesh_extra("render")
    device = check_device(args.device)
    eye_arg, target_arg = _point(args.eye, "--eye"), _point(args.target, "--target")
    up = _point(args.up, "--up")
    if float(np.linalg.norm(up)) == 0:
        raise ValueError("--up: expected a non-zero direction, got 0 0 0")
    check_image_memory(h, w, args.views, _BYTES_PER_PIXEL + (_COMPARE_BYTES_PER_PIXEL if args.compare else 0),
                       shared_per_pixel=cast_bytes_per_pixel(args.backend))
    if args.focal is not None and not (math.isfinite(args.focal) and args.focal > 0):
        raise ValueError(f"--focal: expected a positive focal length in pixels, got {args.focal}")
    if args.focal is None and not 0 < args.fov < 180:
        raise ValueError(f"--fov: expected a field of view in (0, 180) degrees, got {args.fov}")
    if not (math.isfinite(args.exposure) and args.exposure > 0):
        raise ValueError(f"--exposure: expected a positive number, got {args.exposure}")
    args.diff_gain = _gain(args.diff_gain)
    save_gbuffer = check_output_file(args.save_gbuffer, "--save-gbuffer") if args.save_gbuffer else None
    background = _colour(args.background, "--background")
    if args.ambient_light is None and scene is not None:
        ambient_light = scene.ambient_light.detach().to(torch.float32)
    else:
        ambient_light = _colour(args.ambient_light or DEFAULT_AMBIENT_LIGHT, "--ambient-light")
    overrides = _material_overrides(args)
    timings: list[tuple[str, float, str]] = []
    show = not args.quiet

    # Stage 1: the meshes, their materials, the cameras and the lights.
    with stage("load meshes", show=show) as done:
        scene_meshes = _scene_meshes(args, overrides, scene)
        meshes, what, materials = scene_meshes.meshes, scene_meshes.what, scene_meshes.materials
        center, radius, default_eye, default_target = _framing(args, meshes, scene_meshes.described == "default",
                                                               h, w)
        eye = eye_arg if eye_arg is not None else default_eye
        target = target_arg if target_arg is not None else default_target
        if file_camera is not None:
            camera = file_camera
        else:
            _check_view(eye, target, up)
            camera = look_at(torch.from_numpy(_orbit(eye, target, up, args.views)), torch.from_numpy(target),
                             torch.from_numpy(up), height=h, width=w, fov_degrees=args.fov, focal=args.focal,
                             dtype=torch.float64)
        if scene is not None and not args.light and args.lights is None:
            lights = scene.lights.detach().to(torch.float32)
        else:
            lights = _lights(args, torch.tensor(center, dtype=torch.float32), radius,
                             torch.tensor(target, dtype=torch.float32))
        done.step()
    faces = sum(len(m.faces) for m in meshes)
    timings.append(("load meshes", done.seconds, f"{len(meshes)} meshes, {faces} faces"))

    # Stage 2: the G-buffer, one view at a time, so that its bar counts views over all of the work (a batched
    # from_mesh's own bar covers only its casting loop, not the rays' set-up nor the maps' assembly).
    with stage("G-buffer", args.views, "view", show=show) as done:
        views = _quietly(_gbuffer, meshes, camera, done, materials=materials, normals=args.normals,
                         backend=args.backend, device=device)
        # The batch as one G-buffer only where it is needed whole (a copy of every map): shading goes by view.
        g = _cat_gbuffers(views) if args.shadows or save_gbuffer is not None else None
    coverage = float(sum(int(v.mask.sum()) for v in views) / (args.views * h * w))
    backend = args.backend if args.backend != "auto" else ("embree" if _has_embree() else "numpy")
    timings.append(("G-buffer", done.seconds, f"{backend}, {100 * coverage:.0f}% of pixels hit"))
    vis = None
    if args.shadows:
        with stage("shadows", lights.num_lights, "light", show=show) as done:
            vis = _quietly(_shadows, g, lights, meshes, done, backend=args.backend)
        shadowed = float((vis == 0).float().mean()) if vis.numel() else 0.0
        timings.append(("shadows", done.seconds, f"{100 * shadowed:.0f}% of pixel-lights shadowed"))

    # Stage 3: shading.
    models = MODELS if args.compare else (args.model,)
    with stage("shading", len(models) * args.views, "image", show=show) as done:
        eye_t = camera_position(camera).to(device=device, dtype=torch.float32)
        lights = lights.to(device=device)
        # Two-sided: meshes from the wild have open surfaces and flipped windings; the side the camera sees is lit.
        kw = {"ambient_light": ambient_light.to(device), "background": background.to(device), "two_sided": True}
        with torch.no_grad():
            images = _shade_all(views, eye_t, lights, models, kw, done, visibility=vis)
    timings.append(("shading", done.seconds, ", ".join(models)))
    if save_gbuffer is not None:
        with stage("G-buffer npz", show=show) as done:
            # With --shadows the visibility the picture was shaded with, under the graph's input name.
            graph_inputs = inputs(g, camera_position=eye_t, lights=lights, ambient_light=ambient_light.to(device),
                                  visibility=vis)
            source = torch.tensor([*scene_meshes.source, -1], device=g.material_id.device)
            written = save_inputs(save_gbuffer, graph_inputs, material_id=source[g.material_id])  # -1 stays -1
            done.step()
        timings.append(("G-buffer npz", done.seconds, str(written)))

    # Stage 4: encoding and writing.
    with stage("write PNG", show=show) as done:
        try:
            path, note = _write(args, images, models, out)
        except OSError as exc:  # checked before the work, but a disk can fill or a path be refused late
            raise OSError(f"--out: cannot write {str(out)!r}: {exc.strerror or exc}") from None
        done.step()
    timings.append(("write PNG", done.seconds, str(path)))
    if scene_out is not None:
        with stage("scene file", show=show) as done:
            description = SceneDescription(lights=lights, materials=scene_meshes.source_materials,
                                           ambient_light=ambient_light, camera=camera,
                                           meshes=scene_meshes.described, model=args.model)
            try:
                written_scene = save_scene(scene_out, description)
            except OSError as exc:  # checked before the work, but a disk can fill or a path be refused late
                raise OSError(f"--save-scene: cannot write {str(scene_out)!r}: {exc.strerror or exc}") from None
            done.step()
        timings.append(("scene file", done.seconds, str(written_scene)))

    if show:
        print(f"torchphong render: {what}, {size_text(h, w)}, {args.views} view{'s' if args.views > 1 else ''}")
        for name, seconds, detail in timings:
            print(f"  {name:<12} {1e3 * seconds:9.1f} ms   {detail}")
        if note:
            print(f"  {note}")
    if coverage == 0:
        print("torchphong render: note: the camera sees no surface (empty mask); the image is background only",
              file=sys.stderr)
    print(f"wrote {path}")
    return 0


def _gain(text: str) -> float | str:
    """``--diff-gain``: a positive number, or ``"auto"``."""
    if text == "auto":
        return text
    try:
        gain = float(text)
    except ValueError:
        gain = math.nan
    if not (math.isfinite(gain) and gain > 0):
        raise ValueError(f"--diff-gain: expected a positive number or auto, got {text}")
    return gain


def _shade_all(views: list[GBuffer], eye: torch.Tensor, lights: Lights, models: Sequence[str], kw: dict, done,
               visibility: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Every model's image of the batch, one view at a time with ``done.step()`` after each (shading is per
    pixel: the same values as one batched call), since shading an orbit in three models is the longest stage."""
    batch = len(views)

    def part(i: int):
        return lambda t: t[i:i + 1] if t.dim() > 0 and t.shape[0] == batch else t
    jobs = [(gi, part(i)(eye), lights.apply(part(i)), None if visibility is None else part(i)(visibility))
            for i, gi in enumerate(views)]
    images = {}
    for m in models:
        parts = []
        for gi, ei, li, vi in jobs:
            parts.append(gi.shade(ei, li, model=m, visibility=vi, **kw))
            done.step()
        images[m] = torch.cat(parts) if len(parts) > 1 else parts[0]
    return images


def _write(args: argparse.Namespace, images: dict[str, torch.Tensor], models: Sequence[str],
           out: Path) -> tuple[Path, str]:
    """Encode and write the PNG: the picture, or the --compare grid; return the path and a note to print."""
    if not args.compare:
        return save_png(images[args.model], out, exposure=args.exposure), ""
    srgb = {m: to_srgb(images[m], args.exposure) for m in models}
    delta = (srgb["phong"] - srgb["phong-fast"]).abs()
    largest = float(delta.max())
    # auto: the largest difference is full scale (a gain of 1 when the images are equal).
    gain = (1.0 / largest if largest > 0 else 1.0) if args.diff_gain == "auto" else args.diff_gain
    diff = difference_image(srgb["phong"], srgb["phong-fast"], gain=gain)
    if args.annotate:
        diff = colormap(diff[:, :1])
    panels = torch.stack([srgb["phong"], srgb["blinn-phong"], srgb["phong-fast"], diff], dim=1)  # (B, 4, 3..)
    grid = image_grid(panels.flatten(0, 1), columns=4)
    label = f"|phong - phong-fast| x {gain:.3g}"
    if args.annotate:
        grid = annotate_grid(grid, ["phong", "blinn-phong", "phong-fast", label], panel_width=panels.shape[-1],
                             scale=(0.0, 1.0 / gain))
    path = save_png(grid, out, linear=False)
    note = f"panels: phong | blinn-phong | phong-fast | {label} " \
           f"(gain {gain:.3g}: full scale is a difference of {min(1.0, 1.0 / gain):.3g}; " \
           f"max {largest:.3f}, mean {float(delta.mean()):.4f} in sRGB)"
    return path, note


def _has_embree() -> bool:
    return "embree" in available_backends()


def _usable_bounds(meshes: list) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box of the vertices of the faces :func:`~torchphong.gbuffer.from_mesh` ray casts."""
    from ..gbuffer.mesh import _usable_faces

    points = np.concatenate([np.asarray(m.vertices, dtype=np.float64)[np.asarray(m.faces)[_usable_faces(m)]]
                             .reshape(-1, 3) for m in meshes])
    return points.min(axis=0), points.max(axis=0)


_PACKAGE = str(Path(__file__).resolve().parents[1])


def _quietly(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` with torchphong's warnings as one stderr line each (once, though a stage run view by
    view warns for each) and third-party ones (trimesh and numpy on NaN or huge vertices, repeated by the clear
    torchphong warning or error) dropped."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            return fn(*args, **kwargs)
        finally:
            said = set()
            for w in caught:
                if str(Path(w.filename).resolve()).startswith(_PACKAGE) and str(w.message) not in said:
                    said.add(str(w.message))
                    print(f"torchphong render: warning: {w.message}", file=sys.stderr)
