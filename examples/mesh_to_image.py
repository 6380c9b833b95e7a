"""From a mesh file to a shaded image: trimesh loads it, torchphong ray casts a G-buffer and shades it.

    python examples/mesh_to_image.py [MESH] [--out mesh.png] [--size 384 512] [--model blinn-phong]

Without MESH it writes a small GLB scene to a temporary folder and renders that: an uncoloured capsule and a box
whose faces all carry one blue face colour, so the box is blue and the capsule takes the material's own diffuse
constant. The picture goes to ``--out`` (a PNG); the GLB is removed afterwards.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch
import trimesh

import torchphong as tp
from torchphong.camera import camera_position, look_at


def example_mesh(folder: Path) -> Path:
    capsule = trimesh.creation.capsule(height=1.0, radius=0.5).apply_translation((-0.8, 0.0, 0.0))
    box = trimesh.creation.box(extents=(0.9, 0.9, 0.9)).apply_translation((0.8, 0.0, 0.0))
    box.visual.face_colors = [[40, 120, 230, 255]] * len(box.faces)
    path = folder / "example.glb"  # GLB keeps the per-mesh colours; OBJ, PLY and STL load the same way
    trimesh.Scene([capsule, box]).export(path)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mesh", nargs="?", help="a mesh file trimesh reads")
    parser.add_argument("--out", default="mesh.png", help="PNG file to write (default: %(default)s)")
    parser.add_argument("--size", type=int, nargs=2, default=(384, 512), metavar=("H", "W"), help="image size")
    parser.add_argument("--model", choices=tp.MODELS, default="phong", help="reflection model")
    args = parser.parse_args()
    h, w = args.size

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(args.mesh) if args.mesh else example_mesh(Path(tmp))
        meshes = tp.gbuffer.load_meshes(path)  # a Scene file becomes its meshes, world frame

        # 1. A kornia PinholeCamera looking at the meshes' bounding box from the front, slightly above.
        bounds = torch.stack([torch.tensor(m.bounds, dtype=torch.float32) for m in meshes])  # (N, 2, 3)
        lo, hi = bounds[:, 0].amin(0), bounds[:, 1].amax(0)
        center, radius = (lo + hi) / 2, float((hi - lo).norm()) / 2
        camera = look_at(center + radius * torch.tensor([0.0, 0.9, 2.6]), center, height=h, width=w,
                         fov_degrees=40.0)

        # 2. The G-buffer: positions, normals, mask, depth, face ids and per-pixel material maps. The mesh's
        #    colours (here the box's face colours) modulate the material's diffuse constant.
        material = tp.Material(ambient=0.15, diffuse=0.85, specular=0.5, shininess=48.0)
        gbuffer = tp.gbuffer.from_mesh(meshes, camera, materials=material, normals="auto")

    # 3. Lights (world frame) and shading.
    lights = tp.Lights.cat([
        tp.Lights.point((center + radius * torch.tensor([2.0, 3.0, 2.0])).view(1, 1, 3),
                        torch.tensor([[[1.0, 0.9, 0.8]]]), torch.tensor([[[1.0, 1.0, 1.0]]])),
        tp.Lights.directional(torch.tensor([[[-1.0, 0.5, 0.8]]]), torch.tensor([[[0.2, 0.25, 0.4]]]),
                              torch.tensor([[[0.1, 0.1, 0.2]]])),
    ])
    image = gbuffer.shade(camera_position(camera), lights, model=args.model,
                          ambient_light=torch.tensor([0.1, 0.1, 0.1]), background=torch.tensor([0.03, 0.03, 0.04]))

    # 4. Linear radiance to sRGB, then PNG.
    tp.color.save_png(image, args.out)
    print(f"wrote {args.out}: {w}x{h}, {100 * float(gbuffer.mask.float().mean()):.0f}% of pixels covered")


if __name__ == "__main__":
    main()
