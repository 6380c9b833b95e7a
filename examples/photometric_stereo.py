"""Photometric stereo with the Phong model on a synthetic shiny object.

Eight images of two overlapping spheres (shininess 50, k_s 0.5), each lit by one directional light, are turned
back into normals: first the Lambertian least-squares solve, then the Phong refinement through the shading
layer. The mean angular errors of both are printed; by default ``--out`` writes the normal maps side by side
(true, Lambertian, Phong) and ``--error-out`` the angular-error maps (Lambertian, Phong) as PNGs.

    python examples/photometric_stereo.py [--size 128] [--noise 0.01] [--optimizer lm|lbfgs|adam]
                                          [--out normals.png] [--error-out err.png]
"""

from __future__ import annotations

import argparse
import math

import torch

import torchphong as tp
from torchphong.color import save_png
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
                        help="PNG of the angular error (Lambertian, Phong), white = 5 degrees or more; '' to skip")
    args = parser.parse_args()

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
    if args.out:
        maps = torch.cat([g.normal, fit.lambertian_normal, fit.normal]) * 0.5 + 0.5
        save_png(maps * g.mask, args.out, linear=False, columns=3)
        print(f"wrote {args.out}")
    if args.error_out:
        def error_map(n: torch.Tensor) -> torch.Tensor:
            deg = torch.rad2deg(torch.acos((n * g.normal).sum(1, keepdim=True).clamp(-1, 1)))
            return (deg / 5.0).clamp(0, 1).expand(-1, 3, -1, -1) * g.mask  # grey: 0 (black) to 5 degrees (white)

        save_png(torch.cat([error_map(fit.lambertian_normal), error_map(fit.normal)]), args.error_out, linear=False,
                 columns=2)
        print(f"wrote {args.error_out}")


if __name__ == "__main__":
    main()
