"""The package layering of docs/architecture.md: imports only go down, and no module
imports itself through others (issue 16: no upward imports, no cycles)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "surfcli"

LAYERS = [
    {"", "errors", "fields", "stdio", "console", "blas", "cores", "malloc", "__main__"},
    {"geometry"},
    {"runs"},
    {"robot"},
    {"rig"},
    {"io", "registration", "evaluation"},
    {"rus", "nbv"},
    {"measure"},
    {"report"},
    {"stages"},
    {"jobs"},
    {"cli"},
]
"""Lowest first. A package may import its own modules and any package of a lower layer;
``__main__`` (``python -m surfcli``) is the one module allowed to import the top."""
RANK = {pkg: i for i, layer in enumerate(LAYERS) for pkg in layer}


def _module(path: Path) -> str:
    parts = ("surfcli",) + path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[str]]:
    """Module -> the surfcli modules it imports anywhere (module level or inside functions)."""
    out: dict[str, set[str]] = {}
    for path in ROOT.rglob("*.py"):
        mod = _module(path)
        seen: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and \
                    node.module.split(".")[0] == "surfcli":
                seen.add(node.module)
                for a in node.names:  # from surfcli.x import y: y may be a module
                    seen.add(f"{node.module}.{a.name}")
            elif isinstance(node, ast.Import):
                seen.update(a.name for a in node.names if a.name.split(".")[0] == "surfcli")
        out[mod] = seen
    modules = set(out)
    return {m: {i for i in imps if i in modules and i != m} for m, imps in out.items()}


def _package(mod: str) -> str:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else ""


IMPORTS = _imports()


def test_every_package_has_a_layer():
    missing = sorted({_package(m) for m in IMPORTS} - set(RANK))
    assert not missing, f"packages without a layer in LAYERS: {missing}"


def test_no_upward_imports():
    bad = [f"{m} -> {i}" for m, imps in sorted(IMPORTS.items()) for i in sorted(imps)
           if m != "surfcli.__main__" and RANK[_package(i)] > RANK[_package(m)]]
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_no_import_cycles():
    """Tarjan's strongly connected components over the module graph."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in IMPORTS.get(v, ()):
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
            # a package __init__ importing its own submodules is not a cycle of ideas
            if len(comp) > 1 and not all(c.startswith(min(comp, key=len) + ".") or
                                         c == min(comp, key=len) for c in comp):
                cycles.append(sorted(comp))

    for v in sorted(IMPORTS):
        if v not in index:
            visit(v)
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


@pytest.mark.parametrize("pkg", ["jobs", "stages"])
def test_no_click_below_the_command_layer(pkg):
    users = [str(p.relative_to(ROOT)) for p in (ROOT / pkg).rglob("*.py")
             if "import click" in p.read_text() or "from click" in p.read_text()]
    assert not users, f"{pkg}/ imports click: {users}"
