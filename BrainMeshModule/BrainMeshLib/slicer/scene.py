"""The results folder to the scene: result files become nodes under one subject-hierarchy folder.

Shared by BrainMeshModule and VesselModule. Every function takes the scene it works on and
uses only MRML classes (slicer-core has them), so it runs headless as in Slicer. Node creation
itself is :class:`BrainMeshLib.slicer.mrml.SceneBuilder`'s; :func:`showResults` puts what a run added
in front of the user (slice views, 3D view).
"""

import json
import os
import pathlib
import re

import vtk

from BrainMeshLib.core.run_paths import NAMES, RunPaths

def exportNodeTo(exportNode, node, path: pathlib.Path, what: str) -> pathlib.Path:
    """Write *node* (a volume or segmentation) to *path* in world coordinates with Slicer's own
    writer *exportNode* (the module's ``slicer.util.exportNode``), its folder made first;
    InputError naming *what* when Slicer cannot write it."""
    from BrainMeshLib.core.errors import InputError
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a fresh properties dict each call: exportNode stores the file format in it
    if not exportNode(node, str(path), {}, world=True):
        raise InputError(f"{what} '{node.GetName()}': could not be written to {path}")
    return path


#: folders whose files never become nodes (inputs, the Slicer review copies, scene copies, stage records)
_NOT_RESULTS = tuple(f"{d}/" for d in (NAMES.inputs_dir, NAMES.review_dir, NAMES.scene_dir, NAMES.cache_dir))


def rereadChangedFiles(scene, files) -> list:
    """Let nodes whose storage file is one of *files* read it again; returns the files no node shows yet."""
    wanted = {str(pathlib.Path(f).resolve()): pathlib.Path(f) for f in files}
    for i in range(scene.GetNumberOfNodes()):
        node = scene.GetNthNode(i)
        storage = node.GetStorageNode() if node.IsA("vtkMRMLStorableNode") else None
        if storage is not None and storage.GetFileName():
            key = str(pathlib.Path(storage.GetFileName()).resolve())
            if key in wanted:
                if not storage.ReadData(node):
                    raise RuntimeError(f"Slicer could not read {storage.GetFileName()}")
                wanted.pop(key)
    return sorted(wanted.values())


def resultFiles(result) -> list:
    """Every existing file named in a pipeline result (its "paths" mapping, possibly nested)."""
    if isinstance(result, dict):
        values = result["paths"].values() if isinstance(result.get("paths"), dict) else result.values()
    elif isinstance(result, (list, tuple)):
        values = result
    else:
        values = [result]
    found = []
    for value in values:
        if isinstance(value, (dict, list, tuple)):
            found += resultFiles(value)
        elif isinstance(value, (str, os.PathLike)) and pathlib.Path(value).is_file():
            found.append(pathlib.Path(value))
    return found


def _modality(fileName: str) -> str:
    """"T2" of registration/T2.tfm or registration/T2_on_T1.nii.gz."""
    stem = fileName.split(".")[0]
    return stem[:-len("_on_T1")] if stem.endswith("_on_T1") else stem


def resultKind(path: pathlib.Path, resultsDir: pathlib.Path):
    """(kind, node name) a result file becomes in the scene, or None for files the user does not need as nodes.

    kind is one of "segmentation", "model", "curves", "table", "transform", "volume" (docs/DESIGN.md file names).
    """
    path = pathlib.Path(path)
    try:
        relative = path.relative_to(resultsDir).as_posix()
    except ValueError:
        relative = path.name
    name = path.name
    if relative.startswith(_NOT_RESULTS) or name.startswith(".tmp-"):
        return None
    if name.endswith(".seg.nrrd"):
        return "segmentation", name[:-len(".seg.nrrd")]
    if name.endswith(".mrk.json"):   # the run's curves file, not the per-curve copies a written scene keeps
        return ("curves", name[:-len(".mrk.json")]) if "/" not in relative else None
    if name.endswith(".schema.tsv"):
        return None
    if name.endswith(".tsv"):
        return "table", name[:-len(".tsv")]
    if path.suffix in (".tfm", ".h5") and relative.startswith(f"{NAMES.registration_dir}/"):
        return "transform", f"{name.split('.')[0]} to T1"
    if name.endswith((".nii.gz", ".nrrd", ".nii")) and relative.startswith(f"{NAMES.registration_dir}/"):
        return "volume", f"{_modality(name)} on T1"   # registration/<M>_on_T1.nii.gz (pipeline.run_all's name)
    if path.suffix == ".stl" and path.with_suffix(".vtp").is_file():
        return None   # the STL export of a surface that is there as .vtp: one model per surface
    if path.suffix in (".vtp", ".vtu", ".vtk", ".stl") and name != NAMES.centerlines.name:
        return "model", name.split(".")[0]
    return None


#: the node attribute that marks the nodes a run added (registerAllLoaded never registers them again)
CREATED_BY_RUN = "BrainMesh.CreatedByRun"
#: inputs/<this file>: the node name of each other loaded volume exportInputs wrote (file stem -> name)
VOLUME_NAMES_FILE = NAMES.volume_names.name


def volumesToRegister(scene, chosen) -> list:
    """(file stem, node) of every scalar volume of *scene* that "Register all loaded volumes" registers to the T1.

    Left out: the *chosen* input nodes (the T1 and the selected T2, MRA, MRV), label maps, and
    the volumes a BrainMesh run added (marked with :data:`CREATED_BY_RUN`). The stem is the
    node name made file-safe and unique, never one of T1, T2, MRA, MRV (those are the inputs').
    """
    chosen = {node.GetID() for node in chosen if node is not None}
    used = {"t1", "t2", "mra", "mrv"}
    found = []
    for i in range(scene.GetNumberOfNodes()):
        node = scene.GetNthNode(i)
        if (not node.IsA("vtkMRMLScalarVolumeNode") or node.IsA("vtkMRMLLabelMapVolumeNode")
                or node.GetID() in chosen or node.GetAttribute(CREATED_BY_RUN)):
            continue
        stem = re.sub(r"[^A-Za-z0-9_-]+", "_", node.GetName() or "volume").strip("_") or "volume"
        unique, n = stem, 1
        while unique.lower() in used:
            n += 1
            unique = f"{stem}_{n}"
        used.add(unique.lower())
        found.append((unique, node))
    return found


def addResultFilesToScene(scene, files, resultsDir: pathlib.Path, folderName: str, referenceVolume=None,
                          harden: bool = False) -> list:
    """Make nodes of result *files* in *scene* through :class:`BrainMeshLib.slicer.mrml.SceneBuilder` and read their data.

    Everything lands under one subject-hierarchy folder *folderName*; segmentations take the
    geometry of *referenceVolume*. A registration transform comes with the moving volume under
    it ("T2 moved": the exported input, shown aligned with the T1 as in Slicer's registration
    modules; the user's own node is left alone), or, when the input file is not there, with the
    volume resampled onto the T1 grid. Another loaded volume registered with "Register all loaded
    volumes" keeps its node name: "<volume> to T1" and "<volume> moved" (inputs/volume-names.json).
    With *harden* each moved volume is hardened: the transform goes into its IJK-to-RAS matrix and
    it has no parent transform left. Every node added is marked with :data:`CREATED_BY_RUN`.
    If anything fails, every item added is removed again and the error is raised: the scene is as
    it was. Returns the new data nodes.
    """
    import slicer
    from BrainMeshLib.slicer.mrml import SceneBuilder
    from BrainMeshLib.slicer.scalars import FLOW_ARRAY
    createdByRun = CREATED_BY_RUN
    resultsDir = pathlib.Path(resultsDir)
    layout = RunPaths(resultsDir)
    namesFile = layout.volume_names
    names = json.loads(namesFile.read_text(encoding="utf-8")) if namesFile.is_file() else {}
    builder = SceneBuilder(folderName)
    adders = {"segmentation": builder.add_segmentation, "model": builder.add_model, "curves": builder.add_curves,
              "table": builder.add_table, "volume": builder.add_volume}
    files = sorted(pathlib.Path(f) for f in files)
    for path in files:
        kind = resultKind(path, resultsDir)
        if not kind:
            continue
        modality = _modality(path.name)
        name = names.get(modality, modality)
        if kind[0] == "transform":
            moving = layout.input_copy(modality, ".nrrd")
            if moving.is_file():
                builder.add_volume(f"{name} moved", moving)
                builder.add_transform(f"{name} to T1", path, applies_to=[f"{name} moved"])
            else:
                builder.add_transform(f"{name} to T1", path)
        elif kind[0] == "volume" and layout.input_copy(_modality(path.name), ".nrrd").is_file() \
                and any(f.suffix == ".tfm" and _modality(f.name) == _modality(path.name) for f in files):
            continue   # the moved volume under its transform shows the same, at its own resolution
        elif kind[0] == "volume":
            builder.add_volume(f"{name} on T1", path)
        elif kind == ("model", "centerlines_flow"):   # the flow network, colored by flow (mL/min)
            builder.add_model(kind[1], path, scalars=FLOW_ARRAY)
        elif kind == ("model", "dye") and layout.dye.is_file():
            builder.add_dye_sequence("dye", layout.dye, path)   # the angiogram: a time slider
        else:
            adders[kind[0]](kind[1], path)
    sh = slicer.vtkMRMLSubjectHierarchyNode.ResolveSubjectHierarchy(scene)

    def items():
        ids = vtk.vtkIdList()
        sh.GetItemChildren(sh.GetSceneItemID(), ids, True)
        return {ids.GetId(i) for i in range(ids.GetNumberOfIds())}

    if not builder.items:
        return []   # nothing new (an Update whose files the scene's nodes re-read): no empty folder either
    itemsBefore = items()
    nodesBefore = {scene.GetNthNode(i).GetID() for i in range(scene.GetNumberOfNodes())}
    existing = _folderItem(sh, sh.GetSceneItemID(), folderName)
    # curves are written anew for each run (one file per curve): an Update replaces the ones this folder holds
    oldCurves = ([scene.GetNthNode(i) for i in range(scene.GetNumberOfNodes())
                  if scene.GetNthNode(i).IsA("vtkMRMLMarkupsCurveNode")
                  and scene.GetNthNode(i).GetAttribute(createdByRun) == folderName]
                 if any(item.kind == "curves" for item in builder.items) else [])
    try:
        builder.build(layout.scene_dir, scene=scene)
        added = [scene.GetNthNode(i) for i in range(scene.GetNumberOfNodes())]
        added = [n for n in added if n.GetID() not in nodesBefore and n.IsA("vtkMRMLStorableNode")
                 and n.GetStorageNode() is not None]
        for node in added:
            if not node.GetStorageNode().ReadData(node):
                raise RuntimeError(f"Slicer could not read {node.GetStorageNode().GetFileName()}")
            if node.IsA("vtkMRMLSegmentationNode") and referenceVolume is not None:
                node.SetReferenceImageGeometryParameterFromVolumeNode(referenceVolume)
        for node in added:
            node.SetAttribute(createdByRun, folderName)
            if harden and node.IsA("vtkMRMLVolumeNode") and node.GetParentTransformNode() is not None:
                node.HardenTransform()
    except Exception:
        for i in reversed(range(scene.GetNumberOfNodes())):   # nodes first (their items go with them)
            node = scene.GetNthNode(i)
            if node is not None and node.GetID() not in nodesBefore:
                scene.RemoveNode(node)
        for item in sorted(items() - itemsBefore, reverse=True):   # then the run's (now empty) folders
            sh.RemoveItem(item, False, False)
        raise
    for curve in oldCurves:
        _removeWithItsNodes(scene, curve)
    _groupCurvesBySystem(sh, [n for n in added if n.IsA("vtkMRMLMarkupsCurveNode")])
    if existing:   # a later run in the same folder (Update): its items join the folder the user already has
        newRoot = next(item for item in sorted(items() - itemsBefore)
                       if sh.GetItemParent(item) == sh.GetSceneItemID() and sh.GetItemName(item) == folderName)
        _mergeFolder(sh, newRoot, existing)
    return added


def _groupCurvesBySystem(sh, curves) -> None:
    """Put each centerline curve (``artery_007``, ``vein_012``) into an "arteries" / "veins" folder inside its
    curves folder, so the user can show or hide one vessel system at once."""
    from BrainMeshLib.io.markups import parse_curve_name   # lazily: this package loads before the optional ones
    folders = {"artery": "arteries", "vein": "veins"}   # system of BrainMeshLib.io.markups.curve_name -> folder
    made = {}
    for curve in curves:
        system = folders.get(parse_curve_name(curve.GetName())[0])
        if system is None:
            continue
        item = sh.GetItemByDataNode(curve)
        parent = sh.GetItemParent(item)
        if (parent, system) not in made:
            made[(parent, system)] = _folderItem(sh, parent, system) or sh.CreateFolderItem(parent, system)
        sh.SetItemParent(item, made[(parent, system)])


def _folderItem(sh, parent: int, name: str) -> int:
    """The subject-hierarchy folder *name* directly under *parent* that holds no data node (0 when none)."""
    ids = vtk.vtkIdList()
    sh.GetItemChildren(parent, ids, False)
    for i in range(ids.GetNumberOfIds()):
        item = ids.GetId(i)
        if sh.GetItemName(item) == name and sh.GetItemDataNode(item) is None:
            return item
    return 0


def _mergeFolder(sh, source: int, target: int) -> None:
    """Move the children of folder *source* into folder *target* (sub-folders of the same name merged), then
    remove *source*; folders left empty (the curves an Update replaced) go too."""
    ids = vtk.vtkIdList()
    sh.GetItemChildren(source, ids, False)
    for item in [ids.GetId(i) for i in range(ids.GetNumberOfIds())]:
        same = _folderItem(sh, target, sh.GetItemName(item)) if sh.GetItemDataNode(item) is None else 0
        if same:
            _mergeFolder(sh, item, same)
        else:
            sh.SetItemParent(item, target)
    sh.RemoveItem(source, False, False)
    children = vtk.vtkIdList()
    sh.GetItemChildren(target, children, False)
    for item in [children.GetId(i) for i in range(children.GetNumberOfIds())]:
        inner = vtk.vtkIdList()
        sh.GetItemChildren(item, inner, True)
        if sh.GetItemDataNode(item) is None and inner.GetNumberOfIds() == 0:
            sh.RemoveItem(item, False, False)


def _removeWithItsNodes(scene, node) -> None:
    """Remove *node* with its display and storage nodes."""
    attached = [node.GetNthDisplayNode(i) for i in range(node.GetNumberOfDisplayNodes())]
    attached += [node.GetStorageNode()] if node.GetStorageNode() is not None else []
    scene.RemoveNode(node)
    for other in attached:
        if other is not None and other.GetScene() is scene:
            scene.RemoveNode(other)


#: share of the moved volume shown over the T1 in the slice views
MOVED_OPACITY = 0.5


def _movedVolume(added):
    """The first registered volume a run added ("T2 moved", or "T2 on T1" resampled), else None."""
    for node in added:
        if node.IsA("vtkMRMLScalarVolumeNode") and node.GetName().endswith((" moved", " on T1")):
            return node
    return None


def showResults(scene, added, t1Node=None) -> None:
    """Put what a run added in front of the user, as Slicer's own modules do after loading data.

    Every slice view shows the T1 (else the first volume added) with the moved volume over it
    at :data:`MOVED_OPACITY` and the segmentation over both; the segmentation gets its closed
    surface (the 3D view shows it); models and curves are made visible; each 3D camera looks
    at the centre of the T1 from its own direction, far enough to see the whole head.
    """
    volumes = [n for n in added if n.IsA("vtkMRMLScalarVolumeNode") and not n.IsA("vtkMRMLLabelMapVolumeNode")]
    background = t1Node if t1Node is not None else (volumes[0] if volumes else None)
    moved = _movedVolume(added)
    for i in range(scene.GetNumberOfNodesByClass("vtkMRMLSliceCompositeNode")):
        composite = scene.GetNthNodeByClass(i, "vtkMRMLSliceCompositeNode")
        if background is not None:
            composite.SetBackgroundVolumeID(background.GetID())
        if moved is not None and moved is not background:
            composite.SetForegroundVolumeID(moved.GetID())
            composite.SetForegroundOpacity(MOVED_OPACITY)
    for node in added:
        if node.IsA("vtkMRMLSegmentationNode"):
            if node.GetDisplayNode() is None:
                node.CreateDefaultDisplayNodes()
            node.CreateClosedSurfaceRepresentation()
            display = node.GetDisplayNode()
            display.SetVisibility(True)
            display.SetVisibility2D(True)
            display.SetVisibility3D(True)
        elif node.IsA("vtkMRMLModelNode") or node.IsA("vtkMRMLMarkupsCurveNode"):
            if node.GetDisplayNode() is None:
                node.CreateDefaultDisplayNodes()
            if node.GetDisplayNode() is not None:
                node.GetDisplayNode().SetVisibility(True)
    if background is not None and background.GetImageData() is not None:
        bounds = [0.0] * 6
        background.GetRASBounds(bounds)
        _centreCameras(scene, bounds)


def _centreCameras(scene, bounds) -> None:
    """Each 3D camera at the centre of *bounds* (RAS), 2.5 head sizes away along its own view direction."""
    import math
    centre = [(bounds[2 * k] + bounds[2 * k + 1]) / 2.0 for k in range(3)]
    size = math.sqrt(sum((bounds[2 * k + 1] - bounds[2 * k]) ** 2 for k in range(3)))
    for i in range(scene.GetNumberOfNodesByClass("vtkMRMLCameraNode")):
        camera = scene.GetNthNodeByClass(i, "vtkMRMLCameraNode")
        position, focal = camera.GetPosition(), camera.GetFocalPoint()
        direction = [position[k] - focal[k] for k in range(3)]
        length = math.sqrt(sum(d * d for d in direction)) or 1.0
        if length == 1.0 and not any(direction):
            direction = [0.0, 1.0, 0.0]   # Slicer's default: seen from the front (anterior)
        camera.SetFocalPoint(*centre)
        camera.SetPosition(*[centre[k] + direction[k] / length * 2.5 * size for k in range(3)])
