"""The layers hold: importing the whole science or the whole wire loads no zenoh, no serial port,
no OpenCV, no cryptography and no matplotlib (a fresh interpreter, every module imported); and
every module's imports (read from its source) make no circle and point down the layers
docs/architecture.md draws."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

HEAVY = ("zenoh", "serial", "cv2", "cryptography", "matplotlib", "mcap", "typer", "rich")
PROBE = """
import importlib, json, pkgutil, sys
package = importlib.import_module({package!r})
for module in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
    importlib.import_module(module.name)
print(json.dumps(sorted({{name.split(".")[0] for name in sys.modules}})))
"""


@pytest.mark.parametrize("package", ["bellabot.common.science", "bellabot.common.wire"])
def test_a_pure_layer_imports_nothing_heavy(package: str) -> None:
    done = subprocess.run(
        [sys.executable, "-c", PROBE.format(package=package)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    loaded = set(json.loads(done.stdout))
    assert not loaded & set(HEAVY), f"{package} loads {sorted(loaded & set(HEAVY))}"


# The layers docs/architecture.md draws, lowest first: a module imports its own layer and those
# below it, never one above. A module belongs to the layer of its longest matching prefix.
LAYERS = (
    (
        "utilities",
        (
            "bellabot.common.config",
            "bellabot.common.errors",
            "bellabot.common.persist",
            "bellabot.common.bounded",
            "bellabot.common.backoff",
        ),
    ),
    ("science", ("bellabot.common.science",)),
    (
        "wire, devices, heads, offline",
        (
            "bellabot.common.wire",
            "bellabot.common.devices",
            "bellabot.common.heads",
            "bellabot.common.offline",
        ),
    ),
    ("runtime", ("bellabot.common",)),
    ("services", ("bellabot.services",)),
    ("verbs", ("bellabot.services.cli", "bellabot.services.__main__")),
    ("bench", ("bellabot.bench",)),
)
ROOT = Path(__file__).resolve().parents[2]
FOLDERS = {"common": "bellabot.common", "services": "bellabot.services", "bench": "bellabot.bench"}


def _modules() -> dict[str, Path]:
    found = {}
    for folder, package in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            name = ".".join((package, *parts[: -1 if parts[-1] == "__init__" else None]))
            found[name] = path
    return found


MODULES = _modules()


def _imported(module: str, node: ast.AST) -> set[str]:
    """The project's modules an import statement names (`from a import b`: `a.b` if a module)."""
    if isinstance(node, ast.Import):
        names = {alias.name for alias in node.names}
    elif isinstance(node, ast.ImportFrom):
        package = module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]
        base = package.rsplit(".", node.level - 1)[0] if node.level else ""
        source = ".".join(part for part in (base, node.module) if part)
        names = {source} | {f"{source}.{alias.name}" for alias in node.names}
    else:
        return set()
    modules = set()
    for name in names:
        while name not in MODULES and "." in name:
            name = name.rpartition(".")[0]
        if name in MODULES and name != module:
            modules.add(name)
    return modules


def _imports(module: str, at_import_time: bool) -> set[str]:
    """What a module imports; at import time: not what a function imports when it runs (an
    import under `if TYPE_CHECKING` counts: it is an arrow all the same)."""
    found: set[str] = set()
    pending: list[ast.AST] = [ast.parse(MODULES[module].read_text())]
    while pending:
        node = pending.pop()
        found |= _imported(module, node)
        for child in ast.iter_child_nodes(node):
            deferred = isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
            if not (at_import_time and deferred):
                pending.append(child)
    return found


def _layer(module: str) -> int:
    ranked = [
        (len(prefix), rank)
        for rank, (_, prefixes) in enumerate(LAYERS)
        for prefix in prefixes
        if module == prefix or module.startswith(prefix + ".")
    ]
    return max(ranked)[1]


def test_the_reader_sees_the_imports() -> None:
    """The tests below would pass on a reader that finds nothing."""
    assert len(MODULES) > 100
    seen = _imports("bellabot.common.offline.experiment", at_import_time=True)
    assert {"bellabot.common.science.geometry", "bellabot.common.offline.recorder"} <= seen
    assert "bellabot.services.sim.rig" not in _imports("bellabot.services.cli.run", True)
    assert "bellabot.services.sim.rig" in _imports("bellabot.services.cli.run", False)


def test_no_module_imports_itself_through_others() -> None:
    graph = {module: _imports(module, at_import_time=False) for module in MODULES}
    circles = []
    done: set[str] = set()

    def visit(module: str, path: list[str]) -> None:
        if module in path:
            circles.append(" → ".join([*path[path.index(module) :], module]))
            return
        if module in done:
            return
        for imported in sorted(graph[module]):
            visit(imported, [*path, module])
        done.add(module)

    for module in sorted(graph):
        visit(module, [])
    assert not circles, "import circles:\n" + "\n".join(circles)


def test_imports_point_down_the_layers() -> None:
    upward = [
        f"{module} ({LAYERS[_layer(module)][0]}) imports {imported} ({LAYERS[_layer(imported)][0]})"
        for module in sorted(MODULES)
        for imported in sorted(_imports(module, at_import_time=True))
        if _layer(imported) > _layer(module)
    ]
    assert not upward, "imports against the layers:\n" + "\n".join(upward)


def _packages(path: Path) -> set[str]:
    """The top-level packages a module's import statements name."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_verbs_live_in_the_cli_alone() -> None:
    """A typer command is a verb, and verbs live in services/cli/: the packages they call (the
    laptop's tools, the launcher, the bench) import no typer."""
    verbs = _layer("bellabot.services.cli")
    elsewhere = sorted(
        module
        for module, path in MODULES.items()
        if _layer(module) != verbs and "typer" in _packages(path)
    )
    assert not elsewhere, f"typer imported outside services/cli/: {elsewhere}"
