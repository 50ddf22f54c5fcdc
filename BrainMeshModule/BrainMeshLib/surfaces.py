"""Compartment surfaces from a label map: closed, manifold, nested, with a minimum gap.

Each compartment is bounded by the surface of a *union* of labels: the scalp surface encloses
the whole head, the skull surface everything inside the scalp, the CSF surface (inner skull)
the intracranial space, the grey-matter (pial) surface the brain, the white-matter surface the
white matter with the ventricles, and each ventricle its own cavity. These unions are nested,
so their surfaces can be made never to touch: every union becomes a smooth implicit field
(a pseudo signed distance in mm, from the Gaussian-blurred mask), each child field is raised
to stay ``gap_mm`` inside its parent (``phi_child = max(phi_child, phi_parent + gap)``) and
siblings are pushed apart along their bisector, *before* any triangle exists. The zero level
is extracted with flying edges, smoothed without shrinkage (windowed sinc), decimated to a
target edge length, and the few vertices that smoothing moved too close are pushed back
along the parent's distance gradient. :mod:`BrainMeshLib.surface_checks` verifies the result.

References
----------
Hsu C-W, Fiala J, Yu D et al. Medical image processing for fully integrated subject specific
whole brain mesh generation. Technologies 2015;3(2):126-141. doi:10.3390/technologies3020126
Taubin G, Zhang T, Golub G. Optimal surface smoothing as filter design. ECCV 1996.
doi:10.1007/BFb0015544
Schroeder W, Maynard R, Geveci B. Flexible isosurfaces: simplifying and displaying scalar
topology using the contour tree (flying edges). IEEE LDAV 2015. doi:10.1109/LDAV.2015.7348069
Garland M, Heckbert PS. Surface simplification using quadric error metrics. SIGGRAPH 1997.
doi:10.1145/258734.258849
"""

import math
import os
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import SimpleITK as sitk
import vtk
from scipy import ndimage as ndi
from vtk.util import numpy_support as nps

from . import labels as L
from .progress import Progress, silent

#: (surface name, label value, parent surface name): the nesting of the compartments.
#: A surface encloses its own label and every label below it in this tree.
SURFACE_TREE: Tuple[Tuple[str, int, Optional[str]], ...] = (
    ("scalp", L.SCALP, None),
    ("skull", L.SKULL, "scalp"),
    ("csf", L.CSF, "skull"),
    ("grey_matter", L.GREY_MATTER, "csf"),
    ("white_matter", L.WHITE_MATTER, "grey_matter"),
    ("lateral_ventricles", L.LATERAL_VENTRICLES, "white_matter"),
    ("third_ventricle", L.THIRD_VENTRICLE, "white_matter"),
    ("fourth_ventricle", L.FOURTH_VENTRICLE, "white_matter"),
)
TISSUE_LABELS = tuple(value for _, value, _ in SURFACE_TREE)
#: vessels cross compartments: their surfaces stand alone, their voxels join the tissue around
VESSEL_LABELS = (L.ARTERIES, L.VEINS)
#: surfaces that may have more than one component (two lateral ventricles, many vessels)
MULTI_COMPONENT = ("lateral_ventricles", "arteries", "veins")

_PAD = 4  # voxels of background around every cropped field, so surfaces always close


def surface_label_sets(present: Sequence[int]) -> Dict[str, dict]:
    """The nesting tree restricted to the labels present.

    Parameters
    ----------
    present : label values found in the label map.

    Returns
    -------
    dict name -> {"value", "union" (tuple of label values enclosed), "parent" (name or None)},
    in top-down order (a parent before its children).
    """
    present = set(int(v) for v in present)
    by_name = {name: (value, parent) for name, value, parent in SURFACE_TREE}

    def descendants(name):
        out = []
        for child, value, parent in SURFACE_TREE:
            if parent == name:
                out.append(value)
                out.extend(descendants(child))
        return out

    tree = {}
    for name, value, parent in SURFACE_TREE:
        if value not in present:
            continue
        while parent is not None and by_name[parent][0] not in present:
            parent = by_name[parent][1]
        tree[name] = {"value": value, "union": tuple(sorted({value, *descendants(name)})),
                      "parent": parent}
    return tree


def tissue_map(labels: np.ndarray, spacing_zyx: Sequence[float]) -> np.ndarray:
    """The label array with vessel voxels given the nearest tissue label (1..8).

    Vessels run through every compartment; for the nested compartment surfaces and the head
    mesh their voxels belong to the tissue they pass through.
    """
    vessel = np.isin(labels, VESSEL_LABELS)
    if not vessel.any():
        return labels
    tissue = np.isin(labels, TISSUE_LABELS)
    if not tissue.any():
        out = labels.copy()
        out[vessel] = 0
        return out
    _, idx = ndi.distance_transform_edt(~tissue, sampling=spacing_zyx, return_indices=True)
    out = labels.copy()
    out[vessel] = labels[tuple(i[vessel] for i in idx)]
    return out


def clean_mask(mask: np.ndarray, spacing_zyx: Sequence[float], *, min_part_mm3: float = 30.0,
               min_cavity_mm3: float = 30.0) -> np.ndarray:
    """Drop specks and fill small cavities of a binary mask.

    Parameters
    ----------
    mask : bool array (z, y, x).
    spacing_zyx : voxel size in mm, array order.
    min_part_mm3 : pieces smaller than this are dropped (the largest piece always stays).
    min_cavity_mm3 : enclosed background pockets smaller than this are filled.
    """
    voxel_mm3 = float(np.prod(spacing_zyx))
    lab, n = ndi.label(mask, structure=np.ones((3, 3, 3)))   # 26-connected pieces
    if n > 1:
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        keep = sizes * voxel_mm3 >= min_part_mm3
        keep[int(np.argmax(sizes))] = True
        keep[0] = False
        mask = keep[lab]
    # cavities: background components that do not touch the array border
    bg, n = ndi.label(~mask)
    if n > 1:
        sizes = np.bincount(bg.ravel())
        border = np.unique(np.concatenate([bg[0].ravel(), bg[-1].ravel(), bg[:, 0].ravel(),
                                           bg[:, -1].ravel(), bg[:, :, 0].ravel(), bg[:, :, -1].ravel()]))
        small = sizes * voxel_mm3 < min_cavity_mm3
        small[border] = False
        small[0] = False
        mask = mask | small[bg]
    return mask


def _bbox(mask: np.ndarray, pad: int) -> Tuple[slice, ...]:
    idx = [np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    return tuple(slice(max(int(i[0]) - pad, 0), min(int(i[-1]) + pad + 1, mask.shape[ax]))
                 for ax, i in enumerate(idx))


def implicit_field(mask: np.ndarray, spacing_zyx: Sequence[float], sigma_mm: float) -> np.ndarray:
    """Signed distance (mm, negative inside) to the voxel faces of a mask, smoothed at sigma_mm.

    Two Maurer distance maps (SimpleITK, physical units), of the mask and of its complement,
    averaged so that the zero level lies on the voxel faces between inside and outside
    (a single map would put it on the centres of the border voxels, half a voxel inward);
    a Gaussian of scale sigma_mm then removes the staircase. The field keeps unit slope far
    from the boundary, so gaps add up along a chain of nested surfaces.
    """
    img = sitk.GetImageFromArray(mask.astype(np.uint8))
    img.SetSpacing(tuple(float(s) for s in spacing_zyx[::-1]))
    kw = dict(insideIsPositive=False, squaredDistance=False, useImageSpacing=True)
    d_in = sitk.SignedMaurerDistanceMap(img, **kw)
    d_out = sitk.SignedMaurerDistanceMap(sitk.InvertIntensity(img, 1), **kw)
    phi = sitk.SmoothingRecursiveGaussian(0.5 * (d_in - d_out), float(sigma_mm))
    return sitk.GetArrayFromImage(phi).astype(np.float32)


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


def _reverse(poly: vtk.vtkPolyData) -> vtk.vtkPolyData:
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


def decimate_surface(poly: vtk.vtkPolyData, target_edge_mm: float) -> vtk.vtkPolyData:
    """Quadric decimation to about the triangle count of equilateral triangles of that edge."""
    n = poly.GetNumberOfPolys()
    target = max(int(surface_area_mm2(poly) / (math.sqrt(3) / 4 * target_edge_mm ** 2)), 200)
    if target >= n:
        return poly
    f = vtk.vtkQuadricDecimation()
    f.SetInputData(poly)
    f.SetTargetReduction(1.0 - target / n)
    f.VolumePreservationOn()
    f.Update()
    return clean_triangles(f.GetOutput())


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


def _signed_distance_to(points: np.ndarray, surface: vtk.vtkPolyData):
    """Signed distance (mm, negative inside) of points to *surface*, and its outward normal there.

    vtkImplicitPolyDataDistance evaluates the whole array in C++; the direction is the point
    normal of the surface vertex nearest to each point (good enough to push a point off).
    """
    from scipy.spatial import cKDTree
    imp = vtk.vtkImplicitPolyDataDistance()
    imp.SetInput(surface)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0), np.zeros((0, 3))
    out = vtk.vtkDoubleArray()
    imp.FunctionValue(nps.numpy_to_vtk(np.ascontiguousarray(points), deep=True), out)
    d = nps.vtk_to_numpy(out).astype(np.float64)
    normals = surface.GetPointData().GetNormals()
    if normals is None:
        normals = with_normals(surface).GetPointData().GetNormals()
    spts, _ = polydata_arrays(surface)
    _, nearest = cKDTree(spts).query(points, k=1)
    g = nps.vtk_to_numpy(normals).astype(np.float64)[nearest]
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    return d, g / np.where(norm > 0, norm, 1.0)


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
    from scipy.spatial import cKDTree
    spts, stris = polydata_arrays(surface)
    if len(points) == 0 or len(stris) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros((0, 3))
    corners = spts[stris]
    cent = corners.mean(axis=1)
    rad = np.linalg.norm(corners - cent[:, None], axis=2).max(axis=1)
    r_cut = float(np.percentile(rad, 99))
    small = rad <= r_cut
    cand = np.zeros(len(points), dtype=bool)
    dist, _ = cKDTree(cent[small]).query(points, k=1, distance_upper_bound=within_mm + r_cut)
    cand |= np.isfinite(dist)
    if (~small).any():
        tree = cKDTree(points)
        for c, r in zip(cent[~small], rad[~small]):
            cand[tree.query_ball_point(c, within_mm + r)] = True
    idx = np.flatnonzero(cand)
    d, g = _signed_distance_to(points[idx], surface)
    near = np.abs(d) < within_mm
    return idx[near], d[near], g[near]


def _drop_outside(poly: vtk.vtkPolyData, parent: vtk.vtkPolyData) -> vtk.vtkPolyData:
    """Remove the components of *poly* that lie (mostly) outside *parent* (left by dropped
    specks of the parent); the gap repair then pulls in what pokes out."""
    conn = vtk.vtkPolyDataConnectivityFilter()
    conn.SetInputData(poly)
    conn.SetExtractionModeToAllRegions()
    conn.ColorRegionsOn()
    conn.Update()
    n = conn.GetNumberOfExtractedRegions()
    out = conn.GetOutput()
    pts, tris = polydata_arrays(out)
    region = _cell_regions(out, tris)
    if n <= 1:
        return poly
    # up to 64 vertices of each piece vote
    rng = np.random.default_rng(0)
    vertex_region = np.zeros(len(pts), dtype=np.int64)
    vertex_region[tris.ravel()] = np.repeat(region, 3)
    sample = np.concatenate([rng.permutation(np.flatnonzero(vertex_region == r))[:64] for r in range(n)])
    d, _ = _signed_distance_to(pts[sample], parent)
    inside = np.bincount(vertex_region[sample], weights=(d < 0).astype(float), minlength=n)
    total = np.bincount(vertex_region[sample], minlength=n)
    keep = inside > 0.5 * np.maximum(total, 1)      # most of the piece lies inside
    if keep.all():
        return poly
    return clean_triangles(polydata_from_arrays(pts, tris[keep[region]]))


def keep_inside(child: vtk.vtkPolyData, parent: vtk.vtkPolyData, gap_mm: float,
                iterations: int = 4) -> Tuple[vtk.vtkPolyData, int]:
    """Push the child's vertices that are not at least gap_mm inside *parent* inward.

    Each offending vertex moves along the parent's distance gradient to ``gap_mm`` (plus 10 %)
    inside; its neighbours follow by half that step so the surface does not fold.
    Returns (surface, number of vertices moved).
    """
    return _push(child, parent, gap_mm, iterations, inside=True)


def keep_apart(a: vtk.vtkPolyData, b: vtk.vtkPolyData, gap_mm: float,
               iterations: int = 4) -> Tuple[vtk.vtkPolyData, int]:
    """Push the vertices of *a* that are less than gap_mm outside sibling *b* away from it."""
    return _push(a, b, gap_mm, iterations, inside=False)


def _push(poly, other, gap_mm, iterations, inside):
    pts, tris = polydata_arrays(poly)
    if len(tris) == 0 or other.GetNumberOfPolys() == 0:
        return poly, 0
    pts = pts.copy()
    goal = 1.5 * gap_mm
    moved_total = 0
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    # small surfaces (ventricles) are tested whole, so a part that pokes far out is caught too
    reach = 10.0 if len(pts) <= 20000 else 1.0 + 2 * gap_mm
    for _ in range(iterations):
        idx, d, g = near_distances(pts, other, reach)
        bad = d > -1.25 * gap_mm if inside else d < 1.25 * gap_mm
        idx, d, g = idx[bad], d[bad], g[bad]
        if len(idx) == 0:
            break
        disp = np.zeros_like(pts)
        if inside:
            disp[idx] = -(d + goal)[:, None] * g     # against the parent's outward gradient
        else:
            disp[idx] = (goal - d)[:, None] * g      # along the sibling's gradient: away
        # the one-ring follows by half the mean step, so the surface bends instead of folding
        is_bad = np.zeros(len(pts), dtype=bool)
        is_bad[idx] = True
        e = edges[is_bad[edges[:, 0]] & ~is_bad[edges[:, 1]]]
        ring_sum = np.zeros_like(pts)
        np.add.at(ring_sum, e[:, 1], disp[e[:, 0]])
        ring_n = np.bincount(e[:, 1], minlength=len(pts))
        ring = ring_n > 0
        disp[ring] = 0.5 * ring_sum[ring] / ring_n[ring][:, None]
        pts += disp
        moved_total += len(idx)
    # the other surface's vertices that poke into this one (sharp tips between our vertices):
    # move our vertices around each tip away from it
    from scipy.spatial import cKDTree
    opts, _ = polydata_arrays(other)
    edge = np.linalg.norm(pts[edges[:, 0]] - pts[edges[:, 1]], axis=1).max()
    for _ in range(iterations):
        idx, d, g = near_distances(opts, polydata_from_arrays(pts, tris), 1.0 + 2 * gap_mm)
        # d: signed distance of the other's vertices to us (positive outside us)
        bad = d < 1.25 * gap_mm if inside else d < 1.25 * gap_mm
        idx, d, g = idx[bad], d[bad], g[bad]
        if len(idx) == 0:
            break
        tree = cKDTree(pts)
        disp = np.zeros_like(pts)
        hits = np.zeros(len(pts))
        for q, dq, gq in zip(opts[idx], d, g):
            near = tree.query_ball_point(q, edge)
            disp[near] -= (goal - dq) * gq          # against our own outward gradient at the tip
            hits[near] += 1
        moved = hits > 0
        pts[moved] += disp[moved] / hits[moved][:, None]
        moved_total += int(moved.sum())
    out = polydata_from_arrays(pts, tris)
    return out, moved_total


def _surface_from_field(field, spacing_zyx, offset, image, target_edge_mm, smoothing_iterations):
    raw = _contour(field, spacing_zyx, offset, image, contour_spacing_mm=target_edge_mm)
    if raw.GetNumberOfPoints() == 0:
        return raw, 0.0
    raw = clean_triangles(raw)
    if signed_volume_mm3(raw) < 0:
        raw = _reverse(raw)
    v0 = signed_volume_mm3(raw)
    poly = smooth_surface(raw, iterations=smoothing_iterations)
    v1 = signed_volume_mm3(poly)
    return poly, (v1 - v0) / v0 if v0 else 0.0


def relax_tangentially(poly: vtk.vtkPolyData, iterations: int = 10, step: float = 0.5) -> vtk.vtkPolyData:
    """Even out the triangles: move each vertex toward its neighbours' centroid, in the tangent
    plane only (the shape stays, the slivers and tiny edges of marching cubes go).

    Tiny edges and needle triangles on the surfaces would become tetrahedra of huge
    radius-edge ratio that no Steiner point can repair, since TetGen keeps every input vertex.
    """
    pts, tris = polydata_arrays(poly)
    if len(tris) == 0:
        return poly
    pts = pts.copy()
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    deg = np.maximum(np.bincount(edges[:, 0], minlength=len(pts)), 1).astype(float)
    for _ in range(iterations):
        a, b, c = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
        fn = np.cross(b - a, c - a)
        normals = np.zeros_like(pts)
        for k in range(3):
            np.add.at(normals, tris[:, k], fn)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        centroid = np.zeros_like(pts)
        np.add.at(centroid, edges[:, 0], pts[edges[:, 1]])
        centroid /= deg[:, None]
        d = centroid - pts
        d -= np.einsum("ij,ij->i", d, normals)[:, None] * normals
        pts += step * d
    return polydata_from_arrays(pts, tris)


def drop_small_components(poly: vtk.vtkPolyData, min_volume_mm3: float) -> vtk.vtkPolyData:
    """Remove closed pieces (specks, or tiny cavities) enclosing less than min_volume_mm3."""
    pts, tris = polydata_arrays(poly)
    conn = vtk.vtkPolyDataConnectivityFilter()
    conn.SetInputData(poly)
    conn.SetExtractionModeToAllRegions()
    conn.ColorRegionsOn()
    conn.Update()
    n = conn.GetNumberOfExtractedRegions()
    if n <= 1:
        return poly
    out_pts, out_tris = polydata_arrays(conn.GetOutput())
    region = _cell_regions(conn.GetOutput(), out_tris)
    a, b, c = (out_pts[out_tris[:, k]] for k in range(3))
    vol = np.bincount(region, weights=np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0, minlength=n)
    keep = np.abs(vol) >= min_volume_mm3
    if keep.all():
        return poly
    return clean_triangles(polydata_from_arrays(out_pts, out_tris[keep[region]]))


def _cell_regions(poly: vtk.vtkPolyData, tris: np.ndarray) -> np.ndarray:
    """RegionId (vtkPolyDataConnectivityFilter, point data) of every triangle."""
    arr = poly.GetCellData().GetArray("RegionId") or poly.GetPointData().GetArray("RegionId")
    region = nps.vtk_to_numpy(arr).astype(np.int64)
    return region if len(region) == len(tris) else region[tris[:, 0]]


def _settle(poly, parent, siblings, gap_mm, rounds: int = 4):
    """Alternate the gap repair and the unfolding until the surface is clean (or rounds run out).

    Returns (surface, clean): clean when no fold and no crossing is left.
    """
    from .surface_checks import intersecting_pairs, self_intersecting_pairs
    for _ in range(rounds):
        if parent is not None:
            poly, _ = keep_inside(poly, parent, gap_mm)
        for other in siblings:
            poly, _ = keep_apart(poly, other, gap_mm)
        poly = untangle(poly)
        folds = len(self_intersecting_pairs(poly)[0])
        crossings = 0
        for other, inside in ([(parent, True)] if parent is not None else []) + [(o, False) for o in siblings]:
            i, _ = intersecting_pairs(poly, other)
            if len(i):
                crossings += len(i)
                poly = _pull_off(poly, other, np.unique(i), gap_mm, inside)
        if folds == 0 and crossings == 0:
            return poly, True
    return poly, False


def _pull_off(poly, other, cells, gap_mm, inside):
    """Move the vertices of the given triangles (that cross *other*) to the right side of it.

    An edge of *other* can pierce a thin part between our vertices without any vertex being
    on the wrong side; the crossing triangles move as a whole, 1.5 gaps past the surface.
    """
    pts, tris = polydata_arrays(poly)
    pts = pts.copy()
    idx = np.unique(tris[cells].ravel())
    d, g = _signed_distance_to(pts[idx], other)
    goal = 1.5 * gap_mm
    if inside:
        step = np.maximum(d + goal, goal)
        pts[idx] -= step[:, None] * g
    else:
        step = np.maximum(goal - d, goal)
        pts[idx] += step[:, None] * g
    return polydata_from_arrays(pts, tris)


def restore_volume(poly: vtk.vtkPolyData, volume_mm3: float, parent: Optional[vtk.vtkPolyData],
                   siblings: Sequence[vtk.vtkPolyData], gap_mm: float, iterations: int = 2) -> vtk.vtkPolyData:
    """Move the free vertices along their normals so the surface encloses *volume_mm3*.

    Windowed-sinc smoothing and the gap repair take a little volume from thin parts; the
    vertices farther than three gaps from the parent and the siblings move by the uniform
    offset ``dV / free area`` (first order), the others stay where the gap holds them.
    """
    if abs(signed_volume_mm3(poly) - volume_mm3) <= 1e-3 * volume_mm3:
        return poly                    # already there: the same object, nothing to settle
    pts, tris = polydata_arrays(poly)
    pts = pts.copy()
    free = np.ones(len(pts), dtype=bool)
    for other in ([parent] if parent is not None else []) + list(siblings):
        idx, _, _ = near_distances(pts, other, 3 * gap_mm + 0.5)
        free[idx] = False
    if not free.any():
        return poly
    for _ in range(iterations):
        cur = polydata_from_arrays(pts, tris)
        vol = signed_volume_mm3(cur)
        if abs(vol - volume_mm3) <= 1e-3 * volume_mm3:
            break
        normals = nps.vtk_to_numpy(with_normals(cur).GetPointData().GetNormals()).astype(np.float64)
        area = surface_area_mm2(cur) * free.mean()
        c = float(np.clip((volume_mm3 - vol) / max(area, 1e-9), -gap_mm, gap_mm))
        pts[free] += c * normals[free]
    return polydata_from_arrays(pts, tris)


def untangle(poly: vtk.vtkPolyData, rounds: int = 6, iterations: int = 10) -> vtk.vtkPolyData:
    """Relax the neighbourhoods of self-intersecting triangles (local Laplacian smoothing).

    Folds left by smoothing in thin places are a few triangles wide; smoothing their vertices
    and three rings around them unfolds them without moving the rest of the surface.
    """
    from .surface_checks import self_intersecting_pairs
    pts, tris = polydata_arrays(poly)
    pts = pts.copy()
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    deg = np.bincount(edges[:, 0], minlength=len(pts)).astype(float)
    for _ in range(rounds):
        i, j = self_intersecting_pairs(polydata_from_arrays(pts, tris))
        if len(i) == 0:
            break
        active = np.zeros(len(pts), dtype=bool)
        active[tris[np.concatenate([i, j])].ravel()] = True
        for _ in range(3):                       # grow by three rings
            active[edges[active[edges[:, 0]], 1]] = True
        for _ in range(iterations):
            mean = np.zeros_like(pts)
            np.add.at(mean, edges[:, 0], pts[edges[:, 1]])
            mean /= np.maximum(deg, 1)[:, None]
            pts[active] += 0.5 * (mean[active] - pts[active])
    return polydata_from_arrays(pts, tris)


def extract_surfaces(labels: sitk.Image, *, gap_mm: float = 0.2, target_edge_mm: float = 2.0,
                     smoothing_mm: Optional[float] = None, smoothing_iterations: int = 15,
                     include_vessels: bool = False,
                     progress: Optional[Progress] = None) -> Dict[str, vtk.vtkPolyData]:
    """Closed, nested, non-touching surfaces of the compartments of a label map.

    Parameters
    ----------
    labels : label map (values of DESIGN.md), any grid and orientation.
    gap_mm : minimum distance kept between nested surfaces and between siblings (mm).
    target_edge_mm : edge length the surfaces are decimated to (mm).
    smoothing_mm : Gaussian scale of the implicit fields (mm); default 0.4 voxel (largest
        spacing); the windowed sinc removes the rest of the staircase.
    smoothing_iterations : windowed-sinc iterations before decimation.
    include_vessels : also return stand-alone "arteries" / "veins" surfaces when labelled.
    progress : progress reporter.

    Returns
    -------
    dict name -> vtkPolyData (triangles, LPS physical mm, outward orientation, point normals),
    names from :mod:`BrainMeshLib.labels`, ordered from the outside in. Each surface encloses
    its own label and every label nested in it (see :data:`SURFACE_TREE`). Field data
    ``SmoothingVolumeChange`` records the relative volume change of the smoothing.
    """
    progress = progress or silent()
    arr = sitk.GetArrayFromImage(labels).astype(np.uint8)
    spacing_zyx = np.asarray(labels.GetSpacing(), dtype=float)[::-1]
    if smoothing_mm is None:
        smoothing_mm = 0.4 * float(spacing_zyx.max())
    pad = _PAD + int(math.ceil(3 * smoothing_mm / spacing_zyx.min()))
    present = [int(v) for v in np.unique(arr) if v]
    tissue = tissue_map(arr, spacing_zyx)
    tree = surface_label_sets(np.unique(tissue))
    # padded grid: every surface closes even when a compartment touches the image border
    tissue = np.pad(tissue, pad)
    offset0 = -pad
    fields: Dict[str, Tuple[np.ndarray, Tuple[slice, ...]]] = {}
    volumes: Dict[str, float] = {}
    raw_fields: Dict[str, Tuple[np.ndarray, Tuple[slice, ...]]] = {}
    out: Dict[str, vtk.vtkPolyData] = {}
    margin = 0.05   # mm of headroom for interpolation; the mesh repair does the rest
    names = list(tree)
    n_steps = len(names) + 1
    for name in names:
        mask = clean_mask(np.isin(tissue, tree[name]["union"]), spacing_zyx)
        if not mask.any():
            continue
        box = _bbox(mask, pad)
        phi = implicit_field(mask[box], spacing_zyx, smoothing_mm)
        offset = np.array([b.start for b in box]) + offset0
        raw_fields[name] = (phi, box)
        # the label volume (before specks are dropped) is what the surface must enclose
        volumes[name] = float(np.isin(tissue, tree[name]["union"]).sum()) * float(np.prod(spacing_zyx))
    # enforce nesting and separation in the implicit fields, top-down; the level of each
    # field is shifted so that the surface still encloses the label volume (what the gap
    # takes where two surfaces touch is given back where they do not)
    for i, name in enumerate(names):
        if name not in raw_fields:
            continue
        raw, box = raw_fields[name]
        parent = tree[name]["parent"]
        siblings = [s for s in names if s != name and s in raw_fields and parent is not None
                    and tree[s]["parent"] == parent]
        offset = np.array([b.start for b in box]) + offset0

        def nested(shift, raw=raw, box=box, parent=parent, siblings=siblings):
            phi = raw - shift
            if parent in fields:
                pphi, pbox = fields[parent]
                phi = np.maximum(phi, _crop(pphi, pbox, box, fill=np.inf) + (gap_mm + margin))
            for s in siblings:
                sphi, sbox = raw_fields[s]
                other = _crop(sphi, sbox, box, fill=np.inf)
                phi = np.maximum(phi, 0.5 * (phi - other + gap_mm + 2 * margin))
            return phi

        fields[name] = (calibrate_volume(nested, volumes[name], spacing_zyx, offset, labels,
                                         target_edge_mm), box)
    min_volume_mm3 = 8.0 * float(np.prod(spacing_zyx))
    for i, name in enumerate(names):
        if name not in fields:
            continue
        progress(i / n_steps, f"surface {name}")
        phi, box = fields[name]
        offset = np.array([b.start for b in box]) + offset0
        poly, dv = _surface_from_field(phi, spacing_zyx, offset, labels, target_edge_mm,
                                       smoothing_iterations)
        poly = drop_small_components(poly, min_volume_mm3)
        if poly.GetNumberOfPolys() == 0:
            continue
        parent = tree[name]["parent"]
        if parent in out:
            poly = _drop_outside(poly, out[parent])
        if poly.GetNumberOfPolys() == 0:
            continue
        # the few vertices that smoothing moved too close are pushed back, the volume given
        # back to the free vertices, and the folds this may leave relaxed
        siblings = [out[s] for s in out if parent is not None and tree[s]["parent"] == parent]
        poly, clean = _settle(poly, out.get(parent), siblings, gap_mm)
        restored = restore_volume(poly, volumes[name], out.get(parent), siblings, gap_mm)
        if restored is not poly or not clean:
            poly, _ = _settle(restored, out.get(parent), siblings, gap_mm)
        poly = with_normals(poly)
        _tag(poly, "SmoothingVolumeChange", dv)
        out[name] = poly
    # a last pass over the whole set: crossings and gaps that settling one surface at a time
    # left (a later sibling, a fold near the parent) are pushed apart before anyone meshes them
    from .surface_checks import repair_surfaces
    repaired, notes = repair_surfaces(out, gap_mm=gap_mm, min_volume_mm3=0.0)
    for name, poly in repaired.items():
        if poly is not out[name]:
            fixed = with_normals(poly)
            fixed.GetFieldData().ShallowCopy(out[name].GetFieldData())
            out[name] = fixed
    for note in notes:
        progress(0.99, f"repaired: {note}")
    if include_vessels:
        for value, name in ((L.ARTERIES, "arteries"), (L.VEINS, "veins")):
            if value in present:
                mask = clean_mask(np.pad(arr == value, pad), spacing_zyx, min_part_mm3=1.0)
                box = _bbox(mask, pad)
                phi = implicit_field(mask[box], spacing_zyx, smoothing_mm)
                offset = np.array([b.start for b in box]) + offset0
                poly, dv = _surface_from_field(phi, spacing_zyx, offset, labels,
                                               min(target_edge_mm, 2 * float(spacing_zyx.min())),
                                               smoothing_iterations)
                if poly.GetNumberOfPolys():
                    poly = with_normals(poly)
                    _tag(poly, "SmoothingVolumeChange", dv)
                    out[name] = poly
    progress(1.0, f"{len(out)} surfaces")
    return out


def calibrate_volume(field_at, volume_mm3: float, spacing_zyx, offset, image,
                     contour_spacing_mm: float, tolerance: float = 0.004,
                     iterations: int = 4) -> np.ndarray:
    """The field ``field_at(shift)`` whose surface encloses the label's voxel volume.

    Smoothing and marching cubes lose volume on thin parts (a one-voxel sheet of white
    matter, a slit ventricle), and the gap takes some where surfaces touch; lowering the
    level by ``shift = dV / area`` (first order, repeated) restores the voxel volume within
    *tolerance* (relative). *field_at* maps a level shift (mm) to the field.
    """
    shift = 0.0
    limit = float(np.max(spacing_zyx))
    for _ in range(iterations):
        phi = field_at(shift)
        poly = _contour(phi, spacing_zyx, offset, image, contour_spacing_mm)
        if poly.GetNumberOfPoints() == 0:
            return phi
        poly = clean_triangles(poly)
        vol = abs(signed_volume_mm3(poly))
        if abs(vol - volume_mm3) <= tolerance * volume_mm3:
            return phi
        shift = float(np.clip(shift - (vol - volume_mm3) / max(surface_area_mm2(poly), 1e-9),
                              -limit, limit))
    return field_at(shift)


def _crop(field: np.ndarray, box: Tuple[slice, ...], target: Tuple[slice, ...], fill: float) -> np.ndarray:
    """*field* (defined on *box* of the padded grid) sampled on *target*; *fill* outside box."""
    shape = tuple(t.stop - t.start for t in target)
    out = np.full(shape, fill, dtype=np.float32)
    src, dst = [], []
    for b, t in zip(box, target):
        lo, hi = max(b.start, t.start), min(b.stop, t.stop)
        if hi <= lo:
            return out
        src.append(slice(lo - b.start, hi - b.start))
        dst.append(slice(lo - t.start, hi - t.start))
    out[tuple(dst)] = field[tuple(src)]
    return out


def _tag(poly: vtk.vtkPolyData, name: str, value: float) -> None:
    arr = vtk.vtkDoubleArray()
    arr.SetName(name)
    arr.InsertNextValue(float(value))
    fd = poly.GetFieldData()
    if fd.GetArray(name) is not None:
        fd.RemoveArray(name)
    fd.AddArray(arr)
