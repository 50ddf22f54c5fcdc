"""Dye transport on the Poiseuille network: artificial angiography.

A bolus of dye enters at the arterial inlets and is carried by the steady segment flows.
Each segment is a plug-flow delay line: what enters its upstream end leaves the downstream
end one transit time later, tau = V / |Q| (lumen volume over flow, i.e. length over mean
velocity Q / (pi r^2) for a uniform tube). At a junction the incoming streams mix perfectly,
weighted by their flows. Because the flow graph is acyclic (flow runs down the pressure
gradient), nodes are processed once in order of decreasing pressure, and the concentration
at every node is carried exactly as a piecewise-constant function of time (a sum of steps):
the scheme is the exact upwind solution, with no numerical diffusion and no CFL limit.
Sampling happens only at the output times (default every 0.1 s over 10 s), so mass is
conserved to round-off and arrival times are exact (the sampled arrival is late by less
than one step).

Veins (optional): the venous inlets receive the flow-weighted mixture of the arterial
outflow delayed by a lumped capillary transit time (default 3 s, about the cerebral mean
transit time of perfusion imaging); mass is then conserved per system.

References
----------
Hsu C-Y et al. Technologies 2015, 3(2):126-141. doi:10.3390/technologies3020126 (the
artificial angiography of their network model, 0.1 s steps over 10 s)
"""

from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np

from BrainMeshLib.core.atomic import write_text

from BrainMeshLib.flow.network import FlowResult
from BrainMeshLib.flow.network import flow_polydata


class StepSignal:
    """c(t) = sum_k jump_k * [t >= time_k]: a piecewise-constant concentration history."""

    __slots__ = ("times", "jumps")

    def __init__(self, times=(), jumps=()):
        self.times = np.asarray(times, float)
        self.jumps = np.asarray(jumps, float)

    @staticmethod
    def mix(parts, t_end: float) -> "StepSignal":
        """Weighted sum of (weight, signal, delay) parts, steps after *t_end* dropped."""
        ts = [s.times + d for w, s, d in parts if len(s.times)]
        js = [w * s.jumps for w, s, d in parts if len(s.times)]
        if not ts:
            return StepSignal()
        t = np.concatenate(ts)
        j = np.concatenate(js)
        keep = t <= t_end
        t, j = t[keep], j[keep]
        if len(t) == 0:
            return StepSignal()
        u, inv = np.unique(t, return_inverse=True)
        return StepSignal(u, np.bincount(inv, weights=j))

    def at(self, t) -> np.ndarray:
        """Concentration at times *t* (any shape)."""
        t = np.asarray(t, float)
        if len(self.times) == 0:
            return np.zeros_like(t)
        return (self.jumps * (t[..., None] >= self.times)).sum(axis=-1)

    def integral(self, a, b) -> np.ndarray:
        """int_a^b c(t) dt, element-wise for arrays a, b."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        if len(self.times) == 0:
            return np.zeros(np.broadcast(a, b).shape)
        fa = np.maximum(0.0, a[..., None] - self.times)
        fb = np.maximum(0.0, b[..., None] - self.times)
        return (self.jumps * (fb - fa)).sum(axis=-1)

    def first_positive_time(self) -> float:
        """Earliest time the concentration becomes positive (NaN if never)."""
        if len(self.times) == 0:
            return float("nan")
        c = np.cumsum(self.jumps)
        pos = np.flatnonzero(c > 1e-15)
        return float(self.times[pos[0]]) if len(pos) else float("nan")


@dataclass
class DyeResult:
    """Concentration histories of a dye run.

    Attributes
    ----------
    times_s : ndarray (n_times,)
        Sample times.
    segment_concentration : ndarray (n_times, n_segments)
        Mean concentration in each segment's lumen (dye volume / lumen volume).
    point_concentration : list of ndarray (n_times, n_points) per segment
        Concentration at each centerline point (for the animation).
    node_signal : list of StepSignal
        Exact concentration history at every node.
    arrival_time_s : ndarray (n_nodes,)
        Exact first arrival of dye at every node (NaN: not within the run).
    transit_time_s : ndarray (n_segments,)
        Plug-flow transit time of each segment (inf for no flow).
    mass_in_network : dict system -> ndarray (n_times,)
        Dye volume (concentration x mm^3) held in the lumen of each system.
    mass_injected, mass_out : dict system -> ndarray (n_times,)
        Cumulative dye volume in through the inlets and out through the outlets.
    """

    flow: FlowResult
    times_s: np.ndarray
    segment_concentration: np.ndarray
    point_concentration: List[np.ndarray]
    node_signal: List[StepSignal]
    arrival_time_s: np.ndarray
    transit_time_s: np.ndarray
    mass_in_network: Dict[str, np.ndarray] = field(default_factory=dict)
    mass_injected: Dict[str, np.ndarray] = field(default_factory=dict)
    mass_out: Dict[str, np.ndarray] = field(default_factory=dict)

    def mass_balance_error(self, system: str = "artery") -> float:
        """max_t |in network - (injected - out)| relative to the total injected."""
        inj = self.mass_injected.get(system)
        if inj is None or inj[-1] <= 0:
            return 0.0
        err = self.mass_in_network[system] - (inj - self.mass_out[system])
        return float(np.max(np.abs(err)) / inj[-1])


def run_dye(flow: FlowResult, duration_s: float = 10.0, dt_s: float = 0.1, bolus_s: float = 1.0,
            bolus_start_s: float = 0.0, concentration: float = 1.0, veins: bool = True,
            capillary_transit_s: float = 3.0,
            inlet_concentration: Optional[Dict[int, float]] = None) -> DyeResult:
    """Advect a dye bolus through the network of a flow solution.

    Parameters
    ----------
    flow : FlowResult
        From :func:`BrainMeshLib.flow.network.solve_flow`.
    duration_s, dt_s : float
        Length of the run and output step (s); samples at 0, dt, ..., duration.
    bolus_s, bolus_start_s, concentration : float
        The inlet concentration is *concentration* from bolus_start_s for bolus_s seconds.
    veins : bool
        Also carry the dye through the venous tree (see the module docstring).
    capillary_transit_s : float
        Lumped delay from the arterial outlets to the venous inlets (s).
    inlet_concentration : mapping node -> float, optional
        Bolus concentration per arterial inlet node (default *concentration* at every inlet;
        inlets not listed get none).

    Returns
    -------
    DyeResult
    """
    if not (duration_s > 0 and dt_s > 0 and bolus_s >= 0):
        raise ValueError("duration and time step must be positive")
    g = flow.graph
    n_nodes, n_seg = len(g.nodes), len(g.segments)
    times = np.arange(int(round(duration_s / dt_s)) + 1) * dt_s
    t_end = times[-1] + 1e-9
    q = np.nan_to_num(flow.flow_ml_min) * 1000.0 / 60.0          # mm^3/s, signed
    absq = np.abs(q)
    with np.errstate(divide="ignore"):
        tau = np.where(absq > 0, flow.volume_mm3 / np.where(absq > 0, absq, 1.0), np.inf)
    up = np.array([s.start_node if q[k] >= 0 else s.end_node for k, s in enumerate(g.segments)])
    down = np.array([s.end_node if q[k] >= 0 else s.start_node for k, s in enumerate(g.segments)])
    incoming: List[List[int]] = [[] for _ in range(n_nodes)]
    for k in range(n_seg):
        if absq[k] > 0:
            incoming[down[k]].append(k)

    unit = np.array([1.0, -1.0])
    art_in = [n for n in flow.boundary_inflow_ml_min if g.nodes[n].system == "artery"]
    vein_in = [n for n in flow.boundary_inflow_ml_min if g.nodes[n].system == "vein"]
    art_out = [n for n in flow.outlet_pressure_mmhg if g.nodes[n].system == "artery"]
    vein_out = [n for n in flow.outlet_pressure_mmhg if g.nodes[n].system == "vein"]
    signal: List[Optional[StepSignal]] = [None] * n_nodes
    pressure = np.nan_to_num(flow.pressure_mmhg, nan=-np.inf)

    def propagate(system: str, sources: Dict[int, StepSignal]) -> None:
        order = [n.id for n in g.nodes if n.system == system]
        order.sort(key=lambda i: -pressure[i])
        for i in order:
            if i in sources:
                signal[i] = sources[i]
                continue
            ks = incoming[i]
            if not ks:
                signal[i] = StepSignal()
                continue
            w = absq[ks] / absq[ks].sum()
            signal[i] = StepSignal.mix([(w[j], signal[up[k]], tau[k]) for j, k in enumerate(ks)], t_end)

    if inlet_concentration is None:
        inlet_concentration = {n: concentration for n in art_in}
    propagate("artery", {n: StepSignal([bolus_start_s, bolus_start_s + bolus_s],
                                       unit * inlet_concentration.get(n, 0.0)) for n in art_in})
    if veins and vein_in:
        net_out = flow.node_net_outflow_ml_min()
        qo = np.array([-net_out[n] for n in art_out])
        tot = qo.sum()
        mixed = StepSignal.mix([(qo[j] / tot, signal[n], capillary_transit_s) for j, n in enumerate(art_out)],
                               t_end) if tot > 0 else StepSignal()
        propagate("vein", {n: mixed for n in vein_in})
    for i in range(n_nodes):
        if signal[i] is None:
            signal[i] = StepSignal()

    # ---- sampling: segment means, point values, masses
    seg_c = np.zeros((len(times), n_seg))
    point_c: List[np.ndarray] = []
    for k, s in enumerate(g.segments):
        npts = len(s.points)
        if not np.isfinite(tau[k]):
            point_c.append(np.zeros((len(times), npts)))
            continue
        sig = signal[up[k]]
        seg_c[:, k] = sig.integral(times - tau[k], times) / tau[k]
        # cumulative lumen volume from the upstream end -> delay of each point
        v = flow.cumulative_volume_mm3[k]
        if up[k] != s.start_node:
            v = v[-1] - v
        delay = v / absq[k]
        point_c.append(sig.at(times[:, None] - delay[None, :]))
    arrival = np.array([sig.first_positive_time() for sig in signal])

    mass_net: Dict[str, np.ndarray] = {}
    mass_in: Dict[str, np.ndarray] = {}
    mass_out: Dict[str, np.ndarray] = {}
    net = flow.node_net_outflow_ml_min() * 1000.0 / 60.0
    for system, ins, outs in (("artery", art_in, art_out), ("vein", vein_in if veins else [], vein_out)):
        members = [k for k, s in enumerate(g.segments) if s.system == system]
        if not members:
            continue
        mass_net[system] = seg_c[:, members] @ flow.volume_mm3[members]
        mass_in[system] = sum((flow.boundary_inflow_ml_min[n] * 1000.0 / 60.0) * signal[n].integral(0.0 * times, times)
                              for n in ins) if ins else np.zeros(len(times))
        mass_out[system] = sum((-net[n]) * signal[n].integral(0.0 * times, times) for n in outs) \
            if outs else np.zeros(len(times))
    return DyeResult(flow=flow, times_s=times, segment_concentration=seg_c, point_concentration=point_c,
                     node_signal=signal, arrival_time_s=arrival, transit_time_s=tau,
                     mass_in_network=mass_net, mass_injected=mass_in, mass_out=mass_out)


def dye_table(result: DyeResult) -> str:
    """dye.tsv text: time_s branch_id concentration (one row per time and segment)."""
    ids = np.array([s.id for s in result.flow.graph.segments])
    t = np.repeat(result.times_s, len(ids))
    b = np.tile(ids, len(result.times_s))
    c = result.segment_concentration.ravel()
    import io
    buf = io.StringIO()
    buf.write("time_s\tbranch_id\tconcentration\n")
    np.savetxt(buf, np.c_[t, b, c], fmt=["%.6g", "%d", "%.9g"], delimiter="\t")
    return buf.getvalue()


def write_dye_tsv(result: DyeResult, path) -> None:
    """Write dye.tsv atomically."""
    write_text(path, dye_table(result))


def dye_polydata(result: DyeResult):
    """The centerline model with one point array per output time, ``Concentration_t000`` ...
    (index i is time i * dt; the times are in the field array ``TimeValues``), for animation."""
    from vtk.util import numpy_support
    width = max(3, len(str(len(result.times_s) - 1)))
    pdata = {f"Concentration_t{i:0{width}d}": [pc[i] for pc in result.point_concentration]
             for i in range(len(result.times_s))}
    poly = flow_polydata(result.flow, extra_point_data=pdata)
    arr = numpy_support.numpy_to_vtk(np.ascontiguousarray(result.times_s), deep=True)
    arr.SetName("TimeValues")
    poly.GetFieldData().AddArray(arr)
    return poly
