"""Accuracy table of tp.fit: the issue's targets against what the fits achieve, with iterations and seconds.

Synthetic data rendered by torchphong itself (128x128, 4 lights for materials, 8 for normals). For each case:
the parameter errors, the iterations and seconds until the target was first met (measured in a run with a
callback that checks the errors every iteration; iteration 0 is the closed-form start), and the median
wall-clock seconds of the whole fit over ``--repeats`` runs without callback, after one warm-up run.

    python benchmarks/bench_fit.py [--size 128] [--repeats 3] [--out benchmarks/results] [--only normals]
    python benchmarks/bench_fit.py --only surfaces [--size 96] [--threads 2]
    python benchmarks/bench_fit.py --only stereo-time --before WORKTREE [--repeats 3]

Writes ``fit.md`` and ``fit.json`` to ``--out``. The section "Normals: optimizers" (issue 12: random lights,
each optimizer of ``recover_normals`` timed on 1 thread and on the default threads, accuracy beside the starts,
noise-free and sigma 0.01, 2 light seeds; and the seconds of ``torchphong fit`` on its default scene) is
appended; ``--only normals`` runs that section alone and replaces it in an existing ``fit.md``.

``--only surfaces``: ``recover_normals`` (defaults) on the surfaces of tests/stereo_surfaces.py (a tilted torus,
the bumpy field ``z = 0.1 sin(5x) cos(4y)``, a sphere with a ``k_d`` texture) under K = 4, 6, 8 and 12 random
directional lights (3 light seeds, alpha 10, 50 and 200), noise 0 and 0.01: mean, p99, max and the fraction over 5
degrees beside the Lambertian least squares given the true lit set, the trusted pixels' share and errors, and the
seconds. Writes ``fit_surfaces.md`` and ``fit_surfaces.json``.

``--only stereo-time``: the seconds of ``recover_normals`` at 128x128, K = 8 (the textured sphere, noise 0 and
0.01), one thread, for this checkout and for ``--before`` (a git worktree of an earlier revision), each run in
its own process, the two interleaved, medians of ``--repeats``. Appends to ``fit_surfaces.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

import torchphong as tp
from torchphong.synthetic import sphere_gbuffer

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from fitting_cases import (  # noqa: E402  (the tests' scene builders: one definition of the synthetic data)
    AMBIENT,
    CAMERA,
    angular_error,
    error_stats,
    four_lights,
    random_light_scene,
    sphere_scene,
    stereo_scene,
    three_spheres,
)
from stereo_surfaces import SURFACES, lambertian_baseline, lit_count, stereo_case  # noqa: E402


def k_errors(material, truth) -> tuple[float, float]:
    """(max |k| error over k_a, k_d, k_s and channels, relative alpha error) of a global material."""
    def flat(v):
        t = torch.as_tensor(v, dtype=torch.float64).flatten()
        return t.expand(3) if t.numel() == 1 else t

    k = max(float((flat(getattr(material, q)) - flat(getattr(truth, q))).abs().max())
            for q in ("ambient", "diffuse", "specular"))
    a_fit = float(torch.as_tensor(material.shininess).flatten()[0])
    a_true = float(torch.as_tensor(truth.shininess).flatten()[0])
    return k, abs(a_fit - a_true) / a_true


def timed(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def until(run, check):
    """Run a fit with a callback; return (result, first iteration meeting ``check``, seconds to it)."""
    state = {"hit": None, "t": None, "t0": time.perf_counter()}

    def callback(iteration, loss, current):
        if state["hit"] is None and check(current):
            state["hit"], state["t"] = iteration, time.perf_counter() - state["t0"]

    result = run(callback)
    return result, state["hit"], state["t"]


def material_cases(size: int, repeats: int) -> list[dict]:
    rows = []
    for name, noise, kw, k_target, a_target in (
        ("global, noise-free", 0.0, {}, 1e-3, 0.01),
        ("global, sigma 0.01", 0.01, {}, 2e-2, 0.05),
        ("global, noise-free, plain Adam from a guess (no closed form), 300 steps", 0.0,
         {"init": "constant", "optimizer": "adam", "steps": 300}, 1e-3, 0.01),
    ):
        g, lights, truth, image = sphere_scene(size, noise=noise, seed=3)

        def run(callback=None, g=g, lights=lights, image=image, kw=kw):
            return tp.fit.fit_material(image, g.normal, g.position, CAMERA, lights, ambient_light=AMBIENT,
                                       mask=g.mask, progress=False, callback=callback, **kw)

        def ok(material, truth=truth, k_target=k_target, a_target=a_target):
            k, a = k_errors(material, truth)
            return k <= k_target and a <= a_target

        start_ok = ok(run(None).init_material) if kw.get("init") != "constant" else False
        result, hit, t_hit = until(run, ok)
        hit, t_hit = (0, result.init_seconds) if start_ok else (hit, t_hit)
        k, a = k_errors(result.materials[0], truth)
        rows.append({"case": name, "target": f"k <= {k_target:g}, alpha <= {a_target:.0%}",
                     "achieved": f"k {k:.2e}, alpha {a:.3%}", "met": k <= k_target and a <= a_target,
                     "init": result.init, "optimizer": result.optimizer, "iterations": result.iterations,
                     "iterations_to_target": hit, "seconds_to_target": t_hit,
                     "seconds": timed(run, repeats), "status": result.status})

    # Per-pixel k_d: one view, 4 images each lit by one of the 4 lights, k_a, k_s, alpha shared.
    gen = torch.Generator().manual_seed(0)
    texture = 0.2 + 0.6 * torch.rand(1, 3, size, size, generator=gen)
    g = sphere_gbuffer(size, size)
    lights = four_lights(per_image=True)
    images = tp.shade(g.normal, g.position, CAMERA, lights, tp.Material(0.1, texture, 0.4, 30.0),
                      ambient_light=AMBIENT, mask=g.mask)

    def run_pixel(callback=None):
        return tp.fit.fit_material(images, g.normal, g.position, CAMERA, lights, ambient_light=AMBIENT,
                                   mask=g.mask, groups="pixel", shared=("ambient", "specular", "shininess"),
                                   progress=False, callback=callback)

    result = run_pixel()
    lit = result.lit.any(0, keepdim=True).expand(1, 3, size, size)

    def kd_err(material):
        return float((material.diffuse - texture).abs()[lit].max())

    result, hit, t_hit = until(run_pixel, lambda m: kd_err(m) <= 1e-3)
    if kd_err(result.init_material) <= 1e-3:
        hit, t_hit = 0, result.init_seconds
    e = kd_err(result.material)
    rows.append({"case": "per-pixel k_d (4 single-light images of one view), noise-free",
                 "target": "k_d <= 1e-3 on lit pixels", "achieved": f"k_d {e:.2e} (max over lit pixels)",
                 "met": e <= 1e-3, "init": result.init, "optimizer": result.optimizer,
                 "iterations": result.iterations, "iterations_to_target": hit, "seconds_to_target": t_hit,
                 "seconds": timed(run_pixel, repeats), "status": result.status})

    # Per material id: three spheres.
    g, lights, (ka, kd, ks, alpha), image = three_spheres(size)

    def run_ids(callback=None):
        return tp.fit.fit_material(image, g.normal, g.position, CAMERA, lights, ambient_light=AMBIENT, mask=g.mask,
                                   groups=g.material_id, progress=False, callback=callback)

    result = run_ids()
    errs = [max(float((torch.as_tensor(getattr(m, q)) - t[i]).abs().max())
                for q, t in (("ambient", ka), ("diffuse", kd), ("specular", ks)))
            for i, m in enumerate(result.materials)]
    a_errs = [abs(m.shininess - float(alpha[i])) / float(alpha[i]) for i, m in enumerate(result.materials)]
    rows.append({"case": "per material id (3 spheres), noise-free", "target": "k <= 1e-3 per id",
                 "achieved": f"k {max(errs):.2e}, alpha {max(a_errs):.3%} (worst id)", "met": max(errs) <= 1e-3,
                 "init": result.init, "optimizer": result.optimizer, "iterations": result.iterations,
                 "iterations_to_target": 0 if result.iterations <= 1 else None,
                 "seconds_to_target": result.init_seconds if result.iterations <= 1 else None,
                 "seconds": timed(run_ids, repeats), "status": result.status})
    return rows


def normal_cases(size: int, repeats: int) -> list[dict]:
    rows = []
    for noise, target in ((0.0, 1.0), (0.01, 3.0)):
        g, lights, view, images = stereo_scene(size, noise=noise, seed=2)

        def run(callback=None, images=images, lights=lights, view=view, g=g):
            return tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False, callback=callback)

        result, hit, t_hit = until(run, lambda n, g=g, target=target: angular_error(n, g.normal, g.mask) < target)
        lam = angular_error(result.lambertian_normal, g.normal, result.solved)
        pho = angular_error(result.normal, g.normal, result.solved)
        rows.append({"case": f"normals, 8 lights, alpha 50, k_s 0.5, {'noise-free' if not noise else 'sigma 0.01'}",
                     "target": f"mean angle < {target:g} deg",
                     "achieved": f"Phong {pho:.3f} deg (Lambertian start {lam:.3f} deg)", "met": pho < target,
                     "init": "lambertian least squares", "optimizer": result.optimizer,
                     "iterations": result.iterations, "iterations_to_target": hit, "seconds_to_target": t_hit,
                     "seconds": timed(run, repeats), "status": result.status})
    return rows


NORMALS_HEADER = "## Normals: optimizers (issue 12)"


def _slash(values: list[str]) -> str:
    return " / ".join(values)


def normal_optimizer_section(size: int, seeds=(0, 1), optimizers=("lm", "lbfgs", "adam")) -> list[str]:
    """Issue 12's case at ``size``: seconds per optimizer (seed 0, noise-free; 1 thread and the default threads,
    one run each after a warm-up of the LM path), accuracy per optimizer and start for every seed and noise."""
    default_threads = torch.get_num_threads()
    lines = [NORMALS_HEADER, "",
             f"Sphere {size}x{size}, K = 8 directional lights at random directions (`random_light_scene` of "
             "tests/fitting_cases.py: azimuth uniform, elevation 30-75 deg, seeded), k_d (0.6, 0.5, 0.4), k_s 0.5, "
             "alpha 50; "
             "`recover_normals` defaults but `optimizer`. Angular error in degrees over the solved pixels: "
             "mean / p99 / max. 'classic' is the untrimmed Lambertian solve (`lambertian_normal`), 'start' the "
             "start every optimizer refines (`start_normal`: trimmed Lambertian, joint LM polish, restarts). "
             "Targets: noise-free mean < 0.3, p99 < 2, max < 5; sigma 0.01 mean < 1.", "",
             "| seed | noise | classic | start | optimizer | result | iterations (status) | alpha | s (threads) |",
             "|---|---|---|---|---|---|---|---|---|"]
    g, lights, view, images = random_light_scene(32, 0)
    tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False)  # warm-up
    for seed in seeds:
        for noise in (0.0, 0.01):
            g, lights, view, images = random_light_scene(size, seed, noise=noise)
            for opt in optimizers:
                runs = []
                for threads in ((1, default_threads) if seed == seeds[0] and noise == 0 else (default_threads,)):
                    torch.set_num_threads(threads)
                    t0 = time.perf_counter()
                    r = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False, optimizer=opt)
                    runs.append(f"{time.perf_counter() - t0:.1f} ({threads})")
                torch.set_num_threads(default_threads)
                stats = [f"{x:.3f}" if i == 0 else f"{x:.2f}" for i, x in enumerate(error_stats(r, g))]
                classic = [f"{x:.2f}" for x in error_stats(r, g, r.lambertian_normal)]
                start = [f"{x:.3f}" if i == 0 else f"{x:.2f}" for i, x in enumerate(error_stats(r, g, r.start_normal))]
                lines.append(f"| {seed} | {noise:g} | {_slash(classic)} | {_slash(start)} | {opt} | {_slash(stats)} | "
                             f"{r.iterations} ({r.status}) | {float(r.material.shininess):.3f} | {', '.join(runs)} |")
                print(lines[-1], flush=True)
    # The CLI's default material fit, as a user runs it.
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "torchphong", "fit", "--out", out], check=True,
                       capture_output=True)
        cli = time.perf_counter() - t0
    lines += ["", f"`torchphong fit --out DIR` (default scene, material fit, process start included): {cli:.1f} s."]
    return lines


SURFACE_ALPHAS = ((0, 10.0), (1, 50.0), (2, 200.0))  # (light seed, alpha)


def surface_section(size: int, threads: int) -> tuple[list[str], list[dict]]:
    """The table of ``--only surfaces`` and its rows."""
    torch.set_num_threads(threads)
    rows = []
    for name in SURFACES:
        for k in (4, 6, 8, 12):
            for noise in (0.0, 0.01):
                for seed, alpha in SURFACE_ALPHAS:
                    case = stereo_case(name, size, k, seed, noise, alpha)
                    start = time.perf_counter()
                    r = tp.fit.recover_normals(case.images, case.lights, case.view, mask=case.mask, progress=False)
                    seconds = time.perf_counter() - start
                    err = torch.rad2deg(torch.acos((r.normal * case.normal).sum(1).clamp(-1, 1)))
                    base = torch.rad2deg(torch.acos((lambertian_baseline(case) * case.normal).sum(1).clamp(-1, 1)))
                    lit3 = (lit_count(case) >= 3)[:, 0] & r.solved[:, 0]
                    lit4 = (lit_count(case) >= 4)[:, 0] & r.solved[:, 0]
                    trusted = r.trusted[:, 0] & lit3
                    e, b, t = err[lit3].double(), base[lit3].double(), err[trusted].double()
                    rows.append({
                        "surface": name, "k": k, "noise": noise, "light_seed": seed, "alpha": alpha,
                        "status": r.status, "seconds": seconds, "pixels": int(lit3.sum()),
                        "mean": float(e.mean()), "p99": float(torch.quantile(e, 0.99)), "max": float(e.max()),
                        "over5": float((e > 5).double().mean()),
                        "max_not_ambiguous": float(err[lit3 & ~r.ambiguous[:, 0]].max()),
                        "base_mean": float(b.mean()), "base_p99": float(torch.quantile(b, 0.99)),
                        "base_max": float(b.max()), "base_over5": float((b > 5).double().mean()),
                        "trusted_of_lit4": float((r.trusted[:, 0] & lit4).sum() / lit4.sum().clamp_min(1)),
                        "ambiguous_of_lit4": float((r.ambiguous[:, 0] & lit4).sum() / lit4.sum().clamp_min(1)),
                        "trusted_p99": float(torch.quantile(t, 0.99)) if t.numel() else math.nan,
                        "trusted_max": float(t.max()) if t.numel() else math.nan,
                        "alpha_fit": float(r.material.shininess.flatten()[0]),
                    })
                    print(rows[-1], flush=True)
    lines = [SURFACES_HEADER, "",
             f"{size}x{size}, `recover_normals` defaults, {threads} threads. Angular errors in degrees over the "
             "pixels lit by 3 lights or more (true normals); 'Lambertian' is the least squares given the true lit "
             "set (highlights read as diffuse light). 'trusted' is the share of the pixels lit by 4 or more that "
             "the fit marks trusted, then the p99 and max error over the trusted pixels; 'amb.' the share marked "
             "ambiguous. Targets: noise-free, max under 1 degree except ambiguous pixels; noise 0.01 at K = 8, "
             "trusted p99 under 5, none over 10, trusted at least 95 %.", "",
             "| surface | K | noise | alpha | status | s | mean / p99 / max | > 5 deg | Lambertian mean / p99 / max "
             "| trusted | trusted p99 / max | amb. | max not amb. |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['surface']} | {r['k']} | {r['noise']:g} | {r['alpha']:g} | {r['status']} | "
                     f"{r['seconds']:.1f} | {r['mean']:.3f} / {r['p99']:.2f} / {r['max']:.2f} | "
                     f"{100 * r['over5']:.2f} % | {r['base_mean']:.2f} / {r['base_p99']:.1f} / {r['base_max']:.1f} | "
                     f"{100 * r['trusted_of_lit4']:.1f} % | {r['trusted_p99']:.2f} / {r['trusted_max']:.2f} | "
                     f"{100 * r['ambiguous_of_lit4']:.2f} % | {r['max_not_ambiguous']:.2f} |")
    return lines, rows


_TIMING_SNIPPET = """
import sys, time, torch
sys.path.insert(0, {tests!r})
import torchphong as tp
from stereo_surfaces import stereo_case
torch.set_num_threads(1)
case = stereo_case("textured-sphere", 128, 8, 5, {noise}, 50.0)
start = time.perf_counter()
r = tp.fit.recover_normals(case.images, case.lights, case.view, mask=case.mask, progress=False)
print(time.perf_counter() - start)
"""


def stereo_time_section(before: Path, repeats: int) -> list[str]:
    """Seconds of recover_normals, this checkout against ``before``, side by side (``--only stereo-time``)."""
    here = Path(__file__).resolve().parents[1]
    tests = str(here / "tests")
    revisions = {"before": before.resolve(), "now": here}
    lines = [STEREO_TIME_HEADER, "", machine_line(), "",
             f"`recover_normals` defaults at 128x128 (the textured sphere, 9388 pixels), K = 8, alpha 50, one "
             f"thread; each run its own process, the two revisions interleaved, median of {repeats} (`before`: "
             f"{_revision(revisions['before'])}, `now`: {_revision(here)}).", "",
             "| noise | before, s | now, s | now / before |", "|---|---|---|---|"]
    for noise in (0.0, 0.01):
        times: dict[str, list[float]] = {"before": [], "now": []}
        for _ in range(repeats):
            for label, root in revisions.items():
                env = {**os.environ, "PYTHONPATH": str(root)}
                out = subprocess.run([sys.executable, "-c", _TIMING_SNIPPET.format(tests=tests, noise=noise)],
                                     env=env, capture_output=True, text=True, check=True).stdout
                times[label].append(float(out.strip().splitlines()[-1]))
        b, n = statistics.median(times["before"]), statistics.median(times["now"])
        lines.append(f"| {noise:g} | {b:.2f} | {n:.2f} | {n / b:.2f} |")
        print(lines[-1], flush=True)
    return lines


def _revision(root: Path) -> str:
    out = subprocess.run(["git", "-C", str(root), "log", "-1", "--format=%h"], capture_output=True, text=True)
    return out.stdout.strip() or str(root)


SURFACES_HEADER = "# recover_normals on new surfaces (bench_fit.py --only surfaces)"
STEREO_TIME_HEADER = "## Time against the revision before (bench_fit.py --only stereo-time)"


def machine_line() -> str:
    load = os.getloadavg()
    return (f"Machine: {platform.platform()}, {os.cpu_count()} CPUs, torch {torch.__version__} (default "
            f"{torch.get_num_threads()} threads), Python {platform.python_version()}, {time.strftime('%Y-%m-%d')}; "
            f"load average {load[0]:.1f} at the start: the machine was shared with other jobs (seconds are upper "
            "bounds and vary from run to run).")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results"))
    parser.add_argument("--only", choices=("normals", "surfaces", "stereo-time"), default=None)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--before", type=Path, default=None, help="a worktree of the revision to time against")
    args = parser.parse_args()
    out = Path(args.out)
    if args.only == "surfaces":
        lines, rows = surface_section(args.size, args.threads)
        path = out / "fit_surfaces.md"
        old = path.read_text() if path.exists() else ""
        timing = old[old.index(STEREO_TIME_HEADER):] if STEREO_TIME_HEADER in old else ""
        text = "\n".join([lines[0], "", machine_line()] + lines[1:]) + "\n"
        path.write_text(text + ("\n" + timing if timing else ""))
        (out / "fit_surfaces.json").write_text(json.dumps({"machine": machine_line(), "rows": rows}, indent=2))
        return
    if args.only == "stereo-time":
        if args.before is None:
            parser.error("--only stereo-time needs --before WORKTREE")
        lines = stereo_time_section(args.before, args.repeats)
        path = out / "fit_surfaces.md"
        old = path.read_text() if path.exists() else ""
        old = old.split(STEREO_TIME_HEADER)[0].rstrip()
        path.write_text((old + "\n\n" if old else "") + "\n".join(lines) + "\n")
        return
    if args.only == "normals":
        header = machine_line()
        section = normal_optimizer_section(args.size)
        path = out / "fit.md"
        text = path.read_text() if path.exists() else ""
        text = text.split(NORMALS_HEADER)[0].rstrip() + "\n\n" if text else ""
        path.write_text(text + "\n".join([section[0], "", header, ""] + section[1:]) + "\n")
        return
    load_before = os.getloadavg()
    rows = material_cases(args.size, args.repeats) + normal_cases(args.size, args.repeats)
    machine = {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
               "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(), "size": args.size,
               "repeats": args.repeats, "load_average_before": load_before, "load_average_after": os.getloadavg()}
    out.mkdir(parents=True, exist_ok=True)
    (out / "fit.json").write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))

    def fmt(v, spec):
        return "-" if v is None else format(v, spec)

    lines = [f"# tp.fit accuracy ({args.size}x{args.size}, synthetic data from torchphong)", "",
             f"Machine: {machine['platform']}, {machine['cpus']} CPUs, torch {machine['torch']} "
             f"({machine['torch_threads']} threads), Python {machine['python']}; load average "
             f"{load_before[0]:.1f} before, {machine['load_average_after'][0]:.1f} after (other jobs share the "
             "machine: seconds are upper bounds).", "",
             "| case | target | achieved | met | start / optimizer | iterations | iterations to target | "
             "s to target | s (median) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['target']} | {r['achieved']} | {'yes' if r['met'] else 'NO'} | "
                     f"{r['init']} / {r['optimizer']} | {r['iterations']} ({r['status']}) | "
                     f"{fmt(r['iterations_to_target'], 'd')} | {fmt(r['seconds_to_target'], '.2f')} | "
                     f"{r['seconds']:.2f} |")
    lines += ["", "Iteration 0 is the closed-form start (least squares + alpha search, or the Lambertian solve); "
              "'s to target' then is the time of the start."]
    section = normal_optimizer_section(args.size)
    lines += ["", section[0], "", machine_line(), ""] + section[1:]
    (out / "fit.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
