"""Junction blocks of the vessel hex mesh: the graph prepared for them, their placement and optimization.

Segments through nodes of degree 2 are joined (:func:`merge_connections`), junctions closer than
their radii are contracted into one (:func:`contract_short_segments`), hooks at terminals are cut
(:func:`trim_terminal_hooks`); each junction's separation planes and half-tubes are placed
(:func:`_place_ends`, :func:`_junction_tubes`) and, where the cells are poor, their inner nodes
optimized (:func:`_optimize_junction`). The method is in :mod:`BrainMeshLib.hexmesh.builder`.
"""

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from BrainMeshLib.hexmesh.quality import corner_scaled_jacobian, improve_hex_quality
from BrainMeshLib.hexmesh.templates import _merge_points, _section_points, _signed_volume, _unit
from BrainMeshLib.vessels.graph import (SYSTEM_CODES, Node, Segment, VesselGraph, polydata_from_segments,
                                        segment_metrics)

RHO_MIX = 1.0
H_BASE = 0.5
SEP_CAP = 0.45
TERMINAL_SEP_CAP = 0.95
STUB_RADII = 1.5
H_REACH = 0.8
CONTRACT_RADII = 1.5


@dataclass
class _End:
    """One segment end at a junction."""
    seg: int
    at_start: bool
    sep_mm: float = 0.0             # arc length from the node to the separation plane
    point: np.ndarray = None        # separation point
    e: np.ndarray = None            # unit direction away from the node
    radius: float = 0.0
    u: np.ndarray = None            # diameter direction (parallel to the junction normal)
    w: np.ndarray = None            # n x e: towards the next branch counter-clockwise
    theta: float = 0.0
    steps: int = 2
    arrive: np.ndarray = None       # direction of the branch's sheet where it meets the central line
    theta_arrive: float = 0.0
    to_terminal: bool = False       # the segment's other end is a terminal (no junction shares it)
    whole: bool = False             # a stub: the junction block takes all of it and is capped there


def _junction_normal(dirs: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    if len(dirs) >= 3:
        _, s, vt = np.linalg.svd(dirs - 0.0)
        n = vt[-1]
    else:
        n = np.cross(dirs[0], fallback)
        if np.linalg.norm(n) < 1e-6:
            n = np.cross(dirs[0], [1.0, 0, 0]) if abs(dirs[0][0]) < 0.9 else np.cross(dirs[0], [0, 1.0, 0])
    return _unit(n)


def merge_connections(graph: VesselGraph):
    """Join segments through nodes of degree 2 into one segment each (one smooth sweep).

    Returns the new graph and, per new segment, the BranchIds of the segments it joins.
    """
    if not any(n.degree == 2 for n in graph.nodes):
        return graph, [[s.id] for s in graph.segments]
    seen = np.zeros(len(graph.segments), bool)
    chains = []
    for node in graph.nodes:
        if node.degree == 2:
            continue
        for k in graph.incident_segments(node.id):
            if seen[k]:
                continue
            cur, pts, rad, ids = node.id, [], [], []
            while True:
                seen[k] = True
                s = graph.segments[k]
                forward = s.start_node == cur
                p, r = (s.points, s.radii) if forward else (s.points[::-1], s.radii[::-1])
                pts.append(p if not pts else p[1:])
                rad.append(r if not rad else r[1:])
                ids.append(k)
                cur = s.end_node if forward else s.start_node
                if graph.nodes[cur].degree != 2:
                    break
                nxt = [j for j in graph.incident_segments(cur) if not seen[j]]
                if not nxt:
                    break
                k = nxt[0]
            chains.append((np.vstack(pts), np.concatenate(rad), ids))
    for k in np.flatnonzero(~seen):                 # closed loops of connections: keep as they are
        s = graph.segments[k]
        chains.append((s.points, s.radii, [k]))
    segs = [{"points": p, "radii": r, "type": SYSTEM_CODES[graph.segments[ids[0]].system],
             "branch_id": graph.segments[ids[0]].id, "name": graph.segments[ids[0]].name} for p, r, ids in chains]
    merged = VesselGraph.from_polydata(polydata_from_segments(segs, share_ends=False))
    return merged, [[graph.segments[i].id for i in ids] for _, _, ids in chains]


def trim_terminal_hooks(points_mm: np.ndarray, radii_mm: np.ndarray, start_is_terminal: bool,
                        end_is_terminal: bool) -> Tuple[np.ndarray, np.ndarray]:
    """Drop the last points of a centerline at a terminal end where it turns back on itself.

    Centerline extractors often end a branch with a hook: the last point lies behind the one
    before (the step turns by more than 90 degrees). No tube can be swept through such a
    turn; the hook (well under a radius long) is cut off. Junction ends are never touched.
    """
    p, r = np.asarray(points_mm, float), np.asarray(radii_mm, float)
    for at_end, terminal in ((True, end_is_terminal), (False, start_is_terminal)):
        if not terminal:
            continue
        if not at_end:
            p, r = p[::-1], r[::-1]
        while len(p) > 4:
            a, b = p[-2] - p[-3], p[-1] - p[-2]
            if np.dot(a, b) >= 0:
                break
            p, r = p[:-1], r[:-1]
        if not at_end:
            p, r = p[::-1], r[::-1]
    return p, r


def contract_short_segments(graph: VesselGraph, members: List[List[int]], min_length_radii: float = CONTRACT_RADII):
    """Join the two junctions of every segment shorter than *min_length_radii* radii into one.

    Two bifurcations closer than about two radii leave no room for two separation planes and
    a segment part between them; their blocks would overlap. Such a segment is absorbed into
    one multifurcation block at the midpoint (the k-branch junction of :func:`build_hexmesh`),
    whose half-tubes cover its lumen. A contraction that would turn another segment into a
    loop is not made.

    Returns
    -------
    graph : VesselGraph
        The contracted graph (nodes at the centroid of the junctions they join).
    members : list of list of int
        Per segment of the new graph, the BranchIds it stands for.
    node_groups : list of list of int
        Per node of the new graph, the nodes of the input graph it stands for.
    absorbed : list of list of int
        Per node of the new graph, the BranchIds of the segments absorbed into its junction.
    """
    nodes, segs = graph.nodes, graph.segments
    parent = list(range(len(nodes)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    contracted = set()
    # a triangle of short segments between three junctions (a centerline artefact where
    # vessels run side by side) is one junction: all three are absorbed
    for tri in _short_triangles(graph, CYCLE_RADII):
        for k in tri:
            parent[find(segs[k].start_node)] = find(segs[k].end_node)
            contracted.add(k)
    cand = []
    for k, s in enumerate(segs):
        if s.start_node == s.end_node or nodes[s.start_node].degree < 3 or nodes[s.end_node].degree < 3:
            continue
        r = max(float(s.radii[0]), float(s.radii[-1]))
        if s.length_mm < min_length_radii * r:
            cand.append((s.length_mm / r, k))
    for _, k in sorted(cand):
        s = segs[k]
        a, b = find(s.start_node), find(s.end_node)
        if a == b:
            continue
        # another segment between the two groups would become a loop
        if any(j != k and j not in contracted and {find(segs[j].start_node), find(segs[j].end_node)} == {a, b}
               for j in range(len(segs))):
            continue
        parent[b] = a
        contracted.add(k)
    if not contracted:
        return graph, members, [[n.id] for n in nodes], [[] for _ in nodes]
    roots = sorted({find(i) for i in range(len(nodes))})
    new_of_root = {r: i for i, r in enumerate(roots)}
    groups = [[] for _ in roots]
    for i in range(len(nodes)):
        groups[new_of_root[find(i)]].append(i)
    absorbed = [[] for _ in roots]
    for k in contracted:
        absorbed[new_of_root[find(segs[k].start_node)]].extend(members[k])
    new_nodes = []
    for i, grp in enumerate(groups):
        pos = np.mean([nodes[j].position for j in grp], axis=0)
        new_nodes.append(Node(i, pos, system=nodes[grp[0]].system,
                              radius_mm=max(nodes[j].radius_mm for j in grp)))
    new_segs, new_members = [], []
    for k, s in enumerate(segs):
        if k in contracted:
            continue
        a, b = new_of_root[find(s.start_node)], new_of_root[find(s.end_node)]
        p, r = s.points.copy(), s.radii.copy()
        if len(groups[a]) > 1:
            p, r = np.vstack([new_nodes[a].position, p]), np.concatenate([[r[0]], r])
        if len(groups[b]) > 1:
            p, r = np.vstack([p, new_nodes[b].position]), np.concatenate([r, [r[-1]]])
        m = segment_metrics(p, r)
        new_segs.append(Segment(s.id, a, b, p, r, system=s.system, name=s.name, length_mm=m["length_mm"],
                                mean_radius_mm=m["mean_radius_mm"], min_radius_mm=m["min_radius_mm"],
                                tortuosity=m["tortuosity"], cell_id=s.cell_id))
        new_members.append(members[k])
    return VesselGraph(new_nodes, new_segs), new_members, groups, absorbed


#: the sides of a triangle of segments absorbed into one junction are shorter than this many radii
CYCLE_RADII = 4.0


def _short_triangles(graph: VesselGraph, max_radii: float) -> List[Tuple[int, int, int]]:
    """Triangles of segments between three distinct junctions, each shorter than *max_radii*
    times its largest radius."""
    nodes, segs = graph.nodes, graph.segments
    short = {}
    for k, s in enumerate(segs):
        a, b = s.start_node, s.end_node
        if a == b or nodes[a].degree < 3 or nodes[b].degree < 3:
            continue
        if s.length_mm < max_radii * float(np.max(s.radii)):
            short.setdefault(frozenset((a, b)), k)
    adj: dict = {}
    for pair in short:
        a, b = tuple(pair)
        adj.setdefault(a, set()).add(b)
        adj.setdefault(b, set()).add(a)
    tris, used = [], set()
    for a in sorted(adj):
        for b in sorted(adj[a]):
            for c in sorted(adj[a] & adj.get(b, set())):
                if a < b < c:
                    ks = (short[frozenset((a, b))], short[frozenset((b, c))], short[frozenset((a, c))])
                    if not used & set(ks):
                        tris.append(ks)
                        used.update(ks)
    return tris


def _junction_ends(graph: VesselGraph, node_id: int, curves) -> Optional[List[_End]]:
    ends = []
    for k in graph.incident_segments(node_id):
        s = graph.segments[k]
        if curves[k] is None or s.start_node == s.end_node:
            return None
        other = s.end_node if s.start_node == node_id else s.start_node
        ends.append(_End(k, s.start_node == node_id, to_terminal=graph.nodes[other].degree == 1))
    return ends


def _place_ends(ends0: List[_End], o: np.ndarray, curves, separation_factor: float, shift: float = 0.0):
    """Separation planes of a junction's branches and the junction frame.

    Returns (n, ends sorted by angle, p, q, oc): oc is the point the half-tubes meet at, the
    node moved by *shift* times the smaller radius along the bisector of the narrowest pair
    of branches (towards their carina, so that a narrow bifurcation gets wider wedges).
    """
    ends = [_End(e.seg, e.at_start, to_terminal=e.to_terminal) for e in ends0]
    for e in ends:
        c = curves[e.seg]
        r_end = float(c.radius([0.0 if e.at_start else c.length_mm])[0])
        e.whole = e.to_terminal and c.length_mm < STUB_RADII * r_end
    rmax = 0.0
    for e in ends:
        c = curves[e.seg]
        s_end = 0.0 if e.at_start else c.length_mm
        probe = min(float(c.radius([s_end])[0]), c.length_mm / 3)
        t = c.tangent([probe if e.at_start else c.length_mm - probe])[0]
        e.e = t if e.at_start else -t
        rmax = max(rmax, float(c.radius([s_end])[0]))
    n = _junction_normal(np.array([e.e for e in ends]), ends[0].e)
    p_ax = _unit(ends[0].e - np.dot(ends[0].e, n) * n)
    q_ax = np.cross(n, p_ax)
    for e in ends:
        e.theta = float(np.arctan2(np.dot(e.e, q_ax), np.dot(e.e, p_ax)) % (2 * np.pi))
    ends.sort(key=lambda e: e.theta)
    k_ = len(ends)
    for i, e in enumerate(ends):
        gap_next = (ends[(i + 1) % k_].theta - e.theta) % (2 * np.pi)
        gap_prev = (e.theta - ends[(i - 1) % k_].theta) % (2 * np.pi)
        gap = min(gap_next, gap_prev, np.pi)
        want = separation_factor * rmax / max(np.sin(gap / 2), 0.25)
        # a branch shared with another junction gives each at most SEP_CAP of its length; a
        # branch to a terminal may give its junction all but a thin end part
        cap = (TERMINAL_SEP_CAP if e.to_terminal else SEP_CAP) * curves[e.seg].length_mm
        e.sep_mm = float(curves[e.seg].length_mm if e.whole else min(max(want, rmax), cap))
    # the frame again from the chords node -> separation points, along which the half-tubes run
    for e in ends:
        c = curves[e.seg]
        s_at = e.sep_mm if e.at_start else c.length_mm - e.sep_mm
        e.point = c.point([s_at])[0]
        t = c.tangent([s_at])[0]
        e.e = t if e.at_start else -t
        e.radius = float(c.radius([s_at])[0])
    oc = np.asarray(o, float)
    if shift > 0 and k_ >= 3:
        ch = np.array([_unit(e.point - o) for e in ends])
        nn = _junction_normal(ch, ends[0].e)
        pa = _unit(ch[0] - np.dot(ch[0], nn) * nn)
        qa = np.cross(nn, pa)
        th = np.arctan2(ch @ qa, ch @ pa) % (2 * np.pi)
        order = np.argsort(th)
        gaps = (np.roll(th[order], -1) - th[order]) % (2 * np.pi)
        i = int(np.argmin(gaps))
        ea, eb = ends[order[i]], ends[order[(i + 1) % k_]]
        bis = _unit(_unit(ea.point - o) + _unit(eb.point - o))
        r_pair = min(ea.radius, eb.radius)
        carina = r_pair / max(np.sin(gaps[i] / 2), 1e-3)
        reach = min(shift * r_pair, 0.7 * carina,
                    0.5 * min(np.dot(ea.point - o, bis), np.dot(eb.point - o, bis)))
        oc = oc + max(reach, 0.0) * bis
    chords = np.array([_unit(e.point - oc) for e in ends])
    if k_ >= 3:
        n = _junction_normal(chords, ends[0].e)
    p_ax = _unit(chords[0] - np.dot(chords[0], n) * n)
    q_ax = np.cross(n, p_ax)
    for e, ch in zip(ends, chords):
        e.theta = float(np.arctan2(np.dot(ch, q_ax), np.dot(ch, p_ax)) % (2 * np.pi))
        e.u = _unit(n - np.dot(n, e.e) * e.e)
        e.w = _unit(np.cross(n, e.e))
    ends.sort(key=lambda e: e.theta)
    return n, ends, p_ax, q_ax, oc


def _junction_tubes(o, placed, spread: float, h_cap: float, tpl, axial_step_radii: float,
                    h_base: float = H_BASE, bend: float = 1.0) -> List[np.ndarray]:
    """Sections (m, P, 3) of the k half-tubes of a junction (see :mod:`BrainMeshLib.hexmesh.builder`)."""
    n, ends, p_ax, q_ax, o = placed
    k_ = len(ends)
    rho = RHO_MIX * float(np.max([e.radius for e in ends])) + (1 - RHO_MIX) * float(np.mean([e.radius for e in ends]))
    for e in ends:
        e.steps = max(2, int(np.ceil(np.linalg.norm(e.point - o) / (axial_step_radii * e.radius))))
    # the sheets arrive at the central line at angles spread towards equal spacing, so a
    # narrow gap (two children) can still get a wedge wide enough for well-shaped cells
    theta = np.array([e.theta for e in ends])
    even = theta[0] + 2 * np.pi * np.arange(k_) / k_
    even += np.mean(np.angle(np.exp(1j * (theta - even))))
    arrive_theta = theta + spread * np.angle(np.exp(1j * (even - theta)))
    arrive = [np.cos(t) * p_ax + np.sin(t) * q_ax for t in arrive_theta]
    tubes = []
    for i in range(k_):
        j = (i + 1) % k_
        x_end, y_end = ends[i], ends[j]
        gap = (y_end.theta - x_end.theta) % (2 * np.pi)
        gap_arrive = (arrive_theta[j] - arrive_theta[i]) % (2 * np.pi)
        phi_b = arrive_theta[i] + gap_arrive / 2
        bis = np.cos(phi_b) * p_ax + np.sin(phi_b) * q_ax
        # reach of the union of the two tubes along the bisector: t sin(gap / 2) < r
        r_ref = h_base * max(x_end.radius, y_end.radius) + (1 - h_base) * min(x_end.radius, y_end.radius)
        h_mid = min(r_ref / np.sin(gap / 2), h_cap * r_ref) if gap <= np.pi else r_ref
        # ... but never past the separation planes of the two branches
        reach = min(np.dot(x_end.point - o, bis), np.dot(y_end.point - o, bis))
        if gap <= np.pi / 2 and reach > 0:
            h_mid = max(min(h_mid, H_REACH * reach), 0.5 * min(x_end.radius, y_end.radius))
        stations = []
        for half, arr, sign in ((x_end, arrive[i], 1.0), (y_end, arrive[j], -1.0)):
            t = np.linspace(0.0, 1.0, half.steps + 1)[:, None]
            dist = np.linalg.norm(half.point - o)
            # bend 1: leave along the branch, arrive along the sheet; 0: a straight path
            ctrl = [half.point, half.point - bend * dist / 3 * half.e + (1 - bend) * (o - half.point) / 3,
                    o + bend * dist / 3 * arr + (1 - bend) * (half.point - o) / 3, o]
            center = ((1 - t) ** 3 * ctrl[0] + 3 * (1 - t) ** 2 * t * ctrl[1]
                      + 3 * (1 - t) * t ** 2 * ctrl[2] + t ** 3 * ctrl[3])
            u = _unit((1 - t) * half.u + t * n)
            a = ((1 - t) * half.radius + t * rho)[:, 0]
            # the rim point of the bulge moves on a straight line from the branch's rim to
            # the rim of the bisector section
            rim = (1 - t) * (half.point + half.radius * sign * half.w) + t * (o + h_mid * bis)
            w = rim - center
            w = w - np.sum(w * u, axis=1, keepdims=True) * u
            hh = np.linalg.norm(w, axis=1)
            stations.append((center, u, w / hh[:, None], a, hh))
        (cx, ux, wx, ax, hx), (cy, uy, wy, ay, hy) = stations
        tubes.append(_section_points(np.vstack([cx, cy[::-1][1:]]), np.vstack([ux, uy[::-1][1:]]),
                                     np.vstack([wx, wy[::-1][1:]]), np.concatenate([ax, ay[::-1][1:]]),
                                     np.concatenate([hx, hy[::-1][1:]]), tpl))
    return tubes


def _tubes_quality(tubes: List[np.ndarray], quads: np.ndarray) -> float:
    """Smallest corner scaled Jacobian over a junction's half-tubes (each tube's orientation normalized)."""
    worst = 1.0
    for sec in tubes:
        m, p = sec.shape[:2]
        ids = np.arange(m * p).reshape(m, p)
        hx = np.concatenate([ids[:-1][:, quads], ids[1:][:, quads]], axis=2).reshape(-1, 8)
        sj = corner_scaled_jacobian(sec.reshape(-1, 3), hx)
        if not np.all(np.isfinite(sj)):
            return -1.0
        worst = min(worst, float((sj * np.sign(np.median(sj))).min()))
    return worst


def _optimize_junction(tubes: List[np.ndarray], quads: np.ndarray, radius_mm: float,
                       ends: Optional[List[_End]] = None) -> List[np.ndarray]:
    """Untangle and improve a junction's half-tubes by moving their inner nodes (hex_quality.improve_hex_quality).

    The nodes of the half-disks at the separation planes (first and last section of each
    half-tube, shared with the segment parts) stay fixed, except at the capped end of a stub
    taken whole; nodes shared between half-tubes (sheets, central line) move together, so
    the junction stays conformal.
    """
    pts, hexes, fixed, slices = [], [], [], []
    start = 0
    k_ = len(tubes)
    for i, sec in enumerate(tubes):
        m, p = sec.shape[:2]
        ids = start + np.arange(m * p).reshape(m, p)
        hx = np.concatenate([ids[:-1][:, quads], ids[1:][:, quads]], axis=2).reshape(-1, 8)
        f = np.zeros((m, p), bool)
        f[0] = not (ends and ends[i].whole)
        f[-1] = not (ends and ends[(i + 1) % k_].whole)
        pts.append(sec.reshape(-1, 3))
        hexes.append(hx)
        fixed.append(f.ravel())
        slices.append((start, m, p))
        start += m * p
    pts, fixed = np.vstack(pts), np.concatenate(fixed)
    uniq, inv = _merge_points(pts, 1e-4 * radius_mm)
    hexes = [inv[h] for h in hexes]
    # orient each tube's cells positively
    hexes = [h if np.sum(_signed_volume(uniq, h)) > 0 else h[:, [4, 5, 6, 7, 0, 1, 2, 3]] for h in hexes]
    fixed_u = np.zeros(len(uniq), bool)
    fixed_u[inv[fixed]] = True
    new = improve_hex_quality(uniq, np.vstack(hexes), fixed_u, radius_mm)
    return [new[inv[s0:s0 + m * p]].reshape(m, p, 3) for s0, m, p in slices]


#: a multifurcation that cannot be meshed is split: the two closest branches move this many
#: of their radii away along their mean direction, onto a new bifurcation
SPLIT_RADII = 2.5


def split_multifurcations(graph: VesselGraph, node_ids_to_split, members, groups, absorbed):
    """Split junctions of degree >= 4 into a bifurcation chain (one step per call and node).

    At each node the two branches whose directions are closest leave it for a new node
    SPLIT_RADII of their largest radius away along their mean direction, cut back to it; a
    new segment (radius by Murray's law from the two, capped at the node's largest) joins
    the old node to the new one. Branches too short to be cut are left, and the next pair
    is tried. Returns (graph, members, groups, absorbed) with the bookkeeping of
    :func:`contract_short_segments` extended (the new node stands for the same input nodes,
    the new segment for no input segment).
    """
    nodes = [Node(n.id, n.position.copy(), system=n.system, radius_mm=n.radius_mm) for n in graph.nodes]
    segs = list(graph.segments)
    members, groups, absorbed = list(members), [list(g) for g in groups], [list(a) for a in absorbed]
    next_id = max((s.id for s in segs), default=-1) + 1
    for nid in node_ids_to_split:
        inc = [k for k, s in enumerate(segs) if nid in (s.start_node, s.end_node) and s.start_node != s.end_node]
        if len(inc) < 4:
            continue
        dirs, oriented = {}, {}
        for k in inc:
            s = segs[k]
            p, r = (s.points, s.radii) if s.start_node == nid else (s.points[::-1], s.radii[::-1])
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
            reach = min(2.0 * float(r.max()), arc[-1])
            q = p[min(np.searchsorted(arc, reach), len(p) - 1)]
            dirs[k] = _unit(q - p[0])
            oriented[k] = (p, r, arc)
        pairs = sorted(((float(dirs[a] @ dirs[b]), a, b) for i, a in enumerate(inc) for b in inc[i + 1:]), reverse=True)
        for _, a, b in pairs:
            ra, rb = float(oriented[a][1].max()), float(oriented[b][1].max())
            d = SPLIT_RADII * max(ra, rb)
            if oriented[a][2][-1] < 2.0 * d or oriented[b][2][-1] < 2.0 * d:
                continue
            mean_dir = _unit(dirs[a] + dirs[b])
            new_pos = nodes[nid].position + d * mean_dir
            new = len(nodes)
            nodes.append(Node(new, new_pos, system=nodes[nid].system, radius_mm=max(ra, rb)))
            groups.append(list(groups[nid]))
            absorbed.append([])
            for k in (a, b):
                p, r, arc = oriented[k]
                keep = arc > d
                p2, r2 = np.vstack([new_pos[None], p[keep]]), np.concatenate([[r[keep][0]], r[keep]])
                s = segs[k]
                far = s.end_node if s.start_node == nid else s.start_node
                if s.start_node != nid:
                    p2, r2 = p2[::-1], r2[::-1]
                    start, end = far, new
                else:
                    start, end = new, far
                m = segment_metrics(p2, r2)
                segs[k] = Segment(s.id, start, end, p2, r2, system=s.system, name=s.name, cell_id=s.cell_id, **m)
            r_link = min((ra ** 3 + rb ** 3) ** (1 / 3), max(float(nodes[nid].radius_mm), ra, rb))
            t = np.linspace(0.0, 1.0, 6)[:, None]
            p3 = nodes[nid].position + t * (new_pos - nodes[nid].position)
            r3 = np.full(len(p3), r_link)
            segs.append(Segment(next_id, nid, new, p3, r3, system=nodes[nid].system,
                                name=segs[a].name if segs[a].name == segs[b].name else "",
                                **segment_metrics(p3, r3)))
            members.append([])
            next_id += 1
            break
    return VesselGraph(nodes, segs), members, groups, absorbed
