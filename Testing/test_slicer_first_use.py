"""What a user meets on the first Apply inside 3D Slicer, checked without Slicer.

One test (or a few) for each first-use failure: the Vessel module offering the install step,
the install itself in the background with pip's own error, Cancel through Slicer's launcher
(PythonSlicer starts python-real as its child: the stand-in Testing/launcher_standin.py does
the same), Update and the self-tests in the background process, results in front of the user
(slice views, 3D surface, 3D view, a live scene that keeps its version), and the vessel stage
refusing clearly without VMTK.
"""

import ast
import os
import pathlib
import stat
import subprocess
import sys
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
MODULES = ("BrainMeshModule", "VesselModule")
#: longest a poll() or cancel() of a background run may take in the GUI thread (s)
GUI_CALL_BUDGET_S = 0.2


def _tree(module: str) -> ast.Module:
    path = ROOT / module / f"{module}.py"
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def _class(module: str, suffix: str) -> ast.ClassDef:
    return next(c for c in _tree(module).body if isinstance(c, ast.ClassDef) and c.name == module + suffix)


def _method(cls: ast.ClassDef, name: str) -> ast.FunctionDef:
    return next(f for f in cls.body if isinstance(f, ast.FunctionDef) and f.name == name)


def _called_attributes(node) -> set:
    return {n.func.attr for n in ast.walk(node) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)}


def _alive(pid: int) -> bool:
    """Whether process *pid* exists and is not a zombie."""
    try:
        state = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _env_with_core() -> dict:
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "BrainMeshModule"), str(ROOT / "VesselModule")]))


# ------------------------------------------------------------------ 1: one install step for both modules

@pytest.mark.parametrize("module", MODULES)
def test_every_run_button_of_both_modules_goes_through_the_one_install_step(module):
    """A first Apply in either module must offer the install of what Slicer lacks: the Vessel module that
    skipped it failed with "No module named 'skimage'". Apply, Run all and Update each go through the shared
    step (BrainMeshLib.slicer's RunControls.runAfterInstall), which installs from the one list."""
    widget = _class(module, "Widget")
    for handler in ("onApplyButton", "onRunAllButton", "onUpdateButton"):
        calls = _called_attributes(_method(widget, handler))
        assert "runAfterInstall" in calls, f"{module}Widget.{handler} starts work without the install step"


def test_the_install_list_covers_every_package_the_cores_import_and_never_slicers_own():
    """A package the core imports that the list lacks fails in the middle of a run; one that Slicer ships
    (numpy, scipy, vtk, SimpleITK) or VMTK's wheel (its own VTK) would break Slicer if pip installed it."""
    from importlib.metadata import packages_distributions
    from BrainMeshLib.slicer.install import requirementName, requirements
    listed = {requirementName(r) for r in requirements()}
    assert not listed & {"numpy", "scipy", "vtk", "simpleitk", "vmtk"}, f"the list names Slicer's own: {listed}"
    distributions = packages_distributions()
    optional = {"vmtk", "mmgpy"}   # SlicerVMTK inside Slicer; mmgpy only on request (volume_mesh.improve_quality)
    optional |= {"bids", "dask", "distributed", "psutil"}   # brainmesh bids only: the modules run no cohort
    host = {"numpy", "scipy", "SimpleITK", "vtk", "vtkmodules"}
    imported = set()
    for core in (ROOT / "BrainMeshModule" / "BrainMeshLib",):
        for path in core.rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Import):
                    imported |= {a.name.split(".")[0] for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    imported.add(node.module.split(".")[0])
    third_party = imported - set(sys.stdlib_module_names) - host - optional - {
        "BrainMeshLib", "slicer", "qt", "ctk"}
    missing = sorted(m for m in third_party
                     if not {d.lower() for d in distributions.get(m, [m])} & listed)
    assert not missing, f"the cores import {missing}, which Resources/slicer-requirements.txt does not install"


def test_a_list_naming_slicers_own_package_is_refused(tmp_path):
    """Installing numpy or vtk from the registry into Slicer breaks Slicer and every extension built against
    its versions: a list that names one must be refused before pip runs."""
    from BrainMeshLib.slicer.install import requirements
    bad = tmp_path / "requirements.txt"
    bad.write_text("meshio>=5\nvtk>=9.3\n", encoding="utf-8")
    with pytest.raises(ValueError, match="vtk"):
        requirements(bad)


# ------------------------------------------------------------------ 2: the install in the background, with pip's error

def test_no_module_installs_synchronously_under_a_wait_cursor():
    """The first Apply installed hundreds of MB under a wait cursor with the output only in the console:
    the module files must not call slicer.util.pip_install (which blocks) at all."""
    for module in MODULES:
        calls = _called_attributes(_tree(module))
        assert "pip_install" not in calls, f"{module}.py still installs with slicer.util.pip_install (blocking)"


def test_the_install_holds_slicers_own_versions(tmp_path):
    """pip must be told the host's numpy, scipy, vtk and SimpleITK as constraints, so that no package's own
    pins (numba's numpy ceiling) move them, and be asked for exactly the missing requirements."""
    from importlib.metadata import version
    from BrainMeshLib.slicer.install import InstallRun
    run = InstallRun(["meshio>=5.3", "numba>=0.61"], tmp_path / "constraints.txt", python=sys.executable)
    pins = (tmp_path / "constraints.txt").read_text(encoding="utf-8").split()
    for name in ("numpy", "scipy", "vtk", "SimpleITK"):
        assert f"{name}=={version(name)}" in pins, f"{name} is not held at {version(name)}: {pins}"
    command = run.commands[0]
    assert command[0] == "install" and "-c" in command and command[-2:] == ["meshio>=5.3", "numba>=0.61"], command


def test_a_failing_install_ends_in_the_background_with_pips_own_message(tmp_path):
    """Offline or behind a proxy, pip fails: the user must get pip's own message for the error dialog, and
    the GUI must go on drawing while pip works (no call of the GUI thread waits)."""
    from BrainMeshLib.slicer.install import InstallRun
    missing = tmp_path / "brainmesh_missing_wheel-1.0-py3-none-any.whl"
    run = InstallRun([str(missing)], tmp_path / "constraints.txt", python=sys.executable).start()
    slowest = 0.0
    deadline = time.monotonic() + 120
    while True:
        started = time.perf_counter()
        code = run.poll()
        slowest = max(slowest, time.perf_counter() - started)
        if code is not None or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert code not in (None, 0), f"the failing install ended with {code}"
    assert "ERROR:" in run.lastError and missing.name in run.lastError, f"the error shown is {run.lastError!r}"
    assert slowest < GUI_CALL_BUDGET_S, f"a poll of the install held the GUI {slowest:.2f} s"


# ------------------------------------------------------------------ 3: Cancel through Slicer's launcher

@pytest.fixture()
def launcher(tmp_path):
    """An executable that behaves as PythonSlicer: the launcher process starts the real Python as its child."""
    script = tmp_path / "PythonSlicer"
    script.write_text(f'#!/bin/sh\nexec "{sys.executable}" "{ROOT / "Testing" / "launcher_standin.py"}" "$@"\n',
                      encoding="utf-8")
    script.chmod(script.stat().st_mode | stat.S_IXUSR)
    return script


def _files(folder: pathlib.Path) -> dict:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()} \
        if folder.is_dir() else {}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_cancel_through_the_launcher_ends_the_real_python_and_nothing_is_written_after(launcher, tmp_path,
                                                                                      monkeypatch):
    """In Slicer, ending PythonSlicer alone left python-real writing results seconds after Cancel, and the
    poll that waited for its output froze the GUI. Cancel must end the whole process tree at once: no
    process left, no file written after, and no call from the GUI thread waiting."""
    from BrainMeshLib.slicer.background import BackgroundRun
    pids = tmp_path / "child.pid"
    monkeypatch.setenv("LAUNCHER_CHILD_PID_FILE", str(pids))
    out = tmp_path / "phantom"
    run = BackgroundRun([["phantom", "--out", str(out), "--spacing", "3"]], out, python=str(launcher)).start()
    deadline = time.monotonic() + 60
    while not run.stage and run.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert run.poll() is None, f"the phantom ended before it could be cancelled: {run.log}"
    child = int(pids.read_text().split()[0])
    assert _alive(child), "the launcher's child (python-real) is not running"
    started = time.perf_counter()
    run.cancel()
    slowest = time.perf_counter() - started
    files_at_cancel = _files(out)
    while True:
        started = time.perf_counter()
        code = run.poll()
        slowest = max(slowest, time.perf_counter() - started)
        if code is not None:
            break
        time.sleep(0.05)
    assert not _alive(child), "python-real (the launcher's child) still runs after Cancel"
    time.sleep(3.0)
    later = _files(out)
    assert code != 0 and run.cancelled, f"the cancelled run ended with {code}"
    assert slowest < GUI_CALL_BUDGET_S, f"cancel() or poll() held the GUI thread {slowest:.2f} s"
    assert set(later) <= set(files_at_cancel) and all(later[f] == files_at_cancel[f] for f in later), \
        f"files written or changed after Cancel: {sorted(set(later) - set(files_at_cancel))}"
    assert not any(".tmp-" in f for f in later), "half-written files were left in the results folder"


def test_each_command_starts_in_a_process_group_of_its_own_without_a_console_window(monkeypatch):
    """The group is what Cancel ends (POSIX: a new session); on Windows the child must not pop up a console
    window for each command (CREATE_NO_WINDOW) and must be its own group for taskkill /T."""
    from BrainMeshLib.slicer import background
    assert background.popenOptions() == {"start_new_session": True} or os.name == "nt"
    monkeypatch.setattr(background.os, "name", "nt")
    monkeypatch.setattr(subprocess, "CREATE_NO_WINDOW", 0x08000000, raising=False)
    monkeypatch.setattr(subprocess, "CREATE_NEW_PROCESS_GROUP", 0x00000200, raising=False)
    flags = background.popenOptions()["creationflags"]
    assert flags & 0x08000000 and flags & 0x00000200, f"Windows creation flags {flags:#x}"


# ------------------------------------------------------------------ 4: Update and self-tests in the background

#: Logic calls that do the work in the calling process (for scripts and the headless tests)
IN_PROCESS = {"process", "update", "runAll"}


@pytest.mark.parametrize("module", MODULES)
def test_no_button_and_no_self_test_runs_the_work_in_slicers_process(module):
    """Update and the self-tests ran surfaces, tetrahedra and numba compilation in Slicer's process: the GUI
    froze and the surfaces stage forked Slicer. The Widget and the Test class must start every piece of work
    in the background process (the Logic's ...InBackground calls), never the in-process ones."""
    for suffix in ("Widget", "Test"):
        cls = _class(module, suffix)
        calls = {n.func.attr for n in ast.walk(cls) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
                 and ast.unparse(n.func.value).endswith("logic")}
        assert not calls & IN_PROCESS, f"{module}{suffix} runs {sorted(calls & IN_PROCESS)} in Slicer's process"
    assert "runInProcess" not in _called_attributes(_class(module, "Widget")), \
        f"{module}Widget still runs work in the GUI process"


def test_the_core_never_forks_the_slicer_application(tmp_path):
    """A forked copy of the Slicer application (its Qt objects, its OpenGL context) is not safe: inside the
    application the per-surface work must use threads, while the command line (the background process)
    may still fork."""
    code = ("import sys, types; from BrainMeshLib.core.parallel import can_fork; before = can_fork(); "
            "sys.modules['slicer'] = types.SimpleNamespace(app=object()); "
            "print(before, can_fork())")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env_with_core(),
                         timeout=60)
    assert run.returncode == 0, run.stderr
    before, inside = run.stdout.split()
    assert inside == "False", "the core would fork the Slicer application"
    assert before == str(sys.platform.startswith("linux")), "the command line no longer forks on Linux"


# ------------------------------------------------------------------ 5: results in front of the user

def test_saving_a_bundle_leaves_the_live_scene_its_own_version(tmp_path):
    """The bundle writer stamped the live scene "Slicer4.4.0" and never restored it: the user's next save
    reloads as a legacy scene. The stamp may go into the written file only."""
    pytest.importorskip("slicer")
    from BrainMeshLib.slicer.mrml import save_mrb
    from BrainMeshLib.slicer.nodes import new_scene
    scene = new_scene()
    scene.SetVersion("Slicer5.10.0 34045")
    save_mrb(scene, tmp_path / "review.mrb")
    assert scene.GetVersion() == "Slicer5.10.0 34045", f"the live scene is now version {scene.GetVersion()}"


# ------------------------------------------------------------------ 6: vessels without VMTK

def test_the_vessel_stage_without_vmtk_is_refused_in_one_line_naming_slicer_vmtk(tmp_path):
    """Without SlicerVMTK the vessel stage swallowed the ImportError and said "no vessels found", sending the
    user to look for a fault in the images. It must stop before any work with one line that names SlicerVMTK,
    exit 2, and write nothing."""
    from BrainMeshLib.phantom.writer import write_phantom
    from BrainMeshLib.core.progress import silent
    phantom = tmp_path / "phantom"
    write_phantom(phantom, seed=0, spacing_mm=4.0, progress=silent())
    out = tmp_path / "vessels"
    code = ("import sys; sys.modules['vmtk'] = None\n"
            "for k in ('vtkvmtkCommonPython', 'vtkvmtkComputationalGeometryPython'): sys.modules[k] = None\n"
            "from BrainMeshLib.cli import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    started = time.monotonic()
    run = subprocess.run([sys.executable, "-c", code, "vessels", "--quiet", "--mra", str(phantom / "MRA.nii.gz"),
                          "--out", str(out)], capture_output=True, text=True, env=_env_with_core(), timeout=300)
    seconds = time.monotonic() - started
    lines = [line for line in run.stderr.splitlines() if line.strip()]
    assert run.returncode == 2, f"exit {run.returncode}: {run.stderr[-400:]}"
    assert len(lines) == 1 and "SlicerVMTK" in lines[0] and "no vessels found" not in lines[0], lines
    assert not out.exists() or not any(out.rglob("*")), f"files written: {sorted(out.rglob('*'))}"
    assert seconds < 20, f"the refusal came after {seconds:.0f} s of work"


# ------------------------------------------------------------------ what Slicer really ships

def test_every_slicer_util_function_the_modules_call_exists_in_slicers_util():
    """The dialogs, views and exports go through slicer.util: a name Slicer's util.py lacks fails only when the
    user presses the button. Checked against the util.py that the slicer-core wheel ships (Slicer's own)."""
    util = pytest.importorskip("slicer.util")
    files = [ROOT / m / f"{m}.py" for m in MODULES] + sorted((ROOT / "BrainMeshModule" / "BrainMeshLib" / "slicer").glob("*.py"))
    used = set()
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Attribute) and ast.unparse(node.value) == "slicer.util":
                used.add(node.attr)
    assert used, "no slicer.util call found"
    missing = sorted(name for name in used if not hasattr(util, name))
    assert not missing, f"Slicer's util.py has no {missing}"


def test_weight_packages_install_without_their_requirements(tmp_path):
    """deepbet's metadata pulls PyTorch and its CUDA libraries (GBs, and a second numpy pin inside Slicer):
    its model files must come from the no-deps list, in a second pip call with --no-deps, and the main
    list must carry the runtime (ONNX Runtime) that runs them."""
    from BrainMeshLib.slicer.install import NO_DEPS_FILE, InstallRun, requirementName, requirements
    assert "deepbet" in {requirementName(r) for r in requirements(NO_DEPS_FILE)}
    assert {"onnxruntime", "onnx"} <= {requirementName(r) for r in requirements()}
    run = InstallRun(["meshio>=5.3"], tmp_path / "constraints.txt", python=sys.executable, noDeps=["deepbet==1.0.2"])
    assert len(run.commands) == 2 and "--no-deps" not in run.commands[0]
    assert "--no-deps" in run.commands[1] and run.commands[1][-1] == "deepbet==1.0.2", run.commands
    only = InstallRun([], tmp_path / "constraints.txt", python=sys.executable, noDeps=["deepbet==1.0.2"])
    assert len(only.commands) == 1 and "--no-deps" in only.commands[0]
