"""Benchmark of compartment segmentation: classical brain extraction, learned (deepbet's
networks guiding it) and learned with atlas-guided ventricles, side by side on every real head
and the phantom (time, peak memory, accuracy against what truth each case has), and GM/WM
against ANTs Atropos (antspyx, k-means initialised, 3 classes, in the same brain mask) on the
1 mm phantom. Prints one JSON object.

    .venv/bin/python benchmarks/compartments.py [--out DIR] [--skip-peer] [--cases a,b] [--variants a,b] [--json FILE]

Cases: phantom_1mm (T1+T2, truth labels), seg3d (T1; intracranial and skull masks: Dice whole,
vault above 20 mm below the intracranial centroid, base), chris (T1), colin27 (SPM's single
subject T1, 2 mm), stroke (T1+T2, brain-extracted), synthseg_01 (a T1 synthesised from a real
label map: ventricles against its labels). "seconds" is wall time, "cpu_seconds" the CPU time of
all threads; the load average before and after shows whether other jobs shared the two cores.
Atropos runs in the peer environment (.venv-peers, see peer_env.py) as a subprocess on files
written here. Targets: a 1 mm head <= 60 s and <= 4 GB on 2 cores; GM/WM Dice above Atropos'.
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
from BrainMeshLib.segmentation.compartments import CompartmentOptions, segment_compartments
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
r = segment_compartments(t1, t2, t2_to_t1=tr, options=CompartmentOptions.from_mapping(args.get("options", {})))
dt = time.perf_counter() - t0; cpu = time.process_time() - c0
sitk.WriteImage(r.labels, args["out"])
sitk.WriteImage(r.intracranial, args["mask"])
# VmHWM: this process's own peak resident memory (ru_maxrss would carry the parent's over exec)
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")]
peak = int(hwm[0].split()[1]) / 1024 if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
# cpu_seconds: this process's CPU time over all its threads; with 2 cores to itself the wall
# time is at least half of it. load_average_1min before/after shows sharing with other jobs.
print(json.dumps({"seconds": round(dt, 1), "cpu_seconds": round(cpu, 1), "peak_rss_mb": round(peak),
                  "load_average_1min": [round(load0, 2), round(os.getloadavg()[0], 2)],
                  "quality": r.quality, "ventricle_naming": r.options.get("ventricle_naming", "geometry")}, default=str))
"""


def run_ours(args: dict) -> dict:
    """One segmentation in a fresh process, so that peak memory is its own."""
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(ROOT / "BrainMeshModule"), json.dumps(args)],
                          capture_output=True, text=True, encoding="utf-8", errors="replace", check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def dice(a, b) -> float:
    return round(2.0 * np.count_nonzero(a & b) / max(1, np.count_nonzero(a) + np.count_nonzero(b)), 4)


#: the variants compared: options of segment_compartments
VARIANTS = {
    "classical": {"brain_extraction": "classical", "atlas": "none"},
    "learned": {"brain_extraction": "learned", "atlas": "none"},
    "learned_atlas": {"brain_extraction": "learned", "atlas": "auto"},
}

LABELS = {1: "scalp", 2: "skull", 3: "csf", 4: "grey", 5: "white", 6: "lateral", 7: "third", 8: "fourth"}


def _volumes(lab: np.ndarray, spacing) -> dict:
    ml = float(np.prod(spacing)) / 1000.0
    return {LABELS[v]: round(float(np.count_nonzero(lab == v)) * ml, 2) for v in (6, 7, 8)}


def _superior(image: sitk.Image) -> np.ndarray:
    idx = np.indices(image.GetSize()[::-1]).reshape(3, -1)[::-1].T.astype(float)
    d = np.array(image.GetDirection()).reshape(3, 3)
    return (np.array(image.GetOrigin()) + (idx * np.array(image.GetSpacing())) @ d.T)[:, 2].reshape(image.GetSize()[::-1])


def _cases(out: Path) -> dict:
    """name -> (inputs for the child, scorer(labels image) -> dict)."""
    from BrainMeshLib.phantom.writer import write_phantom
    cases = {}
    ph = out / "phantom_1mm"
    if not (ph / "T1.nii.gz").exists():
        write_phantom(ph, seed=0, spacing_mm=1.0)
    matrix = json.loads((ph / "truth" / "transforms.json").read_text(encoding="utf-8"))["T2"]["matrix"]
    truth = sitk.GetArrayFromImage(sitk.ReadImage(str(ph / "truth" / "labels.nii.gz")))

    def phantom_score(labels):
        lab = sitk.GetArrayFromImage(labels)
        tissue = ~np.isin(truth, (9, 10))
        return {f"{name}_dice": dice((lab == v) & tissue, (truth == v) & tissue) for v, name in LABELS.items()}
    cases["phantom_1mm"] = ({"t1": str(ph / "T1.nii.gz"), "t2": str(ph / "T2.nii.gz"), "matrix": matrix}, phantom_score)
    seg3d = DATA / "seg3d_mit"
    if seg3d.exists():
        def seg3d_score(labels):
            lab = sitk.GetArrayFromImage(labels)
            ref = lambda f: sitk.GetArrayFromImage(sitk.Resample(sitk.ReadImage(str(seg3d / f)), labels,  # noqa: E731
                                                                 sitk.Transform(), sitk.sitkNearestNeighbor, 0)) > 0
            brain, skull = ref("Brain.nrrd"), ref("Skull.nrrd")
            s = _superior(labels)
            vault = s > s[brain].mean() - 20.0
            ours = lab == 2
            return {"intracranial_dice": dice(np.isin(lab, (3, 4, 5, 6, 7, 8)), brain), "skull_dice": dice(ours, skull),
                    "skull_vault_dice": dice(ours & vault, skull & vault),
                    "skull_base_dice": dice(ours & ~vault, skull & ~vault)}
        cases["seg3d"] = ({"t1": str(seg3d / "MR_T1_wholehead.nii.gz")}, seg3d_score)
    for name, parts in (("chris", ("chris_ccbync", "chris_t1.nii.gz")), ("colin27", ("spm12_mni", "single_subj_T1.nii"))):
        if DATA.joinpath(*parts).exists():
            cases[name] = ({"t1": str(DATA.joinpath(*parts))}, lambda labels: {})
    if (DATA / "stroke_mit").exists():
        cases["stroke"] = ({"t1": str(DATA / "stroke_mit" / "T1.nii.gz"), "t2": str(DATA / "stroke_mit" / "T2.nii.gz")},
                           lambda labels: {})
    synth = DATA / "synthseg_labels_apache" / "training_seg_01.nii.gz"
    if synth.exists() and (ROOT / "Testing" / "synthetic_heads.py").exists():
        sys.path.insert(0, str(ROOT / "Testing"))
        from synthetic_heads import synthesise
        head = synthesise(sitk.ReadImage(str(synth)), seed=0)
        sitk.WriteImage(head.t1, str(out / "synthseg_01_T1.nii.gz"))
        want = head.truth   # BrainMesh values on the synthetic T1's grid

        def synth_score(labels):
            lab = sitk.GetArrayFromImage(labels)
            return {f"{LABELS[v]}_dice": dice(lab == v, want == v) for v in (6, 7, 8)} | {
                "truth_ml": _volumes(want, head.t1.GetSpacing())}
        cases["synthseg_01"] = ({"t1": str(out / "synthseg_01_T1.nii.gz")}, synth_score)
    return cases


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--skip-peer", action="store_true")
    ap.add_argument("--cases", default=None, help="comma-separated case names (default: all available)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated variants")
    ap.add_argument("--json", default=None, help="also write the report to this file (e.g. benchmarks/records/compartments-DATE.json, a run kept as a record)")
    a = ap.parse_args()
    out = Path(a.out or tempfile.mkdtemp(prefix="bm-compartments-"))
    out.mkdir(parents=True, exist_ok=True)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    report = {"stage": "compartments", "date": time.strftime("%Y-%m-%d"), "commit": commit,
              "cores": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2),
              "variants": VARIANTS, "cases": {}}
    cases = _cases(out)
    wanted = a.cases.split(",") if a.cases else list(cases)
    for name in wanted:
        inputs, score = cases[name]
        report["cases"][name] = {}
        for variant in a.variants.split(","):
            labels_path = out / f"{name}_{variant}.nii.gz"
            r = run_ours(dict(inputs, out=str(labels_path), mask=str(out / f"{name}_{variant}_mask.nii.gz"),
                              options=VARIANTS[variant]))
            labels = sitk.ReadImage(str(labels_path))
            r.update(score(labels), ventricles_ml=_volumes(sitk.GetArrayFromImage(labels), labels.GetSpacing()),
                     grid=list(labels.GetSize()))
            report["cases"][name][variant] = r
            print(f"[compartments] {name} {variant}: {r['seconds']} s", file=sys.stderr)
    if not a.skip_peer and "phantom_1mm" in wanted:
        from peer_env import run_peer
        ph = out / "phantom_1mm"
        truth = sitk.GetArrayFromImage(sitk.ReadImage(str(ph / "truth" / "labels.nii.gz")))
        tissue = ~np.isin(truth, (9, 10))
        mask = out / f"phantom_1mm_{a.variants.split(',')[0]}_mask.nii.gz"
        peer = run_peer(ATROPOS, {"t1": str(ph / "T1.nii.gz"), "mask": str(mask), "out": str(out / "atropos_phantom.nii.gz")})
        seg = sitk.GetArrayFromImage(sitk.ReadImage(str(out / "atropos_phantom.nii.gz")))
        # Atropos classes are ordered by mean intensity: 1 CSF, 2 GM, 3 WM on T1
        report["atropos_phantom_1mm"] = dict(peer, grey_dice=dice((seg == 2) & tissue, (truth == 4) & tissue),
                                             white_dice=dice((seg == 3) & tissue, (truth == 5) & tissue))
    report["targets"] = {"seconds": 60, "peak_rss_mb": 4096}
    text = json.dumps(report, indent=2, default=str)
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(text + "\n", encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
