"""The import graph of freecap_core and services: no cycle, and every arrow points down the layers.

Static (``ast``), so it sees imports inside functions too. The layers are the ones
``docs/architecture.md`` draws: ``freecap_core`` below everything; in ``services``, ``bus`` above the
core only, ``sources`` above ``bus``, the stage services side by side (never importing each other),
and nothing below the CLI importing ``commands`` or ``cli``.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("freecap_core", "services")

#: services sub-package -> the services sub-packages (and top-level modules) it may import
SERVICES_MAY_IMPORT = {
    "bus": {"bus"},
    "sources": {"sources", "bus", "progress"},
}
NOT_BELOW_CLI = {"commands", "cli"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules that module ``name`` (file ``path``) imports, anywhere in its body."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.update(c for c in [target] + [f"{target}.{a.name}" for a in node.names] if c in known)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name in known)
    out.discard(name)
    return out


@functools.lru_cache(maxsize=1)
def _graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (parsed once per test session; the tests only read it)."""
    mods = _modules()
    return {m: _imports(m, p, set(mods)) for m, p in mods.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    x = stack.pop()
                    on_stack.discard(x)
                    comp.append(x)
                    if x == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def _layer(module: str) -> str:
    parts = module.split(".")
    return "core" if parts[0] == "freecap_core" else (parts[1] if len(parts) > 1 else "")


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle():
    assert _cycles(_graph()) == []


def test_every_arrow_points_down_the_layers():
    bad = []
    for module, deps in _graph().items():
        src = _layer(module)
        for dep in deps:
            dst = _layer(dep)
            if src == "core" and dst != "core":
                bad.append((module, dep))  # the core never imports services
            elif src in SERVICES_MAY_IMPORT and dst not in SERVICES_MAY_IMPORT[src] | {"core"}:
                bad.append((module, dep))
            elif src == "stages" and dst == "stages":
                bad.append((module, dep))  # stage services side by side, never sideways
            elif src not in NOT_BELOW_CLI and dst in NOT_BELOW_CLI:
                bad.append((module, dep))
    assert bad == []


def test_the_graph_sees_the_project():
    graph = _graph()
    assert "freecap_core.geometry" in graph["freecap_core.pnp"]
    assert any(d.startswith("services.bus") for d in graph["services.stages.matcher"])
