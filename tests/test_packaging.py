"""What `pyproject.toml` declares is what the code imports: every third-party module the library imports comes from
a declared dependency (the recipes' and tests' from a dependency or an extra), and `constraints.txt` pins each."""

import ast
import importlib.metadata
import re
import sys
from pathlib import Path

import pytest

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
LIBRARY = ("envs", "trainer", "modeling_sinkmoe")


def _name(requirement: str) -> str:
    return re.sub(r"[-_.]+", "-", re.match(r"[A-Za-z0-9_.\-]+", requirement).group()).lower()


CORE = {_name(r) for r in PYPROJECT["dependencies"]}
EXTRAS = {_name(r) for reqs in PYPROJECT["optional-dependencies"].values() for r in reqs}
DISTRIBUTIONS = {module: {_name(d) for d in dists} for module, dists in importlib.metadata.packages_distributions().items()}


def _imports(path: Path) -> set[str]:
    """Top-level names of the absolute imports in a file."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def _third_party(folder: str) -> dict[str, set[str]]:
    """Third-party module -> the files of `folder` that import it (not stdlib, not this project's own modules)."""
    own = set(LIBRARY) | {p.stem for folder in ("recipes", "benchmarks", "tests") for p in ROOT.glob(f"{folder}/*.py")}
    found: dict[str, set[str]] = {}
    for path in sorted((ROOT / folder).rglob("*.py")):
        for name in _imports(path) - own - set(sys.stdlib_module_names) - {"__future__"}:
            found.setdefault(name, set()).add(path.relative_to(ROOT).as_posix())
    return found


@pytest.mark.parametrize("folder", [*LIBRARY, "recipes", "benchmarks", "tests"])
def test_every_import_comes_from_a_declared_distribution(folder):
    declared = CORE if folder in LIBRARY else CORE | EXTRAS
    undeclared = {name: sorted(files) for name, files in _third_party(folder).items()
                  if not DISTRIBUTIONS.get(name, {name}) & declared}
    assert not undeclared, f"imported but not declared in pyproject.toml: {undeclared}"


def test_the_check_sees_an_undeclared_import(tmp_path, monkeypatch):
    """The walk above finds imports (a library module importing an undeclared package would be reported)."""
    (tmp_path / "envs").mkdir()
    (tmp_path / "envs" / "m.py").write_text("import os\nimport yaml\nfrom numpy import ones\nfrom . import x\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert _third_party("envs") == {"yaml": {"envs/m.py"}, "numpy": {"envs/m.py"}}
    assert not DISTRIBUTIONS["yaml"] & CORE  # pyyaml is a dev extra only


def test_constraints_pin_every_declared_dependency_but_torch():
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, version = line.partition("==")
            pins[_name(name)] = version.strip()
    from packaging.requirements import Requirement

    requirements = [Requirement(r) for r in [*PYPROJECT["dependencies"], *PYPROJECT["optional-dependencies"]["dev"]]]
    requirements = [r for r in requirements if r.marker is None or r.marker.evaluate()]  # this Python's
    assert {_name(r.name) for r in requirements} - set(pins) == {"torch"}
    for req in requirements:  # each pin satisfies the declared range
        if _name(req.name) != "torch":
            assert req.specifier.contains(pins[_name(req.name)], prereleases=True), (str(req), pins[_name(req.name)])
