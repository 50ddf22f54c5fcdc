"""Multifurcations the junction template cannot mesh are split into bifurcations (quick lane)."""

import numpy as np

from BrainMeshLib.hexmesh.builder import build_hexmesh, OPEN
from BrainMeshLib.hexmesh.junctions import split_multifurcations, SPLIT_RADII
from BrainMeshLib.hexmesh.quality import scaled_jacobian
from BrainMeshLib.vessels.graph import polydata_from_segments, VesselGraph


def _star(arms, n=16):
    c = np.zeros(3)
    segs = []
    for i, (p, r) in enumerate(arms):
        p = np.asarray(p, float)
        segs.append({"points": np.linspace(p, c, n) if i == 0 else np.linspace(c, p, n), "radii": r})
    return VesselGraph.from_polydata(polydata_from_segments(segs))


def test_a_four_way_junction_splits_into_two_bifurcations_along_its_closest_pair():
    g = _star([((0, 0, -20), 1.5), ((4, 0, 20), 1.0), ((-4, 0, 20), 1.0), ((20, 0, 0), 0.9)])
    hub = next(n.id for n in g.nodes if n.degree == 4)
    members = [[s.id] for s in g.segments]
    out, m2, groups, absorbed = split_multifurcations(g, [hub], members, [[n.id] for n in g.nodes],
                                                      [[] for _ in g.nodes])
    degrees = sorted(n.degree for n in out.nodes if n.degree >= 3)
    assert degrees == [3, 3], f"expected two bifurcations, got degrees {degrees}"
    new = len(out.nodes) - 1
    link = [s for s in out.segments if {s.start_node, s.end_node} == {hub, new}]
    assert len(link) == 1 and m2[-1] == [] and groups[new] == groups[hub]
    # the node keeps the parent's radius (1.5 mm, shared end point): the link is SPLIT_RADII of it
    assert abs(link[0].length_mm - SPLIT_RADII * 1.5) < 1e-6, link[0].length_mm
    # the two upward children (the closest pair) moved to the new node, which lies above the hub
    moved = [s for s in out.segments if new in (s.start_node, s.end_node) and s is not link[0]]
    assert len(moved) == 2 and all(abs(s.points[-1][0]) == 4.0 for s in moved)
    assert out.nodes[new].position[2] > 2.0
    total = sum(s.length_mm for s in out.segments)
    assert total < sum(s.length_mm for s in g.segments) + 1e-6, "splitting only shortens the moved branches"


def test_a_four_way_junction_is_meshed_and_closed():
    g = _star([((0, 0, -20), 2.2), ((25, 0, 5), 1.8), ((-10, -15, 5), 1.5), ((0, 15, 2), 0.7)])
    r = build_hexmesh(g)
    assert r.junctions_meshed == r.junctions_total == 1, r.notes
    assert int(np.sum(np.asarray(r.boundary_codes) == OPEN)) == 0, "an open junction face is left"
    assert float(np.min(scaled_jacobian(r.grid))) > 0.2


def test_a_triangle_of_short_segments_between_three_junctions_becomes_one_junction():
    """Side-by-side vessels give centerlines a small loop of three junctions; it is one junction."""
    from BrainMeshLib.hexmesh.junctions import contract_short_segments
    a, b, c = np.array([0.0, 0, 0]), np.array([2.0, 0, 0]), np.array([1.0, 1.7, 0])
    segs = [{"points": np.linspace(p, q, 5), "radii": 0.7} for p, q in ((a, b), (b, c), (c, a))]
    for p, d in ((a, (-1, -1, 0)), (b, (1, -1, 0)), (c, (0, 1, 0))):
        segs.append({"points": np.linspace(p, p + 15.0 * np.array(d, float) / np.linalg.norm(d), 10), "radii": 0.7})
    g = VesselGraph.from_polydata(polydata_from_segments(segs))
    members = [[s.id] for s in g.segments]
    out, m2, groups, absorbed = contract_short_segments(g, members)
    junctions = [n for n in out.nodes if n.degree >= 3]
    assert len(junctions) == 1 and junctions[0].degree == 3, [n.degree for n in out.nodes]
    assert sorted(sum(absorbed, [])) == [0, 1, 2], absorbed
    assert len(out.segments) == 3
