"""The participant level of ``brainmesh bids``: one Dask task per participant, failures isolated.

Work runs on Dask distributed: a :class:`distributed.LocalCluster` by default (worker processes
with one thread each; as many as the cores and the memory allow, or ``--workers N``), or the
existing scheduler given by ``--scheduler tcp://host:port`` (workers started by ``dask worker``,
dask-jobqueue, ...). Each task declares the resource ``brainmesh=1`` (one participant per worker
slot) when the workers advertise it, and starts the participant's own process
(:mod:`.participant`) with every thread pool at one thread (scripts/demo_fingerprint.sh's
settings), so a participant's files are the same bytes as a serial run's. A worker lost mid-run
is the scheduler's to retry (``distributed.scheduler.allowed-failures``); the retried task waits
for the participant's lock, takes over the dead attempt's and resumes from the stage cache. An
exception of the task itself is retried ``retries`` times. Progress comes back as worker events
(topic :data:`TOPIC`) and is printed per participant and overall.
"""

import json
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Dict, List, Optional

from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.core.run_paths import RunPaths
from BrainMeshLib.workflow.bids_layout import DerivativeNames, Participant, write_dataset_description
from BrainMeshLib.workflow.lock import is_stale, read_owner

#: worker event topic of the participants' progress
TOPIC = "brainmesh-progress"
#: the worker resource a participant takes (one per worker: workers started with --resources brainmesh=1)
RESOURCE = "brainmesh"
#: memory a participant may need (bytes), to size the local cluster
MEMORY_PER_PARTICIPANT = 4 * 1024 ** 3
#: every thread pool at one thread (scripts/demo_fingerprint.sh): byte-reproducible runs
SINGLE_THREAD_ENV = {"ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS": "1", "NUMBA_NUM_THREADS": "1",
                     "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                     "BRAINMESH_THREADS": "1"}


def local_cluster_size(n_participants: int, workers: Optional[int] = None) -> Dict[str, int]:
    """{"workers", "memory_limit" (bytes per worker)} of the local cluster for this machine."""
    import psutil
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    memory = psutil.virtual_memory().total
    if workers is None:
        workers = max(1, min(cores, memory // MEMORY_PER_PARTICIPANT, n_participants))
    return {"workers": int(workers), "memory_limit": int(memory // workers)}


def participant_spec(participant: Participant, output_dir: Path, max_voxels: Optional[int] = None,
                     lock_wait_s: Optional[float] = None) -> dict:
    spec = {"participant": participant.to_json(), "output_dir": str(Path(output_dir).resolve()),
            "max_voxels": max_voxels}
    if lock_wait_s is not None:
        spec["lock_wait_s"] = lock_wait_s
    return spec


def _child_env() -> dict:
    import BrainMeshLib
    env = dict(os.environ, **SINGLE_THREAD_ENV)
    lib = str(Path(BrainMeshLib.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join([lib] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    if not env.get("DISPLAY"):
        env.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    return env


def _forwarder():
    """A function sending a progress record to the client (a no-op outside a Dask worker)."""
    try:
        from distributed import get_worker
        worker = get_worker()
    except (ImportError, ValueError):
        return lambda record: None
    return lambda record: worker.log_event(TOPIC, record)


def participant_task(spec: dict) -> dict:
    """Run one participant in its own single-threaded process; return its status record.

    Runs on a Dask worker (or anywhere). The process's output goes to ``<prefix>_log.txt``;
    its progress is forwarded to the client. A process that ends without a status (killed,
    crashed in a library) is a failed participant with the way it ended as the reason."""
    p = Participant.from_json(spec["participant"])
    names = DerivativeNames(spec["output_dir"], p.label, p.session)
    names.folder.mkdir(parents=True, exist_ok=True)
    forward = _forwarder()
    spec = dict(spec, parent_pid=os.getpid())
    read_end, write_end = os.pipe()
    log_path = names.folder / f"{names.prefix}_log.txt"
    with open(log_path, "ab") as log:
        log.write(f"=== brainmesh attempt {time.strftime('%Y-%m-%dT%H:%M:%S')} worker pid {os.getpid()}\n".encode())
        log.flush()
        proc = subprocess.Popen([sys.executable, "-m", "BrainMeshLib.workflow.participant", json.dumps(spec),
                                 str(write_end)], env=_child_env(), pass_fds=(write_end,), stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
    os.close(write_end)
    result = None
    with os.fdopen(read_end, "r", encoding="utf-8") as lines:
        for line in lines:
            try:
                record = json.loads(line)
            except ValueError:
                continue
            if "result" in record:
                result = record["result"]
            else:
                forward(record)
    code = proc.wait()
    if result is None:
        how = f"killed by signal {-code}" if code < 0 else f"exit status {code}"
        result = dict(p.to_json(), status="failed", kind="crashed",
                      reason=f"the participant's process ended without a result ({how}; see {log_path.name})")
        _record_failure(names, result)
    forward({"participant": p.key, "stage": "done", "fraction": 1.0, "message": result["status"]})
    return result


def _record_failure(names: DerivativeNames, status: dict) -> None:
    """Write a failed status the participant could not write, unless a live run owns the folder."""
    owner = read_owner(RunPaths(names.run_dir).lock)
    if owner and owner.get("pid") not in (None, os.getpid()):
        if not is_stale(RunPaths(names.run_dir).lock, owner):
            return
    write_text(names.status, json.dumps(status, indent=1, sort_keys=True, default=str) + "\n")


class _ProgressBoard:
    """Per-participant fractions from the workers' events, printed with the overall fraction."""

    def __init__(self, keys: List[str], progress: Progress):
        self.fractions = {k: 0.0 for k in keys}
        self.progress = progress
        self.lock = threading.Lock()

    def overall(self) -> float:
        return sum(self.fractions.values()) / max(1, len(self.fractions))

    def event(self, event) -> None:
        record = event[1] if isinstance(event, tuple) else event
        key = record.get("participant")
        if key not in self.fractions:
            return
        with self.lock:
            self.fractions[key] = max(self.fractions[key], float(record.get("fraction", 0.0)))
            if record.get("stage") != "done":
                self.progress(self.overall(), f"{key} [{record.get('stage')}] "
                              f"{100 * float(record.get('fraction', 0)):.0f}% {record.get('message', '')}")

    def finished(self, key: str, status: dict, done: int) -> None:
        with self.lock:
            self.fractions[key] = 1.0
            what = "ok" if status["status"] == "ok" else f"failed: {status.get('reason', '')}"
            self.progress(self.overall(), f"{key} {what} ({done}/{len(self.fractions)} done)")


def _connect(scheduler: Optional[str], n_participants: int, workers: Optional[int]):
    """(client, cluster or None, resources for each task) for a local cluster or *scheduler*."""
    import dask
    from distributed import Client, LocalCluster
    if scheduler:
        try:
            client = Client(scheduler, timeout="15s")
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        advertised = [w.get("resources", {}) for w in client.scheduler_info().get("workers", {}).values()]
        resources = {RESOURCE: 1} if advertised and all(RESOURCE in r for r in advertised) else None
        return client, None, resources
    size = local_cluster_size(n_participants, workers)
    with dask.config.set({"distributed.scheduler.allowed-failures": 3}):
        cluster = LocalCluster(n_workers=size["workers"], threads_per_worker=1, processes=True,
                               memory_limit=size["memory_limit"], resources={RESOURCE: 1},
                               dashboard_address=None, scheduler_port=0, silence_logs=logging.ERROR)
    return Client(cluster), cluster, {RESOURCE: 1}


def run_participants(bids_dir: Path, output_dir: Path, participants: List[Participant],
                     workers: Optional[int] = None, scheduler: Optional[str] = None,
                     progress: Optional[Progress] = None, max_voxels: Optional[int] = None,
                     retries: int = 1, lock_wait_s: Optional[float] = None) -> List[dict]:
    """Every participant as one Dask task into *output_dir*; their status records, in order.

    One participant's failure never stops the others (its record says why); the caller decides
    the exit status. *workers*: size of the local cluster (default from the machine);
    *scheduler*: address of an existing one instead."""
    from distributed import as_completed
    progress = progress or silent()
    output_dir = Path(output_dir)
    client, cluster, resources = _connect(scheduler, len(participants), workers)   # before anything is written
    board = _ProgressBoard([p.key for p in participants], progress)
    results: Dict[str, dict] = {}
    try:
        output_dir.mkdir(parents=True, exist_ok=True)
        write_dataset_description(output_dir, bids_dir)
        n_workers = len(client.scheduler_info().get("workers", {}))
        progress(0.0, f"{len(participants)} participants on {n_workers} workers ({client.scheduler.address})"
                 + ("" if resources else f"; the workers advertise no '{RESOURCE}' resource"))
        client.subscribe_topic(TOPIC, board.event)
        futures = {}
        for p in participants:
            spec = participant_spec(p, output_dir, max_voxels, lock_wait_s)
            fut = client.submit(participant_task, spec, key=f"brainmesh-{p.key}-{time.time_ns()}",
                                resources=resources, retries=retries, pure=False)
            futures[fut] = p
        for fut in as_completed(futures):
            p = futures[fut]
            try:
                status = fut.result()
            except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker: the participant failed, the rest goes on
                status = dict(p.to_json(), status="failed", kind="task",
                              reason=f"{type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''}")
                _record_failure(DerivativeNames(output_dir, p.label, p.session), status)
            results[p.key] = status
            board.finished(p.key, status, len(results))
    finally:
        try:
            client.unsubscribe_topic(TOPIC)
        except Exception:  # noqa: BLE001 - the scheduler may already be gone
            pass
        client.close()
        if cluster is not None:
            cluster.close()
    return [results[p.key] for p in participants]
