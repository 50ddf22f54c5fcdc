"""Quality of a tetrahedral mesh: the figures a finite-element user checks before solving.

Radius-edge ratio (circumradius over shortest edge; TetGen's own quality bound, about 0.61
for the regular tetrahedron) and minimum dihedral angle (VTK's mesh-quality filter; 70.5
degrees for the regular tetrahedron) per tetrahedron, with the fraction that meets the
bounds; the volume of each label against the label map; and, for surfaces, the checks of
:mod:`BrainMeshLib.surfaces.checks`. Rows follow docs/DESIGN.md: ``mesh measure min mean max
fraction_ok``.

References
----------
Shewchuk JR. What is a good linear finite element? Interpolation, conditioning, anisotropy,
and quality measures. 2002. https://people.eecs.berkeley.edu/~jrs/papers/elemj.pdf
Si H. TetGen. ACM TOMS 2015;41(2):11. doi:10.1145/2629697
"""

from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import SimpleITK as sitk
import vtk
from scipy.spatial import cKDTree
from vtk.util import numpy_support as nps

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.surfaces.arrays import polydata_arrays
from BrainMeshLib.surfaces.fields import tissue_map
from BrainMeshLib.volume_mesh.grids import grid_arrays, tet_grid, tet_volumes

RADIUS_EDGE_MAX = 2.0
MIN_DIHEDRAL_DEG = 10.0
REQUIRED_FRACTION = 0.999
VOLUME_TOLERANCE = 0.03
COLUMNS = ("mesh", "measure", "min", "mean", "max", "fraction_ok")


def radius_edge_ratios(nodes: np.ndarray, elems: np.ndarray) -> np.ndarray:
    """Circumradius / shortest edge of each tetrahedron (dimensionless)."""
    a, b, c, d = (nodes[elems[:, k]] for k in range(4))
    u, v, w = b - a, c - a, d - a
    det = np.einsum("ij,ij->i", u, np.cross(v, w))
    num = (np.einsum("ij,ij->i", u, u)[:, None] * np.cross(v, w)
           + np.einsum("ij,ij->i", v, v)[:, None] * np.cross(w, u)
           + np.einsum("ij,ij->i", w, w)[:, None] * np.cross(u, v))
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = np.linalg.norm(num, axis=1) / np.abs(2 * det)
    edges = np.stack([np.linalg.norm(x, axis=1) for x in (u, v, w, c - b, d - b, d - c)], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = radius / edges.min(axis=1)
    return np.where(np.isfinite(out), out, np.inf)


def min_dihedral_angles_deg(grid: vtk.vtkUnstructuredGrid) -> np.ndarray:
    """Smallest dihedral angle of each tetrahedron (degrees), from vtkMeshQuality."""
    q = vtk.vtkMeshQuality()
    q.SetInputData(grid)
    q.SetTetQualityMeasureToMinAngle()
    q.Update()
    return nps.vtk_to_numpy(q.GetOutput().GetCellData().GetArray("Quality")).astype(np.float64)


def triangle_radius_edge_ratios(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Circumradius / shortest edge of each triangle (dimensionless; 1/(2 sin A) for its
    smallest angle A, 0.577 for the equilateral triangle)."""
    a, b, c = (points[triangles[:, k]] for k in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (b - c, c - a, a - b))
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)        # twice the area
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (la * lb * lc / (2 * area2)) / np.minimum(np.minimum(la, lb), lc)
    return np.where(np.isfinite(out), out, np.inf)


def bad_tetrahedra_causes(nodes: np.ndarray, elems: np.ndarray, surfaces,
                          radius_edge: float = RADIUS_EDGE_MAX,
                          min_dihedral_deg: float = MIN_DIHEDRAL_DEG) -> Dict[str, np.ndarray]:
    """Why each tetrahedron off the quality bounds is bad: the surface or the mesher.

    A tetrahedron's circumsphere contains the circumcircle of each of its faces and its
    shortest edge is at most the shortest edge of that face, so a tetrahedron on a surface
    triangle whose radius-edge ratio exceeds *radius_edge* (smallest angle under 14.5 deg
    for the bound 2) misses the bound whatever the mesher does: ``surface_triangle``.
    ``surface_edge``: the others whose shortest edge is an edge of a surface triangle (the
    surface sets that length; the mesher would need interior nodes as close, which a thin
    layer between two surfaces has no room for). ``interior``: the rest (node placement,
    size transition, slivers), the mesher's own share.

    Parameters
    ----------
    nodes : (n, 3) node coordinates (mm); elems : (m, 4) tetrahedra.
    surfaces : name -> vtkPolyData of the surfaces the mesh conforms to (their vertices
        are mesh nodes).
    radius_edge, min_dihedral_deg : the bounds (dimensionless, degrees).

    Returns
    -------
    dict of boolean masks over the tetrahedra: ``bad``, ``surface_triangle``,
    ``surface_edge``, ``interior`` (the last three split ``bad``).
    """
    rer = radius_edge_ratios(nodes, elems)
    dih = min_dihedral_angles_deg(tet_grid(nodes, elems, np.zeros(len(elems), np.uint8)))
    bad = ~((rer <= radius_edge) & (dih >= min_dihedral_deg))
    n = len(nodes)
    tree = cKDTree(nodes)
    forced_faces, edges = [], []
    for poly in surfaces.values():
        pts, tris = polydata_arrays(poly)
        if len(tris) == 0:
            continue
        dist, idx = tree.query(pts, k=1)
        keep = np.all(dist[tris] < 1e-6, axis=1)        # triangles that are mesh faces
        t = np.sort(idx[tris[keep]], axis=1)
        forced_faces.append(t[triangle_radius_edge_ratios(pts, tris[keep]) > radius_edge])
        edges.append(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [0, 2]]]))
    forced_faces = np.concatenate(forced_faces) if forced_faces else np.zeros((0, 3), np.int64)
    edges = np.concatenate(edges) if edges else np.zeros((0, 2), np.int64)
    be = np.asarray(elems)[bad]
    faces = np.sort(np.concatenate([be[:, [1, 2, 3]], be[:, [0, 2, 3]], be[:, [0, 1, 3]], be[:, [0, 1, 2]]]), axis=1)
    fkey = (faces[:, 0] * n + faces[:, 1]) * n + faces[:, 2]
    forced_key = (forced_faces[:, 0] * n + forced_faces[:, 1]) * n + forced_faces[:, 2]
    on_forced = np.isin(fkey, forced_key).reshape(4, -1).any(axis=0)
    pairs = np.array([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)])
    ends = np.sort(be[:, pairs], axis=2)                                   # (m, 6, 2)
    length = np.linalg.norm(nodes[ends[:, :, 0]] - nodes[ends[:, :, 1]], axis=2)
    short = ends[np.arange(len(be)), length.argmin(axis=1)]
    on_edge = np.isin(short[:, 0] * n + short[:, 1], edges[:, 0] * n + edges[:, 1])
    out = {"bad": bad}
    for key, sel in (("surface_triangle", on_forced), ("surface_edge", ~on_forced & on_edge),
                     ("interior", ~on_forced & ~on_edge)):
        mask = np.zeros(len(elems), dtype=bool)
        mask[np.nonzero(bad)[0][sel]] = True
        out[key] = mask
    return out


def _row(mesh, measure, values, ok) -> dict:
    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values)]
    return {"mesh": mesh, "measure": measure,
            "min": float(finite.min()) if len(finite) else float("nan"),
            "mean": float(finite.mean()) if len(finite) else float("nan"),
            "max": float(values.max()) if len(values) else float("nan"),
            "fraction_ok": float(np.mean(ok)) if len(values) else float("nan")}


def mesh_quality(grid: vtk.vtkUnstructuredGrid, labels: Optional[sitk.Image] = None,
                 mesh: str = "head_mesh") -> List[dict]:
    """Rows for mesh_quality.tsv (docs/DESIGN.md columns: mesh measure min mean max fraction_ok).

    Parameters
    ----------
    grid : tetrahedral mesh with cell data "label".
    labels : label map; when given, one row per label compares its mesh volume with the
        label-map volume (vessels count as the tissue around them); ``fraction_ok`` is 1
        when the relative error is within 3 %.
    mesh : name in the ``mesh`` column.

    Returns
    -------
    list of dicts: radius_edge_ratio (ok: <= 2), min_dihedral_deg (ok: >= 10),
    both_bounds, volume_mm3 (ok: positive), tetrahedra, and volume_error_<label> rows.
    """
    nodes, elems, lab = grid_arrays(grid)
    rer = radius_edge_ratios(nodes, elems)
    dih = min_dihedral_angles_deg(grid)
    vol = tet_volumes(nodes, elems)
    ok_rer, ok_dih = rer <= RADIUS_EDGE_MAX, dih >= MIN_DIHEDRAL_DEG
    rows = [
        _row(mesh, "radius_edge_ratio", rer, ok_rer),
        _row(mesh, "min_dihedral_deg", dih, ok_dih),
        _row(mesh, "both_bounds", (ok_rer & ok_dih).astype(float), ok_rer & ok_dih),
        _row(mesh, "volume_mm3", np.abs(vol), vol > 0),
        {"mesh": mesh, "measure": "tetrahedra", "min": float(len(elems)), "mean": float(len(elems)),
         "max": float(len(elems)), "fraction_ok": 1.0},
    ]
    if labels is not None:
        arr = sitk.GetArrayViewFromImage(labels)
        tissue = tissue_map(np.asarray(arr), np.asarray(labels.GetSpacing())[::-1])
        voxel = float(np.prod(labels.GetSpacing()))
        counts = np.bincount(tissue.ravel().astype(np.int64), minlength=11)
        absvol = np.abs(vol)
        for value in np.unique(lab):
            if value == 0 or counts[value] == 0:
                continue
            ref = counts[value] * voxel
            err = float(absvol[lab == value].sum() / ref - 1.0)
            rows.append({"mesh": mesh, "measure": f"volume_error_{L.BY_VALUE[int(value)].name}",
                         "min": err, "mean": err, "max": err,
                         "fraction_ok": float(abs(err) <= VOLUME_TOLERANCE)})
    return rows


def surface_quality(check_report: dict) -> List[dict]:
    """Rows for mesh_quality.tsv from :func:`surface_checks.check_surfaces` (one per check)."""
    rows = []
    for name, r in check_report["surfaces"].items():
        for measure in ("boundary_edges", "nonmanifold_edges", "self_intersections"):
            v = float(r[measure])
            rows.append({"mesh": name, "measure": measure, "min": v, "mean": v, "max": v,
                         "fraction_ok": float(v == 0)})
        rows.append({"mesh": name, "measure": "triangles", "min": float(r["triangles"]),
                     "mean": float(r["triangles"]), "max": float(r["triangles"]), "fraction_ok": 1.0})
    for p in check_report["pairs"]:
        mesh = f"{p['a']}|{p['b']}"
        n = float(p["intersections"])
        rows.append({"mesh": mesh, "measure": "intersections", "min": n, "mean": n, "max": n,
                     "fraction_ok": float(n == 0)})
        d = float(p["min_distance_mm"])
        rows.append({"mesh": mesh, "measure": "min_gap_mm", "min": d, "mean": d, "max": d,
                     "fraction_ok": float(d >= check_report["gap_mm"] * (1 - 1e-6))})
    return rows


def write_quality_tsv(rows: List[dict], path) -> Path:
    """Write mesh_quality.tsv (tab-separated, header row, docs/DESIGN.md columns) atomically."""
    lines = ["\t".join(COLUMNS)]
    for r in rows:
        lines.append("\t".join([str(r["mesh"]), str(r["measure"])]
                               + [f"{float(r[c]):.6g}" for c in ("min", "mean", "max", "fraction_ok")]))
    return write_text(path, "\n".join(lines) + "\n")
