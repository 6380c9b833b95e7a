"""From a depth map to a shaded image: kornia unprojects it and estimates normals; torchphong shades them.

    python examples/depth_to_image.py [--depth DEPTH.npy | DEPTH.png] [--fx 300] [--out depth.png]

A ``.npy`` file holds an (H, W) camera-frame depth in metres; a 16-bit PNG holds millimetres (as most depth
sensors write). Zero depth is background. Without ``--depth`` the example takes the depth map of the built-in
default scene, adds sensor-like noise, and shades it with one material: what a network's predicted depth would
look like under your own lights.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from PIL import Image

import torchphong as tp


def load_depth(path: str) -> torch.Tensor:
    if path.endswith(".npy"):
        depth = np.load(path).astype(np.float32)
    else:
        with Image.open(path) as im:
            depth = np.asarray(im, dtype=np.float32) / 1000.0  # millimetres to metres
    if depth.ndim != 2:
        raise ValueError(f"--depth: expected an (H, W) depth map, got shape {depth.shape}")
    return torch.from_numpy(depth)[None, None]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--depth", help="(H, W) depth: .npy in metres or 16-bit PNG in millimetres")
    parser.add_argument("--fx", type=float, help="focal length in pixels (default: a 45 degree field of view)")
    parser.add_argument("--noise", type=float, default=0.002, help="noise added to the built-in depth, metres")
    parser.add_argument("--out", default="depth.png")
    args = parser.parse_args()

    if args.depth:
        depth = load_depth(args.depth)
    else:
        scene = tp.scene.default_scene(256, 384)
        depth = scene.gbuffer.depth
        noise = args.noise * torch.randn(depth.shape, generator=torch.Generator().manual_seed(0))
        depth = torch.where(scene.gbuffer.mask, depth + noise, torch.zeros_like(depth))
    _, _, h, w = depth.shape
    fx = args.fx or 0.5 * h / np.tan(np.radians(45.0) / 2)
    intrinsics = torch.tensor([[[fx, 0.0, (w - 1) / 2], [0.0, fx, (h - 1) / 2], [0.0, 0.0, 1.0]]])

    # Positions and normals in the camera frame (x right, y down, z forward), with kornia's depth geometry.
    gbuffer = tp.gbuffer.from_depth(depth, intrinsics)

    # The camera sits at the origin of that frame; a light above and behind it, one from the left.
    lights = tp.Lights.cat([
        tp.Lights.point(torch.tensor([[[1.0, -2.0, -1.0]]]), torch.tensor([[[1.0, 0.95, 0.9]]]),
                        torch.tensor([[[0.6, 0.6, 0.6]]])),
        tp.Lights.directional(torch.tensor([[[-1.0, -0.3, -0.5]]]), torch.tensor([[[0.25, 0.3, 0.45]]]),
                              torch.tensor([[[0.1, 0.1, 0.1]]])),
    ])
    material = tp.Material(ambient=0.6, diffuse=torch.tensor([0.75, 0.72, 0.68]), specular=0.35, shininess=24.0)
    image = gbuffer.shade(torch.zeros(3), lights, material, ambient_light=torch.tensor([0.08, 0.08, 0.08]),
                          background=torch.tensor([0.03, 0.03, 0.04]))
    tp.color.save_png(image, args.out)
    print(f"wrote {args.out}: {w}x{h}, {100 * float(gbuffer.mask.float().mean()):.0f}% valid depth")


if __name__ == "__main__":
    main()
