"""Sphinx configuration of qpbench's documentation: MyST Markdown pages, the API reference from
the docstrings of the public API (docs/api.md), the committed reports as a gallery.

Build: ``pip install -e ".[docs]"`` then ``sphinx-build -W -b html docs DIR``."""

from qpbench.core.version import __version__

project = "qpbench"
author = "qpbench developers"
copyright = "qpbench developers"
release = version = __version__

extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.mathjax"]
source_suffix = {".md": "markdown"}
myst_enable_extensions = ["dollarmath", "colon_fence"]
myst_heading_anchors = 3
exclude_patterns = ["_build", "conftest.py"]
html_theme = "furo"
html_title = f"qpbench {release}"

autodoc_typehints = "description"
autodoc_member_order = "bysource"
autodoc_default_options = {"members": False}
