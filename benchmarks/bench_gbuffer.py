"""Benchmark: building G-buffers from a mesh (trimesh ray casting) and from a depth map (kornia).

The issue's target: a 100k-face mesh at 512x512 under 2 s with Embree on this machine's 2 cores.

    python benchmarks/bench_gbuffer.py [--repeats 5] [--size 512] [--no-numpy]

Prints a table and writes benchmarks/results/bench_gbuffer.md and .json. Times are medians of ``repeats`` runs
after one warm-up run, in one process. "cold" builds from a fresh copy of the mesh each run, so it includes
trimesh's per-mesh work (Embree scene, vertex normals, adjacency); "warm" reuses the mesh, whose intersector
trimesh caches, as a user casting many views of one mesh does.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import kornia
import numpy as np
import torch
import trimesh

from torchphong.camera import look_at
from torchphong.gbuffer import available_backends, from_depth, from_mesh

RESULTS = Path(__file__).parent / "results"


def median_time(fn, repeats: int) -> tuple[float, list[float]]:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def machine() -> dict[str, object]:
    try:
        import embreex
        embree = getattr(embreex, "__version__", "installed")
    except ImportError:
        embree = None
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "kornia": kornia.__version__,
        "trimesh": trimesh.__version__,
        "numpy": np.__version__,
        "embreex": embree,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--no-numpy", action="store_true", help="skip the (slow) pure-numpy backend row")
    args = parser.parse_args()

    # A torus of 400 x 125 quads: exactly 100,000 triangles, filling about two thirds of the frame.
    mesh = trimesh.creation.torus(1.0, 0.4, major_sections=400, minor_sections=125)
    faces = len(mesh.faces)
    n = args.size
    camera = look_at((0.0, 1.5, 3.0), height=n, width=n, fov_degrees=45.0)
    rows = []

    def add(name: str, backend: str, size: int, fn, repeats: int) -> None:
        med, times = median_time(fn, repeats)
        rows.append({"case": name, "backend": backend, "faces": faces, "size": f"{size}x{size}",
                     "median_s": med, "times_s": times})
        print(f"{name:<34} {backend:<7} {size}x{size}  median {med:.3f} s  ({', '.join(f'{t:.3f}' for t in times)})")

    backends = available_backends()
    if "embree" in backends:
        add("from_mesh, warm (cached mesh)", "embree", n, lambda: from_mesh(mesh, camera, backend="embree"),
            args.repeats)
        add("from_mesh, cold (fresh mesh copy)", "embree", n,
            lambda: from_mesh(mesh.copy(), camera, backend="embree"), args.repeats)
        add("from_mesh normals='auto', cold", "embree", n,
            lambda: from_mesh(mesh.copy(), camera, backend="embree", normals="auto"), args.repeats)
    if not args.no_numpy:
        small = 64
        cam_small = look_at((0.0, 1.5, 3.0), height=small, width=small, fov_degrees=45.0)
        add("from_mesh, warm", "numpy", small, lambda: from_mesh(mesh, cam_small, backend="numpy"), 1)
    g = from_mesh(mesh, camera)
    add("from_depth (kornia)", "-", n, lambda: from_depth(g.depth, camera), args.repeats)

    target = 2.0
    warm = next((r["median_s"] for r in rows if r["backend"] == "embree" and "cold" in r["case"]), None)
    info = machine()
    verdict = ("no Embree: target not measured" if warm is None else
               f"100k faces at {n}x{n}, Embree, cold: {warm:.3f} s (target < {target} s: "
               f"{'met' if warm < target else 'MISSED'})")
    print(verdict)
    print(json.dumps(info))

    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bench_gbuffer.json").write_text(json.dumps({"machine": info, "rows": rows, "verdict": verdict},
                                                           indent=2) + "\n")
    lines = ["# G-buffer benchmark (`benchmarks/bench_gbuffer.py`)", "",
             f"Median of {args.repeats} runs after one warm-up, in one process. {verdict}.",
             f"1-minute load average when it ran: {info['load_average_1min']:.1f} on {info['cpu_count']} cores "
             "(above the core count, other processes shared the CPU and the figures are pessimistic).", "",
             "| case | backend | faces | size | median (s) |", "|---|---|---|---|---|"]
    lines += [f"| {r['case']} | {r['backend']} | {r['faces']} | {r['size']} | {r['median_s']:.3f} |" for r in rows]
    lines += ["", "Machine and versions:", ""] + [f"- {k}: {v}" for k, v in info.items()] + [""]
    (RESULTS / "bench_gbuffer.md").write_text("\n".join(lines))
    print(f"wrote {RESULTS / 'bench_gbuffer.md'} and .json")


if __name__ == "__main__":
    main()
