"""Vessel trees of the digital head phantom: arteries and veins as graphs of swept-sphere tubes.

The arterial tree enters the cranial cavity through both internal carotids and the basilar
artery, closes a circle of Willis (A1, anterior and posterior communicating arteries, P1)
and leaves through the anterior, middle and posterior cerebral arteries, whose cortical
branches run over the brain in the subarachnoid space and bifurcate until their radius
would fall below 0.5 mm. Radii obey Murray's law at every bifurcation,
r_parent^3 = sum r_child^3 (Murray 1926, doi:10.1073/pnas.12.3.207); the communicating
arteries are anastomoses with fixed radii, and where two flows merge (P1 + Pcomm -> P2;
veins into sinuses) the cubes add. The venous tree is the superior sagittal sinus (SSS)
fed by cortical veins, the straight sinus, the transverse and sigmoid sinuses that leave at
the skull base. Each segment runs node to node with one radius; segments meeting at a
junction share the node. Cortical vessels are curves on the sphere of directions, lifted to a
fixed depth under the inner skull so that no vessel touches bone.
Reference sizes: ICA radius 2.0-2.5 mm, basilar ~1.5 mm, SSS 3-4 mm (Hsu et al. 2015,
doi:10.3390/technologies3020126; Rai et al. 2005, doi:10.1016/j.acra.2005.03.002).
"""

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
import vtk

from BrainMeshLib.phantom.anatomy import Anatomy, smooth_polyline

ARTERY, VEIN = 0, 1
#: names of anastomoses (no Murray constraint at their ends)
COMMUNICATING = ("Acomm", "R_Pcomm", "L_Pcomm")


@dataclass
class Segment:
    name: str
    type: int                 # 0 artery, 1 vein
    start: int                # node ids
    end: int
    points: np.ndarray        # (N, 3) head coordinates, mm, including both node points
    radius_mm: float


@dataclass
class VesselGraph:
    nodes: List[np.ndarray] = field(default_factory=list)
    segments: List[Segment] = field(default_factory=list)

    def node(self, p) -> int:
        self.nodes.append(np.asarray(p, np.float64))
        return len(self.nodes) - 1

    def add(self, name, type_, start, end, interior, radius_mm) -> Segment:
        pts = [self.nodes[start]] + [np.asarray(q, np.float64) for q in interior] + [self.nodes[end]]
        seg = Segment(name, type_, start, end, np.vstack(pts), float(radius_mm))
        self.segments.append(seg)
        return seg

    def clash(self, points: np.ndarray, radius_mm: float, start_node: int, gap_mm: float) -> int:
        """How many of *points* (a new vessel leaving *start_node*) stay clear of every other
        vessel by *gap_mm* between lumens; the vessels meeting at the start node are ignored
        near it, where the new one branches off them."""
        if not self.segments or len(points) < 2:
            return len(points)
        key = tuple((id(s), len(s.points)) for s in self.segments)
        if getattr(self, "_cache_key", None) != key:
            dense = []
            for s in self.segments:
                if getattr(s, "_dense_n", None) != len(s.points):
                    s._dense, s._dense_n = densify(s.points), len(s.points)
                dense.append(s._dense)
            self._cache = (np.vstack(dense),
                           np.concatenate([np.full(len(d), s.radius_mm) for d, s in zip(dense, self.segments)]),
                           np.concatenate([np.full(len(d), k) for k, d in enumerate(dense)]))
            self._cache_key = key
        q, rq, sid = self._cache
        start = self.nodes[start_node]
        adjacent = [k for k, s in enumerate(self.segments) if start_node in (s.start, s.end)]
        n_orig = len(points)
        points, owner = densify(points, return_owner=True)
        lo, hi = points.min(0) - radius_mm - gap_mm - 5.0, points.max(0) + radius_mm + gap_mm + 5.0
        near = np.all((q >= lo) & (q <= hi), axis=1)
        q, rq, sid = q[near], rq[near], sid[near]
        keep = ~(np.isin(sid, adjacent) & (np.linalg.norm(q - start, axis=1) < radius_mm + rq + 2.0 * gap_mm + 2.0))
        q, rq = q[keep], rq[keep]
        if not len(q):
            return n_orig
        d = np.linalg.norm(points[:, None, :] - q[None, :, :], axis=2) - rq[None, :] - radius_mm
        hit = np.nonzero((d < gap_mm).any(axis=1))[0]
        return int(owner[hit[0]]) if hit.size else n_orig

    def tubes(self, offset=(0.0, 0.0, 0.0), matrix: Optional[np.ndarray] = None, type_=None):
        """(points, radius) of each segment, optionally mapped by a 4x4 *matrix* after *offset*."""
        out = []
        for s in self.segments:
            if type_ is not None and s.type != type_:
                continue
            p = s.points + np.asarray(offset)
            if matrix is not None:
                p = p @ matrix[:3, :3].T + matrix[:3, 3]
            out.append((p, s.radius_mm))
        return out


def densify(points: np.ndarray, step_mm: float = 0.5, return_owner: bool = False):
    """The polyline *points* with extra points so that none are more than *step_mm* apart.

    With *return_owner*, also the index i of the original pair (i, i + 1) each point lies on
    (the last point belongs to pair n - 2)."""
    p = np.asarray(points, float)
    if len(p) < 2:
        return (p, np.zeros(len(p), int)) if return_owner else p
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    n = np.maximum(np.ceil(seg / step_mm).astype(int), 1)
    out = [p[i] + (p[i + 1] - p[i]) * (np.arange(k) / k)[:, None] for i, k in enumerate(n)]
    dense = np.vstack(out + [p[-1:]])
    if not return_owner:
        return dense
    return dense, np.concatenate([np.repeat(np.arange(len(n)), n), [len(n) - 1]])


# ---------------------------------------------------------------- lifting to the cortex

def lift(an: Anatomy, directions: np.ndarray, depth_mm) -> np.ndarray:
    """Points along rays from the head centre at *depth_mm* under the inner skull.

    Fixed-point steps t <- t - (sdf(t u) + depth) (the distance field has unit slope along a
    ray to within the cosine of the ray-normal angle), finished by bisection where needed.
    """
    u = np.atleast_2d(np.asarray(directions, np.float64))
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    depth = np.broadcast_to(np.asarray(depth_mm, np.float64), (len(u),))

    def f(t):
        p = u * t[:, None]
        return an.sdf_inner_skull(p[:, 0], p[:, 1], p[:, 2]) + depth

    t = np.full(len(u), 60.0)
    for _ in range(10):
        t = np.clip(t - f(t), 1.0, 160.0)
    r = f(t)
    bad = np.abs(r) > 1e-6
    if bad.any():
        lo, hi = np.zeros(len(u)), np.full(len(u), 160.0)
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            inside = f(mid) < 0
            lo = np.where(inside, mid, lo)
            hi = np.where(inside, hi, mid)
        t = np.where(bad, lo, t)
    return u * t[:, None]


def keep_inside(an: Anatomy, points: np.ndarray, radius_mm: float, margin_mm: float = 1.0) -> np.ndarray:
    """Move points that lie closer than radius + margin to the inner skull onto that depth."""
    p = np.array(points, np.float64)
    d = an.sdf_inner_skull(p[:, 0], p[:, 1], p[:, 2])
    bad = d > -(radius_mm + margin_mm)
    if bad.any():
        p[bad] = lift(an, p[bad], radius_mm + margin_mm)
    return p


def _slerp_path(u0, u1, n):
    u0, u1 = np.asarray(u0, float), np.asarray(u1, float)
    u0, u1 = u0 / np.linalg.norm(u0), u1 / np.linalg.norm(u1)
    w = np.arccos(np.clip(u0 @ u1, -1, 1))
    t = np.linspace(0, 1, n)[:, None]
    if w < 1e-6:
        return np.repeat(u0[None], n, 0)
    return (np.sin((1 - t) * w) * u0 + np.sin(t * w) * u1) / np.sin(w)


def _rotate(v, axis, angle):
    axis = axis / np.linalg.norm(axis)
    return (v * np.cos(angle) + np.cross(axis, v) * np.sin(angle)
            + axis * (axis @ v) * (1 - np.cos(angle)))


def _path(an, control, radius, n_per=4):
    """Smooth curve through control points, kept inside the cavity; interior points only."""
    pts = smooth_polyline(np.asarray(control, float), per_segment=n_per)
    return keep_inside(an, pts, radius)[1:-1]


# ---------------------------------------------------------------- arteries

ARTERIAL_DEPTH_MM = 1.0   # lumen edge of cortical arteries under the inner skull
VENOUS_DEPTH_MM = 1.0
MIN_RADIUS_MM = 0.5
#: gap kept between the lumens of a new cortical branch and every other vessel
CLEARANCE_MM = 1.0


def _walk(u, heading, n, step_mm, bends, side):
    """Directions of a curve on the sphere from *u* along *heading*, bending by *bends* (rad)."""
    dirs = []
    uu, hh = u.copy(), heading.copy()
    for b in bends[:n]:
        ang = step_mm / 70.0
        uu = uu * np.cos(ang) + hh * np.sin(ang)
        uu /= np.linalg.norm(uu)
        hh = _rotate(hh, uu, b)
        hh -= (hh @ uu) * uu
        hh /= np.linalg.norm(hh)
        if uu[2] < -0.55 or (side != 0 and uu[0] * side < 0.06):
            return dirs, hh, True
        dirs.append(uu.copy())
    return dirs, hh, False


def _plan(an, g: VesselGraph, node, heading, r, side, n, step_mm, bends):
    """Best clear path from *node*: (points, heading, stopped, direction) or None."""
    p0 = g.nodes[node]
    u = p0 / np.linalg.norm(p0)
    heading = heading - (heading @ u) * u
    heading /= np.linalg.norm(heading)
    best = None
    for turn in (0.0, 0.4, -0.4, 0.8, -0.8, 1.2, -1.2):
        dirs, hh, stop = _walk(u, _rotate(heading, u, turn), n, step_mm, bends, side)
        if len(dirs) < 3:
            continue
        pts = lift(an, np.array(dirs), r + ARTERIAL_DEPTH_MM)
        first = g.clash(pts, r, node, CLEARANCE_MM)
        if first < len(pts):
            # blocked: keep the clear part; it may still branch if it got most of the way
            stop = stop or first < 0.7 * n
            pts = pts[:first]
        if best is None or len(pts) > len(best[0]):
            best = (pts, hh, stop, dirs[max(len(pts) - 1, 0)])
        if not stop and len(pts) == len(dirs):
            break
    if best is None or len(best[0]) < 3:
        return None
    return best


def _grow_trees(an, g: VesselGraph, rng, roots, step_mm=2.0):
    """Grow cortical branches from *roots* (node, heading, radius_mm, name, side) along the
    surface, bifurcating by Murray's law; all trees grow generation by generation together,
    so that they share the cortex fairly.

    Each segment tries its heading and then headings turned by up to 60 degrees, and takes the
    first that keeps CLEARANCE_MM from every other vessel over its whole length (else the
    longest clear part, as a terminal branch). When only one of two children finds room, it
    becomes the terminal continuation of its parent (same radius), so Murray's law holds.
    """
    from collections import deque
    queue = deque()
    for node, heading, r, nm, side in roots:
        queue.append((node, None, [(np.asarray(heading, float), float(r), nm)], side))
    while queue:
        node, parent, children, side = queue.popleft()
        placed = []
        for heading, r, nm in children:
            n = max(int((9.0 + 9.0 * r) / step_mm), 3)
            bends = rng.normal(0, 0.06) + rng.normal(0, 0.03, n)
            plan = _plan(an, g, node, heading, r, side, n, step_mm, bends)
            if plan is None:
                continue
            pts, hh, stop, uu = plan
            end = g.node(pts[-1])
            placed.append((g.add(nm, ARTERY, node, end, pts[:-1], r), hh, stop, uu, r, end))
        if len(children) == 2 and len(placed) == 1 and parent is not None:
            seg = placed[0][0]
            g.segments.remove(seg)
            parent.points = np.vstack([parent.points, seg.points[1:]])
            parent.end = seg.end
            continue
        for seg, hh, stop, uu, r, end in placed:
            q = rng.uniform(0.35, 0.65)
            r1, r2 = r * q ** (1 / 3), r * (1 - q) ** (1 / 3)
            if stop or min(r1, r2) < MIN_RADIUS_MM:
                continue
            a1, a2 = rng.uniform(0.35, 0.6), rng.uniform(0.35, 0.6)
            queue.append((end, seg, [(_rotate(hh, uu, a1), r1, seg.name + "a"),
                                     (_rotate(hh, uu, -a2), r2, seg.name + "b")], side))


#: where cortical veins reach the SSS, degrees along the midline arc (front 0, vertex 90)
CORTICAL_VEIN_THETA = {"R": (42.0, 78.0, 112.0, 146.0), "L": (58.0, 94.0, 128.0, 160.0)}


def _build_veins(an: Anatomy, g: VesselGraph, rng: np.random.Generator) -> None:
    """SSS front to back, fed by cortical veins; straight, transverse and sigmoid sinuses.

    Cortical veins rise from the lateral convexity to the SSS along gently wavy curves; each
    tries start points moved forward and back until it clears the named arteries built before.
    """
    veins = sorted((t + rng.uniform(-4, 4), side, tag, float(rng.uniform(1.0, 1.35)))
                   for side, tag in ((-1.0, "R"), (1.0, "L")) for t in CORTICAL_VEIN_THETA[tag])
    theta_front, theta_torcula = 12.0, 194.0
    r_sss = 3.1 + rng.uniform(-0.05, 0.05)

    def sss_dir(theta):
        t = np.radians(theta)
        return np.array([0.0, -np.cos(t), np.sin(t)])

    sss_nodes = [g.node(lift(an, [sss_dir(theta_front)], r_sss + VENOUS_DEPTH_MM)[0])]
    thetas = [theta_front] + [v[0] for v in veins] + [theta_torcula]
    radius = r_sss
    for i in range(1, len(thetas)):
        depth = radius + VENOUS_DEPTH_MM
        if i < len(thetas) - 1:
            nxt = g.node(lift(an, [sss_dir(thetas[i])], depth)[0])
        else:
            nxt = g.node(lift(an, [sss_dir(thetas[i])], 3.6 + VENOUS_DEPTH_MM)[0])
        n = max(int(abs(thetas[i] - thetas[i - 1]) / 4), 2)
        dirs = [sss_dir(t) for t in np.linspace(thetas[i - 1], thetas[i], n + 2)[1:-1]]
        g.add(f"SSS_{i}", VEIN, sss_nodes[-1], nxt, lift(an, np.array(dirs), depth), radius)
        sss_nodes.append(nxt)
        if i < len(thetas) - 1:
            radius = (radius ** 3 + veins[i - 1][3] ** 3) ** (1 / 3)
    torcula = sss_nodes[-1]
    count = {"R": 0, "L": 0}
    for k, (theta, side, tag, r) in enumerate(veins):
        target = sss_nodes[k + 1]
        u_end = sss_dir(theta) + np.array([side * 0.08, 0.0, 0.0])
        wave = rng.normal(0, 0.05, 2)
        z0 = -0.05 + 0.08 * rng.normal()
        best = None
        for dy in (0.0, 0.06, -0.06, 0.12, -0.12, 0.18, -0.18):
            u0 = np.array([side * 0.95, -np.cos(np.radians(theta)) * 0.8 + dy, z0])
            dirs = _slerp_path(u0, u_end, 16)
            t = np.linspace(0, 1, len(dirs))[:, None]
            along = np.cross(dirs, np.array([1.0, 0.0, 0.0]))
            along /= np.linalg.norm(along, axis=1, keepdims=True) + 1e-9
            dirs = dirs + along * (wave[0] * np.sin(np.pi * t) + wave[1] * np.sin(2 * np.pi * t))
            pts = lift(an, dirs, r + VENOUS_DEPTH_MM)
            pts[-1] = g.nodes[target]
            clear = g.clash(pts[::-1], r, target, CLEARANCE_MM)
            if best is None or clear > best[0]:
                best = (clear, pts)
            if clear == len(pts):
                break
        pts = best[1]
        count[tag] += 1
        start = g.node(pts[0])
        g.add(f"{tag}_cortical_vein_{count[tag]}", VEIN, start, target, pts[1:-1], r)
    # straight sinus from the great vein (Galen) back to the torcula
    r_st = 2.5
    galen = g.node([0.0, 30.0, -6.0])
    g.add("straight", VEIN, galen, torcula,
          _path(an, [g.nodes[galen], [0.0, 48.0, -11.0], [0.0, 66.0, -16.0], g.nodes[torcula]], r_st), r_st)
    r_tr = ((radius ** 3 + r_st ** 3) / 2) ** (1 / 3)
    for side, tag in ((-1.0, "R"), (1.0, "L")):
        dirs = [np.array([side * np.sin(np.radians(ph)), np.cos(np.radians(ph)), -0.27])
                for ph in np.linspace(0, 72, 14)]
        pts = lift(an, np.array(dirs), r_tr + VENOUS_DEPTH_MM)
        tr_end = g.node(pts[-1])
        g.add(f"{tag}_transverse", VEIN, torcula, tr_end, pts[1:-1], r_tr)
        dirs = _slerp_path(dirs[-1], [side * 0.62, 0.32, -0.72], 14)
        pts = lift(an, dirs, r_tr + VENOUS_DEPTH_MM + 0.5)
        out = g.node(pts[-1])
        g.add(f"{tag}_sigmoid", VEIN, tr_end, out, pts[1:-1], r_tr)


def build_vessels(an: Anatomy, rng: np.random.Generator) -> VesselGraph:
    """The arterial and venous trees of one head (head coordinates, mm).

    The named arteries first, then the veins (cortical veins steer clear of the arteries),
    then the cortical arterial branches, which turn or stop where they would come closer than
    CLEARANCE_MM to a vessel already there.
    """
    g = VesselGraph()
    roots = []
    r_ica = 2.2 + rng.uniform(-0.1, 0.1)
    r_ba = 1.5 + rng.uniform(-0.05, 0.05)
    r_pcom, r_acom = 0.7, 0.75
    rest = r_ica ** 3 - r_pcom ** 3
    r_mca, r_aca = (0.62 * rest) ** (1 / 3), (0.38 * rest) ** (1 / 3)
    r_p1 = r_ba / 2 ** (1 / 3)
    r_p2 = (r_p1 ** 3 + r_pcom ** 3) ** (1 / 3)

    # basilar from the skull base up the front of the pons
    ba_in = g.node(keep_inside(an, [[0.0, 0.5, -60.0]], r_ba, 1.2)[0])
    ba_top = g.node([0.0, 2.0, -39.0])
    g.add("basilar", ARTERY, ba_in, ba_top,
          _path(an, [g.nodes[ba_in], [0.0, 0.5, -50.0], g.nodes[ba_top]], r_ba), r_ba)
    acom = {}
    for side, tag in ((-1.0, "R"), (1.0, "L")):
        s = side
        ica_in = g.node(keep_inside(an, [[s * 15.0, -8.0, -60.0]], r_ica, 1.2)[0])
        term = g.node([s * 13.0, -6.0, -41.0])
        g.add(f"{tag}_ICA", ARTERY, ica_in, term,
              _path(an, [g.nodes[ica_in], [s * 16.5, -12.0, -49.0], [s * 14.5, -11.0, -44.0],
                         g.nodes[term]], r_ica), r_ica)
        # MCA: M1 along the Sylvian region, two M2 trunks onto the lateral convexity
        m1_end = g.node([s * 42.0, -4.0, -33.0])
        g.add(f"{tag}_MCA_M1", ARTERY, term, m1_end,
              _path(an, [g.nodes[term], [s * 24.0, -8.0, -39.5], [s * 34.0, -6.0, -36.5],
                         g.nodes[m1_end]], r_mca), r_mca)
        q = rng.uniform(0.45, 0.55)
        # M2 trunks reach the convexity between the cortical veins (which rise at y = -cos(theta))
        for k, (u, qq, lab) in enumerate((((s * 0.95, -0.23, 0.02), q, "a"),
                                           ((s * 0.95, 0.07, -0.08), 1 - q, "b"))):
            r2 = r_mca * qq ** (1 / 3)
            surf = lift(an, [u], r2 + ARTERIAL_DEPTH_MM)[0]
            m2 = g.node(surf)
            mid = 0.5 * (g.nodes[m1_end] + surf) + np.array([s * 4.0, 0.0, 6.0])
            g.add(f"{tag}_MCA_M2{lab}", ARTERY, m1_end, m2, _path(an, [g.nodes[m1_end], mid, surf], r2), r2)
            heading = np.array([0.0, -0.6 if lab == "a" else 0.6, 1.0])
            roots.append((m2, heading, r2, f"{tag}_MCA_M3{lab}", side))
        # ACA: A1 to the anterior communicating artery, A2 up the interhemispheric fissure
        a1_end = g.node([s * 2.0, -20.0, -38.5])
        g.add(f"{tag}_ACA_A1", ARTERY, term, a1_end,
              _path(an, [g.nodes[term], [s * 7.0, -15.0, -40.0], g.nodes[a1_end]], r_aca), r_aca)
        acom[tag] = a1_end
        a2_end = g.node([s * 2.0, -24.0, 22.0])
        g.add(f"{tag}_ACA_A2", ARTERY, a1_end, a2_end,
              _path(an, [g.nodes[a1_end], [s * 2.0, -34.0, -28.0], [s * 2.0, -43.0, -8.0],
                         [s * 2.0, -38.0, 12.0], g.nodes[a2_end]], r_aca), r_aca)
        q = rng.uniform(0.4, 0.5)
        r_peri, r_cm = r_aca * q ** (1 / 3), r_aca * (1 - q) ** (1 / 3)
        peri_end = g.node([s * 2.0, 36.0, 11.0])
        g.add(f"{tag}_pericallosal", ARTERY, a2_end, peri_end,
              _path(an, [g.nodes[a2_end], [s * 2.0, -2.0, 25.0], [s * 2.0, 20.0, 20.0],
                         g.nodes[peri_end]], r_peri), r_peri)
        cm_surf = lift(an, [[s * 0.27, -0.45, 1.0]], r_cm + ARTERIAL_DEPTH_MM)[0]
        cm_end = g.node(cm_surf)
        g.add(f"{tag}_callosomarginal", ARTERY, a2_end, cm_end,
              _path(an, [g.nodes[a2_end], [s * 2.0, -26.0, 40.0], cm_surf], r_cm), r_cm)
        roots.append((cm_end, np.array([s * 1.0, 0.3, 0.0]), r_cm, f"{tag}_ACA_cortical", side))
        # PCA: P1 from the basilar top, Pcomm from the ICA, P2 around the midbrain
        pj = g.node([s * 11.0, 6.0, -39.0])
        g.add(f"{tag}_PCA_P1", ARTERY, ba_top, pj,
              _path(an, [g.nodes[ba_top], [s * 6.0, 4.0, -39.5], g.nodes[pj]], r_p1), r_p1)
        g.add(f"{tag}_Pcomm", ARTERY, term, pj,
              _path(an, [g.nodes[term], [s * 13.0, 0.0, -40.5], g.nodes[pj]], r_pcom), r_pcom)
        p2_surf = lift(an, [[s * 0.3, 1.0, -0.05]], r_p2 + ARTERIAL_DEPTH_MM)[0]
        p2_end = g.node(p2_surf)
        g.add(f"{tag}_PCA_P2", ARTERY, pj, p2_end,
              _path(an, [g.nodes[pj], [s * 17.0, 12.0, -32.0], [s * 22.0, 22.0, -19.0],
                         [s * 22.0, 38.0, -11.0], [s * 20.0, 54.0, -6.0], p2_surf], r_p2), r_p2)
        roots.append((p2_end, np.array([s * 0.3, 0.2, 1.0]), r_p2, f"{tag}_PCA_cortical", side))
    g.add("Acomm", ARTERY, acom["R"], acom["L"], [[0.0, -20.5, -38.5]], r_acom)

    _build_veins(an, g, rng)
    _grow_trees(an, g, rng, roots)
    return g


# ---------------------------------------------------------------- output

def centerlines_polydata(g: VesselGraph, offset=(0.0, 0.0, 0.0)) -> vtk.vtkPolyData:
    """One polyline cell per segment; junction points shared; Radius, Type, BranchId, Name."""
    offset = np.asarray(offset, float)
    points = vtk.vtkPoints()
    points.SetDataTypeToDouble()
    radius = vtk.vtkDoubleArray()
    radius.SetName("Radius")
    node_radius = {}
    for s in g.segments:
        for n in (s.start, s.end):
            node_radius[n] = max(node_radius.get(n, 0.0), s.radius_mm)
    node_id = {}
    for n in sorted(node_radius):          # nodes no segment uses are left out
        node_id[n] = points.InsertNextPoint(*(g.nodes[n] + offset))
        radius.InsertNextValue(float(node_radius[n]))
    lines = vtk.vtkCellArray()
    types, ids = vtk.vtkIntArray(), vtk.vtkIntArray()
    types.SetName("Type")
    ids.SetName("BranchId")
    names = vtk.vtkStringArray()
    names.SetName("Name")
    for b, s in enumerate(g.segments):
        pid = [node_id[s.start]]
        for p in s.points[1:-1]:
            pid.append(points.InsertNextPoint(*(p + offset)))
            radius.InsertNextValue(s.radius_mm)
        pid.append(node_id[s.end])
        lines.InsertNextCell(len(pid))
        for i in pid:
            lines.InsertCellPoint(i)
        types.InsertNextValue(s.type)
        ids.InsertNextValue(b)
        names.InsertNextValue(s.name)
    pd = vtk.vtkPolyData()
    pd.SetPoints(points)
    pd.SetLines(lines)
    pd.GetPointData().AddArray(radius)
    pd.GetPointData().SetActiveScalars("Radius")
    for arr in (types, ids, names):
        pd.GetCellData().AddArray(arr)
    return pd
