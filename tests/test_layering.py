"""The package's import structure: no import circles and no import running up the layers.

The graph is read from the source with :mod:`ast` (nothing is imported): every ``import`` and
``from ... import`` of every module of ``rainfall_core`` and ``app``, at module level and inside
functions alike (a function-local import is still a dependency; it only hides a circle from the
interpreter). Importing ``a.b.c`` also runs the package ``a.b``'s ``__init__``, so it counts as
an import of ``a.b`` too, unless the importer lives in ``a.b`` itself.

:data:`LAYERS` is the declared order, lowest first: a module may import modules of its own layer
or of a lower one, never of a higher one. Every module must belong to a layer (a new room is
placed here on purpose, not by accident).
"""

from __future__ import annotations

import ast
import functools
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rainfall_core", "app")

#: Lowest first. A prefix names a module and everything under it (the packages themselves,
#: :data:`PACKAGES`, name only their ``__init__``); the longest matching prefix wins.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("foundation", ("rainfall_core", "rainfall_core.errors", "rainfall_core.config", "rainfall_core.fileio",
                    "rainfall_core.arrayfile", "rainfall_core.cachefile", "rainfall_core.workers",
                    "rainfall_core.jsonable", "rainfall_core.interrupts", "rainfall_core.progress")),
    ("settings", ("rainfall_core.settings",)),
    ("rain physics", ("rainfall_core.dsd",)),
    ("formats", ("rainfall_core.io", "rainfall_core.problem")),
    ("preprocess", ("rainfall_core.preprocess",)),
    ("features", ("rainfall_core.features",)),
    ("dataset", ("rainfall_core.dataset", "rainfall_core.model_match")),
    # The pipeline's stages (rainfall_core/pipeline/), in the order a dataset runs through them.
    ("pipeline: sources, cache, plan", ("rainfall_core.pipeline.sources", "rainfall_core.pipeline.table_cache",
                                        "rainfall_core.pipeline.chunks", "rainfall_core.pipeline.ground_truth")),
    ("pipeline: frames", ("rainfall_core.pipeline.noise_extraction", "rainfall_core.pipeline.frame_reader")),
    ("pipeline: features", ("rainfall_core.pipeline.featurize", "rainfall_core.pipeline.feature_build")),
    ("pipeline: tables and windows", ("rainfall_core.pipeline.frame_tables", "rainfall_core.pipeline.windows")),
    ("pipeline: problem file", ("rainfall_core.pipeline.empty_features", "rainfall_core.pipeline.problem_file")),
    ("pipeline", ("rainfall_core.pipeline",)),
    ("model", ("rainfall_core.model",)),
    ("evaluation and timeline", ("rainfall_core.evaluation", "rainfall_core.timeline",
                                 "rainfall_core.session_checks")),
    # Formats of the estimates (topics, MCAP): they carry a model's posterior over a timeline.
    ("estimate outputs", ("rainfall_core.io.estimate_topics", "rainfall_core.io.prediction_mcap")),
    ("simulation", ("rainfall_core.simulation",)),
    ("live", ("rainfall_core.live",)),
    ("experiments", ("rainfall_core.experiments",)),
    ("app state", ("app", "app.cache", "app.jobs", "app.ports", "app.progress", "app.build_worker", "app.datasets",
                   "app.model_registry", "app.training", "app.state")),
    ("app services", ("app.crop_sweep", "app.startup", "app.estimate", "app.model_match", "app.viser_clients")),
    ("viewer", ("app.viewer",)),
    ("live app", ("app.live",)),
    ("server", ("app.server",)),
    ("foxglove", ("app.foxglove",)),
    # The 3D views in their own process (with their Foxglove playback), driven by the commands.
    ("view process", ("app.view_process",)),
    ("commands", ("app.commands",)),
    ("cli", ("app.cli",)),
)


def _modules() -> dict[str, tuple[Path, bool]]:
    """Dotted name -> (file, is a package ``__init__``) of every module of :data:`PACKAGES`."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            out[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return out


def _imported(module: str, is_pkg: bool, node: ast.Import | ast.ImportFrom) -> Iterator[tuple[str, str | None]]:
    """(module, imported name or None) of one import statement, relative imports resolved."""
    if isinstance(node, ast.Import):
        for alias in node.names:
            yield alias.name, None
        return
    base = node.module or ""
    if node.level:
        parts = module.split(".") if is_pkg else module.split(".")[:-1]
        parts = parts[:len(parts) - (node.level - 1)]
        base = ".".join(parts + ([node.module] if node.module else []))
    for alias in node.names:
        yield base, alias.name


@functools.cache
def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (package ``__init__``s included, see the docstring)."""
    modules = _modules()
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, (path, is_pkg) in modules.items():
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for target, attr in _imported(name, is_pkg, node):
                if target.split(".")[0] not in PACKAGES:
                    continue
                if attr is not None and f"{target}.{attr}" in modules:  # from package import submodule
                    target = f"{target}.{attr}"
                while target not in modules:  # import a.b.name: the module a.b
                    target = target.rpartition(".")[0]
                parts = target.split(".")
                for i in range(1, len(parts) + 1):
                    dep = ".".join(parts[:i])
                    inside = name == dep or name.startswith(dep + ".")
                    if dep in modules and (dep == target or not inside) and dep != name:
                        graph[name].add(dep)
    return graph


def layer_of(module: str) -> int | None:
    """Index in :data:`LAYERS` of the longest prefix naming ``module`` (None: in no layer)."""
    best, best_len = None, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            under = module.startswith(p + ".") and p not in PACKAGES
            if (module == p or under) and len(p) > best_len:
                best, best_len = i, len(p)
    return best


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    component = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        component.append(w)
                        if w == v:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return found


def test_the_walk_sees_function_local_and_relative_imports(tmp_path) -> None:
    # The walk is what the other tests trust: a circle through a function-local import is found.
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
    graph = import_graph()
    # the problem file's stage imports the counting-noise estimate inside a function.
    assert "rainfall_core.preprocess.counting_noise" in graph["rainfall_core.pipeline.problem_file"]
    # from rainfall_core import settings as S: the module, not the package.
    assert "rainfall_core.settings" in graph["rainfall_core.features.frame"]
    # a submodule of a package depends on that package's __init__ (it runs first) ...
    assert "rainfall_core.simulation" in graph["rainfall_core.live.simsensor"]
    # ... but not on the __init__ of the package it lives in.
    assert "app.server" not in graph["app.server.routers.features"]


def test_every_module_has_a_layer() -> None:
    assert layer_of("rainfall_core.a_new_room") is None and layer_of("app.a_new_room") is None
    missing = sorted(m for m in import_graph() if layer_of(m) is None)
    assert not missing, f"place these modules in tests/test_layering.py LAYERS: {missing}"


def test_no_import_circles() -> None:
    found = cycles(import_graph())
    assert not found, "import circles: " + "; ".join(" <-> ".join(c) for c in found)


def test_no_import_runs_up_the_layers() -> None:
    upward = []
    for module, deps in sorted(import_graph().items()):
        mine = layer_of(module)
        for dep in sorted(deps):
            theirs = layer_of(dep)
            if mine is not None and theirs is not None and theirs > mine:
                upward.append(f"{module} ({LAYERS[mine][0]}) -> {dep} ({LAYERS[theirs][0]})")
    assert not upward, "imports running up the layers:\n" + "\n".join(upward)


def test_settings_is_a_leaf() -> None:
    # The types the settings describe import them, so settings may import only the foundation.
    deps = import_graph()["rainfall_core.settings"]
    assert deps <= {"rainfall_core.config", "rainfall_core.errors"}, deps
