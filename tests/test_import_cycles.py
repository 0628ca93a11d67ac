"""No import cycle between the packages of src/cokoslam (lazy imports inside functions included), every
import pointing down the documented layers, and docs/architecture.md drawing those layers."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "src" / "cokoslam"
ARCHITECTURE = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"

# The layers, top to bottom: a package imports only from layers below its own (so nothing in one
# layer imports another in it: server and agent never import each other).
LAYERS = (
    ("__main__",),
    ("cli",),
    ("launch", "export", "viewer"),
    ("evaluation",),
    ("agent", "server"),
    ("losses",),
    ("config", "datasets", "features", "live", "rasterizer", "synth", "transport"),
    ("errors", "fileio", "gaussians", "geometry", "progress", "threads", "types"),
)


def package_edges(root: Path) -> dict[str, set[str]]:
    """package -> the cokoslam packages (or top-level modules) its files import."""
    edges: dict[str, set[str]] = defaultdict(set)
    for path in root.rglob("*.py"):
        pkg = path.relative_to(root).parts[0].removesuffix(".py")
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("cokoslam."):
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names if a.name.startswith("cokoslam.")]
            else:
                continue
            for name in names:
                target = name.split(".")[1]
                if target != pkg:
                    edges[pkg].add(target)
    return dict(edges)


def cycles(edges: dict[str, set[str]]) -> list[tuple[str, str]]:
    """Pairs (a, b) with a path a -> b and b -> a."""
    def reaches(a: str, b: str) -> bool:
        seen, todo = set(), [a]
        while todo:
            for n in edges.get(todo.pop(), ()):
                if n == b:
                    return True
                if n not in seen:
                    seen.add(n)
                    todo.append(n)
        return False

    return sorted({tuple(sorted((a, b))) for a in edges for b in edges[a] if reaches(b, a)})


def test_no_package_level_cycle():
    assert cycles(package_edges(ROOT)) == []


def test_a_planted_cycle_is_found():
    edges = package_edges(ROOT)
    edges.setdefault("geometry", set()).add("launch")  # geometry is imported (indirectly) by launch
    assert ("geometry", "launch") in cycles(edges)


def layer_of(name: str) -> int:
    for i, layer in enumerate(LAYERS):
        if name in layer:
            return i
    raise AssertionError(f"cokoslam.{name} is in no layer of LAYERS: add it where it belongs")


def upward_imports(edges: dict[str, set[str]]) -> list[tuple[str, str]]:
    """Edges (a, b) where a does not sit above b."""
    return sorted((a, b) for a in edges for b in edges[a] if layer_of(a) >= layer_of(b))


def layer_diagram() -> str:
    """The layers as docs/architecture.md draws them."""
    rows = ["{" + ", ".join(layer) + "}" if len(layer) > 1 else layer[0] for layer in LAYERS]
    return "\n     │\n     ▼\n".join(rows)


def test_imports_point_down_the_layers():
    edges = package_edges(ROOT)
    modules = {p.stem for p in ROOT.glob("*.py")} | {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()}
    for name in modules - {"__init__"}:
        layer_of(name)  # every package and top-level module has a layer
    assert upward_imports(edges) == []


def test_an_upward_import_is_found():
    edges = package_edges(ROOT)
    edges.setdefault("server", set()).add("agent")  # the two never import each other
    edges.setdefault("transport", set()).add("evaluation")
    assert upward_imports(edges) == [("server", "agent"), ("transport", "evaluation")]


def test_architecture_doc_draws_the_layers():
    assert "```\n" + layer_diagram() + "\n```" in ARCHITECTURE.read_text()
