"""Quality of hexahedral meshes: scaled Jacobian, skew and volume per cell (VTK's vtkMeshQuality).

The scaled Jacobian of a hexahedron is the smallest, over its eight corners, of the
determinant of the three unit edge vectors at the corner: 1 for a cube, 0 for a degenerate
corner, negative for an inverted (tangled) cell; solvers need it positive, and above about
0.2 for accuracy. The skew (0 for a cube, up to 1) measures how far the cell's principal
axes are from orthogonal. Both follow the Verdict library (Stimpson et al. 2007) that VTK
implements.

References
----------
Stimpson CJ, Ernst CD, Knupp P, Pebay PP, Thompson D. The Verdict geometric quality library.
Sandia report SAND2007-1751, 2007. doi:10.2172/901967
"""

from typing import Dict, List, Optional, Sequence

import numpy as np
import vtk
from vtk.util import numpy_support

from BrainMeshLib.core.atomic import write_text

#: a hexahedron is acceptable above this scaled Jacobian
MIN_SCALED_JACOBIAN = 0.2
#: and below this skew
MAX_SKEW = 0.5


_CORNER_EDGES = np.array([[1, 3, 4], [2, 0, 5], [3, 1, 6], [0, 2, 7], [7, 5, 0], [4, 6, 1], [5, 7, 2], [6, 4, 3]])


def corner_scaled_jacobian(points: np.ndarray, hexes: np.ndarray) -> np.ndarray:
    """Smallest corner scaled Jacobian of each hexahedron (VTK node order), vectorized numpy.

    For quick accept/reject decisions while meshing; the reported quality comes from
    :func:`scaled_jacobian` (Verdict, which also checks the cell centre).
    """
    p = points[hexes]                                            # (H, 8, 3)
    e = p[:, _CORNER_EDGES, :] - p[:, :, None, :]                # (H, 8, 3, 3)
    det = np.einsum("hci,hci->hc", np.cross(e[:, :, 0], e[:, :, 1]), e[:, :, 2])
    norm = np.prod(np.linalg.norm(e, axis=3), axis=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        sj = np.where(norm > 0, det / norm, -1.0)
    return sj.min(axis=1)


def _corner_terms(points: np.ndarray, hexes: np.ndarray):
    p = points[hexes]                                            # (H, 8, 3)
    e = p[:, _CORNER_EDGES, :] - p[:, :, None, :]                # (H, 8, 3, 3)
    c23 = np.cross(e[:, :, 1], e[:, :, 2])
    c31 = np.cross(e[:, :, 2], e[:, :, 0])
    c12 = np.cross(e[:, :, 0], e[:, :, 1])
    det = np.einsum("hci,hci->hc", e[:, :, 0], c23)
    n2 = np.maximum(np.einsum("hcki,hcki->hck", e, e), 1e-30)
    norm = np.sqrt(np.prod(n2, axis=2))
    sj = det / norm
    # d sj / d e_k = (e_(k+1) x e_(k+2)) / |e1||e2||e3| - sj e_k / |e_k|^2
    grad_e = np.stack([c23, c31, c12], axis=2) / norm[..., None, None] - sj[..., None, None] * e / n2[..., None]
    return sj, grad_e


def improve_hex_quality(points: np.ndarray, hexes: np.ndarray, fixed: np.ndarray, length_mm: float,
                        target: float = 0.35, accept: float = 0.3, anchor_weight: float = 1e-3,
                        max_iterations: int = 200) -> np.ndarray:
    """Move the free nodes of a hexahedral block so its worst corners get a scaled Jacobian above *target*.

    Minimizes sum over hexahedron corners of max(0, target - sj)^2 (the corner scaled
    Jacobians, analytic gradient) plus ``anchor_weight`` times the squared displacement of
    each node in units of *length_mm* (so the block keeps its shape), by L-BFGS; the
    Jacobian-based optimization of Knupp 2000. Nodes flagged *fixed* (shared with
    neighbouring blocks) do not move, so conformity is kept.

    Parameters
    ----------
    points : ndarray (P, 3)
        Node coordinates (mm).
    hexes : ndarray (H, 8)
        Positively oriented hexahedra (VTK node order).
    fixed : ndarray (P,) of bool
        Nodes that must not move.
    length_mm : float
        Length scale of the block (e.g. its radius) for the anchoring term.
    target, accept : float
        Corners below *target* are penalized; the iteration stops once every corner is above
        *accept* (or when the block is still tangled after a fifth of *max_iterations*).

    Returns
    -------
    ndarray (P, 3)
        The improved coordinates (the input when nothing could be improved).

    References
    ----------
    Knupp PM. Achieving finite element mesh quality via optimization of the Jacobian matrix
    norm and associated quantities. Part II. Int J Numer Methods Eng 2000, 48(8):1165-1185.
    doi:10.1002/1097-0207(20000730)48:8<1165::AID-NME940>3.0.CO;2-Y
    """
    from scipy.optimize import minimize
    # only the neighbourhood (two layers of cells) of the cells below the target moves
    movable = ~np.asarray(fixed, bool)
    near = np.zeros(len(points), bool)
    near[hexes[corner_scaled_jacobian(points, hexes) < target]] = True
    for _ in range(2):
        near[hexes[np.any(near[hexes], axis=1)]] = True
    free = np.flatnonzero(near & movable)
    if len(free) == 0:
        return points
    is_free = np.zeros(len(points), bool)
    is_free[free] = True
    hexes = hexes[np.any(is_free[hexes], axis=1)]
    x0 = points.copy()
    scale = float(length_mm) ** 2
    nbr_ids = hexes[:, _CORNER_EDGES].reshape(-1)                # (H * 8 * 3,) edge ends
    own_ids = np.repeat(hexes, 3, axis=1).reshape(-1)            # the corner of each edge

    def fun(xf):
        x = x0.copy()
        x[free] = xf.reshape(-1, 3)
        sj, ge = _corner_terms(x, hexes)
        viol = np.maximum(0.0, target - sj)
        f = float(np.sum(viol ** 2))
        dphi = -2.0 * viol                                        # d f / d sj per corner
        g_e = dphi[..., None, None] * ge                          # (H, 8, 3 edges, 3)
        g_e = g_e.reshape(-1, 3)
        grad = np.stack([np.bincount(nbr_ids, g_e[:, i], len(x)) - np.bincount(own_ids, g_e[:, i], len(x))
                         for i in range(3)], axis=1)
        d = x[free] - x0[free]
        f += anchor_weight * float(np.sum(d * d)) / scale
        return f, (grad[free] + 2 * anchor_weight * d / scale).ravel()

    best = {"x": x0[free].ravel(), "q": corner_scaled_jacobian(x0, hexes).min(), "it": 0}

    def stop_when_good(intermediate_result):
        x = x0.copy()
        x[free] = intermediate_result.x.reshape(-1, 3)
        q = corner_scaled_jacobian(x, hexes).min()
        best["it"] += 1
        if q > best["q"]:
            best.update(x=intermediate_result.x.copy(), q=q)
        # good enough; or still tangled after a fifth of the iterations: give up
        if q >= accept or (best["it"] > max_iterations // 5 and best["q"] <= 0.0):
            raise StopIteration

    minimize(fun, x0[free].ravel(), jac=True, method="L-BFGS-B", callback=stop_when_good,
             options={"maxiter": max_iterations, "gtol": 1e-12, "ftol": 1e-15})
    x = x0.copy()
    x[free] = best["x"].reshape(-1, 3)
    if corner_scaled_jacobian(x, hexes).min() > corner_scaled_jacobian(x0, hexes).min():
        return x
    return x0


def _measure(grid, setter: str) -> np.ndarray:
    q = vtk.vtkMeshQuality()
    q.SetInputData(grid)
    getattr(q, setter)()
    q.Update()
    arr = q.GetOutput().GetCellData().GetArray("Quality")
    return numpy_support.vtk_to_numpy(arr).astype(float).copy()


def scaled_jacobian(grid) -> np.ndarray:
    """Scaled Jacobian of every cell of an all-hexahedral vtkUnstructuredGrid."""
    return _measure(grid, "SetHexQualityMeasureToScaledJacobian")


def skew(grid) -> np.ndarray:
    """Verdict hex skew of every cell (0 best, 1 worst)."""
    return _measure(grid, "SetHexQualityMeasureToSkew")


def hex_volumes(grid) -> np.ndarray:
    """Volume of every cell in mm^3 (vtkCellSizeFilter, exact for trilinear hexahedra)."""
    f = vtk.vtkCellSizeFilter()
    f.SetInputData(grid)
    f.ComputeVolumeOn()
    f.ComputeAreaOff()
    f.ComputeLengthOff()
    f.ComputeVertexCountOff()
    f.Update()
    return numpy_support.vtk_to_numpy(f.GetOutput().GetCellData().GetArray("Volume")).astype(float).copy()


def quality_rows(grid, mesh: str = "hexmesh", extra: Optional[Sequence[Dict]] = None) -> List[Dict]:
    """Rows of hex_quality.tsv: scaled Jacobian and skew, for the whole mesh and per region."""
    sj, sk = scaled_jacobian(grid), skew(grid)
    region_arr = grid.GetCellData().GetArray("region")
    region = numpy_support.vtk_to_numpy(region_arr) if region_arr is not None else np.ones(len(sj), int)
    rows = []
    for name, mask in (("", np.ones(len(sj), bool)), ("_lumen", region == 1), ("_wall", region == 2)):
        if not mask.any():
            continue
        rows.append({"mesh": mesh + name, "measure": "scaled_jacobian", "min": sj[mask].min(),
                     "mean": sj[mask].mean(), "max": sj[mask].max(),
                     "fraction_ok": float(np.mean(sj[mask] > MIN_SCALED_JACOBIAN))})
        rows.append({"mesh": mesh + name, "measure": "skew", "min": sk[mask].min(), "mean": sk[mask].mean(),
                     "max": sk[mask].max(), "fraction_ok": float(np.mean(sk[mask] < MAX_SKEW))})
    rows.extend(extra or [])
    return rows


def quality_table(rows: Sequence[Dict]) -> str:
    """hex_quality.tsv text: mesh measure min mean max fraction_ok."""
    out = ["mesh\tmeasure\tmin\tmean\tmax\tfraction_ok"]
    for r in rows:
        out.append(f"{r['mesh']}\t{r['measure']}\t{r['min']:.6g}\t{r['mean']:.6g}\t{r['max']:.6g}\t"
                   f"{r['fraction_ok']:.6g}")
    return "\n".join(out) + "\n"


def write_hex_quality_tsv(rows: Sequence[Dict], path) -> None:
    """Write hex_quality.tsv atomically."""
    write_text(path, quality_table(rows))
