"""The layering rule, checked on the import graph: storage -> model -> curator -> jobs -> api.

Each layer imports only itself and the layers to its left; ``curator/cli/`` (the composition root) is
the only code that may import every layer, and no other module imports it. Every import counts:
top-level and function-level ones, ``TYPE_CHECKING`` blocks, relative imports, and
``__import__("x")`` / ``importlib.import_module("x")`` with a literal name. Third-party frameworks
are held to their layer too (no torch in storage, FastAPI only in api, Typer only in the CLI), and
the packages must not import each other in a circle.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAYERS = ("storage", "model", "curator", "jobs", "api")  # bottom to top
RANK = {name: i for i, name in enumerate(LAYERS)}
ROOT = "curator.cli"  # the composition root
# third-party package -> the lowest layer that may import it (ROOT: only the composition root)
THIRD_PARTY_FLOOR = {"torch": "model", "ray": "curator", "httpx": "curator", "fastapi": "api",
                     "starlette": "api", "uvicorn": ROOT, "typer": ROOT}


@dataclass(frozen=True)
class Import:
    path: Path  # the importing file
    line: int
    source: str  # the importing module, dotted
    target: str  # the imported module, dotted


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def in_root(module: str) -> bool:
    return module == ROOT or module.startswith(ROOT + ".")


def node_of(module: str) -> str:
    """The package a module belongs to in the layer graph: its layer, or the composition root."""
    return ROOT if in_root(module) else module.split(".")[0]


def _literal_import_call(node: ast.Call) -> str | None:
    f = node.func
    name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
    if name in ("__import__", "import_module") and node.args and isinstance(node.args[0], ast.Constant) \
            and isinstance(node.args[0].value, str):
        return node.args[0].value
    return None


def imports_of(path: Path, source: str | None = None) -> list[Import]:
    """Every import in the file at ``path`` (module ``source``, default: its name in the repository)."""
    source = source or module_name(path)
    package = source if path.name == "__init__.py" else source.rpartition(".")[0]
    found: list[Import] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolved against this module's package
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                targets = [".".join([*base, node.module] if node.module else base)]
            else:
                targets = [node.module or ""]
        elif isinstance(node, ast.Call) and (name := _literal_import_call(node)):
            targets = [name]
        else:
            continue
        found += [Import(path, node.lineno, source, t) for t in targets if t and t != "__future__"]
    return found


def all_imports() -> list[Import]:
    paths = [p for layer in LAYERS for p in sorted((REPO / layer).rglob("*.py"))]
    return [imp for path in paths for imp in imports_of(path)]


def violation(imp: Import) -> str | None:
    """Why ``imp`` breaks the rule, or None."""
    src, target_top = imp.source, imp.target.split(".")[0]
    if in_root(src):
        return None
    if in_root(imp.target):
        return "imports the composition root"
    src_rank = RANK[src.split(".")[0]]
    if target_top in RANK and RANK[target_top] > src_rank:
        return f"{src.split('.')[0]} may not import the higher layer {target_top}"
    floor = THIRD_PARTY_FLOOR.get(target_top)
    if floor == ROOT:
        return f"{target_top} belongs to the composition root"
    if floor is not None and RANK[floor] > src_rank:
        return f"{target_top} may be imported from {floor} upwards only"
    return None


def test_imports_only_go_down_the_layers():
    bad = [f"{imp.path.relative_to(REPO)}:{imp.line}: imports {imp.target} ({why})"
           for imp in all_imports() if (why := violation(imp))]
    assert not bad, "imports against the layering rule:\n" + "\n".join(bad)


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one node (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles_between_packages():
    edges: dict[str, set[str]] = defaultdict(set)
    example: dict[tuple[str, str], Import] = {}
    for imp in all_imports():
        a = node_of(imp.source)
        if imp.target.split(".")[0] not in RANK:
            continue  # third-party or standard library
        b = node_of(imp.target)
        if a != b:
            edges[a].add(b)
            example.setdefault((a, b), imp)
    msgs = []
    for comp in _cycles(edges):
        links = [example[(a, b)] for a in comp for b in comp if (a, b) in example]
        msgs.append(" <-> ".join(comp) + ": " + "; ".join(
            f"{i.path.relative_to(REPO)}:{i.line} imports {i.target}" for i in links))
    assert not msgs, "import cycles between packages:\n" + "\n".join(msgs)


def test_the_checker_sees_every_kind_of_import(tmp_path):
    """The rule would be toothless if the parser missed function-level or dynamic imports."""
    mod = tmp_path / "probe.py"
    mod.write_text("from typing import TYPE_CHECKING\n"
                   "if TYPE_CHECKING:\n    from api.app import create_app\n"
                   "def f():\n    import jobs.queue\n    from .settings import Settings\n"
                   "    __import__('model.hivt')\n    import torch\n")
    found = {(i.line, i.target, violation(i) is not None) for i in imports_of(mod, "storage.probe")}
    assert found >= {(3, "api.app", True), (5, "jobs.queue", True), (6, "storage.settings", False),
                     (7, "model.hivt", True), (8, "torch", True)}
    assert violation(Import(mod, 1, "jobs.worker", "curator.cli.wiring")) == "imports the composition root"
    assert violation(Import(mod, 1, "curator.cli.wiring", "api.app")) is None
    assert violation(Import(mod, 1, "api.app", "storage.catalogue")) is None
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]
