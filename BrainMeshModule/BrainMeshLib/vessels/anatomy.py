"""Anatomical names for the arterial graph: the circle of Willis and the arteries around it.

The graph of :mod:`BrainMeshLib.vessels.graph` is matched to the known layout of the circle
of Willis (Gray's Anatomy; Krabbe-Hartkamp et al. 1998 for its variants) in the head's
frame: left (+x in LPS), posterior (+y), superior (+z), with the midline between the two
internal carotids (or the frame's origin when only one is found).

* ICAs: the two thickest inferior terminals ascending on either side of the midline; each is
  followed upwards along its thickest continuation to its terminus, the first junction with
  a lateral branch (M1) and a medial branch running forwards (A1).
* Vertebrals and basilar: the thick inferior terminals behind the carotids; two on opposite
  sides that meet are the vertebrals (the basilar starts where they meet), one near the
  midline is the basilar. The basilar is followed up to its tip, where the two P1 leave to
  the left and right.
* M1 (and A2, P2): from its origin along the dominant continuation until the first junction
  whose two largest branches are of comparable size (the bifurcation into M2 trunks).
* A1: from the ICA terminus medially to the junction near the midline; Acomm: the short
  segment joining the left and right A1/A2 junctions across the midline.
* P1: from the basilar tip laterally to the junction with the Pcomm; Pcomm: the path from the
  ICA back to that junction. Missing Acomm or Pcomm, a missing A1 or P1 (fetal PCA: the PCA
  fed by a large Pcomm) leave those names out and keep the rest.

Short segments (under :data:`CLUSTER_MM`) between two junctions are treated as one junction
(centerline extractors often split a four-way junction into two three-way ones); they take
the name of the artery that enters the junction. Names follow the phantom truth's
vocabulary (docs/DESIGN.md "Additions (2026-12-24)"); "" where a segment is none of these.

References
----------
Krabbe-Hartkamp MJ, van der Grond J, de Leeuw FE, et al. Circle of Willis: morphologic
variation on three-dimensional time-of-flight MR angiograms. Radiology 1998;207(1):103-111.
doi:10.1148/radiology.207.1.9530305
"""

import heapq
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from BrainMeshLib.vessels.graph import VesselGraph

#: segments shorter than this (mm) between two junctions make one junction
CLUSTER_MM = 2.5
#: arc length (mm) over which a branch's direction is taken
DIRECTION_MM = 7.0
#: a junction is a bifurcation of a named trunk when its second branch is this large
#: relative to its first (radius ratio); smaller side branches are passed
BIFURCATION_RATIO = 0.6
#: names of the circle of Willis proper (the arteries the accuracy is scored on)
CIRCLE_OF_WILLIS = ("basilar", "L_ICA", "R_ICA", "L_MCA_M1", "R_MCA_M1", "L_ACA_A1", "R_ACA_A1",
                    "Acomm", "L_Pcomm", "R_Pcomm", "L_PCA_P1", "R_PCA_P1")
#: every name this module gives
NAMES = CIRCLE_OF_WILLIS + ("L_VA", "R_VA", "L_MCA_M2", "R_MCA_M2", "L_ACA_A2", "R_ACA_A2",
                            "L_PCA_P2", "R_PCA_P2")


@dataclass
class HeadFrame:
    """The head's axes in the output frame (LPS mm).

    Attributes
    ----------
    origin : ndarray (3,)
        A point on the midline (mm).
    axes : ndarray (3, 3)
        Rows: unit vectors towards the left, posterior and superior.
    source : str
        Where the frame came from (``"reference image"``, ``"image axes"``).
    """

    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    axes: np.ndarray = field(default_factory=lambda: np.eye(3))
    source: str = "image axes"

    def to_head(self, points: np.ndarray) -> np.ndarray:
        """Points (n, 3) in LPS mm -> (left, posterior, superior) mm from the origin."""
        return (np.asarray(points, float) - self.origin) @ self.axes.T


def head_frame_from_image(image) -> HeadFrame:
    """Midline point of a head image: the centre of its foreground (Otsu), on the image's LPS axes.

    The axes stay those of LPS (heads are scanned near the standard orientation); the origin
    gives the midline when only one internal carotid is found.
    """
    import SimpleITK as sitk
    img = sitk.Cast(image, sitk.sitkFloat32)
    arr = sitk.GetArrayViewFromImage(img)
    if arr.size == 0 or not np.any(arr != arr.flat[0]):
        return HeadFrame()
    mask = sitk.GetArrayViewFromImage(sitk.OtsuThreshold(img, 0, 1)) > 0
    idx = np.argwhere(mask)
    if len(idx) == 0:
        return HeadFrame()
    c = idx.mean(axis=0)[::-1]
    origin = np.array(img.TransformContinuousIndexToPhysicalPoint(tuple(float(v) for v in c)))
    return HeadFrame(origin=origin, axes=np.eye(3), source="reference image")


@dataclass
class Naming:
    """Result of :func:`name_arteries`.

    Attributes
    ----------
    names : list of str
        One per graph segment (positional), "" where unnamed.
    inlets : dict name -> node id
        The inferior terminals of the named inlet arteries (L_ICA, R_ICA, L_VA, R_VA, basilar).
    notes : list of str
        What was found and what was not (for vessels.json).
    """

    names: List[str]
    inlets: Dict[str, int] = field(default_factory=dict)
    notes: List[str] = field(default_factory=list)

    @property
    def named(self) -> bool:
        return any(self.names)


class _Net:
    """The arterial graph seen in the head frame, with junction clusters."""

    def __init__(self, graph: VesselGraph, frame: HeadFrame):
        self.g = graph
        self.frame = frame
        self.art = [k for k, s in enumerate(graph.segments) if s.system == "artery"]
        self.q = {k: frame.to_head(graph.segments[k].points) for k in self.art}
        self.r = {k: _robust_radius(graph.segments[k]) for k in self.art}
        self.node_q = {n.id: frame.to_head(n.position[None])[0] for n in graph.nodes}
        parent = list(range(len(graph.nodes)))

        def find(i):
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for k in self.art:
            s = graph.segments[k]
            if s.length_mm < CLUSTER_MM and graph.nodes[s.start_node].degree > 1 \
                    and graph.nodes[s.end_node].degree > 1:
                parent[find(s.start_node)] = find(s.end_node)
        self.cluster = [find(i) for i in range(len(graph.nodes))]
        self.members: Dict[int, List[int]] = {}
        for i, c in enumerate(self.cluster):
            self.members.setdefault(c, []).append(i)
        self.exits_of: Dict[int, List[Tuple[int, int]]] = {}
        self.internal: Dict[int, List[int]] = {}
        for k in self.art:
            s = graph.segments[k]
            ca, cb = self.cluster[s.start_node], self.cluster[s.end_node]
            if ca == cb:
                self.internal.setdefault(ca, []).append(k)
                continue
            self.exits_of.setdefault(ca, []).append((k, cb))
            self.exits_of.setdefault(cb, []).append((k, ca))
        self.cq = {c: np.mean([self.node_q[n] for n in m], axis=0) for c, m in self.members.items()}

    # ---- geometry
    def oriented(self, k: int, from_cluster: int) -> np.ndarray:
        """Points of segment k in the head frame, starting at the end in *from_cluster*."""
        s = self.g.segments[k]
        return self.q[k] if self.cluster[s.start_node] == from_cluster else self.q[k][::-1]

    def far(self, k: int, from_cluster: int) -> int:
        s = self.g.segments[k]
        a, b = self.cluster[s.start_node], self.cluster[s.end_node]
        return b if a == from_cluster else a

    def exits(self, c: int, exclude: Sequence[int] = ()) -> List[Tuple[int, int]]:
        return [(k, f) for k, f in self.exits_of.get(c, []) if k not in exclude]

    def direction(self, k: int, c: int, reach_mm: float = DIRECTION_MM, depth: int = 3) -> np.ndarray:
        """Unit direction (head frame) from cluster c along segment k over *reach_mm*,
        continuing along the thickest branch when k is shorter."""
        p = self.oriented(k, c)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        if arc[-1] >= reach_mm or depth == 0:
            end = p[min(np.searchsorted(arc, reach_mm), len(p) - 1)]
        else:
            f = self.far(k, c)
            nxt = self.exits(f, exclude=(k,))
            if nxt:
                k2 = max(nxt, key=lambda e: self.r[e[0]])[0]
                d2 = self.direction(k2, f, reach_mm - arc[-1], depth - 1)
                end = p[-1] + d2 * (reach_mm - arc[-1])
            else:
                end = p[-1]
        v = end - self.cq[c]
        n = np.linalg.norm(v)
        return v / n if n > 1e-9 else np.zeros(3)

    def dominant(self, c: int, k_in: int, exits: List[Tuple[int, int]]) -> Tuple[int, int]:
        """The continuation of segment k_in through cluster c: the thickest branch, favouring
        the one that keeps the direction."""
        d_in = -self.direction(k_in, c, reach_mm=4.0, depth=0)
        return max(exits, key=lambda e: self.r[e[0]] * (0.7 + 0.3 * max(float(d_in @ self.direction(e[0], c)), 0.0)))

    # ---- walking
    def walk(self, k: int, c: int, stop, max_mm: float = 80.0, taken=()) -> Tuple[List[int], int, object]:
        """Follow segment k away from cluster c and then the dominant continuation.

        *stop(cluster, k_in, exits, length_mm)* returns None to go on, or a value that ends
        the walk at that cluster. Returns (segments, last cluster, stop value or None).
        """
        path, length = [k], self.g.segments[k].length_mm
        cur = self.far(k, c)
        seen = {c}
        while True:
            seen.add(cur)
            exits = [(e, f) for e, f in self.exits(cur, exclude=path) if e not in taken and f not in seen]
            if not exits:
                return path, cur, None
            hit = stop(cur, path[-1], exits, length)
            if hit is not None:
                return path, cur, hit
            if length >= max_mm:
                return path, cur, None
            e, f = self.dominant(cur, path[-1], exits)
            path.append(e)
            length += self.g.segments[e].length_mm
            cur = f

    def trunk(self, k: int, c: int, max_mm: float = 40.0, taken=()) -> Tuple[List[int], int]:
        """A named trunk (M1, A2, P2): segment k and its continuation until the first
        junction whose two largest branches are comparable (BIFURCATION_RATIO); (segments,
        the cluster it ends at)."""
        def stop(cur, k_in, exits, length):
            rs = sorted((self.r[e] for e, _ in exits), reverse=True)
            return True if len(rs) >= 2 and rs[1] >= BIFURCATION_RATIO * rs[0] else None
        path, end, _ = self.walk(k, c, stop, max_mm=max_mm, taken=taken)
        return path, end

    def shortest(self, sources: Sequence[int], targets: Sequence[int], max_mm: float,
                 banned: Sequence[int] = ()) -> Optional[List[int]]:
        """Shortest path (segments) from any source cluster to any target cluster, not using
        *banned* segments, at most *max_mm* long; None if there is none."""
        tg = set(targets)
        if tg & set(sources):
            return []
        banned = set(banned)
        dist = {s: 0.0 for s in sources}
        back: Dict[int, Tuple[int, int]] = {}
        heap = [(0.0, s) for s in sources]
        while heap:
            d, c = heapq.heappop(heap)
            if d > dist.get(c, np.inf):
                continue
            if c in tg:
                path = []
                while c in back:
                    k, c = back[c]
                    path.append(k)
                return path[::-1]
            for k, f in self.exits(c):
                nd = d + self.g.segments[k].length_mm
                if k in banned or nd > max_mm or nd >= dist.get(f, np.inf):
                    continue
                dist[f] = nd
                back[f] = (k, c)
                heapq.heappush(heap, (nd, f))
        return None


def _robust_radius(seg) -> float:
    """Median radius away from the ends (junction spheres inflate the end radii)."""
    r = np.asarray(seg.radii, float)
    if len(r) >= 5:
        r = r[len(r) // 5: len(r) - len(r) // 5]
    return float(np.median(r))


def _inlet_radius(net: _Net, node: int) -> float:
    k = net.g.incident_segments(node)[0]
    return net.r.get(k, 0.0)


def name_arteries(graph: VesselGraph, frame: Optional[HeadFrame] = None) -> Naming:
    """Name the main arteries of *graph* (see the module docstring).

    Parameters
    ----------
    graph : VesselGraph
        The vessel graph (veins are left unnamed).
    frame : HeadFrame, optional
        The head's axes; default the LPS axes of the graph's frame.

    Returns
    -------
    Naming
    """
    frame = frame or HeadFrame()
    names = [""] * len(graph.segments)
    out = Naming(names=names)
    net = _Net(graph, frame)
    if not net.art:
        out.notes.append("no arteries to name")
        return out
    taken: Dict[int, str] = {}

    def give(segs, name):
        for k in segs:
            if k not in taken:
                taken[k] = name
        return segs

    # ---- inlet candidates: inferior arterial terminals whose vessel rises
    zs = np.concatenate([net.q[k][:, 2] for k in net.art])
    zlo, zhi = float(zs.min()), float(zs.max())
    cands = []
    for n in graph.terminals("artery"):
        z = net.node_q[n][2]
        if z > zlo + max(0.3 * (zhi - zlo), 15.0):
            continue
        k = graph.incident_segments(n)[0]
        c = net.cluster[n]
        if net.direction(k, c, reach_mm=10.0)[2] < -0.2:
            continue            # it runs down: no artery enters the head that way
        cands.append(n)
    cands.sort(key=lambda n: -_inlet_radius(net, n))

    def side(sgn_tag):
        return 1.0 if sgn_tag == "L" else -1.0

    # ---- internal carotids: the thickest pair on either side whose trunks both reach a
    #      terminus (M1 and A1); else one ICA with a terminus (the other outside the field of
    #      view), the midline then being the frame's
    pairs = []
    for i, a in enumerate(cands):
        for b in cands[i + 1:]:
            qa, qb = net.node_q[a], net.node_q[b]
            if not 12.0 <= abs(qa[0] - qb[0]) <= 70.0 or abs(qa[1] - qb[1]) > 25.0 or abs(qa[2] - qb[2]) > 35.0:
                continue
            if qa[0] < qb[0]:
                a, b = b, a
            pairs.append((_inlet_radius(net, a) + _inlet_radius(net, b), a, b))
    pairs.sort(key=lambda t: -t[0])
    r_all = max([_inlet_radius(net, n) for n in cands] or [1.0])
    ica: Dict[str, int] = {}
    traced: Dict[str, tuple] = {}
    mid = 0.0
    for _, a, b in pairs[:6]:
        m = 0.5 * (net.node_q[a][0] + net.node_q[b][0])
        r_ref = max(_inlet_radius(net, a), _inlet_radius(net, b))
        ta, tb = _trace_ica(net, a, 1.0, m, r_ref), _trace_ica(net, b, -1.0, m, r_ref)
        if ta[2] is None or tb[2] is None:
            continue
        ql, qr = net.cq[ta[1]], net.cq[tb[1]]
        # the two termini lie side by side, well apart (a basilar tip is no ICA terminus)
        if ql[0] - qr[0] >= 16.0 and abs(ql[1] - qr[1]) <= 10.0 and min(ql[0] - m, m - qr[0]) >= 6.0:
            ica, traced, mid = {"L": a, "R": b}, {"L": ta, "R": tb}, m
            break
    if not ica:
        for n in cands[:4]:
            x = net.node_q[n][0]
            if abs(x) < 8.0:
                continue
            t = _trace_ica(net, n, float(np.sign(x)), 0.0, _inlet_radius(net, n))
            if t[2] is not None:
                tag = "L" if x > 0 else "R"
                ica, traced = {tag: n}, {tag: t}
                out.notes.append(f"one internal carotid ({tag}_ICA); the other is outside the field of view or not traced")
                break
    if not ica and pairs:
        _, a, b = pairs[0]
        mid = 0.5 * (net.node_q[a][0] + net.node_q[b][0])
        ica = {"L": a, "R": b}
        traced = {t: _trace_ica(net, n, side(t), mid, r_all) for t, n in ica.items()}
    if not ica:
        out.notes.append("no internal carotid found (no thick inferior terminal either side of the midline)")
    ica_post = np.mean([net.node_q[n][1] for n in ica.values()]) if ica else None
    r_ica = max([_inlet_radius(net, n) for n in ica.values()] or [1.0])

    # ---- ICA trunks and termini
    termini: Dict[str, Tuple[int, Optional[int], Optional[int]]] = {}
    ica_clusters: Dict[str, List[int]] = {}
    for tag, n in ica.items():
        path, term, hit = traced[tag]
        c0 = net.cluster[n]
        give(path, f"{tag}_ICA")
        give(net.internal.get(term, []), f"{tag}_ICA")
        clusters = [c0]
        for k in path:
            clusters.append(net.far(k, clusters[-1]))
        ica_clusters[tag] = clusters
        if hit is None:
            out.notes.append(f"{tag}_ICA: no terminus (M1 and A1) found")
            continue
        termini[tag] = (term, hit[0], hit[1])

    # ---- M1 and A1
    a1_end: Dict[str, int] = {}
    a1_node: Dict[str, int] = {}
    for tag, (term, m1, a1) in termini.items():
        sgn = side(tag)
        m1_path, c = net.trunk(m1, term, max_mm=35.0, taken=taken)
        give(m1_path, f"{tag}_MCA_M1")
        for e, f in net.exits(c, exclude=m1_path):
            if e not in taken:
                give(net.trunk(e, c, max_mm=30.0, taken=taken)[0], f"{tag}_MCA_M2")
        if a1 is None:
            out.notes.append(f"{tag}_ACA_A1: not found (missing or hypoplastic A1)")
            continue

        def stop_a1(cur, k_in, exits, length, sgn=sgn):
            if abs(net.cq[cur][0] - mid) < 8.0 and len(exits) >= 2:
                return True
            e, _ = net.dominant(cur, k_in, exits)
            if net.direction(e, cur)[2] > 0.6 and abs(net.cq[cur][0] - mid) < 12.0:
                return True
            return None

        path, end, hit = net.walk(a1, term, stop_a1, max_mm=30.0, taken=taken)
        give(path, f"{tag}_ACA_A1")
        if hit is not None:
            a1_end[tag] = end
            last = graph.segments[path[-1]]
            a1_node[tag] = last.end_node if net.cluster[last.end_node] == end else last.start_node

    # ---- Acomm and A2
    if "L" in a1_end and "R" in a1_end:
        cl, cr = a1_end["L"], a1_end["R"]
        if cl == cr:
            # a short Acomm inside the junction: the internal segments from one A1 to the other
            give(_internal_path(net, cl, a1_node["L"], a1_node["R"]), "Acomm")
        else:
            p = net.shortest([cl], [cr], max_mm=15.0, banned=list(taken))
            if p:
                give(p, "Acomm")
            else:
                out.notes.append("Acomm: not found (missing, or not traced)")
    acomm = [k for k, v in taken.items() if v == "Acomm"]
    for tag, end in a1_end.items():
        ups = [(e, f) for e, f in net.exits(end) if e not in taken]
        if ups:
            e, _ = max(ups, key=lambda x: net.direction(x[0], end)[2] + 0.3 * net.r[x[0]])
            give(net.trunk(e, end, max_mm=40.0, taken=taken)[0], f"{tag}_ACA_A2")
    if len(a1_end) == 1 and not acomm:
        # one A1: the Acomm may still cross to the other side's A2
        tag, end = next(iter(a1_end.items()))
        other = "R" if tag == "L" else "L"
        for e, f in net.exits(end):
            if e in taken:
                continue
            fq = net.cq[f]
            if net.g.segments[e].length_mm <= 15.0 and (fq[0] - mid) * side(other) > 0:
                give([e], "Acomm")
                ups = [(x, y) for x, y in net.exits(f) if x not in taken]
                if ups:
                    x, _ = max(ups, key=lambda u: net.direction(u[0], f)[2])
                    give(net.trunk(x, f, max_mm=40.0, taken=taken)[0], f"{other}_ACA_A2")
                break

    # ---- vertebrals and basilar
    term_post = np.mean([net.cq[t[0]][1] for t in termini.values()]) if termini else None
    rest = [n for n in cands if n not in ica.values()]
    post = []
    for n in rest:
        qn = net.node_q[n]
        if abs(qn[0] - mid) > 25.0 or _inlet_radius(net, n) < max(0.3 * r_ica, 0.5):
            continue
        if term_post is not None and qn[1] < term_post + 3.0:
            continue            # the basilar and vertebrals run behind the ICA termini
        if term_post is None and ica_post is not None and qn[1] < ica_post - 5.0:
            continue
        post.append(n)
    basilar_start = None          # (cluster, incoming segment or None, inlet node)
    near_mid = [n for n in post if abs(net.node_q[n][0] - mid) < 6.0]
    lateral = {t: [n for n in post if side(t) * (net.node_q[n][0] - mid) >= 6.0] for t in ("L", "R")}
    va_paths: Dict[str, Tuple[List[int], int]] = {}
    if lateral["L"] or lateral["R"]:
        for t in ("L", "R"):
            if not lateral[t]:
                continue
            n = max(lateral[t], key=lambda x: _inlet_radius(net, x))

            def stop_va(cur, k_in, exits, length):
                return True if abs(net.cq[cur][0] - mid) < 4.0 else None

            path, end, _ = net.walk(graph.incident_segments(n)[0], net.cluster[n], stop_va, max_mm=60.0,
                                    taken=taken)
            va_paths[t] = (path, end, n)
        if len(va_paths) == 2:
            pl, pr = va_paths["L"][0], va_paths["R"][0]
            common = set(pl) & set(pr)
            if common:   # the vertebrals meet: the basilar starts at the first shared segment
                for t in ("L", "R"):
                    p = va_paths[t][0]
                    i = min(p.index(k) for k in common)
                    va_paths[t] = (p[:i], None, va_paths[t][2])
    if va_paths:
        for t, (path, end, n) in va_paths.items():
            give(path, f"{t}_VA")
            out.inlets[f"{t}_VA"] = n
        starts = []
        for t, (path, end, n) in va_paths.items():
            c = net.cluster[n]
            for k in path:
                c = net.far(k, c)
            starts.append((c, path[-1] if path else None))
        c, k_in = starts[0]
        outs = [(e, f) for e, f in net.exits(c) if e not in taken]
        if outs:
            e, f = max(outs, key=lambda x: net.r[x[0]] + net.direction(x[0], c)[2])
            basilar_start = (e, c)
    elif near_mid:
        n = max(near_mid, key=lambda x: _inlet_radius(net, x))
        basilar_start = (graph.incident_segments(n)[0], net.cluster[n])
        out.inlets["basilar"] = n
    else:
        out.notes.append("no vertebral or basilar inlet found")
    tip = None
    if basilar_start is not None:
        k0, c0 = basilar_start
        r_ba = net.r[k0]

        def stop_ba(cur, k_in, exits, length):
            lat = [(e, net.direction(e, cur)) for e, _ in exits]
            left = [e for e, d in lat if d[0] > 0.4 and net.r[e] >= 0.3 * r_ba]
            right = [e for e, d in lat if d[0] < -0.4 and net.r[e] >= 0.3 * r_ba]
            up = [e for e, d in lat if d[2] > 0.75 and net.r[e] >= 0.6 * r_ba]
            if left and right and not up:
                return {"L": max(left, key=lambda e: net.r[e]), "R": max(right, key=lambda e: net.r[e])}
            if length > 10.0:
                e, _ = net.dominant(cur, k_in, exits)
                d = net.direction(e, cur)
                if abs(d[0]) > 0.7 and d[2] < 0.4:
                    return {"L" if d[0] > 0 else "R": e}
            return None

        path, tip, hit = net.walk(k0, c0, stop_ba, max_mm=50.0, taken=taken)
        give(path, "basilar")
        give(net.internal.get(tip, []), "basilar")
        if hit is None:
            out.notes.append("basilar: no tip (P1 to both sides) found")
            tip = None
        p1_start = hit or {}
    else:
        p1_start = {}

    # ---- P1, Pcomm, P2
    for tag in ("L", "R"):
        sgn = side(tag)
        targets = []
        if tag in termini:
            targets = list(ica_clusters.get(tag, []))[-4:]
        elif tag in ica_clusters:
            targets = ica_clusters[tag][-4:]
        targets = [c for c in targets if c is not None]
        pcomm = None
        if tag in p1_start:
            k = p1_start[tag]

            def stop_p1(cur, k_in, exits, length, targets=targets):
                if not targets:
                    return None
                for e, f in exits:
                    if net.direction(e, cur)[1] < -0.2:
                        p = net.shortest([f], targets, max_mm=30.0, banned=list(taken) + [e])
                        if p is not None and all(k2 not in taken for k2 in p):
                            return [e] + p
                return None

            path, end, hit = net.walk(k, tip, stop_p1, max_mm=25.0, taken=taken)
            if hit is None:
                path = path[:1]
                end = net.far(path[0], tip)
            give(path, f"{tag}_PCA_P1")
            if hit is not None:
                pcomm = hit
                give(hit, f"{tag}_Pcomm")
            rest_exits = [(e, f) for e, f in net.exits(end) if e not in taken]
            if rest_exits:
                e, _ = max(rest_exits, key=lambda x: net.r[x[0]] + 0.5 * net.direction(x[0], end)[1])
                give(net.trunk(e, end, max_mm=40.0, taken=taken)[0], f"{tag}_PCA_P2")
        if pcomm is None and targets:
            # the Pcomm seen from the ICA: a branch running back to the PCA (or, with no P1,
            # a fetal PCA)
            pca = [net.cluster[graph.segments[k].start_node] for k, v in taken.items() if v in (f"{tag}_PCA_P1", f"{tag}_PCA_P2")]
            pca += [net.cluster[graph.segments[k].end_node] for k, v in taken.items() if v in (f"{tag}_PCA_P1", f"{tag}_PCA_P2")]
            found = False
            for c in targets[::-1]:
                for e, f in net.exits(c):
                    if e in taken or net.direction(e, c)[1] < 0.5:
                        continue
                    if pca:
                        p = net.shortest([f], pca, max_mm=30.0, banned=list(taken))
                        if p is not None:
                            give([e] + p, f"{tag}_Pcomm")
                            found = True
                            break
                if found:
                    break
            if not found and tag not in p1_start:
                found = _fetal_pcomm(net, targets, taken, give, tag)
                if found:
                    out.notes.append(f"{tag}_Pcomm: feeds the PCA without a P1 (fetal PCA)")
            if not found:
                out.notes.append(f"{tag}_Pcomm: not found (missing, or not traced)")

    for tag, n in ica.items():
        out.inlets[f"{tag}_ICA"] = n
    for k, v in taken.items():
        names[k] = v
    found = sorted(set(v for v in names if v))
    out.notes.insert(0, f"named {sum(1 for v in names if v)} of {len(net.art)} arterial segments: "
                        + (", ".join(found) if found else "none"))
    return out


def _trace_ica(net: _Net, n: int, sgn: float, mid: float, r_ica: float):
    """Follow an ICA up from its inlet terminal *n* (side sgn: +1 left, -1 right) to its
    terminus, the first junction with a branch running out laterally (M1, reaching 8 mm
    further out) and one running medially and not backwards that reaches the midline (A1);
    without an A1, the junction where the trunk turns outwards. (path, terminus cluster,
    (M1 segment, A1 segment or None) or None)."""
    k0 = net.g.incident_segments(n)[0]
    c0 = net.cluster[n]

    def reaches_midline(e, cur):
        def near(c2, k_in, exits, length):
            return True if abs(net.cq[c2][0] - mid) < 8.0 else None
        if abs(net.cq[net.far(e, cur)][0] - mid) < 8.0:
            return True
        return net.walk(e, cur, near, max_mm=30.0)[2] is not None

    def reaches_out(e, cur):
        path, _, _ = net.walk(e, cur, lambda *a: None, max_mm=25.0)
        lat = np.concatenate([net.q[k][:, 0] for k in path])
        return np.max(sgn * (lat - mid)) >= sgn * (net.cq[cur][0] - mid) + 8.0

    def stop(cur, k_in, exits, length):
        m1 = [e for e, _ in exits if sgn * net.direction(e, cur)[0] > 0.35 and net.r[e] >= 0.3 * r_ica]
        a1 = [e for e, _ in exits if sgn * net.direction(e, cur)[0] < -0.1
              and net.direction(e, cur)[1] < 0.4 and net.r[e] >= 0.25 * r_ica]
        m1 = [e for e in m1 if reaches_out(e, cur)]
        a1 = [e for e in a1 if e not in m1 and reaches_midline(e, cur)]
        if m1 and a1:
            return (max(m1, key=lambda e: net.r[e]), max(a1, key=lambda e: net.r[e]))
        return None

    def stop_no_a1(cur, k_in, exits, length):
        if length > 8.0:
            e, _ = net.dominant(cur, k_in, exits)
            d = net.direction(e, cur)
            if sgn * d[0] > 0.7 and d[2] < 0.5 and reaches_out(e, cur):
                return (e, None)
        return None

    path, term, hit = net.walk(k0, c0, stop, max_mm=90.0)
    if hit is None:
        path, term, hit = net.walk(k0, c0, stop_no_a1, max_mm=90.0)
    return path, term, hit


def _internal_path(net: _Net, c: int, a: int, b: int) -> List[int]:
    """Segments inside cluster c joining node a to node b (breadth first; [] when a == b)."""
    inside = net.internal.get(c, [])
    back: Dict[int, Tuple[int, int]] = {}
    todo, seen = [a], {a}
    while todo:
        n = todo.pop(0)
        if n == b:
            path = []
            while n in back:
                k, n = back[n]
                path.append(k)
            return path[::-1]
        for k in inside:
            s = net.g.segments[k]
            for x, y in ((s.start_node, s.end_node), (s.end_node, s.start_node)):
                if x == n and y not in seen:
                    seen.add(y)
                    back[y] = (k, n)
                    todo.append(y)
    return []


def _fetal_pcomm(net: _Net, clusters: Sequence[int], taken: Dict[int, str], give, tag: str) -> bool:
    """A Pcomm with no P1 behind it: a branch of the upper ICA running back at least 20 mm (the
    PCA's course) with a radius of 0.6 mm or more; named Pcomm to its first junction, P2 after."""
    for c in list(clusters)[::-1]:
        for e, f in net.exits(c):
            if e in taken or net.direction(e, c)[1] < 0.5 or net.r[e] < 0.6:
                continue
            path, _, _ = net.walk(e, c, lambda *a: None, max_mm=60.0, taken=taken)
            back = np.concatenate([net.q[k][:, 1] for k in path])
            if np.max(back) - net.cq[c][1] < 20.0:
                continue
            give([e], f"{tag}_Pcomm")
            nxt = [(k, g) for k, g in net.exits(f) if k not in taken]
            if nxt:
                k, _ = max(nxt, key=lambda x: net.r[x[0]] + 0.5 * net.direction(x[0], f)[1])
                give(net.trunk(k, f, max_mm=40.0, taken=taken)[0], f"{tag}_PCA_P2")
            return True
    return False


def set_names(centerlines, names: Sequence[str], graph: VesselGraph) -> None:
    """Write *names* (one per segment of *graph*, built from *centerlines*) as cell data ``Name``."""
    import vtk
    arr = vtk.vtkStringArray()
    arr.SetName("Name")
    by_cell = {s.cell_id: names[k] for k, s in enumerate(graph.segments)}
    for c in range(centerlines.GetNumberOfCells()):
        arr.InsertNextValue(by_cell.get(c, ""))
    cd = centerlines.GetCellData()
    if cd.GetAbstractArray("Name") is not None:
        cd.RemoveArray("Name")
    cd.AddArray(arr)
