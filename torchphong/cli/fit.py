"""``torchphong fit``: render the default scene with known materials, fit them back, and report the errors.

Prints a table of true and fitted values per material id, and writes ``loss.png`` (the loss curve) and
``images.png`` (observed, fitted, and 10x the absolute error, side by side) to ``--out``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ..color import save_png
from ..shading import MODELS, shade
from ._output import check_output_file, require_fit_extra, require_mesh_extra


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="fit the default scene's materials back from its render", description=__doc__)
    p.add_argument("--size", type=int, nargs=2, default=(128, 128), metavar=("H", "W"), help="image size")
    p.add_argument("--noise", type=float, default=0.0, help="Gaussian noise sigma added to the render (linear)")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise")
    p.add_argument("--model", choices=MODELS, default="phong")
    p.add_argument("--groups", choices=("ids", "global"), default="ids",
                   help="one material per material id (default) or one for the whole image")
    p.add_argument("--loss", choices=("l2", "l1", "huber"), default="l2")
    p.add_argument("--optimizer", choices=("auto", "lbfgs", "adam"), default="auto")
    p.add_argument("--steps", type=int, default=None, help="refinement iterations (default: the optimizer's)")
    p.add_argument("--out", default="torchphong-fit",
                   help="folder for loss.png and images.png (created if missing; its parent must exist)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def _load_scene(height: int, width: int):
    """The built-in default scene (imported here so that the command line starts fast); its meshes need the
    ``[mesh]`` extra, named in one line when it is missing."""
    require_mesh_extra("fit")
    from ..scene import default_scene

    return default_scene(height, width)


def _fields(material) -> list[tuple[str, list[float]]]:
    out = []
    for name in ("ambient", "diffuse", "specular", "shininess"):
        v = getattr(material, name)
        values = v.detach().flatten().tolist() if isinstance(v, torch.Tensor) else [float(v)]
        if name != "shininess" and len(values) == 1:
            values = values * 3
        out.append((name, values))
    return out


def _table(truth: list, fitted: list, ids: list[int]) -> list[str]:
    """Rows ``truth[k]``, ``fitted[k]`` of material id ``ids[k]``."""
    lines = [f"{'id':>3} {'quantity':<10} {'channel':<7} {'true':>10} {'fitted':>10} {'error':>10}"]
    for i, t, f in zip(ids, truth, fitted):
        if f is None:
            continue
        for (name, tv), (_, fv) in zip(_fields(t) if t is not None else _fields(f), _fields(f)):
            for c, (a, b) in enumerate(zip(tv, fv)):
                channel = "RGB"[c] if name != "shininess" else "-"
                if t is None:
                    lines.append(f"{i:>3} {name:<10} {channel:<7} {'?':>10} {b:>10.4f} {'':>10}")
                    continue
                err = f"{abs(b - a) / abs(a) * 100:9.3f}%" if name == "shininess" and a else f"{abs(b - a):10.2e}"
                lines.append(f"{i:>3} {name:<10} {channel:<7} {a:>10.4f} {b:>10.4f} {err:>10}")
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


def run(args: argparse.Namespace) -> int:
    from ..fit import fit_material

    h, w = args.size
    if h <= 0 or w <= 0:
        raise ValueError(f"--size: expected positive H W, got {h} {w}")
    if args.noise < 0:
        raise ValueError(f"--noise: expected a sigma >= 0, got {args.noise}")
    if args.steps is not None and args.steps < 0:
        raise ValueError(f"--steps: expected >= 0, got {args.steps}")
    # Before any work: the folder and files it writes, and matplotlib for the loss plot.
    out = _check_out_folder(args.out)
    require_fit_extra("fit")
    scene = _load_scene(h, w)
    g = scene.gbuffer
    groups = g.material_id if args.groups == "ids" else "global"
    _check_determined(g.material_id if args.groups == "ids" else torch.zeros_like(g.material_id), g.mask, h, w)
    with torch.no_grad():
        clean = scene.render(model=args.model)
    generator = torch.Generator(device=clean.device).manual_seed(args.seed)
    noise = torch.randn(clean.shape, generator=generator, dtype=clean.dtype, device=clean.device) * args.noise
    observed = torch.where(g.mask, clean + noise, clean)
    result = fit_material(observed, g.normal, g.position, scene.camera_position, scene.lights,
                          ambient_light=scene.ambient_light, mask=g.mask, model=args.model, groups=groups,
                          loss=args.loss, optimizer=args.optimizer, steps=args.steps,
                          progress=not args.no_progress)
    # The fit's rows are the ids that occur (some may not at a small --size), in result.ids.
    ids = result.ids.tolist() if result.ids is not None else [0]
    truth = [scene.materials[i] for i in ids] if args.groups == "ids" else (
        list(scene.materials)[:1] if len(scene.materials) == 1 else [None])
    print(f"fit {w}x{h}, {args.model}, noise {args.noise:g}, groups {args.groups}: start {result.init}, "
          f"{result.optimizer} {result.iterations} iterations, {result.seconds:.2f} s, final loss "
          f"{result.final_loss:.3e} ({result.status})")
    for line in _table(truth, result.materials, ids):
        print(line)
    for note in result.notes:
        print(f"note: {note}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    ax.semilogy(range(len(result.loss_history)), result.loss_history, marker=".")
    ax.set_xlabel("iteration")
    ax.set_ylabel(f"{args.loss} loss")
    ax.set_title(f"torchphong fit ({result.init} start, {result.optimizer})")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    out.mkdir(exist_ok=True)  # its parent was checked to exist
    fig.savefig(out / "loss.png")
    plt.close(fig)
    with torch.no_grad():
        fitted = shade(g.normal, g.position, scene.camera_position, scene.lights, result.material,
                       ambient_light=scene.ambient_light, mask=g.mask, model=args.model)
    error = 10 * (fitted - observed).abs()
    save_png(torch.cat([observed, fitted, error]), out / "images.png", columns=3)
    print(f"wrote {out / 'loss.png'} and {out / 'images.png'}")
    return 0
