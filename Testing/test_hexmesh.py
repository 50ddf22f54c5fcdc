"""Structured hexahedral vessel meshes: coverage, cell quality, volume, conformity, caps, files, CLI."""

import importlib.util

import numpy as np
import pytest
import vtk
from vtk.util.numpy_support import vtk_to_numpy

from BrainMeshLib.cli import main
from BrainMeshLib.io.vtkio import read_mesh, write_mesh
from BrainMeshLib.hexmesh.bezier import bezier_pieces, fit_segment
from BrainMeshLib.vessels.graph import VesselGraph, polydata_from_segments, read_graph, synthetic_tree
from BrainMeshLib.hexmesh.quality import MIN_SCALED_JACOBIAN, corner_scaled_jacobian, improve_hex_quality, scaled_jacobian
from BrainMeshLib.hexmesh.builder import (INLET, LUMEN_WALL, OPEN, OUTLET, _inside_swept_disks, build_hexmesh,
                                          tube_union_volume_mm3)
from BrainMeshLib.hexmesh.junctions import trim_terminal_hooks
from BrainMeshLib.workflow.vessel_stage import run_hexmesh

from test_vessel_segmentation import chris_vessels  # noqa: F401  (session fixture: vessel stage on chris_MRA)


@pytest.fixture(scope="module")
def synthetic():
    """A bent 3-generation tree (15 segments, 7 bifurcations) and its mesh."""
    g = VesselGraph.from_polydata(synthetic_tree(generations=3, bend_mm=2.0))
    return g, build_hexmesh(g)


@pytest.fixture(scope="module")
def phantom_run(request, tmp_path_factory):
    """run_hexmesh on the phantom's true centerlines (files and result)."""
    if importlib.util.find_spec("BrainMeshLib.phantom.writer") is None:
        pytest.skip("the phantom (BrainMeshLib.phantom.writer) has not landed yet")
    centerlines = request.getfixturevalue("phantom_dir") / "truth" / "centerlines.vtp"
    out = tmp_path_factory.mktemp("hexmesh_phantom")
    return read_graph(centerlines), run_hexmesh(centerlines, out), out


def _lumen_surface(grid):
    th = vtk.vtkThreshold()
    th.SetInputData(grid)
    th.SetInputArrayToProcess(0, 0, 0, vtk.vtkDataObject.FIELD_ASSOCIATION_CELLS, "region")
    th.SetLowerThreshold(0.5)
    th.SetUpperThreshold(1.5)
    th.Update()
    surf = vtk.vtkDataSetSurfaceFilter()
    surf.SetInputData(th.GetOutput())
    surf.Update()
    return surf.GetOutput()


def _open_edges(surface) -> int:
    fe = vtk.vtkFeatureEdges()
    fe.SetInputData(surface)
    fe.BoundaryEdgesOn()
    fe.NonManifoldEdgesOn()
    fe.FeatureEdgesOff()
    fe.ManifoldEdgesOff()
    fe.Update()
    return fe.GetOutput().GetNumberOfLines()


# ------------------------------------------------------------------ the phantom tree

def test_the_phantom_tree_is_meshed_without_a_manual_step(phantom_run):
    """The issue's bar: at least 95 % of segments and 90 % of bifurcations meshed automatically."""
    g, run, _ = phantom_run
    r = run["result"]
    assert r.segments_meshed / r.segments_total >= 0.95, \
        f"only {r.segments_meshed}/{r.segments_total} segments meshed: {r.notes[:3]}"
    assert r.junctions_meshed / r.junctions_total >= 0.90, \
        f"only {r.junctions_meshed}/{r.junctions_total} bifurcations meshed: {r.notes[:3]}"


def test_every_phantom_hexahedron_has_a_scaled_jacobian_above_0_2(phantom_run):
    """A solver needs every cell well shaped; one tangled cell spoils a CFD run."""
    _, _, out = phantom_run
    grid = read_mesh(out / "hexmesh.vtu")
    sj = scaled_jacobian(grid)
    assert grid.GetNumberOfCells() > 10000, "the phantom mesh should have many hexahedra"
    assert sj.min() > MIN_SCALED_JACOBIAN, f"worst scaled Jacobian {sj.min():.3f} (of {len(sj)} cells)"


def test_the_phantom_lumen_volume_is_the_tube_volume_within_5_percent(phantom_run):
    """The mesh must hold the blood volume the centerlines and radii describe."""
    r = phantom_run[1]["result"]
    ratio = r.lumen_volume_mm3 / r.tube_volume_mm3
    assert abs(ratio - 1) <= 0.05, f"lumen {r.lumen_volume_mm3:.0f} mm^3 vs tubes {r.tube_volume_mm3:.0f} mm^3"


def test_meshio_reads_the_gmsh_file_back_with_its_physical_groups(phantom_run):
    """CFD users import the .msh; it must carry the same cells and the inlet/outlet/wall groups."""
    import meshio
    _, _, out = phantom_run
    m = meshio.read(out / "hexmesh.msh")
    grid = read_mesh(out / "hexmesh.vtu")
    hexes = sum(len(c.data) for c in m.cells if c.type == "hexahedron")
    assert hexes == grid.GetNumberOfCells(), f".msh has {hexes} hexahedra, .vtu {grid.GetNumberOfCells()}"
    for name in ("lumen", "wall", "inlet", "outlet", "lumen_wall", "outer_wall"):
        assert name in m.field_data, f"physical group {name!r} missing from the .msh"
    phys = np.concatenate([d for c, d in zip(m.cells, m.cell_data["gmsh:physical"]) if c.type == "quad"])
    assert {INLET, OUTLET, LUMEN_WALL} <= set(np.unique(phys).tolist()), "inlet, outlet and wall faces expected"
    rows = (out / "hex_quality.tsv").read_text(encoding="utf-8").splitlines()
    assert rows[0].split("\t") == ["mesh", "measure", "min", "mean", "max", "fraction_ok"]
    assert any("\tscaled_jacobian\t" in row for row in rows) and any("\tskew\t" in row for row in rows)


def test_the_phantom_inlets_are_capped_at_the_carotids_and_basilar(phantom_run):
    """CFD boundary conditions go on these faces: inlets where the ICAs and basilar enter."""
    g, run, _ = phantom_run
    b = run["result"].boundary
    codes = vtk_to_numpy(b.GetCellData().GetArray("boundary"))
    centers = vtk.vtkCellCenters()
    centers.SetInputData(b)
    centers.Update()
    xyz = vtk_to_numpy(centers.GetOutput().GetPoints().GetData())
    inlet_nodes = g.inlets("artery")
    for n in inlet_nodes:
        p, r = g.nodes[n].position, g.nodes[n].radius_mm
        near = np.linalg.norm(xyz[codes == INLET] - p, axis=1) < 2 * r
        assert near.any(), f"no inlet face at the {g._terminal_names(n)} inlet"


# ------------------------------------------------------------------ synthetic trees

def test_every_bifurcation_of_a_bent_tree_is_meshed_conformally(synthetic):
    """Junction blocks must share every face with their branches: the lumen is one closed surface."""
    g, r = synthetic
    assert r.segments_meshed == 15 and r.junctions_meshed == 7, f"coverage {r.segments_meshed}/15, {r.junctions_meshed}/7"
    assert OPEN not in set(r.boundary_codes.tolist()), "some faces at separation planes were left open"
    assert _open_edges(_lumen_surface(r.grid)) == 0, "the lumen surface has holes or non-manifold edges"
    sj = vtk_to_numpy(r.grid.GetCellData().GetArray("ScaledJacobian"))
    assert sj.min() > MIN_SCALED_JACOBIAN, f"worst scaled Jacobian {sj.min():.3f}"


def test_the_lumen_volume_of_a_bent_tree_is_the_tube_volume_within_5_percent(synthetic):
    """Volume is what flow and dye models see; it must match the tubes the centerlines describe."""
    g, r = synthetic
    ratio = r.lumen_volume_mm3 / r.tube_volume_mm3
    assert abs(ratio - 1) <= 0.05, f"lumen {r.lumen_volume_mm3:.1f} vs tubes {r.tube_volume_mm3:.1f} mm^3"
    wall = float(np.sum(vtk.util.numpy_support.vtk_to_numpy(r.grid.GetCellData().GetArray("region")) == 2))
    assert wall > 0, "the wall region should be present"


def test_the_tube_volume_reference_counts_junction_overlaps_once():
    """The 5 % check is only meaningful if its reference, the union of tubes, is itself right."""
    g = VesselGraph.from_polydata(synthetic_tree(generations=1))
    h = 0.2
    pts = np.vstack([s.points for s in g.segments])
    lo, hi = pts.min(0) - 2.5, pts.max(0) + 2.5
    axes = [np.arange(lo[i], hi[i], h) + h / 2 for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = np.zeros(len(grid), bool)
    for s in g.segments:
        inside |= _inside_swept_disks(grid, s.points, s.radii)
    brute = inside.sum() * h ** 3
    est = tube_union_volume_mm3(g)
    assert abs(est - brute) / brute < 0.01, f"union estimate {est:.1f} vs voxel count {brute:.1f} mm^3"


def test_the_caps_sit_at_the_inlet_and_the_outlets(synthetic):
    """Inlet faces at the root's lower end, outlet faces at the eight leaves, one full section each."""
    g, r = synthetic
    b = r.boundary
    codes = vtk_to_numpy(b.GetCellData().GetArray("boundary"))
    centers = vtk.vtkCellCenters()
    centers.SetInputData(b)
    centers.Update()
    xyz = vtk_to_numpy(centers.GetOutput().GetPoints().GetData())
    inlet = g.nodes[g.inlets()[0]]
    assert np.all(np.linalg.norm(xyz[codes == INLET] - inlet.position, axis=1) < 1.5 * inlet.radius_mm), \
        "inlet faces should all lie on the root's lower end"
    leaves = np.array([g.nodes[n].position for n in g.outlets()])
    d = np.min(np.linalg.norm(xyz[codes == OUTLET][:, None] - leaves[None], axis=2), axis=1)
    assert np.all(d < 1.5 * max(g.nodes[n].radius_mm for n in g.outlets())), "outlet faces away from the leaves"
    n_in, n_out = np.sum(codes == INLET), np.sum(codes == OUTLET)
    assert n_out == 8 * n_in, f"each of the 8 outlets should have as many faces as the inlet ({n_in}), got {n_out}"


def _straight(a, b, r0, r1, n=12):
    t = np.linspace(0, 1, n)[:, None]
    return {"points": (1 - t) * np.asarray(a, float) + t * np.asarray(b, float), "radii": np.linspace(r0, r1, n),
            "type": 0}


def _mesh_closed(segs, expected, open_message):
    """Mesh the segments (branch ids in order); assert the (segments, bifurcations) meshed equal *expected*,
    every scaled Jacobian above the bound and a closed lumen. Returns the HexMeshResult."""
    for i, sg in enumerate(segs):
        sg["branch_id"] = i
    r = build_hexmesh(VesselGraph.from_polydata(polydata_from_segments(segs)))
    assert (r.segments_meshed, r.junctions_meshed) == expected, \
        f"coverage {r.segments_meshed}/{expected[0]} segments, {r.junctions_meshed}/{expected[1]} bifurcations: {r.notes}"
    sj = vtk_to_numpy(r.grid.GetCellData().GetArray("ScaledJacobian"))
    assert sj.min() > MIN_SCALED_JACOBIAN, f"worst scaled Jacobian {sj.min():.3f}"
    assert _open_edges(_lumen_surface(r.grid)) == 0, open_message
    return r


def test_two_bifurcations_closer_than_their_radius_are_meshed_as_one_junction():
    """Real trees have bifurcations a millimetre apart; they must be meshed, not left as holes in the mesh."""
    a, b = [0, 0, 0.0], [0, 0, 1.2]                   # 1.2 mm apart, radius 1.3 mm between them
    segs = [_straight([0, 0, -20], a, 1.5, 1.5), _straight(a, [15, 0, 3], 1.0, 0.9), _straight(a, b, 1.3, 1.3, 4),
            _straight(b, [-12, 0, 12], 1.0, 0.9), _straight(b, [0, 12, 12], 1.0, 0.9)]
    r = _mesh_closed(segs, (5, 2), "the lumen around the close bifurcations is not closed")
    ratio = r.lumen_volume_mm3 / r.tube_volume_mm3
    assert abs(ratio - 1) <= 0.05, f"lumen {r.lumen_volume_mm3:.1f} vs tubes {r.tube_volume_mm3:.1f} mm^3"


def test_a_stub_shorter_than_its_radius_is_meshed_and_capped_with_its_junction():
    """Centerlines of real trees carry branches shorter than their radius; they must not leave holes in the mesh."""
    a = [0, 0, 0.0]
    stub_end = [0.8, 0.1, -0.3]                                           # 0.86 mm long, radius 1.0 mm
    segs = [_straight([0, 0, -20], a, 1.5, 1.5), _straight(a, [12, 0, 12], 1.1, 1.0),
            _straight(a, [-12, 0, 12], 1.1, 1.0), _straight(a, stub_end, 1.0, 1.0, 4)]
    r = _mesh_closed(segs, (4, 1), "the lumen around the stub is not closed")
    centers = vtk.vtkCellCenters()
    centers.SetInputData(r.boundary)
    centers.Update()
    xyz = vtk_to_numpy(centers.GetOutput().GetPoints().GetData())
    codes = vtk_to_numpy(r.boundary.GetCellData().GetArray("boundary"))
    near_stub = np.linalg.norm(xyz[codes == OUTLET] - np.array(stub_end), axis=1) < 1.5
    assert near_stub.any(), "no outlet face at the end of the stub"


def test_the_quality_optimizer_untangles_a_block_without_moving_its_fixed_nodes():
    """The junction repair may move inner nodes only: nodes shared with neighbouring blocks keep the mesh conformal."""
    g = np.linspace(0.0, 2.0, 3)
    pts = np.array([[x, y, z] for z in g for y in g for x in g])          # 3 x 3 x 3 nodes
    idx = lambda i, j, k: i + 3 * j + 9 * k                               # noqa: E731
    hexes = np.array([[idx(i, j, k), idx(i + 1, j, k), idx(i + 1, j + 1, k), idx(i, j + 1, k),
                       idx(i, j, k + 1), idx(i + 1, j, k + 1), idx(i + 1, j + 1, k + 1), idx(i, j + 1, k + 1)]
                      for k in range(2) for j in range(2) for i in range(2)])
    centre = idx(1, 1, 1)
    fixed = np.ones(len(pts), bool)
    fixed[centre] = False
    bad = pts.copy()
    bad[centre] = [1.9, 1.9, 1.9]                                         # past the far cell's corner
    assert corner_scaled_jacobian(bad, hexes).min() < 0, "the test block should start tangled"
    good = improve_hex_quality(bad, hexes, fixed, length_mm=1.0)
    assert corner_scaled_jacobian(good, hexes).min() > 0.3, \
        f"worst corner scaled Jacobian after repair {corner_scaled_jacobian(good, hexes).min():.3f}"
    assert np.array_equal(good[fixed], bad[fixed]), "a fixed node moved"


def test_a_hook_at_the_end_of_a_terminal_branch_is_cut_and_junction_ends_are_kept():
    """Centerline extractors end branches with a hook no tube can follow; cutting it must not move a junction."""
    p = np.c_[np.linspace(0, 10, 11), np.zeros(11), np.zeros(11)]
    hooked = np.vstack([p, [9.4, 0.2, 0.0]])                              # the last step turns back
    r = np.ones(len(hooked))
    q, rr = trim_terminal_hooks(hooked, r, start_is_terminal=False, end_is_terminal=True)
    assert np.array_equal(q, p) and len(rr) == len(p), "the hook at the terminal end should be cut, nothing else"
    q, _ = trim_terminal_hooks(hooked, r, start_is_terminal=True, end_is_terminal=False)
    assert np.array_equal(q, hooked), "an end at a junction must never be cut"


def test_the_spline_fit_stays_within_a_fraction_of_the_radius():
    """Smoothing removes voxel zig-zag but must not move the vessel by more than a fraction of its radius."""
    rng = np.random.default_rng(1)
    t = np.linspace(0, 1, 60)
    clean = np.c_[8 * np.cos(4 * t), 8 * np.sin(4 * t), 25 * t]
    radii = 1.0 + 0.3 * t
    noisy = clean + rng.normal(0, 0.08, clean.shape)
    tt = np.linspace(0, 1, 20000)
    truth = np.c_[8 * np.cos(4 * tt), 8 * np.sin(4 * tt), 25 * tt]
    c = fit_segment(noisy, radii, max_deviation_fraction=0.2)
    assert c.max_deviation_fraction <= 0.2 + 1e-9, f"fit deviates by {c.max_deviation_fraction:.2f} radii"
    s = np.linspace(0, c.length_mm, 300)
    from scipy.spatial import cKDTree
    d = cKDTree(truth).query(c.point(s))[0]
    assert d.max() < 0.2, f"the smoothed curve is {d.max():.2f} mm from the true helix"
    pieces = bezier_pieces(c)
    b = pieces[len(pieces) // 2]
    mid = 0.125 * b[0] + 0.375 * b[1] + 0.375 * b[2] + 0.125 * b[3]
    assert np.min(np.linalg.norm(c.point(s) - mid[:3], axis=1)) < 0.05, "Bezier pieces must reproduce the spline"


def test_the_hexmesh_command_writes_its_files_and_refuses_bad_input(tmp_path, capsys):
    """`brainmesh hexmesh` is the batch entry: exit 0 with every file; exit 2 and one line on bad input."""
    c = tmp_path / "c.vtp"
    write_mesh(synthetic_tree(generations=1), c)
    out = tmp_path / "out"
    assert main(["hexmesh", "--quiet", "--centerlines", str(c), "--out", str(out)]) == 0
    for name in ("hexmesh.vtu", "hexmesh.msh", "hexmesh_boundary.vtp", "hex_quality.tsv"):
        assert (out / name).is_file(), f"{name} was not written"
    bad = tmp_path / "bad.vtp"
    bad.write_text("not a mesh\n")
    out2 = tmp_path / "out2"
    assert main(["hexmesh", "--quiet", "--centerlines", str(bad), "--out", str(out2)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "centerlines" in err[-1], f"one error line expected: {err}"
    assert not out2.exists() or not any(out2.iterdir()), "nothing may be written on bad input"


@pytest.fixture(scope="module")
def chris_run(chris_vessels, tmp_path_factory):  # noqa: F811
    """run_hexmesh on the centerlines the vessel stage finds on the real TOF-MRA chris_MRA."""
    centerlines = chris_vessels["out"] / "centerlines.vtp"
    out = tmp_path_factory.mktemp("hexmesh_chris")
    return read_graph(centerlines), run_hexmesh(centerlines, out), out


def test_the_chris_mra_tree_is_meshed_without_a_manual_step(chris_run):
    """A real tree (close bifurcations, short and hooked branches) must meet the same coverage bar as the phantom."""
    r = chris_run[1]["result"]
    assert r.segments_meshed / r.segments_total >= 0.95, \
        f"only {r.segments_meshed}/{r.segments_total} segments of the chris_MRA tree meshed: {r.notes[:4]}"
    assert r.junctions_meshed / r.junctions_total >= 0.90, \
        f"only {r.junctions_meshed}/{r.junctions_total} bifurcations of the chris_MRA tree meshed: {r.notes[:4]}"


def test_every_junction_of_the_chris_mra_tree_is_closed(chris_run):
    """Issue 26: four-way junctions included (split into bifurcations where needed), no junction
    block is left out and no boundary face is an open junction face."""
    r = chris_run[1]["result"]
    open_faces = int(np.sum(np.asarray(r.boundary_codes) == OPEN))
    assert r.junctions_meshed == r.junctions_total, \
        f"{r.junctions_meshed}/{r.junctions_total} junctions of the chris_MRA tree meshed: {r.notes[:4]}"
    assert open_faces == 0, f"{open_faces} open junction faces: {r.notes[:4]}"
    degrees = [n.degree for n in chris_run[0].nodes]
    assert max(degrees) >= 4, "the chris_MRA tree has no four-way junction to mesh"


def test_every_chris_mra_hexahedron_has_a_scaled_jacobian_above_0_2(chris_run):
    """The optimized junctions of the real tree must still hand a solver only well-shaped cells."""
    out = chris_run[2]
    grid = read_mesh(out / "hexmesh.vtu")
    sj = scaled_jacobian(grid)
    assert grid.GetNumberOfCells() > 10000, f"the chris_MRA mesh has only {grid.GetNumberOfCells()} hexahedra"
    assert sj.min() > MIN_SCALED_JACOBIAN, f"worst scaled Jacobian {sj.min():.3f} (of {len(sj)} cells)"


def test_the_chris_mra_lumen_volume_is_the_tube_volume_within_5_percent(chris_run):
    """Flow and dye see the blood volume of the real tree; the mesh must hold what the centerlines describe."""
    r = chris_run[1]["result"]
    ratio = r.lumen_volume_mm3 / r.tube_volume_mm3
    assert abs(ratio - 1) <= 0.05, \
        f"lumen {r.lumen_volume_mm3:.0f} mm^3 vs tubes {r.tube_volume_mm3:.0f} mm^3 (ratio {ratio:.3f})"


def test_meshio_reads_the_chris_mra_gmsh_file_back_with_the_same_cells(chris_run):
    """CFD users import the real tree's .msh; it must hold every hexahedron of the .vtu."""
    import meshio
    out = chris_run[2]
    m = meshio.read(out / "hexmesh.msh")
    grid = read_mesh(out / "hexmesh.vtu")
    hexes = sum(len(c.data) for c in m.cells if c.type == "hexahedron")
    assert hexes == grid.GetNumberOfCells(), f".msh has {hexes} hexahedra, .vtu {grid.GetNumberOfCells()}"
    assert {"lumen", "wall", "inlet", "outlet"} <= set(m.field_data), "physical groups missing from the .msh"


def test_cross_sections_do_not_twist_along_a_bent_vessel():
    """Twisted sections shear the cells; rotation-minimizing frames keep them from turning about the axis."""
    from BrainMeshLib.hexmesh.bezier import rotation_minimizing_frames
    t = np.linspace(0, 1, 400)
    # a planar S-bend: a frame that starts normal to the plane must stay normal to it
    pts = np.c_[20 * t, 4 * np.sin(2 * np.pi * t), np.zeros_like(t)]
    tan = np.gradient(pts, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    nrm = rotation_minimizing_frames(pts, tan, np.array([0.0, 0.0, 1.0]))
    assert np.min(np.abs(nrm[:, 2])) > 1 - 1e-9, "the section frame turned about the axis of a planar bend"
    # a helix: the frame's angular velocity about the tangent must vanish (up to the step size)
    pts = np.c_[5 * np.cos(6 * t), 5 * np.sin(6 * t), 20 * t]
    tan = np.gradient(pts, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    nrm = rotation_minimizing_frames(pts, tan, np.array([1.0, 0.0, 0.0]))
    spin = np.einsum("ij,ij->i", np.cross(nrm[:-1], nrm[1:]), tan[:-1])
    assert np.max(np.abs(spin)) < 1e-3, f"the frame spins about the helix axis by up to {np.max(np.abs(spin)):.1e} rad/step"


def test_a_picture_of_the_phantom_mesh_is_written_for_a_person_to_check(phantom_run, output_dir):
    """Numbers can pass while the mesh looks wrong; a picture of the boundary labels lets a person see it."""
    run = phantom_run[1]
    b = run["result"].boundary
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputData(b)
    mapper.SetScalarModeToUseCellFieldData()
    mapper.SelectColorArray("boundary")
    mapper.SetScalarRange(1, 6)
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    ren = vtk.vtkRenderer()
    ren.AddActor(actor)
    ren.SetBackground(1, 1, 1)
    win = vtk.vtkRenderWindow()
    win.SetOffScreenRendering(1)
    win.AddRenderer(ren)
    win.SetSize(800, 800)
    cam = ren.GetActiveCamera()
    cam.SetPosition(0, -1, 0)      # from the front (LPS: anterior is -y)
    cam.SetFocalPoint(0, 0, 0)
    cam.SetViewUp(0, 0, 1)
    ren.ResetCamera()
    try:
        win.Render()
    except Exception as exc:  # pragma: no cover - no off-screen OpenGL on this machine
        pytest.skip(f"no off-screen rendering: {exc}")
    grab = vtk.vtkWindowToImageFilter()
    grab.SetInput(win)
    grab.Update()
    img = vtk_to_numpy(grab.GetOutput().GetPointData().GetScalars())
    path = output_dir / "hexmesh_phantom_boundary.png"
    writer = vtk.vtkPNGWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(grab.GetOutput())
    writer.Write()
    assert path.is_file() and img.std() > 5, "the picture is blank: nothing was rendered"
