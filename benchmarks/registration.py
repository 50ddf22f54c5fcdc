"""Benchmark of rigid registration: time, peak memory and TRE per pair, side by side with antspyx.

Pairs at 1 mm: the real stroke_mit T2 moved by known rigid transforms (up to 15 degrees,
15 mm) onto a 1x1x2 mm grid, registered back to the original T2, by BrainMesh and by
``ants.registration(type_of_transform="Rigid")`` (antspyx, in the peer venv). Then the
phantom sweep (5 seeds; T2, MRA, MRV to T1), the optimizer comparison (gradient descent,
one-plus-one with physical scales, ITK's stock one-plus-one) and the thread check.
Prints one JSON document on stdout.

    .venv/bin/python benchmarks/registration.py [--seeds 0 1 2 3 4] [--phantom-spacing 1.5]
        [--no-peers] [--skip-phantom] [--skip-optimizers]
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "BrainMeshModule"))
sys.path.insert(0, str(ROOT / "benchmarks"))
DATA = ROOT.parent / "shared" / "data"

STROKE_CASES = [((15.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                ((10.0, -12.0, 8.0), (15.0, -10.0, 5.0)),
                ((-15.0, 15.0, -15.0), (-15.0, 15.0, 10.0))]

#: ours, in a fresh process so that its peak memory is its own
OURS = r"""
import json, sys, time
sys.path.insert(0, sys.argv[2])
import SimpleITK as sitk
from BrainMeshLib.registration.rigid import register_rigid
a = json.loads(sys.argv[1])
if a.get("threads"):
    sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(a["threads"])
f = sitk.ReadImage(a["fixed"], sitk.sitkFloat32); m = sitk.ReadImage(a["moving"], sitk.sitkFloat32)
t = time.perf_counter(); r = register_rigid(f, m, optimizer=a.get("optimizer", "auto")); dt = time.perf_counter() - t
sitk.WriteTransform(r.transform, a["out"])
def peak_mb():  # VmHWM: this process image's own peak (ru_maxrss keeps the parent's across exec)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
print(json.dumps({"seconds": dt, "peak_mb": peak_mb(),
                  "iterations": r.iterations, "better_than_identity": r.better_than_identity,
                  "parameters": list(r.transform.GetParameters())}))
"""

ANTS = r"""
import shutil, time
import ants
f = ants.image_read(ARGS["fixed"]); m = ants.image_read(ARGS["moving"])
t = time.perf_counter(); r = ants.registration(fixed=f, moving=m, type_of_transform="Rigid"); dt = time.perf_counter() - t
shutil.copy(r["fwdtransforms"][0], ARGS["out"])
peak = [int(l.split()[1]) / 1024 for l in open("/proc/self/status") if l.startswith("VmHWM:")][0]
print(json.dumps({"seconds": dt, "peak_mb": peak}))
"""


def run_ours(fixed, moving, out, **kw) -> dict:
    args = {"fixed": str(fixed), "moving": str(moving), "out": str(out), **kw}
    proc = subprocess.run([sys.executable, "-c", OURS, json.dumps(args), str(ROOT / "BrainMeshModule")],
                          capture_output=True, text=True, encoding="utf-8", errors="replace", check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def tre(transform_path, truth, points):
    import SimpleITK as sitk
    t = sitk.ReadTransform(str(transform_path))
    est = np.array([t.TransformPoint(p) for p in points.tolist()])
    if isinstance(truth, np.ndarray):
        ref = points @ truth[:3, :3].T + truth[:3, 3]
    else:
        ref = np.array([truth.TransformPoint(p) for p in points.tolist()])
    e = np.linalg.norm(est - ref, axis=1)
    return {"tre_mean_mm": round(float(e.mean()), 4), "tre_max_mm": round(float(e.max()), 4)}


def stroke_pairs(work: Path, peers: bool) -> dict:
    import SimpleITK as sitk
    sys.path.insert(0, str(ROOT / "Testing"))
    from test_registration import _centre, _euler, moved_copy, points_where
    from peer_env import run_peer
    src = sitk.ReadImage(str(DATA / "stroke_mit" / "T2.nii.gz"), sitk.sitkFloat32)
    fixed = work / "stroke_T2.nii.gz"
    sitk.WriteImage(src, str(fixed))
    points = points_where(src, sitk.GetArrayViewFromImage(src) > 0, every=7)
    rows = []
    for k, (rot, shift) in enumerate(STROKE_CASES):
        truth = _euler(rot, shift, _centre(src))
        moving = work / f"stroke_T2_moved{k}.nii.gz"
        sitk.WriteImage(moved_copy(src, truth), str(moving))
        row = {"pair": f"stroke_T2 rot {rot} deg shift {shift} mm (1x1x2 mm grid)"}
        ours = run_ours(fixed, moving, work / f"ours{k}.tfm")
        row["brainmesh"] = {**{k2: round(v, 3) for k2, v in ours.items() if k2 in ("seconds", "peak_mb")},
                            **tre(work / f"ours{k}.tfm", truth, points)}
        if peers:
            ants = run_peer(ANTS, {"fixed": str(fixed), "moving": str(moving), "out": str(work / f"ants{k}.mat")})
            row["antspyx_rigid"] = {"seconds": round(ants["seconds"], 3), "peak_mb": round(ants["peak_mb"], 1),
                                    **tre(work / f"ants{k}.mat", truth, points)}
            row["time_ratio_ants_over_ours"] = round(ants["seconds"] / ours["seconds"], 2)
            row["tre_difference_mm"] = round(row["brainmesh"]["tre_mean_mm"] - row["antspyx_rigid"]["tre_mean_mm"], 4)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    return {"pairs": rows}


def phantom_sweep(work: Path, seeds, spacing) -> dict:
    import SimpleITK as sitk
    from BrainMeshLib.phantom.writer import write_phantom
    sys.path.insert(0, str(ROOT / "Testing"))
    from test_registration import points_where
    out = []
    for seed in seeds:
        d = work / f"phantom{seed}"
        write_phantom(d, seed=seed, spacing_mm=spacing)
        t1 = sitk.ReadImage(str(d / "T1.nii.gz"))
        labels = sitk.GetArrayFromImage(sitk.ReadImage(str(d / "truth" / "labels.nii.gz")))
        points = points_where(t1, (labels >= 3) & (labels <= 8), every=5)
        truths = json.loads((d / "truth" / "transforms.json").read_text(encoding="utf-8"))
        for m in ("T2", "MRA", "MRV"):
            res = run_ours(d / "T1.nii.gz", d / f"{m}.nii.gz", d / f"{m}.tfm")
            row = {"seed": seed, "modality": m, "rotation_deg": round(truths[m]["rotation_deg"], 2),
                   "translation_mm": round(float(np.linalg.norm(truths[m]["translation_mm"])), 2),
                   "seconds": round(res["seconds"], 2), "peak_mb": round(res["peak_mb"], 1),
                   **tre(d / f"{m}.tfm", np.array(truths[m]["matrix"]), points)}
            out.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    means = [r["tre_mean_mm"] for r in out]
    maxes = [r["tre_max_mm"] for r in out]
    return {"spacing_mm": spacing, "cases": out, "worst_mean_tre_mm": max(means), "worst_max_tre_mm": max(maxes),
            "all_within_0.5_mean_1.0_max": bool(max(means) <= 0.5 and max(maxes) <= 1.0)}


def optimizers_and_threads(work: Path) -> dict:
    import SimpleITK as sitk
    sys.path.insert(0, str(ROOT / "Testing"))
    from test_registration import _centre, _euler, points_where
    src = sitk.ReadImage(str(work / "stroke_T2.nii.gz"))
    points = points_where(src, sitk.GetArrayViewFromImage(src) > 0, every=7)
    rot, shift = STROKE_CASES[1]
    truth = _euler(rot, shift, _centre(src))
    fixed, moving = work / "stroke_T2.nii.gz", work / "stroke_T2_moved1.nii.gz"
    res = {}
    for opt in ("gradient", "oneplusone", "oneplusone-stock"):
        r = run_ours(fixed, moving, work / f"opt_{opt}.tfm", optimizer=opt)
        res[opt] = {"seconds": round(r["seconds"], 2), "iterations": r["iterations"],
                    **tre(work / f"opt_{opt}.tfm", truth, points)}
        print(json.dumps({opt: res[opt]}), file=sys.stderr, flush=True)
    threads = {}
    for n in (1, 2):
        threads[n] = run_ours(fixed, moving, work / f"thr{n}.tfm", threads=n)["parameters"]
    again = run_ours(fixed, moving, work / "thr2b.tfm", threads=2)["parameters"]
    return {"optimizers": res,
            "threads_1_vs_2_max_parameter_difference": float(np.max(np.abs(np.subtract(threads[1], threads[2])))),
            "same_threads_rerun_max_parameter_difference": float(np.max(np.abs(np.subtract(threads[2], again))))}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2, 3, 4])
    p.add_argument("--phantom-spacing", type=float, default=1.5)
    p.add_argument("--no-peers", action="store_true")
    p.add_argument("--skip-phantom", action="store_true")
    p.add_argument("--skip-optimizers", action="store_true")
    a = p.parse_args(argv)
    import os
    report = {"cores": os.cpu_count(), "load_average_at_start": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="bm-registration-") as tmp:
        work = Path(tmp)
        report["stroke_1mm"] = stroke_pairs(work, peers=not a.no_peers)
        pairs = report["stroke_1mm"]["pairs"]
        report["summary"] = {
            "brainmesh_seconds_per_pair": round(float(np.mean([r["brainmesh"]["seconds"] for r in pairs])), 2),
            "brainmesh_peak_mb": round(max(r["brainmesh"]["peak_mb"] for r in pairs), 1),
            "brainmesh_worst_mean_tre_mm": max(r["brainmesh"]["tre_mean_mm"] for r in pairs)}
        if not a.no_peers:
            report["summary"].update({
                "antspyx_seconds_per_pair": round(float(np.mean([r["antspyx_rigid"]["seconds"] for r in pairs])), 2),
                "antspyx_worst_mean_tre_mm": max(r["antspyx_rigid"]["tre_mean_mm"] for r in pairs),
                "time_ratio_ants_over_ours": round(float(np.mean([r["time_ratio_ants_over_ours"] for r in pairs])), 2)})
        if not a.skip_optimizers:
            report["optimizers_and_threads"] = optimizers_and_threads(work)
        if not a.skip_phantom:
            report["phantom_sweep"] = phantom_sweep(work, a.seeds, a.phantom_spacing)
        report["load_average_at_end"] = os.getloadavg()
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
