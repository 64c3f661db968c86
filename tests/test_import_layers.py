"""vitreo's packages import one way: leaves <- robots <- envs <- policies <- datasets <- train <- eval <- cli.

Walks every ``import`` of every module (at the top and inside functions) with ``ast`` and fails on an
arrow that points back up a layer, and on any cycle between modules — so no import inside a function
exists to dodge a cycle."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "vitreo"

# layer of each top-level part of the package (a module or subpackage of vitreo); lower imports nothing higher
LAYERS = {
    "keys": 0, "spatial": 0, "fileio": 0, "runs": 0, "eye": 0, "locks": 0, "options": 0, "logs": 0,
    "robots": 1,
    "envs": 2,
    "policies": 3, "lerobot_env": 3,
    "datasets": 4,
    "train": 5,
    "eval": 6,
    "cli": 7, "quickstart": 7,
}


def _modules() -> dict[str, Path]:
    out = {}
    for p in ROOT.rglob("*.py"):
        rel = p.relative_to(ROOT.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()


def _imports(path: Path, name: str) -> list[tuple[str, int]]:
    """(imported vitreo module, line) for every import in the file."""
    tree = ast.parse(path.read_text())
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names if a.name.split(".")[0] == "vitreo"]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(pkg.split(".")[: len(pkg.split(".")) - node.level + 1] + ([base] if base else []))
            if base.split(".")[0] != "vitreo":
                continue
            for a in node.names:
                full = f"{base}.{a.name}"
                found.append((full if full in MODULES else base, node.lineno))
    return found


def _layer(module: str) -> int:
    parts = module.split(".")
    if len(parts) == 1:  # `import vitreo`: the package, which registers the envs
        return LAYERS["envs"]
    if parts[1] not in LAYERS:
        raise AssertionError(f"{module}: no layer assigned to vitreo.{parts[1]} in this test")
    return LAYERS[parts[1]]


def test_every_part_of_the_package_has_a_layer():
    for name in MODULES:
        if name != "vitreo":
            _layer(name)


def test_imports_point_down_the_layers():
    bad = []
    for name, path in MODULES.items():
        if name == "vitreo":
            continue
        mine = _layer(name)
        for target, line in _imports(path, name):
            if _layer(target) > mine:
                bad.append(f"{path.relative_to(ROOT.parent)}:{line} ({name}, layer {mine}) imports {target} "
                           f"(layer {_layer(target)})")
    assert not bad, "imports that point up a layer:\n" + "\n".join(bad)


def test_no_import_cycles():
    graph = {name: {t for t, _ in _imports(p, name) if t in MODULES and t != name} for name, p in MODULES.items()}
    # Tarjan's strongly connected components
    index, low, stack, on, sccs, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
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
                sccs.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert not sccs, f"import cycles: {sccs}"


@pytest.mark.parametrize("robot", ["iorbis", "tum", "two_arm"])
def test_each_robot_has_its_kinematics_model_and_control(robot):
    for part in ("kinematics", "model", "control"):
        assert f"vitreo.robots.{robot}.{part}" in MODULES
