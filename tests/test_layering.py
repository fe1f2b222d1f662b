"""The package's house rules, checked on its source: layers import only downwards, no import cycle,
no file over 600 lines, no function over 60 lines, no block of code written twice.

Layers, top to bottom: the CLI (``__main__``) -> ``deploy`` (reads training's checkpoints) ->
``training`` -> ``schedules`` / ``rollout`` (one level) -> ``transforms`` -> ``objectives`` ->
``envs`` / ``modules`` (one level; neither imports the other's internals upwards) -> the private
helpers (``_gl``, ``_lazy``, ``_quiet``). Every import counts, also the deferred ones inside
functions. The import-cycle rule also covers the benchmark scripts (``benchmarks/``, which import
each other as ``benchmarks.<script>``). The suite enforces every rule on the real tree, strictly (no
file or function is allowed over its limit); each check is also run on planted violations, so none
is vacuous. Running this file as a script lists what breaks the size and duplicate rules (exit 1 on
any)::

    .venv/bin/python tests/test_layering.py
"""
import ast
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "torchrl_mmppo"
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
ROOTS = ("torchrl_mmppo", "benchmarks")
LAYERS = {"__main__": 6, "deploy": 5, "training": 4, "schedules": 3, "rollout": 3, "transforms": 2, "objectives": 1,
          "envs": 0, "modules": 0}
HELPERS = {"_gl", "_lazy", "_quiet", "__init__"}
MAX_FILE_LINES, MAX_FUNCTION_LINES = 600, 60



def _modules():
    return sorted(p for p in PACKAGE.rglob("*.py"))


def _benchmark_modules():
    return sorted(BENCHMARKS.glob("*.py"))


def _name(path: Path) -> str:
    top = PACKAGE if path.is_relative_to(PACKAGE) else BENCHMARKS
    return ".".join((top.name, *path.relative_to(top).with_suffix("").parts)).removesuffix(".__init__")


def _part(module: str) -> str:
    return module.split(".")[1] if module.count(".") else "__init__"


def _imports(path: Path) -> set[str]:
    """Every torchrl_mmppo or benchmarks module ``path`` imports (absolute or relative, at any depth); for
    ``from X import y`` both ``X`` and ``X.y`` (``y`` may be a module: ``from benchmarks import study``)."""
    tree = ast.parse(path.read_text())
    package = _name(path) if path.name == "__init__.py" else _name(path).rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith(ROOTS)}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                module = f"{base}.{node.module}" if node.module else base
            else:
                module = node.module or ""
            if module.startswith(ROOTS):
                found |= {module, *(f"{module}.{a.name}" for a in node.names)}
        elif isinstance(node, ast.Dict) and path.name == "__init__.py":  # lazy_exports tables
            for key, value in zip(node.keys, node.values):
                if isinstance(value, ast.Constant) and isinstance(value.value, str) and value.value.startswith("."):
                    found.add(package + value.value)
    return found


def _graph(modules=None) -> dict[str, set[str]]:
    return {_name(p): {m for m in _imports(p) if m != _name(p)} for p in (modules or _modules())}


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
    graph = _graph(_modules() + _benchmark_modules())
    # package __init__ files only re-export their children lazily: not edges of a cycle (modules are)
    packages = {_name(p) for p in _modules() if p.name == "__init__.py"}
    graph = {m: {i for i in deps if i in graph and i not in packages} for m, deps in graph.items()}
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


def long_files() -> dict[str, int]:
    sizes = {str(p.relative_to(PACKAGE)): len(p.read_text().splitlines()) for p in _modules()}
    return {name: n for name, n in sizes.items() if n > MAX_FILE_LINES}


def long_functions() -> dict[str, int]:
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






def repeated_blocks(n: int = 6, min_chars: int = 150) -> list[str]:
    """Places where ``n`` consecutive non-trivial lines (stripped; comments, docstring examples and
    closing brackets left out) appear again elsewhere in the package."""
    trivial = (")", "]", "}", "else:", "try:", "return", "pass", "):", "],", "},")
    seen: dict[tuple, tuple[str, int]] = {}
    repeats = []
    for path in _modules():
        name = str(path.relative_to(PACKAGE))
        lines = [(i, line.strip()) for i, line in enumerate(path.read_text().splitlines(), 1)]
        kept = [(i, t) for i, t in lines if t and not t.startswith(("#", ">>>", "...", '"""')) and t not in trivial]
        for j in range(len(kept) - n + 1):
            block = tuple(t for _, t in kept[j:j + n])
            if sum(map(len, block)) < min_chars:
                continue
            line = kept[j][0]
            if block not in seen:
                seen[block] = (name, line)
            elif seen[block][0] != name or line - seen[block][1] >= n:  # not an overlap of one block
                repeats.append(f"{seen[block][0]}:{seen[block][1]} == {name}:{line}")
    return repeats


def test_no_file_over_the_limit():
    long = long_files()
    assert not long, f"files over {MAX_FILE_LINES} lines: split them\n" + "\n".join(
        f"{name}: {n}" for name, n in sorted(long.items()))


def test_no_block_written_twice():
    repeats = repeated_blocks()
    assert not repeats, "blocks of code written twice (write them once):\n" + "\n".join(repeats)


def test_no_function_over_the_limit():
    long = long_functions()
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (docstring excluded): split them\n" + "\n".join(
        f"{name}: {n}" for name, n in sorted(long.items()))


def test_the_checks_find_planted_violations(tmp_path, monkeypatch):
    """Every rule finds a planted violation, and a clean planted tree passes (the checks are not vacuous)."""
    fake = tmp_path / "torchrl_mmppo"
    (fake / "envs").mkdir(parents=True)
    (fake / "envs" / "__init__.py").write_text("")
    (fake / "envs" / "ok.py").write_text("def f():\n    return 1\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", fake)
    test_no_import_goes_up_a_layer()
    test_no_import_cycle()
    assert long_files() == {} and long_functions() == {} and repeated_blocks() == []

    (fake / "envs" / "bad.py").write_text("from torchrl_mmppo.training.trainer import StageTrainer\n")
    with pytest.raises(AssertionError, match="bad -> torchrl_mmppo.training.trainer"):
        test_no_import_goes_up_a_layer()
    (fake / "envs" / "a.py").write_text("from torchrl_mmppo.envs.b import g\n")
    (fake / "envs" / "b.py").write_text("from torchrl_mmppo.envs.a import f\n")
    with pytest.raises(AssertionError, match="import cycles"):
        test_no_import_cycle()
    (fake / "envs" / "b.py").write_text("")
    test_no_import_cycle()
    bench = tmp_path / "benchmarks"
    bench.mkdir()
    monkeypatch.setattr(sys.modules[__name__], "BENCHMARKS", bench)
    (bench / "one.py").write_text("from benchmarks import two\n")
    (bench / "two.py").write_text("def f():\n    from benchmarks.one import g\n")
    with pytest.raises(AssertionError, match="benchmarks.one -> benchmarks.two -> benchmarks.one"):
        test_no_import_cycle()
    (bench / "two.py").write_text("from torchrl_mmppo.envs.a import f\n")
    test_no_import_cycle()
    (fake / "envs" / "big.py").write_text("def f():\n" + "    x = 1\n" * 601)
    assert long_files() == {"envs/big.py": 602} and long_functions() == {"envs/big.py:f": 601}
    body = "".join(f"    value_number_{i} = compute_something_long(argument_{i}, other_argument_{i})\n" for i in range(6))
    (fake / "envs" / "c.py").write_text("def f():\n" + body)
    (fake / "envs" / "d.py").write_text("def g():\n" + body)
    assert "envs/c.py:2 == envs/d.py:2" in repeated_blocks()


if __name__ == "__main__":
    report = {
        f"files over {MAX_FILE_LINES} lines": long_files(),
        f"functions over {MAX_FUNCTION_LINES} lines (docstring excluded)": long_functions(),
        "blocks written twice": repeated_blocks(),
    }
    for title, found in report.items():
        print(f"{title}: {len(found)}")
        for item in (found.items() if isinstance(found, dict) else found):
            print("   ", *(item if isinstance(item, tuple) else (item,)))
    sys.exit(1 if any(report.values()) else 0)
