"""Linear tetrahedral grids: vtkUnstructuredGrid to and from numpy arrays, and volumes.

:func:`tet_grid` builds the grid of nodes (n, 3) mm, tetrahedra (m, 4) and a uint8 "label"
per cell; :func:`grid_arrays` reads them back; :func:`tet_volumes` gives each tetrahedron's
signed volume and :func:`label_volumes_mm3` the volume of each label (mm^3). The mesher
(:mod:`BrainMeshLib.volume_mesh.tetrahedra`), its quality measures and the exports share them.
"""

from typing import Dict

import numpy as np
import vtk
from vtk.util import numpy_support as nps


def tet_volumes(nodes: np.ndarray, elems: np.ndarray) -> np.ndarray:
    """Signed volume of each tetrahedron (mm^3)."""
    a, b, c, d = (nodes[elems[:, k]] for k in range(4))
    return np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6.0


def tet_grid(nodes: np.ndarray, elems: np.ndarray, tet_label: np.ndarray) -> vtk.vtkUnstructuredGrid:
    """vtkUnstructuredGrid of linear tetrahedra with cell data "label"."""
    grid = vtk.vtkUnstructuredGrid()
    pts = vtk.vtkPoints()
    pts.SetData(nps.numpy_to_vtk(np.ascontiguousarray(nodes, dtype=np.float64), deep=True))
    grid.SetPoints(pts)
    n = len(elems)
    conn = np.ascontiguousarray(elems, dtype=np.int64).ravel()
    offsets = np.arange(0, 4 * n + 1, 4, dtype=np.int64)
    cells = vtk.vtkCellArray()
    cells.SetData(nps.numpy_to_vtkIdTypeArray(offsets, deep=True),
                  nps.numpy_to_vtkIdTypeArray(conn, deep=True))
    grid.SetCells(vtk.VTK_TETRA, cells)
    lab = nps.numpy_to_vtk(np.ascontiguousarray(tet_label, dtype=np.uint8), deep=True,
                           array_type=vtk.VTK_UNSIGNED_CHAR)
    lab.SetName("label")
    grid.GetCellData().AddArray(lab)
    grid.GetCellData().SetActiveScalars("label")
    return grid


def grid_arrays(grid: vtk.vtkUnstructuredGrid):
    """(nodes (n, 3), tetrahedra (m, 4), labels (m,)) of a tetrahedral grid."""
    nodes = nps.vtk_to_numpy(grid.GetPoints().GetData()).astype(np.float64)
    conn = nps.vtk_to_numpy(grid.GetCells().GetConnectivityArray()).astype(np.int64)
    elems = conn.reshape(-1, 4)
    arr = grid.GetCellData().GetArray("label")
    lab = nps.vtk_to_numpy(arr).astype(np.int64) if arr is not None else np.zeros(len(elems), np.int64)
    return nodes, elems, lab


def label_volumes_mm3(grid: vtk.vtkUnstructuredGrid) -> Dict[int, float]:
    """Total tetrahedron volume (mm^3) of each label of the mesh."""
    nodes, elems, lab = grid_arrays(grid)
    vol = np.abs(tet_volumes(nodes, elems))
    return {int(v): float(vol[lab == v].sum()) for v in np.unique(lab)}
