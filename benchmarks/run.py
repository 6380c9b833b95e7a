"""The benchmark suite: torchphong against a naive torch baseline, torch.compile, onnxruntime and the copy floor.

    python benchmarks/run.py              # the full suite (about 10 minutes on 2 CPU cores)
    python benchmarks/run.py --quick      # fewer sizes and repeats
    python benchmarks/run.py --device cuda

Every figure is a median of repeated runs after warm-up. Within one configuration the methods run interleaved,
round after round, and each timing is paired with the copy floor measured right before it, so that ratios
compare runs made at the same moment on the same (shared, noisy) machine. Peak memory is measured in a fresh
subprocess per case: resident set growth on CPU, ``torch.cuda.max_memory_allocated`` on CUDA.
Writes ``benchmarks/results/benchmark.{md,json,png}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from naive import naive_shade  # noqa: E402

import torchphong as tp  # noqa: E402
from torchphong.testing import random_gbuffer, random_lights, random_material  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
FAILED: dict[str, str] = {}


# ------------------------------------------------------------------------------------------------ inputs
def make_inputs(b, h, w, m, device="cpu", seed=0, grad=False):
    """A random G-buffer with per-pixel materials and M point/directional lights (attenuated), float32.

    The scene is ``torchphong.testing``'s (the tests' builders); no spots and no emission, so that every method,
    the naive baseline included, does the same work.
    """
    normal, position = random_gbuffer(b, h, w, dtype=torch.float32, seed=seed)
    L = random_lights(b, m, kinds=("point", "directional"), dtype=torch.float32, seed=seed + 1)
    mt = random_material(b, h, w, dtype=torch.float32, seed=seed + 2)
    lights = dict(position=L.position, diffuse=L.diffuse, specular=L.specular, ambient=L.ambient,
                  attenuation=L.attenuation)
    material = dict(ambient=mt.ambient, diffuse=mt.diffuse, specular=mt.specular, shininess=mt.shininess,
                    emission=None)
    camera = torch.tensor([0.0, 0.0, 4.0]).expand(b, 3).contiguous()
    ambient_light = torch.full((b, 3), 0.05)
    out = dict(normal=normal, position=position, camera=camera, lights=lights, material=material,
               ambient_light=ambient_light)
    out = _map(out, lambda t: t.to(device))
    if grad:
        out["normal"].requires_grad_()
        out["material"]["diffuse"].requires_grad_()
    return out


def _map(d, fn):
    return {k: (_map(v, fn) if isinstance(v, dict) else (None if v is None else fn(v))) for k, v in d.items()}


def floor_bytes(x) -> int:
    """Bytes the shading must read and write at least once: G-buffer, per-pixel materials, lights, output."""
    tensors = [x["normal"], x["position"], *[t for t in x["material"].values() if t is not None]]
    out = x["normal"].numel() * x["normal"].element_size()  # the (B, 3, H, W) image
    return sum(t.numel() * t.element_size() for t in tensors) + out


# ------------------------------------------------------------------------------------------------ methods
def tp_call(x, model, fn=None):
    fn = fn or tp.shade
    return fn(x["normal"], x["position"], x["camera"], tp.Lights(**x["lights"]), tp.Material(**x["material"]),
              ambient_light=x["ambient_light"], model=model)


def naive_call(x, model, fn=None):
    fn = fn or naive_shade
    L, mt = x["lights"], x["material"]
    return fn(x["normal"], x["position"], x["camera"], L["position"], L["diffuse"], L["specular"], L["ambient"],
              L["attenuation"], mt["ambient"], mt["diffuse"], mt["specular"], mt["shininess"],
              torch.zeros((), device=x["normal"].device), x["ambient_light"], model=model)


_naive_compiled = None


def naive_compiled(*args, **kwargs):
    global _naive_compiled
    if _naive_compiled is None:
        _naive_compiled = torch.compile(naive_shade)  # as a user would: default settings
    return _naive_compiled(*args, **kwargs)


class OnnxMethod:
    """onnxruntime (CPU provider, all graph optimizations) on the exported model, fed torch tensors."""

    def __init__(self, model, tmp):
        path = Path(tmp) / f"{model}.onnx"
        tp.onnx.export(path, model=model)
        self.session = tp.onnx.session(path, optimize=True)

    def __call__(self, x):
        b, m = x["lights"]["position"].shape[:2]
        L = x["lights"]
        inputs = dict(normal=x["normal"], position=x["position"], camera_position=x["camera"],
                      light_position=L["position"], light_diffuse=L["diffuse"], light_specular=L["specular"],
                      light_ambient=L["ambient"], light_attenuation=L["attenuation"],
                      light_spot_direction=torch.zeros(b, m, 3), light_spot_cos_cutoff=torch.full((b, m), -1.0),
                      light_spot_exponent=torch.zeros(b, m), material_ambient=x["material"]["ambient"],
                      material_diffuse=x["material"]["diffuse"], material_specular=x["material"]["specular"],
                      material_emission=torch.zeros(1, 1, 1, 1), material_shininess=x["material"]["shininess"],
                      ambient_light=x["ambient_light"], mask=torch.ones(1, 1, *x["normal"].shape[2:]))
        return tp.onnx.run(self.session, inputs)["image"]


def sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def with_backward(fn):
    """``fn`` followed by the backward pass of the image's sum."""
    def run(x):
        fn(x).sum().backward()
        x["normal"].grad = None
        x["material"]["diffuse"].grad = None
    return run


def time_interleaved(methods, x, floor, device, repeats, warmup=2):
    """Median seconds of each method, and the median of its ratio to the floor measured right before it.

    A method that raises during warm-up is reported as failed (its error in ``FAILED``) and not timed.
    """
    for name, fn in list(methods.items()):
        try:
            for _ in range(warmup):
                fn(x)
        except Exception as exc:  # a baseline that breaks is a result too, not the end of the suite
            FAILED[name] = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1][:200]}"
            print(f"{name} failed: {FAILED[name]}", file=sys.stderr)
            del methods[name]
    sync(device)
    times = {k: [] for k in methods}
    ratios = {k: [] for k in methods}
    floors = []
    for _ in range(repeats):
        for name, fn in methods.items():
            t0 = time.perf_counter()
            floor()
            sync(device)
            t1 = time.perf_counter()
            fn(x)
            sync(device)
            t2 = time.perf_counter()
            floors.append(t1 - t0)
            times[name].append(t2 - t1)
            ratios[name].append((t2 - t1) / (t1 - t0))
    return ({k: statistics.median(v) for k, v in times.items()},
            {k: statistics.median(v) for k, v in ratios.items()}, statistics.median(floors))


def copy_floor(x, device):
    n = floor_bytes(x) // 4
    src = torch.rand(n, device=device)
    dst = torch.empty_like(src)
    return lambda: dst.copy_(src)


# ------------------------------------------------------------------------------------------------ memory
MEMORY_CHILD = r"""
import ctypes, json, sys, torch
sys.path.insert(0, {bench!r})
import run as bench
cfg = json.loads(sys.argv[1])
device = cfg["device"]
torch.set_num_threads({threads})
x = bench.make_inputs(cfg["b"], cfg["h"], cfg["w"], cfg["m"], device=device, grad=cfg["backward"])
method = cfg["method"]
if method.endswith("compiled"):  # compile on a small input first: only the run below is measured
    small = bench.make_inputs(2, 8, 8, cfg["m"], device=device, grad=cfg["backward"])
    fn = (lambda x: bench.tp_call(x, cfg["model"], bench.tp.shade_compiled)) if method.startswith("tp") else (
        lambda x: bench.naive_call(x, cfg["model"], bench.naive_compiled))
    (fn(small).sum().backward() if cfg["backward"] else fn(small))
else:
    fn = (lambda x: bench.tp_call(x, cfg["model"])) if method == "tp" else (
        lambda x: bench.naive_call(x, cfg["model"]))
def status_kib(key):
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(key))
if device.startswith("cuda"):
    torch.cuda.synchronize(); torch.cuda.reset_peak_memory_stats(); base = torch.cuda.memory_allocated()
else:
    # Building the inputs freed float64 temporaries that glibc keeps resident; the shading would reuse them
    # unseen, so hand them back before taking the baseline.
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:
        pass
    # ru_maxrss survives fork and exec (it would start at the parent's peak): use this address space's own
    # high-water mark, reset to the current resident set first.
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    base = status_kib("VmRSS") * 1024
out = fn(x)
if cfg["backward"]:
    out.sum().backward()
if device.startswith("cuda"):
    torch.cuda.synchronize(); peak = torch.cuda.max_memory_allocated() - base
else:
    peak = status_kib("VmHWM") * 1024 - base
print(json.dumps({{"peak_bytes": peak}}))
"""


def peak_memory(method, b, h, w, m, model, device, backward_pass, threads):
    cfg = dict(method=method, b=b, h=h, w=w, m=m, model=model, device=device, backward=backward_pass)
    code = MEMORY_CHILD.format(bench=str(Path(__file__).resolve().parent), threads=threads)
    res = subprocess.run([sys.executable, "-c", code, json.dumps(cfg)], capture_output=True, text=True)
    if res.returncode != 0:
        return {"error": res.stderr.strip().splitlines()[-1] if res.stderr.strip() else f"exit {res.returncode}"}
    return json.loads(res.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------------------ suite
def environment(device):
    env = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": platform.machine(),
        "processor": platform.processor() or "unknown",
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "device": device,
        "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
        # PyTorch's CPU allocator asks for transparent huge pages when this is 1: fewer page faults on large
        # fresh outputs, which matters at 1920x1080 (see docs/performance.md, "Large images").
        "THP_MEM_ALLOC_ENABLE": os.environ.get("THP_MEM_ALLOC_ENABLE", "unset"),
    }
    try:
        import onnxruntime

        env["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        pass
    if device.startswith("cuda"):
        env["gpu"] = torch.cuda.get_device_name()
    try:
        with open("/proc/cpuinfo") as f:
            env["cpu"] = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), None)
    except OSError:
        pass
    return env


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer sizes and repeats")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    args = parser.parse_args(argv)
    device = args.device
    repeats = args.repeats or (3 if args.quick else 7)
    args.out.mkdir(parents=True, exist_ok=True)
    results = {"environment": environment(device), "target": {}, "sweep": [], "memory": {}}
    print(json.dumps(results["environment"]), flush=True)

    # 1. The target configuration: every method, every model, forward and forward + backward.
    b, h, w, m = 4, 512, 512, 4
    x = make_inputs(b, h, w, m, device=device)
    xg = make_inputs(b, h, w, m, device=device, grad=True)
    floor = copy_floor(x, device)
    with tempfile.TemporaryDirectory() as tmp:
        for model in tp.MODELS:
            onnx = OnnxMethod(model, tmp) if device == "cpu" else None
            fwd = {
                "torchphong": lambda x, model=model: tp_call(x, model),
                "torchphong compiled": lambda x, model=model: tp_call(x, model, tp.shade_compiled),
                "naive": lambda x, model=model: naive_call(x, model),
                "naive compiled": lambda x, model=model: naive_call(x, model, naive_compiled),
            }
            if onnx is not None:
                fwd["onnxruntime"] = onnx
            with torch.no_grad():
                t_fwd, r_fwd, f_fwd = time_interleaved(fwd, x, floor, device, repeats)
            bwd = {k: with_backward(fn) for k, fn in fwd.items() if k != "onnxruntime"}
            t_bwd, r_bwd, _ = time_interleaved(bwd, xg, floor, device, max(3, repeats // 2))
            results["target"][model] = {"forward_s": t_fwd, "forward_over_floor": r_fwd, "floor_s": f_fwd,
                                        "forward_backward_s": t_bwd, "forward_backward_over_floor": r_bwd}
            print(model, json.dumps(results["target"][model]), flush=True)
    del x, xg

    # 2. The sweep: cost against pixels x lights for the default and compiled paths (naive where it fits).
    sizes = [(256, 256), (512, 512), (1080, 1920)]
    batches = [1, 4, 8]
    lights = [1, 4, 16]
    if args.quick:
        sizes, batches = sizes[:2], [1, 4]
    for (h, w) in sizes:
        for b in batches:
            for m in lights:
                x = make_inputs(b, h, w, m, device=device)
                floor = copy_floor(x, device)
                methods = {"torchphong": lambda x: tp_call(x, "phong"),
                           "torchphong compiled": lambda x: tp_call(x, "phong", tp.shade_compiled),
                           "torchphong compiled phong-fast": lambda x: tp_call(x, "phong-fast", tp.shade_compiled)}
                if b * m * h * w <= 4 * 4 * 512 * 512:  # the naive graph's (B, M, 3, H, W) tensors must fit
                    methods["naive"] = lambda x: naive_call(x, "phong")
                reps = max(2, repeats // 2) if b * h * w * m > 4 * 512 * 512 * 4 else repeats
                with torch.no_grad():
                    t, r, f = time_interleaved(methods, x, floor, device, reps, warmup=1)
                row = {"b": b, "h": h, "w": w, "m": m, "pixels": b * h * w, "seconds": t, "over_floor": r,
                       "floor_s": f}
                results["sweep"].append(row)
                print(json.dumps(row), flush=True)
                del x

    # 3. Peak memory, each case in a fresh process.
    if not args.no_memory:
        threads = torch.get_num_threads()
        cases = {
            "forward+backward B=4 512x512 M=4 torchphong": ("tp", 4, 512, 512, 4, True),
            "forward+backward B=4 512x512 M=4 torchphong compiled": ("tp compiled", 4, 512, 512, 4, True),
            "forward+backward B=4 512x512 M=4 naive": ("naive", 4, 512, 512, 4, True),
            "forward+backward B=4 512x512 M=1 torchphong": ("tp", 4, 512, 512, 1, True),
            "forward+backward B=4 512x512 M=16 torchphong": ("tp", 4, 512, 512, 16, True),
            "forward B=4 512x512 M=4 torchphong": ("tp", 4, 512, 512, 4, False),
            "forward B=4 512x512 M=4 naive": ("naive", 4, 512, 512, 4, False),
        }
        if not args.quick:
            cases["forward+backward B=8 1920x1080 M=16 torchphong"] = ("tp", 8, 1080, 1920, 16, True)
        for name, (method, b, h, w, m, bw) in cases.items():
            t0 = time.perf_counter()
            res = peak_memory(method, b, h, w, m, "phong", device, bw, threads)
            res["seconds"] = time.perf_counter() - t0
            results["memory"][name] = res
            print(name, json.dumps(res), flush=True)

    results["failed"] = FAILED
    (args.out / "benchmark.json").write_text(json.dumps(results, indent=1))
    (args.out / "benchmark.md").write_text(report(results))
    plot(results, args.out / "benchmark.png")
    print(report(results))


# ------------------------------------------------------------------------------------------------ report
def report(res) -> str:
    env = res["environment"]
    lines = ["# torchphong benchmark", "",
             f"{env['date']}; {env.get('cpu') or env['processor']} ({env['cpu_count']} cores, torch threads "
             f"{env['torch_threads']}), device {env['device']}{', ' + env['gpu'] if 'gpu' in env else ''}; "
             f"Python {env['python']}, torch {env['torch']}, onnxruntime {env.get('onnxruntime', '-')}; "
             f"load average at start {env['load_average']}; THP_MEM_ALLOC_ENABLE "
             f"{env.get('THP_MEM_ALLOC_ENABLE', 'unset')}.", "",
             "Medians after warm-up; each method's time is paired with the copy floor measured right before it "
             "(copy of the bytes the shading must read and write once).", ""]
    if res["target"]:
        lines += ["## B=4, 512x512, M=4, float32", "",
                  "| model | method | forward ms | x floor | vs naive | fwd+bwd ms | vs naive |",
                  "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
        for model, r in res["target"].items():
            nf, nb = r["forward_s"]["naive"], r["forward_backward_s"]["naive"]
            for k, t in r["forward_s"].items():
                tb = r["forward_backward_s"].get(k)
                lines.append(
                    f"| {model} | {k} | {1e3 * t:.1f} | {r['forward_over_floor'][k]:.1f} | {nf / t:.1f}x | "
                    + (f"{1e3 * tb:.1f} | {nb / tb:.1f}x |" if tb is not None else "- | - |"))
        fast = res["target"].get("phong-fast", {}).get("forward_s", {}).get("torchphong compiled")
        exact = res["target"].get("phong", {}).get("forward_s", {}).get("torchphong compiled")
        if fast and exact:
            lines += ["", f"phong-fast vs phong on the compiled path: {exact / fast:.2f}x faster."]
        lines.append("")
    if res["sweep"]:
        lines += ["## Sweep (phong, forward)", "",
                  "| B | H x W | M | floor ms | torchphong ms | x floor | compiled ms | x floor | "
                  "compiled phong-fast ms | naive ms | ns per pixel-light |",
                  "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for r in res["sweep"]:
            s, o = r["seconds"], r["over_floor"]
            nv = f"{1e3 * s['naive']:.1f}" if "naive" in s else "-"
            lines.append(
                f"| {r['b']} | {r['h']}x{r['w']} | {r['m']} | {1e3 * r['floor_s']:.1f} | "
                f"{1e3 * s['torchphong']:.1f} | {o['torchphong']:.1f} | {1e3 * s['torchphong compiled']:.1f} | "
                f"{o['torchphong compiled']:.1f} | {1e3 * s['torchphong compiled phong-fast']:.1f} | {nv} | "
                f"{1e9 * s['torchphong'] / (r['pixels'] * r['m']):.1f} |")
        lines.append("")
    if res["memory"]:
        lines += ["## Peak memory (growth during the call)", "", "| case | peak MiB |", "| --- | ---: |"]
        for k, v in res["memory"].items():
            lines.append(f"| {k} | {v['peak_bytes'] / 2**20:.0f} |" if "peak_bytes" in v else f"| {k} | {v} |")
        lines.append("")
    return "\n".join(lines)


def plot(res, path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for key, style in (("torchphong", "o-"), ("torchphong compiled", "s-"), ("naive", "^--")):
        pts = sorted((r["pixels"] * r["m"], r["seconds"][key]) for r in res["sweep"] if key in r["seconds"])
        if pts:
            ax1.loglog([p for p, _ in pts], [1e3 * t for _, t in pts], style, label=key)
    pts = sorted((r["pixels"] * r["m"], r["floor_s"]) for r in res["sweep"])
    if pts:
        ax1.loglog([p for p, _ in pts], [1e3 * t for _, t in pts], "k.", label="copy floor (depends on pixels only)")
    ax1.set_xlabel("pixels x lights")
    ax1.set_ylabel("forward ms")
    ax1.legend()
    ax1.set_title("time (phong, float32)")
    mem = {k: v["peak_bytes"] / 2**20 for k, v in res["memory"].items() if "peak_bytes" in v}
    if mem:
        ax2.barh(list(mem), list(mem.values()))
        ax2.set_xlabel("peak MiB")
        ax2.set_title("peak memory")
        ax2.tick_params(axis="y", labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


if __name__ == "__main__":
    main()
