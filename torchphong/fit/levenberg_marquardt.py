r"""The batched Levenberg-Marquardt of :func:`~torchphong.fit.recover_normals` (``optimizer="lm"``, the default).

Photometric stereo is many small problems tied by a few shared unknowns: per pixel the normal (2 degrees of
freedom, in its tangent plane) and ``k_d``, per view ``k_s`` and ``log alpha``. :class:`PixelModel` and
:func:`pixel_levenberg_marquardt` solve each pixel on its own with the view's unknowns held (the polish of
restart candidates); :class:`_JointModel` and :class:`_JointSolver` take one damped Gauss-Newton step for all of
them at once, the pixels' 5x5 blocks eliminated by the Schur complement, so that the views' ``k_s`` and alpha
move with the normals instead of alternating with them. Everything runs in float64 through
:func:`~torchphong.shading.shade_terms`, the model of the refinement.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import NamedTuple

import torch
from torch import Tensor

from .._safe_math import safe_normalize
from ..material import Material
from ..shading import shade_terms
from .parameterization import POSITIVE_FLOOR, from_positive, to_alpha, to_positive
from .stereo_problem import Observations, Views

__all__ = ["PixelModel", "tangents", "pixel_levenberg_marquardt", "joint_polish", "LevenbergMarquardtRefinement",
           "normal_covariance"]


class PixelModel:
    """The Phong model of every pixel on its own, ``k_s`` and alpha held: for a normal, the best ``k_d`` in closed
    form (the render is linear in it) and the residuals left, in float64.

    ``C`` normals per pixel are evaluated at once, laid side by side along the width (``(B, 3, H, C * W)``), so
    that candidates cost one render each and every pixel's problem stays its own.
    """

    def __init__(self, views: Views, obs: Observations, theta: Mapping[str, Tensor], columns: int,
                 only: Tensor | None = None):
        n_obs, _, height, width = obs.target.shape
        self.batch, self.k, self.columns = n_obs // obs.k_images, obs.k_images, columns
        f64 = torch.float64
        self.target = obs.target.to(f64).repeat(1, 1, 1, columns)
        self.weight = obs.weight.to(f64).repeat(1, 1, 1, columns)
        self.lights = views.per_image.to(f64)
        self.position = torch.zeros(1, 3, height, width * columns, dtype=f64, device=obs.target.device)
        valid = obs.valid.repeat(1, 1, 1, columns)
        if only is not None:  # (B, H, C * W) bool: the pixels to evaluate, the others are left unrendered
            valid = valid & only[:, None].repeat_interleave(self.k, 0)
            self.weight = self.weight * valid
        self.kw = {**views.shade_kw, "mask": valid,
                   "view_direction": views.shade_kw["view_direction"].to(f64)}
        if views.shade_kw["visibility"] is not None:
            self.kw["visibility"] = views.shade_kw["visibility"].to(f64).repeat(1, 1, 1, columns)
        self.alpha = views.per_view.gather(to_alpha(theta["shininess"]).to(f64))
        self.specular = views.per_view.gather(to_positive(theta["specular"]).to(f64))
        self.sync = obs.sync

    def __call__(self, normal: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(B, 3, H, C * W)`` unit normals -> residuals ``(B, K, 3, H, C * W)``, cost ``(B, H, C * W)`` (their
        sum of squares over all processes) and ``k_d`` ``(B, 3, H, C * W)``."""
        b, k = self.batch, self.k
        terms = shade_terms(normal.repeat_interleave(k, 0), self.position, None, self.lights,
                            Material(0.0, 1.0, 1.0, self.alpha), **self.kw)
        diffuse = terms.diffuse.unflatten(0, (b, k))
        rest = ((self.target - self.specular * terms.specular) * self.weight).unflatten(0, (b, k))
        diffuse = diffuse * self.weight.unflatten(0, (b, k))
        num, den = self.sync((rest * diffuse).sum(1)), self.sync((diffuse ** 2).sum(1))
        kd = torch.where(den > 0, num / den.clamp_min(1e-300), 0.0).clamp_min(0)
        residual = rest - kd[:, None] * diffuse
        return residual, self.sync((residual ** 2).sum((1, 2))), kd


def tangents(normal: Tensor) -> tuple[Tensor, Tensor]:
    """Two unit vectors orthogonal to the unit ``normal`` ``(B, 3, ...)`` and to each other."""
    axis = torch.zeros_like(normal)
    use_x = normal[:, 0:1].abs() < 0.9
    axis[:, 0:1] = use_x.to(normal.dtype)
    axis[:, 1:2] = (~use_x).to(normal.dtype)
    t1 = safe_normalize(axis - (axis * normal).sum(1, keepdim=True) * normal, dim=1)
    return t1, torch.linalg.cross(normal, t1, dim=1)


def pixel_levenberg_marquardt(model: PixelModel, normal: Tensor, iterations: int,
                         step: float = 1e-6) -> tuple[Tensor, Tensor, Tensor]:
    """Per-pixel Levenberg-Marquardt on the normal (2 degrees of freedom, in the tangent plane), all pixels at
    once; ``k_d`` is re-solved in closed form at every evaluation (variable projection).

    The Jacobian is taken by forward differences in float64 (2 renders): exact enough for the steps, whose
    acceptance is judged on the cost itself, so the fixed point is that of the model. Returns the normals, their
    cost and ``k_d``.
    """
    residual, cost, kd = model(normal)
    damping = torch.full_like(cost, 1e-3)
    for _ in range(iterations):
        t1, t2 = tangents(normal)
        ju = (model(safe_normalize(normal + step * t1, dim=1))[0] - residual) / step
        jv = (model(safe_normalize(normal + step * t2, dim=1))[0] - residual) / step
        a11, a12, a22 = (model.sync((x * y).sum((1, 2))) for x, y in ((ju, ju), (ju, jv), (jv, jv)))
        b1, b2 = model.sync((ju * residual).sum((1, 2))), model.sync((jv * residual).sum((1, 2)))
        a11d, a22d = a11 * (1 + damping) + 1e-18, a22 * (1 + damping) + 1e-18
        det = a11d * a22d - a12 ** 2
        du = -(a22d * b1 - a12 * b2) / det
        dv = -(a11d * b2 - a12 * b1) / det
        # Steps of more than 0.3 rad are cut: the model is far from linear over such turns.
        length = torch.sqrt(du ** 2 + dv ** 2)
        scale = (0.3 / length.clamp_min(1e-300)).clamp_max(1.0)
        trial = safe_normalize(normal + (scale * du)[:, None] * t1 + (scale * dv)[:, None] * t2, dim=1)
        r_new, c_new, kd_new = model(trial)
        better = c_new < cost
        normal = torch.where(better[:, None], trial, normal)
        residual = torch.where(better[:, None, None], r_new, residual)
        kd = torch.where(better[:, None], kd_new, kd)
        cost = torch.where(better, c_new, cost)
        damping = torch.where(better, damping * 0.3, damping * 10).clamp(1e-9, 1e9)
    return normal, cost, kd


class _JointModel:
    """The Phong model of every pixel and view at once, in float64, and its Jacobian: per pixel the normal (2
    degrees of freedom, in its tangent plane) and ``k_d`` (RGB), per view ``k_s`` (RGB) and ``log alpha``.

    Renders go through :func:`~torchphong.shading.shade_terms` (the model of the refinement), the Jacobian too:
    the diffuse and specular terms are linear in ``k_d`` and ``k_s``, so only the two turns of the normal and
    ``log alpha`` need a derivative (3 forward differences, one batched render).
    """

    def __init__(self, views: Views, obs: Observations):
        n_obs = obs.target.shape[0]
        self.b, self.k = n_obs // obs.k_images, obs.k_images
        f64 = torch.float64
        self.target = obs.target.to(f64).unflatten(0, (self.b, self.k))  # (B, K, 3, H, W)
        self.weight = obs.weight.to(f64).unflatten(0, (self.b, self.k))  # (B, K, 1, H, W)
        self.lights = views.per_image.to(f64)
        self.position = views.position.to(f64)
        self.kw = {**views.shade_kw, "view_direction": views.shade_kw["view_direction"].to(f64)}
        if self.kw["visibility"] is not None:
            self.kw["visibility"] = self.kw["visibility"].to(f64)
        self.pixels = obs.pixels[:, 0]  # (B, H, W)
        self.sync = obs.sync

    def _terms(self, normal: Tensor, alpha: Tensor) -> tuple[Tensor, Tensor]:
        """``(B * K, 3, H, W)`` normals and ``(B * K, 1, 1, 1)`` alpha -> diffuse and specular terms of unit
        ``k_d`` and ``k_s``."""
        t = shade_terms(normal, self.position, None, self.lights, Material(0.0, 1.0, 1.0, alpha), **self.kw)
        return t.diffuse, t.specular

    def _per_image(self, normal: Tensor, alpha: Tensor) -> tuple[Tensor, Tensor]:
        return normal.repeat_interleave(self.k, 0), alpha.repeat_interleave(self.k, 0).view(-1, 1, 1, 1)

    def residual(self, p: _JointParams) -> tuple[Tensor, Tensor]:
        """The weighted residuals ``(B, K, 3, H, W)`` (model minus data) and each pixel's cost ``(B, H, W)``,
        their sum of squares over all processes."""
        diffuse, specular = self._terms(*self._per_image(p.normal, p.log_alpha.exp()))
        e = self._error(p, diffuse.unflatten(0, (self.b, self.k)), specular.unflatten(0, (self.b, self.k)))
        return e, self.sync((e ** 2).sum((1, 2)))

    def _error(self, p: _JointParams, diffuse: Tensor, specular: Tensor) -> Tensor:
        model = p.diffuse[:, None] * diffuse + p.specular[:, None, :, None, None] * specular
        return (model - self.target) * self.weight

    def normal_equations(self, p: _JointParams, t1: Tensor, t2: Tensor) -> tuple[Tensor, ...]:
        """The Gauss-Newton system at ``p``, in blocks: ``A`` ``(B, H, W, 5, 5)`` and ``g_p`` ``(B, H, W, 5)`` of
        each pixel (turns along ``t1``, ``t2``, then ``k_d``), ``C`` ``(B, H, W, 5, 4)`` coupling them to the
        view's ``k_s`` and ``log alpha``, whose own block is ``G`` ``(B, 4, 4)`` and ``g_g`` ``(B, 4)``; and the
        residuals and costs at ``p``."""
        b, k = self.b, self.k
        alpha = p.log_alpha.exp()
        normal, alpha_img = self._per_image(p.normal, alpha)
        # Forward differences in float64, the three directions rendered as one batch with the point itself
        # (forward-mode AD through shade_terms gives the same to 1e-7 relative but costs 3 to 9 times as much
        # here): the step's acceptance is judged on the cost itself, so the fixed point is that of the model.
        h = _DIFFERENCE_STEP
        normals = torch.cat([normal, safe_normalize(normal + h * t1.repeat_interleave(k, 0), dim=1),
                             safe_normalize(normal + h * t2.repeat_interleave(k, 0), dim=1), normal])
        alphas = torch.cat([alpha_img, alpha_img, alpha_img, alpha_img * math.exp(h)])
        lights = self.lights.apply(lambda t: t.repeat(4, *([1] * (t.dim() - 1))))
        kw = {**self.kw, "mask": self.kw["mask"].repeat(4, 1, 1, 1),
              "view_direction": self.kw["view_direction"].repeat(4, 1)}
        if kw["visibility"] is not None:
            kw["visibility"] = kw["visibility"].repeat(4, 1, 1, 1)
        t = shade_terms(normals, self.position, None, lights, Material(0.0, 1.0, 1.0, alphas), **kw)
        all_d, all_s = t.diffuse.unflatten(0, (4, b, k)), t.specular.unflatten(0, (4, b, k))
        diffuse, specular = all_d[0], all_s[0]
        d_diffuse, d_specular = (all_d[1:] - diffuse) / h, (all_s[1:] - specular) / h  # (3, B, K, 3, H, W)
        w = self.weight
        e = self._error(p, diffuse, specular)
        kd, ks = p.diffuse[:, None], p.specular[:, None, :, None, None]
        turns = [(kd * d_diffuse[i] + ks * d_specular[i]) * w for i in (0, 1)]  # (B, K, 3, H, W)
        onehot = torch.eye(3, dtype=e.dtype, device=e.device)[:, None, None, :, None, None]  # (3, 1, 1, 3, 1, 1)
        per_channel_d = (diffuse * w)[None] * onehot  # k_d of channel c lights channel c only
        per_channel_s = (specular * w)[None] * onehot
        h, wd = e.shape[-2:]

        def lay(x: Tensor) -> Tensor:  # (B, K, 3, H, W) -> (B, H, W, K * 3): one row per observed value
            return x.permute(0, 3, 4, 1, 2).reshape(b, h, wd, k * 3)

        jp = torch.stack([lay(turns[0]), lay(turns[1])] + [lay(x) for x in per_channel_d], -1)  # (B, H, W, 3K, 5)
        jg = torch.stack([lay(x) for x in per_channel_s] + [lay(ks * d_specular[2] * w)], -1)  # (B, H, W, 3K, 4)
        ev = lay(e)[..., None]
        sync = self.sync
        a, c = sync(jp.mT @ jp), sync(jp.mT @ jg)
        gp = sync((jp.mT @ ev)[..., 0])
        g, gg = sync((jg.mT @ jg).sum((1, 2))), sync((jg.mT @ ev)[..., 0].sum((1, 2)))
        # Pixels not solved have no observations: an identity block and no gradient keep them where they are.
        off = ~self.pixels[..., None, None]
        a = torch.where(off, torch.eye(5, dtype=a.dtype, device=a.device), a)
        return a, gp, c, g, gg, e, sync((e ** 2).sum((1, 2)))


# The forward-difference step of the Jacobian (radians of turn, and of log alpha): float64 leaves it ~1e-9 of
# rounding, and the terms' curvature ~1e-6 of truncation.
_DIFFERENCE_STEP = 1e-6


class _JointParams(NamedTuple):
    """The unknowns of :class:`_JointModel` in natural units, float64."""

    normal: Tensor  # (B, 3, H, W) unit
    diffuse: Tensor  # (B, 3, H, W)
    specular: Tensor  # (B, 3), per view
    log_alpha: Tensor  # (B,)


def _damped_solve(system: tuple[Tensor, ...], damping: Tensor, view_damping: Tensor,
                  free_globals: bool) -> tuple[Tensor, Tensor]:
    """The Levenberg-Marquardt step of the blocked system: each block damped on its diagonal (Marquardt's
    scaling, ``damping`` ``(B, H, W)`` per pixel, ``view_damping`` ``(B,)`` per view); the view unknowns solved
    from the Schur complement of the pixel blocks (``(B, 4, 4)``: cheap), then every pixel's from its own 5x5.

    Returns ``(pixel step (B, H, W, 5), view step (B, 4))``.
    """
    a, gp, c, g, gg = system[:5]
    diag = a.diagonal(dim1=-2, dim2=-1)
    # A ridge of 1e-12 of the largest diagonal keeps the blocks invertible where an unknown is not observed
    # (a k_d channel no light reaches); its step is then 0, since its gradient is too.
    ridge = 1e-12 * diag.amax(-1, keepdim=True) + 1e-300
    damped = a + torch.diag_embed(damping[..., None] * diag + ridge)
    x = torch.linalg.solve(damped, torch.cat([c, gp[..., None]], -1))  # (B, H, W, 5, 5)
    xc, xg = x[..., :4], x[..., 4]
    if free_globals:
        gdiag = g.diagonal(dim1=-2, dim2=-1)
        schur = g + torch.diag_embed(view_damping[:, None] * gdiag + 1e-12 * gdiag.amax(-1, keepdim=True) + 1e-300)
        schur = schur - torch.einsum("bhwij,bhwik->bjk", c, xc)
        rhs = -(gg - torch.einsum("bhwij,bhwi->bj", c, xg))
        dg = torch.linalg.solve(schur, rhs[..., None])[..., 0]
    else:
        dg = torch.zeros_like(gg)
    dp = -(xg + torch.einsum("bhwij,bj->bhwi", xc, dg))
    return dp, dg


class _JointSolver:
    """Batched Levenberg-Marquardt on :class:`_JointModel`: every pixel's normal and ``k_d`` and every view's
    ``k_s`` and alpha in one step (the view unknowns through the Schur complement), each pixel accepting or
    rejecting its own part of the step and damping itself, each view likewise for its ``k_s`` and alpha.

    One iteration renders the Jacobian (forward mode) and then the step: all of it; where a view's ``k_s`` and
    alpha moved, also its pixels' old values under them (a pixel keeps whichever is lower, the view the step if
    its total fell), and where a view's step is refused, its pixels' steps under its old ``k_s`` and alpha.

    Converged, judged before a step: the decrease the undamped Gauss-Newton step predicts is at most ``tol`` of
    the cost (plus the rounding floor), and that step turns no normal by more than ``sqrt(tol)`` radians and
    moves ``k_s`` and ``log alpha`` by at most ``sqrt(tol)`` relative; pixels and views whose last damped step
    was that short are left out of the test (settled).
    """

    def __init__(self, model: _JointModel, params: _JointParams, log_alpha_bounds: tuple[float, float],
                 tol: float, floor: float, free_globals: bool = True):
        self.model, self.params = model, params
        self.bounds, self.tol, self.floor, self.free = log_alpha_bounds, tol, floor, free_globals

    def iterate(self, state: dict[str, Tensor]) -> tuple[float, str | None]:
        """One iteration from ``self.params``; ``state`` holds the damping. Returns the cost (sum of squares,
        over all processes) before it, and the convergence message when the parameters were converged."""
        m, p = self.model, self.params
        if "damping" not in state:
            zeros = torch.zeros(m.pixels.shape, dtype=torch.float64, device=m.pixels.device)
            state.update(damping=zeros + 1e-3, view_damping=zeros.new_full((m.b,), 1e-3), settled=zeros,
                         view_settled=zeros.new_zeros((m.b,)))
        damping, view_damping = state["damping"], state["view_damping"]
        t1, t2 = tangents(p.normal)
        system = m.normal_equations(p, t1, t2)
        cost = system[-1]
        total = float(cost.sum())
        # The test of convergence: the undamped Gauss-Newton step, from the same blocks. A pixel (or view) whose
        # last (damped) step was no longer than the tolerance is settled, as MINPACK's step tolerance judges: at
        # a minimum to rounding, or at a kink of the model (a shadow or highlight edge, where max(0, .) is not
        # differentiable and Gauss-Newton's prediction does not hold), where its damping has grown.
        dp0, dg0 = _damped_solve(system, torch.zeros_like(damping), torch.zeros_like(view_damping), self.free)
        settled, view_settled = state["settled"] > 0, state["view_settled"] > 0
        xtol = math.sqrt(self.tol)
        predicted = float(torch.where(settled, 0.0, -(system[1] * dp0).sum(-1)).sum()
                          - torch.where(view_settled, 0.0, (system[4] * dg0).sum(-1)).sum())
        turn = float(torch.where(settled | ~m.pixels, 0.0, dp0[..., :2].norm(dim=-1)).max())
        view_move = float(torch.where(view_settled[:, None], 0.0, self._view_move(p, dg0)).max())
        if predicted <= self.tol * total + self.floor and turn <= xtol and view_move <= xtol:
            kinks = int((settled & m.pixels).sum())  # (a pixel count, for the message)
            return total, (f"Levenberg-Marquardt converged: the Gauss-Newton step predicts a decrease of "
                           f"{predicted / max(total, 1e-300):.1e} of the cost (tol {self.tol:g}) and turns no "
                           f"normal by more than {turn:.1e} rad"
                           + (f"; {kinks} pixel(s) settled: their last step was at most {xtol:.1e} "
                              "(a minimum to rounding, or a kink of the model)" if kinks else ""))
        dp, dg = _damped_solve(system, damping, view_damping, self.free)
        trial = self._apply(p, dp, dg, t1, t2)
        _, c_trial = m.residual(trial)
        if self.free:
            hold = p._replace(specular=trial.specular, log_alpha=trial.log_alpha)
            _, c_hold = m.residual(hold)
            take_new = c_trial < c_hold
            view_ok = torch.where(take_new, c_trial, c_hold).sum((1, 2)) < cost.sum((1, 2))
            take = take_new
            if not bool(view_ok.all()):
                # A view whose k_s and alpha step raised its cost keeps them; its pixels' steps are judged under them.
                _, c_own = m.residual(trial._replace(specular=p.specular, log_alpha=p.log_alpha))
                take = torch.where(view_ok[:, None, None], take_new, c_own < cost)
            specular = torch.where(view_ok[:, None], trial.specular, p.specular)
            log_alpha = torch.where(view_ok, trial.log_alpha, p.log_alpha)
            state["view_damping"] = torch.where(view_ok, view_damping * 0.3, view_damping * 10).clamp(1e-9, 1e9)
        else:
            take, specular, log_alpha = c_trial < cost, p.specular, p.log_alpha
        take = take & m.pixels
        small = (dp[..., :2].norm(dim=-1) <= xtol) & (dp[..., 2:].abs() <= xtol * p.diffuse.permute(0, 2, 3, 1)
                                                        .clamp_min(1e-3)).all(-1)
        state["settled"] = small.to(torch.float64)
        if self.free:
            state["view_settled"] = (self._view_move(p, dg).amax(1) <= xtol).to(torch.float64)
        self.params = _JointParams(torch.where(take[:, None], trial.normal, p.normal),
                                   torch.where(take[:, None], trial.diffuse, p.diffuse), specular, log_alpha)
        state["damping"] = torch.where(take, damping * 0.3, damping * 10).clamp(1e-9, 1e9)
        return total, None

    @staticmethod
    def _view_move(p: _JointParams, dg: Tensor) -> Tensor:
        """``(B, 4)``: a view step's ``k_s`` moves relative to ``k_s`` (at least 1e-3) and its ``log alpha`` move."""
        return torch.cat([dg[:, :3].abs() / p.specular.clamp_min(1e-3), dg[:, 3:].abs()], 1)

    def _apply(self, p: _JointParams, dp: Tensor, dg: Tensor, t1: Tensor, t2: Tensor) -> _JointParams:
        du, dv = dp[..., 0], dp[..., 1]
        # Turns of more than 0.3 rad are cut: the model is far from linear over such turns.
        scale = (0.3 / torch.sqrt(du ** 2 + dv ** 2).clamp_min(1e-300)).clamp_max(1.0)
        normal = safe_normalize(p.normal + (scale * du)[:, None] * t1 + (scale * dv)[:, None] * t2, dim=1)
        diffuse = (p.diffuse + dp[..., 2:].permute(0, 3, 1, 2)).clamp_min(POSITIVE_FLOOR)
        specular = (p.specular + dg[:, :3]).clamp_min(POSITIVE_FLOOR)
        # log alpha moves by at most 0.5 a step (a factor 1.65), within the search range of the specular start.
        log_alpha = (p.log_alpha + dg[:, 3].clamp(-0.5, 0.5)).clamp(*self.bounds)
        return _JointParams(normal, diffuse, specular, log_alpha)


def _joint_params(theta: Mapping[str, Tensor]) -> _JointParams:
    """The refinement's parameters (unconstrained, the images' dtype) as :class:`_JointParams`."""
    f64 = torch.float64
    return _JointParams(safe_normalize(theta["normal"].detach().to(f64), dim=1),
                        to_positive(theta["diffuse"].detach().to(f64)),
                        to_positive(theta["specular"].detach().to(f64)),
                        theta["shininess"].detach().to(f64)[:, 0])


def _theta_of(p: _JointParams, dtype: torch.dtype) -> dict[str, Tensor]:
    """:class:`_JointParams` -> the refinement's parameters (the inverse of :func:`_joint_params`)."""
    return {"normal": p.normal.to(dtype), "diffuse": from_positive(p.diffuse).to(dtype),
            "specular": from_positive(p.specular).to(dtype), "shininess": p.log_alpha[:, None].to(dtype)}


def _log_alpha_bounds(alpha_range: tuple[float, float]) -> tuple[float, float]:
    return math.log(alpha_range[0]), math.log(alpha_range[1])


def joint_polish(views: Views, obs: Observations, theta: dict[str, Tensor], iterations: int,
                  alpha_range: tuple[float, float]) -> dict[str, Tensor]:
    """``iterations`` of :class:`_JointSolver` from ``theta`` (fewer when it converges): the polish of the start."""
    with torch.no_grad():
        solver = _JointSolver(_JointModel(views, obs), _joint_params(theta), _log_alpha_bounds(alpha_range),
                              tol=1e-9, floor=0.0)
        state: dict[str, Tensor] = {}
        for _ in range(iterations):
            if solver.iterate(state)[1] is not None:
                break
    return _theta_of(solver.params, obs.target.dtype)


class LevenbergMarquardtRefinement:
    """The refinement by :class:`_JointSolver` (optimizer ``"lm"``) as a :class:`~.optimization.Solver`: it reads
    the parameters of ``theta`` once, iterates in float64 and writes them back after every step."""

    def __init__(self, views: Views, obs: Observations, theta: Mapping[str, Tensor], loss_fn, tol: float,
                 floor: float, alpha_range: tuple[float, float]):
        self.theta, self.loss_fn = theta, loss_fn
        self.model = _JointModel(views, obs)
        self.tol, self.floor, self.bounds = tol, floor * obs.count, _log_alpha_bounds(alpha_range)
        self.solver: _JointSolver | None = None

    def step(self, state: dict[str, Tensor]) -> tuple[Tensor, str | None]:
        # The loss reported is the refinement's own (the images' dtype), that of every optimiser.
        loss = self.loss_fn(self.theta)[1]
        if self.solver is None:
            self.solver = _JointSolver(self.model, _joint_params(self.theta), self.bounds, self.tol, self.floor)
        _, message = self.solver.iterate(state)
        if message is None:
            for name, value in _theta_of(self.solver.params, self.theta["normal"].dtype).items():
                self.theta[name].copy_(value)
        return loss, message


def normal_covariance(views: Views, obs: Observations, theta: Mapping[str, Tensor]) -> Tensor:
    """``(B, H, W, 2, 2)`` float64: each pixel's :math:`(J^T J)^{-1}` block of its normal's two turns (radians),
    its ``k_d`` eliminated and the views' ``k_s`` and alpha held; times the noise variance, the covariance.
    Pixels not solved get 0."""
    model = _JointModel(views, obs)
    p = _joint_params(theta)
    t1, t2 = tangents(p.normal)
    a = model.normal_equations(p, t1, t2)[0]
    diag = a.diagonal(dim1=-2, dim2=-1)
    ridge = 1e-12 * diag.amax(-1, keepdim=True) + 1e-300
    inverse = torch.linalg.inv(a + torch.diag_embed(ridge.expand_as(diag)))
    return torch.where(model.pixels[..., None, None], inverse[..., :2, :2], 0.0)
