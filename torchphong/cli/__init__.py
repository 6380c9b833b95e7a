"""The ``torchphong`` command line: one sub-command per module in this package.

Every sub-command module defines ``register(subparsers)``, which adds its parser and sets ``run`` as the function
to call with the parsed arguments. Bad input (``ValueError``, ``TypeError``, ``OSError``, and what argparse itself
refuses) prints one line and exits with status 2, without a traceback; so does running out of memory (the commands
that allocate much estimate it first and refuse in one line: this is the fallback). Every command checks the files
it will write before any work, and none creates folders.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from collections.abc import Sequence

import torch

__all__ = ["main", "build_parser"]

# Sub-command modules, in the order ``torchphong --help`` lists them.
_COMMANDS = ("render", "fit", "normals", "export", "check", "demo", "serve_web")


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors in one line like every other error of the command line (argparse prints the
    whole usage first, which buries the line that says what is wrong)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="torchphong", description="Differentiable Phong shading for PyTorch.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in _COMMANDS:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    # The sub-commands take their descriptions from module docstrings, written in RST: --help is plain text.
    for command in sub.choices.values():
        command.description = _plain(command.description)
        command.epilog = _plain(command.epilog)
        for action in command._actions:
            action.help = _plain(action.help)
    return parser


def _plain(text: str | None) -> str | None:
    """RST inline markup as plain text: ``x`` and :func:`x` become x."""
    if text is None:
        return None
    return re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", text).replace("``", "")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except (ValueError, TypeError, OSError, KeyError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"torchphong {args.command}: error: {message}", file=sys.stderr)
        return 2
    except (MemoryError, torch.OutOfMemoryError) as exc:
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else "the allocator gave up"
        print(f"torchphong {args.command}: error: out of memory ({detail}); use a smaller --size or batch",
              file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
