"""Triangle surfaces as numpy arrays and the small operations on them.

Conversion between vtkPolyData and (points, triangles) arrays, the enclosed volume (mm^3) and
area (mm^2), cleaning (merged points, triangles only, small closed pieces dropped, orientation
reversed), point normals, windowed-sinc smoothing and tangential relaxation, and the growth of
a vertex mask by edge rings. Every other file of the surfaces stage builds on these; they
import only the compiled kernels.
"""

from typing import Tuple

import numpy as np
import vtk
from vtk.util import numpy_support as nps

from BrainMeshLib.surfaces.kernels import edge_neighbours, tangential_step, vertex_components


def signed_volume_mm3(poly: vtk.vtkPolyData) -> float:
    """Volume enclosed by a closed triangle surface (mm^3); negative when it faces inward."""
    pts, tris = polydata_arrays(poly)
    if len(tris) == 0:
        return 0.0
    a, b, c = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def surface_area_mm2(poly: vtk.vtkPolyData) -> float:
    """Area of a triangle surface (mm^2)."""
    pts, tris = polydata_arrays(poly)
    if len(tris) == 0:
        return 0.0
    a, b, c = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def polydata_arrays(poly: vtk.vtkPolyData) -> Tuple[np.ndarray, np.ndarray]:
    """(points (n, 3) float64, triangles (m, 3) int64) of a triangle-only polydata."""
    if poly.GetNumberOfPoints() == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    pts = nps.vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64)
    polys = poly.GetPolys()
    if polys.GetNumberOfCells() == 0:
        return pts, np.zeros((0, 3), dtype=np.int64)
    conn = nps.vtk_to_numpy(polys.GetConnectivityArray()).astype(np.int64)
    offsets = nps.vtk_to_numpy(polys.GetOffsetsArray()).astype(np.int64)
    if not np.all(np.diff(offsets) == 3):
        raise ValueError("surface is not made of triangles only")
    return pts, conn.reshape(-1, 3)


def polydata_from_arrays(points: np.ndarray, triangles: np.ndarray) -> vtk.vtkPolyData:
    """A triangle polydata from numpy points (n, 3) and triangles (m, 3)."""
    poly = vtk.vtkPolyData()
    vpts = vtk.vtkPoints()
    vpts.SetData(nps.numpy_to_vtk(np.ascontiguousarray(points, dtype=np.float64), deep=True))
    poly.SetPoints(vpts)
    cells = vtk.vtkCellArray()
    tris = np.ascontiguousarray(triangles, dtype=np.int64)
    offsets = np.arange(0, 3 * len(tris) + 1, 3, dtype=np.int64)
    cells.SetData(nps.numpy_to_vtkIdTypeArray(offsets, deep=True),
                  nps.numpy_to_vtkIdTypeArray(tris.ravel(), deep=True))
    poly.SetPolys(cells)
    return poly


def reverse(poly: vtk.vtkPolyData) -> vtk.vtkPolyData:
    pts, tris = polydata_arrays(poly)
    return polydata_from_arrays(pts, tris[:, ::-1])


def smooth_surface(poly: vtk.vtkPolyData, iterations: int = 15, pass_band: float = 0.1) -> vtk.vtkPolyData:
    """Windowed-sinc (Taubin) smoothing: low-pass without the shrinkage of Laplacian smoothing."""
    f = vtk.vtkWindowedSincPolyDataFilter()
    f.SetInputData(poly)
    f.SetNumberOfIterations(int(iterations))
    f.SetPassBand(float(pass_band))
    f.BoundarySmoothingOff()
    f.FeatureEdgeSmoothingOff()
    f.NonManifoldSmoothingOn()
    f.NormalizeCoordinatesOn()
    f.Update()
    out = vtk.vtkPolyData()
    out.DeepCopy(f.GetOutput())
    return out


def clean_triangles(poly: vtk.vtkPolyData) -> vtk.vtkPolyData:
    """Merge coincident points, drop degenerate cells, keep triangles only."""
    c = vtk.vtkCleanPolyData()
    c.SetInputData(poly)
    c.PointMergingOn()
    c.SetTolerance(0.0)
    c.ConvertLinesToPointsOff()
    c.ConvertPolysToLinesOff()
    c.ConvertStripsToPolysOn()
    t = vtk.vtkTriangleFilter()
    t.SetInputConnection(c.GetOutputPort())
    t.PassLinesOff()
    t.PassVertsOff()
    t.Update()
    out = vtk.vtkPolyData()
    out.DeepCopy(t.GetOutput())
    return out


def with_normals(poly: vtk.vtkPolyData) -> vtk.vtkPolyData:
    """Point normals from the (outward) triangle orientation; triangles are not reordered."""
    n = vtk.vtkPolyDataNormals()
    n.SetInputData(poly)
    n.ComputePointNormalsOn()
    n.ComputeCellNormalsOff()
    n.SplittingOff()
    n.ConsistencyOff()   # flying edges already orients every shell (cavities included) outward
    n.AutoOrientNormalsOff()
    n.Update()
    out = vtk.vtkPolyData()
    out.DeepCopy(n.GetOutput())
    return out


def relax_tangentially(poly: vtk.vtkPolyData, iterations: int = 10, step: float = 0.5) -> vtk.vtkPolyData:
    """Even out the triangles: move each vertex toward its neighbours' centroid, in the tangent
    plane only (the shape stays, the slivers and tiny edges of marching cubes go).

    Tiny edges and needle triangles on the surfaces would become tetrahedra of huge
    radius-edge ratio that no Steiner point can repair, since TetGen keeps every input vertex.
    """
    pts, tris = polydata_arrays(poly)
    if len(tris) == 0:
        return poly
    neighbours = edge_neighbours(tris, len(pts))
    for _ in range(iterations):
        pts, _ = tangential_step(pts, tris, neighbours, step)
    return polydata_from_arrays(pts, tris)


def drop_small_components(poly: vtk.vtkPolyData, min_volume_mm3: float) -> vtk.vtkPolyData:
    """Remove closed pieces (specks, or tiny cavities) enclosing less than min_volume_mm3.

    The pieces are the connected components of the vertex graph (a compiled union-find,
    :func:`BrainMeshLib.surfaces.kernels.vertex_components`; VTK's connectivity filter took 1.3 s on
    the 0.8 M triangles of the 1 mm phantom's white matter)."""
    pts, tris = polydata_arrays(poly)
    if len(tris) == 0:
        return poly
    n, vertex_region = vertex_components(tris, len(pts))
    if n <= 1:
        return poly
    region = vertex_region[tris[:, 0]]
    a, b, c = (pts[tris[:, k]] for k in range(3))
    vol = np.bincount(region, weights=np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0, minlength=n)
    keep = np.abs(vol) >= min_volume_mm3
    if keep.all():
        return poly
    return clean_triangles(polydata_from_arrays(pts, tris[keep[region]]))


def grow_rings(tris: np.ndarray, mask: np.ndarray, rings: int) -> np.ndarray:
    """Grow a vertex mask by *rings* edge rings."""
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    for _ in range(rings):
        grow = mask.copy()
        grow[edges[mask[edges[:, 0]], 1]] = True
        mask = grow
    return mask
