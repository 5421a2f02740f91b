"""The project's import graph, read from the source with `ast` (every import statement, also inside functions):
rooms on floors with arrows pointing down only, the trainer reaching attention through the backend alone, the
backend's own layers, and no cycle anywhere."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("modeling_sinkmoe", "envs", "trainer")
SCRIPTS = ("recipes", "benchmarks")  # folders of scripts that import each other by bare module name
# Each room may import the rooms on the floors below it, never one above or beside it.
FLOORS = {"benchmarks": 3, "recipes": 2, "trainer": 1, "modeling_sinkmoe": 0, "envs": 0}
BACKEND = "modeling_sinkmoe.sink_flex"
# Inside the backend: dispatcher -> kernels -> block arithmetic -> masks.
BACKEND_LAYERS = {"attention": 3, "sdpa": 2, "blockwise": 2, "flex_cuda": 2, "blocks": 1, "checkpointing": 1,
                  "shared": 1, "masks": 0}


def _modules() -> dict[str, Path]:
    """Module name -> file: dotted names for the packages, `recipes:name` / `benchmarks:name` for scripts."""
    found = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    for folder in SCRIPTS:
        for path in (ROOT / folder).glob("*.py"):
            found[f"{folder}:{path.stem}"] = path
    return found


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The project module an absolute import name refers to (the longest known prefix), or None."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        if ".".join(parts[:end]) in modules:
            return ".".join(parts[:end])
    return None


def _imports(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    if ":" in module:  # a script: bare names of scripts in either folder (recipes are on the benchmarks' path)
        package = None
    else:
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        targets = []
        if isinstance(node, ast.Import):
            targets = [_resolve_any(alias.name, modules) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            # `from package import submodule` depends on the submodule; `from module import name` on the module
            targets = [_resolve_any(f"{base}.{alias.name}", modules) or _resolve_any(base, modules)
                       for alias in node.names]
        out.update(t for t in targets if t is not None and t != module)
    return out


def _resolve_any(name: str, modules: dict[str, Path]) -> str | None:
    target = _resolve(name, modules)
    if target is None and "." not in name:  # a script's bare import of another script
        target = next((f"{folder}:{name}" for folder in SCRIPTS if f"{folder}:{name}" in modules), None)
    return target


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = _modules()
    return {module: _imports(module, path, modules) for module, path in modules.items()}


def _room(module: str) -> str:
    return module.split(":")[0].split(".")[0]


def test_the_graph_sees_the_known_arrows(graph):
    """The walk finds what is there (a walk that saw nothing would pass everything below)."""
    assert "trainer.packing" in graph and f"{BACKEND}" in graph["trainer.packing"]
    assert f"{BACKEND}.masks" in graph[f"{BACKEND}.blocks"]
    assert "recipes:recipe_utils" in graph["recipes:grpo_retail"]
    assert "recipes:recipe_utils" in graph["benchmarks:learning_study"]


def test_arrows_point_down_only(graph):
    up = sorted((a, b) for a, targets in graph.items() for b in targets
                if _room(a) != _room(b) and FLOORS[_room(b)] >= FLOORS[_room(a)])
    assert not up, up


def test_trainer_reaches_the_model_package_only_through_the_backend(graph):
    wrong = sorted((a, b) for a, targets in graph.items() if _room(a) == "trainer" for b in targets
                   if _room(b) == "modeling_sinkmoe" and not b.startswith(BACKEND))
    assert not wrong, wrong


def test_backend_layers(graph):
    """dispatcher -> kernels -> block arithmetic and checkpointing -> masks; the backend imports nothing else of the
    project."""
    for module, targets in graph.items():
        if not module.startswith(BACKEND + "."):
            continue
        layer = BACKEND_LAYERS[module.rsplit(".", 1)[1]]
        for target in targets:
            assert target.startswith(BACKEND + "."), (module, target)
            assert BACKEND_LAYERS[target.rsplit(".", 1)[1]] < layer, (module, target)
    model_files = [m for m in graph if _room(m) == "modeling_sinkmoe" and not m.startswith(BACKEND)]
    into_backend = {t for m in model_files for t in graph[m] if t.startswith(BACKEND + ".")}
    assert not into_backend, f"the model code imports the backend's internals: {into_backend}"


def test_no_import_cycles(graph):
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(module, path):
        state[module] = 1
        for target in sorted(graph.get(module, ())):
            if state.get(target) == 1:
                pytest.fail("import cycle: " + " -> ".join(path[path.index(target):] + [target]))
            if target not in state:
                visit(target, path + [target])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
