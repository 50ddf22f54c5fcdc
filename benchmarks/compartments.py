"""Benchmark of compartment segmentation: time and peak memory on a 1 mm whole head, and
GM/WM accuracy side by side with ANTs Atropos (antspyx, k-means initialised, 3 classes, in
the same brain mask) on the phantom. Prints one JSON object.

    .venv/bin/python benchmarks/compartments.py [--out DIR] [--skip-peer] [--skip-real]

"seconds" is wall time; "cpu_seconds" the CPU time of all threads of the segmentation, and the
load average before and after shows whether other jobs shared the two cores (wall time then
grows while CPU time does not). Atropos runs in the peer environment (.venv-peers, see peer_env.py) as a subprocess on
files written here, so its numpy/scipy pins never touch ours. Targets (issue 4): <= 60 s and
<= 4 GB for a 1 mm head on 2 cores, and better GM/WM Dice than Atropos.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "BrainMeshModule"))
sys.path.insert(0, str(ROOT / "benchmarks"))

import numpy as np  # noqa: E402
import SimpleITK as sitk  # noqa: E402

DATA = ROOT.parent / "shared" / "data"

ATROPOS = r"""
import time, ants, numpy as np
img = ants.image_read(ARGS["t1"]); mask = ants.image_read(ARGS["mask"])
t0 = time.perf_counter()
seg = ants.atropos(a=img, x=mask, i="kmeans[3]", m="[0.2,1x1x1]", c="[5,0]")
dt = time.perf_counter() - t0
ants.image_write(seg["segmentation"], ARGS["out"])
print(json.dumps({"seconds": dt}))
"""

_CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, sys.argv[1])
import SimpleITK as sitk
from BrainMeshLib.compartments import segment_compartments
args = json.loads(sys.argv[2])
t1 = sitk.ReadImage(args["t1"], sitk.sitkFloat32)
t2 = sitk.ReadImage(args["t2"], sitk.sitkFloat32) if args.get("t2") else None
tr = None
if args.get("matrix"):
    import numpy as np
    m = np.array(args["matrix"])
    tr = sitk.AffineTransform(m[:3, :3].ravel().tolist(), m[:3, 3].tolist())
import os
load0 = os.getloadavg()[0]
t0 = time.perf_counter(); c0 = time.process_time()
r = segment_compartments(t1, t2, t2_to_t1=tr)
dt = time.perf_counter() - t0; cpu = time.process_time() - c0
sitk.WriteImage(r.labels, args["out"])
sitk.WriteImage(r.intracranial, args["mask"])
# VmHWM: this process's own peak resident memory (ru_maxrss would carry the parent's over exec)
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")]
peak = int(hwm[0].split()[1]) / 1024 if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
# cpu_seconds: this process's CPU time over all its threads; with 2 cores to itself the wall
# time is at least half of it. load_average_1min before/after shows sharing with other jobs.
print(json.dumps({"seconds": round(dt, 1), "cpu_seconds": round(cpu, 1), "peak_rss_mb": round(peak),
                  "load_average_1min": [round(load0, 2), round(os.getloadavg()[0], 2)]}))
"""


def run_ours(args: dict) -> dict:
    """One segmentation in a fresh process, so that peak memory is its own."""
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(ROOT / "BrainMeshModule"), json.dumps(args)],
                          capture_output=True, text=True, encoding="utf-8", errors="replace", check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def dice(a, b) -> float:
    return round(2.0 * np.count_nonzero(a & b) / max(1, np.count_nonzero(a) + np.count_nonzero(b)), 4)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--skip-peer", action="store_true")
    ap.add_argument("--skip-real", action="store_true")
    a = ap.parse_args()
    out = Path(a.out or tempfile.mkdtemp(prefix="bm-compartments-"))
    out.mkdir(parents=True, exist_ok=True)
    from BrainMeshLib.phantom import write_phantom
    ph = out / "phantom_1mm"
    if not (ph / "T1.nii.gz").exists():
        write_phantom(ph, seed=0, spacing_mm=1.0)
    matrix = json.loads((ph / "truth" / "transforms.json").read_text(encoding="utf-8"))["T2"]["matrix"]
    report = {"stage": "compartments", "cores": os.cpu_count(),
              "load_average_1min": round(os.getloadavg()[0], 2)}
    ours = run_ours({"t1": str(ph / "T1.nii.gz"), "t2": str(ph / "T2.nii.gz"), "matrix": matrix,
                     "out": str(out / "ours_phantom.nii.gz"), "mask": str(out / "mask_phantom.nii.gz")})
    truth = sitk.GetArrayFromImage(sitk.ReadImage(str(ph / "truth" / "labels.nii.gz")))
    lab = sitk.GetArrayFromImage(sitk.ReadImage(str(out / "ours_phantom.nii.gz")))
    tissue = ~np.isin(truth, (9, 10))
    report["phantom_1mm"] = dict(ours, grid=list(sitk.ReadImage(str(ph / "T1.nii.gz")).GetSize()),
                                 gm_dice=dice((lab == 4) & tissue, (truth == 4) & tissue),
                                 wm_dice=dice((lab == 5) & tissue, (truth == 5) & tissue))
    if not a.skip_peer:
        from peer_env import run_peer
        peer = run_peer(ATROPOS, {"t1": str(ph / "T1.nii.gz"), "mask": str(out / "mask_phantom.nii.gz"),
                                  "out": str(out / "atropos_phantom.nii.gz")})
        seg = sitk.GetArrayFromImage(sitk.ReadImage(str(out / "atropos_phantom.nii.gz")))
        # Atropos classes are ordered by mean intensity: 1 CSF, 2 GM, 3 WM on T1
        report["atropos_phantom_1mm"] = dict(peer, gm_dice=dice((seg == 2) & tissue, (truth == 4) & tissue),
                                             wm_dice=dice((seg == 3) & tissue, (truth == 5) & tissue))
        report["time_ratio_ours_over_atropos"] = round(ours["seconds"] / peer["seconds"], 2)
    if not a.skip_real and (DATA / "seg3d_mit").exists():
        r = run_ours({"t1": str(DATA / "seg3d_mit" / "MR_T1_wholehead.nii.gz"),
                      "out": str(out / "ours_seg3d.nii.gz"), "mask": str(out / "mask_seg3d.nii.gz")})
        labels = sitk.ReadImage(str(out / "ours_seg3d.nii.gz"))
        l3 = sitk.GetArrayFromImage(labels)
        ref = lambda f: sitk.GetArrayFromImage(sitk.Resample(sitk.ReadImage(str(DATA / "seg3d_mit" / f)), labels,  # noqa: E731
                                                             sitk.Transform(), sitk.sitkNearestNeighbor, 0)) > 0
        report["seg3d_mit"] = dict(r, grid=list(labels.GetSize()),
                                   intracranial_dice=dice(np.isin(l3, (3, 4, 5, 6, 7, 8)), ref("Brain.nrrd")),
                                   skull_dice=dice(l3 == 2, ref("Skull.nrrd")))
    report["targets"] = {"seconds": 60, "peak_rss_mb": 4096}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
