"""The code's shape, read from the sources with ``ast``: no import cycle among the project's modules,
the core library importing none of the packages built on it, and no long functions."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: the first-party packages whose modules make the import graph
PACKAGES = ("artpose", "baselines", "policies", "evaluation")
#: the core's modules allowed to import from the packages built on it (the CLI wires them together)
CORE_WIRING = {"artpose.cli"}
#: where functions are held to MAX_FUNCTION_LINES: packages (folder names) or single files, relative to ROOT
SHAPE_CHECKED = ("artpose", "baselines", "policies", "evaluation", "benchmarks", "examples", "scripts")
#: longest function (``def`` line to last line) outside tests
MAX_FUNCTION_LINES = 80
#: {"module:qualified.name": why it may stay longer}; nothing in SHAPE_CHECKED may need an entry
LONG_FUNCTION_ALLOWLIST: dict[str, str] = {}


def _modules() -> dict[str, Path]:
    """{dotted module name: source file} of every first-party module."""
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _import_nodes(tree: ast.Module, top_level_only: bool):
    """Import statements of a module: those run on import (module and class bodies, ``if`` and
    ``try`` blocks, not function bodies and not ``if TYPE_CHECKING:``), or all of them."""
    if not top_level_only:
        yield from (n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)))
        return
    stack = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            stack.extend(node.orelse)
        elif isinstance(node, (ast.If, ast.Try, ast.With, ast.ClassDef)):
            for field in ("body", "orelse", "finalbody", "handlers"):
                stack.extend(getattr(node, field, []))
        elif isinstance(node, ast.ExceptHandler):
            stack.extend(node.body)


def _imported_modules(name: str, path: Path, modules: dict[str, Path], top_level_only: bool) -> set[str]:
    """The first-party modules that module ``name`` imports (``from a import b`` counts ``a.b``
    when that is a module, else ``a``)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in _import_nodes(ast.parse(path.read_text(encoding="utf-8")), top_level_only):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        else:
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
        for target in targets:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph[node]):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return components


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_among_the_modules_imports_at_import_time():
    modules = _modules()
    assert "baselines.dense" in modules and "artpose.pipeline" in modules
    graph = {name: _imported_modules(name, path, modules, top_level_only=True) for name, path in modules.items()}
    assert "artpose.model" in graph["artpose.pipeline"]  # the graph sees the imports
    assert _cycles(graph) == []


def test_the_dense_and_keypoint_rows_share_the_kinematic_fit_and_do_not_import_each_other():
    modules = _modules()
    dense = _imported_modules("baselines.dense", modules["baselines.dense"], modules, top_level_only=True)
    keypoint = _imported_modules("baselines.keypoint", modules["baselines.keypoint"], modules, top_level_only=False)
    assert "baselines.kinematic_fit" in dense and "baselines.kinematic_fit" in keypoint
    assert "baselines.keypoint" not in dense  # at most lazily, where the rows are registered
    assert "baselines.dense" not in keypoint


def test_the_core_library_imports_none_of_the_packages_built_on_it():
    modules = _modules()
    offending = {}
    for name, path in modules.items():
        if name.split(".")[0] != "artpose" or name in CORE_WIRING:
            continue
        outside = sorted(m for m in _imported_modules(name, path, modules, top_level_only=False)
                         if m.split(".")[0] != "artpose")
        if outside:
            offending[name] = outside
    assert offending == {}
    cli = _imported_modules("artpose.cli", modules["artpose.cli"], modules, top_level_only=False)
    assert any(m.startswith("evaluation") for m in cli)  # the checker sees function-level imports


def _checked_files() -> list[Path]:
    files = []
    for entry in SHAPE_CHECKED:
        path = ROOT / entry
        files.extend(sorted(path.rglob("*.py")) if path.is_dir() else [path])
    return files


def long_functions(path: Path, limit: int = MAX_FUNCTION_LINES, root: Path = ROOT) -> dict[str, int]:
    """{"module:qualified.name": lines} of the functions of ``path`` longer than ``limit`` lines
    (``def`` line to last line, decorators excluded; nested functions count on their own and
    inside their parent)."""
    module = ".".join(path.relative_to(root).with_suffix("").parts)
    found = {}

    def walk(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = child.end_lineno - child.lineno + 1
                if lines > limit:
                    found[f"{module}:{prefix}{child.name}"] = lines
                walk(child, f"{prefix}{child.name}.")
            elif isinstance(child, ast.ClassDef):
                walk(child, f"{prefix}{child.name}.")

    walk(ast.parse(path.read_text(encoding="utf-8")), "")
    return found


def test_the_length_check_finds_a_long_function(tmp_path):
    path = tmp_path / "probe.py"
    limit = 5
    body = "\n".join(f"        x{i} = {i}" for i in range(limit))
    path.write_text(f"class A:\n    def f(self):\n{body}\n\ndef g():\n    return 1\n", encoding="utf-8")
    assert long_functions(path, limit, root=tmp_path) == {"probe:A.f": limit + 1}


def test_no_function_over_the_line_limit_outside_the_allowlist():
    files = _checked_files()
    assert all(f.is_file() for f in files), [str(f) for f in files if not f.is_file()]
    too_long = {}
    for path in files:
        too_long.update(long_functions(path))
    assert {k: v for k, v in too_long.items() if k not in LONG_FUNCTION_ALLOWLIST} == {}
    stale = [k for k in LONG_FUNCTION_ALLOWLIST if k not in too_long]
    assert stale == []  # an entry whose function got short must go
