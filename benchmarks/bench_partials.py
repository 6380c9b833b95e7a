"""The carried backward's specular partials: written by hand beside each model, or by ``torch.func.jvp``.

    python benchmarks/bench_partials.py              # about a minute on 2 CPU cores
    python benchmarks/bench_partials.py --rounds 31

One eager tile as the carrying forward forms it (B=4, 8192 pixels, 4 lights, float32, one intra-op thread, as
a tile worker runs): for each model the value alone (``specular_factor``), the value with the three partials
by hand (``specular_partials``), and the same three by forward-mode autodiff of the value function (one
``jvp`` per partial, over L.N, N.V and alpha; ``tests/test_kernel.py`` holds them equal). The three run
interleaved, round after round; medians after two warm-up rounds. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from test_kernel import jvp_partials  # noqa: E402

from torchphong import kernel, reflection  # noqa: E402
from torchphong.shading import CallArguments, ShadingOptions, prepare_call  # noqa: E402
from torchphong.testing import random_gbuffer, random_lights, random_material  # noqa: E402

CASES = [("phong", "dot", 3), ("blinn-phong", "dot", 3), ("phong-fast", "dot", 3), ("phong-fast", "cross", 3)]


def tile(model, form, squarings, b=4, h=64, w=128, m=4):
    normal, position = random_gbuffer(b, h, w, dtype=torch.float32, seed=0)
    lights = random_lights(b, m, kinds=("point", "directional"), dtype=torch.float32, seed=1)
    material = random_material(b, h, w, dtype=torch.float32, seed=2)
    call = prepare_call(CallArguments(normal, position, torch.tensor([0.0, 0.0, 4.0]), lights, material, None, None,
                                      None, None, ShadingOptions(model, squarings, form), None))
    surf = kernel._surface(call.pixels, call.scene, call.options)
    return reflection.light_geometry(call.scene.lights.position, surf), surf, call.pixels.shininess


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=21)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"Python {platform.python_version()}, torch {torch.__version__}, {platform.processor() or platform.machine()}"
          f", 1 thread, medians of {args.rounds}\n")
    print("| model | value only | value + partials by hand | by `torch.func.jvp` | jvp / hand |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for model, form, squarings in CASES:
        med = medians(model, form, squarings, args.rounds)
        print(f"| {model} {form if model == 'phong-fast' else ''} | {med['value']:.2f} ms | {med['hand']:.2f} ms | "
              f"{med['jvp']:.2f} ms | {med['jvp'] / med['hand']:.2f}x |")


def medians(model: str, form: str, squarings: int, rounds: int) -> dict[str, float]:
    """Median milliseconds of the three methods on one tile, interleaved round after round."""
    geometry, surf, shininess = tile(model, form, squarings)
    methods = {
        "value": lambda: reflection.specular_factor(model, squarings, form, geometry, surf, shininess),
        "hand": lambda: reflection.specular_partials(model, squarings, form, geometry, surf, shininess,
                                                     normal=True, alpha=True),
        "jvp": lambda: jvp_partials(model, form, squarings, geometry, surf, shininess),
    }
    times: dict[str, list[float]] = {k: [] for k in methods}
    with torch.no_grad():
        for r in range(rounds + 2):
            for name, fn in methods.items():
                start = time.perf_counter()
                fn()
                if r >= 2:
                    times[name].append(time.perf_counter() - start)
    return {k: 1e3 * statistics.median(v) for k, v in times.items()}

if __name__ == "__main__":
    main()
