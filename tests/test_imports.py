"""The library never imports the ``agents`` or ``train`` packages (issue 11, item 7): they build
on ``apf_envs``, not the other way round. Checked statically, so lazy imports count too."""

import ast
from pathlib import Path

import apf_envs

FORBIDDEN = ("agents", "train")
PACKAGE = Path(apf_envs.__file__).resolve().parent


def _imported_modules(tree: ast.AST):
    """(line, absolute top-level module name) of every import in ``tree``; relative imports stay in the package."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module.split(".")[0]


def test_library_never_imports_agents_or_train():
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) > 10, f"found only {files} under {PACKAGE}"
    bad = []
    for path in files:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        bad += [f"{path.relative_to(PACKAGE.parent)}:{line} imports {name}"
                for line, name in _imported_modules(tree) if name in FORBIDDEN]
    assert not bad, "the library must not import agents/ or train/:\n" + "\n".join(bad)


def test_pd_agent_reexported():
    import apf_envs.pd as pd
    from agents import PDAgent as A
    from agents.pd import PDAgent as B
    from apf_envs.pd import PDAgent

    assert A is PDAgent and B is PDAgent
    assert "(6a)" in pd.__doc__ and "(6a)" in PDAgent.__doc__
