"""The package layering, read statically from the source (``ast``; nothing is imported).

Every module of ``runtime/`` and ``mapbuild/`` belongs to one layer of :data:`LAYERS`, by the longest
module-name prefix listed there. A module may import modules of its own layer or of layers below it, never
of a layer above; and the import graph of the two packages has no cycle. ``runtime`` (the onboard side)
never imports ``mapbuild`` nor the ground station's heavy dependencies (rasterio, Dask).

What counts as an import: every ``import`` / ``from ... import`` statement anywhere in a module, also inside
functions (a lazy import still runs), except under ``if TYPE_CHECKING:`` (it never runs). An import of
``a.b.c`` is an edge to ``a.b.c`` only, not to the packages ``a`` and ``a.b`` whose ``__init__`` Python also
runs: a package ``__init__`` that re-exports its submodules would otherwise make every submodule that
imports a sibling look like a cycle.

A failure names the importing file and line, the imported module and both layers, e.g.
``runtime/vpr/conf.py:30 imports runtime.localize.fusion: layer 3 'vpr' -> layer 5 'loop' points up``.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("runtime", "mapbuild")

#: Layers, bottom first. A name lists module-name prefixes; the longest prefix that matches a module
#: decides its layer. Keep this the one place the architecture is written down (README's picture and
#: docs/design/ describe the same stack).
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    # what everything may use: errors, frames and types, geodesy, the package versions
    ("foundation", ("runtime", "runtime.errors", "runtime.types", "runtime.frames", "runtime.geo")),
    # configuration machinery (dataclass <-> dict, presets merged over defaults) and the camera model
    ("config", ("runtime.config", "runtime.camera")),
    # file formats the product reads and writes: flights, map packs, runtime outputs, pure metrics
    ("formats", ("runtime.flight", "runtime.pack", "runtime.output", "runtime.gis", "runtime.eval")),
    # the stages, each on its own: features, visual-inertial odometry, sensor sources
    ("stages", ("runtime.features", "runtime.vio", "runtime.sources")),
    # place recognition: features + pack -> ranked tiles
    ("vpr", ("runtime.vpr",)),
    # the localization loop and its outputs to the autopilot
    ("loop", ("runtime.localize", "runtime.mavlink_out")),
    # onboard command line
    ("runtime-cli", ("runtime.cli_common", "runtime.commands", "runtime.cli")),
    # ground station, bottom up: its errors, pack writing, generated maps and progress reporting
    ("ground-foundation", ("mapbuild", "mapbuild.errors", "mapbuild.pack_writer", "mapbuild.progress",
                           "mapbuild.synthmap", "mapbuild.testdata")),
    # ground-station stages: tiling, simulation, export, vocabulary, description, evaluation
    ("ground-stages", ("mapbuild.tiling", "mapbuild.simulate", "mapbuild.export", "mapbuild.vocabulary",
                       "mapbuild.description", "mapbuild.evaluation")),
    # the same stages on a Dask cluster, then the whole build
    ("ground-build", ("mapbuild.distributed", "mapbuild.build")),
    # ground-station command line
    ("ground-cli", ("mapbuild.commands", "mapbuild.cli")),
)

#: Third-party packages the onboard runtime must not import (they belong to the ground station).
RUNTIME_FORBIDDEN = ("mapbuild", "rasterio", "dask", "distributed")


@dataclass(frozen=True)
class Import:
    src: str  # importing module
    dst: str  # imported module (a module of PACKAGES, or any top-level name for third-party ones)
    where: str  # file:line


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(name: str, path: Path, modules: dict[str, Path]) -> list[Import]:
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    out: list[Import] = []

    def resolve(base: str, names: list[str]) -> list[str]:
        # ``from pkg import sub`` imports the submodule pkg.sub where one exists, else names in pkg
        subs = [f"{base}.{n}" for n in names if f"{base}.{n}" in modules]
        return subs + ([base] if len(subs) < len(names) else [])

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child)
            return
        where = f"{path.relative_to(REPO)}:{getattr(node, 'lineno', 0)}"
        if isinstance(node, ast.Import):
            out.extend(Import(name, a.name, where) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                base = ".".join(pkg[: len(pkg) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            out.extend(Import(name, d, where) for d in resolve(base, [a.name for a in node.names]))
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return out


def _layer_of(module: str) -> int | None:
    best: tuple[int, int] | None = None  # (prefix length, layer)
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and (best is None or len(p) > best[0]):
                best = (len(p), i)
    return None if best is None else best[1]


def _graph() -> tuple[dict[str, Path], list[Import]]:
    modules = _modules()
    imports = [imp for name, path in modules.items() for imp in _imports(name, path, modules)]
    return modules, imports


def _ours(module: str) -> bool:
    return module.split(".")[0] in PACKAGES


def test_every_module_has_a_layer() -> None:
    modules, _ = _graph()
    assert len(modules) > 50  # the walk found the packages
    missing = sorted(m for m in modules if _layer_of(m) is None)
    assert not missing, "modules in no layer of tests/test_layers.py LAYERS: " + ", ".join(missing)


def test_no_import_points_up_a_layer() -> None:
    _, imports = _graph()
    bad = []
    for imp in imports:
        if not _ours(imp.dst):
            continue
        a, b = _layer_of(imp.src), _layer_of(imp.dst)
        if a is not None and b is not None and b > a:
            bad.append(f"{imp.where} imports {imp.dst}: layer {a} {LAYERS[a][0]!r} -> layer {b} {LAYERS[b][0]!r} "
                       "points up")
    assert not bad, "imports that point up a layer:\n  " + "\n  ".join(bad)


def test_runtime_never_imports_the_ground_station() -> None:
    _, imports = _graph()
    bad = [
        f"{imp.where} imports {imp.dst}"
        for imp in imports
        if imp.src.split(".")[0] == "runtime" and imp.dst.split(".")[0] in RUNTIME_FORBIDDEN
    ]
    assert not bad, "the onboard runtime imports ground-station code or dependencies:\n  " + "\n  ".join(bad)


def _cycles(edges: dict[str, dict[str, str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each as a list of modules."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, {}):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            connect(v)
    return out


def _describe_cycle(comp: list[str], edges: dict[str, dict[str, str]]) -> str:
    inside = set(comp)
    lines = [f"{where} {src} imports {dst}" for src in comp for dst, where in sorted(edges[src].items())
             if dst in inside]
    return "cycle among " + ", ".join(comp) + ":\n    " + "\n    ".join(lines)


def test_no_import_cycle() -> None:
    modules, imports = _graph()
    edges: dict[str, dict[str, str]] = {m: {} for m in modules}
    for imp in imports:
        if imp.dst in modules and imp.dst != imp.src:
            edges[imp.src].setdefault(imp.dst, imp.where)
    cycles = _cycles(edges)
    assert not cycles, "\n".join(_describe_cycle(c, edges) for c in cycles)


def test_the_checks_can_fail() -> None:
    """The layer rule and the cycle finder on a made-up graph: an upward import and a two-module cycle."""
    assert _layer_of("runtime.vpr.conf") == 4 and _layer_of("runtime.localize.fusion") == 5
    assert _layer_of("runtime.cli") == 6 and _layer_of("runtime.cli_common") == 6 and _layer_of("runtime") == 0
    assert _layer_of("mapbuild.commands.build") > _layer_of("mapbuild.build") > _layer_of("mapbuild.vocabulary")  # type: ignore[operator]
    edges = {"a": {"b": "a.py:1"}, "b": {"a": "b.py:2", "c": "b.py:3"}, "c": {}}
    (cycle,) = _cycles(edges)
    assert cycle == ["a", "b"] and "b.py:2 b imports a" in _describe_cycle(cycle, edges)
