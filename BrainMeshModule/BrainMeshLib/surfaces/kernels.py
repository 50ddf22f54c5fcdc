"""Compiled loops of the surfaces stage (numba), for what NumPy can only do with large temporaries.

:func:`compiled` compiles a function once per machine (numba's disk cache) and releases the
interpreter lock while it runs (the surfaces are worked on in threads); without numba the
functions run as plain Python (slow, but the same results).
"""

import warnings

import numpy as np

try:
    from numba import njit
except ImportError:                                         # pragma: no cover - numba is a dependency
    warnings.warn("numba is not installed: the surface kernels run as plain Python (slow)")

    def njit(*args, **kwargs):
        if len(args) == 1 and callable(args[0]) and not kwargs:
            return args[0]
        return lambda f: f


def compiled(func):
    """Compile *func* with numba, its machine code cached on disk (next to this file, in
    NUMBA_CACHE_DIR when set, or the user's cache directory); where no cache directory is
    writable, compile it anew in each process."""
    try:
        return njit(cache=True, nogil=True)(func)     # nogil: surfaces worked on in threads
    except RuntimeError:                                  # numba found no writable cache
        warnings.warn("no writable numba cache directory: the surface kernels compile "
                      "in each process (set NUMBA_CACHE_DIR to a writable folder)")
        return njit(nogil=True)(func)


#: the six Kuhn tetrahedra of a cube: corner 0 -> + e_a -> + e_b -> + e_c (the far corner)
_KUHN = ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))


@compiled
def _mixed_cube(f, z, y, x):
    """Whether the cube at node (z, y, x) has corners on both sides of the level."""
    n_in = 0
    for d in range(8):
        if f[z + (d >> 2), y + ((d >> 1) & 1), x + (d & 1)] < 0:
            n_in += 1
    return 0 < n_in < 8


@compiled
def _tet_crossing(f, z, y, x, perm, node, val):
    """The level's crossing of one Kuhn tetrahedron of the cube at (z, y, x): fills *node*
    (4, 3) and *val* (4,) and returns (corners m: 0 none, 3 a triangle, 4 a planar quad; the
    m edges (tetrahedron corner pairs) the corners are on, in order; an inside corner)."""
    node[0, 0], node[0, 1], node[0, 2] = z, y, x
    for k in range(3):
        for a in range(3):
            node[k + 1, a] = node[k, a]
        node[k + 1, perm[k]] += 1
    cnt = 0
    for k in range(4):
        val[k] = f[node[k, 0], node[k, 1], node[k, 2]]
        if val[k] < 0:
            cnt += 1
    if cnt == 0 or cnt == 4:
        return 0, ((0, 0), (0, 0), (0, 0), (0, 0)), 0
    if cnt == 2:
        # inside corners i1, i2 and outside o1, o2: the quad (i1 o1) (i1 o2) (i2 o2) (i2 o1)
        i1 = i2 = o1 = o2 = -1
        for k in range(4):
            if val[k] < 0:
                if i1 < 0:
                    i1 = k
                else:
                    i2 = k
            elif o1 < 0:
                o1 = k
            else:
                o2 = k
        return 4, ((i1, o1), (i1, o2), (i2, o2), (i2, o1)), i1
    # one corner apart (1 or 3 inside): a triangle around it
    lone = -1
    for k in range(4):
        if (val[k] < 0) == (cnt == 1):
            lone = k
    o0, o1, o2 = (1, 2, 3) if lone == 0 else (0, 2, 3) if lone == 1 else (0, 1, 3) if lone == 2 else (0, 1, 2)
    return 3, ((lone, o0), (lone, o1), (lone, o2), (lone, o2)), lone if cnt == 1 else o0


@compiled
def _kuhn_volume(f):
    """Volume (grid units) inside the zero level of the piecewise-linear interpolant of *f*
    on the six Kuhn tetrahedra of every cube: the divergence theorem over the triangles that
    :func:`_kuhn_surface` makes, each oriented away from an inside node, without building the
    mesh. *f*: float32 (z, y, x), no node exactly zero."""
    nz, ny, nx = f.shape
    cz, cy, cx = 0.5 * (nz - 1), 0.5 * (ny - 1), 0.5 * (nx - 1)   # origin: the grid centre
    node = np.zeros((4, 3), dtype=np.int64)
    val = np.zeros(4)
    pts = np.zeros((4, 3))
    total = 0.0
    for z in range(nz - 1):
        for y in range(ny - 1):
            for x in range(nx - 1):
                if not _mixed_cube(f, z, y, x):
                    continue
                for perm in _KUHN:
                    m, ends, ref = _tet_crossing(f, z, y, x, perm, node, val)
                    for k in range(m):
                        p, q = ends[k]
                        t = val[p] / (val[p] - val[q])
                        pts[k, 0] = node[p, 0] + t * (node[q, 0] - node[p, 0]) - cz
                        pts[k, 1] = node[p, 1] + t * (node[q, 1] - node[p, 1]) - cy
                        pts[k, 2] = node[p, 2] + t * (node[q, 2] - node[p, 2]) - cx
                    for tri in range(m - 2):
                        i, j, k = (0, 1, 2) if tri == 0 else (0, 2, 3)
                        total += _oriented_det(pts[i], pts[j], pts[k], node[ref, 0] - cz,
                                               node[ref, 1] - cy, node[ref, 2] - cx)
    return abs(total) / 6.0


@compiled
def _faces_away(a, b, c, rz, ry, rx):
    """Whether the triangle (a, b, c) (its normal (b - a) x (c - a)) faces away from the point r."""
    ux, uy, uz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    vx, vy, vz = c[0] - a[0], c[1] - a[1], c[2] - a[2]
    return ((uy * vz - uz * vy) * (a[0] - rz) + (uz * vx - ux * vz) * (a[1] - ry)
            + (ux * vy - uy * vx) * (a[2] - rx)) >= 0


@compiled
def _oriented_det(a, b, c, rz, ry, rx):
    """det(a, b, c), with the sign of the triangle oriented away from the point r."""
    det = (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
           + a[2] * (b[0] * c[1] - b[1] * c[0]))
    return det if _faces_away(a, b, c, rz, ry, rx) else -det


def _nudged(field: np.ndarray, min_abs: float):
    """*field* as float32 with the node values nearer zero than *min_abs* (at least 1e-6) set to
    -min_abs or +min_abs (same side), or None for a grid too thin to hold a cube."""
    f = np.ascontiguousarray(field, dtype=np.float32).copy()
    if min(f.shape) < 2:
        return None
    eps = np.float32(max(float(min_abs), 1e-6))
    near = np.abs(f) < eps
    f[near] = np.where(f[near] < 0, -eps, eps)
    return f


def kuhn_volume(field: np.ndarray, min_abs: float = 0.0) -> float:
    """Volume (in grid cells) that :func:`BrainMeshLib.surfaces.contouring.marching_tetrahedra` of *field*
    (with the same *min_abs*) encloses: the calibration of a level needs the volume only."""
    f = _nudged(field, min_abs)
    return 0.0 if f is None else float(_kuhn_volume(f))


@compiled
def _tangential_step(pts, tris, indptr, indices, step, free):
    """One Jacobi step of tangential relaxation: each free vertex moves *step* of the way to its
    edge neighbours' mean, less the move along its (area-weighted) normal. Returns the new
    points and the vertex normals (unit) of *pts*."""
    n = pts.shape[0]
    normals = np.zeros((n, 3))
    for f in range(tris.shape[0]):
        a, b, c = tris[f, 0], tris[f, 1], tris[f, 2]
        ux, uy, uz = pts[b, 0] - pts[a, 0], pts[b, 1] - pts[a, 1], pts[b, 2] - pts[a, 2]
        vx, vy, vz = pts[c, 0] - pts[a, 0], pts[c, 1] - pts[a, 1], pts[c, 2] - pts[a, 2]
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        for v in (a, b, c):
            normals[v, 0] += nx
            normals[v, 1] += ny
            normals[v, 2] += nz
    out = pts.copy()
    for v in range(n):
        length = np.sqrt(normals[v, 0] ** 2 + normals[v, 1] ** 2 + normals[v, 2] ** 2)
        length = max(length, 1e-12)
        for a in range(3):
            normals[v, a] /= length
        if not free[v]:
            continue
        k0, k1 = indptr[v], indptr[v + 1]
        if k1 == k0:
            continue
        dx = dy = dz = 0.0
        for k in range(k0, k1):
            u = indices[k]
            dx += pts[u, 0]
            dy += pts[u, 1]
            dz += pts[u, 2]
        m = k1 - k0
        dx, dy, dz = dx / m - pts[v, 0], dy / m - pts[v, 1], dz / m - pts[v, 2]
        along = dx * normals[v, 0] + dy * normals[v, 1] + dz * normals[v, 2]
        out[v, 0] += step * (dx - along * normals[v, 0])
        out[v, 1] += step * (dy - along * normals[v, 1])
        out[v, 2] += step * (dz - along * normals[v, 2])
    return out, normals


def edge_neighbours(tris: np.ndarray, n: int):
    """CSR (indptr, indices) of each vertex's edge neighbours (each once) on a triangle surface
    of *n* vertices."""
    from scipy import sparse
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    adjacency = sparse.csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    adjacency.sum_duplicates()
    return adjacency.indptr.astype(np.int64), adjacency.indices.astype(np.int64)


def tangential_step(pts: np.ndarray, tris: np.ndarray, neighbours, step: float,
                    free: np.ndarray = None):
    """(new points, unit vertex normals): one step of :func:`_tangential_step`; *neighbours*
    from :func:`edge_neighbours`; *free*: vertex mask of those that move (default all)."""
    if free is None:
        free = np.ones(len(pts), dtype=np.bool_)
    return _tangential_step(np.ascontiguousarray(pts, dtype=np.float64),
                            np.ascontiguousarray(tris, dtype=np.int64), neighbours[0],
                            neighbours[1], float(step), np.ascontiguousarray(free, dtype=np.bool_))


@compiled
def _kuhn_surface(f):
    """Marching tetrahedra of *f* (float32 (z, y, x), no node exactly zero) on the six Kuhn
    tetrahedra of every cube: (points (n, 3) grid index, triangles (m, 3)), oriented away from
    an inside node of their tetrahedron. Each vertex is on one grid edge (lower node, one of
    the 7 directions of the Kuhn edges), numbered as first met; two rolling layers of edge
    numbers share the vertices between cubes."""
    nz, ny, nx = f.shape
    active = 0
    for z in range(nz - 1):
        for y in range(ny - 1):
            for x in range(nx - 1):
                if _mixed_cube(f, z, y, x):
                    active += 1
    points = np.zeros((7 * active + 16, 3))
    tris = np.zeros((12 * active + 16, 3), dtype=np.int64)
    layer = np.full((2, ny, nx, 7), -1, dtype=np.int64)      # edge -> vertex, layers z and z + 1
    node = np.zeros((4, 3), dtype=np.int64)
    val = np.zeros(4)
    ids = np.zeros(4, dtype=np.int64)
    n_pts = 0
    n_tris = 0
    for z in range(nz - 1):
        cur = z & 1
        for y in range(ny - 1):
            for x in range(nx - 1):
                if not _mixed_cube(f, z, y, x):
                    continue
                for perm in _KUHN:
                    m, ends, ref = _tet_crossing(f, z, y, x, perm, node, val)
                    for k in range(m):
                        p, q = ends[k]
                        lo, hi = (p, q) if p < q else (q, p)      # the lower node comes first on the path
                        code = ((node[hi, 0] - node[lo, 0]) * 4 + (node[hi, 1] - node[lo, 1]) * 2
                                + (node[hi, 2] - node[lo, 2]) - 1)
                        which = cur if node[lo, 0] == z else 1 - cur
                        v = layer[which, node[lo, 1], node[lo, 2], code]
                        if v < 0:
                            v = n_pts
                            t = val[lo] / (val[lo] - val[hi])
                            for a in range(3):
                                points[v, a] = node[lo, a] + t * (node[hi, a] - node[lo, a])
                            layer[which, node[lo, 1], node[lo, 2], code] = v
                            n_pts += 1
                        ids[k] = v
                    for tri in range(m - 2):
                        i, j, k = (0, 1, 2) if tri == 0 else (0, 2, 3)
                        a, b, c = ids[i], ids[j], ids[k]
                        tris[n_tris, 0] = a
                        if _faces_away(points[a], points[b], points[c],
                                       node[ref, 0], node[ref, 1], node[ref, 2]):
                            tris[n_tris, 1], tris[n_tris, 2] = b, c
                        else:
                            tris[n_tris, 1], tris[n_tris, 2] = c, b
                        n_tris += 1
        # the layer z + 1 becomes the current one: forget the edges of layer z
        layer[cur, :, :, :] = -1
    return points[:n_pts].copy(), tris[:n_tris].copy()


def kuhn_surface(field: np.ndarray, min_abs: float = 0.0):
    """:func:`_kuhn_surface` of *field* with the node values nearer zero than *min_abs* set to
    -min_abs or +min_abs (same side; at least 1e-6): (points, triangles)."""
    f = _nudged(field, min_abs)
    return (np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)) if f is None else _kuhn_surface(f)


@compiled
def _vertex_components(tris, n):
    """Connected component (0..k-1, in order of first vertex) of every vertex of a triangle
    surface of *n* vertices (union-find over the triangles' edges)."""
    parent = np.arange(n)

    def find(v):
        while parent[v] != v:
            parent[v] = parent[parent[v]]
            v = parent[v]
        return v

    for f in range(tris.shape[0]):
        a = find(tris[f, 0])
        for k in (1, 2):
            b = find(tris[f, k])
            if a != b:
                if a < b:
                    parent[b] = a
                else:
                    parent[a] = b
                    a = b
    label = np.full(n, -1, dtype=np.int64)
    count = 0
    for v in range(n):
        r = find(v)
        if label[r] < 0:
            label[r] = count
            count += 1
        label[v] = label[r]
    return count, label


def vertex_components(tris: np.ndarray, n: int):
    """(number of components, component of each vertex) of a triangle surface of *n* vertices;
    a vertex of no triangle is a component of its own."""
    return _vertex_components(np.ascontiguousarray(tris, dtype=np.int64), int(n))


@compiled
def _ray_votes(points, tri, lo, hi):
    """For each of *points* (k, 3): the axes (of 3) along which a ray from it crosses the
    triangles *tri* (m, 3, 3) an odd number of times; *lo*, *hi* (3, m): each triangle's
    smallest and largest coordinates. Per axis the points are binned on the plane across the
    rays, so that each triangle meets only the points in the bins its box covers."""
    k = points.shape[0]
    votes = np.zeros(k, dtype=np.int64)
    if k == 0:
        return votes
    side = max(1, int(np.sqrt(k)))
    for axis in range(3):
        u = 1 if axis == 0 else 0
        v = 1 if axis == 2 else 2
        u0, u1 = points[:, u].min(), points[:, u].max()
        v0, v1 = points[:, v].min(), points[:, v].max()
        cell = max(u1 - u0, v1 - v0) / side + 1e-9
        bin_of = np.empty(k, dtype=np.int64)
        for p in range(k):
            bin_of[p] = (min(int((points[p, u] - u0) / cell), side - 1) * side
                         + min(int((points[p, v] - v0) / cell), side - 1))
        order = np.argsort(bin_of)
        start = np.zeros(side * side + 1, dtype=np.int64)
        for p in range(k):
            start[bin_of[p] + 1] += 1
        for b in range(side * side):
            start[b + 1] += start[b]
        count = np.zeros(k, dtype=np.int64)
        for f in range(tri.shape[0]):
            if lo[u, f] > u1 or hi[u, f] < u0 or lo[v, f] > v1 or hi[v, f] < v0:
                continue
            bu0 = max(int((lo[u, f] - u0) / cell), 0)
            bu1 = min(int((hi[u, f] - u0) / cell), side - 1)
            bv0 = max(int((lo[v, f] - v0) / cell), 0)
            bv1 = min(int((hi[v, f] - v0) / cell), side - 1)
            for bu in range(bu0, bu1 + 1):
                for bv in range(bv0, bv1 + 1):
                    b = bu * side + bv
                    for o in range(start[b], start[b + 1]):
                        p = order[o]
                        pu, pv, pa = points[p, u], points[p, v], points[p, axis]
                        if not (lo[u, f] <= pu and hi[u, f] >= pu and lo[v, f] <= pv
                                and hi[v, f] >= pv and hi[axis, f] > pa):
                            continue
                        du0, du1, du2 = tri[f, 0, u] - pu, tri[f, 1, u] - pu, tri[f, 2, u] - pu
                        dv0, dv1, dv2 = tri[f, 0, v] - pv, tri[f, 1, v] - pv, tri[f, 2, v] - pv
                        # signed areas of the point with each edge, in the plane across the ray
                        w0 = du0 * dv1 - dv0 * du1
                        w1 = du1 * dv2 - dv1 * du2
                        w2 = du2 * dv0 - dv2 * du0
                        if not ((w0 > 0 and w1 > 0 and w2 > 0) or (w0 < 0 and w1 < 0 and w2 < 0)):
                            continue
                        s = w0 + w1 + w2               # corner k weighs the area opposite it
                        crossing = ((w1 / s) * tri[f, 0, axis] + (w2 / s) * tri[f, 1, axis]
                                    + (w0 / s) * tri[f, 2, axis])
                        if crossing > pa:
                            count[p] += 1
        for p in range(k):
            votes[p] += count[p] % 2
    return votes


def ray_votes(points: np.ndarray, triangles: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """:func:`_ray_votes` of points (k, 3) (or one point (3,): an int) against triangles
    (m, 3, 3) with their boxes *lo*, *hi* (3, m), any strides."""
    pts = np.asarray(points, dtype=np.float64)
    out = _ray_votes(np.atleast_2d(pts), *(np.asarray(a, dtype=np.float64) for a in (triangles, lo, hi)))
    return int(out[0]) if pts.ndim == 1 else out
