"""The house rules of docs/architecture.md, checked on the source (ast, nothing imported):

- sitl/ and offboard/ never import each other; models/ imports nothing above it;
- no module imports a private (_underscore) name from another module;
- no import cycles between modules (module-level and function-level imports alike);
- no class longer than 300 lines.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("models", "sitl", "offboard", "tools")
MAX_CLASS_LINES = 300


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(module: str, node: ast.ImportFrom) -> str:
    """The absolute module an ImportFrom names (relative imports resolved against ``module``)."""
    if node.level == 0:
        return node.module or ""
    is_pkg = MODULES[module].name == "__init__.py"
    base = module.split(".")
    base = base if is_pkg else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(module: str) -> list[tuple[str, str | None, int]]:
    """(imported module, imported name or None, line) for every import in the module's file."""
    tree = ast.parse(MODULES[module].read_text(), filename=str(MODULES[module]))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, node)
            for a in node.names:
                sub = f"{target}.{a.name}"
                out.append((sub, None, node.lineno) if sub in MODULES else (target, a.name, node.lineno))
    return out


def _internal(name: str) -> str | None:
    """The quadgp module ``name`` is, or lies in (None for third-party modules)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def test_the_wings_meet_only_through_mavlink():
    bad = []
    for mod in MODULES:
        top = mod.split(".")[0]
        for target, _, line in _imports(mod):
            other = target.split(".")[0]
            if (top, other) in (("sitl", "offboard"), ("offboard", "sitl")) or (
                    top == "models" and other in ("sitl", "offboard", "tools")):
                bad.append(f"{mod}:{line} imports {target}")
    assert not bad, "\n".join(bad)


def test_no_private_names_imported_across_modules():
    bad = []
    for mod in MODULES:
        for target, name, line in _imports(mod):
            if _internal(target) is None:
                continue
            private_module = any(p.startswith("_") and not p.startswith("__") for p in target.split("."))
            if (name is not None and name.startswith("_") and not name.startswith("__")) or private_module:
                bad.append(f"{mod}:{line} imports {target}{'.' + name if name else ''}")
    assert not bad, "\n".join(bad)


def test_no_import_cycles():
    graph = {m: sorted({t for t in (_internal(x) for x, _, _ in _imports(m)) if t and t != m}) for m in MODULES}
    # a package's __init__ importing its own submodules is how packages work, not a cycle
    graph = {m: [t for t in ts if not t.startswith(m + ".")] for m, ts in graph.items()}
    cycles, state = [], {}

    def visit(m, stack):
        state[m] = "open"
        stack.append(m)
        for t in graph[m]:
            if state.get(t) == "open":
                cycles.append(" -> ".join(stack[stack.index(t):] + [t]))
            elif t not in state:
                visit(t, stack)
        stack.pop()
        state[m] = "done"

    for m in graph:
        if m not in state:
            visit(m, [])
    assert not cycles, "\n".join(cycles)


def test_no_class_longer_than_300_lines():
    long = []
    for mod, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_CLASS_LINES:
                    long.append(f"{mod}.{node.name}: {n} lines")
    assert not long, "\n".join(long)


@pytest.mark.parametrize("mod", ["sitl.link", "offboard.app", "models.mission"])
def test_the_checker_sees_imports(mod):
    """The checks above must not pass by reading nothing."""
    assert _imports(mod), f"no imports found in {mod}"
