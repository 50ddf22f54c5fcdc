"""The vessel graph: nodes (junctions and terminals) joined by segments (centerline polylines).

A centerline model (``centerlines.vtp``, docs/DESIGN.md) holds one polyline cell per vessel
segment from node to node, with point data ``Radius`` (mm) and cell data ``Type``
(0 artery, 1 vein), ``BranchId`` and optionally a string ``Name``. :class:`VesselGraph`
turns it into nodes and segments: segment ends that share a point id, or lie within
``merge_tolerance_mm`` of each other (optionally within the vessel radius, for centerline
extractors that leave gaps at junctions), become one node. Everything downstream (branch
table, hex mesh, flow, dye) works on this graph.

API (kept small and stable)::

    g = VesselGraph.from_polydata(polydata)        # or read_graph(path)
    g.nodes[i]      -> Node(id, position (3,), degree, kind, system, radius_mm)
    g.segments[k]   -> Segment(id, start_node, end_node, points (n, 3), radii (n,),
                               system, name, length_mm, mean_radius_mm, min_radius_mm,
                               tortuosity, kind)
    g.segment_kind(k), g.components(), g.inlets("artery"), g.outlets("artery"),
    g.incident_segments(node_id), g.to_polydata(point_data=..., cell_data=..., node_data=...)

Node kinds: ``terminal`` (degree 1), ``connection`` (degree 2), ``bifurcation`` (degree 3),
``multifurcation`` (degree >= 4). Segment kinds (branches.tsv): ``terminal-terminal``,
``bifurcation-terminal``, ``bifurcation-bifurcation``, where every non-terminal end counts
as a bifurcation. ``g.segments[k]`` is the k-th segment (positional index, used by arrays);
``Segment.id`` is its BranchId.

Inlets: for arteries, the terminals where blood enters the cerebral circulation: the lower
(inferior, smallest S coordinate in LPS) ends of the internal carotids and of the
vertebral/basilar arteries. When the model has a ``Name`` array, the most inferior terminal
of the segments of each name ``*ICA*``/``*carotid*`` (anterior) or
``*vertebral*``/``*VA``/``*basilar*`` (posterior; the basilar only when no vertebral is
named) is an inlet; otherwise the inlets are the terminals of the largest radius in the
inferior fifth of each component (at most four per component, the two largest taken as the
carotids). For veins, the outlets are found the same way (``*sigmoid*``, ``*jugular*``;
or the largest inferior terminals) and every other venous terminal is an inlet.

References
----------
Hsu C-Y, Schneller B, Alaraj A, Flannery M, Zhou XJ, Linninger A. Medical image processing
for fully integrated subject specific whole brain mesh generation. Technologies 2015,
3(2):126-141. doi:10.3390/technologies3020126
"""

import re
from dataclasses import dataclass
from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np
import vtk
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from vtk.util import numpy_support

from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.vtkio import read_mesh

SYSTEMS = {0: "artery", 1: "vein"}
SYSTEM_CODES = {"artery": 0, "vein": 1}

_ANTERIOR_INLET = re.compile(r"(^|[_\s])ica($|[_\s])|carotid", re.IGNORECASE)
_POSTERIOR_INLET = re.compile(r"vertebral|(^|[_\s])va($|[_\s])|basilar|(^|[_\s])ba($|[_\s])", re.IGNORECASE)
_VERTEBRAL = re.compile(r"vertebral|(^|[_\s])va($|[_\s])", re.IGNORECASE)
_BASILAR = re.compile(r"basilar|(^|[_\s])ba($|[_\s])", re.IGNORECASE)
_VENOUS_OUTLET = re.compile(r"sigmoid|jugular|ijv", re.IGNORECASE)


@dataclass
class Node:
    """A junction or a terminal of the vessel graph.

    Attributes
    ----------
    id : int
        Index in ``VesselGraph.nodes`` (also the point id in :meth:`VesselGraph.to_polydata`).
    position : ndarray, shape (3,)
        LPS millimetres.
    degree : int
        Number of segment ends at the node.
    kind : str
        ``terminal``, ``connection``, ``bifurcation`` or ``multifurcation``.
    system : str
        ``artery`` or ``vein`` (that of the segments meeting here).
    radius_mm : float
        Largest radius of the segment ends at the node.
    """

    id: int
    position: np.ndarray
    degree: int = 0
    kind: str = "terminal"
    system: str = "artery"
    radius_mm: float = 0.0


@dataclass
class Segment:
    """A vessel segment from ``start_node`` to ``end_node`` along its centerline polyline.

    Attributes
    ----------
    id : int
        BranchId (cell index when the model has none or they are not unique).
    start_node, end_node : int
        Node ids of the first and last point.
    points : ndarray, shape (n, 3)
        Centerline points in LPS mm, from start to end (n >= 2).
    radii : ndarray, shape (n,)
        Lumen radius at each point (mm).
    system : str
        ``artery`` or ``vein``.
    name : str
        Anatomical name when the model has a ``Name`` array, else "".
    length_mm : float
        Arc length of the polyline.
    mean_radius_mm : float
        Length-weighted mean radius (trapezoidal rule along the polyline).
    min_radius_mm : float
        Smallest radius along the polyline.
    tortuosity : float
        Arc length over chord length (>= 1; NaN for a closed loop).
    kind : str
        ``terminal-terminal``, ``bifurcation-terminal`` or ``bifurcation-bifurcation``.
    cell_id : int
        Index of the cell in the polydata the graph was built from.
    """

    id: int
    start_node: int
    end_node: int
    points: np.ndarray
    radii: np.ndarray
    system: str = "artery"
    name: str = ""
    length_mm: float = 0.0
    mean_radius_mm: float = 0.0
    min_radius_mm: float = 0.0
    tortuosity: float = 1.0
    kind: str = "terminal-terminal"
    cell_id: int = -1

    @property
    def arc_length_mm(self) -> np.ndarray:
        """Cumulative arc length at each point (mm), starting at 0."""
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.points, axis=0), axis=1))])


def _node_kind(degree: int) -> str:
    if degree <= 1:
        return "terminal"
    if degree == 2:
        return "connection"
    if degree == 3:
        return "bifurcation"
    return "multifurcation"


def segment_metrics(points: np.ndarray, radii: np.ndarray) -> Dict[str, float]:
    """Length, length-weighted mean radius, minimum radius and tortuosity of a polyline.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        Polyline in mm.
    radii : ndarray, shape (n,)
        Radius at each point in mm.

    Returns
    -------
    dict
        ``length_mm``, ``mean_radius_mm``, ``min_radius_mm``, ``tortuosity``.
    """
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    length = float(steps.sum())
    if length > 0:
        mean_r = float(np.sum(steps * 0.5 * (radii[:-1] + radii[1:])) / length)
    else:
        mean_r = float(np.mean(radii))
    chord = float(np.linalg.norm(points[-1] - points[0]))
    tort = length / chord if chord > 1e-9 else float("nan")
    return {"length_mm": length, "mean_radius_mm": mean_r, "min_radius_mm": float(np.min(radii)),
            "tortuosity": tort}


class VesselGraph:
    """Nodes and segments of a vessel tree (see the module docstring for the API)."""

    def __init__(self, nodes: List[Node], segments: List[Segment]):
        self.nodes = nodes
        self.segments = segments
        self._incident: List[List[int]] = [[] for _ in nodes]
        for k, s in enumerate(segments):
            self._incident[s.start_node].append(k)
            if s.end_node != s.start_node:
                self._incident[s.end_node].append(k)
            else:
                self._incident[s.end_node].append(k)  # a loop counts twice in the degree
        for n in nodes:
            n.degree = len(self._incident[n.id])
            n.kind = _node_kind(n.degree)
        for s in segments:
            s.kind = self.segment_kind_of(s)

    # ------------------------------------------------------------------ building
    @classmethod
    def from_polydata(cls, polydata, merge_tolerance_mm: float = 1e-3,
                      merge_within_radius: bool = False, what: str = "centerlines") -> "VesselGraph":
        """Build the graph from a centerline vtkPolyData (docs/DESIGN.md contract).

        Parameters
        ----------
        polydata : vtkPolyData
            Polyline cells, point data ``Radius`` (mm); optional cell data ``Type``,
            ``BranchId``, ``Name``.
        merge_tolerance_mm : float
            Segment ends closer than this (mm) are one node even without a shared point id.
        merge_within_radius : bool
            Also merge a segment end with the nearest other end lying within its own radius
            (for centerline extractors that leave a gap at junctions).
        what : str
            How to name the input in error messages.

        Raises
        ------
        InputError
            No polyline cells, no ``Radius`` array, or radii that are not positive and finite.
        """
        if polydata is None or not hasattr(polydata, "GetLines"):
            raise InputError(f"{what}: not a polyline model")
        lines = polydata.GetLines()
        if lines is None or lines.GetNumberOfCells() == 0:
            raise InputError(f"{what}: holds no polyline cells (no vessel segments)")
        r_arr = polydata.GetPointData().GetArray("Radius")
        if r_arr is None:
            raise InputError(f"{what}: has no point data array 'Radius' (vessel radius in mm)")
        pts = numpy_support.vtk_to_numpy(polydata.GetPoints().GetData()).astype(float)
        radius = numpy_support.vtk_to_numpy(r_arr).astype(float).reshape(len(pts), -1)[:, 0]
        if not np.all(np.isfinite(pts)):
            raise InputError(f"{what}: has points that are not finite numbers")

        # cell index of each line among all cells (cell data is indexed by cell id)
        n_verts = polydata.GetVerts().GetNumberOfCells() if polydata.GetVerts() else 0
        cd = polydata.GetCellData()
        types = _cell_array(cd, "Type")
        branch = _cell_array(cd, "BranchId")
        names_arr = cd.GetAbstractArray("Name")

        conn = lines.GetConnectivityArray()
        offs = lines.GetOffsetsArray()
        conn = numpy_support.vtk_to_numpy(conn).astype(np.int64)
        offs = numpy_support.vtk_to_numpy(offs).astype(np.int64)
        cells = []
        for c in range(len(offs) - 1):
            ids = conn[offs[c]:offs[c + 1]]
            cell_id = n_verts + c
            if len(ids) < 2:
                continue
            # drop repeated consecutive points
            keep = np.concatenate([[True], np.any(pts[ids[1:]] != pts[ids[:-1]], axis=1)])
            ids = ids[keep]
            if len(ids) < 2:
                continue
            cells.append((cell_id, ids))
        if not cells:
            raise InputError(f"{what}: holds no polyline with two distinct points")
        used = np.unique(np.concatenate([ids for _, ids in cells]))
        r_used = radius[used]
        if not np.all(np.isfinite(r_used)) or np.any(r_used <= 0):
            raise InputError(f"{what}: 'Radius' has values that are not positive finite millimetres")

        # ---- nodes: union of segment ends by point id, then by distance
        ends = np.array([[ids[0], ids[-1]] for _, ids in cells]).ravel()
        uniq, inv = np.unique(ends, return_inverse=True)
        parent = np.arange(len(uniq))

        def find(i):
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        def union(a, b):
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)

        tree = cKDTree(pts[uniq])
        if merge_tolerance_mm > 0:
            for a, b in tree.query_pairs(merge_tolerance_mm):
                union(a, b)
        if merge_within_radius:
            for a in range(len(uniq)):
                near = tree.query_ball_point(pts[uniq[a]], radius[uniq[a]])
                near = [b for b in near if b != a]
                if near:
                    d = np.linalg.norm(pts[uniq[near]] - pts[uniq[a]], axis=1)
                    union(a, near[int(np.argmin(d))])
        roots = np.array([find(i) for i in range(len(uniq))])
        root_ids, node_of_uniq = np.unique(roots, return_inverse=True)
        node_of_end = node_of_uniq[inv].reshape(-1, 2)

        nodes: List[Node] = []
        for j in range(len(root_ids)):
            members = uniq[node_of_uniq == j]
            nodes.append(Node(id=j, position=pts[members].mean(axis=0), radius_mm=float(radius[members].max())))

        ids_ok = branch is not None and len(np.unique(branch[[c for c, _ in cells]])) == len(cells)
        segments: List[Segment] = []
        for k, (cell_id, ids) in enumerate(cells):
            a, b = int(node_of_end[k, 0]), int(node_of_end[k, 1])
            p = pts[ids].copy()
            p[0], p[-1] = nodes[a].position, nodes[b].position   # ends on the node
            r = radius[ids].copy()
            system = SYSTEMS.get(int(types[cell_id]), "artery") if types is not None else "artery"
            name = str(names_arr.GetValue(cell_id)) if names_arr is not None and \
                cell_id < names_arr.GetNumberOfValues() else ""
            seg = Segment(id=int(branch[cell_id]) if ids_ok else k, start_node=a, end_node=b,
                          points=p, radii=r, system=system, name=name, cell_id=cell_id,
                          **segment_metrics(p, r))
            segments.append(seg)
            nodes[a].system = nodes[b].system = system
        return cls(nodes, segments)

    # ------------------------------------------------------------------ queries
    def incident_segments(self, node_id: int) -> List[int]:
        """Positional indices of the segments that start or end at *node_id*."""
        return list(self._incident[node_id])

    def segment_kind_of(self, seg: Segment) -> str:
        ends = sorted("terminal" if self.nodes[n].degree <= 1 else "bifurcation"
                      for n in (seg.start_node, seg.end_node))
        return "-".join(ends)

    def segment_kind(self, k: int) -> str:
        """Kind of the k-th segment: terminal-terminal, bifurcation-terminal or bifurcation-bifurcation."""
        return self.segments[k].kind

    def terminals(self, system: Optional[str] = None) -> List[int]:
        """Node ids of degree 1 (optionally of one system)."""
        return [n.id for n in self.nodes if n.degree == 1 and (system is None or n.system == system)]

    def components(self) -> List[np.ndarray]:
        """Connected components as arrays of positional segment indices, largest first."""
        if not self.segments:
            return []
        a = np.array([s.start_node for s in self.segments])
        b = np.array([s.end_node for s in self.segments])
        m = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(self.nodes),) * 2)
        _, lab = connected_components(m, directed=False)
        seg_lab = lab[a]
        comps = [np.flatnonzero(seg_lab == c) for c in np.unique(seg_lab)]
        comps.sort(key=lambda c: -len(c))
        return comps

    def node_components(self) -> np.ndarray:
        """Component label of every node (0..n_components-1)."""
        a = np.array([s.start_node for s in self.segments])
        b = np.array([s.end_node for s in self.segments])
        m = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(self.nodes),) * 2)
        return connected_components(m, directed=False)[1]

    def _terminal_names(self, node_id: int) -> str:
        return " ".join(self.segments[k].name for k in self._incident[node_id])

    def _inferior_large_terminals(self, system: str, max_per_component: int = 4) -> List[int]:
        labels = self.node_components()
        chosen: List[int] = []
        for c in np.unique(labels):
            terms = [n for n in self.terminals(system) if labels[n] == c]
            if not terms:
                continue
            comp_nodes = np.flatnonzero(labels == c)
            z = np.array([self.nodes[n].position[2] for n in comp_nodes])
            zlo, zhi = z.min(), z.max()
            low = [n for n in terms if self.nodes[n].position[2] <= zlo + 0.2 * (zhi - zlo) + 1e-9]
            if not low:
                low = [min(terms, key=lambda n: self.nodes[n].position[2])]
            rmax = max(self.nodes[n].radius_mm for n in low)
            big = [n for n in low if self.nodes[n].radius_mm >= 0.5 * rmax]
            big.sort(key=lambda n: -self.nodes[n].radius_mm)
            chosen.extend(big[:max_per_component])
        return sorted(chosen)

    def inlets(self, system: str = "artery") -> List[int]:
        """Node ids where blood enters the *system* (see the module docstring)."""
        if system == "vein":
            out = set(self.outlets("vein"))
            return [n for n in self.terminals("vein") if n not in out]
        named = self.named_inlets(system)
        if named:
            return sorted(named.values())
        return self._inferior_large_terminals(system)

    def named_inlets(self, system: str = "artery") -> Dict[str, int]:
        """Inlet terminals by the name of their segment: for each inlet name (``*ICA*``,
        ``*carotid*``, ``*VA``/``*vertebral*``, ``*basilar*``) its most inferior terminal; a
        basilar terminal only when no vertebral is named (the vertebrals feed the basilar)."""
        by_name: Dict[str, int] = {}
        for n in self.terminals(system):
            for k in self._incident[n]:
                nm = self.segments[k].name
                if not nm or not (_ANTERIOR_INLET.search(nm) or _POSTERIOR_INLET.search(nm)):
                    continue
                if nm not in by_name or self.nodes[n].position[2] < self.nodes[by_name[nm]].position[2]:
                    by_name[nm] = n
        if any(_VERTEBRAL.search(nm) for nm in by_name):
            by_name = {nm: n for nm, n in by_name.items() if not _BASILAR.search(nm)}
        return by_name

    def outlets(self, system: str = "artery") -> List[int]:
        """Node ids where blood leaves the *system*: venous sinus ends, or arterial terminals that are not inlets."""
        if system == "vein":
            terms = self.terminals("vein")
            named = [n for n in terms if _VENOUS_OUTLET.search(self._terminal_names(n))]
            if named:
                return sorted(named)
            return self._inferior_large_terminals("vein", max_per_component=2)
        inl = set(self.inlets(system))
        return [n for n in self.terminals(system) if n not in inl]

    def inlet_role(self, node_id: int) -> str:
        """``anterior`` (internal carotid) or ``posterior`` (vertebral/basilar) for an arterial inlet.

        From ``Name`` when present; otherwise the two inlets of the largest radius are the
        carotids and the others posterior.
        """
        names = self._terminal_names(node_id)
        if _ANTERIOR_INLET.search(names):
            return "anterior"
        if _POSTERIOR_INLET.search(names):
            return "posterior"
        inl = sorted(self.inlets("artery"), key=lambda n: -self.nodes[n].radius_mm)
        return "anterior" if node_id in inl[:2] else "posterior"

    # ------------------------------------------------------------------ output
    def to_polydata(self, point_data: Optional[Mapping[str, Sequence[np.ndarray]]] = None,
                    cell_data: Optional[Mapping[str, Sequence]] = None,
                    node_data: Optional[Mapping[str, Sequence[float]]] = None):
        """The centerline model back as vtkPolyData (docs/DESIGN.md contract), with extra data.

        Node *i* is point *i* (shared by every segment that meets there); interior points
        follow. Point data ``Radius``; cell data ``Type``, ``BranchId``, ``Name`` (when any).

        Parameters
        ----------
        point_data : mapping name -> sequence of arrays
            For each segment (positional order) one value per polyline point.
        cell_data : mapping name -> sequence
            One value per segment (numbers or strings).
        node_data : mapping name -> sequence
            One value per node; sets the node points of the point-data array of that name
            (and creates it, interpolated linearly along segments, if *point_data* lacks it).
        """
        point_data = dict(point_data or {})
        node_data = dict(node_data or {})
        for name, vals in node_data.items():
            if name not in point_data:
                arrs = []
                for s in self.segments:
                    t = s.arc_length_mm
                    t = t / t[-1] if t[-1] > 0 else np.linspace(0, 1, len(t))
                    arrs.append((1 - t) * vals[s.start_node] + t * vals[s.end_node])
                point_data[name] = arrs
        n_nodes = len(self.nodes)
        n_total = n_nodes + sum(len(s.points) - 2 for s in self.segments)
        xyz = np.zeros((n_total, 3))
        xyz[:n_nodes] = [n.position for n in self.nodes]
        radius = np.zeros(n_total)
        radius[:n_nodes] = [n.radius_mm for n in self.nodes]
        pdv = {k: np.zeros(n_total) for k in point_data}
        for k in pdv:
            if k in node_data:
                pdv[k][:n_nodes] = node_data[k]
        lines = vtk.vtkCellArray()
        nxt = n_nodes
        for k, s in enumerate(self.segments):
            m = len(s.points) - 2
            ids = np.concatenate([[s.start_node], np.arange(nxt, nxt + m), [s.end_node]])
            xyz[nxt:nxt + m] = s.points[1:-1]
            radius[nxt:nxt + m] = s.radii[1:-1]
            for name, arrs in point_data.items():
                v = np.asarray(arrs[k], dtype=float)
                pdv[name][nxt:nxt + m] = v[1:-1]
                if name not in node_data:
                    pdv[name][s.start_node] = v[0]
                    pdv[name][s.end_node] = v[-1]
            nxt += m
            lines.InsertNextCell(len(ids))
            for i in ids:
                lines.InsertCellPoint(int(i))
        poly = vtk.vtkPolyData()
        points = vtk.vtkPoints()
        points.SetData(numpy_support.numpy_to_vtk(xyz, deep=True))
        poly.SetPoints(points)
        poly.SetLines(lines)
        _add_array(poly.GetPointData(), "Radius", radius)
        for name, v in pdv.items():
            _add_array(poly.GetPointData(), name, v)
        cdata = {"Type": np.array([SYSTEM_CODES.get(s.system, 0) for s in self.segments], dtype=np.int32),
                 "BranchId": np.array([s.id for s in self.segments], dtype=np.int32)}
        if any(s.name for s in self.segments):
            cdata["Name"] = [s.name for s in self.segments]
        cdata.update(cell_data or {})
        for name, v in cdata.items():
            _add_array(poly.GetCellData(), name, v)
        return poly


def _cell_array(cd, name) -> Optional[np.ndarray]:
    arr = cd.GetArray(name)
    if arr is None:
        return None
    return numpy_support.vtk_to_numpy(arr).reshape(arr.GetNumberOfTuples(), -1)[:, 0]


def _add_array(data, name: str, values) -> None:
    if len(values) and isinstance(values[0], str):
        arr = vtk.vtkStringArray()
        arr.SetName(name)
        for v in values:
            arr.InsertNextValue(v)
    else:
        v = np.ascontiguousarray(values)
        if v.dtype == bool:
            v = v.astype(np.int8)
        arr = numpy_support.numpy_to_vtk(v, deep=True)
        arr.SetName(name)
    if data.GetAbstractArray(name) is not None:
        data.RemoveArray(name)
    data.AddArray(arr)


def read_graph(path, merge_tolerance_mm: float = 1e-3, merge_within_radius: bool = False) -> VesselGraph:
    """Read a centerline model (.vtp/.vtk) and build its graph; InputError when unusable."""
    data = read_mesh(path, what="centerlines")
    if not data.IsA("vtkPolyData"):
        raise InputError(f"centerlines: {path}: is not a polyline model (vtkPolyData)")
    return VesselGraph.from_polydata(data, merge_tolerance_mm=merge_tolerance_mm,
                                     merge_within_radius=merge_within_radius,
                                     what=f"centerlines: {path}")


def polydata_from_segments(segments: Sequence[Dict], share_ends: bool = True):
    """Build a contract centerline vtkPolyData from plain segment dicts (tests, synthetic trees).

    Parameters
    ----------
    segments : sequence of dict
        Each with ``points`` (n, 3) mm, ``radii`` (n,) mm, optional ``type`` (0/1),
        ``branch_id``, ``name``.
    share_ends : bool
        Give coincident segment ends one shared point id (the contract); if False, each
        cell has its own end points (as some extractors write).
    """
    xyz: List[np.ndarray] = []
    rad: List[float] = []
    key: Dict[tuple, int] = {}
    lines = vtk.vtkCellArray()

    def pid(p, r, is_end):
        t = tuple(np.round(p, 9))
        if share_ends and is_end and t in key:
            return key[t]
        xyz.append(np.asarray(p, float))
        rad.append(float(r))
        i = len(xyz) - 1
        if share_ends and is_end:
            key[t] = i
        return i

    for s in segments:
        p = np.asarray(s["points"], float)
        r = np.broadcast_to(np.asarray(s["radii"], float), (len(p),))
        ids = [pid(p[i], r[i], i in (0, len(p) - 1)) for i in range(len(p))]
        lines.InsertNextCell(len(ids))
        for i in ids:
            lines.InsertCellPoint(i)
    poly = vtk.vtkPolyData()
    points = vtk.vtkPoints()
    points.SetData(numpy_support.numpy_to_vtk(np.array(xyz), deep=True))
    poly.SetPoints(points)
    poly.SetLines(lines)
    _add_array(poly.GetPointData(), "Radius", np.array(rad))
    _add_array(poly.GetCellData(), "Type", np.array([s.get("type", 0) for s in segments], dtype=np.int32))
    _add_array(poly.GetCellData(), "BranchId",
               np.array([s.get("branch_id", i) for i, s in enumerate(segments)], dtype=np.int32))
    if any(s.get("name") for s in segments):
        _add_array(poly.GetCellData(), "Name", [s.get("name", "") for s in segments])
    return poly


def synthetic_tree(generations: int = 3, root_length_mm: float = 20.0, root_radius_mm: float = 2.0,
                   length_ratio: float = 0.8, angle_deg: float = 35.0, points_per_segment: int = 12,
                   bend_mm: float = 0.0, origin_mm=(0.0, 0.0, -60.0), system: int = 0,
                   share_ends: bool = True):
    """A binary vessel tree (Murray's law radii) as a contract centerline vtkPolyData.

    For tests and benchmarks: ``2**(generations+1) - 1`` segments, the root enters from
    below (its lower end is the only inferior terminal, so it is the inlet), each
    bifurcation splits symmetrically with child radius ``r / 2**(1/3)`` and child length
    ``length_ratio * L``, branching planes alternating so the tree fills 3D.

    Parameters
    ----------
    generations : int
        Number of bifurcation levels (0: a single tube).
    root_length_mm, root_radius_mm : float
        Size of the root segment.
    length_ratio : float
        Child to parent length.
    angle_deg : float
        Angle of each child to its parent's direction.
    points_per_segment : int
        Polyline points per segment.
    bend_mm : float
        Amplitude of a sinusoidal sideways bend of every segment (0: straight).
    origin_mm : sequence of 3 floats
        Lower end of the root (LPS mm).
    system : int
        0 artery, 1 vein (the Type of every cell).
    share_ends : bool
        Junction points shared by id (the contract; a shared point has one radius, so
        children start with the parent's radius). False: every cell keeps its own end
        points, so every segment has a uniform radius (analytic tests).
    """
    segs = []
    a = np.deg2rad(angle_deg)

    def rot(axis, ang):
        axis = axis / np.linalg.norm(axis)
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        return np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * k @ k

    def grow(p0, d, normal, length, r, gen):
        # d: direction, normal: a unit vector normal to d (the segment bends along it)
        t = np.linspace(0.0, 1.0, points_per_segment)
        pts = p0 + np.outer(t * length, d) + np.outer(bend_mm * np.sin(np.pi * t), normal)
        segs.append({"points": pts, "radii": np.full(len(t), r), "type": system,
                     "branch_id": len(segs)})
        if gen >= generations:
            return
        for sgn in (-1, 1):
            dc = rot(normal, sgn * a) @ d            # stays normal to *normal*
            nc = np.cross(dc, normal)                # the next branching plane is turned 90 degrees
            grow(pts[-1], dc, nc / np.linalg.norm(nc), length * length_ratio, r / 2 ** (1 / 3), gen + 1)

    grow(np.asarray(origin_mm, float), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]),
         root_length_mm, root_radius_mm, 0)
    return polydata_from_segments(segs, share_ends=share_ends)
