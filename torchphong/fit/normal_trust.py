r"""How far each pixel of :func:`~torchphong.fit.recover_normals` can be trusted: the noise level, each pixel's
residual against it, whether another direction fits about as well, and the normal's angular uncertainty.

With :math:`m_p` values observed at pixel ``p`` (3 per lit observation) and 5 unknowns (2 for the normal, 3 for
``k_d``), a pixel the model explains leaves a cost of about :math:`\sigma^2 \chi^2_{\nu}`, :math:`\nu = m_p - 5`.
:math:`\sigma^2` is given by the caller or estimated robustly: the median over the pixels of the cost over its
median under :math:`\chi^2_{\nu}` (Wilson-Hilferty), so that the pixels the model cannot explain do not inflate
it; it is floored at the rounding level of the data's dtype.

- *misfit*: the cost exceeds the :math:`\chi^2_{\nu}` quantile of :data:`MISFIT_Z` standard deviations (a tail of
  about 3e-5): light the model does not send (cast shadows, interreflections, another material).
- *ambiguous*: a direction more than the separation away, polished, fits within :data:`AMBIGUITY_CHI2`
  :math:`\sigma^2` of the answer (the 95 % region of 2 degrees of freedom): the data cannot tell them apart.
- *screen best*: the answer is no worse than the best direction of the global screen (to that tolerance).
- *trusted*: screen best, not ambiguous, not misfit, the angle sigma within the caller's limit, and at least 4
  observations in the loss clearly lit by the answer (:data:`CLEARLY_LIT`): with 3, or a 4th at grazing light,
  noise can slide the normal along the edge of an attached shadow, where the model has a kink and the sigma of
  the linearised model does not hold.
- *angle sigma*: from the pixel's Gauss-Newton block, :math:`\sigma^2 (J^T J)^{-1}`, the largest standard
  deviation of the normal's turn, in degrees.
- *profile sigma*: the same read off the cost itself. On the ellipses of Mahalanobis radius
  :data:`PROFILE_RINGS` that the Gauss-Newton covariance draws about the answer, the lowest cost (``k_d`` solved
  at each point) rises by :math:`m^2` variances where the model is linear, and by less along a long, curved
  valley (lights close together), whose far end the linearised sigma cannot see. The radius :math:`m^*` at which
  the lowest rise reaches 9 variances, times :math:`\sigma_\angle / 3`, is the profile sigma (see
  :func:`profile_sigma`). *Trusted* asks both sigmas to be within the caller's limit.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .._safe_math import safe_normalize
from .levenberg_marquardt import PixelModel, normal_covariance, tangents
from .pixel_strip import Strip
from .stereo_problem import Observations

__all__ = ["AMBIGUITY_CHI2", "MISFIT_Z", "SUSPECT_Z", "PixelTrust", "chi2_quantile", "noise_variance"]

MISFIT_Z = 4.0
# A pixel's cost above this many standard deviations of chi^2 sends the global screen's check to every other
# basin it found, not only to those the grid shows as close.
SUSPECT_Z = 3.0
AMBIGUITY_CHI2 = 6.0
# The profile's ellipses, in Mahalanobis radii of the Gauss-Newton covariance, and the points on each (then
# refined about the lowest); no point turned more than _PROFILE_MOST_DEGREES.
PROFILE_RINGS = (3.0, 6.0)
_PROFILE_MOST_DEGREES = 30.0
_PROFILE_AZIMUTHS = 24
_PROFILE_REFINE = 4
_PROFILE_VALUES = 1 << 20
# N . L above this (about 3 degrees from grazing) counts as clearly lit.
CLEARLY_LIT = 0.05


class PixelTrust(NamedTuple):
    """The per-pixel report, each ``(B, 1, H, W)``; ``noise`` the standard deviation of one observed value."""

    trusted: Tensor
    ambiguous: Tensor
    misfit: Tensor
    screen_best: Tensor
    residual: Tensor
    angle_sigma: Tensor
    profile_sigma: Tensor
    observations: Tensor
    noise: float


def chi2_quantile(dof: Tensor, z: float) -> Tensor:
    """The Wilson-Hilferty approximation of the quantile ``z`` standard deviations up of :math:`\\chi^2_{dof}`.

    Example:
        >>> round(float(chi2_quantile(torch.tensor(10.0), 1.6449)), 2)  # the 95 % quantile of chi^2_10: 18.31
        18.29
    """
    c = 2.0 / (9.0 * dof)
    return dof * (1 - c + z * torch.sqrt(c)) ** 3


def values_per_pixel(obs: Observations) -> Tensor:
    """``(B, H, W)`` float64: how many values each pixel's cost sums (3 per observation in the loss)."""
    k = obs.k_images
    b = obs.target.shape[0] // k
    return obs.sync(obs.weight.double().unflatten(0, (b, k)).sum((1, 2)) * 3)


def noise_variance(cost: Tensor, obs: Observations, noise: float | None, roundings: float = 100.0) -> float:
    """:math:`\\sigma^2` of one value: ``noise ** 2`` when given, else the robust estimate from ``cost``
    ``(B, H, W)``; at least the square of ``roundings`` roundings of a typical value.

    The report's floor, 100 roundings, is where float32 renders of the model sit when fitted in float64 (sharp
    highlights raise the rounding many times): below it, noise-free pixels would be called misfit. The search
    asks with 10 (:func:`~.normal_recovery.recover_normals`' restarts), so that a wrong basin of noise-free data
    whose cost lies only a hundred times above the rounding is still restarted.
    """
    eps = torch.finfo(obs.target.dtype).eps
    mean_sq = float(obs.sync(((obs.target.double() * obs.weight.double()) ** 2).sum())) / max(obs.count, 1.0)
    floor = (roundings * eps) ** 2 * mean_sq
    if noise is not None:
        return max(noise ** 2, floor)
    dof = values_per_pixel(obs) - 5
    use = obs.pixels[:, 0] & (dof >= 1)
    if not bool(use.any()):
        return floor
    nu = dof[use]
    ratio = cost[use] / (nu * (1 - 2 / (9 * nu)) ** 3)
    return max(float(ratio.median()), floor)


def pixel_trust(obs: Observations, views, theta: dict[str, Tensor], cost: Tensor, grid_best: Tensor,
                far_cost: Tensor, polished: Tensor, variance: float, trust_degrees: float) -> PixelTrust:
    """The report of the pixels at their final ``cost`` ``(B, H, W)`` (normal and ``k_d`` in ``theta``), given the
    global screen's best cost ``grid_best`` and the polished far direction's ``far_cost`` where ``polished``."""
    solved = obs.pixels[:, 0]
    m = values_per_pixel(obs)
    dof = (m - 5).clamp_min(1)
    tau = AMBIGUITY_CHI2 * variance
    misfit = solved & (cost > variance * chi2_quantile(dof, MISFIT_Z))
    ambiguous = solved & polished & (far_cost <= cost + tau)
    screen_best = solved & (cost <= grid_best + tau) & (cost <= far_cost + tau)
    covariance = normal_covariance(views, obs, theta) * variance  # (B, H, W, 2, 2), radians squared
    largest = torch.linalg.eigvalsh(covariance)[..., -1].clamp_min(0)
    gauss_newton = torch.sqrt(largest)
    sigma = torch.where(solved, torch.rad2deg(gauss_newton), math.inf)
    profile = torch.where(solved, torch.rad2deg(profile_sigma(obs, views, theta, cost, covariance, variance)),
                          math.inf)
    k = obs.k_images
    b = solved.shape[0]
    direction = views.per_image.position[:, 0, :3].double()
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    normal = theta["normal"].double()
    normal = normal / normal.norm(dim=1, keepdim=True).clamp_min(1e-300)
    facing = torch.einsum("bkc,bchw->bkhw", direction.unflatten(0, (b, k)), normal)
    in_loss = obs.sync((obs.weight.double().unflatten(0, (b, k))[:, :, 0] * (facing > CLEARLY_LIT)).sum(1))
    trusted = solved & screen_best & ~ambiguous & ~misfit & (sigma <= trust_degrees) & (profile <= trust_degrees)
    trusted = trusted & (in_loss >= 4)
    residual = torch.where(solved, torch.sqrt(cost / m.clamp_min(1)), 0.0)
    dtype = obs.target.dtype
    return PixelTrust(trusted[:, None], ambiguous[:, None], misfit[:, None], screen_best[:, None],
                      residual[:, None].to(dtype), sigma[:, None].to(dtype), profile[:, None].to(dtype),
                      (m / 3).round().to(torch.int64)[:, None], math.sqrt(variance))


def profile_sigma(obs: Observations, views, theta: dict[str, Tensor], cost: Tensor, covariance: Tensor,
                  variance: float, chunk_values: int = _PROFILE_VALUES) -> Tensor:
    r"""The angle sigma ``(B, H, W)`` in radians that the cost's rise about each solved pixel's normal implies (0
    where not solved), given its Gauss-Newton ``covariance`` ``(B, H, W, 2, 2)`` (radians squared, in the
    tangent frame of :func:`~.levenberg_marquardt.tangents`).

    On the ellipse of Mahalanobis radius :math:`m` (``PROFILE_RINGS``: 3 and 6) the covariance draws about the
    normal, the lowest cost over ``_PROFILE_AZIMUTHS`` points, refined about the lowest by halving steps, ``k_s``
    and alpha held and ``k_d`` solved, rises by :math:`m^2` noise variances where the model is linear. The
    profile finds the radius :math:`m^*` at which the rise reaches 9 variances (the linear model's at 3): by
    proportion on the first ellipse where it is reached there, by interpolating :math:`\sqrt{\text{rise}}`
    between the ellipses, the last radius where it is not reached (a lower bound: the profile sees no farther);
    the sigma is :math:`\sigma_{\max} m^* / 3`, the Gauss-Newton one where the model is linear, larger along a
    long valley (up to twice it), infinite where a point on the last ellipse fits as well as the answer. A rise
    that levels off beyond 9 variances (a highlight fading) does not count. Ellipses rather than circles: across
    a narrow valley the points lie as close as its width. Pixels are taken in chunks of at most ``chunk_values``
    rendered values per term and channel.
    """
    solved = obs.pixels[:, 0]
    out = torch.zeros_like(cost)
    batch, height, width = solved.shape
    per_pixel = batch * obs.k_images * _PROFILE_AZIMUTHS
    chunk = max(1, chunk_values // per_pixel)
    # Chunks of the flat pixel index, the same for every view (so that a sync'd count is the same everywhere).
    for start in range(0, height * width, chunk):
        part = torch.zeros(height * width, dtype=torch.bool, device=solved.device)
        part[start:start + chunk] = True
        chosen = solved & part.view(1, height, width)
        if bool(obs.sync(chosen.any().to(torch.int64))):
            out = _profile_part(obs, views, theta, cost, covariance, variance, chosen, out)
    return out


def _profile_part(obs: Observations, views, theta: dict[str, Tensor], cost: Tensor, covariance: Tensor,
                  variance: float, chosen: Tensor, out: Tensor) -> Tensor:
    """:func:`profile_sigma` of the ``chosen`` pixels ``(B, H, W)``, written over ``out``."""
    strip = Strip.of(chosen)
    p_views, p_obs = strip.problem(views, obs)
    centre = strip.pack(safe_normalize(theta["normal"].double(), dim=1))  # (B, 3, 1, P)
    t1, t2 = tangents(centre)
    own = strip.pack(cost[:, None])[:, :1]  # (B, 1, 1, P)
    values, vectors = torch.linalg.eigh(covariance)  # ascending: the weak turn last
    # Each axis as a (B, 3, 1, P) turn: its unit direction in the tangent frame times its standard deviation.
    lengths, axes = [], []
    for j in (1, 0):
        u = strip.pack(vectors[..., 0, j][:, None])
        v = strip.pack(vectors[..., 1, j][:, None])
        lengths.append(strip.pack(values[..., j].clamp_min(0).sqrt()[:, None]))  # (B, 1, 1, P)
        axes.append(lengths[-1] * (u * t1 + v * t2))
    weak, strong = axes
    sigma_max = lengths[0]
    models = {c: PixelModel(p_views, p_obs, theta, c, strip.real[:, None].repeat(1, 1, c))
              for c in (_PROFILE_AZIMUTHS, 2)}

    def ellipse_cost(m: float, phi: Tensor) -> Tensor:
        # phi (B, C, 1, P), C one of the models' column counts -> cost (B, C, 1, P) of the ellipse's points.
        a = phi[:, None]
        turn = m * (torch.cos(a) * weak[:, :, None] + torch.sin(a) * strong[:, :, None])  # (B, 3, C, 1, P)
        angle = turn.norm(dim=1, keepdim=True).clamp(1e-300, math.radians(_PROFILE_MOST_DEGREES))
        points = torch.cos(angle) * centre[:, :, None] + torch.sin(angle) * safe_normalize(turn, dim=1)
        _, cost_, _ = models[phi.shape[1]](points.permute(0, 1, 3, 2, 4).flatten(3))
        return cost_.unflatten(-1, (phi.shape[1], -1))[:, 0, :, None]

    step = 2 * math.pi / _PROFILE_AZIMUTHS
    azimuths = torch.arange(_PROFILE_AZIMUTHS, dtype=torch.float64, device=cost.device) * step
    rises = []
    for m in PROFILE_RINGS:
        phi = azimuths.view(1, -1, 1, 1).expand(own.shape[0], -1, 1, own.shape[-1])
        low, index = ellipse_cost(m, phi).min(1, keepdim=True)
        best = phi.gather(1, index)
        for k in range(_PROFILE_REFINE):
            # The lowest of the best and its neighbours half a step to each side, the step halved each time.
            delta = step / 2 ** (k + 1)
            tries = torch.cat([best - delta, best + delta], 1)
            near_low, near_index = ellipse_cost(m, tries).min(1, keepdim=True)
            better = near_low < low
            best = torch.where(better, tries.gather(1, near_index), best)
            low = torch.where(better, near_low, low)
        rises.append(((low - own) / variance).clamp_min(0).sqrt())
    sigma = sigma_max * _crossing(rises) / PROFILE_RINGS[0]
    return strip.unpack(sigma, out[:, None])[:, 0]


def _crossing(roots: list[Tensor]) -> Tensor:
    """Where the square root of the rise reaches ``PROFILE_RINGS[0]`` (the rise of a linear model on the first
    ellipse), in Mahalanobis radii, from its values ``roots`` on the ellipses: on the first where it is
    already there or beyond (proportionally nearer), between two by linear interpolation, past the last by
    proportion (infinite where the rise on the last is 0: a point there fits as well as the answer)."""
    rings, target = PROFILE_RINGS, PROFILE_RINGS[0]
    first = roots[0]
    found = torch.where(first >= target, rings[0] * target / first.clamp_min(1e-300), math.nan)
    for (m0, r0), (m1, r1) in zip(zip(rings, roots), zip(rings[1:], roots[1:])):
        between = torch.isnan(found) & (r1 >= target)
        crossing = m0 + (m1 - m0) * (target - r0) / (r1 - r0).clamp_min(1e-300)
        found = torch.where(between, crossing, found)
    last = torch.where(roots[-1] > 0, rings[-1], math.inf)
    return torch.where(torch.isnan(found), last, found)
