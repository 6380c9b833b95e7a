r"""Standard errors and identifiability of a material fit, from the Gauss-Newton approximation at the solution.

With residuals :math:`r` (fitted values minus observations, linear radiance or sRGB as fitted) and their Jacobian
:math:`J` with respect to the fitted constants in their natural units (:math:`k` and :math:`\alpha` themselves, not
the softplus / log parameters the optimiser moves), the covariance is :math:`s^2 (J^T J)^{-1}` with the residual
variance :math:`s^2 = \mathrm{RSS} / (n - p)`, as :func:`scipy.optimize.curve_fit` computes it, counted over the
observations that carry information: :math:`n` is the observed values (pixel and channel) whose row of :math:`J`
is not all zero, so that a background or never-lit pixel, whose prediction no parameter moves, adds no degree of
freedom (and its residual, which only says how well the background was matched, no RSS); :math:`p` is the
parameters whose column of :math:`J` is not all zero (a group without fitted pixels takes no degree of freedom).

:func:`torchphong.shade` is pixel-wise: a pixel's colour depends on the material of that pixel only. So the
Jacobian is computed with autograd over per-pixel material maps (three backward passes, one per colour channel),
and :math:`J^T J` is the sum over each group's pixels of small outer products: one block per group (batched for
``groups="pixel"``), or one matrix of every row when a ``shared`` quantity couples the groups of a material-id fit.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import torch
from kornia.color import linear_rgb_to_rgb
from torch import Tensor

from ..material import Material
from .groups import Grouping

__all__ = ["gauss_newton_uncertainty", "NOISE_FLOOR", "RELATIVE_TOLERANCE", "CONDITION_LIMIT"]

QUANTITIES = ("ambient", "diffuse", "specular", "shininess")
# Data without measurable noise are judged as an 8-bit image would be: its quantisation noise, one step / sqrt(12).
NOISE_FLOOR = 1.0 / 255.0 / math.sqrt(12.0)
# A value is determined when its standard error is at most 2.5% of it: 4 sigma then stay within 10%.
RELATIVE_TOLERANCE = 0.025
# Directions of the scale-normalised J^T J whose eigenvalue is below this fraction of the largest are not
# determined by the images (a flat valley of the loss), whatever the noise.
CONDITION_LIMIT = 1e-9


def _channels(q: str) -> int:
    return 1 if q == "shininess" else 3


def _invert(h: Tensor) -> tuple[Tensor, Tensor]:
    """Batched ``(B, k, k)`` information matrices -> the diagonal of their pseudo-inverse ``(B, k)`` and ``(B, k)``
    bool, the parameters that take part in a near-singular direction (or are not seen at all).

    The matrix is first scaled to unit diagonal so that the condition test does not depend on the units of the
    parameters (alpha is about 100 times k)."""
    diag = torch.diagonal(h, dim1=-2, dim2=-1)
    unseen = ~(diag > 0)
    d = torch.where(unseen, torch.ones_like(diag), diag).rsqrt()
    hn = h * d[..., :, None] * d[..., None, :]
    hn = torch.where(unseen[..., :, None] | unseen[..., None, :], torch.zeros_like(hn), hn)
    hn = hn + torch.diag_embed(unseen.to(hn.dtype))  # unseen parameters: an isolated unit direction, flagged below
    lam, vec = torch.linalg.eigh(hn)
    weak = lam < CONDITION_LIMIT * lam[..., -1:].clamp_min(1e-300)
    inv = torch.where(weak, torch.zeros_like(lam), 1.0 / lam.clamp_min(1e-300))
    var = (vec ** 2 * inv[..., None, :]).sum(-1) * d ** 2
    # A parameter with a noticeable share of a weak direction is not pinned down.
    flat = ((vec ** 2) * weak[..., None, :].to(vec.dtype)).sum(-1) > 1e-3
    return var, flat | unseen


def gauss_newton_uncertainty(
    render: Callable[[Material], Tensor],
    tables: Mapping[str, Tensor],
    fitted: Sequence[str],
    held: Mapping[str, Tensor],
    grouping: Mapping[str, Grouping],
    main: Grouping,
    target: Tensor,
    weight: Tensor,
    sync: Callable[[Tensor], Tensor],
    srgb: bool = False,
) -> tuple[dict[str, Tensor], dict[str, Tensor], float]:
    r"""Standard errors and "determined" flags of the fitted tables.

    Args:
        render: material -> ``(N, 3, H, W)`` prediction (the fit's render, lights already applied).
        tables: quantity -> ``(G_q, C)`` fitted rows, natural units.
        fitted: the quantities that were fitted (the others are held).
        held: quantity -> held map.
        grouping: quantity -> its :class:`~.groups.Grouping` (global for shared ones).
        main: the main grouping (that of the quantities not shared).
        target, weight: ``(N, 3, H, W)`` observations and ``(N, 1, H, W)`` 0/1 fitted pixels.
        sync: sums a tensor over the processes of a DDP fit.
        srgb: the residuals are of sRGB-encoded values.

    Returns:
        ``(sigma, determined, s2)``: quantity -> ``(G_q, C)`` standard errors (``inf`` where not determined by
        the images at all) and bool flags, and the residual variance :math:`s^2`.
    """
    dtype = torch.float64
    n_obs = target.shape[0]
    fitted = [q for q in QUANTITIES if q in fitted]
    shape = target.shape
    leaves = {}
    for q in fitted:
        leaves[q] = grouping[q].gather(tables[q].to(target.dtype)).expand(n_obs, _channels(q), *shape[2:]) \
            .clone().requires_grad_(True)
    k = {q: leaves[q] if q in leaves else held[q] for q in QUANTITIES}
    with torch.enable_grad():
        prediction = render(Material(k["ambient"], k["diffuse"], k["specular"], k["shininess"]))
        out = linear_rgb_to_rgb(prediction) if srgb else prediction
        goal = linear_rgb_to_rgb(target) if srgb else target
        residual = ((out - goal) * weight).detach().to(dtype)
        # The slots: one column of J per quantity and channel, its derivative per pixel and colour channel.
        slots = [(q, c) for q in fitted for c in range(_channels(q))]
        deriv = torch.zeros(n_obs, len(slots), 3, *shape[2:], dtype=dtype, device=target.device)
        for colour in range(3):
            grads = torch.autograd.grad(out[:, colour].sum(), [leaves[q] for q in fitted], retain_graph=colour < 2,
                                        allow_unused=True)
            by_q = dict(zip(fitted, grads))
            for j, (q, c) in enumerate(slots):
                if by_q[q] is not None:
                    deriv[:, j, colour] = by_q[q][:, c].to(dtype)
    deriv = deriv * weight[:, None].to(dtype)
    # The observations that carry information: some parameter moves their prediction.
    informative = (deriv != 0).any(1)  # (N, 3, H, W)
    rss = float(sync((residual ** 2 * informative).sum()))
    count = float(sync(informative.sum().to(dtype)))
    local = [j for j, (q, _) in enumerate(slots) if grouping[q] is main]
    shared = [j for j, (q, _) in enumerate(slots) if grouping[q] is not main]
    m, s, g = len(local), len(shared), main.size
    whole = Grouping.make("global", main.bg, main.repeat, main.height, main.width)
    # p counts the parameters the data reach (a column of J not all zero): a group without fitted pixels, such
    # as the background of a per-pixel fit, absorbs no residual and takes no degree of freedom.
    info = [sync(grp.reduce((deriv[:, cols] ** 2).sum(2))) for cols, grp in ((local, main), (shared, whole)) if cols]
    params = sum(int((i > 0).sum()) for i in info)
    s2 = rss / (count - params) if count > params else math.inf

    def products(a: list[int], b: list[int], grp: Grouping) -> Tensor:
        """Sum over each group's pixels and colours of deriv[a] * deriv[b]: ``(G, len(a), len(b))``."""
        outer = torch.einsum("nachw,nbchw->nabhw", deriv[:, a], deriv[:, b])
        flat = outer.reshape(n_obs, len(a) * len(b), *shape[2:])
        return sync(grp.reduce(flat)).reshape(-1, len(a), len(b))

    var = torch.zeros(g, m, dtype=dtype, device=target.device)
    flat = torch.zeros(g, m, dtype=torch.bool, device=target.device)
    var_shared = torch.zeros(s, dtype=dtype, device=target.device)
    flat_shared = torch.zeros(s, dtype=torch.bool, device=target.device)
    if m and (not s or main.kind == "pixel"):
        # Independent groups: one small block each, batched. (Per-pixel blocks with shared quantities are
        # taken conditional on the shared values: the exact coupling would be one matrix of every pixel.)
        var, flat = _invert(products(local, local, main))
    if s and (not m or main.kind == "pixel"):
        v, f = _invert(products(shared, shared, whole))
        var_shared, flat_shared = v[0], f[0]
    if m and s and main.kind != "pixel":
        # Shared quantities couple the groups: one matrix over every row (G * m + s, small for material ids).
        aa = products(local, local, main)  # (G, m, m)
        ab = products(local, shared, main)  # (G, m, s)
        bb = products(shared, shared, whole)[0]
        h = torch.zeros(g * m + s, g * m + s, dtype=dtype, device=target.device)
        for row in range(g):
            sl = slice(row * m, (row + 1) * m)
            h[sl, sl] = aa[row]
            h[sl, g * m:] = ab[row]
            h[g * m:, sl] = ab[row].T
        h[g * m:, g * m:] = bb
        v, f = _invert(h[None])
        var, flat = v[0, : g * m].reshape(g, m), f[0, : g * m].reshape(g, m)
        var_shared, flat_shared = v[0, g * m:], f[0, g * m:]

    sigma: dict[str, Tensor] = {}
    determined: dict[str, Tensor] = {}
    judged = max(s2, NOISE_FLOOR ** 2) if math.isfinite(s2) else math.inf
    for q in fitted:
        rows = grouping[q].size
        cols = [(i, j) for i, j in enumerate(local if grouping[q] is main else shared) if slots[j][0] == q]
        source_var, source_flat = (var, flat) if grouping[q] is main else (var_shared[None], flat_shared[None])
        v = torch.stack([source_var[:, i] for i, _ in cols], 1).reshape(rows, -1)
        f = torch.stack([source_flat[:, i] for i, _ in cols], 1).reshape(rows, -1)
        value = tables[q].to(dtype).reshape(rows, -1).abs()
        sd = (v.clamp_min(0) * s2).sqrt() if math.isfinite(s2) else torch.full_like(v, math.inf)
        sd = torch.where(f, torch.full_like(sd, math.inf), sd)
        judged_sd = (v.clamp_min(0) * judged).sqrt()
        determined[q] = ~f & (judged_sd <= RELATIVE_TOLERANCE * value) & torch.isfinite(sd)
        sigma[q] = sd
    return sigma, determined, s2
