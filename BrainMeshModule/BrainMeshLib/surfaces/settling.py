"""Settling smoothed surfaces onto the exact checks (:func:`settle_to_exact`).

The smoothed surfaces have the raw (marching-tetrahedra) triangles with moved vertices; round
by round the exact checks of :mod:`BrainMeshLib.surfaces.checks` find the self-intersections,
crossings and gaps, and the vertices around each go back to their raw position, which is
clean by construction, until no problem is left. After the first round only what lies near
the vertices put back is searched again (:func:`_near_moves`).
"""

from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import vtk
from scipy.spatial import cKDTree

from BrainMeshLib.core.parallel import map_items
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.surfaces.arrays import grow_rings, polydata_arrays, polydata_from_arrays
from BrainMeshLib.surfaces.checks import check_cost, intersecting_pairs, self_intersecting_pairs
from BrainMeshLib.surfaces.distances import near_vertices


def _near_moves(points: Dict[str, np.ndarray], moved: Dict[str, np.ndarray]):
    """``near(n, m, radius)``: the vertex mask of surface n within *radius* (mm) of the moved
    vertices of surface m (*moved*: name -> vertex mask); answers are kept."""
    moves = {m: (cKDTree(points[m][c]), points[m][c].min(axis=0), points[m][c].max(axis=0))
             for m, c in moved.items() if c.any()}
    asked: dict = {}

    def near(n, m, radius):
        if (n, m, radius) not in asked:
            mask = asked[n, m, radius] = np.zeros(len(points[n]), dtype=bool)
            if m in moves:
                tree, lo, hi = moves[m]
                box = np.flatnonzero(((points[n] >= lo - radius) & (points[n] <= hi + radius)).all(axis=1))
                d, _ = tree.query(points[n][box], k=1, distance_upper_bound=radius)
                mask[box[np.isfinite(d)]] = True
        return asked[n, m, radius]
    return near


def settle_to_exact(raw: Dict[str, vtk.vtkPolyData], smooth: Dict[str, vtk.vtkPolyData],
                    pairs: Sequence[Tuple[str, str]], gap_mm: float, rings: int = 2,
                    max_rounds: int = 50, local: bool = True, progress: Optional[Progress] = None):
    """Keep the smoothing wherever the exact checks pass; elsewhere fall back to the raw level.

    *raw* surfaces (marching tetrahedra of nested fields) are clean by construction: closed,
    manifold, free of self-intersections, disjoint, a field gap apart. *smooth* ones have the
    same triangles with moved vertices. Each round checks the smoothed set exactly
    (self-intersections, crossings of every pair, vertex-to-surface gaps) and returns the
    vertices of every offending triangle pair and near point, with *rings* rings around them,
    to their raw position. A problem always involves a moved vertex (the raw set has none), so
    each round returns at least one more vertex, and the loop ends; in the worst case on the
    raw surfaces themselves. After the first round only the triangles near the vertices put
    back are searched again (*local*; False searches every surface whole each round: the
    same result, slower).

    Returns
    -------
    (surfaces, reverted): name -> surface, and name -> number of vertices put back.
    """
    progress = progress or silent()

    def at(n):   # current points, float32-exact: the geometry checked is the one written
        return (arrays[n][0] + moved[n] * keep[n][:, None]).astype(np.float32).astype(np.float64)

    def longest_edge(p, t):
        return float(np.sqrt(max(float(np.einsum("ij,ij->i", d, d).max())
                                 for d in (p[t[:, k]] - p[t[:, (k + 1) % 3]] for k in range(3))))) if len(t) else 0.0

    def prepare(n):
        p, t = polydata_arrays(raw[n])
        q = polydata_arrays(smooth[n])[0]
        # how far a point of a triangle can be from its nearest vertex, at most (mm)
        return (p, t), q - p, max(longest_edge(p, t), longest_edge(q, t))

    prepared = map_items(prepare, list(raw), cost=lambda n: raw[n].GetNumberOfPolys())
    arrays = {n: prepared[n][0] for n in raw}
    moved = {n: prepared[n][1] for n in raw}
    reach = {n: prepared[n][2] for n in raw}
    del prepared
    keep = {n: np.ones(len(arrays[n][0]), dtype=bool) for n in raw}
    current = {n: polydata_from_arrays(at(n), arrays[n][1]) for n in raw}
    # after the first round only what moved is asked again: a crossing or a gap that is new
    # has a triangle with a vertex that moved, so the other triangle has its vertices within
    # two triangle spans of that vertex (a span: the longest edge, raw or smoothed, plus the
    # longest smoothing move, which bounds an edge between a raw and a smoothed vertex)
    span = max(reach.values(), default=0.0) + max(
        (float(np.linalg.norm(m, axis=1).max()) for m in moved.values() if len(m)), default=0.0)
    dirty = set(raw)                        # surfaces whose geometry changed since last check
    changed: Optional[Dict[str, np.ndarray]] = None     # vertices moved last round (None: all)
    clean_pairs: set = set()
    for rnd in range(max_rounds):
        bad = {n: np.zeros(len(arrays[n][0]), dtype=bool) for n in raw}
        checked = [n for n in raw if n in dirty and keep[n].any()]
        asked = [(a, b) for a, b in pairs
                 if not ((a, b) in clean_pairs and a not in dirty and b not in dirty)
                 and (keep[a].any() or keep[b].any())]
        zone: Dict[Tuple[str, str], Optional[np.ndarray]] = {}      # (surface, near whose moves)
        if changed is not None and local:
            near_moves = _near_moves({n: at(n) for n in raw}, changed)
            radius = 2 * span + gap_mm          # (the gap: for the near vertices)
            for n in checked:
                zone[n, n] = near_moves(n, n, radius)
            for a, b in asked:
                if a in dirty or b in dirty:
                    for x, y in ((a, b), (b, a)):
                        zone[x, y] = near_moves(x, x, radius) | near_moves(x, y, radius)

        def faces(n, mask):
            return None if mask is None else mask[arrays[n][1]].any(axis=1)

        def check(item, zone=zone):   # run within this round (map_items below)
            if not isinstance(item, tuple):
                return self_intersecting_pairs(current[item], region=faces(item, zone.get((item, item))))
            a, b = item
            za, zb = zone.get((a, b)), zone.get((b, a))
            near = [near_vertices(current[x], current[y], gap_mm * (1 + 1e-3), probe=z)   # float32: a margin
                    for (x, y), z in (((a, b), za), ((b, a), zb))]
            return intersecting_pairs(current[a], current[b], faces(a, za), faces(b, zb)), near

        found_all = map_items(check, checked + asked,
                              cost=check_cost({n: len(arrays[n][1]) for n in raw}))
        for n in checked:
            i, j = found_all[n]
            if len(i):
                bad[n][arrays[n][1][np.concatenate([i, j])].ravel()] = True
        for a, b in asked:
            (i, j), near_ab = found_all[(a, b)]
            if len(i):
                bad[a][arrays[a][1][i].ravel()] = True
                bad[b][arrays[b][1][j].ravel()] = True
            found = len(i) > 0
            for (x, y), idx in zip(((a, b), (b, a)), near_ab):
                if len(idx):
                    found = True
                    bad[x][idx] = True
                    near = cKDTree(at(y)).query_ball_point(at(x)[idx], gap_mm + reach[y])
                    bad[y][np.unique(np.concatenate([np.asarray(v, dtype=np.int64) for v in near]))] = True
            if not found:
                clean_pairs.add((a, b))
        dirty = set()
        changed = {}
        for n in raw:
            hit = bad[n] & keep[n]
            if hit.any():
                grown = grow_rings(arrays[n][1], hit, rings)
                changed[n] = grown & keep[n]
                keep[n] &= ~grown
                dirty.add(n)
                current[n] = polydata_from_arrays(at(n), arrays[n][1])
        if not dirty:
            break
        for n in dirty:
            clean_pairs = {p for p in clean_pairs if n not in p}
        progress(min(rnd / 10, 0.99), "kept clean: " + ", ".join(
            f"{n} {int((~keep[n]).sum())} vertices raw" for n in sorted(dirty)))
    reverted = {n: int((~keep[n]).sum()) for n in raw}
    return current, reverted
