"""Compartment surfaces from a label map: closed, manifold, nested, with a minimum gap.

Each compartment is bounded by the surface of a *union* of labels: the scalp surface encloses
the whole head, the skull surface everything inside the scalp, the CSF surface (inner skull)
the intracranial space, the grey-matter (pial) surface the brain, the white-matter surface the
white matter with the ventricles, and each ventricle its own cavity. These unions are nested,
so their surfaces are made clean by construction, not by repair:

1. every union becomes a smooth implicit field (a signed distance in mm, Gaussian-smoothed),
   sampled on ONE contouring grid for all surfaces (the label grid when its spacing is 0.75-1
   target edge, else that range's nearest end: finer than coarse labels, so that a cortex
   thinner than a voxel keeps its volume; never coarser than labels of about the target
   edge, which would round off thin sulci and gyral blades); on that grid each child field is raised
   to stay a field gap inside its parent (``phi_child >= phi_parent + gap``) and siblings'
   fields sum to at least the gap, and each level is shifted to enclose the label volume;
2. marching tetrahedra (:func:`marching_tetrahedra`) extracts the exact zero set of each
   field's piecewise-linear interpolant: closed, manifold, free of self-intersections, and
   disjoint from the others, a field gap apart (the interpolant of the difference of two
   fields is the difference of their interpolants);
3. windowed-sinc smoothing and a tangential relaxation move the vertices; an exact check of
   the whole set (self-intersections, crossings, vertex-to-surface gaps) puts back to their
   raw position the vertices around every problem, until none is left
   (:func:`settle_to_exact`: it ends, at worst on the raw surfaces, which pass);
4. isotropic remeshing (MeshLib: split, collapse, flip; then tangential relaxation back onto
   the surface; a vertex that the relaxation moves across a thin sheet goes back) makes
   near-equilateral triangles of about the target edge, which TetGen
   needs (it keeps every surface vertex and cannot refine around a short edge or a small
   angle); where a sheet is thin, and near every problem the exact check finds, faces are
   remeshed at half the edge, then kept as they came (:func:`remesh_to_exact`);
5. the triangles still holding an angle under 20 degrees or an edge under half the target
   are mended in place (edge flips, short-edge collapses, tangential vertex moves), patch
   by patch, each patch kept only where the exact checks pass
   (:func:`BrainMeshLib.surfaces.polish.polish_to_exact`; a large patch is cut along 8 mm
   cubes, and a second pass on cubes shifted by half mends the cube borders): a face angle
   under 14.5 degrees forces a tetrahedron of radius-edge ratio over 2 on each side of the
   face, and a short surface edge beside long ones makes such tetrahedra too.

Before contouring on a grid coarser than the labels, white-matter blades thinner than 4/3
of its step (one voxel of 1 mm labels on a 1.5 mm grid) are thickened where they stay clear
of the pial surface
(:func:`thicken_thin_parts`): a part thinner than the grid falls between its nodes and comes
out as slivers.

:mod:`BrainMeshLib.surfaces.checks` verifies the result with the same exact checks.

References
----------
Hsu C-W, Fiala J, Yu D et al. Medical image processing for fully integrated subject specific
whole brain mesh generation. Technologies 2015;3(2):126-141. doi:10.3390/technologies3020126
Taubin G, Zhang T, Golub G. Optimal surface smoothing as filter design. ECCV 1996.
doi:10.1007/BFb0015544
Schroeder W, Maynard R, Geveci B. Flexible isosurfaces: simplifying and displaying scalar
topology using the contour tree (flying edges). IEEE LDAV 2015. doi:10.1109/LDAV.2015.7348069
Botsch M, Kobbelt L. A remeshing approach to multiresolution modeling. Eurographics SGP 2004.
doi:10.1145/1057432.1057457
Doi A, Koide A. An efficient method of triangulating equi-valued surfaces by using
tetrahedral cells. IEICE Trans Inf Syst 1991;E74-D(1):214-224.
"""

import math
import threading
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import SimpleITK as sitk
import vtk
from scipy import ndimage as ndi
from vtk.util import numpy_support as nps

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.masks import bounding_box
from BrainMeshLib.core.parallel import Background, map_items
from BrainMeshLib.core.progress import Progress, silent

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

#: surfaces whose thin parts are thickened (:func:`thicken_thin_parts`): the gyral blades of
#: white matter, a voxel thin on 1 mm labels, come out of a 1.5 mm contouring grid as
#: slivers (thickening the slit ventricles too moved their surfaces 0.36 -> 0.54 mm from the
#: truth on the 1 mm phantom, and their triangles were fine without)
THICKENED = ("white_matter",)
#: children that share the field gap with their parent where their wall runs along the parent's
#: (the ventricles against the deep grey matter: the white-matter surface runs along their
#: wall there, and the nesting kept them the whole gap inside it, their calibration giving the
#: volume back elsewhere; 1 mm phantom, mean distance to the truth: lateral ventricles 0.52 ->
#: 0.31 mm, third 0.38 -> 0.30; sharing at every level moved no other surface nearer)
SHARE_GAP_WITH_PARENT = ("lateral_ventricles", "third_ventricle", "fourth_ventricle")
#: how far (mm, in the parent's raw field) a thickened part stays inside its parent's surface:
#: a thickened blade near the pial surface makes the grey-matter triangles there finer and its
#: mends fail (stroke head, bad tetrahedra: 1371 unthickened, 2213 thickened with no clearance,
#: 1636 with 1 mm, 1020 with 2 mm; with the cube patches of the polish, 775 unthickened)
THICKENING_CLEARANCE_MM = 2.0
#: the thinnest part of a :data:`THICKENED` compartment, in target edges: a part thinner than
#: about 1.3 contouring steps can fall between the grid's nodes (1 mm phantom on a 1.5 mm grid:
#: 1.5 mm thickness left 261 triangles under 14.5 degrees on the white matter, 2 mm 43, none
#: 368). One target edge is 4/3 of the 1.5 mm grid's step and 8/7 of the 1.75 mm grid that 1 mm
#: labels now get (:func:`contour_spacing_for`): at 1.75 mm, thickening to 2 mm kept the white
#: matter 0.41 mm from the truth and 99.96 % of the tetrahedra within both bounds, thickening
#: to 4/3 steps (2.33 mm) put it 0.46 mm away
MIN_THICKNESS_EDGES = 1.0
#: contouring step (in target edges) of labels finer than 0.75 target edge. 1 mm phantom, target
#: 2 mm, labels to tetrahedra (two runs each, this machine): 1.5 mm grid 42-45 s, white matter
#: 0.38 mm and grey matter 0.32 mm from the truth, 99.92 % of 1.73 M tetrahedra within both
#: bounds, CSF volume -1.9 %; 1.75 mm grid 38.5-39.3 s, 0.41 and 0.35 mm, 99.96 % of 1.68 M,
#: CSF +0.3 %; 2 mm grid 42-46 s (more mends), 0.44 and 0.37 mm, 99.92 %
FINE_LABELS_CONTOUR_EDGES = 0.875

#: times the remeshing mends a surface where its problems are (:func:`_mend_locally`) before
#: it remeshes the whole surface again, finer there
MAX_LOCAL_MENDS = 2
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


def thicken_thin_parts(phi: np.ndarray, spacing_zyx: Sequence[float], half_mm: float) -> np.ndarray:
    """The field with every part thinner than ``2 * half_mm`` (mm) thickened to that.

    ``depth`` is the largest depth inside (-phi, mm) within ``2 * half_mm`` plus a voxel of
    each point (a grey dilation over a box): below *half_mm* the point is in or next to a
    thin part (a one-voxel blade of white matter, a slit ventricle), and the field is lowered
    there by the missing depth, so that the part becomes ``2 * half_mm`` thick. Parts as deep
    as *half_mm* and their surroundings keep their field; far from every part the field is
    lowered by *half_mm* (it stays positive there). A contouring grid coarser than a part
    cuts it into slivers and holes (on the 1 mm phantom, contoured at 1.5 mm, 7 % of the
    white-matter surface lay on blades under 0.5 mm thick: 96 % of its triangles under 14.5
    degrees and 75 % of its edges under 0.5 mm were there).
    """
    if half_mm <= 0:
        return phi
    spacing_zyx = np.asarray(spacing_zyx, dtype=float)
    size = [2 * int(math.ceil((2 * half_mm + float(s)) / float(s))) + 1 for s in spacing_zyx]
    depth = ndi.maximum_filter(-phi, size=size, mode="nearest")
    return (phi - np.clip(half_mm - depth, 0.0, half_mm)).astype(np.float32)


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
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0), np.zeros((0, 3))
    imp = _geometry_cached(surface, "implicit", _implicit_distance)
    out = vtk.vtkDoubleArray()
    imp.FunctionValue(nps.numpy_to_vtk(np.ascontiguousarray(points), deep=True), out)
    d = nps.vtk_to_numpy(out).astype(np.float64)
    tree, normals = _geometry_cached(surface, "normals", _vertex_normals)
    _, nearest = tree.query(points, k=1)
    g = normals[nearest]
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    return d, g / np.where(norm > 0, norm, 1.0)


def _vertex_normals(surface: vtk.vtkPolyData):
    """(k-d tree of the vertices, their outward unit normals)."""
    from scipy.spatial import cKDTree
    normals = surface.GetPointData().GetNormals()
    if normals is None:
        normals = with_normals(surface).GetPointData().GetNormals()
    spts, _ = polydata_arrays(surface)
    return cKDTree(spts), nps.vtk_to_numpy(normals).astype(np.float64)


_GEOMETRY_CACHE: dict = {}
_TOPOLOGY_CACHE: dict = {}
_CACHE_LOCK = threading.Lock()        # the per-surface work runs in threads (parallel.py)


def fingerprint(*arrays: np.ndarray) -> tuple:
    """A key for the exact content of numpy arrays (shape, type and a 64-bit hash of the bytes):
    the caches of this stage are looked up many times on surfaces of a million values, where
    a cryptographic digest cost seconds per run."""
    out = []
    for a in arrays:
        a = np.ascontiguousarray(a)
        out.append((a.shape, a.dtype.str, hash(a.tobytes())))
    return tuple(out)


def _geometry_cached(surface: vtk.vtkPolyData, what: str, make):
    """``make(surface)``, kept by the surface geometry (the exact checks ask the same surfaces
    again and again)."""
    pts, tris = polydata_arrays(surface)
    return cached(_GEOMETRY_CACHE, (what, fingerprint(pts, tris)), lambda: make(surface), 48)


def cached(cache: dict, key, make, limit: int):
    """``cache[key]``, made by ``make()`` when missing (the cache is emptied past *limit*
    entries); safe from several threads (two may make the same entry: the same value)."""
    with _CACHE_LOCK:
        if key in cache:
            return cache[key]
    value = make()
    with _CACHE_LOCK:
        if len(cache) > limit:
            cache.clear()
        cache[key] = value
    return value


def cached_meshlib_mesh(points: np.ndarray, tris: np.ndarray):
    """The MeshLib mesh of a surface, kept by geometry, for searches only (not to be changed):
    the exact checks and the gap searches ask the same surfaces again and again."""
    return cached(_GEOMETRY_CACHE, ("meshlib", fingerprint(points, tris)),
                  lambda: meshlib_mesh(points, tris), 48)


def meshlib_mesh(points: np.ndarray, tris: np.ndarray):
    """A MeshLib mesh of a triangle surface (float32 points), the caller's own to change.

    Building MeshLib's half-edge topology takes 0.3 s for a million faces, and this stage asks
    for many meshes of one triangulation with moved vertices (each round of the exact checks,
    each relaxation step): the topology is built once per triangulation and copied (20 ms),
    and the points are set.
    """
    import meshlib.mrmeshnumpy as mn
    import meshlib.mrmeshpy as mr
    tris = np.ascontiguousarray(tris, dtype=np.int32)
    verts = np.ascontiguousarray(points, dtype=np.float32)
    key = fingerprint(tris) + ((len(verts),),)
    with _CACHE_LOCK:
        base = _TOPOLOGY_CACHE.get(key)
    if base is None:
        base = mn.meshFromFacesVerts(tris, verts)
        with _CACHE_LOCK:
            if len(_TOPOLOGY_CACHE) >= 8:
                _TOPOLOGY_CACHE.pop(next(iter(_TOPOLOGY_CACHE)))
            _TOPOLOGY_CACHE[key] = base
    if base.points.size() != len(verts):     # MeshLib added vertices (non-manifold input)
        return mn.meshFromFacesVerts(tris, verts)
    mesh = mr.Mesh(base)
    mesh.points.vec = mn.fromNumpyArray(verts)
    mesh.invalidateCaches()
    return mesh


def _implicit_distance(surface: vtk.vtkPolyData) -> vtk.vtkImplicitPolyDataDistance:
    copy = vtk.vtkPolyData()
    copy.DeepCopy(surface)              # the cached locator must not follow later edits
    imp = vtk.vtkImplicitPolyDataDistance()
    imp.SetInput(copy)
    return imp


def _centroid_trees(surface: vtk.vtkPolyData):
    """k-d trees of the triangle centroids (the 99 % smallest triangles, and the others),
    with their largest centroid-to-corner radius (mm)."""
    from scipy.spatial import cKDTree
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
    small_tree, big_tree, r_cut, r_big = _geometry_cached(surface, "centroids", _centroid_trees)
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
    from BrainMeshLib.surfaces.kernels import edge_neighbours, tangential_step
    neighbours = edge_neighbours(tris, len(pts))
    for _ in range(iterations):
        pts, _ = tangential_step(pts, tris, neighbours, step)
    return polydata_from_arrays(pts, tris)


def drop_small_components(poly: vtk.vtkPolyData, min_volume_mm3: float) -> vtk.vtkPolyData:
    """Remove closed pieces (specks, or tiny cavities) enclosing less than min_volume_mm3.

    The pieces are the connected components of the vertex graph (a compiled union-find,
    :func:`BrainMeshLib.surfaces.kernels.vertex_components`; VTK's connectivity filter took 1.3 s on
    the 0.8 M triangles of the 1 mm phantom's white matter)."""
    from BrainMeshLib.surfaces.kernels import vertex_components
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
    from BrainMeshLib.surfaces.kernels import kuhn_surface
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


def _coarse_steps(spacing_zyx, contour_spacing_mm: float) -> np.ndarray:
    """Label-grid index step of one contouring-grid step per axis (1 where they agree within 5 %).

    Above 1 the contouring grid is coarser than the labels, below 1 finer.
    """
    spacing_zyx = np.asarray(spacing_zyx, dtype=float)
    steps = float(contour_spacing_mm) / spacing_zyx
    steps[np.abs(steps - 1.0) <= 0.05] = 1.0
    return steps


def _to_contour_grid(phi: np.ndarray, box: Tuple[slice, ...], steps: np.ndarray):
    """A field of the (padded) label grid box sampled (trilinear) at the contour-grid nodes in it.

    The contour grid is one grid for all surfaces (node k at fine index k * step), so that
    every nesting inequality imposed on it holds on the grid the surfaces are extracted from.
    Returns (values, box in contour-grid indices).
    """
    if np.all(steps == 1):
        return phi, box
    lo = [int(math.ceil(b.start / s - 1e-9)) for b, s in zip(box, steps)]
    hi = [int(math.floor((b.stop - 1) / s + 1e-9)) + 1 for b, s in zip(box, steps)]
    axes = [k * s - b.start for k0, k1, s, b in zip(lo, hi, steps, box) for k in [np.arange(k0, k1)]]
    grid = np.meshgrid(*axes, indexing="ij")
    values = ndi.map_coordinates(phi, grid, order=1, mode="nearest").astype(np.float32)
    return values, tuple(slice(a, b) for a, b in zip(lo, hi))


def _tetra_surface(field: np.ndarray, cbox, steps, spacing_zyx, pad: int,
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


def _rings(tris: np.ndarray, mask: np.ndarray, rings: int) -> np.ndarray:
    """Grow a vertex mask by *rings* edge rings."""
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    for _ in range(rings):
        grow = mask.copy()
        grow[edges[mask[edges[:, 0]], 1]] = True
        mask = grow
    return mask


def _check_cost(faces: Dict[str, int]):
    """The cost of an exact-check item for :func:`map_items`: the faces of a surface (its
    self-check) or of both surfaces of a pair."""
    return lambda item: sum(faces[n] for n in item) if isinstance(item, tuple) else faces[item]


def _near_moves(points: Dict[str, np.ndarray], moved: Dict[str, np.ndarray]):
    """``near(n, m, radius)``: the vertex mask of surface n within *radius* (mm) of the moved
    vertices of surface m (*moved*: name -> vertex mask); answers are kept."""
    from scipy.spatial import cKDTree
    moves = {m: (cKDTree(points[m][c]), points[m][c].min(axis=0), points[m][c].max(axis=0))
             for m, c in moved.items() if c.any()}
    asked: dict = {}

    def near(n, m, radius):
        if (n, m, radius) not in asked:
            mask = asked[n, m, radius] = np.zeros(len(points[n]), dtype=bool)
            if m in moves:
                tree, lo, hi = moves[m]
                box = np.flatnonzero(((points[n] >= lo - radius) & (points[n] <= hi + radius)).all(axis=1))
                d, _ = tree.query(points[n][box], k=1, distance_upper_bound=radius)
                mask[box[np.isfinite(d)]] = True
        return asked[n, m, radius]
    return near


def settle_to_exact(raw: Dict[str, vtk.vtkPolyData], smooth: Dict[str, vtk.vtkPolyData],
                    pairs: Sequence[Tuple[str, str]], gap_mm: float, rings: int = 2,
                    max_rounds: int = 50, local: bool = True, progress: Optional[Progress] = None):
    """Keep the smoothing wherever the exact checks pass; elsewhere fall back to the raw level.

    *raw* surfaces (marching tetrahedra of nested fields) are clean by construction: closed,
    manifold, free of self-intersections, disjoint, a field gap apart. *smooth* ones have the
    same triangles with moved vertices. Each round checks the smoothed set exactly
    (self-intersections, crossings of every pair, vertex-to-surface gaps) and returns the
    vertices of every offending triangle pair and near point, with *rings* rings around them,
    to their raw position. A problem always involves a moved vertex (the raw set has none), so
    each round returns at least one more vertex, and the loop ends; in the worst case on the
    raw surfaces themselves. After the first round only the triangles near the vertices put
    back are searched again (*local*; False searches every surface whole each round: the
    same result, slower).

    Returns
    -------
    (surfaces, reverted): name -> surface, and name -> number of vertices put back.
    """
    from scipy.spatial import cKDTree
    from BrainMeshLib.surfaces.checks import intersecting_pairs, self_intersecting_pairs
    progress = progress or silent()

    def at(n):   # current points, float32-exact: the geometry checked is the one written
        return (arrays[n][0] + moved[n] * keep[n][:, None]).astype(np.float32).astype(np.float64)

    def longest_edge(p, t):
        return float(np.sqrt(max(float(np.einsum("ij,ij->i", d, d).max())
                                 for d in (p[t[:, k]] - p[t[:, (k + 1) % 3]] for k in range(3))))) if len(t) else 0.0

    def prepare(n):
        p, t = polydata_arrays(raw[n])
        q = polydata_arrays(smooth[n])[0]
        # how far a point of a triangle can be from its nearest vertex, at most (mm)
        return (p, t), q - p, max(longest_edge(p, t), longest_edge(q, t))

    prepared = map_items(prepare, list(raw), cost=lambda n: raw[n].GetNumberOfPolys())
    arrays = {n: prepared[n][0] for n in raw}
    moved = {n: prepared[n][1] for n in raw}
    reach = {n: prepared[n][2] for n in raw}
    del prepared
    keep = {n: np.ones(len(arrays[n][0]), dtype=bool) for n in raw}
    current = {n: polydata_from_arrays(at(n), arrays[n][1]) for n in raw}
    # after the first round only what moved is asked again: a crossing or a gap that is new
    # has a triangle with a vertex that moved, so the other triangle has its vertices within
    # two triangle spans of that vertex (a span: the longest edge, raw or smoothed, plus the
    # longest smoothing move, which bounds an edge between a raw and a smoothed vertex)
    span = max(reach.values(), default=0.0) + max(
        (float(np.linalg.norm(m, axis=1).max()) for m in moved.values() if len(m)), default=0.0)
    dirty = set(raw)                        # surfaces whose geometry changed since last check
    changed: Optional[Dict[str, np.ndarray]] = None     # vertices moved last round (None: all)
    clean_pairs: set = set()
    for rnd in range(max_rounds):
        bad = {n: np.zeros(len(arrays[n][0]), dtype=bool) for n in raw}
        checked = [n for n in raw if n in dirty and keep[n].any()]
        asked = [(a, b) for a, b in pairs
                 if not ((a, b) in clean_pairs and a not in dirty and b not in dirty)
                 and (keep[a].any() or keep[b].any())]
        zone: Dict[Tuple[str, str], Optional[np.ndarray]] = {}      # (surface, near whose moves)
        if changed is not None and local:
            near_moves = _near_moves({n: at(n) for n in raw}, changed)
            radius = 2 * span + gap_mm          # (the gap: for the near vertices)
            for n in checked:
                zone[n, n] = near_moves(n, n, radius)
            for a, b in asked:
                if a in dirty or b in dirty:
                    for x, y in ((a, b), (b, a)):
                        zone[x, y] = near_moves(x, x, radius) | near_moves(x, y, radius)

        def faces(n, mask):
            return None if mask is None else mask[arrays[n][1]].any(axis=1)

        def check(item):
            if not isinstance(item, tuple):
                return self_intersecting_pairs(current[item], region=faces(item, zone.get((item, item))))
            a, b = item
            za, zb = zone.get((a, b)), zone.get((b, a))
            near = [near_vertices(current[x], current[y], gap_mm * (1 + 1e-3), probe=z)   # float32: a margin
                    for (x, y), z in (((a, b), za), ((b, a), zb))]
            return intersecting_pairs(current[a], current[b], faces(a, za), faces(b, zb)), near

        found_all = map_items(check, checked + asked,
                              cost=_check_cost({n: len(arrays[n][1]) for n in raw}))
        for n in checked:
            i, j = found_all[n]
            if len(i):
                bad[n][arrays[n][1][np.concatenate([i, j])].ravel()] = True
        for a, b in asked:
            (i, j), near_ab = found_all[(a, b)]
            if len(i):
                bad[a][arrays[a][1][i].ravel()] = True
                bad[b][arrays[b][1][j].ravel()] = True
            found = len(i) > 0
            for (x, y), idx in zip(((a, b), (b, a)), near_ab):
                if len(idx):
                    found = True
                    bad[x][idx] = True
                    near = cKDTree(at(y)).query_ball_point(at(x)[idx], gap_mm + reach[y])
                    bad[y][np.unique(np.concatenate([np.asarray(v, dtype=np.int64) for v in near]))] = True
            if not found:
                clean_pairs.add((a, b))
        dirty = set()
        changed = {}
        for n in raw:
            hit = bad[n] & keep[n]
            if hit.any():
                grown = _rings(arrays[n][1], hit, rings)
                changed[n] = grown & keep[n]
                keep[n] &= ~grown
                dirty.add(n)
                current[n] = polydata_from_arrays(at(n), arrays[n][1])
        if not dirty:
            break
        for n in dirty:
            clean_pairs = {p for p in clean_pairs if n not in p}
        progress(min(rnd / 10, 0.99), "kept clean: " + ", ".join(
            f"{n} {int((~keep[n]).sum())} vertices raw" for n in sorted(dirty)))
    reverted = {n: int((~keep[n]).sum()) for n in raw}
    return current, reverted


def _meshlib_remesh(points: np.ndarray, tris: np.ndarray, region: np.ndarray,
                    target_edge_mm: float) -> Tuple[np.ndarray, np.ndarray]:
    """MeshLib isotropic remeshing (split, collapse, flip) of the faces in *region* only."""
    import meshlib.mrmeshnumpy as mn
    import meshlib.mrmeshpy as mr
    mesh = meshlib_mesh(points, tris)
    s = mr.RemeshSettings()
    s.targetEdgeLen = float(target_edge_mm)
    s.projectOnOriginalMesh = True
    s.maxAngleChangeAfterFlip = 0.3       # radians of fold an edge flip may cause
    s.frozenBoundary = False              # (True hangs with a region in meshlib 3.1)
    s.maxBdShift = 0.05 * float(target_edge_mm)
    s.finalRelaxIters = 0
    s.packMesh = True
    if not region.all():
        s.region = mn.faceBitSetFromBools(np.ascontiguousarray(region, dtype=bool))
    mr.remesh(mesh, s)
    return (mn.getNumpyVerts(mesh).astype(np.float64),
            mn.getNumpyFaces(mesh.topology).astype(np.int64))


def _kept_vertices(points: np.ndarray, tris: np.ndarray, kept_faces: np.ndarray,
                   out_points: np.ndarray) -> np.ndarray:
    """Index of the input vertex (of a kept face) each output vertex sits on (the same float32
    coordinates), or -1."""
    kept = np.unique(tris[kept_faces].ravel())
    out = np.full(len(out_points), -1, dtype=np.int64)
    if len(kept) == 0 or len(out_points) == 0:
        return out

    def keys(p):                       # one 12-byte key per float32 point
        p = np.asarray(p, dtype=np.float32) + np.float32(0.0)     # -0.0 becomes 0.0
        return np.ascontiguousarray(p).view("V12").ravel()

    k_in = keys(points[kept])
    order = np.argsort(k_in, kind="stable")
    k_sorted = k_in[order]
    k_out = keys(out_points)
    at = np.clip(np.searchsorted(k_sorted, k_out), 0, len(k_sorted) - 1)
    hit = k_sorted[at] == k_out
    out[hit] = kept[order[at[hit]]]
    return out


def _remesh(points: np.ndarray, tris: np.ndarray, level: np.ndarray, target_edge_mm: float,
            relax_iterations: int = 5, reference=None, centroids=None) -> Tuple[np.ndarray, np.ndarray]:
    """Isotropic remeshing of a surface, face by face at the level asked, then relaxation.

    *level* per input face: 0 remesh to *target_edge_mm*, 1 to half of it (where a coarse
    triangle would cut a thin part or come near another surface), 2 keep as it is. MeshLib
    splits edges longer than the target (new vertices projected onto the input), collapses
    shorter ones and flips edges toward Delaunay triangles; then the free vertices move toward
    their neighbours' centroid in the tangent plane and back onto the input surface along
    their normal (Botsch and Kobbelt's isotropic remeshing): near-equilateral triangles
    without moving the surface. Faces of level 2 and their vertices are those of the input.
    *reference*: the input as a MeshLib mesh, and *centroids*: a k-d tree of the input's
    triangle centroids, when the caller has them already.
    """
    pts, out_tris = _meshlib_remesh(points, tris, level == 0, target_edge_mm)
    if (level == 1).any():
        src = _kept_vertices(points, tris, level > 0, pts)
        fine = {tuple(f) for f in np.sort(tris[level == 1], axis=1).tolist()}
        mapped = src[out_tris]
        cand = (mapped >= 0).all(axis=1)
        region = np.zeros(len(out_tris), dtype=bool)
        region[cand] = [tuple(f) in fine for f in np.sort(mapped[cand], axis=1).tolist()]
        if region.any():
            pts, out_tris = _meshlib_remesh(pts, out_tris, region, 0.5 * target_edge_mm)
    fixed = np.zeros(len(pts), dtype=bool)
    if (level == 2).any():
        fixed = _kept_vertices(points, tris, level == 2, pts) >= 0
    if centroids is None:
        from scipy.spatial import cKDTree
        centroids = cKDTree(points[tris].mean(axis=1))
    _, nearest = centroids.query(pts, k=1)
    movable = ~fixed & (level[nearest] == 0)      # the volume shift stays away from tight places
    if relax_iterations:
        if reference is None:
            reference = meshlib_mesh(points, tris)
        pts = _relax_on_surface(pts, out_tris, fixed, reference, relax_iterations, target_edge_mm)
    # vertices on a curved surface put chords inside it: move the free ones out along their
    # normals by the mean sag, so that the remeshed surface encloses the input volume
    v_in = signed_volume_mm3(polydata_from_arrays(points, tris))
    for _ in range(2):
        a, b, c = pts[out_tris[:, 0]], pts[out_tris[:, 1]], pts[out_tris[:, 2]]
        fn = np.cross(b - a, c - a)
        free_face = movable[out_tris].any(axis=1)
        area = 0.5 * float(np.linalg.norm(fn[free_face], axis=1).sum())
        v_out = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)
        if area <= 0:
            break
        normals = _vertex_normals_of(pts, out_tris)
        shift = np.clip((v_in - v_out) / area, -0.1 * target_edge_mm, 0.1 * target_edge_mm)
        pts[movable] += shift * normals[movable]
    return pts, out_tris


def _mend_locally(pts: np.ndarray, tris: np.ndarray, where: np.ndarray, reference,
                  target_edge_mm: float, rings: int = 3,
                  relax_iterations: int = 5) -> Tuple[np.ndarray, np.ndarray]:
    """A remeshed surface remeshed again, at half the edge length, only around problem points.

    MeshLib's collapses and flips leave a few triangles folded over their neighbours where a
    surface bends tightly (on the 1 mm phantom: 2 pairs on the grey matter, 29 on the white
    matter), and the relaxation, which only moves vertices back, cannot undo them. Remeshing
    the whole surface again changes every triangle and folds others elsewhere; here only the
    faces with a vertex within half an edge of *where* (points, mm), and *rings* rings
    around them, are remeshed (MeshLib, region) and relaxed back onto *reference* (the
    surface remeshed), and every other vertex stays where it was.
    """
    from scipy.spatial import cKDTree
    hit = np.zeros(len(pts), dtype=bool)
    for near in cKDTree(pts).query_ball_point(np.asarray(where, dtype=float).reshape(-1, 3),
                                              0.5 * float(target_edge_mm)):
        hit[np.asarray(near, dtype=np.int64)] = True
    zone = _rings(tris, hit, rings)[tris].any(axis=1)
    if not zone.any():
        return pts, tris
    out_pts, out_tris = _meshlib_remesh(pts, tris, zone, 0.5 * float(target_edge_mm))
    fixed = _kept_vertices(pts, tris, ~zone, out_pts) >= 0
    if relax_iterations and not fixed.all():
        # the relaxation runs on the remeshed faces and one ring of kept ones around them
        free = _rings(out_tris, ~fixed, 1)
        faces = free[out_tris].any(axis=1)
        ids = np.unique(out_tris[faces])
        local = np.full(len(out_pts), -1, dtype=np.int64)
        local[ids] = np.arange(len(ids))
        out_pts = out_pts.copy()
        out_pts[ids] = _relax_on_surface(out_pts[ids], local[out_tris[faces]], fixed[ids],
                                         reference, relax_iterations, target_edge_mm)
    return out_pts, out_tris


def _relax_on_surface(pts: np.ndarray, tris: np.ndarray, fixed: np.ndarray,
                      reference, iterations: int, edge_mm: float,
                      step: float = 0.5) -> np.ndarray:
    """Tangential relaxation of the free vertices, each step projected back onto *reference*
    (a MeshLib mesh of the surface they came from); the crossings it makes are undone."""
    from BrainMeshLib.surfaces.kernels import edge_neighbours, tangential_step
    neighbours = edge_neighbours(tris, len(pts))
    free = ~fixed
    start = pts.copy()
    probe = meshlib_mesh(pts, tris)
    for it in range(iterations):
        pts, normals = tangential_step(pts, tris, neighbours, step, free)
        # back onto the input surface along the normal (exact signed distance)
        dist = _signed_distances(reference, pts, tris, limit_mm=0.5 * float(edge_mm), probe=probe)
        pts[free] -= dist[free, None] * normals[free]
    return _untangled(start, pts, tris)


def _untangled(before: np.ndarray, after: np.ndarray, tris: np.ndarray, rounds: int = 12) -> np.ndarray:
    """*after* with the vertices of its new self-intersections (and one ring) put back to *before*.

    A tangential move projected back onto a thin sheet can land on its other side; the
    triangles that then cross are found exactly and their vertices go back, round by round,
    until no crossing is left or no more vertices go back (crossings already in *before*
    stay for the caller to handle).
    """
    from BrainMeshLib.surfaces.checks import self_intersecting_pairs
    pts = after.copy()
    back = np.zeros(len(pts), dtype=bool)
    for _ in range(rounds):
        i, j = self_intersecting_pairs(polydata_from_arrays(pts.astype(np.float32).astype(np.float64), tris))
        if len(i) == 0:
            break
        hit = np.zeros(len(pts), dtype=bool)
        hit[tris[np.concatenate([i, j])].ravel()] = True
        grown = _rings(tris, hit, 1) | back
        if grown.sum() == back.sum():
            break
        back = grown
        pts[back] = before[back]
    return pts


def _signed_distances(reference, points: np.ndarray, tris: np.ndarray,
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
    import ctypes
    vec = scalars.vec
    n = int(vec.size())
    if n == 0 or vec.element_type_byte_size != 4:
        return np.asarray(vec, dtype=np.float64)
    return np.ctypeslib.as_array((ctypes.c_float * n).from_address(vec.data_pointer())).astype(np.float64)


def _vertex_normals_of(pts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle surface."""
    n = len(pts)
    a, b, c = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
    fn = np.cross(b - a, c - a)
    normals = np.stack([np.bincount(tris.ravel(), weights=np.repeat(fn[:, k], 3), minlength=n)
                        for k in range(3)], axis=1)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def _thin_faces(poly: vtk.vtkPolyData, target_edge_mm: float, inside=None) -> np.ndarray:
    """Faces where the surface is thinner, or folds closer to itself, than about a target edge.

    A vertex is thin when the point 0.75 target edge along its inward normal is outside the
    surface (a thin sheet: a gyral blade of white matter) or the point as far along the
    outward normal is inside it (a narrow fold: a sulcus); coarse triangles there would cut
    through the other side. These faces start at half the edge length. *inside* maps points
    (n, 3) mm to booleans (the surface's implicit field, :func:`_field_inside`); without it the
    exact signed distance to the surface decides.
    """
    pts, tris = polydata_arrays(poly)
    if len(tris) == 0:
        return np.zeros(0, dtype=bool)
    normals = _vertex_normals_of(pts, tris)
    h = 0.75 * float(target_edge_mm)
    if inside is not None:
        thin = ~inside(pts - h * normals) | inside(pts + h * normals)
        return thin[tris].any(axis=1)
    reference = meshlib_mesh(pts, tris)
    thin = np.zeros(len(pts), dtype=bool)
    for sign in (-1.0, 1.0):
        d = _signed_distances(reference, pts + sign * h * normals, tris, limit_mm=2 * h)
        thin |= (d > 0) if sign < 0 else (d < 0)
    return thin[tris].any(axis=1)


def _field_inside(field: np.ndarray, cbox, steps, spacing_zyx, pad: int, image: sitk.Image):
    """Points (n, 3) LPS mm -> inside (field < 0, trilinear) for a contour-grid field: the
    inverse of the index-to-physical map of :func:`_tetra_surface`; outside the box is outside."""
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


def _pair_problems(pa: vtk.vtkPolyData, pb: vtk.vtkPolyData, gap_mm: float) -> List[np.ndarray]:
    """Points where two surfaces cross or come closer than *gap_mm* (empty: the pair is clean)."""
    from BrainMeshLib.surfaces.checks import intersecting_pairs
    where = []
    i, j = intersecting_pairs(pa, pb)
    if len(i):
        xa, ta = polydata_arrays(pa)
        xb, tb = polydata_arrays(pb)
        where.append(np.concatenate([xa[ta[i]].reshape(-1, 3), xb[tb[j]].reshape(-1, 3)]))
    for x, y in ((pa, pb), (pb, pa)):
        px, _ = polydata_arrays(x)
        idx = near_vertices(x, y, gap_mm * (1 + 1e-3))   # float32 search: a margin
        if len(idx):
            where.append(px[idx])
    return where


def exact_problems(current: Dict[str, vtk.vtkPolyData], pairs: Sequence[Tuple[str, str]],
                   gap_mm: float, changed, self_check=None,
                   between: Optional[set] = None) -> Dict[str, List[np.ndarray]]:
    """Points (mm) of every problem the exact checks find, per surface: the triangles that
    cross in each *changed* surface (or each of *self_check*, when given), and, for every pair
    with a changed member, the triangles that cross the other surface and the vertices closer
    to it than *gap_mm* (a pair's points go to both). Surfaces not changed since they passed
    are not checked again, nor pairs of two of them. *between*: a set that receives the names
    of the surfaces with a problem with another surface."""
    from BrainMeshLib.surfaces.checks import self_intersecting_pairs
    problems: Dict[str, List[np.ndarray]] = {n: [] for n in current}
    checked = [n for n in current if n in (changed if self_check is None else self_check)]
    asked = [pair for pair in pairs if pair[0] in changed or pair[1] in changed]

    def check(item):
        if isinstance(item, tuple):
            return _pair_problems(current[item[0]], current[item[1]], gap_mm)
        i, j = self_intersecting_pairs(current[item])
        if not len(i):
            return []
        p, t = polydata_arrays(current[item])
        return [p[t[np.concatenate([i, j])].ravel()]]

    found = map_items(check, checked + asked,
                      cost=_check_cost({n: current[n].GetNumberOfPolys() for n in current}))
    for n in checked:
        problems[n].extend(found[n])
    for a, b in asked:
        where = found[(a, b)]
        problems[a].extend(where)
        problems[b].extend(where)
        if where and between is not None:
            between.update((a, b))
    return problems


def remesh_to_exact(surfaces: Dict[str, vtk.vtkPolyData], pairs: Sequence[Tuple[str, str]],
                    gap_mm: float, target_edge_mm: float, max_rounds: int = 8,
                    inside: Optional[Dict[str, object]] = None,
                    progress: Optional[Progress] = None):
    """Remesh clean surfaces into near-equilateral triangles and keep them clean.

    Each round remeshes every surface (:func:`_remesh`), then checks the set exactly
    (self-intersections, crossings, vertex-to-surface gaps). A surface with problems is first
    mended where they are when they are folds of its own (:func:`_mend_locally`, up to
    :data:`MAX_LOCAL_MENDS` times: the rest of it stays as it was; a gap or crossing with
    another surface is not mended so; each mend is wider and finer than the last); then the
    input faces within a target edge of each problem
    go one level finer for the next round: remeshed at half the edge length, then kept as
    they came. A changed triangle always has a vertex in a remeshed face, so every problem
    changes some level; after *max_rounds*, the surfaces still
    failing are given back as they came (clean input), and with them every surface that
    then fails against one of them (the inputs are clean together). *inside*: name -> the
    surface's implicit field as a points -> inside function (:func:`_field_inside`), to find
    the thin parts faster (default: exact distances to the surface).

    Returns
    -------
    (surfaces, kept): name -> surface, and name -> fraction of its input faces kept as they
    came.
    """
    from scipy.spatial import cKDTree
    progress = progress or silent()
    arrays = {n: polydata_arrays(p) for n, p in surfaces.items()}
    inside = inside or {}
    faces = {n: len(t) for n, (_, t) in arrays.items()}
    prepared = map_items(lambda n: (
        cKDTree(arrays[n][0][arrays[n][1]].mean(axis=1)),
        _thin_faces(surfaces[n], target_edge_mm, inside.get(n)).astype(np.int8),
        meshlib_mesh(*arrays[n])), list(arrays), cost=faces.get)
    centroids = {n: prepared[n][0] for n in arrays}
    level = {n: prepared[n][1] for n in arrays}
    meshes = {n: prepared[n][2] for n in arrays}
    del prepared
    # where two surfaces are pressed together (a field gap apart) a coarse chord would cross
    # the gap: half the edge there from the start
    press_mm = gap_mm + 0.3 * target_edge_mm

    def pressed(xy):             # faces of x with a vertex within reach of y
        x, y = xy
        p, t = arrays[x]
        d = np.abs(_signed_distances(meshes[y], p, t, limit_mm=2 * press_mm))
        return (d < press_mm)[t].any(axis=1)

    directed = [xy for a, b in pairs for xy in ((a, b), (b, a))]
    for (x, _), close in map_items(pressed, directed, cost=lambda xy: faces[xy[0]]).items():
        level[x][close] = np.maximum(level[x][close], 1)
    current: Dict[str, vtk.vtkPolyData] = {}
    dirty = set(arrays)
    mend: Dict[str, np.ndarray] = {}         # name -> problem points to mend locally
    mended = {n: 0 for n in arrays}          # local mends since the last whole remeshing
    seen: Dict[str, List[np.ndarray]] = {n: [] for n in arrays}    # problems since then
    wholes = {n: 0 for n in arrays}          # whole remeshings after the first
    spent: set = set()                       # out of rounds
    for _ in range(max_rounds * (1 + MAX_LOCAL_MENDS)):
        def remeshed(n):
            if n in mend:
                # each mend wider and finer than the last: a fold at a tight bend of the 1 mm
                # phantom's white matter came back twice at half the edge, not at a quarter
                return _mend_locally(*polydata_arrays(current[n]), mend[n], meshes[n],
                                     target_edge_mm / mended[n], rings=1 + 2 * mended[n])
            return _remesh(*arrays[n], level[n], target_edge_mm, reference=meshes[n],
                           centroids=centroids[n])

        work = [n for n in dirty if n in mend or not (level[n] == 2).all()]
        # in child processes: MeshLib holds the interpreter lock through a remeshing
        for n, (q, f) in map_items(remeshed, work, cost=lambda n: len(arrays[n][1]),
                                   processes=True).items():
            # float32-exact: the geometry checked is the one written
            current[n] = polydata_from_arrays(q.astype(np.float32).astype(np.float64), f)
            if mend.pop(n, None) is None:
                mended[n] = 0
                seen[n] = []
        for n in dirty - set(work):         # given back whole: its clean input
            current[n] = surfaces[n]
        # a surface given back whole is its clean input: no self-check, its pairs again
        between: set = set()
        problems = exact_problems(current, pairs, gap_mm, dirty,
                                  self_check={n for n in dirty if not (level[n] == 2).all()},
                                  between=between)
        dirty = set()
        for n, where in problems.items():
            if not where or (level[n] == 2).all():
                continue
            seen[n].extend(where)
            # folds of its own (not a gap or crossing with another surface, which the mend,
            # keeping the other surface, cannot widen) are mended where they are first
            if n not in between and mended[n] < MAX_LOCAL_MENDS:
                mend[n] = np.concatenate(where)
                mended[n] += 1
                dirty.add(n)
                continue
            if wholes[n] >= max_rounds - 1:     # out of rounds: given back below
                spent.add(n)
                continue
            wholes[n] += 1
            # finer near every problem since the surface was last remeshed whole
            reach = (target_edge_mm + gap_mm) * (1.0 + 0.5 * (wholes[n] - 1))   # wider when it persists
            near = centroids[n].query_ball_point(np.concatenate(seen[n]), reach)
            hit = np.unique(np.concatenate([np.asarray(v, dtype=np.int64) for v in near]))
            if len(hit) and not (level[n][hit] == 2).all():
                level[n][hit] = np.minimum(level[n][hit] + 1, 2)   # finer, then as it came
            else:                  # nothing left to change near the problem: give it back whole
                level[n][:] = 2
            dirty.add(n)
        if not dirty:
            break
        progress(min(max(wholes.values()) / max_rounds, 0.99), "; ".join(filter(None, (
            "mended where the problems are: " + ", ".join(sorted(mend)) if mend else "",
            "remeshed finer / kept: " + ", ".join(
                f"{n} {100 * (level[n] == 1).mean():.1f} / {100 * (level[n] == 2).mean():.1f} % of faces"
                for n in sorted(dirty - set(mend))) if dirty - set(mend) else ""))))
    back = set(dirty) | spent    # out of rounds: back to the clean input
    while back:
        for n in back:
            current[n] = surfaces[n]
            level[n][:] = 2
        more = set()
        for a, b in pairs:
            if (a in back) != (b in back) and _pair_problems(current[a], current[b], gap_mm):
                more.add(b if a in back else a)
        back = more - {n for n in arrays if (level[n] == 2).all()}
    return current, {n: float((level[n] == 2).mean()) for n in arrays}


def extract_surfaces(labels: sitk.Image, *, gap_mm: float = 0.2, target_edge_mm: float = 2.0,
                     smoothing_mm: Optional[float] = None, smoothing_iterations: int = 15,
                     smoothing_margin_mm: float = 0.3,
                     contour_spacing_mm: Optional[float] = None,
                     min_thickness_mm: Optional[float] = None,
                     include_vessels: bool = False,
                     progress: Optional[Progress] = None) -> Dict[str, vtk.vtkPolyData]:
    """Closed, nested, non-touching surfaces of the compartments of a label map.

    Parameters
    ----------
    labels : label map (values of docs/DESIGN.md), any grid and orientation.
    gap_mm : minimum distance kept between nested surfaces and between siblings (mm).
    target_edge_mm : edge length of the output triangles (mm; half of it where the surface
        is thin or near a problem).
    smoothing_mm : Gaussian scale of the implicit fields (mm); default 0.4 voxel (largest
        spacing); the windowed sinc removes the rest of the staircase.
    smoothing_iterations : windowed-sinc iterations.
    smoothing_margin_mm : field gap beyond *gap_mm* kept for the smoothing to move vertices in
        (mm): the larger, the fewer vertices go back to their raw position.
    contour_spacing_mm : spacing of the one contouring grid of all fields (mm); default
        :func:`contour_spacing_for` (the label spacing within 0.75-1 target edge, 0.875
        target edge for finer labels).
    min_thickness_mm : the parts of the :data:`THICKENED` compartments thinner than this (mm)
        are thickened to it (:func:`thicken_thin_parts`); default :data:`MIN_THICKNESS_EDGES`
        target edges (and not under 8/7 of the grid step) when the contouring grid is coarser
        than the labels, else 0 (none:
        on the 1.5 mm demo labels, contoured on their own grid, thickening left 1367
        tetrahedra over the bounds instead of 1116).
    include_vessels : also return stand-alone "arteries" / "veins" surfaces when labelled.
    progress : progress reporter.

    Returns
    -------
    dict name -> vtkPolyData (triangles, LPS physical mm, outward orientation, point normals),
    names from :mod:`BrainMeshLib.core.labels`, ordered from the outside in. Each surface encloses
    its own label and every label nested in it (see :data:`SURFACE_TREE`). Field data
    ``SmoothingVolumeChange`` records the relative volume change of the smoothing and
    ``RawVertices`` the number of vertices kept at their unsmoothed position, and
    ``UnremeshedFraction`` the share of faces left as contoured (not remeshed), and
    ``MendedPatches`` the number of patches around small-angle triangles mended
    (:func:`BrainMeshLib.surfaces.polish.polish_to_exact`).
    """
    from BrainMeshLib.surfaces.checks import structural_pairs
    progress = progress or silent()
    arr = sitk.GetArrayFromImage(labels).astype(np.uint8)
    spacing_zyx = np.asarray(labels.GetSpacing(), dtype=float)[::-1]
    if smoothing_mm is None:
        smoothing_mm = 0.4 * float(spacing_zyx.max())
    if contour_spacing_mm is None:
        contour_spacing_mm = contour_spacing_for(spacing_zyx, target_edge_mm)
    steps = _coarse_steps(spacing_zyx, contour_spacing_mm)
    if min_thickness_mm is None:       # only a grid coarser than the labels loses thin parts
        # (not under 8/7 of the grid step, the 2 mm of the 1.75 mm grid: a grid coarser than
        # asked for drops thicker blades between its nodes)
        min_thickness_mm = (max(MIN_THICKNESS_EDGES * target_edge_mm, 8.0 * contour_spacing_mm / 7.0)
                            if steps.max() > 1 else 0.0)
    pad = _PAD + int(math.ceil(3 * smoothing_mm / spacing_zyx.min())) + int(math.ceil(steps.max()))
    present = [int(v) for v in np.unique(arr) if v]
    tissue = tissue_map(arr, spacing_zyx)
    tree = surface_label_sets(np.unique(tissue))
    # padded grid: every surface closes even when a compartment touches the image border
    tissue = np.pad(tissue, pad)
    voxel_mm3 = float(np.prod(spacing_zyx))
    names = list(tree)
    n_steps = len(names) + 3
    raw_fields: Dict[str, Tuple[np.ndarray, Tuple[slice, ...]]] = {}
    volumes: Dict[str, float] = {}

    def field(name):
        union = np.isin(tissue, tree[name]["union"])
        # the label volume (before specks are dropped) is what the surface must enclose
        volume = float(np.count_nonzero(union)) * voxel_mm3
        mask = clean_mask(union, spacing_zyx)
        del union
        if not mask.any():
            return None
        box = bounding_box(mask, pad - 1)[0]
        phi = implicit_field(mask[box], spacing_zyx, smoothing_mm)
        thick = None
        if name in THICKENED and min_thickness_mm > 0:
            thick = _to_contour_grid(thicken_thin_parts(phi, spacing_zyx, 0.5 * min_thickness_mm),
                                     box, steps)[0]
        return _to_contour_grid(phi, box, steps), thick, volume

    finished: List[str] = []
    made = map_items(field, names, cost=lambda n: len(tree[n]["union"]), done=lambda n: (
        finished.append(n), progress(0.5 * len(finished) / n_steps, f"field {n}")))
    for name in names:
        if made[name] is None:
            continue
        raw_fields[name], thick, volumes[name] = made[name]
        parent = tree[name]["parent"]
        if thick is not None and parent in raw_fields:
            # thickened only where it stays THICKENING_CLEARANCE_MM inside its parent: closer,
            # the parent's triangles there are remeshed finer and its mends given back
            bare, cbox = raw_fields[name]
            pphi = _crop(*raw_fields[parent], cbox, fill=np.inf)
            raw_fields[name] = (np.maximum(thick, np.minimum(bare, pphi + THICKENING_CLEARANCE_MM)), cbox)
    del made
    # nesting and separation are imposed on the contour-grid fields, top-down: a child stays a
    # field gap inside its parent, siblings a field gap apart (their fields sum to at least
    # the gap). Marching tetrahedra then gives disjoint surfaces at least about that gap apart.
    field_gap = gap_mm + smoothing_margin_mm
    fields: Dict[str, Tuple[np.ndarray, Tuple[slice, ...]]] = {}
    min_volume_mm3 = 8.0 * voxel_mm3
    raw_surfaces: Dict[str, vtk.vtkPolyData] = {}
    smooth: Dict[str, vtk.vtkPolyData] = {}
    changes: Dict[str, float] = {}

    def surface(name):
        poly = drop_small_components(_tetra_surface(*fields[name], steps, spacing_zyx, pad, labels),
                                     min_volume_mm3)
        if poly.GetNumberOfPolys() == 0:
            return None
        # windowed sinc takes the staircase off; the tangential relaxation evens out the
        # slivers of the tetrahedra cuts (TetGen keeps every surface vertex)
        return poly, relax_tangentially(smooth_surface(poly, iterations=smoothing_iterations))

    # each surface is smoothed on another thread as soon as its level is settled, while the
    # next, nested in it, is settled here
    with Background() as smoothing:
        for name in names:
            if name not in raw_fields:
                continue
            raw, cbox = raw_fields[name]
            parent = tree[name]["parent"]
            siblings = [s for s in names if s != name and s in raw_fields and parent is not None
                        and tree[s]["parent"] == parent]

            # where a child's wall runs along this surface (a ventricle against the deep grey
            # matter), this surface stands off half the field gap outside it and the child the
            # other half inside: the two share the error the nesting makes there
            walls = None
            for c in names:
                if c in raw_fields and tree[c]["parent"] == name and c in SHARE_GAP_WITH_PARENT:
                    wall = _crop(*raw_fields[c], cbox, fill=np.inf) - 0.5 * field_gap
                    walls = wall if walls is None else np.minimum(walls, wall)

            def nested(shift, raw=raw, cbox=cbox, parent=parent, siblings=siblings, walls=walls):
                phi = raw - shift
                if walls is not None:
                    phi = np.minimum(phi, walls)
                if parent in fields:
                    pphi, pbox = fields[parent]
                    phi = np.maximum(phi, _crop(pphi, pbox, cbox, fill=np.inf) + field_gap)
                for s in siblings:
                    if s in fields:     # settled sibling: the two fields sum to the gap at least
                        sphi, sbox = fields[s]
                        phi = np.maximum(phi, field_gap - _crop(sphi, sbox, cbox, fill=np.inf))
                    else:               # the bisector with the raw sibling shares the gap between them
                        sphi, sbox = raw_fields[s]
                        other = _crop(sphi, sbox, cbox, fill=np.inf)
                        phi = np.maximum(phi, 0.5 * (phi - other + field_gap))
                return phi

            fields[name] = (calibrate_volume(nested, volumes[name], cbox, steps, spacing_zyx,
                                             pad, labels), cbox)
            smoothing.submit(name, surface, name)
        made = list(fields)
        finished: List[str] = []
        built = smoothing.results(done=lambda n: (
            finished.append(n), progress(0.5 + 0.3 * len(finished) / len(made), f"surface {n}")))
    for name in made:
        if built[name] is None:
            continue
        raw_surfaces[name], smooth[name] = built[name]
        v0 = signed_volume_mm3(raw_surfaces[name])
        changes[name] = (signed_volume_mm3(smooth[name]) - v0) / v0 if v0 else 0.0
    present_tree = surface_label_sets([tree[n]["value"] for n in raw_surfaces])
    pairs = [(a, b) for a, b, _ in structural_pairs(present_tree)]
    settled, reverted = settle_to_exact(raw_surfaces, smooth, pairs, gap_mm,
                                        progress=progress.sub("exact checks", 0.8, 0.97))
    inside = {n: _field_inside(*fields[n], steps, spacing_zyx, pad, labels) for n in settled}
    settled, unremeshed = remesh_to_exact(settled, pairs, gap_mm, target_edge_mm, inside=inside,
                                          progress=progress.sub("remeshing", 0.97, 0.985))
    # short edges and small angles first; then small angles again, with no collapse of short
    # edges, where the first pass was given back
    from BrainMeshLib.surfaces.polish import polish_to_exact
    settled, mended = polish_to_exact(settled, pairs, gap_mm, target_edge_mm,
                                      progress=progress.sub("short edges", 0.985, 0.987))
    # the large patches were cut along cubes: a second pass on cubes shifted by half mends
    # what the cube borders kept
    settled, shifted = polish_to_exact(settled, pairs, gap_mm, target_edge_mm, cell_offset=0.5,
                                       progress=progress.sub("short edges", 0.987, 0.988))
    settled, again = polish_to_exact(settled, pairs, gap_mm, target_edge_mm, short_edge=0.0,
                                     progress=progress.sub("small angles", 0.988, 0.99))
    mended = {n: mended[n] + shifted[n] + again[n] for n in mended}
    out: Dict[str, vtk.vtkPolyData] = {}
    for name in raw_surfaces:
        poly = with_normals(settled[name])
        _tag(poly, "SmoothingVolumeChange", changes[name])
        _tag(poly, "RawVertices", reverted[name])
        _tag(poly, "UnremeshedFraction", unremeshed[name])
        _tag(poly, "MendedPatches", mended[name])
        out[name] = poly
    if include_vessels:
        for value, name in ((L.ARTERIES, "arteries"), (L.VEINS, "veins")):
            if value in present:
                mask = clean_mask(np.pad(arr == value, pad), spacing_zyx, min_part_mm3=1.0)
                box = bounding_box(mask, pad)[0]
                phi = implicit_field(mask[box], spacing_zyx, smoothing_mm)
                offset = np.array([b.start for b in box]) - pad
                poly, dv = _surface_from_field(phi, spacing_zyx, offset, labels,
                                               min(target_edge_mm, 2 * float(spacing_zyx.min())),
                                               smoothing_iterations)
                if poly.GetNumberOfPolys():
                    poly = with_normals(poly)
                    _tag(poly, "SmoothingVolumeChange", dv)
                    out[name] = poly
    _GEOMETRY_CACHE.clear()           # locators and MeshLib meshes of the intermediate surfaces
    _TOPOLOGY_CACHE.clear()
    progress(1.0, f"{len(out)} surfaces")
    return out


def compile_kernels(progress: Optional[Progress] = None) -> float:
    """Compile the numba kernels into numba's disk cache now (the set-up does it once per
    machine): the first surfaces of a fresh install would otherwise spend about 15 s compiling
    (1 mm phantom, labels to surfaces: 39 s instead of 25 s). Runs the stage on a small label
    map of nested ellipsoids (1.5 mm voxels, 48 per side), and the tetrahedral mesh's enclosure
    test of the surface pieces on its surfaces: every kernel, with the argument types of a real
    run. Returns the seconds it took."""
    import time
    t0 = time.perf_counter()
    n = 48
    z, y, x = np.mgrid[:n, :n, :n] - (n - 1) / 2.0
    r = np.sqrt(x ** 2 + 1.2 * y ** 2 + z ** 2)
    lab = np.zeros((n, n, n), dtype=np.uint8)
    for radius, value in ((22, L.SCALP), (20, L.SKULL), (18, L.CSF), (16, L.GREY_MATTER),
                          (12, L.WHITE_MATTER)):
        lab[r < radius] = value
    lab[(r < 8) & (np.abs(x) > 1.5)] = L.LATERAL_VENTRICLES
    image = sitk.GetImageFromArray(lab)
    image.SetSpacing((1.5, 1.5, 1.5))
    surfaces = extract_surfaces(image, progress=progress)
    from BrainMeshLib.volume_mesh.tetrahedra import surface_components
    surface_components(list(surfaces.values()))
    return time.perf_counter() - t0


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
    from BrainMeshLib.surfaces.kernels import kuhn_volume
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
            slope = max(surface_area_mm2(_tetra_surface(phi, cbox, steps, spacing_zyx, pad, image)), 1e-9)
        last = (shift, vol)
        shift = float(np.clip(shift - (vol - volume_mm3) / slope, -limit, limit))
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
