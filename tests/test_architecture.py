"""The package's structure: imports flow one way through the stages, no cycles, each third-party
library behind one module, and the heavy libraries load only when their stage runs.

The graph is built from the AST of every module of ``tiltmpc`` and of the drivers package (the
``drivers/`` folder, installed as ``tiltmpc_drivers``), function-level imports and modules loaded by name (the method registry) included; imports
under ``if TYPE_CHECKING:`` are annotations, never executed, and are left out."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"tiltmpc": ROOT / "tiltmpc", "tiltmpc_drivers": ROOT / "drivers"}
# the stages, highest first: a module may import its own stage or a lower one
LAYERS = ["tiltmpc.cli", "tiltmpc_drivers", "tiltmpc.batch", "tiltmpc", "tiltmpc.solution", "tiltmpc.io",
          "tiltmpc.platform", "tiltmpc.methods", "tiltmpc.metrics", "tiltmpc.problem_file", "tiltmpc.problem",
          "tiltmpc.signals", "tiltmpc.model", "tiltmpc.units tiltmpc.errors tiltmpc.version tiltmpc.blas_threads"]
OWNERS = {"casadi": "tiltmpc.methods.casadi_nlp", "osqp": "tiltmpc.methods.osqp_mpc",
          "pinocchio": "tiltmpc.platform.kinematics", "ruckig": "tiltmpc.platform.jerk",
          "serial": "tiltmpc_drivers.transport", "matplotlib": "tiltmpc.io.plots",
          "distributed": "tiltmpc.batch.pool", "dask": "tiltmpc.batch.pool",
          "threadpoolctl": "tiltmpc.blas_threads"}
HEAVY = ("casadi", "osqp", "pinocchio")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            rel = path.relative_to(folder).with_suffix("")
            if "build" in rel.parts or "tests" in rel.parts or "fuzz" in rel.parts:
                continue   # firmware build products and the firmware's own C-test helpers
            parts = [pkg, *rel.parts]
            if parts[-1] == "__init__":
                parts.pop()
            mods[".".join(parts)] = path
    return mods


def _type_checking_lines(tree) -> set[int]:
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                lines.update(range(sub.lineno, sub.end_lineno + 1))
    return lines


def _imports(name: str, path: Path, known: set[str]):
    """(internal modules, third-party top-level names) imported by one module."""
    tree = ast.parse(path.read_text())
    skip = _type_checking_lines(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    internal, external = set(), set()
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and "." in node.value and node.value in known:
            internal.add(node.value)   # a module loaded by name (a lazy registry, __import__)
            continue
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")
                up = up[:len(up) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for t in targets:
            # the longest known module that the target names (a name inside a module maps to it)
            hit = next((t[:i] for i in sorted({len(t)} | {j for j, c in enumerate(t) if c == "."}, reverse=True)
                        if t[:i] in known), None)
            if hit:
                internal.add(hit)
            elif t.split(".")[0] not in PACKAGES:
                external.add(t.split(".")[0])
    internal.discard(name)
    return internal, external


def _graph():
    mods = _modules()
    known = set(mods)
    edges, ext = {}, {}
    for name, path in mods.items():
        edges[name], ext[name] = _imports(name, path, known)
    return edges, ext


def _cycles(edges) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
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
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in list(edges):
        if v not in index:
            visit(v)
    return out


def _rank(module: str) -> int:
    """Index of the module's stage in LAYERS (0 is the top); the longest matching prefix wins."""
    best, rank = -1, None
    for i, layer in enumerate(LAYERS):
        for prefix in layer.split():
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    assert rank is not None, f"{module} is in no layer of LAYERS"
    return rank


def test_the_import_graph_has_no_cycle():
    edges, _ = _graph()
    assert len(edges) > 40
    assert _cycles(edges) == []


def test_imports_flow_down_the_stages():
    edges, _ = _graph()
    upward = [f"{a} -> {b}" for a, deps in edges.items() for b in deps if _rank(b) < _rank(a)]
    assert upward == []


def test_each_third_party_library_is_behind_one_module():
    _, ext = _graph()
    for lib, owner in OWNERS.items():
        users = sorted(m for m, libs in ext.items() if lib in libs)
        assert users in ([owner], []), f"{lib} imported by {users}, only {owner} may"
    assert any("casadi" in libs for libs in ext.values())


def _loaded_after(code: str) -> list[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys\nprint(' '.join(sorted(sys.modules)))"],
                         capture_output=True, text=True, check=True, cwd=ROOT).stdout.split()
    return [m for m in HEAVY if m in out]


def test_import_tiltmpc_and_the_cli_help_load_no_heavy_library():
    assert _loaded_after("import tiltmpc") == []
    assert _loaded_after("import contextlib, io\nfrom tiltmpc.cli import main\n"
                         "with contextlib.redirect_stdout(io.StringIO()):\n"
                         "    try:\n        main(['--help'])\n    except SystemExit:\n        pass") == []
    assert _loaded_after("import tiltmpc\np = tiltmpc.load_problem('problems/thesis/exp1_benchmark.toml')\n"
                         "tiltmpc.solve(p, 'baseline', execute=False)") == []
