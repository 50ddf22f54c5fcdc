"""Checks that a set of compartment surfaces can be used without repair.

A surface a mesher (TetGen) or a simulation can take must be closed (no boundary edge),
manifold (no edge shared by more than two triangles), free of self-intersections and
outward-facing; nested surfaces must not cross each other and must keep a minimum gap.
Edges are counted with VTK's feature-edge filter; crossing triangles are found with
MeshLib's collision search over bounding-box trees (under a second on a whole-head surface,
where VTK's collision filter takes minutes); gaps are exact point-to-surface distances from VTK.
:func:`exact_problems` gathers the points of every problem of a set of surfaces for the
stages that mend them (remeshing, polish).

References
----------
MeshLib, the open-source mesh processing library (meshlib on PyPI). https://meshlib.io
Si H. TetGen, a Delaunay-based quality tetrahedral mesh generator. ACM TOMS 2015;41(2):11.
doi:10.1145/2629697
"""

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import vtk
from scipy.spatial import cKDTree

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.parallel import map_items
from BrainMeshLib.surfaces.arrays import polydata_arrays, signed_volume_mm3
from BrainMeshLib.surfaces.cache import cached, cached_meshlib_mesh, fingerprint
from BrainMeshLib.surfaces.distances import near_distances, near_vertices
from BrainMeshLib.surfaces.tree import MULTI_COMPONENT, SURFACE_TREE, surface_label_sets

VESSEL_SURFACES = ("arteries", "veins")
_SELF_CACHE: Dict[str, Tuple[np.ndarray, np.ndarray]] = {}
_PAIR_CACHE: dict = {}
# a face mask under this share of a surface is searched on a mesh of its own faces
SUB_MESH_SHARE = 0.5


def edge_counts(poly: vtk.vtkPolyData) -> Tuple[int, int]:
    """(boundary edges, non-manifold edges) of a surface, from vtkFeatureEdges."""
    out = []
    for boundary in (True, False):
        f = vtk.vtkFeatureEdges()
        f.SetInputData(poly)
        f.SetBoundaryEdges(boundary)
        f.SetNonManifoldEdges(not boundary)
        f.FeatureEdgesOff()
        f.ManifoldEdgesOff()
        f.ColoringOff()
        f.Update()
        out.append(int(f.GetOutput().GetNumberOfLines()))
    return out[0], out[1]


def component_count(poly: vtk.vtkPolyData) -> int:
    """Number of connected pieces of a surface."""
    f = vtk.vtkPolyDataConnectivityFilter()
    f.SetInputData(poly)
    f.SetExtractionModeToAllRegions()
    f.Update()
    return int(f.GetNumberOfExtractedRegions())


def _face_pairs(pairs) -> Tuple[np.ndarray, np.ndarray]:
    if len(pairs) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ij = np.array([(p.aFace.get(), p.bFace.get()) for p in pairs], dtype=np.int64)
    return ij[:, 0], ij[:, 1]


def self_intersecting_pairs(poly: vtk.vtkPolyData, region: Optional[np.ndarray] = None
                            ) -> Tuple[np.ndarray, np.ndarray]:
    """Indices (i, j) of the pairs of triangles of a surface that cross each other.

    Neighbours (a shared edge or vertex) do not count unless they fold onto each other; other
    triangles that merely touch (a vertex on another triangle: TetGen calls it a
    self-intersection) do. MeshLib's AABB-tree collision search on the float32 points (the
    stage rounds its points to float32, so the geometry checked is the geometry written). *region*: a face mask; only pairs of two faces
    in it are searched (a caller that changed a few vertices asks only around them).
    """
    pts, tris = polydata_arrays(poly)
    if len(tris) < 2 or (region is not None and not region.any()):
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    if region is not None and region.all():
        region = None
    # the same geometry is checked once
    key = _key(pts, tris) + (() if region is None else fingerprint(region))
    return cached(_SELF_CACHE, key, lambda: _self_colliding_in(pts, tris, region), 64)


def _sub_mesh(pts: np.ndarray, tris: np.ndarray, faces: np.ndarray):
    """The MeshLib mesh of the faces *faces* (indices) of a surface, its vertices renumbered;
    None when MeshLib did not keep one face per input face in order."""
    import meshlib.mrmeshnumpy as mn
    sub = tris[faces]
    used, renumbered = np.unique(sub, return_inverse=True)
    mesh = mn.meshFromFacesVerts(np.ascontiguousarray(renumbered.reshape(-1, 3), dtype=np.int32),
                                 np.ascontiguousarray(pts[used], dtype=np.float32))
    if mesh.topology.faceSize() != len(faces) or mesh.topology.numValidFaces() != len(faces):
        return None
    return mesh


def _region_mesh(pts: np.ndarray, tris: np.ndarray, region: Optional[np.ndarray]):
    """(MeshLib mesh, face mask of the region on it, face indices of the mesh in the surface)
    for a search of a face mask (None: the whole surface).

    A region under :data:`SUB_MESH_SHARE` of the surface with its ring of faces (the faces
    with a vertex in it) is made into a mesh of its own: the search and its tree span the
    region, not the whole surface (a settling round asks a few thousand faces of a million:
    14 ms against 0.5 s); every vertex of the region keeps its whole fan of faces, so MeshLib
    builds the same topology there (a mesh of scattered faces alone gets vertices split or
    faces dropped) and neighbours, which do not count, are the same. Otherwise (or when MeshLib
    did not keep the ring's faces as given) the whole surface's cached mesh and the mask.
    """
    if region is not None and region.mean() < SUB_MESH_SHARE:
        at_region = np.zeros(len(pts), dtype=bool)
        at_region[tris[region]] = True
        ring = np.flatnonzero(at_region[tris].any(axis=1))
        if len(ring) < SUB_MESH_SHARE * len(tris):
            mesh = _sub_mesh(pts, tris, ring)
            if mesh is not None:
                return mesh, region[ring], ring
    return cached_meshlib_mesh(pts, tris), region, None


def _self_colliding_in(pts: np.ndarray, tris: np.ndarray, region: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """:func:`_self_colliding` of a face mask, on :func:`_region_mesh`."""
    mesh, mask, faces = _region_mesh(pts, tris, region)
    i, j = _self_colliding(mesh, mask)
    return (i, j) if faces is None else (faces[i], faces[j])


def _colliding_in(pa, ta, region_a, pb, tb, region_b) -> Tuple[np.ndarray, np.ndarray]:
    """:func:`_colliding` of two face masks (None: the whole surface), on :func:`_region_mesh`."""
    (ma, ra, fa), (mb, rb, fb) = _region_mesh(pa, ta, region_a), _region_mesh(pb, tb, region_b)
    i, j = _colliding(ma, ra, mb, rb)
    return (i if fa is None else fa[i]), (j if fb is None else fb[j])


def _part(mesh, region: Optional[np.ndarray]):
    """(MeshLib mesh part, its face bit set): the whole mesh, or the faces of a face mask (the
    caller keeps the bit set alive while the part is used)."""
    import meshlib.mrmeshnumpy as mn
    import meshlib.mrmeshpy as mr
    if region is None:
        return mr.MeshPart(mesh), None
    bits = mn.faceBitSetFromBools(np.ascontiguousarray(region, dtype=bool))
    return mr.MeshPart(mesh, bits), bits


def _self_colliding(mesh, region) -> Tuple[np.ndarray, np.ndarray]:
    import meshlib.mrmeshpy as mr
    part, bits = _part(mesh, region)
    found = _face_pairs(mr.findSelfCollidingTriangles(part, touchIsIntersection=True))
    del bits
    return found


def _colliding(mesh_a, region_a, mesh_b, region_b) -> Tuple[np.ndarray, np.ndarray]:
    import meshlib.mrmeshpy as mr
    (part_a, bits_a), (part_b, bits_b) = _part(mesh_a, region_a), _part(mesh_b, region_b)
    found = _face_pairs(mr.findCollidingTriangles(part_a, part_b))
    del bits_a, bits_b
    return found


def self_intersections(poly: vtk.vtkPolyData) -> int:
    """Number of pairs of triangles of a surface that cross each other."""
    return int(len(self_intersecting_pairs(poly)[0]))


def _key(pts: np.ndarray, tris: np.ndarray) -> tuple:
    return fingerprint(pts, tris)


def intersecting_pairs(a: vtk.vtkPolyData, b: vtk.vtkPolyData, region_a: Optional[np.ndarray] = None,
                       region_b: Optional[np.ndarray] = None) -> Tuple[np.ndarray, np.ndarray]:
    """Indices (i in a, j in b) of the triangle pairs of two surfaces that cross each other.

    The surfaces stage, the checks of the written surfaces and the check before the
    tetrahedral mesh ask the same pairs of the same surfaces: answers are kept by geometry.
    *region_a*, *region_b*: face masks; only faces in them are searched.
    """
    pa, ta = polydata_arrays(a)
    pb, tb = polydata_arrays(b)
    empty = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    if len(ta) == 0 or len(tb) == 0:
        return empty
    regions = []
    for region in (region_a, region_b):
        if region is not None and not region.any():
            return empty
        regions.append(None if region is None or region.all() else region)
    key = ("cross", _key(pa, ta), _key(pb, tb)) + tuple(() if r is None else fingerprint(r) for r in regions)
    return cached(_PAIR_CACHE, key, lambda: _colliding_in(pa, ta, regions[0], pb, tb, regions[1]), 256)


def surface_intersections(a: vtk.vtkPolyData, b: vtk.vtkPolyData) -> int:
    """Number of pairs of triangles, one of each surface, that cross each other."""
    return int(len(intersecting_pairs(a, b)[0]))


def min_distance_mm(a: vtk.vtkPolyData, b: vtk.vtkPolyData) -> float:
    """Smallest vertex-to-surface distance between two surfaces, both ways (mm)."""
    pa, ta = polydata_arrays(a)
    pb, tb = polydata_arrays(b)

    def smallest():
        dv, _ = cKDTree(pb).query(pa, k=1)
        best = float(dv.min())            # upper bound: nearest pair of vertices
        for pts, other in ((pa, b), (pb, a)):
            _, d, _ = near_distances(pts, other, best + 1e-9)
            if len(d):
                best = min(best, float(np.abs(d).min()))
        return best
    return cached(_PAIR_CACHE, ("distance", _key(pa, ta), _key(pb, tb)), smallest, 256)


def structural_pairs(tree: dict) -> List[Tuple[str, str, str]]:
    """(outer, inner, "nested") for every surface and its parent, (a, b, "siblings") for
    surfaces that share a parent.

    These pairs suffice: in a chain A > B > C of nested, disjoint surfaces any segment from A
    to C crosses B, so dist(A, C) >= dist(A, B) + dist(B, C) and A, C cannot meet.
    """
    pairs = [(v["parent"], name, "nested") for name, v in tree.items() if v["parent"]]
    names = list(tree)
    for k, a in enumerate(names):
        for b in names[k + 1:]:
            if tree[a]["parent"] is not None and tree[a]["parent"] == tree[b]["parent"]:
                pairs.append((a, b, "siblings"))
    return pairs


def fraction_inside(inner: vtk.vtkPolyData, outer: vtk.vtkPolyData, n_samples: int = 500) -> float:
    """Fraction of (up to n_samples evenly picked) vertices of *inner* enclosed by *outer*."""
    pts, _ = polydata_arrays(inner)
    step = max(len(pts) // n_samples, 1)
    imp = vtk.vtkImplicitPolyDataDistance()
    imp.SetInput(outer)
    sample = pts[::step]
    return float(np.mean([imp.EvaluateFunction(p) < 0 for p in sample]))


def surface_report(poly: vtk.vtkPolyData) -> dict:
    """Closedness, manifoldness, self-intersections, orientation, components of one surface."""
    boundary, nonmanifold = edge_counts(poly)
    return {
        "points": int(poly.GetNumberOfPoints()),
        "triangles": int(poly.GetNumberOfPolys()),
        "boundary_edges": boundary,
        "nonmanifold_edges": nonmanifold,
        "self_intersections": self_intersections(poly),
        "components": component_count(poly),
        "enclosed_volume_mm3": signed_volume_mm3(poly),
    }


def check_surfaces(surfaces: Dict[str, vtk.vtkPolyData], gap_mm: float = 0.2) -> dict:
    """Check every surface and every pair of compartment surfaces.

    Parameters
    ----------
    surfaces : name -> closed surface (as from :func:`BrainMeshLib.surfaces.extraction.extract_surfaces`).
    gap_mm : minimum distance required between two compartment surfaces (mm).

    Returns
    -------
    dict with
      ``surfaces``: name -> :func:`surface_report` plus ``ok`` and ``problems`` (list of text);
      ``pairs``: list of {"a", "b", "relation", "intersections", "min_distance_mm", "inside",
      "ok"} over each surface and its parent and over siblings (:func:`structural_pairs`; the
      other pairs follow); vessels cross compartments by anatomy and are checked alone;
      ``ok``: all of the above hold; ``problems``: every failure as one line of text.
    """
    compartment_names = {name for name, _, _ in SURFACE_TREE}
    report = {"surfaces": {}, "pairs": [], "problems": [], "gap_mm": gap_mm}
    for name, poly in surfaces.items():
        r = surface_report(poly)
        problems = []
        if r["boundary_edges"]:
            problems.append(f"{name}: {r['boundary_edges']} boundary edges (not closed)")
        if r["nonmanifold_edges"]:
            problems.append(f"{name}: {r['nonmanifold_edges']} non-manifold edges")
        if r["self_intersections"]:
            problems.append(f"{name}: {r['self_intersections']} self-intersecting triangle pairs")
        if r["enclosed_volume_mm3"] <= 0:
            problems.append(f"{name}: normals face inward")
        if r["components"] > 1 and name not in MULTI_COMPONENT and name in compartment_names:
            # cavities (deep grey nuclei inside white matter) are extra components; say so
            r["note"] = f"{r['components']} components"
        r["problems"] = problems
        r["ok"] = not problems
        report["surfaces"][name] = r
        report["problems"].extend(problems)
    names = [n for n in surfaces if n in compartment_names]
    tree = surface_label_sets([L.BY_NAME[n].value for n in names])
    for a, b, relation in structural_pairs(tree):
        n = surface_intersections(surfaces[a], surfaces[b])
        d = min_distance_mm(surfaces[a], surfaces[b])
        inside = True
        if relation == "nested":
            inside = fraction_inside(surfaces[b], surfaces[a]) == 1.0
        ok = n == 0 and d >= gap_mm * (1 - 1e-6) and inside
        report["pairs"].append({"a": a, "b": b, "relation": relation, "intersections": n,
                                "min_distance_mm": d, "inside": inside, "ok": ok})
        if n:
            report["problems"].append(f"{a} and {b}: {n} intersecting triangle pairs")
        if d < gap_mm * (1 - 1e-6):
            report["problems"].append(f"{a} and {b}: {d:.3f} mm apart, less than the "
                                      f"{gap_mm:g} mm gap")
        if not inside:
            report["problems"].append(f"{b} is not inside {a}")
    report["ok"] = not report["problems"]
    return report


def check_cost(faces: Dict[str, int]):
    """The cost of an exact-check item for :func:`map_items`: the faces of a surface (its
    self-check) or of both surfaces of a pair."""
    return lambda item: sum(faces[n] for n in item) if isinstance(item, tuple) else faces[item]



def pair_problems(pa: vtk.vtkPolyData, pb: vtk.vtkPolyData, gap_mm: float) -> List[np.ndarray]:
    """Points where two surfaces cross or come closer than *gap_mm* (empty: the pair is clean)."""
    where = []
    i, j = intersecting_pairs(pa, pb)
    if len(i):
        xa, ta = polydata_arrays(pa)
        xb, tb = polydata_arrays(pb)
        where.append(np.concatenate([xa[ta[i]].reshape(-1, 3), xb[tb[j]].reshape(-1, 3)]))
    for x, y in ((pa, pb), (pb, pa)):
        px, _ = polydata_arrays(x)
        idx = near_vertices(x, y, gap_mm * (1 + 1e-3))   # float32 search: a margin
        if len(idx):
            where.append(px[idx])
    return where



def exact_problems(current: Dict[str, vtk.vtkPolyData], pairs: Sequence[Tuple[str, str]],
                   gap_mm: float, changed, self_check=None,
                   between: Optional[set] = None) -> Dict[str, List[np.ndarray]]:
    """Points (mm) of every problem the exact checks find, per surface: the triangles that
    cross in each *changed* surface (or each of *self_check*, when given), and, for every pair
    with a changed member, the triangles that cross the other surface and the vertices closer
    to it than *gap_mm* (a pair's points go to both). Surfaces not changed since they passed
    are not checked again, nor pairs of two of them. *between*: a set that receives the names
    of the surfaces with a problem with another surface."""
    problems: Dict[str, List[np.ndarray]] = {n: [] for n in current}
    checked = [n for n in current if n in (changed if self_check is None else self_check)]
    asked = [pair for pair in pairs if pair[0] in changed or pair[1] in changed]

    def check(item):
        if isinstance(item, tuple):
            return pair_problems(current[item[0]], current[item[1]], gap_mm)
        i, j = self_intersecting_pairs(current[item])
        if not len(i):
            return []
        p, t = polydata_arrays(current[item])
        return [p[t[np.concatenate([i, j])].ravel()]]

    found = map_items(check, checked + asked,
                      cost=check_cost({n: current[n].GetNumberOfPolys() for n in current}))
    for n in checked:
        problems[n].extend(found[n])
    for a, b in asked:
        where = found[(a, b)]
        problems[a].extend(where)
        problems[b].extend(where)
        if where and between is not None:
            between.update((a, b))
    return problems
