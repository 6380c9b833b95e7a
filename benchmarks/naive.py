"""The naive baseline: the Phong formula written as a plain chain of torch ops, as a user (or PyTorch3D's
lighting code) would write it. Vectorised over lights with (B, M, 3, H, W) tensors, R and H materialised,
autograd keeps every intermediate. Used only by the benchmarks, as the figure to beat.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def naive_shade(normal, position, camera_position, light_position, light_diffuse, light_specular, light_ambient,
                light_attenuation, ka, kd, ks, shininess, ke, ambient_light, model="phong", squarings=3,
                lambda_form="dot"):
    """All arguments as in tp.shade, lights as plain (B, M, k) tensors (no spot cones), materials 4-D."""
    n = F.normalize(normal, dim=1, eps=1e-8)[:, None]  # (B, 1, 3, H, W)
    p = position[:, None]
    v = F.normalize(camera_position[:, :, None, None] - position, dim=1, eps=1e-8)[:, None]
    xyz = light_position[..., :3, None, None]
    w = light_position[..., 3:4, None, None]
    lvec = xyz - w * p  # (B, M, 3, H, W)
    d = lvec.norm(dim=2, keepdim=True)
    ldir = lvec / d.clamp_min(1e-8)
    att = light_attenuation[..., None, None]
    f = torch.where(w > 0, 1.0 / (att[:, :, 0:1] + att[:, :, 1:2] * d + att[:, :, 2:3] * d * d), torch.ones_like(d))
    ndl = (n * ldir).sum(2, keepdim=True)
    diffuse = ndl.clamp_min(0)
    if model == "blinn-phong":
        h = F.normalize(ldir + v, dim=2, eps=1e-8)
        dot = (n * h).sum(2, keepdim=True)
    else:
        r = 2 * ndl * n - ldir
        dot = (r * v).sum(2, keepdim=True)
    gate = (ndl > 0) & (dot > 0)
    alpha = shininess[:, None]
    if model == "phong-fast":
        gamma = 2**squarings
        if lambda_form == "dot":
            lam = 1 - dot
        elif lambda_form == "difference":
            lam = ((r - v) ** 2).sum(2, keepdim=True) / 2
        else:
            lam = (torch.linalg.cross(r, v.expand_as(r), dim=2) ** 2).sum(2, keepdim=True) / 2
        s = (1 - alpha / gamma * lam).clamp_min(0) ** gamma
    else:
        s = torch.where(gate, dot, torch.ones_like(dot)).clamp_min(1e-12) ** alpha
    s = torch.where(gate, s, torch.zeros_like(s))
    li = lambda t: t[..., None, None]  # noqa: E731
    amb = (f * li(light_ambient)).sum(1)
    dif = (f * diffuse * li(light_diffuse)).sum(1)
    spec = (f * s * li(light_specular)).sum(1)
    return ke + ka * (ambient_light[:, :, None, None] + amb) + kd * dif + ks * spec
