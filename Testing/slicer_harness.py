"""Run the Slicer modules' Logic classes headless, on real MRML (slicer-core), in pytest.

The module files (BrainMeshModule.py, VesselModule.py) import Slicer's application classes
(qt, ScriptedLoadableModule, parameterNodeWrapper), which slicer-core lacks. So the Logic
classes and the scene functions are compiled from the source
(:func:`module_functions`) into a namespace whose ``slicer`` is
slicer-core with the two application pieces the Logic reaches for: ``slicer.mrmlScene`` (a
real vtkMRMLScene) and ``slicer.util.exportNode`` (here real MRML storage nodes write the
node, as exportNode does for an untransformed volume or a segmentation). The parameter node
is a plain namespace with the fields and defaults of the module's @parameterNodeWrapper class,
read from the source, so a field the Logic reads that the wrapper lacks fails here too.

Used by test_slicer_module_static.py (module_functions), test_slicer_registration_options.py,
test_slicer_logic.py and test_slicer_review.py.
The expensive runs (phantom, Logic runs) are made once per session (:func:`shared_run`) and
copied by the tests that change them.
"""

import ast
import json
import logging
import os
import pathlib
import re
import shutil
import sys
import tempfile
import time
import types
from contextlib import contextmanager
from typing import Optional

import numpy as np
import vtk

#: the repository root (the module folders are under it)
ROOT = pathlib.Path(__file__).resolve().parents[1]

#: what is compiled from BrainMeshModule.py (the rest of what the Logic uses comes from BrainMeshLib.slicer)
BRAINMESH_NAMES = ["BrainMeshModuleLogic"]
#: the same for VesselModuleLogic
VESSEL_NAMES = ["VesselModuleLogic", "writeSeedPoints"]
#: the load-time imports of the module files that need the Slicer GUI (Qt widgets): not compiled here
GUI_ONLY = {"BrainMeshLib.slicer.controls"}
#: the phantom the Logic tests run on (mm): the coarsest the phantom allows, to stay within the test budget
PHANTOM_SPACING_MM = 4.0


def _slicer():
    import slicer
    return slicer


class SlicerCore(types.ModuleType):
    """slicer-core's ``slicer`` plus ``slicer.mrmlScene`` and ``slicer.util.exportNode`` of the application."""

    def __init__(self):
        super().__init__("slicer")
        self.mrmlScene = None
        self.util = types.SimpleNamespace(exportNode=self._exportNode)
        self.app = types.SimpleNamespace(temporaryPath=tempfile.gettempdir())

    def __getattr__(self, name):
        return getattr(_slicer(), name)

    @staticmethod
    def _exportNode(node, filename, properties=None, world=False):
        """Write *node* with the storage node Slicer would use (volumes: archetype; segmentations: .seg.nrrd)."""
        slicer = _slicer()
        assert node.GetParentTransformNode() is None, "this stand-in exports untransformed nodes only"
        if node.IsA("vtkMRMLSegmentationNode"):
            storage = slicer.vtkMRMLSegmentationStorageNode()
        elif node.IsA("vtkMRMLVolumeNode"):
            storage = slicer.vtkMRMLVolumeArchetypeStorageNode()
        else:
            raise AssertionError(f"this stand-in does not export {node.GetClassName()}")
        storage.SetFileName(filename)
        return bool(storage.WriteData(node))


SLICER = SlicerCore()


def module_file(module: str) -> pathlib.Path:
    return ROOT / module / f"{module}.py"


def module_functions(module: str, names, namespace: dict) -> dict:
    """Compile functions (or classes) of a module file from its source alone (the file itself imports Slicer's application
    classes, which slicer-core lacks) into *namespace*, with the file's line numbers for tracebacks."""
    source = module_file(module).read_text(encoding="utf-8")
    namespace.setdefault("__file__", str(module_file(module)))
    for node in ast.parse(source).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and node.name in names:
            exec(compile(ast.Module(body=[node], type_ignores=[]), str(module_file(module)), "exec"), namespace)
    missing = set(names) - set(namespace)
    assert not missing, f"{module}.py has no function {sorted(missing)}"
    return namespace


def _shared() -> dict:
    """What both module files import from BrainMeshLib when Slicer loads them, read from their top-level
    imports (so a new import there needs no change here)."""
    import importlib
    found = {}
    for module in ("BrainMeshModule", "VesselModule"):
        for node in ast.parse(module_file(module).read_text(encoding="utf-8")).body:
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("BrainMeshLib") \
                    and node.module not in GUI_ONLY:
                found.update({a.asname or a.name: getattr(importlib.import_module(node.module), a.name)
                              for a in node.names})
    return found


def _namespace():
    return {**_shared(), "slicer": SLICER, "vtk": vtk, "pathlib": pathlib, "os": os, "json": json, "re": re, "time": time,
            "logging": logging, "tempfile": tempfile, "shutil": shutil, "sys": sys, "Optional": Optional,
            "queue": __import__("queue"), "threading": __import__("threading"),
            "subprocess": __import__("subprocess"), "ScriptedLoadableModuleLogic": object}


def _constants(module: str, names) -> dict:
    text = module_file(module).read_text(encoding="utf-8")
    found = {}
    for constant in names:
        match = re.search(rf'^{constant} = "([^"]+)"', text, re.M)
        if match:
            found[constant] = match.group(1)
    return found


_COMPILED = {}


def brainmesh_module() -> types.ModuleType:
    """BrainMeshModule.py's Logic and scene functions, compiled against slicer-core, as a module object."""
    if "BrainMeshModule" not in _COMPILED:
        namespace = _namespace()
        namespace.update(_constants("BrainMeshModule", ("README_URL",)))
        module_functions("BrainMeshModule", BRAINMESH_NAMES, namespace)
        module = types.ModuleType("BrainMeshModule")
        module.__dict__.update(namespace)
        _COMPILED["BrainMeshModule"] = module
    return _COMPILED["BrainMeshModule"]


def vessel_module() -> types.ModuleType:
    """VesselModule.py's Logic compiled against slicer-core."""
    if "VesselModule" not in _COMPILED:
        namespace = _namespace()
        module_functions("VesselModule", VESSEL_NAMES, namespace)
        module = types.ModuleType("VesselModule")
        module.__dict__.update(namespace)
        _COMPILED["VesselModule"] = module
    return _COMPILED["VesselModule"]


@contextmanager
def installed(scene):
    """Within: ``slicer.mrmlScene`` is *scene* and ``import BrainMeshModule`` gives the compiled module."""
    previous_scene, previous_module = SLICER.mrmlScene, sys.modules.get("BrainMeshModule")
    SLICER.mrmlScene = scene
    sys.modules["BrainMeshModule"] = brainmesh_module()
    try:
        yield
    finally:
        SLICER.mrmlScene = previous_scene
        if previous_module is None:
            sys.modules.pop("BrainMeshModule", None)
        else:
            sys.modules["BrainMeshModule"] = previous_module


def parameters(module: str, **values) -> types.SimpleNamespace:
    """The module's parameter node as a namespace: every @parameterNodeWrapper field with its default
    (None for node fields and fields without one), then *values*. An unknown field name is an error."""
    source = module_file(module).read_text(encoding="utf-8")
    wrapper = next(c for c in ast.parse(source).body if isinstance(c, ast.ClassDef)
                   and any(ast.unparse(d).endswith("parameterNodeWrapper") for d in c.decorator_list))
    fields = {}
    for statement in wrapper.body:
        if isinstance(statement, ast.AnnAssign):
            fields[statement.target.id] = (ast.literal_eval(statement.value) if statement.value is not None
                                           else None)
    unknown = set(values) - set(fields)
    assert not unknown, f"{module}'s parameter node has no field {sorted(unknown)}"
    fields.update(values)
    return types.SimpleNamespace(**fields)


# ------------------------------------------------------------------ data

def new_scene():
    """An empty scene with the view nodes Slicer's default layout has (Red, Yellow, Green slice views with
    their composite nodes; 3D view "1" with its camera), so that what a run shows can be checked."""
    from BrainMeshLib.slicer.nodes import new_scene as new_mrml_scene
    slicer = _slicer()
    factory = slicer.vtkSegmentationConverterFactory.GetInstance()
    if not factory.GetConverterRules():   # what Slicer's Segmentations module registers at start-up
        for rule in ("vtkBinaryLabelmapToClosedSurfaceConversionRule", "vtkClosedSurfaceToBinaryLabelmapConversionRule",
                     "vtkClosedSurfaceToFractionalLabelmapConversionRule",
                     "vtkFractionalLabelmapToClosedSurfaceConversionRule"):
            factory.RegisterConverterRule(getattr(slicer, rule)())
    scene = new_mrml_scene()
    for name in ("Red", "Yellow", "Green"):
        slice_node = slicer.vtkMRMLSliceNode()
        slice_node.SetLayoutName(name)
        slice_node.SetName(f"Slice{name}")
        scene.AddNode(slice_node)
        composite = slicer.vtkMRMLSliceCompositeNode()
        composite.SetLayoutName(name)
        scene.AddNode(composite)
    view = slicer.vtkMRMLViewNode()
    view.SetLayoutName("1")
    scene.AddNode(view)
    camera = slicer.vtkMRMLCameraNode()
    camera.SetLayoutName("1")
    camera.SetPosition(0.0, 500.0, 0.0)
    camera.SetFocalPoint(0.0, 0.0, 0.0)
    scene.AddNode(camera)
    return scene


def volume_nodes(scene, phantom: pathlib.Path, modalities=("T1", "T2", "MRA", "MRV")) -> dict:
    """Volume nodes of the phantom's images (named T1, T2, ...), as "Add data" would make them."""
    import SimpleITK as sitk
    from BrainMeshLib.slicer.nodes import volume_node_from_image
    return {m: volume_node_from_image(scene, sitk.ReadImage(str(phantom / f"{m}.nii.gz"), sitk.sitkFloat32), m)
            for m in modalities}


_RUNS = {}


def shared_run(name: str, tmp_path_factory, make):
    """*make(folder)* once per session under a fresh temporary folder; later calls return its result.

    Tests that change what a run wrote must copy it first (:func:`copy_results`).
    """
    if name not in _RUNS:
        _RUNS[name] = make(tmp_path_factory.mktemp(name.replace(" ", "_")))
    return _RUNS[name]


def phantom(tmp_path_factory) -> pathlib.Path:
    """The digital head phantom (seed 0) at :data:`PHANTOM_SPACING_MM`, written once per session."""
    def make(folder):
        from BrainMeshLib.phantom.writer import write_phantom
        from BrainMeshLib.core.progress import silent
        write_phantom(folder, seed=0, spacing_mm=PHANTOM_SPACING_MM, progress=silent())
        return folder
    return shared_run("phantom 4 mm", tmp_path_factory, make)


def result_files(folder: pathlib.Path) -> list:
    """Every file of a results folder (what BackgroundRun.outputFiles gives the Apply button's scene step)."""
    return sorted(p for p in pathlib.Path(folder).rglob("*") if p.is_file() and not p.name.startswith(".tmp-"))


def copy_results(*folders, to: pathlib.Path) -> pathlib.Path:
    """Copy results folders into one folder *to* (later folders add their files; their stage records join)."""
    import json
    records = {}
    for folder in folders:
        record = pathlib.Path(folder) / ".brainmesh" / "stages.json"
        if record.is_file():
            records.update(json.loads(record.read_text(encoding="utf-8")))
        shutil.copytree(folder, to, dirs_exist_ok=True)
    if records:
        (to / ".brainmesh" / "stages.json").write_text(json.dumps(records, indent=1, sort_keys=True) + "\n",
                                                      encoding="utf-8")
    return to


def digests(folder: pathlib.Path, relative_paths) -> dict:
    """relative path -> SHA-256 of the file's bytes (None when missing)."""
    import hashlib
    out = {}
    for rel in relative_paths:
        p = pathlib.Path(folder) / rel
        out[rel] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
    return out


# ------------------------------------------------------------------ scene queries

def subject_hierarchy(scene):
    return _slicer().vtkMRMLSubjectHierarchyNode.GetSubjectHierarchyNode(scene)


def top_folder(scene, node) -> str:
    """Name of the top-level subject-hierarchy item *node* lies under ("" when at the scene level)."""
    sh = subject_hierarchy(scene)
    item, top = sh.GetItemByDataNode(node), None
    while item and item != sh.GetSceneItemID():
        top, item = item, sh.GetItemParent(item)
    return sh.GetItemName(top) if top and top != sh.GetItemByDataNode(node) else ""


def folder_path(scene, node) -> list:
    """Names of the subject-hierarchy folders from the top one down to *node*'s parent."""
    sh = subject_hierarchy(scene)
    names, item = [], sh.GetItemParent(sh.GetItemByDataNode(node))
    while item and item != sh.GetSceneItemID():
        names.insert(0, sh.GetItemName(item))
        item = sh.GetItemParent(item)
    return names


def parent_folder(scene, node) -> str:
    sh = subject_hierarchy(scene)
    parent = sh.GetItemParent(sh.GetItemByDataNode(node))
    return sh.GetItemName(parent) if parent and parent != sh.GetSceneItemID() else ""


def nodes(scene, class_name: str) -> list:
    """Every node that IsA *class_name*, in scene order."""
    return [scene.GetNthNode(i) for i in range(scene.GetNumberOfNodes()) if scene.GetNthNode(i).IsA(class_name)]


def segment_names(segmentation_node) -> list:
    segmentation = segmentation_node.GetSegmentation()
    return [segmentation.GetNthSegment(i).GetName() for i in range(segmentation.GetNumberOfSegments())]


def model_points_lps(model) -> np.ndarray:
    """The model's points in LPS millimetres (the scene holds RAS)."""
    from vtk.util.numpy_support import vtk_to_numpy
    mesh = model.GetMesh()
    ras = vtk_to_numpy(mesh.GetPoints().GetData()).astype(float)
    return ras * np.array([-1.0, -1.0, 1.0])


def segment_array(segmentation_node, segment_name: str, reference_image):
    """The segment's binary labelmap as a numpy (k, j, i) array on the grid of the SimpleITK *reference_image*,
    as the Segment Editor holds it (Slicer's own export)."""
    import SimpleITK as sitk
    from vtk.util.numpy_support import vtk_to_numpy
    from BrainMeshLib.slicer.nodes import volume_node_from_image
    slicer = _slicer()
    scene = segmentation_node.GetScene()
    grid = sitk.Image(reference_image.GetSize(), sitk.sitkUInt8)
    grid.CopyInformation(reference_image)
    reference = volume_node_from_image(scene, grid, "reference grid")
    labelmap = scene.AddNewNodeByClass("vtkMRMLLabelMapVolumeNode")
    try:
        ids = vtk.vtkStringArray()
        ids.InsertNextValue(segmentation_node.GetSegmentation().GetSegmentIdBySegmentName(segment_name))
        assert slicer.vtkSlicerSegmentationsModuleLogic.ExportSegmentsToLabelmapNode(
            segmentation_node, ids, labelmap, reference), f"Slicer could not export segment {segment_name}"
        data = labelmap.GetImageData()
        return vtk_to_numpy(data.GetPointData().GetScalars()).reshape(data.GetDimensions()[::-1]) > 0
    finally:
        scene.RemoveNode(labelmap)
        scene.RemoveNode(reference)


def set_segment_array(segmentation_node, segment_name: str, mask, reference_image) -> None:
    """Replace the segment's binary labelmap by *mask* ((k, j, i) on *reference_image*'s grid), as the Segment
    Editor's effects do (vtkSlicerSegmentationsModuleLogic.SetBinaryLabelmapToSegment, mode replace)."""
    import SimpleITK as sitk
    from BrainMeshLib.slicer.nodes import volume_node_from_image
    slicer = _slicer()
    scene = segmentation_node.GetScene()
    image = sitk.GetImageFromArray(np.asarray(mask, np.uint8))
    image.CopyInformation(reference_image)
    volume = volume_node_from_image(scene, image, "edit", labelmap=True)
    try:
        oriented = slicer.vtkSlicerSegmentationsModuleLogic.CreateOrientedImageDataFromVolumeNode(volume)
        segment_id = segmentation_node.GetSegmentation().GetSegmentIdBySegmentName(segment_name)
        assert slicer.vtkSlicerSegmentationsModuleLogic.SetBinaryLabelmapToSegment(
            oriented, segmentation_node, segment_id,
            slicer.vtkSlicerSegmentationsModuleLogic.MODE_REPLACE), f"Slicer refused the edit of {segment_name}"
    finally:
        scene.RemoveNode(volume)


# ------------------------------------------------------------------ the runs the Logic tests share

def _apply(scene, logic, p) -> dict:
    """What the Apply button does: the Logic's process with the stages the parameter node switches on.
    Returns "parameters", "logic", "added" (the nodes the run added to *scene*) and "seconds"."""
    before = {scene.GetNthNode(i).GetID() for i in range(scene.GetNumberOfNodes())}
    started = time.perf_counter()
    logic.process(p, logic.checkedStages(p))
    seconds = time.perf_counter() - started
    added = [scene.GetNthNode(i) for i in range(scene.GetNumberOfNodes()) if scene.GetNthNode(i).GetID() not in before]
    return {"parameters": p, "logic": logic, "added": added, "seconds": seconds}


def brainmesh_run(tmp_path_factory) -> dict:
    """BrainMeshModuleLogic.process on the phantom's T1 and T2 volume nodes with the stages the Apply button
    would run for them (registration, compartments, surfaces and tetrahedra), once per session.

    Returns "scene", "volumes", "parameters", "logic", "added" (the new nodes), "out" (results folder),
    "phantom", "seconds".
    """
    def make(out):
        folder = phantom(tmp_path_factory)
        scene = new_scene()
        volumes = volume_nodes(scene, folder, ("T1", "T2"))
        module = brainmesh_module()
        with installed(scene):
            logic = module.BrainMeshModuleLogic()
            p = parameters("BrainMeshModule", t1Volume=volumes["T1"], t2Volume=volumes["T2"], outputDirectory=out)
            return dict(_apply(scene, logic, p), scene=scene, volumes=volumes, out=out, phantom=folder)
    return shared_run("brainmesh run", tmp_path_factory, make)


def vessel_run(tmp_path_factory) -> dict:
    """VesselModuleLogic.process on the phantom's MRA and MRV (reference: the T1) with vessels, hex mesh and
    flow, once per session. Returns the same keys as :func:`brainmesh_run`."""
    def make(out):
        folder = phantom(tmp_path_factory)
        scene = new_scene()
        volumes = volume_nodes(scene, folder, ("T1", "MRA", "MRV"))
        module = vessel_module()
        with installed(scene):
            logic = module.VesselModuleLogic()
            p = parameters("VesselModule", mraVolume=volumes["MRA"], mrvVolume=volumes["MRV"],
                           referenceVolume=volumes["T1"], outputDirectory=out)
            return dict(_apply(scene, logic, p), scene=scene, volumes=volumes, out=out, phantom=folder)
    return shared_run("vessel run", tmp_path_factory, make)
