"""The shading layer deployed inside a model: a small CNN predicts material maps from a photo, then shades them.

``python export/material_net.py OUT.onnx`` exports it as one ONNX graph and checks it in onnxruntime against
torch (the weights are random: this shows the deployment path, not a trained model).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torch import nn

import torchphong as tp

# Graph inputs: the photo, then the shading interface without the material maps (the network predicts them).
INPUTS = ("photo", *(k for k in tp.onnx.INPUT_NAMES if not k.startswith("material_")))


class MaterialNetShading(nn.Module):
    """photo ``(B, 3, H, W)`` -> k_d, k_s, shininess, emission maps -> :class:`torchphong.onnx.ShadingGraph`."""

    def __init__(self, model: str = "blinn-phong") -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(3, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, 16, 3, padding=1),
                                  nn.ReLU(), nn.Conv2d(16, 8, 1))
        self.shading = tp.onnx.ShadingGraph(model)

    def forward(self, photo, normal, position, camera_position, light_position, light_diffuse, light_specular,
                light_ambient, light_attenuation, light_spot_direction, light_spot_cos_cutoff, light_spot_exponent,
                ambient_light, mask):
        h = self.body(photo)
        kd, ks = torch.sigmoid(h[:, 0:3]), torch.sigmoid(h[:, 3:6])
        shininess = 1.0 + 255.0 * torch.sigmoid(h[:, 6:7])  # (B, 1, H, W) in [1, 256]
        emission = 0.05 * torch.sigmoid(h[:, 7:8])          # grey: (B, 1, H, W) broadcasts over RGB
        return self.shading(normal, position, camera_position, light_position, light_diffuse, light_specular,
                            light_ambient, light_attenuation, light_spot_direction, light_spot_cos_cutoff,
                            light_spot_exponent, 0.2 * kd, kd, ks, emission, shininess, ambient_light, mask)


def inputs(batch: int, height: int, width: int, num_lights: int, seed: int = 0) -> dict[str, torch.Tensor]:
    x = tp.onnx.example_inputs(batch, height, width, num_lights, seed=seed)
    photo = torch.rand(batch, 3, height, width, generator=torch.Generator().manual_seed(seed))
    return {"photo": photo, **{k: x[k] for k in INPUTS[1:]}}


def export_and_check(path: str | Path, opset: int = tp.onnx.DEFAULT_OPSET) -> tuple[Path, tp.onnx.ParityReport]:
    torch.manual_seed(0)
    net = MaterialNetShading().eval()
    axes = {k: tp.onnx.DYNAMIC_AXES[k] for k in INPUTS[1:]} | {"photo": {0: "B", 2: "H", 3: "W"},
                                                                 "image": tp.onnx.DYNAMIC_AXES["image"]}
    path = tp.onnx.export_module(net, path, inputs(2, 6, 9, 3), dynamic_axes=axes, opset=opset,
                                 metadata={"torchphong.network": '"MaterialNetShading"',
                                           "torchphong.model": '"blinn-phong"'},
                                 doc_string="A CNN predicting material maps from a photo, then torchphong shading.")
    sets = [inputs(1, 5, 7, 1, seed=1), inputs(3, 16, 12, 8, seed=2)]
    report = tp.onnx.compare(net, path, sets, **tp.onnx.TOLERANCES[torch.float32], model_name="MaterialNetShading",
                             case_names=["random", "random"])
    return path, report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", nargs="?", default=str(Path(__file__).parent / "models" / "material-net.onnx"))
    parser.add_argument("--opset", type=int, default=tp.onnx.DEFAULT_OPSET)
    args = parser.parse_args(argv)
    path, report = export_and_check(args.out, args.opset)
    print(f"wrote {path}\n{report.table()}")
    return 0 if report.passed else 1


if __name__ == "__main__":
    sys.exit(main())
