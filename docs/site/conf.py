"""Sphinx configuration of the marvl_envs docs site (build: bash scripts/docs.sh).

Pages are MyST Markdown. Everything that restates the code or the registry (task lists, cameras, reward modes,
gym.make options, the CLI, the RL tables) is generated at build time by ``_ext/marvl_docgen.py`` into
``_generated/`` (git-ignored) and included by the hand-written pages, so it cannot be hand-edited or go stale.
The build is offline: no intersphinx, no remote images or fonts (furo ships its own assets).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
sys.path.insert(0, str(HERE / "_ext"))
sys.path.insert(0, str(REPO))  # the source tree's marvl_envs (also what an editable install points at)
os.environ.setdefault("COLUMNS", "100")  # argparse usage lines in the CLI reference: the same width everywhere

import marvl_envs  # noqa: E402

project = "marvl_envs"
author = "marvl_envs contributors"
copyright = "marvl_envs contributors"
release = marvl_envs.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "marvl_docgen",
]
source_suffix = {".md": "markdown"}
root_doc = "index"
# _generated/ holds include fragments, not pages of their own
exclude_patterns = ["_build", "_generated", "Thumbs.db", ".DS_Store"]

# --- MyST -------------------------------------------------------------------------------------------------------
myst_enable_extensions = ["colon_fence", "attrs_inline", "deflist"]
# every heading down to ### gets an anchor, so [text](page.md#a-heading) is checked like a page link:
# a link to a missing page or anchor is a myst.xref_missing warning, which -W turns into an error
myst_heading_anchors = 3

# --- internal link checking ---------------------------------------------------------------------------------------
# `sphinx-build -b linkcheck` would try the network, which the build must not need. Instead every internal
# reference is checked by the html build itself under -W: MyST links to pages/anchors (above), and nitpicky
# mode for Python cross-references. References to other projects (numpy, gymnasium, ...) cannot resolve
# without intersphinx (network), so only marvl_envs' own names are held to it.
nitpicky = True
nitpick_ignore_regex = [
    (r"py:.*", r"(?!marvl_envs\b).*"),  # anything outside the package
    (r"py:.*", r"marvl_envs\..*\.(NDArray|Any)"),
]

# --- autodoc ------------------------------------------------------------------------------------------------------
autodoc_default_options = {"members": True, "show-inheritance": True, "member-order": "bysource"}
autodoc_typehints = "description"
autodoc_typehints_format = "short"
autodoc_preserve_defaults = True
autodoc_inherit_docstrings = False  # gymnasium's own Env.step/reset docstrings are not ours (nor valid RST)
autodoc_class_signature = "separated"
# the docs build imports marvl_envs but no RL library: ray is not in the venv (scripts/test.sh overlays it) and
# stable_baselines3 would pull in torch; their classes are stand-ins here (importing marvl_envs is torch-free)
autodoc_mock_imports = ["ray", "stable_baselines3"]
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False

# --- HTML ---------------------------------------------------------------------------------------------------------
html_theme = "furo"
html_title = f"marvl_envs {release}"
html_static_path: list[str] = []
html_show_sourcelink = False
html_last_updated_fmt = None
pygments_style = "sphinx"
