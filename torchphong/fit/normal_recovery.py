r"""Normal recovery: photometric stereo with the Phong model.

``K >= 3`` images of one view, image ``k`` lit by directional light ``k`` alone. First the classic Lambertian
least-squares solve per pixel (Woodham 1980): :math:`I_k / i_k = \rho\, \hat L_k \cdot \hat N` on the lit
observations; then the full Phong model is fitted through :func:`torchphong.shade_terms` (per-pixel normal and
:math:`k_d`, one :math:`k_s` and :math:`\alpha` per view), so that specular highlights, which the Lambertian
solve reads as extra diffuse light and turns the normals toward, are explained instead. The refinement starts
from a global screen of every pixel's normal over the visible hemisphere (:mod:`.normal_screen`), under the
views' alpha and ``k_s`` from a 1-D screen over log alpha, and ends with the same screen as a check: a pixel
left in a worse basin than a screened direction is restarted from it. Each pixel's trust is reported
(:mod:`.normal_trust`). By default the refinement is a batched Levenberg-Marquardt (the pixels' normals and k_d
with the views' k_s and alpha, one step for all).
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
    normal_covariance,
    pixel_levenberg_marquardt,
    tangents,
)
from .normal_screen import candidate_terms, hemisphere, neighbours, pixel_data, screen, view_constants
from .normal_trust import (
    AMBIGUITY_CHI2,
    SUSPECT_Z,
    PixelTrust,
    chi2_quantile,
    noise_variance,
    pixel_trust,
    values_per_pixel,
)
from .optimization import Job, Objective, Outcome, make_sync, rounding_floor, run_optimizer
from .options import FitDefaults, FitOptionKeywords, FitOptions, lists_option_keywords, merge_options
from .parameterization import from_alpha, from_positive
from .pixel_strip import Strip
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
        loss_history: as in :class:`~torchphong.fit.MaterialFit`, and so are ``final_loss``, ``iterations``,
            ``seconds``, ``init_seconds``, ``optimizer``, ``message``, ``notes`` and ``resumed_from``.
        status: as in :class:`~torchphong.fit.MaterialFit`, and ``"stuck"``: the refinement converged, but
            pixels were still in a worse basin than the global screen's after two final checks (restarted).
        trusted: ``(B, 1, H, W)`` bool, pixels whose normal can be relied on: the best of the global screen, not
            ambiguous, not misfit, ``angle_sigma`` and ``profile_sigma`` at most ``trust_degrees``, and at least
            4 observations in the loss that the normal lights clearly (``N . L > 0.05``): with 3, or a 4th at
            grazing light, noise can slide the normal along an attached shadow's edge, where the linearised
            ``angle_sigma`` does not hold.
        ambiguous: ``(B, 1, H, W)`` bool, another direction (more than 3 degrees away after its polish, from a
            screened one more than 6 away) fits within 6 noise variances of the answer (the 95 % region of two
            degrees of freedom): the data cannot tell them apart, as under 3 coplanar lights.
        misfit: ``(B, 1, H, W)`` bool, the residual is far above the noise (beyond the chi-square quantile 4
            standard deviations up): light the model does not send (cast shadows it was not told of,
            interreflections, another material).
        screen_best: ``(B, 1, H, W)`` bool, the answer is no worse than the best screened direction (within the
            ambiguity tolerance).
        residual: ``(B, 1, H, W)`` the root-mean-square residual per observed value (image units).
        angle_sigma: ``(B, 1, H, W)`` degrees, the largest standard deviation of the normal's direction, from the
            pixel's Gauss-Newton block (``k_d`` eliminated, ``k_s`` and alpha held) times the noise variance;
            ``inf`` outside ``solved``.
        profile_sigma: ``(B, 1, H, W)`` degrees, the same sigma read off the cost: on the ellipses of 3 and 6
            Mahalanobis radii that the Gauss-Newton covariance draws about the normal, the lowest cost (``k_d``
            solved at each point) rises by 9 and 36 noise variances where the model is linear, and by less along
            a long, curved valley (lights close together), whose far end ``angle_sigma`` cannot see. The radius
            where the rise reaches 9 variances, over 3, times ``angle_sigma`` (so equal to it where the model is
            linear, at most twice it where the rise stays below 9 out to the second ellipse, ``inf`` where a
            point there fits as well as the answer, and outside ``solved``;
            ``torchphong.fit.normal_trust.profile_sigma``).
        observations: ``(B, 1, H, W)`` int64, the observations in the loss at each pixel.
        noise: the standard deviation per value used (``noise`` given, or estimated; at least the rounding
            level of the images' dtype).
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
    trusted: Tensor | None = None
    ambiguous: Tensor | None = None
    misfit: Tensor | None = None
    screen_best: Tensor | None = None
    residual: Tensor | None = None
    angle_sigma: Tensor | None = None
    profile_sigma: Tensor | None = None
    observations: Tensor | None = None
    noise: float = math.nan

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
    noise: float | None = None,
    trust_degrees: float = 2.0,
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
            and left out of the Lambertian solve; without ``visibility`` they are left out of the global screen
            and the refinement's loss too (shadows as missing data: attached or cast, they cannot be told apart
            without a normal, and a cast one would pull the normal away from its light).
        polish: iterations of the joint Levenberg-Marquardt polish of the start (0: none, the refinement
            starts from the trimmed Lambertian solve, and only the final check below screens). The start is made
            in this order:

            1. *Trimming*: per pixel, the Lambertian solve leaves out, as it does shadows, the observation
               brightest above its fit when it is more than 2% of the albedo above it, and solves again (twice
               at most, keeping 3 observations or more): a highlight is light a Lambertian surface cannot send.
               ``k_s`` and alpha of each view then come from the variable projection of
               :func:`~torchphong.fit.fit_material` on those normals (a coarse alpha search).
            2. *Alpha screen*: the views' alpha is chosen from a log grid of 9 values over ``alpha_range`` (and
               the one of step 1) on at most 512 pixels of each view: for each, every pixel's best direction of
               a 5-degree hemisphere with its own ``k_d`` and ``k_s`` (exact bounded least squares), then the
               view's ``k_s`` by variable projection on those normals and a second screen with it; the alpha of
               the lowest total cost wins, with its ``k_s``.
            3. *Global screen*: every pixel's normal is the best of about 2300 directions over the visible
               hemisphere (3 degrees apart), ``k_d`` in closed form for each (variable projection; the screen is
               exhaustive, so no pixel starts in a basin worse than the grid's best).
            4. *Polish*: the batched Levenberg-Marquardt of ``optimizer="lm"`` (below), in float64: every pixel's
               normal and ``k_d`` and every view's ``k_s`` and alpha in one step.
            5. *Restarts*: the screen again under the polished ``k_s`` and alpha; its best direction and the
               bottoms of up to 4 other basins (directions more than 6 degrees from the pixel's normal and from
               each other) are polished with ``k_s`` and alpha held, where their screened cost is close to the
               pixel's own, and each pixel keeps the lowest. A pixel whose cost the noise does not explain is
               also screened once without each of its observations in turn (a highlight too sharp for the grid
               hides its basin behind one observation's miss), and those screens' best directions polished too.

            After the refinement the same check runs once more (*final check*): pixels found in a worse basin
            than a polished screen direction (by more than the ambiguity tolerance) are restarted from it and the
            polish of step 4 is run again; pixels still stuck after a second check make the status ``"stuck"``.
            In these checks, a pixel whose residual is far above its view's typical one is also polished from
            rings of directions 0.25 to 2 degrees about its normal (a sharp highlight's basin can be narrower
            than any screen's grid) and from its 8 neighbours' normals, round after round while that lowers
            some pixel (a patch of such pixels fills in from its edge).
            Each pixel's trust is reported (``trusted``, ``ambiguous``, ``misfit``, ``angle_sigma``: see
            :class:`NormalFit`).
        visibility: ``(B, K, H, W)`` (batch 1 or ``B``) in [0, 1], how much of light ``k`` reaches each pixel of
            image ``k`` (shadows, as :func:`~torchphong.shade`'s ``visibility``): every render of the fit is
            shadowed by it, and the Lambertian start leaves out the observations it hides (as detected shadows)
            and reads the partly hidden ones against the light that reaches them. Default ``None``: all lit.
        noise: the standard deviation of the images' noise per value, when known; default ``None``: estimated
            from the fit (robustly: the median of the pixels' costs, each over its chi-square median). It sets
            the tolerances of ``ambiguous`` and ``misfit`` and scales ``angle_sigma``.
        trust_degrees: the largest ``angle_sigma`` and ``profile_sigma`` (degrees) of a pixel marked ``trusted``.
        options: how the fit runs, as one :class:`~torchphong.fit.FitOptions`. Default ``None``: the option
            keywords given, the others at their defaults (below).
        **overrides: the option keywords, ``optimizer`` to ``nan_policy`` below, as in
            :func:`~torchphong.fit.fit_material`: the fields of :class:`~torchphong.fit.FitOptions`, shorthand for
            ``options=FitOptions(...)``, not to be given together with ``options``.
        optimizer: the refinement: ``"lm"`` (default): batched Levenberg-Marquardt in float64, per pixel the
            normal (2 degrees of freedom, its tangent plane) and ``k_d`` (RGB), per view ``k_s`` (RGB) and
            ``log alpha``, the Jacobian by forward-mode AD through :func:`~torchphong.shade_terms`, the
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
            theta = _screen_start(views, obs, lamb, theta, alpha_range)
            theta = joint_polish(views, obs, theta, polish, alpha_range)
            normal, diffuse, _, _, _ = _restart_from_screen(views, obs, theta, polish)
            dtype = observed.dtype
            theta = {**theta, "normal": normal.to(dtype), "diffuse": from_positive(diffuse).to(dtype)}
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
    final, trust = _report(views, obs, objective.values(), outcome, notes, noise, trust_degrees, max(polish, 10),
                           alpha_range, restart=run.steps > 0)
    fit = _result(final, views, obs, lamb, outcome, notes, init_seconds, start_normal, trust)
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
        normal, kd, solved, plain, shadowed = _lambertian(
            obs.target.reshape(batch, k_images, 3, height, width), valid, direction, intensity, shadow_threshold,
            obs.sync)
    valid_px = obs.pixels & solved
    valid_obs = obs.valid & valid_px.repeat_interleave(k_images, 0)
    if visibility is None:
        # Without a visibility map, the observations the start found dark stay out of the refinement (with one,
        # the renders are shadowed by it and every observation it lets through is explained by the model).
        valid_obs = valid_obs & ~shadowed.reshape(n_obs, 1, height, width)
    count = float(obs.sync(valid_obs.sum().to(torch.float64) * 3))
    if count == 0:
        raise ValueError("observed: no pixel has 3 or more lit observations; no normal can be recovered")
    notes: list[str] = []
    unsolved = int(obs.sync((obs.pixels & ~solved).sum()))
    if unsolved:
        notes.append(f"{unsolved} pixel(s) have fewer than 3 lit observations and are left at 0")
    narrowed = obs._replace(weight=valid_obs.to(obs.target.dtype), valid=valid_obs, pixels=valid_px, count=count)
    return narrowed, _Lambertian(normal, kd, *plain), notes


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


def _screen_start(views: Views, obs: Observations, lamb: _Lambertian, theta: dict[str, Tensor],
                  alpha_range: tuple[float, float]) -> dict[str, Tensor]:
    """The start of the joint polish: the views' ``k_s`` and alpha from a 1-D screen over log alpha, every pixel's
    normal from the global screen (:mod:`.normal_screen`) under them, ``k_d`` in closed form.

    The alpha screen runs on at most ``_ALPHA_PIXELS`` pixels of each view (alpha and ``k_s`` are shared, a sample
    decides them) against a coarse hemisphere: for each alpha of a log grid over ``alpha_range`` (and the
    specular start's), ``k_s`` by variable projection on the Lambertian normals, a screen, ``k_s`` again on the
    screened normals and a second screen, whose total cost ranks that alpha.
    """
    pixels = obs.pixels[:, 0]
    k = obs.k_images
    view = views.shade_kw["view_direction"][::k]
    with torch.no_grad():
        sample = Strip.of(_spread(pixels, _ALPHA_PIXELS))
        s_views, s_obs = sample.problem(views, obs)
        data = pixel_data(views, obs, sample)
        coarse = hemisphere(_ALPHA_SCREEN_DEGREES, view)
        start_ks, start_alpha = view_constants(theta)
        lo, hi = math.log(alpha_range[0]), math.log(alpha_range[1])
        grid = [start_alpha] + [torch.full_like(start_alpha, math.exp(a))
                                for a in torch.linspace(lo, hi, _ALPHA_GRID).tolist()]
        best_total = torch.full_like(start_alpha, math.inf)
        best_ks, best_alpha = start_ks, start_alpha
        for alpha in grid:
            terms = candidate_terms(views, coarse, alpha)
            # k_s free per pixel: the screen needs no k_s of the view to find each pixel's basin at this alpha.
            found = screen(data, terms, None, coarse, obs.sync, _SEPARATION_DEGREES)
            screened = coarse.gather(1, found.best[..., None].expand(-1, -1, 3)).permute(0, 2, 1)[:, :, None]
            ks = _specular_of(s_views, s_obs, screened, alpha)
            found = screen(data, terms, ks, coarse, obs.sync, _SEPARATION_DEGREES)
            total = torch.where(sample.real, found.best_cost, 0.0).sum(1)
            better = total < best_total
            best_total = torch.where(better, total, best_total)
            best_ks = torch.where(better[:, None], ks, best_ks)
            best_alpha = torch.where(better, alpha, best_alpha)
        theta = {**theta, "specular": from_positive(best_ks).to(theta["specular"].dtype),
                 "shininess": from_alpha(best_alpha[:, None]).to(theta["shininess"].dtype)}
        everything = Strip.of(pixels)
        fine = hemisphere(_SCREEN_DEGREES, view)
        found = screen(pixel_data(views, obs, everything), candidate_terms(views, fine, best_alpha), best_ks, fine,
                       obs.sync, _SEPARATION_DEGREES)
        chosen = fine.gather(1, found.best[..., None].expand(-1, -1, 3)).permute(0, 2, 1)
        normal = everything.unpack(chosen, lamb.normal.double())
        normal = torch.where(obs.pixels, normal, 0.0)
        _, _, kd = PixelModel(views, obs, theta, 1)(normal)
    dtype = obs.target.dtype
    return {**theta, "normal": normal.to(dtype), "diffuse": from_positive(kd).to(dtype)}


def _restart_from_screen(views: Views, obs: Observations, theta: dict[str, Tensor], iterations: int,
                         noise: float | None = None, adopt_below_variances: float = 0.0,
                         rings: bool = False) -> tuple[Tensor, Tensor, Tensor, ScreenCheck, float]:
    """Screen every pixel again under the views' ``k_s`` and alpha of ``theta``, polish the screen's directions
    wherever they could hold a lower basin, and keep whichever is lowest (a polished one only when lower than the
    pixel's own cost by more than ``adopt_below_variances`` noise variances).

    Polished (``iterations`` of :func:`pixel_levenberg_marquardt`, all side by side): the screen's best direction
    where its cost is below the pixel's own (the refinement stopped short, at a kink of the model, or another
    basin is lower); and the best directions of up to ``_FAR_BASINS`` other basins (local minima of the screen
    beyond ``_SEPARATION_DEGREES`` of the normal) where their screened cost is within the ambiguity tolerance
    plus twice what the grid's spacing can cost a basin as curved as the pixel's own, or everywhere the pixel's
    own cost is above what the noise explains (``noise``: its standard deviation, default estimated), since a
    narrow basin's bottom can hide between screened directions: those pixels are also screened on a finer grid
    (``_FINE_SCREEN_DEGREES``) and without each observation in turn. With ``rings`` (the report's checks), the
    pixels above a lower floor of suspicion are also polished from rings of starts about their best normal
    (:func:`_ring_restarts`).

    Returns ``(normal (B, 3, H, W), k_d (B, 3, H, W), cost (B, H, W), check, variance)``, float64.
    """
    pixels = obs.pixels[:, 0]
    k = obs.k_images
    view = views.shade_kw["view_direction"][::k]
    with torch.no_grad():
        ks, alpha = view_constants(theta)
        normal = safe_normalize(theta["normal"].double(), dim=1)
        normal, cost, kd = pixel_levenberg_marquardt(PixelModel(views, obs, theta, 1), normal, 0)
        variance = noise_variance(cost, obs, noise, roundings=_SEARCH_ROUNDINGS)
        start_cost, adopt_below = cost, adopt_below_variances * variance
        # Suspicious: a cost the noise does not explain, and a residual above 0.1 % of the pixel's signal (below
        # that it is the views' k_s and alpha a little off, not a wrong basin); the worst _SUSPECTS of a view.
        signal = obs.sync((obs.target.double() ** 2 * obs.weight).unflatten(0, (pixels.shape[0], k)).sum((1, 2)))
        expected = variance * chi2_quantile((values_per_pixel(obs) - 5).clamp_min(1), SUSPECT_Z)
        suspicious = _worst(pixels & (cost > expected) & (cost > _SUSPECT_SHARE * signal), cost, expected)
        if rings:
            # A basin narrower than the fine grid can hold a pixel whose residual is well under 0.1 % of its
            # signal, yet far above that of the pixels around it; the ring restarts are cheap enough (a few
            # dozen polishes a pixel) to try every pixel far above the view's typical share, down to 1e-11
            # (noise-free float32 data: a wrong basin's share can be 1e-9, the typical one 1e-15).
            share = torch.where(pixels, cost / signal.clamp_min(1e-300), math.nan).flatten(1).nanmedian(1).values
            floor = (_RING_TYPICAL_TIMES * share).clamp(_RING_SUSPECT_SHARE, _SUSPECT_SHARE)[:, None, None]
            ring_suspects = _worst(pixels & (cost > expected) & (cost > floor * signal), cost, expected)
        everything = Strip.of(pixels)
        fine = hemisphere(_SCREEN_DEGREES, view)
        reference = everything.pack(normal)[:, :, 0].permute(0, 2, 1)  # (B, P, 3)
        terms = candidate_terms(views, fine, alpha)
        found = screen(pixel_data(views, obs, everything), terms, ks, fine, obs.sync,
                       _SEPARATION_DEGREES, reference, far_count=_FAR_BASINS,
                       around=neighbours(_SCREEN_DEGREES, fine.device))
        own = everything.pack(cost[:, None])[:, 0, 0]
        # What the grid can cost a basin: one as curved as the pixel's own (its Gauss-Newton curvature along its
        # stiffest turn, k_d eliminated) rises by at most curvature * r^2 at the screened direction nearest its
        # bottom, r = 0.62 of the spacing the farthest any point lies from the grid. Twice that is the margin
        # within which another basin's screened cost may hide a bottom as low as the pixel's own.
        turn = normal_covariance(views, obs, {**theta, "normal": normal.to(theta["normal"].dtype)})
        curvature = 1 / torch.linalg.eigvalsh(turn)[..., 0].clamp_min(1e-300)  # (B, H, W)
        reach = 0.62 * math.radians(_SCREEN_DEGREES)
        margin = AMBIGUITY_CHI2 * variance + 2 * everything.pack(curvature[:, None])[:, 0, 0] * reach ** 2
        flagged = everything.pack(suspicious[:, None].double())[:, 0, 0] > 0
        try_best = everything.real & (found.best_cost < own)
        try_far = everything.real[..., None] & torch.isfinite(found.far_cost) & (
            (found.far_cost < (own + margin)[..., None]) | flagged[..., None])  # (B, P, M)
        m = found.far.shape[-1]
        picks = [fine.gather(1, found.best[..., None].expand(-1, -1, 3))] + [
            fine.gather(1, found.far[..., j, None].expand(-1, -1, 3)) for j in range(m)]
        tries = [try_best] + [try_far[..., j] for j in range(m)]
        # A pixel the noise does not explain may sit beside a basin too narrow for the grid (a sharp highlight:
        # every screened direction near its bottom misses the highlight by a lot). Screened again without each
        # of its observations in turn, that one observation's miss no longer hides the basin: the best direction
        # of each such screen is polished too, on all observations.
        if bool(obs.sync(flagged.any().to(torch.int64))):
            few = Strip.of(suspicious)
            few_data = pixel_data(views, obs, few)
            few_reference = few.pack(normal)[:, :, 0].permute(0, 2, 1)
            # And once on a finer grid, its best directions other than the pixel's own (beyond a small
            # separation: a narrow basin can lie a few degrees from a wrong one).
            finest = hemisphere(_FINE_SCREEN_DEGREES, view)
            close = screen(few_data, candidate_terms(views, finest, alpha), ks, finest, obs.sync,
                           _FINE_SEPARATION_DEGREES, few_reference, far_count=_FAR_BASINS,
                           around=neighbours(_FINE_SCREEN_DEGREES, finest.device))
            for index in [close.best] + [close.far[..., j] for j in range(_FAR_BASINS)]:
                direction = finest.gather(1, index[..., None].expand(-1, -1, 3)).permute(0, 2, 1)
                picks.append(everything.pack(few.unpack(direction, normal))[:, :, 0].permute(0, 2, 1))
                tries.append(flagged)
            for j in range(k):
                without = _without_observation(few_data, j, obs.sync)
                best_j = screen(without, terms, ks, fine, obs.sync, _SEPARATION_DEGREES, few_reference).best
                direction = fine.gather(1, best_j[..., None].expand(-1, -1, 3)).permute(0, 2, 1)  # (B, 3, P')
                as_image = few.unpack(direction, normal)
                picks.append(everything.pack(as_image)[:, :, 0].permute(0, 2, 1))
                tries.append(flagged)
        picks = [x.permute(0, 2, 1) for x in picks]  # (B, 3, P) each
        zero = torch.zeros_like(cost[:, None])
        chosen = everything.unpack(torch.stack(tries, 1).any(1)[:, None].double(), zero)[:, 0] > 0
        far_normal, far_cost = torch.zeros_like(normal), torch.full_like(cost, math.inf)
        if bool(obs.sync(chosen.any().to(torch.int64))):
            polish = Strip.of(chosen)
            p_views, p_obs = polish.problem(views, obs)
            c = len(picks)
            model = PixelModel(p_views, p_obs, theta, c, polish.real[:, None].repeat(1, 1, c))
            starts = torch.cat([polish.pack(everything.unpack(x, normal)) for x in picks], -1)
            tried, tried_cost, tried_kd = pixel_levenberg_marquardt(model, starts, iterations)
            q = polish.size
            tried_cost = torch.where(polish.real.repeat(1, c), tried_cost[:, 0], math.inf)
            start_normal = normal
            for j in range(c):
                part = slice(j * q, (j + 1) * q)
                asked = everything.unpack(tries[j][:, None].double(), zero)[:, 0] > 0
                n_j = polish.unpack(tried[..., part], normal)
                kd_j = polish.unpack(tried_kd[..., part], kd)
                c_j = polish.unpack(tried_cost[:, None, part], torch.full_like(zero, math.inf))[:, 0]
                c_j = torch.where(asked, c_j, math.inf)
                if j > 0:
                    # Another basin's only if its polish stayed away from the pixel's normal.
                    away = (n_j * start_normal).sum(1) < math.cos(math.radians(_SEPARATION_DEGREES / 2))
                    better_far = away & (c_j < far_cost)
                    far_normal = torch.where(better_far[:, None], n_j, far_normal)
                    far_cost = torch.where(better_far, c_j, far_cost)
                lower = c_j < cost - adopt_below
                normal = torch.where(lower[:, None], n_j, normal)
                kd = torch.where(lower[:, None], kd_j, kd)
                cost = torch.where(lower, c_j, cost)
            # Where a far basin became the answer, the pixel's first normal is the alternative now.
            moved = (normal * start_normal).sum(1) < math.cos(math.radians(_SEPARATION_DEGREES / 2))
            far_cost = torch.where(moved, start_cost, far_cost)
            far_normal = torch.where(moved[:, None], start_normal, far_normal)
        if rings and bool(obs.sync(ring_suspects.any().to(torch.int64))):
            normal, kd, cost = _ring_restarts(views, obs, theta, ring_suspects, normal, kd, cost, adopt_below,
                                              iterations)
        grid_best = everything.unpack(found.best_cost[:, None], torch.full_like(zero, math.inf))[:, 0]
        normal = torch.where(obs.pixels, normal, 0.0)
    polished = torch.isfinite(far_cost)
    return normal, kd, cost, ScreenCheck(grid_best, far_normal, far_cost, polished, start_cost), variance


def _worst(chosen: Tensor, cost: Tensor, expected: Tensor) -> Tensor:
    """Of the ``chosen`` pixels ``(B, H, W)``, the ``_SUSPECTS`` of each view whose cost is farthest above
    ``expected``."""
    excess = torch.where(chosen, cost / expected.clamp_min(1e-300), 0.0).flatten(1)
    if excess.shape[1] > _SUSPECTS:
        cut = excess.topk(_SUSPECTS, dim=1).values[:, -1:]
        chosen = chosen & (excess >= cut).reshape(chosen.shape)
    return chosen


def _ring_restarts(views: Views, obs: Observations, theta: dict[str, Tensor], chosen: Tensor, normal: Tensor,
                   kd: Tensor, cost: Tensor, adopt_below: float | Tensor,
                   iterations: int) -> tuple[Tensor, Tensor, Tensor]:
    """The ``chosen`` pixels ``(B, H, W)`` polished again from directions on rings about their best ``normal``
    (``_RING_STARTS`` on each ring of ``_RING_DEGREES``, ``k_s`` and alpha held) and from their neighbours'
    normals, the lowest kept where it is lower than ``cost`` by more than ``adopt_below``; then, for up to
    ``_NEIGHBOUR_ROUNDS`` more rounds while some pixel moved, from the neighbours' normals again. Returns
    ``normal``, ``kd`` and ``cost`` updated.

    Near a highlight the basin of the truth can be narrower than the fine screen's spacing and lie within a
    few degrees of where the polish stopped, where neither the screens nor the polish reach it: starts close
    around the stopping point do, and cost a few dozen polishes of the few pixels far above the others. Where
    such pixels form a patch, their basins can lie farther than the rings; the answers of the pixels around the
    patch lie near them on a smooth surface, and round after round the patch fills in from its edge. (The cost
    alone decides: a neighbour's normal is a start, not a prior, so an edge of the surface is no harm.)
    """
    few = Strip.of(chosen)
    p_views, p_obs = few.problem(views, obs)
    centre = few.pack(normal)  # (B, 3, 1, P)
    t1, t2 = tangents(centre)
    starts = []
    for ring, degrees in enumerate(_RING_DEGREES):
        r = math.radians(degrees)
        for i in range(_RING_STARTS):
            # Each ring turned half a step from the last: the starts of neighbouring rings do not line up.
            phi = 2 * math.pi * (i + 0.5 * ring) / _RING_STARTS
            starts.append(math.cos(r) * centre + math.sin(r) * (math.cos(phi) * t1 + math.sin(phi) * t2))
    for _ in range(1 + _NEIGHBOUR_ROUNDS):
        starts += [few.pack(n) for n in _neighbour_normals(normal, obs.pixels[:, 0])]
        c, q = len(starts), few.size
        model = PixelModel(p_views, p_obs, theta, c, few.real[:, None].repeat(1, 1, c))
        tried, tried_cost, tried_kd = pixel_levenberg_marquardt(model, torch.cat(starts, -1), iterations)
        tried_cost = torch.where(few.real.repeat(1, c), tried_cost[:, 0], math.inf)
        best_cost, best = tried_cost.unflatten(-1, (c, q)).min(1)  # (B, P)
        pick = (best * q + torch.arange(q, device=best.device))[:, None, None].expand(-1, 3, 1, -1)
        n_best = few.unpack(tried.gather(-1, pick), normal)
        kd_best = few.unpack(tried_kd.gather(-1, pick), kd)
        c_best = few.unpack(best_cost[:, None], torch.full_like(cost[:, None], math.inf))[:, 0]
        lower = chosen & (c_best < cost - adopt_below)
        normal = torch.where(lower[:, None], n_best, normal)
        kd = torch.where(lower[:, None], kd_best, kd)
        cost = torch.where(lower, c_best, cost)
        if not bool(obs.sync(lower.any().to(torch.int64))):
            break
        starts = []
    return normal, kd, cost


def _neighbour_normals(normal: Tensor, pixels: Tensor) -> list[Tensor]:
    """The normals ``(B, 3, H, W)`` of each pixel's 8 neighbours, one tensor per offset; a pixel's own where the
    neighbour is off the image or not solved."""
    height, width = normal.shape[-2:]
    padded = torch.nn.functional.pad(normal, (1, 1, 1, 1))
    inside = torch.nn.functional.pad(pixels[:, None].to(normal.dtype), (1, 1, 1, 1)) > 0
    out = []
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if dy == dx == 1:
                continue
            shifted = padded[..., dy:dy + height, dx:dx + width]
            out.append(torch.where(inside[..., dy:dy + height, dx:dx + width], shifted, normal))
    return out


def _without_observation(data, j: int, sync):
    """``data`` (:class:`~.normal_screen.PixelData`) with observation ``j`` of every view left out."""
    keep = torch.ones(data.u1.shape[1], dtype=data.u1.dtype, device=data.u1.device)
    keep[j] = 0
    y = data.y * keep[None, :, None, None]
    u1, u2 = data.u1 * keep[None, :, None], data.u2 * keep[None, :, None]
    return data._replace(y=y, u1=u1, u2=u2, y2=data.y2 - sync(data.raw2[:, j]))


class ScreenCheck(NamedTuple):
    """What :func:`_restart_from_screen` saw, per pixel ``(B, H, W)``: the screen's best cost, and the polished
    direction farther than ``_SEPARATION_DEGREES`` from the pixel's normal (``(B, 3, H, W)``), its cost (``inf``
    where none was polished) and where one was (``polished``)."""

    grid_best: Tensor
    far_normal: Tensor
    far_cost: Tensor
    polished: Tensor
    start_cost: Tensor  # each pixel's own cost before the restart


def _spread(pixels: Tensor, most: int) -> Tensor:
    """At most ``most`` of the ``pixels`` ``(B, H, W)`` of each view, evenly spread in row-major order."""
    b = pixels.shape[0]
    flat = pixels.reshape(b, -1)
    rank = flat.cumsum(1) - 1
    count = flat.sum(1, keepdim=True)
    stride = (count + most - 1) // most
    return (flat & (rank % stride.clamp_min(1) == 0)).reshape(pixels.shape)


def _specular_of(views: Views, obs: Observations, normal: Tensor, alpha: Tensor) -> Tensor:
    """``k_s`` ``(B, 3)`` float64 of each view by variable projection, the normals ``(B, 3, 1, P)`` held (``k_d``
    per pixel, non-negative least squares), at ``alpha`` ``(B,)``."""
    k = obs.k_images
    b, _, _, p = normal.shape
    n_img = views.images(normal.to(obs.target.dtype))
    kw = {**views.shade_kw, "mask": obs.valid}
    terms = shade_terms(n_img, views.position, None, views.per_image,
                        Material(0.0, 1.0, 1.0, alpha.to(obs.target.dtype).repeat_interleave(k, 0).view(-1, 1, 1, 1)),
                        **kw)
    groups = {"diffuse": Grouping.make("pixel", b, k, 1, p), "specular": Grouping.make("object", b, k, 1, p)}
    tables = solve_constants(obs.target, obs.weight, {"diffuse": terms.diffuse, "specular": terms.specular}, groups,
                             sync=obs.sync)
    return tables["specular"]


# The global screen: directions about _SCREEN_DEGREES apart over the hemisphere facing the view; the alpha screen
# at _ALPHA_SCREEN_DEGREES on at most _ALPHA_PIXELS pixels per view, over _ALPHA_GRID values of log alpha. A
# direction counts as another basin's beyond _SEPARATION_DEGREES from the pixel's normal.
_SCREEN_DEGREES = 3.0
_ALPHA_SCREEN_DEGREES = 5.0
_ALPHA_PIXELS = 512
_ALPHA_GRID = 9
_SEPARATION_DEGREES = 6.0
_FAR_BASINS = 3
_FINE_SCREEN_DEGREES = 0.5
_FINE_SEPARATION_DEGREES = 1.0
_SUSPECTS = 1024
# Suspicious: a residual above _SUSPECT_SHARE of the pixel's signal. The ring restarts (_RING_STARTS directions
# on each ring of _RING_DEGREES about the pixel's normal) take pixels down to _RING_TYPICAL_TIMES the view's
# typical share, but not below _RING_SUSPECT_SHARE.
_SUSPECT_SHARE = 1e-6
_RING_SUSPECT_SHARE = 1e-11
_RING_TYPICAL_TIMES = 1000.0
_RING_DEGREES = (0.25, 0.5, 1.0, 2.0)
_RING_STARTS = 8
# The rounding floor of the noise estimate in the restarts' decisions (the report's is 100: noise_variance).
_SEARCH_ROUNDINGS = 10.0
_NEIGHBOUR_ROUNDS = 4


def _report(views: Views, obs: Observations, final: dict[str, Tensor], outcome: Outcome, notes: list[str],
            noise: float | None, trust_degrees: float, iterations: int, alpha_range: tuple[float, float],
            restart: bool = True) -> tuple[dict[str, Tensor], PixelTrust]:
    """Check the refined pixels against the global screen and report each pixel's trust (:mod:`.normal_trust`).

    A pixel whose polished screen direction is lower than its answer by more than the ambiguity tolerance was
    stuck: it is restarted from that direction and the views' ``k_s`` and alpha polished with all pixels again
    (:func:`joint_polish`), then checked once more. Pixels still stuck then are restarted, and the status is
    ``"stuck"`` instead of ``"converged"``. ``restart=False`` (``steps=0``: the start is returned as it is)
    reports without restarting.
    """
    dtype = obs.target.dtype
    with torch.no_grad():
        for check_round in range(2):
            normal, kd, new_cost, check, variance = _restart_from_screen(
                views, obs, final, iterations, noise, adopt_below_variances=AMBIGUITY_CHI2 if restart else math.inf,
                rings=restart)
            cost = check.start_cost
            stuck = obs.pixels[:, 0] & (new_cost < cost - AMBIGUITY_CHI2 * variance)
            count = int(obs.sync(stuck.sum()))
            if count:
                final = {**final,
                         "normal": torch.where(stuck[:, None], normal, final["normal"].double()).to(dtype),
                         "diffuse": torch.where(stuck[:, None], from_positive(kd), final["diffuse"].double()).to(dtype)}
                cost = torch.where(stuck, new_cost, cost)
            if not count or check_round == 1:
                break
            notes.append(f"{count} pixel(s) the refinement left in a worse basin than the global screen's were "
                         "restarted from it, and the views' k_s and alpha polished again")
            final = joint_polish(views, obs, final, iterations, alpha_range)
        if count:
            notes.append(f"{count} pixel(s) were still stuck after that and were restarted again")
            if outcome.status == "converged":
                outcome.status = "stuck"
                outcome.message = (f"{count} pixel(s) stayed in a worse basin than the global screen's after the "
                                   f"refinement: {outcome.message}")
        trust = pixel_trust(obs, views, final, cost, check.grid_best, check.far_cost, check.polished,
                            noise_variance(cost, obs, noise), trust_degrees)
    return final, trust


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
            notes: list[str], init_seconds: float, start_normal: Tensor, trust: PixelTrust) -> NormalFit:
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
        resumed_from=outcome.resumed_from, trusted=trust.trusted, ambiguous=trust.ambiguous, misfit=trust.misfit,
        screen_best=trust.screen_best, residual=trust.residual, angle_sigma=trust.angle_sigma,
        profile_sigma=trust.profile_sigma, observations=trust.observations, noise=trust.noise)


def _lambertian(observed: Tensor, valid: Tensor, direction: Tensor, intensity: Tensor, threshold: float,
                sync, trim: int = 2,
                trim_threshold: float = 0.02) -> tuple[Tensor, Tensor, Tensor, tuple[Tensor, Tensor], Tensor]:
    """Per-pixel least squares ``I_k / i_k = rho L_k . N`` on the lit observations.

    Args:
        observed: ``(B, K, 3, H, W)``; valid: ``(B, K, 1, H, W)`` bool; direction: ``(B, K, 3)`` unit;
        intensity: ``(B, K, 3, 1, 1)`` or ``(B, K, 3, H, W)`` the diffuse intensities reaching each pixel.

    Returns:
        ``(normal (B, 3, H, W), k_d (B, 3, H, W), solved (B, 1, H, W), (normal, k_d), shadowed (B, K, H, W))``:
        the highlight-trimmed solve, the pixels solved, the classic solve of all lit observations with its albedo,
        and the observations taken for shadows (dark: below the threshold).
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
    lit, plain_g = use, g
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

    # Shadows as missing data: every observation left out of the solve as dark stays out of the refinement's
    # loss and the global screen too. Whether it is an attached shadow (the model explains it) or a cast one
    # (it does not, and would pull the normal away from the light) cannot be told from a start that the cast
    # shadows themselves may have turned; the lit observations, 3 or more, determine the normal.
    shadowed = valid[:, :, 0] & ~lit & solved[:, None]
    solved = solved[:, None]
    normal = torch.where(solved, safe_normalize(g.permute(0, 3, 1, 2), dim=1), 0.0)
    plain = torch.where(solved, safe_normalize(plain_g.permute(0, 3, 1, 2), dim=1), 0.0)
    dtype = observed.dtype
    return (normal.to(dtype), albedo(normal, use).to(dtype), solved,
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
