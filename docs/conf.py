"""Sphinx configuration of the torchphong documentation site.

Why Sphinx (and not MkDocs): the docstrings are Google style (``Args:``, ``Returns:``, ``Example:``) with
reStructuredText inline markup (double-backquoted literals, ``:func:``, ``:class:``, ``:math:`` roles).
Sphinx's autodoc with napoleon renders exactly that and resolves every role into a checked cross-reference,
so a broken reference is a build warning (and the build runs with warnings as errors); MkDocs' mkdocstrings
would show those roles as raw text. myst-parser lets the narrative pages stay Markdown, readable on GitHub
as they are, and furo is a theme that ships its assets (no fonts or scripts fetched at build time).

Build: ``sphinx-build -W --keep-going -b html docs docs/_build/html`` (``tests/test_docs_site.py`` runs it).
Offline: no intersphinx, nothing fetched at build time. The few docstrings with ``:math:`` are typeset by
MathJax, which the reader's browser loads when it opens such a page (offline, the TeX source shows).
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torchphong  # noqa: E402

project = "torchphong"
author = "the torchphong authors"
copyright = "the torchphong authors"
release = version = torchphong.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "myst_parser",
]

source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]

# Markdown: heading anchors for links like ``tensors.md#numerics``; ``$...$`` stays literal text.
myst_heading_anchors = 3
myst_enable_extensions = ["colon_fence"]

# autodoc: members in source order, the signature's types in the description (napoleon's Args: lists).
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_typehints_format = "short"
autodoc_default_options = {"members": True, "undoc-members": True}
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
napoleon_use_ivar = True
# Every cross-reference is checked: one that does not resolve is a warning, so with -W an error.
nitpicky = True
# Names from other libraries have no target here (no intersphinx: the build is offline); every name of this
# project must resolve.
nitpick_ignore_regex = [
    ("py:.*", r"(torch|numpy|np|kornia|trimesh|onnx|onnxruntime|PIL|pathlib|os|typing|collections|dataclasses"
              r"|scipy|matplotlib|subprocess)(\..*)?"),
    ("py:class", r"Tensor|Module|Path|PinholeCamera|Trimesh|ndarray|dtype|device"),
    # an internal type in a documented signature (WebRuntime.routes)
    ("py:class", r"torchphong\.onnx\.web_server\.Route"),
]

html_theme = "furo"
html_title = f"torchphong {release}"
html_static_path: list[str] = []
html_show_sourcelink = False
