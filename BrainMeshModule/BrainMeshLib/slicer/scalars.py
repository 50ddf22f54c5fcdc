"""Scalars on models: flow and pressure (or the dye's concentration) as colors.

Flow and pressure are data arrays of the centerline model (BrainMeshLib.flow.network.flow_polydata):
the model's display node shows one of them through a color table (viridis) over a fixed range.
"""

from typing import Optional, Tuple

import numpy as np

from BrainMeshLib.core.errors import InputError
from BrainMeshLib.slicer.nodes import nodes_by_class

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
