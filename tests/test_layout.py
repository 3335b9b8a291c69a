"""The package's layout is the pipeline: imports only flow down the stage order, never in a circle.

Every import of a ``fjm_codegen`` module is read from the source (at module
level and inside functions alike), resolved to the module it names, and
checked against the stage order of the README's architecture section.
"""
import ast
from pathlib import Path

import pytest

import fjm_codegen

ROOT = Path(fjm_codegen.__file__).parent

#: The stages in pipeline order; a module may import its own stage and those before it.
STAGES = ["config", "model", "law", "codegen", "check", "sim", "design", "ident", "target", "reports", "cli"]
#: Modules outside the stages: the one cross-cutting helper, and the package's entry points.
OUTSIDE = {"fjm_codegen.progress": -1, "fjm_codegen": len(STAGES), "fjm_codegen.__main__": len(STAGES)}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in ROOT.rglob("*.py")}


def imports(path: Path, name: str, known: set[str]) -> set[str]:
    """The fjm_codegen modules ``path`` imports (relative imports resolved)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # "from pkg import submodule" imports the submodule
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t.startswith("fjm_codegen") and t != name:
                found.add(t)
    return found


def rank(module: str) -> int:
    if module in OUTSIDE:
        return OUTSIDE[module]
    stage = module.split(".")[1]
    if stage == "templates":
        return -1
    assert stage in STAGES, f"{module} is in no stage package"
    return STAGES.index(stage)


GRAPH = {name: imports(path, name, set(modules())) for name, path in modules().items()}


def test_every_module_is_in_a_stage_package():
    loose = [m for m in GRAPH if m not in OUTSIDE and m.split(".")[1] not in STAGES + ["templates"]]
    assert loose == []


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_imports_flow_down_the_stage_order(module):
    upward = sorted(t for t in GRAPH[module] if rank(t) > rank(module))
    assert upward == [], f"{module} imports later stages: {upward}"


def test_no_import_circles():
    """Depth-first search over the module graph, package __init__ files included."""
    state: dict[str, int] = {}
    cycles = []

    def visit(m, path):
        state[m] = 1
        for t in sorted(GRAPH.get(m, ())):
            # a package's __init__ importing its own submodules is not a circle of modules
            if t.startswith(m + "."):
                continue
            if state.get(t) == 1:
                cycles.append(path[path.index(t):] + [t] if t in path else [m, t])
            elif t not in state:
                visit(t, path + [t])
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m, [m])
    assert cycles == []


def test_the_checker_sees_a_circle(tmp_path):
    """The import reader finds relative and absolute imports (so the tests above can fail)."""
    pkg = tmp_path / "fjm_codegen" / "sim"
    pkg.mkdir(parents=True)
    a = pkg / "a.py"
    a.write_text("from . import b\nfrom ..reports.x import y\ndef f():\n    import fjm_codegen.cli.main\n")
    known = {"fjm_codegen.sim.a", "fjm_codegen.sim.b", "fjm_codegen.reports.x", "fjm_codegen.cli.main"}
    global ROOT
    saved, ROOT = ROOT, tmp_path / "fjm_codegen"
    try:
        found = imports(a, "fjm_codegen.sim.a", known)
    finally:
        ROOT = saved
    assert found == {"fjm_codegen.sim.b", "fjm_codegen.reports.x", "fjm_codegen.cli.main"}
    assert rank("fjm_codegen.cli.main") > rank("fjm_codegen.sim.a")
