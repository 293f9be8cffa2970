"""The package's layout: one folder per stage, imports only downwards, no circles, commands in one place.

Every `import` in the package is read from source (also those inside functions), so a circle hidden by a
function-level import fails here as well.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "sogm"

# Stages in data-flow order; a module may import its own stage and those before it, never one after it.
LAYERS = [
    ["core"],
    ["data"],
    ["importers", "simulator"],
    ["annotate", "tracking"],
    ["labels"],
    ["model"],
    ["training"],
    ["inference"],
    ["evaluation"],
    ["costmap"],
    ["planning"],
    ["navigation"],
    ["learch"],
    ["rl"],
    ["viz"],
    ["commands"],
    ["cli"],
]
LAYER = {stage: i for i, stages in enumerate(LAYERS) for stage in stages}
# Third-party packages that are slow to import or optional; only these may be imported inside a function.
LAZY_OK = {"open3d", "kiss_icp", "rosbags", "matplotlib", "rerun", "torch", "mcap", "dufomap", "sklearn", "tqdm",
           "stable_baselines3", "cma"}
MAX_FUNCTION_LINES = 80


def modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imports(name: str, path: Path) -> list[tuple[str, int, bool]]:
    """(imported module, line, inside a function) for every import statement of the module."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    top = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno, id(node) not in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + [base]).strip(".")
            found.append((base, node.lineno, id(node) not in top))
            found += [(f"{base}.{a.name}", node.lineno, id(node) not in top) for a in node.names]
    return found


def internal_edges() -> dict[str, set[str]]:
    mods = modules()
    edges = {}
    for name, path in mods.items():
        targets = set()
        for target, _, _ in imports(name, path):
            while target and target not in mods:  # `from sogm.x import name`: the module is sogm.x
                target = target.rpartition(".")[0]
            if target.startswith("sogm") and target not in (name, "sogm"):
                targets.add(target)
        edges[name] = targets
    return edges


def stage(module: str) -> str:
    return module.split(".")[1] if "." in module else "core"


def test_every_stage_is_a_layer():
    stages = {stage(m) for m in modules()}
    assert stages <= set(LAYER), f"folders without a layer in tests/test_layout.py: {stages - set(LAYER)}"


def test_no_import_runs_from_a_lower_stage_to_a_higher_one():
    upward = [f"{m} -> {t}" for m, targets in internal_edges().items() for t in targets
              if LAYER[stage(t)] > LAYER[stage(m)]]
    assert not upward, "imports from a lower stage to a higher one:\n" + "\n".join(sorted(upward))


def test_no_import_circle():
    edges = internal_edges()
    state: dict[str, int] = {}
    circles = []

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for t in sorted(edges.get(m, ())):
            if state.get(t) == 1:
                circles.append(" -> ".join(path[path.index(t):] + [t]))
            elif t not in state:
                visit(t, path + [t])
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m, [m])
    assert not circles, "import circles:\n" + "\n".join(circles)


def test_package_imports_are_at_module_level():
    inner = [f"{path.relative_to(PACKAGE.parent)}:{line} imports {target}"
             for name, path in modules().items() for target, line, in_function in imports(name, path)
             if in_function and target.split(".")[0] not in LAZY_OK]
    assert not inner, "imports inside functions (only slow optional packages may be lazy):\n" + "\n".join(inner)


def test_argparse_lives_only_in_the_commands():
    users = [name for name, path in modules().items() for target, _, _ in imports(name, path)
             if target == "argparse" and stage(name) not in ("commands", "cli")]
    assert not users, f"library modules with a command line: {sorted(set(users))}"


def test_functions_fit_on_a_screen():
    long = []
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines:\n" + "\n".join(long)
