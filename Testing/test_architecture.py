"""The core's layout holds: one package by domain, dependencies one way, no import circle, no grab-bag file.

Read from the sources (ast), lazy imports inside functions included, so a new import that breaks the
direction fails here before it tangles the code. The order is BrainMeshLib/__init__.py's docstring.
"""
import ast
import re
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "BrainMeshModule" / "BrainMeshLib"
MODULE_FILES = [ROOT / "BrainMeshModule" / "BrainMeshModule.py", ROOT / "VesselModule" / "VesselModule.py"]

#: lower layers first: a subpackage may import only from itself and the layers before it
LAYERS = ["core", "io", "registration", "segmentation", "surfaces", "volume_mesh", "vessels", "flow",
          "hexmesh", "phantom", "slicer", "workflow", "cli"]
MAX_LINES = 900


def _module_name(path: Path) -> str:
    parts = path.relative_to(CORE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _core_files():
    return sorted(p for p in CORE.rglob("*.py") if "__pycache__" not in p.parts)


MODULES = {_module_name(p): p for p in _core_files()}


def _imports(path: Path):
    """(line, imported BrainMeshLib module) for every import in *path*, inside functions too."""
    me = _module_name(path)
    package = me if path.name == "__init__.py" else me.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        names = []
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        found += [(node.lineno, n) for n in names if n.split(".")[0] == "BrainMeshLib" and n in MODULES]
    return found


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_every_core_file_belongs_to_a_known_layer():
    """A new subpackage must be placed in the order, so that the direction test covers it."""
    unknown = sorted({_layer(m) for m in MODULES} - set(LAYERS) - {"__init__"})
    assert not unknown, f"BrainMeshLib subpackages not in LAYERS (add them where they belong): {unknown}"
    assert "BrainMeshLib.core.errors" in MODULES and "BrainMeshLib.workflow.pipeline" in MODULES


def test_dependencies_run_one_way_between_the_layers():
    """core < io < registration < ... < workflow < cli: a lower layer importing a higher one, even lazily
    inside a function, is the start of the next import circle."""
    upward = []
    for module, path in MODULES.items():
        mine = _layer(module)
        if mine == "__init__":
            continue
        for line, target in _imports(path):
            theirs = _layer(target)
            if theirs != "__init__" and LAYERS.index(theirs) > LAYERS.index(mine):
                upward.append(f"{path.relative_to(ROOT)}:{line} imports {target}")
    assert not upward, "imports against the layer order:\n" + "\n".join(upward)


def _cycles(graph):
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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

    for v in list(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circle_among_the_projects_modules():
    """Lazy imports inside functions count: a circle they hide still ties the files together."""
    graph = defaultdict(set)
    for module, path in MODULES.items():
        graph[module] |= {t for _, t in _imports(path) if t != module and not module.startswith(t + ".")}
    for m in MODULES:
        graph[m]
    circles = _cycles(graph)
    assert not circles, f"import circles: {circles}"


def test_the_cycle_finder_sees_a_circle():
    """The circle test is only as good as its search."""
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize("path", _core_files(), ids=lambda p: str(p.relative_to(CORE)))
def test_no_core_file_is_a_grab_bag(path):
    """Past 900 lines a file holds more than one thing; split it by what its parts do."""
    lines = len(path.read_text(encoding="utf-8").splitlines())
    assert lines <= MAX_LINES, f"{path.relative_to(ROOT)} has {lines} lines (at most {MAX_LINES})"


def test_no_module_file_imports_another_module_file():
    """Shared Slicer code lives in BrainMeshLib.slicer, not in a module file another module imports."""
    stems = {p.stem for p in MODULE_FILES}
    offenders = []
    for path in MODULE_FILES:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([node.module] if isinstance(node, ast.ImportFrom) and node.module else []) + \
                ([a.name for a in node.names] if isinstance(node, ast.Import) else [])
            offenders += [f"{path.name} imports {n}" for n in names if n.split(".")[0] in stems - {path.stem}]
    assert not offenders, offenders


def test_the_code_cites_the_repositorys_copy_of_the_contract():
    """The contract (labels, run folder, command line, tables) lives in docs/DESIGN.md; a citation of a file
    outside the repository sends the reader nowhere."""
    assert (ROOT / "docs" / "DESIGN.md").is_file()
    outside = [f"{p.relative_to(ROOT)}" for p in list(CORE.rglob("*.py")) + MODULE_FILES
               if re.search(r"\.\./shared/DESIGN", p.read_text(encoding="utf-8"))]
    assert not outside, f"files cite ../shared/DESIGN.md instead of docs/DESIGN.md: {outside}"


def test_ruff_finds_nothing():
    """pyflakes' undefined and unused names are bugs more often than style (pyproject.toml [tool.ruff])."""
    import shutil
    import subprocess
    import sys
    ruff = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    if not Path(ruff).exists():
        pytest.skip("ruff is not installed (pip install -e .[test])")
    run = subprocess.run([ruff, "check", "--output-format", "concise", str(ROOT)], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-1000:]
