"""Isotropic remeshing of clean surfaces that keeps them clean (:func:`remesh_to_exact`).

MeshLib splits, collapses and flips edges toward the target edge, face by face at the level
asked (target edge, half of it where the surface is thin or near a problem, or kept as it
came); the free vertices are then relaxed tangentially back onto the input and moved out by
the mean sag (:func:`_remesh`). The exact checks (:func:`BrainMeshLib.surfaces.checks.exact_problems`)
decide each round; folds of a surface's own are first mended in place (:func:`_mend_locally`).
MeshLib is a heavy optional dependency, imported in the function that remeshes.
"""

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import vtk
from scipy.spatial import cKDTree

from BrainMeshLib.core.parallel import map_items
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.surfaces.arrays import grow_rings, polydata_arrays, polydata_from_arrays, signed_volume_mm3
from BrainMeshLib.surfaces.cache import meshlib_mesh
from BrainMeshLib.surfaces.checks import exact_problems, pair_problems, self_intersecting_pairs
from BrainMeshLib.surfaces.distances import signed_distances
from BrainMeshLib.surfaces.kernels import edge_neighbours, tangential_step

#: times the remeshing mends a surface where its problems are (:func:`_mend_locally`) before
#: it remeshes the whole surface again, finer there
MAX_LOCAL_MENDS = 2


def _meshlib_remesh(points: np.ndarray, tris: np.ndarray, region: np.ndarray,
                    target_edge_mm: float) -> Tuple[np.ndarray, np.ndarray]:
    """MeshLib isotropic remeshing (split, collapse, flip) of the faces in *region* only."""
    import meshlib.mrmeshnumpy as mn
    import meshlib.mrmeshpy as mr
    mesh = meshlib_mesh(points, tris)
    s = mr.RemeshSettings()
    s.targetEdgeLen = float(target_edge_mm)
    s.projectOnOriginalMesh = True
    s.maxAngleChangeAfterFlip = 0.3       # radians of fold an edge flip may cause
    s.frozenBoundary = False              # (True hangs with a region in meshlib 3.1)
    s.maxBdShift = 0.05 * float(target_edge_mm)
    s.finalRelaxIters = 0
    s.packMesh = True
    if not region.all():
        s.region = mn.faceBitSetFromBools(np.ascontiguousarray(region, dtype=bool))
    mr.remesh(mesh, s)
    return (mn.getNumpyVerts(mesh).astype(np.float64),
            mn.getNumpyFaces(mesh.topology).astype(np.int64))


def _kept_vertices(points: np.ndarray, tris: np.ndarray, kept_faces: np.ndarray,
                   out_points: np.ndarray) -> np.ndarray:
    """Index of the input vertex (of a kept face) each output vertex sits on (the same float32
    coordinates), or -1."""
    kept = np.unique(tris[kept_faces].ravel())
    out = np.full(len(out_points), -1, dtype=np.int64)
    if len(kept) == 0 or len(out_points) == 0:
        return out

    def keys(p):                       # one 12-byte key per float32 point
        p = np.asarray(p, dtype=np.float32) + np.float32(0.0)     # -0.0 becomes 0.0
        return np.ascontiguousarray(p).view("V12").ravel()

    k_in = keys(points[kept])
    order = np.argsort(k_in, kind="stable")
    k_sorted = k_in[order]
    k_out = keys(out_points)
    at = np.clip(np.searchsorted(k_sorted, k_out), 0, len(k_sorted) - 1)
    hit = k_sorted[at] == k_out
    out[hit] = kept[order[at[hit]]]
    return out


def _remesh(points: np.ndarray, tris: np.ndarray, level: np.ndarray, target_edge_mm: float,
            relax_iterations: int = 5, reference=None, centroids=None) -> Tuple[np.ndarray, np.ndarray]:
    """Isotropic remeshing of a surface, face by face at the level asked, then relaxation.

    *level* per input face: 0 remesh to *target_edge_mm*, 1 to half of it (where a coarse
    triangle would cut a thin part or come near another surface), 2 keep as it is. MeshLib
    splits edges longer than the target (new vertices projected onto the input), collapses
    shorter ones and flips edges toward Delaunay triangles; then the free vertices move toward
    their neighbours' centroid in the tangent plane and back onto the input surface along
    their normal (Botsch and Kobbelt's isotropic remeshing): near-equilateral triangles
    without moving the surface. Faces of level 2 and their vertices are those of the input.
    *reference*: the input as a MeshLib mesh, and *centroids*: a k-d tree of the input's
    triangle centroids, when the caller has them already.
    """
    pts, out_tris = _meshlib_remesh(points, tris, level == 0, target_edge_mm)
    if (level == 1).any():
        src = _kept_vertices(points, tris, level > 0, pts)
        fine = {tuple(f) for f in np.sort(tris[level == 1], axis=1).tolist()}
        mapped = src[out_tris]
        cand = (mapped >= 0).all(axis=1)
        region = np.zeros(len(out_tris), dtype=bool)
        region[cand] = [tuple(f) in fine for f in np.sort(mapped[cand], axis=1).tolist()]
        if region.any():
            pts, out_tris = _meshlib_remesh(pts, out_tris, region, 0.5 * target_edge_mm)
    fixed = np.zeros(len(pts), dtype=bool)
    if (level == 2).any():
        fixed = _kept_vertices(points, tris, level == 2, pts) >= 0
    if centroids is None:
        centroids = cKDTree(points[tris].mean(axis=1))
    _, nearest = centroids.query(pts, k=1)
    movable = ~fixed & (level[nearest] == 0)      # the volume shift stays away from tight places
    if relax_iterations:
        if reference is None:
            reference = meshlib_mesh(points, tris)
        pts = _relax_on_surface(pts, out_tris, fixed, reference, relax_iterations, target_edge_mm)
    # vertices on a curved surface put chords inside it: move the free ones out along their
    # normals by the mean sag, so that the remeshed surface encloses the input volume
    v_in = signed_volume_mm3(polydata_from_arrays(points, tris))
    for _ in range(2):
        a, b, c = pts[out_tris[:, 0]], pts[out_tris[:, 1]], pts[out_tris[:, 2]]
        fn = np.cross(b - a, c - a)
        free_face = movable[out_tris].any(axis=1)
        area = 0.5 * float(np.linalg.norm(fn[free_face], axis=1).sum())
        v_out = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)
        if area <= 0:
            break
        normals = _vertex_normals_of(pts, out_tris)
        shift = np.clip((v_in - v_out) / area, -0.1 * target_edge_mm, 0.1 * target_edge_mm)
        pts[movable] += shift * normals[movable]
    return pts, out_tris


def _mend_locally(pts: np.ndarray, tris: np.ndarray, where: np.ndarray, reference,
                  target_edge_mm: float, rings: int = 3,
                  relax_iterations: int = 5) -> Tuple[np.ndarray, np.ndarray]:
    """A remeshed surface remeshed again, at half the edge length, only around problem points.

    MeshLib's collapses and flips leave a few triangles folded over their neighbours where a
    surface bends tightly (on the 1 mm phantom: 2 pairs on the grey matter, 29 on the white
    matter), and the relaxation, which only moves vertices back, cannot undo them. Remeshing
    the whole surface again changes every triangle and folds others elsewhere; here only the
    faces with a vertex within half an edge of *where* (points, mm), and *rings* rings
    around them, are remeshed (MeshLib, region) and relaxed back onto *reference* (the
    surface remeshed), and every other vertex stays where it was.
    """
    hit = np.zeros(len(pts), dtype=bool)
    for near in cKDTree(pts).query_ball_point(np.asarray(where, dtype=float).reshape(-1, 3),
                                              0.5 * float(target_edge_mm)):
        hit[np.asarray(near, dtype=np.int64)] = True
    zone = grow_rings(tris, hit, rings)[tris].any(axis=1)
    if not zone.any():
        return pts, tris
    out_pts, out_tris = _meshlib_remesh(pts, tris, zone, 0.5 * float(target_edge_mm))
    fixed = _kept_vertices(pts, tris, ~zone, out_pts) >= 0
    if relax_iterations and not fixed.all():
        # the relaxation runs on the remeshed faces and one ring of kept ones around them
        free = grow_rings(out_tris, ~fixed, 1)
        faces = free[out_tris].any(axis=1)
        ids = np.unique(out_tris[faces])
        local = np.full(len(out_pts), -1, dtype=np.int64)
        local[ids] = np.arange(len(ids))
        out_pts = out_pts.copy()
        out_pts[ids] = _relax_on_surface(out_pts[ids], local[out_tris[faces]], fixed[ids],
                                         reference, relax_iterations, target_edge_mm)
    return out_pts, out_tris


def _relax_on_surface(pts: np.ndarray, tris: np.ndarray, fixed: np.ndarray,
                      reference, iterations: int, edge_mm: float,
                      step: float = 0.5) -> np.ndarray:
    """Tangential relaxation of the free vertices, each step projected back onto *reference*
    (a MeshLib mesh of the surface they came from); the crossings it makes are undone."""
    neighbours = edge_neighbours(tris, len(pts))
    free = ~fixed
    start = pts.copy()
    probe = meshlib_mesh(pts, tris)
    for it in range(iterations):
        pts, normals = tangential_step(pts, tris, neighbours, step, free)
        # back onto the input surface along the normal (exact signed distance)
        dist = signed_distances(reference, pts, tris, limit_mm=0.5 * float(edge_mm), probe=probe)
        pts[free] -= dist[free, None] * normals[free]
    return _untangled(start, pts, tris)


def _untangled(before: np.ndarray, after: np.ndarray, tris: np.ndarray, rounds: int = 12) -> np.ndarray:
    """*after* with the vertices of its new self-intersections (and one ring) put back to *before*.

    A tangential move projected back onto a thin sheet can land on its other side; the
    triangles that then cross are found exactly and their vertices go back, round by round,
    until no crossing is left or no more vertices go back (crossings already in *before*
    stay for the caller to handle).
    """
    pts = after.copy()
    back = np.zeros(len(pts), dtype=bool)
    for _ in range(rounds):
        i, j = self_intersecting_pairs(polydata_from_arrays(pts.astype(np.float32).astype(np.float64), tris))
        if len(i) == 0:
            break
        hit = np.zeros(len(pts), dtype=bool)
        hit[tris[np.concatenate([i, j])].ravel()] = True
        grown = grow_rings(tris, hit, 1) | back
        if grown.sum() == back.sum():
            break
        back = grown
        pts[back] = before[back]
    return pts


def _vertex_normals_of(pts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle surface."""
    n = len(pts)
    a, b, c = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
    fn = np.cross(b - a, c - a)
    normals = np.stack([np.bincount(tris.ravel(), weights=np.repeat(fn[:, k], 3), minlength=n)
                        for k in range(3)], axis=1)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def _thin_faces(poly: vtk.vtkPolyData, target_edge_mm: float, inside=None) -> np.ndarray:
    """Faces where the surface is thinner, or folds closer to itself, than about a target edge.

    A vertex is thin when the point 0.75 target edge along its inward normal is outside the
    surface (a thin sheet: a gyral blade of white matter) or the point as far along the
    outward normal is inside it (a narrow fold: a sulcus); coarse triangles there would cut
    through the other side. These faces start at half the edge length. *inside* maps points
    (n, 3) mm to booleans (the surface's implicit field,
    :func:`BrainMeshLib.surfaces.contouring.field_inside`); without it the exact signed
    distance to the surface decides.
    """
    pts, tris = polydata_arrays(poly)
    if len(tris) == 0:
        return np.zeros(0, dtype=bool)
    normals = _vertex_normals_of(pts, tris)
    h = 0.75 * float(target_edge_mm)
    if inside is not None:
        thin = ~inside(pts - h * normals) | inside(pts + h * normals)
        return thin[tris].any(axis=1)
    reference = meshlib_mesh(pts, tris)
    thin = np.zeros(len(pts), dtype=bool)
    for sign in (-1.0, 1.0):
        d = signed_distances(reference, pts + sign * h * normals, tris, limit_mm=2 * h)
        thin |= (d > 0) if sign < 0 else (d < 0)
    return thin[tris].any(axis=1)


def remesh_to_exact(surfaces: Dict[str, vtk.vtkPolyData], pairs: Sequence[Tuple[str, str]],
                    gap_mm: float, target_edge_mm: float, max_rounds: int = 8,
                    inside: Optional[Dict[str, object]] = None,
                    progress: Optional[Progress] = None):
    """Remesh clean surfaces into near-equilateral triangles and keep them clean.

    Each round remeshes every surface (:func:`_remesh`), then checks the set exactly
    (self-intersections, crossings, vertex-to-surface gaps). A surface with problems is first
    mended where they are when they are folds of its own (:func:`_mend_locally`, up to
    :data:`MAX_LOCAL_MENDS` times: the rest of it stays as it was; a gap or crossing with
    another surface is not mended so; each mend is wider and finer than the last); then the
    input faces within a target edge of each problem
    go one level finer for the next round: remeshed at half the edge length, then kept as
    they came. A changed triangle always has a vertex in a remeshed face, so every problem
    changes some level; after *max_rounds*, the surfaces still
    failing are given back as they came (clean input), and with them every surface that
    then fails against one of them (the inputs are clean together). *inside*: name -> the
    surface's implicit field as a points -> inside function
    (:func:`BrainMeshLib.surfaces.contouring.field_inside`), to find the thin parts faster
    (default: exact distances to the surface).

    Returns
    -------
    (surfaces, kept): name -> surface, and name -> fraction of its input faces kept as they
    came.
    """
    progress = progress or silent()
    arrays = {n: polydata_arrays(p) for n, p in surfaces.items()}
    inside = inside or {}
    faces = {n: len(t) for n, (_, t) in arrays.items()}
    prepared = map_items(lambda n: (
        cKDTree(arrays[n][0][arrays[n][1]].mean(axis=1)),
        _thin_faces(surfaces[n], target_edge_mm, inside.get(n)).astype(np.int8),
        meshlib_mesh(*arrays[n])), list(arrays), cost=faces.get)
    centroids = {n: prepared[n][0] for n in arrays}
    level = {n: prepared[n][1] for n in arrays}
    meshes = {n: prepared[n][2] for n in arrays}
    del prepared
    # where two surfaces are pressed together (a field gap apart) a coarse chord would cross
    # the gap: half the edge there from the start
    press_mm = gap_mm + 0.3 * target_edge_mm

    def pressed(xy):             # faces of x with a vertex within reach of y
        x, y = xy
        p, t = arrays[x]
        d = np.abs(signed_distances(meshes[y], p, t, limit_mm=2 * press_mm))
        return (d < press_mm)[t].any(axis=1)

    directed = [xy for a, b in pairs for xy in ((a, b), (b, a))]
    for (x, _), close in map_items(pressed, directed, cost=lambda xy: faces[xy[0]]).items():
        level[x][close] = np.maximum(level[x][close], 1)
    current: Dict[str, vtk.vtkPolyData] = {}
    dirty = set(arrays)
    mend: Dict[str, np.ndarray] = {}         # name -> problem points to mend locally
    mended = {n: 0 for n in arrays}          # local mends since the last whole remeshing
    seen: Dict[str, List[np.ndarray]] = {n: [] for n in arrays}    # problems since then
    wholes = {n: 0 for n in arrays}          # whole remeshings after the first
    spent: set = set()                       # out of rounds
    for _ in range(max_rounds * (1 + MAX_LOCAL_MENDS)):
        def remeshed(n):
            if n in mend:
                # each mend wider and finer than the last: a fold at a tight bend of the 1 mm
                # phantom's white matter came back twice at half the edge, not at a quarter
                return _mend_locally(*polydata_arrays(current[n]), mend[n], meshes[n],
                                     target_edge_mm / mended[n], rings=1 + 2 * mended[n])
            return _remesh(*arrays[n], level[n], target_edge_mm, reference=meshes[n],
                           centroids=centroids[n])

        work = [n for n in dirty if n in mend or not (level[n] == 2).all()]
        # in child processes: MeshLib holds the interpreter lock through a remeshing
        for n, (q, f) in map_items(remeshed, work, cost=lambda n: len(arrays[n][1]),
                                   processes=True).items():
            # float32-exact: the geometry checked is the one written
            current[n] = polydata_from_arrays(q.astype(np.float32).astype(np.float64), f)
            if mend.pop(n, None) is None:
                mended[n] = 0
                seen[n] = []
        for n in dirty - set(work):         # given back whole: its clean input
            current[n] = surfaces[n]
        # a surface given back whole is its clean input: no self-check, its pairs again
        between: set = set()
        problems = exact_problems(current, pairs, gap_mm, dirty,
                                  self_check={n for n in dirty if not (level[n] == 2).all()},
                                  between=between)
        dirty = set()
        for n, where in problems.items():
            if not where or (level[n] == 2).all():
                continue
            seen[n].extend(where)
            # folds of its own (not a gap or crossing with another surface, which the mend,
            # keeping the other surface, cannot widen) are mended where they are first
            if n not in between and mended[n] < MAX_LOCAL_MENDS:
                mend[n] = np.concatenate(where)
                mended[n] += 1
                dirty.add(n)
                continue
            if wholes[n] >= max_rounds - 1:     # out of rounds: given back below
                spent.add(n)
                continue
            wholes[n] += 1
            # finer near every problem since the surface was last remeshed whole
            reach = (target_edge_mm + gap_mm) * (1.0 + 0.5 * (wholes[n] - 1))   # wider when it persists
            near = centroids[n].query_ball_point(np.concatenate(seen[n]), reach)
            hit = np.unique(np.concatenate([np.asarray(v, dtype=np.int64) for v in near]))
            if len(hit) and not (level[n][hit] == 2).all():
                level[n][hit] = np.minimum(level[n][hit] + 1, 2)   # finer, then as it came
            else:                  # nothing left to change near the problem: give it back whole
                level[n][:] = 2
            dirty.add(n)
        if not dirty:
            break
        progress(min(max(wholes.values()) / max_rounds, 0.99), "; ".join(filter(None, (
            "mended where the problems are: " + ", ".join(sorted(mend)) if mend else "",
            "remeshed finer / kept: " + ", ".join(
                f"{n} {100 * (level[n] == 1).mean():.1f} / {100 * (level[n] == 2).mean():.1f} % of faces"
                for n in sorted(dirty - set(mend))) if dirty - set(mend) else ""))))
    back = set(dirty) | spent    # out of rounds: back to the clean input
    while back:
        for n in back:
            current[n] = surfaces[n]
            level[n][:] = 2
        more = set()
        for a, b in pairs:
            if (a in back) != (b in back) and pair_problems(current[a], current[b], gap_mm):
                more.add(b if a in back else a)
        back = more - {n for n in arrays if (level[n] == 2).all()}
    return current, {n: float((level[n] == 2).mean()) for n in arrays}
