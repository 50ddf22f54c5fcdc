"""The O-grid cross-section of the vessel hex mesh, and the geometry helpers its sweeps share.

:func:`disk_template` is the quad mesh of the unit disk (square core, rings to the lumen, wall
rings) that every segment part and junction half-tube sweeps (see :mod:`BrainMeshLib.hexmesh.builder`).
"""

from typing import Tuple

import numpy as np
from scipy.spatial import cKDTree

# ---------------------------------------------------------------- cross-section template

def disk_template(core_cells: int = 4, ring_layers: int = 2, wall_layers: int = 1,
                  wall_fraction: float = 0.1) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """O-grid quad mesh of the unit disk (plus a wall ring), symmetric under the square's rotations.

    Returns
    -------
    points : ndarray (P, 2)
        Template coordinates in units of the lumen radius.
    quads : ndarray (Q, 4)
        Counter-clockwise point indices.
    region : ndarray (Q,)
        1 lumen, 2 wall.
    """
    n = int(core_cells)
    if n < 2 or n % 2:
        raise ValueError("core_cells must be even and >= 2")
    nb = 4 * n
    # lumen polygon with the area of the unit circle
    r_lumen = np.sqrt(2 * np.pi / (nb * np.sin(2 * np.pi / nb)))
    c0 = 0.5
    g = np.linspace(-c0, c0, n + 1)
    core = np.array([[x, y] for j, y in enumerate(g) for x in g])       # index j*(n+1)+i
    cid = lambda i, j: j * (n + 1) + i                                  # noqa: E731
    loop = []                                                           # ccw from (c0, 0)
    h = n // 2
    loop += [cid(n, j) for j in range(h, n)]
    loop += [cid(i, n) for i in range(n, 0, -1)]
    loop += [cid(0, j) for j in range(n, 0, -1)]
    loop += [cid(i, 0) for i in range(0, n)]
    loop += [cid(n, j) for j in range(0, h)]
    loop = np.array(loop)
    theta = 2 * np.pi * np.arange(nb) / nb
    circle = np.c_[np.cos(theta), np.sin(theta)]
    pts = [core]
    quads, region = [], []
    for j in range(n):
        for i in range(n):
            quads.append([cid(i, j), cid(i + 1, j), cid(i + 1, j + 1), cid(i, j + 1)])
            region.append(1)
    inner = loop
    start = len(core)
    square = core[loop]
    layers = [(l / ring_layers, 1) for l in range(1, ring_layers + 1)]
    layers += [(1.0 + wall_fraction * l / wall_layers, 2) for l in range(1, wall_layers + 1)] if wall_layers else []
    for lam, reg in layers:
        if reg == 1:
            ring = (1 - lam) * square + lam * r_lumen * circle
        else:
            ring = lam * r_lumen * circle
        pts.append(ring)
        outer = start + np.arange(nb)
        for k in range(nb):
            k1 = (k + 1) % nb
            quads.append([inner[k], outer[k], outer[k1], inner[k1]])
            region.append(reg)
        inner = outer
        start += nb
    points = np.vstack(pts)
    quads = np.array(quads)
    # make every quad counter-clockwise
    a, b, d = points[quads[:, 0]], points[quads[:, 1]], points[quads[:, 3]]
    cw = ((b - a)[:, 0] * (d - a)[:, 1] - (b - a)[:, 1] * (d - a)[:, 0]) < 0
    quads[cw] = quads[cw][:, ::-1]
    return points, quads, np.array(region)


# ---------------------------------------------------------------- geometry helpers

def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rotate(v, axis, angle):
    """Rodrigues rotation of vectors v (m,3) about unit axes (m,3) by angles (m,)."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return v * c + np.cross(axis, v) * s + axis * np.sum(axis * v, axis=1, keepdims=True) * (1 - c)


def _section_points(center, u, w, a, h, tpl):
    """Template (x, y) -> center + a x u + h y w for m stations: (m, P, 3)."""
    x, y = tpl[:, 0], tpl[:, 1]
    return (center[:, None, :] + (a[:, None] * x[None, :])[..., None] * u[:, None, :]
            + (h[:, None] * y[None, :])[..., None] * w[:, None, :])


# ---------------------------------------------------------------- points and cells

def _merge_points(points: np.ndarray, tol: float) -> Tuple[np.ndarray, np.ndarray]:
    """Merge points closer than *tol*; returns (unique points, map old -> new)."""
    tree = cKDTree(points)
    pairs = tree.query_pairs(tol, output_type="ndarray")
    parent = np.arange(len(points))
    if len(pairs):
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components
        m = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points),) * 2)
        _, parent = connected_components(m, directed=False)
    uniq, first, inv = np.unique(parent, return_index=True, return_inverse=True)
    return points[first], inv


def _signed_volume(points, hexes):
    p = points[hexes]
    return np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 3] - p[:, 0]), p[:, 4] - p[:, 0])
