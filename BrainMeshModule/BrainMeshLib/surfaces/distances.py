"""Distances from points to a triangle surface (mm), through the geometry caches.

Signed distances and outward directions by VTK's implicit polydata distance
(:func:`point_to_surface_mm`, :func:`near_distances`, with k-d trees of the triangle centroids
to skip far points), and MeshLib's parallel projection of mesh vertices onto a surface
(:func:`near_vertices`, :func:`signed_distances`). The search structures are kept by geometry
in :mod:`BrainMeshLib.surfaces.cache`. MeshLib is a heavy optional dependency, imported in the
functions that project.
"""

import ctypes
from typing import Optional

import numpy as np
import vtk
from scipy.spatial import cKDTree
from vtk.util import numpy_support as nps

from BrainMeshLib.surfaces.arrays import polydata_arrays, with_normals
from BrainMeshLib.surfaces.cache import cached_meshlib_mesh, geometry_cached, meshlib_mesh


def _signed_distance_to(points: np.ndarray, surface: vtk.vtkPolyData):
    """Signed distance (mm, negative inside) of points to *surface*, and its outward normal there.

    vtkImplicitPolyDataDistance evaluates the whole array in C++; the direction is the point
    normal of the surface vertex nearest to each point (good enough to push a point off).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0), np.zeros((0, 3))
    imp = geometry_cached(surface, "implicit", _implicit_distance)
    out = vtk.vtkDoubleArray()
    imp.FunctionValue(nps.numpy_to_vtk(np.ascontiguousarray(points), deep=True), out)
    d = nps.vtk_to_numpy(out).astype(np.float64)
    tree, normals = geometry_cached(surface, "normals", _vertex_normals)
    _, nearest = tree.query(points, k=1)
    g = normals[nearest]
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    return d, g / np.where(norm > 0, norm, 1.0)


def _vertex_normals(surface: vtk.vtkPolyData):
    """(k-d tree of the vertices, their outward unit normals)."""
    normals = surface.GetPointData().GetNormals()
    if normals is None:
        normals = with_normals(surface).GetPointData().GetNormals()
    spts, _ = polydata_arrays(surface)
    return cKDTree(spts), nps.vtk_to_numpy(normals).astype(np.float64)


def _implicit_distance(surface: vtk.vtkPolyData) -> vtk.vtkImplicitPolyDataDistance:
    copy = vtk.vtkPolyData()
    copy.DeepCopy(surface)              # the cached locator must not follow later edits
    imp = vtk.vtkImplicitPolyDataDistance()
    imp.SetInput(copy)
    return imp


def _centroid_trees(surface: vtk.vtkPolyData):
    """k-d trees of the triangle centroids (the 99 % smallest triangles, and the others),
    with their largest centroid-to-corner radius (mm)."""
    spts, stris = polydata_arrays(surface)
    corners = spts[stris]
    cent = corners.mean(axis=1)
    rad = np.linalg.norm(corners - cent[:, None], axis=2).max(axis=1)
    r_cut = float(np.percentile(rad, 99))
    small = rad <= r_cut
    big = None if small.all() else cKDTree(cent[~small])
    return cKDTree(cent[small]), big, r_cut, float(rad.max())


def point_to_surface_mm(points: np.ndarray, surface: vtk.vtkPolyData) -> np.ndarray:
    """Unsigned distance (mm) of each point to a surface (vtkImplicitPolyDataDistance)."""
    d, _ = _signed_distance_to(points, surface)
    return np.abs(d)


def near_distances(points: np.ndarray, surface: vtk.vtkPolyData, within_mm: float):
    """Signed distances (mm, negative inside) of the points closer than within_mm to *surface*.

    A point p is farther than ``|p - c| - r`` from a triangle of centroid c and circumradius
    bound r; k-d trees of the centroids rule out the far points cheaply (the few very large
    triangles separately), and VTK's implicit polydata distance gives the exact value for the
    rest.

    Returns
    -------
    (indices of the near points, their signed distances, unit outward gradients there)
    """
    spts, stris = polydata_arrays(surface)
    if len(points) == 0 or len(stris) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros((0, 3))
    small_tree, big_tree, r_cut, r_big = geometry_cached(surface, "centroids", _centroid_trees)
    dist, _ = small_tree.query(points, k=1, distance_upper_bound=within_mm + r_cut)
    cand = np.isfinite(dist)
    if big_tree is not None:
        dist, _ = big_tree.query(points, k=1, distance_upper_bound=within_mm + r_big)
        cand |= np.isfinite(dist)
    idx = np.flatnonzero(cand)
    d, g = _signed_distance_to(points[idx], surface)
    near = np.abs(d) < within_mm
    return idx[near], d[near], g[near]


def near_vertices(x: vtk.vtkPolyData, y: vtk.vtkPolyData, within_mm: float,
                  probe: Optional[np.ndarray] = None) -> np.ndarray:
    """Indices of the vertices of surface *x* closer than *within_mm* (mm) to surface *y*.

    MeshLib's parallel projection onto *y*'s triangles (exact point-to-triangle distance on
    the float32 points, the search cut at twice *within_mm*); both MeshLib meshes are kept by
    geometry, since the exact checks ask the same surfaces again and again. *probe*: a vertex
    mask of *x*; only those vertices (and the others of their faces) are asked.
    """
    import meshlib.mrmeshpy as mr
    px, tx = polydata_arrays(x)
    if len(px) == 0 or y.GetNumberOfPolys() == 0 or (probe is not None and not probe.any()):
        return np.zeros(0, dtype=np.int64)
    reference = cached_meshlib_mesh(*polydata_arrays(y))
    ids = None
    if probe is None or probe.all():
        mesh = cached_meshlib_mesh(px, tx)
    else:                 # the faces around the probed vertices, numbered on their own
        faces = tx[probe[tx].any(axis=1)]
        ids, local = np.unique(faces, return_inverse=True)
        import meshlib.mrmeshnumpy as mn           # (not in the topology cache: one-off)
        mesh = mn.meshFromFacesVerts(np.ascontiguousarray(local.reshape(-1, 3), dtype=np.int32),
                                     np.ascontiguousarray(px[ids], dtype=np.float32))
    n = len(px) if ids is None else len(ids)
    d = _float_vector(mr.projectAllMeshVertices(reference, mesh,
                                                upDistLimitSq=(2.0 * within_mm) ** 2))[:n]
    near = np.flatnonzero(np.abs(d) < within_mm)
    return near if ids is None else ids[near]


def signed_distances(reference, points: np.ndarray, tris: np.ndarray,
                      limit_mm: float = float("inf"), probe=None) -> np.ndarray:
    """Signed distance (mm, negative inside) of each point to a MeshLib mesh *reference*.

    The points are given with a triangulation (any: that of the reference, or of the surface
    they belong to) because MeshLib's parallel projection takes a mesh; the reference keeps
    its bounding-box tree between calls. Distances beyond *limit_mm* are not searched (their
    value is then about the limit), which makes the search fast. *probe*: a MeshLib mesh of
    *tris*, given the points in place (a loop moving the same vertices builds it once).
    """
    import meshlib.mrmeshnumpy as mn
    import meshlib.mrmeshpy as mr
    if probe is None or probe.points.size() != len(points):
        probe = meshlib_mesh(points, tris)
    else:
        probe.points.vec = mn.fromNumpyArray(np.ascontiguousarray(points, dtype=np.float32))
        probe.invalidateCaches()
    limit = float(limit_mm) ** 2 if np.isfinite(limit_mm) else 3.4e38
    return _float_vector(mr.projectAllMeshVertices(reference, probe, upDistLimitSq=limit))[:len(points)]


def _float_vector(scalars) -> np.ndarray:
    """A copy (float64) of MeshLib vertex scalars (a ``std::vector<float>``), read through its
    data pointer (``numpy.asarray`` iterates it element by element in Python: 2 s for 2 M
    values). *scalars* stays referenced here while its memory is read."""
    vec = scalars.vec
    n = int(vec.size())
    if n == 0 or vec.element_type_byte_size != 4:
        return np.asarray(vec, dtype=np.float64)
    return np.ctypeslib.as_array((ctypes.c_float * n).from_address(vec.data_pointer())).astype(np.float64)
