r"""Normal recovery: photometric stereo with the Phong model.

``K >= 3`` images of one view, image ``k`` lit by directional light ``k`` alone. First the classic Lambertian
least-squares solve per pixel (Woodham 1980): :math:`I_k / i_k = \rho\, \hat L_k \cdot \hat N` on the lit
observations; then the full Phong model is fitted through :func:`torchphong.shade` (per-pixel normal and
:math:`k_d`, one :math:`k_s` and :math:`\alpha` per view), so that specular highlights, which the
Lambertian solve reads as extra diffuse light and turns the normals toward, are explained instead. The
refinement starts from a highlight-trimmed Lambertian solve, polished jointly, with the pixels left far from
their data restarted from other candidates (see :func:`recover_normals`, ``polish``); by default it is a
batched Levenberg-Marquardt (the pixels' normals and k_d with the views' k_s and alpha, one step for all).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch
from torch import Tensor

from .._checks import check_options, check_shape, check_tensor
from .._safe_math import safe_normalize
from ..lights import Lights
from ..material import Material
from ..shading import shade, shade_terms
from .checkpoints import fingerprint, load_checkpoint
from .groups import Grouping
from .inputs import check_visibility, finite_weight
from .least_squares import residual_per_group, search_alpha, solve_constants
from .levenberg_marquardt import (
    LevenbergMarquardtRefinement,
    PixelModel,
    joint_polish,
    pixel_levenberg_marquardt,
    tangents,
)
from .optimization import Job, Objective, Outcome, make_sync, rounding_floor, run_optimizer
from .options import FitDefaults, FitOptionKeywords, FitOptions, lists_option_keywords, merge_options
from .parameterization import from_alpha, from_positive
from .stereo_problem import Observations, Views

if sys.version_info >= (3, 11):
    from typing import Unpack
else:  # a requirement of torch's, so present wherever torch is
    from typing_extensions import Unpack

__all__ = ["NormalFit", "recover_normals"]


@dataclass(eq=False)
class NormalFit:
    """What :func:`recover_normals` found.

    Attributes:
        normal: ``(B, 3, H, W)`` unit normals after the Phong refinement (0 outside ``solved``), the frame of
            the light directions.
        material: :class:`~torchphong.Material`: ``diffuse`` ``(B, 3, H, W)``, ``specular`` ``(B, 3, 1, 1)``,
            ``shininess`` ``(B, 1, 1, 1)``, ``ambient`` 0.
        lambertian_normal: ``(B, 3, H, W)`` the classic Lambertian least-squares normals (Woodham, all lit
            observations, shadows left out, highlights not): the baseline the refinement is measured against.
        lambertian_diffuse: ``(B, 3, H, W)`` their albedo.
        start_normal: ``(B, 3, H, W)`` the normals the refinement started from: the highlight-trimmed Lambertian
            solve after the per-pixel polish and restarts (or those of the checkpoint resumed from).
        solved: ``(B, 1, H, W)`` bool, pixels with at least 3 lit observations (the others are left at 0).
        loss_history, final_loss, iterations, seconds, init_seconds, optimizer, status, message, notes,
        resumed_from: as in :class:`~torchphong.fit.MaterialFit`.
    """

    normal: Tensor
    material: Material
    lambertian_normal: Tensor
    lambertian_diffuse: Tensor
    solved: Tensor
    start_normal: Tensor
    loss_history: list[float]
    final_loss: float
    iterations: int
    seconds: float
    init_seconds: float
    optimizer: str
    status: str
    message: str
    notes: list[str] = field(default_factory=list)
    resumed_from: int | None = None

    def __repr__(self) -> str:
        return (f"NormalFit(optimizer={self.optimizer!r}, iterations={self.iterations}, "
                f"final_loss={self.final_loss:.3e}, seconds={self.seconds:.2f}, status={self.status!r})")


@lists_option_keywords
def recover_normals(
    observed: Tensor,
    lights: Lights,
    view_direction: Tensor,
    *,
    mask: Tensor | None = None,
    model: str = "phong",
    squarings: int = 3,
    lambda_form: str = "dot",
    alpha_range: tuple[float, float] = (0.5, 1000.0),
    shadow_threshold: float = 0.02,
    polish: int = 20,
    visibility: Tensor | None = None,
    options: FitOptions | None = None,
    **overrides: Unpack[FitOptionKeywords],
) -> NormalFit:
    r"""Recover per-pixel normals (and :math:`k_d`) from ``K >= 3`` images under known directional lights.

    Args:
        observed: ``(B, K, 3, H, W)`` linear images: ``K`` images of each of ``B`` views, image ``k`` lit by
            light ``k`` only, without ambient light.
        lights: :class:`~torchphong.Lights` with ``M = K`` directional lights (``w = 0``), batch size 1 or ``B``;
            their diffuse and specular intensities are known.
        view_direction: ``(B, 3)`` or ``(3,)`` toward the viewer (an orthographic camera), the lights' frame.
        mask: ``(B, 1, H, W)`` bool or 0/1, the pixels to solve.
        model: the reflection model of the refinement (``"phong"``, ``"blinn-phong"``, ``"phong-fast"``).
        alpha_range: the range of the 1-D search over alpha of the specular start.
        shadow_threshold: observations below this fraction of a pixel's brightest one are treated as shadowed
            and left out of the Lambertian solve; without ``visibility``, those the solve lights at five times
            this fraction (cast shadows) are left out of the refinement's loss too.
        polish: iterations of the joint Levenberg-Marquardt polish of the start (0: none, the refinement
            starts from the trimmed Lambertian solve). The start is made in this order:

            1. *Trimming*: per pixel, the Lambertian solve leaves out, as it does shadows, the observation
               brightest above its fit when it is more than 2% of the albedo above it, and solves again (twice
               at most, keeping 3 observations or more): a highlight is light a Lambertian surface cannot send.
               ``k_s`` and alpha of each view then come from the variable projection of
               :func:`~torchphong.fit.fit_material` on those normals (a coarse alpha search).
            2. *Polish*: the batched Levenberg-Marquardt of ``optimizer="lm"`` (below), in float64: every pixel's
               normal and ``k_d`` and every view's ``k_s`` and alpha in one step.
            3. *Restarts*: a pixel whose residual stays above 9 times the median one plus 1e-4 of its own signal
               (a highlight's basin) is restarted from the other Lambertian solves (all lit observations, each
               leaving one out) and from the best 6 of a dense cap of directions (within 32 degrees, 1.6 apart)
               around its polished and trimmed normals, screened unpolished; those are polished with ``k_s`` and
               alpha held, only those pixels rendered (packed into a strip), and it keeps the lowest residual.
        visibility: ``(B, K, H, W)`` (batch 1 or ``B``) in [0, 1], how much of light ``k`` reaches each pixel of
            image ``k`` (shadows, as :func:`~torchphong.shade`'s ``visibility``): every render of the fit is
            shadowed by it, and the Lambertian start leaves out the observations it hides (as detected shadows)
            and reads the partly hidden ones against the light that reaches them. Default ``None``: all lit.
        options: how the fit runs, as one :class:`~torchphong.fit.FitOptions`. Default ``None``: the option
            keywords given, the others at their defaults (below).
        **overrides: the option keywords, ``optimizer`` to ``nan_policy`` below, as in
            :func:`~torchphong.fit.fit_material`: the fields of :class:`~torchphong.fit.FitOptions`, shorthand for
            ``options=FitOptions(...)``, not to be given together with ``options``.
        optimizer: the refinement: ``"lm"`` (default): batched Levenberg-Marquardt in float64, per pixel the
            normal (2 degrees of freedom, its tangent plane) and ``k_d`` (RGB), per view ``k_s`` (RGB) and
            ``log alpha``, the Jacobian by forward-mode AD through :func:`~torchphong.shading.shade_terms`, the
            views' unknowns through the Schur complement of the pixels' 5x5 blocks, each pixel and view damped
            and accepting its step on its own; ``status="converged"`` when the undamped Gauss-Newton step
            predicts a decrease of at most ``tol`` of the cost and turns no normal (nor moves ``k_s``,
            ``log alpha``, relative) by more than ``sqrt(tol)``, or the loss reached the rounding floor.
            ``"lbfgs"`` (strong-Wolfe line search) or ``"adam"`` (``lr`` 0.01) through
            :func:`~torchphong.shade`, converged by the loss rule of ``tol`` or the rounding floor. ``steps``
            default 100 (LM), 150 (L-BFGS) or 600 (Adam); ``steps=0`` returns the start (``start_normal``).
        callback: ``callback(iteration, loss, normal)`` after every iteration (``normal`` ``(B, 3, H, W)``, unit);
            returning True stops.
        steps, lr, tol, progress, checkpoint, checkpoint_every, resume, process_group, nan_policy: as in
            :func:`~torchphong.fit.fit_material` (with a process group each process holds some of the ``K``
            images and the lights that lit them).

    Returns:
        :class:`NormalFit`: ``normal`` after the Phong refinement, ``start_normal`` the start it refined and
        ``lambertian_normal`` the classic Lambertian solve, the baseline.

    Raises:
        ValueError: fewer than 3 lights, lights that are not directional, ``K`` images for another number of
            lights, NaN observations, ``visibility`` of another shape or outside [0, 1], unknown options.
        TypeError: ``options`` not a :class:`~torchphong.fit.FitOptions` or together with option keywords, a
            keyword that is no field of it.

    Example:
        >>> from torchphong.synthetic import sphere_gbuffer
        >>> g = sphere_gbuffer(24, 24)
        >>> dirs = torch.tensor([[[0.5, 0.0, 1.0], [-0.5, 0.3, 1.0], [0.0, -0.6, 1.0]]])
        >>> lights = Lights.directional(dirs, torch.ones(1, 3, 3), torch.zeros(1, 3, 3))
        >>> images = torch.stack([shade(g.normal, g.position, None, Lights.directional(
        ...     dirs[:, k:k + 1], torch.ones(1, 1, 3), torch.zeros(1, 1, 3)), Material(0.0, 0.6, 0.0, 1.0),
        ...     view_direction=torch.tensor([[0.0, 0.0, 1.0]]), mask=g.mask) for k in range(3)], 1)
        >>> fit = recover_normals(images, lights, torch.tensor([0.0, 0.0, 1.0]), mask=g.mask, steps=0,
        ...                       progress=False)
        >>> inside = fit.solved[0, 0]
        >>> bool((fit.lambertian_normal - g.normal).abs().amax(1)[0][inside].max() < 1e-4)
        True
    """
    t_start = time.perf_counter()
    check_options(model, squarings, lambda_form)
    run = merge_options("recover_normals", options, overrides).resolve(_DEFAULTS)
    obs = _observations(observed, lights, view_direction, mask, run)
    per_light = _check_visibility(visibility, observed)

    t_init = time.perf_counter()
    obs, lamb, notes = _lambertian_start(obs, lights, shadow_threshold, per_light)
    views = _views(obs, lights, view_direction, (model, squarings, lambda_form), per_light)
    signature = {"shape": list(observed.shape), "model": model, "optimizer": run.optimizer}
    problem = ""
    if run.checkpoint is not None or run.resume is not None:
        problem = fingerprint([obs.target, obs.valid, lights.position, lights.diffuse, lights.specular,
                               view_direction, per_light], obs.sync, obs.target.device)
    resume_state = None
    if run.resume is not None:
        batch, _, _, height, width = observed.shape
        per_view = views.per_view.size
        theta = {"normal": (batch, 3, height, width), "diffuse": (batch, 3, height, width),
                 "specular": (per_view, 3), "shininess": (per_view, 1)}
        resume_state = load_checkpoint(run.resume, "normals", signature, problem, {"theta": theta})
    if resume_state is None:
        # With a polish to follow, a coarse alpha search: the polish solves alpha jointly with the normals.
        theta = _specular_start(views, obs, lamb, alpha_range, coarse=bool(polish))
        if polish:
            theta = joint_polish(views, obs, theta, polish, alpha_range)
            normal, diffuse = _restart_start(views, obs, lamb, theta, theta["normal"], polish)
            theta = {**theta, "normal": normal, "diffuse": from_positive(diffuse.double()).to(diffuse.dtype)}
    else:
        theta = {k: v.to(observed.device) for k, v in resume_state["theta"].items()}
    init_seconds = time.perf_counter() - t_init

    start_normal = _unit_normals(theta["normal"].detach(), obs.pixels)
    objective = _objective(views, obs, theta)
    floor = rounding_floor(obs.target, obs.weight, obs.count, obs.sync)
    if run.optimizer == "lm":
        objective.solver = LevenbergMarquardtRefinement(views, obs, objective.theta, objective._loss_fn, run.tol,
                                                         floor, alpha_range)
    job = Job("normals", "recover_normals", signature, {}, floor, obs.rank, resume_state,
              lambda th: _unit_normals(th["normal"], obs.pixels), problem, t_start)
    outcome = run_optimizer(objective, run, job)
    fit = _result(objective.values(), views, obs, lamb, outcome, notes, init_seconds, start_normal)
    fit.seconds = time.perf_counter() - t_start + (0.0 if resume_state is None else float(resume_state["seconds"]))
    return fit


# The phases of recover_normals, in order, and the small structures they hand on.

# The batched Levenberg-Marquardt by default: it solves each pixel's small problem (and the views' k_s and
# alpha) by Newton-like steps, converging in tens of iterations where Adam takes hundreds; L-BFGS, one
# quasi-Newton model for all pixels together, stalls at the highlights' edges (where the specular gate switches).
_DEFAULTS = FitDefaults(optimizers=("lm", "lbfgs", "adam"), optimizer="lm",
                        steps={"lm": 100, "lbfgs": 150, "adam": 600}, lr={"adam": 0.01})


class _Lambertian(NamedTuple):
    """The Lambertian least-squares start: ``(B, 3, H, W)`` unit normals and albedo."""

    normal: Tensor
    diffuse: Tensor
    candidates: Tensor  # (B, C, 3, H, W) other unit normals to restart a pixel from
    plain_normal: Tensor  # (B, 3, H, W) the classic solve of all lit observations (no highlight trimmed)
    plain_diffuse: Tensor


def _observations(observed: Tensor, lights: Lights, view_direction: Tensor, mask: Tensor | None,
                  run: FitOptions) -> Observations:
    """Check the data (:func:`_check_lights_and_view`) and choose the observations to fit (``mask``, non-finite
    values); the Lambertian start then leaves out the pixels it cannot solve."""
    check_tensor(observed, "observed")
    check_shape(observed, "observed", ["B", "K", 3, "H", "W"])
    batch, k_images, _, height, width = observed.shape
    sync, world, rank = _check_lights_and_view(observed, lights, view_direction, run.process_group)
    device, dtype = observed.device, observed.dtype
    flat = observed.reshape(batch * k_images, 3, height, width)
    valid = torch.ones(batch, 1, height, width, dtype=torch.bool, device=device)
    if mask is not None:
        if not isinstance(mask, Tensor):
            raise TypeError(f"mask: expected a torch.Tensor, got {type(mask).__name__}")
        if mask.dim() != 4 or tuple(mask.shape[1:]) != (1, height, width) or mask.shape[0] not in (1, batch):
            raise ValueError(f"mask: expected shape ({batch}, 1, {height}, {width}), got {tuple(mask.shape)}")
        valid = valid & (mask != 0)
    valid_obs = finite_weight(flat, valid.repeat_interleave(k_images, 0), run.nan_policy)
    target = torch.where(valid_obs, flat, torch.zeros((), dtype=dtype, device=device))
    return Observations(target, valid_obs.to(dtype), valid_obs, valid, k_images, 0.0, sync, world, rank)


def _check_lights_and_view(observed: Tensor, lights: Lights, view_direction: Tensor,
                           process_group: Any) -> tuple[Callable[[Tensor], Tensor], int, int]:
    """One directional light per image of ``observed`` ``(B, K, 3, H, W)`` (3 or more over all processes), and a
    view direction per view; returns :func:`~.optimization.make_sync` of the process group."""
    batch, k_images = observed.shape[:2]
    if not isinstance(lights, Lights):
        raise TypeError(f"lights: expected torchphong.Lights, got {type(lights).__name__}")
    sync, world, rank = make_sync(process_group)
    total_images = int(sync(torch.tensor(k_images)))
    if total_images < 3:
        raise ValueError(f"lights: normal recovery needs at least 3 images under 3 lights, got {total_images}")
    if lights.num_lights != k_images:
        raise ValueError(f"lights: expected M = K = {k_images} lights (light k lit image k), got "
                         f"{lights.num_lights}")
    if lights.batch_size not in (1, batch):
        raise ValueError(f"lights: batch size {lights.batch_size} does not match observed (batch size {batch})")
    if lights.dtype != observed.dtype:
        raise TypeError(f"lights: expected dtype {observed.dtype} (that of observed), got {lights.dtype}")
    if bool((lights.position[..., 3] != 0).any()):
        raise ValueError("lights: expected directional lights only (position w = 0); point and spot lights "
                         "have no single direction per image")
    check_tensor(view_direction, "view_direction")
    if view_direction.dim() == 1:
        check_shape(view_direction, "view_direction", [3])
    else:
        check_shape(view_direction, "view_direction", ["B", 3])
        if view_direction.shape[0] not in (1, batch):
            raise ValueError(f"view_direction: batch size {view_direction.shape[0]} does not match observed "
                             f"(batch size {batch})")
    return sync, world, rank


def _check_visibility(visibility: object, observed: Tensor) -> Tensor | None:
    """``visibility`` ``(B or 1, K, H, W)`` in [0, 1], light ``k``'s share reaching each pixel of image ``k``
    (as :func:`~torchphong.shade`'s), in the images' dtype; ``None`` stays ``None``.

    The checks are :func:`~torchphong.fit.inputs.check_visibility`'s (``fit_material`` uses the same); a bool or
    other floating point map is first cast to the images' dtype, since no gradient is taken through it here.
    """
    if isinstance(visibility, Tensor) and (visibility.dtype == torch.bool or visibility.is_floating_point()):
        visibility = visibility.to(observed.dtype)
    batch, k_images, _, height, width = observed.shape
    return check_visibility(visibility, batch, k_images, height, width, like=observed)


def _lambertian_start(obs: Observations, lights: Lights, shadow_threshold: float,
                      visibility: Tensor | None) -> tuple[Observations, _Lambertian, list[str]]:
    """The Lambertian least squares (:func:`_lambertian`); the observations narrowed to the pixels it solved,
    which need 3 lit observations, and the notes on those left out. ``visibility`` ``(B, K, H, W)`` or ``None``:
    an observation the light does not reach is left out of the solve as a shadow is, and one it partly reaches
    is read against the light that reaches it."""
    n_obs, _, height, width = obs.target.shape
    batch, k_images = n_obs // obs.k_images, obs.k_images
    res = lights.position.expand(batch, k_images, 4)
    direction = safe_normalize(res[..., :3], dim=-1)  # (B, K, 3)
    intensity = lights.diffuse.expand(batch, k_images, 3)[..., None, None]  # (B, K, 3, 1, 1)
    valid = obs.valid.reshape(batch, k_images, 1, height, width)
    if visibility is not None:
        reach = visibility.to(intensity.dtype).expand(batch, k_images, height, width)[:, :, None]
        intensity = intensity * reach
        valid = valid & (reach > 0)
    with torch.no_grad():
        normal, kd, solved, candidates, plain, shadowed = _lambertian(
            obs.target.reshape(batch, k_images, 3, height, width), valid, direction, intensity, shadow_threshold,
            obs.sync)
    valid_px = obs.pixels & solved
    valid_obs = obs.valid & valid_px.repeat_interleave(k_images, 0)
    if visibility is None:
        # Without a visibility map, the cast shadows the start found stay out of the refinement (with one, the
        # renders are shadowed by it and every observation it lets through is explained by the model).
        valid_obs = valid_obs & ~shadowed.reshape(n_obs, 1, height, width)
    count = float(obs.sync(valid_obs.sum().to(torch.float64) * 3))
    if count == 0:
        raise ValueError("observed: no pixel has 3 or more lit observations; no normal can be recovered")
    notes: list[str] = []
    unsolved = int(obs.sync((obs.pixels & ~solved).sum()))
    if unsolved:
        notes.append(f"{unsolved} pixel(s) have fewer than 3 lit observations and are left at 0")
    narrowed = obs._replace(weight=valid_obs.to(obs.target.dtype), valid=valid_obs, pixels=valid_px, count=count)
    return narrowed, _Lambertian(normal, kd, candidates, *plain), notes


def _views(obs: Observations, lights: Lights, view_direction: Tensor, shading: tuple[str, int, str],
           visibility: Tensor | None) -> Views:
    """The lights split one per observation, the view of each, and the keywords of every render
    (``shading``: the model, squarings and lambda form; ``visibility`` ``(B, K, H, W)``, or ``None``, as each
    observation's ``(B * K, 1, H, W)``)."""
    n_obs, _, height, width = obs.target.shape
    batch, k_images = n_obs // obs.k_images, obs.k_images
    res = lights.position.expand(batch, k_images, 4)
    intensity = lights.diffuse.expand(batch, k_images, 3)
    per_image = Lights.directional(res[..., :3].reshape(n_obs, 1, 3), intensity.reshape(n_obs, 1, 3),
                                   lights.specular.expand(batch, k_images, 3).reshape(n_obs, 1, 3))
    view = view_direction.reshape(-1, 3).expand(batch, 3).repeat_interleave(k_images, 0)
    position = torch.zeros(1, 3, height, width, dtype=obs.target.dtype, device=obs.target.device)
    model, squarings, lambda_form = shading
    shade_kw = {"view_direction": view, "model": model, "squarings": squarings, "lambda_form": lambda_form,
                "mask": obs.valid, "visibility": None}
    if visibility is not None:
        shade_kw["visibility"] = visibility.to(obs.target.dtype).expand(batch, k_images, height, width).reshape(
            n_obs, 1, height, width)
    return Views(per_image, position, shade_kw, Grouping.make("pixel", batch, k_images, height, width),
                  Grouping.make("object", batch, k_images, height, width))


def _specular_start(views: Views, obs: Observations, lamb: _Lambertian,
                    alpha_range: tuple[float, float], coarse: bool = False) -> dict[str, Tensor]:
    """The parameters the refinement starts from: the Lambertian normals and albedo, and k_s, alpha per view by
    the variable projection of fit_material with those normals held (``coarse``: a search of 15 renders instead
    of 37, for a start the joint polish refines)."""
    dtype, per_view = obs.target.dtype, views.per_view
    target, weight, sync = obs.target, obs.weight, obs.sync
    with torch.no_grad():
        n_img = views.images(lamb.normal)
        diffuse_basis = shade_terms(n_img, views.position, None, views.per_image, Material(0.0, 1.0, 0.0, 1.0),
                                    **views.shade_kw).diffuse
        groups = {"diffuse": views.pixel, "specular": per_view}

        def solve(alpha_rows: Tensor):
            spec = shade_terms(n_img, views.position, None, views.per_image,
                               Material(0.0, 0.0, 1.0, per_view.gather(alpha_rows.reshape(-1, 1).to(dtype))),
                               **views.shade_kw).specular
            bases = {"diffuse": diffuse_basis, "specular": spec}
            return solve_constants(target, weight, bases, groups, sync=sync), bases

        def evaluate(alpha_rows: Tensor) -> Tensor:
            tables, bases = solve(alpha_rows)
            return residual_per_group(target, weight, bases, groups, tables, per_view, sync)

        search = {"grid": 9, "golden_steps": 4} if coarse else {}
        alpha, _ = search_alpha(evaluate, per_view.size, alpha_range, device=target.device, **search)
        tables, _ = solve(alpha)
    return {
        "normal": lamb.normal.clone(),
        "diffuse": from_positive(lamb.diffuse.double()).to(dtype),
        "specular": from_positive(tables["specular"]).to(dtype),
        "shininess": from_alpha(alpha.reshape(-1, 1)).to(dtype),
    }


def _restart_start(views: Views, obs: Observations, lamb: _Lambertian, theta: dict[str, Tensor],
                   start: Tensor, iterations: int) -> tuple[Tensor, Tensor]:
    """The normal each pixel starts the refinement from: its polished ``start``, or for a pixel left far from its
    data, the best of many candidates (:func:`_restart_stuck`, each polished by ``iterations`` of
    :func:`pixel_levenberg_marquardt` with ``k_s`` and alpha of ``theta`` held); ``k_d`` in closed form.

    Returns ``(normal, diffuse)`` ``(B, 3, H, W)``, in the images' dtype.
    """
    dtype = obs.target.dtype
    b = lamb.candidates.shape[0]
    with torch.no_grad():
        normal, cost, kd = pixel_levenberg_marquardt(PixelModel(views, obs, theta, 1), start.double(), 0)
        # A pixel left far from its data (its cost far above the typical one: a basin of the highlight) is
        # restarted from every candidate, all of them polished side by side, and keeps the best. The costs are
        # summed over processes, so every process restarts the same pixels.
        inside = obs.pixels[:, 0]
        typical = cost[inside].median() if bool(inside.any()) else cost.new_zeros(())
        signal = obs.sync((obs.target.double() ** 2).unflatten(0, (b, -1)).sum((1, 2)))
        stuck = inside & (cost > 9 * typical + 1e-4 * signal)
        if bool(stuck.any()):
            normal, kd = _restart_stuck(views, obs, lamb, theta, iterations, stuck, normal, kd)
        normal = torch.where(obs.pixels, normal, 0.0)
    return normal.to(dtype), kd.to(dtype)


# The dense cap screened around a stuck pixel's normals: directions within _CAP_DEGREES of the centre, about
# _CAP_SPACING degrees apart (a Fibonacci spiral, even in area); _SCREEN_KEEP of the best are polished. The
# screen renders at most _SCREEN_PIXELS pixels at a time.
# 60 degrees: with 4 lights a highlight can hold a pixel 34 degrees from its true normal (32 missed it).
_CAP_DEGREES = 60.0
_CAP_SPACING = 1.6
_SCREEN_KEEP = 6
_SCREEN_PIXELS = 1 << 16


def _cap_directions(dtype: torch.dtype, device: torch.device) -> Tensor:
    """``(D, 3)`` unit vectors within ``_CAP_DEGREES`` of ``+z``, evenly spread over the cap's area."""
    top = 1 - math.cos(math.radians(_CAP_DEGREES))  # the cap's height: its area is 2 pi top
    count = max(1, round(2 * math.pi * top / math.radians(_CAP_SPACING) ** 2))
    i = torch.arange(count, dtype=dtype, device=device) + 0.5
    z = 1 - top * i / count
    phi = i * math.pi * (3 - math.sqrt(5))  # the golden angle
    r = torch.sqrt((1 - z ** 2).clamp_min(0))
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1)


def _restart_stuck(views: Views, obs: Observations, lamb: _Lambertian, theta: dict[str, Tensor],
                   iterations: int, stuck: Tensor, normal: Tensor, kd: Tensor) -> tuple[Tensor, Tensor]:
    """Restart the ``stuck`` ``(B, H, W)`` pixels from many candidates and keep each one's best.

    Only the stuck pixels are rendered: they are packed into a ``(B, 3, 1, P)`` strip (``P`` the most stuck
    pixels of a view, the shorter views padded with pixels left out), and their candidates laid side by side
    along it: the Lambertian ones, the polished normal, and the best of a dense cap of directions around both
    (screened unpolished), all polished.
    """
    b, c0, _, h, w = lamb.candidates.shape
    k = obs.k_images
    flat = stuck.reshape(b, h * w)
    count = flat.sum(1)
    p = int(count.max())
    # The stuck pixels first in each view (a stable sort keeps their order), the rest padding.
    order = torch.sort((~flat).to(torch.int8), dim=1, stable=True).indices[:, :p]  # (B, P)
    real = torch.arange(p, device=stuck.device)[None] < count[:, None]  # (B, P)

    def pack(x: Tensor, per: int) -> Tensor:  # (per * B, C, H, W) -> (per * B, C, 1, P)
        index = order.repeat_interleave(per, 0)[:, None].expand(-1, x.shape[1], -1)
        return x.flatten(2).gather(2, index)[:, :, None]

    strip_valid = pack(obs.valid, k) & real.repeat_interleave(k, 0)[:, None, None]
    strip = obs._replace(target=pack(obs.target, k), weight=strip_valid.to(obs.weight.dtype), valid=strip_valid,
                         pixels=real[:, None, None])
    strip_kw = views.shade_kw
    if strip_kw["visibility"] is not None:
        strip_kw = {**strip_kw, "visibility": pack(strip_kw["visibility"], k)}
    strip_views = views._replace(position=views.position[..., :1, :1].expand(1, 3, 1, p), shade_kw=strip_kw)
    own = pack(normal, 1)  # (B, 3, 1, P)
    starts = [own] + [pack(lamb.candidates[:, j].double(), 1) for j in range(c0)]
    # Screen a dense cap of directions around the pixel's own normal and its trimmed Lambertian one, unpolished
    # (one render of every direction, in chunks); the best few join the starts. A highlight's basin can be a
    # few degrees wide (alpha 50: the lobe falls off within ~4 degrees of turn), narrower than any sparse ring.
    cap = _cap_directions(own.dtype, own.device)  # (D, 3) in the (t1, t2, n) frame
    screened = []
    for centre in (own, starts[1]):
        t1, t2 = tangents(centre)
        screened += [cap[j, 0] * t1 + cap[j, 1] * t2 + cap[j, 2] * centre for j in range(cap.shape[0])]
    chunk = max(1, _SCREEN_PIXELS // max(p, 1))
    costs = []
    for i in range(0, len(screened), chunk):
        part = screened[i:i + chunk]
        model = PixelModel(strip_views, strip, theta, len(part), real[:, None].repeat(1, 1, len(part)))
        costs.append(model(torch.cat(part, -1))[1].reshape(b, len(part), p))
    costs = torch.where(real[:, None], torch.cat(costs, 1), math.inf)  # (B, D, P)
    best_screened = costs.topk(_SCREEN_KEEP, dim=1, largest=False).indices  # (B, KEEP, P)
    every = torch.stack(screened, 1)[:, :, :, 0]  # (B, D, 3, P)
    for j in range(_SCREEN_KEEP):
        pick = best_screened[:, j][:, None, None].expand(b, 1, 3, p)
        starts.append(every.gather(1, pick)[:, 0, :, None])
    c = len(starts)
    side_by_side = torch.cat(starts, -1)  # (B, 3, 1, C * P)
    model = PixelModel(strip_views, strip, theta, c, real[:, None].repeat(1, 1, c))
    tried, tried_cost, tried_kd = pixel_levenberg_marquardt(model, side_by_side, iterations)
    tried_cost = torch.where(real[:, None].repeat(1, 1, c), tried_cost, math.inf).reshape(b, c, p)
    best = tried_cost.argmin(1)  # (B, P)
    pick = best[:, None, None].expand(b, 3, 1, p)
    new_normal = tried.reshape(b, 3, c, p).gather(2, pick)[:, :, 0]  # (B, 3, P)
    new_kd = tried_kd.reshape(b, 3, c, p).gather(2, pick)[:, :, 0]
    # Back into the image: padding writes the pixel it points at again (its first stuck pixel), with its own value.
    index = order[:, None].expand(b, 3, p)
    keep = real[:, None].expand(b, 3, p)
    normal_flat, kd_flat = normal.flatten(2).clone(), kd.flatten(2).clone()
    normal_flat.scatter_(2, index, torch.where(keep, new_normal, normal_flat.gather(2, index)))
    kd_flat.scatter_(2, index, torch.where(keep, new_kd, kd_flat.gather(2, index)))
    return normal_flat.reshape(b, 3, h, w), kd_flat.reshape(b, 3, h, w)


def _objective(views: Views, obs: Observations, theta: dict[str, Tensor]) -> Objective:
    """The parameters to refine and the squared error of their render."""

    def loss_fn(th) -> tuple[Tensor, Tensor]:
        m = views.material(th)
        m = Material(0.0, views.images(m.diffuse), m.specular, m.shininess)
        prediction = shade(views.images(th["normal"]), views.position, None, views.per_image, m, **views.shade_kw)
        local = (((prediction - obs.target) ** 2) * obs.weight).double().sum()  # float64: see fit_material
        total = obs.sync(local.detach()) / obs.count
        return local * (obs.world / obs.count), total

    return Objective(theta, loss_fn)


def _unit_normals(normal: Tensor, solved: Tensor) -> Tensor:
    """The parameters' normals made unit, 0 outside the solved pixels."""
    return torch.where(solved, safe_normalize(normal, dim=1), 0.0)


def _result(final: dict[str, Tensor], views: Views, obs: Observations, lamb: _Lambertian, outcome: Outcome,
            notes: list[str], init_seconds: float, start_normal: Tensor) -> NormalFit:
    """The refined parameters as a :class:`NormalFit` (``seconds`` up to the refinement's end)."""
    with torch.no_grad():
        normal = _unit_normals(final["normal"], obs.pixels)
        material = views.material(final)
        material = Material(0.0, torch.where(obs.pixels, material.diffuse, 0.0), material.specular,
                            material.shininess)
    return NormalFit(
        normal=normal, material=material, lambertian_normal=torch.where(obs.pixels, lamb.plain_normal, 0.0),
        lambertian_diffuse=torch.where(obs.pixels, lamb.plain_diffuse, 0.0), solved=obs.pixels,
        start_normal=start_normal, loss_history=outcome.loss_history, final_loss=outcome.final_loss,
        iterations=outcome.iterations, seconds=outcome.seconds, init_seconds=init_seconds,
        optimizer=outcome.optimizer, status=outcome.status, message=outcome.message, notes=notes,
        resumed_from=outcome.resumed_from)


def _lambertian(observed: Tensor, valid: Tensor, direction: Tensor, intensity: Tensor, threshold: float,
                sync, trim: int = 2,
                trim_threshold: float = 0.02) -> tuple[Tensor, Tensor, Tensor, Tensor, tuple[Tensor, Tensor], Tensor]:
    """Per-pixel least squares ``I_k / i_k = rho L_k . N`` on the lit observations.

    Args:
        observed: ``(B, K, 3, H, W)``; valid: ``(B, K, 1, H, W)`` bool; direction: ``(B, K, 3)`` unit;
        intensity: ``(B, K, 3, 1, 1)`` or ``(B, K, 3, H, W)`` the diffuse intensities reaching each pixel.

    Returns:
        ``(normal (B, 3, H, W), k_d (B, 3, H, W), solved (B, 1, H, W), candidates (B, C, 3, H, W), (normal,
        k_d), shadowed (B, K, H, W))``: the highlight-trimmed solve, the pixels solved, the other starts to restart
        from (the solve of all lit observations, then each leaving one out), the classic solve of all lit
        observations with its albedo, and the observations taken for cast shadows (dark, yet lit by the solve).
    """
    b, k, _, h, w = observed.shape
    y = observed.double()
    inten = intensity.double()
    lit_channels = inten > 0
    ratio = torch.where(lit_channels, y / torch.where(lit_channels, inten, 1.0), 0.0)
    grey = ratio.sum(2) / lit_channels.sum(2).clamp_min(1)  # (B, K, H, W): rho L.N, rho the mean albedo
    use = valid[:, :, 0] & (grey > threshold * grey.amax(1, keepdim=True)) & (grey > 0)
    d = direction.double()  # (B, K, 3)
    g, solved = _weighted_solve(use, grey, d, sync)
    lit = use
    # Other starts for the refinement to choose from where the trimmed one is far from the data: the solve of
    # all lit observations, and each solve that leaves one of them out (a highlight the trimming missed).
    others = [g] + [_weighted_solve(use & (torch.arange(k, device=use.device) != j)[None, :, None, None], grey, d,
                                    sync)[0] for j in range(k)]
    for _ in range(trim):
        # A highlight adds light a Lambertian surface cannot send: the observation brightest above the fit, when
        # it is more than ``trim_threshold`` of the albedo above it, is left out as shadows are, and the rest
        # solved again (down to 3 observations, the fewest that still determine a normal).
        above = torch.where(use, grey - torch.einsum("bhwi,bki->bkhw", g, d), -math.inf)
        worst, k_worst = above.max(1, keepdim=True)
        drop = (worst > trim_threshold * g.norm(dim=-1)[:, None]) & (sync(use.sum(1, keepdim=True)) > 3)
        if not bool(sync(drop.any().to(torch.int64))):
            break
        use = use & ~(drop & (torch.arange(k, device=use.device)[None, :, None, None] == k_worst))
        g_new, solved_new = _weighted_solve(use, grey, d, sync)
        g, solved = torch.where(drop[:, 0, ..., None], g_new, g), torch.where(drop[:, 0], solved_new, solved)
    def albedo(normal: Tensor, used: Tensor) -> Tensor:
        shading = (d[..., None, None] * normal[:, None]).sum(2).clamp_min(0)  # (B, K, H, W)
        num = sync((used[:, :, None] * ratio * shading[:, :, None]).sum(1))
        den = sync((used[:, :, None] * shading[:, :, None] ** 2).sum(1))
        return torch.where(den > 0, num / den.clamp_min(1e-300), 0.0).clamp_min(0)

    # Cast shadows: observations left out as dark although the solve lights them clearly (at five times the
    # dark threshold). They stay out of the refinement's loss too, where they would pull the normal toward the
    # shadow. The dark ones the solve finds dark or dim (attached shadows, grazing light whose noise put it
    # under the threshold) stay in: the model explains them.
    predicted = torch.einsum("bhwi,bki->bkhw", g, d)
    clearly_lit = predicted > 5.0 * threshold * grey.amax(1, keepdim=True)
    shadowed = valid[:, :, 0] & ~lit & clearly_lit & solved[:, None]
    solved = solved[:, None]
    normal = torch.where(solved, safe_normalize(g.permute(0, 3, 1, 2), dim=1), 0.0)
    plain = torch.where(solved, safe_normalize(others[0].permute(0, 3, 1, 2), dim=1), 0.0)
    candidates = torch.stack([normal] + [safe_normalize(c.permute(0, 3, 1, 2), dim=1) for c in others], 1)
    dtype = observed.dtype
    return (normal.to(dtype), albedo(normal, use).to(dtype), solved,
            torch.where(solved[:, None], candidates, 0.0).to(dtype),
            (plain.to(dtype), torch.where(solved, albedo(plain, lit), 0.0).to(dtype)), shadowed)


def _weighted_solve(use: Tensor, grey: Tensor, d: Tensor, sync) -> tuple[Tensor, Tensor]:
    """Per-pixel least squares ``grey_k = g . d_k`` over the observations ``use`` ``(B, K, H, W)``: ``g``
    ``(B, H, W, 3)`` (albedo times normal) and ``(B, H, W)`` bool, the pixels with 3 or more of them."""
    wk = use.double()
    outer = d[..., :, None] * d[..., None, :]  # (B, K, 3, 3)
    a = sync(torch.einsum("bkhw,bkij->bhwij", wk, outer))
    rhs = sync(torch.einsum("bkhw,bki->bhwi", wk * grey, d))
    # A tiny ridge keeps the solve finite where fewer than 3 lights (or coplanar ones) are lit; those pixels are
    # reported as not solved.
    eye = torch.eye(3, dtype=torch.float64, device=a.device)
    g = torch.linalg.solve(a + 1e-9 * eye, rhs[..., None])[..., 0]
    return g, (sync(wk.sum(1)) >= 3) & (g.norm(dim=-1) > 0)
