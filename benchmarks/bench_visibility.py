"""Benchmark: shadows. Casting visibility for a 100k-face mesh at 512x512 with 4 lights, and what the visibility
input adds to shading.

    python benchmarks/bench_visibility.py [--repeats 5] [--size 512]

Prints a table and writes benchmarks/results/bench_visibility.md and .json. Times are medians of ``repeats``
runs after one warm-up run, in one process, float32 on CPU. The scene is bench_gbuffer.py's torus (exactly
100,000 triangles) on a floor (12 more), so that shadow rays hit something; 4 point lights on a ring above it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

import torch
import trimesh
from bench_gbuffer import machine, median_time

import torchphong as tp
from torchphong.camera import camera_position, look_at
from torchphong.gbuffer import from_mesh, visibility

RESULTS = Path(__file__).parent / "results"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--size", type=int, default=512)
    args = parser.parse_args()

    torus = trimesh.creation.torus(1.0, 0.4, major_sections=400, minor_sections=125)
    floor = trimesh.creation.box((6.0, 0.1, 6.0))
    floor.apply_translation((0.0, -1.45, 0.0))  # under the torus, which stands in the z = 0 plane (y in +-1.4)
    meshes = [torus, floor]
    n = args.size
    camera = look_at((0.0, 1.5, 3.0), height=n, width=n, fov_degrees=45.0)
    g = from_mesh(meshes, camera)
    angles = [2 * math.pi * k / 4 for k in range(4)]
    lights = tp.Lights.point(torch.tensor([[[2.0 * math.cos(a), 3.0, 2.0 * math.sin(a)] for a in angles]]),
                             torch.full((1, 4, 3), 0.5), torch.full((1, 4, 3), 0.5))
    eye = camera_position(camera)
    vis = visibility(g, lights, meshes)
    shadowed = float((vis == 0).float().mean())

    def shade(v, grad):
        material = g.material
        if grad:
            kd = material.diffuse.clone().requires_grad_()
            material = tp.Material(material.ambient, kd, material.specular, material.shininess)
            g.shade(eye, lights, material, visibility=v).sum().backward()
        else:
            with torch.no_grad():
                g.shade(eye, lights, material, visibility=v)

    rows = [{"case": "visibility (Embree, 4 lights)", "median_s": median_time(
        lambda: visibility(g, lights, meshes), args.repeats)[0]}]
    for grad in (False, True):
        what = "forward + backward" if grad else "forward"
        plain = median_time(lambda grad=grad: shade(None, grad), args.repeats)[0]
        with_vis = median_time(lambda grad=grad: shade(vis, grad), args.repeats)[0]
        rows.append({"case": f"shade {what}, no visibility", "median_s": plain})
        rows.append({"case": f"shade {what}, with visibility", "median_s": with_vis,
                     "overhead": with_vis / plain - 1})
    info = machine()
    header = (f"{len(torus.faces) + len(floor.faces)} faces at {n}x{n}, 4 point lights, "
              f"{100 * shadowed:.1f}% of pixel-lights shadowed, {100 * float(g.mask.float().mean()):.0f}% of pixels "
              f"covered. Median of {args.repeats} runs after one warm-up, in one process, float32, CPU.")
    load = info.get("load_average_1min")
    lines = ["# Visibility benchmark (`benchmarks/bench_visibility.py`)", "", header,
             f"1-minute load average when it ran: {load:.1f} on {os.cpu_count()} cores.", "",
             "| case | median (s) | overhead |", "|---|---|---|"]
    for r in rows:
        over = f"{100 * r['overhead']:+.0f}%" if "overhead" in r else ""
        lines.append(f"| {r['case']} | {r['median_s']:.3f} | {over} |")
    lines += ["", "Machine and versions:", ""] + [f"- {k}: {v}" for k, v in info.items()]
    text = "\n".join(lines) + "\n"
    print(text)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bench_visibility.md").write_text(text)
    (RESULTS / "bench_visibility.json").write_text(json.dumps({"rows": rows, "machine": info,
                                                              "shadowed": shadowed}, indent=2) + "\n")


if __name__ == "__main__":
    main()
