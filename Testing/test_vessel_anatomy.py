"""Anatomical names of the arterial graph and the flow at the named inlets (quick lane).

The phantom's truth trees (BrainMeshLib.phantom.vessels, built in memory in a second) carry the
names the naming must find; they are stripped, the graph is named again and compared
segment by segment, for several seeds and for variants of the circle of Willis made by
removing segments (missing Acomm, missing Pcomm, missing A1, a P1 missing as in a fetal PCA).
"""

import numpy as np
import pytest

from BrainMeshLib.flow.network import flow_table, solve_flow
from BrainMeshLib.io.markups import centerline_markups, parse_curve_name
from BrainMeshLib.phantom.anatomy import draw_anatomy
from BrainMeshLib.phantom.vessels import build_vessels
from BrainMeshLib.vessels.anatomy import CIRCLE_OF_WILLIS, HeadFrame, name_arteries, set_names
from BrainMeshLib.vessels.branches import branch_rows
from BrainMeshLib.vessels.graph import polydata_from_segments, VesselGraph

_TREES = {}


def truth_segments(seed: int):
    """Segment dicts (points, radii, type, name) of the phantom's truth trees, head frame (LPS mm)."""
    if seed not in _TREES:
        rng = np.random.default_rng(seed)
        an = draw_anatomy(rng)
        g = build_vessels(an, rng)
        _TREES[seed] = [{"points": s.points, "radii": np.full(len(s.points), s.radius_mm), "type": s.type,
                         "name": s.name} for s in g.segments]
    return _TREES[seed]


def renamed(segments, drop=(), rotate_deg: float = 0.0, shift=(0.0, 0.0, 0.0)):
    """Graph of *segments* without names and without the segments named in *drop*, rigidly moved;
    returns (graph, truth names per segment)."""
    keep = [s for s in segments if s["name"] not in drop]
    a = np.radians(rotate_deg)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    moved = [{**s, "points": s["points"] @ rot.T + np.asarray(shift), "name": ""} for s in keep]
    g = VesselGraph.from_polydata(polydata_from_segments(moved))
    return g, [s["name"] for s in keep]


def agreement(names, truth, which=CIRCLE_OF_WILLIS):
    """Share of the truth segments named in *which* that got their name."""
    pairs = [(n, t) for n, t in zip(names, truth) if t in which]
    return sum(n == t for n, t in pairs) / max(len(pairs), 1), [(t, n) for n, t in pairs if n != t]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_circle_of_willis_of_the_phantom_truth_is_named(seed):
    """Every artery of the circle (basilar, ICAs, M1, A1, Acomm, Pcomms, P1) gets its truth name,
    also with the head turned by 8 degrees and moved: positions count in the head's frame."""
    for rot, shift in ((0.0, (0, 0, 0)), (8.0, (12.0, -30.0, 40.0))):
        g, truth = renamed(truth_segments(seed), rotate_deg=rot, shift=shift)
        res = name_arteries(g, HeadFrame(origin=np.asarray(shift, float)))
        share, wrong = agreement(res.names, truth)
        assert share == 1.0, f"seed {seed}, turned {rot} deg: wrong names (truth, given): {wrong}"
        assert set(res.inlets) == {"L_ICA", "R_ICA", "basilar"}, res.inlets
        # the continuations are named by their artery (M2, A2, P2) and nothing else is named
        for n, t in zip(res.names, truth):
            if n.endswith(("_M2", "_A2", "_P2")):
                assert t.startswith(n), f"seed {seed}: {t} named {n}"
            if n and n not in CIRCLE_OF_WILLIS and not n.endswith(("_M2", "_A2", "_P2")):
                pytest.fail(f"unexpected name {n} on {t}")


@pytest.mark.parametrize("drop", [("Acomm",), ("L_Pcomm",), ("R_Pcomm", "L_Pcomm"), ("R_ACA_A1",),
                                  ("L_PCA_P1",)])
def test_variants_of_the_circle_keep_the_other_names(drop):
    """A missing Acomm, Pcomm, A1 or P1 (fetal PCA) leaves that name out and the others right."""
    for seed in (0, 1):
        g, truth = renamed(truth_segments(seed), drop=drop)
        res = name_arteries(g)
        share, wrong = agreement(res.names, truth)
        assert share >= 0.999, f"seed {seed} without {drop}: wrong names (truth, given): {wrong}"
        for d in drop:
            assert d not in res.names, f"seed {seed}: {d} was removed but a segment is named {d}"


def test_vertebrals_below_the_basilar_are_named_and_feed_it():
    """Two vertebrals joining below the basilar: named L_VA / R_VA, the basilar above them, and
    the inflow enters at the vertebrals, not at the basilar."""
    segs = [dict(s) for s in truth_segments(0)]
    ba = next(s for s in segs if s["name"] == "basilar")
    low = ba["points"][0]
    for tag, sgn in (("L_VA", 1.0), ("R_VA", -1.0)):
        p = np.linspace(low + np.array([sgn * 12.0, 6.0, -22.0]), low, 12)
        segs.append({"points": p, "radii": np.full(12, 1.3), "type": 0, "name": tag})
    g, truth = renamed(segs)
    res = name_arteries(g)
    share, wrong = agreement(res.names, truth, CIRCLE_OF_WILLIS + ("L_VA", "R_VA"))
    assert share == 1.0, wrong
    assert {"L_VA", "R_VA", "L_ICA", "R_ICA"} <= set(res.inlets) and "basilar" not in res.inlets
    flow = solve_flow(_named(g, res.names), outlet_rule="murray")
    by_name = {flow.inlet_names[n]: q for n, q in flow.boundary_inflow_ml_min.items() if n in flow.inlet_names}
    assert set(by_name) == {"L_VA", "R_VA", "L_ICA", "R_ICA"}, by_name
    assert by_name["L_VA"] + by_name["R_VA"] == pytest.approx(0.28 * 717.0, rel=0.03)


def _named(g: VesselGraph, names):
    pd = g.to_polydata()
    set_names(pd, names, VesselGraph.from_polydata(pd))
    return VesselGraph.from_polydata(pd)


@pytest.mark.parametrize("drop", [(), ("L_Pcomm",)])
def test_the_named_inlets_carry_the_literature_split_and_every_junction_balances(drop):
    """Zarrinkoob 2015: 72 % of 717 mL/min through the ICAs, 28 % vertebrobasilar; mass kept at
    every junction (<= 1e-9); the circle's collaterals (Acomm, Pcomm) are rows of flow.tsv."""
    g, _ = renamed(truth_segments(1), drop=drop)
    g = _named(g, name_arteries(g).names)
    res = solve_flow(g, outlet_rule="murray")
    by_name = {res.inlet_names[n]: q for n, q in res.boundary_inflow_ml_min.items() if g.nodes[n].system == "artery"}
    assert set(by_name) == {"L_ICA", "R_ICA", "basilar"}, by_name
    total = sum(by_name.values())
    assert (by_name["L_ICA"] + by_name["R_ICA"]) / total == pytest.approx(0.72, abs=0.03)
    assert by_name["basilar"] / total == pytest.approx(0.28, abs=0.03)
    assert res.junction_mass_error() <= 1e-9, res.junction_mass_error()
    tin, tout = res.total_inflow_ml_min("artery"), res.total_outflow_ml_min("artery")
    assert abs(tin - tout) / tin <= 1e-9
    rows = [r.split("\t") for r in flow_table(res).splitlines()]
    col = rows[0].index("name")
    named = {r[col] for r in rows[1:]}
    assert "R_Pcomm" in named and "Acomm" in named and ("L_Pcomm" in named) == (not drop)
    pcomm = [float(r[rows[0].index("flow_ml_min")]) for r in rows[1:] if r[col] == "R_Pcomm"]
    assert all(np.isfinite(pcomm)) and max(abs(q) for q in pcomm) > 1e-3, "no collateral flow in the Pcomm"


def test_murray_outlets_share_the_inflow_by_the_cube_of_the_radius():
    """With the bed's resistance behind every outlet, the outlets' flows follow r^3 closely."""
    g, _ = renamed(truth_segments(0))
    g = _named(g, name_arteries(g).names)
    res = solve_flow(g, outlet_rule="murray", veins=False)
    outs = [n for n in res.outlet_resistance_pa_s_m3]
    net = res.node_net_outflow_ml_min()
    q = np.array([-net[n] for n in outs])
    r3 = np.array([g.segments[g.incident_segments(n)[0]].radii[-1] ** 3 for n in outs])
    share = r3 / r3.sum() * q.sum()
    assert np.all(q > 0), "every outlet drains"
    assert np.max(np.abs(q - share) / share) < 0.5, "outlet flows far from Murray's r^3 shares"
    assert np.corrcoef(q, share)[0, 1] > 0.95


def test_without_names_the_inlets_fall_back_to_position_and_say_so():
    g, _ = renamed(truth_segments(0))
    res = solve_flow(g)
    assert not any(n in ("L_ICA", "R_ICA") for n in res.inlet_names.values())
    assert sum(res.boundary_inflow_ml_min[n] for n in res.inlet_names) == pytest.approx(717.0)
    pd = g.to_polydata()
    names = [""] * len(g.segments)
    names[0] = "L_MCA_M1"          # named, but no inlet name: the note says so
    set_names(pd, names, VesselGraph.from_polydata(pd))
    res = solve_flow(VesselGraph.from_polydata(pd))
    assert any("no named inlet" in n for n in res.notes), res.notes


def test_names_reach_branches_tsv_and_the_curves():
    g, truth = renamed(truth_segments(0))
    pd = g.to_polydata()
    gg = VesselGraph.from_polydata(pd)
    res = name_arteries(gg)
    set_names(pd, res.names, gg)
    rows = branch_rows(pd)
    assert [r["name"] for r in rows] == res.names
    doc = centerline_markups(pd)
    parsed = [parse_curve_name(m["name"]) for m in doc["markups"]]
    assert [p[2] for p in parsed] == res.names
    assert all(p[0] in ("artery", "vein") for p in parsed)
    ica = [m["name"] for m in doc["markups"] if m["name"].endswith("_L_ICA")]
    assert ica and all(parse_curve_name(n)[0] == "artery" for n in ica)


def test_the_report_lists_the_named_arteries_with_their_flow():
    from BrainMeshLib.workflow.report import named_artery_rows
    g, _ = renamed(truth_segments(0))
    pd = g.to_polydata()
    gg = VesselGraph.from_polydata(pd)
    set_names(pd, name_arteries(gg).names, gg)
    rows = branch_rows(pd)
    res = solve_flow(VesselGraph.from_polydata(pd), outlet_rule="murray")
    table = [r.split("\t") for r in flow_table(res).splitlines()]
    flow_rows = [dict(zip(table[0], r)) for r in table[1:]]
    arteries = {r["artery"]: r for r in named_artery_rows(rows, flow_rows)}
    assert set(CIRCLE_OF_WILLIS) <= set(arteries), sorted(arteries)
    ica = arteries["L_ICA"]
    assert ica["flow_ml_min"] == pytest.approx(0.36 * 717.0, rel=1e-6), ica
    assert ica["length_mm"] > 10 and 1.5 < ica["mean_radius_mm"] < 3.0, ica


@pytest.mark.parametrize("drop", [("R_ICA",), ("basilar",)])
def test_an_inlet_outside_the_field_of_view_leaves_no_wrong_name(drop):
    """One ICA (or the basilar) missing, as in an asymmetric field of view: the arteries it
    fed may stay unnamed, but no segment gets a wrong name and the rest of the circle is named."""
    for seed in (0, 1):
        g, truth = renamed(truth_segments(seed), drop=drop)
        res = name_arteries(g)
        wrong = [(t, n) for n, t in zip(res.names, truth) if n in CIRCLE_OF_WILLIS and n != t]
        assert not wrong, f"seed {seed} without {drop}: wrong names (truth, given): {wrong}"
        share, _ = agreement(res.names, truth)
        assert share >= 0.7, f"seed {seed} without {drop}: only {share:.2f} of the circle named"
        assert drop[0] not in res.inlets and ("L_ICA" in res.inlets)
