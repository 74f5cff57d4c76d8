"""The tree is the architecture (docs/architecture.md): agent/ by role, layers that point one
way, no giant files, and a core that is only maths.

These read the sources (ast), so a move that breaks a rule fails here, not in review.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHELLS = ("agent", "bridge", "mocap")
MAX_FILE_LINES = 800
MAX_FUNCTION_LINES = 150
MAX_TOP_MODULES = 6  # modules directly in agent/ (the rest lives in its role's package)

# Each agent/ package and what it may import of fiedler (itself always). The order is the
# layering: nothing imports a package that comes after it.
LAYERS: dict[str, set[str]] = {
    "__init__": set(),
    "core": set(),
    "config": {"core"},
    "interfaces": {"core"},
    "params": {"core", "config"},
    "net": {"core", "config", "interfaces"},
    "log": {"core", "config", "net"},
    "report": {"core", "config", "net", "log"},
    "sim": {"core", "config", "params", "log", "net"},
    "runtime": {"core", "config", "interfaces", "params", "net", "log", "report", "sim",
                "bridge", "mocap"},
    "cli": {"core", "config", "interfaces", "params", "net", "log", "report", "sim", "runtime",
            "bridge", "mocap"},
    "bridge": {"core", "config", "interfaces", "net"},
    "mocap": {"core", "config", "interfaces", "net"},
}
# The standard library's modules the core may use: pure computation, no I/O, clock or process.
CORE_STDLIB = {"__future__", "dataclasses", "enum", "math", "typing", "collections", "functools",
               "itertools", "operator", "abc", "numbers", "types", "warnings"}
CORE_THIRD_PARTY = {"numpy", "numba"}


def sources() -> list[Path]:
    return sorted(p for d in SHELLS for p in (REPO / d).rglob("*.py")
                  if "__pycache__" not in p.parts)


def package_of(path: Path) -> str:
    """The layer a source file belongs to: agent/<pkg>/…, agent/<module>.py, bridge/, mocap/."""
    rel = path.relative_to(REPO).parts
    if rel[0] != "agent":
        return rel[0]
    return rel[1] if len(rel) > 2 else Path(rel[1]).stem


def fiedler_imports(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, layer) of every `fiedler.…` import, at any depth (lazy imports count too)."""
    out = []
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
            if node.module in ("fiedler.agent", "fiedler"):
                names = [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            parts = name.split(".")
            if parts[0] != "fiedler" or len(parts) < 2:
                continue
            if parts[1] == "agent" and len(parts) > 2:
                out.append((node.lineno, parts[2]))
            elif parts[1] in ("bridge", "mocap", "configs"):
                out.append((node.lineno, parts[1]))
    return out


def test_agent_holds_few_modules_at_its_top():
    top = sorted(p.name for p in (REPO / "agent").glob("*.py"))
    assert len(top) <= MAX_TOP_MODULES, top


@pytest.mark.parametrize("path", sources(), ids=lambda p: str(p.relative_to(REPO)))
def test_no_giant_file_or_function(path: Path):
    text = path.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= MAX_FILE_LINES
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            length = node.end_lineno - node.lineno + 1  # type: ignore[operator]
            jitted = any("njit" in ast.unparse(d) for d in node.decorator_list)
            assert length <= MAX_FUNCTION_LINES or jitted, f"{node.name}: {length} lines"


@pytest.mark.parametrize("path", sources(), ids=lambda p: str(p.relative_to(REPO)))
def test_layers_point_one_way(path: Path):
    layer = package_of(path)
    allowed = LAYERS.get(layer)
    assert allowed is not None, f"{layer}: a package docs/architecture.md does not place"
    tree = ast.parse(path.read_text(encoding="utf-8"))
    bad = [(line, dep) for line, dep in fiedler_imports(tree)
           if dep != layer and dep not in allowed and dep != "configs"]
    assert not bad, f"{layer} imports upward or sideways: {bad}"


@pytest.mark.parametrize("path", sorted((REPO / "agent" / "core").glob("*.py")),
                         ids=lambda p: p.name)
def test_the_core_is_only_maths(path: Path):
    """numpy, numba, pure standard-library modules and itself; no environment, files or clock."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots = [a.name.split(".")[0] for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots = [node.module.split(".")[0]]
            if node.module.startswith("fiedler") and not node.module.startswith(
                    "fiedler.agent.core"):
                pytest.fail(f"line {node.lineno}: imports {node.module}")
        else:
            continue
        for root in roots:
            assert root in CORE_STDLIB | CORE_THIRD_PARTY | {"fiedler"}, \
                f"line {node.lineno}: imports {root}"
        if isinstance(node, ast.ImportFrom) and node.module == "fiedler.agent":
            pytest.fail(f"line {node.lineno}: imports from fiedler.agent")
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            fn = ast.unparse(node.func)
            assert fn not in ("open", "print", "input"), f"line {node.lineno}: {fn}()"


def test_the_core_imports_nothing_outside_it_at_run_time():
    """Importing the tick loads no config models, Zenoh or MCAP (numba itself imports yaml)."""
    code = ("import sys; import fiedler.agent.core.tick, fiedler.agent.core.exchange; "
            "bad = [m for m in ('pydantic', 'zenoh', 'mcap', 'fiedler.agent.config') "
            "if m in sys.modules]; print(bad)")
    import subprocess

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_the_reference_tick_is_frozen():
    """tests/reference_tick.py shares no code with the production tick it checks."""
    tree = ast.parse((REPO / "tests" / "reference_tick.py").read_text(encoding="utf-8"))
    used = {dep for _, dep in fiedler_imports(tree)}
    mods = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not any(m.startswith(("fiedler.agent.core.tick", "fiedler.agent.core.kernels"))
                   for m in mods), sorted(mods)
    assert used <= {"core"}, used


def test_what_bridges_and_the_mocap_are_forked_from_carries_no_numba():
    """`fiedler run` forks the recorder, mocap and bridges from PRELOAD, the agents after
    PRELOAD_AGENTS: numba (~0.4 s of import, tens of MB per process) stays in the agents and
    the recorder, which import it themselves (the recorder's import once put it in every child)."""
    code = ("import sys; from fiedler.agent.runtime import forking; forking.preload(); "
            "print([m for m in ('numba', 'llvmlite', 'matplotlib') if m in sys.modules])")
    import subprocess

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
