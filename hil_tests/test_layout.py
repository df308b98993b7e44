"""The shape of the package: module-level imports form no circle, and the 5 Hz step
imports none of the tools (simulation runs, fault table, campaigns, evaluation,
recording, the CLI commands, calibration, tuning, the operator's UI)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("drivers", "pipeline", "firmware_bridge")
#: subpackages of ``pipeline`` that are tools, beside the 5 Hz path
TOOLS = ("pipeline.simulation", "pipeline.evaluation", "pipeline.recording",
         "pipeline.commands", "pipeline.campaign", "pipeline.calibration",
         "pipeline.tuning", "pipeline.ui", "pipeline.cli")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _top_level_imports(tree: ast.Module, name: str, is_pkg: bool) -> set[str]:
    """Imports executed when the module loads: not in functions, not under
    ``if TYPE_CHECKING``."""
    found: set[str] = set()

    def visit(nodes: list[ast.stmt]) -> None:
        for node in nodes:
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split(".") if is_pkg else name.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    mod = ".".join([*base, node.module] if node.module else base)
                else:
                    mod = node.module or ""
                found.add(mod)
                found.update(f"{mod}.{a.name}" for a in node.names)
            elif isinstance(node, ast.If):
                test = ast.unparse(node.test)
                if "TYPE_CHECKING" not in test:
                    visit(node.body)
                visit(node.orelse)
            elif isinstance(node, ast.Try):
                visit(node.body)
                for h in node.handlers:
                    visit(h.body)
                visit(node.orelse)
                visit(node.finalbody)

    visit(tree.body)
    return found


def _graph() -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
    names = {_module_name(p): p for p in files}
    graph: dict[str, set[str]] = {}
    for name, path in names.items():
        tree = ast.parse(path.read_text(), str(path))
        imports = _top_level_imports(tree, name, path.name == "__init__.py")
        graph[name] = {m for m in imports if m in names and m != name}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    WHITE, GREY, BLACK = 0, 1, 2
    colour = dict.fromkeys(graph, WHITE)
    stack: list[str] = []

    def dfs(n: str) -> list[str] | None:
        colour[n] = GREY
        stack.append(n)
        for m in sorted(graph[n]):
            if colour[m] == GREY:
                return [*stack[stack.index(m):], m]
            if colour[m] == WHITE and (c := dfs(m)):
                return c
        stack.pop()
        colour[n] = BLACK
        return None

    for n in sorted(graph):
        if colour[n] == WHITE and (c := dfs(n)):
            return c
    return None


def _reach(graph: dict[str, set[str]], start: str) -> set[str]:
    seen: set[str] = set()
    todo = [start]
    while todo:
        n = todo.pop()
        if n in seen:
            continue
        seen.add(n)
        todo.extend(graph.get(n, ()))
    return seen


def test_no_import_circle() -> None:
    """A circle (``pipeline.step`` <-> ``pipeline.guidance.core`` was one) makes the
    import order decide what works; none is allowed at module level."""
    cycle = _cycle(_graph())
    assert cycle is None, " -> ".join(cycle or [])


def test_the_cycle_finder_finds_one() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_the_step_imports_no_tool() -> None:
    graph = _graph()
    for root in ("pipeline.step", "pipeline.service"):
        reached = _reach(graph, root)
        tools = sorted(m for m in reached if m.startswith(TOOLS))
        assert not tools, f"{root} loads the tools {tools}"


def test_tools_live_in_subpackages() -> None:
    """``pipeline/`` at the top holds the 5 Hz path and the daemon; the tools have
    subpackages of their own."""
    top = sorted(p.stem for p in (ROOT / "pipeline").glob("*.py"))
    assert top == ["__init__", "app", "cli", "control", "health", "inputs", "notify",
                   "operator", "ratekeeper", "runner", "safety", "service", "step"], top
