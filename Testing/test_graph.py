"""The vessel graph built from a centerline model: nodes, segments, metrics, inlets, round trip."""

import importlib.util

import numpy as np
import pytest
import vtk
from vtk.util import numpy_support

from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.vtkio import write_mesh
from BrainMeshLib.vessels.graph import VesselGraph, polydata_from_segments, read_graph, synthetic_tree


def _tree_segments(gap_mm=0.0):
    """A Y: a trunk and two children; children start *gap_mm* away from the trunk end."""
    trunk = np.linspace([0, 0, 0], [0, 0, 20], 11)
    ends = [np.array([8.0, 0, 32]), np.array([-8.0, 0, 32])]
    segs = [{"points": trunk, "radii": np.full(11, 2.0), "branch_id": 10, "name": "trunk"}]
    for i, e in enumerate(ends):
        start = trunk[-1] + gap_mm * (e - trunk[-1]) / np.linalg.norm(e - trunk[-1])
        segs.append({"points": np.linspace(start, e, 9), "radii": np.full(9, 1.6), "branch_id": 11 + i,
                     "name": f"child{i}"})
    return segs


@pytest.fixture(scope="module")
def binary_tree():
    return VesselGraph.from_polydata(synthetic_tree(generations=3, bend_mm=1.5))


def test_segments_meeting_at_a_junction_become_one_node(binary_tree):
    """Flow and meshing need one node per junction: a tree of S segments has S + 1 nodes."""
    g = binary_tree
    assert len(g.segments) == 15, "the synthetic tree should have 15 segments"
    assert len(g.nodes) == len(g.segments) + 1, f"a tree has one node more than segments, got {len(g.nodes)}"
    degrees = sorted(n.degree for n in g.nodes)
    assert degrees.count(3) == 7 and degrees.count(1) == 9, f"expected 7 bifurcations and 9 terminals: {degrees}"
    assert {n.kind for n in g.nodes if n.degree == 3} == {"bifurcation"}


def test_coincident_ends_without_shared_point_ids_are_merged():
    """Some extractors write every cell with its own end points: the junction must still be found."""
    g = VesselGraph.from_polydata(polydata_from_segments(_tree_segments(), share_ends=False))
    assert len(g.nodes) == 4, f"the Y has 4 nodes (3 terminals, 1 bifurcation), got {len(g.nodes)}"
    assert max(n.degree for n in g.nodes) == 3, "the three ends at the junction were not merged"


def test_a_gap_within_the_radius_is_closed_only_when_asked():
    """VMTK can leave a gap of about a radius at junctions; merging it must be a choice, not a guess."""
    pd = polydata_from_segments(_tree_segments(gap_mm=1.0))
    strict = VesselGraph.from_polydata(pd)
    assert len(strict.nodes) == 6, "with the default 1e-3 mm tolerance a 1 mm gap should stay open"
    loose = VesselGraph.from_polydata(pd, merge_within_radius=True)
    assert len(loose.nodes) == 4, f"merging within the radius should close the 1 mm gap, got {len(loose.nodes)} nodes"
    assert len(loose.components()) == 1, "the merged Y should be one connected tree"


def test_length_radius_and_tortuosity_match_the_geometry():
    """branches.tsv reports these numbers; they must equal the analytic values of the curve."""
    t = np.linspace(0, 1, 401)
    amp, length = 3.0, 30.0
    pts = np.c_[amp * np.sin(np.pi * t), np.zeros_like(t), length * t]
    radii = 2.0 - 1.0 * t                                      # linear taper 2 -> 1 mm
    g = VesselGraph.from_polydata(polydata_from_segments([{"points": pts, "radii": radii}]))
    s = g.segments[0]
    fine = np.linspace(0, 1, 200001)
    dense = np.c_[amp * np.sin(np.pi * fine), np.zeros_like(fine), length * fine]
    true_len = np.sum(np.linalg.norm(np.diff(dense, axis=0), axis=1))
    assert abs(s.length_mm - true_len) / true_len < 1e-4, f"length {s.length_mm:.4f} vs {true_len:.4f} mm"
    assert s.min_radius_mm == pytest.approx(1.0), "the minimum radius is the narrow end"
    # length-weighted mean of the taper over arc length (not over t): integrate on the fine curve
    w = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    r_fine = 2.0 - 0.5 * (fine[1:] + fine[:-1])
    true_mean = np.sum(w * r_fine) / np.sum(w)
    assert abs(s.mean_radius_mm - true_mean) < 1e-3, f"mean radius {s.mean_radius_mm:.4f} vs {true_mean:.4f} mm"
    assert s.tortuosity == pytest.approx(true_len / length, rel=1e-4), "tortuosity is arc length over chord"
    assert s.kind == "terminal-terminal", "a lone segment joins two terminals"


def test_segment_kinds_follow_the_end_nodes(binary_tree):
    """The paper groups segments by their ends; branches.tsv uses the same three kinds."""
    g = binary_tree
    kinds = [s.kind for s in g.segments]
    assert kinds[0] == "bifurcation-terminal", "the root runs from the inlet terminal to a bifurcation"
    assert kinds.count("bifurcation-terminal") == 9, "every leaf and the root are bifurcation-terminal"
    assert kinds.count("bifurcation-bifurcation") == 6, "the inner segments join two bifurcations"


def test_the_inlet_of_an_unnamed_tree_is_its_inferior_root(binary_tree):
    """Without names the flow must still enter where the big vessel comes from below."""
    g = binary_tree
    root_low = g.segments[0].start_node
    assert g.inlets("artery") == [root_low], f"inlet should be the root's lower end, got {g.inlets('artery')}"
    assert sorted(g.outlets("artery")) == sorted(set(g.terminals("artery")) - {root_low}), \
        "every other terminal should be an outlet"


def test_named_carotids_and_basilar_are_inlets_and_pica_is_not():
    """With anatomical names (the phantom), the ICAs and the basilar feed the tree; a PICA end is an outlet."""
    def line(a, b, n=5):
        return np.linspace(a, b, n)
    hub = np.array([0.0, 0.0, 0.0])
    segs = [
        {"points": line([20, 0, -40], hub), "radii": 2.2, "name": "R_ICA"},
        {"points": line([-20, 0, -40], [-5, 0, 0]), "radii": 2.2, "name": "L_ICA"},
        {"points": line([-5, 0, 0], hub), "radii": 1.0, "name": "AComm"},
        {"points": line([-5, 0, 0], [-30, 0, 20]), "radii": 1.4, "name": "L_MCA"},
        {"points": line([0, 20, -45], [0, 15, -10]), "radii": 1.5, "name": "basilar"},
        {"points": line([0, 15, -10], [10, 25, -30]), "radii": 0.7, "name": "R_PICA"},
        {"points": line([0, 15, -10], hub), "radii": 1.2, "name": "R_PComm"},
        {"points": line(hub, [30, 0, 20]), "radii": 1.4, "name": "R_MCA"},
    ]
    g = VesselGraph.from_polydata(polydata_from_segments(segs))
    names = {n: g._terminal_names(n) for n in g.inlets("artery")}
    assert sorted(names.values()) == ["L_ICA", "R_ICA", "basilar"], f"inlets found: {names}"
    roles = {names[n]: g.inlet_role(n) for n in names}
    assert roles == {"R_ICA": "anterior", "L_ICA": "anterior", "basilar": "posterior"}, roles
    out_names = sorted(g._terminal_names(n) for n in g.outlets("artery"))
    assert out_names == ["L_MCA", "R_MCA", "R_PICA"], f"outlets found: {out_names}"


def test_separate_trees_are_separate_components():
    """A vein tree and an artery tree that do not touch must not be solved as one network."""
    a = synthetic_tree(generations=1)
    b = synthetic_tree(generations=2, origin_mm=(50, 0, -60), system=1)
    app = vtk.vtkAppendPolyData()
    app.AddInputData(a)
    app.AddInputData(b)
    app.Update()
    g = VesselGraph.from_polydata(app.GetOutput())
    comps = g.components()
    assert [len(c) for c in comps] == [7, 3], f"component sizes {[len(c) for c in comps]}"
    assert {g.segments[k].system for k in comps[0]} == {"vein"}, "the 7-segment tree is the vein"
    assert len(g.inlets("artery")) == 1 and len(g.outlets("vein")) >= 1, "each system gets its own ends"


def test_the_graph_round_trips_through_a_vtp_file(tmp_path, binary_tree):
    """Flow results go back into centerlines.vtp; reading it again must give the same graph and data."""
    g = binary_tree
    flow = np.arange(len(g.segments), dtype=float)
    pressure = np.linspace(100, 10, len(g.nodes))
    poly = g.to_polydata(cell_data={"Flow": flow}, node_data={"Pressure": pressure})
    write_mesh(poly, tmp_path / "c.vtp")
    h = read_graph(tmp_path / "c.vtp")
    assert len(h.nodes) == len(g.nodes) and len(h.segments) == len(g.segments), "topology changed on the way"
    for s, t in zip(g.segments, h.segments):
        assert s.id == t.id and s.start_node == t.start_node and s.end_node == t.end_node
        assert np.allclose(s.points, t.points, atol=1e-9), f"segment {s.id} moved"
        assert np.allclose(s.radii[1:-1], t.radii[1:-1]), f"segment {s.id} radii changed"
    back = numpy_support.vtk_to_numpy(h_poly_array(tmp_path / "c.vtp", "Pressure"))
    assert np.allclose(back[:len(g.nodes)], pressure), "node pressures lost in the file"


def h_poly_array(path, name):
    from BrainMeshLib.io.vtkio import read_mesh
    return read_mesh(path).GetPointData().GetArray(name)


@pytest.mark.parametrize("case", ["missing", "not_vtk", "no_radius", "no_lines", "negative_radius"])
def test_unusable_centerlines_raise_one_clear_input_error(tmp_path, case):
    """A user who passes the wrong file must get one line saying what is wrong, not a traceback."""
    path = tmp_path / "c.vtp"
    pd = synthetic_tree(generations=1)
    if case == "not_vtk":
        path.write_text("this is not a VTK file\n")
    elif case == "no_radius":
        pd.GetPointData().RemoveArray("Radius")
        write_mesh(pd, path)
    elif case == "no_lines":
        pts = vtk.vtkPolyData()
        pts.SetPoints(pd.GetPoints())
        pts.GetPointData().AddArray(pd.GetPointData().GetArray("Radius"))
        write_mesh(pts, path)
    elif case == "negative_radius":
        pd.GetPointData().GetArray("Radius").SetValue(3, -1.0)
        write_mesh(pd, path)
    with pytest.raises(InputError) as err:
        read_graph(path)
    msg = str(err.value)
    assert "\n" not in msg and str(path.name) in msg, f"error should be one line naming the file: {msg!r}"


@pytest.fixture(scope="module")
def phantom_graph(request):
    if importlib.util.find_spec("BrainMeshLib.phantom.writer") is None:
        pytest.skip("the phantom (BrainMeshLib.phantom.writer) has not landed yet")
    phantom_dir = request.getfixturevalue("phantom_dir")
    return read_graph(phantom_dir / "truth" / "centerlines.vtp")


def test_the_phantom_arteries_enter_through_the_carotids_and_the_posterior_circulation(phantom_graph):
    """The default flow split needs both ICAs and the vertebral/basilar inlets found automatically."""
    g = phantom_graph
    inl = g.inlets("artery")
    roles = [g.inlet_role(n) for n in inl]
    assert roles.count("anterior") == 2, f"expected both internal carotids as inlets, got {roles}"
    assert roles.count("posterior") >= 1, f"expected the basilar or vertebrals as inlets, got {roles}"
    zs = np.array([g.nodes[n].position[2] for n in inl])
    all_z = np.array([n.position[2] for n in g.nodes if n.system == "artery"])
    assert np.all(zs < np.percentile(all_z, 30)), "arterial inlets should be at the inferior end of the tree"
    assert len(g.outlets("vein")) >= 1, "the venous tree should drain through the sigmoid/jugular ends"
