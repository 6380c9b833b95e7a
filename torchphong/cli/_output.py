"""Checks the sub-commands run before any work: output files, the torch device, memory, the optional extras.

Each raises ``ValueError`` or ``OSError`` with a one-line message naming the option, which
:func:`torchphong.cli.main` prints before exiting with status 2.
"""

from __future__ import annotations

import torch

from .._paths import check_output_file

__all__ = ["check_output_file", "check_device", "check_memory", "available_memory", "require_mesh_extra",
           "require_fit_extra"]


def check_device(text: str, option: str = "--device") -> torch.device:
    """The torch device ``text`` names, once a tensor can be made on it.

    Raises:
        ValueError: not a device string, the ``meta`` device (it holds no values to write), or a device this
            build or machine does not have (``cuda`` on a CPU-only build, ``cuda:3`` on a one-GPU machine).
    """
    try:
        device = torch.device(text)
    except (RuntimeError, TypeError):
        raise ValueError(f"{option}: expected a torch device such as cpu, cuda or cuda:0, got {text!r}") from None
    if device.type == "meta":
        raise ValueError(f"{option}: expected a device that holds values (cpu, cuda, ...), got {text!r}")
    try:
        torch.empty(1, device=device)
    # torch reports a missing backend as AssertionError ("Torch not compiled with CUDA enabled") or RuntimeError.
    except (RuntimeError, AssertionError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{option}: device {text!r} is not available here ({reason})") from None
    return device


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux ``MemAvailable``), or ``None`` where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _gib(n: float) -> str:
    return f"{n / 2 ** 30:.1f} GiB"


def check_memory(needed: int, what: str, option: str) -> None:
    """Refuse ``needed`` bytes beyond the memory available, before anything is allocated.

    Raises:
        ValueError: naming ``option``, what needs the memory, the estimate and what is available.
    """
    available = available_memory()
    if available is not None and needed > available:
        raise ValueError(f"{option}: {what} needs about {_gib(needed)} of memory, {_gib(available)} is available")


def require_mesh_extra(command: str) -> None:
    """Raise a one-line ``OSError`` naming the ``[mesh]`` extra unless trimesh imports."""
    try:
        import trimesh  # noqa: F401
    except ImportError:
        raise OSError(f"{command} needs trimesh, the [mesh] extra: pip install 'torchphong[mesh]'") from None


def require_fit_extra(command: str) -> None:
    """Raise a one-line ``OSError`` naming the ``[fit]`` extra unless matplotlib imports (before the fit, so that
    a fit is never run only to fail on its plot)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise OSError(f"{command} needs matplotlib, the [fit] extra: pip install 'torchphong[fit]'") from None
