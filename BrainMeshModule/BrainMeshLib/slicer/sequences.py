"""The dye run as a sequence node with its time slider, and its file (.seq.mrb).

The dye run (BrainMeshLib.flow.dye) is a time series: a sequence node holds one centerline model
per time step (index "time" in s) with the concentration on it, and a sequence browser node plays
it through a proxy model node colored by concentration (Slicer's time slider, in the Sequences
toolbar). Sequences are stored as Slicer's sequence bundles (.seq.mrb).
"""

import os
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np

from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.tables import read_table_tsv
from BrainMeshLib.io.vtkio import read_mesh
from BrainMeshLib.slicer.nodes import PathLike, _slicer, _write_with_storage
from BrainMeshLib.slicer.scalars import CONCENTRATION_ARRAY, SEGMENT_CONCENTRATION_ARRAY, show_scalars_on_model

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
