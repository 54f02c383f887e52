"""The layout keeps its promises (docs/architecture.md): no import cycle, no oversized module, stages do not
reach into the report, and plan.json has one writer."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "jointopt"
#: a module longer than this is two modules (docs/architecture.md)
MAX_LINES = 700


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, *, top_level_only: bool) -> set[str]:
    """Modules of jointopt that ``path`` imports (relative imports resolved; ``from . import x`` counts x if it is
    a module)."""
    name = _module_name(path)
    pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[:len(pkg) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("jointopt"):
                continue
            out.add(mod)
            for alias in node.names:
                sub = f"{mod}.{alias.name}"
                if _exists(sub):
                    out.add(sub)
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("jointopt")}
    return {m for m in out if _exists(m)}


def _exists(mod: str) -> bool:
    p = PKG.parent.joinpath(*mod.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def _graph(top_level_only: bool) -> dict[str, set[str]]:
    g = {}
    for path in PKG.rglob("*.py"):
        name = _module_name(path)
        deps = _imports(path, top_level_only=top_level_only)
        # importing a.b.c imports a and a.b first: count the packages too
        g[name] = {d for d in deps if d != name}
    return g


def _cycle(g: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(g.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if state.get(m) is None:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(g):
        if state.get(n) is None:
            found = visit(n)
            if found:
                return found
    return None


def test_no_import_cycle_at_module_level():
    cyc = _cycle(_graph(top_level_only=True))
    assert cyc is None, " -> ".join(cyc)


def test_no_import_cycle_even_through_function_level_imports():
    """A function-level import that closes a cycle hides a layering error (records -> candidates -> ... ->
    records was one)."""
    g = _graph(top_level_only=False)
    # the CLI and the pipeline sit on top: they may import anything, nothing imports them but the report's
    # compare (which runs the pipeline) and verify_plan (which asks the pipeline which methods are printed)
    cyc = _cycle({k: {d for d in v if d not in ("jointopt.cli",)} for k, v in g.items()})
    assert cyc is None, " -> ".join(cyc)


@pytest.mark.parametrize("path", sorted(PKG.rglob("*.py")), ids=lambda p: str(p.relative_to(PKG)))
def test_no_module_is_two_modules(path):
    n = len(path.read_text().splitlines())
    assert n <= MAX_LINES, f"{path.relative_to(PKG)} has {n} lines (> {MAX_LINES}): split it along its seams"


STAGES = ("jointopt.geometry", "jointopt.channels", "jointopt.dose", "jointopt.select", "jointopt.candidates",
          "jointopt.evaluate", "jointopt.records", "jointopt.case", "jointopt.status", "jointopt.constants")


def test_stages_do_not_reach_into_the_report():
    g = _graph(top_level_only=False)
    bad = {m: sorted(d for d in deps if d.startswith("jointopt.report") or d == "jointopt.pipeline")
           for m, deps in g.items() if m.startswith(STAGES)}
    bad = {m: d for m, d in bad.items() if d}
    assert not bad, bad


def test_plan_json_has_one_writer():
    writers = [p.relative_to(PKG) for p in PKG.rglob("*.py")
               if '"plan.json"' in p.read_text() and "write_text" in p.read_text()
               and p.name != "plan_json.py"]
    assert not writers, writers
