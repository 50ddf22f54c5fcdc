"""brainmesh bids on real Dask clusters: a synthetic BIDS dataset of tiny phantom heads (4 mm) and one broken
subject, run on a LocalCluster of 2 workers and on a scheduler + 2 workers started as their own processes
on 127.0.0.1 (one of them killed mid-run). Checks: derivatives complete and byte-identical to a serial
`brainmesh run`; the broken subject reported, the others complete; the killed worker's subject finished
elsewhere, resumed from its stage cache; a rerun recomputes nothing; the group table and report.

One dataset and one run per cluster kind for the whole module (each phantom subject takes about a
minute of one core); the speed figures are benchmarks/cohort.py's."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from BrainMeshLib.core.progress import silent
from BrainMeshLib.core.run_paths import RunPaths
from BrainMeshLib.phantom.bids import write_bids_dataset
from BrainMeshLib.workflow.bids_layout import DerivativeNames
from BrainMeshLib.workflow.cache import file_digest
from BrainMeshLib.workflow.cohort import SINGLE_THREAD_ENV

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
#: subject -> phantom seed; 03's T1 is noise
SUBJECTS = {"01": 0, "02": 1, "03": 3}
#: the result files two runs of the same inputs must write byte for byte (scripts/demo_fingerprint.sh's list)
FINGERPRINTED = (".nii.gz", ".seg.nrrd", ".nrrd", ".vtp", ".vtu", ".msh", ".tsv", ".vtk", ".obj", ".mrk.json", ".tfm")


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "BrainMeshModule"), str(ROOT / "VesselModule")]),
                VTK_DEFAULT_OPENGL_WINDOW="vtkEGLRenderWindow")


def _bids(*args, log: Path) -> subprocess.Popen:
    return subprocess.Popen([PY, "-m", "BrainMeshLib.cli", "bids", *map(str, args)], env=_env(),
                            stdout=subprocess.DEVNULL, stderr=open(log, "w"))


def _fingerprint(folder: Path) -> dict:
    """relative path -> SHA-256 of every fingerprinted file under *folder* (not the records)."""
    return {str(p.relative_to(folder)): file_digest(p) for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name.endswith(FINGERPRINTED) and ".brainmesh" not in p.parts}


def _status(out: Path, label: str) -> dict:
    return json.loads(DerivativeNames(out, label).status.read_text(encoding="utf-8"))


def _ppid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    """The dataset, a serial `brainmesh run` of sub-01, and the participant level on a LocalCluster of 2
    workers (all three subjects), run side by side; then the rerun of the same command."""
    tmp = tmp_path_factory.mktemp("cohort")
    ds = write_bids_dataset(tmp / "bids", SUBJECTS, spacing_mm=4.0, modalities=("T1", "T2"), broken=["03"],
                            progress=silent())
    anat = ds / "sub-01" / "anat"
    serial = subprocess.Popen([PY, "-c", (
        "import os, sys; os.cpu_count = lambda: 1\n"
        "from BrainMeshLib.cli import main\nsys.exit(main(sys.argv[1:]))"),
        "run", "--quiet", "--t1", str(anat / "sub-01_T1w.nii.gz"), "--t2", str(anat / "sub-01_T2w.nii.gz"),
        "--out", str(tmp / "serial")], env=dict(_env(), **SINGLE_THREAD_ENV))
    out = tmp / "local"
    t0 = time.perf_counter()
    local = _bids(ds, out, "participant", "--workers", "2", log=tmp / "local.log")
    local_code = local.wait(timeout=900)
    first_s = time.perf_counter() - t0
    assert serial.wait(timeout=900) == 0
    t0 = time.perf_counter()
    rerun = _bids(ds, out, "participant", "--workers", "2", log=tmp / "rerun.log")
    rerun_code = rerun.wait(timeout=600)
    return {"tmp": tmp, "bids": ds, "out": out, "serial": tmp / "serial", "code": local_code,
            "rerun_code": rerun_code, "first_s": first_s, "rerun_s": time.perf_counter() - t0,
            "log": (tmp / "local.log").read_text()}


@pytest.fixture(scope="module")
def external(cohort):
    """sub-01 and sub-03 on `dask scheduler` + 2 `dask worker` processes on 127.0.0.1; the worker running
    sub-01 is killed (SIGKILL) once sub-01's compartments are recorded."""
    tmp = cohort["tmp"]
    sched_file = tmp / "scheduler.json"
    env = _env()
    procs = [subprocess.Popen([PY, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(sched_file)], env=env,
                              stdout=subprocess.DEVNULL, stderr=open(tmp / "scheduler.log", "w"))]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        for i in range(2):
            procs.append(subprocess.Popen([PY, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                           "--resources", "brainmesh=1", "--no-dashboard", "--name", f"w{i}"],
                                          env=env, stdout=subprocess.DEVNULL,
                                          stderr=open(tmp / f"worker{i}.log", "w")))
        out = tmp / "external"
        run = _bids(cohort["bids"], out, "participant", "--scheduler", address, "--participant-label", "01", "03",
                    log=tmp / "external.log")
        stages = RunPaths(DerivativeNames(out, "01").run_dir).stage_record
        lock = RunPaths(DerivativeNames(out, "01").run_dir).lock
        killed = None
        deadline = time.monotonic() + 600
        while killed is None and time.monotonic() < deadline and run.poll() is None:
            try:
                if "compartments" in json.loads(stages.read_text()):
                    participant = json.loads(lock.read_text())["pid"]
                    killed = _ppid(participant)          # the worker process that started it
                    os.kill(killed, signal.SIGKILL)
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.2)
        code = run.wait(timeout=900)
        return {"out": out, "code": code, "killed": killed, "log": (tmp / "external.log").read_text()}
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def test_the_broken_subject_is_reported_and_the_others_complete(cohort):
    assert cohort["code"] == 1, "exit status 1: not every participant succeeded"
    assert [_status(cohort["out"], s)["status"] for s in SUBJECTS] == ["ok", "ok", "failed"]
    broken = _status(cohort["out"], "03")
    assert broken["kind"] == "input" and "T1" in broken["reason"], broken["reason"]
    assert "sub-03 failed" in cohort["log"] and "2 of 3 participants ok" in cohort["log"]
    desc = json.loads((cohort["out"] / "dataset_description.json").read_text())
    assert desc["DatasetType"] == "derivative" and desc["GeneratedBy"][0]["Name"] == "BrainMesh"


def test_the_derivatives_are_complete(cohort):
    for label in ("01", "02"):
        n = DerivativeNames(cohort["out"], label)
        expected = [n.dseg, n.dseg_tsv, n.xfm("T2"), n.surface("grey_matter"), n.surface("scalp"), n.biometrics,
                    n.report, n.scene, n.folder / "mesh" / f"sub-{label}_space-T1w_desc-head_tetmesh.vtu"]
        missing = [str(p.relative_to(cohort["out"])) for p in expected if not p.is_file()]
        assert not missing, f"sub-{label} lacks {missing}"
        names = [line.split("\t")[1] for line in n.dseg_tsv.read_text().splitlines()[1:]]
        assert {"scalp", "skull", "grey_matter", "white_matter"} <= set(names)
        report = n.report.read_text()
        assert "src='brainmesh/report_files/" in report and all(
            (n.folder / src).is_file() for src in __import__("re").findall(r"src='([^']+)'", report))


def test_the_derivatives_are_byte_identical_to_a_serial_run(cohort):
    serial = _fingerprint(cohort["serial"])
    cluster = _fingerprint(DerivativeNames(cohort["out"], "01").run_dir)
    assert len(serial) >= 15 and serial == cluster, sorted(k for k in serial if serial[k] != cluster.get(k))
    n = DerivativeNames(cohort["out"], "01")
    assert file_digest(n.xfm("T2")) == file_digest(RunPaths(cohort["serial"]).transform("T2"))
    assert file_digest(n.surface("white_matter")) == file_digest(RunPaths(cohort["serial"]).surface("white_matter"))


def test_a_rerun_recomputes_nothing(cohort):
    assert cohort["rerun_code"] == 1
    for label in ("01", "02"):
        status = _status(cohort["out"], label)
        assert status["status"] == "ok" and status["ran"] == [], f"sub-{label} recomputed {status['ran']}"
        assert {"compartments", "surfaces", "report", "scene"} <= set(status["reused"])


def test_a_killed_worker_s_subject_finishes_elsewhere_with_nothing_lost(cohort, external):
    assert external["killed"], "the worker running sub-01 was never killed (the run ended first?)"
    assert external["code"] == 1 and _status(external["out"], "03")["status"] == "failed"
    status = _status(external["out"], "01")
    assert status["status"] == "ok", status
    assert status["worker_pid"] != external["killed"], "the subject finished on another worker process"
    assert {"register_T2", "compartments"} <= set(status["reused"]), "the stages done before the kill are reused"
    assert "surfaces" in status["ran"]
    log = (DerivativeNames(external["out"], "01").folder / "sub-01_log.txt").read_text()
    assert log.count("=== brainmesh attempt") == 2, "two attempts: the killed one and the retry"
    assert not list(external["out"].rglob(".tmp-*")), "a killed run leaves no half-written file"
    assert _fingerprint(DerivativeNames(external["out"], "01").folder) == _fingerprint(
        DerivativeNames(cohort["out"], "01").folder), "the resumed subject's derivatives are those of an uninterrupted run"


def test_the_group_level_reads_the_participants_outputs(cohort):
    proc = subprocess.run([PY, "-m", "BrainMeshLib.cli", "bids", "--quiet", str(cohort["bids"]), str(cohort["out"]),
                           "group"], env=_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1, proc.stderr
    lines = [line.split("\t") for line in (cohort["out"] / "group" / "group.tsv").read_text().splitlines()]
    rows = {r[0]: dict(zip(lines[0], r)) for r in lines[1:]}
    assert sorted(rows) == ["sub-01", "sub-02", "sub-03"]
    assert rows["sub-03"]["status"] == "failed" and rows["sub-03"]["reason"] == _status(cohort["out"], "03")["reason"]
    assert rows["sub-01"]["status"] == "ok" and float(rows["sub-01"]["grey_matter_volume_ml"]) > 0
    page = (cohort["out"] / "group" / "report.html").read_text()
    assert "../sub-01/sub-01_report.html" in page and "../sub-01/brainmesh/report_files/render_head.png" in page
