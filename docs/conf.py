"""Sphinx configuration of the sb3-qprop documentation.

Build from the repository root (``.ci/run`` does, with warnings as errors)::

    python -m sphinx -W --keep-going -b html docs docs/_build/html

The pages are the markdown files of docs/, read by MyST, so that they read the same on GitHub and on the site.
"""

from pathlib import Path

from docutils import nodes
from sphinx import addnodes

import sb3_qprop

project = "sb3-qprop"
author = "sb3-qprop contributors"
copyright = "sb3-qprop contributors"
release = sb3_qprop.__version__
version = ".".join(release.split(".")[:2])

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
]

source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = [
    "_build",
    # benchmarks/analyze.py writes each grid's tables twice: table.md, and results.md with the same tables and the
    # figures. The site shows results.md; the links to a table.md become downloads of the file (see below).
    "**/table.md",
]

# MyST: the pages link to each other's sections as GitHub does, `page.md#a-heading`; generate those anchors for
# headings of every level.
myst_heading_anchors = 6

suppress_warnings = [
    # Heading levels as written for GitHub: some pages start at `##` (zoo.md, benchmarks/zoo_fallback.md) and the
    # generated benchmarks/critic.md goes from `#` to `###`. MyST warns, but renders them correctly: the first
    # heading is the page's title and the others nest below it.
    "myst.header",
]

# autodoc: the docstrings are reST field lists (`:param x:`), as in SB3, which Sphinx reads as they are.
autodoc_member_order = "bysource"
autodoc_typehints = "signature"

html_theme = "furo"
html_title = f"sb3-qprop {release}"


def _links_to_repository_files(app, doctree):
    """
    Resolve the links that read well on GitHub but have no page on the site, instead of suppressing MyST's
    ``myst.xref_missing`` for all links (which would let a broken link to a page pass):

    - a link to an excluded page (a grid's ``table.md``) becomes a download of the markdown file;
    - a link to a folder of the repository (the per-run records, ``speed_async/``) keeps its text, without a link:
      the site has no page for a folder.

    Any other link that resolves to nothing still warns, and fails the build under ``-W``.
    """
    env = app.env
    for node in list(doctree.findall(addnodes.pending_xref)):
        if node.get("reftype") != "myst":
            continue
        if node.get("refdomain") == "doc":
            docname = node["reftarget"]
            path = Path(app.srcdir, docname + ".md")
            if docname not in env.found_docs and path.is_file() and not node.get("reftargetid"):
                download = addnodes.download_reference(
                    refdomain=None,
                    reftarget="/" + docname + ".md",
                    refdoc=node.get("refdoc", env.docname),
                    reftype="myst",
                    refexplicit=node.get("refexplicit", False),
                )
                download.source, download.line = node.source, node.line
                download.extend(child.deepcopy() for child in node.children)
                node.replace_self(download)
        elif not node.get("refdomain"):
            target = node["reftarget"]
            if "#" not in target and Path(env.relfn2path(target, env.docname)[1]).is_dir():
                node.replace_self(nodes.inline("", "", *(child.deepcopy() for child in node.children)))


def setup(app):
    # before the environment's collectors (priority 500): the download collector registers the new downloads
    app.connect("doctree-read", _links_to_repository_files, priority=400)
