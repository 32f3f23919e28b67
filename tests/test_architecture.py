"""The package's shape: layers import one way, no cycle, small files, one registry.

Read off the source with ``ast`` (no import side effects), so a violation names the file and
the import that breaks the rule.
"""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "semi_torchrl"

# Each layer may import the layers listed before it (and itself); `utils` is a leaf for all.
LAYERS = ["utils", "envs", "data", "modules", "objectives", "methods", "trainers", "evaluation",
          "distributed", "pipeline"]
PEERS = {("trainers", "evaluation"), ("evaluation", "trainers")}  # not allowed either way
MAX_LINES = 400


def modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        name = ".".join(rel.parts)
        out[name.removesuffix(".__init__")] = path
    return out


def imports(path: Path) -> set[str]:
    """The semi_torchrl modules a file imports, at module level or inside functions."""
    out = set()
    tree = ast.parse(path.read_text())
    typing_only = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                   and "TYPE_CHECKING" in ast.unparse(node.test) for n in ast.walk(node)}
    for node in ast.walk(tree):
        if id(node) in typing_only:  # annotations only: not a runtime import
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("semi_torchrl"):
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("semi_torchrl")}
    return out


def layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_layers_import_in_one_direction_only():
    mods = modules()
    bad = []
    for name, path in mods.items():
        own = layer(name)
        if own is None:  # the package's __init__: the public API re-exports every layer
            continue
        for target in imports(path):
            dep = layer(target)
            if dep is None or dep == own or dep == "utils":
                continue
            if dep not in LAYERS or LAYERS.index(dep) > LAYERS.index(own) or (own, dep) in PEERS:
                bad.append(f"{path.relative_to(ROOT)} ({own}) imports {target} ({dep})")
    assert not bad, "\n".join(bad)


def test_no_import_cycle_between_modules():
    mods = modules()
    graph = {m: {t for t in imports(p) if t in mods and t != m} for m, p in mods.items()}
    graph = {m: {t for t in deps if not (m == "semi_torchrl" or t == "semi_torchrl")} for m, deps in graph.items()}
    # A package's __init__ re-exports its own modules: an edge package -> child is not a cycle.
    graph = {m: {t for t in deps if not t.startswith(m + ".")} for m, deps in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for t in graph[m]:
            if state.get(t) == 1:
                cycle = stack[stack.index(t):] + [t]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m)


def test_import_semi_torchrl_alone_and_every_module_on_its_own():
    """Each module imports in a fresh interpreter (a hidden cycle fails at import time)."""
    names = [m for m in modules() if m != "semi_torchrl"]
    procs = []
    for part in (names[0::2], names[1::2]):  # two interpreters side by side: the two cores
        code = ";".join(["import importlib, sys"] + [
            f"importlib.import_module({m!r}); [sys.modules.pop(k) for k in list(sys.modules) "
            "if k.startswith('semi_torchrl')]" for m in part])
        procs.append(subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True, cwd=ROOT))
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-2000:]


def test_no_module_over_400_lines():
    long = {str(p.relative_to(ROOT)): n for p in PKG.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, long


def test_method_names_are_compared_only_in_the_registry():
    from semi_torchrl.methods import METHODS

    names = "|".join(METHODS)
    pattern = re.compile(rf"""(==|!=|\bin)\s*\(?\s*["']({names})["']|["']({names})["']\s*(==|!=)""")
    hits = []
    for path in [*PKG.rglob("*.py"), *(ROOT / "recipes").glob("*.py"), *(ROOT / "benchmarks").glob("*.py")]:
        if path.name == "methods.py":
            continue
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if pattern.search(line.split("#")[0]):
                hits.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not hits, "\n".join(hits)


def test_public_api_at_the_top():
    import semi_torchrl as s

    for name in ("make_env", "TOWNS", "make_expert", "VQEncode", "SemanticMaskTransform",
                 "make_policy", "evaluate_policy", "METHODS"):
        assert hasattr(s, name), name
