"""Photometric stereo with the Phong model on a synthetic shiny object.

Eight images of two overlapping spheres (shininess 50, k_s 0.5), each lit by one directional light, are turned
back into normals: first the Lambertian least-squares solve, then the Phong refinement through the shading
layer. The mean angular errors of both are printed, and how many pixels the fit marks trusted; by default
``--out`` writes the normal maps side by side (true, Lambertian, Phong), ``--error-out`` the angular-error maps
(Lambertian, Phong) and ``--trust-out`` the fit's per-pixel report (trusted, ambiguous, misfit, not trusted,
unsolved; and the angular uncertainty) as PNGs, each panel titled, the maps with a colour bar or legend
(matplotlib, the ``[fit]`` extra).

    python examples/photometric_stereo.py [--size 128] [--noise 0.01] [--optimizer lm|lbfgs|adam]
                                          [--out normals.png] [--error-out err.png] [--error-max 5]
                                          [--trust-out trust.png]
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np
import torch

import torchphong as tp
from torchphong.fit.trust_picture import panel_row, trust_figure
from torchphong.synthetic import sphere_gbuffer


def angular_error(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> float:
    cos = (a * b).sum(1).clamp(-1, 1)
    return float(torch.rad2deg(torch.acos(cos))[mask[:, 0]].mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--noise", type=float, default=0.0)
    parser.add_argument("--lights", type=int, default=8)
    parser.add_argument("--optimizer", choices=("lm", "lbfgs", "adam"), default="lm",
                        help="the refinement: batched Levenberg-Marquardt (default), L-BFGS or Adam")
    parser.add_argument("--out", default="photometric_stereo_normals.png",
                        help="PNG of the normal maps (true, Lambertian, Phong); '' to skip")
    parser.add_argument("--error-out", default="photometric_stereo_error.png",
                        help="PNG of the angular error maps (Lambertian, Phong); '' to skip")
    parser.add_argument("--trust-out", default="photometric_stereo_trust.png",
                        help="PNG of the fit's per-pixel report (trusted, ambiguous, misfit, unsolved) and its "
                             "angular uncertainty; '' to skip")
    parser.add_argument("--error-max", type=float, default=5.0,
                        help="degrees at the top of the error colour bar; larger errors show its top colour")
    args = parser.parse_args()
    if not args.error_max > 0:
        parser.error(f"--error-max: expected a positive number of degrees, got {args.error_max}")
    plt = None
    if args.out or args.error_out or args.trust_out:
        try:  # before the fit, so that a missing extra costs no work
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            sys.exit("photometric_stereo.py: the figures need matplotlib, the [fit] extra: "
                     "pip install 'torchphong[fit]' (or --out '' --error-out '' --trust-out '')")

    g = sphere_gbuffer(args.size, args.size, centers=((-0.45, 0.1, -3.2), (0.5, -0.2, -3.6)), radii=(0.75, 0.8))
    k = args.lights
    azimuth = torch.arange(k) * 2 * math.pi / k
    elevation = math.radians(50)
    dirs = torch.stack([torch.cos(azimuth) * math.cos(elevation), torch.sin(azimuth) * math.cos(elevation),
                        torch.full((k,), math.sin(elevation))], -1)[None]
    lights = tp.Lights.directional(dirs, torch.ones(1, k, 3), torch.ones(1, k, 3))
    # A texture on k_d, a shiny specular: the highlights are what bias a Lambertian solve.
    u = torch.linspace(0, 1, args.size)
    stripes = 0.5 + 0.2 * torch.sin(12 * u)[None, None, :, None] * torch.cos(9 * u)[None, None, None, :]
    material = tp.Material(0.0, torch.cat([stripes, 0.8 * stripes, 0.6 * stripes + 0.1], 1), 0.5, 50.0)
    view = torch.tensor([[0.0, 0.0, 1.0]])
    images = torch.stack([
        tp.shade(g.normal, g.position, None, tp.Lights.directional(dirs[:, i:i + 1], torch.ones(1, 1, 3),
                                                                   torch.ones(1, 1, 3)),
                 material, view_direction=view, mask=g.mask) for i in range(k)], 1)  # (1, K, 3, H, W)
    images = images + args.noise * torch.randn_like(images)

    fit = tp.fit.recover_normals(images, lights, view, mask=g.mask, optimizer=args.optimizer)
    lam = angular_error(fit.lambertian_normal, g.normal, fit.solved)
    pho = angular_error(fit.normal, g.normal, fit.solved)
    print(f"{fit}; {int(fit.solved.sum())} pixels solved; notes: {fit.notes or 'none'}; {fit.message}")
    print(f"mean angular error: Lambertian {lam:.3f} deg, Phong refinement {pho:.3f} deg "
          f"(k_s {fit.material.specular.flatten().tolist()}, alpha {float(fit.material.shininess):.2f})")
    trusted = fit.trusted & fit.solved
    trusted_error = angular_error(fit.normal, g.normal, trusted) if bool(trusted.any()) else float("nan")
    print(f"trusted: {int(trusted.sum())} of {int(fit.solved.sum())} solved pixels (mean error {trusted_error:.3f} "
          f"deg); ambiguous {int(fit.ambiguous.sum())}, misfit {int(fit.misfit.sum())}; noise {fit.noise:.2g}")
    mask = g.mask[0, 0].numpy()
    optimizer = {"lm": "Levenberg-Marquardt", "lbfgs": "L-BFGS", "adam": "Adam"}[args.optimizer]
    if args.out:
        panels = [("true normals", g.normal), ("Lambertian least squares", fit.lambertian_normal),
                  (f"Phong refinement\n({optimizer})", fit.normal)]
        fig, axes = panel_row(plt, len(panels), args.size)
        for ax, (title, n) in zip(axes, panels):
            rgb = (n[0].permute(1, 2, 0).clamp(-1, 1).numpy() * 0.5 + 0.5)
            ax.imshow(np.where(mask[..., None], rgb, 1.0), interpolation="nearest")
            ax.set_title(title, fontsize=9)
        fig.suptitle("normal n as colour: (R, G, B) = (n + 1) / 2, x right, y up, z toward the viewer; "
                     "white: background", fontsize=9)
        _save(fig, plt, args.out)
    if args.error_out:
        cmap = plt.get_cmap("magma").with_extremes(bad=(0.85, 0.85, 0.85))
        panels = [("Lambertian least squares", fit.lambertian_normal, lam),
                  (f"Phong refinement ({optimizer})", fit.normal, pho)]
        fig, axes = panel_row(plt, len(panels), args.size, bar=True)
        for ax, (title, n, mean) in zip(axes, panels):
            deg = torch.rad2deg(torch.acos((n * g.normal).sum(1).clamp(-1, 1)))[0].numpy()
            shown = ax.imshow(np.ma.masked_where(~mask, deg), cmap=cmap, vmin=0.0, vmax=args.error_max,
                              interpolation="nearest")
            ax.set_title(f"{title}\nmean error {mean:.3g} degrees", fontsize=9)
        bar = fig.colorbar(shown, ax=list(axes), fraction=0.04, pad=0.02, extend="max")
        bar.set_label("angular error (degrees)", fontsize=9)
        bar.ax.tick_params(labelsize=7)
        fig.suptitle(f"angle to the true normal: 0 (black) to {args.error_max:g} degrees, "
                     f"{args.error_max:g} or more the top colour; grey: background", fontsize=9)
        _save(fig, plt, args.error_out)
    if args.trust_out:
        _save(trust_figure(fit, g.mask, plt=plt), plt, args.trust_out)


def _save(fig, plt, path: str) -> None:
    fig.savefig(path)
    plt.close(fig)
    print(f"wrote {path}")

if __name__ == "__main__":
    main()
