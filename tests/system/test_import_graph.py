"""The import graph of safe_cce/ and envs/, read from the code with ``ast`` (issue 22).

Every import counts: module level, inside functions, ``importlib.import_module`` /
``find_spec`` / ``__import__`` of a literal or f-string name (also one put into a variable
first), and the modules a package face hands on lazily (``lazy_exports({module: names})``). Importing ``a.b.c`` from outside the package ``a.b`` also runs ``a/__init__`` and
``a/b/__init__``, so those edges count too. The rules:

- no circles among modules (the message names each circle, file -> file);
- safe_cce never imports ``recipes``, ``tests`` or ``benchmarks``;
- the core (cmdp, data, modules, prediction, cem, cac, trainers, utils, baselines) never imports
  ``envs`` or the layers above it (pipelines, vehicle, cli, sweep, figures, reproduce, gym_envs),
  and ``utils`` imports nothing else of safe_cce;
- ``envs`` builds on the core only.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("safe_cce", "envs")
OUTSIDE = ("recipes", "tests", "benchmarks")
CORE = ("cmdp", "data", "modules", "prediction", "cem", "cac", "trainers", "utils", "baselines")
ABOVE_CORE = ("envs", "safe_cce.pipelines", "safe_cce.vehicle", "safe_cce.cli", "safe_cce.sweep", "safe_cce.figures",
              "safe_cce.reproduce", "safe_cce.gym_envs")
# the one import from the core to the benchmarks, and why: a dataset named by a benchmark
# ("safe_cce:threshold_mdp") is collected on envs.make(name) when first loaded
ALLOWED = {("safe_cce.data.torchrl_dataset", "envs")}
_IMPORTERS = {"import_module", "find_spec", "__import__"}


def module_files() -> dict[str, Path]:
    mods = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


def _literal_prefix(node: ast.AST) -> str | None:
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.JoinedStr) and node.values and isinstance(node.values[0], ast.Constant):
        return str(node.values[0].value).rstrip(".")  # f"recipes.{name}" imports something of recipes
    return None


def imported_names(name: str, path: Path) -> dict[str, int]:
    """``{imported dotted name: line}`` of one module."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    strings = {}  # variables holding a module name: module_name = f"recipes.{x}"
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            value = _literal_prefix(node.value)
            if value is not None:
                strings[node.targets[0].id] = value
    out: dict[str, int] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                out.setdefault(alias.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else []))
            out.setdefault(base, node.lineno)
            for alias in node.names:
                out.setdefault(f"{base}.{alias.name}", node.lineno)  # kept only where it is a module
        elif isinstance(node, ast.Call) and node.args:
            func = node.func
            if getattr(func, "id", None) == "lazy_exports" and len(node.args) > 1 and isinstance(node.args[1], ast.Dict):
                for key in node.args[1].keys:
                    if isinstance(key, ast.Constant) and isinstance(key.value, str):
                        out.setdefault(key.value, key.lineno)
            elif getattr(func, "attr", getattr(func, "id", None)) in _IMPORTERS:
                arg = node.args[0]
                value = strings.get(arg.id) if isinstance(arg, ast.Name) else _literal_prefix(arg)
                if value:
                    out.setdefault(value, node.lineno)
    # envs/ installs as safe_cce_envs (pyproject's package-dir): the graph names it by its folder
    return {("envs" + k[len("safe_cce_envs"):] if k.split(".")[0] == "safe_cce_envs" else k): v for k, v in out.items()}


def import_graph() -> dict[str, dict[str, str]]:
    """``{module: {imported module: "file:line"}}`` over safe_cce and envs (and what they import outside)."""
    mods = module_files()
    graph: dict[str, dict[str, str]] = {}
    for name, path in mods.items():
        edges: dict[str, str] = {}
        for target, line in imported_names(name, path).items():
            if target.split(".")[0] in OUTSIDE:
                edges.setdefault(target.split(".")[0], f"{path.relative_to(ROOT)}:{line}")
                continue
            while target and target not in mods:
                target = target.rpartition(".")[0]
            if not target:
                continue
            parts = target.split(".")
            # importing a.b.c from outside a.b also runs the __init__ of every package above it
            for i in range(1, len(parts) + 1):
                hop = ".".join(parts[:i])
                if hop != name and not (name == hop or name.startswith(hop + ".")):
                    edges.setdefault(hop, f"{path.relative_to(ROOT)}:{line}")
        graph[name] = edges
    return graph


def circles(graph: dict[str, dict[str, str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, {}):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def _within(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _describe(graph, component: list[str]) -> str:
    inside = set(component)
    return "; ".join(f"{a} -> {b} ({where})" for a in component for b, where in graph[a].items() if b in inside)


def test_no_import_circles():
    graph = import_graph()
    assert len(graph) > 80
    found = circles(graph)
    assert not found, "import circles:\n" + "\n".join(_describe(graph, c) for c in found)


def test_safe_cce_never_imports_recipes_tests_or_benchmarks():
    graph = import_graph()
    bad = [f"{m} imports {t} ({where})" for m, edges in graph.items() if m.startswith("safe_cce")
           for t, where in edges.items() if t in OUTSIDE]
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_the_core_imports_nothing_above_it():
    graph = import_graph()
    core = tuple(f"safe_cce.{c}" for c in CORE)
    bad = [f"{m} imports {t} ({where})" for m, edges in graph.items() if _within(m, core)
           for t, where in edges.items() if _within(t, ABOVE_CORE) and (m, t) not in ALLOWED]
    bad += [f"{m} imports {t} ({where})" for m, edges in graph.items() if _within(m, ("safe_cce.utils",))
            for t, where in edges.items() if t.startswith("safe_cce") and not _within(t, ("safe_cce.utils",))]
    bad += [f"{m} imports {t} ({where})" for m, edges in graph.items() if _within(m, ("envs",))
            for t, where in edges.items() if _within(t, ABOVE_CORE[1:])]
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_the_checks_see_what_they_claim(tmp_path):
    """The reader finds a circle, a function-level import and an importlib string in a variable."""
    (tmp_path / "a.py").write_text("def f():\n    import b\n")
    (tmp_path / "b.py").write_text("import importlib\nname = f'a.{1}'\nimportlib.import_module(name)\n")
    (tmp_path / "c.py").write_text("__getattr__, __dir__, __all__ = lazy_exports(__name__, {'a': ['f']})\n")
    assert imported_names("a", tmp_path / "a.py") == {"b": 2}
    assert imported_names("b", tmp_path / "b.py") == {"importlib": 1, "a": 3}
    assert imported_names("c", tmp_path / "c.py") == {"a": 1}
    assert circles({"a": {"b": "a.py:2"}, "b": {"a": "b.py:3"}, "c": {}}) == [["a", "b"]]
