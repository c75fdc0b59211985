"""Sphinx configuration of kdrc's documentation site (``make docs``).

The pages are MyST markdown (``docs/*.md``) and a few reStructuredText pages whose
content is generated from the code by ``docs/_ext/kdrc_docs.py`` (the TOML, CLI
and API references). The gallery's scripts are in ``examples/gallery/`` and are
executed by sphinx-gallery at every build whose scripts changed.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE / "_ext"))
sys.path.insert(0, str(ROOT / "src"))  # the checkout's kdrc, installed or not
os.environ.setdefault("MPLBACKEND", "Agg")

import kdrc  # noqa: E402

project = "kdrc"
author = "the kdrc developers"
copyright = "the kdrc developers"
release = kdrc.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "numpydoc",
    "sphinx_gallery.gen_gallery",
    "kdrc_docs",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = [
    "_build",
    "**.ipynb_checkpoints",
    "gallery/*.md5",
    "gallery/*.py",
    "gallery/*.ipynb",
    "gallery/*.zip",
]
templates_path: list[str] = []

# ---- MyST: $...$ and $$...$$ math, heading anchors for links like page.md#section
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

# ---- autodoc / autosummary / numpydoc
autosummary_generate = False  # the stub pages are written by kdrc_docs (reference/generated/)
autodoc_default_options = {"member-order": "bysource"}
autodoc_typehints = "none"  # the numpydoc sections say the types; signatures stay short
numpydoc_show_class_members = False  # autodoc's :members: documents them
numpydoc_class_members_toctree = False
numpydoc_validation_checks: set[str] = set()

# ---- sphinx-gallery: examples/gallery/*.py executed into docs/gallery/
sphinx_gallery_conf = {
    "examples_dirs": str(ROOT / "examples" / "gallery"),
    "gallery_dirs": "gallery",
    "filename_pattern": r"/plot_",
    "download_all_examples": False,
    "remove_config_comments": True,
    "within_subsection_order": "FileNameSortKey",
    "matplotlib_animations": False,
    "reset_modules": ("matplotlib",),
    "abort_on_example_error": True,
    "show_memory": False,
}

# ---- HTML
html_theme = "pydata_sphinx_theme"
html_title = f"kdrc {release}"
html_theme_options = {
    "navigation_with_keys": False,
    "show_toc_level": 2,
    "header_links_before_dropdown": 6,
    "secondary_sidebar_items": ["page-toc"],
    "footer_start": ["copyright"],
    "footer_end": ["sphinx-version"],
}
# the left bar lists a section's pages: only the gallery and the API reference have them
html_sidebars = {
    "*": [],  # top-level pages (a Sphinx "*" does not cross "/")
    "reference/toml": [],
    "reference/cli": [],
    "gallery/**": ["sidebar-nav-bs"],
    "reference/api": ["sidebar-nav-bs"],
    "reference/generated/*": ["sidebar-nav-bs"],
}
html_extra_path = ["problem.schema.json"]  # the schema beside the pages, for editors
html_show_sourcelink = False

# "--lower" must stay two hyphens (the CLI reference), not become an en dash
smartquotes = False
