"""The MRML adapter: BrainMesh results as Slicer nodes, and the scene files (.mrml, .mrb).

The only core module that knows about MRML. It imports ``slicer`` lazily, inside
functions, so the cores run without it; outside Slicer, the PyPI package ``slicer-core``
provides the same MRML classes without Qt.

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

Flow (mL/min) and pressure (mmHg) are shown as colors on the centerline model (a display
node's active scalar through a viridis color table over a fixed range). The dye run is a
sequence node of centerline models, one per time step (index "time" in s), played by a
sequence browser node through a proxy model colored by concentration: Slicer's time
slider. Sequences are stored as Slicer's sequence bundles (.seq.mrb).

In memory (the Slicer modules' Logic): ``volume_node_from_image`` / ``image_from_volume_node``,
``segmentation_node_from_labels`` / ``labels_from_segmentation_node``,
``model_node_from_polydata`` / ``polydata_from_model_node``, ``curve_nodes_from_centerlines``,
``table_node_from_table``, ``place_in_folder``, ``show_scalars_on_model``,
``dye_sequence_node``; ``save_mrb(scene, path)`` bundles a live scene.
Outside Slicer, ``new_scene()`` and ``load_scene(path)`` give slicer-core scenes.

References
----------
Fedorov A. et al., "3D Slicer as an image computing platform for the Quantitative Imaging
Network", Magn Reson Imaging 2012, 30(9):1323, doi:10.1016/j.mri.2012.05.001
"""

import json
import os
import shutil
import tempfile
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np

from BrainMeshLib.core import labels as label_table
from BrainMeshLib.core.atomic import atomic_path, write_text
from BrainMeshLib.core.errors import InputError

PathLike = Union[str, os.PathLike]
Color = Tuple[float, float, float]

#: MRML format version string that Slicer itself writes in .mrml files
MRML_VERSION = "Slicer4.4.0"
#: the BrainMesh color table node (labelmap volumes use it)
COLOR_TABLE_NAME = "BrainMeshColors"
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

    from BrainMeshLib.io.segio import ijk_to_lps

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
    from BrainMeshLib.io.segio import write_label_seg_nrrd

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

    from BrainMeshLib.io.segio import label_for_segment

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
    from BrainMeshLib.io.vtkio import ras_lps_flip

    node = scene.AddNewNodeByClass("vtkMRMLModelNode", name)
    node.SetAndObservePolyData(ras_lps_flip(polydata))
    display = scene.AddNewNodeByClass("vtkMRMLModelDisplayNode")
    display.SetColor(*(_color01(color) or _label_color(name) or (0.8, 0.8, 0.8)))
    display.SetVisibility2D(True)
    node.SetAndObserveDisplayNodeID(display.GetID())
    return node


def polydata_from_model_node(node):
    """The model's polydata back in LPS (parent transforms ignored)."""
    from BrainMeshLib.io.vtkio import ras_lps_flip

    if node.GetPolyData() is None:
        raise InputError(f"model {node.GetName()!r}: holds no polydata")
    return ras_lps_flip(node.GetPolyData())


# ---------------------------------------------------------------- scalars on models; the dye as a sequence
#
# Flow and pressure are data arrays of the centerline model (BrainMeshLib.flow.network.flow_polydata):
# the model's display node shows one of them through a color table over a fixed range.
# The dye run (BrainMeshLib.flow.dye) is a time series: a sequence node holds one centerline model
# per time step with the concentration on it, and a sequence browser node plays it through
# a proxy model node (Slicer's time slider, in the Sequences toolbar).

#: cell data of centerlines_flow.vtp: volume flow per segment, mL/min, positive from the
#: segment's start node to its end node
FLOW_ARRAY = "Flow_mL_min"
#: point data of centerlines_flow.vtp: blood pressure along the centerline, mmHg (gauge:
#: the outlets are at 0 mmHg)
PRESSURE_ARRAY = "Pressure_mmHg"
#: point data of each dye-sequence item: dye concentration along the centerline (fraction
#: of the bolus concentration at the inlets, 0..1)
CONCENTRATION_ARRAY = "Concentration"
#: cell data of each dye-sequence item: mean concentration in the segment's lumen, the
#: value dye.tsv gives for that time and branch
SEGMENT_CONCENTRATION_ARRAY = "SegmentConcentration"
#: the continuous color table BrainMesh puts in a scene for scalars (Slicer's own "Viridis"
#: table is loaded from a file by the application and is not in a bare scene)
SCALAR_COLOR_NODE_NAME = "BrainMesh viridis"
_SCALAR_COLOR_FILE = "BrainMeshViridis.ctbl"
#: viridis (van der Walt and Smith, matplotlib 2015) at nine evenly spaced anchors, RGB 0-1;
#: the table interpolates between them
_VIRIDIS_ANCHORS = (
    (0.267004, 0.004874, 0.329415), (0.282623, 0.140926, 0.457517),
    (0.229739, 0.322361, 0.545706), (0.172719, 0.448791, 0.557885),
    (0.127568, 0.566949, 0.550556), (0.157851, 0.683765, 0.501686),
    (0.369214, 0.788888, 0.382914), (0.678489, 0.863742, 0.189503),
    (0.993248, 0.906157, 0.143936),
)


def scalar_color_node(scene, name: str = SCALAR_COLOR_NODE_NAME):
    """The scene's continuous color table for scalars (256 viridis colors), created once.

    Returns the vtkMRMLColorTableNode named *name* (an existing one is reused).
    """
    import vtk

    for node in nodes_by_class(scene, "vtkMRMLColorTableNode"):
        if node.GetName() == name:
            return node
    ramp = vtk.vtkColorTransferFunction()
    for k, rgb in enumerate(_VIRIDIS_ANCHORS):
        ramp.AddRGBPoint(k / (len(_VIRIDIS_ANCHORS) - 1), *rgb)
    node = scene.AddNewNodeByClass("vtkMRMLColorTableNode", name)
    node.SetTypeToUser()
    node.SetNumberOfColors(256)
    for i in range(256):
        node.SetColor(i, *ramp.GetColor(i / 255.0), 1.0)
    node.SetHideFromEditors(False)  # a hidden storable node would be saved in a "_Private" folder
    return node


#: Slicer's own viridis table, which the application loads into every scene
SLICER_VIRIDIS_NODE_ID = "vtkMRMLColorTableNodeFileViridis.txt"


def _default_scalar_colors(scene):
    """Slicer's Viridis table when the scene has it (inside Slicer), else :func:`scalar_color_node`."""
    node = scene.GetNodeByID(SLICER_VIRIDIS_NODE_ID)
    return node if node is not None else scalar_color_node(scene)


def _find_array(dataset, array_name: str, what: str):
    """(location, vtkDataArray) of *array_name* in the point data, else the cell data."""
    import vtk

    for location, data in ((vtk.vtkAssignAttribute.POINT_DATA, dataset.GetPointData()),
                           (vtk.vtkAssignAttribute.CELL_DATA, dataset.GetCellData())):
        array = data.GetArray(array_name)
        if array is not None:
            return location, array
    names = sorted({d.GetArrayName(i) for d in (dataset.GetPointData(), dataset.GetCellData())
                    for i in range(d.GetNumberOfArrays())} - {None})
    raise InputError(f"{what}: no data array {array_name!r} (it has {', '.join(names) or 'none'})")


def _data_range(array, scalar_range) -> Tuple[float, float]:
    if scalar_range is not None:
        lo, hi = (float(v) for v in scalar_range)
    else:
        lo, hi = array.GetRange(0) if array.GetNumberOfTuples() else (0.0, 1.0)
    if not np.isfinite(lo) or not np.isfinite(hi) or hi < lo:
        raise InputError(f"scalar range ({lo}, {hi}): two finite values, low <= high, are needed")
    if hi == lo:  # a constant array: a small range around it keeps the color table defined
        pad = max(abs(lo) * 1e-6, 1e-9)
        lo, hi = lo - pad, hi + pad
    return lo, hi


def _show_scalars(display, array_name: str, location: int, scalar_range, color_node_id: str) -> None:
    display.SetActiveScalar(array_name, location)
    display.SetAndObserveColorNodeID(color_node_id)
    display.SetScalarRangeFlag(display.UseManualScalarRange)
    display.SetScalarRange(*scalar_range)
    display.SetScalarVisibility(True)


def show_scalars_on_model(model_node, array_name: str, color_node=None,
                          scalar_range: Optional[Tuple[float, float]] = None):
    """Color a model by one of its data arrays (point data first, else cell data).

    For the centerline model of a flow run: :data:`FLOW_ARRAY` (``Flow_mL_min``, cell data,
    mL/min) or :data:`PRESSURE_ARRAY` (``Pressure_mmHg``, point data, mmHg).

    Parameters
    ----------
    model_node : vtkMRMLModelNode holding polydata with the array.
    array_name : name of the point or cell data array.
    color_node : a vtkMRMLColorNode; default Slicer's Viridis table inside Slicer, else the
        scene's :func:`scalar_color_node` (the same colors).
    scalar_range : (low, high) in the array's unit mapped to the ends of the color table;
        default the array's data range (fixed: the colors do not rescale with the data).

    Returns
    -------
    The model's display node (created if the model had none): active scalar *array_name*,
    scalar visibility on, the color table, a manual scalar range.
    """
    if model_node.GetPolyData() is None:
        raise InputError(f"model {model_node.GetName()!r}: holds no polydata")
    location, array = _find_array(model_node.GetPolyData(), array_name, f"model {model_node.GetName()!r}")
    scene = model_node.GetScene()
    color_node = color_node if color_node is not None else _default_scalar_colors(scene)
    display = model_node.GetDisplayNode()
    if display is None:
        model_node.CreateDefaultDisplayNodes()
        display = model_node.GetDisplayNode()
    _show_scalars(display, array_name, location, _data_range(array, scalar_range), color_node.GetID())
    return display


@dataclass
class DyeSequence:
    """The nodes of a dye animation in a scene.

    Attributes
    ----------
    sequence : vtkMRMLSequenceNode, one centerline model per time step (index "time", s).
    browser : vtkMRMLSequenceBrowserNode playing *sequence* (the time slider).
    proxy : vtkMRMLModelNode the browser fills with the selected item, colored by
        :data:`CONCENTRATION_ARRAY`.
    times_s : the index values (s).
    """
    sequence: object
    browser: object
    proxy: object
    times_s: np.ndarray


def _dye_matrix(dye, branch_ids: np.ndarray, what: str) -> Tuple[np.ndarray, np.ndarray]:
    """(times_s (n_times,), concentration (n_times, n_cells)) from dye.tsv or a DyeResult."""
    if hasattr(dye, "segment_concentration") and hasattr(dye, "times_s"):  # BrainMeshLib.flow.dye.DyeResult
        ids = np.array([s.id for s in dye.flow.graph.segments])
        times, values = np.asarray(dye.times_s, float), np.asarray(dye.segment_concentration, float)
        columns = {"time_s": np.repeat(times, len(ids)), "branch_id": np.tile(ids, len(times)),
                   "concentration": values.ravel()}
    elif isinstance(dye, (str, os.PathLike)):
        from BrainMeshLib.io.tables import read_table_tsv
        columns = read_table_tsv(dye, what).columns
    elif isinstance(dye, dict):
        columns = dye
    else:  # rows
        rows = list(dye)
        columns = {k: [r[k] for r in rows] for k in ("time_s", "branch_id", "concentration")
                   if rows and k in rows[0]}
    missing = [k for k in ("time_s", "branch_id", "concentration") if k not in columns]
    if missing:
        raise InputError(f"{what}: columns {missing} missing (dye.tsv has time_s, branch_id, concentration)")
    t = np.asarray(columns["time_s"], dtype=float)
    b = np.asarray(columns["branch_id"], dtype=np.int64)
    c = np.asarray(columns["concentration"], dtype=float)
    times = np.unique(t)
    cell_of = {int(bid): k for k, bid in enumerate(branch_ids)}
    unknown = sorted(set(np.unique(b).tolist()) - set(cell_of))
    if unknown:
        raise InputError(f"{what}: branch_id {unknown[:5]} not on the centerline model")
    matrix = np.full((len(times), len(branch_ids)), np.nan)
    matrix[np.searchsorted(times, t), [cell_of[int(v)] for v in b]] = c
    if np.isnan(matrix).any():
        k = int(np.argwhere(np.isnan(matrix))[0][0])
        raise InputError(f"{what}: no concentration for some branches at time {times[k]:g} s")
    return times, matrix


def _point_concentrations(poly, times: np.ndarray) -> Optional[List[np.ndarray]]:
    """The per-time point arrays ``Concentration_tNNN`` of dye.vtp, when they match *times*."""
    from vtk.util import numpy_support

    field_times = poly.GetFieldData().GetArray("TimeValues")
    if field_times is None:
        return None
    tv = numpy_support.vtk_to_numpy(field_times).astype(float)
    if len(tv) != len(times) or not np.allclose(tv, times, atol=1e-6):
        raise InputError("dye: the time steps of the centerline model (TimeValues) and of the "
                         "concentration table differ")
    width = max(3, len(str(len(times) - 1)))
    arrays = []
    for i in range(len(times)):
        array = poly.GetPointData().GetArray(f"Concentration_t{i:0{width}d}")
        if array is None:
            return None
        arrays.append(numpy_support.vtk_to_numpy(array).astype(float))
    return arrays


def dye_sequence_node(scene, centerlines, dye, name: str = "dye", color_node=None,
                      concentration_range: Optional[Tuple[float, float]] = None) -> DyeSequence:
    """The dye run as a sequence of centerline models and a browser to play it.

    Parameters
    ----------
    scene : the vtkMRMLScene.
    centerlines : vtkPolyData in LPS (or a .vtp path) with cell data ``BranchId``: dye.vtp
        of ``brainmesh flow`` (its point arrays ``Concentration_tNNN`` and field data
        ``TimeValues`` give the concentration along each centerline), or any centerline
        model of the same branches (then each segment shows its mean concentration).
    dye : dye.tsv (path), its columns (dict: time_s, branch_id, concentration), its rows,
        or a ``BrainMeshLib.flow.dye.DyeResult``.
    name : name of the proxy model; the sequence is "<name> sequence", the browser
        "<name> browser".
    color_node : default as in :func:`show_scalars_on_model` (viridis).
    concentration_range : fixed color range; default 0 to the largest concentration of
        the run (fixed over time, so the colors compare between frames).

    Returns
    -------
    :class:`DyeSequence`. Items: index name "time", unit "s", numeric, one per time of the
    table (0.0, 0.1, ..., 10.0 s: 101 items for the defaults), each a model node with point
    data :data:`CONCENTRATION_ARRAY` and cell data :data:`SEGMENT_CONCENTRATION_ARRAY`
    (= dye.tsv). The browser plays at 10 items/s (0.1 s steps: real time), looped.
    """
    import vtk
    from vtk.util import numpy_support

    from BrainMeshLib.io.vtkio import read_mesh

    slicer = _slicer()
    poly = read_mesh(centerlines, "dye centerlines") if isinstance(centerlines, (str, os.PathLike)) else centerlines
    branch = poly.GetCellData().GetArray("BranchId")
    if branch is None:
        raise InputError("dye: the centerline model has no cell data 'BranchId'")
    branch_ids = numpy_support.vtk_to_numpy(branch).astype(np.int64).ravel()
    times, segment_c = _dye_matrix(dye, branch_ids, "dye table")
    point_c = _point_concentrations(poly, times)
    if point_c is None:  # no values along the centerlines: each point shows its segment's mean
        cell_of_point = np.zeros(poly.GetNumberOfPoints(), dtype=np.int64)
        lines = poly.GetLines()
        ids = vtk.vtkIdList()
        lines.InitTraversal()
        k = 0
        while lines.GetNextCell(ids):
            cell_of_point[[ids.GetId(j) for j in range(ids.GetNumberOfIds())]] = k
            k += 1
        point_c = [row[cell_of_point] for row in segment_c]

    # the geometry every item shares (RAS, as model nodes hold it; single precision, as
    # each of the ~100 items stores it again) with the branch of each line
    ras = numpy_support.vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float32) * np.float32([-1, -1, 1])
    points = vtk.vtkPoints()
    points.SetData(numpy_support.numpy_to_vtk(np.ascontiguousarray(ras), deep=True))
    base = vtk.vtkPolyData()
    base.SetPoints(points)
    base.SetLines(poly.GetLines())
    for array_name in ("BranchId", "Type"):
        if poly.GetCellData().GetArray(array_name) is not None:
            base.GetCellData().AddArray(poly.GetCellData().GetArray(array_name))

    def named(values, array_name):
        array = numpy_support.numpy_to_vtk(np.ascontiguousarray(values, dtype=np.float32), deep=True)
        array.SetName(array_name)
        return array

    sequence = scene.AddNewNodeByClass("vtkMRMLSequenceNode", f"{name} sequence")
    sequence.SetIndexName("time")
    sequence.SetIndexUnit("s")
    sequence.SetIndexType(sequence.NumericIndex)
    item = slicer.vtkMRMLModelNode()
    for i, t in enumerate(times):
        frame = vtk.vtkPolyData()
        frame.ShallowCopy(base)
        frame.GetPointData().AddArray(named(point_c[i], CONCENTRATION_ARRAY))
        frame.GetCellData().AddArray(named(segment_c[i], SEGMENT_CONCENTRATION_ARRAY))
        frame.GetPointData().SetActiveScalars(CONCENTRATION_ARRAY)
        item.SetAndObservePolyData(frame)
        sequence.SetDataNodeAtValue(item, _index_value(t))

    browser = scene.AddNewNodeByClass("vtkMRMLSequenceBrowserNode", f"{name} browser")
    if browser is None:
        raise RuntimeError("dye: the scene knows no sequence browser node (use new_scene())")
    browser.SetAndObserveMasterSequenceNodeID(sequence.GetID())
    browser.SetPlaybackRateFps(1.0 / float(np.median(np.diff(times))) if len(times) > 1 else 1.0)
    browser.SetPlaybackLooped(True)
    browser.SetSaveChanges(sequence, False)  # edits of the proxy never write into the run
    browser.SetOverwriteProxyName(sequence, False)
    browser.SetSelectedItemNumber(0)
    proxy = browser.GetProxyNode(sequence)
    if proxy is None:  # the sequences logic makes it; Slicer and new_scene() have one
        raise RuntimeError("dye: no proxy node: the scene has no sequences logic (use new_scene())")
    proxy.SetName(name)
    storage = proxy.GetStorageNode()
    if storage is not None and not storage.GetFileName():
        # the logic gives the proxy an empty storage node, which a scene file cannot import;
        # the proxy's content comes from the sequence, and a save makes a storage node anyway
        proxy.SetAndObserveStorageNodeID(None)
        scene.RemoveNode(storage)
    if concentration_range is None:
        top = max(float(np.max([np.max(p) if len(p) else 0.0 for p in point_c])),
                  float(np.max(segment_c)) if segment_c.size else 0.0)
        concentration_range = (0.0, top if top > 0 else 1.0)
    show_scalars_on_model(proxy, CONCENTRATION_ARRAY, color_node, concentration_range)
    proxy.GetDisplayNode().SetVisibility2D(True)
    return DyeSequence(sequence, browser, proxy, times)


def _index_value(t: float) -> str:
    """A sequence index value for time *t* (s), written as dye.tsv writes it (``%.6g``)."""
    return f"{float(t):.6g}"


def write_sequence_file(sequence_node, path: PathLike) -> Path:
    """Write a sequence node as a Slicer sequence bundle (.seq.mrb) through a sequence
    storage node, which the node keeps (the scene then refers to the file); returns *path*."""
    path = Path(path)
    if not path.name.endswith(".seq.mrb"):
        raise InputError(f"{path}: a sequence file ends in .seq.mrb")
    if sequence_node.GetStorageNode() is None:
        storage = sequence_node.GetScene().AddNewNodeByClass("vtkMRMLSequenceStorageNode")
        sequence_node.SetAndObserveStorageNodeID(storage.GetID())
    return _write_with_storage(sequence_node, path)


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


def _file_stem(name: str) -> str:
    """A file name stem for a node name (letters, digits, '-', '_', '.')."""
    import re
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "node"


def curve_nodes_from_centerlines(scene, centerlines, control_point_spacing_mm: float = 2.0) -> list:
    """Add one markups curve per centerline branch, with its Radius measurement; returns
    the nodes (named ``artery_007``, colored by system), exactly as the .mrk.json reads."""
    from BrainMeshLib.io.markups import write_centerlines_mrk_json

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
    from BrainMeshLib.io.tables import write_table_tsv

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
                from BrainMeshLib.io.vtkio import read_mesh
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
        from BrainMeshLib.io.markups import read_markups_document, write_curve_mrk_json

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
            from BrainMeshLib.io.segio import write_color_table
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
                    from BrainMeshLib.io.tables import schema_path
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
    from BrainMeshLib.io.imageio import read_image
    from BrainMeshLib.io.markups import write_centerlines_mrk_json
    from BrainMeshLib.io.segio import write_label_seg_nrrd
    from BrainMeshLib.io.vtkio import read_mesh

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
