"""The package's imports follow its data flow: no circles, no module reaching up to a later stage,
and no module needing an entry point (an entry point parses its command line and calls the
library). Read from the source, the imports inside functions included; those under
``TYPE_CHECKING`` run for type checkers only and are left out, and so is a package's import of its
own submodule inside a function: that is how a task offers its scripted solution
(``TaskEnv.scripted_solution`` loads the task's ``script.py``, which reads the task's constants)
without loading it when the task is imported."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "symdex"
# Each stage may import its own and the earlier ones. learning.vec_env is the contract a task env
# keeps with the learner, so the tasks sit above it and below the rest of the learning side.
STAGES = (
    ("symdex.groups", "symdex.config", "symdex.algorithms", "symdex.preflight", "symdex.cli"),
    ("symdex.kernels",),
    ("symdex.sim",),
    ("symdex.learning.vec_env",),
    ("symdex.tasks",),
    ("symdex.learning",),
    ("symdex.experiment", "symdex.runs"),
    ("symdex.policy",),
    ("symdex.student",),
    ("symdex.dashboard", "symdex.train", "symdex.eval", "symdex.distill", "symdex.bench", "symdex.compare",
     "symdex.grid"),
)
ENTRY_POINTS = {"symdex.train", "symdex.eval", "symdex.distill", "symdex.bench", "symdex.compare", "symdex.grid",
                "symdex.dashboard.__main__"}


def module_names() -> dict[str, Path]:
    names = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        names[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return names


def imports(module: str, path: Path, modules: set[str]) -> set[str]:
    """The package modules ``module`` imports when it runs."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()

    def visit(node: ast.AST, in_function: bool = False) -> None:
        if isinstance(node, ast.If) and ast.unparse(node.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING"):
            for child in node.orelse:
                visit(child, in_function)
            return
        named: set[str] = set()
        if isinstance(node, ast.ImportFrom):
            base = package.split(".")[:len(package.split(".")) - node.level + 1] if node.level else []
            source = ".".join(base + ([node.module] if node.module else []))
            named = {f"{source}.{alias.name}" if f"{source}.{alias.name}" in modules else source
                     for alias in node.names}
        elif isinstance(node, ast.Import):
            named = {alias.name for alias in node.names}
        own_lazy = in_function and path.name == "__init__.py"
        found.update(name for name in named if not (own_lazy and name.startswith(module + ".")))
        inside = in_function or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
        for child in ast.iter_child_nodes(node):
            visit(child, inside)

    visit(ast.parse(path.read_text()))
    return {name for name in found if name in modules and name != module}


def stage(module: str) -> tuple[int, str]:
    """The index of ``module``'s stage, and the prefix that places it there (the longest)."""
    matches = [(len(prefix), index, prefix) for index, prefixes in enumerate(STAGES) for prefix in prefixes
               if module == prefix or module.startswith(prefix + ".")]
    assert matches, f"{module} belongs to no stage of STAGES"
    _, index, prefix = max(matches)
    return index, prefix


def import_graph() -> dict[str, set[str]]:
    modules = module_names()
    return {name: imports(name, path, set(modules)) for name, path in modules.items() if name != "symdex"}


def test_no_module_reaches_up_the_data_flow():
    upward = sorted(f"{module} (stage {stage(module)}) imports {target} (stage {stage(target)})"
                    for module, targets in import_graph().items() for target in targets
                    if stage(target)[0] > stage(module)[0])
    assert not upward, upward


def test_no_module_needs_an_entry_point():
    needing = sorted(f"{module} imports {target}" for module, targets in import_graph().items()
                     for target in targets & ENTRY_POINTS)
    assert not needing, needing


def test_no_import_circles():
    graph = import_graph()
    circles = []

    def walk(module: str, path: list[str]) -> None:
        for target in sorted(graph[module]):
            if target in path:
                circles.append(path[path.index(target):] + [target])
            elif target not in done:
                walk(target, path + [target])
        done.add(module)

    done: set[str] = set()
    for module in sorted(graph):
        if module not in done:
            walk(module, [module])
    assert not circles, [" -> ".join(circle) for circle in circles]
