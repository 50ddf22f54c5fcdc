"""Benchmark: time and peak memory of writing the digital head phantom; prints one JSON line.

    .venv/bin/python benchmarks/phantom.py [--spacing MM] [--seed N] [--out DIR]

Targets: full size (T1 1 mm) under 60 s and 4 GB on 2 cores; the tests'
phantom (1.5 mm) well under 20 s. Wall time depends on what else runs on the machine, so the
process CPU time is reported too. No peer tool writes this kind of phantom (BrainWeb's are
precomputed downloads), so there is no side-by-side run.
"""

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "BrainMeshModule"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spacing", type=float, default=None, help="T1 voxel size in mm (default 1.0)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="keep the phantom here (default: a temporary folder)")
    args = ap.parse_args()
    from BrainMeshLib.phantom.writer import write_phantom
    import SimpleITK as sitk
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        w0, c0 = time.perf_counter(), time.process_time()
        paths = write_phantom(out, seed=args.seed, spacing_mm=args.spacing)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        sizes = {k: list(sitk.ReadImage(str(p)).GetSize()) for k, p in paths.items()
                 if str(p).endswith(".nii.gz")}
        mb = {k: round(Path(p).stat().st_size / 1e6, 2) for k, p in paths.items()}
    info = json.loads(Path(paths["info"]).read_text(encoding="utf-8")) if args.out else {}
    print(json.dumps({
        "benchmark": "phantom", "spacing_mm": args.spacing or 1.0, "seed": args.seed,
        "seconds": round(wall, 2), "cpu_seconds": round(cpu, 2),
        "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 3),
        "sizes": sizes, "file_mb": mb, "volumes_ml": info.get("volumes_ml"),
        "targets": {"seconds": 60 if (args.spacing or 1.0) <= 1.0 else 20, "peak_rss_gb": 4.0},
    }))


if __name__ == "__main__":
    main()
