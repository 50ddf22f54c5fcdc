"""The MRML scene files: a Slicer scene (.mrml, .mrb) of the files a BrainMesh run wrote.

The MRML adapter is BrainMeshLib/slicer/: :mod:`BrainMeshLib.slicer.nodes` (results <-> nodes in
memory, scenes made and read outside Slicer), :mod:`BrainMeshLib.slicer.scalars` (flow and
pressure as colors), :mod:`BrainMeshLib.slicer.sequences` (the dye's time slider) and this file
(the scene builder, .mrb bundles, the demo scene). ``slicer`` is imported lazily, inside functions.

A scene is built from files the pipeline already wrote (volumes, the .seg.nrrd, .vtp
surfaces, the centerline .mrk.json, .tsv tables, .tfm transforms): each becomes a real
MRML node with its storage node (the reader Slicer will use) and display node (the docs/DESIGN.md
colors), all under one subject-hierarchy folder per run, and the scene is written by MRML
itself (``vtkMRMLScene.Commit``), so it is what Slicer writes. A .mrb is the same scene
zipped with every file it references, as Slicer bundles it.

    builder = SceneBuilder("BrainMesh demo")
    builder.add_volume("T1", "T1.nii.gz")
    builder.add_segmentation("labels", "labels.seg.nrrd", reference_volume="T1")
    builder.add_model("skull", "surfaces/skull.vtp")          # color from the label table
    builder.add_curves("centerlines", "centerlines.mrk.json")  # one curve per branch
    builder.add_table("branches", "branches.tsv")
    builder.add_transform("T2 to T1", "registration/T2.tfm", applies_to=["T2"])
    builder.add_model("centerlines with flow", "centerlines_flow.vtp", scalars=FLOW_ARRAY)
    builder.add_dye_sequence("dye", "dye.tsv", "dye.vtp")     # writes dye.seq.mrb
    builder.write("scene.mrml", "scene.mrb")

Flow (mL/min) and pressure (mmHg) are shown as colors on the centerline model
(:func:`BrainMeshLib.slicer.scalars.show_scalars_on_model`); the dye run is a sequence played by
a sequence browser node (:func:`BrainMeshLib.slicer.sequences.dye_sequence_node`), stored as
Slicer's sequence bundle (.seq.mrb). ``save_mrb(scene, path)`` also bundles a live scene.

References
----------
Fedorov A. et al., "3D Slicer as an image computing platform for the Quantitative Imaging
Network", Magn Reson Imaging 2012, 30(9):1323, doi:10.1016/j.mri.2012.05.001
"""

import json
import os
import re
import shutil
import tempfile
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Tuple

import numpy as np

from BrainMeshLib.core.atomic import atomic_path, write_text
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.imageio import read_image
from BrainMeshLib.io.markups import read_markups_document, write_centerlines_mrk_json, write_curve_mrk_json
from BrainMeshLib.io.segio import write_color_table, write_label_seg_nrrd
from BrainMeshLib.io.tables import schema_path
from BrainMeshLib.io.vtkio import read_mesh
from BrainMeshLib.slicer.nodes import (_GREY_COLOR_NODE_ID, Color, PathLike, _color01, _label_color, _slicer,
                                       _write_with_storage, new_scene)
from BrainMeshLib.slicer.scalars import FLOW_ARRAY, _data_range, _find_array, _show_scalars, scalar_color_node
from BrainMeshLib.slicer.sequences import dye_sequence_node, write_sequence_file

#: MRML format version string that Slicer itself writes in .mrml files
MRML_VERSION = "Slicer4.4.0"
#: the BrainMesh color table node (labelmap volumes use it)
COLOR_TABLE_NAME = "BrainMeshColors"
#: the file of the scene's scalar color table (scalars.scalar_color_node), next to the scene
_SCALAR_COLOR_FILE = "BrainMeshViridis.ctbl"


def _file_stem(name: str) -> str:
    """A file name stem for a node name (letters, digits, '-', '_', '.')."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "node"


# ---------------------------------------------------------------- the builder

@dataclass
class _Item:
    kind: str
    name: str
    path: Path
    color: Optional[Color] = None
    reference: Optional[str] = None
    applies_to: Tuple[str, ...] = ()
    labelmap: bool = False
    folder: Optional[str] = None
    scalars: Optional[str] = None
    scalar_range: Optional[Tuple[float, float]] = None
    source: Optional[Path] = None


@dataclass
class SceneBuilder:
    """Collects what each stage wrote and turns it into a Slicer scene.

    Each ``add_*`` takes a display name and a file path (absolute, or relative to the
    current folder) and returns the builder, so calls chain. Nothing is read or written
    until :meth:`build` / :meth:`write`.

    Parameters
    ----------
    folder_name : the subject-hierarchy folder that holds every node of this run.
    """
    folder_name: str = "BrainMesh"
    items: List[_Item] = field(default_factory=list)

    # ---- what the stages add
    def add_volume(self, name: str, path: PathLike, labelmap: bool = False) -> "SceneBuilder":
        """A scalar volume (T1, T2, MRA, MRV) or, with *labelmap*, a label map volume."""
        self.items.append(_Item("volume", name, Path(path), labelmap=labelmap))
        return self

    def add_segmentation(self, name: str, path: PathLike,
                         reference_volume: Optional[str] = None) -> "SceneBuilder":
        """A .seg.nrrd; *reference_volume* names a volume added here (its grid is the
        segmentation's reference geometry in the Segment Editor)."""
        self.items.append(_Item("segmentation", name, Path(path), reference=reference_volume))
        return self

    def add_model(self, name: str, path: PathLike, color=None, folder: Optional[str] = None,
                  scalars: Optional[str] = None,
                  scalar_range: Optional[Tuple[float, float]] = None) -> "SceneBuilder":
        """A surface (.vtp/.vtk/.stl/.vtu in LPS). *color*: RGB 0-255 or 0-1; default: the
        label-table color of *name* (``skull`` is white), else light grey.

        *scalars*: a point or cell data array of the file to color the model by, through the
        scene's viridis table over *scalar_range* (default the array's range), e.g.
        :data:`FLOW_ARRAY` (mL/min) or :data:`PRESSURE_ARRAY` (mmHg) on centerlines_flow.vtp;
        see :func:`show_scalars_on_model`. The file is read at build time to find the array.
        """
        self.items.append(_Item("model", name, Path(path),
                                color=_color01(color) or _label_color(name) or (0.8, 0.8, 0.8),
                                folder=folder, scalars=scalars,
                                scalar_range=tuple(scalar_range) if scalar_range is not None else None))
        return self

    def add_dye_sequence(self, name: str, dye_tsv: PathLike, centerlines: PathLike,
                         folder: Optional[str] = None) -> "SceneBuilder":
        """The dye run as a sequence with a time slider (see :func:`dye_sequence_node`):
        *dye_tsv* (time_s, branch_id, concentration) on *centerlines* (dye.vtp, or any
        centerline .vtp with cell data BranchId). :meth:`build` writes the sequence as
        ``<name>.seq.mrb`` next to the scene (Slicer's sequence bundle) and adds the
        sequence, its browser and the proxy model colored by concentration."""
        self.items.append(_Item("sequence", name, Path(dye_tsv), folder=folder, source=Path(centerlines)))
        return self

    def add_curves(self, name: str, path: PathLike) -> "SceneBuilder":
        """A .mrk.json of centerline curves: one curve node per branch, in a subfolder
        *name*. Slicer keeps one storage file per node, so :meth:`write` splits the file
        into ``<name>/<curve>.mrk.json`` next to the scene."""
        self.items.append(_Item("curves", name, Path(path)))
        return self

    def add_table(self, name: str, path: PathLike) -> "SceneBuilder":
        """A .tsv table (its ``.schema.tsv`` gives Slicer the column types and units)."""
        self.items.append(_Item("table", name, Path(path)))
        return self

    def add_transform(self, name: str, path: PathLike,
                      applies_to: Iterable[str] = ()) -> "SceneBuilder":
        """An ITK transform file (.tfm/.h5). The nodes named in *applies_to* are put under
        it. A registration transform (fixed -> moving points, ITK's resampling convention)
        applied to the moving volume shows it aligned with the fixed one, as in Slicer."""
        self.items.append(_Item("transform", name, Path(path), applies_to=tuple(applies_to)))
        return self

    # ---- building and writing
    def _check(self) -> Dict[int, Tuple[int, Tuple[float, float]]]:
        """Refuse a scene that cannot be built, before anything is written; returns, per
        model item with scalars (by id), the array's location and color range."""
        names = [it.name for it in self.items if it.kind != "curves"]
        scalars: Dict[int, Tuple[int, Tuple[float, float]]] = {}
        for item in self.items:
            for path in (item.path, item.source):
                if path is not None and not path.is_file():
                    raise InputError(f"scene: {item.kind} {item.name!r}: {path}: no such file")
            if item.kind == "model" and item.scalars:
                location, array = _find_array(read_mesh(item.path, f"model {item.name!r}"),
                                              item.scalars, f"scene: model {item.name!r}")
                scalars[id(item)] = (location, _data_range(array, item.scalar_range))
            if item.kind == "sequence":
                with open(item.path, encoding="utf-8") as f:
                    header = f.readline().rstrip("\n").split("\t")
                missing = [c for c in ("time_s", "branch_id", "concentration") if c not in header]
                if missing:
                    raise InputError(f"scene: dye {item.name!r}: {item.path}: columns {missing} missing")
            for target in item.applies_to:
                if target not in names:
                    raise InputError(f"scene: transform {item.name!r} applies to {target!r}, "
                                     "which is not in the scene")
            if item.reference and item.reference not in names:
                raise InputError(f"scene: segmentation {item.name!r} refers to volume "
                                 f"{item.reference!r}, which is not in the scene")
        return scalars

    def build(self, data_dir: PathLike, scene=None):
        """Create the nodes in *scene* (default: a new one); curve files go to *data_dir*.

        Returns the scene. Storage nodes point at the files; data are not read.
        """
        slicer = _slicer()
        scalars = self._check()
        data_dir = Path(data_dir)
        scene = scene if scene is not None else new_scene()
        sh = slicer.vtkMRMLSubjectHierarchyNode.ResolveSubjectHierarchy(scene)
        root = sh.CreateFolderItem(sh.GetSceneItemID(), self.folder_name)
        subfolders: Dict[str, int] = {}
        nodes: Dict[str, object] = {}

        def folder_for(item_name: Optional[str]) -> int:
            if not item_name:
                return root
            if item_name not in subfolders:
                subfolders[item_name] = sh.CreateFolderItem(root, item_name)
            return subfolders[item_name]

        def storable(class_name, name, storage_class, path, display_class=None, plugin="",
                     parent=root):
            node = scene.AddNewNodeByClass(class_name, name)
            storage = scene.AddNewNodeByClass(storage_class)
            storage.SetFileName(str(Path(path).resolve()))
            node.SetAndObserveStorageNodeID(storage.GetID())
            display = None
            if display_class:
                display = scene.AddNewNodeByClass(display_class)
                node.SetAndObserveDisplayNodeID(display.GetID())
            sh.CreateItem(parent, node, plugin or None)
            return node, display

        scalar_colors = []

        def viridis():
            """The scene's scalar color table, with its file in *data_dir* (written once)."""
            if not scalar_colors:
                node = scalar_color_node(scene)
                storage = scene.AddNewNodeByClass("vtkMRMLColorTableStorageNode")
                node.SetAndObserveStorageNodeID(storage.GetID())
                path = _write_with_storage(node, data_dir / _SCALAR_COLOR_FILE)
                # Slicer's writer names the (temporary) file in its first line: name the real one
                lines = path.read_text(encoding="utf-8").splitlines()
                if lines and lines[0].startswith("# Color table file"):
                    lines[0] = f"# Color table file {path.name}"
                    write_text(path, "\n".join(lines) + "\n")
                scalar_colors.append(node)
            return scalar_colors[0]

        color_node = None
        if any(it.kind == "volume" and it.labelmap for it in self.items):
            ctbl = write_color_table(data_dir / f"{COLOR_TABLE_NAME}.ctbl")
            color_node = scene.AddNewNodeByClass("vtkMRMLColorTableNode", COLOR_TABLE_NAME)
            color_node.SetTypeToFile()
            # a hidden storable node is saved by MRML into a "<scene>_Private" folder: keep it visible
            color_node.SetHideFromEditors(False)
            storage = scene.AddNewNodeByClass("vtkMRMLColorTableStorageNode")
            storage.SetFileName(str(ctbl.resolve()))
            color_node.SetAndObserveStorageNodeID(storage.GetID())

        for item in self.items:
            if item.kind == "volume":
                if item.labelmap:
                    node, display = storable("vtkMRMLLabelMapVolumeNode", item.name,
                                             "vtkMRMLVolumeArchetypeStorageNode", item.path,
                                             "vtkMRMLLabelMapVolumeDisplayNode", "LabelMaps")
                    node.GetStorageNode().SetCenterImage(0)
                    display.SetAndObserveColorNodeID(color_node.GetID())
                else:
                    node, display = storable("vtkMRMLScalarVolumeNode", item.name,
                                             "vtkMRMLVolumeArchetypeStorageNode", item.path,
                                             "vtkMRMLScalarVolumeDisplayNode", "Volumes")
                    display.SetAndObserveColorNodeID(_GREY_COLOR_NODE_ID)
                    display.SetAutoWindowLevel(1)
                nodes[item.name] = node
            elif item.kind == "segmentation":
                node, display = storable("vtkMRMLSegmentationNode", item.name,
                                         "vtkMRMLSegmentationStorageNode", item.path,
                                         "vtkMRMLSegmentationDisplayNode", "Segmentations")
                nodes[item.name] = node
            elif item.kind == "model":
                node, display = storable("vtkMRMLModelNode", item.name, "vtkMRMLModelStorageNode",
                                         item.path, "vtkMRMLModelDisplayNode", "Models",
                                         parent=folder_for(item.folder))
                display.SetColor(*item.color)
                display.SetVisibility2D(True)
                if item.scalars:
                    location, scalar_range = scalars[id(item)]
                    _show_scalars(display, item.scalars, location, scalar_range, viridis().GetID())
                nodes[item.name] = node
            elif item.kind == "sequence":
                dye = dye_sequence_node(scene, item.source, item.path, item.name, color_node=viridis())
                write_sequence_file(dye.sequence, data_dir / f"{_file_stem(item.name)}.seq.mrb")
                # the proxy keeps the first frame in a file of its own, as Slicer saves it, so
                # the model shows before the slider first moves
                storage = scene.AddNewNodeByClass("vtkMRMLModelStorageNode")
                dye.proxy.SetAndObserveStorageNodeID(storage.GetID())
                _write_with_storage(dye.proxy, data_dir / f"{_file_stem(item.name)}_frame.vtk")
                parent = folder_for(item.folder)
                for node in (dye.proxy, dye.sequence, dye.browser):
                    sh.CreateItem(parent, node)
                nodes[item.name] = dye.proxy
            elif item.kind == "table":
                node, _ = storable("vtkMRMLTableNode", item.name, "vtkMRMLTableStorageNode",
                                   item.path, None, "Tables")
                nodes[item.name] = node
            elif item.kind == "transform":
                # .tfm/.txt/.mat hold linear (rigid, affine) transforms; .h5/.nii/.nrrd may hold
                # displacement fields, which only the generic transform node can carry
                linear = item.path.suffix.lower() in (".tfm", ".txt", ".mat")
                node, _ = storable("vtkMRMLLinearTransformNode" if linear else "vtkMRMLTransformNode",
                                   item.name, "vtkMRMLTransformStorageNode", item.path, None,
                                   "Transforms")
                nodes[item.name] = node
            elif item.kind == "curves":
                document = read_markups_document(item.path, f"curves {item.name!r}")
                parent = folder_for(item.name)
                for index, markup in enumerate(document["markups"]):
                    if markup.get("type") not in ("Curve", "ClosedCurve"):
                        continue
                    curve_name = markup.get("name") or f"{item.name}_{index:03d}"
                    curve_file = write_curve_mrk_json(document, index,
                                                      data_dir / item.name / f"{curve_name}.mrk.json")
                    class_name = ("vtkMRMLMarkupsCurveNode" if markup["type"] == "Curve"
                                  else "vtkMRMLMarkupsClosedCurveNode")
                    node, display = storable(class_name, curve_name, "vtkMRMLMarkupsJsonStorageNode",
                                             curve_file, "vtkMRMLMarkupsDisplayNode", "Markups",
                                             parent=parent)
                    color = markup.get("display", {}).get("color")
                    if color:
                        display.SetColor(*color)
                        display.SetSelectedColor(*color)
                    display.SetPointLabelsVisibility(False)
                    display.SetPropertiesLabelVisibility(False)
                    node.SetLocked(True)
                    nodes[curve_name] = node

        for item in self.items:
            if item.kind == "transform":
                for target in item.applies_to:
                    nodes[target].SetAndObserveTransformNodeID(nodes[item.name].GetID())
            if item.kind == "segmentation" and item.reference:
                seg = nodes[item.name]
                seg.SetNodeReferenceID(seg.GetReferenceImageGeometryReferenceRole(),
                                       nodes[item.reference].GetID())
        return scene

    def write(self, path_mrml: PathLike, path_mrb: Optional[PathLike] = None) -> Path:
        """Write the scene as *path_mrml* (files referenced where they are, relative to
        the scene's folder) and, if asked, a self-contained *path_mrb* bundle.

        Returns the .mrml path. Both files are written atomically.
        """
        path_mrml = Path(path_mrml)
        path_mrml.parent.mkdir(parents=True, exist_ok=True)
        scene = self.build(path_mrml.parent)
        _commit(scene, path_mrml)
        if path_mrb is not None:
            save_mrb(self, path_mrb)
        return path_mrml


def _commit(scene, path: Path) -> None:
    version = scene.GetVersion()
    scene.SetVersion(MRML_VERSION)   # the written file's stamp only: the scene keeps its own (restored below)
    scene.SetRootDirectory(str(path.parent.resolve()))
    # MRML refuses a hidden file name (atomic_path's ".tmp-" prefix), so use a visible one
    tmp = path.with_name(f"{path.name[:-len(path.suffix)]}-writing-{os.getpid()}{path.suffix}")
    try:
        scene.SetURL(str(tmp.resolve()))
        if not scene.Commit():
            raise RuntimeError(f"{path}: MRML scene could not be written")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
        scene.SetVersion(version or "")
    scene.SetURL(str(path.resolve()))


_TEXT_SUFFIXES = {".mrml", ".json", ".tsv", ".csv", ".tfm", ".txt", ".ctbl", ".vtk", ".stl", ".obj"}


def _bundle_name(path: Path, used: set) -> str:
    base = path.name
    name, n = base, 1
    while name in used:
        stem = base.split(".")[0]
        name = f"{stem}_{n}{base[len(stem):]}"
        n += 1
    used.add(name)
    return name


def _zip_bundle(top_parent: Path, top: Path, path: Path) -> None:
    """Zip folder *top* (paths relative to *top_parent*) into *path*, deterministically."""
    files = sorted(p for p in top.rglob("*") if p.is_file() and not p.name.startswith(".tmp-"))
    with atomic_path(path) as out:
        with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for f in files:
                info = zipfile.ZipInfo(str(f.relative_to(top_parent)), date_time=(1980, 1, 1, 0, 0, 0))
                # text files deflate well; volumes, .seg.nrrd, .vtp are compressed already
                # a sequence bundle holds its items uncompressed: deflate it, fast (tens of MB)
                sequence = f.name.endswith(".seq.mrb")
                info.compress_type = (zipfile.ZIP_DEFLATED if f.suffix.lower() in _TEXT_SUFFIXES or sequence
                                      else zipfile.ZIP_STORED)
                info.external_attr = 0o644 << 16
                zf.writestr(info, f.read_bytes(), compresslevel=1 if sequence else None)


def save_mrb(scene_or_builder, path: PathLike) -> Path:
    """Write a Slicer data bundle (.mrb): a zip of ``<name>/<name>.mrml`` and a ``Data``
    folder holding every file the scene references.

    Parameters
    ----------
    scene_or_builder : a :class:`SceneBuilder` (its files are copied into the bundle), or a
        live vtkMRMLScene (the Slicer module's results in memory): Slicer's own bundle writer
        (``vtkMRMLApplicationLogic.SaveSceneToSlicerDataBundleDirectory``) writes every node
        in its default format; the scene's URL and storage file names are restored after.
    path : output .mrb, written atomically.

    Deterministic for a builder: files in a fixed order with a fixed time stamp.
    """
    path = Path(path)
    stem = path.name[:-len(path.suffix)] if path.suffix else path.name
    with tempfile.TemporaryDirectory(prefix="brainmesh-mrb-") as tmp:
        top = Path(tmp) / stem
        if isinstance(scene_or_builder, SceneBuilder):
            builder = scene_or_builder
            data = top / "Data"
            data.mkdir(parents=True)
            used: set = set()
            copy = SceneBuilder(builder.folder_name)
            for item in builder.items:
                if item.kind == "sequence":  # built from its sources into data/<name>.seq.mrb
                    used.add(f"{_file_stem(item.name)}.seq.mrb")
                    copy.items.append(item)
                    continue
                target = data / _bundle_name(item.path, used)
                shutil.copyfile(item.path, target)
                if item.kind == "table":
                    if schema_path(item.path).is_file():
                        shutil.copyfile(schema_path(item.path), schema_path(target))
                copy.items.append(replace(item, path=target))
            _commit(copy.build(data), top / f"{stem}.mrml")
        else:
            _save_live_scene_bundle(scene_or_builder, top)
        _zip_bundle(Path(tmp), top, path)
    return path


def _save_live_scene_bundle(scene, top: Path) -> None:
    slicer = _slicer()
    top.mkdir(parents=True)
    url, root = scene.GetURL(), scene.GetRootDirectory()
    storage_files = {}
    node_ids = set()
    for i in range(scene.GetNumberOfNodes()):
        node = scene.GetNthNode(i)
        node_ids.add(node.GetID())
        if node.IsA("vtkMRMLStorageNode"):
            storage_files[node.GetID()] = node.GetFileName()
    # the bundle's .mrml carries the stamp; the live scene gets its own version back (else Slicer
    # would save it later as a legacy 4.4 scene and read it back through the old-scene conversions)
    version = scene.GetVersion()
    scene.SetVersion(MRML_VERSION)
    if scene is getattr(slicer, "mrmlScene", None) and hasattr(slicer, "app"):
        app_logic = slicer.app.applicationLogic()  # inside Slicer: the application's own
    else:
        app_logic = slicer.vtkMRMLApplicationLogic()
        app_logic.SetMRMLScene(scene)
    try:
        if not app_logic.SaveSceneToSlicerDataBundleDirectory(str(top)):
            raise RuntimeError(f"{top}: Slicer could not write the scene bundle")
    finally:
        # leave the scene as it was: storage nodes made for the bundle go, file names return
        added = [scene.GetNthNode(i) for i in range(scene.GetNumberOfNodes())
                 if scene.GetNthNode(i).GetID() not in node_ids]
        for node in added:  # storage nodes, and the interaction node a new app logic adds
            if node.IsA("vtkMRMLStorageNode"):
                for j in range(scene.GetNumberOfNodes()):
                    other = scene.GetNthNode(j)
                    if other.IsA("vtkMRMLStorableNode") and other.GetStorageNodeID() == node.GetID():
                        other.SetAndObserveStorageNodeID(None)
            scene.RemoveNode(node)
        for node_id, file_name in storage_files.items():
            node = scene.GetNodeByID(node_id)
            if node is not None:  # (a storage node made without a file name gets back "")
                node.SetFileName(file_name if file_name is not None else "")
        scene.SetURL(url or "")
        scene.SetRootDirectory(root or "")
        scene.SetVersion(version or "")


# ---------------------------------------------------------------- the demo scene

def builder_names(builder: SceneBuilder) -> List[str]:
    """Names of the nodes a builder holds so far (curve sets excluded)."""
    return [item.name for item in builder.items if item.kind != "curves"]


def write_rigid_tfm(matrix, path: PathLike) -> Path:
    """Write a 4x4 LPS matrix (fixed -> moving points, ITK convention) as an ITK .tfm file."""
    import SimpleITK as sitk

    matrix = np.asarray(matrix, dtype=float)
    transform = sitk.AffineTransform(3)
    transform.SetMatrix(matrix[:3, :3].ravel().tolist())
    transform.SetTranslation(matrix[:3, 3].tolist())
    with atomic_path(path) as tmp:
        sitk.WriteTransform(transform, str(tmp))
    return Path(path)


def demo_scene(phantom_dir: PathLike, out_dir: PathLike, mrb: bool = True,
               flow_dir: Optional[PathLike] = None) -> Dict[str, Path]:
    """The phantom's demo scene: phantom volumes (each under its true transform to the
    T1, so they show aligned), truth labels as a segmentation, true centerlines as curves
    (and as a model), written into *out_dir*; with *flow_dir*, the flow run on them too.

    Parameters
    ----------
    phantom_dir : folder written by ``brainmesh phantom`` (T1/T2/MRA/MRV.nii.gz, truth/).
    out_dir : where truth_labels.seg.nrrd, centerlines.mrk.json, scene.mrml (and
        scene.mrb) go.
    flow_dir : optional output folder of ``brainmesh flow`` (``BrainMeshLib.workflow.vessel_stage.run_flow``):
        its centerlines_flow.vtp becomes a model colored by flow (mL/min), dye.tsv with
        dye.vtp the dye sequence with its time slider (``dye.seq.mrb`` in *out_dir*), and
        flow.tsv / dye.tsv tables, in a "flow" folder.

    Returns
    -------
    dict of the files written: ``segmentation``, ``curves``, ``mrml`` (and ``mrb``; with
    *flow_dir*: ``dye sequence``, ``dye frame``, ``colors``).
    """
    import SimpleITK as sitk

    phantom_dir, out_dir = Path(phantom_dir), Path(out_dir)
    labels = read_image(phantom_dir / "truth" / "labels.nii.gz", "truth labels",
                        pixel_type=sitk.sitkUInt8, allow_constant=True)
    written = {"segmentation": write_label_seg_nrrd(labels, out_dir / "truth_labels.seg.nrrd")}
    builder = SceneBuilder("BrainMesh phantom")
    for modality in ("T1", "T2", "MRA", "MRV"):
        volume = phantom_dir / f"{modality}.nii.gz"
        if volume.is_file():
            builder.add_volume(modality, volume)
    builder.add_segmentation("truth labels", written["segmentation"],
                             reference_volume="T1" if (phantom_dir / "T1.nii.gz").is_file() else None)
    transforms_json = phantom_dir / "truth" / "transforms.json"
    if transforms_json.is_file():
        truth = json.loads(transforms_json.read_text(encoding="utf-8"))
        for modality, entry in sorted(truth.items()):
            matrix = np.asarray(entry["matrix"], dtype=float)
            if modality == "T1" or modality not in builder_names(builder) or np.allclose(matrix, np.eye(4)):
                continue
            tfm = write_rigid_tfm(matrix, out_dir / "truth_transforms" / f"{modality}_to_T1.tfm")
            written[f"transform {modality}"] = tfm
            builder.add_transform(f"{modality} to T1 (truth)", tfm, applies_to=[modality])
    centerlines = phantom_dir / "truth" / "centerlines.vtp"
    if centerlines.is_file():
        written["curves"] = write_centerlines_mrk_json(read_mesh(centerlines, "true centerlines"),
                                                       out_dir / "centerlines.mrk.json")
        builder.add_curves("centerlines", written["curves"])
        builder.add_model("centerlines model", centerlines, color=(255, 255, 0))
    if flow_dir is not None:
        flow_dir = Path(flow_dir)
        if (flow_dir / "centerlines_flow.vtp").is_file():
            builder.add_model("centerlines with flow", flow_dir / "centerlines_flow.vtp", folder="flow",
                              scalars=FLOW_ARRAY)
        if (flow_dir / "dye.tsv").is_file() and (flow_dir / "dye.vtp").is_file():
            builder.add_dye_sequence("dye", flow_dir / "dye.tsv", flow_dir / "dye.vtp", folder="flow")
            written["dye sequence"] = out_dir / "dye.seq.mrb"
            written["dye frame"] = out_dir / "dye_frame.vtk"
        for table in ("flow", "dye"):
            if (flow_dir / f"{table}.tsv").is_file():
                builder.add_table(table, flow_dir / f"{table}.tsv")
        if any(it.scalars or it.kind == "sequence" for it in builder.items):
            written["colors"] = out_dir / _SCALAR_COLOR_FILE
    written["mrml"] = builder.write(out_dir / "scene.mrml",
                                    out_dir / "scene.mrb" if mrb else None)
    if mrb:
        written["mrb"] = out_dir / "scene.mrb"
    return written
