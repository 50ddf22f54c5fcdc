"""Compartment surfaces: closed, manifold, non-intersecting, nested with a gap, true to the labels.

The surfaces stage runs once per data set (``brainmesh surfaces`` through run_surfaces: the
phantom's truth labels, and a label map made from the Seg3D real head masks) and every test
reads that one result. test_volume_mesh.py and test_report.py reuse it (same process cache).
"""

import functools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from conftest import ROOT, real_data

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.workflow.pipeline import run_surfaces
from BrainMeshLib.core.progress import silent
from BrainMeshLib.surfaces.checks import check_surfaces
from BrainMeshLib.surfaces.arrays import signed_volume_mm3
from BrainMeshLib.surfaces.extraction import extract_surfaces
from BrainMeshLib.surfaces.fields import tissue_map
from BrainMeshLib.surfaces.tree import surface_label_sets

GAP_MM = 0.2
#: voxel size of the label map made from the Seg3D masks (coarser than the 1 mm scan, for speed)
SEG3D_SPACING_MM = 2.0


# ------------------------------------------------------------------ shared, computed once

@functools.lru_cache(maxsize=None)
def surfaces_run(labels_path: str) -> dict:
    """run_surfaces on a label map file, once per process (outputs in a folder beside it)."""
    import tempfile
    out_dir = Path(tempfile.mkdtemp(prefix="surfaces_", dir=Path(labels_path).parent.parent))
    return run_surfaces(labels_path, out_dir, progress=silent())


def seg3d_label_map(spacing_mm: float = SEG3D_SPACING_MM) -> sitk.Image:
    """A label map of a real head from the Seg3D tutorial masks (not from our segmentation).

    Brain.nrrd (intracranial) and Skull.nrrd are resampled (nearest neighbour, physical space)
    onto a grid of *spacing_mm* covering the T1; scalp = head foreground of the T1 (Otsu,
    closed, holes filled per slice) minus skull and brain; inside the brain, a three-class
    Otsu of the smoothed T1 gives CSF, grey and white matter.
    """
    from scipy import ndimage as ndi
    from skimage.filters import threshold_multiotsu
    folder = real_data("seg3d_mit")
    t1 = sitk.ReadImage(str(folder / "MR_T1_wholehead.nii.gz"), sitk.sitkFloat32)
    size = [int(round(n * s / spacing_mm)) for n, s in zip(t1.GetSize(), t1.GetSpacing())]
    grid = sitk.Resample(t1, size, sitk.Transform(), sitk.sitkLinear, t1.GetOrigin(),
                         (spacing_mm,) * 3, t1.GetDirection(), 0.0, sitk.sitkFloat32)

    def mask(name):
        m = sitk.Resample(sitk.ReadImage(str(folder / name)), grid, sitk.Transform(),
                          sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
        return sitk.GetArrayFromImage(m) > 0

    brain, skull = mask("Brain.nrrd"), mask("Skull.nrrd")
    smooth = sitk.SmoothingRecursiveGaussian(grid, 2.0)
    head = (sitk.GetArrayFromImage(sitk.OtsuThreshold(smooth, 0, 1)) > 0) | brain | skull
    head = ndi.binary_closing(head, iterations=2)
    for z in range(head.shape[0]):
        head[z] = ndi.binary_fill_holes(head[z])
    lab, _ = ndi.label(head)
    head = lab == np.argmax(np.bincount(lab.ravel())[1:]) + 1
    t = sitk.GetArrayFromImage(sitk.SmoothingRecursiveGaussian(grid, 1.0))
    thresholds = threshold_multiotsu(t[brain], 3)
    out = np.zeros(t.shape, np.uint8)
    out[head] = L.SCALP
    out[skull] = L.SKULL
    out[brain] = L.CSF
    out[brain & (t > thresholds[0])] = L.GREY_MATTER
    out[brain & (t > thresholds[1])] = L.WHITE_MATTER
    image = sitk.GetImageFromArray(out)
    image.CopyInformation(grid)
    return image


@pytest.fixture(scope="module")
def phantom_run(phantom_dir, tmp_path_factory):
    return surfaces_run(str(phantom_dir / "truth" / "labels.nii.gz"))


@pytest.fixture(scope="module")
def phantom_truth(phantom_dir):
    return sitk.ReadImage(str(phantom_dir / "truth" / "labels.nii.gz"), sitk.sitkUInt8)


@pytest.fixture(scope="module")
def seg3d_run():
    """Surfaces and checks of the real head (Seg3D masks at 2 mm; the tet mesh is not built here)."""
    surfaces = extract_surfaces(seg3d_label_map(), gap_mm=GAP_MM)
    return {"surfaces": surfaces, "checks": check_surfaces(surfaces, gap_mm=GAP_MM)}


# ------------------------------------------------------------------ phantom

def test_every_phantom_surface_is_closed_manifold_and_free_of_self_intersections(phantom_run):
    """A mesher or a solver given a surface with a hole, a fin or a fold fails or leaks."""
    report = phantom_run["checks"]["surfaces"]
    assert set(report) >= {"scalp", "skull", "csf", "grey_matter", "white_matter"}, \
        f"surfaces missing: only {sorted(report)}"
    for name, r in report.items():
        assert r["boundary_edges"] == 0, f"{name} has {r['boundary_edges']} boundary edges: not closed"
        assert r["nonmanifold_edges"] == 0, f"{name} has {r['nonmanifold_edges']} non-manifold edges"
        assert r["self_intersections"] == 0, f"{name} folds through itself {r['self_intersections']} times"


def test_phantom_surfaces_never_meet_and_keep_the_minimum_gap(phantom_run):
    """Touching or crossing compartment surfaces crash TetGen and short-circuit simulations."""
    pairs = phantom_run["checks"]["pairs"]
    assert pairs, "no pair of nested surfaces was checked"
    for p in pairs:
        assert p["intersections"] == 0, f"{p['a']} and {p['b']} cross each other ({p['intersections']} triangle pairs)"
        assert p["min_distance_mm"] >= GAP_MM, \
            f"{p['a']} and {p['b']} come {p['min_distance_mm']:.3f} mm close, under the {GAP_MM} mm gap"
        assert p["inside"], f"{p['b']} is not inside {p['a']}"


def test_each_phantom_surface_encloses_its_truth_volume_within_3_percent(phantom_run, phantom_truth):
    """Volumes computed from the meshes (brain, intracranial...) must match the anatomy."""
    arr = sitk.GetArrayFromImage(phantom_truth)
    tissue = tissue_map(arr, np.asarray(phantom_truth.GetSpacing())[::-1])
    voxel = float(np.prod(phantom_truth.GetSpacing()))
    tree = surface_label_sets(np.unique(tissue))
    for name, poly in phantom_run["surfaces"].items():
        truth = np.isin(tissue, tree[name]["union"]).sum() * voxel
        err = signed_volume_mm3(poly) / truth - 1
        assert abs(err) <= 0.03, f"{name} surface encloses {100 * err:+.1f} % of its truth volume"


def test_phantom_surfaces_lie_within_half_a_millimetre_of_the_truth_surface(phantom_run, phantom_truth):
    """A smoothed surface that drifts from the labelled boundary misplaces the tissue interface:
    a pial surface that bridges the sulci or a white-matter surface that rounds off the gyral
    blades gives a simulation the wrong conductor where the current flows."""
    from BrainMeshLib.surfaces.arrays import clean_triangles, polydata_arrays
    from BrainMeshLib.surfaces.contouring import _contour
    from BrainMeshLib.surfaces.distances import point_to_surface_mm
    arr = sitk.GetArrayFromImage(phantom_truth)
    spacing = np.asarray(phantom_truth.GetSpacing())[::-1]
    tissue = np.pad(tissue_map(arr, spacing), 2)
    tree = surface_label_sets(np.unique(tissue))
    means = {}
    for name in ("scalp", "skull", "csf", "grey_matter", "white_matter"):
        poly = phantom_run["surfaces"][name]
        mask = np.isin(tissue, tree[name]["union"]).astype(np.float32)
        truth = clean_triangles(_contour(mask - 0.5, spacing, np.array([-2, -2, -2]), phantom_truth))
        pts, _ = polydata_arrays(poly)
        tpts, _ = polydata_arrays(truth)
        means[name] = 0.5 * (point_to_surface_mm(pts, truth).mean() + point_to_surface_mm(tpts, poly).mean())
    far = {k: round(v, 2) for k, v in means.items() if v > 0.5}
    assert not far, f"mean distance to the truth surface above 0.5 mm: {far} (all: {means})"


def _smallest_angles_deg(poly):
    from BrainMeshLib.surfaces.arrays import polydata_arrays
    pts, tris = polydata_arrays(poly)
    p = pts[tris]
    angles = []
    for k in range(3):
        u, v = p[:, (k + 1) % 3] - p[:, k], p[:, (k + 2) % 3] - p[:, k]
        cos = np.einsum("ij,ij->i", u, v) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    edges = np.linalg.norm(p - p[:, [1, 2, 0]], axis=2)
    return np.min(angles, axis=0), edges


def test_surface_triangles_are_near_equilateral_and_of_the_target_size(phantom_run):
    """The tetrahedral mesher keeps every surface vertex: a needle or a tiny edge on a surface
    becomes a sliver tetrahedron that no refinement removes (the marching-cubes surfaces had
    7-12 % of triangles with an angle under 20 degrees). A face angle A forces a radius-edge
    ratio of at least 1 / (2 sin A) on the tetrahedra beside it: under 14.5 degrees, over the
    bound of 2. (1.5 mm phantom: at most 0.06 % of a surface's triangles under 14.5 degrees,
    0.13 % under 20, white matter; every other surface none under 14.5.)"""
    for name, poly in phantom_run["surfaces"].items():
        smallest, edges = _smallest_angles_deg(poly)
        needles = float(np.mean(smallest < 20.0))
        assert needles <= 0.003, f"{name}: {100 * needles:.2f} % of its triangles have an angle under 20 degrees"
        forcing = float(np.mean(smallest < 14.5))
        assert forcing <= 0.001, (f"{name}: {100 * forcing:.2f} % of its triangles have an angle under "
                                  f"14.5 degrees, each forcing a tetrahedron over radius-edge 2")
        if name not in ("grey_matter", "white_matter"):
            assert smallest.min() >= 14.5, (f"{name}: a triangle with a {smallest.min():.1f} degree angle "
                                            f"forces a tetrahedron over radius-edge 2")
        if name in ("scalp", "skull", "csf"):
            median = float(np.median(edges))
            assert 1.5 <= median <= 2.5, f"{name}: median edge {median:.2f} mm, not about the 2 mm target"


def test_smoothing_keeps_the_volume_within_2_percent(phantom_run):
    """Laplacian smoothing shrinks a brain by several percent; windowed sinc must not."""
    changes = {name: poly.GetFieldData().GetArray("SmoothingVolumeChange").GetValue(0)
               for name, poly in phantom_run["surfaces"].items()}
    big = {k: f"{100 * v:+.1f} %" for k, v in changes.items() if abs(v) > 0.02}
    assert not big, f"smoothing changed these volumes by more than 2 %: {big}"


def test_normals_face_outward_and_the_brain_is_one_piece(phantom_run):
    """Inward normals flip every flux and light a model from inside in Slicer."""
    for name, r in phantom_run["checks"]["surfaces"].items():
        assert r["enclosed_volume_mm3"] > 0, f"{name}: normals face inward"
    for name in ("scalp", "skull", "csf"):
        n = phantom_run["checks"]["surfaces"][name]["components"]
        assert n == 1, f"{name} is in {n} pieces"


def test_surface_biometrics_give_areas_and_volumes_with_references(phantom_run):
    """The areas are what Table 1 of Hsu et al. compares; a missing reference must say so."""
    rows = {(r["structure"], r["quantity"]): r for r in phantom_run["biometrics_rows"]}
    scalp = rows[("scalp", "surface_area")]
    assert scalp["unit"] == "cm2" and scalp["value"] > 0, "no scalp area"
    assert scalp["reference_low"] is not None and scalp["status"] in ("in-range", "out-of-range"), \
        "the scalp area carries no reference"
    pial = rows[("grey_matter", "surface_area")]["value"]
    white = rows[("white_matter", "surface_area")]["value"]
    assert pial > 0 and white > 0, "pial or white surface area missing"
    vol = rows[("csf", "enclosed_volume")]
    assert vol["unit"] == "ml" and 500 < vol["value"] < 2500, \
        f"intracranial volume {vol['value']} ml is not that of a head"


def test_the_stage_writes_every_surface_file(phantom_run):
    """Slicer, gmsh, printers and VR viewers each read one of these files."""
    files = phantom_run["files"]
    for name in phantom_run["surfaces"]:
        for ext in ("vtp", "stl"):
            key = f"surfaces/{name}.{ext}" if ext == "vtp" else f"{name}.stl"
            assert key in files and Path(files[key]).stat().st_size > 0, f"{name}.{ext} not written"
    for key in ("head_mesh.vtu", "head_mesh.msh", "mesh_quality.tsv", "head.obj", "head.gltf"):
        assert Path(files[key]).stat().st_size > 0, f"{key} not written"
    assert Path(files["head.obj"]).with_suffix(".mtl").is_file(), "head.mtl (colors) not written"


# ------------------------------------------------------------------ real head

def test_real_head_surfaces_are_closed_disjoint_and_keep_the_gap(seg3d_run):
    """The Seg3D head has thin skull and CSF and brain touching bone: the gap must be enforced."""
    checks = seg3d_run["checks"]
    for name, r in checks["surfaces"].items():
        assert r["boundary_edges"] == 0 and r["nonmanifold_edges"] == 0, \
            f"real head {name}: {r['boundary_edges']} boundary, {r['nonmanifold_edges']} non-manifold edges"
        assert r["self_intersections"] == 0, f"real head {name} folds through itself"
    for p in checks["pairs"]:
        assert p["intersections"] == 0, f"real head: {p['a']} and {p['b']} cross"
        assert p["min_distance_mm"] >= GAP_MM, \
            f"real head: {p['a']} and {p['b']} are {p['min_distance_mm']:.3f} mm apart"
    assert checks["ok"], "; ".join(checks["problems"])


# ------------------------------------------------------------------ synthetic contact, bad input

def test_labels_that_touch_get_surfaces_a_gap_apart():
    """White matter touching the scalp (no layer between) must still give disjoint surfaces."""
    n, s = 40, 1.0
    z, y, x = np.mgrid[:n, :n, :n].astype(float)
    r = np.sqrt((x - 20) ** 2 + (y - 20) ** 2 + (z - 20) ** 2)
    arr = np.zeros((n, n, n), np.uint8)
    arr[r < 15] = L.SCALP
    arr[r < 9] = L.GREY_MATTER
    arr[(r < 9) & (x > 20)] = L.WHITE_MATTER      # white matter reaches the grey surface
    arr[(r < 15) & (r >= 9) & (x > 33)] = L.GREY_MATTER   # grey matter touches the outside
    image = sitk.GetImageFromArray(arr)
    image.SetSpacing((s, s, s))
    surfaces = extract_surfaces(image, gap_mm=GAP_MM)
    report = check_surfaces(surfaces, gap_mm=GAP_MM)
    assert report["ok"], "touching labels gave bad surfaces: " + "; ".join(report["problems"])


def test_the_implicit_field_says_inside_where_the_surface_encloses_on_an_oblique_grid():
    """The remeshing finds thin parts from each surface's field (field_inside): the field must
    be read at the same physical place the surface was contoured from, on any grid orientation,
    origin and anisotropic spacing, or thin sheets would be missed and coarse chords cut them."""
    from BrainMeshLib.core.masks import bounding_box
    from BrainMeshLib.surfaces.arrays import polydata_arrays
    from BrainMeshLib.surfaces.contouring import coarse_steps, field_inside, tetra_surface
    from BrainMeshLib.surfaces.fields import implicit_field, to_contour_grid
    from BrainMeshLib.surfaces.remeshing import _vertex_normals_of
    shape, spacing_xyz = (36, 30, 40), (0.9, 1.2, 1.0)         # (z, y, x) and (x, y, z)
    image = sitk.Image(shape[2], shape[1], shape[0], sitk.sitkUInt8)
    image.SetSpacing(spacing_xyz)
    image.SetOrigin((12.0, -30.0, 7.5))
    image.SetDirection((0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0))   # permuted, flipped
    z, y, x = np.mgrid[:shape[0], :shape[1], :shape[2]]
    index = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1).astype(float)
    phys = np.asarray(image.GetOrigin()) + (index * spacing_xyz) @ np.asarray(image.GetDirection()).reshape(3, 3).T
    centre = phys.mean(axis=0)
    mask = (np.linalg.norm(phys - centre, axis=1) < 11.0).reshape(shape)
    pad = 6
    spacing_zyx = np.asarray(spacing_xyz)[::-1]
    steps = coarse_steps(spacing_zyx, 1.5)
    padded = np.pad(mask, pad)
    box = bounding_box(padded, pad - 1)[0]
    field, cbox = to_contour_grid(implicit_field(padded[box], spacing_zyx, 0.4), box, steps)
    surface = tetra_surface(field, cbox, steps, spacing_zyx, pad, image)
    pts, tris = polydata_arrays(surface)
    radius = np.linalg.norm(pts - centre, axis=1)
    assert abs(radius.mean() - 11.0) < 0.6, f"the test sphere came out {radius.mean():.2f} mm, not 11"
    inside = field_inside(field, cbox, steps, spacing_zyx, pad, image)
    normals = _vertex_normals_of(pts, tris)
    inward, outward = inside(pts - 0.6 * normals), inside(pts + 0.6 * normals)
    assert inward.mean() > 0.99 and outward.mean() < 0.01, (
        f"0.6 mm inside the surface the field says inside for {100 * inward.mean():.1f} % of the "
        f"points, 0.6 mm outside for {100 * outward.mean():.1f} %: field and surface disagree")
    assert inside(centre[None])[0] and not inside((centre + 30.0)[None])[0]


def test_a_label_map_with_foreign_values_is_refused_and_nothing_is_written(tmp_path):
    """A probability map or a FreeSurfer aseg given by mistake must fail clearly, not mesh."""
    arr = np.zeros((20, 20, 20), np.uint8)
    arr[5:15, 5:15, 5:15] = 42
    path = tmp_path / "aseg.nii.gz"
    sitk.WriteImage(sitk.GetImageFromArray(arr), str(path))
    before = path.read_bytes()
    with pytest.raises(InputError, match="not BrainMesh labels"):
        run_surfaces(path, tmp_path / "out")
    assert not (tmp_path / "out").exists(), "output written for a refused input"
    assert path.read_bytes() == before, "the input was modified"


def test_the_cli_exits_2_with_one_line_for_a_blank_label_map(tmp_path):
    """Batch scripts rely on exit 2 and one readable line for bad input."""
    path = tmp_path / "blank.nii.gz"
    sitk.WriteImage(sitk.Image(16, 16, 16, sitk.sitkUInt8), str(path))
    proc = subprocess.run([sys.executable, "-m", "BrainMeshLib.cli", "surfaces", "--labels", str(path),
                           "--out", str(tmp_path / "out"), "--quiet"],
                          capture_output=True, text=True, encoding="utf-8", errors="replace", cwd=ROOT / "BrainMeshModule")
    assert proc.returncode == 2, f"exit {proc.returncode}: {proc.stderr}"
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, f"not one line: {proc.stderr!r}"
    assert not (tmp_path / "out").exists(), "output written for a refused input"


def test_vertices_moved_across_a_thin_sheet_go_back_and_the_others_stay():
    """The remeshing's relaxation can push a vertex through a sheet thinner than a triangle
    (a gyral blade of white matter); such crossings must be undone where they are, without
    giving back the relaxation everywhere else."""
    from BrainMeshLib.surfaces.checks import self_intersecting_pairs
    from BrainMeshLib.surfaces.arrays import polydata_from_arrays
    from BrainMeshLib.surfaces.contouring import marching_tetrahedra
    from BrainMeshLib.surfaces.remeshing import _untangled
    h = 0.5                                                   # grid step (mm)
    z, y, x = (np.mgrid[:9, :49, :49] - np.array([4, 24, 24])[:, None, None, None]) * h
    field = np.maximum(np.maximum(np.abs(x) - 10.0, np.abs(y) - 10.0), np.abs(z) - 0.6)
    points, tris = marching_tetrahedra(field, min_abs=0.05)
    before = points * h                                       # a closed slab 1.2 mm thick
    after = before.copy()
    centre = before.mean(axis=0)
    top = (before[:, 0] > centre[0] + 0.3) & (np.linalg.norm(before[:, 1:] - centre[1:], axis=1) < 3.0)
    after[top, 0] -= 1.6                                      # through the bottom face
    far = np.linalg.norm(before[:, 1:] - centre[1:], axis=1) > 6.0
    after[far] += 0.01                                        # a harmless move elsewhere
    assert len(self_intersecting_pairs(polydata_from_arrays(after, tris))[0]) > 0, \
        "the test must start with crossings"
    fixed = _untangled(before, after, tris)
    left = len(self_intersecting_pairs(polydata_from_arrays(fixed, tris))[0])
    assert left == 0, f"{left} crossing triangle pairs left after undoing the moves"
    assert np.allclose(fixed[far], after[far]), "moves far from the crossings were undone too"
    assert np.allclose(fixed[top], before[top]), "the vertices pushed through stayed there"


def test_the_gap_search_finds_the_same_vertices_as_exact_distances():
    """The exact checks give back every mended patch whose vertices come closer than the gap
    to the next surface: a vertex the search misses would leave surfaces closer than the
    gap (or crossing) in the mesh; one it finds wrongly gives back mending for nothing."""
    from BrainMeshLib.surfaces.arrays import polydata_arrays, polydata_from_arrays
    from BrainMeshLib.surfaces.distances import near_vertices
    import vtk

    def sphere(radius_mm, resolution):
        src = vtk.vtkSphereSource()
        src.SetRadius(radius_mm)
        src.SetThetaResolution(resolution)
        src.SetPhiResolution(resolution)
        src.Update()
        return polydata_arrays(src.GetOutput())

    within_mm = GAP_MM
    inner = polydata_from_arrays(*sphere(10.0, 90))
    p, t = sphere(1.0, 120)
    # outer shell 0.25 mm out, a bump coming in towards the inner sphere and through it
    # (0.3 mm inside at its top), and a slow wave that puts many vertices near the threshold
    up = p[:, 2]
    radius = (10.0 + within_mm + 0.05 + 0.04 * np.sin(7 * np.arctan2(p[:, 1], p[:, 0]))
              - 0.55 * np.exp(-((1.0 - up) / 0.08) ** 2))
    outer = polydata_from_arrays(p * radius[:, None], t)
    points, _ = polydata_arrays(outer)
    locator = vtk.vtkCellLocator()
    locator.SetDataSet(inner)
    locator.BuildLocator()
    closest, cell, sub, d2 = [0.0, 0.0, 0.0], vtk.reference(0), vtk.reference(0), vtk.reference(0.0)
    exact = np.empty(len(points))
    for i, q in enumerate(points):
        locator.FindClosestPoint(q.tolist(), closest, cell, sub, d2)
        exact[i] = np.sqrt(d2.get())
    found = np.zeros(len(points), dtype=bool)
    found[near_vertices(outer, inner, within_mm)] = True
    truth = exact < within_mm
    band = np.abs(exact - within_mm) <= 1e-3 * within_mm     # the documented float32 margin
    assert truth.sum() > 20 and (~truth).sum() > 20, \
        f"the test needs vertices on both sides of the gap: {truth.sum()} near, {(~truth).sum()} far"
    assert (np.abs(exact - within_mm) < 0.1 * within_mm).sum() > 50, \
        "the test needs many vertices near the threshold"
    crossing = exact < 0.1 * within_mm
    assert crossing.sum() > 10 and found[crossing].all(), \
        f"of {crossing.sum()} vertices where the bump goes through the inner sphere, " \
        f"{(~found[crossing]).sum()} were not found"
    missed = np.flatnonzero(truth & ~found & ~band)
    wrong = np.flatnonzero(found & ~truth & ~band)
    assert len(missed) == 0, (f"{len(missed)} vertices closer than {within_mm} mm missed, "
                              f"exact distances {np.round(exact[missed][:5], 4)} mm")
    assert len(wrong) == 0, (f"{len(wrong)} vertices found that are farther than {within_mm} mm, "
                             f"exact distances {np.round(exact[wrong][:5], 4)} mm")
    # the other way round too: inner vertices near the outer surface (the bump's top)
    back = near_vertices(inner, outer, within_mm)
    assert len(back) > 0, "no inner vertex found near the bump that goes through it"


def test_meshes_of_one_triangulation_share_its_topology_but_each_has_its_own_points():
    """The exact checks ask for MeshLib meshes of one triangulation with moved vertices, round
    after round; the topology is built once and copied. A copy that kept the first points, or
    shared them with another copy, would check a geometry other than the one written."""
    import meshlib.mrmeshnumpy as mn
    from BrainMeshLib.surfaces.checks import self_intersecting_pairs
    from BrainMeshLib.surfaces.arrays import polydata_arrays, polydata_from_arrays
    from BrainMeshLib.surfaces.cache import _TOPOLOGY_CACHE, meshlib_mesh
    from test_volume_mesh import _icosphere
    p, t = polydata_arrays(_icosphere(10.0, 3))
    _TOPOLOGY_CACHE.clear()
    first = meshlib_mesh(p, t)
    moved = p.copy()
    moved[0] *= -1.3                      # one vertex pushed through the far side: its faces cross it
    second = meshlib_mesh(moved, t)
    assert len(_TOPOLOGY_CACHE) == 1, "the second mesh of the same triangulation was built anew"
    assert np.allclose(mn.getNumpyVerts(first), p, atol=1e-5)
    assert np.allclose(mn.getNumpyVerts(second), moved, atol=1e-5), "the copy kept the first points"
    assert np.array_equal(mn.getNumpyFaces(second.topology), t)
    second.points.vec = mn.fromNumpyArray(np.ascontiguousarray(p + 1.0, dtype=np.float32))
    assert np.allclose(mn.getNumpyVerts(first), p, atol=1e-5), "two copies share their points"
    # the checks see each geometry: the sphere is clean, the pulled vertex makes crossings
    assert len(self_intersecting_pairs(polydata_from_arrays(p, t))[0]) == 0
    assert len(self_intersecting_pairs(polydata_from_arrays(moved, t))[0]) > 0


def test_remeshed_vertices_are_matched_to_the_kept_input_vertices_they_sit_on():
    """After remeshing, the vertices of the faces kept as they came are recognised by their
    float32 coordinates (they are held fixed by the relaxation); a vertex anywhere else, or a
    vertex of a face not kept, is no match."""
    from BrainMeshLib.surfaces.remeshing import _kept_vertices
    rng = np.random.default_rng(3)
    points = rng.normal(scale=20.0, size=(400, 3))
    points[7] = (0.0, -5.0, 2.5)
    tris = rng.integers(0, 400, size=(600, 3))
    kept = np.zeros(600, dtype=bool)
    kept[:200] = True
    kept_ids = np.unique(tris[kept])
    other = np.setdiff1d(np.arange(400), kept_ids)
    out = np.concatenate([points[kept_ids[::-1]].astype(np.float32).astype(np.float64),
                          points[other] + 1e-3, [(-0.0, -5.0, 2.5)]])
    got = _kept_vertices(points, tris, kept, out)
    n = len(kept_ids)
    assert np.array_equal(got[:n], kept_ids[::-1])
    assert (got[n:n + len(other)] == -1).all(), "vertices off the kept ones were matched"
    assert got[-1] == (7 if 7 in kept_ids else -1), "-0.0 and 0.0 are the same coordinate"


def test_a_fold_left_by_the_remeshing_is_mended_where_it_is_and_nowhere_else():
    """MeshLib's collapses and flips leave a few triangles folded over their neighbours; the
    remeshing mends them where they are (remeshing the whole surface again folds others
    elsewhere). The mend must leave no crossing, keep the surface closed and on the surface
    it was remeshed from, and leave every vertex away from the fold where it was."""
    from BrainMeshLib.surfaces.checks import edge_counts, self_intersecting_pairs
    from BrainMeshLib.surfaces.arrays import polydata_arrays, polydata_from_arrays
    from BrainMeshLib.surfaces.cache import meshlib_mesh
    from BrainMeshLib.surfaces.remeshing import _kept_vertices, _mend_locally
    from test_volume_mesh import _icosphere
    reference = meshlib_mesh(*polydata_arrays(_icosphere(20.0, 5)))   # the surface remeshed
    p, t = polydata_arrays(_icosphere(20.0, 3))                         # its remeshing, 3 mm edges
    edge = float(np.linalg.norm(p[t[:, 0]] - p[t[:, 1]], axis=1).mean())
    folded = p.copy()
    ring = np.unique(t[(t == 0).any(axis=1)])
    folded[0] = p[0] + 1.6 * (p[ring[ring != 0][0]] - p[0])            # past a neighbour
    i, j = self_intersecting_pairs(polydata_from_arrays(folded, t))
    assert len(i) > 0, "the test must start with a fold"
    out, tris = _mend_locally(folded, t, folded[t[np.concatenate([i, j])].ravel()], reference, edge)
    mended = polydata_from_arrays(out, tris)
    assert len(self_intersecting_pairs(mended)[0]) == 0, "the fold is still there"
    assert edge_counts(mended) == (0, 0), "the mend opened the surface or made it non-manifold"
    radius = np.linalg.norm(out, axis=1)
    assert np.abs(radius - 20.0).max() < 0.05, \
        f"mended vertices left the surface: radius {radius.min():.3f}-{radius.max():.3f} mm"
    far = np.linalg.norm(p - p[0], axis=1) > 6 * edge
    kept = _kept_vertices(folded, t, far[t].all(axis=1), out)
    assert np.isin(np.flatnonzero(far), kept).all(), \
        "vertices far from the fold were moved"


def _spied_remeshing(monkeypatch, point, between: bool):
    """remesh_to_exact on two nested spheres (radius 20 and 17 mm) whose first exact check
    also reports a problem at *point* on the inner one, a problem with the outer sphere when
    *between*, else a fold of its own; the levels and face centres of every whole remeshing
    and the number of local mends are recorded."""
    from BrainMeshLib.surfaces import remeshing as S
    from test_volume_mesh import _icosphere
    # one thread: the remeshings run in this process (on more, in child processes, where the
    # spies' records stay)
    monkeypatch.setenv("BRAINMESH_THREADS", "1")
    calls = {"remesh": [], "mend": 0, "injected": False}
    real_problems, real_remesh, real_mend = S.exact_problems, S._remesh, S._mend_locally

    def problems(current, pairs, gap_mm, changed, self_check=None, between_set=None, **k):
        found = real_problems(current, pairs, gap_mm, changed, self_check=self_check,
                              between=between_set, **k)
        if not calls["injected"]:
            calls["injected"] = True
            found["inner"].append(np.asarray(point, dtype=float).reshape(1, 3))
            if between and between_set is not None:
                between_set.add("inner")
        return found

    def remesh(points, tris, level, *a, **k):
        calls["remesh"].append((level.copy(), points[tris].mean(axis=1)))
        return real_remesh(points, tris, level, *a, **k)

    def mend(*a, **k):
        calls["mend"] += 1
        return real_mend(*a, **k)

    monkeypatch.setattr(S, "exact_problems", lambda *a, between=None, **k: problems(
        *a, between_set=between, **k))
    monkeypatch.setattr(S, "_remesh", remesh)
    monkeypatch.setattr(S, "_mend_locally", mend)
    spheres = {"outer": _icosphere(20.0, 5), "inner": _icosphere(17.0, 5)}
    out, _ = S.remesh_to_exact(spheres, [("outer", "inner")], GAP_MM, 3.0)
    inner = [(lv, c) for lv, c in calls["remesh"] if np.linalg.norm(c, axis=1).max() < 18.5]
    return out, inner, calls["mend"]


def test_a_problem_between_two_surfaces_goes_finer_and_is_not_mended_locally(monkeypatch):
    """A gap or crossing with another surface cannot be widened by a mend that keeps the other
    surface as it is: the surface goes straight to a whole remeshing, finer near the problem
    (and nowhere else); a fold of a surface's own is mended where it is, with no remeshing."""
    point = (0.0, 0.0, 17.0)                     # on the inner sphere
    out, inner, mends = _spied_remeshing(monkeypatch, point, between=True)
    assert mends == 0, "a problem between two surfaces was mended locally"
    assert len(inner) == 2, f"the inner sphere was remeshed {len(inner)} times, not once again"
    level, centres = inner[1]
    d = np.linalg.norm(centres - np.asarray(point), axis=1)
    assert (level[d < 2.0] >= 1).all(), "the faces at the problem did not go finer"
    assert (level[d > 12.0] == 0).all(), "faces far from the problem went finer"
    assert check_surfaces(out, GAP_MM)["ok"]

    out, inner, mends = _spied_remeshing(monkeypatch, point, between=False)
    assert mends == 1, "a fold of the surface's own was not mended where it is"
    assert len(inner) == 1, "a fold of the surface's own remeshed the whole surface again"
    assert check_surfaces(out, GAP_MM)["ok"]


def _blades_label_map(n: int = 64) -> sitk.Image:
    """1 mm labels: a white-matter core in grey matter with eight one-voxel blades radiating from
    it in oblique directions (the gyral white matter of a 1 mm scan), inside a scalp."""
    z, y, x = np.mgrid[:n, :n, :n].astype(float)
    c = (n - 1) / 2
    r = np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2)
    arr = np.zeros((n, n, n), np.uint8)
    arr[r < 30] = L.SCALP
    arr[r < 26] = L.GREY_MATTER
    arr[r < 12] = L.WHITE_MATTER
    for a, b in [(0.0, 0.0), (0.6, 0.3), (1.2, 1.0), (2.0, 0.5), (2.7, 1.3), (3.5, 0.2), (4.3, 0.9), (5.2, 0.4)]:
        normal = np.array([np.cos(a) * np.cos(b), np.sin(a) * np.cos(b), np.sin(b)])
        axis = np.cross(normal, [0, 0, 1.0]) if abs(normal[2]) < 0.9 else np.cross(normal, [1.0, 0, 0])
        axis /= np.linalg.norm(axis)
        d = (x - c) * normal[0] + (y - c) * normal[1] + (z - c) * normal[2]
        along = (x - c) * axis[0] + (y - c) * axis[1] + (z - c) * axis[2]
        arr[(np.abs(d) < 0.5) & (r < 21) & (along > 4)] = L.WHITE_MATTER
    image = sitk.GetImageFromArray(arr)
    image.SetSpacing((1.0, 1.0, 1.0))
    return image


def _share_thinner_than(poly, thickness_mm: float) -> float:
    """Share of the faces from whose centroid the point thickness_mm / 2 inward is outside."""
    from BrainMeshLib.surfaces.arrays import polydata_arrays
    p, t = polydata_arrays(poly)
    fn = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    return 1.0 - _enclosed(p[t].mean(axis=1) - 0.5 * thickness_mm * fn, poly).mean()


def _enclosed(points: np.ndarray, poly) -> np.ndarray:
    """Whether each point (n, 3) lies inside the closed surface *poly* (vtkSelectEnclosedPoints)."""
    import vtk
    from vtk.util import numpy_support as nps
    vp = vtk.vtkPoints()
    vp.SetData(nps.numpy_to_vtk(np.ascontiguousarray(points, dtype=float), deep=True))
    cloud = vtk.vtkPolyData()
    cloud.SetPoints(vp)
    sel = vtk.vtkSelectEnclosedPoints()
    sel.SetInputData(cloud)
    sel.SetSurfaceData(poly)
    sel.SetTolerance(1e-6)
    sel.Update()
    return nps.vtk_to_numpy(sel.GetOutput().GetPointData().GetArray("SelectedPoints")) > 0


def _share_of_blade_voxels_inside(image: sitk.Image, poly) -> float:
    """Share of the blade voxels of :func:`_blades_label_map` (white matter outside the core)
    whose centres lie inside *poly*."""
    arr = sitk.GetArrayFromImage(image)
    n = arr.shape[0]
    z, y, x = np.mgrid[:n, :n, :n].astype(float)
    c = (n - 1) / 2
    r = np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2)
    idx = np.argwhere((arr == L.WHITE_MATTER) & (r > 14))[:, ::-1].astype(float)
    pts = np.array([image.TransformContinuousIndexToPhysicalPoint(tuple(v)) for v in idx])
    return float(_enclosed(pts, poly).mean())


def test_one_voxel_white_matter_blades_keep_a_thickness_the_contouring_grid_resolves():
    """1 mm labels are contoured on a 1.75 mm grid: a one-voxel blade falls between its nodes
    and comes out in pieces or as slivers under half a millimetre, whose needle triangles make
    tetrahedra over the quality bounds. The white-matter field is thickened where it is thin
    (thicken_thin_parts), so the blades keep 2 mm and the volume stays the label volume."""
    from BrainMeshLib.surfaces.contouring import contour_spacing_for
    image = _blades_label_map()
    arr = sitk.GetArrayFromImage(image)
    assert contour_spacing_for(np.ones(3), 2.0) > 1.0, "1 mm labels are no longer contoured coarser"
    thick = extract_surfaces(image, gap_mm=GAP_MM)
    bare = extract_surfaces(image, gap_mm=GAP_MM, min_thickness_mm=0.0)
    report = check_surfaces(thick, gap_mm=GAP_MM)
    assert report["ok"], "; ".join(report["problems"])
    # measured (1.75 mm grid): 47 % of the blade voxels inside the bare surface, 67 % inside
    # the thickened one (1.5 mm grid: 52 / 74 %); 4.0 % of the thickened faces on parts under 1 mm
    kept_bare = _share_of_blade_voxels_inside(image, bare["white_matter"])
    assert kept_bare < 0.55, f"the fixture's blades survive the grid unthickened ({100 * kept_bare:.0f} % inside)"
    kept = _share_of_blade_voxels_inside(image, thick["white_matter"])
    assert kept > 0.62, f"only {100 * kept:.0f} % of the blade voxels are inside the thickened white matter"
    share = _share_thinner_than(thick["white_matter"], 1.0)
    assert share < 0.05, f"{100 * share:.1f} % of the white-matter faces lie on parts under 1 mm thick"
    truth = float((arr == L.WHITE_MATTER).sum())
    err = signed_volume_mm3(thick["white_matter"]) / truth - 1
    assert abs(err) <= 0.03, f"the thickened white matter encloses {100 * err:+.1f} % of its label volume"


def test_thickening_leaves_thick_parts_and_their_surroundings_as_they_were():
    """Only thin parts change: a 20 mm cube's field is the same within 2 mm of its surface
    (farther out it is lowered by half the thickness at most), a one-voxel sheet becomes as
    thick as asked."""
    from BrainMeshLib.surfaces.fields import implicit_field, thicken_thin_parts
    n = 48
    mask = np.zeros((n, n, n), bool)
    mask[6:26, 6:26, 6:26] = True                    # thick
    mask[34, 8:40, 8:40] = True                       # a one-voxel sheet, far from the cube
    spacing = np.array([1.0, 1.0, 1.0])
    phi = implicit_field(mask, spacing, 0.4)
    out = thicken_thin_parts(phi, spacing, 1.0)
    near_cube = np.zeros_like(mask)
    near_cube[4:28, 4:28, 4:28] = True
    assert np.abs(out - phi)[near_cube].max() < 1e-5
    assert (out >= phi - 1.0 - 1e-5).all() and (out <= phi + 1e-5).all()
    line = out[:, 24, 24]                            # across the sheet
    assert (line[30:39] < 0).sum() >= 2 and (phi[30:39, 24, 24] < 0).sum() <= 1
    assert line[30:39].min() <= -0.95, "the sheet is not as deep as asked"


def _bumpy_nested_spheres(seed: int = 3):
    """Two nested icospheres (radius 20 and 19 mm, 1.3 mm edges: clean, 1 mm apart), and the
    two with every vertex moved at random (0.3 mm outer, 0.5 mm inner): folds, crossings and
    gaps under 0.2 mm in many places, as a smoothing that went too far."""
    from BrainMeshLib.surfaces.arrays import polydata_arrays, polydata_from_arrays
    from test_volume_mesh import _icosphere
    raw = {"outer": _icosphere(20.0, 4), "inner": _icosphere(19.0, 4)}
    rng = np.random.default_rng(seed)
    moved = {}
    for name, sigma in (("outer", 0.3), ("inner", 0.5)):
        p, t = polydata_arrays(raw[name])
        moved[name] = polydata_from_arrays(p + rng.normal(0.0, sigma, p.shape), t)
    return raw, moved


@pytest.mark.parametrize("sub_mesh", [True, False], ids=["region-mesh", "whole-mesh-fallback"])
def test_the_searches_restricted_to_a_region_find_what_the_whole_search_finds_there(sub_mesh, monkeypatch):
    """The settling asks again only around the vertices it moved: a search in a face region
    must find exactly the crossings of the whole search with both faces in it, and a probe of a
    few vertices every near one among them; on a mesh of the region's faces, and on the whole
    surface's mesh when MeshLib did not keep the region's faces as given."""
    from BrainMeshLib.surfaces import checks as surface_checks
    from BrainMeshLib.surfaces.checks import intersecting_pairs, self_intersecting_pairs
    from BrainMeshLib.surfaces.arrays import polydata_arrays
    from BrainMeshLib.surfaces.distances import near_vertices
    made = []            # whether each region mesh asked for was made (None: fall back)
    sub_mesh_of = surface_checks._sub_mesh

    def region_mesh(*args):
        mesh = sub_mesh_of(*args) if sub_mesh else None
        made.append(mesh is not None)
        return mesh
    monkeypatch.setattr(surface_checks, "_sub_mesh", region_mesh)
    surface_checks._SELF_CACHE.clear()
    surface_checks._PAIR_CACHE.clear()
    _, bumpy = _bumpy_nested_spheres()
    inner, outer = bumpy["inner"], bumpy["outer"]
    p, t = polydata_arrays(inner)
    region_v = p[:, 2] > 5.0                                 # a cap of the sphere
    region = region_v[t].all(axis=1)
    i, j = self_intersecting_pairs(inner)
    assert len(i) > 10, "the test needs folds"
    whole = {tuple(sorted(ij)) for ij in zip(i, j) if region[ij[0]] and region[ij[1]]}
    ri, rj = self_intersecting_pairs(inner, region=region)
    assert {tuple(sorted(ij)) for ij in zip(ri, rj)} == whole and whole
    # a region of scattered faces in a cap (searched on a mesh of its own faces and their
    # ring): faces that share only a vertex there are still neighbours, which do not count
    scattered = (p[:, 2] > 10.0)[t].all(axis=1) & (np.random.default_rng(5).random(len(t)) < 0.5)
    ri, rj = self_intersecting_pairs(inner, region=scattered)
    assert {tuple(sorted(ij)) for ij in zip(ri, rj)} == {
        tuple(sorted(ij)) for ij in zip(i, j) if scattered[ij[0]] and scattered[ij[1]]}
    a, b = intersecting_pairs(inner, outer)
    assert len(a) > 0, "the test needs crossings"
    po, to = polydata_arrays(outer)
    region_o = (po[:, 2] > 5.0)[to].all(axis=1)
    whole = {(x, y) for x, y in zip(a, b) if region[x] and region_o[y]}
    ra, rb = intersecting_pairs(inner, outer, region, region_o)
    assert set(zip(ra, rb)) == whole and whole
    ra, rb = intersecting_pairs(inner, outer, scattered, None)
    assert set(zip(ra, rb)) == {(x, y) for x, y in zip(a, b) if scattered[x]}
    assert len(made) >= 4 and all(made) == sub_mesh, f"region meshes made: {made}"
    near = set(near_vertices(inner, outer, 0.2))
    probed = set(near_vertices(inner, outer, 0.2, probe=region_v))
    assert near & set(np.flatnonzero(region_v)) <= probed <= near
    assert probed, "the test needs near vertices in the cap"


def test_settling_asked_only_around_what_moved_gives_what_asking_everything_gives():
    """After its first round the settling searches only near the vertices it put back; the
    surfaces must be exactly those of searching both surfaces whole every round, over several
    rounds, and clean."""
    from BrainMeshLib.surfaces.arrays import polydata_arrays
    from BrainMeshLib.surfaces.settling import settle_to_exact
    raw, smooth = _bumpy_nested_spheres()
    rounds = []

    class Count:
        def __call__(self, fraction, message=""):
            rounds.append(message)

        def sub(self, *a):
            return self
    # no rings around the problems: more rounds
    local, reverted = settle_to_exact(raw, smooth, [("outer", "inner")], GAP_MM, rings=0,
                                      progress=Count())
    assert len(rounds) >= 2, "the test needs several rounds"
    whole, reverted_whole = settle_to_exact(raw, smooth, [("outer", "inner")], GAP_MM, rings=0,
                                            local=False)
    assert reverted == reverted_whole
    for name in raw:
        assert np.array_equal(polydata_arrays(local[name])[0], polydata_arrays(whole[name])[0]), name
    assert 0 < reverted["inner"] < polydata_arrays(raw["inner"])[0].shape[0]
    report = check_surfaces(local, GAP_MM)
    assert report["ok"], "; ".join(report["problems"])
