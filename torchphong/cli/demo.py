"""``torchphong demo``: shade a built-in analytic G-buffer (three spheres) and write a PNG."""

from __future__ import annotations

import argparse

import torch

from ..color import save_png
from ..lights import Lights
from ..material import Material
from ..shading import MODELS, shade
from ..synthetic import sphere_gbuffer
from ._output import check_image_memory, check_output_file, size_text, stage

# The image size when --size is not given, (H, W).
DEFAULT_SIZE = (256, 384)
# Measured peak memory: about 280 bytes per pixel (the analytic G-buffer, per-pixel materials, shading and PNG),
# rounded up: the estimate is there to refuse impossible sizes in one line, before allocating.
_BYTES_PER_PIXEL = 400


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="shade a built-in synthetic G-buffer and write a PNG",
                       description=__doc__)
    p.add_argument("--out", default="torchphong-demo.png", help="PNG file to write (default: %(default)s)")
    p.add_argument("--size", type=int, nargs=2, default=DEFAULT_SIZE, metavar=("H", "W"),
                   help=f"image height and width in pixels (default: {DEFAULT_SIZE[0]} {DEFAULT_SIZE[1]})")
    p.add_argument("--model", choices=MODELS, default="phong", help="reflection model (default: %(default)s)")
    p.add_argument("--exposure", type=float, default=1.0,
                   help="multiplies the linear image before sRGB encoding (default: %(default)s)")
    p.set_defaults(run=run)


def demo_inputs(height: int, width: int):
    """The demo's G-buffer, lights and per-pixel materials (also used by the tests)."""
    g = sphere_gbuffer(height, width, centers=((-1.25, 0.0, -4.0), (1.25, 0.0, -4.0), (0.0, -101.0, -4.0)),
                       radii=(1.0, 1.0, 100.0))
    lights = Lights.cat([
        Lights.point(torch.tensor([[[2.0, 3.0, -1.0]]]), torch.tensor([[[1.0, 0.9, 0.8]]]),
                     torch.tensor([[[1.0, 1.0, 1.0]]])),
        Lights.directional(torch.tensor([[[-1.0, 1.0, 1.0]]]), torch.tensor([[[0.2, 0.25, 0.4]]]),
                           torch.tensor([[[0.3, 0.3, 0.4]]])),
        Lights.spot(torch.tensor([[[0.0, 4.0, -4.0]]]), torch.tensor([[[0.0, -1.0, 0.0]]]), 25.0, 4.0,
                    torch.tensor([[[0.6, 0.5, 0.2]]]), torch.tensor([[[0.5, 0.5, 0.5]]])),
    ])
    # Per-pixel material maps from the sphere index: shiny red, matte blue, grey ground.
    table = torch.tensor([[0.8, 0.1, 0.1], [0.1, 0.3, 0.8], [0.5, 0.5, 0.5]])
    spec = torch.tensor([0.9, 0.05, 0.1])
    shin = torch.tensor([80.0, 4.0, 10.0])
    ident = g.material_id.clamp_min(0)[:, 0]
    material = Material(ambient=0.15, diffuse=table[ident].permute(0, 3, 1, 2),
                        specular=spec[ident][:, None], shininess=shin[ident][:, None])
    return g, lights, material


def run(args: argparse.Namespace) -> int:
    h, w = args.size
    if h <= 0 or w <= 0:
        raise ValueError(f"--size: expected positive H W, got {h} {w}")
    out = check_output_file(args.out, "--out")
    check_image_memory(h, w, 1, _BYTES_PER_PIXEL, what="image")
    with stage("G-buffer") as gbuffer:
        g, lights, material = demo_inputs(h, w)
        gbuffer.step()
    with stage("shading") as shading:
        image = shade(g.normal, g.position, torch.zeros(3), lights, material, mask=g.mask, model=args.model,
                      ambient_light=torch.tensor([0.1, 0.1, 0.12]), background=torch.tensor([0.02, 0.02, 0.03]))
        shading.step()
    path = save_png(image, out, exposure=args.exposure)
    print(f"wrote {path}: {size_text(h, w)}, {args.model}, G-buffer {1e3 * gbuffer.seconds:.1f} ms, "
          f"shading {1e3 * shading.seconds:.1f} ms")
    return 0
