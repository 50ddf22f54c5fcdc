"""Tetrahedral head mesh: quality a solver accepts, labels true to the label map, files others read;
surfaces that are not clean are refused, never repaired.

Reuses the single surfaces-stage run of test_surfaces.py (phantom truth labels).
"""

from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from test_surfaces import phantom_run, phantom_truth  # noqa: F401  (module fixtures)

from BrainMeshLib.core import labels as L
from BrainMeshLib.volume_mesh.quality import mesh_quality, radius_edge_ratios
from BrainMeshLib.surfaces.fields import tissue_map
from BrainMeshLib.volume_mesh.grids import grid_arrays, label_volumes_mm3, tet_volumes


#: just below the share measured on the phantom truth (docs/validation.md, "Figures behind the constants")
FLOOR_BOTH_BOUNDS = 0.9985


def _rows(run):
    return {(r["mesh"], r["measure"]): r for r in run["quality_rows"]}


def test_at_least_999_per_mille_of_tetrahedra_meet_radius_edge_2_and_dihedral_10(phantom_run):
    """Slivers and needles make the stiffness matrix ill-conditioned and the solution wrong
    (met by grading the sizes from the short surface edges; figures in docs/validation.md)."""
    rows = _rows(phantom_run)
    rer = rows[("head_mesh", "radius_edge_ratio")]
    dih = rows[("head_mesh", "min_dihedral_deg")]
    both = rows[("head_mesh", "both_bounds")]
    assert rer["fraction_ok"] >= 0.999, f"only {100 * rer['fraction_ok']:.2f} % of tetrahedra have radius-edge <= 2"
    assert dih["fraction_ok"] >= 0.999, f"only {100 * dih['fraction_ok']:.2f} % have a dihedral angle >= 10 deg"
    assert both["fraction_ok"] >= 0.999, f"only {100 * both['fraction_ok']:.2f} % meet both bounds"
    assert rows[("head_mesh", "volume_mm3")]["fraction_ok"] == 1.0, "inverted or flat tetrahedra"


def test_at_least_99_85_percent_of_tetrahedra_meet_both_bounds(phantom_run):
    """Floor just under the measured share: the target above is met with a thin margin, so a
    change of the surfaces may tip it; a real regression (the grading lost, a mesher option
    gone wrong) drops below this floor."""
    both = _rows(phantom_run)[("head_mesh", "both_bounds")]
    assert both["fraction_ok"] >= FLOOR_BOTH_BOUNDS, \
        f"only {100 * both['fraction_ok']:.2f} % of tetrahedra meet both bounds"


def test_the_mesher_itself_leaves_almost_no_bad_tetrahedron(phantom_run):
    """The surfaces set most of the bad tetrahedra (a small angle or a short edge of a surface
    triangle); the ones the mesher could have avoided (interior node placement, slivers) must
    stay rare, or a mesher setting has gone wrong whatever the surfaces do."""
    from BrainMeshLib.volume_mesh.quality import bad_tetrahedra_causes
    nodes, elems, _ = grid_arrays(phantom_run["grid"])
    causes = bad_tetrahedra_causes(nodes, elems, phantom_run["surfaces"])
    share = causes["interior"].mean()
    assert share <= 0.0005, \
        (f"{100 * share:.3f} % of the tetrahedra are bad for the mesher's own reasons (at most 0.05 %; "
         f"{int(causes['surface_triangle'].sum())} more on surface triangles with a small angle, "
         f"{int(causes['surface_edge'].sum())} on short surface edges)")
    split = causes["surface_triangle"].sum() + causes["surface_edge"].sum() + causes["interior"].sum()
    assert split == causes["bad"].sum(), "every bad tetrahedron must get exactly one cause"


def test_each_label_of_the_mesh_has_its_label_map_volume_within_3_percent(phantom_run, phantom_truth):
    """Conductivity or perfusion models weigh each tissue by its volume in the mesh."""
    arr = sitk.GetArrayFromImage(phantom_truth)
    tissue = tissue_map(arr, np.asarray(phantom_truth.GetSpacing())[::-1])
    voxel = float(np.prod(phantom_truth.GetSpacing()))
    mesh_vol = label_volumes_mm3(phantom_run["grid"])
    for value in (L.SCALP, L.SKULL, L.CSF, L.GREY_MATTER, L.WHITE_MATTER):
        truth = float((tissue == value).sum()) * voxel
        err = mesh_vol.get(value, 0.0) / truth - 1
        assert abs(err) <= 0.03, f"{L.BY_VALUE[value].name}: mesh volume {100 * err:+.1f} % off the label map"


def test_the_mesh_conforms_to_every_compartment_surface(phantom_run):
    """Conforming interfaces: no tetrahedron straddles two tissues, so each face has one label per side."""
    nodes, elems, lab = grid_arrays(phantom_run["grid"])
    assert set(np.unique(lab)) >= {L.SCALP, L.SKULL, L.CSF, L.GREY_MATTER, L.WHITE_MATTER}, \
        f"labels in the mesh: {sorted(set(np.unique(lab)))}"
    # the surface triangles of every compartment are faces of the mesh (TetGen may split them,
    # so test that every surface vertex is a mesh node)
    from scipy.spatial import cKDTree
    from BrainMeshLib.surfaces.arrays import polydata_arrays
    tree = cKDTree(nodes)
    for name in ("skull", "grey_matter", "white_matter"):
        pts, _ = polydata_arrays(phantom_run["surfaces"][name])
        d, _ = tree.query(pts, k=1)
        assert d.max() < 1e-6, f"the {name} surface is not part of the mesh ({d.max():.3f} mm off)"


def test_every_surface_triangle_is_a_face_of_the_tetrahedral_mesh(phantom_run):
    """Gmsh keeps the surfaces as they are: each compartment surface triangle must be the face
    of a tetrahedron, so the tissue interfaces a solver sees are the surfaces the user checked
    (the graded interior sizes and the extra size triangles must not change that)."""
    from scipy.spatial import cKDTree
    from BrainMeshLib.surfaces.arrays import polydata_arrays
    from BrainMeshLib.volume_mesh.tetrahedra import _tet_faces
    nodes, elems, _ = grid_arrays(phantom_run["grid"])
    faces = _tet_faces(elems)
    n = len(nodes)
    keys = np.sort((faces[:, 0] * n + faces[:, 1]) * n + faces[:, 2])
    tree = cKDTree(nodes)
    for name in ("scalp", "skull", "csf", "grey_matter", "white_matter", "lateral_ventricles"):
        pts, tris = polydata_arrays(phantom_run["surfaces"][name])
        d, idx = tree.query(pts, k=1)
        assert d.max() < 1e-6, f"the {name} surface is not part of the mesh ({d.max():.3f} mm off)"
        t = np.sort(idx[tris], axis=1)
        key = (t[:, 0] * n + t[:, 1]) * n + t[:, 2]
        found = keys[np.minimum(np.searchsorted(keys, key), len(keys) - 1)] == key
        assert found.all(), \
            f"{int((~found).sum())} of {len(tris)} {name} surface triangles are not faces of the mesh"


def test_the_tetrahedra_deep_in_the_white_matter_are_larger_than_at_its_surface(phantom_run):
    """A simulation needs fine tetrahedra at the tissue interfaces, not 15 mm deep in the white
    matter: the graded interior (sizes growing with the distance from the nearest surface) is
    what keeps the tetrahedron count, the solver's time and memory down."""
    from scipy.spatial import cKDTree
    from BrainMeshLib.surfaces.arrays import polydata_arrays
    nodes, elems, lab = grid_arrays(phantom_run["grid"])
    wm = elems[lab == L.WHITE_MATTER]
    surface = np.concatenate([polydata_arrays(phantom_run["surfaces"][n])[0]
                              for n in ("grey_matter", "white_matter", "lateral_ventricles",
                                        "third_ventricle", "fourth_ventricle")
                              if n in phantom_run["surfaces"]])
    depth, _ = cKDTree(surface).query(nodes[wm].mean(axis=1), k=1)
    edge = np.cbrt(6 * np.sqrt(2) * np.abs(tet_volumes(nodes, wm)))   # edge of the regular tet of that volume
    near, deep = edge[depth < 1.0], edge[depth >= 6.0]
    assert len(deep) > 100, f"only {len(deep)} white-matter tetrahedra 6 mm or more from a surface"
    ratio = deep.mean() / near.mean()
    assert ratio >= 2.0, \
        (f"white-matter tetrahedra 6 mm or more from a surface are only {ratio:.2f} times the size of those "
         f"within 1 mm (mean edge {deep.mean():.2f} vs {near.mean():.2f} mm): the interior is not graded")


def _icosphere(radius_mm, levels):
    """An icosahedron subdivided *levels* times, on a sphere of *radius_mm* mm."""
    import vtk
    from vtk.util import numpy_support as nps
    ico = vtk.vtkPlatonicSolidSource()
    ico.SetSolidTypeToIcosahedron()
    sub = vtk.vtkLinearSubdivisionFilter()
    sub.SetInputConnection(ico.GetOutputPort())
    sub.SetNumberOfSubdivisions(levels)
    clean = vtk.vtkCleanPolyData()
    clean.SetInputConnection(sub.GetOutputPort())
    clean.Update()
    poly = clean.GetOutput()
    pts = nps.vtk_to_numpy(poly.GetPoints().GetData()).astype(float)
    poly.GetPoints().SetData(nps.numpy_to_vtk(pts * radius_mm / np.linalg.norm(pts, axis=1, keepdims=True), deep=True))
    return poly


@pytest.fixture(scope="module")
def graded_and_ungraded():
    """Gmsh tetrahedra of a thick shell and the ball inside it (icospheres of 30 and 15 mm radius,
    edges about 2 mm), with the graded interior (default) and without (interior_growth=None)."""
    from BrainMeshLib.volume_mesh.tetrahedra import gmsh_tetrahedra
    polys = [_icosphere(30.0, 4), _icosphere(15.0, 3)]
    return {"polys": polys, "graded": gmsh_tetrahedra(polys),
            "ungraded": gmsh_tetrahedra(polys, interior_growth=None)}


def test_the_graded_interior_needs_far_fewer_tetrahedra_and_keeps_quality_and_volumes(graded_and_ungraded):
    """Fewer, larger tetrahedra away from the surfaces must not cost what the solver needs: the
    quality bounds (99.9 % with radius-edge <= 2 and dihedral >= 10 deg) and each region's volume."""
    from BrainMeshLib.volume_mesh.tetrahedra import quality_ok
    from BrainMeshLib.surfaces.arrays import polydata_arrays
    g_nodes, g_elems, g_region = graded_and_ungraded["graded"]
    u_nodes, u_elems, u_region = graded_and_ungraded["ungraded"]
    assert len(g_elems) <= 0.6 * len(u_elems), \
        f"graded interior: {len(g_elems)} tetrahedra, ungraded {len(u_elems)} (want at most 60 %)"
    for kind in ("graded", "ungraded"):
        nodes, elems, _ = graded_and_ungraded[kind]
        share = quality_ok(nodes, elems).mean()
        assert share >= 0.999, f"{kind}: only {100 * share:.2f} % of tetrahedra meet both bounds"
        assert np.all(tet_volumes(nodes, elems) > 0), f"{kind}: inverted or flat tetrahedra"
    # the regions: the shell between the spheres and the ball inside; their volumes from the surfaces
    enclosed = []
    for poly in graded_and_ungraded["polys"]:
        pts, tris = polydata_arrays(poly)
        a, b, c = (pts[tris[:, k]] for k in range(3))
        enclosed.append(abs(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0)
    truth = sorted([enclosed[0] - enclosed[1], enclosed[1]])
    got = sorted(float(np.abs(tet_volumes(g_nodes, g_elems))[g_region == r].sum()) for r in np.unique(g_region))
    assert len(got) == 2, f"{len(got)} regions in the graded mesh, want 2"
    for v, t in zip(got, truth):
        assert abs(v / t - 1) <= 1e-3, f"a region of the graded mesh has {v:.0f} mm3, its surfaces enclose {t:.0f} mm3"


def test_meshio_reads_back_the_msh_with_the_same_cells_and_labels(phantom_run):
    """gmsh-based solvers (GetDP, FEniCS through meshio) must see the same mesh."""
    import meshio
    m = meshio.read(str(phantom_run["files"]["head_mesh.msh"]))
    tets = [c for c in m.cells if c.type == "tetra"]
    nodes, elems, lab = grid_arrays(phantom_run["grid"])
    assert sum(len(c.data) for c in tets) == len(elems), "the .msh has a different number of tetrahedra"
    phys = np.concatenate([d for c, d in zip(m.cells, m.cell_data["gmsh:physical"]) if c.type == "tetra"])
    assert np.array_equal(np.sort(np.unique(phys)), np.sort(np.unique(lab))), "labels lost in the .msh"


def test_the_vtu_on_disk_is_the_mesh_with_its_labels(phantom_run):
    """Slicer and ParaView open head_mesh.vtu; it must carry the "label" cell data."""
    from BrainMeshLib.io.vtkio import read_mesh
    grid = read_mesh(phantom_run["files"]["head_mesh.vtu"])
    assert grid.GetNumberOfCells() == phantom_run["grid"].GetNumberOfCells(), "cell count changed on disk"
    assert grid.GetCellData().GetArray("label") is not None, "no label cell data in head_mesh.vtu"


def test_the_quality_measures_are_right_on_a_regular_tetrahedron():
    """The radius-edge ratio of the regular tetrahedron is sqrt(6)/4; its dihedral angle 70.53 deg."""
    from BrainMeshLib.volume_mesh.grids import tet_grid
    nodes = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    elems = np.array([[0, 1, 2, 3]])
    if tet_volumes(nodes, elems)[0] < 0:
        elems = elems[:, [0, 2, 1, 3]]
    assert abs(radius_edge_ratios(nodes, elems)[0] - np.sqrt(6) / 4) < 1e-9, "radius-edge ratio wrong"
    rows = {r["measure"]: r for r in mesh_quality(tet_grid(nodes, elems, np.array([4])))}
    assert abs(rows["min_dihedral_deg"]["min"] - np.degrees(np.arccos(1 / 3))) < 1e-3, "dihedral angle wrong"


def test_mesh_quality_tsv_has_the_design_columns(phantom_run):
    """Batch QC scripts read mesh_quality.tsv by column name."""
    lines = Path(phantom_run["files"]["mesh_quality.tsv"]).read_text(encoding="utf-8").splitlines()
    assert lines[0].split("\t") == ["mesh", "measure", "min", "mean", "max", "fraction_ok"], lines[0]
    assert len(lines) > 5, "mesh_quality.tsv is nearly empty"


# ------------------------------------------------ coarse phantom: TetGen must not give up

@pytest.fixture(scope="module")
def coarse_run(tmp_path_factory, monkeypatch_module):
    """Surfaces and tet mesh of the 4 mm phantom truth labels, run from an empty directory."""
    from BrainMeshLib.phantom.writer import write_phantom
    from BrainMeshLib.surfaces.extraction import extract_surfaces
    from BrainMeshLib.volume_mesh.tetrahedra import tetrahedralize
    folder = tmp_path_factory.mktemp("phantom4")
    write_phantom(folder, spacing_mm=4.0)
    truth = sitk.ReadImage(str(folder / "truth" / "labels.nii.gz"), sitk.sitkUInt8)
    surfaces = extract_surfaces(truth, gap_mm=0.2)
    cwd = tmp_path_factory.mktemp("cwd")
    monkeypatch_module.chdir(cwd)
    grid = tetrahedralize(surfaces, truth)
    return {"truth": truth, "surfaces": surfaces, "grid": grid, "cwd": cwd}


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


def test_the_4mm_phantom_gets_a_tetrahedral_mesh_that_conforms_to_its_surfaces(coarse_run):
    """Coarse label maps (quick previews, the 4 mm demo) must still give a head mesh, not an error."""
    from scipy.spatial import cKDTree
    from BrainMeshLib.surfaces.arrays import polydata_arrays
    from BrainMeshLib.volume_mesh.tetrahedra import mesh_notes
    nodes, elems, lab = grid_arrays(coarse_run["grid"])
    assert len(elems) > 1000, f"only {len(elems)} tetrahedra"
    assert np.all(tet_volumes(nodes, elems) > 0), "inverted or flat tetrahedra"
    assert set(np.unique(lab)) >= {L.SCALP, L.SKULL, L.CSF, L.GREY_MATTER, L.WHITE_MATTER}, \
        f"labels in the mesh: {sorted(set(np.unique(lab)))}"
    notes = " ".join(mesh_notes(coarse_run["grid"]))
    tree = cKDTree(nodes)
    for name in ("scalp", "skull", "csf", "grey_matter", "white_matter"):
        if name in notes:       # repaired before TetGen: the mesh follows the repaired surface
            continue
        pts, _ = polydata_arrays(coarse_run["surfaces"][name])
        d, _ = tree.query(pts, k=1)
        assert d.max() < 1e-6, f"the {name} surface is not part of the mesh ({d.max():.3f} mm off)"


def test_the_4mm_phantom_mesh_keeps_each_tissue_volume_within_3_percent(coarse_run):
    """A quick preview from coarse labels (4 mm, a cortex thinner than a voxel) must still give
    each tissue its volume: grey matter is the pial volume minus the white, so a white-matter
    surface that shrinks inside the pial one inflates the grey matter."""
    truth = coarse_run["truth"]
    tissue = tissue_map(sitk.GetArrayFromImage(truth), np.asarray(truth.GetSpacing())[::-1])
    voxel = float(np.prod(truth.GetSpacing()))
    mesh_vol = label_volumes_mm3(coarse_run["grid"])
    for value in (L.SCALP, L.SKULL, L.CSF, L.GREY_MATTER, L.WHITE_MATTER, L.LATERAL_VENTRICLES,
                  L.THIRD_VENTRICLE, L.FOURTH_VENTRICLE):
        ref = float((tissue == value).sum()) * voxel
        assert ref > 0, f"the 4 mm phantom has no {L.BY_VALUE[value].name} voxels"
        err = mesh_vol.get(value, 0.0) / ref - 1
        assert abs(err) <= 0.03, f"{L.BY_VALUE[value].name}: mesh volume {100 * err:+.1f} % off the label map"


def _nested_spheres():
    """Two nested icospheres (radius 10 and 6 mm), vertices jittered by 15 % of an edge so that
    the triangles are uneven like those of real surfaces: a small two-region PLC."""
    from vtk.util import numpy_support as nps
    polys = []
    for seed, (radius, levels) in enumerate(((10.0, 3), (6.0, 2))):
        poly = _icosphere(1.0, levels)
        pts = nps.vtk_to_numpy(poly.GetPoints().GetData()).astype(float)
        pts += 0.15 * np.random.default_rng(seed).normal(size=pts.shape) / 2 ** levels
        pts *= radius / np.linalg.norm(pts, axis=1, keepdims=True)
        poly.GetPoints().SetData(nps.numpy_to_vtk(pts, deep=True))
        polys.append(poly)
    return polys


@pytest.fixture(scope="module")
def improved_spheres():
    """TetGen mesh of two nested spheres with the surfaces kept, before and after improve_quality."""
    from BrainMeshLib.volume_mesh.tetrahedra import (_plc_arrays, _run_tetgen, improve_quality, quality_ok,
                                                     tetgen_attempts)
    points, faces = _plc_arrays(_nested_spheres())
    kept = tetgen_attempts(2.0, 10.0, None, surface_kept_first=True)[0][1]
    nodes, elems, attrib = _run_tetgen(points, faces, kept)
    elems = np.asarray(elems, dtype=np.int64)[:, :4]
    region = np.asarray(attrib).reshape(-1).astype(np.int64)
    after = improve_quality(nodes, elems, region)
    return {"points": points, "faces": faces, "before": (nodes, elems, region),
            "after": after, "ok_before": quality_ok(nodes, elems), "ok_after": quality_ok(after[0], after[1])}


def test_quality_improvement_leaves_fewer_bad_tetrahedra(improved_spheres):
    """The MMG3D step exists to remove the slivers and needles TetGen leaves on the surfaces."""
    before, after = improved_spheres["ok_before"], improved_spheres["ok_after"]
    notes = improved_spheres["after"][3]
    assert not notes, f"the improvement did not run: {notes}"
    assert (~before).sum() > 0, "the test mesh has no bad tetrahedron to improve (make it coarser)"
    assert (~after).sum() < 0.5 * (~before).sum(), \
        f"{(~after).sum()} tetrahedra still miss the bounds, {(~before).sum()} before the improvement"
    nodes, elems, _, _ = improved_spheres["after"]
    assert np.all(tet_volumes(nodes, elems) > 0), "the improvement left inverted or flat tetrahedra"


def test_quality_improvement_keeps_the_surfaces_and_each_region_volume(improved_spheres):
    """The surfaces are the anatomy: improving the tetrahedra must not move a surface node, may
    re-triangulate only a few surface edges (MMG3D swaps some despite required triangles), and
    each tissue must keep its volume."""
    from BrainMeshLib.volume_mesh.tetrahedra import _tet_faces
    nodes, elems, region, _ = improved_spheres["after"]
    points, faces = improved_spheres["points"], improved_spheres["faces"]
    from scipy.spatial import cKDTree
    d, idx = cKDTree(nodes).query(points, k=1)
    assert d.max() < 1e-9, f"a surface vertex moved by {d.max():.2e} mm"
    mesh_faces = {tuple(f) for f in _tet_faces(elems).tolist()}
    missing = sum(tuple(sorted(idx[f].tolist())) not in mesh_faces for f in faces)
    assert missing <= 0.01 * len(faces), \
        f"{missing} of {len(faces)} surface triangles are no longer faces of the mesh (more than 1 %)"
    n0, e0, r0 = improved_spheres["before"]
    v0, v1 = np.abs(tet_volumes(n0, e0)), np.abs(tet_volumes(nodes, elems))
    for r in np.unique(r0):
        a, b = v0[r0 == r].sum(), v1[region == r].sum()
        assert abs(b / a - 1) < 1e-4, f"region {r}: volume changed by {100 * (b / a - 1):+.2e} %"


def _crossing_spheres_plc():
    """Points and faces of two crossing spheres (radius 4 mm, centres 5 mm apart): a PLC
    TetGen cannot mesh (it aborts on it)."""
    import vtk
    from BrainMeshLib.volume_mesh.tetrahedra import _plc_arrays
    spheres = []
    for x in (0.0, 5.0):
        src = vtk.vtkSphereSource()
        src.SetCenter(x, 0, 0)
        src.SetRadius(4.0)
        src.Update()
        spheres.append(src.GetOutput())
    return _plc_arrays(spheres)


def test_tetgen_writes_nothing_into_the_current_directory(coarse_run, tmp_path, monkeypatch):
    """TetGen drops _skipped.face/.node where it runs when it rejects a surface; a user's folder
    must stay clean, whether TetGen succeeds (the phantom) or refuses (two crossing spheres)."""
    from BrainMeshLib.volume_mesh.tetrahedra import _run_tetgen, tetgen_attempts
    left = sorted(p.name for p in Path(coarse_run["cwd"]).iterdir())
    assert left == [], f"files written into the working directory: {left}"
    points, faces = _crossing_spheres_plc()
    monkeypatch.chdir(tmp_path)
    with pytest.raises(RuntimeError):
        _run_tetgen(points, faces, tetgen_attempts(2.0, 10.0, None)[0][1])
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == [], f"files written into the working directory by a failed TetGen run: {left}"


def test_a_mesher_that_aborts_gives_a_one_line_error_and_prints_nothing(tmp_path, monkeypatch, capfd):
    """TetGen corrupts its heap on crossing surfaces and the C library aborts it; the user must
    get one clear error (and the next fallback), not a core dump or a Python crash report."""
    from BrainMeshLib.volume_mesh.tetrahedra import _run_tetgen, tetgen_attempts
    points, faces = _crossing_spheres_plc()
    monkeypatch.chdir(tmp_path)
    capfd.readouterr()
    with pytest.raises(RuntimeError) as err:
        _run_tetgen(points, faces, tetgen_attempts(2.0, 10.0, None)[0][1])
    out, errout = capfd.readouterr()
    assert "TetGen" in str(err.value) and "\n" not in str(err.value), f"unclear error: {err.value!r}"
    assert out == "" and errout == "", f"the failed mesher run printed: {(out + errout)[:200]!r}"
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "the failed run left files behind"


# ------------------------------------------------ surfaces that are not clean are refused, not repaired

def _sphere(center, radius_mm):
    import vtk
    src = vtk.vtkSphereSource()
    src.SetCenter(*center)
    src.SetRadius(radius_mm)
    src.SetThetaResolution(32)
    src.SetPhiResolution(32)
    src.Update()
    return src.GetOutput()


def _tiny_labels():
    image = sitk.Image([24, 24, 24], sitk.sitkUInt8)
    image.SetSpacing((1.0, 1.0, 1.0))
    image.SetOrigin((-11.5, -11.5, -11.5))
    return image


@pytest.mark.parametrize("csf_center, csf_radius_mm, expected", [
    ((4.0, 0.0, 0.0), 8.0, "intersecting"),     # the CSF surface pokes through the skull
    ((0.0, 0.0, 0.0), 9.9, "gap"),              # inside, but 0.1 mm from it: under the 0.2 mm gap
], ids=["crossing", "closer_than_the_gap"])
def test_surfaces_that_are_not_clean_are_refused_naming_the_failed_check(csf_center, csf_radius_mm, expected):
    """The surfaces stage guarantees clean surfaces; a mesh built on crossing or touching
    surfaces would assign tissue to the wrong side silently, so the mesher must refuse them
    with the check that failed, and must not move a single vertex of the caller's surfaces."""
    from BrainMeshLib.surfaces.arrays import polydata_arrays
    from BrainMeshLib.volume_mesh.tetrahedra import tetrahedralize
    surfaces = {"skull": _sphere((0.0, 0.0, 0.0), 10.0), "csf": _sphere(csf_center, csf_radius_mm)}
    before = {n: polydata_arrays(p)[0].copy() for n, p in surfaces.items()}
    with pytest.raises(ValueError) as err:
        tetrahedralize(surfaces, _tiny_labels())
    message = str(err.value)
    assert expected in message and "skull" in message and "csf" in message, \
        f"the error does not say which check failed: {message!r}"
    assert "\n" not in message, f"the error is not one line: {message!r}"
    for name, pts in before.items():
        assert np.array_equal(polydata_arrays(surfaces[name])[0], pts), f"the {name} surface was modified"
    # the surfaces are checked while Gmsh works in its child: a failed check stops the child
    import multiprocessing
    assert not multiprocessing.active_children(), "the mesher's child process outlived the refusal"


def test_clean_nested_surfaces_are_meshed_as_they_are():
    """A clean pair of nested surfaces must be meshed without any repair note and with every
    surface vertex a node of the mesh (the surfaces are the anatomy the user checked)."""
    from scipy.spatial import cKDTree
    from BrainMeshLib.surfaces.arrays import polydata_arrays
    from BrainMeshLib.volume_mesh.tetrahedra import mesh_notes, tetrahedralize
    surfaces = {"skull": _sphere((0.0, 0.0, 0.0), 10.0), "csf": _sphere((0.0, 0.0, 0.0), 7.0)}
    labels = _tiny_labels()
    zz, yy, xx = np.mgrid[:24, :24, :24]
    r = np.sqrt(sum((g - 11.5) ** 2 for g in (zz, yy, xx)))        # voxel centres, mm
    arr = np.zeros(r.shape, np.uint8)
    arr[r < 10.0] = L.SKULL
    arr[r < 7.0] = L.CSF
    image = sitk.GetImageFromArray(arr)
    image.CopyInformation(labels)
    grid = tetrahedralize(surfaces, image)
    nodes, elems, lab = grid_arrays(grid)
    assert mesh_notes(grid) == [], f"the mesher reports changes: {mesh_notes(grid)}"
    assert set(np.unique(lab)) == {L.SKULL, L.CSF}, f"labels in the mesh: {sorted(set(np.unique(lab)))}"
    for name, poly in surfaces.items():
        d, _ = cKDTree(nodes).query(polydata_arrays(poly)[0], k=1)
        assert d.max() < 1e-6, f"the {name} surface is not part of the mesh ({d.max():.3f} mm off)"


def test_each_surface_piece_knows_the_piece_that_encloses_it():
    """Gmsh meshes one region per surface piece, less the pieces directly inside it; a wrong
    nesting would fill a ventricle with white matter or leave a hole in the head mesh."""
    from BrainMeshLib.surfaces.arrays import polydata_arrays, polydata_from_arrays
    from BrainMeshLib.surfaces.pieces import surface_components
    outer = _sphere((0.0, 0.0, 0.0), 20.0)
    left, right = _sphere((-8.0, 0.0, 0.0), 6.0), _sphere((8.0, 0.0, 0.0), 6.0)
    core = _sphere((8.0, 0.5, 0.3), 3.0)
    # left and right as one surface of two pieces (like the two lateral ventricles)
    pl, tl = polydata_arrays(left)
    pr, tr = polydata_arrays(right)
    both = polydata_from_arrays(np.concatenate([pl, pr]), np.concatenate([tl, tr + len(pl)]))
    pieces, parent = surface_components([outer, both, core])
    centres = [p.mean(axis=0) for p, _ in pieces]
    name = {0: "outer"}
    for k, c in enumerate(centres[1:], start=1):
        name[k] = "core" if np.linalg.norm(c - [8.0, 0.5, 0.3]) < 0.5 and k == len(pieces) - 1 else \
            ("left" if c[0] < 0 else "right")
    got = {name[k]: (name[int(parent[k])] if parent[k] >= 0 else None) for k in range(len(pieces))}
    assert got == {"outer": None, "left": "outer", "right": "outer", "core": "right"}, \
        f"wrong nesting of the surface pieces: {got}"


def test_each_region_takes_the_label_holding_most_of_its_tetrahedron_volume():
    """Volume-weighted vote per region: a small tetrahedron over other tissue does not win,
    background never wins, a region with no tissue under it stays 0."""
    from BrainMeshLib.volume_mesh.tetrahedra import region_labels
    arr = np.zeros((10, 10, 10), np.uint8)
    arr[:, :, :5] = L.GREY_MATTER
    arr[:, :, 5:] = L.WHITE_MATTER
    arr[:, :, 8:] = 0                      # background on the far right
    labels = sitk.GetImageFromArray(arr)

    def tet(x, y, z, s):                   # a right-angled tetrahedron of legs s at (x, y, z)
        return [[x, y, z], [x + s, y, z], [x, y + s, z], [x, y, z + s]]

    corners = [tet(0.5, 1, 1, 3), tet(0.5, 5, 5, 3),     # region 1: two large ones in grey
               tet(5.2, 1, 1, 1),                        # region 1: a small one in white
               tet(5.2, 5, 5, 2),                        # region 2: white only
               tet(8.2, 1, 1, 1), tet(5.2, 1, 5, 0.5),   # region 3: mostly background, a bit white
               tet(8.2, 5, 5, 1)]                        # region 4: background only
    nodes = np.array(corners, dtype=float).reshape(-1, 3)
    elems = np.arange(len(nodes)).reshape(-1, 4)
    region = np.array([1, 1, 1, 2, 3, 3, 4])
    got = region_labels(nodes, elems, region, labels)
    assert got.dtype == np.uint8
    assert got.tolist() == [L.GREY_MATTER] * 3 + [L.WHITE_MATTER] * 3 + [0]
