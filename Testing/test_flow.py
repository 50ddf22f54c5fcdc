"""Poiseuille network flow: analytic tubes and bifurcations, mass conservation, boundary conditions, CLI."""

import importlib.util
import math

import numpy as np
import pytest
from scipy.integrate import quad

from BrainMeshLib.cli import main
from BrainMeshLib.io.vtkio import read_mesh, write_mesh
from BrainMeshLib.flow.network import (BLOOD_VISCOSITY_PA_S, MMHG_PA, ML_MIN_M3_S, flow_polydata,
                            pries_relative_viscosity, solve_flow)
from BrainMeshLib.vessels.graph import VesselGraph, polydata_from_segments, read_graph, synthetic_tree


def poiseuille_drop_mmhg(q_ml_min, length_mm, radius_mm, mu=BLOOD_VISCOSITY_PA_S):
    """Analytic Hagen-Poiseuille pressure drop of a uniform tube."""
    q = q_ml_min * ML_MIN_M3_S
    return 8 * mu * (length_mm * 1e-3) * q / (math.pi * (radius_mm * 1e-3) ** 4) / MMHG_PA


def test_a_straight_tube_has_the_hagen_poiseuille_pressure_drop():
    """The network model is only as good as its single tube: dp = 8 mu L Q / (pi r^4)."""
    length, radius, q = 40.0, 1.5, 120.0
    pts = np.linspace([0, 0, -50], [0, 0, -50 + length], 17)
    g = VesselGraph.from_polydata(polydata_from_segments([{"points": pts, "radii": radius}]))
    inlet = g.segments[0].start_node
    r = solve_flow(g, inflow_ml_min={inlet: q}, outlet_pressure_mmhg=5.0)
    expected = poiseuille_drop_mmhg(q, length, radius)
    drop = r.pressure_mmhg[inlet] - r.pressure_mmhg[g.segments[0].end_node]
    assert abs(drop - expected) / expected < 1e-6, f"pressure drop {drop:.9g} vs analytic {expected:.9g} mmHg"
    assert abs(r.flow_ml_min[0] - q) / q < 1e-9, f"the tube should carry the {q} mL/min put in"
    assert r.pressure_mmhg[g.segments[0].end_node] == pytest.approx(5.0), "the outlet keeps its set pressure"
    assert r.radius_mm[0] == pytest.approx(radius, rel=1e-9), "a uniform tube's equivalent radius is its radius"


def test_a_tapered_tube_integrates_the_resistance_with_the_local_radius():
    """Real vessels taper; using the mean radius would misstate the resistance by tens of percent."""
    length, r0, r1, q = 30.0, 2.0, 0.8, 50.0
    pts = np.linspace([0, 0, 0], [0, 0, length], 7)
    rad = np.linspace(r0, r1, 7)
    g = VesselGraph.from_polydata(polydata_from_segments([{"points": pts, "radii": rad}]))
    inlet = g.segments[0].start_node
    res = solve_flow(g, inflow_ml_min={inlet: q})
    integral, _ = quad(lambda s: (r0 + (r1 - r0) * s / length) ** -4, 0, length)   # mm^-3
    expected = 8 * BLOOD_VISCOSITY_PA_S * integral * 1e9 / math.pi * q * ML_MIN_M3_S / MMHG_PA
    drop = res.pressure_mmhg[inlet] - res.pressure_mmhg[g.segments[0].end_node]
    assert abs(drop - expected) / expected < 1e-6, f"tapered drop {drop:.9g} vs quadrature {expected:.9g} mmHg"
    along = res.pressure_along_mmhg(0)
    assert np.all(np.diff(along) < 0), "pressure must fall along the direction of flow"


def test_a_symmetric_bifurcation_splits_the_flow_and_pressure_as_hagen_poiseuille():
    """A Y with equal children must split 50/50 with the analytic drops in parent and children."""
    l0, r0, l1, r1, q = 20.0, 2.0, 15.0, 1.6, 300.0
    hub = np.array([0.0, 0.0, 0.0])
    segs = [{"points": np.linspace(hub - [0, 0, l0], hub, 9), "radii": r0}]
    for sx in (-1, 1):
        end = hub + l1 * np.array([sx * math.sin(0.5), 0, math.cos(0.5)])
        segs.append({"points": np.linspace(hub, end, 9), "radii": r1})
    # own end points per cell, so each segment keeps its radius at the junction (merged by distance)
    g = VesselGraph.from_polydata(polydata_from_segments(segs, share_ends=False))
    inlet = g.segments[0].start_node
    res = solve_flow(g, inflow_ml_min={inlet: q})
    assert np.allclose(res.flow_ml_min[1:], q / 2, rtol=1e-6), f"children carry {res.flow_ml_min[1:]}, not {q / 2}"
    p_hub_expected = poiseuille_drop_mmhg(q / 2, l1, r1)
    p_in_expected = p_hub_expected + poiseuille_drop_mmhg(q, l0, r0)
    hub_id = g.segments[0].end_node
    assert abs(res.pressure_mmhg[hub_id] - p_hub_expected) / p_hub_expected < 1e-6, "junction pressure is off"
    assert abs(res.pressure_mmhg[inlet] - p_in_expected) / p_in_expected < 1e-6, "inlet pressure is off"


@pytest.fixture(scope="module")
def irregular_network():
    """A 6-generation tree with random radii, bends, and one loop (a communicating artery)."""
    rng = np.random.default_rng(7)
    pd = synthetic_tree(generations=6, bend_mm=2.0)
    r = pd.GetPointData().GetArray("Radius")
    for i in range(pd.GetNumberOfPoints()):
        r.SetValue(i, r.GetValue(i) * rng.uniform(0.7, 1.3))
    g = VesselGraph.from_polydata(pd)
    # close a loop between two leaves' parents, like the circle of Willis
    segs = [{"points": s.points, "radii": s.radii} for s in g.segments]
    a, b = g.nodes[g.segments[3].end_node].position, g.nodes[g.segments[40].end_node].position
    segs.append({"points": np.linspace(a, b, 12), "radii": 0.6})
    return VesselGraph.from_polydata(polydata_from_segments(segs))


def test_mass_is_conserved_at_every_junction_and_inflow_equals_outflow(irregular_network):
    """Flow that appears or vanishes at a junction would make every downstream number wrong."""
    g = irregular_network
    res = solve_flow(g)
    assert not res.notes, f"the network should be fully solvable: {res.notes}"
    assert res.junction_mass_error() <= 1e-9, f"junction mass error {res.junction_mass_error():.2e} > 1e-9"
    tin, tout = res.total_inflow_ml_min(), res.total_outflow_ml_min()
    assert abs(tin - tout) / tin <= 1e-9, f"inflow {tin} mL/min but outflow {tout} mL/min"
    assert abs(tin - 717.0) < 1e-9, "the default total cerebral blood flow is 717 mL/min"
    loop = len(g.segments) - 1
    assert abs(res.flow_ml_min[loop]) > 0, "the communicating segment should carry some flow"


def _named_circle():
    line = lambda a, b: np.linspace(a, b, 6)  # noqa: E731
    hub_r, hub_l, hub_p = np.array([8.0, 0, 0]), np.array([-8.0, 0, 0]), np.array([0.0, 15, -5])
    return [
        {"points": line([15, 0, -40], hub_r), "radii": 2.3, "name": "R_ICA"},
        {"points": line([-15, 0, -40], hub_l), "radii": 2.3, "name": "L_ICA"},
        {"points": line([0, 25, -45], hub_p), "radii": 1.5, "name": "basilar"},
        {"points": line(hub_r, [40, 0, 20]), "radii": 1.5, "name": "R_MCA"},
        {"points": line(hub_l, [-40, 0, 20]), "radii": 1.5, "name": "L_MCA"},
        {"points": line(hub_r, hub_p), "radii": 0.8, "name": "R_PComm"},
        {"points": line(hub_l, hub_p), "radii": 0.8, "name": "L_PComm"},
        {"points": line(hub_p, [0, 60, 10]), "radii": 1.2, "name": "PCA"},
    ]


def test_the_default_inflow_splits_72_28_between_the_carotids_and_the_basilar():
    """Zarrinkoob 2015: 72 % of the 717 mL/min through the ICAs (equally), 28 % vertebrobasilar."""
    g = VesselGraph.from_polydata(polydata_from_segments(_named_circle()))
    res = solve_flow(g)
    by_name = {g._terminal_names(n): q for n, q in res.boundary_inflow_ml_min.items()}
    assert by_name["R_ICA"] == pytest.approx(0.36 * 717) and by_name["L_ICA"] == pytest.approx(0.36 * 717), by_name
    assert by_name["basilar"] == pytest.approx(0.28 * 717), by_name
    ica = [k for k, s in enumerate(g.segments) if s.name.endswith("ICA")]
    assert np.allclose(res.flow_ml_min[ica], 0.36 * 717), "each ICA segment carries its inflow"
    assert res.junction_mass_error() <= 1e-9


def test_the_fahraeus_lindqvist_viscosity_falls_in_small_tubes_and_rises_with_hematocrit():
    """The option must reproduce the effect it is named after (Pries 1992): thinner tube, thinner blood."""
    d = np.array([2000.0, 300.0, 100.0, 30.0, 10.0])
    mu = pries_relative_viscosity(d)
    assert np.all(np.diff(mu) < 0), f"relative viscosity should fall from 2 mm to 10 um: {mu}"
    assert np.all(pries_relative_viscosity(d, 0.6) > pries_relative_viscosity(d, 0.3)), "more cells, more viscous"
    g = VesselGraph.from_polydata(synthetic_tree(generations=2, root_radius_mm=0.05, root_length_mm=2.0))
    inlet = g.inlets()[0]
    plain = solve_flow(g, inflow_ml_min={inlet: 1e-3}, viscosity_pa_s=pries_relative_viscosity(1e6) * 1.2e-3)
    fl = solve_flow(g, inflow_ml_min={inlet: 1e-3}, fahraeus_lindqvist=True)
    assert fl.pressure_mmhg[inlet] < plain.pressure_mmhg[inlet], \
        "in 100 um vessels the apparent viscosity should lower the pressure needed for the same flow"


def test_veins_drain_the_arterial_inflow_through_the_sinus_ends():
    """The venous tree must return what the arteries bring, leaving through the jugular ends."""
    import vtk
    app = vtk.vtkAppendPolyData()
    app.AddInputData(synthetic_tree(generations=3))
    veins = synthetic_tree(generations=3, origin_mm=(60, 0, -60), root_radius_mm=3.0, system=1)
    app.AddInputData(veins)
    app.Update()
    g = VesselGraph.from_polydata(app.GetOutput())
    res = solve_flow(g)
    assert res.total_inflow_ml_min("vein") == pytest.approx(res.total_inflow_ml_min("artery")), \
        "venous inflow should equal the arterial inflow"
    assert res.total_outflow_ml_min("vein") == pytest.approx(717.0, rel=1e-9), "veins should drain 717 mL/min"
    vein_root = [k for k, s in enumerate(g.segments) if s.system == "vein"][0]
    s = g.segments[vein_root]
    assert res.pressure_mmhg[s.end_node] > res.pressure_mmhg[s.start_node], \
        "venous blood should flow down to the sinus outlet at the inferior end"


def test_flow_and_pressure_are_written_on_the_centerline_model(tmp_path, irregular_network):
    """Slicer colors the centerlines by these arrays; they must match the solution, node by node."""
    g = irregular_network
    res = solve_flow(g)
    write_mesh(flow_polydata(res), tmp_path / "c.vtp")
    back = read_mesh(tmp_path / "c.vtp")
    from vtk.util.numpy_support import vtk_to_numpy
    p = vtk_to_numpy(back.GetPointData().GetArray("Pressure_mmHg"))
    q = vtk_to_numpy(back.GetCellData().GetArray("Flow_mL_min"))
    assert np.allclose(p[:len(g.nodes)], res.pressure_mmhg), "node pressures differ from the solution"
    assert np.allclose(q, res.flow_ml_min), "segment flows differ from the solution"
    h = read_graph(tmp_path / "c.vtp")
    assert len(h.segments) == len(g.segments), "the model with flow data is still a valid centerline model"


def _write_tree(path, **kw):
    write_mesh(synthetic_tree(**kw), path)
    return path


def test_the_flow_command_writes_the_tables_and_models(tmp_path):
    """`brainmesh flow` is how batch users run the simulation: exit 0 and the docs/DESIGN.md columns."""
    c = _write_tree(tmp_path / "centerlines.vtp", generations=3, bend_mm=1.0)
    before = c.read_bytes()
    out = tmp_path / "out"
    assert main(["flow", "--quiet", "--centerlines", str(c), "--out", str(out)]) == 0
    for name in ("flow.tsv", "dye.tsv", "centerlines_flow.vtp", "dye.vtp"):
        assert (out / name).is_file(), f"{name} was not written"
    header = (out / "flow.tsv").read_text(encoding="utf-8").splitlines()[0].split("\t")
    assert header[:8] == ["branch_id", "start_node", "end_node", "length_mm", "radius_mm", "flow_ml_min",
                          "pressure_start_mmhg", "pressure_end_mmhg"], f"flow.tsv columns: {header}"
    rows = (out / "flow.tsv").read_text(encoding="utf-8").splitlines()[1:]
    assert len(rows) == 15, f"one row per segment expected, got {len(rows)}"
    dye_rows = (out / "dye.tsv").read_text(encoding="utf-8").splitlines()
    assert dye_rows[0].split("\t") == ["time_s", "branch_id", "concentration"]
    assert len(dye_rows) - 1 == 101 * 15, "dye.tsv: 101 times (0..10 s by 0.1 s) x 15 segments"
    assert c.read_bytes() == before, "the input centerlines were modified"


@pytest.mark.parametrize("case", ["missing", "not_vtk", "no_radius"])
def test_a_bad_centerlines_file_makes_the_flow_command_exit_2_with_one_line(tmp_path, capsys, case):
    """Wrong input must say what is wrong in one line and leave no half-written output."""
    c = tmp_path / "c.vtp"
    if case == "not_vtk":
        c.write_text("hello\n")
    elif case == "no_radius":
        pd = synthetic_tree(generations=1)
        pd.GetPointData().RemoveArray("Radius")
        write_mesh(pd, c)
    out = tmp_path / "out"
    assert main(["flow", "--quiet", "--centerlines", str(c), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "centerlines" in err[0], f"expected one error line about the centerlines: {err}"
    assert not out.exists() or not any(out.iterdir()), "nothing may be written on bad input"


@pytest.fixture(scope="module")
def phantom_flow(request):
    if importlib.util.find_spec("BrainMeshLib.phantom.writer") is None:
        pytest.skip("the phantom (BrainMeshLib.phantom.writer) has not landed yet")
    g = read_graph(request.getfixturevalue("phantom_dir") / "truth" / "centerlines.vtp")
    return solve_flow(g)


def test_the_phantom_tree_conserves_mass_with_physiological_inflows(phantom_flow):
    """On the phantom's anatomy the default boundary conditions must give a consistent solution."""
    res = phantom_flow
    assert res.junction_mass_error() <= 1e-9, f"junction mass error {res.junction_mass_error():.2e}"
    tin, tout = res.total_inflow_ml_min("artery"), res.total_outflow_ml_min("artery")
    assert abs(tin - tout) / tin <= 1e-9, f"arterial inflow {tin} vs outflow {tout} mL/min"
    assert abs(tin - 717.0) < 1e-6, "the phantom should receive the default 717 mL/min"
    art = [k for k, s in enumerate(res.graph.segments) if s.system == "artery"]
    assert np.all(np.isfinite(res.flow_ml_min[art])), "every arterial segment should get a flow"
