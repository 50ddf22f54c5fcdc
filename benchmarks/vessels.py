"""Benchmark of the vessel stage: per-stage time and peak memory; vesselness vs skimage frangi.

Usage: .venv/bin/python benchmarks/vessels.py [--mra PATH] [--phantom DIR] [--skip-run]
Prints one JSON document. Targets: whole vessel stage <= 180 s and <= 8 GB on 2 cores.
Also times the review loop (run_vessels_from_labels on the labels the run wrote).
"""

import argparse
import json
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "BrainMeshModule"), str(ROOT / "VesselModule")]

import numpy as np  # noqa: E402
import SimpleITK as sitk  # noqa: E402


def _peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def timed(fn, *a, **k):
    t = time.perf_counter()
    out = fn(*a, **k)
    return out, time.perf_counter() - t


def run_stage(mra, out):
    from BrainMeshLib.core.progress import Progress
    marks = []

    def cb(stage, fraction, message):
        marks.append((time.perf_counter(), stage, message))
    prog = Progress(callback=cb, quiet=True)
    from BrainMeshLib.workflow.vessel_stage import run_vessels
    res, dt = timed(run_vessels, mra, None, out, progress=prog)
    stages = {}
    for (t0, s0, _), (t1, _, _) in zip(marks[:-1], marks[1:]):
        stages[s0] = stages.get(s0, 0.0) + (t1 - t0)
    # the review loop (Slicer "Update"): everything downstream of the written labels again
    from BrainMeshLib.workflow.vessel_stage import run_vessels_from_labels
    review, dt_review = timed(run_vessels_from_labels, res["paths"]["labels"], Path(out) / "review")
    return {"seconds": round(dt, 1), "peak_rss_gb": round(_peak_gb(), 2),
            "per_stage_seconds": {k: round(v, 1) for k, v in stages.items()},
            "branches": len(res["rows"]), "volumes_ml": res["summary"]["volumes_ml"],
            "sinus_notes": [n for n in res["summary"]["notes"] if n.startswith("sinus kept")],
            "review_from_labels_seconds": round(dt_review, 1), "review_branches": len(review["rows"])}


def vesselness_side_by_side(mra_path, truth_mask=None):
    from BrainMeshLib.vessels.vesselness import skimage_frangi, vesselness
    img = sitk.ReadImage(str(mra_path), sitk.sitkFloat32)
    ours, t_ours = timed(vesselness, img)
    ref, t_ref = timed(skimage_frangi, img)
    out = {"voxels": int(np.prod(img.GetSize())), "ours_seconds": round(t_ours, 1),
           "skimage_frangi_seconds": round(t_ref, 1), "time_ratio_skimage_over_ours": round(t_ref / t_ours, 2)}
    if truth_mask is not None:
        t = sitk.GetArrayViewFromImage(truth_mask) > 0
        for name, v in (("ours", ours), ("skimage", ref)):
            a = sitk.GetArrayViewFromImage(v)
            best = 0.0
            for thr in (0.05, 0.1, 0.2, 0.3):
                m = a > thr * a.max()
                best = max(best, 2 * np.count_nonzero(m & t) / max(1, m.sum() + t.sum()))
            out[f"dice_{name}_best_threshold"] = round(best, 3)
    return out


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--mra", default=str(ROOT.parent / "shared/data/chris_ccbync/chris_MRA.nii.gz"))
    p.add_argument("--phantom", default=None, help="phantom folder (MRA.nii.gz, truth/) for vesselness Dice")
    p.add_argument("--out", default="/tmp/brainmesh_bench_vessels")
    p.add_argument("--large-only", action="store_true", help="only the 512x512x160 run (needs --phantom)")
    a = p.parse_args(argv)
    report = {}
    if a.phantom:
        # a 512 x 512 x 160 phantom-like MRA: the phantom's MRA slab resampled (linear) onto a
        # finer grid of that size
        ph = Path(a.phantom)
        mra = sitk.ReadImage(str(ph / "MRA.nii.gz"), sitk.sitkFloat32)
        extent = np.array(mra.GetSize()) * np.array(mra.GetSpacing())
        size = (512, 512, 160)
        ref = sitk.Image(size, sitk.sitkFloat32)
        ref.SetSpacing(tuple(float(e / n) for e, n in zip(extent, size)))
        ref.SetOrigin(mra.GetOrigin())
        ref.SetDirection(mra.GetDirection())
        large = sitk.Resample(mra, ref, sitk.Transform(), sitk.sitkLinear, 0.0)
        path = Path(a.out) / "MRA_512x512x160.nii.gz"
        path.parent.mkdir(parents=True, exist_ok=True)
        sitk.WriteImage(large, str(path))
        del large
        report["phantom_MRA_512x512x160"] = run_stage(path, Path(a.out) / "large")
        report["phantom_MRA_512x512x160"]["spacing_mm"] = [round(x, 3) for x in ref.GetSpacing()]
        if a.large_only:
            print(json.dumps(report, indent=2))
            return
    report.update({"chris_MRA": run_stage(a.mra, Path(a.out) / "chris"),
                   "vesselness_chris": vesselness_side_by_side(a.mra)})
    if a.phantom:
        sys.path.insert(0, str(ROOT / "Testing"))
        from BrainMeshLib.io.vtkio import read_mesh
        from test_vessel_segmentation import rasterize, t1_to, truth_tubes
        ph = Path(a.phantom)
        mra = sitk.ReadImage(str(ph / "MRA.nii.gz"))
        truth = rasterize(truth_tubes(read_mesh(ph / "truth" / "centerlines.vtp"), t1_to(ph, "MRA")), mra, 0)
        report["vesselness_phantom"] = vesselness_side_by_side(ph / "MRA.nii.gz", truth)
        report["phantom_MRA"] = run_stage(ph / "MRA.nii.gz", Path(a.out) / "phantom")
    report["targets"] = {"seconds": 180, "peak_rss_gb": 8}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
