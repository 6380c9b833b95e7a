"""Fit per-material Phong constants to a render of a mesh.

A torus (trimesh) is ray-cast into a G-buffer here with trimesh's own ray casting; its faces fall into three
material groups (by angle around the ring). The render made with known materials is fitted back with
``tp.fit.fit_material(groups=material_id)`` and the table of true and fitted values is printed.

    python examples/fit_material.py [--size 128] [--noise 0.01]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch
import trimesh

import torchphong as tp


def ray_cast(mesh: trimesh.Trimesh, face_group: np.ndarray, height: int, width: int, fov_degrees: float = 40.0):
    """Pinhole camera at the origin looking down -z: position, smooth normal, mask and material id maps."""
    focal = 0.5 * height / math.tan(math.radians(fov_degrees) / 2)
    ys, xs = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    dirs = np.stack([(xs - width / 2) / focal, -(ys - height / 2) / focal, -np.ones_like(xs)], -1).reshape(-1, 3)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = np.zeros_like(dirs)
    loc, ray, tri = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], loc)
    normal = (mesh.vertex_normals[mesh.faces[tri]] * bary[..., None]).sum(1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    pos_map = np.zeros((height * width, 3))
    nrm_map = np.zeros((height * width, 3))
    ids = np.full(height * width, -1)
    pos_map[ray], nrm_map[ray], ids[ray] = loc, normal, face_group[tri]

    def image(a: np.ndarray, c: int) -> torch.Tensor:
        return torch.from_numpy(a.reshape(height, width, c)).permute(2, 0, 1)[None]

    return (image(pos_map, 3).float(), image(nrm_map, 3).float(), image(ids[:, None], 1).long())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--noise", type=float, default=0.0)
    args = parser.parse_args()

    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=96, minor_sections=48)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(math.radians(60), [1, 0, 0]))
    mesh.apply_translation([0.0, 0.0, -4.0])
    angle = np.arctan2(mesh.triangles_center[:, 1] + 0.0, mesh.triangles_center[:, 0])
    face_group = ((angle + math.pi) / (2 * math.pi) * 3).astype(int).clip(0, 2)
    position, normal, ids = ray_cast(mesh, face_group, args.size, args.size)
    mask = ids >= 0

    lights = tp.Lights.cat([
        tp.Lights.directional(torch.tensor([[[1.0, 1.0, 1.0]]]), torch.tensor([[[0.9, 0.85, 0.8]]]),
                              torch.ones(1, 1, 3)),
        tp.Lights.directional(torch.tensor([[[-1.0, 0.3, 0.8]]]), torch.tensor([[[0.3, 0.35, 0.45]]]),
                              torch.full((1, 1, 3), 0.5)),
        tp.Lights.point(torch.tensor([[[0.0, 2.0, -1.0]]]), torch.tensor([[[0.6, 0.6, 0.5]]]), torch.ones(1, 1, 3)),
        tp.Lights.directional(torch.tensor([[[0.2, -1.0, 1.0]]]), torch.full((1, 1, 3), 0.25), torch.ones(1, 1, 3)),
    ])
    ambient = torch.tensor([0.25, 0.25, 0.3])
    t = torch.tensor
    truth = [tp.Material(t([0.1, 0.05, 0.05]), t([0.8, 0.15, 0.1]), t([0.6] * 3), 60.0),
             tp.Material(t([0.05, 0.1, 0.1]), t([0.1, 0.6, 0.5]), t([0.2] * 3), 12.0),
             tp.Material(t([0.1, 0.1, 0.1]), t([0.5, 0.5, 0.55]), t([0.4] * 3), 30.0)]
    index = ids.clamp_min(0)[:, 0]

    def table(name: str) -> torch.Tensor:
        return torch.stack([torch.as_tensor(getattr(m, name)).expand(3 if name != "shininess" else 1)
                            for m in truth])[index].permute(0, 3, 1, 2)

    material = tp.Material(table("ambient"), table("diffuse"), table("specular"), table("shininess"))
    camera = torch.zeros(1, 3)
    image = tp.shade(normal, position, camera, lights, material, ambient_light=ambient, mask=mask)
    image = image + args.noise * torch.randn_like(image) * mask

    t0 = time.perf_counter()
    fit = tp.fit.fit_material(image, normal, position, camera, lights, ambient_light=ambient, mask=mask,
                              groups=ids, progress=False)
    print(f"{fit} in {time.perf_counter() - t0:.2f} s; notes: {fit.notes or 'none'}")
    print(f"{'id':>2} {'quantity':<9} {'true':>22} {'fitted':>22} {'max error':>10}")
    for i, (t, f) in enumerate(zip(truth, fit.materials)):
        for name in ("ambient", "diffuse", "specular", "shininess"):
            tv = torch.as_tensor(getattr(t, name), dtype=torch.float32).flatten()
            fv = torch.as_tensor(getattr(f, name), dtype=torch.float32).flatten()
            print(f"{i:>2} {name:<9} {str([round(v, 4) for v in tv.tolist()]):>22} "
                  f"{str([round(v, 4) for v in fv.tolist()]):>22} {float((tv - fv).abs().max()):10.2e}")


if __name__ == "__main__":
    main()
