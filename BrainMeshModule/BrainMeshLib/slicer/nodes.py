"""BrainMesh results as MRML nodes in memory, and MRML scenes made and read outside Slicer.

For the Slicer modules' Logic: SimpleITK images (LPS) <-> volume nodes (RAS), label maps <->
segmentation nodes, LPS polydata <-> model nodes, centerlines -> curves, tables -> table
nodes, subject-hierarchy folders. Every node gets a display node with the docs/DESIGN.md colors.
Outside Slicer, ``new_scene()`` and ``load_scene(path)`` give slicer-core scenes.

``slicer`` is imported lazily, inside functions (:func:`_slicer`), so the cores run without it;
outside Slicer, the PyPI package ``slicer-core`` provides the same MRML classes without Qt.
"""

import os
import tempfile
from pathlib import Path
from typing import Dict, Iterable, Optional, Sequence, Tuple, Union

import numpy as np

from BrainMeshLib.core import labels as label_table
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.markups import write_centerlines_mrk_json
from BrainMeshLib.io.segio import ijk_to_lps, label_for_segment, write_label_seg_nrrd
from BrainMeshLib.io.tables import write_table_tsv
from BrainMeshLib.io.vtkio import ras_lps_flip

PathLike = Union[str, os.PathLike]
Color = Tuple[float, float, float]
_GREY_COLOR_NODE_ID = "vtkMRMLColorTableNodeGrey"


def _slicer():
    try:
        import slicer  # noqa: WPS433 (lazy on purpose: optional dependency)
    except ImportError:
        raise InputError("MRML scenes need Slicer or the 'slicer-core' package "
                         "(pip install slicer-core)") from None
    return slicer


# ---------------------------------------------------------------- scenes

def new_scene():
    """An empty vtkMRMLScene ready for BrainMesh nodes (markups registered, as in Slicer).

    Outside the Slicer application no module logic has registered its node classes, so
    this adds the selection node and sets up the markups logic, which registers the
    markups JSON storage node; the rest of the classes BrainMesh uses are built in.
    """
    slicer = _slicer()
    scene = slicer.vtkMRMLScene()
    selection = slicer.vtkMRMLSelectionNode()
    selection.SetSingletonTag("Singleton")
    scene.AddNode(selection)
    markups_logic = slicer.vtkSlicerMarkupsLogic()
    markups_logic.SetMRMLScene(scene)
    scene._brainmesh_logics = [markups_logic]  # keep the logic alive with the scene
    _add_sequences_support(scene)
    return scene


def _add_sequences_support(scene) -> None:
    """What the Slicer application gives every scene for sequences, outside it: the
    sequences logic (registers the browser node class and moves the proxy nodes when the
    selected item changes) and a data I/O manager with a cache folder (the sequence
    storage node unpacks a .seq.mrb there), both kept alive with the scene."""
    slicer = _slicer()
    sequences_logic = slicer.vtkSlicerSequencesLogic()
    sequences_logic.SetMRMLScene(scene)
    scene._brainmesh_logics.append(sequences_logic)
    cache_dir = tempfile.TemporaryDirectory(prefix="brainmesh-cache-")
    cache = slicer.vtkCacheManager()
    cache.SetRemoteCacheDirectory(cache_dir.name)
    io_manager = slicer.vtkDataIOManager()
    io_manager.SetCacheManager(cache)
    scene.SetCacheManager(cache)
    scene.SetDataIOManager(io_manager)
    scene._brainmesh_io = (cache_dir, cache, io_manager)


def load_scene(path: PathLike):
    """Import a .mrml (or a .mrb bundle) into a fresh scene; storage nodes read their data.

    For tests and the command line (slicer-core); inside Slicer use ``slicer.util.loadScene``.

    Returns the scene. For a .mrb, Slicer's own bundle reader unpacks it next to a
    temporary folder that lives as long as the scene (``scene._brainmesh_tmp``).
    """
    slicer = _slicer()
    p = Path(path)
    if not p.is_file():
        raise InputError(f"scene: {p}: no such file")
    scene = new_scene()
    if p.suffix.lower() == ".mrb":
        tmp = tempfile.TemporaryDirectory(prefix="brainmesh-mrb-")
        app_logic = slicer.vtkMRMLApplicationLogic()
        app_logic.SetMRMLScene(scene)
        if not app_logic.OpenSlicerDataBundle(str(p), tmp.name):
            raise InputError(f"scene: {p}: not a Slicer data bundle")
        scene._brainmesh_tmp = tmp
        scene._brainmesh_logics.append(app_logic)
        return scene
    scene.SetURL(str(p))
    scene.SetRootDirectory(str(p.parent))
    if not scene.Import():
        raise InputError(f"scene: {p}: not a MRML scene Slicer can import")
    return scene


def load_markups(scene, path: PathLike) -> list:
    """Load every markup of a .mrk.json into *scene* with Slicer's markups logic.

    Returns the new markups nodes in file order (a file with several curves gives several
    nodes, as in Slicer's "Add data").
    """
    before = {scene.GetNthNode(i).GetID() for i in range(scene.GetNumberOfNodes())}
    slicer = _slicer()
    logic = next((lg for lg in getattr(scene, "_brainmesh_logics", [])
                  if lg.IsA("vtkSlicerMarkupsLogic")), None)
    if logic is None and hasattr(slicer, "modules") and hasattr(slicer.modules, "markups") \
            and scene is getattr(slicer, "mrmlScene", None):
        logic = slicer.modules.markups.logic()  # inside Slicer: the application's own logic
    if logic is None:
        logic = slicer.vtkSlicerMarkupsLogic()
        logic.SetMRMLScene(scene)
        scene._brainmesh_logics = getattr(scene, "_brainmesh_logics", []) + [logic]
    if not logic.LoadMarkups(str(path)):
        raise InputError(f"markups: {path}: Slicer could not load it")
    return [node for node in (scene.GetNthNode(i) for i in range(scene.GetNumberOfNodes()))
            if node.GetID() not in before and node.IsA("vtkMRMLMarkupsNode")]


def nodes_by_class(scene, class_name: str) -> list:
    """Every node of *class_name* (exact class) in *scene*, in scene order."""
    nodes = []
    for i in range(scene.GetNumberOfNodes()):
        node = scene.GetNthNode(i)
        if node.GetClassName() == class_name:
            nodes.append(node)
    return nodes


# ---------------------------------------------------------------- core results <-> nodes
#
# In memory, for the Slicer modules' Logic: SimpleITK images (LPS) <-> volume nodes (RAS),
# label maps <-> segmentation nodes, LPS polydata <-> model nodes, centerlines -> curves,
# tables -> table nodes. Every node gets a display node with the docs/DESIGN.md colors.

_LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def _vtk_matrix(array) -> "object":
    import vtk
    m = vtk.vtkMatrix4x4()
    for r in range(4):
        for c in range(4):
            m.SetElement(r, c, float(array[r][c]))
    return m


def _np_matrix(m) -> np.ndarray:
    return np.array([[m.GetElement(r, c) for c in range(4)] for r in range(4)])


def volume_node_from_image(scene, image, name: str, labelmap: bool = False):
    """Add a SimpleITK image (LPS geometry) to *scene* as a scalar (or label map) volume node.

    The node's IJK-to-RAS matrix is the image's index-to-LPS matrix with x and y negated,
    so the volume sits at the same physical place in Slicer.
    """
    import vtk
    from vtk.util import numpy_support
    import SimpleITK as sitk

    arr = sitk.GetArrayFromImage(image)  # (k, j, i)
    image_data = vtk.vtkImageData()
    image_data.SetDimensions(image.GetSize())
    scalars = numpy_support.numpy_to_vtk(np.ascontiguousarray(arr).ravel(), deep=True)
    image_data.GetPointData().SetScalars(scalars)
    class_name = "vtkMRMLLabelMapVolumeNode" if labelmap else "vtkMRMLScalarVolumeNode"
    node = scene.AddNewNodeByClass(class_name, name)
    node.SetIJKToRASMatrix(_vtk_matrix(_LPS_TO_RAS @ ijk_to_lps(image)))
    node.SetAndObserveImageData(image_data)
    display = scene.AddNewNodeByClass("vtkMRMLLabelMapVolumeDisplayNode" if labelmap
                                      else "vtkMRMLScalarVolumeDisplayNode")
    if not labelmap:
        display.SetAndObserveColorNodeID(_GREY_COLOR_NODE_ID)
        display.SetAutoWindowLevel(1)
    node.SetAndObserveDisplayNodeID(display.GetID())
    return node


def image_from_volume_node(node):
    """SimpleITK image (LPS geometry) of a volume node's voxels (parent transforms ignored)."""
    import vtk
    from vtk.util import numpy_support
    import SimpleITK as sitk

    image_data = node.GetImageData()
    if image_data is None:
        raise InputError(f"volume {node.GetName()!r}: holds no voxels")
    dims = image_data.GetDimensions()
    arr = numpy_support.vtk_to_numpy(image_data.GetPointData().GetScalars()).reshape(dims[::-1])
    m = vtk.vtkMatrix4x4()
    node.GetIJKToRASMatrix(m)
    lps = _LPS_TO_RAS @ _np_matrix(m)
    spacing = np.linalg.norm(lps[:3, :3], axis=0)
    image = sitk.GetImageFromArray(arr.copy())
    image.SetSpacing(spacing.tolist())
    image.SetDirection((lps[:3, :3] / spacing).ravel().tolist())
    image.SetOrigin(lps[:3, 3].tolist())
    return image


def segmentation_node_from_labels(scene, labels, name: str, reference_volume_node=None,
                                  label_values: Optional[Iterable[int]] = None):
    """Add a label map as a segmentation node: one segment per label, named, colored and
    tagged exactly as in the .seg.nrrd (it goes through the same writer and Slicer's reader).
    """
    with tempfile.TemporaryDirectory(prefix="brainmesh-seg-") as tmp:
        path = write_label_seg_nrrd(labels, Path(tmp) / "labels.seg.nrrd", label_values,
                                    compression_level=1)
        node = scene.AddNewNodeByClass("vtkMRMLSegmentationNode", name)
        storage = scene.AddNewNodeByClass("vtkMRMLSegmentationStorageNode")
        storage.SetFileName(str(path))
        if not storage.ReadData(node):
            raise RuntimeError(f"segmentation {name!r}: Slicer could not read it back")
        scene.RemoveNode(storage)
    node.CreateDefaultDisplayNodes()
    if reference_volume_node is not None:
        node.SetNodeReferenceID(node.GetReferenceImageGeometryReferenceRole(),
                                reference_volume_node.GetID())
    return node


def labels_from_segmentation_node(node, reference):
    """Label map (uint8, values of the docs/DESIGN.md table) of a segmentation node on the grid
    of the SimpleITK image *reference*; segments are matched to labels by name or
    terminology code, as :func:`segio.read_seg_nrrd` does."""
    import vtk
    from vtk.util import numpy_support
    import SimpleITK as sitk

    slicer = _slicer()
    scene = node.GetScene()
    grid = sitk.Image(reference.GetSize(), sitk.sitkUInt8)
    grid.CopyInformation(reference)
    reference_node = volume_node_from_image(scene, grid, "BrainMesh reference grid")
    out = np.zeros(grid.GetSize()[::-1], dtype=np.uint8)
    segmentation = node.GetSegmentation()
    unmatched = []
    try:
        for i in range(segmentation.GetNumberOfSegments()):
            segment_id = segmentation.GetNthSegmentID(i)
            segment = segmentation.GetSegment(segment_id)
            tag = vtk.mutable("")
            code = ""
            if segment.GetTag("TerminologyEntry", tag) and str(tag).count("~") >= 2:
                code = (str(tag).split("~")[2].split("^") + ["", ""])[1]
            lab = label_for_segment(segment.GetName(), code)
            if lab is None:
                unmatched.append(segment.GetName())
                continue
            labelmap = scene.AddNewNodeByClass("vtkMRMLLabelMapVolumeNode")
            ids = vtk.vtkStringArray()
            ids.InsertNextValue(segment_id)
            ok = slicer.vtkSlicerSegmentationsModuleLogic.ExportSegmentsToLabelmapNode(
                node, ids, labelmap, reference_node)
            if ok:
                data = labelmap.GetImageData()
                arr = numpy_support.vtk_to_numpy(data.GetPointData().GetScalars())
                out[arr.reshape(data.GetDimensions()[::-1]) > 0] = lab.value
            scene.RemoveNode(labelmap)
            if not ok:
                raise RuntimeError(f"segment {segment.GetName()!r}: Slicer could not export it")
    finally:
        scene.RemoveNode(reference_node)
    if unmatched:
        raise InputError(f"segmentation {node.GetName()!r}: segments {unmatched} match no "
                         "BrainMesh label (name them after the label table)")
    image = sitk.GetImageFromArray(out)
    image.CopyInformation(reference)
    return image


def model_node_from_polydata(scene, polydata, name: str, color=None):
    """Add LPS polydata (a surface, a mesh's boundary, centerlines) as a model node in RAS.

    *color*: RGB 0-255 or 0-1; default the label-table color of *name*, else light grey.
    """
    node = scene.AddNewNodeByClass("vtkMRMLModelNode", name)
    node.SetAndObservePolyData(ras_lps_flip(polydata))
    display = scene.AddNewNodeByClass("vtkMRMLModelDisplayNode")
    display.SetColor(*(_color01(color) or _label_color(name) or (0.8, 0.8, 0.8)))
    display.SetVisibility2D(True)
    node.SetAndObserveDisplayNodeID(display.GetID())
    return node


def polydata_from_model_node(node):
    """The model's polydata back in LPS (parent transforms ignored)."""
    if node.GetPolyData() is None:
        raise InputError(f"model {node.GetName()!r}: holds no polydata")
    return ras_lps_flip(node.GetPolyData())

def _write_with_storage(node, path: Path) -> Path:
    """Write *node* with its storage node to *path*, atomically: MRML writes into a
    temporary folder next to *path* under the final name (a bundle names its inner folder
    after the file), then the file is renamed into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    storage = node.GetStorageNode()
    with tempfile.TemporaryDirectory(prefix="brainmesh-writing-", dir=path.parent) as tmp:
        tmp_path = Path(tmp) / path.name
        storage.SetFileName(str(tmp_path))
        if not storage.WriteData(node) or not tmp_path.is_file():
            storage.SetFileName(str(path.resolve()))
            raise RuntimeError(f"{path}: Slicer could not write {node.GetName()!r}")
        os.replace(tmp_path, path)
    storage.SetFileName(str(path.resolve()))
    return path


def curve_nodes_from_centerlines(scene, centerlines, control_point_spacing_mm: float = 2.0) -> list:
    """Add one markups curve per centerline branch, with its Radius measurement; returns
    the nodes (named ``artery_007``, colored by system), exactly as the .mrk.json reads."""
    with tempfile.TemporaryDirectory(prefix="brainmesh-curves-") as tmp:
        path = write_centerlines_mrk_json(centerlines, Path(tmp) / "centerlines.mrk.json",
                                          control_point_spacing_mm)
        nodes = load_markups(scene, path)
    for node in nodes:
        storage = node.GetStorageNode()
        if storage is not None:
            node.SetAndObserveStorageNodeID(None)
            scene.RemoveNode(storage)
    return nodes


def table_node_from_table(scene, table, name: str, units: Optional[Dict[str, str]] = None,
                          descriptions: Optional[Dict[str, str]] = None):
    """Add rows (list of dicts) or columns (dict of lists) as a table node with typed
    columns and units (units default to the column-name suffix, as in the .tsv schema)."""
    with tempfile.TemporaryDirectory(prefix="brainmesh-table-") as tmp:
        path = write_table_tsv(table, Path(tmp) / f"{name}.tsv", units, descriptions)
        node = scene.AddNewNodeByClass("vtkMRMLTableNode", name)
        storage = scene.AddNewNodeByClass("vtkMRMLTableStorageNode")
        storage.SetFileName(str(path))
        if not storage.ReadData(node):
            raise RuntimeError(f"table {name!r}: Slicer could not read it back")
        node.SetAndObserveStorageNodeID(None)
        scene.RemoveNode(storage)
    return node


def place_in_folder(scene, nodes: Sequence, folder_name: str, parent_folder: Optional[int] = None) -> int:
    """Put *nodes* in a subject-hierarchy folder (created under *parent_folder*, default
    the scene); returns the folder's item ID."""
    slicer = _slicer()
    sh = slicer.vtkMRMLSubjectHierarchyNode.ResolveSubjectHierarchy(scene)
    parent = parent_folder if parent_folder is not None else sh.GetSceneItemID()
    folder = sh.GetItemChildWithName(parent, folder_name) or sh.CreateFolderItem(parent, folder_name)
    for node in nodes:
        item = sh.GetItemByDataNode(node)
        if item:
            sh.SetItemParent(item, folder)
        else:
            sh.CreateItem(folder, node)
    return folder


# ---------------------------------------------------------------- colors

def _color01(color) -> Optional[Color]:
    if color is None:
        return None
    c = tuple(float(v) for v in color)
    if len(c) != 3:
        raise ValueError(f"color {color!r}: three values (RGB) are needed")
    if any(v > 1.0 for v in c):
        c = tuple(v / 255.0 for v in c)
    return c


def _label_color(name: str) -> Optional[Color]:
    lab = label_table.BY_NAME.get(name.lower().replace(" ", "_"))
    return lab.color_float if lab else None
