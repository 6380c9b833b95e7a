"""The refinement loop shared by every fit: Adam or L-BFGS, progress bar, NaN guard, checkpoints, DDP.

The fitted quantities live in a small ``nn.Module`` whose ``forward`` renders through the shading layer and
returns the loss. With a ``torch.distributed`` process group the module is wrapped in
:class:`torch.nn.parallel.DistributedDataParallel`: every process holds part of the images, DDP averages the
gradients, and each process's loss is scaled so that the average is the gradient of the loss over all images.
The loss value handed to the optimiser (L-BFGS's line search reads it) is summed over processes too, so every
process takes the same step.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

__all__ = ["OPTIMIZERS", "Objective", "Outcome", "run_optimizer", "load_checkpoint", "make_sync", "rounding_floor"]

OPTIMIZERS = ("auto", "lbfgs", "adam")
CHECKPOINT_FORMAT = "torchphong.fit/1"


def make_sync(process_group) -> tuple[Callable[[Tensor], Tensor], int, int]:
    """``(sum over processes, world size, rank)``; the identity, 1 and 0 without a process group."""
    if process_group is None:
        return (lambda t: t), 1, 0
    import torch.distributed as dist

    if not dist.is_available() or not dist.is_initialized():
        raise ValueError("process_group: torch.distributed is not initialised (call init_process_group first)")

    def sync(t: Tensor) -> Tensor:
        t = t.clone()
        dist.all_reduce(t, op=dist.ReduceOp.SUM, group=process_group)
        return t

    return sync, dist.get_world_size(process_group), dist.get_rank(process_group)


def rounding_floor(target: Tensor, weight: Tensor, count: float, sync: Callable[[Tensor], Tensor]) -> float:
    """The mean squared error that rounding alone leaves when the model fits exactly: (100 eps)^2 times the
    mean squared observation, eps that of the data type. Below it a fit has nothing left to gain."""
    eps = torch.finfo(target.dtype).eps
    mean_sq = float(sync(((target.double() * weight.double()) ** 2).sum())) / max(count, 1.0)
    return (100 * eps) ** 2 * mean_sq


class Objective(nn.Module):
    """The fitted quantities (``theta``, unconstrained) and the function that turns them into a loss.

    ``loss_fn(theta)`` returns ``(local, total)``: ``local`` is this process's share, to differentiate,
    ``total`` the (detached) loss over all processes.
    """

    def __init__(self, theta: dict[str, Tensor], loss_fn: Callable[[nn.ParameterDict], tuple[Tensor, Tensor]]):
        super().__init__()
        # Contiguous copies: L-BFGS flattens gradients with .view(-1).
        self.theta = nn.ParameterDict({k: nn.Parameter(v.detach().clone(memory_format=torch.contiguous_format))
                                       for k, v in theta.items()})
        self._loss_fn = loss_fn

    def forward(self) -> tuple[Tensor, Tensor]:
        return self._loss_fn(self.theta)

    def values(self) -> dict[str, Tensor]:
        return {k: v.detach().clone() for k, v in self.theta.items()}

    def assign(self, values: dict[str, Tensor]) -> None:
        with torch.no_grad():
            for k, v in values.items():
                self.theta[k].copy_(v)


@dataclass
class Outcome:
    loss_history: list[float] = field(default_factory=list)
    iterations: int = 0
    seconds: float = 0.0
    status: str = "max_steps"
    message: str = ""
    optimizer: str = ""
    resumed_from: int | None = None
    final_loss: float = math.nan


def _finite(values: dict[str, Tensor]) -> bool:
    return all(bool(torch.isfinite(v).all()) for v in values.values())


def _make_optimizer(name: str, params, lr: float | None) -> torch.optim.Optimizer:
    if name == "lbfgs":
        # Our own stopping rule decides; L-BFGS's absolute tolerances would stop at the tiny losses of
        # noise-free fits before the parameters have converged. max_eval: with max_iter=1 torch's default
        # (max_iter * 5 // 4 = 1 evaluation, spent on the closure) leaves the strong-Wolfe line search no
        # evaluation of its own: it can only take the unit step or none, and once the unit step fails to lower
        # the loss it returns t = 0 on every later iteration (the same direction again), a stall the stopping
        # rule then reports as converged.
        return torch.optim.LBFGS(params, lr=1.0 if lr is None else lr, max_iter=1, max_eval=25, history_size=20,
                                 line_search_fn="strong_wolfe", tolerance_grad=0.0, tolerance_change=0.0)
    return torch.optim.Adam(params, lr=0.02 if lr is None else lr)


def save_checkpoint(path: str | Path, kind: str, signature: dict, objective: Objective, optimizer, outcome: Outcome,
                    extra: dict) -> None:
    """Plain tensors and Python scalars only, so that ``torch.load(weights_only=True)`` reads it back."""
    state = {
        "format": CHECKPOINT_FORMAT,
        "kind": kind,
        "signature": signature,
        "theta": objective.values(),
        "optimizer": optimizer.state_dict(),
        "iteration": outcome.iterations,
        "loss_history": torch.tensor(outcome.loss_history, dtype=torch.float64),
        "seconds": outcome.seconds,
        "optimizer_name": outcome.optimizer,
        **extra,
    }
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)  # never leave a half-written checkpoint behind


def load_checkpoint(path: str | Path, kind: str, signature: dict) -> dict:
    """Read a checkpoint (``weights_only=True``) and check it belongs to a fit like this one."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"resume: checkpoint file {str(path)!r} does not exist")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"resume: {str(path)!r} is not a torchphong fit checkpoint")
    if state.get("kind") != kind:
        raise ValueError(f"resume: {str(path)!r} holds a {state.get('kind')} fit, this is a {kind} fit")
    if state.get("signature") != signature:
        diff = {k: (state["signature"].get(k), v) for k, v in signature.items() if state["signature"].get(k) != v}
        raise ValueError(f"resume: {str(path)!r} was written for a different fit (checkpoint, this fit): {diff}")
    return state


def run_optimizer(
    objective: Objective,
    *,
    optimizer: str,
    steps: int,
    lr: float | None,
    tol: float,
    floor: float,
    progress: bool,
    desc: str,
    callback: Callable[[int, float], bool | None] | None,
    checkpoint: str | Path | None,
    checkpoint_every: int,
    checkpoint_info: tuple[str, dict, dict] | None,
    resume_state: dict | None,
    process_group,
    rank: int,
) -> Outcome:
    """Refine ``objective.theta`` for up to ``steps`` iterations (counted from the start of the fit).

    Stops early when the loss is at most ``floor`` (what rounding alone leaves), when the loss changed by at
    most ``tol`` (relative) in 3 iterations in a row, when
    ``callback(iteration, loss)`` returns True, or when the loss is not finite: then the last parameters whose
    loss was finite are kept and the outcome says so.
    """
    from tqdm.auto import tqdm

    outcome = Outcome(optimizer=optimizer)
    model: nn.Module = objective
    if process_group is not None:
        model = nn.parallel.DistributedDataParallel(objective, process_group=process_group)
    opt = _make_optimizer(optimizer, list(objective.theta.values()), lr)
    if resume_state is not None:
        objective.assign({k: v.to(p) for k, v in resume_state["theta"].items() for p in [objective.theta[k]]})
        opt.load_state_dict(resume_state["optimizer"])
        outcome.loss_history = [float(x) for x in resume_state["loss_history"]]
        outcome.iterations = outcome.resumed_from = int(resume_state["iteration"])
        outcome.seconds = float(resume_state["seconds"])

    def closure() -> Tensor:
        opt.zero_grad(set_to_none=False)
        local, total = model()
        local.backward()
        return total

    last_good = objective.values()
    quiet = 0
    start = time.perf_counter() - outcome.seconds
    bar = tqdm(total=steps, initial=min(outcome.iterations, steps), desc=desc, disable=not progress or rank != 0,
               leave=False, dynamic_ncols=True)
    try:
        while outcome.iterations < steps:
            before = objective.values()
            loss = float(opt.step(closure))
            if not math.isfinite(loss):
                objective.assign(last_good)
                outcome.status = "nan"
                outcome.message = (f"loss became {loss} at iteration {outcome.iterations}; kept the parameters of "
                                   f"the last finite loss")
                break
            last_good = before
            prev = outcome.loss_history[-1] if outcome.loss_history else None
            outcome.loss_history.append(loss)
            outcome.iterations += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.3e}", refresh=False)
            if checkpoint is not None and checkpoint_info is not None and rank == 0 and \
                    outcome.iterations % max(checkpoint_every, 1) == 0:
                outcome.seconds = time.perf_counter() - start
                kind, signature, extra = checkpoint_info
                save_checkpoint(checkpoint, kind, signature, objective, opt, outcome, extra)
            if callback is not None and callback(outcome.iterations, loss):
                outcome.status, outcome.message = "callback", "stopped by the callback"
                break
            if loss <= floor:
                outcome.status = "converged"
                outcome.message = f"loss {loss:.3e} reached the rounding floor of the data type ({floor:.1e})"
                break
            if prev is not None and abs(prev - loss) <= tol * max(abs(prev), 1e-300):
                quiet += 1
                if quiet >= 3:
                    outcome.status = "converged"
                    # (for L-BFGS this includes a stalled line search, which finds no decrease either)
                    outcome.message = f"loss changed by at most {tol:g} (relative) in 3 iterations"
                    break
            else:
                quiet = 0
        # The parameters after the last step have not been evaluated yet: make sure they are finite.
        if outcome.status != "nan":
            with torch.no_grad():
                _, total = objective()
            outcome.final_loss = float(total)
            if not math.isfinite(outcome.final_loss) or not _finite(objective.values()):
                objective.assign(last_good)
                outcome.status = "nan"
                outcome.message = "loss became non-finite after the last step; kept the previous parameters"
                outcome.final_loss = outcome.loss_history[-1] if outcome.loss_history else math.nan
        if outcome.status == "max_steps":
            outcome.message = f"ran the {steps} iterations asked for"
    finally:
        bar.close()
    outcome.seconds = time.perf_counter() - start
    if outcome.status == "nan":
        warnings.warn(f"fit stopped: {outcome.message}", RuntimeWarning, stacklevel=3)
    if checkpoint is not None and checkpoint_info is not None and rank == 0:
        kind, signature, extra = checkpoint_info
        save_checkpoint(checkpoint, kind, signature, objective, opt, outcome, extra)
    return outcome
