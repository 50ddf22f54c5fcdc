"""Centerlines with radii (VMTK maximal inscribed spheres) and the branch table.

Measured on the phantom against truth/centerlines.vtp mapped into the MRA frame (the output
frame when no reference is given), and on the real TOF (branch count, a picture to check).
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree
from vtk.util import numpy_support

from test_vessel_segmentation import chris_vessels, phantom_vessels  # noqa: F401  (session fixtures)


def _points_radius(cl, vtype=None):
    pts = numpy_support.vtk_to_numpy(cl.GetPoints().GetData()).astype(float)
    rad = numpy_support.vtk_to_numpy(cl.GetPointData().GetArray("Radius")).astype(float)
    if vtype is None:
        return pts, rad
    typ = numpy_support.vtk_to_numpy(cl.GetCellData().GetArray("Type"))
    keep = set()
    for c in range(cl.GetNumberOfCells()):
        if typ[c] == vtype:
            ids = cl.GetCell(c).GetPointIds()
            keep.update(ids.GetId(k) for k in range(ids.GetNumberOfIds()))
    keep = np.array(sorted(keep), dtype=int)
    return pts[keep], rad[keep]


def _inside(grid, pts, margin_mm: float = 0.0):
    """Points inside the image, at least *margin_mm* from its border."""
    idx = np.array([grid.TransformPhysicalPointToContinuousIndex(tuple(map(float, p))) for p in pts])
    size = np.array(grid.GetSize())
    m = margin_mm / np.array(grid.GetSpacing())
    return np.all((idx >= m) & (idx <= size - 1 - m), axis=1)


@pytest.fixture(scope="module")
def arteries_vs_truth(phantom_vessels):
    """Our arterial centerline points and radii, with the nearest true centerline point."""
    pts, rad = _points_radius(phantom_vessels["centerlines"], 0)
    tp = np.concatenate([p for p, r, t in phantom_vessels["tubes_mra"] if t == 0])
    tr = np.concatenate([r for p, r, t in phantom_vessels["tubes_mra"] if t == 0])
    d, i = cKDTree(tp).query(pts)
    return dict(pts=pts, rad=rad, d=d, true_r=tr[i], tp=tp, tr=tr)


def test_the_centerline_runs_along_the_true_centerline(arteries_vs_truth, phantom_vessels):
    """Hex meshes and flow paths follow the centerline: it must sit in the middle of the lumen."""
    a = arteries_vs_truth
    voxel = min(phantom_vessels["mra"].GetSpacing())
    mean = float(np.mean(a["d"]))
    assert mean <= 0.5 * voxel, f"mean distance to the true centerline {mean:.3f} mm > half a voxel ({0.5 * voxel:.2f} mm)"


def test_the_radius_matches_the_true_radius_in_resolved_vessels(arteries_vs_truth, phantom_vessels):
    """Poiseuille resistance goes as r^-4: a 10 % radius error is a 40 % flow error."""
    a = arteries_vs_truth
    voxel = min(phantom_vessels["mra"].GetSpacing())
    big = a["true_r"] >= 2 * voxel
    assert big.sum() > 20, "no centerline point in a vessel of radius >= 2 voxels"
    err = float(np.median(np.abs(a["rad"][big] - a["true_r"][big]) / a["true_r"][big]))
    assert err <= 0.10, f"median radius error {100 * err:.1f} % in vessels of radius >= 2 voxels (need <= 10 %)"


def test_almost_every_true_branch_is_found(phantom_vessels):
    """A missed branch is a missing outlet in the flow network.

    Judged on the part of each true branch at least 5 mm inside the MRA slab: where the slab
    cuts a vessel, the image (and so any segmentation) truncates it, and the centerline
    ends a radius short of the cut.
    """
    mra = phantom_vessels["mra"]
    ours = {}
    for vtype in (0, 1):
        pts, _ = _points_radius(phantom_vessels["centerlines"], vtype)
        ours[vtype] = cKDTree(pts) if len(pts) else None
    total = found = 0
    missed = []
    for p, r, t in phantom_vessels["tubes_mra"]:
        ok = _inside(mra, p, margin_mm=5.0)
        p, r = p[ok], r[ok]
        if len(p) < 2 or np.linalg.norm(np.diff(p, axis=0), axis=1).sum() <= 5.0 or ours[t] is None:
            continue
        total += 1
        d, _ = ours[t].query(p)
        if np.mean(d <= np.maximum(r, 1.0)) >= 0.5:
            found += 1
        else:
            missed.append((t, round(float(np.median(r)), 2), round(float(np.mean(d <= np.maximum(r, 1.0))), 2), round(float(np.median(d)), 1)))
    assert total > 10, "too few true branches in the MRA field of view to judge"
    assert found >= 0.95 * total, f"{found}/{total} true branches longer than 5 mm found; missed (type, radius mm, fraction near, median distance mm): {missed[:12]}"


def test_each_cell_runs_node_to_node_and_carries_radius_type_and_branch_id(phantom_vessels):
    """Downstream (graph, hex mesh, Slicer curves) rely on the centerline file contract."""
    cl = phantom_vessels["centerlines"]
    assert cl.GetPointData().GetArray("Radius") is not None, "the centerline carries no radius"
    for name in ("Type", "BranchId"):
        assert cl.GetCellData().GetArray(name) is not None, f"the centerline has no cell data {name!r}"
    from BrainMeshLib.vessels.graph import VesselGraph
    g = VesselGraph.from_polydata(cl)
    shared = sum(1 for n in g.nodes if n.degree >= 3)
    assert shared >= 5, f"only {shared} bifurcation nodes: branches do not share their junction points"
    rad = numpy_support.vtk_to_numpy(cl.GetPointData().GetArray("Radius"))
    assert np.all(rad > 0), "a centerline point has no positive radius"


def test_the_branch_table_has_the_design_columns(phantom_vessels):
    """branches.tsv is read by people and by Slicer: the docs/DESIGN.md columns must be there."""
    text = (phantom_vessels["out"] / "branches.tsv").read_text(encoding="utf-8").splitlines()
    header = text[0].split("\t")
    for col in ("branch_id", "system", "start_node", "end_node", "kind", "length_mm",
                "mean_radius_mm", "min_radius_mm", "tortuosity"):
        assert col in header, f"branches.tsv lacks the column {col}"
    kinds = {row.split("\t")[header.index("kind")] for row in text[1:]}
    assert kinds <= {"bifurcation-bifurcation", "bifurcation-terminal", "terminal-terminal"}, f"unknown kinds {kinds}"
    tort = np.array([float(row.split("\t")[header.index("tortuosity")]) for row in text[1:]])
    assert np.all(tort[np.isfinite(tort)] >= 1.0 - 1e-6), "a tortuosity below 1 (length shorter than chord)"


def test_a_picture_of_the_real_tree_with_its_centerline(chris_vessels, output_dir):
    """A person checks the real result by eye: MIP of the TOF with the centerlines drawn."""
    import SimpleITK as sitk
    from skimage.draw import line
    from skimage.io import imsave
    mra = chris_vessels["mra"]
    a = sitk.GetArrayFromImage(mra).astype(float)
    mip = (255 * np.sqrt(a.max(axis=0) / max(a.max(), 1))).astype(np.uint8)
    rgb = np.stack([mip] * 3, -1)
    cl = chris_vessels["centerlines"]
    pts = numpy_support.vtk_to_numpy(cl.GetPoints().GetData())
    idx = np.array([mra.TransformPhysicalPointToContinuousIndex(tuple(map(float, p))) for p in pts])
    colors = [(255, 60, 60), (60, 255, 60), (60, 160, 255), (255, 255, 0), (255, 0, 255), (0, 255, 255)]
    drawn = 0
    for c in range(cl.GetNumberOfCells()):
        ids = cl.GetCell(c).GetPointIds()
        ii = [ids.GetId(k) for k in range(ids.GetNumberOfIds())]
        for p0, p1 in zip(ii[:-1], ii[1:]):
            rr, cc = line(int(round(idx[p0, 1])), int(round(idx[p0, 0])), int(round(idx[p1, 1])), int(round(idx[p1, 0])))
            ok = (rr >= 0) & (rr < rgb.shape[0]) & (cc >= 0) & (cc < rgb.shape[1])
            rgb[rr[ok], cc[ok]] = colors[c % len(colors)]
            drawn += int(ok.sum())
    path = output_dir / "vessels_chris_mip_centerlines.png"
    imsave(str(path), np.kron(rgb[::-1], np.ones((2, 2, 1), np.uint8)), check_contrast=False)
    assert path.stat().st_size > 0 and drawn > 500, "the centerline does not show on the picture"


def _tube_mask(segments, radius_mm: float, size=(80, 60, 40), spacing_mm: float = 0.5):
    """Binary image (origin 0, identity direction) of round tubes along straight segments."""
    import SimpleITK as sitk
    zyx = np.indices(size[::-1]).reshape(3, -1).T
    xyz = zyx[:, ::-1] * spacing_mm
    inside = np.zeros(len(xyz), bool)
    for a, b in segments:
        a, b = np.asarray(a, float), np.asarray(b, float)
        t = np.clip((xyz - a) @ (b - a) / np.dot(b - a, b - a), 0, 1)
        inside |= np.linalg.norm(xyz - (a + t[:, None] * (b - a)), axis=1) <= radius_mm
    img = sitk.GetImageFromArray(inside.reshape(size[::-1]).astype(np.uint8))
    img.SetSpacing((spacing_mm,) * 3)
    return img


def _straight_piece(a, b, radius_mm: float, step_mm: float = 0.5):
    """One branch list (as split_into_branches returns) for a straight centerline a -> b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = int(np.linalg.norm(b - a) / step_mm) + 1
    p = a + np.linspace(0, 1, n)[:, None] * (b - a)
    return ([p[1:-1]], [np.full(n - 2, radius_mm)], [(0, 1)], np.stack([a, b]), np.array([radius_mm, radius_mm]))


def test_a_branch_no_centerline_reaches_is_recovered_and_joined_to_the_tree():
    """A side branch VMTK could not trace must still reach the flow network, attached at a junction.

    A T of tubes (radius 1.5 mm): the given centerline runs along the bar only; the stem must
    come back as a branch from a new bifurcation on the bar to the stem's tip, along its axis.
    """
    from BrainMeshLib.vessels.centerline_recovery import recover_uncovered_branches
    from BrainMeshLib.vessels.centerlines import branches_to_polydata
    from BrainMeshLib.vessels.graph import VesselGraph
    r = 1.5
    mask = _tube_mask([((3, 10.2, 10.1), (37, 10.2, 10.1)), ((20.15, 10.2, 10.1), (20.15, 27, 10.1))], r)
    pieces, notes = recover_uncovered_branches([_straight_piece((4.5, 10.2, 10.1), (35.5, 10.2, 10.1), r)], mask)
    assert any(n.startswith("recovered") for n in notes), f"the stem was not recovered: {notes}"
    g = VesselGraph.from_polydata(branches_to_polydata([(0, pieces)]))
    assert len(g.components()) == 1, "the recovered stem is not joined to the tree"
    assert sum(1 for n in g.nodes if n.degree == 3) == 1, "the stem does not meet the bar at one bifurcation"
    ours = np.concatenate([s.points for s in g.segments])
    rad = np.concatenate([s.radii for s in g.segments])
    axis = np.stack([np.full(25, 20.15), np.linspace(12.0, 25.0, 25), np.full(25, 10.1)], 1)
    d, _ = cKDTree(ours).query(axis)
    assert np.all(d <= 0.5), f"the recovered stem strays {d.max():.2f} mm from the true axis (need <= one voxel, 0.5 mm)"
    stem = (ours[:, 1] > 13.0) & (ours[:, 1] < 25.0)
    err = float(np.median(np.abs(rad[stem] - r)))
    assert err <= 0.25, f"median radius error {err:.2f} mm on the recovered stem (need <= half a voxel, 0.25 mm)"


def test_the_missing_edge_of_a_loop_is_recovered_and_closes_the_loop():
    """A communicating artery closes a loop and has no end point, so tracing to the ends never walks it.

    A square ring of tubes: the given centerline runs along three sides, the fourth side
    (no skeleton end point on it) must be added between the two existing ends, making a loop.
    """
    from BrainMeshLib.vessels.centerline_recovery import recover_uncovered_branches
    from BrainMeshLib.vessels.centerlines import branches_to_polydata
    from BrainMeshLib.vessels.graph import VesselGraph
    r = 1.2
    c = [(5, 5, 10), (35, 5, 10), (35, 25, 10), (5, 25, 10)]
    mask = _tube_mask([(c[k], c[(k + 1) % 4]) for k in range(4)], r)
    pieces = [_straight_piece(c[0], c[1], r)]
    for k in (1, 2):                                  # three sides, node to node
        b, rr, e, npts, nr = _straight_piece(c[k], c[k + 1], r)
        pieces[0][0].append(b[0])
        pieces[0][1].append(rr[0])
        pieces[0][2].append((k, k + 1))
        pieces[0] = pieces[0][:3] + (np.concatenate([pieces[0][3], [np.asarray(c[k + 1], float)]]),
                                     np.concatenate([pieces[0][4], [r]]))
    pieces, notes = recover_uncovered_branches(pieces, mask)
    assert any("loop edge" in n for n in notes), f"the fourth side was not recovered as a loop edge: {notes}"
    g = VesselGraph.from_polydata(branches_to_polydata([(0, pieces)]))
    assert len(g.components()) == 1, "the loop edge is not joined to the tree"
    assert not any(n.degree == 1 for n in g.nodes), "the ring still has an open end: the loop is not closed"
    axis = np.stack([np.full(20, 5.0), np.linspace(8.0, 22.0, 20), np.full(20, 10.0)], 1)
    d, _ = cKDTree(np.concatenate([s.points for s in g.segments])).query(axis)
    assert np.all(d <= 0.5), f"the recovered loop edge strays {d.max():.2f} mm from the true axis"
