"""The package's import structure: no cycles, and no module importing a layer above its own.

Every import counts, also those inside functions (lazy imports hide a cycle, they do not
remove it). The layers, lowest first, are the order in which the package is built up: pure
helpers, the platform, the tasks, the env, the data, the demonstrators, the policies, the
harness, the tools. A module may import its own layer and those below.
"""

from __future__ import annotations

import ast
from pathlib import Path

import stair_bench

ROOT = Path(stair_bench.__file__).parent
LAYERS = [
    ("errors", "paths", "tables", "geometry", "locks", "workers", "provenance", "values", "gl_backend"),
    ("render_meshes", "robot", "rendering"),
    ("tasks",),
    ("env",),
    ("data",),
    ("demos",),
    ("video",),
    ("policy",),
    ("harness",),
    ("bench", "footprint", "speed"),
    ("study",),  # the study runner plans from bench figures
    ("cli", "__init__"),
]
# data/ reads demo files and the platform's camera names; it needs neither tasks nor env, and
# demos/ (which writes the files) sits above it. Lower layers must not reach up into it.


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1] if len(parts) > 2 else [*parts[:-1], "__init__"]
    return ".".join(parts)


def imports(path: Path) -> set[str]:
    """stair_bench modules that `path` imports anywhere in its body."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("stair_bench"):
            for alias in node.names:  # `from stair_bench.tasks import plan` imports a module
                sub = f"{node.module}.{alias.name}"
                found.add(sub if (ROOT.parent / sub.replace(".", "/")).with_suffix(".py").exists() else node.module)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("stair_bench")}
    return found


def graph() -> dict[str, set[str]]:
    return {module_name(p): imports(p) for p in ROOT.rglob("*.py")}


def layer(module: str) -> int:
    top = module.split(".")[1] if "." in module else "__init__"
    for i, names in enumerate(LAYERS):
        if top in names:
            return i
    raise AssertionError(f"{module} is in no layer of tests/test_layers.py: add it")


def test_no_module_imports_a_layer_above_its_own():
    upward = [
        f"{mod} (layer {layer(mod)}) imports {dep} (layer {layer(dep)})"
        for mod, deps in graph().items()
        for dep in deps
        if dep != "stair_bench" and layer(dep) > layer(mod)
    ]
    assert not upward, "\n".join(upward)


def find_cycles(g: dict[str, set[str]]) -> list[str]:
    """Every back edge of a depth-first walk, as the cycle it closes."""
    cycles, state = [], {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = "open"
        for dep in sorted(g.get(node, ())):
            if state.get(dep) == "open":
                cycles.append(" -> ".join([*stack[stack.index(dep) :], dep]))
            elif dep not in state:
                visit(dep, [*stack, dep])
        state[node] = "done"

    for node in sorted(g):
        if node not in state:
            visit(node, [node])
    return cycles


def test_there_are_no_import_cycles():
    cycles = find_cycles(graph())
    assert not cycles, "\n".join(cycles)


def test_the_checker_sees_lazy_imports_and_cycles(tmp_path):
    """The check would catch what it is for: an import inside a function, and a cycle."""
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from stair_bench.harness.train import train\n")
    assert "stair_bench.harness.train" in imports(src)
    assert layer("stair_bench.harness.train") > layer("stair_bench.data.store")
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a -> b -> c -> a"]
    assert find_cycles({"a": {"b"}, "b": set(), "c": {"a", "b"}}) == []


def test_no_policy_kind_is_named_outside_policy():
    """The harness, bench and CLI go through the policy interface alone."""
    import re

    # a comparison with a kind's name, a look at a preset's model, a kind's class or module
    kind = r"""(==|!=|\bin)\s*\(?["'](stair|chunk|bc)["']|(preset|\[["']policy["']\])\[["']model["']\]"""
    kinds = re.compile(kind + r"|StairPolicy|ChunkPolicy|BCPolicy|policy\.(stair|models)\b")
    hits = [
        f"{p.relative_to(ROOT)}:{i}: {line.strip()}"
        for p in [*(ROOT / "harness").glob("*.py"), ROOT / "bench.py", ROOT / "cli.py"]
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if kinds.search(line)
    ]
    assert not hits, "\n".join(hits)
