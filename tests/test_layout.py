"""echop's packages and modules import one another without cycles: each layer imports only the layers below
it (``data`` below ``synth`` below ``closed_loop``, ...), in function bodies too."""

from __future__ import annotations

import ast
from collections import defaultdict
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imports(package: Path) -> dict[str, set[str]]:
    """{unit: the units it imports}; a unit is a subpackage (``data``) or a top-level module (``train``)."""
    edges: dict[str, set[str]] = defaultdict(set)
    for path in package.rglob("*.py"):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        here = parts[:-1] if path.name == "__init__.py" else parts
        unit = parts[1] if len(parts) > 1 and parts[1] != "__init__" else ""
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = here[: len(here) - node.level + (path.name == "__init__.py")]
                names = [node.module] if node.module else [a.name for a in node.names] if len(base) > 1 else [""]
                targets = [[*base, *n.split(".")] for n in names if n] or [base]  # from .. import __version__: the root
            elif isinstance(node, ast.Import):
                targets = [a.name.split(".") for a in node.names if a.name.split(".")[0] == package.name]
            else:
                continue
            for t in targets:
                if len(t) > 1 and t[1] != unit:
                    edges[unit].add(t[1])
    return edges


def cycle(edges: dict[str, set[str]]) -> list[str] | None:
    try:
        tuple(TopologicalSorter(edges).static_order())
    except CycleError as e:
        return e.args[1]
    return None


def test_no_package_imports_upward():
    edges = imports(ROOT / "echop")
    assert {"data", "synth", "model", "closed_loop", "train"} <= set(edges)
    assert edges["data"] <= {"errors", "labels"} and "closed_loop" in edges["demo"]
    assert cycle(edges) is None


def test_an_upward_import_is_found(tmp_path):
    pkg = tmp_path / "echop"
    (pkg / "data").mkdir(parents=True)
    (pkg / "closed_loop").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "labels.py").write_text("")
    (pkg / "data" / "__init__.py").write_text("from ..labels import x\nfrom .. import __version__\nfrom . import reader\n")
    (pkg / "data" / "reader.py").write_text("def f():\n    from ..closed_loop.agents import g\n")
    (pkg / "closed_loop" / "agents.py").write_text("from ..data.reader import f\nimport echop.labels\n")
    edges = imports(pkg)
    assert edges == {"data": {"labels", "closed_loop"}, "closed_loop": {"data", "labels"}}
    assert sorted(set(cycle(edges))) == ["closed_loop", "data"]
