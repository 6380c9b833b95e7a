"""Device and dtype fixtures, tolerances keyed by dtype, and random scene builders shared by the tests."""

from __future__ import annotations

import pytest
import torch

import torchphong as tp

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])

# Tolerances of torchphong against the float64 reference, by the dtype the shading ran in: a few times the
# largest error measured over the reference tests (3 seeds, every model and lambda form, shininess up to 64):
# float64 7.4e-15 relative and 1.6e-15 absolute, float32 1.6e-6 relative and 7.1e-7 absolute.
# float16 and bfloat16 are computed in float32 and compared bit-exactly with that path, so need no entry.
TOLERANCES = {
    torch.float64: {"rtol": 3e-14, "atol": 1e-14},
    torch.float32: {"rtol": 8e-6, "atol": 3e-6},
}
# Gradients of two float64 paths that sum the same terms in another order (the compiled path against the
# eager one, tiles against one pass): 5.5e-12 relative measured, where a power amplifies rounding by alpha.
GRAD_TOLERANCES = {
    torch.float64: {"rtol": 5e-11, "atol": 1e-12},
    torch.float32: {"rtol": 1e-4, "atol": 1e-5},
}


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64], ids=["float32", "float64"])
def dtype(request) -> torch.dtype:
    return request.param


def tol(dtype: torch.dtype) -> dict[str, float]:
    return TOLERANCES[dtype]


def grad_tol(dtype: torch.dtype) -> dict[str, float]:
    return GRAD_TOLERANCES[dtype]


def random_gbuffer(b, h, w, *, device="cpu", dtype=torch.float64, seed=0, zero_normals=0):
    """Normals facing +z on average (any length), positions in [-1, 1]^2 x [-0.5, 0.5]."""
    g = torch.Generator().manual_seed(seed)
    normal = torch.randn(b, 3, h, w, generator=g, dtype=torch.float64)
    normal[:, 2] = normal[:, 2].abs() + 0.3
    normal = normal * (0.5 + torch.rand(b, 1, h, w, generator=g, dtype=torch.float64))
    if zero_normals:
        normal.view(b, 3, -1)[:, :, :zero_normals] = 0
    position = torch.rand(b, 3, h, w, generator=g, dtype=torch.float64) * 2 - 1
    position[:, 2] *= 0.5
    return normal.to(device, dtype), position.to(device, dtype)


def random_lights(b, m, *, kinds=("point", "directional", "spot"), device="cpu", dtype=torch.float64, seed=1,
                  attenuation=True, ambient=True):
    """A mixed light set: kinds cycle over ``kinds``; spots point roughly at the origin."""
    g = torch.Generator().manual_seed(seed)

    def r(*shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    xyz = torch.randn(b, m, 3, generator=g, dtype=torch.float64)
    xyz[..., 2] = xyz[..., 2].abs() + 1.0
    xyz = xyz * 2.5
    kind = [kinds[i % len(kinds)] for i in range(m)]
    w = torch.tensor([0.0 if k == "directional" else 1.0 for k in kind], dtype=torch.float64)
    position = torch.cat([xyz, w.expand(b, m)[..., None]], -1)
    spot_dir = -xyz + 0.3 * torch.randn(b, m, 3, generator=g, dtype=torch.float64)
    is_spot = torch.tensor([k == "spot" for k in kind])
    cutoff = torch.where(is_spot, torch.cos(torch.deg2rad(20 + 50 * r(b, m))), torch.full((b, m), -1.0))
    exponent = torch.where(is_spot, 4 * r(b, m), torch.zeros(b, m))
    lights = tp.Lights(
        position=position,
        diffuse=0.2 + r(b, m, 3),
        specular=0.2 + r(b, m, 3),
        ambient=0.2 * r(b, m, 3) if ambient else None,
        attenuation=torch.cat([1 + r(b, m, 1), 0.2 * r(b, m, 1), 0.05 * r(b, m, 1)], -1) if attenuation else None,
        spot_direction=spot_dir if "spot" in kinds else None,
        spot_cos_cutoff=cutoff if "spot" in kinds else None,
        spot_exponent=exponent if "spot" in kinds else None,
    )
    return lights.to(device=device, dtype=dtype)


def random_material(b, h, w, *, per_pixel=True, device="cpu", dtype=torch.float64, seed=2, max_shininess=64.0):
    g = torch.Generator().manual_seed(seed)
    sh = (b, 3, h, w) if per_pixel else (b, 3, 1, 1)
    sh1 = (b, 1, h, w) if per_pixel else (b, 1, 1, 1)

    def r(shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64).to(device, dtype)

    return tp.Material(0.3 * r(sh), r(sh), r(sh), 1 + max_shininess * r(sh1), emission=0.05 * r(sh))
