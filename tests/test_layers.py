"""Layers only look down: every import of every module (function-level ones too) goes to its own
layer or a lower one, and every module has a layer."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

LAYERS: list[tuple[str, ...]] = [
    ("mocapkit", "mocapkit.errors", "mocapkit.checks", "mocapkit.fileio", "mocapkit.clip",
     "mocapkit.provenance", "mocapkit.normalization", "mocapkit.outputs", "mocapkit.interrupts",
     "mocapkit.threads", "mocapkit.progress", "mocapkit.workers"),
    ("mocapkit.kinematics",),
    ("mocapkit.sources",),
    ("mocapkit.retarget",),
    ("mocapkit.shards",),
    ("mocapkit.data",),
    ("mocapkit.models",),
    ("mocapkit.train",),
    ("mocapkit.envs",),
    ("mocapkit.rl",),
    ("mocapkit.offline",),
    ("mocapkit.highlevel",),
    ("mocapkit.planning",),
    ("mocapkit.runs",),
    ("mocapkit.bundle",),
    ("mocapkit.plots",),
    ("mocapkit.doctor",),
    ("mocapkit.pipelines",),
    ("mocapkit.cli",),
]
"""Bottom to top. An entry is a package (all its modules) or a single module."""
SOURCE_ROOTS = {"mocapkit": REPO / "mocapkit", "mocapkit.cli": REPO / "cli",
                "mocapkit.pipelines": REPO / "pipelines"}


def module_names() -> dict[str, Path]:
    """Every module of the installed package (cli/ and pipelines/ under mocapkit.*)."""
    modules = {}
    for prefix, root in SOURCE_ROOTS.items():
        for path in root.rglob("*.py"):
            if prefix == "mocapkit" and path.relative_to(root).parts[0] in ("cli", "pipelines"):
                continue
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join([prefix, *parts])] = path
    return modules


def layer_of(module: str) -> int | None:
    """Index of the most specific entry of `LAYERS` that contains ``module``."""
    best, best_length = None, -1
    for index, entries in enumerate(LAYERS):
        for entry in entries:
            exact = entry == module
            inside = module.startswith(entry + ".") and entry != "mocapkit"
            if (exact or inside) and len(entry) > best_length:
                best, best_length = index, len(entry)
    return best


def imports_of(path: Path, module: str) -> set[str]:
    tree = ast.parse(path.read_text())
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.add(name)
            found |= {f"{name}.{alias.name}" for alias in node.names}
    return {name for name in found if name == "mocapkit" or name.startswith("mocapkit.")}


def test_every_module_has_a_layer():
    missing = sorted(m for m in module_names() if layer_of(m) is None)
    assert not missing, f"modules missing from LAYERS: {missing}"


def test_imports_only_look_down():
    modules = module_names()
    upward = []
    for module, path in sorted(modules.items()):
        own = layer_of(module)
        for imported in imports_of(path, module):
            target = imported
            while target not in modules and "." in target:  # `from pkg import name`
                target = target.rpartition(".")[0]
            theirs = layer_of(target)
            if theirs is not None and theirs > own:
                upward.append(f"{module} -> {imported}")
    assert not upward, "imports that look up:\n" + "\n".join(sorted(set(upward)))


def test_no_module_cycles():
    """No two modules import each other, directly or round a longer loop, function-level
    imports included (a package's ``__init__`` importing its own modules aside)."""
    modules = module_names()
    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        targets = set()
        for imported in imports_of(path, module):
            target = imported
            while target not in modules and "." in target:
                target = target.rpartition(".")[0]
            if target in modules and target != module and not module.startswith(target + "."):
                targets.add(target)
        graph[module] = targets
    cycles, state = [], {}

    def visit(module: str, stack: list[str]) -> None:
        state[module] = "open"
        for target in sorted(graph[module]):
            if state.get(target) == "open":
                cycles.append(" -> ".join(stack[stack.index(target):] + [target]))
            elif target not in state:
                visit(target, stack + [target])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)
