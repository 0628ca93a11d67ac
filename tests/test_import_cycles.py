"""No import cycle between the packages of src/cokoslam (lazy imports inside functions included)."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "src" / "cokoslam"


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
