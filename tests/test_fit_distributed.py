"""tp.fit under torch.distributed: DDP with the gloo backend, 2 processes on one machine, each with half of
the images, must reach the result of one process with all of them."""

from __future__ import annotations

import contextlib

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from fitting_cases import AMBIENT, CAMERA, four_lights

import torchphong as tp
from torchphong.synthetic import sphere_gbuffer

CONFIGS = {
    "least-squares+lbfgs": {},
    "constant+adam": {"init": "constant", "optimizer": "adam", "steps": 15},
    "pixel-shared": {"groups": "pixel", "shared": ("ambient", "specular", "shininess"), "steps": 5},
}


def data():
    """One view under 4 single-light images (float64), a per-pixel texture."""
    g = sphere_gbuffer(20, 20, dtype=torch.float64)
    lights = four_lights(torch.float64, per_image=True)
    texture = 0.3 + 0.4 * torch.rand(1, 3, 20, 20, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    material = tp.Material(0.1, texture, 0.4, 25.0)
    images = tp.shade(g.normal, g.position, CAMERA.double(), lights, material, ambient_light=AMBIENT.double(),
                      mask=g.mask)
    images = images + 0.01 * torch.randn(images.shape, generator=torch.Generator().manual_seed(1),
                                         dtype=torch.float64)
    return g, lights, images


def run_fit(images, g, lights, process_group=None, **kw):
    r = tp.fit.fit_material(images, g.normal, g.position, CAMERA.double(), lights,
                            ambient_light=AMBIENT.double(), mask=g.mask, progress=False,
                            process_group=process_group, **kw)
    return {q: t.clone() for q, t in r.tables.items()} | {"loss": torch.tensor(r.final_loss)}


@contextlib.contextmanager
def process_share(rank: int, world: int, init_file: str):
    """Joins the gloo group as process ``rank`` of ``world`` for the block, which gets this process's two of
    :func:`data`'s four images and their lights: ``(gbuffer, images, lights)``."""
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        g, lights, images = data()
        half = slice(2 * rank, 2 * rank + 2)
        yield g, images[half], lights.apply(lambda t: t[half])
    finally:
        dist.destroy_process_group()


def worker(rank: int, world: int, init_file: str, out: str) -> None:
    with process_share(rank, world, init_file) as (g, images, lights):
        results = {name: run_fit(images, g, lights, dist.group.WORLD, **kw) for name, kw in CONFIGS.items()}
        if rank == 0:
            torch.save(results, out)


def test_ddp_matches_one_process(tmp_path):
    out = tmp_path / "ddp.pt"
    mp.spawn(worker, args=(2, str(tmp_path / "init"), str(out)), nprocs=2, join=True)
    ddp = torch.load(out, weights_only=True)
    g, lights, images = data()
    for name, kw in CONFIGS.items():
        single = run_fit(images, g, lights, **kw)
        # The losses of the processes' halves summed are the loss of all images to rounding, so Adam follows the
        # same path (measured: within 6e-16 relative). L-BFGS's line search compares losses that differ in their
        # last bits: it may take other steps near the minimum, where the loss resolves the parameters only to
        # ~sqrt(eps) times their conditioning. Measured, the final losses equal to every digit: shininess within
        # 6.2e-7 (global fit) and 1.7e-6 (per-pixel, shared shininess) relative, figures that move with the order
        # the per-light dot products are summed in, since that sets the last bits of the losses compared.
        rtol = 1e-12 if kw.get("optimizer") == "adam" else 1e-5
        for q, value in single.items():
            torch.testing.assert_close(ddp[name][q], value, rtol=1e-12 if q == "loss" else rtol, atol=1e-14,
                                       msg=f"{name}: {q}")


def checkpoint_worker(rank: int, world: int, init_file: str, folder: str) -> None:
    """Rank 0 alone is given an unwritable checkpoint path: every process must raise before any work (none may wait
    in a collective for it); then a checkpoint written under DDP resumes under DDP, and not on other images."""
    with process_share(rank, world, init_file) as (g, images, lights):
        kw = {"init": "constant", "optimizer": "adam"}
        bad = f"{folder}/missing/ck.pt" if rank == 0 else None
        try:
            run_fit(images, g, lights, dist.group.WORLD, checkpoint=bad, steps=3, **kw)
        except ValueError as exc:
            message = str(exc)
        else:
            message = "no error"
        assert ("does not exist" if rank == 0 else "another process of the process group refused") in message, message
        path = f"{folder}/ck.pt"
        run_fit(images, g, lights, dist.group.WORLD, checkpoint=path, steps=3, **kw)
        dist.barrier()
        run_fit(images, g, lights, dist.group.WORLD, resume=path, steps=5, **kw)
        try:
            run_fit(images * (1.01 if rank == 1 else 1.0), g, lights, dist.group.WORLD, resume=path, steps=5,
                    **kw)
        except ValueError as exc:
            assert "different problem" in str(exc), str(exc)
        else:
            raise AssertionError("resumed on other images")


def test_ddp_checkpoints(tmp_path):
    mp.spawn(checkpoint_worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
