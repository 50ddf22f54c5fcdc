"""Benchmark: structured hexahedral vessel meshing (time, cells, coverage, quality, volume).

Prints one JSON object: for the tree of chris_MRA (the vessel stage run on it, or
--centerlines FILE.vtp), the phantom tree and a 127-bifurcation synthetic tree, the wall-clock seconds of build_hexmesh, hexahedra, segments and
bifurcations meshed, worst scaled Jacobian (Verdict, vtkMeshQuality), lumen volume over the
tube volume, and peak RSS. There is no open structured-hexahedral vessel mesher in this
environment to run side by side (VMTK meshes tetrahedra); the paper reports none either.

Usage: .venv/bin/python benchmarks/hexmesh.py [--centerlines FILE.vtp] [--no-phantom]
"""

import argparse

from _measure import chris_graph, phantom_graph, report, timed  # noqa: E402  (also sets sys.path)
from BrainMeshLib.vessels.graph import VesselGraph, synthetic_tree  # noqa: E402
from BrainMeshLib.hexmesh.quality import scaled_jacobian, skew  # noqa: E402
from BrainMeshLib.hexmesh.builder import build_hexmesh  # noqa: E402


def bench(name, graph):
    r, seconds = timed(build_hexmesh, graph)
    sj, sk = scaled_jacobian(r.grid), skew(r.grid)
    return {"tree": name, "segments": r.segments_total, "seconds": round(seconds, 2),
            "hexahedra": r.grid.GetNumberOfCells(), "points": r.grid.GetNumberOfPoints(),
            "segments_meshed": r.segments_meshed, "bifurcations_meshed": r.junctions_meshed,
            "bifurcations": r.junctions_total, "min_scaled_jacobian": float(sj.min()),
            "mean_scaled_jacobian": float(sj.mean()), "max_skew": float(sk.max()),
            "lumen_volume_mm3": r.lumen_volume_mm3, "tube_volume_mm3": r.tube_volume_mm3,
            "lumen_over_tube": r.lumen_volume_mm3 / r.tube_volume_mm3, "notes": r.notes}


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
    results.append(bench("synthetic_255", VesselGraph.from_polydata(synthetic_tree(generations=7, bend_mm=0.5))))
    report("hexmesh", results,
           peer="none available (no open structured-hex vessel mesher; VMTK meshes tetrahedra)")


if __name__ == "__main__":
    main()
