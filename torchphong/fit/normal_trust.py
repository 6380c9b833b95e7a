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
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .levenberg_marquardt import normal_covariance
from .stereo_problem import Observations

__all__ = ["AMBIGUITY_CHI2", "MISFIT_Z", "SUSPECT_Z", "PixelTrust", "chi2_quantile", "noise_variance"]

MISFIT_Z = 4.0
# A pixel's cost above this many standard deviations of chi^2 sends the global screen's check to every other
# basin it found, not only to those the grid shows as close.
SUSPECT_Z = 3.0
AMBIGUITY_CHI2 = 6.0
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


def noise_variance(cost: Tensor, obs: Observations, noise: float | None) -> float:
    """:math:`\\sigma^2` of one value: ``noise ** 2`` when given, else the robust estimate from ``cost``
    ``(B, H, W)``, at least the rounding level of the data."""
    eps = torch.finfo(obs.target.dtype).eps
    mean_sq = float(obs.sync(((obs.target.double() * obs.weight.double()) ** 2).sum())) / max(obs.count, 1.0)
    # Ten roundings of a typical value: float32 renders sit about there, while a wrong basin of noise-free data
    # can lie only a hundred times above it.
    floor = (10 * eps) ** 2 * mean_sq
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
    sigma = torch.where(solved, torch.rad2deg(torch.sqrt(largest)), math.inf)
    k = obs.k_images
    b = solved.shape[0]
    direction = views.per_image.position[:, 0, :3].double()
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    normal = theta["normal"].double()
    normal = normal / normal.norm(dim=1, keepdim=True).clamp_min(1e-300)
    facing = torch.einsum("bkc,bchw->bkhw", direction.unflatten(0, (b, k)), normal)
    in_loss = obs.sync((obs.weight.double().unflatten(0, (b, k))[:, :, 0] * (facing > CLEARLY_LIT)).sum(1))
    trusted = solved & screen_best & ~ambiguous & ~misfit & (sigma <= trust_degrees) & (in_loss >= 4)
    residual = torch.where(solved, torch.sqrt(cost / m.clamp_min(1)), 0.0)
    dtype = obs.target.dtype
    return PixelTrust(trusted[:, None], ambiguous[:, None], misfit[:, None], screen_best[:, None],
                      residual[:, None].to(dtype), sigma[:, None].to(dtype),
                      (m / 3).round().to(torch.int64)[:, None], math.sqrt(variance))
