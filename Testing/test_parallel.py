"""Per-surface work in threads (BrainMeshLib.parallel): same results in the items' order, the
costliest started first, progress on the caller's thread, errors raised, the thread count
settable; and the surfaces stage gives the same surfaces on one thread and on two."""

import threading
import time

import numpy as np
import pytest
import SimpleITK as sitk

from BrainMeshLib import labels as L
from BrainMeshLib.parallel import map_items, thread_count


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
    from BrainMeshLib.surface_checks import check_surfaces
    from BrainMeshLib.surfaces import extract_surfaces, polydata_arrays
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
