"""One centerline network per vessel tree: pieces the centerline step lost are joined back.

VMTK traces each connected piece of the wall surface on its own, and a thin or pinched
part of a vessel can split the surface (or the traced paths) although the segmentation is
one tree. Here the pieces of one system are put together: the largest piece (by length) is
the tree; every other piece is joined to it along the shortest path through the vessel
mask (Dijkstra over the mask's voxels, 26-neighbours, each step weighted by its length over
the distance to the wall, so the path keeps to the middle of the vessel) from its nearest
point to the tree's, splitting the branches it meets there so that both ends are
junctions. A piece is left apart, with its reason, when the mask does not join it to the
tree (a separate vessel in the field of view) or the path would be longer than
``max_gap_mm``; a piece shorter than ``min_piece_mm`` (a speck the surface step left) is
dropped.

Pieces use the format of :func:`BrainMeshLib.vessels.centerlines.split_into_branches`:
(branches, radii, ends, node_points, node_radius), points in LPS mm of the mask's grid.
"""

from typing import Dict, List, Tuple

import numpy as np
import SimpleITK as sitk
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree


class _Net:
    """Nodes and branches of all pieces of one system, with global node ids."""

    def __init__(self, pieces):
        self.nodes: List[np.ndarray] = []
        self.node_r: List[float] = []
        self.br: List[Tuple[np.ndarray, np.ndarray, int, int]] = []
        for branches, radii, ends, node_pts, node_r in pieces:
            off = len(self.nodes)
            self.nodes.extend(np.asarray(p, float) for p in node_pts)
            self.node_r.extend(float(r) for r in node_r)
            for p, r, (s, e) in zip(branches, radii, ends):
                self.br.append((np.asarray(p, float).reshape(-1, 3), np.asarray(r, float), s + off, e + off))

    def components(self) -> List[List[int]]:
        """Branch indices per connected piece, longest first."""
        n = len(self.nodes)
        ends = np.array([(s, e) for _, _, s, e in self.br], dtype=np.int64).reshape(-1, 2)
        _, piece = connected_components(coo_matrix((np.ones(len(ends)), (ends[:, 0], ends[:, 1])), shape=(n, n)),
                                        directed=False)
        comps: Dict[int, List[int]] = {}
        for k, (_, _, s, _) in enumerate(self.br):
            comps.setdefault(int(piece[s]), []).append(k)
        return sorted(comps.values(), key=lambda c: -self.length(c))

    def polyline(self, k: int) -> np.ndarray:
        p, _, s, e = self.br[k]
        return np.vstack([self.nodes[s][None], p, self.nodes[e][None]])

    def length(self, comp) -> float:
        return float(sum(np.linalg.norm(np.diff(self.polyline(k), axis=0), axis=1).sum() for k in comp))

    def points_of(self, comp):
        """(points (n, 3), (branch, index) per point; index -1 / -2: the start / end node)."""
        pts, where = [], []
        for k in comp:
            p, _, s, e = self.br[k]
            pts.append(self.nodes[s][None])
            where.append((k, -1))
            for i in range(len(p)):
                pts.append(p[i][None])
                where.append((k, i))
            pts.append(self.nodes[e][None])
            where.append((k, -2))
        return np.vstack(pts), where

    def node_at(self, k: int, i: int) -> int:
        """A node at point i of branch k (-1 start, -2 end), splitting the branch when i is inside."""
        p, r, s, e = self.br[k]
        if i == -1:
            return s
        if i == -2:
            return e
        if len(p) <= 2 or i <= 0 or i >= len(p) - 1:
            return s if i <= len(p) // 2 else e
        n = len(self.nodes)
        self.nodes.append(p[i].copy())
        self.node_r.append(float(r[i]))
        self.br[k] = (p[:i], r[:i], s, n)
        self.br.append((p[i + 1:], r[i + 1:], n, e))
        return n

    def pieces(self):
        """Back to the pieces format: one piece holding everything."""
        used = sorted({n for _, _, s, e in self.br for n in (s, e)})
        new = {n: j for j, n in enumerate(used)}
        return [([b[0] for b in self.br], [b[1] for b in self.br], [(new[b[2]], new[b[3]]) for b in self.br],
                 np.array([self.nodes[n] for n in used]).reshape(-1, 3), np.array([self.node_r[n] for n in used]))]


def _voxel_graph(mask_arr: np.ndarray, spacing_zyx: np.ndarray, dist_mm: np.ndarray):
    """Sparse graph of the mask voxels (26-neighbours); weight = step length / distance to the wall."""
    idx = np.argwhere(mask_arr)
    lin = -np.ones(mask_arr.shape, np.int64)
    lin[tuple(idx.T)] = np.arange(len(idx))
    rows, cols, w = [], [], []
    shape = np.array(mask_arr.shape)
    floor = 0.5 * float(spacing_zyx.min())
    for dz in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                off = np.array([dz, dy, dx])
                if (dz, dy, dx) <= (0, 0, 0):
                    continue
                q = idx + off
                ok = np.all((q >= 0) & (q < shape), axis=1)
                a = np.flatnonzero(ok)
                b = lin[tuple(q[ok].T)]
                good = b >= 0
                a, b = a[good], b[good]
                step = float(np.linalg.norm(off * spacing_zyx))
                d = 0.5 * (dist_mm[tuple(idx[a].T)] + dist_mm[tuple(idx[b].T)])
                rows.append(a)
                cols.append(b)
                w.append(step / np.maximum(d, floor))
    rows, cols, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    g = coo_matrix((w, (rows, cols)), shape=(len(idx),) * 2).tocsr()
    return g, idx, lin


def join_pieces(pieces: list, mask: sitk.Image, max_gap_mm: float = 100.0,
                min_piece_mm: float = 2.0) -> Tuple[list, List[dict]]:
    """Join the centerline pieces of one vessel system into one network where the mask joins them.

    Parameters
    ----------
    pieces : list of (branches, radii, ends, node_points, node_radius)
        Output of :func:`BrainMeshLib.vessels.centerlines.extract_centerlines` (LPS mm).
    mask : sitk.Image
        The binary vessel mask of the system, on the grid the pieces were traced on.
    max_gap_mm : float
        Longest joining path (mm); a piece farther from the tree along the mask stays apart.
    min_piece_mm : float
        Pieces shorter than this (total centerline length, mm) are dropped.

    Returns
    -------
    (pieces, report)
        pieces: one piece with every joined branch, then the pieces left apart; report: one
        dict per piece other than the tree: ``action`` (joined, apart, dropped), ``reason``,
        ``length_mm``, ``branches``, ``gap_mm`` (the joining path) and ``where_lps_mm``.
    """
    net = _Net(pieces)
    report: List[dict] = []
    if len(net.br) == 0:
        return pieces, report
    comps = net.components()
    if len(comps) <= 1:
        return net.pieces(), report
    keep = [comps[0]]
    for c in comps[1:]:
        if net.length(c) < min_piece_mm:
            pts, _ = net.points_of(c)
            report.append({"action": "dropped", "reason": f"shorter than {min_piece_mm:g} mm", "length_mm": round(net.length(c), 2),
                           "branches": len(c), "where_lps_mm": [round(float(v), 2) for v in pts.mean(axis=0)]})
        else:
            keep.append(c)
    dropped = {k for c in comps for k in c} - {k for c in keep for k in c}
    if dropped:
        net.br = [b for k, b in enumerate(net.br) if k not in dropped]
        comps = net.components()
    else:
        comps = keep
    if len(comps) <= 1:
        return net.pieces(), report

    arr = sitk.GetArrayFromImage(mask) > 0
    spacing = np.array(mask.GetSpacing())[::-1]
    dist = ndimage.distance_transform_edt(arr, sampling=spacing)
    graph, vox, lin = _voxel_graph(arr, spacing, dist)
    if len(vox) == 0:
        return net.pieces(), report
    vox_lps = _index_to_lps(mask, vox)
    vtree = cKDTree(vox_lps)
    voxel_mm = float(spacing.max())

    def voxels_of(points):
        d, j = vtree.query(points)
        return np.unique(j[d <= 2.0 * voxel_mm])

    main = comps[0]
    rest = comps[1:]
    main_pts, main_where = net.points_of(main)
    src = voxels_of(main_pts)
    if len(src) == 0:
        return net.pieces(), report
    d_all, pred, _ = dijkstra(graph, directed=False, indices=src, return_predecessors=True, min_only=True)
    main_tree = cKDTree(main_pts)
    joined = []
    for c in rest:
        pts, where = net.points_of(c)
        length = net.length(c)
        info = {"length_mm": round(length, 2), "branches": len(c),
                "where_lps_mm": [round(float(v), 2) for v in pts.mean(axis=0)]}
        tv = voxels_of(pts)
        tv = tv[np.isfinite(d_all[tv])] if len(tv) else tv
        if len(tv) == 0:
            report.append({"action": "apart", "reason": "not joined to the tree by the vessel mask", **info})
            continue
        end = int(tv[np.argmin(d_all[tv])])
        path = [end]
        while pred[path[-1]] >= 0:
            path.append(int(pred[path[-1]]))
        path = path[::-1]                  # tree -> piece
        p_lps = vox_lps[path]
        a_i = int(main_tree.query(p_lps[0])[1])
        b_i = int(cKDTree(pts).query(p_lps[-1])[1])
        line = np.vstack([main_pts[a_i][None], p_lps, pts[b_i][None]])
        gap = float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
        info["gap_mm"] = round(gap, 2)
        if gap > max_gap_mm:
            report.append({"action": "apart", "reason": f"the mask joins it only over {gap:.0f} mm "
                                                        f"(more than {max_gap_mm:g} mm)", **info})
            continue
        joined.append((main_pts[a_i], pts[b_i], p_lps, dist[tuple(vox[path].T)]))
        report.append({"action": "joined", "reason": "joined along the vessel mask", **info})
    # splice: split the branches at the joining points (looked up again after every split)
    for pa, pb, p_lps, r in joined:
        a = net.node_at(*_locate(net, pa))
        b = net.node_at(*_locate(net, pb))
        if a == b:
            continue
        inner = p_lps[1:-1] if len(p_lps) > 2 else p_lps
        rr = np.maximum(r[1:-1] if len(p_lps) > 2 else r, 0.5 * voxel_mm)
        net.br.append((inner, rr, a, b))
    return net.pieces(), report


def _locate(net: _Net, point: np.ndarray) -> Tuple[int, int]:
    """(branch, point index) of the network point nearest to *point* (-1 / -2: a node)."""
    pts, where = net.points_of(range(len(net.br)))
    return where[int(np.argmin(np.linalg.norm(pts - point, axis=1)))]


def _index_to_lps(mask: sitk.Image, zyx: np.ndarray) -> np.ndarray:
    d = np.array(mask.GetDirection()).reshape(3, 3)
    return (zyx[:, ::-1] * np.array(mask.GetSpacing())) @ d.T + np.array(mask.GetOrigin())
