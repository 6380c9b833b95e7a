"""Side-by-side timing of ``tp.shade`` in two checkouts of torchphong: is a change a regression?

    git worktree add /tmp/before <commit>
    python benchmarks/compare_revisions.py /tmp/before            # this checkout against /tmp/before
    python benchmarks/compare_revisions.py /tmp/before --threads 1 --rounds 9
    python benchmarks/compare_revisions.py /tmp/before --full     # every model, and the compiled path

Each checkout runs in its own long-lived worker process (``PYTHONPATH`` set to the checkout), so both import
their own package and keep their warm caches. The two workers are asked in turn, case after case and round after
round, so every pair of timings is taken at the same moment on the same (shared, noisy) machine. Each figure is
the median over the rounds after one warm-up round; the ratio is before / now (above 1: now is faster). Writes
nothing; paste the table into ``benchmarks/results/`` with the machine and versions it prints.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

# (name, B, H, W, M, what requires grad, model, entry point): grad "" is a no_grad forward.
CASES = [
    ("forward", 4, 512, 512, 4, "", "phong", "shade"),
    ("forward+backward, normals and k_d", 4, 512, 512, 4, "normal,diffuse", "phong", "shade"),
    ("forward+backward, points (recomputing backward)", 4, 512, 512, 4, "position", "phong", "shade"),
    ("forward, M=16", 2, 512, 512, 16, "", "phong", "shade"),
]
FULL = [
    *((f"{what}, {model}" + ("" if fn == "shade" else f" ({fn})"), 4, 512, 512, 4, grad, model, fn)
      for fn in ("shade", "shade_compiled") for model in ("phong", "blinn-phong", "phong-fast")
      for what, grad in (("forward", ""), ("forward+backward, normals and k_d", "normal,diffuse"))),
    ("forward+backward, points (recomputing backward), phong", 4, 512, 512, 4, "position", "phong", "shade"),
]

_WORKER = r"""
import json, sys, time
import torch
torch.set_num_threads(int(sys.argv[1]))
import torchphong as tp
from torchphong.testing import random_gbuffer, random_lights, random_material

def inputs(b, h, w, m, grad):
    normal, position = random_gbuffer(b, h, w, dtype=torch.float32, seed=0)
    lights = random_lights(b, m, kinds=("point", "directional"), dtype=torch.float32, seed=1)
    material = random_material(b, h, w, dtype=torch.float32, seed=2)
    leaves = []
    for name, t in (("normal", normal), ("position", position), ("diffuse", material.diffuse)):
        if name in grad.split(","):
            t.requires_grad_()
            leaves.append(t)
    camera = torch.tensor([0.0, 0.0, 4.0]).expand(b, 3)
    return (normal, position, camera, lights, material), leaves

print(json.dumps({"torchphong": tp.__file__, "torch": torch.__version__}), flush=True)

import torch._functorch.config
torch._functorch.config.donated_buffer = False  # the backward of a compiled graph may run again (warm-up rounds)
for line in sys.stdin:
    b, h, w, m, grad, model, fn = json.loads(line)
    args, leaves = inputs(b, h, w, m, grad)
    shade = getattr(tp, fn)
    start = time.perf_counter()
    if leaves:
        shade(*args, model=model).sum().backward()
    else:
        with torch.no_grad():
            shade(*args, model=model)
    print(json.dumps(time.perf_counter() - start), flush=True)
"""


class Worker:
    """A long-lived process running ``script`` (default: this file's worker) with the checkout on ``PYTHONPATH``;
    ``ask`` sends one JSON request and reads one JSON answer."""

    def __init__(self, checkout: Path, threads: int, *extra: str, script: str = _WORKER):
        env = {**os.environ, "PYTHONPATH": str(checkout)}
        self.proc = subprocess.Popen([sys.executable, "-c", script, str(threads), *extra], cwd=checkout, env=env,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.info = json.loads(self.proc.stdout.readline())

    def ask(self, request: object) -> object:
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def time(self, case: tuple) -> float:
        """Seconds of one call."""
        return self.ask(list(case[1:]))

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("before", type=Path, help="the other checkout (a git worktree of the commit before the change)")
    p.add_argument("--now", type=Path, default=Path(__file__).resolve().parents[1], help="default: this checkout")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's default)")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--full", action="store_true", help="every model, and shade_compiled")
    args = p.parse_args(argv)
    cases = FULL if args.full else CASES
    import torch

    threads = args.threads or torch.get_num_threads()
    workers = {"before": Worker(args.before.resolve(), threads), "now": Worker(args.now.resolve(), threads)}
    times: dict[tuple[str, str], list[float]] = {}
    for r in range(args.rounds + 1):
        for case in cases:
            for key, worker in (workers.items() if r % 2 else reversed(list(workers.items()))):
                t = worker.time(case)
                if r:  # round 0 warms up (and compiles)
                    times.setdefault((case[0], key), []).append(t)
    for w in workers.values():
        w.close()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"torch {workers['now'].info['torch']}, {threads} thread(s), medians of {args.rounds} rounds")
    print(f"before: {workers['before'].info['torchphong']}\nnow:    {workers['now'].info['torchphong']}\n")
    print("| case (float32) | before | now | before / now |\n| --- | ---: | ---: | ---: |")
    for case in cases:
        b, n = (statistics.median(times[(case[0], k)]) for k in ("before", "now"))
        name = case[0]
        row = (f"| {name}, B={case[1]} {case[2]}x{case[3]} M={case[4]} | {1e3 * b:.1f} ms | {1e3 * n:.1f} ms "
               f"| {b / n:.2f}x |")
        print(row)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
