"""Benchmark: brainmesh bids throughput, subjects per hour on a LocalCluster of 1 and of 2 workers side by side,
the peak memory of each participant's process (what one worker slot needs), and a rerun's time.

    .venv/bin/python benchmarks/cohort.py [--subjects N] [--spacing MM] [--workers 1 2] [--out benchmarks/cohort.json]

A synthetic BIDS dataset of N phantom heads (T1w + T2w, seeds 0..N-1) is written to a temporary
folder; each cluster size runs the whole participant level into its own OUTPUT_DIR, then the
largest one is run again (every stage reused). Participants run single-threaded (byte-reproducible),
so N subjects on W workers take about N / W subject-times when the machine has W idle cores.
No peer tool runs head-mesh cohorts (SimNIBS, ROAST and brain2mesh run one subject per call), so
the peers here are the cluster sizes.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _measure import ROOT, peak_rss_mb


def _run(ds: Path, out: Path, workers: int) -> float:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "BrainMeshModule"), VTK_DEFAULT_OPENGL_WINDOW="vtkEGLRenderWindow")
    t0 = time.perf_counter()
    code = subprocess.run([sys.executable, "-m", "BrainMeshLib.cli", "bids", "--quiet", str(ds), str(out),
                           "participant", "--workers", str(workers)], env=env).returncode
    if code != 0:
        raise SystemExit(f"brainmesh bids --workers {workers} exited {code}")
    return time.perf_counter() - t0


def _statuses(out: Path):
    return [json.loads(p.read_text()) for p in sorted(out.glob("sub-*/sub-*_status.json"))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=2)
    ap.add_argument("--spacing", type=float, default=4.0, help="phantom T1 voxel size, mm (default 4)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "cohort.json"), help="JSON file to write ('' : none)")
    args = ap.parse_args()
    from BrainMeshLib.phantom.bids import write_bids_dataset
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        ds = write_bids_dataset(Path(tmp) / "bids", {f"{i + 1:02d}": i for i in range(args.subjects)},
                                spacing_mm=args.spacing, modalities=("T1", "T2"))
        for w in args.workers:
            out = Path(tmp) / f"out{w}"
            seconds = _run(ds, out, w)
            st = _statuses(out)
            results.append({"workers": w, "subjects": len(st), "seconds": round(seconds, 1),
                            "subjects_per_hour": round(3600 * len(st) / seconds, 2),
                            "subject_seconds": [s["seconds"] for s in st],
                            "peak_rss_mb_per_worker": max(s["peak_rss_mb"] for s in st)})
        rerun = _run(ds, Path(tmp) / f"out{args.workers[-1]}", args.workers[-1])
        ran = sorted({stage for s in _statuses(Path(tmp) / f"out{args.workers[-1]}") for stage in s["ran"]})
    load = os.getloadavg()
    report = {"benchmark": "cohort", "spacing_mm": args.spacing, "inputs": "T1w + T2w phantom heads",
              "cores": len(os.sched_getaffinity(0)), "load_average_1_5_15": [round(x, 2) for x in load],
              "results": results,
              "rerun": {"workers": args.workers[-1], "seconds": round(rerun, 1),
                        "fraction_of_first_run": round(rerun / results[-1]["seconds"], 3), "stages_ran": ran},
              "peak_rss_mb": peak_rss_mb()}
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
