"""Hagen-Poiseuille network flow on the vessel graph: pressure at every node, flow in every segment.

Each segment is a rigid tube carrying steady laminar flow, so its flow is proportional to
the pressure drop, Q = G (p_start - p_end), with the Hagen-Poiseuille conductance
G = pi r^4 / (8 mu L). Radii vary along a centerline, so the resistance 1/G is integrated
along the polyline with the local radii (exact for a radius that varies linearly between
points: int ds / r^4 = l (r0^-3 - r1^-3) / (3 (r1 - r0))). The radius reported per segment
is the Poiseuille-equivalent radius, the one of a uniform tube of the same length and
resistance. Conservation of mass at every node gives a sparse graph-Laplacian system
L p = q in the node pressures, solved directly (scipy.sparse) with the boundary conditions:
prescribed inflow at the inlets, prescribed pressure at the outlets.

Defaults: blood viscosity 3.5 mPa s (Newtonian); optionally the Fahraeus-Lindqvist
apparent viscosity of Pries et al. 1992 (in vitro fit, plasma viscosity 1.2 mPa s times the
relative viscosity at the local diameter and a discharge hematocrit of 0.45). Total cerebral
blood flow 717 mL/min, 72 % through the internal carotids (split equally) and 28 % through
the vertebrobasilar inlets (Zarrinkoob et al. 2015). The inlets are the named ones when the
centerlines carry names (L_ICA, R_ICA, L_VA, R_VA; the basilar when no vertebral is in the
field of view: :meth:`VesselGraph.named_inlets`), else found by position and size
(:meth:`VesselGraph.inlets`), which a note says. Arterial outlets at 0 mmHg (gauge), either
directly or (``outlet_rule="murray"``, the stage's default) behind a terminal resistance
standing for the vascular bed downstream: R_k = dP_bed sum_j r_j^3 / (Q r_k^3), which
hands each outlet the share r_k^3 / sum r_j^3 of the inflow Q that Murray's law gives when
the bed dominates (Murray 1926), with dP_bed = 50 mmHg, the drop from the pial arteries to
the veins (pial arterial pressure about half the systemic one: Faraci and Heistad 1990).
Collateral flow through the circle of Willis (Acomm, Pcomm) follows from the network.
Veins get their own solve: the same total flow enters at the cortical venous terminals in
proportion to r^3 (Murray's law) and leaves at the sigmoid/jugular ends at 0 mmHg; the
arterial and venous trees are not joined (no capillary bed in the model).

References
----------
Pries AR, Neuhaus D, Gaehtgens P. Blood viscosity in tube flow: dependence on diameter and
hematocrit. Am J Physiol 1992, 263(6):H1770-H1778. doi:10.1152/ajpheart.1992.263.6.H1770
Zarrinkoob L, Ambarki K, Wahlin A, Birgander R, Eklund A, Malm J. Blood flow distribution in
cerebral arteries. J Cereb Blood Flow Metab 2015, 35(4):648-654. doi:10.1038/jcbfm.2015.9
Hsu C-Y et al. Technologies 2015, 3(2):126-141. doi:10.3390/technologies3020126
Murray CD. The physiological principle of minimum work. Proc Natl Acad Sci USA 1926,
12(3):207-214. doi:10.1073/pnas.12.3.207
Faraci FM, Heistad DD. Regulation of large cerebral arteries and cerebral microvascular
pressure. Circ Res 1990, 66(1):8-17. doi:10.1161/01.RES.66.1.8
"""

from dataclasses import dataclass, field
from typing import Dict, List, Mapping, Optional, Union

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve

from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.core.errors import InputError

from BrainMeshLib.vessels.graph import VesselGraph

#: blood viscosity (Pa s), Newtonian, large vessels
BLOOD_VISCOSITY_PA_S = 3.5e-3
#: plasma viscosity (Pa s) for the Fahraeus-Lindqvist option (Pries et al. 1992)
PLASMA_VISCOSITY_PA_S = 1.2e-3
#: total cerebral blood flow (mL/min), Zarrinkoob et al. 2015
TOTAL_CBF_ML_MIN = 717.0
#: share of the internal carotids (the rest enters through the vertebrobasilar inlets)
ANTERIOR_FRACTION = 0.72
#: pressure drop over the vascular bed behind each arterial outlet (mmHg), outlet_rule "murray"
BED_PRESSURE_DROP_MMHG = 50.0
MMHG_PA = 133.322387415
ML_MIN_M3_S = 1e-6 / 60.0


def pries_relative_viscosity(diameter_um, hematocrit: float = 0.45):
    """Relative apparent viscosity of blood in a tube (Pries et al. 1992, in vitro fit).

    Parameters
    ----------
    diameter_um : float or ndarray
        Tube diameter in micrometres.
    hematocrit : float
        Discharge hematocrit (0..1).

    Returns
    -------
    ndarray
        Apparent viscosity over plasma viscosity.
    """
    d = np.asarray(diameter_um, dtype=float)
    mu45 = 220.0 * np.exp(-1.3 * d) + 3.2 - 2.44 * np.exp(-0.06 * d ** 0.645)
    s = 1.0 / (1.0 + 1e-11 * d ** 12)
    c = (0.8 + np.exp(-0.075 * d)) * (-1.0 + s) + s
    return 1.0 + (mu45 - 1.0) * ((1.0 - hematocrit) ** c - 1.0) / ((1.0 - 0.45) ** c - 1.0)


def _piece_integrals(points_mm: np.ndarray, radii_mm: np.ndarray):
    """Per polyline piece: length (mm), int ds / r^4 (mm^-3), int pi r^2 ds (mm^3); exact for linear r."""
    l = np.linalg.norm(np.diff(points_mm, axis=0), axis=1)
    r0, r1 = radii_mm[:-1], radii_mm[1:]
    dr = r1 - r0
    same = np.abs(dr) < 1e-9 * np.maximum(r0, r1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv4 = np.where(same, l / r0 ** 4, l * (r0 ** -3 - r1 ** -3) / (3.0 * np.where(same, 1.0, dr)))
    vol = np.pi * l * (r0 ** 2 + r0 * r1 + r1 ** 2) / 3.0
    return l, inv4, vol


def segment_resistance(points_mm, radii_mm, viscosity_pa_s: float = BLOOD_VISCOSITY_PA_S,
                       fahraeus_lindqvist: bool = False, hematocrit: float = 0.45,
                       plasma_viscosity_pa_s: float = PLASMA_VISCOSITY_PA_S) -> np.ndarray:
    """Cumulative Hagen-Poiseuille resistance along a centerline, in Pa s / m^3.

    R(s) = int_0^s 8 mu / (pi r(s')^4) ds', with the radius linear between points.

    Parameters
    ----------
    points_mm : ndarray, shape (n, 3)
        Centerline points in mm.
    radii_mm : ndarray, shape (n,)
        Lumen radius at each point in mm.
    viscosity_pa_s : float
        Blood viscosity (Newtonian) in Pa s.
    fahraeus_lindqvist : bool
        Use the Pries et al. 1992 apparent viscosity at each piece's mean diameter instead.
    hematocrit, plasma_viscosity_pa_s : float
        For the Fahraeus-Lindqvist option.

    Returns
    -------
    ndarray, shape (n,)
        Resistance from the first point to each point (0 at the first).
    """
    l, inv4, _ = _piece_integrals(np.asarray(points_mm, float), np.asarray(radii_mm, float))
    if fahraeus_lindqvist:
        d_um = 1000.0 * (np.asarray(radii_mm[:-1]) + np.asarray(radii_mm[1:]))  # mean diameter
        mu = plasma_viscosity_pa_s * pries_relative_viscosity(d_um, hematocrit)
    else:
        mu = np.full(len(l), viscosity_pa_s)
    piece = 8.0 * mu * inv4 * 1e9 / np.pi          # mm^-3 -> m^-3
    return np.concatenate([[0.0], np.cumsum(piece)])


def _all_segments(graph: VesselGraph, viscosity_pa_s: float, fahraeus_lindqvist: bool,
                  hematocrit: float):
    """Cumulative resistance (Pa s/m^3) per point and lumen volume (mm^3) of every segment, vectorized."""
    counts = np.array([len(s.points) for s in graph.segments])
    pts = np.concatenate([s.points for s in graph.segments])
    rad = np.concatenate([s.radii for s in graph.segments])
    l, inv4, vol = _piece_integrals(pts, rad)
    if fahraeus_lindqvist:
        mu = PLASMA_VISCOSITY_PA_S * pries_relative_viscosity(1000.0 * (rad[:-1] + rad[1:]), hematocrit)
    else:
        mu = viscosity_pa_s
    piece = 8.0 * mu * inv4 * 1e9 / np.pi
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    # pieces joining the last point of one segment to the first of the next are not pieces
    cum, cumvol, vols = [], [], np.zeros(len(counts))
    for k, (a, n) in enumerate(zip(starts, counts)):
        c = np.zeros(n)
        np.cumsum(piece[a:a + n - 1], out=c[1:])
        cum.append(c)
        v = np.zeros(n)
        np.cumsum(vol[a:a + n - 1], out=v[1:])
        cumvol.append(v)
        vols[k] = v[-1]
    return cum, cumvol, vols


@dataclass
class FlowResult:
    """Pressures and flows of the network (all arrays indexed like graph.nodes / graph.segments).

    Attributes
    ----------
    pressure_mmhg : ndarray (n_nodes,)
        Gauge pressure at every node (NaN where a component could not be solved).
    flow_ml_min : ndarray (n_segments,)
        Flow, positive from start_node to end_node.
    resistance_pa_s_m3 : ndarray (n_segments,)
        Hagen-Poiseuille resistance of each segment.
    radius_mm : ndarray (n_segments,)
        Poiseuille-equivalent radius (uniform tube of equal length and resistance).
    volume_mm3 : ndarray (n_segments,)
        Lumen volume int pi r^2 ds.
    velocity_mm_s : ndarray (n_segments,)
        Mean velocity |Q| / (volume / length), i.e. length over transit time.
    cumulative_resistance, cumulative_volume_mm3 : list of ndarray
        Per segment, from its first point to each point (Pa s/m^3, mm^3).
    boundary_inflow_ml_min : dict node -> float
        Prescribed inflow at the inlets (both systems).
    outlet_pressure_mmhg : dict node -> float
        Prescribed pressure at the outlets (behind the terminal resistance when there is one).
    outlet_resistance_pa_s_m3 : dict node -> float
        Terminal resistance at the outlets that have one (outlet_rule "murray").
    inlet_names : dict node -> str
        Name of each arterial inlet (its artery when named, else "anterior"/"posterior").
    notes : list of str
        What could not be solved and why.
    """

    graph: VesselGraph
    pressure_mmhg: np.ndarray
    flow_ml_min: np.ndarray
    resistance_pa_s_m3: np.ndarray
    radius_mm: np.ndarray
    volume_mm3: np.ndarray
    velocity_mm_s: np.ndarray
    boundary_inflow_ml_min: Dict[int, float]
    outlet_pressure_mmhg: Dict[int, float]
    cumulative_resistance: List[np.ndarray] = field(default_factory=list)
    cumulative_volume_mm3: List[np.ndarray] = field(default_factory=list)
    notes: List[str] = field(default_factory=list)
    outlet_resistance_pa_s_m3: Dict[int, float] = field(default_factory=dict)
    inlet_names: Dict[int, str] = field(default_factory=dict)

    def node_net_outflow_ml_min(self) -> np.ndarray:
        """Sum of segment flows leaving each node (positive: more leaves than arrives)."""
        out = np.zeros(len(self.graph.nodes))
        q = np.nan_to_num(self.flow_ml_min)
        for k, s in enumerate(self.graph.segments):
            out[s.start_node] += q[k]
            out[s.end_node] -= q[k]
        return out

    def junction_mass_error(self) -> float:
        """Largest |net flow| at a node without a boundary condition, relative to the total inflow."""
        net = self.node_net_outflow_ml_min()
        free = [n.id for n in self.graph.nodes
                if n.id not in self.boundary_inflow_ml_min and n.id not in self.outlet_pressure_mmhg]
        total = max(sum(abs(v) for v in self.boundary_inflow_ml_min.values()), 1e-300)
        return float(np.max(np.abs(net[free])) / total) if free else 0.0

    def total_inflow_ml_min(self, system: Optional[str] = None) -> float:
        return float(sum(v for n, v in self.boundary_inflow_ml_min.items()
                         if system is None or self.graph.nodes[n].system == system))

    def total_outflow_ml_min(self, system: Optional[str] = None) -> float:
        """Flow leaving through the outlets (computed from the segment flows)."""
        net = self.node_net_outflow_ml_min()
        return float(-sum(net[n] for n in self.outlet_pressure_mmhg
                          if system is None or self.graph.nodes[n].system == system))

    def pressure_along_mmhg(self, k: int) -> np.ndarray:
        """Pressure at every centerline point of segment k (Poiseuille: linear in resistance)."""
        s = self.graph.segments[k]
        cum = self.cumulative_resistance[k]
        q = self.flow_ml_min[k] * ML_MIN_M3_S
        return self.pressure_mmhg[s.start_node] - q * cum / MMHG_PA


def solve_network(graph: VesselGraph, conductance: np.ndarray, pressure_bc: Mapping[int, float],
                  inflow_bc: Mapping[int, float], terminal_bc: Optional[Mapping[int, tuple]] = None):
    """Solve sum_j G_ij (p_i - p_j) = q_i for the node pressures (generic units).

    Parameters
    ----------
    graph : VesselGraph
    conductance : ndarray (n_segments,)
        Segment conductances G.
    pressure_bc : mapping node -> pressure
        Dirichlet nodes.
    inflow_bc : mapping node -> flow into the network
        Neumann nodes (all other nodes have zero net flow).
    terminal_bc : mapping node -> (conductance, pressure), optional
        Nodes draining through a terminal conductance to a fixed pressure (Robin): the flow
        leaving there is conductance * (p_node - pressure).

    Returns
    -------
    pressure : ndarray (n_nodes,), flow : ndarray (n_segments,), notes : list of str
        Flow positive from start to end. Components with inflow but no pressure node are NaN.
    """
    n = len(graph.nodes)
    a = np.array([s.start_node for s in graph.segments])
    b = np.array([s.end_node for s in graph.segments])
    g = np.asarray(conductance, float)
    lap = coo_matrix((np.concatenate([g, g, -g, -g]),
                      (np.concatenate([a, b, a, b]), np.concatenate([a, b, b, a]))), shape=(n, n)).tocsr()
    q = np.zeros(n)
    for i, v in inflow_bc.items():
        q[i] += v
    terminal_bc = dict(terminal_bc or {})
    if terminal_bc:
        t_idx = np.array(sorted(terminal_bc), dtype=int)
        t_g = np.array([terminal_bc[i][0] for i in t_idx], float)
        lap = lap + coo_matrix((t_g, (t_idx, t_idx)), shape=(n, n)).tocsr()
        q[t_idx] += t_g * np.array([terminal_bc[i][1] for i in t_idx], float)
    fixed = dict(pressure_bc)
    notes = []
    _, comp = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False)
    bad = np.zeros(n, bool)
    for c in np.unique(comp):
        members = np.flatnonzero(comp == c)
        if not any(int(m) in fixed or int(m) in terminal_bc for m in members):
            fixed[int(members[0])] = 0.0           # pin the level; no inflow -> no flow
            if np.any(q[members] != 0):
                bad[members] = True
                notes.append(f"a network part of {len(members)} nodes has inflow but no outlet: not solved")
    p = np.zeros(n)
    d_idx = np.array(sorted(fixed), dtype=int)
    p[d_idx] = [fixed[i] for i in d_idx]
    free = np.setdiff1d(np.arange(n), d_idx)
    if len(free):
        lff = lap[free][:, free].tocsc()
        rhs = q[free] - lap[free][:, d_idx] @ p[d_idx]
        p[free] = spsolve(lff, rhs) if len(free) > 1 else rhs / lff.toarray()[0, 0]
    flow = g * (p[a] - p[b])
    p[bad] = np.nan
    flow[bad[a]] = np.nan
    return p, flow, notes


def solve_flow(graph: VesselGraph, total_flow_ml_min: float = TOTAL_CBF_ML_MIN,
               anterior_fraction: float = ANTERIOR_FRACTION,
               inflow_ml_min: Optional[Mapping[int, float]] = None,
               outlet_pressure_mmhg: Union[float, Mapping[int, float]] = 0.0,
               viscosity_pa_s: float = BLOOD_VISCOSITY_PA_S, fahraeus_lindqvist: bool = False,
               hematocrit: float = 0.45, veins: bool = True,
               venous_outlet_pressure_mmhg: float = 0.0, outlet_rule: str = "pressure",
               bed_pressure_drop_mmhg: float = BED_PRESSURE_DROP_MMHG) -> FlowResult:
    """Poiseuille flow in the arterial (and venous) network of *graph*.

    Parameters
    ----------
    graph : VesselGraph
    total_flow_ml_min : float
        Total arterial inflow (default 717 mL/min, Zarrinkoob et al. 2015).
    anterior_fraction : float
        Share of the internal-carotid inlets (split equally); the rest is split equally over
        the vertebrobasilar inlets (the vertebrals, or the basilar when no vertebral is
        named). With inlets of one kind only, they take all.
    inflow_ml_min : mapping node -> mL/min, optional
        Explicit inflow per inlet node; replaces the automatic inlets and split (arteries).
    outlet_pressure_mmhg : float or mapping node -> mmHg
        Pressure at the arterial outlets (gauge; default 0), behind the terminal resistance
        with outlet_rule "murray".
    outlet_rule : str
        ``"pressure"``: the outlets are held at that pressure; ``"murray"``: each drains
        through a terminal resistance giving it the r^3 share of the inflow across
        *bed_pressure_drop_mmhg* (module docstring).
    viscosity_pa_s : float
        Blood viscosity (default 3.5e-3 Pa s).
    fahraeus_lindqvist : bool
        Diameter-dependent apparent viscosity (Pries et al. 1992) instead of a constant.
    hematocrit : float
        Discharge hematocrit for the Fahraeus-Lindqvist option.
    veins : bool
        Also solve the venous tree (inflow = the arterial total, in proportion to r^3 at the
        venous terminals; outlets at the sigmoid/jugular ends at *venous_outlet_pressure_mmhg*).

    Returns
    -------
    FlowResult

    Raises
    ------
    InputError
        No arterial inlet or outlet could be found, or non-positive parameters.
    """
    if not total_flow_ml_min > 0 or not viscosity_pa_s > 0 or not 0 <= anterior_fraction <= 1:
        raise InputError("flow: total flow and viscosity must be positive, the anterior fraction in 0..1")
    if outlet_rule not in ("pressure", "murray") or not bed_pressure_drop_mmhg > 0:
        raise InputError("flow: outlet_rule must be 'pressure' or 'murray', the bed pressure drop positive")
    nodes, segs = graph.nodes, graph.segments
    cum, cumvol, vol = _all_segments(graph, viscosity_pa_s, fahraeus_lindqvist, hematocrit)
    res = np.array([c[-1] for c in cum])
    length = np.array([s.length_mm for s in segs])
    mu_eq = viscosity_pa_s
    r_eq = (8.0 * mu_eq * length * 1e-3 / (np.pi * res)) ** 0.25 * 1e3

    inflow: Dict[int, float] = {}
    outp: Dict[int, float] = {}
    outres: Dict[int, float] = {}
    inlet_names: Dict[int, str] = {}
    notes: List[str] = []
    has_art = any(s.system == "artery" for s in segs)
    if has_art:
        if inflow_ml_min:
            inflow.update({int(k): float(v) for k, v in inflow_ml_min.items()})
        else:
            named = graph.named_inlets("artery")
            if named:
                ant = [n for nm, n in sorted(named.items()) if graph.inlet_role(n) == "anterior"]
                post = [n for nm, n in sorted(named.items()) if n not in ant]
                inlet_names.update({n: nm for nm, n in named.items()})
                notes.append("inflow at the named inlets " + ", ".join(sorted(named)))
            else:
                inl = graph.inlets("artery")
                if not inl:
                    raise InputError("flow: no arterial inlet found (a terminal at the inferior end of the tree)")
                ant = [n for n in inl if graph.inlet_role(n) == "anterior"]
                post = [n for n in inl if n not in ant]
                inlet_names.update({n: "anterior" for n in ant})
                inlet_names.update({n: "posterior" for n in post})
                if any(s.name for s in segs):
                    notes.append("no named inlet (ICA, VA, basilar): inflow at the inferior terminals by size")
            fa = anterior_fraction if (ant and post) else (1.0 if ant else 0.0)
            for n in ant:
                inflow[n] = total_flow_ml_min * fa / len(ant)
            for n in post:
                inflow[n] = total_flow_ml_min * (1 - fa) / len(post)
        outs = [n for n in graph.terminals("artery") if n not in inflow]
        if not outs:
            raise InputError("flow: the arterial tree has no outlet terminal besides its inlets")
        for n in outs:
            outp[n] = float(outlet_pressure_mmhg[n]) if isinstance(outlet_pressure_mmhg, Mapping) \
                else float(outlet_pressure_mmhg)
        if outlet_rule == "murray":
            q_art = sum(v for n, v in inflow.items() if nodes[n].system == "artery")
            r3 = {n: _end_radius(graph, n) ** 3 for n in outs}
            total_r3 = sum(r3.values())
            for n in outs:
                outres[n] = bed_pressure_drop_mmhg * MMHG_PA * total_r3 / (q_art * ML_MIN_M3_S * r3[n])
    if veins and any(s.system == "vein" for s in segs):
        v_out = graph.outlets("vein")
        v_in = [n for n in graph.terminals("vein") if n not in set(v_out)]
        if v_out and v_in:
            total = sum(inflow.values()) if inflow else total_flow_ml_min
            w = np.array([nodes[n].radius_mm ** 3 for n in v_in])
            for n, wi in zip(v_in, w / w.sum()):
                inflow[n] = total * wi
            for n in v_out:
                outp[n] = venous_outlet_pressure_mmhg
        else:
            notes.append("veins: no sinus outlet or no cortical inlet found; venous flow not solved")

    # solve in SI: G in m^3/(Pa s); q in m^3/s; p in Pa
    p_pa, q_si, more = solve_network(graph, 1.0 / res,
                                     {n: v * MMHG_PA for n, v in outp.items() if n not in outres},
                                     {n: v * ML_MIN_M3_S for n, v in inflow.items()},
                                     {n: (1.0 / outres[n], outp[n] * MMHG_PA) for n in outres})
    notes.extend(more)
    flow = q_si / ML_MIN_M3_S
    # segments of a system that was not solved carry no flow
    flow_mm3_s = np.abs(flow) * 1000.0 / 60.0
    with np.errstate(divide="ignore", invalid="ignore"):
        velocity = np.where(vol > 0, flow_mm3_s * length / vol, 0.0)
    return FlowResult(graph=graph, pressure_mmhg=p_pa / MMHG_PA, flow_ml_min=flow, resistance_pa_s_m3=res,
                      radius_mm=r_eq, volume_mm3=vol, velocity_mm_s=velocity,
                      boundary_inflow_ml_min=inflow, outlet_pressure_mmhg=outp,
                      cumulative_resistance=cum, cumulative_volume_mm3=cumvol, notes=notes,
                      outlet_resistance_pa_s_m3=outres, inlet_names=inlet_names)


def _end_radius(graph: VesselGraph, node: int) -> float:
    """Radius of the vessel ending at a terminal *node*: median over its last few points (mm)."""
    k = graph.incident_segments(node)[0]
    s = graph.segments[k]
    r = s.radii[-5:] if s.end_node == node else s.radii[:5]
    return float(np.median(r))


FLOW_COLUMNS = ["branch_id", "start_node", "end_node", "length_mm", "radius_mm", "flow_ml_min",
                "pressure_start_mmhg", "pressure_end_mmhg", "system", "velocity_mm_s", "volume_mm3", "name"]


def flow_table(result: FlowResult) -> str:
    """flow.tsv text (docs/DESIGN.md columns first, then system, velocity, volume, name)."""
    rows = ["\t".join(FLOW_COLUMNS)]
    p = result.pressure_mmhg
    for k, s in enumerate(result.graph.segments):
        rows.append("\t".join([str(s.id), str(s.start_node), str(s.end_node), f"{s.length_mm:.6g}",
                               f"{result.radius_mm[k]:.6g}", f"{result.flow_ml_min[k]:.9g}",
                               f"{p[s.start_node]:.9g}", f"{p[s.end_node]:.9g}", s.system,
                               f"{result.velocity_mm_s[k]:.6g}", f"{result.volume_mm3[k]:.6g}", s.name]))
    return "\n".join(rows) + "\n"


def write_flow_tsv(result: FlowResult, path) -> None:
    """Write flow.tsv atomically."""
    write_text(path, flow_table(result))


def flow_polydata(result: FlowResult, extra_point_data=None, extra_cell_data=None):
    """The centerline model with point data ``Pressure_mmHg`` and cell data ``Flow_mL_min``,
    ``Velocity_mm_s``, ``PoiseuilleRadius_mm`` (plus any extra arrays)."""
    g = result.graph
    pdata = {"Pressure_mmHg": [result.pressure_along_mmhg(k) for k in range(len(g.segments))]}
    pdata.update(extra_point_data or {})
    cdata = {"Flow_mL_min": result.flow_ml_min, "Velocity_mm_s": result.velocity_mm_s,
             "PoiseuilleRadius_mm": result.radius_mm}
    cdata.update(extra_cell_data or {})
    return g.to_polydata(point_data=pdata, cell_data=cdata,
                         node_data={"Pressure_mmHg": result.pressure_mmhg})
