"""Train a small CNN to predict material maps with the rendered image as its only supervision.

The network sees a shaded image (and the G-buffer normals) and predicts per-pixel k_d (RGB), k_s and alpha.
Its prediction is rendered back through ``tp.shade`` and compared with the input image: no material labels are
used, the gradients reach the network through the shading layer. Ground-truth maps are only used to report
how well the materials themselves were recovered.

``--ddp`` runs the same training step under torch.distributed (DistributedDataParallel, gloo, 2 processes on
this machine), each process drawing half of every batch.

    python examples/train_material_cnn.py [--steps 300] [--size 32] [--batch 16] [--ddp]
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time

import torch
import torch.nn.functional as F
from torch import nn

import torchphong as tp
from torchphong.synthetic import sphere_gbuffer


class MaterialNet(nn.Module):
    """Image (3) + normals (3) -> k_d (3, in 0..1), k_s (1, in 0..1), alpha (1, in 1..201)."""

    def __init__(self, width: int = 32) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(6, width, 3, padding=1), nn.SiLU(),
            nn.Conv2d(width, width, 3, padding=2, dilation=2), nn.SiLU(),
            nn.Conv2d(width, width, 3, padding=4, dilation=4), nn.SiLU(),
            nn.Conv2d(width, width, 3, padding=1), nn.SiLU(),
            nn.Conv2d(width, 5, 1),
        )

    def forward(self, image: torch.Tensor, normal: torch.Tensor) -> tp.Material:
        out = self.body(torch.cat([image, normal], 1))
        kd = torch.sigmoid(out[:, 0:3])
        ks = torch.sigmoid(out[:, 3:4])
        alpha = 1.0 + 200.0 * torch.sigmoid(out[:, 4:5])
        return tp.Material(0.0, kd, ks, alpha)


def scene(size: int):
    g = sphere_gbuffer(size, size, centers=((0.0, 0.0, -2.6),), radii=(1.0,))
    dirs = torch.tensor([[[1.0, 1.0, 1.0], [-1.0, 0.4, 1.0], [0.2, -1.0, 0.8]]])
    lights = tp.Lights.directional(dirs, torch.tensor([[[0.8, 0.8, 0.8], [0.4, 0.4, 0.5], [0.3, 0.3, 0.3]]]),
                                   torch.ones(1, 3, 3))
    return g, lights


def sample_materials(batch: int, size: int, generator: torch.Generator) -> tp.Material:
    """Smooth random k_d textures, one k_s and alpha per image."""
    low = torch.rand(batch, 3, 4, 4, generator=generator)
    kd = 0.15 + 0.7 * F.interpolate(low, size=(size, size), mode="bilinear", align_corners=False)
    ks = (0.1 + 0.7 * torch.rand(batch, 1, 1, 1, generator=generator)).expand(batch, 1, size, size)
    alpha = torch.exp(math.log(5) + (math.log(100) - math.log(5)) * torch.rand(batch, 1, 1, 1, generator=generator))
    return tp.Material(0.0, kd, ks, alpha.expand(batch, 1, size, size))


def train(args, rank: int = 0, world: int = 1) -> dict:
    torch.manual_seed(0)  # the same initial weights in every process (DDP also broadcasts them)
    g, lights = scene(args.size)
    camera = torch.zeros(1, 3)
    net = MaterialNet()
    model: nn.Module = net
    if world > 1:
        model = nn.parallel.DistributedDataParallel(net)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    generator = torch.Generator().manual_seed(1234)
    mask = g.mask
    losses, t0 = [], time.perf_counter()
    local = args.batch // world
    for step in range(args.steps):
        truth = sample_materials(args.batch, args.size, generator)  # every process draws the whole batch ...
        part = slice(rank * local, (rank + 1) * local)  # ... and keeps its share
        truth = truth.apply(lambda t, part=part: t[part])
        with torch.no_grad():
            image = tp.shade(g.normal, g.position, camera, lights, truth, mask=mask)
        predicted = model(image, g.normal.expand(local, -1, -1, -1))
        rendered = tp.shade(g.normal, g.position, camera, lights, predicted, mask=mask)
        loss = ((rendered - image) ** 2 * mask).sum() / (mask.sum() * 3 * local)
        opt.zero_grad()
        loss.backward()  # DDP averages the gradients over the processes here
        opt.step()
        value = loss.detach().clone()
        if world > 1:
            torch.distributed.all_reduce(value)
            value /= world
        losses.append(float(value))
        if rank == 0 and (step % 50 == 0 or step == args.steps - 1):
            print(f"step {step:4d}  image loss {losses[-1]:.3e}  ({time.perf_counter() - t0:.1f} s)", flush=True)
    seconds = time.perf_counter() - t0
    # Material recovery on a fresh batch (lit pixels only; k_d is not observable in shadow).
    truth = sample_materials(8, args.size, torch.Generator().manual_seed(99))
    with torch.no_grad():
        image = tp.shade(g.normal, g.position, camera, lights, truth, mask=mask)
        pred = net(image, g.normal.expand(8, -1, -1, -1))
        lit = mask & (tp.shade_terms(g.normal, g.position, camera, lights, tp.Material(0.0, 1.0, 0.0, 1.0))
                      .diffuse.amax(1, keepdim=True) > 0.05)
        kd_err = float((pred.diffuse - truth.diffuse).abs()[lit.expand(8, 3, -1, -1)].mean())
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    return {"first": first, "last": last, "ratio": first / last, "seconds": seconds, "kd_error": kd_err}


def _ddp_worker(rank: int, world: int, init_file: str, args) -> None:
    torch.set_num_threads(1)
    torch.distributed.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        out = train(args, rank, world)
        if rank == 0:
            report(out, world)
    finally:
        torch.distributed.destroy_process_group()


def report(out: dict, world: int) -> None:
    print(f"{world} process(es): loss {out['first']:.3e} (first 10 steps) -> {out['last']:.3e} (last 10): "
          f"{out['ratio']:.1f}x lower in {out['seconds']:.1f} s; mean |k_d error| on lit pixels {out['kd_error']:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--ddp", action="store_true", help="2 processes, DDP with the gloo backend")
    args = parser.parse_args()
    if args.ddp:
        with tempfile.TemporaryDirectory() as tmp:
            torch.multiprocessing.spawn(_ddp_worker, args=(2, os.path.join(tmp, "init"), args), nprocs=2)
    else:
        report(train(args), 1)


if __name__ == "__main__":
    main()
