"""Independent per-surface work spread over the machine's cores, in threads.

The heavy loops of this stage run in libraries that release Python's global interpreter lock
(VTK filters, MeshLib's remeshing and collision searches, SimpleITK, SciPy's sparse products
and k-d trees, NumPy), so threads share the cores without copying the surfaces to other
processes. Results come back in the order of the items; the work of one item never depends on
another's, so the output is the same with any number of threads. Progress is reported by the
caller's thread only (Slicer's progress dialog must not be touched from another thread).

``BRAINMESH_THREADS`` sets the number of threads (default: the cores this process may use).
"""

import os
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Callable, Dict, Hashable, Iterable, Optional


def thread_count() -> int:
    """Threads for per-surface work: ``BRAINMESH_THREADS``, else the usable cores (at least 1)."""
    env = os.environ.get("BRAINMESH_THREADS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise ValueError(f"BRAINMESH_THREADS must be a whole number, not {env!r}") from None
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:          # macOS, Windows
        return max(1, os.cpu_count() or 1)


def map_items(work: Callable, items: Iterable[Hashable], *, cost: Optional[Callable] = None,
              done: Optional[Callable] = None, threads: Optional[int] = None) -> Dict:
    """``{item: work(item)}`` for every item, computed on :func:`thread_count` threads.

    *cost*: item -> a number; the costliest items start first, so that the threads finish
    together (the white matter has ten times the faces of a ventricle). *done*: called with
    each item as it finishes, on the caller's thread (progress). An exception in any item is
    raised here, after the items started have finished.
    """
    items = list(items)
    threads = min(threads or thread_count(), len(items))
    if threads <= 1:
        out = {}
        for item in items:
            out[item] = work(item)
            if done is not None:
                done(item)
        return out
    order = sorted(items, key=cost, reverse=True) if cost is not None else items
    results = {}
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="brainmesh") as pool:
        futures = {pool.submit(work, item): item for item in order}
        try:
            for future in as_completed(futures):
                results[futures[future]] = future.result()
                if done is not None:
                    done(futures[future])
        except BaseException:
            for future in futures:
                future.cancel()
            raise
    return {item: results[item] for item in items}
