"""The compiled kernels of the surfaces stage (BrainMeshLib.surfaces.kernels) against plain NumPy/SciPy
references written here: marching tetrahedra gives the same triangles (points, order of
corners, orientation) as the vectorised NumPy implementation it replaced, its volume-only sum
is the volume of that surface, the tangential relaxation step equals its sparse-matrix form,
and the union-find components equal SciPy's."""

import itertools

import numpy as np
import pytest

from BrainMeshLib.surfaces.kernels import edge_neighbours, kuhn_volume, tangential_step, vertex_components
from BrainMeshLib.surfaces.arrays import polydata_from_arrays, signed_volume_mm3
from BrainMeshLib.surfaces.contouring import marching_tetrahedra


def _numpy_marching_tetrahedra(field, min_abs=0.0):
    """The NumPy marching tetrahedra of BrainMesh before the compiled kernel (sessions 3-10)."""
    f = np.ascontiguousarray(field, dtype=np.float32).copy()
    eps = np.float32(max(float(min_abs), 1e-6))
    near = np.abs(f) < eps                # no node on the level: a manifold, no degenerate triangle
    f[near] = np.where(f[near] < 0, -eps, eps)
    nz, ny, nx = f.shape
    if min(f.shape) < 2:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    inside = f < 0
    # cubes with corners on both sides of the level
    corners = [inside[dz:nz - 1 + dz, dy:ny - 1 + dy, dx:nx - 1 + dx]
               for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)]
    n_in = np.zeros((nz - 1, ny - 1, nx - 1), dtype=np.int8)
    for c in corners:
        n_in += c
    cz, cy, cx = np.nonzero((n_in > 0) & (n_in < 8))
    if len(cz) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    base = (cz.astype(np.int64) * ny + cy) * nx + cx
    step = np.array([ny * nx, nx, 1], dtype=np.int64)          # node id step along z, y, x
    flat = f.ravel()
    tri_keys, ref_nodes = [], []
    for perm in itertools.permutations(range(3)):
        # Kuhn tetrahedron: corner 0 -> + e_a -> + e_b -> + e_c (the far corner)
        n0 = base
        n1 = n0 + step[perm[0]]
        n2 = n1 + step[perm[1]]
        n3 = n2 + step[perm[2]]
        nodes = np.stack([n0, n1, n2, n3], axis=1)
        ins = flat[nodes] < 0
        cnt = ins.sum(axis=1)
        # one corner apart (1 or 3 inside): a triangle around that corner
        one = (cnt == 1) | (cnt == 3)
        if one.any():
            nd, iv = nodes[one], ins[one]
            lone_is_in = cnt[one] == 1
            lone = np.where(lone_is_in, np.argmax(iv, axis=1), np.argmax(~iv, axis=1))
            others = np.stack([np.flatnonzero(np.arange(4) != k) for k in range(4)])[lone]
            rows = np.arange(len(nd))
            L_ = nd[rows, lone]
            e = [np.sort(np.stack([L_, nd[rows, others[:, k]]], axis=1), axis=1) for k in range(3)]
            tri_keys.append(np.stack(e, axis=1))                         # (m, 3 edges, 2 nodes)
            # an inside node of the tetrahedron, to orient the triangle
            ref_nodes.append(np.where(lone_is_in, L_, nd[rows, others[:, 0]]))
        two = cnt == 2
        if two.any():
            nd, iv = nodes[two], ins[two]
            order = np.argsort(~iv, axis=1, kind="stable")                # inside first
            i1, i2, o1, o2 = (nd[np.arange(len(nd)), order[:, k]] for k in range(4))
            q = [np.sort(np.stack(p, axis=1), axis=1) for p in ((i1, o1), (i1, o2), (i2, o2), (i2, o1))]
            # the quad is planar (a level of a linear function): split on either diagonal
            tri_keys.append(np.stack([q[0], q[1], q[2]], axis=1))
            tri_keys.append(np.stack([q[0], q[2], q[3]], axis=1))
            ref_nodes.append(i1)
            ref_nodes.append(i1)
    edges = np.concatenate(tri_keys)                                       # (m, 3, 2)
    ref = np.concatenate(ref_nodes)
    n_nodes = np.int64(f.size)
    ekey = edges[..., 0] * n_nodes + edges[..., 1]
    uniq, inv = np.unique(ekey.ravel(), return_inverse=True)
    a, b = uniq // n_nodes, uniq % n_nodes
    fa, fb = flat[a].astype(np.float64), flat[b].astype(np.float64)
    t = fa / (fa - fb)

    def coords(ids):
        z = ids // (ny * nx)
        y = (ids // nx) % ny
        x = ids % nx
        return np.stack([z, y, x], axis=1).astype(np.float64)

    pa, pb = coords(a), coords(b)
    points = pa + t[:, None] * (pb - pa)
    tris = inv.reshape(-1, 3).astype(np.int64)
    # orient: the normal points away from an inside node of the tetrahedron
    p0, p1, p2 = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
    normal = np.cross(p1 - p0, p2 - p0)
    flip = np.einsum("ij,ij->i", normal, p0 - coords(ref)) < 0
    tris[flip] = tris[flip][:, [0, 2, 1]]
    # the index space is (z, y, x): a mirror of (x, y, z), so the orientation flips there
    return points, tris




def _fields():
    """Two smooth fields with several pieces, a cavity and values exactly zero at nodes."""
    rng = np.random.default_rng(7)
    z, y, x = np.mgrid[:30, :26, :28].astype(float)
    blobs = np.minimum(np.sqrt((z - 12) ** 2 + (y - 12) ** 2 + (x - 13) ** 2) - 8.3,
                       np.sqrt((z - 22) ** 2 + (y - 18) ** 2 + (x - 20) ** 2) - 3.1)
    blobs = np.maximum(blobs, 2.2 - np.sqrt((z - 12) ** 2 + (y - 11) ** 2 + (x - 13) ** 2))  # a cavity
    noisy = blobs + rng.normal(0, 0.4, blobs.shape)
    noisy[5, 5:9, 5:9] = 0.0                                                # nodes on the level
    return [blobs, noisy]


def _canonical(points, tris):
    """The triangles as sorted tuples of corner coordinates, each rotated to start at its
    smallest corner (rotation keeps the orientation)."""
    out = []
    for tri in points[tris].tolist():
        r = min(range(3), key=lambda k: tri[k])
        out.append(tuple(tri[r] + tri[(r + 1) % 3] + tri[(r + 2) % 3]))
    return sorted(out)


@pytest.mark.parametrize("which", [0, 1])
@pytest.mark.parametrize("min_abs", [0.0, 0.05])
def test_marching_tetrahedra_gives_the_triangles_of_the_numpy_implementation(which, min_abs):
    field = _fields()[which]
    points, tris = marching_tetrahedra(field, min_abs=min_abs)
    ref_points, ref_tris = _numpy_marching_tetrahedra(field, min_abs=min_abs)
    assert len(tris) > 1000 and len(points) == len(ref_points) and len(tris) == len(ref_tris)
    assert _canonical(points, tris) == _canonical(ref_points, ref_tris), \
        "other triangles, corners or orientations than the NumPy marching tetrahedra"
    # every vertex is used and shared: a closed surface has twice as many faces as vertices
    # less 2 per component (Euler), so no vertex was made twice
    assert np.array_equal(np.unique(tris), np.arange(len(points)))


@pytest.mark.parametrize("which", [0, 1])
def test_the_volume_sum_is_the_volume_of_the_surface(which):
    field = _fields()[which]
    points, tris = marching_tetrahedra(field, min_abs=0.05)
    mesh = abs(signed_volume_mm3(polydata_from_arrays(points, tris)))
    assert mesh > 1000
    assert kuhn_volume(field, min_abs=0.05) == pytest.approx(mesh, rel=1e-10)
    # and it follows the level: a raised level encloses more
    assert kuhn_volume(field - 0.5, min_abs=0.05) > mesh + 100


def test_the_tangential_step_is_the_sparse_matrix_step():
    from scipy import sparse
    points, tris = marching_tetrahedra(_fields()[0], min_abs=0.05)
    n = len(points)
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    adjacency = sparse.csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    adjacency.data[:] = 1.0
    mean = sparse.diags(1.0 / np.asarray(adjacency.sum(axis=1)).ravel()) @ adjacency
    vertex_faces = sparse.csr_matrix((np.ones(3 * len(tris)), (tris.ravel(), np.repeat(np.arange(len(tris)), 3))),
                                     shape=(n, len(tris)))
    free = np.random.default_rng(3).random(n) < 0.8
    a, b, c = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
    normals = vertex_faces @ np.cross(b - a, c - a)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    d = mean @ points - points
    d -= np.einsum("ij,ij->i", d, normals)[:, None] * normals
    expected = points.copy()
    expected[free] += 0.5 * d[free]
    moved, got_normals = tangential_step(points, tris, edge_neighbours(tris, n), 0.5, free)
    assert np.allclose(got_normals, normals, atol=1e-12)
    assert np.allclose(moved, expected, atol=1e-12)
    assert np.array_equal(moved[~free], points[~free]) and not np.allclose(moved[free], points[free])


def test_the_components_are_scipys():
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    points, tris = marching_tetrahedra(_fields()[1], min_abs=0.05)
    n_extra = 3                                           # vertices of no triangle
    n = len(points) + n_extra
    count, label = vertex_components(tris, n)
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]]])
    ref_count, ref = connected_components(coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])),
                                                     shape=(n, n)), directed=False)
    assert count == ref_count and count >= 3 + n_extra
    # the same partition (numbered in the same first-vertex order)
    assert np.array_equal(label, ref)


def _numpy_ray_votes(point, triangles, lo=None, hi=None):
    """The NumPy ray parity of BrainMesh before the compiled kernel (volume_mesh, sessions 5-10):
    the number of axes whose ray from *point* crosses *triangles* an odd number of times."""
    if lo is None or hi is None:
        lo, hi = triangles.min(axis=1).T, triangles.max(axis=1).T
    votes = 0
    for axis in range(3):
        u, v = [k for k in range(3) if k != axis]
        near = np.nonzero((lo[u] <= point[u]) & (hi[u] >= point[u]) & (lo[v] <= point[v])
                          & (hi[v] >= point[v]) & (hi[axis] > point[axis]))[0]
        tri = triangles[near]
        du, dv = tri[:, :, u] - point[u], tri[:, :, v] - point[v]
        # signed areas of the point with each edge, in the plane across the ray
        w = np.stack([du[:, k] * dv[:, (k + 1) % 3] - dv[:, k] * du[:, (k + 1) % 3] for k in range(3)], axis=1)
        hit = np.all(w > 0, axis=1) | np.all(w < 0, axis=1)
        bary = w[hit][:, [1, 2, 0]] / w[hit].sum(axis=1, keepdims=True)   # weight of corner k
        crossing = np.einsum("ij,ij->i", bary, tri[hit][:, :, axis])
        votes += int(np.count_nonzero(crossing > point[axis]) % 2)
    return votes


def test_the_ray_votes_are_those_of_the_numpy_code():
    from BrainMeshLib.surfaces.kernels import ray_votes
    points, tris = marching_tetrahedra(_fields()[1], min_abs=0.05)
    tri = points[tris]
    lo, hi = tri.min(axis=1).T, tri.max(axis=1).T
    rng = np.random.default_rng(11)
    probes = rng.uniform(points.min(axis=0) - 1, points.max(axis=0) + 1, (300, 3))
    probes[:20] = points[:20]                                  # on the surface: grazing rays
    probes[20:40] = np.round(probes[20:40])                    # on grid planes: rays along edges
    got = [ray_votes(p, tri, lo, hi) for p in probes]            # one point at a time
    want = [_numpy_ray_votes(p, tri) for p in probes]
    assert got == want
    assert ray_votes(probes, tri, lo, hi).tolist() == want        # all at once (binned)
    assert 0 < sum(v >= 2 for v in got) < len(got), "the probes must fall inside and outside"
