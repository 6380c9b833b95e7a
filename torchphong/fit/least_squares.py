r"""The closed-form start of a fit: non-negative least squares for the linear constants, a 1-D search for alpha.

For a fixed shininess the shaded image is linear in the constants,
:math:`I = k_a A + k_d D + k_s S(\alpha)` per channel, where ``A``, ``D`` and ``S`` are the terms of
:func:`torchphong.shade_terms` for a unit material. So for every candidate alpha the best constants are a
small non-negative least-squares problem per group and channel (at most 3 unknowns, solved exactly by trying
every support), and alpha itself is found by a log-spaced grid and a golden-section search on the residual.
This is variable projection: the search sees the residual already minimised over the linear constants.

All sums are accumulated in float64: the normal equations square the condition number of the problem.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from .groups import Grouping

__all__ = ["nnls_small", "solve_constants", "search_alpha"]

Sync = Callable[[Tensor], Tensor]


def _no_sync(t: Tensor) -> Tensor:
    return t


def nnls_small(gram: Tensor, rhs: Tensor) -> Tensor:
    r"""Exact non-negative least squares for many tiny systems.

    Minimises :math:`x^T G x - 2 b^T x` over :math:`x \ge 0` for each system by solving the unconstrained
    problem on every support (``2^k - 1`` of them, ``k <= 4``) and keeping the best feasible one: the optimum
    is the unconstrained optimum on its own support, and every candidate kept is feasible.

    Args:
        gram: ``(..., k, k)`` symmetric positive semi-definite :math:`G`.
        rhs: ``(..., k)`` :math:`b`.

    Returns:
        ``(..., k)`` the solution, >= 0; 0 for a column that never appears (zero row of ``G``).

    Example:
        >>> g = torch.tensor([[2.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
        >>> x = nnls_small(g, torch.tensor([2.0, -1.0], dtype=torch.float64))  # unconstrained: (1, -1)
        >>> [round(v, 9) for v in x.tolist()]
        [1.0, 0.0]
    """
    k = rhs.shape[-1]
    if k > 4:
        raise ValueError(f"rhs: expected at most 4 unknowns, got {k}")
    diag = torch.diagonal(gram, dim1=-2, dim2=-1)
    # A ridge relative to the largest diagonal entry: it makes collinear or absent columns solvable and moves
    # well-posed solutions by about 1e-12 relative.
    ridge = 1e-12 * diag.amax(-1, keepdim=True) + torch.finfo(gram.dtype).tiny
    best_x = torch.zeros_like(rhs)
    best_f = torch.zeros_like(rhs[..., 0])
    for support in range(1, 1 << k):
        idx = [i for i in range(k) if support >> i & 1]
        sub = gram[..., idx, :][..., :, idx] + torch.diag_embed(ridge.expand(*ridge.shape[:-1], len(idx)))
        x_s = _solve_small(sub, rhs[..., idx])
        f = -(rhs[..., idx] * x_s).sum(-1)  # the objective at the unconstrained optimum of this support
        better = (x_s >= 0).all(-1) & (f < best_f)
        x = torch.zeros_like(rhs)
        x[..., idx] = x_s
        best_x = torch.where(better[..., None], x, best_x)
        best_f = torch.where(better, f, best_f)
    return best_x


def _solve_small(a: Tensor, b: Tensor) -> Tensor:
    """``a x = b`` for batches of 1x1 .. 3x3 systems by Cramer's rule, elementwise: far faster than a batched
    LU for tens of thousands of tiny systems. A singular system (only all-zero ones reach here, the others
    carry a ridge) gives 0."""
    k = b.shape[-1]
    if k > 3:
        return torch.linalg.solve(a, b)
    if k == 1:
        det = a[..., 0, 0]
        return torch.where((det != 0)[..., None], b / torch.where(det != 0, det, 1.0)[..., None], 0.0)
    cols = [a[..., :, j] for j in range(k)]

    def det_of(c: list[Tensor]) -> Tensor:
        if k == 2:
            return c[0][..., 0] * c[1][..., 1] - c[1][..., 0] * c[0][..., 1]
        return (c[0][..., 0] * (c[1][..., 1] * c[2][..., 2] - c[2][..., 1] * c[1][..., 2])
                - c[1][..., 0] * (c[0][..., 1] * c[2][..., 2] - c[2][..., 1] * c[0][..., 2])
                + c[2][..., 0] * (c[0][..., 1] * c[1][..., 2] - c[1][..., 1] * c[0][..., 2]))

    det = det_of(cols)
    safe = torch.where(det != 0, det, 1.0)
    out = [det_of([b if i == j else cols[i] for i in range(k)]) / safe for j in range(k)]
    return torch.where((det != 0)[..., None], torch.stack(out, -1), 0.0)


def solve_constants(
    observed: Tensor,
    weight: Tensor,
    bases: dict[str, Tensor],
    groupings: dict[str, Grouping],
    *,
    start: dict[str, Tensor] | None = None,
    sweeps: int = 60,
    sync: Sync = _no_sync,
) -> dict[str, Tensor]:
    """Non-negative least-squares constants for fixed basis images.

    Args:
        observed: ``(N, 3, H, W)`` images (0 where ``weight`` is 0).
        weight: ``(N, 1, H, W)`` 1 on pixels that count, 0 elsewhere.
        bases: name -> ``(N or 1, 3, H, W)`` basis image (the term for a unit constant).
        groupings: name -> how that constant is shared. Constants with the same :class:`Grouping` object are
            solved jointly and exactly; different groupings are alternated (block coordinate descent,
            ``sweeps`` rounds), which converges to the joint optimum of the convex problem.
        start: name -> ``(G, 3)`` starting tables for the alternation.
        sync: sums a tensor over processes (``torch.distributed``); identity for one process.

    Returns:
        name -> ``(G, 3)`` float64 table, >= 0.
    """
    y = observed.double() * weight.double()
    w = weight.double()
    blocks: list[tuple[Grouping, list[str]]] = []
    for name in bases:
        for grouping, names in blocks:
            if grouping is groupings[name]:
                names.append(name)
                break
        else:
            blocks.append((groupings[name], [name]))
    basis = {name: b.double() for name, b in bases.items()}

    def gram(grouping: Grouping, rows: list[str], cols: list[str]) -> Tensor:
        """``(G, 3, len(rows), len(cols))`` per-group sums of basis products."""
        return torch.stack([torch.stack([sync(grouping.reduce(w * basis[r] * basis[c])) for c in cols], -1)
                            for r in rows], -2)

    def rhs_of(grouping: Grouping, rows: list[str], residual: Tensor) -> Tensor:
        return torch.stack([sync(grouping.reduce(residual * basis[r])) for r in rows], -1)

    if len(blocks) == 1:
        grouping, names = blocks[0]
        x = nnls_small(gram(grouping, names, names), rhs_of(grouping, names, y))
        return {n: x[..., i] for i, n in enumerate(names)}

    tables = {name: (start[name].double() if start and name in start else
                     torch.zeros(groupings[name].size, 3, dtype=torch.float64, device=y.device)) for name in bases}
    rounds = sweeps
    parent = _nesting(blocks) if len(blocks) == 2 else None
    if parent is not None:
        # A coarse block (global or per G-buffer) beside a finer one nested in it: eliminate the fine unknowns
        # (Schur complement, exact while no constraint is active), then clip and polish with a few rounds.
        (gc, names_c), (gf, names_f), index = parent
        m_ff, m_fc = gram(gf, names_f, names_f), gram(gf, names_f, names_c)
        m_cc = gram(gf, names_c, names_c)
        b_f, b_c = rhs_of(gf, names_f, y), rhs_of(gf, names_c, y)
        ridge = 1e-12 * torch.diagonal(m_ff, dim1=-2, dim2=-1).amax(-1, keepdim=True) + torch.finfo(y.dtype).tiny
        reg = m_ff + torch.diag_embed(ridge.expand(*ridge.shape[:-1], len(names_f)))
        x = torch.stack([_solve_small(reg, col) for col in torch.cat([m_fc, b_f[..., None]], -1).unbind(-1)], -1)
        schur_rows = m_cc - m_fc.transpose(-1, -2) @ x[..., :-1]
        reduced_rows = b_c - (m_fc.transpose(-1, -2) @ x[..., -1:])[..., 0]
        schur = schur_rows.new_zeros(gc.size, *schur_rows.shape[1:]).index_add_(0, index, schur_rows)
        reduced = reduced_rows.new_zeros(gc.size, *reduced_rows.shape[1:]).index_add_(0, index, reduced_rows)
        g = nnls_small(schur, reduced)  # (Gc, 3, kc)
        for i, n in enumerate(names_c):
            tables[n] = g[..., i]
        fine = nnls_small(m_ff, b_f - (m_fc @ g[index][..., None])[..., 0])
        for i, n in enumerate(names_f):
            tables[n] = fine[..., i]
        rounds = min(sweeps, 1)
    grams = [gram(grouping, names, names) for grouping, names in blocks]
    for _ in range(rounds):
        for (grouping, names), g in zip(blocks, grams):
            residual = y
            for n in bases:
                if n not in names:
                    residual = residual - w * groupings[n].gather(tables[n]) * basis[n]
            x = nnls_small(g, rhs_of(grouping, names, residual))
            for i, n in enumerate(names):
                tables[n] = x[..., i]
    return tables


def _nesting(blocks: list[tuple[Grouping, list[str]]]):
    """``((coarse, names), (fine, names), parent row of every fine row)`` when one block's groups lie inside
    the other's (global over anything; per G-buffer over per pixel), else ``None``."""
    for (gc, nc), (gf, nf) in (blocks, blocks[::-1]):
        if gc.kind == "global" and gf.kind != "global":
            return (gc, nc), (gf, nf), torch.zeros(gf.size, dtype=torch.long, device=_device(gf))
        if gc.kind == "object" and gf.kind == "pixel":
            return (gc, nc), (gf, nf), torch.arange(gf.size, device=_device(gf)) // gf.pixels
    return None


def _device(g: Grouping) -> torch.device | None:
    return g.ids.device if g.ids is not None else None


def residual_per_group(
    observed: Tensor,
    weight: Tensor,
    bases: dict[str, Tensor],
    groupings: dict[str, Grouping],
    tables: dict[str, Tensor],
    target: Grouping,
    sync: Sync = _no_sync,
) -> Tensor:
    """Sum of squared residuals of the linear model per row of ``target``, ``(G,)`` float64."""
    pred = sum(groupings[n].gather(tables[n]) * bases[n].double() for n in bases)
    r = (observed.double() - pred) * weight.double()
    return sync(target.reduce((r * r).sum(1, keepdim=True)))[:, 0]


def search_alpha(
    evaluate: Callable[[Tensor], Tensor],
    size: int,
    alpha_range: Sequence[float],
    *,
    grid: int = 17,
    golden_steps: int = 18,
    device: torch.device | None = None,
) -> tuple[Tensor, Tensor]:
    """Minimise ``evaluate(alpha)`` for every row of an alpha table at once, in log space.

    Args:
        evaluate: ``(G,)`` float64 alphas -> ``(G,)`` residuals (each row depends only on its own alpha).
        size: ``G``.
        alpha_range: ``(lo, hi)`` the grid's end points, ``0 < lo < hi``.

    Returns:
        ``(alpha, residual)``, each ``(G,)`` float64: the best alpha found and its residual.
    """
    lo, hi = math.log(alpha_range[0]), math.log(alpha_range[1])
    kw = {"dtype": torch.float64, "device": device}
    log_grid = torch.linspace(lo, hi, grid, **kw)
    values = torch.stack([evaluate(torch.full((size,), float(a), **kw).exp()) for a in log_grid])  # (grid, G)
    best = values.argmin(0)
    best_x, best_f = log_grid[best], values.gather(0, best[None])[0]
    a = log_grid[(best - 1).clamp_min(0)]
    b = log_grid[(best + 1).clamp_max(grid - 1)]
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = b - ratio * (b - a), a + ratio * (b - a)
    f1, f2 = evaluate(x1.exp()), evaluate(x2.exp())
    for x, f in ((x1, f1), (x2, f2)):
        better = f < best_f
        best_x, best_f = torch.where(better, x, best_x), torch.where(better, f, best_f)
    for _ in range(golden_steps):
        left = f1 < f2  # the minimum lies in [a, x2]
        b = torch.where(left, x2, b)
        a = torch.where(left, a, x1)
        new_x = torch.where(left, b - ratio * (b - a), a + ratio * (b - a))
        new_f = evaluate(new_x.exp())
        x1, x2, f1, f2 = (torch.where(left, new_x, x2), torch.where(left, x1, new_x),
                          torch.where(left, new_f, f2), torch.where(left, f1, new_f))
        better = new_f < best_f
        best_x, best_f = torch.where(better, new_x, best_x), torch.where(better, new_f, best_f)
    return best_x.exp(), best_f
