"""Sphinx configuration of the documentation site (MyST Markdown pages, autodoc API reference).

Build: ``sphinx-build -W -b html docs site`` (tests/test_docs.py does, warnings as errors).
The pages are ``docs/*.md`` as they read on GitHub: the home page is ``README.md``, and every
relative link is resolved where it points in the repository (see ``repo_links``), so one text
serves both.
"""

from __future__ import annotations

import posixpath
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"

project = "apf-envs"
author = "the apf-envs developers"
extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.viewcode"]
source_suffix = {".md": "markdown"}
exclude_patterns = ["data", "_build"]
html_theme = "furo"
html_title = "apf-envs"
myst_heading_anchors = 3
suppress_warnings = ["myst.header"]  # pages start at "#" and may skip a level, as on GitHub
autodoc_member_order = "bysource"
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_typehints = "description"
# The env manual (apf_envs/envs/manual.py) is numpydoc-shaped: these are its section names.
napoleon_numpy_docstring = True
napoleon_google_docstring = False
napoleon_custom_sections = ["Description", "Action Space", "Observation Space", "Rewards", "Costs and info",
                            "Starting State", "Episode End", "Arguments", "Randomized worlds", "Version History",
                            "Proof", "Proof of conservativeness"]
autodoc_inherit_docstrings = False  # the base classes' (Gymnasium's, PettingZoo's) are not ours

# Repository files that are site pages under another name; any other file outside docs/ a
# page links to becomes a download.
PAGES = {"README.md": "index.md", "results/table.md": "results.md"}
# ](target) or ](target "title"): the markdown links and images the pages use
LINK = re.compile(r"(\]\(\s*<?)([^)\s>#]+)(#[^)\s>]*)?(>?(?:\s+\"[^\"]*\")?\s*\))")
FENCE = re.compile(r"^```.*?^```", flags=re.M | re.S)


def _site_path(repo_path: str) -> str:
    """A repository file's path relative to docs/ (the source dir)."""
    if repo_path in PAGES:
        return PAGES[repo_path]
    if repo_path.startswith("docs/"):
        return repo_path[len("docs/"):]
    return "../" + repo_path


def repo_links(markdown: str, page_repo: str, page_site: str) -> str:
    """Point each relative link of a page (at ``page_repo`` in the repository, served as
    ``page_site`` under docs/) at the page or file it names in the repository. URLs, anchors
    and links to missing files are left alone (a missing file then fails the build)."""

    def link(m: re.Match) -> str:
        target = m.group(2)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, flags=re.I) or target.startswith("/"):
            return m.group(0)
        repo = posixpath.normpath(posixpath.join(posixpath.dirname(page_repo), target))
        if repo.startswith("..") or not (ROOT / repo).is_file():
            return m.group(0)
        rel = posixpath.relpath(_site_path(repo), posixpath.dirname(page_site) or ".")
        return f"{m.group(1)}{rel}{m.group(3) or ''}{m.group(4)}"

    out, last = [], 0
    for fence in FENCE.finditer(markdown):  # code blocks hold no links
        out.append(LINK.sub(link, markdown[last:fence.start()]) + fence.group(0))
        last = fence.end()
    return "".join(out) + LINK.sub(link, markdown[last:])


def _source_read(app, docname, source):
    """The home page is README.md (then index.md's own toctree); every page's links resolved."""
    if docname == "index":
        readme = repo_links((ROOT / "README.md").read_text(encoding="utf-8"), "README.md", "index.md")
        source[0] = readme + "\n\n" + source[0]
    else:
        source[0] = repo_links(source[0], f"docs/{docname}.md", f"{docname}.md")


def setup(app):
    app.connect("source-read", _source_read)
