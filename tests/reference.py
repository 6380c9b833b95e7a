"""An independent float64 reference: the Phong model written plainly, one pixel and one light at a time.

Nothing here is shared with the package: vectors are numpy arrays, R and H are formed explicitly, the three
lambda forms are computed literally (including the cross product), and every gate is an ``if``.
It is slow by design; tests use it on small images.
"""

from __future__ import annotations

import numpy as np
import torch


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 0 else np.zeros(3)


def _pixel_value(t, b, c, y, x, default=0.0):
    """Read a material/light value that may be a float, a (3,) tensor or a broadcastable 4-D tensor."""
    if t is None:
        return default
    if not isinstance(t, torch.Tensor):
        return float(t)
    a = t.detach().double().numpy()
    if a.ndim == 0:
        return float(a)
    if a.ndim == 1:
        return float(a[c if a.shape[0] > 1 else 0])
    return float(a[b if a.shape[0] > 1 else 0, c if a.shape[1] > 1 else 0,
                   y if a.shape[2] > 1 else 0, x if a.shape[3] > 1 else 0])


def _row(t, b):
    """Batch element b of a (B, ...) tensor that may have B = 1."""
    a = t.detach().double().numpy()
    return a[b if a.shape[0] > 1 else 0]


def reference_shade(normal, position, camera_position, lights, material, *, view_direction=None,
                    ambient_light=None, model="phong", squarings=3, lambda_form="dot", two_sided=False,
                    mask=None, background=None, batch=None, visibility=None):
    """Return a float64 numpy array ``(B, 3, H, W)``; arguments as :func:`torchphong.shade`.

    ``visibility`` ``(B, M, H, W)`` scales light ``m``'s diffuse and specular light, not its ambient.
    """
    batch = batch or max(
        t.shape[0] for t in (normal, position, lights.position, lights.diffuse)
    )
    H, W = normal.shape[2:]
    out = np.zeros((batch, 3, H, W))
    M = lights.position.shape[1]
    vis = None if visibility is None else visibility.detach().double().numpy()
    for b in range(batch):
        lp = _row(lights.position, b)
        ld = _row(lights.diffuse, b)
        ls = _row(lights.specular, b)
        la = _row(lights.ambient, b) if lights.ambient is not None else np.zeros((M, 3))
        latt = _row(lights.attenuation, b) if lights.attenuation is not None else np.tile([1.0, 0, 0], (M, 1))
        lsd = _row(lights.spot_direction, b) if lights.spot_direction is not None else None
        lsc = _row(lights.spot_cos_cutoff, b) if lights.spot_cos_cutoff is not None else None
        lse = _row(lights.spot_exponent, b) if lights.spot_exponent is not None else None
        ia = np.zeros(3)
        if ambient_light is not None:
            ia = ambient_light.detach().double().numpy().reshape(-1, 3)
            ia = ia[b if ia.shape[0] > 1 else 0]
        bg = np.zeros(3)
        if background is not None:
            bg = background.detach().double().numpy().reshape(-1, 3)
            bg = bg[b if bg.shape[0] > 1 else 0]
        for y in range(H):
            for x in range(W):
                if mask is not None:
                    mk = mask.detach().double().numpy()
                    if mk[b if mk.shape[0] > 1 else 0, 0, y, x] == 0:
                        out[b, :, y, x] = bg
                        continue
                N = _unit(_row(normal, b)[:, y, x])
                P = _row(position, b)[:, y, x]
                if view_direction is not None:
                    vd = _row(view_direction, b)
                    V = _unit(vd[:, y, x] if vd.ndim == 3 else vd)
                else:
                    cam = camera_position.detach().double().numpy().reshape(-1, 3)
                    V = _unit(cam[b if cam.shape[0] > 1 else 0] - P)
                if two_sided and np.dot(N, V) < 0:
                    N = -N
                alpha = max(_pixel_value(material.shininess, b, 0, y, x), 0.0)
                for c in range(3):
                    ka = _pixel_value(material.ambient, b, c, y, x)
                    kd = _pixel_value(material.diffuse, b, c, y, x)
                    ks = _pixel_value(material.specular, b, c, y, x)
                    ke = _pixel_value(material.emission, b, c, y, x)
                    light_ambient = 0.0
                    total = 0.0
                    for m in range(M):
                        xyz, w = lp[m, :3], lp[m, 3]
                        if w != 0:
                            Lv = xyz - P
                            d = np.linalg.norm(Lv)
                            f = 1.0 / (latt[m, 0] + latt[m, 1] * d + latt[m, 2] * d * d)
                            L = _unit(Lv)
                            if lsd is not None and np.any(lsd[m] != 0):  # a zero axis: no spot
                                cos = -np.dot(L, _unit(lsd[m]))
                                cutoff = lsc[m] if lsc is not None else -1.0
                                e = lse[m] if lse is not None else 0.0
                                if cos < cutoff:
                                    f = 0.0
                                elif cos > 0:
                                    f *= cos ** e
                                elif e != 0:
                                    f = 0.0
                        else:
                            L = _unit(xyz)
                            f = 1.0
                        light_ambient += f * la[m, c]
                        ndl = np.dot(L, N)
                        diff = max(0.0, ndl)
                        spec = 0.0
                        if ndl > 0:
                            if model == "blinn-phong":
                                Hh = _unit(L + V)
                                dot = np.dot(N, Hh)
                                if dot > 0:
                                    spec = dot ** alpha
                            else:
                                R = 2 * np.dot(L, N) * N - L
                                dot = np.dot(R, V)
                                if dot > 0:
                                    if model == "phong":
                                        spec = dot ** alpha
                                    else:
                                        gamma = 2 ** squarings
                                        beta = alpha / gamma
                                        if lambda_form == "dot":
                                            lam = 1 - np.dot(R, V)
                                        elif lambda_form == "difference":
                                            lam = np.dot(R - V, R - V) / 2
                                        else:
                                            cr = np.cross(R, V)
                                            lam = np.dot(cr, cr) / 2
                                        spec = max(0.0, 1 - beta * lam) ** gamma
                        seen = 1.0 if vis is None else vis[b if vis.shape[0] > 1 else 0, m, y, x]
                        total += f * seen * (kd * diff * ld[m, c] + ks * spec * ls[m, c])
                    out[b, c, y, x] = ke + ka * (ia[c] + light_ambient) + total
    return out
