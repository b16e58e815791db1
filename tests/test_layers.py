"""The package's imports run one way: no package-level cycle, nothing reaching a higher layer.

Walks every ``import`` in ``slamperf/`` (also the ones inside functions, which load lazily
but are dependencies all the same) with :mod:`ast`, maps each module to its package
(``slamperf.label.table`` -> ``label``; a top-level module is its own package) and checks the
package graph against :data:`LAYERS`. A package may import its own layer and the ones below.

Why tracking sits below train: training (``slamperf train --manifest``), evaluation and grid
submission hand their runs to its MLflow observer and store, and it imports no stage above
the label files it reads. The figures it builds from MLflow read only the store.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "slamperf"

#: Bottom to top. The base holds what every stage shares; the CLI registry (``cli``) names
#: stage modules as strings and imports none of them.
LAYERS: tuple[frozenset[str], ...] = tuple(
    frozenset(layer.split())
    for layer in (
        # the output rule cli.main applies (outputs, command_paths); quiet workers
        "__init__ __main__ errors atomic config paths flags cli schemas outputs command_paths"
        " workers",
        "kitti frames synth",  # sequences; stereo frames checked before SLAM
        "slam",
        "label",
        "cache",
        "tracking",  # MLflow store, run logging, figures from the store
        "grid",  # expand a grid into a manifest, submit it as an array job
        "train",  # training (one config, or one manifest row: `slamperf train`)
        "evaluate",
        "predict",  # predict / export
        "monitor",  # SLAM and the predictor side by side, alarms scored
        "workflow",  # the Snakemake planner: knows every stage's configuration
    )
)


def _package(module: str) -> str:
    """``slamperf.label.table`` -> ``label``; ``slamperf`` -> ``__init__``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _module_name(path: Path, root: Path = PACKAGE) -> str:
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_edges(root: Path = PACKAGE) -> dict[tuple[str, str], list[str]]:
    """(importing package, imported package) -> ``file:line`` of each such import."""
    edges: dict[tuple[str, str], list[str]] = defaultdict(list)
    for path in sorted(root.rglob("*.py")):
        module = _module_name(path, root)
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: resolve against this module's package
                    base = module.split(".")
                    base = base if is_package else base[:-1]
                    base = base[: len(base) - node.level + 1]
                    targets = [".".join([*base, *([node.module] if node.module else [])])]
                else:
                    targets = [node.module or ""]
            else:
                continue
            for target in targets:
                if target == "slamperf" or target.startswith("slamperf."):
                    src, dst = _package(module), _package(target)
                    if src != dst:
                        where = f"{path.relative_to(root.parent)}:{node.lineno}"
                        edges[(src, dst)].append(where)
    return dict(edges)


def _layer_of() -> dict[str, int]:
    return {package: i for i, layer in enumerate(LAYERS) for package in layer}


def _cycles(edges: dict[tuple[str, str], list[str]]) -> list[list[str]]:
    """Strongly connected components with more than one package (Tarjan)."""
    graph: dict[str, set[str]] = defaultdict(set)
    for src, dst in edges:
        graph[src].add(dst)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph[node]):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_every_package_has_a_layer() -> None:
    packages = {_package(_module_name(p)) for p in PACKAGE.rglob("*.py")}
    packages |= {p.name for p in PACKAGE.iterdir() if p.is_dir() and p.name != "__pycache__"}
    missing = sorted(packages - set(_layer_of()))
    assert not missing, f"declare the layer of {missing} in tests/test_layers.py LAYERS"


def test_no_package_level_import_cycle() -> None:
    edges = import_edges()
    cycles = _cycles(edges)
    detail = [
        f"{a} -> {b}: {edges[(a, b)][0]}"
        for cycle in cycles
        for a in cycle
        for b in cycle
        if (a, b) in edges
    ]
    assert not cycles, f"package-level import cycles {cycles}: {detail}"


def upward_imports(edges: dict[tuple[str, str], list[str]]) -> list[str]:
    """One line per import of a package from a higher layer than the importer's."""
    layer = _layer_of()
    return [
        f"{src} (layer {layer[src]}) imports {dst} (layer {layer[dst]}) at {', '.join(where)}"
        for (src, dst), where in sorted(edges.items())
        if layer.get(dst, -1) > layer.get(src, -1)
    ]


def test_no_import_reaches_a_higher_layer() -> None:
    upward = upward_imports(import_edges())
    assert not upward, "imports that run up the layers:\n" + "\n".join(upward)


def test_the_walker_sees_lazy_relative_and_upward_imports(tmp_path: Path) -> None:
    """The checks above can fail: a made-up package tree with a cycle and an upward import."""
    root = tmp_path / "slamperf"
    for name in ("label", "train"):
        (root / name).mkdir(parents=True)
        (root / name / "__init__.py").write_text("")
    (root / "__init__.py").write_text("")
    (root / "label" / "table.py").write_text(
        "def f():\n    from slamperf.train import train\n"  # lazy, and upward
    )
    (root / "train" / "train.py").write_text("from ..label import table\nimport slamperf.errors\n")
    edges = import_edges(root)
    assert set(edges) == {("label", "train"), ("train", "label"), ("train", "errors")}
    assert edges[("label", "train")] == ["slamperf/label/table.py:2"]
    assert _cycles(edges) == [["label", "train"]]
    assert upward_imports(edges) == [
        "label (layer 3) imports train (layer 7) at slamperf/label/table.py:2"
    ]


@pytest.mark.parametrize(("src", "dst"), [("train", "label"), ("train", "cache")])
def test_known_dependencies_are_seen(src: str, dst: str) -> None:
    """Training reads the label table and the cache: the walker must find those imports."""
    assert (src, dst) in import_edges()
