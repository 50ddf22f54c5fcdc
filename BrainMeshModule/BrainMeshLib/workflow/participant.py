"""One participant of a BIDS cohort: its run, its BIDS derivatives and its status record.

:func:`run_participant` runs :func:`pipeline.run_all` into the participant's results folder
(``sub-<L>/[ses-<S>/]brainmesh/``, so that the stage cache makes a rerun do only what is
missing), then copies the results under their BIDS-derivative names (docs/DESIGN.md, "BIDS
derivatives") and writes ``<prefix>_status.json`` (ok / failed with the reason). Everything
runs under the results folder's lock. The cohort runs each participant as its own process
(``python -m BrainMeshLib.workflow.participant SPEC FD``, see :mod:`.cohort`): one thread per
library, so its files are byte-identical to a serial ``brainmesh run``.
"""

import json
import os
import resource
import shutil
import signal
import socket
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Callable, List, Optional

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core.atomic import atomic_path, write_text
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.core.progress import Progress
from BrainMeshLib.core.run_paths import RunPaths
from BrainMeshLib.io.imageio import write_image
from BrainMeshLib.workflow.bids_layout import DerivativeNames, Participant, RUN_FOLDER, dseg_table
from BrainMeshLib.workflow.cache import file_digest
from BrainMeshLib.workflow.lock import FolderLocked, folder_lock
from BrainMeshLib.workflow.pipeline import run_all

#: how long a participant waits for its folder's lock (s): a retried task's first attempt may
#: still be stopping on another worker
LOCK_WAIT_S = 30.0


def _copy(src: Path, dst: Path) -> Optional[Path]:
    """Copy *src* to *dst* atomically unless *dst* already holds the same bytes."""
    if dst.is_file() and dst.stat().st_size == src.stat().st_size and file_digest(dst) == file_digest(src):
        return None
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)
    return dst


def _write_dseg(names: DerivativeNames) -> List[Path]:
    """<prefix>_space-T1w_dseg.nii.gz (compartments with the vessels drawn over them) and its .tsv."""
    run = RunPaths(names.run_dir)
    labels = sitk.ReadImage(str(run.labels), sitk.sitkUInt8)
    if run.vessel_labels.is_file():
        vessels = sitk.ReadImage(str(run.vessel_labels), sitk.sitkUInt8)
        labels = sitk.Mask(labels, sitk.Equal(vessels, 0)) + vessels
    values = np.unique(sitk.GetArrayViewFromImage(labels))
    tmp = names.dseg.with_name(".new-" + names.dseg.name)   # compared before it replaces the old one
    write_image(labels, tmp)
    written = [p for p in (_copy(tmp, names.dseg),) if p]
    tmp.unlink(missing_ok=True)
    tsv = dseg_table(values)
    if not names.dseg_tsv.is_file() or names.dseg_tsv.read_text(encoding="utf-8") != tsv:
        written.append(write_text(names.dseg_tsv, tsv))
    return written


def export_derivatives(names: DerivativeNames) -> List[Path]:
    """The results folder's files under their BIDS-derivative names; returns the files (re)written.

    A derivative whose source the run no longer writes (say, vessels left out) is removed."""
    written = _write_dseg(names)
    for src, dst in names.copies():
        if src.is_file():
            if _copy(src, dst):
                written.append(dst)
        elif dst.is_file():
            dst.unlink()
    run = RunPaths(names.run_dir)
    if run.report.is_file():   # the report beside its folder: its pictures are the run's
        html = run.report.read_text(encoding="utf-8")
        pics = run.report_files.name
        for quote in ("'", '"'):
            html = html.replace(f"src={quote}{pics}/", f"src={quote}{RUN_FOLDER}/{pics}/")
        if not names.report.is_file() or names.report.read_text(encoding="utf-8") != html:
            written.append(write_text(names.report, html))
    return written


def _remove_leftovers(names: DerivativeNames) -> None:
    """Temporary files of an attempt that was killed while writing (core/atomic.py's names; the
    lock is held, so no live writer owns them)."""
    for pattern in (".tmp-*", ".new-*"):
        for p in names.folder.rglob(pattern):
            if p.is_file():
                p.unlink()


def write_status(names: DerivativeNames, status: dict) -> Path:
    return write_text(names.status, json.dumps(status, indent=1, sort_keys=True, default=str) + "\n")


def run_participant(participant: Participant, output_dir: Path, progress: Progress,
                    lock_wait_s: float = LOCK_WAIT_S, extra: Optional[dict] = None) -> dict:
    """Run *participant* into *output_dir* and return its status record (also written to
    ``<prefix>_status.json``): status "ok" or "failed", reason, stages ran and reused, seconds,
    peak_rss_mb (this process), the inputs found and those ignored.

    A failure of the participant (bad input, an internal error) is recorded, never raised;
    :class:`FolderLocked` is raised (the folder belongs to another live run: nothing is written).
    *extra*: more fields of the record (the cohort's worker pid).
    """
    names = DerivativeNames(output_dir, participant.label, participant.session)
    status = dict(participant.to_json(), status="running", reason="", host=socket.gethostname(),
                  pid=os.getpid(), started=time.strftime("%Y-%m-%dT%H:%M:%S%z"), **(extra or {}))
    t0 = time.perf_counter()
    with folder_lock(names.run_dir, what=f"brainmesh bids {participant.key}", wait_s=lock_wait_s):
        _remove_leftovers(names)
        write_status(names, status)
        try:
            if "T1" not in participant.inputs:
                raise InputError(f"{participant.key}: no *_T1w image (the reference of every output)")
            given = participant.inputs
            result = run_all(names.run_dir, t1=given["T1"], t2=given.get("T2"), mra=given.get("MRA"),
                             mrv=given.get("MRV"), ct=given.get("CT"), progress=progress)
            progress(1.0, "BIDS derivatives")
            export_derivatives(names)
            status.update(status="ok", ran=[s for s, w in result["log"] if w == "ran"],
                          reused=[s for s, w in result["log"] if w == "reused"])
        except InputError as exc:
            status.update(status="failed", reason=str(exc).strip().splitlines()[0], kind="input")
        except Exception as exc:  # noqa: BLE001 - one participant's failure never stops the others
            traceback.print_exc()
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            status.update(status="failed", reason=f"internal error: {type(exc).__name__}: {first}", kind="internal")
        status.update(seconds=round(time.perf_counter() - t0, 2), finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                      peak_rss_mb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1))
        write_status(names, status)
    return status


# ---------------------------------------------------------------- the participant's process

def _watch_parent(parent: int) -> None:
    """Stop this process and its children (the mesher's) when its parent, the cohort's worker, is
    gone: a killed worker leaves no orphan writing beside the retried task (which waits for the
    lock, then takes it over). The cohort starts this process as the leader of its own group."""
    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        if os.getpgrp() == os.getpid():
            os.killpg(os.getpid(), signal.SIGKILL)
        os._exit(75)
    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def _emitter(fd: int, key: str) -> Callable:
    """A Progress callback writing one JSON line per step to *fd* (stage changes, every 2 %)."""
    stream = os.fdopen(fd, "w", buffering=1, encoding="utf-8")
    last = {"stage": None, "fraction": -1.0, "time": 0.0}

    def emit(stage: str, fraction: float, message: str):
        now = time.monotonic()
        if stage != last["stage"] or fraction - last["fraction"] >= 0.02 or now - last["time"] > 10:
            last.update(stage=stage, fraction=fraction, time=now)
            stream.write(json.dumps({"participant": key, "stage": stage, "fraction": round(fraction, 4),
                                     "message": message[:200]}) + "\n")
        return False
    emit.stream = stream
    return emit


def main(argv: List[str]) -> int:
    """``SPEC_JSON FD``: run the participant of SPEC (see :func:`.cohort.participant_spec`); progress
    and the final {"result": status} go to file descriptor FD as JSON lines. Exit 0 ok, 1 failed,
    3 the folder is locked by another run."""
    spec = json.loads(argv[0])
    fd = int(argv[1])
    _watch_parent(int(spec.get("parent_pid") or os.getppid()))
    if os.environ.get("BRAINMESH_THREADS") == "1":
        os.cpu_count = lambda: 1      # Gmsh's thread count follows it (scripts/demo_fingerprint.sh)
        sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(1)
    if spec.get("max_voxels"):
        os.environ["BRAINMESH_MAX_VOXELS"] = str(spec["max_voxels"])
    participant = Participant.from_json(spec["participant"])
    emit = _emitter(fd, participant.key)
    try:
        status = run_participant(participant, Path(spec["output_dir"]), Progress(callback=emit, quiet=True, stage="run"),
                                 lock_wait_s=float(spec.get("lock_wait_s", LOCK_WAIT_S)),
                                 extra={"worker_pid": spec.get("parent_pid")})
        code = 0 if status["status"] == "ok" else 1
    except FolderLocked as exc:
        status = dict(participant.to_json(), status="failed", reason=str(exc), kind="locked")
        code = 3
    emit.stream.write(json.dumps({"result": status}, default=str) + "\n")
    emit.stream.close()
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
