"""Vessel centerlines <-> Slicer markups curves (.mrk.json) with a Radius measurement.

A centerline polydata holds one polyline cell per branch, point data ``Radius`` (mm, the
maximal inscribed sphere radius) and cell data ``Type`` (0 artery, 1 vein) and
``BranchId``. Slicer shows a branch best as a markups curve: control points along the
branch and a per-control-point measurement array named ``Radius``, the way SlicerVMTK's
Extract Centerline module hands its results to the user. All branches go into one file
(``"markups": [...]`` holds one curve per branch); positions are LPS millimetres
(``"coordinateSystem": "LPS"``). Long branches are subsampled along their arc length,
keeping original centerline points (their radii are exact) and both ends.

Output is deterministic: fixed key order, coordinates rounded to 0.1 micrometre.

References
----------
Markups JSON schema v1.0.3, 3D Slicer,
https://github.com/Slicer/Slicer/tree/main/Modules/Loadable/Markups/Resources/Schema
Antiga L. et al., "An image-based modeling framework for patient-specific computational
hemodynamics", Med Biol Eng Comput 2008, 46(11):1097, doi:10.1007/s11517-008-0420-1
"""

import json
import os
import re
from pathlib import Path
from typing import List, Optional, Union

import numpy as np
import vtk
from vtk.util import numpy_support

from BrainMeshLib.core import labels as label_table
from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.core.errors import InputError

PathLike = Union[str, os.PathLike]

SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
          "Resources/Schema/markups-schema-v1.0.3.json#")
#: names of the vessel systems by the ``Type`` cell value
SYSTEMS = {0: "artery", 1: "vein"}
_SYSTEM_LABEL = {0: label_table.ARTERIES, 1: label_table.VEINS}
_DECIMALS = 4


def _cell_array(polydata, name: str, default: int, n_cells: int) -> np.ndarray:
    arr = polydata.GetCellData().GetArray(name)
    if arr is None:
        return np.full(n_cells, default, dtype=np.int64)
    return numpy_support.vtk_to_numpy(arr).astype(np.int64).reshape(n_cells, -1)[:, 0]


def subsample_by_arc_length(points_mm: np.ndarray, spacing_mm: float) -> np.ndarray:
    """Indices of polyline points about *spacing_mm* apart along the arc, ends included.

    Parameters
    ----------
    points_mm : (n, 3) polyline points in mm.
    spacing_mm : wanted distance between kept points; 0 keeps every point.
    """
    n = len(points_mm)
    if n <= 2 or spacing_mm <= 0:
        return np.arange(n)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points_mm, axis=0), axis=1))])
    if arc[-1] <= spacing_mm:
        return np.array([0, n - 1])
    targets = np.linspace(0.0, arc[-1], max(2, int(round(arc[-1] / spacing_mm)) + 1))
    idx = np.unique(np.clip(np.searchsorted(arc, targets), 0, n - 1))
    idx[0], idx[-1] = 0, n - 1
    return np.unique(idx)


def curve_name(system: int, branch_id: int, name: str = "") -> str:
    """Markups node name of a branch: ``artery_007`` / ``vein_012``, with its anatomical
    name when it has one (``artery_003_L_ICA``)."""
    base = f"{SYSTEMS.get(int(system), 'vessel')}_{int(branch_id):03d}"
    return f"{base}_{name}" if name else base


_CURVE_NAME = re.compile(r"^(artery|vein|vessel)_(\d+)(?:_(.+))?$")


def parse_curve_name(name: str):
    """(system, branch_id, anatomical name) of a :func:`curve_name`; (None, None, "") otherwise."""
    m = _CURVE_NAME.match(str(name))
    if not m:
        return None, None, ""
    return m.group(1), int(m.group(2)), m.group(3) or ""


def centerline_markups(centerlines, control_point_spacing_mm: float = 2.0) -> dict:
    """The markups JSON document (a dict) of a centerline polydata, one curve per cell.

    Parameters
    ----------
    centerlines : vtkPolyData in LPS mm; polyline cells; point data ``Radius`` (mm);
        optional cell data ``Type`` (0 artery, 1 vein) and ``BranchId``.
    control_point_spacing_mm : distance between control points along each branch
        (0 keeps every centerline point).
    """
    if centerlines is None or centerlines.GetNumberOfPoints() == 0:
        raise InputError("centerlines: holds no points")
    radius_array = centerlines.GetPointData().GetArray("Radius")
    if radius_array is None:
        raise InputError("centerlines: the centerline carries no radius (point data 'Radius')")
    points = numpy_support.vtk_to_numpy(centerlines.GetPoints().GetData()).astype(float)
    radius = numpy_support.vtk_to_numpy(radius_array).astype(float)
    n_cells = centerlines.GetNumberOfCells()
    types = _cell_array(centerlines, "Type", 0, n_cells)
    branch_ids = _cell_array(centerlines, "BranchId", -1, n_cells)
    names_arr = centerlines.GetCellData().GetAbstractArray("Name")
    markups = []
    ids = vtk.vtkIdList()
    for cell in range(n_cells):
        centerlines.GetCellPoints(cell, ids)
        point_ids = np.array([ids.GetId(k) for k in range(ids.GetNumberOfIds())], dtype=np.int64)
        if len(point_ids) < 2:
            continue
        branch_id = int(branch_ids[cell]) if branch_ids[cell] >= 0 else cell
        system = int(types[cell])
        keep = point_ids[subsample_by_arc_length(points[point_ids], control_point_spacing_mm)]
        anatomical = str(names_arr.GetValue(cell)) if names_arr is not None and cell < names_arr.GetNumberOfValues() else ""
        color = list(label_table.BY_VALUE[_SYSTEM_LABEL.get(system, label_table.ARTERIES)].color_float)
        markups.append({
            "type": "Curve",
            "name": curve_name(system, branch_id, anatomical),
            "description": f"branch {branch_id}, {SYSTEMS.get(system, 'vessel')}" + (f", {anatomical}" if anatomical else ""),
            "coordinateSystem": "LPS",
            "coordinateUnits": "mm",
            "locked": True,
            "fixedNumberOfControlPoints": False,
            "labelFormat": "%N-%d",
            "lastUsedControlPointNumber": int(len(keep)),
            "controlPoints": [
                {"id": str(k + 1), "label": f"{k + 1}", "description": "", "associatedNodeID": "",
                 "position": [round(float(c), _DECIMALS) for c in points[pid]],
                 "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                 "selected": True, "locked": True, "visibility": True, "positionStatus": "defined"}
                for k, pid in enumerate(keep)],
            "measurements": [{
                "name": "Radius", "enabled": True, "units": "mm", "printFormat": "%5.2f %s",
                "controlPointValues": [round(float(r), _DECIMALS) for r in radius[keep]],
            }],
            "display": {
                "visibility": True, "opacity": 1.0,
                "color": [round(c, 6) for c in color],
                "selectedColor": [round(c, 6) for c in color],
                "propertiesLabelVisibility": False, "pointLabelsVisibility": False,
                "glyphType": "Sphere3D", "glyphScale": 1.0, "useGlyphScale": True,
                "lineThickness": 0.2,
            },
        })
    if not markups:
        raise InputError("centerlines: holds no polyline with two or more points")
    return {"@schema": SCHEMA, "markups": markups}


def write_centerlines_mrk_json(centerlines, path: PathLike,
                               control_point_spacing_mm: float = 2.0) -> Path:
    """Write every branch of *centerlines* as a Slicer curve with Radius into one .mrk.json.

    Parameters
    ----------
    centerlines : vtkPolyData, LPS mm, polyline per branch, point data ``Radius`` in mm,
        cell data ``Type`` (0 artery, 1 vein) and ``BranchId``.
    path : output ``.mrk.json`` (written atomically).
    control_point_spacing_mm : distance between control points along a branch (0: all).

    Returns
    -------
    Path of the written file; same input, same bytes.
    """
    document = centerline_markups(centerlines, control_point_spacing_mm)
    return write_text(path, json.dumps(document, indent=4) + "\n")


def write_curve_mrk_json(document: dict, index: int, path: PathLike) -> Path:
    """Write markup *index* of a markups document alone in a .mrk.json (one node per file)."""
    single = {"@schema": document.get("@schema", SCHEMA), "markups": [document["markups"][index]]}
    return write_text(path, json.dumps(single, indent=4) + "\n")


def read_markups_document(path: PathLike, what: str = "markups") -> dict:
    """Load a .mrk.json as a dict; InputError when it is missing or not markups JSON."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what}: {p}: no such file")
    try:
        document = json.loads(p.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError):
        raise InputError(f"{what}: {p}: not a JSON file") from None
    if not isinstance(document, dict) or not isinstance(document.get("markups"), list):
        raise InputError(f"{what}: {p}: not a Slicer markups file (no 'markups' list)")
    return document


def read_centerlines_mrk_json(path: PathLike, what: str = "centerlines"):
    """Read curves of a .mrk.json back into centerline polydata (LPS mm).

    Every ``Curve`` markup becomes one polyline cell; its ``Radius`` measurement becomes
    point data ``Radius`` (mm). ``Type`` and ``BranchId`` come from names such as
    ``vein_012``; RAS files are converted to LPS.
    """
    document = read_markups_document(path, what)
    points = vtk.vtkPoints()
    lines = vtk.vtkCellArray()
    radius = vtk.vtkDoubleArray()
    radius.SetName("Radius")
    types = vtk.vtkIntArray()
    types.SetName("Type")
    branch_ids = vtk.vtkIntArray()
    branch_ids.SetName("BranchId")
    names = vtk.vtkStringArray()
    names.SetName("Name")
    by_name = {v: k for k, v in SYSTEMS.items()}
    for index, markup in enumerate(document["markups"]):
        if markup.get("type") not in ("Curve", "ClosedCurve"):
            continue
        control_points = [cp for cp in markup.get("controlPoints", []) if "position" in cp]
        if len(control_points) < 2:
            continue
        flip = np.array([-1.0, -1.0, 1.0]) if markup.get("coordinateSystem", "LPS") == "RAS" else np.ones(3)
        values: Optional[List[float]] = None
        for measurement in markup.get("measurements", []):
            if measurement.get("name") == "Radius" and "controlPointValues" in measurement:
                values = [float(v) for v in measurement["controlPointValues"]]
        if values is None or len(values) != len(control_points):
            raise InputError(f"{what}: {path}: curve {markup.get('name', index)!r} has no Radius "
                             "value for every control point")
        lines.InsertNextCell(len(control_points))
        for cp, r in zip(control_points, values):
            lines.InsertCellPoint(points.InsertNextPoint(*(np.array(cp["position"], float) * flip)))
            radius.InsertNextValue(r)
        system, number, anatomical = parse_curve_name(markup.get("name", ""))
        types.InsertNextValue(by_name.get(system, 0))
        branch_ids.InsertNextValue(number if number is not None else index)
        names.InsertNextValue(anatomical)
    if lines.GetNumberOfCells() == 0:
        raise InputError(f"{what}: {path}: holds no curve with two or more control points")
    polydata = vtk.vtkPolyData()
    polydata.SetPoints(points)
    polydata.SetLines(lines)
    polydata.GetPointData().AddArray(radius)
    polydata.GetCellData().AddArray(types)
    polydata.GetCellData().AddArray(branch_ids)
    if any(names.GetValue(i) for i in range(names.GetNumberOfValues())):
        polydata.GetCellData().AddArray(names)
    return polydata
