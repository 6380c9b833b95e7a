r"""Normal recovery: photometric stereo with the Phong model.

``K >= 3`` images of one view, image ``k`` lit by directional light ``k`` alone. First the classic Lambertian
least-squares solve per pixel (Woodham 1980): :math:`I_k / i_k = \rho\, \hat L_k \cdot \hat N` on the lit
observations; then the full Phong model is fitted through :func:`torchphong.shade` (per-pixel normal and
:math:`k_d`, one :math:`k_s` and :math:`\alpha` per view), so that specular highlights, which the
Lambertian solve reads as extra diffuse light and turns the normals toward, are explained instead.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from .._checks import check_shape, check_tensor
from .._safe_math import safe_normalize
from ..lights import Lights
from ..material import Material
from ..shading import check_options, shade, shade_terms
from .groups import Grouping
from .inputs import NAN_POLICIES, check_choice, check_steps, finite_weight
from .least_squares import residual_per_group, search_alpha, solve_constants
from .optimization import OPTIMIZERS, Objective, load_checkpoint, make_sync, rounding_floor, run_optimizer
from .parameterization import from_alpha, from_positive, to_alpha, to_positive

__all__ = ["NormalFit", "recover_normals"]


@dataclass(eq=False)
class NormalFit:
    """What :func:`recover_normals` found.

    Attributes:
        normal: ``(B, 3, H, W)`` unit normals after the Phong refinement (0 outside ``solved``), the frame of
            the light directions.
        material: :class:`~torchphong.Material`: ``diffuse`` ``(B, 3, H, W)``, ``specular`` ``(B, 3, 1, 1)``,
            ``shininess`` ``(B, 1, 1, 1)``, ``ambient`` 0.
        lambertian_normal: ``(B, 3, H, W)`` the Lambertian least-squares normals the refinement started from.
        lambertian_diffuse: ``(B, 3, H, W)`` the Lambertian albedo.
        solved: ``(B, 1, H, W)`` bool, pixels with at least 3 lit observations (the others are left at 0).
        loss_history, final_loss, iterations, seconds, init_seconds, optimizer, status, message, notes,
        resumed_from: as in :class:`~torchphong.fit.MaterialFit`.
    """

    normal: Tensor
    material: Material
    lambertian_normal: Tensor
    lambertian_diffuse: Tensor
    solved: Tensor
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


def recover_normals(
    observed: Tensor,
    lights: Lights,
    view_direction: Tensor,
    *,
    mask: Tensor | None = None,
    model: str = "phong",
    squarings: int = 3,
    lambda_form: str = "dot",
    optimizer: str = "adam",
    steps: int | None = None,
    lr: float | None = None,
    tol: float = 1e-9,
    alpha_range: tuple[float, float] = (0.5, 1000.0),
    shadow_threshold: float = 0.02,
    nan_policy: str = "raise",
    progress: bool = True,
    callback: Callable[[int, float, Tensor], bool | None] | None = None,
    checkpoint: str | Path | None = None,
    checkpoint_every: int = 25,
    resume: str | Path | None = None,
    process_group=None,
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
        optimizer: ``"adam"`` (default, ``lr`` 0.01) or ``"lbfgs"`` for the refinement; ``steps`` default 600
            (Adam) or 150 (L-BFGS); ``steps=0`` returns the start (the Lambertian normals).
        shadow_threshold: observations below this fraction of a pixel's brightest one are treated as shadowed
            and left out of the Lambertian solve.
        callback: ``callback(iteration, loss, normal)`` after every iteration (``normal`` ``(B, 3, H, W)``, unit);
            returning True stops.
        nan_policy, progress, checkpoint, resume, process_group: as in
            :func:`~torchphong.fit.fit_material` (with a process group each process holds some of the ``K``
            images and the lights that lit them).

    Returns:
        :class:`NormalFit`: ``normal`` after the Phong refinement and ``lambertian_normal``, the start.

    Raises:
        ValueError: fewer than 3 lights, lights that are not directional, ``K`` images for another number of
            lights, NaN observations.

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
    check_choice(optimizer, "optimizer", OPTIMIZERS[1:])
    check_choice(nan_policy, "nan_policy", NAN_POLICIES)
    steps = (150 if optimizer == "lbfgs" else 600) if steps is None else steps
    # Adam, not L-BFGS, by default: with per-pixel normals L-BFGS's line search stalls at the highlights' edges
    # (where the specular gate switches) long before the normals have converged.
    lr = (0.01 if optimizer == "adam" else None) if lr is None else lr
    check_steps(steps)
    check_tensor(observed, "observed")
    check_shape(observed, "observed", ["B", "K", 3, "H", "W"])
    batch, k_images, _, height, width = observed.shape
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
    device, dtype = observed.device, observed.dtype
    n_obs = batch * k_images
    flat = observed.reshape(n_obs, 3, height, width)
    valid = torch.ones(batch, 1, height, width, dtype=torch.bool, device=device)
    if mask is not None:
        if not isinstance(mask, Tensor):
            raise TypeError(f"mask: expected a torch.Tensor, got {type(mask).__name__}")
        if mask.dim() != 4 or tuple(mask.shape[1:]) != (1, height, width) or mask.shape[0] not in (1, batch):
            raise ValueError(f"mask: expected shape ({batch}, 1, {height}, {width}), got {tuple(mask.shape)}")
        valid = valid & (mask != 0)
    valid_obs = finite_weight(flat, valid.repeat_interleave(k_images, 0), nan_policy)
    weight = valid_obs.to(dtype)
    target = torch.where(valid_obs, flat, torch.zeros((), dtype=dtype, device=device))

    # ------------------------------------------------------------------ Lambertian least squares
    t_init = time.perf_counter()
    res = lights.position.expand(batch, k_images, 4)
    direction = safe_normalize(res[..., :3], dim=-1)  # (B, K, 3)
    intensity = lights.diffuse.expand(batch, k_images, 3)
    with torch.no_grad():
        lamb_normal, lamb_kd, solved = _lambertian(target.reshape(batch, k_images, 3, height, width),
                                                  valid_obs.reshape(batch, k_images, 1, height, width),
                                                  direction, intensity, shadow_threshold, sync)
    valid_px = valid & solved
    valid_obs = valid_obs & valid_px.repeat_interleave(k_images, 0)
    weight = valid_obs.to(dtype)
    count = float(sync(valid_obs.sum().to(torch.float64) * 3))
    if count == 0:
        raise ValueError("observed: no pixel has 3 or more lit observations; no normal can be recovered")
    notes: list[str] = []
    unsolved = int(sync((valid & ~solved).sum()))
    if unsolved:
        notes.append(f"{unsolved} pixel(s) have fewer than 3 lit observations and are left at 0")

    per_image = Lights.directional(res[..., :3].reshape(n_obs, 1, 3), intensity.reshape(n_obs, 1, 3),
                                   lights.specular.expand(batch, k_images, 3).reshape(n_obs, 1, 3))
    view = view_direction.reshape(-1, 3).expand(batch, 3).repeat_interleave(k_images, 0)
    position = torch.zeros(1, 3, height, width, dtype=dtype, device=device)
    shade_kw = {"view_direction": view, "model": model, "squarings": squarings, "lambda_form": lambda_form,
                "mask": valid_obs}

    def images(normal: Tensor) -> Tensor:
        return normal.repeat_interleave(k_images, 0)

    pixel = Grouping.make("pixel", batch, k_images, height, width)
    per_view = Grouping.make("object", batch, k_images, height, width)
    signature = {"shape": list(observed.shape), "model": model, "optimizer": optimizer}
    resume_state = load_checkpoint(resume, "normals", signature) if resume is not None else None
    if resume_state is None:
        # Specular start: with the Lambertian normals fixed, k_d per pixel and k_s, alpha per view by the same
        # variable projection as fit_material.
        with torch.no_grad():
            n_img = images(lamb_normal)
            diffuse_basis = shade_terms(n_img, position, None, per_image, Material(0.0, 1.0, 0.0, 1.0),
                                        **shade_kw).diffuse
            groups = {"diffuse": pixel, "specular": per_view}

            def solve(alpha_rows: Tensor):
                spec = shade_terms(n_img, position, None, per_image,
                                   Material(0.0, 0.0, 1.0, per_view.gather(alpha_rows.reshape(-1, 1).to(dtype))),
                                   **shade_kw).specular
                bases = {"diffuse": diffuse_basis, "specular": spec}
                return solve_constants(target, weight, bases, groups, sync=sync), bases

            def evaluate(alpha_rows: Tensor) -> Tensor:
                tables, bases = solve(alpha_rows)
                return residual_per_group(target, weight, bases, groups, tables, per_view, sync)

            alpha, _ = search_alpha(evaluate, batch, alpha_range, device=device)
            tables, _ = solve(alpha)
        theta = {
            "normal": lamb_normal.clone(),
            "diffuse": from_positive(lamb_kd.double()).to(dtype),
            "specular": from_positive(tables["specular"]).to(dtype),
            "shininess": from_alpha(alpha.reshape(-1, 1)).to(dtype),
        }
    else:
        theta = {k: v.to(device) for k, v in resume_state["theta"].items()}
    init_seconds = time.perf_counter() - t_init

    def material_of(th) -> Material:
        return Material(0.0, to_positive(th["diffuse"]), per_view.gather(to_positive(th["specular"])),
                        per_view.gather(to_alpha(th["shininess"])))

    def loss_fn(th) -> tuple[Tensor, Tensor]:
        m = material_of(th)
        m = Material(0.0, images(m.diffuse), m.specular, m.shininess)
        prediction = shade(images(th["normal"]), position, None, per_image, m, **shade_kw)
        local = (((prediction - target) ** 2) * weight).double().sum()  # float64: see fit_material
        total = sync(local.detach()) / count
        return local * (world / count), total

    objective = Objective(theta, loss_fn)
    setup_seconds = time.perf_counter() - t_start
    user_callback = None
    if callback is not None:
        def user_callback(iteration: int, value: float) -> bool | None:
            current = torch.where(valid_px, safe_normalize(objective.theta["normal"].detach(), dim=1), 0.0)
            return callback(iteration, value, current)

    outcome = run_optimizer(
        objective, optimizer=optimizer, steps=steps, lr=lr, tol=tol,
        floor=rounding_floor(target, weight, count, sync), progress=progress, desc="recover_normals",
        callback=user_callback, checkpoint=checkpoint, checkpoint_every=checkpoint_every,
        checkpoint_info=("normals", signature, {}), resume_state=resume_state, process_group=process_group,
        rank=rank)
    final = objective.values()
    with torch.no_grad():
        normal = torch.where(valid_px, safe_normalize(final["normal"], dim=1), 0.0)
        material = material_of(final)
        material = Material(0.0, torch.where(valid_px, material.diffuse, 0.0), material.specular, material.shininess)
    return NormalFit(
        normal=normal, material=material, lambertian_normal=lamb_normal, lambertian_diffuse=lamb_kd,
        solved=valid_px, loss_history=outcome.loss_history, final_loss=outcome.final_loss,
        iterations=outcome.iterations, seconds=setup_seconds + outcome.seconds, init_seconds=init_seconds,
        optimizer=optimizer, status=outcome.status, message=outcome.message, notes=notes,
        resumed_from=outcome.resumed_from)


def _lambertian(observed: Tensor, valid: Tensor, direction: Tensor, intensity: Tensor, threshold: float,
                sync) -> tuple[Tensor, Tensor, Tensor]:
    """Per-pixel least squares ``I_k / i_k = rho L_k . N`` on the lit observations.

    Args:
        observed: ``(B, K, 3, H, W)``; valid: ``(B, K, 1, H, W)`` bool; direction: ``(B, K, 3)`` unit;
        intensity: ``(B, K, 3)`` diffuse intensities.

    Returns:
        ``(normal (B, 3, H, W), k_d (B, 3, H, W), solved (B, 1, H, W))``.
    """
    b, k, _, h, w = observed.shape
    y = observed.double()
    inten = intensity.double()[..., None, None]  # (B, K, 3, 1, 1)
    lit_channels = inten > 0
    ratio = torch.where(lit_channels, y / torch.where(lit_channels, inten, 1.0), 0.0)
    grey = ratio.sum(2) / lit_channels.sum(2).clamp_min(1)  # (B, K, H, W): rho L.N, rho the mean albedo
    use = valid[:, :, 0] & (grey > threshold * grey.amax(1, keepdim=True)) & (grey > 0)
    wk = use.double()
    d = direction.double()  # (B, K, 3)
    outer = d[..., :, None] * d[..., None, :]  # (B, K, 3, 3)
    a = sync(torch.einsum("bkhw,bkij->bhwij", wk, outer))
    rhs = sync(torch.einsum("bkhw,bki->bhwi", wk * grey, d))
    solved = sync(wk.sum(1)) >= 3
    # A tiny ridge keeps the solve finite where fewer than 3 lights (or coplanar ones) are lit; those pixels are
    # reported as not solved.
    eye = torch.eye(3, dtype=torch.float64, device=a.device)
    g = torch.linalg.solve(a + 1e-9 * eye, rhs[..., None])[..., 0]  # (B, H, W, 3)
    solved = solved & (g.norm(dim=-1) > 0)
    normal = safe_normalize(g.permute(0, 3, 1, 2), dim=1)
    shading = (d[..., None, None] * normal[:, None]).sum(2).clamp_min(0)  # (B, K, H, W)
    num = sync((use[:, :, None] * ratio * shading[:, :, None]).sum(1))
    den = sync((use[:, :, None] * shading[:, :, None] ** 2).sum(1))
    kd = torch.where(den > 0, num / den.clamp_min(1e-300), 0.0)
    solved = solved[:, None]
    normal = torch.where(solved, normal, 0.0)
    return normal.to(observed.dtype), kd.clamp_min(0).to(observed.dtype), solved
