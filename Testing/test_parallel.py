"""Per-surface work in threads (BrainMeshLib.core.parallel): same results in the items' order, the
costliest started first, progress on the caller's thread, errors raised, the thread count
settable; and the surfaces stage gives the same surfaces on one thread and on two."""

import threading
import time

import numpy as np
import pytest
import SimpleITK as sitk

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.parallel import map_items, thread_count


def test_results_come_back_for_every_item_in_the_items_order():
    out = map_items(lambda k: k * k, [5, 1, 4, 2, 3], cost=lambda k: k, threads=2)
    assert list(out) == [5, 1, 4, 2, 3]
    assert out == {5: 25, 1: 1, 4: 16, 2: 4, 3: 9}


def test_the_costliest_items_start_first_and_progress_is_reported_on_the_callers_thread():
    started, reported = [], []

    def work(k):
        started.append(k)
        time.sleep(0.02)
        return threading.current_thread().name

    names = map_items(work, list("abcdef"), cost="abcdef".index, threads=2,
                      done=lambda k: reported.append((k, threading.current_thread())))
    assert started[:2] == ["f", "e"] or started[:2] == ["e", "f"]
    assert sorted(k for k, _ in reported) == list("abcdef")
    assert all(t is threading.main_thread() for _, t in reported)
    assert all(n.startswith("brainmesh") for n in names.values())      # ran in the pool


def test_the_two_threads_run_at_once():
    """Two half-second sleeps (which release the lock as the libraries do) take half a second."""
    t = time.perf_counter()
    map_items(lambda k: time.sleep(0.5), [1, 2], threads=2)
    assert time.perf_counter() - t < 0.9


def test_an_error_in_one_item_is_raised_to_the_caller():
    def work(k):
        if k == 3:
            raise ValueError("item 3 failed")
        return k
    with pytest.raises(ValueError, match="item 3 failed"):
        map_items(work, [1, 2, 3, 4], threads=2)


def test_the_thread_count_comes_from_the_environment(monkeypatch):
    monkeypatch.setenv("BRAINMESH_THREADS", "3")
    assert thread_count() == 3
    monkeypatch.setenv("BRAINMESH_THREADS", "0")
    assert thread_count() == 1
    monkeypatch.setenv("BRAINMESH_THREADS", "two")
    with pytest.raises(ValueError, match="BRAINMESH_THREADS"):
        thread_count()
    monkeypatch.delenv("BRAINMESH_THREADS")
    assert thread_count() >= 1


def _nested_and_touching_labels() -> sitk.Image:
    """1 mm: scalp, skull, CSF, grey and white matter and two ventricles, some touching."""
    n = 48
    z, y, x = np.mgrid[:n, :n, :n].astype(float)
    r = np.sqrt((x - 23.5) ** 2 + (y - 23.5) ** 2 + (z - 23.5) ** 2)
    arr = np.zeros((n, n, n), np.uint8)
    arr[r < 22] = L.SCALP
    arr[r < 19] = L.SKULL
    arr[r < 16] = L.CSF
    arr[r < 14] = L.GREY_MATTER
    arr[(r < 10) | ((r < 14) & (x > 36))] = L.WHITE_MATTER       # white matter reaches the CSF
    arr[(np.abs(x - 18.5) < 2) & (np.abs(y - 23.5) < 5) & (np.abs(z - 23.5) < 3)] = L.LATERAL_VENTRICLES
    arr[(np.abs(x - 28.5) < 2) & (np.abs(y - 23.5) < 5) & (np.abs(z - 23.5) < 3)] = L.LATERAL_VENTRICLES
    image = sitk.GetImageFromArray(arr)
    image.SetSpacing((1.0, 1.0, 1.0))
    return image


def test_the_surfaces_are_the_same_on_one_thread_and_on_two(monkeypatch):
    from BrainMeshLib.surfaces.checks import check_surfaces
    from BrainMeshLib.surfaces.arrays import polydata_arrays
    from BrainMeshLib.surfaces.extraction import extract_surfaces
    labels = _nested_and_touching_labels()
    runs = {}
    for threads in ("1", "2"):
        monkeypatch.setenv("BRAINMESH_THREADS", threads)
        runs[threads] = extract_surfaces(labels)
    assert set(runs["1"]) == set(runs["2"]) and len(runs["1"]) >= 6
    for name in runs["1"]:
        (p1, t1), (p2, t2) = polydata_arrays(runs["1"][name]), polydata_arrays(runs["2"][name])
        assert np.array_equal(t1, t2), f"{name}: other triangles on two threads"
        assert np.array_equal(p1, p2), f"{name}: other points on two threads"
    report = check_surfaces(runs["2"])
    assert report["ok"], "; ".join(report["problems"])


# --- work in child processes (MeshLib holds the interpreter lock: threads do not share it out)

def test_work_in_processes_runs_in_children_and_comes_back_in_the_items_order():
    import os
    if not __import__("BrainMeshLib.core.parallel", fromlist=["can_fork"]).can_fork():
        pytest.skip("no fork on this platform: threads are used")
    parent = os.getpid()
    seen = []

    def work(k):
        seen.append(k)                          # the child's copy of the list
        return k * k, os.getpid()

    done = []
    out = map_items(work, [5, 1, 4, 2, 3], cost=lambda k: k, threads=2, processes=True,
                    done=done.append)
    assert list(out) == [5, 1, 4, 2, 3]
    assert {k: v for k, (v, _) in out.items()} == {5: 25, 1: 1, 4: 16, 2: 4, 3: 9}
    assert all(pid != parent for _, pid in out.values()), "an item ran in the caller's process"
    assert seen == [], "what the work changed in memory came back"
    assert sorted(done) == [1, 2, 3, 4, 5]


def test_work_in_processes_uses_no_cpu_of_the_caller():
    """Work that holds the interpreter lock (a Python loop here, a MeshLib remeshing in the
    stage) runs beside the caller, not in its time."""
    import os
    cpu = time.process_time()

    def spin(k):
        t = time.process_time()
        while time.process_time() - t < 1.0:
            pass
        return os.getpid()

    # 2 s of work: forking a large test process costs the caller some page-table copying, not seconds
    map_items(spin, [1, 2], threads=2, processes=True)
    assert time.process_time() - cpu < 0.5, "the work ran in the caller's process"


def test_an_error_or_a_crash_in_a_child_is_raised_and_no_child_is_left():
    import multiprocessing as mp
    import os

    def work(k):
        if k == 3:
            raise ValueError("item 3 failed")
        if k == 4:
            os._exit(7)                         # a crash in a C library: no answer
        time.sleep(0.05)
        return k
    with pytest.raises(ValueError, match="item 3 failed"):
        map_items(work, [1, 2, 3], threads=2, processes=True)
    with pytest.raises(RuntimeError, match=r"worker process for 4 died \(exit code 7\)"):
        map_items(work, [4, 1], threads=2, processes=True)
    assert not mp.active_children()


def test_a_cancel_from_progress_stops_the_other_children():
    import multiprocessing as mp
    from BrainMeshLib.core.errors import Cancelled

    def work(k):
        time.sleep(0.05 if k == 1 else 30)
        return k

    def done(k):
        raise Cancelled("cancelled")

    t = time.perf_counter()
    with pytest.raises(Cancelled):
        map_items(work, [1, 2, 3], threads=2, processes=True, done=done)
    assert time.perf_counter() - t < 10, "the cancel waited for the children"
    assert not mp.active_children()


def test_one_thread_runs_work_in_processes_in_the_callers_process(monkeypatch):
    import os
    monkeypatch.setenv("BRAINMESH_THREADS", "1")
    out = map_items(lambda k: os.getpid(), [1, 2], processes=True)
    assert set(out.values()) == {os.getpid()}


def test_background_work_comes_back_in_submission_order_and_raises_errors(monkeypatch):
    from BrainMeshLib.core.parallel import Background
    for threads in ("1", "2"):
        monkeypatch.setenv("BRAINMESH_THREADS", threads)
        names = []
        with Background() as bg:
            for k in (3, 1, 2):
                bg.submit(k, lambda k: (time.sleep(0.01 * k), threading.current_thread().name)[1], k)
            got = bg.results(done=names.append)
        assert list(got) == [3, 1, 2] and names == [3, 1, 2]
        if threads == "1":
            assert set(got.values()) == {threading.current_thread().name}
        with pytest.raises(ZeroDivisionError):
            with Background() as bg:
                bg.submit("x", lambda: 1 / 0)
                bg.results()
