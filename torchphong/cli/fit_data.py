"""``torchphong fit --images ...``: the fit of the user's own photographs (see :mod:`torchphong.cli.fit`).

Also the input checks that ``torchphong normals`` shares: the scene file, the photographs and the G-buffer file,
each refused in one line that names its option before any work.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ..gbuffer.mesh import DEFAULT_MATERIAL
from ..image_files import image_encoding, read_image, saturated
from ._output import (
    cast_bytes_per_pixel,
    check_image_memory,
    check_output_file,
    require_fit_extra,
    require_mesh_extra,
    size_text,
)

__all__ = ["run_user_data", "load_scene_file", "read_images", "load_gbuffer_file", "Geometry", "check_out_folder"]

# The fitted scene, the table and the pictures written to --out.
SCENE_NAME = "fitted-scene.json"
TABLE_NAME = "materials.csv"
PIXEL_NAMES = ("material_maps.npz", "diffuse.png")
# Measured peak memory of a fit (torchphong.cli.fit), per pixel and view.
_BYTES_PER_PIXEL = 4000
# The unknowns of one material: k_a, k_d, k_s per RGB channel and alpha.
_UNKNOWNS = 10


def check_out_folder(text: str, names: list[str]) -> Path:
    """``--out``: an existing folder where ``names`` can be written, or a new one in an existing, writable folder.

    Raises:
        ValueError: naming ``--out``.
    """
    out = Path(text)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: expected a folder for {', '.join(names)}, got the file {str(out)!r}")
    if out.is_dir():
        for name in names:
            check_output_file(out / name, "--out")
    else:
        check_output_file(out, "--out")
    return out


def _check_exists(path: str, option: str, what: str) -> Path:
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{option}: no such {what} {path!r}")
    if not p.is_file():
        raise ValueError(f"{option}: expected a {what}, got the folder {path!r}")
    return p


def load_scene_file(path: str):
    """The :class:`torchphong.scene.SceneDescription` of ``--scene``, with lights (refused without)."""
    from .. import scene as scene_package

    _check_exists(path, "--scene", "scene file")
    try:
        desc = scene_package.load(path)
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"--scene: {_one_line(exc)}") from None
    if desc.lights is None or desc.lights.num_lights == 0:
        raise ValueError(f"--scene: {path!r} has no lights: the images cannot be fitted without the lights that lit "
                         "them")
    return desc


def _one_line(exc: BaseException) -> str:
    text = str(exc.args[0] if isinstance(exc, KeyError) and exc.args else exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def read_images(paths: list[str]) -> tuple[Tensor, list[str], Tensor]:
    """The photographs as one ``(N, 3, H, W)`` linear batch, each one's encoding, and the ``(N, 1, H, W)`` pixels
    clipped at the file's largest value (or not finite).

    Raises:
        ValueError: naming ``--images``: a missing or unreadable file, or images of different sizes.
    """
    for path in paths:
        _check_exists(path, "--images", "image file")
    sizes = []
    images, encodings, clipped = [], [], []
    for path in paths:
        try:
            image = read_image(path, dtype=torch.float32)
            encodings.append(image_encoding(path))
        except (ValueError, FileNotFoundError) as exc:
            raise ValueError(f"--images: {_one_line(exc)}") from None
        sizes.append(tuple(image.shape[2:]))
        if sizes[-1] != sizes[0]:
            raise ValueError(f"--images: {path!r} is {size_text(*sizes[-1])}, {paths[0]!r} {size_text(*sizes[0])}: "
                             "every image must have the size of the G-buffer")
        bad = saturated(path, image) | ~torch.isfinite(image).all(1, keepdim=True)
        images.append(torch.nan_to_num(image, nan=0.0, posinf=0.0, neginf=0.0))
        clipped.append(bad)
    return torch.cat(images), encodings, torch.cat(clipped)


class Geometry(NamedTuple):
    """What the images show, per view: ``(B, ., H, W)`` tensors in the world frame."""

    normal: Tensor
    position: Tensor
    mask: Tensor
    material_id: Tensor | None
    eye: Tensor  # (B, 3)
    gbuffer: Any  # the tp.GBuffer of a ray cast (for shadow rays), else None
    meshes: Any  # what was ray cast (paths or trimesh objects), else None
    visibility: Tensor | None  # the G-buffer file's light_visibility, if it has one
    lights: dict[str, Tensor] | None = None  # the G-buffer file's light_* graph inputs (not light_visibility)


def load_gbuffer_file(path: str) -> Geometry:
    """``--gbuffer``: the geometry of a file written by ``torchphong render --save-gbuffer``."""
    from ..onnx.feed import load_inputs

    _check_exists(path, "--gbuffer", "G-buffer file")
    try:
        x = load_inputs(path)
    except ValueError as exc:
        raise ValueError(f"--gbuffer: {_one_line(exc)}") from None
    material_id = None
    with np.load(path, allow_pickle=False) as data:
        if "material_id" in data.files:
            ids = data["material_id"]
            if ids.dtype.kind not in "iu" or ids.shape != (x["mask"].shape[0], 1, *x["normal"].shape[2:]):
                raise ValueError(f"--gbuffer: {path}: material_id: expected a (B, 1, H, W) integer array, got "
                                 f"{ids.dtype} {ids.shape}")
            material_id = torch.from_numpy(ids.astype(np.int64))
    normal, position = x["normal"].float(), x["position"].float()
    mask = x["mask"].bool().expand(normal.shape[0], 1, *normal.shape[2:])
    lights = {f"light_{name}": x[f"light_{name}"] for name in _LIGHT_FIELDS}
    return Geometry(normal, position, mask, material_id, x["camera_position"].float().reshape(-1, 3), None, None,
                    x.get("light_visibility"), lights)


# The graph's light inputs (light_<field>, torchphong.onnx.INPUT_NAMES), in the order of Lights.resolved().
_LIGHT_FIELDS = ("position", "diffuse", "specular", "ambient", "attenuation", "spot_direction", "spot_cos_cutoff",
                 "spot_exponent")


def _light_difference(stored: dict[str, Tensor], lights) -> str | None:
    """How the G-buffer file's ``light_*`` arrays differ from ``lights`` (the scene file's), or ``None`` where
    they agree within float32 rounding (and a spot cutoff's degrees-to-cosine round trip).

    Example:
        >>> import torch
        >>> import torchphong as tp
        >>> lights = tp.Lights.directional(torch.ones(1, 2, 3), torch.ones(1, 2, 3), torch.ones(1, 2, 3))
        >>> x = tp.onnx.inputs(torch.ones(1, 3, 2, 2), torch.zeros(1, 3, 2, 2), torch.ones(3), lights,
        ...                    tp.Material(0.1, 0.5, 0.3, 10.0))
        >>> _light_difference(x, lights) is None
        True
        >>> _light_difference(x, tp.Lights.directional(torch.ones(1, 2, 3), torch.ones(1, 2, 3) * 2,
        ...                                            torch.ones(1, 2, 3)))
        'light_diffuse differs'
        >>> _light_difference(x, tp.Lights.directional(torch.ones(1, 1, 3), torch.ones(1, 1, 3), torch.ones(1, 1, 3)))
        '2 light(s), the scene file 1'
    """
    full = lights.resolved()
    count = int(stored["light_position"].shape[1])
    if count != full.num_lights:
        return f"{count} light(s), the scene file {full.num_lights}"
    differ = []
    for name in _LIGHT_FIELDS:
        a, b = stored[f"light_{name}"].double(), getattr(full, name).detach().double().cpu()
        try:
            b = b.expand_as(a)
        except RuntimeError:  # (the file's own arrays were checked against the interface: a batch of lights)
            differ.append(f"light_{name}")
            continue
        if not torch.allclose(a, b, rtol=1e-5, atol=1e-6):
            differ.append(f"light_{name}")
    return f"{', '.join(differ)} differ{'s' if len(differ) == 1 else ''}" if differ else None


def _facing_camera(normal: Tensor, position: Tensor, eye: Tensor) -> Tensor:
    """Normals turned to the side the camera sees, as ``torchphong render`` shades them (``two_sided``): an
    interpolated normal at a silhouette can point a little away from the camera, and the render lit its other
    side; fitting the unturned normal would read that pixel as light the model cannot send."""
    toward = eye.reshape(-1, 3, 1, 1) - position
    return torch.where((normal * toward).sum(1, keepdim=True) < 0, -normal, normal)


def _mesh_sources(args: argparse.Namespace, desc) -> tuple[Any, list[Path] | str]:
    """What to ray cast (paths or the default meshes) and how the fitted scene records it."""
    if args.meshes:
        for m in args.meshes:
            _check_exists(m, "MESH", "mesh file")
        paths = [Path(m).resolve() for m in args.meshes]
        return [str(p) for p in paths], paths
    if desc.meshes == "default":
        return "default", "default"
    if desc.meshes:
        for m in desc.meshes:
            _check_exists(str(m), "--scene", "mesh file")
        return [str(m) for m in desc.meshes], list(desc.meshes)
    raise ValueError(f"--images: give the geometry the images show: --gbuffer G.npz or MESH files (the scene file "
                     f"{args.scene!r} has no meshes)")


def _cast(sources: Any, desc, backend: str = "auto") -> Geometry:
    from ..camera import camera_position
    from ..gbuffer import from_mesh

    if sources == "default":
        from ..scene import default_meshes

        sources = default_meshes()
    camera = desc.camera
    cam64 = type(camera)(*(t.to(torch.float64) for t in (camera.intrinsics, camera.extrinsics, camera.height,
                                                          camera.width)))
    g = from_mesh(sources, cam64, normals="auto", backend=backend)
    return Geometry(g.normal, g.position, g.mask, g.material_id, camera_position(cam64).float(), g, sources, None)


def _camera_size(camera) -> tuple[int, int, int]:
    from ..camera import camera_size

    height, width = camera_size(camera)
    return int(camera.batch_size), height, width


def _refuse_synthetic_options(args: argparse.Namespace) -> None:
    for option, value in (("--size", args.size), ("--views", args.views), ("--noise", args.noise),
                          ("--seed", args.seed)):
        if value is not None:
            raise ValueError(f"{option}: an option of the default-scene fit; with --images the images and the "
                             "geometry set it")


# What a MESH file is named (tp.gbuffer.from_mesh reads them through trimesh).
_MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")


def _check_inputs_given(args: argparse.Namespace) -> None:
    if not args.images:
        raise ValueError("--images: expected the photographs to fit (one per view) with --gbuffer, MESH or --scene")
    for path in args.images:  # --images takes every name after it: a mesh given after the images lands here
        if Path(path).suffix.lower() in _MESH_SUFFIXES:
            raise ValueError(f"--images: {path!r} looks like a mesh file: give MESH files before --images")
    if not args.scene:
        raise ValueError("--images: needs --scene FILE, the lights, ambient light and model the images were taken "
                         "under")
    if args.gbuffer and args.meshes:
        raise ValueError("--gbuffer: give the geometry once: --gbuffer G.npz or MESH files, not both")


def _check_counts(images: Tensor, views: int, height: int, width: int, source: str) -> None:
    if images.shape[0] != views:
        raise ValueError(f"--images: {images.shape[0]} image(s) for the {views} view(s) of {source}: one image per "
                         "view, in the order of the views")
    if tuple(images.shape[2:]) != (height, width):
        raise ValueError(f"--images: the images are {size_text(*images.shape[2:])}, {source} "
                         f"{size_text(height, width)}")


def _check_ids(ids: Tensor, mask: Tensor) -> None:
    seen = ids[mask & (ids >= 0)]
    if seen.numel() == 0:
        raise ValueError("--images: no pixel with a material id >= 0 is seen (or unclipped) in the images")
    labels, counts = torch.unique(seen, return_counts=True)
    short = [(int(i), int(n)) for i, n in zip(labels, counts) if 3 * int(n) < _UNKNOWNS]
    if short:
        which = ", ".join(f"id {i}: {n} pixel(s)" for i, n in short)
        raise ValueError(f"--images: too few pixels to fit ({which}; 3 values per pixel for the {_UNKNOWNS} unknowns "
                         "of a material); use --groups global")


def _held_maps(desc, geometry: Geometry, args: argparse.Namespace) -> dict[str, Tensor]:
    """``--groups pixel``: k_a, k_s and alpha of every pixel from the scene file's material of its id."""
    materials = list(desc.materials)
    ids = geometry.material_id
    if not materials:
        raise ValueError(f"--groups pixel: {args.scene!r} has no materials to hold k_a, k_s and alpha at")
    if ids is None:
        if len(materials) != 1:
            raise ValueError(f"--groups pixel: the geometry has no material ids to choose among the "
                             f"{len(materials)} materials of {args.scene!r}")
        ids = torch.zeros_like(geometry.mask, dtype=torch.int64)
    if int(ids.max()) >= len(materials):
        raise ValueError(f"--groups pixel: {args.scene!r} has {len(materials)} material(s), the geometry material "
                         f"id {int(ids.max())}")
    rows = ids.clamp_min(0)[:, 0]  # (B, H, W); background pixels are not fitted

    def table(name: str, channels: int) -> Tensor:
        return torch.stack([torch.as_tensor(getattr(m, name), dtype=torch.float32).reshape(-1).expand(channels)
                            for m in materials])

    return {name: table(name, c)[rows].permute(0, 3, 1, 2).contiguous()
            for name, c in (("ambient", 3), ("specular", 3), ("shininess", 1))}


def _material_count(desc, meshes: list[Path] | str, ids: Tensor | None) -> int:
    """How many materials the fitted scene file lists: one per mesh, else one per id of the G-buffer (at least
    those of the input file)."""
    if isinstance(meshes, list) and meshes:
        return len(meshes)
    if meshes == "default":
        from ..scene import default_materials

        return len(default_materials())
    top = int(ids.max()) + 1 if ids is not None and ids.numel() else 1
    return max(len(desc.materials), top, 1)


def _rows(result, ids: list[int]) -> list[tuple[Any, str, str, float, float, bool]]:
    """``(id, quantity, channel, value, sigma, determined)`` of every fitted value."""
    from ..fit.material_fit import QUANTITIES

    rows = []
    for k, i in enumerate(ids):
        for q in QUANTITIES:
            values, sigma, ok = result.tables[q][k], result.uncertainty[q][k], result.determined[q][k]
            for c in range(values.numel()):
                channel = "RGB"[c] if q != "shininess" else "-"
                rows.append((i, q, channel, float(values[c]), float(sigma[c]), bool(ok[c])))
    return rows


def _print_table(rows) -> None:
    print(f"{'id':>5} {'quantity':<10} {'channel':<7} {'fitted':>10} {'+-sigma':>10} {'determined':>10}")
    for i, q, c, v, sd, ok in rows:
        print(f"{i!s:>5} {q:<10} {c:<7} {v:>10.4f} {'+-' + format(sd, '.1e'):>10} {'yes' if ok else 'NO':>10}")


def _write_table(path: Path, rows) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["id", "quantity", "channel", "value", "sigma", "determined"])
        for i, q, c, v, sd, ok in rows:
            writer.writerow([i, q, c, repr(v), repr(sd), "yes" if ok else "no"])


def _plain_material(m):
    """A fitted per-id material with ``(3,)`` tensors and a float shininess, as the scene file holds them."""
    from ..material import Material

    return Material(*(m.ambient.detach().reshape(3).clone(), m.diffuse.detach().reshape(3).clone(),
                      m.specular.detach().reshape(3).clone(), float(m.shininess)))


def run_user_data(args: argparse.Namespace) -> int:
    from .. import scene as scene_package
    from ..fit import FitOptions, fit_material
    from ..shading import shade

    # Before any work: what was asked, every file named, the folder written to, the extras.
    _check_inputs_given(args)
    _refuse_synthetic_options(args)
    if args.steps is not None and args.steps < 0:
        raise ValueError(f"--steps: expected >= 0, got {args.steps}")
    pixel = args.groups == "pixel"
    names = ["loss.png", "images.png", *(PIXEL_NAMES if pixel else (TABLE_NAME, SCENE_NAME))]
    out = check_out_folder(args.out, names)
    require_fit_extra("fit")
    for path in args.images:
        _check_exists(path, "--images", "image file")
    desc = load_scene_file(args.scene)
    if args.gbuffer:
        _check_exists(args.gbuffer, "--gbuffer", "G-buffer file")
        sources, recorded = None, desc.meshes
    else:
        sources, recorded = _mesh_sources(args, desc)
        if args.meshes and desc.materials and len(desc.materials) != len(args.meshes):
            raise ValueError(f"MESH: {len(args.meshes)} mesh file(s), the scene file {args.scene!r} "
                             f"{len(desc.materials)} material(s): one material per mesh (material id)")
        if desc.camera is None:
            raise ValueError(f"--scene: {args.scene!r} has no camera: ray casting the meshes needs one (or give "
                             "--gbuffer G.npz)")
        require_mesh_extra("fit")
    images, encodings, clipped = read_images(args.images)
    if args.gbuffer:
        geometry = load_gbuffer_file(args.gbuffer)
        views, height, width = geometry.normal.shape[0], *geometry.normal.shape[2:]
        _check_counts(images, views, height, width, f"--gbuffer {args.gbuffer!r}")
    else:
        views, height, width = _camera_size(desc.camera)
        _check_counts(images, views, height, width, f"the camera of --scene {args.scene!r}")
    lights, model = desc.lights.to(torch.float32), args.model or desc.model
    # The scene file's lights are those the images were taken under: a G-buffer file's own (those it was
    # rendered with) are not used, and said so when they are other lights.
    other_lights = _light_difference(geometry.lights, lights) if args.gbuffer else None
    if args.shadows == "fit" and args.gbuffer:
        vis = geometry.visibility
        if vis is None:
            raise ValueError(f"--shadows: {args.gbuffer!r} has no light_visibility (render --save-gbuffer "
                             "--shadows writes it); or give MESH files to cast shadow rays through")
        if vis.shape[1] != lights.num_lights:
            raise ValueError(f"--shadows: the light_visibility of {args.gbuffer!r} has {vis.shape[1]} lights, "
                             f"the scene file {lights.num_lights}")
    check_image_memory(height, width, views, _BYTES_PER_PIXEL,
                       shared_per_pixel=0 if args.gbuffer else cast_bytes_per_pixel("auto"), images_option="--images")

    if not args.gbuffer:
        geometry = _cast(sources, desc)
    geometry = geometry._replace(normal=_facing_camera(geometry.normal, geometry.position, geometry.eye))
    groups_kind = args.groups or ("ids" if geometry.material_id is not None else "global")
    if groups_kind == "ids" and geometry.material_id is None:
        raise ValueError(f"--groups ids: {args.gbuffer!r} has no material_id map (render --save-gbuffer writes it); "
                         "use --groups global or pixel")
    mask = geometry.mask & ~clipped
    if groups_kind == "ids":
        _check_ids(geometry.material_id, mask)
    elif int(mask.sum()) * 3 < _UNKNOWNS:
        raise ValueError("--images: too few unclipped surface pixels to fit a material")
    vis = None
    if args.shadows == "fit":
        if args.gbuffer:
            vis = geometry.visibility.float()
        else:
            from ..gbuffer import visibility

            vis = visibility(geometry.gbuffer, lights, geometry.meshes)
    ambient = torch.as_tensor(desc.ambient_light, dtype=torch.float32).reshape(3)
    groups: Any = geometry.material_id if groups_kind == "ids" else groups_kind
    # One image per view gives 3 values per pixel: a per-pixel k_d, with the rest held at the scene file's values.
    fixed = _held_maps(desc, geometry, args) if pixel else None
    how = FitOptions(optimizer=args.optimizer, steps=args.steps, progress=not args.no_progress)
    result = fit_material(images, geometry.normal, geometry.position, geometry.eye, lights, ambient_light=ambient,
                          mask=mask, model=model, groups=groups, fixed=fixed, loss=args.loss, visibility=vis,
                          options=how)

    kinds = ", ".join(sorted({f"{e} ({n})" for e, n in ((e, encodings.count(e)) for e in encodings)}))
    print(f"fit {len(args.images)} image(s) of {size_text(height, width)} [{kinds}], {model}, groups "
          f"{groups_kind}: start {result.init}, {result.optimizer} {result.iterations} iterations, "
          f"{result.seconds:.2f} s, final loss {result.final_loss:.3e} ({result.status})")
    if other_lights:
        print(f"note: the lights of --gbuffer {args.gbuffer!r} are not those of --scene {args.scene!r} "
              f"({other_lights}): fitted under the scene file's lights")
    left_out = int((geometry.mask & clipped).sum())
    if left_out:
        print(f"note: {left_out} surface pixel(s) left out: clipped at the file's largest value (or not finite)")
    rows: list = []
    if pixel:
        print("k_a, k_s and alpha held at the scene file's materials; k_d per pixel: material_maps.npz, diffuse.png")
        print("note: one image per view gives each pixel as many values as unknowns (k_d RGB): no residual is left "
              "to estimate the noise, so the standard errors are inf and no value is reported determined")
    else:
        ids = result.ids.tolist() if result.ids is not None else ["all"]
        rows = _rows(result, ids)
        _print_table(rows)
    if pixel:  # the fitted k_d of the fitted pixels (the held values and the background are no unknowns)
        flags = [_pixel_map(result.determined["diffuse"], mask)[mask.expand(-1, 3, -1, -1)]]
    else:
        flags = list(result.determined.values())
    total = sum(int(d.numel()) for d in flags)
    determined = sum(int(d.sum()) for d in flags)
    print(f"determined: {determined} of {total} values" + ("" if determined == total else
          " (the others are not pinned down by these images: more views, other lights or less noise)"))
    for note in result.notes:
        print(f"note: {note}")
    above = _above_one(rows, result.material.diffuse, mask)  # (no rows with --groups pixel: its k_d map)
    if above:
        print(f"note: fitted reflectance above 1 ({above}): usually a wrong image encoding (8-bit files are read "
              "as sRGB, 16-bit PNG and EXR as linear) or light intensities too low in the scene file")
    with torch.no_grad():
        rendered = shade(geometry.normal, geometry.position, geometry.eye, lights, result.material,
                         ambient_light=ambient, mask=mask, model=model, visibility=vis)
    steps = _residual_steps(images, rendered, mask, encodings)
    if steps > _MISFIT_STEPS:
        print(f"note: the model does not explain the images: RMS residual {steps:.0f} quantisation steps of the "
              "image files on the fitted pixels (rounding alone leaves 0.3): check the image encoding, lights and "
              "geometry; \"determined\" is a statistical verdict and cannot detect a model mismatch")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .fit import _save_loss, _save_pictures

    out.mkdir(exist_ok=True)  # its parent was checked to exist
    written = []
    if pixel:
        written += _write_maps(out, result, mask)
    else:
        _write_table(out / TABLE_NAME, rows)
        written.append(out / TABLE_NAME)
        count = _material_count(desc, recorded, geometry.material_id)
        if groups_kind == "ids":
            # The ids the images do not show keep the scene file's material (or the renderer's default).
            fitted = [*desc.materials[:count], *[DEFAULT_MATERIAL] * (count - len(desc.materials))]
            for i, m in zip(ids, result.materials):
                if m is not None:
                    fitted[i] = _plain_material(m)
        else:
            fitted = [_plain_material(result.materials[0])] * count
        meshes = recorded if recorded is not None else desc.meshes
        fitted_scene = dataclasses.replace(desc, materials=fitted, model=model, meshes=meshes)
        written.append(Path(scene_package.save(out / SCENE_NAME, fitted_scene)))
    _save_loss(out / "loss.png", result.loss_history, result.final_loss,
               f"torchphong fit ({result.init} start, {result.optimizer})", f"{args.loss} loss", plt)
    _save_pictures(out / "images.png", images, rendered, mask, plt)
    written += [out / "images.png", out / "loss.png"]
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


# A fit whose RMS residual is above this many quantisation steps of the image files is not explained by the model
# (rounding alone leaves 1 / sqrt(12) = 0.29 steps RMS).
_MISFIT_STEPS = 10.0
# At most this many values are named in the note on reflectances above 1.
_NAMED_VALUES = 6


def _above_one(rows, diffuse: Tensor, mask: Tensor) -> str:
    """The fitted k_a and k_d values above 1 as the note names them (``""`` when none): ``id 0 diffuse R 1.25``
    per value of the table ``rows``; without rows (``--groups pixel``), how many pixels of the k_d map."""
    if not rows:
        if diffuse.dim() < 4:
            return ""
        over = (diffuse.expand(mask.shape[0], 3, *mask.shape[2:]) > 1).any(1, keepdim=True) & mask
        count = int(over.sum())
        return f"diffuse of {count} pixel(s), up to {float(diffuse.amax(1, keepdim=True)[over].max()):.3g}" \
            if count else ""
    over = [(i, q, c, v) for i, q, c, v, _, _ in rows if q in ("ambient", "diffuse") and v > 1]
    named = [f"{'' if i == 'all' else f'id {i} '}{q} {c} {v:.3g}" for i, q, c, v in over[:_NAMED_VALUES]]
    more = f" and {len(over) - _NAMED_VALUES} more" if len(over) > _NAMED_VALUES else ""
    return ", ".join(named) + more


def _residual_steps(observed: Tensor, rendered: Tensor, mask: Tensor, encodings: list[str]) -> float:
    """The RMS of ``rendered - observed`` on the pixels of ``mask``, in quantisation steps of each image's file:
    1/255 of the sRGB code for 8-bit images (compared encoded), 1/65535 for 16-bit PNG, a half float's step
    (2^-10 of the value) for EXR.

    Example:
        >>> import torch
        >>> x = torch.full((1, 3, 2, 2), 0.5, dtype=torch.float64)
        >>> mask = torch.ones(1, 1, 2, 2, dtype=torch.bool)
        >>> round(_residual_steps(x, x + 2 / 65535, mask, ["16-bit linear"]), 6)
        2.0
        >>> round(_residual_steps(x, x + 0.01, mask, ["8-bit sRGB"]), 1)  # 0.01 at 0.5 linear: 1.7 sRGB codes
        1.7
    """
    from ..color import to_srgb

    total, count = 0.0, 0
    for v, encoding in enumerate(encodings):
        inside = mask[v:v + 1].expand(1, 3, *mask.shape[2:])
        if not bool(inside.any()):
            continue
        obs, fit = observed[v:v + 1].double(), rendered[v:v + 1].double()
        if encoding == "8-bit sRGB":
            error = (to_srgb(fit) - to_srgb(obs)) * 255
        elif encoding == "16-bit linear":
            error = (fit - obs) * 65535
        else:
            error = (fit - obs) / (obs.abs().clamp_min(2.0 ** -14) * 2.0 ** -10)
        total += float((error[inside] ** 2).sum())
        count += int(inside.sum())
    return math.sqrt(total / count) if count else 0.0


def _pixel_map(table: Tensor, mask: Tensor) -> Tensor:
    """A per-pixel fit's ``(B * H * W, C)`` table (views, then pixels row by row) as a ``(B, C, H, W)`` map."""
    b, _, h, w = mask.shape
    return table.reshape(b, h, w, -1).permute(0, 3, 1, 2)


def _write_maps(out: Path, result, mask: Tensor) -> list[Path]:
    """``--groups pixel``: the per-pixel maps and the k_d texture (sRGB, as textures are stored)."""
    from ..color import save_png

    m = result.material

    def full(v, channels):
        t = torch.as_tensor(v, dtype=torch.float32)
        return t.reshape(-1, channels, 1, 1).expand(mask.shape[0], channels, *mask.shape[2:]) if t.dim() < 4 \
            else t.expand(mask.shape[0], channels, *mask.shape[2:])

    arrays = {"ambient": full(m.ambient.detach(), 3), "diffuse": full(m.diffuse.detach(), 3),
              "specular": full(m.specular.detach(), 3), "shininess": full(m.shininess.detach(), 1), "mask": mask,
              # k_d is observed only where some light reaches the pixel; elsewhere it stays at the fit's floor.
              "lit": result.lit.expand_as(mask)}
    maps = out / PIXEL_NAMES[0]
    with open(maps, "wb") as f:
        np.savez(f, **{k: v.cpu().numpy() for k, v in arrays.items()},
                 diffuse_sigma=_pixel_map(result.uncertainty["diffuse"], mask).cpu().numpy(),
                 diffuse_determined=_pixel_map(result.determined["diffuse"], mask).cpu().numpy())
    texture = out / PIXEL_NAMES[1]
    save_png(torch.where(mask, arrays["diffuse"], torch.zeros(())), texture, columns=None)
    return [maps, texture]
