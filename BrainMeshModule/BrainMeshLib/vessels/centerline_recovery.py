"""Recover the vessel parts that no VMTK centerline reaches, from the mask's skeleton.

VMTK traces paths from one source to each skeleton end point. A branch is missed when it
has no end point (the middle edge of a loop: tracing to ends never walks a loop), when
VMTK cannot trace it ("target not reached" on a Voronoi diagram with holes), or when its
whole surface piece failed. The check is geometric: a skeleton voxel of the mask is covered
when it lies inside the maximal inscribed sphere (radius plus one voxel) of some centerline
point. Uncovered skeleton voxels form components; one longer than a few millimetres is a
missed branch. It gets a centerline along the skeleton (shortest Euclidean path in mm on
the 26-connected skeleton graph, radii from the Euclidean distance map to half a voxel,
lightly smoothed), running
from where it touches the covered tree (or from its far end) to its tip, or between the two
places where it touches the tree (a loop's missing edge). Each such end is joined to the
nearest existing centerline point, which becomes a node (the branch there is split), so the
graph stays connected and every cell still runs node to node.

References
----------
Lee TC, Kashyap RL, Chu CN. Building skeleton models via 3-D medial surface/axis thinning
algorithms. CVGIP Graph Models Image Process 1994;56(6):462-478. doi:10.1006/cgip.1994.1042
Antiga L, Piccinelli M, Botti L, Ene-Iordache B, Remuzzi A, Steinman DA. An image-based
modeling framework for patient-specific computational hemodynamics. Med Biol Eng Comput
2008;46(11):1097-1112. doi:10.1007/s11517-008-0420-1
"""

from typing import List, Tuple

import numpy as np
import SimpleITK as sitk
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) != (0, 0, 0)])


def _index_to_lps(mask: sitk.Image, zyx: np.ndarray) -> np.ndarray:
    """LPS mm of voxel indices given as (n, 3) z, y, x."""
    d = np.array(mask.GetDirection()).reshape(3, 3) @ np.diag(mask.GetSpacing())
    return np.asarray(mask.GetOrigin()) + zyx[:, ::-1].astype(float) @ d.T


def _skeleton_graph(skel: np.ndarray, spacing_zyx: np.ndarray):
    """Voxels (n, 3) of a skeleton and its 26-neighbour graph weighted by Euclidean mm."""
    vox = np.argwhere(skel)
    index = -np.ones(skel.shape, dtype=np.int64)
    index[tuple(vox.T)] = np.arange(len(vox))
    rows, cols, w = [], [], []
    shape = np.array(skel.shape)
    for off in _OFFSETS:
        nb = vox + off
        ok = np.all((nb >= 0) & (nb < shape), axis=1)
        j = np.full(len(vox), -1, dtype=np.int64)
        j[ok] = index[tuple(nb[ok].T)]
        keep = j >= 0
        rows.append(np.where(keep)[0])
        cols.append(j[keep])
        w.append(np.full(int(keep.sum()), float(np.linalg.norm(off * spacing_zyx))))
    rows, cols, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    graph = coo_matrix((w, (rows, cols)), shape=(len(vox), len(vox))).tocsr()
    return vox, graph


def _path(pred: np.ndarray, target: int) -> List[int]:
    out = [int(target)]
    while pred[out[-1]] >= 0:
        out.append(int(pred[out[-1]]))
    return out[::-1]


def _smooth(p: np.ndarray, window: int = 5) -> np.ndarray:
    """Moving average along a polyline, the two ends kept (removes the voxel staircase)."""
    if len(p) < 3:
        return p
    h = window // 2
    pad = np.concatenate([np.repeat(p[:1], h, 0), p, np.repeat(p[-1:], h, 0)])
    kern = np.ones(window) / window
    out = np.stack([np.convolve(pad[:, k], kern, mode="valid") for k in range(p.shape[1])], 1) if p.ndim == 2 \
        else np.convolve(pad, kern, mode="valid")
    out[0], out[-1] = p[0], p[-1]
    return out


class _Tree:
    """Mutable branch lists of one system (all pieces), with node insertion by splitting."""

    def __init__(self, pieces):
        self.pieces = [[list(b), list(r), list(e), [np.asarray(q, float) for q in npts], list(map(float, nr))]
                       for b, r, e, npts, nr in pieces]

    def points(self):
        """All centerline points (n, 3), radii (n,) and where they are ((piece, kind, a, b))."""
        pts, rad, where = [], [], []
        for k, (br, ra, _, npts, nr) in enumerate(self.pieces):
            for n, (q, r) in enumerate(zip(npts, nr)):
                pts.append(q[None])
                rad.append([r])
                where.append((k, "node", n, 0))
            for b, (p, r) in enumerate(zip(br, ra)):
                if len(p):
                    pts.append(np.asarray(p, float).reshape(-1, 3))
                    rad.append(np.asarray(r, float))
                    where.extend((k, "branch", b, j) for j in range(len(p)))
        if not pts:
            return np.zeros((0, 3)), np.zeros(0), []
        return np.concatenate(pts), np.concatenate(rad), where

    def node_at(self, where) -> Tuple[int, int]:
        """(piece, node index) at a centerline point; a branch point splits its branch."""
        k, kind, a, j = where
        if kind == "node":
            return k, a
        br, ra, ends, npts, nr = self.pieces[k]
        p, r = np.asarray(br[a], float), np.asarray(ra[a], float)
        s, e = ends[a]
        npts.append(p[j].copy())
        nr.append(float(r[j]))
        n = len(npts) - 1
        br[a], ra[a], ends[a] = p[:j], r[:j], (s, n)
        br.append(p[j + 1:])
        ra.append(r[j + 1:])
        ends.append((n, e))
        return k, n

    def add_branch(self, k, start, end, p, r):
        """Add a branch between nodes given as (point, radius) or an existing node index."""
        if k is None:
            self.pieces.append([[], [], [], [], []])
            k = len(self.pieces) - 1
        br, ra, ends, npts, nr = self.pieces[k]
        ids = []
        for node in (start, end):
            if isinstance(node, (int, np.integer)):
                ids.append(int(node))
            else:
                npts.append(np.asarray(node[0], float))
                nr.append(float(node[1]))
                ids.append(len(npts) - 1)
        br.append(np.asarray(p, float).reshape(-1, 3))
        ra.append(np.asarray(r, float))
        ends.append(tuple(ids))
        return k

    def tree_distance_mm(self, k: int, a: int, b: int) -> float:
        """Length (mm) of the shortest path along the centerlines of piece *k* between two nodes."""
        br, _, ends, npts, _ = self.pieces[k]
        rows, cols, w = [], [], []
        for p, (s, e) in zip(br, ends):
            poly = np.concatenate([npts[s][None], np.asarray(p, float).reshape(-1, 3), npts[e][None]])
            rows.append(s)
            cols.append(e)
            w.append(float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum()) + 1e-9)
        g = coo_matrix((w, (rows, cols)), shape=(len(npts), len(npts))).tocsr()
        return float(dijkstra(g, directed=False, indices=a)[b])

    def result(self):
        return [(b, r, e, np.array(npts).reshape(-1, 3), np.array(nr)) for b, r, e, npts, nr in self.pieces]


def recover_uncovered_branches(pieces: list, mask: sitk.Image, min_length_mm: float = 3.0,
                               max_rounds: int = 4, loop_factor: float = 2.0) -> Tuple[list, List[str]]:
    """Add skeleton centerlines for the parts of *mask* no centerline of *pieces* covers.

    Parameters
    ----------
    pieces : list
        Branch lists (branches, radii, ends, node_points, node_radius) in the mask's LPS
        frame, as returned by :func:`BrainMeshLib.vessels.centerlines.split_into_branches`.
    mask : sitk.Image
        The vessel mask the centerlines were extracted from.
    min_length_mm : float
        An uncovered skeleton piece shorter than this (mm) is a wall bump, not a branch.
    max_rounds : int
        Coverage is re-checked after each round (a Y-shaped uncovered piece needs two).
    loop_factor : float
        A piece joining the tree at both ends is a loop's missing edge only when the way
        between its ends along the tree is at least this many times its own length.

    Returns
    -------
    (pieces, notes): the branch lists with the recovered branches, and one line per branch
    added ("recovered ...": where, length_mm, how it was joined) or skeleton cycle left out
    ("not a branch: ...").
    """
    from skimage.morphology import skeletonize
    arr = sitk.GetArrayFromImage(mask) > 0
    notes: List[str] = []
    if not arr.any():
        return pieces, notes
    spacing_zyx = np.array(mask.GetSpacing()[::-1], float)
    tol = float(max(spacing_zyx))
    skel = skeletonize(arr).astype(bool)
    # radius: distance (mm) from the skeleton voxel to the nearest voxel outside the mask,
    # i.e. the inscribed sphere to half a voxel
    dist = ndimage.distance_transform_edt(arr, sampling=spacing_zyx)
    vox, graph = _skeleton_graph(skel, spacing_zyx)
    if len(vox) < 2:
        return pieces, notes
    lps = _index_to_lps(mask, vox)
    vrad = np.maximum(dist[tuple(vox.T)], 0.5 * float(min(spacing_zyx)))
    vtree = cKDTree(lps)
    tree = _Tree(pieces)
    handled = np.zeros(len(vox), bool)          # skeleton cycles judged not to be branches
    skipped: List[str] = []
    for _ in range(max_rounds):
        cpts, crad, where = tree.points()
        covered = np.zeros(len(vox), bool)
        if len(cpts):
            for hits in vtree.query_ball_point(cpts, crad + tol):
                covered[hits] = True
        unc = np.where(~covered & ~handled)[0]
        if len(unc) == 0:
            break
        sub = graph[unc][:, unc]
        n_comp, comp = connected_components(sub, directed=False)
        ctree = cKDTree(cpts) if len(cpts) else None
        added = 0
        for c in range(n_comp):
            members = unc[comp == c]
            if len(members) * float(min(spacing_zyx)) < min_length_mm:
                continue
            # covered skeleton voxels touching the component: where it meets the tree
            touch = np.setdiff1d(graph[members].indices, members)
            touch = touch[covered[touch]]
            nodes = np.concatenate([members, touch])
            g = graph[nodes][:, nodes]
            loc = {int(v): i for i, v in enumerate(nodes)}
            groups = []
            if len(touch):
                tg = graph[touch][:, touch]
                n_t, lab_t = connected_components(tg, directed=False)
                groups = [np.array([loc[int(v)] for v in touch[lab_t == t]]) for t in range(n_t)]
            if len(groups) >= 2:
                # a loop's missing edge: between the two touching places farthest apart
                best = None
                for a in range(len(groups)):
                    da = dijkstra(g, indices=groups[a], min_only=True)
                    for b in range(a + 1, len(groups)):
                        d = float(np.min(da[groups[b]]))
                        if np.isfinite(d) and (best is None or d > best[0]):
                            best = (d, a, b)
                if best is None:
                    continue
                da, pred, _ = dijkstra(g, indices=groups[best[1]], min_only=True, return_predecessors=True)
                tgt = groups[best[2]][np.argmin(da[groups[best[2]]])]
                path, ends_touch = _path(pred, tgt), (True, True)
            elif len(groups) == 1:
                da, pred, _ = dijkstra(g, indices=groups[0], min_only=True, return_predecessors=True)
                da[~np.isfinite(da)] = -1
                tgt = int(np.argmax(da))
                path, ends_touch = _path(pred, tgt), (True, False)
            else:
                d0 = dijkstra(g, indices=0)
                d0[~np.isfinite(d0)] = -1
                a = int(np.argmax(d0))
                da, pred = dijkstra(g, indices=a, return_predecessors=True)
                da[~np.isfinite(da)] = -1
                path, ends_touch = _path(pred, int(np.argmax(da))), (False, False)
            gv = nodes[np.array(path)]
            p, r = _smooth(lps[gv]), _smooth(vrad[gv])
            length = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
            if length < min_length_mm or len(p) < 3:
                continue
            # join: a touching end snaps to the nearest centerline point (made a node); a
            # free end far from the tree is a terminal; a free end that lies next to the
            # tree (an isolated piece's end) is joined too
            ends, piece = [], None
            for side, (q, rq) in enumerate(((p[0], r[0]), (p[-1], r[-1]))):
                d, i = ctree.query(q) if ctree is not None else (np.inf, -1)
                if ends_touch[side] or d <= crad[i] + tol:
                    ends.append(("join", (q, where[i][0], i)))
                else:
                    ends.append(("free", (q, rq)))
            joined = [w for kind, w in ends if kind == "join"]
            if len(joined) == 2 and joined[0][1] != joined[1][1]:
                ends[1] = ("free", (p[-1], r[-1]))        # never merge two pieces silently
                joined = joined[:1]
            if len(joined) == 2 and joined[0][2] == joined[1][2]:
                continue                                   # both ends on one tree point
            saved = [[list(x) for x in pc] for pc in tree.pieces]      # to undo the splits
            node_ids = []
            for kind, w in ends:
                if kind == "join":
                    # the tree point nearest this end (looked up again: a split renumbers)
                    _, i = ctree.query(w[0])
                    piece, n = tree.node_at(where[i])
                    node_ids.append(n)
                    cpts, crad, where = tree.points()
                    ctree = cKDTree(cpts)
                else:
                    node_ids.append(w)
            around = float("nan")
            if ends[0][0] == "join" and ends[1][0] == "join":
                around = tree.tree_distance_mm(piece, node_ids[0], node_ids[1]) if node_ids[0] != node_ids[1] else 0.0
                # a loop closes a circuit (circle of Willis): the way round the tree is long;
                # a skeleton cycle beside a lumen one centerline already runs through is not
                if around < loop_factor * length:
                    tree.pieces = saved
                    cpts, crad, where = tree.points()
                    ctree = cKDTree(cpts)
                    skipped.append(f"{length:.1f} mm skeleton cycle near {np.round(p[len(p) // 2], 1).tolist()} "
                                   f"(the tree joins its ends in {around:.1f} mm)")
                    handled[members] = True
                    continue
            # a joined end's node is the tree point, so the skeleton end stays inside the branch
            lo = 0 if ends[0][0] == "join" else 1
            hi = len(p) if ends[1][0] == "join" else len(p) - 1
            interior_p, interior_r = p[lo:hi], r[lo:hi]
            start = node_ids[0] if ends[0][0] == "join" else (p[0], r[0])
            end = node_ids[1] if ends[1][0] == "join" else (p[-1], r[-1])
            tree.add_branch(piece, start, end, interior_p, interior_r)
            cpts, crad, where = tree.points()
            ctree = cKDTree(cpts)
            added += 1
            notes.append(f"recovered a {length:.1f} mm branch near {np.round(p[len(p) // 2], 1).tolist()} "
                         f"({'loop edge' if all(ends_touch) else 'joined' if joined else 'isolated'}, around the tree {around:.1f} mm)")
        if added == 0:
            break
    return tree.result(), notes + ["not a branch: " + x for x in skipped]
