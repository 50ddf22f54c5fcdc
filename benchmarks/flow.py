"""Benchmark: Poiseuille network flow and a 10 s dye run on the chris_MRA tree, the phantom and a 2047-segment tree.

Prints one JSON object. Targets: flow solve <= 1 s, dye run (10 s in 0.1 s steps)
<= 10 s on 2 cores. Side by side with two textbook peers on the same networks: a dense
numpy solve of the same nodal system, and a first-order finite-volume upwind transport
(4 cells per segment, explicit, CFL = 1), reporting their time, mass error and arrival error.

Usage: .venv/bin/python benchmarks/flow.py [--centerlines FILE.vtp] [--no-phantom]
(the real tree: the centerlines.vtp given, else the vessel stage is run on chris_MRA; the
phantom is written at 2 mm into a temporary folder).
"""

import argparse
import time

import numpy as np
from scipy.sparse import coo_matrix

from _measure import chris_graph, phantom_graph, report, timed  # noqa: E402  (also sets sys.path)
from BrainMeshLib.flow.dye import run_dye  # noqa: E402
from BrainMeshLib.flow.network import MMHG_PA, ML_MIN_M3_S, solve_flow  # noqa: E402
from BrainMeshLib.vessels.graph import VesselGraph, synthetic_tree  # noqa: E402


def dense_peer(graph, flow):
    """The same nodal system solved densely (numpy.linalg.solve): time and max pressure difference."""
    n = len(graph.nodes)
    a = np.array([s.start_node for s in graph.segments])
    b = np.array([s.end_node for s in graph.segments])
    g = 1.0 / flow.resistance_pa_s_m3
    t0 = time.perf_counter()
    lap = np.zeros((n, n))
    np.add.at(lap, (a, a), g)
    np.add.at(lap, (b, b), g)
    np.add.at(lap, (a, b), -g)
    np.add.at(lap, (b, a), -g)
    q = np.zeros(n)
    for i, v in flow.boundary_inflow_ml_min.items():
        q[i] = v * ML_MIN_M3_S
    fixed = np.array(sorted(flow.outlet_pressure_mmhg), dtype=int)
    p = np.zeros(n)
    p[fixed] = [flow.outlet_pressure_mmhg[i] * MMHG_PA for i in fixed]
    free = np.setdiff1d(np.arange(n), fixed)
    p[free] = np.linalg.solve(lap[np.ix_(free, free)], q[free] - lap[np.ix_(free, fixed)] @ p[fixed])
    dt = time.perf_counter() - t0
    ok = np.isfinite(flow.pressure_mmhg)
    return {"seconds": dt, "max_pressure_difference_mmhg": float(np.max(np.abs(p[ok] / MMHG_PA - flow.pressure_mmhg[ok])))}


def upwind_peer(graph, flow, duration_s=10.0, bolus_s=1.0, cells_per_segment=4):
    """Explicit first-order finite-volume upwind transport with CFL = 1 (the textbook scheme)."""
    t0 = time.perf_counter()
    q = np.nan_to_num(flow.flow_ml_min) * 1000 / 60                    # mm^3/s
    absq = np.abs(q)
    live = np.flatnonzero(absq > 0)
    nseg = len(graph.segments)
    m = cells_per_segment
    vol = np.repeat(flow.volume_mm3 / m, m)                            # cell volumes
    cell = lambda k, j: k * m + j                                      # noqa: E731  j=0 upstream end
    up = np.array([s.start_node if q[k] >= 0 else s.end_node for k, s in enumerate(graph.segments)])
    down = np.array([s.end_node if q[k] >= 0 else s.start_node for k, s in enumerate(graph.segments)])
    rows, cols, vals = [], [], []
    for k in live:                                                     # inside a segment
        for j in range(m):
            rows.append(cell(k, j)); cols.append(cell(k, j)); vals.append(-absq[k])
            if j:
                rows.append(cell(k, j)); cols.append(cell(k, j - 1)); vals.append(absq[k])
    into = {}
    for k in live:
        into.setdefault(down[k], []).append(k)
    inlets = set(n for n in flow.boundary_inflow_ml_min if graph.nodes[n].system == "artery")
    src = np.zeros(nseg * m)
    for k in live:                                                     # junction mixing
        node = up[k]
        if node in inlets:
            src[cell(k, 0)] = absq[k]
            continue
        feeders = into.get(node, [])
        tot = sum(absq[f] for f in feeders)
        for f in feeders:
            rows.append(cell(k, 0)); cols.append(cell(f, m - 1)); vals.append(absq[k] * absq[f] / tot)
    art = np.array([graph.segments[k // m].system == "artery" for k in range(nseg * m)])
    op = coo_matrix((vals, (rows, cols)), shape=(nseg * m,) * 2).tocsr()
    with np.errstate(divide="ignore"):
        dt = float(np.min(vol[np.repeat(absq, m) > 0] / np.repeat(absq, m)[np.repeat(absq, m) > 0]))
    steps = int(np.ceil(duration_s / dt))
    dt = duration_s / steps
    c = np.zeros(nseg * m)
    injected = outflow = 0.0
    outlets = [k for k in live if graph.nodes[down[k]].degree == 1 and graph.segments[k].system == "artery"]
    out_cells = np.array([cell(k, m - 1) for k in outlets], dtype=int)
    arrival = {}
    for i in range(steps):
        t = i * dt
        cin = 1.0 if t < bolus_s else 0.0
        injected += dt * cin * sum(flow.boundary_inflow_ml_min[n] * 1000 / 60 for n in inlets)
        outflow += dt * float(np.sum(absq[outlets] * c[out_cells]))
        c = c + dt * (op @ c + src * cin) / vol
        for k, oc in zip(outlets, out_cells):
            if k not in arrival and c[oc] > 1e-6:
                arrival[k] = t + dt
    held = float(np.sum(c[art] * vol[art]))
    seconds = time.perf_counter() - t0
    return {"seconds": seconds, "steps": steps, "mass_error": abs(held - (injected - outflow)) / max(injected, 1e-300),
            "arrival": arrival}


def bench(name, graph):
    flow, t_flow = timed(solve_flow, graph)
    dye, t_dye = timed(run_dye, flow, duration_s=10.0, dt_s=0.1)
    peer_solve = dense_peer(graph, flow)
    peer_fv = upwind_peer(graph, flow)
    # arrival at arterial outlets: exact (ours) vs the finite-volume peer
    diffs = [abs(t_fv - dye.arrival_time_s[(graph.segments[k].end_node if flow.flow_ml_min[k] >= 0
                                             else graph.segments[k].start_node)])
             for k, t_fv in peer_fv.pop("arrival").items()]
    return {"tree": name, "segments": len(graph.segments), "nodes": len(graph.nodes),
            "flow_seconds": round(t_flow, 4), "dye_seconds": round(t_dye, 4),
            "junction_mass_error": flow.junction_mass_error(),
            "inflow_ml_min": flow.total_inflow_ml_min("artery"), "outflow_ml_min": flow.total_outflow_ml_min("artery"),
            "dye_mass_error": dye.mass_balance_error("artery"),
            "targets_met": {"flow_le_1s": t_flow <= 1.0, "dye_le_10s": t_dye <= 10.0},
            "peer_dense_solve": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in peer_solve.items()},
            "peer_fv_upwind": {**{k: (round(v, 4) if k == "seconds" else v) for k, v in peer_fv.items()},
                               "outlet_arrival_difference_s_median": float(np.median(diffs)) if diffs else None}}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--centerlines", default=None, help="centerlines.vtp of the real tree (default: run the "
                                                          "vessel stage on chris_MRA)")
    ap.add_argument("--no-phantom", action="store_true", help="leave out the phantom tree")
    args = ap.parse_args()
    results = []
    name, graph, vessel_seconds = chris_graph(args.centerlines)
    if graph is not None:
        results.append({**bench(name, graph), "vessel_stage_seconds": vessel_seconds})
    if not args.no_phantom:
        results.append(bench("phantom", phantom_graph()))
    results.append(bench("synthetic_2047", VesselGraph.from_polydata(synthetic_tree(generations=10, bend_mm=1.0))))
    report("flow", results)


if __name__ == "__main__":
    main()
