"""``torchphong fit``: fit Phong materials to your own images, or to a render of the default scene.

Your data (``--images``): the photographs, one per view, with the geometry they show (a G-buffer file of
``torchphong render --save-gbuffer``, or MESH files ray cast with the camera of the scene file, or the scene
file's own meshes) and the scene file (``--scene``) of the lights, ambient light and model they were taken under.
8-bit images are decoded from sRGB, 16-bit PNG and EXR read as linear (:mod:`torchphong.image_files`); pixels
clipped at the file's largest value are left out. ``--out`` gets ``fitted-scene.json`` (the scene with its
materials replaced by the fit), ``materials.csv`` (value, standard error and whether the images determine it, per
field, channel and material id; also printed), ``images.png`` and ``loss.png``; ``--groups pixel`` writes
``material_maps.npz`` and ``diffuse.png`` (the k_d map of each view) instead of the scene file.

The default scene (no data given): render it with known materials, fit them back, and report the errors.
Prints a table of true and fitted values per material id with their standard errors and whether the images
determine them, and writes ``loss.png`` (the loss curve, log scale) and ``images.png`` (observed, fitted and the
absolute error on the fitted pixels, per view) to ``--out``. ``--views N`` renders the scene from N cameras around
it and fits all views at once: values one view leaves undetermined (a highlight that one camera does not see)
become determined. ``--shadows`` renders the observed images with cast shadows (shadow rays through the scene's
meshes, ``tp.gbuffer.visibility``) and fits with that visibility; ``--shadows ignore`` fits them without it, to
show the bias of a fit that does not know the shadows.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch

from ..color import to_srgb
from ..shading import MODELS, shade
from ._output import (
    cast_bytes_per_pixel,
    check_image_memory,
    check_output_file,
    require_fit_extra,
    require_mesh_extra,
    size_text,
)

# The image size when --size is not given, (H, W).
DEFAULT_SIZE = (128, 128)
# Measured peak memory of a fit of the default scene: about 2.4 KB per pixel and view at 256 x 256 and 512 x 512
# (the render, the fit's residuals and Jacobian, the pictures), rounded up; the scene's ray casting comes on top.
_BYTES_PER_PIXEL = 4000


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="fit materials to your images (or the default scene's render)", description=__doc__,
                       epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("meshes", nargs="*", metavar="MESH",
                   help="with --images: mesh files (one per material id, in order) ray cast with the --scene camera; "
                        "give them before --images, which takes every file name after it")
    data = p.add_argument_group("your data (see docs/command-line.md)")
    data.add_argument("--images", nargs="+", metavar="IMAGE",
                      help="the photographs to fit, one per view in the order of the views: 8-bit PNG/JPEG "
                           "(sRGB), 16-bit PNG or EXR (linear)")
    data.add_argument("--gbuffer", metavar="G.npz",
                      help="the geometry: a G-buffer file of torchphong render --save-gbuffer (instead of MESH)")
    data.add_argument("--scene", metavar="FILE",
                      help="scene file with the lights, ambient light and model the images were taken under "
                           "(and the camera, for MESH)")
    synthetic = p.add_argument_group("the default scene (without --images)")
    synthetic.add_argument("--size", type=int, nargs=2, default=None, metavar=("H", "W"),
                           help=f"image height and width in pixels (default: {DEFAULT_SIZE[0]} {DEFAULT_SIZE[1]})")
    synthetic.add_argument("--noise", type=float, default=None,
                           help="Gaussian noise sigma added to the render (linear; default 0)")
    synthetic.add_argument("--seed", type=int, default=None, help="seed of the noise (default 0)")
    synthetic.add_argument("--views", type=int, default=None, metavar="N",
                           help="fit from N views of the scene at once (cameras orbiting it, 30 degrees apart)")
    p.add_argument("--model", choices=MODELS, default=None,
                   help="shading model (default: the scene file's, or phong)")
    p.add_argument("--groups", choices=("ids", "global", "pixel"), default=None,
                   help="one material per material id (default where the geometry has ids), one for the whole "
                        "image, or (pixel, with --images) a diffuse colour per pixel, k_a, k_s and alpha held at the "
                        "scene file's materials")
    p.add_argument("--loss", choices=("l2", "l1", "huber"), default="l2")
    p.add_argument("--optimizer", choices=("auto", "lbfgs", "adam"), default="auto")
    p.add_argument("--steps", type=int, default=None, help="refinement iterations (default: the optimizer's)")
    p.add_argument("--shadows", nargs="?", const="fit", choices=("fit", "ignore"), default=None,
                   help="render the observed images with cast shadows and fit with their visibility (fit, the "
                        "default), or without it (ignore: shows the bias of not modelling them); with --images: "
                        "fit with the shadows of the meshes (or the G-buffer file's light_visibility)")
    p.add_argument("--out", default="torchphong-fit",
                   help="folder for the results (created if missing; its parent must exist)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


_EPILOG = """\
examples:
  torchphong fit                                        the default scene: render, fit back, compare
  torchphong fit --gbuffer g.npz --images photo.png --scene scene.json --out fitted
  torchphong fit bunny.obj --images front.png side.png --scene scene.json --groups global
"""


def _load_scene(height: int, width: int):
    """The built-in default scene (imported here so that the command line starts fast); its meshes need the
    ``[mesh]`` extra, named in one line when it is missing."""
    require_mesh_extra("fit")
    from ..scene import default_scene

    return default_scene(height, width)


# The extra views orbit the scene's target about the vertical, alternately left and right, this far apart.
_VIEW_STEP_DEGREES = 30.0


def _views(scene, height: int, width: int, count: int):
    """``count`` views of the scene: its own camera, then cameras turned about the vertical through the target.

    Returns ``(gbuffers, camera_positions)``: lists of one G-buffer and one ``(1, 3)`` eye per view."""
    gbuffers, eyes = [scene.gbuffer], [scene.camera_position.reshape(1, 3)]
    if count == 1:
        return gbuffers, eyes
    if not getattr(scene, "meshes", None):
        raise ValueError("--views: this scene has no meshes to render other views from")
    from ..camera import camera_position, look_at
    from ..gbuffer import from_mesh
    from ..scene import DEFAULT_EYE, DEFAULT_FOV, DEFAULT_TARGET

    g0 = scene.gbuffer
    for k in range(1, count):
        angle = math.radians(_VIEW_STEP_DEGREES * ((k + 1) // 2) * (1 if k % 2 else -1))
        dx, dz = DEFAULT_EYE[0] - DEFAULT_TARGET[0], DEFAULT_EYE[2] - DEFAULT_TARGET[2]
        eye = (DEFAULT_TARGET[0] + dx * math.cos(angle) + dz * math.sin(angle), DEFAULT_EYE[1],
               DEFAULT_TARGET[2] - dx * math.sin(angle) + dz * math.cos(angle))
        camera = look_at(eye, DEFAULT_TARGET, height=height, width=width, fov_degrees=DEFAULT_FOV,
                         dtype=torch.float64)
        gbuffers.append(from_mesh(scene.meshes, camera, materials=scene.materials, normals="auto",
                                  device=g0.position.device, dtype=g0.position.dtype))
        eyes.append(camera_position(camera).to(g0.position))
    return gbuffers, eyes


def _shadows(scene, gbuffers) -> list[torch.Tensor]:
    """``--shadows``: the ``(1, M, H, W)`` visibility of every view's pixels toward the scene's lights, cast
    through its meshes."""
    if not getattr(scene, "meshes", None):
        raise ValueError("--shadows: this scene has no meshes to cast shadow rays through")
    from ..gbuffer import visibility

    return [visibility(g, scene.lights, scene.meshes) for g in gbuffers]


def _shadow_note(vis: torch.Tensor, mask: torch.Tensor, mode: str) -> str:
    """How much of the fitted pixels' direct light the shadows take, and whether the fit was told."""
    inside = mask.expand_as(vis)
    share = float((vis[inside] == 0).double().mean()) if bool(inside.any()) else 0.0
    told = ("fitted with their visibility (fit_material(visibility=...))" if mode == "fit" else
            "fitted WITHOUT their visibility (--shadows ignore): the shadowed pixels bias the fit (k_d mostly "
            "down); drop 'ignore' to model them")
    return f"shadows: {100 * share:.1f}% of the fitted pixel-lights are in shadow; {told}"


def _fields(material) -> list[tuple[str, list[float]]]:
    out = []
    for name in ("ambient", "diffuse", "specular", "shininess"):
        v = getattr(material, name)
        values = v.detach().flatten().tolist() if isinstance(v, torch.Tensor) else [float(v)]
        if name != "shininess" and len(values) == 1:
            values = values * 3
        out.append((name, values))
    return out


def _table(truth: list, fitted: list, ids: list[int], sigma: dict | None = None,
           determined: dict | None = None) -> list[str]:
    """Rows ``truth[k]``, ``fitted[k]`` of material id ``ids[k]`` (row ``k`` of ``sigma[quantity]`` and
    ``determined[quantity]``, the fit's standard errors and flags): 8 columns, id, quantity, channel, true, fitted,
    error, +-sigma and determined ("yes" or "NO")."""
    lines = [f"{'id':>3} {'quantity':<10} {'channel':<7} {'true':>10} {'fitted':>10} {'error':>10} "
             f"{'+-sigma':>10} {'determined':>10}"]
    for k, (i, t, f) in enumerate(zip(ids, truth, fitted)):
        if f is None:
            continue
        for (name, tv), (_, fv) in zip(_fields(t) if t is not None else _fields(f), _fields(f)):
            for c, (a, b) in enumerate(zip(tv, fv)):
                channel = "RGB"[c] if name != "shininess" else "-"
                sd = float(sigma[name][k, c]) if sigma else math.nan
                ok = ("yes" if bool(determined[name][k, c]) else "NO") if determined else "?"
                tail = f"{'+-' + format(sd, '.1e'):>10} {ok:>10}"
                if t is None:
                    lines.append(f"{i:>3} {name:<10} {channel:<7} {'?':>10} {b:>10.4f} {'-':>10} {tail}")
                    continue
                err = f"{abs(b - a) / abs(a) * 100:9.3f}%" if name == "shininess" and a else f"{abs(b - a):10.2e}"
                lines.append(f"{i:>3} {name:<10} {channel:<7} {a:>10.4f} {b:>10.4f} {err:>10} {tail}")
    return lines


# The unknowns of one material: k_a, k_d, k_s per RGB channel and alpha (the scene has ambient light).
_UNKNOWNS = 10


def _check_out_folder(text: str) -> Path:
    """``--out``: an existing folder whose loss.png and images.png can be written, or a new one (created when
    the results are written) in an existing, writable folder; like every command, no folder tree is created.

    Raises:
        ValueError: naming ``--out``, what was expected and what the path is.
    """
    out = Path(text)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: expected a folder for loss.png and images.png, got the file {str(out)!r}")
    if out.is_dir():
        for name in ("loss.png", "images.png"):
            check_output_file(out / name, "--out")
    else:
        check_output_file(out, "--out")  # a new folder: its parent must exist and be writable
    return out


def _check_determined(ids: torch.Tensor, mask: torch.Tensor, height: int, width: int) -> None:
    """Refuse a --size that leaves a material fewer observed values (3 per pixel) than its 10 unknowns: the fit
    would report it "converged" with values the image does not determine."""
    seen = ids[mask & (ids >= 0)]
    if seen.numel() == 0:
        raise ValueError(f"--size: at {height} x {width} pixels the camera sees no surface; use a larger --size")
    labels, counts = torch.unique(seen, return_counts=True)
    short = [(int(i), int(n)) for i, n in zip(labels, counts) if 3 * int(n) < _UNKNOWNS]
    if short:
        which = ", ".join(f"id {i}: {n} pixel(s)" for i, n in short)
        raise ValueError(f"--size: {height} x {width} pixels leave too few values to fit ({which}; 3 values per "
                         f"pixel for the {_UNKNOWNS} unknowns of a material); use a larger --size")


def _panels(observed: torch.Tensor, fitted: torch.Tensor, mask: torch.Tensor):
    """One view's pictures as ``(H, W, 3)`` sRGB arrays in [0, 1] (observed, fitted) and the ``(H, W)`` absolute
    error, mean over RGB in linear radiance; NaN on the background, which is not fitted (the observed render
    has a sky there, the fitted one nothing: comparing them would paint a fit error where there is none)."""
    import numpy as np

    inside = mask[0].cpu().numpy().astype(bool)
    pictures = []
    for image in (observed, fitted):
        rgb = to_srgb(image[None].clamp_min(0))[0].permute(1, 2, 0).cpu().double().numpy()
        rgb[~inside] = np.nan
        pictures.append(rgb)
    error = (fitted - observed).abs().mean(0).cpu().double().numpy()
    error[~inside] = np.nan
    return pictures[0], pictures[1], error


def _save_pictures(path: Path, observed: torch.Tensor, fitted: torch.Tensor, mask: torch.Tensor, plt) -> None:
    """``images.png``: per view a row of observed, fitted and error panels, each labelled, upscaled without
    smoothing to at least 256 pixels, the background a flat grey; the error in a colour map with its bar."""
    import numpy as np

    views, _, height, width = observed.shape
    errors = [_panels(observed[v], fitted[v], mask[v])[2] for v in range(views)]
    finite = np.concatenate([e[np.isfinite(e)] for e in errors])
    top = float(finite.max()) if finite.size and finite.max() > 0 else 1e-6
    scale = max(1.0, 256.0 / max(height, width))
    panel_w, panel_h = width * scale / 100, height * scale / 100
    fig, axes = plt.subplots(views, 3, figsize=(3 * panel_w + 1.6, views * (panel_h + 0.5)), dpi=100,
                             squeeze=False)
    # Background: a neutral grey the colour map does not contain, said in the title.
    cmap = plt.get_cmap("magma").with_extremes(bad=(0.8, 0.8, 0.8))
    # The background of the photographs: a light checkerboard, which no shaded surface looks like.
    rows, cols = np.indices((height, width))
    checker = np.where(((rows // 4 + cols // 4) % 2)[..., None] == 0, 0.9, 0.75) * np.ones(3)
    for v in range(views):
        obs, fit, err = _panels(observed[v], fitted[v], mask[v])
        for ax, picture, label in ((axes[v, 0], obs, "observed"), (axes[v, 1], fit, "fitted")):
            picture = np.where(np.isnan(picture), checker, picture)
            ax.imshow(picture, interpolation="nearest")
            ax.set_title(f"{label}" + (f" (view {v})" if views > 1 else ""), fontsize=9)
        shown = axes[v, 2].imshow(np.ma.masked_invalid(err), cmap=cmap, vmin=0.0, vmax=top, interpolation="nearest")
        axes[v, 2].set_title("|fitted - observed|, mean RGB", fontsize=9)
        bar = fig.colorbar(shown, ax=axes[v, 2], fraction=0.046, pad=0.03)
        bar.set_label("linear radiance", fontsize=8)
        bar.ax.tick_params(labelsize=7)
        for ax in axes[v]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"checkerboard / grey: background (not fitted); error scale 0 to {top:.2e} (linear)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _save_loss(path: Path, history: list[float], final: float, title: str, ylabel: str, plt) -> None:
    """``loss.png``: the loss at every iteration and the final one, log scale, integer iteration ticks and
    markers large enough to read for a 1-iteration fit."""
    from matplotlib.ticker import MaxNLocator

    values = [*history, final] if history else [final]
    positive = [v for v in values if v > 0 and math.isfinite(v)]
    floor = min(positive) / 10 if positive else 1e-30
    values = [v if v > 0 else floor for v in values]  # a loss of exactly 0 has no place on a log axis
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    ax.semilogy(range(len(values)), values, marker="o", markersize=5, linewidth=1.2)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlim(-0.5, max(len(values) - 1, 1) + 0.5)
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    if args.images or args.gbuffer or args.scene or args.meshes:
        from .fit_data import run_user_data

        return run_user_data(args)
    return _run_default_scene(args)


def _run_default_scene(args: argparse.Namespace) -> int:
    from ..fit import FitOptions, fit_material

    if args.groups == "pixel":
        raise ValueError("--groups pixel: needs --images (one render of the default scene per view determines no "
                         "per-pixel material)")
    args.size = DEFAULT_SIZE if args.size is None else args.size
    args.noise = 0.0 if args.noise is None else args.noise
    args.seed = 0 if args.seed is None else args.seed
    args.views = 1 if args.views is None else args.views
    args.model = args.model or "phong"
    args.groups = args.groups or "ids"
    h, w = args.size
    if h <= 0 or w <= 0:
        raise ValueError(f"--size: expected positive H W, got {h} {w}")
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise ValueError(f"--noise: expected a finite sigma >= 0, got {args.noise}")
    if args.steps is not None and args.steps < 0:
        raise ValueError(f"--steps: expected >= 0, got {args.steps}")
    if args.views < 1:
        raise ValueError(f"--views: expected N >= 1, got {args.views}")
    # Before any work: the folder and files it writes, and matplotlib for the loss plot.
    out = _check_out_folder(args.out)
    require_fit_extra("fit")
    require_mesh_extra("fit")
    check_image_memory(h, w, args.views, _BYTES_PER_PIXEL, shared_per_pixel=cast_bytes_per_pixel("auto"))
    scene = _load_scene(h, w)
    gbuffers, eyes = _views(scene, h, w, args.views)
    normal = torch.cat([g.normal for g in gbuffers])
    position = torch.cat([g.position for g in gbuffers])
    material_id = torch.cat([g.material_id for g in gbuffers])
    mask = torch.cat([g.mask for g in gbuffers])
    eye = torch.cat(eyes)
    groups = material_id if args.groups == "ids" else "global"
    _check_determined(material_id if args.groups == "ids" else torch.zeros_like(material_id), mask, h, w)
    shadows = _shadows(scene, gbuffers) if args.shadows else [None] * len(gbuffers)
    with torch.no_grad():
        clean = torch.cat([scene.render(model=args.model, visibility=shadows[0])] + [
            g.shade(e, scene.lights, ambient_light=scene.ambient_light, model=args.model, visibility=v)
            for g, e, v in zip(gbuffers[1:], eyes[1:], shadows[1:])])
    # What the fit is told: the shadows of the render, unless asked to leave them out.
    vis = torch.cat(shadows) if args.shadows == "fit" else None
    generator = torch.Generator(device=clean.device).manual_seed(args.seed)
    noise = torch.randn(clean.shape, generator=generator, dtype=clean.dtype, device=clean.device) * args.noise
    observed = torch.where(mask, clean + noise, clean)
    how = FitOptions(optimizer=args.optimizer, steps=args.steps, progress=not args.no_progress)
    result = fit_material(observed, normal, position, eye, scene.lights,
                          ambient_light=scene.ambient_light, mask=mask, model=args.model, groups=groups,
                          loss=args.loss, visibility=vis, options=how)
    # The fit's rows are the ids that occur (some may not at a small --size), in result.ids.
    ids = result.ids.tolist() if result.ids is not None else [0]
    truth = [scene.materials[i] for i in ids] if args.groups == "ids" else (
        list(scene.materials)[:1] if len(scene.materials) == 1 else [None])
    views = f", {args.views} views" if args.views > 1 else ""
    views += {None: "", "fit": ", shadows", "ignore": ", shadows ignored"}[args.shadows]
    print(f"fit {size_text(h, w)}{views}, {args.model}, noise {args.noise:g}, groups {args.groups}: "
          f"start {result.init}, {result.optimizer} {result.iterations} iterations, {result.seconds:.2f} s, final loss "
          f"{result.final_loss:.3e} ({result.status})")
    for line in _table(truth, result.materials, ids, result.uncertainty, result.determined):
        print(line)
    total = sum(int(d.numel()) for d in result.determined.values())
    undetermined = total - sum(int(d.sum()) for d in result.determined.values())
    hint = "the shadows the fit was not told about leave a misfit" if args.shadows == "ignore" else \
        "try more --views or less --noise"
    print(f"determined: {total - undetermined} of {total} values ({undetermined} not pinned down by "
          f"{'this view' if args.views == 1 else f'these {args.views} views'}; {hint})"
          if undetermined else f"determined: all {total} values")
    for note in result.notes:
        print(f"note: {note}")
    if args.shadows:
        print(f"note: {_shadow_note(torch.cat(shadows), mask, args.shadows)}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(exist_ok=True)  # its parent was checked to exist
    _save_loss(out / "loss.png", result.loss_history, result.final_loss,
               f"torchphong fit ({result.init} start, {result.optimizer})", f"{args.loss} loss", plt)
    with torch.no_grad():
        fitted = shade(normal, position, eye, scene.lights, result.material,
                       ambient_light=scene.ambient_light, mask=mask, model=args.model, visibility=vis)
    _save_pictures(out / "images.png", observed, fitted, mask, plt)
    print(f"wrote {out / 'loss.png'} and {out / 'images.png'}")
    return 0
