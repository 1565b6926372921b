"""The dependency rule of rmd_tf/ and preprocess/ (docs/structure.md, "Layers"): who may import whom.

Every import statement of every .py file is checked, also those inside functions. A module
belongs to a unit (a base module or a package); units sit in layers, lowest first. A unit may
import its own modules, the units of lower layers, and units of its own layer only where
SIDEWAYS allows it. preprocess/ may import rmd_tf's base, devkits and data only; nothing in
rmd_tf imports preprocess or experiments.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHECKED_PACKAGES = ("rmd_tf", "preprocess")

#: (layer, its units), lowest first.
LAYERS = (
    ("base", ("rmd_tf", "rmd_tf.errors", "rmd_tf.paths", "rmd_tf.fileio", "rmd_tf.image_io", "rmd_tf._tensorflow",
              "rmd_tf.cli", "rmd_tf.config_flags", "rmd_tf.loss_config", "rmd_tf.run_dir",
              "rmd_tf.sizes", "rmd_tf.poses", "rmd_tf.geometry")),
    ("devkits", ("rmd_tf.devkits",)),
    ("data", ("rmd_tf.data", "rmd_tf.model", "rmd_tf.synthetic")),
    ("losses", ("rmd_tf.losses",)),
    ("train", ("rmd_tf.train",)),
    ("apps", ("rmd_tf.export", "rmd_tf.predict", "rmd_tf.evaluation", "rmd_tf.bench")),
    ("demo", ("rmd_tf.demo",)),
)
#: Same-layer imports that are allowed: (importer unit, imported unit).
SIDEWAYS = frozenset({
    ("rmd_tf.synthetic", "rmd_tf.data"),  # the synthetic data sets are written as manifests
    ("rmd_tf.predict", "rmd_tf.export"),  # prediction runs an exported model
    ("rmd_tf.evaluation", "rmd_tf.export"),
    ("rmd_tf.evaluation", "rmd_tf.predict"),
    ("rmd_tf.bench", "rmd_tf.export"),
})
#: Layers whose units may import each other freely (small leaf modules).
OPEN_LAYERS = frozenset({"base"})
PREPROCESS_MAY_IMPORT = frozenset({"base", "devkits", "rmd_tf.data"})
NEVER_IMPORTED_BY_RMD_TF = ("preprocess", "experiments")

LAYER_OF = {unit: layer for layer, units in LAYERS for unit in units}
RANK = {layer: rank for rank, (layer, _) in enumerate(LAYERS)}
RULE = ("layers, lowest first: " + " < ".join(f"{layer} ({', '.join(units)})" for layer, units in LAYERS)
        + f"; same layer only {sorted(SIDEWAYS)} (base: freely); preprocess imports base, devkits and "
        "rmd_tf.data only; rmd_tf never imports preprocess or experiments")


def unit_of(module: str) -> str | None:
    """The table unit `module` belongs to ('preprocess'/'experiments' for those packages), or None.

    The package `rmd_tf` itself is a unit only for `import rmd_tf`; any other rmd_tf module must
    fall under one of the listed units.
    """
    top = module.split(".")[0]
    if top in NEVER_IMPORTED_BY_RMD_TF:
        return top
    if module == "rmd_tf":
        return "rmd_tf"
    matches = [unit for unit in LAYER_OF if unit != "rmd_tf" and (module == unit or module.startswith(unit + "."))]
    return max(matches, key=len) if matches else None


def module_name(relative_path: str) -> str:
    """'rmd_tf/data/manifest.py' -> 'rmd_tf.data.manifest'; a package's __init__ -> the package."""
    parts = list(Path(relative_path).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def import_statements(source: str, relative_path: str) -> list[tuple[int, str, list[str] | None]]:
    """(line, module, names) of every import in `source`, anywhere in it, relative ones made absolute.

    `import a.b` gives ('a.b', None); `from a import b, c` gives ('a', ['b', 'c']).
    """
    module = module_name(relative_path)
    package = module if relative_path.endswith("__init__.py") else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source, filename=relative_path)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name, None) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            found.append((node.lineno, base, [alias.name for alias in node.names]))
    return found


def imported_modules(source: str, relative_path: str) -> list[tuple[int, str]]:
    """(line, module) of every import in `source`; `from a import b` gives 'a.b' when that is a unit."""
    found = []
    for line, base, names in import_statements(source, relative_path):
        for name in names or [None]:
            candidate = base if name is None else f"{base}.{name}"
            specific = name is None or unit_of(candidate) not in (None, unit_of(base))
            found.append((line, candidate if specific else base))
    return list(dict.fromkeys(found))


def import_problem(importer: str, imported: str) -> str | None:
    """Why module `importer` may not import module `imported`, or None when it may."""
    source_unit, target_unit = unit_of(importer), unit_of(imported)
    if source_unit is None:
        return f"{importer} is in no layer of the table"
    if imported.split(".")[0] not in CHECKED_PACKAGES + NEVER_IMPORTED_BY_RMD_TF:
        return None  # the standard library or a third-party package
    if target_unit is None:
        return f"{imported} is in no layer of the table"
    if source_unit == target_unit:
        return None
    if source_unit == "preprocess":
        if target_unit in PREPROCESS_MAY_IMPORT or LAYER_OF.get(target_unit) in PREPROCESS_MAY_IMPORT:
            return None
        return f"preprocess imports {imported} (preprocess may import base, devkits and rmd_tf.data only)"
    if target_unit in NEVER_IMPORTED_BY_RMD_TF:
        return f"{importer} imports {imported} (rmd_tf never imports {target_unit})"
    source_layer, target_layer = LAYER_OF[source_unit], LAYER_OF[target_unit]
    if RANK[target_layer] < RANK[source_layer]:
        return None
    if target_layer == source_layer and (source_layer in OPEN_LAYERS or (source_unit, target_unit) in SIDEWAYS):
        return None
    relation = "the same layer" if target_layer == source_layer else "a higher layer"
    return f"{importer} ({source_layer}) imports {imported} ({target_layer}: {relation})"


def layer_violations(sources: dict[str, str]) -> list[str]:
    """'path:line: problem' for every import in `sources` ({relative path: source}) breaking the rule."""
    problems = []
    for path, source in sorted(sources.items()):
        importer = module_name(path)
        if unit_of(importer) is None:
            problems.append(f"{path}:1: {importer} is in no layer of the table")
            continue
        for line, imported in imported_modules(source, path):
            problem = import_problem(importer, imported)
            if problem:
                problems.append(f"{path}:{line}: {problem}")
    return problems


def repository_sources() -> dict[str, str]:
    return {
        path.relative_to(ROOT).as_posix(): path.read_text(encoding="utf-8")
        for package in CHECKED_PACKAGES
        for path in sorted((ROOT / package).rglob("*.py"))
    }


def test_the_repository_follows_the_dependency_rule():
    sources = repository_sources()
    assert "rmd_tf/devkits/kitti.py" in sources and "preprocess/kitti.py" in sources
    problems = layer_violations(sources)
    assert not problems, "imports that break the dependency rule:\n" + "\n".join(problems) + f"\nrule: {RULE}"


@pytest.mark.parametrize("path, source, expected", [
    ("rmd_tf/data/bad.py", "import os\n\n\ndef f():\n    from rmd_tf.train import trainer\n",
     "rmd_tf/data/bad.py:5: rmd_tf.data.bad (data) imports rmd_tf.train (train: a higher layer)"),
    ("rmd_tf/data/rel.py", "from ..train import step\n",
     "rmd_tf/data/rel.py:1: rmd_tf.data.rel (data) imports rmd_tf.train"),
    ("rmd_tf/devkits/x.py", "import numpy as np\nimport preprocess.kitti\n",
     "rmd_tf/devkits/x.py:2: rmd_tf.devkits.x imports preprocess.kitti (rmd_tf never imports preprocess)"),
    ("rmd_tf/predict/main.py", "if True:\n    from preprocess import frames\n", "rmd_tf/predict/main.py:2: "),
    ("rmd_tf/evaluation/y.py", "from experiments import ablation\n", "rmd_tf never imports experiments"),
    ("preprocess/y.py", "from rmd_tf.losses import total_loss\n",
     "preprocess/y.py:1: preprocess imports rmd_tf.losses (preprocess may import"),
    ("preprocess/z.py", "from rmd_tf import synthetic\n", "preprocess imports rmd_tf.synthetic"),
    ("rmd_tf/model/z.py", "from rmd_tf import synthetic\n",
     "rmd_tf.model.z (data) imports rmd_tf.synthetic (data: the same layer)"),
    ("rmd_tf/newpkg/a.py", "import os\n", "rmd_tf/newpkg/a.py:1: rmd_tf.newpkg.a is in no layer"),
    ("rmd_tf/train/w.py", "import rmd_tf.newpkg\n", "rmd_tf.newpkg is in no layer"),
])
def test_the_checker_catches_a_bad_import(path, source, expected):
    problems = layer_violations({path: source})
    assert len(problems) == 1 and expected in problems[0], problems


def test_the_checker_accepts_allowed_imports():
    sources = {
        "rmd_tf/evaluation/ok.py": "import numpy\nfrom rmd_tf.predict import x\nfrom rmd_tf.devkits.kitti import y\n",
        "rmd_tf/devkits/ok.py": "from rmd_tf.devkits.parsing import a\nfrom rmd_tf.geometry import b\nimport cv2\n",
        "rmd_tf/data/__init__.py": "from . import manifest\nfrom .pipeline import make\n",
        "rmd_tf/fileio.py": "from rmd_tf.errors import FormatError\n",
        "rmd_tf/synthetic/ok.py": "from rmd_tf.data.manifest import PairRecord\n",
        "preprocess/ok.py": ("from preprocess import colmap\nfrom rmd_tf.data.manifest import m\n"
                             "from rmd_tf import cli\n"),
        "rmd_tf/demo/ok.py": "import rmd_tf\nfrom rmd_tf import __version__\nfrom rmd_tf.evaluation import main\n",
    }
    assert layer_violations(sources) == []


# --- Module size and import circles (STYLE.md: one job per module, ~400 lines at most) ---

MAX_MODULE_LINES = 400


def oversized_modules(sources: dict[str, str], limit: int = MAX_MODULE_LINES) -> list[str]:
    """'path: N lines' for every module in `sources` longer than `limit` lines."""
    return [f"{path}: {len(source.splitlines())} lines (at most {limit})"
            for path, source in sorted(sources.items()) if len(source.splitlines()) > limit]


def import_graph(sources: dict[str, str]) -> dict[str, set[str]]:
    """{module: the modules of `sources` it imports}, every import statement counted.

    Imports inside functions and under `if TYPE_CHECKING:` count too: they still tie the two
    modules together. `from pkg import mod` is an edge to `pkg.mod` when that is a module of
    `sources`, else to `pkg`; a name under a module (`a.b.func`) resolves to that module.
    """
    modules = {module_name(path): path for path in sources}

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for module, path in modules.items():
        edges = set()
        for _, base, names in import_statements(sources[path], path):
            if names is None:
                edges.add(resolve(base))
            for name in names or []:
                edges.add(f"{base}.{name}" if f"{base}.{name}" in modules else resolve(base))
        graph[module] = edges - {None, module}
    return graph


def import_circles(sources: dict[str, str]) -> list[list[str]]:
    """Every set of modules that import each other round a circle (Tarjan's components), sorted."""
    graph = import_graph(sources)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles = []

    def visit(module: str) -> None:
        index[module] = low[module] = len(index)
        stack.append(module)
        on_stack.add(module)
        for imported in sorted(graph[module]):
            if imported not in index:
                visit(imported)
                low[module] = min(low[module], low[imported])
            elif imported in on_stack:
                low[module] = min(low[module], index[imported])
        if low[module] == index[module]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == module:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for module in sorted(graph):
        if module not in index:
            visit(module)
    return sorted(circles)


def test_no_module_is_over_the_size_limit():
    problems = oversized_modules(repository_sources())
    assert not problems, "modules to split by what each part is (STYLE.md):\n" + "\n".join(problems)


def test_no_modules_import_each_other_round_a_circle():
    circles = import_circles(repository_sources())
    assert not circles, "import circles:\n" + "\n".join(" -> ".join(c) for c in circles)


def test_the_size_check_counts_lines():
    sources = {"rmd_tf/a.py": "x = 1\n" * 401, "rmd_tf/b.py": "x = 1\n" * 400}
    assert oversized_modules(sources) == ["rmd_tf/a.py: 401 lines (at most 400)"]


@pytest.mark.parametrize("sources, expected", [
    ({"rmd_tf/a.py": "from rmd_tf import b\n", "rmd_tf/b.py": "import rmd_tf.a\n"},
     [["rmd_tf.a", "rmd_tf.b"]]),
    # inside a function, under TYPE_CHECKING, relative, and a name of a module: still a circle
    ({"preprocess/e.py": "from preprocess.r import run\n",
      "preprocess/r.py": "from preprocess import s\n",
      "preprocess/s.py": "def f():\n    from .e import _quiet\n"},
     [["preprocess.e", "preprocess.r", "preprocess.s"]]),
    ({"rmd_tf/bench/j.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from rmd_tf.bench.m import S\n",
      "rmd_tf/bench/m.py": "from rmd_tf.bench.j import go\n"},
     [["rmd_tf.bench.j", "rmd_tf.bench.m"]]),
    # one way only, and a package whose __init__ re-exports its modules: no circle
    ({"rmd_tf/l/__init__.py": "from .maps import ssim\nfrom .terms import TERMS\n",
      "rmd_tf/l/maps.py": "import numpy\n",
      "rmd_tf/l/terms.py": "from rmd_tf.l.maps import ssim\nfrom rmd_tf.l import maps\n"},
     []),
])
def test_the_circle_check_finds_modules_that_import_each_other(sources, expected):
    assert import_circles(sources) == expected


#: The loss package's modules, lowest first: each imports only those before it (never `__init__`).
LOSS_MODULES = ("maps", "terms", "sources", "multi_view", "compiled")


def test_the_loss_modules_import_only_those_before_them():
    sources = repository_sources()
    package = {f"rmd_tf.losses.{name}" for name in LOSS_MODULES}
    assert {module_name(path) for path in sources if path.startswith("rmd_tf/losses/")} == package | {"rmd_tf.losses"}
    graph = import_graph(sources)
    rank = {f"rmd_tf.losses.{name}": i for i, name in enumerate(LOSS_MODULES)}
    problems = [f"{module} imports {imported}" for module in sorted(package) for imported in sorted(graph[module])
                if imported == "rmd_tf.losses" or (imported in rank and rank[imported] >= rank[module])]
    assert not problems, f"order {' < '.join(LOSS_MODULES)}:\n" + "\n".join(problems)
