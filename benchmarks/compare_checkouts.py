"""Two checkouts at two thread counts, side by side: do the default threads pay off, is anything slower or
larger?

    git worktree add /tmp/before <commit>
    python benchmarks/compare_checkouts.py /tmp/before --rounds 9     # time
    python benchmarks/compare_checkouts.py /tmp/before --memory       # peak memory

Four long-lived worker processes (``before`` and ``now``, each at 2 threads and at 1), asked in turn case after
case and round after round, so that every group of four timings is taken at the same moment on the same (shared,
noisy) machine; medians after one warm-up round. The inputs are built with plain torch inside the worker (B=4,
512x512, M=4 point and directional lights, per-pixel materials, float32), so that any revision that has
``tp.shade``, ``tp.Lights`` and ``tp.Material`` can be the ``before``. Prints the table of medians and, for each
checkout, the speed-up of 2 threads over 1 (the shading core's target is at least 1.6x on a quiet 2-core
machine), with the same speed-up of a trivially parallel op (``sin`` of 2^20 floats, 10 times) timed in the
same rounds: on a shared VM the second core is not always there. A second table keeps only the rounds in which
that op got at least ``--quiet`` (1.8x) in both checkouts: what a quiet machine gives. Speed-ups and ratios are
medians of each round's own ratio.

``--memory`` runs each call once in a fresh process per checkout, case and thread count, and reports the peak
resident memory it added over the resident set before the call (``ru_maxrss`` after, minus the resident set
before; the inputs, about 70 MiB, are already resident): the working memory of one call, allocator slack
included. Writes nothing; paste the table into ``benchmarks/results/`` with the machine line it prints.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
from pathlib import Path

from compare_revisions import Worker

# (name, what requires grad): "" is a no_grad forward; "all" is every tensor of the call.
CASES = [
    ("forward (no_grad)", ""),
    ("forward+backward, every input requires grad", "all"),
    ("forward+backward, normal and k_d", "normal,diffuse"),
]

_WORKER = r"""
import json, sys, time
import torch
torch.set_num_threads(int(sys.argv[1]))
import torchphong as tp

def inputs(grad, b=4, h=512, w=512, m=4):
    g = torch.Generator().manual_seed(0)
    r = lambda *s: torch.rand(*s, generator=g)
    normal = torch.randn(b, 3, h, w, generator=g)
    position = r(b, 3, h, w) * 2 - 1
    camera = torch.tensor([0.0, 0.0, 4.0]).repeat(b, 1)
    xyz = torch.randn(b, m, 3, generator=g)
    xyz = 4 * xyz / xyz.norm(dim=-1, keepdim=True)
    xyz[..., 2] = xyz[..., 2].abs() + 2.5
    kind = (torch.arange(m) % 2 == 0).to(torch.float32).view(1, m, 1).expand(b, m, 1)
    lights = dict(position=torch.cat([xyz, kind], -1), diffuse=0.2 + r(b, m, 3), specular=0.2 + r(b, m, 3),
                  ambient=0.2 * r(b, m, 3),
                  attenuation=torch.cat([1 + r(b, m, 1), 0.2 * r(b, m, 1), 0.05 * r(b, m, 1)], -1))
    material = dict(ambient=r(b, 3, h, w), diffuse=r(b, 3, h, w), specular=r(b, 3, h, w),
                    shininess=1 + 99 * r(b, 1, h, w))
    named = {"normal": normal, "position": position, "camera": camera,
             **{"light_" + k: v for k, v in lights.items()}, **material}
    for name, t in named.items():
        if grad == "all" or name in grad.split(","):  # ("none": nothing)
            t.requires_grad_()
    leaves = [t for t in named.values() if t.requires_grad]
    return (normal, position, camera, tp.Lights(**lights), tp.Material(**material)), leaves

def call(args, leaves):
    if leaves:
        tp.shade(*args).sum().backward()
    else:
        with torch.no_grad():
            tp.shade(*args)

x = torch.rand(1 << 20)
print(json.dumps({"torchphong": tp.__file__, "torch": torch.__version__}), flush=True)
if len(sys.argv) > 2:  # --memory: one call, in this fresh process
    import resource
    args, leaves = inputs(sys.argv[2])
    page = resource.getpagesize()
    with open("/proc/self/statm") as f:
        before = int(f.read().split()[1]) * page
    peak_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    call(args, leaves)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps([before, peak_before, peak]), flush=True)
    sys.exit()
for line in sys.stdin:
    request = json.loads(line)
    start = time.perf_counter()
    if request == "sin":
        for _ in range(10):
            x.sin()
    else:
        call(*inputs(request))
    print(json.dumps(time.perf_counter() - start), flush=True)
"""


def _worker(checkout: Path, threads: int, *extra: str) -> Worker:
    return Worker(checkout, threads, *extra, script=_WORKER)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("before", type=Path, help="the other checkout (a git worktree of the commit before the change)")
    p.add_argument("--now", type=Path, default=Path(__file__).resolve().parents[1], help="default: this checkout")
    p.add_argument("--threads", type=int, default=2, help="the larger thread count (default 2)")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--memory", action="store_true", help="peak memory of one call instead of time")
    p.add_argument("--quiet", type=float, default=1.8,
                   help="a round is quiet when the parallel op got this speed-up (default 1.8)")
    args = p.parse_args(argv)
    keys = [(rev, n) for n in (args.threads, 1) for rev in ("before", "now")]
    checkout = {"before": args.before.resolve(), "now": args.now.resolve()}
    if args.memory:
        return _memory(checkout, keys, args.threads)
    workers = {(rev, n): _worker(checkout[rev], n) for rev, n in keys}
    times: dict[tuple, list[float]] = {}
    for r in range(args.rounds + 1):
        for name, grad in [*CASES, ("sin", "sin")]:
            order = keys if r % 2 else keys[::-1]
            for key in order:
                t = workers[key].ask(grad)
                if r:  # round 0 warms up
                    times.setdefault((name, *key), []).append(t)
    info = workers[("now", 1)].info
    before_path = workers[("before", 1)].info["torchphong"]
    for w in workers.values():
        w.close()
    _machine(info, f"medians of {args.rounds} rounds")
    print(f"before: {before_path}\nnow:    {info['torchphong']}\n")
    n = args.threads
    sin = {key: statistics.median(times[("sin", *key)]) for key in keys}
    print(f"A trivially parallel op in the same rounds, {n} threads over 1: "
          f"{sin[('before', 1)] / sin[('before', n)]:.2f}x (before's workers), "
          f"{sin[('now', 1)] / sin[('now', n)]:.2f}x (now's)\n")
    print(f"All {args.rounds} rounds:\n")
    _time_table(times, keys, n, range(args.rounds))
    # Rounds in which the second core was there: the parallel op reached args.quiet times one thread's speed in
    # both checkouts' workers.
    quiet = [r for r in range(args.rounds) if all(
        times[("sin", rev, 1)][r] / times[("sin", rev, n)][r] >= args.quiet for rev in ("before", "now"))]
    print(f"\nThe {len(quiet)} rounds in which the parallel op got at least {args.quiet}x from {n} threads in both "
          "checkouts (a quiet machine):\n")
    if quiet:
        _time_table(times, keys, n, quiet)
    return 0


def _time_table(times: dict[tuple, list[float]], keys: list[tuple[str, int]], n: int, rounds) -> None:
    print(f"| call (B=4 512x512 M=4 float32) | before, {n} threads | now, {n} threads | before, 1 thread "
          f"| now, 1 thread | before {n}/1 | now {n}/1 | before / now, {n} | before / now, 1 |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, _ in CASES:
        m = {key: statistics.median(times[(name, *key)][r] for r in rounds) for key in keys}
        bn, nn, b1, n1 = m[("before", n)], m[("now", n)], m[("before", 1)], m[("now", 1)]
        # Speed-ups and ratios as medians of each round's own ratio: the machine's speed drifts between rounds.
        speedup = {rev: statistics.median(times[(name, rev, 1)][r] / times[(name, rev, n)][r] for r in rounds)
                   for rev in ("before", "now")}
        ratio = {t: statistics.median(times[(name, "before", t)][r] / times[(name, "now", t)][r] for r in rounds)
                 for t in (n, 1)}
        print(f"| {name} | {1e3 * bn:.0f} ms | {1e3 * nn:.0f} ms | {1e3 * b1:.0f} ms | {1e3 * n1:.0f} ms "
              f"| {speedup['before']:.2f}x | {speedup['now']:.2f}x | {ratio[n]:.2f}x | {ratio[1]:.2f}x |")


def _machine(info: dict, what: str) -> None:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}, torch {info['torch']}, {what}, load average {load:.2f} at the end")


def _memory(checkout: dict[str, Path], keys: list[tuple[str, int]], n: int) -> int:
    peaks: dict[tuple, float] = {}
    paths: dict[str, str] = {}
    for name, grad in CASES:
        for rev, threads in keys:
            w = _worker(checkout[rev], threads, grad or "none")
            paths[rev] = w.info["torchphong"]
            before, peak_before, peak = json.loads(w.proc.stdout.readline())
            w.close()
            peaks[(name, rev, threads)] = max(peak - max(before, 0), 0) / 2 ** 20
            if peak <= peak_before:
                peaks[(name, rev, threads)] = float("nan")  # the call never rose above an earlier peak
    _machine(w.info, "peak memory added by one call, each in a fresh process")
    print(f"before: {paths['before']}\nnow:    {paths['now']}\n")
    print(f"| call (B=4 512x512 M=4 float32) | before, {n} threads | now, {n} threads | before, 1 thread "
          "| now, 1 thread |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, _ in CASES:
        row = " | ".join(f"{peaks[(name, rev, t)]:.0f} MiB" for rev, t in keys)
        print(f"| {name} | {row} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
