"""Shared by the slow phantom naming tests: the vessel stage on a phantom, scored against its truth.

Score: the share of the truth centerline points of the circle of Willis arteries (densified
to 0.5 mm, in the MRA frame the stage writes in) that have an output centerline point within
2 mm carrying the same name (docs/validation.md).
"""

import json

import numpy as np
from scipy.spatial import cKDTree

from BrainMeshLib.core.progress import silent
from BrainMeshLib.phantom.vessels import densify
from BrainMeshLib.phantom.writer import write_phantom
from BrainMeshLib.vessels.anatomy import CIRCLE_OF_WILLIS
from BrainMeshLib.vessels.graph import read_graph
from BrainMeshLib.workflow.vessel_stage import run_vessels


def stage_on_phantom(out_dir, seed: int, spacing_mm: float) -> dict:
    """Write the phantom, run the vessel stage on its MRA and MRV; the graphs and the score."""
    ph = out_dir / "phantom"
    write_phantom(ph, seed=seed, spacing_mm=spacing_mm, progress=silent())
    result = run_vessels(ph / "MRA.nii.gz", ph / "MRV.nii.gz", out_dir / "out", progress=silent())
    graph = read_graph(result["paths"]["centerlines"])
    truth = read_graph(ph / "truth" / "centerlines.vtp")
    m = np.array(json.loads((ph / "truth" / "transforms.json").read_text(encoding="utf-8"))["MRA"]["matrix"])
    per_name = {}
    pts = {nm: [] for nm in CIRCLE_OF_WILLIS}
    for s in truth.segments:
        if s.name in pts:
            pts[s.name].append(densify(s.points @ m[:3, :3].T + m[:3, 3], 0.5))
    for nm, p in pts.items():
        if not p:
            continue
        p = np.vstack(p)
        mine = [s.points for s in graph.segments if s.name == nm]
        if mine:
            d, _ = cKDTree(np.vstack([densify(q, 0.5) for q in mine])).query(p)
            per_name[nm] = (int(np.count_nonzero(d <= 2.0)), len(p))
        else:
            per_name[nm] = (0, len(p))
    hit = sum(h for h, _ in per_name.values())
    total = sum(n for _, n in per_name.values())
    return {"result": result, "graph": graph, "per_name": per_name, "accuracy": hit / max(total, 1),
            "seed": seed, "spacing_mm": spacing_mm}


def pieces(graph, system: str):
    """Connected centerline pieces of one system: [(segments, length_mm)], largest first."""
    out = []
    for c in graph.components():
        if graph.segments[c[0]].system == system:
            out.append((len(c), sum(graph.segments[k].length_mm for k in c)))
    return out
