"""Structured hexahedral vessel meshes: O-grid tubes per segment, conformal junction blocks, caps.

Each segment's centerline and radius is fitted by a smooth cubic B-spline (bezier.py) and
split, as in Hsu et al. 2015, into a segment part between two *separation planes* and
junction parts around the nodes. A segment part is the sweep of an O-grid ("butterfly")
cross-section (a square core of ``core_cells`` x ``core_cells`` quads, ``ring_layers``
rings out to the lumen, ``wall_layers`` rings for the wall, of thickness ``wall_fraction``
times the radius) along rotation-minimizing frames, twisted evenly so that both ends meet
their junctions. The outer ring is scaled so the polygonal lumen has the area of the circle,
so the mesh volume equals the tube volume.

A junction of k >= 3 branches (bifurcations and multifurcations; segments meeting at a node
of degree 2 are first joined and swept as one) is meshed conformally: the branches are
ordered by angle around the junction's normal n (the normal of the plane that best fits the
chords from the node to their separation points); every branch's circular section at its
separation plane is split along its diameter parallel to n into two half-disks, and each
pair of angular neighbours (X, Y) is joined by a bent half-tube, swept from X's half-disk to
a half-section in their bisector plane (all k half-tubes share its diameter, the central
line, of half-length the largest radius) and on to Y's half-disk. The flat sides of the
half-tubes form k shared sheets, one per branch, so every face inside the junction is shared
by exactly two hexahedra (Zhang et al. 2007 use the same decomposition for NURBS). Narrow
bifurcations (children a few tens of degrees apart) are hard for this topology; per junction
a few placements are tried (separation distance, the central line moved towards the carina
of the narrowest pair, sheets turned towards equal angles) and the one with the best cells
kept. Segments are smoothed more (up to 4x the allowed deviation) where a tight bend would
fold the swept section (curvature x radius >= 0.6).

Real trees (TOF-MRA centerlines) add three difficulties, handled before giving up on a block:
two junctions closer than 1.5 radii leave no room for two separation planes, so the short
segment between them is absorbed into one multifurcation block (:func:`contract_short_segments`,
which also absorbs a triangle of segments shorter than 4 radii between three junctions); a
multifurcation (degree >= 4) no placement meshes is split into bifurcations, its two closest
branches moved 2.5 radii out onto a new junction (:func:`split_multifurcations`), and the
junctions are placed again;
a branch that ends at a terminal may give its junction up to 95 % of its length (a branch
shared by two junctions at most 45 %), and a terminal stub shorter than 1.5 radii is taken
whole by its junction block and capped on its half-disks; a centerline that turns back on
itself at a terminal (a hook) is cut there (:func:`trim_terminal_hooks`). Where no placement
gives well-shaped cells, the inner nodes of the junction (and the cap of a stub) are moved by
a Jacobian-based optimization (:func:`hex_quality.improve_hex_quality`, Knupp 2000), the
separation sections shared with segment parts fixed; the best few placements are tried.

Terminal ends are closed by caps labelled inlet or outlet; the boundary is returned as
quads with cell data ``boundary``: 1 inlet, 2 outlet, 3 lumen wall (fluid wall), 4 outer wall
surface, 5 wall ring at a terminal, 6 open face of a junction that could not be meshed.
Hexahedra carry ``region`` 1 (lumen) or 2 (wall). Blocks (segment parts or junctions) with a
hexahedron of scaled Jacobian <= 0.2 are left out and reported, never silently kept.

References
----------
Hsu C-Y, Schneller B, Alaraj A, Flannery M, Zhou XJ, Linninger A. Technologies 2015,
3(2):126-141. doi:10.3390/technologies3020126
Zhang Y, Bazilevs Y, Goswami S, Bajaj CL, Hughes TJR. Patient-specific vascular NURBS
modeling for isogeometric analysis of blood flow. Comput Methods Appl Mech Eng 2007,
196(29-30):2943-2959. doi:10.1016/j.cma.2007.02.009
Wang W et al. Computation of rotation minimizing frames. ACM Trans Graph 2008, 27(1):2.
doi:10.1145/1330511.1330513
Knupp PM. Achieving finite element mesh quality via optimization of the Jacobian matrix norm
and associated quantities. Part II. Int J Numer Methods Eng 2000, 48(8):1165-1185.
doi:10.1002/1097-0207(20000730)48:8<1165::AID-NME940>3.0.CO;2-Y
"""

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np
import vtk
from scipy.spatial import cKDTree
from vtk.util import numpy_support

from BrainMeshLib.core.atomic import atomic_path
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.flow.network import _piece_integrals
from BrainMeshLib.hexmesh.bezier import SegmentCurve, fit_segment_for_sweep, rotation_minimizing_frames
from BrainMeshLib.hexmesh.junctions import (CONTRACT_RADII, _End, _junction_ends, _junction_tubes, _optimize_junction,
                                            _place_ends, _tubes_quality, contract_short_segments, merge_connections,
                                            split_multifurcations, trim_terminal_hooks)
from BrainMeshLib.hexmesh.quality import MIN_SCALED_JACOBIAN, hex_volumes, scaled_jacobian
from BrainMeshLib.hexmesh.templates import _merge_points, _rotate, _section_points, _signed_volume, _unit, disk_template
from BrainMeshLib.vessels.graph import VesselGraph

H_CAP = 2.5
SEARCH_SHIFT = (0.0, 1.0, 2.0, 3.0, 4.0)
SEARCH_SEP = (1.0, 1.5, 2.0, 3.0)
OPTIMIZE_TRIES = 3
#: rounds of splitting the multifurcations no placement meshes
MAX_SPLIT_ROUNDS = 4
INLET, OUTLET, LUMEN_WALL, OUTER_WALL, WALL_END, OPEN = 1, 2, 3, 4, 5, 6
BOUNDARY_NAMES = {INLET: "inlet", OUTLET: "outlet", LUMEN_WALL: "lumen_wall", OUTER_WALL: "outer_wall",
                  WALL_END: "wall_end", OPEN: "open_junction"}
REGION_NAMES = {1: "lumen", 2: "wall"}
# VTK hexahedron faces (outward for a positively oriented cell)
_HEX_FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]])


@dataclass
class HexMeshOptions:
    """Resolution and shape of the vessel hex mesh.

    Attributes
    ----------
    core_cells : int
        Quads along a side of the square core (even).
    ring_layers : int
        Radial layers from the core to the lumen wall.
    wall_layers : int
        Radial layers in the vessel wall (0: no wall region).
    wall_fraction : float
        Wall thickness as a fraction of the local lumen radius.
    axial_step_radii : float
        Axial cell length in units of the local radius.
    max_deviation_fraction : float
        The spline fit of each centerline stays within this fraction of the radius (doubled,
        up to 4x, on a segment bent so tightly that its swept section would fold).
    separation_factor : float
        Distance of a separation plane from its junction, in units of
        r_max / sin(gap / 2) (gap: the smaller angle to the neighbouring branches).
    junction_spread : float
        0..1: how far the half-tube sheets turn from the branch directions towards equal
        angles where they meet at the junction's central line.
    drop_bad_blocks : bool
        Leave out blocks with a hexahedron of scaled Jacobian <= 0.2 (False: keep them, to inspect).
    contract_radii : float
        A segment between two junctions shorter than this many radii is absorbed into one
        junction block (:func:`contract_short_segments`); 0 turns this off.
    """

    core_cells: int = 4
    ring_layers: int = 2
    wall_layers: int = 1
    wall_fraction: float = 0.1
    axial_step_radii: float = 1.0
    max_deviation_fraction: float = 0.25
    separation_factor: float = 1.0
    junction_spread: float = 0.0
    drop_bad_blocks: bool = True
    contract_radii: float = CONTRACT_RADII


@dataclass
class HexMeshResult:
    """The mesh and what it covers.

    Attributes
    ----------
    grid : vtkUnstructuredGrid
        Hexahedra; cell data ``region`` (1 lumen, 2 wall), ``BranchId`` (segment parts; -1 in
        junctions), ``NodeId`` (junctions; -1 in segments), ``ScaledJacobian``.
    boundary : vtkPolyData
        Boundary quads (and the lumen-wall interface) with cell data ``boundary``.
    segments_meshed, segments_total, junctions_meshed, junctions_total : int
        Coverage in terms of the input graph; junctions counted are its nodes of degree >= 3
        (bifurcations and more). A junction block that joins several junctions (and absorbs
        the short segments between them) counts for each of them when it is kept.
    lumen_volume_mm3, tube_volume_mm3, tube_sum_volume_mm3 : float
        Volume of the lumen hexahedra; of the union of the tubes implied by the centerlines
        and radii (:func:`tube_union_volume_mm3`); and the plain sum over segments of
        int pi r^2 ds (which counts junction overlaps more than once).
    notes : list of str
        Blocks left out and why.
    """

    grid: object
    boundary: object
    segments_meshed: int
    segments_total: int
    junctions_meshed: int
    junctions_total: int
    lumen_volume_mm3: float
    tube_volume_mm3: float
    tube_sum_volume_mm3: float = 0.0
    separation_mm: Dict[Tuple[int, bool], float] = field(default_factory=dict)
    notes: List[str] = field(default_factory=list)
    points: Optional[np.ndarray] = None
    hexes: Optional[np.ndarray] = None
    region: Optional[np.ndarray] = None
    boundary_quads: Optional[np.ndarray] = None
    boundary_codes: Optional[np.ndarray] = None


class _Builder:
    """Accumulates points and hexahedra per block; merges coincident points at the end."""

    def __init__(self):
        self.points: List[np.ndarray] = []
        self.hexes: List[np.ndarray] = []
        self.region: List[np.ndarray] = []
        self.block: List[np.ndarray] = []
        self.n_points = 0
        self.caps: List[Tuple[np.ndarray, int]] = []     # (quads in global ids, code)
        self.open_sections: Dict[Tuple[int, bool], np.ndarray] = {}

    def sweep(self, sections: np.ndarray, quads: np.ndarray, region: np.ndarray, block_id: int) -> np.ndarray:
        """Hexahedra between consecutive sections (m, P, 3); returns global ids (m, P)."""
        m, p, _ = sections.shape
        ids = self.n_points + np.arange(m * p).reshape(m, p)
        self.points.append(sections.reshape(-1, 3))
        self.n_points += m * p
        lo = ids[:-1][:, quads]                 # (m-1, Q, 4)
        hi = ids[1:][:, quads]
        hexes = np.concatenate([lo, hi], axis=2).reshape(-1, 8)
        self.hexes.append(hexes)
        self.region.append(np.tile(region, m - 1))
        self.block.append(np.full(len(hexes), block_id))
        return ids


# ---------------------------------------------------------------- the mesher

def build_hexmesh(graph: VesselGraph, options: Optional[HexMeshOptions] = None,
                  progress: Optional[Progress] = None) -> HexMeshResult:
    """Structured hexahedral mesh of every vessel segment and junction of *graph*.

    Parameters
    ----------
    graph : VesselGraph
        Centerlines with radii (mm).
    options : HexMeshOptions, optional
        Resolution, wall thickness, smoothing.
    progress : Progress, optional

    Returns
    -------
    HexMeshResult
    """
    opt = options or HexMeshOptions()
    progress = progress or silent()
    n_original = len(graph.segments)
    original = graph
    graph, members = merge_connections(graph)
    # node ids of the merged graph -> ids of the caller's graph (same positions)
    orig_xyz = np.array([n.position for n in original.nodes])
    node_ids = cKDTree(orig_xyz).query(np.array([n.position for n in graph.nodes]))[1] \
        if len(graph.nodes) else np.zeros(0, int)
    graph, members, groups, absorbed = contract_short_segments(graph, members, opt.contract_radii)
    tpl, quads, region = disk_template(opt.core_cells, opt.ring_layers, opt.wall_layers, opt.wall_fraction)
    upper = np.flatnonzero(tpl[quads].mean(axis=1)[:, 1] > 0)

    # a multifurcation no placement meshes is split into bifurcations and the junctions redone
    merged_ids, split_notes = node_ids, []
    for attempt in range(MAX_SPLIT_ROUNDS + 1):
        segs = graph.segments
        notes = []
        node_groups = [[int(merged_ids[j]) for j in grp] for grp in groups]
        node_ids = np.array([grp[0] for grp in node_groups], dtype=int)
        # 1. curves
        curves: List[Optional[SegmentCurve]] = []
        for k, s in enumerate(segs):
            try:
                pts, rad = trim_terminal_hooks(s.points, s.radii, graph.nodes[s.start_node].degree == 1,
                                               graph.nodes[s.end_node].degree == 1)
                curves.append(fit_segment_for_sweep(pts, rad, opt.max_deviation_fraction))
            except Exception as exc:            # a degenerate centerline: leave it out, say so
                curves.append(None)
                notes.append(f"segment {s.id}: no spline fit ({type(exc).__name__})")
        progress(0.2, "centerlines fitted")

        # 2. junctions: for each, the separation distances and half-tube shape with the best cells
        #    (tried over a few settings; a junction only touches its own branches' separation planes)
        junctions: Dict[int, Tuple[List[_End], List[np.ndarray], float]] = {}
        sep: Dict[Tuple[int, bool], float] = {}
        tried = [(f_sep, shift) for shift in SEARCH_SHIFT for f_sep in SEARCH_SEP]
        for node in graph.nodes:
            if node.degree < 2:
                continue
            ends = _junction_ends(graph, node.id, curves)
            if ends is None:
                notes.append(f"junction at node {node_ids[node.id]}: a branch has no curve or is a loop; not meshed")
                continue
            cands = []
            for f_sep, shift in tried:
                placed = _place_ends(ends, node.position, curves, opt.separation_factor * f_sep, shift)
                for spread, h_base in ((opt.junction_spread, 1.0), (opt.junction_spread, 0.5), (0.3, 0.5)):
                    tubes = _junction_tubes(node.position, placed, spread, H_CAP, tpl, opt.axial_step_radii, h_base)
                    cands.append((placed, tubes, _tubes_quality(tubes, quads[upper])))
                    if cands[-1][2] > 1.5 * MIN_SCALED_JACOBIAN:
                        break
                if cands[-1][2] > 1.5 * MIN_SCALED_JACOBIAN:
                    break
            cands.sort(key=lambda c: -c[2])
            best = cands[0]
            # no placement gives well-shaped cells: optimize the inner nodes of the best few
            for placed, tubes, q0 in cands[:OPTIMIZE_TRIES] if best[2] <= 1.5 * MIN_SCALED_JACOBIAN else []:
                r_ref = float(np.mean([e.radius for e in placed[1]]))
                tubes = _optimize_junction(tubes, quads[upper], r_ref, placed[1])
                q = _tubes_quality(tubes, quads[upper])
                if q > best[2]:
                    best = (placed, tubes, q)
                if best[2] > MIN_SCALED_JACOBIAN:
                    break
            junctions[node.id] = best
            for e in best[0][1]:
                sep[(e.seg, e.at_start)] = e.sep_mm

        bad = [nid for nid, best in junctions.items()
               if best[2] <= MIN_SCALED_JACOBIAN and graph.nodes[nid].degree >= 4]
        if not bad or attempt == MAX_SPLIT_ROUNDS:
            break
        n_before = len(graph.nodes)
        graph, members, groups, absorbed = split_multifurcations(graph, bad, members, groups, absorbed)
        if len(graph.nodes) == n_before:
            break
        split_notes.append(f"{len(graph.nodes) - n_before} multifurcations split into bifurcations for meshing")
        progress(0.2, "multifurcations split")
    notes = split_notes + notes

    # stubs taken whole by their junction
    stub_of = {e.seg: node_id for node_id, ((_, ends, _, _, _), _, _) in junctions.items() for e in ends if e.whole}

    # 3. segment parts
    b = _Builder()
    frames_at: Dict[Tuple[int, bool], np.ndarray] = {}
    end_sections: Dict[Tuple[int, bool], np.ndarray] = {}
    for node_id, ((n, ends, _, _, _), _, _) in junctions.items():
        for e in ends:
            frames_at[(e.seg, e.at_start)] = e.u
    seg_block = {}
    for k, s in enumerate(segs):
        c = curves[k]
        if c is None:
            continue
        s0 = sep.get((k, True), 0.0)
        s1 = c.length_mm - sep.get((k, False), 0.0)
        if s1 - s0 <= 1e-6:
            if stub_of.get(k) is None:
                notes.append(f"segment {s.id}: too short between its junctions; not meshed")
            continue
        r_mean = float(np.mean(c.radius(np.linspace(s0, s1, 9))))
        m = max(2, int(np.ceil((s1 - s0) / (opt.axial_step_radii * r_mean))))
        st = np.linspace(s0, s1, m + 1)
        # densify for the frame propagation, then take every station
        fine = np.linspace(s0, s1, 4 * m + 1)
        fp, ft = c.point(fine), c.tangent(fine)
        first = frames_at.get((k, True))
        if first is None:
            first = np.cross(ft[0], [0, 0, 1.0]) if abs(ft[0][2]) < 0.9 else np.cross(ft[0], [1.0, 0, 0])
        nrm = rotation_minimizing_frames(fp, ft, first)
        target = frames_at.get((k, False))
        if target is not None:
            # twist evenly so the end frame is the junction's, modulo the template's 90 degree symmetry
            phi = np.arctan2(np.dot(np.cross(nrm[-1], target), ft[-1]), np.dot(nrm[-1], target))
            phi = (phi + np.pi / 4) % (np.pi / 2) - np.pi / 4
            frac = (fine - s0) / (s1 - s0)
            nrm = _rotate(nrm, ft, phi * frac)
        nrm, tan, pts = nrm[::4], ft[::4], fp[::4]
        binrm = np.cross(tan, nrm)
        rad = c.radius(st)
        sec = _section_points(pts, nrm, binrm, rad, rad, tpl)
        block_id = len(seg_block)
        seg_block[k] = block_id
        ids = b.sweep(sec, quads, region, block_id)
        end_sections[(k, True)] = ids[0]
        end_sections[(k, False)] = ids[-1]
    progress(0.5, f"{len(seg_block)} segment parts swept")

    # 4. junction blocks
    junction_block = {}
    inlet_nodes = set(graph.inlets("artery")) | set(graph.inlets("vein"))
    reg_up = region[upper]
    for node_id, ((_, ends, _, _, _), tubes, _) in junctions.items():
        block_id = len(seg_block) + len(junction_block)
        junction_block[node_id] = block_id
        for i, sec in enumerate(tubes):
            ids = b.sweep(sec, quads[upper], reg_up, block_id)
            # a stub taken whole is capped on the junction's half-disks at its end
            for e, station in ((ends[i], 0), (ends[(i + 1) % len(ends)], -1)):
                if not e.whole:
                    continue
                s = segs[e.seg]
                term = s.end_node if e.at_start else s.start_node
                cap = ids[station][quads[upper]]
                for reg in (1, 2):
                    code = (INLET if term in inlet_nodes else OUTLET) if reg == 1 else WALL_END
                    if np.any(reg_up == reg):
                        b.caps.append((cap[reg_up == reg], code))
        for e in ends:
            if e.whole:
                absorbed[node_id] = list(absorbed[node_id]) + list(members[e.seg])
    progress(0.7, f"{len(junction_block)} junctions meshed")

    # terminal caps: lumen and wall-ring faces of the end sections
    for k, s in enumerate(segs):
        if k not in seg_block:
            continue
        for at_start, node_id in ((True, s.start_node), (False, s.end_node)):
            if graph.nodes[node_id].degree != 1:
                continue
            ids = end_sections[(k, at_start)]
            cap = ids[quads]
            for reg in (1, 2):
                code = (INLET if node_id in inlet_nodes else OUTLET) if reg == 1 else WALL_END
                if np.any(region == reg):
                    b.caps.append((cap[region == reg], code))
    sep_ids = [end_sections[key] for key in sep if key in end_sections]
    b.separation_ids = np.concatenate(sep_ids) if sep_ids else np.zeros(0, int)
    b.separation_mm = dict(sep)
    return _assemble(graph, b, seg_block, junction_block, junctions, curves, notes, progress,
                     opt.drop_bad_blocks, members, n_original, node_ids, node_groups, absorbed, original)


def _inside_swept_disks(x: np.ndarray, pts: np.ndarray, rad: np.ndarray) -> np.ndarray:
    """Which points x (N, 3) lie inside the tube of swept disks along a polyline with radii."""
    a, d = pts[:-1], np.diff(pts, axis=0)
    l2 = np.einsum("ij,ij->i", d, d)
    ok = l2 > 0
    a, d, l2, r0, dr = a[ok], d[ok], l2[ok], rad[:-1][ok], np.diff(rad)[ok]
    lo, hi = np.minimum(pts[:-1], pts[1:])[ok] - np.maximum(rad[:-1], rad[1:])[ok, None], \
        np.maximum(pts[:-1], pts[1:])[ok] + np.maximum(rad[:-1], rad[1:])[ok, None]
    sel = np.flatnonzero(np.all((x >= lo.min(axis=0)) & (x <= hi.max(axis=0)), axis=1))
    inside = np.zeros(len(x), bool)
    if len(sel) == 0:
        return inside
    xs = x[sel]
    xa = xs[:, None, :] - a[None, :, :]                               # (N, P, 3)
    lam = np.einsum("npk,pk->np", xa, d) / l2
    dist2 = np.einsum("npk,npk->np", xa, xa) - lam ** 2 * l2
    r = r0 + lam * dr
    inside[sel] = np.any((lam >= 0) & (lam <= 1) & (dist2 < r * r), axis=1)
    return inside


def _near_part(seg, from_start: bool, reach_mm: float, step_mm: float):
    """Points and radii of the first *reach_mm* of a segment from one end, resampled every *step_mm*."""
    t = seg.arc_length_mm
    length = t[-1]
    d = min(reach_mm, length)
    s = np.linspace(0.0, d, max(2, int(np.ceil(d / step_mm)) + 1))
    if not from_start:
        s = length - s
    pts = np.c_[[np.interp(s, t, seg.points[:, i]) for i in range(3)]].T
    return pts, np.interp(s, t, seg.radii)


def tube_union_volume_mm3(graph: VesselGraph, samples_per_radius: int = 4, reach_radii: float = 4.0) -> float:
    """Volume (mm^3) of the union of the vessel tubes implied by the centerlines and radii.

    The sum over segments of int pi r^2 ds counts the overlap of branches at every junction
    more than once. Near each junction (within ``reach_radii`` times the largest radius),
    each branch's tube (swept disks along its polyline) is sampled on a cylindrical grid
    (``samples_per_radius`` per radius radially and along the axis, 16 around) and each
    sample weighted by 1 - 1/(number of tubes that contain it): the identity
    V(union) = sum_k int_{tube k} 1 / count gives the overlap to subtract.
    """
    total = float(sum(_piece_integrals(s.points, s.radii)[2].sum() for s in graph.segments))
    n_phi = 16
    for node in graph.nodes:
        ks = graph.incident_segments(node.id)
        if len(ks) < 2 or len(set(ks)) < len(ks):
            continue
        segs = [graph.segments[k] for k in ks]
        r_max = max(float(np.max(sg.radii)) for sg in segs)
        r_min = min(float(np.min(sg.radii)) for sg in segs)
        step = r_min / samples_per_radius
        parts = [_near_part(sg, sg.start_node == node.id, reach_radii * r_max, step) for sg in segs]
        for pts, rad in parts:
            # cylindrical samples of this tube: midpoints in s, rho, phi
            mid = 0.5 * (pts[:-1] + pts[1:])
            tan = np.diff(pts, axis=0)
            ds = np.linalg.norm(tan, axis=1)
            tan = tan / ds[:, None]
            ref = np.where(np.abs(tan[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
            e1 = _unit(np.cross(tan, ref))
            e2 = np.cross(tan, e1)
            r_mid = 0.5 * (rad[:-1] + rad[1:])
            nr = samples_per_radius
            rho = (np.arange(nr) + 0.5) / nr                               # fraction of r
            phi = 2 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
            rr = r_mid[:, None, None] * rho[None, :, None]                 # (S, R, 1)
            xyz = (mid[:, None, None, :] + rr[..., None] * (np.cos(phi)[None, None, :, None] * e1[:, None, None, :]
                                                           + np.sin(phi)[None, None, :, None] * e2[:, None, None, :]))
            w = (ds[:, None, None] * rr * (r_mid[:, None, None] / nr) * (2 * np.pi / n_phi)) * np.ones((1, 1, n_phi))
            xyz, w = xyz.reshape(-1, 3), w.ravel()
            count = np.zeros(len(xyz), int)
            for p2, r2 in parts:
                count += _inside_swept_disks(xyz, p2, r2)
            total -= float(np.sum(w * (1.0 - 1.0 / np.maximum(count, 1))))
    return total


def _hex_grid(points, hexes, cell_arrays: Dict[str, np.ndarray]):
    grid = vtk.vtkUnstructuredGrid()
    vp = vtk.vtkPoints()
    vp.SetData(numpy_support.numpy_to_vtk(np.ascontiguousarray(points, dtype=float), deep=True))
    grid.SetPoints(vp)
    cells = vtk.vtkCellArray()
    offsets = numpy_support.numpy_to_vtk(np.arange(0, 8 * len(hexes) + 1, 8, dtype=np.int64), deep=True)
    conn = numpy_support.numpy_to_vtk(np.ascontiguousarray(hexes.ravel(), dtype=np.int64), deep=True)
    cells.SetData(offsets, conn)
    grid.SetCells(vtk.VTK_HEXAHEDRON, cells)
    for name, v in cell_arrays.items():
        arr = numpy_support.numpy_to_vtk(np.ascontiguousarray(v), deep=True)
        arr.SetName(name)
        grid.GetCellData().AddArray(arr)
    return grid


def _face_keys(faces: np.ndarray, n_points: int) -> np.ndarray:
    """One int64 per quad face: its three smallest point ids (21 bits each)."""
    srt = np.sort(faces, axis=1).astype(np.int64)
    if n_points >= 2 ** 21:
        _, k = np.unique(srt, axis=0, return_inverse=True)
        return k.ravel().astype(np.int64)
    return (srt[:, 0] << 42) | (srt[:, 1] << 21) | srt[:, 2]


def _assemble(graph, b: _Builder, seg_block, junction_block, junctions, curves, notes, progress,
              drop_bad_blocks=True, members=None, n_original=None, node_ids=None, node_groups=None,
              absorbed=None, original=None):
    segs = graph.segments
    pts = np.vstack(b.points) if b.points else np.zeros((0, 3))
    hexes = np.vstack(b.hexes) if b.hexes else np.zeros((0, 8), int)
    region = np.concatenate(b.region) if b.region else np.zeros(0, int)
    block = np.concatenate(b.block) if b.block else np.zeros(0, int)
    r_min = min((float(np.min(s.radii)) for s in segs), default=1.0)
    merged, remap = _merge_points(pts, 1e-4 * r_min)
    hexes = remap[hexes]
    caps = [(remap[q], code) for q, code in b.caps]
    # orientation: swap bottom and top of inverted cells
    vol = _signed_volume(merged, hexes)
    flip = vol < 0
    hexes[flip] = hexes[flip][:, [4, 5, 6, 7, 0, 1, 2, 3]]
    # quality per block: leave out whole blocks with a bad cell
    grid = _hex_grid(merged, hexes, {})
    sj = scaled_jacobian(grid) if len(hexes) else np.zeros(0)
    bad_blocks = set(np.unique(block[~(sj > MIN_SCALED_JACOBIAN)]).tolist()) if drop_bad_blocks else set()
    block_to_seg = {v: k for k, v in seg_block.items()}
    node_ids = np.arange(len(graph.nodes)) if node_ids is None else node_ids
    block_to_node = {v: int(node_ids[k]) for k, v in junction_block.items()}
    for bb in sorted(bad_blocks):
        if bb in block_to_seg:
            notes.append(f"segment {segs[block_to_seg[bb]].id} {segs[block_to_seg[bb]].name}: a hexahedron has "
                         f"scaled Jacobian <= "
                         f"{MIN_SCALED_JACOBIAN} (tight bend or short segment); left out")
        else:
            names = ", ".join(sorted({segs[k].name or str(segs[k].id) for k in
                                      graph.incident_segments([k for k, v in junction_block.items() if v == bb][0])}))
            notes.append(f"junction at node {block_to_node[bb]} ({names}): a hexahedron has scaled Jacobian <= "
                         f"{MIN_SCALED_JACOBIAN}; left out")
    keep = ~np.isin(block, list(bad_blocks))
    hexes, region, block, sj = hexes[keep], region[keep], block[keep], sj[keep]
    used = np.unique(hexes)
    new_id = -np.ones(len(merged), int)
    new_id[used] = np.arange(len(used))
    points = merged[used]
    hexes = new_id[hexes]
    caps = [(new_id[q], code) for q, code in caps if np.all(new_id[q] >= 0)]
    branch = np.array([segs[block_to_seg[x]].id if x in block_to_seg else -1 for x in block], dtype=np.int32)
    node = np.array([block_to_node.get(x, -1) for x in block], dtype=np.int32)
    grid = _hex_grid(points, hexes, {"region": region.astype(np.int32), "BranchId": branch, "NodeId": node,
                                     "ScaledJacobian": sj})
    progress(0.85, f"{len(hexes)} hexahedra")

    # boundary faces: a face is identified by its three smallest point ids (faces of a valid
    # hexahedral mesh share at most an edge), packed into one int64
    faces = hexes[:, _HEX_FACES].reshape(-1, 4)
    owner = np.repeat(np.arange(len(hexes)), 6)
    cap_faces = np.vstack([q for q, _ in caps]) if caps else np.zeros((0, 4), int)
    all_keys = _face_keys(np.vstack([faces, cap_faces]), len(points))   # one numbering for both
    key, cap_keys = all_keys[:len(faces)], all_keys[len(faces):]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    once = counts[inv] == 1
    bface = np.flatnonzero(once)
    codes = np.zeros(len(faces), int)
    codes[bface] = np.where(region[owner[bface]] == 2, OUTER_WALL, LUMEN_WALL)
    if caps:
        cap_codes = np.concatenate([np.full(len(q), code) for q, code in caps])
        order = np.argsort(cap_keys)
        cap_keys, cap_codes = cap_keys[order], cap_codes[order]
        pos = np.clip(np.searchsorted(cap_keys, key[bface]), 0, len(cap_keys) - 1)
        hit = cap_keys[pos] == key[bface]
        codes[bface[hit]] = cap_codes[pos[hit]]
    # faces left open at a separation plane (the block on the other side was left out)
    in_sep = np.zeros(len(points) + 1, bool)
    sep_new = new_id[remap[b.separation_ids]] if len(b.separation_ids) else np.zeros(0, int)
    in_sep[sep_new[sep_new >= 0]] = True
    open_face = np.all(in_sep[faces[bface]], axis=1)
    codes[bface[open_face]] = OPEN
    # lumen-wall interface
    twice = np.flatnonzero(counts[inv] == 2)
    order = np.argsort(inv[twice], kind="stable")
    pairs = twice[order].reshape(-1, 2)
    interface = pairs[region[owner[pairs[:, 0]]] != region[owner[pairs[:, 1]]]]
    iface = np.where(region[owner[interface[:, 0]]] == 1, interface[:, 0], interface[:, 1])
    bq = np.vstack([faces[bface], faces[iface]]) if len(iface) else faces[bface]
    bc = np.concatenate([codes[bface], np.full(len(iface), LUMEN_WALL)])
    boundary = _quad_polydata(points, bq, bc)

    lumen = float(np.sum(hex_volumes(grid)[region == 1])) if len(hexes) else 0.0
    tube_sum = float(sum(_piece_integrals(s.points, s.radii)[2].sum() for s in segs))
    tube = tube_union_volume_mm3(graph)
    members = members or [[s.id] for s in segs]
    segments_meshed = sum(len(members[k]) for k in seg_block if seg_block[k] not in bad_blocks)
    # coverage in terms of the caller's graph: a junction block stands for the junctions it
    # joins and the short segments it absorbs
    original = original or graph
    node_groups = node_groups or [[int(i)] for i in node_ids]
    absorbed = absorbed or [[] for _ in graph.nodes]
    big = [n.id for n in original.nodes if n.degree >= 3]
    kept = [nid for nid in junction_block if junction_block[nid] not in bad_blocks]
    segments_meshed += sum(len(absorbed[nid]) for nid in kept)
    # a junction of the caller's graph is meshed when every block standing for it is kept (a
    # split multifurcation has two)
    owners: Dict[int, List[int]] = {}
    for nid in junction_block:
        for j in node_groups[nid]:
            owners.setdefault(j, []).append(nid)
    kept_set = set(kept)
    junctions_meshed = sum(1 for j in big if owners.get(j) and all(nid in kept_set for nid in owners[j]))
    return HexMeshResult(grid=grid, boundary=boundary, segments_meshed=segments_meshed, segments_total=n_original or len(segs),
                         junctions_meshed=junctions_meshed, junctions_total=len(big), lumen_volume_mm3=lumen,
                         tube_volume_mm3=tube, tube_sum_volume_mm3=tube_sum, separation_mm=b.separation_mm,
                         notes=notes, points=points, hexes=hexes, region=region,
                         boundary_quads=bq, boundary_codes=bc)


def _quad_polydata(points, quads, codes):
    poly = vtk.vtkPolyData()
    vp = vtk.vtkPoints()
    vp.SetData(numpy_support.numpy_to_vtk(np.ascontiguousarray(points, dtype=float), deep=True))
    poly.SetPoints(vp)
    cells = vtk.vtkCellArray()
    offsets = numpy_support.numpy_to_vtk(np.arange(0, 4 * len(quads) + 1, 4, dtype=np.int64), deep=True)
    conn = numpy_support.numpy_to_vtk(np.ascontiguousarray(quads.ravel(), dtype=np.int64), deep=True)
    cells.SetData(offsets, conn)
    poly.SetPolys(cells)
    arr = numpy_support.numpy_to_vtk(np.ascontiguousarray(codes, dtype=np.int32), deep=True)
    arr.SetName("boundary")
    poly.GetCellData().AddArray(arr)
    return poly


def write_gmsh(result: HexMeshResult, path) -> None:
    """Write the mesh as gmsh 2.2 (.msh) with physical groups: volumes lumen (1) and wall (2);
    surfaces inlet (1), outlet (2), lumen_wall (3), outer_wall (4), wall_end (5), open_junction (6)."""
    import meshio
    cells = [("hexahedron", result.hexes.astype(np.int64)), ("quad", result.boundary_quads.astype(np.int64))]
    phys = [result.region.astype(np.int32), result.boundary_codes.astype(np.int32)]
    field_data = {name: np.array([v, 3]) for v, name in REGION_NAMES.items()}
    field_data.update({name: np.array([v, 2]) for v, name in BOUNDARY_NAMES.items()})
    mesh = meshio.Mesh(result.points, cells, cell_data={"gmsh:physical": phys, "gmsh:geometrical": phys},
                       field_data=field_data)
    with atomic_path(path) as tmp:
        meshio.write(str(tmp), mesh, file_format="gmsh22", binary=True)
