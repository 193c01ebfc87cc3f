"""navd's layout as the README describes it: no import circle, the estimator free of I/O, modules
and functions of a size a reader can hold. The imports are read from the sources (ast), not
from a running interpreter, so a lazy import inside a function counts as much as one at the top."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

NAVD = Path(__file__).resolve().parent.parent / "navd"

#: the longest module (lines) and function (lines, decorators and docstring included)
MAX_MODULE_LINES = 550
MAX_FUNCTION_LINES = 60
#: a function over MAX_FUNCTION_LINES says why in a comment of this form in its first lines
LONG_MARK = "# long:"

#: navd's packages, bottom up: each imports only from its own layer and the ones before it (the
#: order README's "How the code is laid out" describes them in)
LAYERS = (
    ("navd", "navd.errors", "navd.ranges", "navd.textsafe"),
    ("navd.estimator",),
    ("navd.config",),
    ("navd.io",),
    ("navd.gnss",),
    ("navd.log",),
    ("navd.app",),
    ("navd.replay",),
    ("navd.sim",),
    ("navd.analysis",),
    ("navd.commands", "navd.cli", "navd.__main__"),
)

#: what the estimator may import from navd: itself and the shared leaves (it does no I/O)
ESTIMATOR_MAY_IMPORT = ("navd.estimator", "navd.errors", "navd.ranges")
#: third-party and stdlib modules of I/O that the estimator never imports
IO_MODULES = ("can", "cantools", "mcap", "socket", "serial", "yaml", "subprocess", "threading", "orjson")


def module_name(path: Path) -> str:
    rel = path.relative_to(NAVD.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def sources() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(NAVD.rglob("*.py"))}


def _resolve(mod: str, node: ast.ImportFrom, is_pkg: bool) -> str:
    if not node.level:
        return node.module or ""
    base = mod.split(".")
    base = base if is_pkg else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _type_checking_only(tree: ast.AST) -> set[int]:
    """Line numbers of imports under ``if TYPE_CHECKING:`` (not run, so no circle)."""
    out: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in ast.walk(node):
                if isinstance(sub, (ast.Import, ast.ImportFrom)):
                    out.add(sub.lineno)
    return out


def imports_of(mod: str, path: Path, known: set[str]) -> set[str]:
    """The navd modules (and every other top-level module) that ``mod`` imports anywhere in it."""
    tree = ast.parse(path.read_text(), str(path))
    skip = _type_checking_only(tree)
    out: set[str] = set()
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(mod, node, path.name == "__init__.py")
            for a in node.names:
                sub = f"{target}.{a.name}"
                out.add(sub if sub in known else target)
    return out


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    src = sources()
    known = set(src)
    return {m: imports_of(m, p, known) for m, p in src.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component of more than one module (Tarjan), and self-imports."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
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
            if len(comp) > 1 or v in graph.get(v, ()):
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_reader_finds_a_circle():
    """The check itself: a made-up graph with one circle gives that circle, and one without none."""
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []
    assert _cycles({"a": {"a"}}) == [["a"]]


def test_the_reader_reads_relative_and_lazy_imports(tmp_path):
    """Relative imports resolve against the module's package; an import inside a function counts;
    one under ``if TYPE_CHECKING:`` does not."""
    p = tmp_path / "m.py"
    p.write_text("from typing import TYPE_CHECKING\nfrom . import x\nfrom ..y import z\n"
                 "def f():\n    import navd.q\nif TYPE_CHECKING:\n    import navd.t\n")
    got = imports_of("navd.pkg.m", p, {"navd.pkg.x", "navd.y"})
    assert {"navd.pkg.x", "navd.y", "navd.q"} <= got and "navd.t" not in got


def test_no_import_circle_inside_navd(graph):
    assert _cycles(graph) == []


def test_the_estimator_does_no_io(graph):
    """navd.estimator imports only itself and the shared leaves, and no I/O library: the daemon,
    the replay and the tests drive the same code."""
    bad = {}
    for mod, deps in graph.items():
        if not mod.startswith("navd.estimator"):
            continue
        wrong = sorted(d for d in deps if (d.startswith("navd") and not d.startswith(ESTIMATOR_MAY_IMPORT))
                       or d.split(".")[0] in IO_MODULES)
        if wrong:
            bad[mod] = wrong
    assert bad == {}


def layer_of(mod: str) -> int:
    """The index in LAYERS of the longest prefix naming ``mod``'s package or module."""
    best, at = -1, -1
    for i, names in enumerate(LAYERS):
        for n in names:
            if (mod == n or mod.startswith(n + ".")) and len(n) > best:
                best, at = len(n), i
    return at


def test_every_module_has_a_layer():
    assert layer_of("navd.errors") == 0 and layer_of("navd.estimator.backends.jit") == 1
    assert layer_of("navd.gnss.nmea") < layer_of("navd.app.persist") < layer_of("navd.cli")
    assert [m for m in sources() if layer_of(m) < 0] == []


def test_packages_import_only_downwards(graph):
    """No package imports one after it in LAYERS: a package's users are above it, its tools below."""
    up = {m: sorted(d for d in deps if d in graph and layer_of(d) > layer_of(m)) for m, deps in graph.items()}
    assert {m: d for m, d in up.items() if d} == {}


def test_no_module_is_too_long():
    long = {m: n for m, p in sources().items() if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    assert long == {}


def _long_functions(path: Path) -> list[str]:
    text = path.read_text()
    lines = text.splitlines()
    out = []
    for node in ast.walk(ast.parse(text)):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        first = min([node.lineno] + [d.lineno for d in node.decorator_list])
        n = node.end_lineno - first + 1
        if n <= MAX_FUNCTION_LINES:
            continue
        head = "\n".join(lines[node.lineno - 1: node.body[0].lineno + 8])
        if LONG_MARK not in head:
            out.append(f"{node.name} ({n} lines, line {node.lineno})")
    return out


def test_a_long_function_says_why():
    """A function over MAX_FUNCTION_LINES carries a ``# long: <reason>`` comment at its top."""
    bad = {m: f for m, p in sources().items() if (f := _long_functions(p))}
    assert bad == {}
