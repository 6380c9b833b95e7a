"""``torchphong normals``: photometric stereo on your images: per-pixel normals from K >= 3 differently lit photos.

Image k is lit by light k of the scene file alone (``--scene``: K directional lights, in the order of the images;
their diffuse and specular intensities are known), all seen from one fixed camera. The normals are fitted with
the Phong model (:func:`torchphong.fit.recover_normals`: a Lambertian start, a global screen and a
Levenberg-Marquardt refinement), in the world frame of the lights. The view direction (toward the viewer) is minus
the optical axis of the scene file's camera, or ``--view X Y Z``. The pixels solved are the G-buffer's mask with
``--gbuffer``, else those whose brightest observation exceeds ``--threshold``. 8-bit images are decoded from sRGB,
16-bit PNG and EXR read as linear.

``--out`` gets ``normals.png`` (the normal map, RGB = (n + 1) / 2, world frame, black background), ``normals.npz``
(``normal`` (1, 3, H, W), ``diffuse`` k_d, ``mask``, ``solved``, ``trusted``, ``ambiguous``, ``misfit``,
``angle_sigma`` and ``profile_sigma`` in degrees, ``lambertian_normal``, ``specular``, ``shininess``) and
``trust.png``, the per-pixel report of which normals to rely on (:mod:`torchphong.fit.trust_picture`).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch

from ._output import require_fit_extra, size_text

# The files written to --out.
NAMES = ("normals.png", "normals.npz", "trust.png")
DEFAULT_THRESHOLD = 0.01

_EPILOG = """\
examples:
  torchphong normals --images l1.png l2.png l3.png l4.png --scene lights.json --out normals
  torchphong normals --images l*.exr --scene lights.json --gbuffer g.npz --view 0 0 1
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("normals", help="photometric stereo: normals from K >= 3 photos, each under one light",
                       description=__doc__, epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", nargs="+", required=True, metavar="IMAGE",
                   help="K >= 3 images of one view, image k lit by light k of --scene alone: 8-bit PNG/JPEG "
                        "(sRGB), 16-bit PNG or EXR (linear)")
    p.add_argument("--scene", required=True, metavar="FILE",
                   help="scene file with the K directional lights (and the camera, for the view direction)")
    p.add_argument("--gbuffer", metavar="G.npz", help="a G-buffer file (render --save-gbuffer) whose mask says which "
                   "pixels to solve")
    p.add_argument("--view", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="direction toward the viewer, world frame (default: from the scene file's camera)")
    p.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD,
                   help="without --gbuffer: solve the pixels whose brightest observation (linear, max over RGB) "
                        f"exceeds this (default {DEFAULT_THRESHOLD})")
    p.add_argument("--optimizer", choices=("lm", "lbfgs", "adam"), default="lm", help="the refinement (default lm)")
    p.add_argument("--steps", type=int, default=None, help="refinement iterations (default: the optimizer's)")
    p.add_argument("--model", choices=("phong", "blinn-phong", "phong-fast"), default=None,
                   help="shading model (default: the scene file's)")
    p.add_argument("--out", default="torchphong-normals",
                   help="folder for normals.png, normals.npz and trust.png (created if missing; its parent must "
                        "exist)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def _view_direction(args: argparse.Namespace, desc) -> torch.Tensor:
    """``(1, 3)`` unit direction toward the viewer, world frame."""
    if args.view is not None:
        view = torch.tensor(args.view, dtype=torch.float64)
        if not bool(torch.isfinite(view).all()) or float(view.norm()) == 0:
            raise ValueError(f"--view: expected a finite, non-zero direction, got {' '.join(map(str, args.view))}")
    else:
        if desc.camera is None:
            raise ValueError(f"--view: {args.scene!r} has no camera to take the view direction from; give --view X Y Z")
        if desc.camera.batch_size != 1:
            raise ValueError(f"--scene: {args.scene!r} has {desc.camera.batch_size} cameras; photometric stereo "
                             "takes the images of one view (give --view X Y Z)")
        # World-to-camera rotation R: the optical axis (camera +z, OpenCV) is R's third row in the world frame.
        view = -desc.camera.extrinsics[0, 2, :3].to(torch.float64)
    return (view / view.norm()).to(torch.float32).reshape(1, 3)


def _check_lights(lights, count: int, scene: str):
    if count < 3:
        raise ValueError(f"--images: photometric stereo needs K >= 3 images (each under one light), got {count}")
    if lights.num_lights != count:
        raise ValueError(f"--scene: {scene!r} has {lights.num_lights} light(s) for {count} images: image k is lit "
                         "by light k alone, so K lights")
    w = lights.position[..., 3]
    if bool((w != 0).any()):
        which = ", ".join(str(int(i)) for i in torch.nonzero((w != 0).any(0)).flatten())
        raise ValueError(f"--scene: {scene!r}: light(s) {which} are not directional: photometric stereo takes "
                         "directional lights")


def run(args: argparse.Namespace) -> int:
    from ..fit import recover_normals
    from ..fit.trust_picture import save_trust_picture
    from .fit_data import check_out_folder, load_gbuffer_file, load_scene_file, read_images

    if args.steps is not None and args.steps < 0:
        raise ValueError(f"--steps: expected >= 0, got {args.steps}")
    if not (math.isfinite(args.threshold) and args.threshold >= 0):
        raise ValueError(f"--threshold: expected a finite value >= 0, got {args.threshold}")
    # Before any work: the folder written to, the extra for the trust picture, every input.
    out = check_out_folder(args.out, list(NAMES))
    require_fit_extra("normals")
    desc = load_scene_file(args.scene)
    lights = desc.lights.to(torch.float32)
    _check_lights(lights, len(args.images), args.scene)
    view = _view_direction(args, desc)
    images, encodings, clipped = read_images(args.images)
    height, width = images.shape[2:]
    if args.gbuffer:
        geometry = load_gbuffer_file(args.gbuffer)
        if geometry.normal.shape[0] != 1 or tuple(geometry.normal.shape[2:]) != (height, width):
            raise ValueError(f"--gbuffer: {args.gbuffer!r} holds {geometry.normal.shape[0]} view(s) of "
                             f"{size_text(*geometry.normal.shape[2:])}, the images are one view of "
                             f"{size_text(height, width)}")
        mask = geometry.mask[:1]
    else:
        mask = images.amax(1, keepdim=True).amax(0, keepdim=True) > args.threshold
    # A clipped observation is missing data: its pixel is solved from the others only if it is left out; the
    # simple and safe choice is to solve only pixels with no clipped observation.
    mask = mask & ~clipped.any(0, keepdim=True)
    if not bool(mask.any()):
        raise ValueError("--images: no pixel to solve (none in the mask, or all below --threshold or clipped)")
    model = args.model or desc.model
    steps = {} if args.steps is None else {"steps": args.steps}
    fit = recover_normals(images[None], lights, view, mask=mask, model=model, optimizer=args.optimizer,
                          progress=not args.no_progress, **steps)

    solved, trusted = fit.solved & mask, fit.trusted & mask
    print(f"normals of {int(mask.sum())} pixels from {len(args.images)} images of {size_text(height, width)} "
          f"[{', '.join(sorted(set(encodings)))}], {model}: {fit.optimizer} {fit.iterations} iterations, "
          f"{fit.seconds:.2f} s ({fit.status}); {int(solved.sum())} solved, {int(trusted.sum())} trusted, "
          f"{int((fit.ambiguous & solved).sum())} ambiguous, {int((fit.misfit & solved).sum())} misfit; "
          f"k_s {[round(v, 4) for v in fit.material.specular.flatten().tolist()]}, "
          f"alpha {float(fit.material.shininess):.3g}")
    left_out = int((clipped.any(0, keepdim=True)).sum())
    if left_out:
        print(f"note: {left_out} pixel(s) left out: clipped at the file's largest value (or not finite) in some image")
    if float(torch.as_tensor(desc.ambient_light).abs().max()) > 0:
        print("note: the scene file's ambient light is not used: photometric stereo takes images without it")
    for note in fit.notes:
        print(f"note: {note}")

    from ..color import save_png

    out.mkdir(exist_ok=True)  # its parent was checked to exist
    picture = torch.where(solved, fit.normal.clamp(-1, 1) * 0.5 + 0.5, torch.zeros(()))
    save_png(picture, out / NAMES[0], linear=False)
    with open(out / NAMES[1], "wb") as f:
        arrays = {"normal": fit.normal, "diffuse": fit.material.diffuse, "mask": mask, "solved": fit.solved,
                  "trusted": fit.trusted, "ambiguous": fit.ambiguous, "misfit": fit.misfit,
                  "angle_sigma": fit.angle_sigma, "profile_sigma": fit.profile_sigma,
                  "lambertian_normal": fit.lambertian_normal,
                  "specular": fit.material.specular.reshape(3), "shininess": fit.material.shininess.reshape(()),
                  "view_direction": view.reshape(3)}
        np.savez(f, **{k: v.detach().cpu().numpy() for k, v in arrays.items()})
    save_trust_picture(fit, mask, out / NAMES[2])
    print("wrote " + ", ".join(str(Path(out) / n) for n in NAMES))
    return 0
