"""Surface polish: mend small angles and short edges in place, patch by patch, keep the set clean.

TetGen keeps every surface vertex and every surface triangle, so the surface decides the worst
tetrahedra: a tetrahedron standing on a face whose smallest angle is A has a radius-edge ratio
of at least 1 / (2 sin A), over the bound of 2 for every face angle under 14.5 degrees, and a
surface edge much shorter than its neighbours makes tetrahedra of large radius-edge ratio too.
After the remeshing a few such triangles remain; here they are mended locally by the classic
moves of isotropic remeshing (edge flips, short-edge collapses, tangential vertex moves), each
move made only when it raises the smallest angle of the triangles it touches, turns no normal
by more than a bound and keeps every vertex near its input position. The moves run over flat
arrays in compiled kernels (numba); the faces around the movable vertices form patches whose
borders never change, so that the exact checks of the whole set (self-intersections,
crossings, gaps) can give a patch back as it was wherever they find a problem.

References
----------
Botsch M, Kobbelt L. A remeshing approach to multiresolution modeling. Eurographics SGP 2004.
doi:10.1145/1057432.1057457
Shewchuk JR. What is a good linear finite element? Interpolation, conditioning, anisotropy,
and quality measures. Proc. 11th International Meshing Roundtable, 2002.
Si H. TetGen, a Delaunay-based quality tetrahedral mesh generator. ACM Trans Math Softw
2015;41(2):11. doi:10.1145/2629697
Lam SK, Pitrou A, Seibert S. Numba: a LLVM-based Python JIT compiler. LLVM-HPC 2015.
doi:10.1145/2833157.2833162
"""

import math
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import vtk
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from BrainMeshLib.core.parallel import map_items
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.surfaces.arrays import grow_rings, polydata_arrays, polydata_from_arrays
from BrainMeshLib.surfaces.checks import exact_problems
from BrainMeshLib.surfaces.kernels import compiled

#: the kernels compile once per machine (numba's disk cache); plain Python without numba
_kernel = compiled


#: most faces one vertex may hold during the polish (a move that would exceed it is not made)
VALENCE_CAP = 40

#: size (mm) of the cubes no large mended patch spans (:func:`polish_to_exact`), and the
#: faces (a patch of more is large): cutting every patch along the cubes left 2051 tetrahedra
#: over the bounds on the stroke head instead of 1371
PATCH_CELL_MM = 8.0
MAX_PATCH_FACES = 1000

#: what the user reads while numba compiles the kernels (about 10 s, once per machine)
COMPILING_MESSAGE = "compiling the surface polish (first run only)"


def kernels_compiled() -> bool:
    """True when the sweep kernels need no compiling before they run: compiled in this
    process already, their machine code in numba's disk cache for this source, or plain
    Python (no numba)."""
    dispatcher = _sweep_patches
    if not hasattr(dispatcher, "signatures"):             # the plain-Python fallback
        return True
    if dispatcher.signatures:
        return True
    try:                                                  # numba's index of cached overloads
        return bool(dispatcher._cache._cache_file._load_index())
    except (AttributeError, OSError):                     # no cache (or another numba layout)
        return False


def triangle_angles_deg(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """The three corner angles (degrees) of each triangle, shape (n, 3)."""
    p = points[tris]
    out = []
    for k in range(3):
        u, v = p[:, (k + 1) % 3] - p[:, k], p[:, (k + 2) % 3] - p[:, k]
        den = np.maximum(np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1), 1e-300)
        out.append(np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", u, v) / den, -1.0, 1.0))))
    return np.stack(out, axis=1)


def _min_angle(p: np.ndarray) -> float:
    """Smallest corner angle (degrees) of a few triangles given by their corners (k, 3, 3)."""
    e = p[:, [1, 2, 0]] - p                       # edge k runs from corner k to corner k + 1
    l2 = np.einsum("ijk,ijk->ij", e, e)
    dots = -np.einsum("ijk,ijk->ij", e, e[:, [2, 0, 1]])   # corner k: edges k and k - 1
    cos = dots / np.sqrt(np.maximum(l2 * l2[:, [2, 0, 1]], 1e-300))
    return math.degrees(math.acos(min(max(float(cos.max()), -1.0), 1.0)))


def _shortest_edges(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Shortest edge (mm) of each triangle."""
    p = points[tris]
    return np.linalg.norm(p - p[:, [1, 2, 0]], axis=2).min(axis=1)


def _unit_normals(p: np.ndarray) -> np.ndarray:
    """Unit normals of triangles given by their corners (k, 3, 3)."""
    u, v = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    n = u[:, [1, 2, 0]] * v[:, [2, 0, 1]] - u[:, [2, 0, 1]] * v[:, [1, 2, 0]]
    return n / np.maximum(np.sqrt(np.einsum("ij,ij->i", n, n))[:, None], 1e-300)


# ---------------------------------------------------------------------------------------------
# compiled kernels: flat arrays, vertex -> face table of fixed width (VALENCE_CAP) per slot
# ---------------------------------------------------------------------------------------------

@_kernel
def _tri_min_deg(a, b, c):
    """Smallest corner angle (degrees) of the triangle a, b, c (points of shape (3,))."""
    best = -1.0
    for k in range(3):
        if k == 0:
            p, q, r = a, b, c
        elif k == 1:
            p, q, r = b, c, a
        else:
            p, q, r = c, a, b
        ux, uy, uz = q[0] - p[0], q[1] - p[1], q[2] - p[2]
        vx, vy, vz = r[0] - p[0], r[1] - p[1], r[2] - p[2]
        den = math.sqrt(max((ux * ux + uy * uy + uz * uz) * (vx * vx + vy * vy + vz * vz), 1e-300))
        cs = (ux * vx + uy * vy + uz * vz) / den
        if cs > best:
            best = cs
    return math.degrees(math.acos(min(max(best, -1.0), 1.0)))


@_kernel
def _tri_normal(a, b, c):
    """Unit normal (x, y, z) of the triangle a, b, c."""
    ux, uy, uz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    vx, vy, vz = c[0] - a[0], c[1] - a[1], c[2] - a[2]
    nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    s = max(math.sqrt(nx * nx + ny * ny + nz * nz), 1e-300)
    return nx / s, ny / s, nz / s


@_kernel
def _at(pts, x, w, target):
    """Position of vertex *x*, with vertex *w* at *target*."""
    if x == w:
        return target
    return pts[x]


@_kernel
def _has(vf, cnt, s, f):
    for i in range(cnt[s]):
        if vf[s, i] == f:
            return True
    return False


@_kernel
def _add(vf, cnt, s, f):
    if not _has(vf, cnt, s, f):
        vf[s, cnt[s]] = f
        cnt[s] += 1


@_kernel
def _remove(vf, cnt, s, f):
    for i in range(cnt[s]):
        if vf[s, i] == f:
            vf[s, i] = vf[s, cnt[s] - 1]
            cnt[s] -= 1
            return


@_kernel
def _in(buf, k, x):
    for i in range(k):
        if buf[i] == x:
            return True
    return False


@_kernel
def _ring(faces, vf, cnt, s, centre, out):
    """Gather into *out* the vertices of the fan of slot *s* other than its *centre* (each
    once, in fan order); returns their number. *out* holds at least 3 * cnt[s] entries."""
    n = 0
    for i in range(cnt[s]):
        for k in range(3):
            x = faces[vf[s, i], k]
            if x != centre and not _in(out, n, x):
                out[n] = x
                n += 1
    return n


@_kernel
def _try_flip(f, tri, angles, pts, faces, movable, group, slot, vf, cnt, cos_turn):
    """Flip the edge opposite the obtuse corner (over 100 degrees) of face *f* when it raises
    the smallest angle of the two faces and turns neither from their mean normal by more than
    the bound; never between two faces of different *group* (patches kept or given back
    one by one must not share an edited face)."""
    kmax = 0
    for k in range(1, 3):
        if angles[k] > angles[kmax]:
            kmax = k
    if angles[kmax] <= 100.0:
        return False
    c, a, b = tri[kmax], tri[(kmax + 1) % 3], tri[(kmax + 2) % 3]
    sa, sb, sc = slot[a], slot[b], slot[c]
    g = -1
    n_other = 0
    for i in range(cnt[sa]):
        h = vf[sa, i]
        if h != f and _has(vf, cnt, sb, h):
            g = h
            n_other += 1
    if n_other != 1:
        return False
    d = -1
    for k in range(3):
        x = faces[g, k]
        if x != a and x != b:
            d = x
            break
    if d < 0 or not (movable[c] or movable[d]) or group[f] != group[g]:
        return False
    sd = slot[d]
    for i in range(cnt[sc]):                    # c-d is an edge already
        if _has(vf, cnt, sd, vf[sc, i]):
            return False
    if cnt[sc] >= vf.shape[1] or cnt[sd] >= vf.shape[1]:
        return False
    pa, pb, pc, pd = pts[a], pts[b], pts[c], pts[d]
    before = min(_tri_min_deg(pa, pb, pc), _tri_min_deg(pb, pa, pd))
    after = min(_tri_min_deg(pa, pd, pc), _tri_min_deg(pd, pb, pc))
    if after <= before:
        return False
    n1 = _tri_normal(pa, pb, pc)
    n2 = _tri_normal(pb, pa, pd)
    mx, my, mz = n1[0] + n2[0], n1[1] + n2[1], n1[2] + n2[2]
    s = max(math.sqrt(mx * mx + my * my + mz * mz), 1e-300)
    mx, my, mz = mx / s, my / s, mz / s
    m1 = _tri_normal(pa, pd, pc)
    m2 = _tri_normal(pd, pb, pc)
    if min(m1[0] * mx + m1[1] * my + m1[2] * mz, m2[0] * mx + m2[1] * my + m2[2] * mz) <= cos_turn:
        return False
    faces[f, 0], faces[f, 1], faces[f, 2] = a, d, c
    faces[g, 0], faces[g, 1], faces[g, 2] = d, b, c
    _remove(vf, cnt, sa, g)
    _remove(vf, cnt, sb, f)
    _add(vf, cnt, sd, f)
    _add(vf, cnt, sc, g)
    return True


@_kernel
def _try_collapse(tri, pts, orig, faces, alive, movable, slot, vf, cnt,
                  min_angle_deg, max_shift_mm, cos_turn, short_mm):
    """Collapse the shortest edge of *tri* to its midpoint when it is short (under 0.6 times
    the next edge, or under *short_mm*), the link condition holds, and the fan's smallest
    angle rises (or, for an edge under *short_mm*, ends at least at the smaller of its value
    before and *min_angle_deg*) with no normal turned more than the bound."""
    cap = vf.shape[1]
    e = np.empty(3)
    for k in range(3):
        p, q = pts[tri[k]], pts[tri[(k + 1) % 3]]
        e[k] = math.sqrt((q[0] - p[0]) ** 2 + (q[1] - p[1]) ** 2 + (q[2] - p[2]) ** 2)
    ks = 0
    for k in range(1, 3):
        if e[k] < e[ks]:
            ks = k
    second = np.sort(e)[1]
    u, v = tri[ks], tri[(ks + 1) % 3]
    short = e[ks] < short_mm
    if not (movable[u] and movable[v]) or (e[ks] >= 0.6 * second and not short):
        return False
    su, sv = slot[u], slot[v]
    union = np.empty(2 * cap, dtype=np.int64)
    nu = 0
    shared = np.empty(2 * cap, dtype=np.int64)
    ns = 0
    for i in range(cnt[su]):                    # union: the fan after the collapse
        h = vf[su, i]
        if _has(vf, cnt, sv, h):
            shared[ns] = h
            ns += 1
        else:
            union[nu] = h
            nu += 1
    for i in range(cnt[sv]):
        h = vf[sv, i]
        if not _has(vf, cnt, su, h):
            union[nu] = h
            nu += 1
    if ns != 2 or nu > cap:
        return False
    opp = np.empty(6, dtype=np.int64)
    no = 0
    for i in range(ns):
        for k in range(3):
            x = faces[shared[i], k]
            if x != u and x != v and not _in(opp, no, x):
                opp[no] = x
                no += 1
    ring_u = np.empty(3 * cap, dtype=np.int64)
    nru = _ring(faces, vf, cnt, su, u, ring_u)
    ring_v = np.empty(3 * cap, dtype=np.int64)
    nrv = _ring(faces, vf, cnt, sv, v, ring_v)
    n_common = 0
    for i in range(nrv):
        if _in(ring_u, nru, ring_v[i]):
            n_common += 1
    if n_common != no:                          # link condition: common neighbours = opposite
        return False
    for i in range(no):
        if cnt[slot[opp[i]]] <= 3:
            return False
    mid = 0.5 * (pts[u] + pts[v])
    dx, dy, dz = mid[0] - orig[u, 0], mid[1] - orig[u, 1], mid[2] - orig[u, 2]
    if math.sqrt(dx * dx + dy * dy + dz * dz) > max_shift_mm:
        return False
    before = 1e300
    for i in range(nu):
        h = union[i]
        before = min(before, _tri_min_deg(pts[faces[h, 0]], pts[faces[h, 1]], pts[faces[h, 2]]))
    for i in range(ns):
        h = shared[i]
        before = min(before, _tri_min_deg(pts[faces[h, 0]], pts[faces[h, 1]], pts[faces[h, 2]]))
    after = 1e300
    turn = 1.0
    for i in range(nu):
        h = union[i]
        i0, i1, i2 = faces[h, 0], faces[h, 1], faces[h, 2]
        if i0 == v:
            i0 = u
        if i1 == v:
            i1 = u
        if i2 == v:
            i2 = u
        q0, q1, q2 = _at(pts, i0, u, mid), _at(pts, i1, u, mid), _at(pts, i2, u, mid)
        after = min(after, _tri_min_deg(q0, q1, q2))
        m = _tri_normal(q0, q1, q2)
        o = _tri_normal(pts[faces[h, 0]], pts[faces[h, 1]], pts[faces[h, 2]])
        turn = min(turn, m[0] * o[0] + m[1] * o[1] + m[2] * o[2])
    if (after <= before and not (short and after >= min(before, min_angle_deg))) or turn <= cos_turn:
        return False
    for i in range(ns):
        h = shared[i]
        alive[h] = False
        for k in range(3):
            _remove(vf, cnt, slot[faces[h, k]], h)
    for i in range(nu):
        h = union[i]
        for k in range(3):
            if faces[h, k] == v:
                faces[h, k] = u
        _add(vf, cnt, su, h)
    cnt[sv] = 0
    movable[v] = False
    pts[u, 0], pts[u, 1], pts[u, 2] = mid[0], mid[1], mid[2]
    return True


@_kernel
def _try_move(w, pts, orig, faces, slot, vf, cnt, max_shift_mm, cos_turn):
    """Move vertex *w* towards the mean of its neighbours in its tangent plane when that raises
    the smallest angle of its fan, turns no face more than the bound and keeps it within
    *max_shift_mm* of its input position."""
    sw = slot[w]
    n_fan = cnt[sw]
    ring = np.empty(3 * n_fan, dtype=np.int64)
    nr = _ring(faces, vf, cnt, sw, w, ring)
    nx, ny, nz = 0.0, 0.0, 0.0
    for i in range(n_fan):
        h = vf[sw, i]
        m = _tri_normal(pts[faces[h, 0]], pts[faces[h, 1]], pts[faces[h, 2]])
        nx, ny, nz = nx + m[0], ny + m[1], nz + m[2]
    s = max(math.sqrt(nx * nx + ny * ny + nz * nz), 1e-300)
    nx, ny, nz = nx / s, ny / s, nz / s
    cx, cy, cz = 0.0, 0.0, 0.0
    for i in range(nr):
        cx, cy, cz = cx + pts[ring[i], 0], cy + pts[ring[i], 1], cz + pts[ring[i], 2]
    sx, sy, sz = cx / nr - pts[w, 0], cy / nr - pts[w, 1], cz / nr - pts[w, 2]
    dot = sx * nx + sy * ny + sz * nz               # tangent plane only
    sx, sy, sz = sx - dot * nx, sy - dot * ny, sz - dot * nz
    target = np.empty(3)
    target[0], target[1], target[2] = pts[w, 0] + sx, pts[w, 1] + sy, pts[w, 2] + sz
    dx, dy, dz = target[0] - orig[w, 0], target[1] - orig[w, 1], target[2] - orig[w, 2]
    if math.sqrt(dx * dx + dy * dy + dz * dz) > max_shift_mm:
        return False
    before = 1e300
    after = 1e300
    turn = 1.0
    for i in range(n_fan):
        h = vf[sw, i]
        p0, p1, p2 = pts[faces[h, 0]], pts[faces[h, 1]], pts[faces[h, 2]]
        q0, q1, q2 = _at(pts, faces[h, 0], w, target), _at(pts, faces[h, 1], w, target), \
            _at(pts, faces[h, 2], w, target)
        before = min(before, _tri_min_deg(p0, p1, p2))
        after = min(after, _tri_min_deg(q0, q1, q2))
        o = _tri_normal(p0, p1, p2)
        m = _tri_normal(q0, q1, q2)
        turn = min(turn, m[0] * o[0] + m[1] * o[1] + m[2] * o[2])
    if after <= before or turn <= cos_turn:
        return False
    pts[w, 0], pts[w, 1], pts[w, 2] = target[0], target[1], target[2]
    return True


@_kernel
def _sweep_patches(pts, orig, faces, alive, movable, group, pf, slot, n_slots, cap,
                   min_angle_deg, max_shift_mm, cos_turn, sweeps, short_mm):
    """The sweeps of flips, collapses and tangential moves over the faces *pf* (in place);
    returns the counts of (flips, collapses, moves, table overflows, sweeps run)."""
    vf = np.empty((n_slots, cap), dtype=np.int64)
    cnt = np.zeros(n_slots, dtype=np.int64)
    overflow = 0
    for i in range(len(pf)):
        f = pf[i]
        for k in range(3):
            s = slot[faces[f, k]]
            if cnt[s] < cap:
                vf[s, cnt[s]] = f
                cnt[s] += 1
            else:
                overflow += 1
    for i in range(len(pf)):                       # a vertex with a truncated fan never moves
        for k in range(3):
            x = faces[pf[i], k]
            if cnt[slot[x]] >= cap:
                movable[x] = False
    counts = np.zeros(5, dtype=np.int64)
    counts[3] = overflow
    tried = np.full(len(pts), -1, dtype=np.int64)
    angles = np.empty(3)
    tri = np.empty(3, dtype=np.int64)
    for sweep in range(sweeps):
        counts[4] += 1
        n_c = 0
        for i in range(len(pf)):
            if alive[pf[i]]:
                n_c += 1
        cand = np.empty(n_c, dtype=np.int64)
        smallest = np.empty(n_c)
        tiny = np.zeros(n_c, dtype=np.bool_)
        key = np.empty(n_c)
        j = 0
        for i in range(len(pf)):
            f = pf[i]
            if not alive[f]:
                continue
            cand[j] = f
            p0, p1, p2 = pts[faces[f, 0]], pts[faces[f, 1]], pts[faces[f, 2]]
            smallest[j] = _tri_min_deg(p0, p1, p2)
            shortest = 1e300
            for k in range(3):
                p, q = pts[faces[f, k]], pts[faces[f, (k + 1) % 3]]
                shortest = min(shortest, math.sqrt((q[0] - p[0]) ** 2 + (q[1] - p[1]) ** 2
                                                   + (q[2] - p[2]) ** 2))
            tiny[j] = shortest < short_mm
            key[j] = 0.0 if tiny[j] else smallest[j]
            j += 1
        changed = False
        for o in np.argsort(key, kind="mergesort"):   # stable: ties in face order
            if smallest[o] >= min_angle_deg and not tiny[o]:
                break
            f = cand[o]
            if not alive[f]:
                continue
            for k in range(3):
                tri[k] = faces[f, k]
            shortest = 1e300
            for k in range(3):
                p, q, r = pts[tri[k]], pts[tri[(k + 1) % 3]], pts[tri[(k + 2) % 3]]
                ux, uy, uz = q[0] - p[0], q[1] - p[1], q[2] - p[2]
                vx, vy, vz = r[0] - p[0], r[1] - p[1], r[2] - p[2]
                lu = math.sqrt(ux * ux + uy * uy + uz * uz)
                lv = math.sqrt(vx * vx + vy * vy + vz * vz)
                cs = (ux * vx + uy * vy + uz * vz) / max(lu * lv, 1e-300)
                angles[k] = math.degrees(math.acos(min(max(cs, -1.0), 1.0)))
                shortest = min(shortest, lu)
            if angles.min() >= min_angle_deg and shortest >= short_mm:
                continue
            if _try_flip(f, tri, angles, pts, faces, movable, group, slot, vf, cnt, cos_turn):
                counts[0] += 1
                changed = True
                continue
            if _try_collapse(tri, pts, orig, faces, alive, movable, slot, vf, cnt,
                             min_angle_deg, max_shift_mm, cos_turn, short_mm):
                counts[1] += 1
                changed = True
                continue
            for k in range(3):
                w = tri[k]
                if movable[w] and tried[w] != sweep and cnt[slot[w]] > 0:
                    tried[w] = sweep
                    if _try_move(w, pts, orig, faces, slot, vf, cnt, max_shift_mm, cos_turn):
                        counts[2] += 1
                        changed = True
        if not changed:
            break
    return counts


def polish_sweeps(points: np.ndarray, tris: np.ndarray, faces_in_play: np.ndarray,
                  movable: np.ndarray, *, min_angle_deg: float = 20.0, max_shift_mm: float = 0.5,
                  max_turn_deg: float = 45.0, sweeps: int = 6, short_mm: float = 0.0,
                  face_group: Optional[np.ndarray] = None):
    """The compiled sweeps of flips, collapses and tangential moves, on copies of the arrays.

    Parameters
    ----------
    points : (n, 3) vertex positions (mm).
    tris : (m, 3) triangles, closed and consistently oriented.
    faces_in_play : indices of the faces that may change: every face of every movable vertex
        (and no face without one).
    movable : (n,) bool, the vertices that may move or be collapsed away.
    min_angle_deg : faces with a smaller corner angle (degrees) are mended.
    max_shift_mm : no vertex goes farther than this (mm) from its input position.
    max_turn_deg : no face normal turns by more than this (degrees) in one move.
    sweeps : passes over the faces in play (stops early when a pass changes nothing).
    short_mm : edges shorter than this (mm) are collapsed too.
    face_group : (m,) int, the patch of each face: no edge flip joins two patches (default:
        one patch).

    Returns
    -------
    (points, tris, alive, movable, counts): the edited copies (same vertex and face indices;
    collapsed faces flagged dead in *alive*, collapsed vertices no longer *movable*) and the
    counts dict of flips, collapses, moves and sweeps made, of the face entries beyond the
    vertex -> face table ("overflows") and of the movable vertices left as they were because
    :data:`VALENCE_CAP` faces or more surround them ("frozen").
    """
    pf = np.ascontiguousarray(faces_in_play, dtype=np.int64)
    pts = np.array(points, dtype=np.float64, order="C")
    orig = pts.copy()
    faces = np.array(tris, dtype=np.int64, order="C")
    alive = np.ones(len(faces), dtype=bool)
    mov = np.array(movable, dtype=bool)
    used = np.unique(faces[pf].ravel())
    slot = np.full(len(pts), -1, dtype=np.int64)
    slot[used] = np.arange(len(used))
    group = (np.zeros(len(faces), dtype=np.int64) if face_group is None
             else np.ascontiguousarray(face_group, dtype=np.int64))
    valence = np.bincount(faces[pf].ravel(), minlength=len(pts))
    frozen = int((mov & (valence >= VALENCE_CAP)).sum())      # the kernel does not move them
    c = _sweep_patches(pts, orig, faces, alive, mov, group, pf, slot, len(used), VALENCE_CAP,
                       float(min_angle_deg), float(max_shift_mm),
                       math.cos(math.radians(max_turn_deg)), int(sweeps), float(short_mm))
    counts = dict(zip(("flips", "collapses", "moves", "overflows", "sweeps"), (int(x) for x in c)))
    counts["frozen"] = frozen
    return pts, faces, alive, mov, counts


def _improve_patches(points: np.ndarray, tris: np.ndarray, seeds: np.ndarray, *,
                     rings: int = 2, min_angle_deg: float = 20.0, max_shift_mm: float = 0.5,
                     max_turn_deg: float = 45.0, sweeps: int = 6, short_mm: float = 0.0,
                     patch_cell_mm: float = 0.0, cell_offset: float = 0.0):
    """Edge flips, short-edge collapses and tangential vertex moves around the *seeds* faces.

    The vertices within ``rings - 1`` rings of the seed triangles may move (their whole fan
    is in the patch); the faces around them form patches (connected through vertices) whose
    border never changes, so each patch can later be kept or given back on its own. Each
    move is made only when it raises the smallest angle of the triangles it touches and
    turns none of them by more than *max_turn_deg*; no vertex goes farther than
    *max_shift_mm* from where it was (a collapse puts the kept vertex at the edge midpoint).
    An edge shorter than *short_mm* (mm) is collapsed too when no triangle it touches ends
    under *min_angle_deg* or under its smallest angle before (a short surface edge next to
    long ones makes a tetrahedron of large radius-edge ratio). The sweeps run compiled
    (:func:`_sweep_patches`). With *patch_cell_mm*, no patch of more than
    :data:`MAX_PATCH_FACES` faces spans two cubes of that size (a grid shifted by
    *cell_offset* cubes): the vertices where two cubes' patches would join stay, so that
    one problem gives back one cube's mends, not a whole cluster of short edges (on the 1 mm
    phantom two patches of 10 000 faces held half of the white matter's short edges).

    Returns
    -------
    (points, tris, alive, face_patch, vertex_patch, n_patches, counts): the edited arrays
    (same vertex indices; dead faces flagged in *alive*), the patch of every input face and
    of every vertex (-1 outside every patch), and the counts of :func:`polish_sweeps`.
    """
    n = len(points)
    inner = np.zeros(n, dtype=bool)
    inner[tris[seeds].ravel()] = True
    inner = grow_rings(tris, inner, rings - 1)

    def patches(inner):
        # patches as small as they can be, so that a problem gives back little: faces
        # connect only through movable vertices
        pf = np.flatnonzero(inner[tris].any(axis=1))
        k = len(pf)
        rows = np.repeat(np.arange(k), 3)
        cols = tris[pf].ravel()
        on = inner[cols]
        incidence = coo_matrix((np.ones(int(on.sum())), (rows[on], cols[on])), shape=(k, n)).tocsr()
        return (pf,) + connected_components(incidence @ incidence.T, directed=False)

    pf, n_patches, lab = patches(inner)
    if patch_cell_mm > 0:           # only the large patches are cut along the cubes
        sizes = np.bincount(lab, minlength=n_patches)
        large = sizes[lab] > MAX_PATCH_FACES
        if large.any():
            in_large = np.zeros(n, dtype=bool)
            in_large[tris[pf[large]].ravel()] = True
            split = _split_by_cells(points, tris, inner & in_large, patch_cell_mm, cell_offset)
            inner = (inner & ~in_large) | split
            pf, n_patches, lab = patches(inner)
    face_patch = np.full(len(tris), -1, dtype=np.int64)
    face_patch[pf] = lab
    vertex_patch = np.full(n, -1, dtype=np.int64)
    vertex_patch[tris[pf].ravel()] = np.repeat(lab, 3)
    pts, faces, alive, movable, counts = polish_sweeps(
        points, tris, pf, inner, min_angle_deg=min_angle_deg, max_shift_mm=max_shift_mm,
        max_turn_deg=max_turn_deg, sweeps=sweeps, short_mm=short_mm, face_group=face_patch)
    # collapses to edge midpoints cut chords into a curved surface: move each patch's free
    # vertices along their normals by its volume change over its area (at most 0.1 mm)
    def det(p):
        return np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])) / 6.0

    live = pf[alive[pf]]
    dv = (np.bincount(face_patch[live], weights=det(pts[faces[live]]), minlength=n_patches)
          - np.bincount(face_patch[pf], weights=det(points[tris[pf]]), minlength=n_patches))
    fn = np.cross(pts[faces[live, 1]] - pts[faces[live, 0]], pts[faces[live, 2]] - pts[faces[live, 0]])
    area = np.bincount(face_patch[live], weights=0.5 * np.linalg.norm(fn, axis=1), minlength=n_patches)
    shift = np.clip(-dv / np.maximum(area, 1e-12), -0.1, 0.1)
    normals = np.zeros_like(pts)
    for k in range(3):
        np.add.at(normals, faces[live, k], fn)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    free = np.flatnonzero(movable)
    pts[free] += shift[vertex_patch[free], None] * normals[free]
    return pts, faces, alive, face_patch, vertex_patch, n_patches, counts


def _split_by_cells(points: np.ndarray, tris: np.ndarray, movable: np.ndarray, cell_mm: float,
                    offset: float = 0.0) -> np.ndarray:
    """*movable* without the vertices that join two cubes' patches: a face whose movable
    vertices lie in different cubes (of *cell_mm*, the grid shifted by *offset* cubes) keeps
    only those of the lowest cube movable."""
    cube = np.floor(points / float(cell_mm) + float(offset)).astype(np.int64)
    cube -= cube.min(axis=0)
    span = cube.max(axis=0) + 1
    cell = (cube[:, 0] * span[1] + cube[:, 1]) * span[2] + cube[:, 2]
    faces = tris[movable[tris].sum(axis=1) >= 2]
    on = movable[faces]
    c = np.where(on, cell[faces], np.iinfo(np.int64).max)
    lowest = c.min(axis=1, keepdims=True)
    out = movable.copy()
    out[faces[on & (c != lowest)]] = False
    return out


def _patched(points, tris, edit, accepted: np.ndarray):
    """The surface with the *accepted* patches of *edit* (from :func:`_improve_patches`) in
    place and the others as they were: (points, tris, patch of each output vertex)."""
    pts, faces, alive, face_patch, vertex_patch = edit[:5]
    take = np.concatenate([accepted, [False]])        # index -1 (outside every patch): False
    new_face = alive & take[face_patch]
    out_faces = np.concatenate([tris[~take[face_patch]], faces[new_face]])
    use_new = take[vertex_patch]
    pos = np.where(use_new[:, None], pts, points)
    used = np.unique(out_faces.ravel())
    remap = np.full(len(points), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    patch = np.where(use_new, vertex_patch, -1)[used]
    return pos[used], remap[out_faces], patch


def _edges_manifold(tris: np.ndarray) -> bool:
    """Every directed edge once and its reverse once: closed, manifold, consistently oriented.

    The directed edges are all distinct and their reverses are the same set: two sorts."""
    if not len(tris):
        return True
    directed = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]).astype(np.int64)
    base = int(directed.max()) + 1
    key = np.sort(directed[:, 0] * base + directed[:, 1])
    rkey = np.sort(directed[:, 1] * base + directed[:, 0])
    return bool((key[1:] != key[:-1]).all() and np.array_equal(key, rkey))


def polish_to_exact(surfaces: Dict[str, vtk.vtkPolyData], pairs: Sequence[Tuple[str, str]],
                    gap_mm: float, target_edge_mm: float, min_angle_deg: float = 20.0,
                    short_edge: float = 0.5, max_rounds: int = 8,
                    patch_cell_mm: Optional[float] = None, cell_offset: float = 0.0,
                    progress: Optional[Progress] = None):
    """Mend the triangles with an angle under *min_angle_deg* locally; keep the set clean.

    A tetrahedron on a face whose smallest angle is A has a radius-edge ratio of at least
    1 / (2 sin A): every surface triangle under 14.5 degrees forces a tetrahedron over the
    bound of 2 on each side of it, whatever the mesher does. Around such triangles
    :func:`_improve_patches` flips edges, collapses short edges and slides vertices in the
    tangent plane (each move only when it raises the smallest angle), patch by patch with
    the patch borders fixed; edges shorter than *short_edge* target edges are collapsed as
    well (a short surface edge beside long ones makes tetrahedra of large radius-edge ratio:
    on the 1.5 mm phantom 99.5 % of the tetrahedra over the bounds had a surface edge as
    their shortest, 0.6 mm long in the median). The set is then checked exactly (closed and
    manifold, self-intersections, crossings, vertex-to-surface gaps); the patches near a
    problem are given back as they were, until no problem is left (at worst every patch is
    given back: the clean input).

    Parameters
    ----------
    surfaces : name -> clean surface (closed, manifold, disjoint, *gap_mm* apart).
    pairs : (outer, inner) and sibling name pairs to check.
    gap_mm : smallest distance (mm) kept between the surfaces of a pair.
    target_edge_mm : the surfaces' edge length (mm); moves stay within a quarter of it.
    min_angle_deg : triangles with a smaller angle (degrees) are mended.
    short_edge : edges shorter than this fraction of *target_edge_mm* are collapsed.
    max_rounds : rounds of exact checks and give-backs before the clean input is returned.
    patch_cell_mm, cell_offset : no patch of more than :data:`MAX_PATCH_FACES` faces spans
        two cubes of this size (mm; default :data:`PATCH_CELL_MM`; 0: patches as large as
        their faces connect), the grid shifted by *cell_offset* cubes (a second pass with
        another offset mends what the cube borders kept).
    progress : progress reporter; says which patches were given back, and warns (a message
        starting "warning:") of the vertices left unpolished because :data:`VALENCE_CAP`
        faces or more surround them.

    Returns
    -------
    (surfaces, mended): name -> surface, and name -> number of patches kept.
    """
    progress = progress or silent()
    if patch_cell_mm is None:
        patch_cell_mm = PATCH_CELL_MM
    arrays = {n: polydata_arrays(p) for n, p in surfaces.items()}
    short = short_edge * target_edge_mm
    seeds = {}
    for n, (p, t) in arrays.items():
        found = np.flatnonzero((triangle_angles_deg(p, t).min(axis=1) < min_angle_deg)
                               | (_shortest_edges(p, t) < short)) if len(t) else []
        if len(found):
            seeds[n] = found
    if seeds and not kernels_compiled():        # about 10 s with no other message
        progress(0.0, COMPILING_MESSAGE)
    edits = map_items(lambda n: _improve_patches(
        *arrays[n], seeds[n], min_angle_deg=min_angle_deg, max_shift_mm=0.25 * target_edge_mm,
        short_mm=short, rings=1, patch_cell_mm=patch_cell_mm, cell_offset=cell_offset),
        list(seeds), cost=lambda n: len(seeds[n]))
    accepted = {n: np.ones(edits[n][5], dtype=bool) for n in edits}
    for n in edits:
        frozen = edits[n][6]["frozen"]
        if frozen:                              # the user learns that part was not polished
            progress(0.0, f"warning: {n}: {frozen} vertices with {VALENCE_CAP} or more "
                          "faces around them were left unpolished")
    current = dict(surfaces)
    patch_of: Dict[str, np.ndarray] = {}
    dirty = set(edits)
    for rnd in range(max_rounds):
        for n in dirty:
            q, f, patch = _patched(*arrays[n], edits[n], accepted[n])
            if not _edges_manifold(f):          # never seen; give the surface back whole
                accepted[n][:] = False
                q, f, patch = _patched(*arrays[n], edits[n], accepted[n])
            current[n] = polydata_from_arrays(q.astype(np.float32).astype(np.float64), f)
            patch_of[n] = patch
        problems = exact_problems(current, pairs, gap_mm, dirty)
        reach = target_edge_mm + gap_mm
        given_back = set()
        for n, where in problems.items():
            if not where or n not in edits:
                continue
            p, _ = polydata_arrays(current[n])
            mine = np.flatnonzero(patch_of[n] >= 0)
            if len(mine):
                near = cKDTree(p[mine]).query_ball_point(np.concatenate(where), reach)
                hit = np.unique(patch_of[n][mine[np.concatenate([np.asarray(v, dtype=np.int64) for v in near])]])
                if len(hit):
                    accepted[n][hit] = False
                    given_back.add(n)
        unresolved = [n for n, w in problems.items() if w] 
        if unresolved and not given_back:      # a problem no patch is near: give back all
            for n in unresolved:
                if n in edits and accepted[n].any():
                    accepted[n][:] = False
                    given_back.add(n)
        dirty = given_back
        if not dirty:
            break
        progress(min((rnd + 1) / max_rounds, 0.99), "mended patches given back: " + ", ".join(
            f"{n} {int((~accepted[n]).sum())}" for n in sorted(dirty)))
    if dirty:                                   # out of rounds: the clean input
        for n in edits:
            current[n] = surfaces[n]
            accepted[n][:] = False
    return current, {n: int(accepted[n].sum()) if n in accepted else 0 for n in arrays}
