"""Benchmark: label map (1 mm head) -> all compartment surfaces -> tetrahedral head mesh.

Prints one JSON object: wall time of each step (s), peak resident memory (MiB), sizes and the
quality figures; CPU seconds beside the wall times (other jobs share these 2 cores: the
load average before and after is printed). Target: at most 40 s on 2 cores from labels to the tet mesh
(brain2mesh reports under 40 s). Input: the phantom's truth labels at 1 mm (made once into
benchmarks/_output/phantom_1mm), or a label map given with --labels.

    .venv/bin/python benchmarks/meshing.py [--labels FILE] [--spacing 1.0] [--mesher gmsh|tetgen] [--improve]
                                           [--surfaces DIR] [--interior-growth G|none]

The per-surface work runs on BRAINMESH_THREADS threads (default: the cores; printed as
"threads"; the remeshing in as many child processes, whose CPU time is in surfaces_cpu_s):
``BRAINMESH_THREADS=1`` runs it one surface at a time in this process, for a side-by-side run.

--surfaces DIR meshes the surfaces saved there (<name>.vtp, e.g. a surfaces engineer's fixtures)
instead of extracting them, to time the tet step alone. --interior-growth sets the graded
interior of the Gmsh tetrahedra (mm per mm; ``none``: the surface sizes throughout;
default volume_mesh.INTERIOR_GROWTH). The bad tetrahedra are split by cause
(mesh_quality.bad_tetrahedra_causes): on a surface triangle over the radius-edge bound (no
mesher can help), shortest edge a surface edge, or the mesher's own.

No peer runs side by side: brain2mesh/iso2mesh need MATLAB or Octave, which are not on
these machines; its published figure is quoted instead.
"""

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "BrainMeshModule"))


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (TetGen and MMG3D run in one)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--labels", default=None, help="label map (default: phantom truth at --spacing)")
    ap.add_argument("--spacing", type=float, default=1.0, help="phantom voxel size, mm (default 1)")
    ap.add_argument("--improve", action="store_true",
                    help="TetGen -pY then MMG3D on the tetrahedra off the bounds (volume_mesh.improve_quality)")
    ap.add_argument("--mesher", default="gmsh", choices=("gmsh", "tetgen"),
                    help="volume_mesh.tetrahedralize mesher (default gmsh)")
    ap.add_argument("--surfaces", default=None,
                    help="folder of <name>.vtp surfaces to mesh instead of extracting them from the labels")
    ap.add_argument("--interior-growth", default=None,
                    help="graded interior growth (mm per mm), 'none' for the ungraded interior "
                         "(default volume_mesh.INTERIOR_GROWTH)")
    args = ap.parse_args()
    import SimpleITK as sitk
    from BrainMeshLib.volume_mesh.quality import bad_tetrahedra_causes, mesh_quality
    from BrainMeshLib.core.parallel import thread_count
    from BrainMeshLib.core.progress import silent
    from BrainMeshLib.surfaces.checks import check_surfaces
    from BrainMeshLib.surfaces.extraction import extract_surfaces
    from BrainMeshLib.volume_mesh.grids import grid_arrays
    from BrainMeshLib.volume_mesh.tetrahedra import INTERIOR_GROWTH, mesh_notes, tetrahedralize
    growth = INTERIOR_GROWTH if args.interior_growth is None else \
        (None if args.interior_growth.lower() == "none" else float(args.interior_growth))

    if args.labels is None:
        from BrainMeshLib.phantom.writer import write_phantom
        folder = ROOT / "benchmarks" / "_output" / f"phantom_{args.spacing:g}mm"
        path = folder / "truth" / "labels.nii.gz"
        if not path.is_file():
            write_phantom(folder, seed=0, spacing_mm=args.spacing, progress=silent())
    else:
        path = Path(args.labels)
    labels = sitk.ReadImage(str(path), sitk.sitkUInt8)
    load0 = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), _cpu_s()
    if args.surfaces:
        from BrainMeshLib.io.vtkio import read_mesh
        surfaces = {p.stem: read_mesh(p) for p in sorted(Path(args.surfaces).glob("*.vtp"))}
    else:
        surfaces = extract_surfaces(labels)
    t1, c1 = time.perf_counter(), _cpu_s()
    grid = tetrahedralize(surfaces, labels, improve=args.improve, mesher=args.mesher, interior_growth=growth)
    t2, c2 = time.perf_counter(), _cpu_s()
    checks = check_surfaces(surfaces)
    t3 = time.perf_counter()
    rows = {r["measure"]: r for r in mesh_quality(grid, labels)}
    nodes, elems, _ = grid_arrays(grid)
    causes = bad_tetrahedra_causes(nodes, elems, {n: p for n, p in surfaces.items()
                                                  if n not in ("arteries", "veins")})
    print(json.dumps({
        "benchmark": "meshing",
        "labels": str(path), "surfaces_from": args.surfaces or "extracted", "size": list(labels.GetSize()), "spacing_mm": list(labels.GetSpacing()),
        "surfaces_s": round(t1 - t0, 2), "tetrahedra_s": round(t2 - t1, 2),
        "labels_to_tet_mesh_s": round(t2 - t0, 2), "target_s": 40.0,
        "surfaces_cpu_s": round(c1 - c0, 2), "tetrahedra_cpu_s": round(c2 - c1, 2),
        "load_average_1min": [round(load0, 2), round(os.getloadavg()[0], 2)],
        "threads": thread_count(),
        "improve": bool(args.improve), "mesher": args.mesher, "interior_growth": growth,
        "mesh_notes": mesh_notes(grid),
        "checks_s": round(t3 - t2, 2),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "peak_rss_mesher_child_mib": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1),
        "surface_triangles": int(sum(p.GetNumberOfPolys() for p in surfaces.values())),
        "tetrahedra": int(grid.GetNumberOfCells()),
        "fraction_radius_edge_ok": rows["radius_edge_ratio"]["fraction_ok"],
        "fraction_dihedral_ok": rows["min_dihedral_deg"]["fraction_ok"],
        "fraction_both_ok": rows["both_bounds"]["fraction_ok"],
        "bad_tetrahedra_by_cause": {k: int(v.sum()) for k, v in causes.items()},
        "volume_errors": {k[len("volume_error_"):]: round(v["mean"], 4) for k, v in rows.items()
                          if k.startswith("volume_error_")},
        "surface_checks_ok": checks["ok"],
        "peer": "brain2mesh (MATLAB) not runnable here; published: < 40 s from labels",
    }))


if __name__ == "__main__":
    main()
