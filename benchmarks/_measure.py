"""Shared helpers of the vessel benchmarks (flow.py, hexmesh.py): paths, timing, trees, JSON report.

Every benchmark prints one JSON object holding its results and the peak resident memory
of the process; the trees are the phantom's true centerlines, the tree the vessel stage
finds on the real TOF-MRA chris_MRA (or a centerlines.vtp given on the command line), and
synthetic binary trees.
"""

import json
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for _sub in ("BrainMeshModule", "VesselModule"):
    if str(ROOT / _sub) not in sys.path:
        sys.path.insert(0, str(ROOT / _sub))

CHRIS_MRA = ROOT.parent / "shared" / "data" / "chris_ccbync" / "chris_MRA.nii.gz"


def timed(fn, *args, **kwargs):
    """(result, wall-clock seconds) of fn(*args, **kwargs)."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, in MB (Linux ru_maxrss is in kB)."""
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)


def phantom_graph(spacing_mm: float = 2.0):
    """The vessel graph of the phantom's true centerlines (phantom written to a temporary folder)."""
    from BrainMeshLib.phantom.writer import write_phantom
    from BrainMeshLib.core.progress import silent
    from BrainMeshLib.vessels.graph import read_graph
    with tempfile.TemporaryDirectory() as tmp:
        write_phantom(Path(tmp), seed=0, spacing_mm=spacing_mm, progress=silent())
        return read_graph(Path(tmp) / "truth" / "centerlines.vtp")


def chris_graph(centerlines=None):
    """The tree of chris_MRA: read from *centerlines* (a .vtp) or found by the vessel stage.

    Returns (name, graph, seconds of the vessel stage or None); (name, None, None) when
    neither the file nor the MRA is available.
    """
    from BrainMeshLib.vessels.graph import read_graph
    if centerlines:
        return Path(centerlines).name, read_graph(centerlines), None
    if not CHRIS_MRA.is_file():
        return "chris_MRA", None, None
    from BrainMeshLib.core.progress import silent
    from BrainMeshLib.workflow.vessel_stage import run_vessels
    with tempfile.TemporaryDirectory() as tmp:
        _, seconds = timed(run_vessels, CHRIS_MRA, None, Path(tmp), progress=silent())
        return "chris_MRA", read_graph(Path(tmp) / "centerlines.vtp"), round(seconds, 1)


def report(benchmark: str, results, **extra) -> None:
    """Print the benchmark's JSON object: its name, results, extra fields and the peak RSS."""
    print(json.dumps({"benchmark": benchmark, "results": results, **extra, "peak_rss_mb": peak_rss_mb()},
                     indent=1, default=float))
