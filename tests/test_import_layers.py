"""The package's modules import one another without a cycle at module level (the layers of the
package docstring; issue 24): a cycle makes the import order matter, and the issue found two."""

import ast
import pathlib

import apf_envs

ROOT = pathlib.Path(apf_envs.__file__).parent


def _module_level(body):
    """The statements run at import: into ``try``/``if``/``with`` blocks, not into functions or classes
    (their imports are lazy)."""
    for node in body:
        yield node
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            for field in ("body", "orelse", "finalbody", "handlers"):
                yield from _module_level(getattr(node, field, []))


def _graph():
    names = {}
    for f in ROOT.rglob("*.py"):
        parts = ("apf_envs",) + f.relative_to(ROOT).with_suffix("").parts
        names[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    graph = {}
    for mod, f in names.items():
        pkg = mod if f.name == "__init__.py" else mod.rsplit(".", 1)[0]
        edges = set()
        for node in _module_level(ast.parse(f.read_text()).body):
            if isinstance(node, ast.ImportFrom) and node.level:
                up = pkg.split(".")[:len(pkg.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
                subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in names]
                targets = subs or [base]  # `from . import kernel` imports the module kernel
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            edges |= {t for t in targets if t in names and t != mod}
        graph[mod] = edges
    return graph


def _cycle(graph):
    state, path = {}, []

    def visit(node):
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        state[node] = 2
        path.pop()
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_module_level_import_cycle():
    graph = _graph()
    assert "apf_envs.shield" in graph["apf_envs.cbf"] and "apf_envs.kernel" in graph["apf_envs.safe_distance"]
    assert _cycle(graph) is None
