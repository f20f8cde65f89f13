"""The docs: every relative link and image in README.md and docs/*.md points at a file that
exists, and the README stays a newcomer's page (under 400 lines)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
# ](target) or ](target "title"): markdown links and images alike
LINK = re.compile(r"\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^```.*?^```", flags=re.M | re.S)


def relative_links(page: Path) -> list[str]:
    text = FENCE.sub("", page.read_text(encoding="utf-8"))  # code blocks hold no links
    targets = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, flags=re.I) or target.startswith("#"):
            continue  # http(s), mailto and the like; anchors within the page
        targets.append(target.split("#", 1)[0])
    return targets


def test_the_pages_exist_and_link_somewhere():
    assert (ROOT / "README.md").is_file()
    assert len(PAGES) > 1, "docs/*.md is missing"
    assert relative_links(ROOT / "README.md")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    missing = [t for t in relative_links(page) if not (page.parent / t).exists()]
    assert not missing, f"{page.relative_to(ROOT)}: links to missing files {missing}"


def test_readme_is_under_400_lines():
    n = len((ROOT / "README.md").read_text(encoding="utf-8").splitlines())
    assert n < 400, f"README.md has {n} lines; move long sections to docs/"


def test_ruff_passes_with_the_line_length_enforced():
    """pyproject.toml's ruff settings (line-length 120 with E501 selected) hold for the tree."""
    import shutil
    import subprocess

    ruff = shutil.which("ruff")
    assert ruff, "ruff is in the dev extra"
    out = subprocess.run([ruff, "check", "--quiet", str(ROOT)], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_site_builds_with_no_warnings(tmp_path):
    """The documentation site (Sphinx + MyST, docs/conf.py) builds from scratch with warnings
    as errors: every page, every resolved link, every docstring of the API reference (the
    ``docs`` extra, part of ``dev``)."""
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-m", "sphinx", "-E", "-W", "--keep-going", "-q", "-b", "html",
                          str(ROOT / "docs"), str(tmp_path / "site")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-4000:]
    home = (tmp_path / "site" / "index.html").read_text(encoding="utf-8")
    assert "Two commands on a fresh machine" in home  # the README is the home page
    assert 'href="envs.html"' in home  # its docs/ links point at the site's pages
    manual = (tmp_path / "site" / "api" / "envs.html").read_text(encoding="utf-8")
    assert "Observation Space" in manual and "clearance[pair]" in manual  # the manual, built at import


def test_the_readme_layout_lists_every_module_and_no_other():
    """The README's Layout section names every module of the package, its subpackages, agents/,
    train/ and benchmarks/, and names no module that is not there (issue 24: it listed 6 of 9
    train scripts)."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text[text.index("## Layout"):]
    section = section[:section.find("\n## ", 5)] if "\n## " in section[5:] else section
    named = {t for t in re.findall(r"`([A-Za-z_][A-Za-z0-9_]*)`", section)}
    folders = ["apf_envs", "apf_envs/kernel", "apf_envs/envs", "agents", "train", "benchmarks"]
    modules = {f.stem for d in folders for f in (ROOT / d).glob("*.py") if f.stem != "__init__"}
    assert modules - named == set(), f"modules the README's layout does not name: {sorted(modules - named)}"
    assert named - modules == set(), f"names in the README's layout that are no module: {sorted(named - modules)}"
