"""Static checks of the Slicer extension shell: what would break inside Slicer, found without Slicer.

The module files (BrainMeshModule.py, VesselModule.py) import Slicer's application classes,
which slicer-core does not have, so these tests read them (compile, ast, the .ui XML, the
CMake lists, the catalog entry) instead of importing them. Each check is one way an
extension fails for its user: a module that does not load on Slicer 5.6/5.8 (Python 3.9), a
button the code reaches for that is not in the .ui, a widget not bound to the saved
parameters, a file the Slicer build does not install, a self-test never run, a core that
drags ``slicer`` into the command line, a catalog entry the Extensions Index rejects.
"""

import ast
import json
import os
import re
import shutil
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import vtk


ROOT = Path(__file__).resolve().parents[1]

#: module folder -> (module file stem, core package)
MODULES = {"BrainMeshModule": "BrainMeshLib", "VesselModule": None}
CORES = [ROOT / "BrainMeshModule" / "BrainMeshLib"]
#: the only core package that may import slicer, and only inside functions
SLICER_SIDE = ROOT / "BrainMeshModule" / "BrainMeshLib" / "slicer"
#: names that mean "the Slicer application": never imported by the cores
SLICER_NAMES = {"slicer", "qt", "ctk", "__main__", "MRMLCorePython", "vtkSegmentationCorePython"}
#: what a module file may import when Slicer loads it (anything else must be imported lazily)
LOAD_TIME_IMPORTS = SLICER_NAMES | {"vtk"} | set(getattr(sys, "stdlib_module_names", ()))
#: the Slicer side both module files import when Slicer loads them (held to LOAD_TIME_IMPORTS)
SHARED_PACKAGE_FILES = [SLICER_SIDE / f for f in ("__init__.py", "background.py", "controls.py", "install.py", "scene.py")]
#: the one computing-side module the Slicer side may import at load time (the results folder's names; standard library only)
LOAD_TIME_CORE = {"BrainMeshLib.core.run_paths"}
LOAD_TIME_CORE_FILES = [ROOT / "BrainMeshModule" / Path(*m.split(".")).with_suffix(".py") for m in sorted(LOAD_TIME_CORE)]

PYTHONS = {
    "3.9": Path(os.popen("pyenv root 2>/dev/null").read().strip() or "/nonexistent") / "versions" / "3.9.18" / "bin" / "python3",
    "3.12": Path(sys.executable),
}

# Slicer's extension catalog entry schema (Slicer/Slicer, Schemas/
# slicer-extension-catalog-entry-schema-v1.0.1.json), restated here so the check runs offline:
# required "$schema", "category", "scm_url"; no other keys than these; the types below.
CATALOG_SCHEMA_URL = ("https://raw.githubusercontent.com/Slicer/Slicer/main/Schemas/"
                      "slicer-extension-catalog-entry-schema-v1.0.1.json#")
CATALOG_SCHEMA = {
    "$schema": "http://json-schema.org/draft-07/schema",
    "type": "object",
    "required": ["$schema", "category", "scm_url"],
    "additionalProperties": False,
    "properties": {
        "$schema": {"type": "string"},
        "category": {"type": "string"},
        "scm_url": {"type": "string"},
        "scm_revision": {"type": "string"},
        "scm_type": {"type": "string", "enum": ["git", "local"]},
        "build_dependencies": {"type": "array", "items": {"type": "string"}},
        "build_subdirectory": {"type": "string"},
        "enabled": {"type": "boolean"},
        "tier": {"type": "integer", "enum": [1, 3, 5]},
    },
}


# ------------------------------------------------------------------ readers

def module_file(module: str) -> Path:
    return ROOT / module / f"{module}.py"


def module_tree(module: str) -> ast.Module:
    return ast.parse(module_file(module).read_text(encoding="utf-8"), filename=str(module_file(module)))


def ui_file(module: str) -> Path:
    return ROOT / module / "Resources" / "UI" / f"{module}.ui"


def ui_widgets(module: str) -> dict:
    """objectName -> <widget> element of every widget in the module's .ui."""
    root = ET.parse(ui_file(module)).getroot()
    return {w.get("name"): w for w in root.iter("widget")}


def widget_property(widget: ET.Element, name: str):
    for prop in widget.findall("property"):
        if prop.get("name") == name:
            value = list(prop)[0]
            if value.tag == "stringlist":
                return [s.text for s in value.findall("string")]
            return value.text
    return None


def parameter_node_fields(module: str) -> dict:
    """field name -> annotation source of the @parameterNodeWrapper class of the module file."""
    tree = module_tree(module)
    source = module_file(module).read_text(encoding="utf-8")
    wrappers = [c for c in tree.body if isinstance(c, ast.ClassDef)
                and any(ast.unparse(d).endswith("parameterNodeWrapper") for d in c.decorator_list)]
    assert len(wrappers) == 1, f"{module}.py must have exactly one @parameterNodeWrapper class, has {len(wrappers)}"
    return {s.target.id: ast.get_source_segment(source, s.annotation)
            for s in wrappers[0].body if isinstance(s, ast.AnnAssign)}


def cmake_list(text: str, variable: str, module: str) -> list:
    match = re.search(r"set\(\s*" + variable + r"\s+(.*?)\)", text, re.S)
    assert match, f"CMakeLists.txt of {module} does not set {variable}"
    items = [line.split("#")[0].strip() for line in match.group(1).splitlines()]
    return [i.replace("${MODULE_NAME}", module) for i in items if i]


def cmake_set(text: str, variable: str) -> str:
    match = re.search(r'set\(\s*' + variable + r'\s+"([^"]*)"\s*\)', text)
    return match.group(1) if match else ""


def module_level_imports(tree: ast.Module):
    """(line, top-level module name) of imports run when the file is imported (not inside def/class)."""
    found = []

    def visit(nodes):
        for node in nodes:
            if isinstance(node, ast.Import):
                found.extend((node.lineno, a.name.split(".")[0]) for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.append((node.lineno, node.module.split(".")[0]))
            elif isinstance(node, (ast.If, ast.Try, ast.With)):
                for field in ("body", "orelse", "finalbody", "handlers"):
                    visit(getattr(node, field, []))
            elif isinstance(node, ast.ExceptHandler):
                visit(node.body)
    visit(tree.body)
    return found


def all_imports(tree: ast.Module):
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name.split(".")[0]) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module.split(".")[0]))
    return found


# ------------------------------------------------------------------ module files

@pytest.mark.parametrize("version", sorted(PYTHONS))
@pytest.mark.parametrize("module", sorted(MODULES))
def test_the_module_file_compiles_on_the_python_of_each_supported_slicer(module, version, tmp_path):
    """Slicer 5.6/5.8 run Python 3.9 and Slicer 5.10+ Python 3.12: a syntax error in either hides the module."""
    python = PYTHONS[version]
    if not python.exists():
        pytest.skip(f"no Python {version} interpreter at {python}")
    files = [module_file(module)] + (SHARED_PACKAGE_FILES + LOAD_TIME_CORE_FILES if module == "BrainMeshModule" else [])
    run = subprocess.run([str(python), "-c", "import py_compile, sys; "
                          "[py_compile.compile(f, cfile=sys.argv[1], doraise=True) for f in sys.argv[2:]]",
                          str(tmp_path / "module.pyc")] + [str(f) for f in files],
                         capture_output=True, text=True, encoding="utf-8", errors="replace", timeout=60)
    assert run.returncode == 0, f"{module}.py (or BrainMeshLib.slicer) does not compile on Python {version}: {run.stderr.strip()}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_the_parameter_node_annotations_evaluate_on_python_3_9(module):
    """The parameter-node class is built at import: `X | None` or `list[...]` of nodes stops Slicer 5.6/5.8
    from loading the module, so optional fields must be written Optional[...]."""
    for name, annotation in parameter_node_fields(module).items():
        tree = ast.parse(annotation, mode="eval")
        uses_union_operator = any(isinstance(n, ast.BinOp) and isinstance(n.op, ast.BitOr) for n in ast.walk(tree))
        assert not uses_union_operator, (f"{module} parameter '{name}: {annotation}' uses `|`, which Python 3.9 "
                                         "cannot evaluate; write Optional[...]")
        if annotation.startswith("vtkMRML"):
            pytest.fail(f"{module} parameter '{name}: {annotation}' must be Optional[{annotation}]: "
                        "an input the user has not chosen yet is None")


@pytest.mark.parametrize("module", sorted(MODULES))
def test_every_widget_the_code_uses_exists_in_its_ui(module):
    """`self.ui.applyButton` on a widget the .ui lacks raises AttributeError the moment the user opens the module."""
    used = {node.attr for node in ast.walk(module_tree(module))
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Attribute)
            and node.value.attr == "ui" and isinstance(node.value.value, ast.Name) and node.value.value.id == "self"}
    assert used, f"{module}.py uses no widget of its .ui: is it loading the .ui at all?"
    missing = sorted(used - set(ui_widgets(module)))
    assert not missing, f"{module}.py uses widgets that {ui_file(module).name} does not have: {missing}"


def test_both_modules_have_the_controls_the_shared_run_controls_drive():
    """BrainMeshLib.slicer's RunControls drives the progress bar and status line of both modules: a .ui without them
    breaks either module the moment a run starts."""
    tree = ast.parse((SLICER_SIDE / "controls.py").read_text(encoding="utf-8"))
    controls = next(c for c in tree.body if isinstance(c, ast.ClassDef) and c.name == "RunControls")
    used = {n.attr for n in ast.walk(controls) if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Attribute)
            and n.value.attr == "ui"}
    assert {"progressBar", "statusLabel"} <= used, f"RunControls uses {sorted(used)}"
    for module in MODULES:
        assert "RunControls(self.ui" in module_file(module).read_text(encoding="utf-8"), f"{module} does not use RunControls"
    for module in MODULES:
        missing = sorted(used - set(ui_widgets(module)))
        assert not missing, f"{ui_file(module).name} lacks {missing}, which RunControls drives"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_every_parameter_of_the_ui_is_a_field_of_the_parameter_node(module):
    """A SlicerParameterName that names no field makes connectGui fail; a field without a widget is a choice
    the user cannot make. Both ways must match, so the user's choices are saved with the scene."""
    fields = parameter_node_fields(module)
    bound = {widget_property(w, "SlicerParameterName"): name for name, w in ui_widgets(module).items()
             if widget_property(w, "SlicerParameterName")}
    unknown = sorted(set(bound) - set(fields))
    assert not unknown, f"{ui_file(module).name} binds widgets to parameters the parameter node lacks: {unknown}"
    unbound = sorted(set(fields) - set(bound))
    assert not unbound, f"{module} parameters with no widget in {ui_file(module).name}: {unbound}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_each_bound_widget_is_the_kind_its_parameter_needs(module):
    """parameterNodeWrapper connects a node field to a node selector of that class, a bool to a check box,
    a path to a path editor, a choice to a combo box with those items; any other pairing breaks the binding."""
    fields = parameter_node_fields(module)
    widgets = ui_widgets(module)
    for widget_name, widget in widgets.items():
        parameter = widget_property(widget, "SlicerParameterName")
        if not parameter or parameter not in fields:
            continue
        annotation, cls = fields[parameter], widget.get("class")
        node_class = re.fullmatch(r"Optional\[(vtkMRML\w+)\]", annotation)
        if node_class:
            assert cls == "qMRMLNodeComboBox", f"{parameter} is a node but {widget_name} is a {cls}"
            assert widget_property(widget, "nodeTypes") == [node_class.group(1)], (
                f"{widget_name} offers {widget_property(widget, 'nodeTypes')}, the parameter {parameter} "
                f"holds a {node_class.group(1)}")
        elif annotation == "bool":
            assert cls == "QCheckBox", f"{parameter} is a bool but {widget_name} is a {cls}"
        elif annotation == "pathlib.Path":
            assert cls == "ctkPathLineEdit", f"{parameter} is a path but {widget_name} is a {cls}"
        elif "Choice(" in annotation:
            assert cls == "QComboBox", f"{parameter} is a choice but {widget_name} is a {cls}"
            choices = ast.literal_eval(re.search(r"Choice\((\[.*?\])\)", annotation).group(1))
            items = [i.find("property/string").text for i in widget.findall("item")]
            assert items == choices, f"{widget_name} offers {items}, the parameter {parameter} accepts {choices}"
        else:
            pytest.fail(f"no check for the parameter {parameter}: {annotation} (extend this test)")


@pytest.mark.parametrize("module", sorted(MODULES))
def test_every_node_selector_receives_the_scene(module):
    """A qMRMLNodeComboBox that is not connected to the widget's mrmlSceneChanged signal lists no nodes:
    the user could not pick the T1."""
    root = ET.parse(ui_file(module)).getroot()
    assert root.find("widget").get("class") == "qMRMLWidget", f"{ui_file(module).name} top widget is not a qMRMLWidget"
    connected = {c.findtext("receiver") for c in root.iter("connection")
                 if c.findtext("signal") == "mrmlSceneChanged(vtkMRMLScene*)"
                 and c.findtext("slot") == "setMRMLScene(vtkMRMLScene*)"}
    selectors = {n for n, w in ui_widgets(module).items() if w.get("class") == "qMRMLNodeComboBox"}
    assert selectors, f"{ui_file(module).name} has no node selector"
    assert selectors <= connected, f"node selectors that never get the scene: {sorted(selectors - connected)}"


def test_the_brainmesh_ui_has_the_sections_inputs_and_controls_of_the_design():
    """The user finds T1, T2, MRA, MRV and CT volume selectors, one section per stage, Apply / Run all / Update /
    Cancel, a progress bar and a status line."""
    widgets = ui_widgets("BrainMeshModule")
    sections = [widget_property(w, "text") for w in widgets.values() if w.get("class") == "ctkCollapsibleButton"]
    assert sections == ["Inputs", "Registration", "Compartments", "Surfaces", "Vessels", "Hex mesh and flow",
                        "Outputs"], f"the sections are {sections}"
    for name in ("t1Selector", "t2Selector", "mraSelector", "mrvSelector", "ctSelector"):
        assert widgets[name].get("class") == "qMRMLNodeComboBox", f"{name} is not a volume selector"
        assert widget_property(widgets[name], "nodeTypes") == ["vtkMRMLScalarVolumeNode"], f"{name} offers no volumes"
    buttons = [widget_property(w, "text") for w in widgets.values() if w.get("class") == "QPushButton"]
    assert buttons == ["Apply", "Run all", "Update", "Cancel"], f"the buttons are {buttons}"
    assert widgets["progressBar"].get("class") == "QProgressBar" and widgets["statusLabel"].get("class") == "QLabel"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_the_module_follows_slicers_scripted_module_template(module):
    """Slicer finds a scripted module by its class names: <Module>, <Module>Widget, <Module>Logic, <Module>Test,
    with the template's base classes; the help must link the README and credit the method's paper."""
    tree = module_tree(module)
    classes = {c.name: c for c in tree.body if isinstance(c, ast.ClassDef)}
    bases = {"": "ScriptedLoadableModule", "Widget": "ScriptedLoadableModuleWidget",
             "Logic": "ScriptedLoadableModuleLogic", "Test": "ScriptedLoadableModuleTest"}
    for suffix, base in bases.items():
        name = module + suffix
        assert name in classes, f"{module}.py has no class {name}"
        assert base in {ast.unparse(b) for b in classes[name].bases}, f"{name} does not derive from {base}"
    init = ast.get_source_segment(module_file(module).read_text(encoding="utf-8"), classes[module])
    for attribute in ("title", "categories", "dependencies", "contributors", "helpText", "acknowledgementText"):
        assert f"self.parent.{attribute}" in init, f"{module} does not set parent.{attribute}"
    text = module_file(module).read_text(encoding="utf-8")
    assert "README_URL" in init and "README_URL = \"https://" in text, f"{module} help does not link the README"
    assert "10.3390/technologies3020126" in text, f"{module} does not cite Hsu et al. 2015"
    assert "loadUI(self.resourcePath(\"UI/" + module + ".ui\"))" in text, f"{module} does not load its .ui"
    assert ".connectGui(self.ui)" in text, f"{module} does not bind its .ui to the parameter node"


def test_vessel_mesh_depends_on_brainmesh_and_shares_its_links():
    """Vessel Mesh uses BrainMeshLib and its MRML adapter: Slicer must load BrainMeshModule first, and both
    modules must send the user to the same README and paper."""
    vessel = module_file("VesselModule").read_text(encoding="utf-8")
    assert 'self.parent.dependencies = ["BrainMeshModule"]' in vessel, "Vessel Mesh does not declare BrainMeshModule"
    for constant in ("README_URL", "PAPER"):
        values = []
        for module in MODULES:
            tree = module_tree(module)
            values += [ast.literal_eval(s.value) for s in tree.body if isinstance(s, ast.Assign)
                       and any(isinstance(t, ast.Name) and t.id == constant for t in s.targets)]
        assert len(values) == 2 and values[0] == values[1], f"{constant} differs between the two modules: {values}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_the_test_class_runs_every_test_from_run_test(module):
    """Slicer's Reload and Test and ctest call runTest only: a test_ method it does not call never runs."""
    tree = module_tree(module)
    test_class = next(c for c in tree.body if isinstance(c, ast.ClassDef) and c.name == module + "Test")
    methods = {f.name: f for f in test_class.body if isinstance(f, ast.FunctionDef)}
    tests = sorted(n for n in methods if n.startswith("test_"))
    assert tests, f"{module}Test has no test_ method"
    assert "runTest" in methods, f"{module}Test has no runTest"
    called = {n.func.attr for n in ast.walk(methods["runTest"]) if isinstance(n, ast.Call)
              and isinstance(n.func, ast.Attribute) and isinstance(n.func.value, ast.Name) and n.func.value.id == "self"}
    assert not set(tests) - called, f"runTest of {module}Test never calls {sorted(set(tests) - called)}"
    for name in tests:
        assert ast.get_docstring(methods[name]), f"{module}Test.{name} does not say why it matters"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_the_module_files_load_without_the_optional_packages(module):
    """Slicer imports every module file at start-up: importing the core or scikit-image there would break
    start-up on a fresh Slicer; they are imported inside the Logic, after the user agreed to install them."""
    shared = {"BrainMeshLib.slicer." + f.stem for f in SHARED_PACKAGE_FILES} | LOAD_TIME_CORE
    late = [(node.lineno, node.module) for node in module_tree(module).body
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("BrainMeshLib")
            and node.module not in shared]
    late += [(line, name) for line, name in module_level_imports(module_tree(module))
             if name not in LOAD_TIME_IMPORTS | {"BrainMeshLib"}]
    assert not late, f"{module}.py imports at load time what it must import lazily: {late}"


def test_the_shared_slicer_package_loads_without_the_optional_packages_and_the_cores_never_import_it():
    """Both module files import BrainMeshLib.slicer's GUI side when Slicer starts: it may itself load only what
    Slicer ships (and the package's own dependency-free files). The computing layers must run as the command line
    without it."""
    late = []
    shared = ({"BrainMeshLib.slicer." + f.stem for f in SHARED_PACKAGE_FILES} | {"BrainMeshLib", "BrainMeshLib.slicer"}
              | LOAD_TIME_CORE)
    for path in SHARED_PACKAGE_FILES:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        late += [(path.name, node.lineno, node.module) for node in tree.body if isinstance(node, ast.ImportFrom)
                 and node.module and node.module.startswith("BrainMeshLib") and node.module not in shared]
        late += [(path.name, line, name) for line, name in module_level_imports(tree)
                 if name not in LOAD_TIME_IMPORTS | {"BrainMeshLib"}]
    assert not late, f"BrainMeshLib.slicer imports at load time what it must import lazily: {late}"
    gui = {"BrainMeshLib.slicer." + f.stem for f in SHARED_PACKAGE_FILES if f.stem != "__init__"}
    users = []
    for path in sorted(CORES[0].rglob("*.py")):
        if SLICER_SIDE in path.parents:
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([node.module] if isinstance(node, ast.ImportFrom) and node.module else []) + \
                ([a.name for a in node.names] if isinstance(node, ast.Import) else [])
            users += [str(path.relative_to(ROOT)) for n in names if n in gui]
    assert not users, f"core files import the Slicer GUI side: {users}"


def test_the_core_modules_slicer_loads_at_start_up_import_only_the_standard_library():
    """BrainMeshLib.slicer.scene imports BrainMeshLib.core.run_paths when Slicer starts, before the install step
    brings numpy's companions: it and the package files importing it pulls in may use only the standard library,
    anywhere in the file, and importing it must load nothing else."""
    packages = [ROOT / "BrainMeshModule" / "BrainMeshLib" / "__init__.py", CORES[0] / "core" / "__init__.py"]
    stdlib = set(sys.stdlib_module_names)
    for path in LOAD_TIME_CORE_FILES + packages:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        other = [(ln, n) for ln, n in all_imports(tree) if n.split(".")[0] not in stdlib]
        assert not other, f"{path.relative_to(ROOT)} imports more than the standard library: {other}"
    code = ("import sys; before = set(sys.modules); " + "; ".join(f"import {m}" for m in sorted(LOAD_TIME_CORE))
            + "; print(sorted(m for m in set(sys.modules) - before if m.split('.')[0] not in sys.stdlib_module_names"
              " and m.split('.')[0] != 'BrainMeshLib'))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, PYTHONPATH=str(ROOT / "BrainMeshModule")))
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]", f"importing {sorted(LOAD_TIME_CORE)} loads {run.stdout.strip()}"


def test_no_core_file_imports_slicer_except_the_mrml_adapter_lazily():
    """The cores must run as the `brainmesh` command without Slicer: only BrainMeshLib/slicer/ may import slicer,
    and only inside its functions, so that importing the core never needs the Slicer application."""
    offenders = []
    for core in CORES:
        for path in sorted(core.rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            at_load = [(ln, n) for ln, n in module_level_imports(tree) if n in SLICER_NAMES]
            anywhere = [(ln, n) for ln, n in all_imports(tree) if n in SLICER_NAMES]
            rel = path.relative_to(ROOT)
            if at_load and path != SLICER_SIDE / "controls.py":   # the shared widgets: loaded by module widgets only
                offenders.append(f"{rel} imports {at_load} at module level")
            elif anywhere and SLICER_SIDE not in path.parents:
                offenders.append(f"{rel} imports {anywhere} (only the MRML adapter may)")
    assert not offenders, "; ".join(offenders)


# ------------------------------------------------------------------ CMake and files

def _module_files_on_disk(module: str):
    base = ROOT / module
    packages = [MODULES[module]] if MODULES[module] else []
    scripts = {f"{module}.py"} | {str(p.relative_to(base)) for lib in packages for p in (base / lib).rglob("*.py")
                                  if "__pycache__" not in p.parts}
    resources = {str(p.relative_to(base)) for p in (base / "Resources").rglob("*")
                 if p.is_file() and "__pycache__" not in p.parts}
    return scripts, resources


@pytest.mark.parametrize("module", sorted(MODULES))
def test_the_module_cmakelists_installs_every_python_file_and_resource(module):
    """Slicer's build installs only the files its CMakeLists names: a core file left out is an ImportError
    in the user's Slicer, an icon left out a blank module, a listed file that is gone a failed build."""
    text = (ROOT / module / "CMakeLists.txt").read_text(encoding="utf-8")
    assert re.search(r"set\(MODULE_NAME\s+" + module + r"\)", text), f"{module}/CMakeLists.txt names another module"
    scripts, resources = _module_files_on_disk(module)
    listed_scripts = cmake_list(text, "MODULE_PYTHON_SCRIPTS", module)
    listed_resources = cmake_list(text, "MODULE_PYTHON_RESOURCES", module)
    missing = sorted(scripts - set(listed_scripts)) + sorted(resources - set(listed_resources))
    assert not missing, f"{module}/CMakeLists.txt does not list (add these lines): {missing}"
    gone = sorted(f for f in listed_scripts + listed_resources if not (ROOT / module / f).is_file())
    assert not gone, f"{module}/CMakeLists.txt lists files that do not exist: {gone}"
    assert re.search(r"slicerMacroBuildScriptedModule\(\s*NAME \$\{MODULE_NAME\}\s+SCRIPTS \$\{MODULE_PYTHON_SCRIPTS\}"
                     r"\s+RESOURCES \$\{MODULE_PYTHON_RESOURCES\}\s+WITH_GENERIC_TESTS", text), \
        f"{module}/CMakeLists.txt does not build the module with slicerMacroBuildScriptedModule"
    assert "slicer_add_python_unittest(SCRIPT ${MODULE_NAME}.py)" in text, f"{module} self-tests are not registered"
    assert (ROOT / module / "Testing" / "CMakeLists.txt").is_file() and \
        (ROOT / module / "Testing" / "Python" / "CMakeLists.txt").is_file(), f"{module}/Testing is incomplete"


def test_the_extension_cmakelists_has_every_field_of_slicers_template():
    """The Extensions Index reads the EXTENSION_* fields; every module folder must be built; VMTK comes from
    SlicerVMTK, so the extension must depend on it."""
    text = (ROOT / "CMakeLists.txt").read_text(encoding="utf-8")
    assert re.search(r"project\(BrainMesh\)", text), "the extension project is not BrainMesh"
    for field in ("HOMEPAGE", "CATEGORY", "CONTRIBUTORS", "DESCRIPTION", "ICONURL", "SCREENSHOTURLS", "DEPENDS"):
        assert cmake_set(text, "EXTENSION_" + field), f"EXTENSION_{field} is not set"
    assert "SlicerVMTK" in cmake_set(text, "EXTENSION_DEPENDS").split(), "the extension does not depend on SlicerVMTK"
    for line in ("find_package(Slicer REQUIRED)", "include(${Slicer_USE_FILE})",
                 "include(${Slicer_EXTENSION_GENERATE_CONFIG})", "include(${Slicer_EXTENSION_CPACK})"):
        assert line in text, f"the extension CMakeLists lacks {line}"
    built = re.findall(r"add_subdirectory\((\w+)\)", text)
    folders = sorted(p.parent.name for p in ROOT.glob("*/CMakeLists.txt") if p.parent.name in MODULES
                     or (p.parent / f"{p.parent.name}.py").exists())
    assert sorted(built) == folders, f"add_subdirectory builds {sorted(built)}, the module folders are {folders}"


def test_the_shared_resources_the_cores_read_are_installed_where_they_look():
    """The cores read Resources/ files (reference biometrics, color table, terminology) from
    <BrainMeshLib>/../../Resources: inside Slicer that folder exists only if the extension installs them."""
    text = (ROOT / "CMakeLists.txt").read_text(encoding="utf-8")
    listed = cmake_list(text, "BRAINMESH_SHARED_RESOURCES", "the extension")
    # (viewer/: the report viewer's bundle, built at set-up and installed as a folder when present)
    shared = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "Resources").rglob("*") if p.is_file()
                    and p.relative_to(ROOT / "Resources").parts[0] not in ("Icons", "Screenshots", "viewer"))
    assert "install(DIRECTORY Resources/viewer OPTIONAL" in text, "the viewer bundle is not installed with the extension"
    assert sorted(listed) == shared, (f"CMakeLists.txt installs {sorted(listed)}, Resources/ holds {shared}: "
                                      "update BRAINMESH_SHARED_RESOURCES")
    assert "DESTINATION ${Slicer_INSTALL_QTSCRIPTEDMODULES_LIB_DIR}/../Resources" in text, \
        "the shared resources are not installed next to the scripted modules"
    core = ROOT / "BrainMeshModule" / "BrainMeshLib"
    assert (core.parents[1] / "Resources") == ROOT / "Resources", "the source tree no longer matches that layout"


def test_the_extension_urls_point_at_files_of_this_repository():
    """The icon and screenshot the catalog shows must be files that exist in the repository, at the address
    the CMakeLists gives, and every link must name the same repository."""
    text = (ROOT / "CMakeLists.txt").read_text(encoding="utf-8")
    home = cmake_set(text, "EXTENSION_HOMEPAGE").rstrip("/")
    owner_repo = home.split("github.com/")[-1]
    raw = f"https://raw.githubusercontent.com/{owner_repo}/main/"
    urls = [cmake_set(text, "EXTENSION_ICONURL")] + cmake_set(text, "EXTENSION_SCREENSHOTURLS").split()
    for url in urls:
        assert url.startswith(raw), f"{url} is not a file of {home}"
        assert (ROOT / url[len(raw):]).is_file(), f"{url} names {url[len(raw):]}, which is not in the repository"
    catalog = json.loads((ROOT / "BrainMesh.json").read_text(encoding="utf-8"))
    assert catalog["scm_url"].removesuffix(".git") == home, f"BrainMesh.json scm_url {catalog['scm_url']} is not {home}"
    for module in MODULES:
        assert f'README_URL = "{home}#readme"' in module_file(module).read_text(encoding="utf-8"), f"{module} help links another README"


# ------------------------------------------------------------------ catalog entry

def test_the_catalog_entry_validates_against_slicers_schema():
    """The Slicer Extensions Index rejects a catalog entry that does not validate; it must also agree with the
    CMakeLists (category, dependencies)."""
    jsonschema = pytest.importorskip("jsonschema")
    entry = json.loads((ROOT / "BrainMesh.json").read_text(encoding="utf-8"))
    validator = jsonschema.Draft7Validator(CATALOG_SCHEMA)
    errors = [f"{'/'.join(map(str, e.path)) or '(top)'}: {e.message}" for e in validator.iter_errors(entry)]
    assert not errors, f"BrainMesh.json does not validate: {errors}"
    assert entry["$schema"] == CATALOG_SCHEMA_URL, f"BrainMesh.json names schema {entry['$schema']}"
    broken = {k: v for k, v in entry.items() if k != "scm_url"} | {"scmurl": entry["scm_url"]}
    assert not validator.is_valid(broken), "the schema check accepts an entry without scm_url: it checks nothing"
    text = (ROOT / "CMakeLists.txt").read_text(encoding="utf-8")
    assert entry["category"] == cmake_set(text, "EXTENSION_CATEGORY"), "catalog and CMake categories differ"
    depends = [d for d in cmake_set(text, "EXTENSION_DEPENDS").split() if d != "NA"]
    assert sorted(entry.get("build_dependencies", [])) == sorted(depends), \
        f"catalog build_dependencies {entry.get('build_dependencies')} are not EXTENSION_DEPENDS {depends}"


# ------------------------------------------------------------------ pictures

@pytest.mark.parametrize("path, size", [
    ("Resources/Icons/BrainMesh.png", (128, 128)),
    ("BrainMeshModule/Resources/Icons/BrainMeshModule.png", (128, 128)),
    ("VesselModule/Resources/Icons/VesselModule.png", (128, 128)),
    ("Resources/Screenshots/BrainMesh_seg3d_head_cutaway.png", None),
    ("Resources/Screenshots/BrainMesh_slicer_3d_view.png", None),
    ("Resources/Screenshots/BrainMesh_phantom.png", None),
    ("Resources/Screenshots/BrainMesh_spine.png", None),
])
def test_the_icons_and_screenshot_are_real_pictures(path, size):
    """The Extensions Manager shows a 128x128 icon and the screenshot: a missing, blank or one-colour file is
    what the user would see."""
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy
    file = ROOT / path
    assert file.is_file(), f"{path} is missing"
    reader = vtk.vtkPNGReader()
    assert reader.CanReadFile(str(file)), f"{path} is not a PNG"
    reader.SetFileName(str(file))
    reader.Update()
    image = reader.GetOutput()
    dims = image.GetDimensions()[:2]
    if size:
        assert dims == size, f"{path} is {dims[0]}x{dims[1]}, Slicer expects {size[0]}x{size[1]}"
    else:
        assert min(dims) >= 400, f"the screenshot is only {dims[0]}x{dims[1]}"
    pixels = vtk_to_numpy(image.GetPointData().GetScalars()).reshape(-1, image.GetNumberOfScalarComponents())
    rgb = pixels[:, :3]
    if pixels.shape[1] == 4:
        rgb = rgb[pixels[:, 3] > 0]
        assert 0.05 < len(rgb) / len(pixels), f"{path} is almost entirely transparent"
    colours = len({tuple(p) for p in rgb[:: max(1, len(rgb) // 5000)]})
    assert colours >= 50, f"{path} has only {colours} colours: not a rendering"


# ------------------------------------------------------------------ VMTK behind one shim

def test_vmtk_is_found_through_the_shim_from_the_wheel():
    """Outside Slicer the vessel core gets VMTK's centerline filters from the pip wheel, through the shim."""
    pytest.importorskip("vmtk")
    from BrainMeshLib.vessels.vmtk_shim import import_vtkvmtk
    vtkvmtk = import_vtkvmtk()
    for name in ("vtkvmtkPolyDataCenterlines", "vtkvmtkCenterlineBranchExtractor", "vtkvmtkPolyBallLine"):
        assert hasattr(vtkvmtk, name), f"the shim gives no {name}"
    assert vtkvmtk.vtkvmtkPolyDataCenterlines().IsA("vtkPolyDataAlgorithm"), "the centerline filter is not a VTK filter"


def test_the_shim_finds_vmtk_in_the_slicer_vmtk_layout():
    """Inside Slicer there is no `vmtk` package, only SlicerVMTK's per-kit modules: the shim must find those.
    Simulated with the wheel's kit modules imported as top-level modules and `vmtk` made unimportable."""
    vmtk = pytest.importorskip("vmtk")
    kits = Path(vmtk.__file__).parent
    code = ("import sys; sys.modules['vmtk'] = None; sys.path.insert(0, sys.argv[1]); "
            "from BrainMeshLib.vessels.vmtk_shim import import_vtkvmtk; v = import_vtkvmtk(); "
            "print(v.__name__); print(v.vtkvmtkPolyDataCenterlines().GetClassName())")
    env = dict(os.environ, PYTHONPATH=str(ROOT / "VesselModule") + os.pathsep + str(ROOT / "BrainMeshModule"))
    run = subprocess.run([sys.executable, "-c", code, str(kits)], capture_output=True, text=True, encoding="utf-8", errors="replace", env=env, timeout=60)
    assert run.returncode == 0, f"the shim does not find the SlicerVMTK layout: {run.stderr.strip()[-400:]}"
    assert "SlicerVMTK" in run.stdout and "vtkvmtkPolyDataCenterlines" in run.stdout, run.stdout


def test_the_shim_says_what_to_install_when_vmtk_is_missing():
    """Without VMTK the user must read what to install, not a bare ImportError of some kit."""
    code = ("import sys; sys.modules['vmtk'] = None\n"
            "for k in ('vtkvmtkCommonPython', 'vtkvmtkComputationalGeometryPython'): sys.modules[k] = None\n"
            "from BrainMeshLib.vessels.vmtk_shim import import_vtkvmtk, vmtk_available\n"
            "assert not vmtk_available()\n"
            "try:\n    import_vtkvmtk()\nexcept ImportError as e:\n    print(e)\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT / "VesselModule") + os.pathsep + str(ROOT / "BrainMeshModule"))
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, encoding="utf-8", errors="replace", env=env, timeout=60)
    assert run.returncode == 0, run.stderr
    assert "pip install vmtk" in run.stdout and "SlicerVMTK" in run.stdout, f"the message was: {run.stdout.strip()}"


# ------------------------------------------------------------------ the Logic's scene step, on real MRML

@pytest.fixture(scope="module")
def scene_step():
    """BrainMeshLib.slicer.scene (resultFiles / resultKind / addResultFilesToScene), on slicer-core's MRML."""
    pytest.importorskip("slicer")
    from BrainMeshLib.slicer import scene
    return vars(scene)


@pytest.fixture(scope="module")
def result_folder(tmp_path_factory):
    """A results folder as the stages write it: compartments, a surface, curves, a table, a transform, and
    files that must not become nodes (label map, table schema, inputs)."""
    import numpy as np
    import SimpleITK as sitk
    import vtk
    from BrainMeshLib.io.markups import write_centerlines_mrk_json
    from BrainMeshLib.io.segio import write_label_seg_nrrd
    from BrainMeshLib.io.tables import write_table_tsv
    from BrainMeshLib.io.vtkio import write_mesh
    from BrainMeshLib.vessels.graph import synthetic_tree

    out = tmp_path_factory.mktemp("results")
    labels = np.zeros((20, 24, 28), np.uint8)
    labels[2:18, 2:22, 2:26] = 1
    labels[4:16, 4:20, 4:24] = 2
    labels[7:13, 7:17, 7:21] = 5
    image = sitk.GetImageFromArray(labels)
    image.SetSpacing((1.0, 1.0, 1.5))
    image.SetOrigin((-14.0, -12.0, -15.0))
    write_label_seg_nrrd(image, out / "compartments.seg.nrrd")
    sitk.WriteImage(image, str(out / "labels.nii.gz"))
    sphere = vtk.vtkSphereSource()
    sphere.SetRadius(9.0)
    sphere.SetCenter(1.0, 2.0, 3.0)
    sphere.Update()
    (out / "surfaces").mkdir()
    write_mesh(sphere.GetOutput(), out / "surfaces" / "skull.vtp")
    tree = synthetic_tree(generations=2)
    write_centerlines_mrk_json(tree, out / "centerlines.mrk.json")
    (out / "branches.count").write_text(str(tree.GetNumberOfCells()))
    write_table_tsv([{"structure": "skull", "volume_ml": 1.25}, {"structure": "white_matter", "volume_ml": 0.5}],
                    out / "biometrics.tsv")
    (out / "registration").mkdir()
    sitk.WriteTransform(sitk.Euler3DTransform((0, 0, 0), 0.0, 0.0, 0.1, (2.0, 0.0, 0.0)),
                        str(out / "registration" / "T2.tfm"))
    sitk.WriteImage(sitk.Cast(image, sitk.sitkFloat32), str(out / "registration" / "T2_on_T1.nii.gz"))
    (out / "inputs").mkdir()
    sitk.WriteImage(image, str(out / "inputs" / "T1.nrrd"))
    sitk.WriteImage(sitk.Cast(image, sitk.sitkFloat32), str(out / "inputs" / "T2.nrrd"))
    return out


def _files(folder: Path):
    return sorted(p for p in folder.rglob("*") if p.is_file())


def test_the_results_reach_the_scene_as_slicers_own_nodes_in_one_folder(scene_step, result_folder):
    """What the user gets after a run: one segmentation with named segments, a model in the label color, one
    curve per branch with its radius, a table, the registration transform; all in one subject-hierarchy folder,
    with their data read; no node for the files that are not results (label map, schema, inputs)."""
    from BrainMeshLib.slicer.nodes import new_scene
    from BrainMeshLib.core import labels as label_table
    slicer = pytest.importorskip("slicer")
    scene = new_scene()
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "T1")
    grid = vtk.vtkImageData()
    grid.SetDimensions(28, 24, 20)
    grid.AllocateScalars(vtk.VTK_UNSIGNED_CHAR, 1)
    volume.SetAndObserveImageData(grid)
    volume.SetSpacing(1.0, 1.0, 1.5)
    added = scene_step["addResultFilesToScene"](scene, scene_step["resultFiles"]({"paths": {
        str(p): p for p in _files(result_folder)}}), result_folder, "BrainMesh test", referenceVolume=volume)
    classes = sorted(n.GetClassName() for n in added)
    assert classes.count("vtkMRMLSegmentationNode") == 1, f"expected one segmentation, got {classes}"
    assert classes.count("vtkMRMLModelNode") == 1, f"expected one model (the skull), got {classes}"
    assert classes.count("vtkMRMLTableNode") == 1, f"expected one table (biometrics), got {classes}"
    assert classes.count("vtkMRMLLinearTransformNode") == 1, f"expected the T2 transform, got {classes}"
    branches = int((result_folder / "branches.count").read_text(encoding="utf-8"))
    assert classes.count("vtkMRMLMarkupsCurveNode") == branches, \
        f"expected {branches} curves, one per branch of the tree, got {classes.count('vtkMRMLMarkupsCurveNode')}"
    volumes = [n for n in added if n.IsA("vtkMRMLVolumeNode")]
    assert [v.GetName() for v in volumes] == ["T2 moved"], \
        f"expected only the moved T2 as a new volume, got {[v.GetName() for v in volumes]}"
    transform = next(n for n in added if n.IsA("vtkMRMLLinearTransformNode"))
    assert volumes[0].GetParentTransformNode() is transform, "the moved T2 is not under its registration transform"
    assert volumes[0].GetImageData() is not None, "the moved T2 holds no image"

    segmentation_node = next(n for n in added if n.IsA("vtkMRMLSegmentationNode"))
    assert segmentation_node.GetSegmentation().GetConversionParameter("Reference image geometry"), \
        "the segmentation does not take the T1's geometry (the Segment Editor would edit on another grid)"
    segmentation = segmentation_node.GetSegmentation()
    names = sorted(segmentation.GetNthSegment(i).GetName() for i in range(segmentation.GetNumberOfSegments()))
    assert names == ["scalp", "skull", "white_matter"], f"the segments are {names}"
    model = next(n for n in added if n.IsA("vtkMRMLModelNode"))
    assert model.GetName() == "skull" and model.GetPolyData().GetNumberOfPoints() > 0, "the skull model is empty"
    assert model.GetDisplayNode().GetColor() == pytest.approx(label_table.BY_NAME["skull"].color_float), \
        "the skull is not in its label-table color"
    table = next(n for n in added if n.IsA("vtkMRMLTableNode"))
    assert table.GetNumberOfRows() == 2, f"the biometrics table has {table.GetNumberOfRows()} rows, not 2"
    for curve in (n for n in added if n.IsA("vtkMRMLMarkupsCurveNode")):
        assert curve.GetNumberOfControlPoints() >= 2, f"curve {curve.GetName()} has no points"
        assert curve.GetMeasurement("Radius") is not None, f"curve {curve.GetName()} carries no radius"

    sh = slicer.vtkMRMLSubjectHierarchyNode.GetSubjectHierarchyNode(scene)
    folders = [sh.GetItemByName("BrainMesh test")]
    assert folders[0], "there is no 'BrainMesh test' folder"
    for node in added:
        item, top = sh.GetItemByDataNode(node), None
        while item and item != sh.GetSceneItemID():
            top, item = item, sh.GetItemParent(item)
        assert top == folders[0], f"{node.GetName()} is not under the run's folder"


def test_a_result_slicer_cannot_read_leaves_the_scene_as_it_was(scene_step, result_folder, tmp_path):
    """If one file of a run cannot be read, the user must not be left with half a run in the data tree."""
    from BrainMeshLib.slicer.nodes import new_scene
    slicer = pytest.importorskip("slicer")
    broken = tmp_path / "results"
    shutil.copytree(result_folder, broken)
    (broken / "surfaces" / "white_matter.vtp").write_text("<VTKFile>this is not a surface</VTKFile>")
    scene = new_scene()
    sh = slicer.vtkMRMLSubjectHierarchyNode.ResolveSubjectHierarchy(scene)
    before = scene.GetNumberOfNodes()
    with pytest.raises(Exception):
        scene_step["addResultFilesToScene"](scene, _files(broken), broken, "BrainMesh broken")
    assert scene.GetNumberOfNodes() == before, (f"{scene.GetNumberOfNodes() - before} nodes of the failed run "
                                                "stayed in the scene")
    assert not sh.GetItemByName("BrainMesh broken"), "the failed run's folder stayed in the data tree"


def test_only_result_files_become_nodes(scene_step, result_folder):
    """Inputs, label maps, schema files and the stage record are working files: nodes of them would clutter
    the user's data tree."""
    kinds = {p.relative_to(result_folder).as_posix(): scene_step["resultKind"](p, result_folder)
             for p in _files(result_folder)}
    assert kinds["compartments.seg.nrrd"] == ("segmentation", "compartments")
    assert kinds["surfaces/skull.vtp"] == ("model", "skull")
    assert kinds["registration/T2.tfm"] == ("transform", "T2 to T1")
    assert kinds["registration/T2_on_T1.nii.gz"] == ("volume", "T2 on T1")
    for working in ("labels.nii.gz", "biometrics.schema.tsv", "inputs/T1.nrrd"):
        assert kinds[working] is None, f"{working} would become a node ({kinds[working]})"


def test_a_second_run_in_the_same_folder_updates_the_nodes_it_already_made(result_folder, tmp_path):
    """The review loop rewrites result files in place: the models the user already sees must show the new
    surface, and no second copy may appear in the data tree."""
    from BrainMeshLib.slicer.nodes import new_scene, nodes_by_class
    from BrainMeshLib.io.vtkio import write_mesh
    pytest.importorskip("slicer")
    from BrainMeshLib.slicer import scene as shared_scene
    ns = vars(shared_scene)
    folder = tmp_path / "results"
    shutil.copytree(result_folder, folder)
    scene = new_scene()
    skull_file = folder / "surfaces" / "skull.vtp"
    first = ns["addResultFilesToScene"](scene, [skull_file], folder, "run 1")
    points_before = first[0].GetPolyData().GetNumberOfPoints()
    finer = vtk.vtkSphereSource()
    finer.SetRadius(9.0)
    finer.SetThetaResolution(40)
    finer.SetPhiResolution(40)
    finer.Update()
    write_mesh(finer.GetOutput(), skull_file)
    left = ns["rereadChangedFiles"](scene, [skull_file, folder / "biometrics.tsv"])
    assert left == [folder / "biometrics.tsv"], f"files still to add: {left}"
    assert first[0].GetPolyData().GetNumberOfPoints() == finer.GetOutput().GetNumberOfPoints() != points_before, \
        "the skull model still shows the surface from before"
    assert len([n for n in nodes_by_class(scene, "vtkMRMLModelNode") if n.GetName() == "skull"]) == 1, \
        "a second skull model appeared"


# ------------------------------------------------------------------ long work in a child process

@pytest.fixture(scope="module")
def background():
    """The modules' child-process runner (BrainMeshLib.slicer.background.BackgroundRun)."""
    from BrainMeshLib.slicer.background import BackgroundRun
    return BackgroundRun


def test_a_background_run_shows_the_core_progress_and_its_one_line_error(background, tmp_path):
    """While the core works in a child process the user sees its stage and progress; when a command is refused
    the user reads the CLI's one line, and the commands after it do not run."""
    from BrainMeshLib.io.vtkio import write_mesh
    from BrainMeshLib.vessels.graph import synthetic_tree
    tree = write_mesh(synthetic_tree(generations=2), tmp_path / "tree.vtp")
    out = tmp_path / "results"
    run = background([["flow", "--centerlines", str(tree), "--out", str(out)],
                      ["register", "--fixed", str(tmp_path / "missing.nii.gz"), "--moving", str(tree),
                       "--out-transform", str(out / "registration" / "T2.tfm")],
                      ["flow", "--centerlines", str(tree), "--out", str(tmp_path / "never")]],
                     out, python=sys.executable).start()
    seen = []
    while (code := run.poll()) is None:
        seen.append((run.stage, round(run.fraction, 3)))
        time.sleep(0.05)
    assert code == 2, f"a refused command must end the run with the CLI's exit 2, got {code}: {run.log[-3:]}"
    assert run.stage in ("flow", "register") and any(s == "flow" for s, _f in seen), \
        f"no progress of the flow stage reached the GUI: {run.log}"
    assert 0 < run.fraction <= 2 / 3, f"progress over the three commands is {run.fraction}, expected within the first two"
    assert "missing.nii.gz" in run.lastError and "\n" not in run.lastError, f"the error shown is {run.lastError!r}"
    assert (out / "flow.tsv").is_file() and not (tmp_path / "never").exists(), \
        "the first command's results are missing, or a command after the refused one ran"
    assert (out / "flow.tsv") in run.outputFiles(), "the results folder listing misses flow.tsv"


def test_cancel_stops_the_child_process_at_once(background, tmp_path):
    """Cancel must stop the work within seconds and say the run did not succeed (nothing is loaded)."""
    out = tmp_path / "phantom"
    run = background([["phantom", "--out", str(out), "--spacing", "4"]], out, python=sys.executable).start()
    time.sleep(0.5)
    assert run.poll() is None, f"the phantom ended before it could be cancelled: {run.log}"
    started = time.monotonic()
    run.cancel()
    code = run.wait(timeout_s=10)
    assert run.cancelled and code != 0, f"a cancelled run ended with {code}"
    assert time.monotonic() - started < 6, "the child process did not stop within 6 s"
    assert not any(p.name.startswith(".tmp-") for p in run.outputFiles()), "half-written files are offered as results"


def _logic_method(module: str, method: str):
    """A method of <module>Logic compiled alone, with the class constants (STAGES, MOVING) it reads."""
    import types
    source = module_file(module).read_text(encoding="utf-8")
    logic = next(c for c in ast.parse(source).body if isinstance(c, ast.ClassDef) and c.name == module + "Logic")
    constants = {t.id: ast.literal_eval(s.value) for s in logic.body if isinstance(s, ast.Assign)
                 for t in s.targets if isinstance(t, ast.Name) and t.id.isupper()}
    function = next(f for f in logic.body if isinstance(f, ast.FunctionDef) and f.name == method)
    from BrainMeshLib.core.run_paths import RunPaths
    namespace = {"pathlib": __import__("pathlib"), "RunPaths": RunPaths}
    exec(compile(ast.Module(body=[function], type_ignores=[]), str(module_file(module)), "exec"), namespace)
    return types.MethodType(namespace[method], types.SimpleNamespace(**constants))


@pytest.mark.parametrize("module, stages", [
    ("BrainMeshModule", ["registration", "compartments", "surfaces", "vessels", "hexmesh", "flow"]),
    ("BrainMeshModule", ["all"]),
    ("VesselModule", ["vessels", "hexmesh", "flow"]),
])
def test_the_command_lines_the_buttons_run_are_ones_the_cli_accepts(module, stages, tmp_path):
    """Apply and Run all run the `brainmesh` command line: an option the CLI does not know would end every run
    with a usage error before any work."""
    import types
    from BrainMeshLib.cli import build_parser
    commands = _logic_method(module, "commands")
    inputs = {name: tmp_path / f"{name}.nrrd" for name in ("T1", "T2", "MRA", "MRV", "CT", "reference")}
    lines = commands(types.SimpleNamespace(registrationOptimizer="oneplusone", freesurferAseg=tmp_path / "aseg.mgz"),
                     stages, inputs, tmp_path / "out")
    if module == "BrainMeshModule":
        with_aseg = [line for line in lines if line[0] in ("run", "compartments")]
        assert with_aseg and all("--aseg" in line for line in with_aseg), f"the FreeSurfer aseg is not passed: {lines}"
        assert all("--ct" in line for line in with_aseg), f"the CT is not passed: {lines}"
    expected = {"all": 1, "registration": 4}
    assert len(lines) == sum(expected.get(s, 1) for s in stages), f"{stages} gave the command lines {lines}"
    parser = build_parser()
    for line in lines:
        try:
            parser.parse_args(line)
        except SystemExit:
            pytest.fail(f"the CLI refuses the command line `brainmesh {' '.join(line)}`")
    assert [line[0] for line in lines] == [s for s in (["run"] if stages == ["all"] else
                                                       ["register"] * 4 + stages[1:] if stages[0] == "registration"
                                                       else stages)], f"the commands run in this order: {lines}"
