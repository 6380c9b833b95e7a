"""What the sub-commands share: the checks they run before any work (output files, the torch device, memory,
the optional extras) and the progress line of a long stage.

Each check raises ``ValueError`` or ``OSError`` with a one-line message naming the option, which
:func:`torchphong.cli.main` prints before exiting with status 2.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import torch

from .._paths import check_output_file

__all__ = ["check_output_file", "check_device", "check_memory", "check_image_memory", "available_memory",
           "cast_bytes_per_pixel", "size_text", "require_mesh_extra", "require_fit_extra", "stage", "Stage"]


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
    if device.type == "mps" and not torch.backends.mps.is_available():
        # torch's own message is a paragraph on dispatch keys; this is what it means.
        raise ValueError(f"{option}: device {text!r} is not available here (this torch build or machine has no "
                         "MPS, the Apple GPU backend)")
    try:
        torch.empty(1, device=device)
    # torch reports a missing backend as AssertionError ("Torch not compiled with CUDA enabled") or RuntimeError.
    except (RuntimeError, AssertionError) as exc:
        raise ValueError(f"{option}: device {text!r} is not available here ({_first_sentence(exc)})") from None
    return device


def _first_sentence(exc: BaseException, limit: int = 120) -> str:
    """The first sentence of an exception's message, at most ``limit`` characters: torch's messages for a missing
    backend run to several sentences and a list of every dispatch key, and the error is one line."""
    text = str(exc).strip()
    if not text:
        return type(exc).__name__
    sentence = re.split(r"(?<=[.!?])\s|\n", text, maxsplit=1)[0].rstrip(".")
    return sentence if len(sentence) <= limit else sentence[:limit - 3].rstrip() + "..."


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


# trimesh's numpy intersector needs about 7.5 KB per pixel while it casts one view (measured on the default
# scene; Embree's working memory is small beside the picture's), rounded up.
NUMPY_CAST_BYTES_PER_PIXEL = 8000


def cast_bytes_per_pixel(backend: str) -> int:
    """The ray caster's working memory per pixel of one view with ``backend`` (``auto``: Embree if installed)."""
    from ..gbuffer import available_backends

    numpy_cast = backend == "numpy" or (backend == "auto" and "embree" not in available_backends())
    return NUMPY_CAST_BYTES_PER_PIXEL if numpy_cast else 0


def size_text(height: int, width: int) -> str:
    """An image size as ``--size`` takes it, labelled: ``"128 x 192 (H x W)"``."""
    return f"{height} x {width} (H x W)"


def check_image_memory(height: int, width: int, images: int, bytes_per_pixel: int, *, shared_per_pixel: int = 0,
                       what: str = "view", images_option: str = "--views") -> None:
    """Refuse ``images`` pictures of ``height x width`` pixels beyond the memory available, before any allocation.

    The estimate is ``height * width * (images * bytes_per_pixel + shared_per_pixel)`` bytes: each command passes
    its own measured figures (peak memory per pixel of one picture, and what one pass needs once whatever the
    count, such as a ray caster's working arrays). The message blames the option at fault: ``--size`` when one
    picture alone does not fit, else ``images_option``.

    Raises:
        ValueError: naming the option, the pixels and pictures, the estimate and what is available.
    """
    pixels = height * width
    needed = pixels * (images * bytes_per_pixel + shared_per_pixel)
    available = available_memory()
    if available is None or needed <= available:
        return
    one = pixels * (bytes_per_pixel + shared_per_pixel)
    option = "--size" if images == 1 or one > available else images_option
    count = f"{images} {what}{'s' if images != 1 else ''}"
    check_memory(needed, f"{size_text(height, width)} pixels, {count}", option)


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


# A stage shows its progress line once it has run this long: short stages stay quiet.
PROGRESS_DELAY = 1.0
# How often a stage's line is redrawn while no step completes, so that a long step still shows its time passing.
_TICK_SECONDS = 0.5


class Stage:
    """A running stage: :meth:`step` after each of its ``total`` steps; :attr:`seconds` its time once done."""

    def __init__(self, bar) -> None:
        self._bar = bar
        self._lock = threading.Lock()
        self.seconds = 0.0

    def step(self, n: int = 1) -> None:
        with self._lock:
            self._bar.update(n)

    def _tick(self) -> None:
        with self._lock:
            self._bar.update(0)  # redraws once PROGRESS_DELAY has passed, as tqdm's delay rule says


@contextmanager
def stage(name: str, total: int = 1, unit: str = "step", *, show: bool = True) -> Iterator[Stage]:
    """Run one stage of a command under a progress line (tqdm, on stderr) that covers all of it.

    The line appears once the stage has run :data:`PROGRESS_DELAY` seconds and is redrawn while it runs, so a
    long single step shows its elapsed time. The stage's :attr:`Stage.seconds` is read from the same bar at the
    end, so the time a command prints is the span its bar showed; without ``show`` (``--quiet``) no line is
    drawn and the time comes from ``time.perf_counter`` over the same span.
    """
    from tqdm.auto import tqdm

    start = time.perf_counter()
    # miniters=0: tqdm otherwise learns a step count between redraws, and the ticker's empty updates stop drawing;
    # smoothing=0: the rate over the whole stage (the redraws would make tqdm's moving average a rate per tick).
    bar = tqdm(total=total, desc=name, unit=unit, delay=PROGRESS_DELAY, miniters=0, smoothing=0, disable=not show,
               leave=True)
    done = Stage(bar)
    stop = threading.Event()
    ticker = None
    if show:
        def tick() -> None:
            while not stop.wait(_TICK_SECONDS):
                done._tick()
        ticker = threading.Thread(target=tick, name=f"torchphong-progress-{name}", daemon=True)
        ticker.start()
    try:
        yield done
    finally:
        stop.set()
        if ticker is not None:
            ticker.join()
        done.seconds = bar.format_dict["elapsed"] if show else time.perf_counter() - start
        bar.close()
