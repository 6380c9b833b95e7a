"""tp.shade on a CPU shared with another torch process: its default threads against one thread.

    python benchmarks/bench_shared_cpu.py            # about 2 minutes on 2 CPU cores
    python benchmarks/bench_shared_cpu.py --quick

The neighbour is a fresh interpreter (a forked child of a torch process would run its ops on one thread)
running a loop of short elementwise ops on its default threads, as a small training job, a fit or a
data-loading worker would. For each neighbour (none, and two op sizes) the script times ``tp.shade`` and the
naive formula (``benchmarks/naive.py``) with torch's default thread count and with one thread, forward and
forward + backward, interleaved. It reports the **mean** over calls, not a median: under a neighbour the
slow calls come and go, and a median hides them. Writes ``benchmarks/results/shared_cpu.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from naive import naive_shade  # noqa: E402

import torchphong as tp  # noqa: E402
from torchphong.testing import random_gbuffer, random_lights, random_material  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
NEIGHBOUR = """
import sys, time, torch
x = torch.randn({elements})
end = time.time() + {seconds}
while time.time() < end:
    for _ in range(100):
        x = x * 0.999 + 0.001
"""


def scene(b=1, h=256, w=384, m=3):
    """The issue's case: B=1, 256x384, 3 point lights, per-pixel materials, float32."""
    normal, position = random_gbuffer(b, h, w, dtype=torch.float32)
    lights = random_lights(b, m, kinds=("point",), dtype=torch.float32)
    material = random_material(b, h, w, dtype=torch.float32)
    return normal, position, torch.tensor([[0.0, 0.0, 4.0]]).expand(b, 3).contiguous(), lights, material


def calls(normal, position, camera, lights, material):
    """``{name: (forward, forward+backward)}`` for torchphong and the naive formula."""
    ambient = torch.full((normal.shape[0], 3), 0.05)

    def tp_forward():
        with torch.no_grad():
            tp.shade(normal, position, camera, lights, material, ambient_light=ambient)

    def tp_backward():
        n = normal.detach().requires_grad_()
        tp.shade(n, position, camera, lights, material, ambient_light=ambient).sum().backward()

    def naive(n):
        return naive_shade(n, position, camera, lights.position, lights.diffuse, lights.specular, lights.ambient,
                           lights.attenuation, material.ambient, material.diffuse, material.specular,
                           material.shininess, torch.zeros_like(material.ambient), ambient)

    def naive_forward():
        with torch.no_grad():
            naive(normal)

    def naive_backward():
        naive(normal.detach().requires_grad_()).sum().backward()

    return {"torchphong": (tp_forward, tp_backward), "naive": (naive_forward, naive_backward)}


def mean_seconds(fn, seconds: float, min_calls: int = 5) -> tuple[float, int]:
    fn()  # warm-up
    count, start = 0, time.perf_counter()
    while count < min_calls or time.perf_counter() - start < seconds:
        fn()
        count += 1
    return (time.perf_counter() - start) / count, count


def measure(methods, threads_default: int, seconds: float) -> dict:
    out = {}
    for name, (fwd, bwd) in methods.items():
        for label, fn in (("forward", fwd), ("forward+backward", bwd)):
            row = {}
            for threads in (threads_default, 1):  # side by side, in the same conditions
                torch.set_num_threads(threads)
                row[threads] = mean_seconds(fn, seconds)
            torch.set_num_threads(threads_default)
            out[f"{name} {label}"] = {
                "default_threads_ms": 1e3 * row[threads_default][0], "one_thread_ms": 1e3 * row[1][0],
                "ratio": row[threads_default][0] / row[1][0], "calls": [row[threads_default][1], row[1][1]]}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="shorter timing windows")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    seconds = 1.0 if args.quick else 3.0
    threads = torch.get_num_threads()
    methods = calls(*scene())
    results = {}
    for elements in (None, 40_000, 65_536):
        label = "no neighbour" if elements is None else f"neighbour: {elements}-element ops"
        neighbour = None
        if elements is not None:
            code = NEIGHBOUR.format(elements=elements, seconds=1000)
            neighbour = subprocess.Popen([sys.executable, "-c", code])
            time.sleep(2.0)  # let it import torch and start
        try:
            results[label] = measure(methods, threads, seconds)
        finally:
            if neighbour is not None:
                neighbour.kill()
                neighbour.wait()
        print(label, json.dumps({k: round(v["ratio"], 2) for k, v in results[label].items()}), flush=True)
    env = {"date": time.strftime("%Y-%m-%d %H:%M"), "cpu": platform.processor() or platform.machine(),
           "cores": os.cpu_count(), "torch_threads": threads, "python": platform.python_version(),
           "torch": torch.__version__, "load_average_at_start": list(os.getloadavg())}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "shared_cpu.json").write_text(json.dumps({"environment": env, "results": results}, indent=2) + "\n")
    lines = ["# tp.shade on a shared CPU", "",
             f"{env['date']}; {env['cpu']} ({env['cores']} cores, torch threads {threads}); Python {env['python']}, "
             f"torch {env['torch']}; load average at start {env['load_average_at_start']}.", "",
             "B=1, 256x384, M=3 point lights, float32. Mean over calls (not a median) in windows of "
             f"{seconds:.0f} s; the default thread count and one thread side by side in the same conditions.", ""]
    for label, rows in results.items():
        lines += [f"## {label}", "", f"| case | {threads} threads ms | 1 thread ms | ratio |",
                  "| --- | ---: | ---: | ---: |"]
        lines += [f"| {k} | {v['default_threads_ms']:.1f} | {v['one_thread_ms']:.1f} | {v['ratio']:.2f}x |"
                  for k, v in rows.items()]
        lines.append("")
    (args.out / "shared_cpu.md").write_text("\n".join(lines))
    print((args.out / "shared_cpu.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
