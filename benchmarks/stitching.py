"""Benchmark of multi-station stitching: residual offset, gain error and time per real volume.

Each real T2 (stroke_mit T2 1 mm, SPM avg152T2 2 mm, torchio_fpg t2 0.75x0.75x5.5 mm) is cut
along its slice axis into 4 stations overlapping by ~20 % of the volume, each with its own
noise (3 % of the median signal), a header origin off by up to 3 mm per axis and a receive
gain of 0.8-1.3; ``stitch`` (translation, and rigid with --rigid) puts them back. Prints one
JSON document: per volume and station the residual (mm) against the truth and the gain
error (%), and the wall time. No peer tool stitches stations with a gain match on the
command line (the usual alternative is the scanner's own composing), so there is no
side-by-side run.

    .venv/bin/python benchmarks/stitching.py [--seed 11] [--rigid] [--json FILE]
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _measure import ROOT, peak_rss_mb, report, timed  # noqa: E402

sys.path.insert(0, str(ROOT / "Testing"))
DATA = ROOT.parent / "shared" / "data"
VOLUMES = ("stroke_mit/T2.nii.gz", "spm12_mni/avg152T2.nii", "torchio_fpg_mit/t2.nii.gz")
GAINS = (1.12, 0.83, 1.27, 0.91)


def one(path: Path, seed: int, rigid: bool) -> dict:
    import SimpleITK as sitk
    from BrainMeshLib.registration.stitching import stitch
    src = sitk.ReadImage(str(path), sitk.sitkFloat32)
    n = src.GetSize()[2]
    length = max(int(round(0.4 * n)), 8)
    starts = [int(round(k * (n - length) / 3)) for k in range(4)]
    rng = np.random.default_rng(seed)
    arr = sitk.GetArrayViewFromImage(src)
    sigma = 0.03 * float(np.median(arr[arr > 0]))
    errors, stations = [], []
    for start, g in zip(starts, GAINS):
        err = rng.uniform(-3.0, 3.0, 3)
        part = src[:, :, start:start + length]
        noisy = sitk.GetArrayFromImage(part) + rng.normal(0, sigma, part.GetSize()[::-1]).astype(np.float32)
        st = sitk.GetImageFromArray(noisy * g)
        st.CopyInformation(part)
        st.SetOrigin((np.array(part.GetOrigin()) + err).tolist())
        stations.append(st)
        errors.append(err)
    result, seconds = timed(stitch, stations, rigid=rigid)
    rows = []
    for k in range(4):
        miss = float(np.linalg.norm(result.offsets_mm[k] - (errors[0] - errors[k])))
        rows.append({"station": k + 1, "header_error_mm": np.round(errors[k], 3).tolist(),
                     "residual_mm": round(miss, 4), "true_gain": GAINS[k],
                     "gain_error_percent": round(100 * (result.gains[k] * GAINS[k] / GAINS[0] - 1), 3),
                     "overlap_ncc": result.overlap_ncc[k]})
    return {"volume": str(path.relative_to(DATA)), "size": list(src.GetSize()),
            "spacing_mm": [round(s, 3) for s in src.GetSpacing()], "station_slices": length,
            "overlap_slices": length - (starts[1] - starts[0]), "seconds": round(seconds, 2),
            "worst_residual_mm": max(r["residual_mm"] for r in rows),
            "worst_gain_error_percent": max(abs(r["gain_error_percent"]) for r in rows), "stations": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--rigid", action="store_true", help="estimate a rotation per station as well")
    ap.add_argument("--json", default=None, help="also write the JSON document to this file")
    args = ap.parse_args()
    results = [one(DATA / v, args.seed, args.rigid) for v in VOLUMES if (DATA / v).is_file()]
    extra = dict(rigid=args.rigid, seed=args.seed, targets={"residual_mm": 0.5, "gain_error_percent": 5.0},
                 all_within_targets=all(r["worst_residual_mm"] <= 0.5 and r["worst_gain_error_percent"] <= 5.0
                                        for r in results))
    report("stitching", results, **extra)
    if args.json:
        from BrainMeshLib.core.atomic import write_text
        doc = {"benchmark": "stitching", "results": results, **extra, "peak_rss_mb": peak_rss_mb()}
        write_text(args.json, json.dumps(doc, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
