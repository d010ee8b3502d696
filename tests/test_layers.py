"""The layer rule holds: imports only go down, and no module imports itself back through others.

Every ``import`` and ``from ... import`` statement of every module under ``btfdist/`` counts, also those
inside functions (a lazy import is still a dependency). The layers, bottom up (``../shared/DESIGN.md``
section 3): errors, profiling and the version are leaves; ``linalg`` is pure math; ``model`` is the data
model; ``io`` files; ``graph`` dask graphs; ``synth`` and ``viz`` generate and draw data; ``config`` and
``options`` the options; ``runtime`` clusters and the distributed side of a run; ``pipeline`` the block
factorization and evaluation; ``methods`` the registered methods; ``api`` the front door; ``cli`` the
command line, ``bench`` the sweeps.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import btfdist

PACKAGE = Path(btfdist.__file__).parent

#: What each top-level part of the package may import (besides itself and the leaves).
LEAVES = {"errors", "profiling", "_version"}
ALLOWED = {
    "linalg": set(),
    "model": set(),
    "io": {"model", "linalg"},
    "graph": {"linalg", "io"},
    "synth": {"model", "io", "linalg"},
    "viz": {"model", "io"},
    "config": {"linalg", "model"},
    "options": {"config", "linalg"},
    "runtime": {"config", "linalg", "io"},
    "pipeline": {"options", "config", "linalg", "model", "io", "graph", "runtime", "viz"},
    "methods": {"pipeline", "options", "config", "linalg", "model", "io", "graph", "runtime"},
    "estimator": {"config", "linalg"},
    "api": {"methods", "pipeline", "options", "config", "io", "runtime", "model"},
    "cli": {"api", "methods", "pipeline", "options", "config", "io", "model", "runtime", "synth", "viz", "bench"},
    "bench": {"linalg", "model", "synth"},
    "btf": {"model", "io", "synth", "viz"},   # the facade of earlier import paths
    "__main__": {"cli"},
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """The btfdist modules ``path`` imports, as absolute dotted names."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "btfdist":
                continue
            for alias in node.names:   # `from . import progress` imports the module btfdist.progress
                sub = f"{target}.{alias.name}"
                found.add(sub if _exists(sub) else target)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.split(".")[0] == "btfdist")
    found.discard(name)
    return found


def _exists(dotted: str) -> bool:
    path = PACKAGE.parent.joinpath(*dotted.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _part(dotted: str) -> str:
    parts = dotted.split(".")
    return parts[1] if len(parts) > 1 else ""


GRAPH = {_module_name(p): _imports(p) for p in sorted(PACKAGE.rglob("*.py"))}


@pytest.mark.parametrize("module", sorted(m for m in GRAPH if m != "btfdist"))
def test_imports_only_go_down(module):
    part = _part(module)
    assert part in ALLOWED or part in LEAVES, f"{module}: a part the layer table does not know; add it"
    allowed = {part} | LEAVES | ALLOWED.get(part, set())
    if part in LEAVES:
        allowed = {part}
    wrong = sorted(t for t in GRAPH[module] if _part(t) not in allowed and t != "btfdist._version")
    assert not wrong, f"{module} imports {wrong}, above or beside its layer ({part})"


def test_nothing_imports_api_or_cli():
    for module, targets in GRAPH.items():
        if _part(module) in ("cli", "api") or module == "btfdist" or module.endswith("__main__"):
            continue
        assert not {t for t in targets if _part(t) in ("api", "cli")}, module


def test_no_import_circles():
    """No module reaches itself through the modules it imports (package ``__init__`` files count as the
    modules they are)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for target in sorted(GRAPH.get(node, ())):
            if target == "btfdist":   # the root package's lazy front door is not a dependency of a layer
                continue
            if state.get(target) == 1:
                cycle = stack[stack.index(target):] + [target]
                pytest.fail("import circle: " + " -> ".join(cycle))
            if state.get(target) is None:
                visit(target)
        stack.pop()
        state[node] = 2

    for module in sorted(GRAPH):
        if state.get(module) is None:
            visit(module)


def test_the_walk_sees_the_layers():
    """The test reads real imports: the graph is not empty and knows a few edges that must exist."""
    assert "btfdist.linalg.empca" in GRAPH["btfdist.graph.compress"]
    assert "btfdist.pipeline.pca" in GRAPH["btfdist.methods.pca"]
    assert len(GRAPH) > 60
