"""Zero levels of the implicit fields as surfaces, and the level that keeps the label volume.

Marching tetrahedra (:func:`marching_tetrahedra`) gives the exact zero set of a field's
piecewise-linear interpolant on the contouring grid, mapped to LPS physical mm by
:func:`tetra_surface` (and back to the field by :func:`field_inside`); the contouring grid's
spacing follows :func:`contour_spacing_for`; :func:`calibrate_volume` shifts a level until its
surface encloses the label's voxel volume. Flying edges (:func:`surface_from_field`) contours
the stand-alone vessel surfaces.
"""

import math
from typing import Tuple

import numpy as np
import SimpleITK as sitk
import vtk
from scipy import ndimage as ndi
from vtk.util import numpy_support as nps

from BrainMeshLib.surfaces.arrays import (clean_triangles, polydata_from_arrays, reverse, signed_volume_mm3,
                                          smooth_surface, surface_area_mm2)
from BrainMeshLib.surfaces.kernels import kuhn_surface, kuhn_volume

#: contouring step (in target edges) of labels finer than 0.75 target edge: the fastest of the
#: grids tried with the same accuracy (docs/validation.md, "Figures behind the constants")
FINE_LABELS_CONTOUR_EDGES = 0.875


def _contour(field: np.ndarray, spacing_zyx, offset_zyx, image: sitk.Image,
             contour_spacing_mm: float = 0.0) -> vtk.vtkPolyData:
    """Zero level of a cropped field as triangles in LPS physical mm.

    The field lives on the image grid (index offset *offset_zyx* of the padded grid); when
    *contour_spacing_mm* is coarser than the grid, it is resampled (linear) onto an isotropic
    grid of that spacing first, so that marching cubes makes triangles of about the target size
    instead of millions to decimate.
    """
    spacing_xyz = np.asarray(spacing_zyx[::-1], dtype=float)
    fimg = sitk.GetImageFromArray(np.ascontiguousarray(field, dtype=np.float32))
    fimg.SetSpacing(tuple(spacing_xyz))
    fimg.SetOrigin(tuple(np.asarray(offset_zyx[::-1], dtype=float) * spacing_xyz))
    if contour_spacing_mm > 1.05 * spacing_xyz.max():
        extent = (np.asarray(fimg.GetSize()) - 1) * spacing_xyz
        size = [int(math.ceil(e / contour_spacing_mm)) + 1 for e in extent]
        fimg = sitk.Resample(fimg, size, sitk.Transform(), sitk.sitkLinear, fimg.GetOrigin(),
                             (float(contour_spacing_mm),) * 3, (1, 0, 0, 0, 1, 0, 0, 0, 1), 1e3,
                             sitk.sitkFloat32)
    values = sitk.GetArrayViewFromImage(fimg)
    nz, ny, nx = values.shape
    data = vtk.vtkImageData()
    data.SetDimensions(nx, ny, nz)
    data.SetSpacing(*fimg.GetSpacing())
    data.SetOrigin(*fimg.GetOrigin())
    arr = nps.numpy_to_vtk(np.ascontiguousarray(values).ravel(), deep=True)
    arr.SetName("phi")
    data.GetPointData().SetScalars(arr)
    fe = vtk.vtkFlyingEdges3D()
    fe.SetInputData(data)
    fe.SetValue(0, 0.0)
    fe.ComputeNormalsOff()
    fe.ComputeGradientsOff()
    fe.ComputeScalarsOff()
    fe.Update()
    poly = fe.GetOutput()
    if poly.GetNumberOfPoints() == 0:
        return poly
    local = nps.vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64)
    direction = np.asarray(image.GetDirection()).reshape(3, 3)
    phys = np.asarray(image.GetOrigin()) + local @ direction.T
    poly.GetPoints().SetData(nps.numpy_to_vtk(phys, deep=True))
    return poly


def surface_from_field(field, spacing_zyx, offset, image, target_edge_mm, smoothing_iterations):
    raw = _contour(field, spacing_zyx, offset, image, contour_spacing_mm=target_edge_mm)
    if raw.GetNumberOfPoints() == 0:
        return raw, 0.0
    raw = clean_triangles(raw)
    if signed_volume_mm3(raw) < 0:
        raw = reverse(raw)
    v0 = signed_volume_mm3(raw)
    poly = smooth_surface(raw, iterations=smoothing_iterations)
    v1 = signed_volume_mm3(poly)
    return poly, (v1 - v0) / v0 if v0 else 0.0


def marching_tetrahedra(field: np.ndarray, min_abs: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """Zero level of a sampled field as the exact zero set of its piecewise-linear interpolant.

    Every grid cube is split into the six Kuhn (Freudenthal) tetrahedra around its main
    diagonal; the split is the same in every cube, so neighbouring cubes share their face
    triangles and the tetrahedra tile the grid. In a tetrahedron the linear interpolant is
    zero on a plane, giving one triangle (one corner apart from the other three) or one
    planar quad (two and two). Unlike the cube tables of marching cubes, the result is the
    level set of one continuous piecewise-linear function, with three consequences the
    surfaces stage relies on: it is closed and manifold (no node exactly on the level: zero
    values are nudged outward), it cannot intersect itself, and two fields sampled on the
    same grid with ``f_a >= f_b + g`` at every node give disjoint surfaces (the interpolant
    of ``f_a - f_b`` is at least ``g`` everywhere), whatever smoothing the fields had.

    Parameters
    ----------
    field : float array (z, y, x) sampled on a grid; negative inside.
    min_abs : node values closer to zero than this are set to -min_abs or +min_abs (same
        side), so that no vertex lies within a few percent of an edge of a grid node: no
        sliver triangle, no near-coincident vertices. The nudge is monotone, so nested fields
        stay nested (their difference shrinks by at most 2 min_abs).

    Returns
    -------
    (points (n, 3) in continuous grid index (z, y, x), triangles (m, 3) int64), triangles
    oriented so that their normals point to positive field values (outward) in the (z, y, x)
    index space (a mirror of (x, y, z): the caller flips them there). The loops are compiled
    (:func:`BrainMeshLib.surfaces.kernels.kuhn_surface`: 0.2 s for the 0.8 M triangles of the 1 mm
    phantom's white matter; NumPy took 0.6-1.3 s).

    References
    ----------
    Doi A, Koide A. An efficient method of triangulating equi-valued surfaces by using
    tetrahedral cells. IEICE Trans 1991;E74(1):214-224.
    Freudenthal H. Simplizialzerlegungen von beschraenkter Flachheit. Ann Math 1942;43(3):580-582.
    doi:10.2307/1968813
    """
    return kuhn_surface(field, min_abs)


def contour_spacing_for(spacing_zyx, target_edge_mm: float) -> float:
    """Spacing (mm) of the contouring grid for a label grid and a target triangle edge.

    The label grid's own spacing when it lies between 0.75 and 1 target edge; finer labels
    are contoured at :data:`FINE_LABELS_CONTOUR_EDGES` target edge, coarser ones at one target
    edge. A contouring grid coarser than the labels rounds off what is thinner than its step
    (a gyral white-matter blade, a one-voxel sulcus: on the 1.5 mm phantom a 2 mm grid put the
    white-matter surface 0.54 mm from the voxel truth on average, the 1.5 mm label grid 0.25 mm),
    and a coarse label grid (4 mm) is contoured finer than its voxels so that the surfaces of a
    cortex thinner than a voxel keep their volumes through smoothing. Finer grids only multiply
    the triangles for the remeshing to merge, and every step before it works on them. The rule
    steps down at 0.75 target edge (labels just finer are contoured at 0.875, labels at 0.75 on
    their own grid): measured on 1 mm and 1.5 mm labels, not between.
    """
    largest = float(np.max(spacing_zyx))
    if largest < 0.75 * target_edge_mm:
        return FINE_LABELS_CONTOUR_EDGES * target_edge_mm
    return float(min(largest, target_edge_mm))


def coarse_steps(spacing_zyx, contour_spacing_mm: float) -> np.ndarray:
    """Label-grid index step of one contouring-grid step per axis (1 where they agree within 5 %).

    Above 1 the contouring grid is coarser than the labels, below 1 finer.
    """
    spacing_zyx = np.asarray(spacing_zyx, dtype=float)
    steps = float(contour_spacing_mm) / spacing_zyx
    steps[np.abs(steps - 1.0) <= 0.05] = 1.0
    return steps


def tetra_surface(field: np.ndarray, cbox, steps, spacing_zyx, pad: int,
                   image: sitk.Image) -> vtk.vtkPolyData:
    """Marching-tetrahedra zero level of a contour-grid field, in LPS physical mm, outward."""
    pts, tris = marching_tetrahedra(field, min_abs=_min_abs(steps, spacing_zyx))
    if len(tris) == 0:
        return vtk.vtkPolyData()
    fine = (pts + np.array([b.start for b in cbox])) * steps - pad       # label-grid index (z, y, x)
    phys = np.asarray(image.GetOrigin()) + (fine[:, ::-1] * np.asarray(spacing_zyx[::-1])) \
        @ np.asarray(image.GetDirection()).reshape(3, 3).T
    poly = polydata_from_arrays(phys, tris)
    if signed_volume_mm3(poly) < 0:
        poly = polydata_from_arrays(phys, tris[:, ::-1])
    return poly


def _min_abs(steps, spacing_zyx) -> float:
    """The *min_abs* of :func:`marching_tetrahedra` on a contouring grid: 3 % of its step (mm)."""
    return 0.03 * float(np.min(np.asarray(steps, dtype=float) * np.asarray(spacing_zyx, dtype=float)))


def field_inside(field: np.ndarray, cbox, steps, spacing_zyx, pad: int, image: sitk.Image):
    """Points (n, 3) LPS mm -> inside (field < 0, trilinear) for a contour-grid field: the
    inverse of the index-to-physical map of :func:`tetra_surface`; outside the box is outside."""
    origin = np.asarray(image.GetOrigin(), dtype=float)
    direction = np.asarray(image.GetDirection(), dtype=float).reshape(3, 3)
    spacing_xyz = np.asarray(spacing_zyx, dtype=float)[::-1]
    start = np.array([b.start for b in cbox], dtype=float)
    steps = np.asarray(steps, dtype=float)

    def inside(points: np.ndarray) -> np.ndarray:
        fine = (((np.asarray(points, dtype=float) - origin) @ direction) / spacing_xyz)[:, ::-1]
        grid = (fine + pad) / steps - start
        return ndi.map_coordinates(field, grid.T, order=1, mode="constant", cval=1.0) < 0

    return inside


def calibrate_volume(field_at, volume_mm3: float, cbox, steps, spacing_zyx, pad, image,
                     tolerance: float = 0.004, iterations: int = 4) -> np.ndarray:
    """The field ``field_at(shift)`` whose surface encloses the label's voxel volume.

    Smoothing and contouring lose volume on thin parts (a one-voxel sheet of white
    matter, a slit ventricle), and the gap takes some where surfaces touch; raising the
    level by *shift* (mm) restores the voxel volume within *tolerance* (relative). Newton
    steps on the enclosed volume: its slope dV/dshift is first read off the field (the grid
    nodes within a band of the level: the field is no distance where it was smoothed across a
    thin blade, and there the surface area, the slope of a distance, is too small: on the 1 mm
    phantom's white matter 70 % of the slope, which overshot and took four contourings), then
    from the last two levels (secant). *field_at* maps a level shift (mm) to the field. The
    volume of each level is that of its marching-tetrahedra surface, summed without making
    the surface (:func:`BrainMeshLib.surfaces.kernels.kuhn_volume`: 0.09 s for the white matter of
    the 1 mm phantom, where contouring took 0.8 s).
    """
    shift = 0.0
    limit = float(np.max(spacing_zyx))
    step_mm = np.asarray(steps, dtype=float) * np.asarray(spacing_zyx, dtype=float)
    cell_mm3 = float(np.prod(step_mm))
    band = 0.25 * float(step_mm.min())
    last = None
    for _ in range(iterations):
        phi = field_at(shift)
        vol = kuhn_volume(phi, min_abs=_min_abs(steps, spacing_zyx)) * cell_mm3
        if vol == 0 or abs(vol - volume_mm3) <= tolerance * volume_mm3:
            return phi
        slope = 0.0
        if last is not None and last[0] != shift:
            slope = (vol - last[1]) / (shift - last[0])          # secant
        if slope <= 0:
            nodes = int(np.count_nonzero(np.abs(phi) < band))
            slope = nodes * cell_mm3 / (2 * band) if nodes >= 100 else 0.0
        if slope <= 0:       # the slope of a distance field: the surface area
            slope = max(surface_area_mm2(tetra_surface(phi, cbox, steps, spacing_zyx, pad, image)), 1e-9)
        last = (shift, vol)
        shift = float(np.clip(shift - (vol - volume_mm3) / slope, -limit, limit))
    return field_at(shift)
