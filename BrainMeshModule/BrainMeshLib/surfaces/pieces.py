"""The connected pieces of a set of closed surfaces and which piece encloses which.

:func:`surface_components` splits every surface into its connected pieces (one closed shell
each) and finds, by the parity of ray crossings (the compiled
:func:`BrainMeshLib.surfaces.kernels.ray_votes`), the innermost piece around each: the region
tree a tetrahedral mesher fills, one region per piece less the pieces directly inside it.
It lives with the surfaces so that :func:`BrainMeshLib.surfaces.extraction.compile_kernels`
can compile that kernel without reaching up into the volume mesh.
"""

from typing import List, Sequence, Tuple

import numpy as np
import vtk
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from BrainMeshLib.surfaces.arrays import polydata_arrays
from BrainMeshLib.surfaces.kernels import ray_votes


def surface_components(polys: Sequence[vtk.vtkPolyData]) -> Tuple[List[Tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """The connected pieces of the surfaces and which piece directly encloses each.

    Returns
    -------
    (pieces, parent): pieces is a list of (points (n, 3) mm, triangles (m, 3)); parent[i] is
    the index of the innermost piece that encloses piece i (-1 for the outermost). Enclosure
    is decided by the parity of the crossings of rays from one vertex (:func:`BrainMeshLib.surfaces.kernels.ray_votes`,
    three axes, majority), tried only where the bounding boxes nest.
    """
    pieces = []
    for poly in polys:
        pts, tris = polydata_arrays(poly)
        n = len(pts)
        graph = coo_matrix((np.ones(2 * len(tris)), (np.concatenate([tris[:, 0], tris[:, 1]]),
                                                     np.concatenate([tris[:, 1], tris[:, 2]]))), shape=(n, n))
        _, comp = connected_components(graph, directed=False)
        tri_comp = comp[tris[:, 0]]
        for c in np.unique(tri_comp):
            sel = tris[tri_comp == c]
            used = np.unique(sel)
            local = np.full(n, -1, dtype=np.int64)
            local[used] = np.arange(len(used))
            pieces.append((pts[used], local[sel]))
    lo = np.array([p.min(axis=0) for p, _ in pieces])
    hi = np.array([p.max(axis=0) for p, _ in pieces])
    # rays along three fixed oblique directions: surfaces with vertices on a plane of the
    # grid (a meridian at y = 0) would put the ray exactly on their edges
    turn, _ = np.linalg.qr(np.array([[0.87, 0.31, -0.38], [0.12, 0.93, 0.35], [0.47, -0.19, 0.86]]))
    inside = np.zeros((len(pieces), len(pieces)), dtype=bool)
    probes = np.array([pts[0] for pts, _ in pieces]) @ turn
    for j in range(len(pieces)):       # every piece whose box is in j's box, in one pass over j
        around = np.all(lo >= lo[j], axis=1) & np.all(hi <= hi[j], axis=1)
        around[j] = False
        if around.any():
            tri = (pieces[j][0] @ turn)[pieces[j][1]]
            inside[around, j] = ray_votes(probes[around], tri, tri.min(axis=1).T, tri.max(axis=1).T) >= 2
    depth = inside.sum(axis=1)
    parent = np.full(len(pieces), -1, dtype=np.int64)
    for i in range(len(pieces)):
        around = np.nonzero(inside[i])[0]
        if len(around):
            parent[i] = around[np.argmax(depth[around])]
    return pieces, parent
