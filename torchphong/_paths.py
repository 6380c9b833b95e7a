"""Checks of the files torchphong writes, made before the work that produces them (library and command line)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["check_output_file"]


def check_output_file(path: str | os.PathLike, option: str) -> Path:
    """The file ``option`` names, once it is known that it can be written; nothing is created.

    Every writer refuses a folder that does not exist (none creates folders), so a typo in a path fails
    before the work, not after it.

    Args:
        path: the file to write.
        option: the name of the argument or option that gave it, for the message.

    Raises:
        ValueError: the path is a folder, its folder does not exist or is not a folder, or the file or its
            folder is not writable.

    Example:
        >>> import tempfile
        >>> check_output_file(os.path.join(tempfile.gettempdir(), "x.png"), "--out").name
        'x.png'
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{option}: expected a file to write, got the folder {str(path)!r}")
    folder = path.parent
    if not folder.exists():
        raise ValueError(f"{option}: folder {str(folder)!r} does not exist (create it first)")
    if not folder.is_dir():
        raise ValueError(f"{option}: expected {str(folder)!r} to be a folder, got a file")
    if path.exists() and not os.access(path, os.W_OK):
        raise ValueError(f"{option}: file {str(path)!r} is not writable")
    if not path.exists() and not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{option}: folder {str(folder)!r} is not writable")
    return path
