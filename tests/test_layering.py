"""The package's house rules, checked on its source: layers import only downwards, no import cycle,
no file over 600 lines, no function over 60 lines.

Layers, top to bottom: the CLI (``__main__``) -> ``training`` -> ``schedules`` -> ``transforms`` ->
``objectives`` -> ``envs`` / ``modules`` (one level; neither imports the other's internals upwards)
-> the private helpers (``_gl``, ``_lazy``, ``_quiet``). Every import counts, also the deferred ones
inside functions. Files and functions that are still over their limit are listed with their current
size: the list may only shrink (a listed item that got within its limit must be removed from it).
"""
import ast
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "torchrl_mmppo"
LAYERS = {"__main__": 5, "training": 4, "schedules": 3, "transforms": 2, "objectives": 1, "envs": 0, "modules": 0}
HELPERS = {"_gl", "_lazy", "_quiet", "__init__"}
MAX_FILE_LINES, MAX_FUNCTION_LINES = 600, 60

# still over the limit (lines now); to be split
FILES_OVER = {
    "envs/humanoid_mimic.py": 939,
    "training/trainer.py": 669,
    "training/config.py": 669,
}


def _modules():
    return sorted(p for p in PACKAGE.rglob("*.py"))


def _name(path: Path) -> str:
    return ".".join(("torchrl_mmppo", *path.relative_to(PACKAGE).with_suffix("").parts)).removesuffix(".__init__")


def _part(module: str) -> str:
    return module.split(".")[1] if module.count(".") else "__init__"


def _imports(path: Path) -> set[str]:
    """Every torchrl_mmppo module ``path`` imports (absolute or relative, at any depth)."""
    tree = ast.parse(path.read_text())
    package = _name(path) if path.name == "__init__.py" else _name(path).rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("torchrl_mmppo")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                module = f"{base}.{node.module}" if node.module else base
            else:
                module = node.module or ""
            if module.startswith("torchrl_mmppo"):
                found.add(module)
        elif isinstance(node, ast.Dict) and path.name == "__init__.py":  # lazy_exports tables
            for key, value in zip(node.keys, node.values):
                if isinstance(value, ast.Constant) and isinstance(value.value, str) and value.value.startswith("."):
                    found.add(package + value.value)
    return found


def _graph() -> dict[str, set[str]]:
    return {_name(p): {m for m in _imports(p) if m != _name(p)} for p in _modules()}


def _rank(module: str):
    part = _part(module)
    return None if part in HELPERS else LAYERS[part]


def test_every_package_part_has_a_layer():
    parts = {_part(_name(p)) for p in _modules()}
    assert parts <= set(LAYERS) | HELPERS, parts - set(LAYERS) - HELPERS


def test_no_import_goes_up_a_layer():
    upward = []
    for module, imports in _graph().items():
        for imported in imports:
            if _part(imported) == _part(module) or _rank(imported) is None or _rank(module) is None:
                continue
            if _rank(imported) >= _rank(module):
                upward.append(f"{module} -> {imported}")
    assert not upward, "imports against the layering:\n" + "\n".join(sorted(upward))


def test_no_import_cycle():
    graph = _graph()
    # package __init__ files only re-export their children lazily: not edges of a cycle
    graph = {m: {i for i in deps if i in graph and not i.endswith(tuple(f".{p}" for p in LAYERS))
                 and i != "torchrl_mmppo"} for m, deps in graph.items()}
    state, stack, cycles = {}, [], []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in graph.get(node, ()):
            if state.get(nxt) == "open":
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = "done"

    for node in graph:
        if node not in state:
            visit(node)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_file_sizes():
    sizes = {str(p.relative_to(PACKAGE)): len(p.read_text().splitlines()) for p in _modules()}
    over = {name: n for name, n in sizes.items() if n > MAX_FILE_LINES and name not in FILES_OVER}
    assert not over, f"files over {MAX_FILE_LINES} lines: {over}"
    fixed = [name for name in FILES_OVER if sizes.get(name, 0) <= MAX_FILE_LINES]
    assert not fixed, f"now within the limit, remove from FILES_OVER: {fixed}"


def _long_functions() -> dict[str, int]:
    long = {}
    for path in _modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                body = node.body
                if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant):
                    body = body[1:]  # the docstring does not count
                if body:
                    n = body[-1].end_lineno - body[0].lineno + 1
                    if n > MAX_FUNCTION_LINES:
                        long[f"{path.relative_to(PACKAGE)}:{node.name}"] = n
    return long


# still over the limit (lines now, docstring excluded); to be split
FUNCTIONS_OVER = {
    "training/report.py:make_plots": 61,
    "training/run.py:finish_run": 67,
    "training/trainer.py:__init__": 83,
    "training/trainer.py:_update": 64,
}


def test_function_sizes():
    long = _long_functions()
    new = {name: n for name, n in long.items() if name not in FUNCTIONS_OVER}
    assert not new, f"functions over {MAX_FUNCTION_LINES} lines (docstring excluded): {new}"
    fixed = [name for name in FUNCTIONS_OVER if name not in long]
    assert not fixed, f"now within the limit, remove from FUNCTIONS_OVER: {fixed}"


@pytest.mark.parametrize("rule", ["layer", "size"])
def test_the_checks_can_fail(tmp_path, rule, monkeypatch):
    """The checks find a planted violation (they are not vacuous)."""
    fake = tmp_path / "torchrl_mmppo"
    (fake / "envs").mkdir(parents=True)
    (fake / "envs" / "__init__.py").write_text("")
    if rule == "layer":
        (fake / "envs" / "bad.py").write_text("from torchrl_mmppo.training.trainer import StageTrainer\n")
        monkeypatch.setattr(sys.modules[__name__], "PACKAGE", fake)
        with pytest.raises(AssertionError, match="bad -> torchrl_mmppo.training.trainer"):
            test_no_import_goes_up_a_layer()
    else:
        (fake / "envs" / "big.py").write_text("def f():\n" + "    x = 1\n" * 61)
        monkeypatch.setattr(sys.modules[__name__], "PACKAGE", fake)
        with pytest.raises(AssertionError, match="big.py:f"):
            test_function_sizes()
