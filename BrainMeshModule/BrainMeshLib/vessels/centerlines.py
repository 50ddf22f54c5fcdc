"""Vessel centerlines with radii by maximal inscribed spheres (VMTK), split into branches.

A centerline is the path through a vessel that stays as far as possible from the wall: it
runs on the Voronoi diagram of the wall surface, where every point is the centre of a
sphere touching the wall, and minimises the integral of 1/radius (Antiga et al. 2003, 2008).
The radius of that maximal inscribed sphere is the local vessel radius. VMTK computes the
paths between given end points; we find the end points automatically: the terminal voxels
of a 3D skeleton of the mask, with spurs shorter than the local vessel radius pruned. The
source is the end of the thickest vessel of each connected piece (an inlet: carotid,
vertebral or a sinus), the targets the others. VMTK's branch extractor then splits the
source-to-target paths into groups; each branch group becomes one polyline cell from node
to node (a node is a bifurcation or a terminal end), and branches meeting at a node share
its point id.

Robustness: the surface is cleaned, triangulated and made manifold before the Voronoi
diagram; each connected piece runs in its own try block, so a failure (degenerate
triangles, holes in the Voronoi diagram) loses that piece, is reported, and the run goes on.
Whatever VMTK leaves out (a loop's missing edge, which has no end point; a target VMTK
could not reach; a failed piece) is found afterwards as mask skeleton not covered by any
centerline's inscribed spheres and added as a skeleton centerline joined to the tree
(:mod:`BrainMeshLib.vessels.centerline_recovery`).

References
----------
Antiga L, Piccinelli M, Botti L, Ene-Iordache B, Remuzzi A, Steinman DA. An image-based
modeling framework for patient-specific computational hemodynamics. Med Biol Eng Comput
2008;46(11):1097-1112. doi:10.1007/s11517-008-0420-1
Antiga L, Ene-Iordache B, Remuzzi A. Computational geometry for patient-specific
reconstruction and meshing of blood vessels from MR and CT angiography. IEEE Trans Med
Imaging 2003;22(5):674-684. doi:10.1109/TMI.2003.812261
Lee TC, Kashyap RL, Chu CN. Building skeleton models via 3-D medial surface/axis thinning
algorithms. CVGIP Graph Models Image Process 1994;56(6):462-478. doi:10.1006/cgip.1994.1042
"""

from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import numpy as np
import SimpleITK as sitk
import vtk
from vtk.util import numpy_support

from BrainMeshLib.core.progress import Progress, silent

from BrainMeshLib.vessels.centerline_recovery import recover_uncovered_branches
from BrainMeshLib.vessels.vmtk_shim import import_vtkvmtk

RADIUS = "Radius"
VMTK_RADIUS = "MaximumInscribedSphereRadius"

ARTERY, VEIN = 0, 1


@dataclass
class CenterlineReport:
    """What happened while extracting centerlines: pieces done and pieces that failed."""
    pieces_done: int = 0
    failures: List[str] = field(default_factory=list)
    n_terminals: int = 0
    recovered: List[str] = field(default_factory=list)


# ---------------------------------------------------------------- end points

def skeleton_terminals(mask: sitk.Image, min_spur_factor: float = 1.5) -> Tuple[np.ndarray, np.ndarray]:
    """End points of the vessel tree: terminal voxels of its 3D skeleton.

    The mask is thinned (Lee's 3D medial-axis thinning, scikit-image) and every skeleton
    voxel with a single 26-neighbour is an end. A spur (end whose path to the nearest
    junction is shorter than *min_spur_factor* times the vessel radius there) is a bump of
    the wall, not a branch, and is dropped.

    Returns
    -------
    (points_lps_mm (n, 3), radius_mm (n,)) of the ends; radius from the distance map.
    """
    from scipy import ndimage
    from skimage.morphology import skeletonize
    arr = sitk.GetArrayFromImage(mask) > 0
    if not arr.any():
        return np.zeros((0, 3)), np.zeros(0)
    skel = skeletonize(arr).astype(bool)
    dist = sitk.GetArrayFromImage(sitk.SignedMaurerDistanceMap(
        sitk.Cast(mask > 0, sitk.sitkUInt8), insideIsPositive=True, squaredDistance=False, useImageSpacing=True))
    kernel = np.ones((3, 3, 3), dtype=np.int32)
    kernel[1, 1, 1] = 0
    nbrs = ndimage.convolve(skel.astype(np.int32), kernel, mode="constant") * skel
    ends = np.argwhere((nbrs == 1) & skel)
    spacing_zyx = np.array(mask.GetSpacing()[::-1])
    keep = []
    offsets = np.argwhere(kernel > 0) - 1
    shape = np.array(arr.shape)
    for e in ends:
        # walk from the end along the skeleton until a junction (>= 3 neighbours) or another end
        prev, cur, length = None, e, 0.0
        for _ in range(10000):
            cand = cur + offsets
            ok = np.all((cand >= 0) & (cand < shape), axis=1)
            cand = cand[ok]
            cand = cand[skel[cand[:, 0], cand[:, 1], cand[:, 2]]]
            if prev is not None:
                cand = cand[np.any(cand != prev, axis=1)]
            if nbrs[tuple(cur)] >= 3 or len(cand) == 0:
                break
            nxt = cand[0]
            length += float(np.linalg.norm((nxt - cur) * spacing_zyx))
            prev, cur = cur, nxt
        r_junction = float(dist[tuple(cur)])
        if nbrs[tuple(cur)] >= 3 and length < min_spur_factor * r_junction:
            continue
        keep.append(e)
    keep = np.array(keep, dtype=int).reshape(-1, 3)
    radius = np.array([max(float(dist[tuple(k)]), 0.0) for k in keep])
    pts = np.array([mask.TransformIndexToPhysicalPoint((int(k[2]), int(k[1]), int(k[0]))) for k in keep]).reshape(-1, 3)
    return pts, radius


# ---------------------------------------------------------------- surface preparation

def prepare_surface(surface: vtk.vtkPolyData) -> vtk.vtkPolyData:
    """Clean, triangulate and drop degenerate triangles before the Voronoi diagram.

    Duplicate points and zero-area triangles make the Delaunay tessellation fail or leave
    holes in the Voronoi diagram; merging coincident points (vtkCleanPolyData) and
    re-triangulating removes them. Normals are recomputed, outward.
    """
    clean = vtk.vtkCleanPolyData()
    clean.SetInputData(surface)
    clean.SetTolerance(1e-6)
    clean.ConvertLinesToPointsOff()
    clean.ConvertPolysToLinesOff()
    clean.ConvertStripsToPolysOn()
    tri = vtk.vtkTriangleFilter()
    tri.SetInputConnection(clean.GetOutputPort())
    tri.PassLinesOff()
    tri.PassVertsOff()
    clean2 = vtk.vtkCleanPolyData()
    clean2.SetInputConnection(tri.GetOutputPort())
    normals = vtk.vtkPolyDataNormals()
    normals.SetInputConnection(clean2.GetOutputPort())
    normals.SplittingOff()
    normals.ConsistencyOn()
    normals.AutoOrientNormalsOn()
    normals.NonManifoldTraversalOff()
    normals.Update()
    return normals.GetOutput()


def surface_pieces(surface: vtk.vtkPolyData, min_points: int = 50) -> List[vtk.vtkPolyData]:
    """Connected pieces of a surface, largest first (pieces under *min_points* are dropped)."""
    conn = vtk.vtkPolyDataConnectivityFilter()
    conn.SetInputData(surface)
    conn.SetExtractionModeToAllRegions()
    conn.ColorRegionsOn()
    conn.Update()
    n = conn.GetNumberOfExtractedRegions()
    sizes = conn.GetRegionSizes()
    pieces = []
    for r in sorted(range(n), key=lambda i: -sizes.GetValue(i)):
        if sizes.GetValue(r) < min_points:
            continue
        one = vtk.vtkPolyDataConnectivityFilter()
        one.SetInputData(surface)
        one.SetExtractionModeToSpecifiedRegions()
        one.AddSpecifiedRegion(r)
        one.Update()
        clean = vtk.vtkCleanPolyData()
        clean.SetInputData(one.GetOutput())
        clean.Update()
        piece = vtk.vtkPolyData()
        piece.DeepCopy(clean.GetOutput())
        pieces.append(piece)
    return pieces


# ---------------------------------------------------------------- VMTK centerlines

def vmtk_centerlines(surface: vtk.vtkPolyData, source_lps: Sequence[float], targets_lps: np.ndarray,
                     step_mm: float = 0.3) -> vtk.vtkPolyData:
    """VMTK centerlines from one source to each target (one cell per target).

    The seeds are the surface points closest to the given LPS points. Point data
    ``MaximumInscribedSphereRadius`` (mm) is the radius of the maximal inscribed sphere.
    """
    vtkvmtk = import_vtkvmtk()
    locator = vtk.vtkPointLocator()
    locator.SetDataSet(surface)
    locator.BuildLocator()
    src = vtk.vtkIdList()
    src.InsertNextId(locator.FindClosestPoint(list(map(float, source_lps))))
    tgt = vtk.vtkIdList()
    seen = {src.GetId(0)}
    for p in targets_lps:
        pid = locator.FindClosestPoint(list(map(float, p)))
        if pid not in seen:
            seen.add(pid)
            tgt.InsertNextId(pid)
    if tgt.GetNumberOfIds() == 0:
        raise RuntimeError("a piece with a single end has no centerline")
    cl = vtkvmtk.vtkvmtkPolyDataCenterlines()
    cl.SetInputData(surface)
    cl.SetSourceSeedIds(src)
    cl.SetTargetSeedIds(tgt)
    cl.SetRadiusArrayName(VMTK_RADIUS)
    cl.SetCostFunction("1/R")
    cl.SetFlipNormals(0)
    cl.SetAppendEndPointsToCenterlines(0)
    cl.SetSimplifyVoronoi(0)
    cl.SetCenterlineResampling(1)
    cl.SetResamplingStepLength(step_mm)
    cl.SetStopFastMarchingOnReachingTarget(0)
    cl.Update()
    out = cl.GetOutput()
    if out.GetNumberOfCells() == 0 or out.GetPointData().GetArray(VMTK_RADIUS) is None:
        raise RuntimeError("VMTK returned no centerline (Voronoi diagram with holes?)")
    pts = numpy_support.vtk_to_numpy(out.GetPoints().GetData()).astype(float)
    rad = numpy_support.vtk_to_numpy(out.GetPointData().GetArray(VMTK_RADIUS)).astype(float)
    lines = []
    for c in range(out.GetNumberOfCells()):
        ids = out.GetCell(c).GetPointIds()
        ii = [ids.GetId(k) for k in range(ids.GetNumberOfIds())]
        lines.append((pts[ii], rad[ii]))
    # a path VMTK could not trace ("target not reached", degenerate steepest descent) comes
    # back as one or two points; trace it again the other way (target to source) on the same
    # Voronoi diagram and reverse it
    target_ids = [tgt.GetId(k) for k in range(tgt.GetNumberOfIds())]
    for k, (p, r) in enumerate(lines):
        if len(p) >= 3 or k >= len(target_ids):
            continue
        try:
            back = vtkvmtk.vtkvmtkPolyDataCenterlines()
            back.SetInputData(surface)
            s2, t2 = vtk.vtkIdList(), vtk.vtkIdList()
            s2.InsertNextId(target_ids[k])
            t2.InsertNextId(src.GetId(0))
            back.SetSourceSeedIds(s2)
            back.SetTargetSeedIds(t2)
            back.SetRadiusArrayName(VMTK_RADIUS)
            back.SetCostFunction("1/R")
            back.SetFlipNormals(0)
            back.SetAppendEndPointsToCenterlines(0)
            back.SetSimplifyVoronoi(0)
            back.SetCenterlineResampling(1)
            back.SetResamplingStepLength(step_mm)
            back.GenerateDelaunayTessellationOff()
            back.SetDelaunayTessellation(cl.GetDelaunayTessellation())
            back.GenerateVoronoiDiagramOff()
            back.SetVoronoiDiagram(cl.GetVoronoiDiagram())
            back.SetPoleIds(cl.GetPoleIds())
            back.Update()
            b = back.GetOutput()
            if b.GetNumberOfCells() and b.GetCell(0).GetNumberOfPoints() >= 3:
                ids = b.GetCell(0).GetPointIds()
                ii = [ids.GetId(j) for j in range(ids.GetNumberOfIds())][::-1]
                bp = numpy_support.vtk_to_numpy(b.GetPoints().GetData()).astype(float)[ii]
                br = numpy_support.vtk_to_numpy(b.GetPointData().GetArray(VMTK_RADIUS)).astype(float)[ii]
                lines[k] = (bp, br)
        except Exception:  # the retry is a bonus; the path is dropped below if it failed
            pass
    lines = [(p, r) for p, r in lines if len(p) >= 3]
    if not lines:
        raise RuntimeError("VMTK traced no path between the vessel ends")
    return _lines_polydata(lines, VMTK_RADIUS)


def _lines_polydata(lines, radius_name: str) -> vtk.vtkPolyData:
    """Polydata with one polyline per (points, radii) pair, radii as point data."""
    points = vtk.vtkPoints()
    cells = vtk.vtkCellArray()
    radius = []
    for p, r in lines:
        cells.InsertNextCell(len(p))
        for q, rr in zip(p, r):
            cells.InsertCellPoint(points.InsertNextPoint(*map(float, q)))
            radius.append(rr)
    out = vtk.vtkPolyData()
    out.SetPoints(points)
    out.SetLines(cells)
    arr = numpy_support.numpy_to_vtk(np.asarray(radius, dtype=np.float64), deep=True)
    arr.SetName(radius_name)
    out.GetPointData().AddArray(arr)
    return out


def split_into_branches(centerlines: vtk.vtkPolyData) -> Tuple[List[np.ndarray], List[np.ndarray], List[Tuple[int, int]], np.ndarray, np.ndarray]:
    """Split source-to-target centerlines into node-to-node branches (VMTK branch extractor).

    Returns
    -------
    branches : list of (m, 3) arrays of LPS points (without the node points)
    radii : list of (m,) radius arrays (mm)
    ends : list of (start_node, end_node) indices into the node arrays
    node_points : (k, 3) LPS points of the nodes
    node_radius : (k,) radius at the nodes (mm)
    """
    vtkvmtk = import_vtkvmtk()
    be = vtkvmtk.vtkvmtkCenterlineBranchExtractor()
    be.SetInputData(centerlines)
    be.SetBlankingArrayName("Blanking")
    be.SetRadiusArrayName(VMTK_RADIUS)
    be.SetGroupIdsArrayName("GroupIds")
    be.SetCenterlineIdsArrayName("CenterlineIds")
    be.SetTractIdsArrayName("TractIds")
    be.Update()
    tracts = be.GetOutput()
    cd = tracts.GetCellData()
    gid = numpy_support.vtk_to_numpy(cd.GetArray("GroupIds"))
    cid = numpy_support.vtk_to_numpy(cd.GetArray("CenterlineIds"))
    tid = numpy_support.vtk_to_numpy(cd.GetArray("TractIds"))
    blank = numpy_support.vtk_to_numpy(cd.GetArray("Blanking"))
    pts = numpy_support.vtk_to_numpy(tracts.GetPoints().GetData()).astype(float)
    rad = numpy_support.vtk_to_numpy(tracts.GetPointData().GetArray(VMTK_RADIUS)).astype(float)

    def cell_ids(c):
        ids = vtk.vtkIdList()
        tracts.GetCellPoints(c, ids)
        return np.array([ids.GetId(i) for i in range(ids.GetNumberOfIds())], dtype=int)

    # per centerline: its tracts in order
    per_cl = {}
    for c in range(tracts.GetNumberOfCells()):
        per_cl.setdefault(int(cid[c]), []).append((int(tid[c]), c))
    # nodes: one per blanked group (bifurcation), one for the source, one per target end
    node_key = {}
    node_pts, node_r = [], []

    def node_for(key, point, radius):
        if key not in node_key:
            node_key[key] = len(node_pts)
            node_pts.append(np.asarray(point, float))
            node_r.append(float(radius))
        return node_key[key]

    for g in np.unique(gid[blank == 1]):
        cells = np.where((gid == g) & (blank == 1))[0]
        ids = np.concatenate([cell_ids(c) for c in cells])
        node_for(("bif", int(g)), pts[ids].mean(axis=0), rad[ids].mean())
    branch_of_group = {}
    for c_id, lst in per_cl.items():
        lst.sort()
        cells = [c for _, c in lst]
        for k, c in enumerate(cells):
            if blank[c] == 1:
                continue
            g = int(gid[c])
            ids = cell_ids(c)
            if k > 0 and blank[cells[k - 1]] == 1:
                start = node_key[("bif", int(gid[cells[k - 1]]))]
            elif k == 0:
                start = node_for(("source",), pts[ids[0]], rad[ids[0]])
            else:
                start = node_for(("open", g, "start"), pts[ids[0]], rad[ids[0]])
            if k + 1 < len(cells) and blank[cells[k + 1]] == 1:
                end = node_key[("bif", int(gid[cells[k + 1]]))]
            else:
                end = node_for(("end", g), pts[ids[-1]], rad[ids[-1]])
            prev = branch_of_group.get(g)
            # the group's geometry: the longest of its tracts (they overlap)
            if prev is None or len(ids) > len(prev[0]):
                branch_of_group[g] = (ids, start, end)
    branches, radii, ends = [], [], []
    dropped_branches = []
    node_arr = np.array(node_pts).reshape(-1, 3)
    for g in sorted(branch_of_group):
        ids, start, end = branch_of_group[g]
        if start == end or len(ids) < 2:
            continue
        # a path VMTK could not trace ("target not reached") comes back as a few coincident
        # points far from its nodes: not a branch
        seg = np.linalg.norm(np.diff(pts[ids], axis=0), axis=1)
        # (a bifurcation node is the centre of the parent's bifurcation region: it may lie
        # a few parent radii from the first point of a thin daughter)
        node_r_arr = np.array(node_r)
        reach_s = 4.0 * max(float(rad[ids].max()), float(node_r_arr[start])) + 1.0
        reach_e = 4.0 * max(float(rad[ids].max()), float(node_r_arr[end])) + 1.0
        if seg.sum() < 1e-6 or np.linalg.norm(node_arr[start] - pts[ids[0]]) > reach_s \
                or np.linalg.norm(node_arr[end] - pts[ids[-1]]) > reach_e:
            dropped_branches.append(int(g))
            continue
        branches.append(pts[ids])
        radii.append(rad[ids])
        ends.append((start, end))
    return branches, radii, ends, np.array(node_pts).reshape(-1, 3), np.array(node_r)


def branches_to_polydata(systems: List[Tuple[int, list]]) -> vtk.vtkPolyData:
    """Centerline polydata of docs/DESIGN.md from branch lists, one polyline cell per branch.

    *systems* holds (type, [(branches, radii, ends, node_points, node_radius), ...]) with
    type 0 artery, 1 vein. Each cell runs node to node; branches meeting at a node share
    its point id. Point data "Radius" (mm); cell data "Type" and "BranchId".
    """
    points = vtk.vtkPoints()
    lines = vtk.vtkCellArray()
    radius, types, bids = [], [], []
    branch_id = 0
    for vtype, pieces in systems:
        for branches, radii, ends, node_pts, node_r in pieces:
            node_ids = []
            for p, r in zip(node_pts, node_r):
                node_ids.append(points.InsertNextPoint(*map(float, p)))
                radius.append(r)
            for pts, rad, (s, e) in zip(branches, radii, ends):
                ids = [node_ids[s]]
                for p, r in zip(pts, rad):
                    ids.append(points.InsertNextPoint(*map(float, p)))
                    radius.append(r)
                ids.append(node_ids[e])
                lines.InsertNextCell(len(ids))
                for i in ids:
                    lines.InsertCellPoint(i)
                types.append(vtype)
                bids.append(branch_id)
                branch_id += 1
    out = vtk.vtkPolyData()
    out.SetPoints(points)
    out.SetLines(lines)
    r = numpy_support.numpy_to_vtk(np.asarray(radius, dtype=np.float64), deep=True)
    r.SetName(RADIUS)
    out.GetPointData().AddArray(r)
    out.GetPointData().SetActiveScalars(RADIUS)
    t = numpy_support.numpy_to_vtk(np.asarray(types, dtype=np.int32), deep=True)
    t.SetName("Type")
    out.GetCellData().AddArray(t)
    b = numpy_support.numpy_to_vtk(np.asarray(bids, dtype=np.int32), deep=True)
    b.SetName("BranchId")
    out.GetCellData().AddArray(b)
    return out


def extract_centerlines(surface: vtk.vtkPolyData, mask: sitk.Image, step_mm: Optional[float] = None,
                        max_points: int = 30000, progress: Optional[Progress] = None,
                        report: Optional[CenterlineReport] = None, recover: bool = True) -> list:
    """Branch lists of one vessel system: VMTK centerlines per connected surface piece.

    Parameters
    ----------
    surface : vtkPolyData
        Closed wall surface (LPS mm), e.g. from :func:`BrainMeshLib.vessels.surfaces.mask_surface`.
    mask : sitk.Image
        The binary mask the surface came from (its skeleton gives the end points).
    step_mm : float, optional
        Resampling step of the centerlines (default the smallest voxel size).
    max_points : int
        Surfaces with more points are decimated first (the Voronoi diagram grows with them).
    report : CenterlineReport, optional
        Receives pieces done and the failures (one line each); a failure never raises.
    recover : bool
        Add skeleton centerlines for the mask parts no VMTK centerline covers
        (:func:`BrainMeshLib.vessels.centerline_recovery.recover_uncovered_branches`).

    Returns
    -------
    list of (branches, radii, ends, node_points, node_radius), one per piece; see
    :func:`split_into_branches`. Feed to :func:`branches_to_polydata`.
    """
    progress = progress or silent()
    report = report if report is not None else CenterlineReport()
    step = step_mm or min(mask.GetSpacing())
    ends_lps, ends_r = skeleton_terminals(mask)
    report.n_terminals += len(ends_lps)
    surf = prepare_surface(surface)
    if surf.GetNumberOfPoints() > max_points:
        dec = vtk.vtkQuadricDecimation()
        dec.SetInputData(surf)
        dec.SetTargetReduction(1.0 - max_points / surf.GetNumberOfPoints())
        dec.VolumePreservationOn()
        dec.Update()
        surf = prepare_surface(dec.GetOutput())
    pieces = surface_pieces(surf)
    results = []
    for k, piece in enumerate(pieces):
        progress(k / max(1, len(pieces)), f"centerlines of piece {k + 1}/{len(pieces)}")
        try:
            if len(ends_lps) < 2:
                raise RuntimeError("fewer than two vessel ends")
            # the ends that belong to this piece: within a few voxels of its wall
            loc = vtk.vtkPointLocator()
            loc.SetDataSet(piece)
            loc.BuildLocator()
            d = np.array([np.linalg.norm(np.array(piece.GetPoint(loc.FindClosestPoint(p))) - p) for p in ends_lps])
            mine = np.where(d <= ends_r + 3 * max(mask.GetSpacing()))[0]
            if len(mine) < 2:
                raise RuntimeError(f"{len(mine)} vessel end on this piece")
            src = mine[np.argmax(ends_r[mine])]
            tg = [i for i in mine if i != src]
            cl = vmtk_centerlines(piece, ends_lps[src], ends_lps[tg], step_mm=step)
            results.append(split_into_branches(cl))
            report.pieces_done += 1
        except ImportError:  # VMTK missing is no bad piece: every piece would fail the same way
            raise
        except Exception as exc:  # one bad piece never stops the run
            report.failures.append(f"piece {k + 1} ({piece.GetNumberOfPoints()} surface points): {exc}")
    # the parts of the mask no centerline reaches (loops, untraced targets, failed pieces)
    # get a skeleton centerline joined to the tree
    if recover:
        progress(0.95, "centerlines: recovering uncovered vessel parts")
        try:
            results, notes = recover_uncovered_branches(results, mask)
            report.recovered.extend(notes)
        except Exception as exc:  # recovery is a bonus; never lose the VMTK tree over it
            report.failures.append(f"recovery of uncovered branches: {exc}")
    progress(1.0, f"centerlines: {report.pieces_done} pieces, {len(report.failures)} failed, "
                  f"{sum(n.startswith('recovered') for n in report.recovered)} branches recovered from the skeleton")
    return results
