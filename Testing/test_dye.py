"""Dye transport (artificial angiography): mass conservation, arrival times, mixing, animation output."""

import math

import numpy as np
import pytest

from BrainMeshLib.flow.dye import dye_polydata, run_dye
from BrainMeshLib.flow.network import solve_flow
from BrainMeshLib.vessels.graph import VesselGraph, polydata_from_segments, synthetic_tree


@pytest.fixture(scope="module")
def irregular_run():
    """A bent 5-generation tree with random radii (so transit times are all different)."""
    rng = np.random.default_rng(3)
    pd = synthetic_tree(generations=5, bend_mm=2.5)
    r = pd.GetPointData().GetArray("Radius")
    for i in range(pd.GetNumberOfPoints()):
        r.SetValue(i, r.GetValue(i) * rng.uniform(0.6, 1.4))
    g = VesselGraph.from_polydata(pd)
    flow = solve_flow(g, total_flow_ml_min=40.0)      # slow flow: dye stays in the tree for seconds
    return run_dye(flow, duration_s=10.0, dt_s=0.1)


def test_dye_mass_is_conserved_until_it_leaves_through_the_outlets(irregular_run):
    """An angiogram that creates or loses contrast would show vessels brighter or darker than they are."""
    d = irregular_run
    err = d.mass_balance_error("artery")
    assert err <= 1e-6, f"dye in the tree differs from injected minus washed out by {err:.2e} of the bolus"
    inside = d.mass_in_network["artery"]
    assert inside.max() > 0.5 * d.mass_injected["artery"][-1], "the bolus should fill the tree before it leaves"
    assert d.mass_out["artery"][-1] > 0, "some dye should have left through the outlets within 10 s"


def test_all_dye_leaves_after_the_last_transit():
    """After every path has been flushed the tree must be empty and all dye accounted for at the outlets."""
    g = VesselGraph.from_polydata(synthetic_tree(generations=3, bend_mm=1.0))
    d = run_dye(solve_flow(g, total_flow_ml_min=30.0), duration_s=20.0)
    last = np.nanmax(d.arrival_time_s) + 1.0                      # the tail of the 1 s bolus
    late = d.times_s > last + 0.1
    assert late.any(), "the run should last longer than the slowest path"
    assert np.all(np.abs(d.mass_in_network["artery"][late]) < 1e-9 * d.mass_injected["artery"][-1]), \
        "dye should not linger after the slowest path has been flushed"
    assert d.mass_out["artery"][-1] == pytest.approx(d.mass_injected["artery"][-1], rel=1e-9), \
        "everything injected should come out"


def test_the_arrival_time_at_each_terminal_is_path_length_over_velocity():
    """Arrival times are what an angiogram reads: they must match sum L / v along the path within one step."""
    gens, l0, r0, ratio, q0 = 3, 20.0, 2.0, 0.8, 60.0
    g = VesselGraph.from_polydata(synthetic_tree(generations=gens, root_length_mm=l0, root_radius_mm=r0,
                                                 length_ratio=ratio, share_ends=False))
    dt = 0.1
    d = run_dye(solve_flow(g, total_flow_ml_min=q0), duration_s=10.0, dt_s=dt)
    # analytic: generation k has length l0 ratio^k, radius r0 2^(-k/3), flow q0 / 2^k (symmetric tree)
    t_path = 0.0
    for k in range(gens + 1):
        q_mm3_s = q0 / 2 ** k * 1000 / 60
        v = q_mm3_s / (math.pi * (r0 * 2 ** (-k / 3)) ** 2)
        t_path += l0 * ratio ** k / v
    assert t_path < 10.0, "the analytic arrival must fall within the run"
    leaves = [k for k, s in enumerate(g.segments) if g.nodes[s.end_node].degree == 1]
    assert len(leaves) == 2 ** gens
    for k in leaves:
        c_end = d.point_concentration[k][:, -1]
        arrived = d.times_s[np.flatnonzero(c_end > 1e-12)]
        assert len(arrived), f"dye never reached terminal of segment {k}"
        late = arrived[0] - t_path
        assert 0 <= late < dt + 1e-9, f"sampled arrival {arrived[0]:.3f} s vs analytic {t_path:.3f} s"
        exact = d.arrival_time_s[g.segments[k].end_node]
        assert abs(exact - t_path) < 1e-9, f"exact arrival {exact:.6f} s vs analytic {t_path:.6f} s"


def test_streams_mix_in_proportion_to_their_flows_at_a_junction():
    """Where a clear stream joins a dyed one the concentration must drop by the flow ratio."""
    hub = np.array([0.0, 0.0, 0.0])
    segs = [{"points": np.linspace([-10, 0, -20], hub, 6), "radii": 1.0},
            {"points": np.linspace([10, 0, -20], hub, 6), "radii": 1.0},
            {"points": np.linspace(hub, [0, 0, 30], 6), "radii": 1.3}]
    g = VesselGraph.from_polydata(polydata_from_segments(segs))
    a, b = g.segments[0].start_node, g.segments[1].start_node
    flow = solve_flow(g, inflow_ml_min={a: 10.0, b: 30.0})
    d = run_dye(flow, duration_s=10.0, bolus_s=5.0, inlet_concentration={a: 1.0})
    out = d.point_concentration[2][:, -1]
    plateau = out.max()
    assert plateau == pytest.approx(10.0 / 40.0, rel=1e-12), f"mixed concentration {plateau}, expected 0.25"
    assert d.mass_balance_error() <= 1e-6


def test_the_animation_has_one_concentration_array_per_time_step(irregular_run):
    """Slicer plays the angiogram from these arrays: one per output time, values between 0 and the bolus."""
    from vtk.util.numpy_support import vtk_to_numpy
    d = irregular_run
    poly = dye_polydata(d)
    names = [poly.GetPointData().GetArrayName(i) for i in range(poly.GetPointData().GetNumberOfArrays())]
    conc = [n for n in names if n.startswith("Concentration_t")]
    assert len(conc) == len(d.times_s) == 101, f"{len(conc)} concentration arrays for {len(d.times_s)} times"
    times = vtk_to_numpy(poly.GetFieldData().GetArray("TimeValues"))
    assert np.allclose(times, d.times_s), "the animation must carry its time values"
    vals = np.stack([vtk_to_numpy(poly.GetPointData().GetArray(n)) for n in conc])
    assert vals.min() >= -1e-12 and vals.max() <= 1 + 1e-12, "concentration outside [0, bolus]"
    assert vals[0].max() == pytest.approx(1.0) and vals[-1].max() < vals[10].max(), \
        "the bolus should be at the inlet at t=0 and washing out by 10 s"
