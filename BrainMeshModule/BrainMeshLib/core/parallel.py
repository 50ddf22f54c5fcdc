"""Independent per-surface work spread over the machine's cores, in threads or child processes.

Most heavy loops of this stage run in libraries that release Python's global interpreter lock
(VTK filters, SimpleITK, SciPy's sparse products and k-d trees, NumPy, the numba kernels), so
threads share the cores without copying the surfaces to other processes. MeshLib's Python
bindings do not release it: a remeshing holds the lock for its whole run (a Python loop beside
it got 1 % of a core), so two remeshings on two threads take as long as one after the other.
Work that is mostly MeshLib runs in forked child processes instead (``processes=True``, on
Linux; elsewhere threads): the child inherits the inputs (copy-on-write), sends back its result
(pickled) and exits.

Results come back in the order of the items; the work of one item never depends on another's,
so the output is the same with any number of threads or processes. Progress is reported by the
caller's thread only (Slicer's progress dialog must not be touched from another thread).

``BRAINMESH_THREADS`` sets the number of threads or processes at once (default: the cores this
process may use; 1 runs everything in the caller's thread).
"""

import os
import sys
import warnings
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
              done: Optional[Callable] = None, threads: Optional[int] = None,
              processes: bool = False) -> Dict:
    """``{item: work(item)}`` for every item, computed on :func:`thread_count` threads.

    *cost*: item -> a number; the costliest items start first, so that the threads finish
    together (the white matter has ten times the faces of a ventricle). *done*: called with
    each item as it finishes, on the caller's thread (progress). An exception in any item is
    raised here, after the items started have finished.

    *processes*: each item in a forked child process instead (:func:`_map_in_children`; for
    work that holds the interpreter lock, such as MeshLib's). The work's result must pickle,
    and what the work changes in memory stays in the child. On an error or a cancel (an
    exception from *done*) the other children are stopped.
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
    if processes and can_fork():
        results = _map_in_children(work, order, done, threads)
        return {item: results[item] for item in items}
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


def can_fork() -> bool:
    """Whether :func:`map_items` may run work in forked children: on Linux (fork is the
    platform's own way there; macOS system libraries are not fork-safe, Windows has none), and
    never inside the 3D Slicer application (a forked copy of its Qt and OpenGL state is unsafe;
    Slicer's modules run the work in a child process, where forking is fine)."""
    return sys.platform.startswith("linux") and not in_slicer_application()


def in_slicer_application() -> bool:
    """Whether this process is the 3D Slicer application (its ``slicer`` module has ``app``),
    which must never be forked."""
    return getattr(sys.modules.get("slicer"), "app", None) is not None


def _run_in_child(work: Callable, item, conn) -> None:
    """The child's side of :func:`_map_in_children`: ``("ok", result)`` or ``("error", exc)``.

    The child writes to the process's own streams, not to the ones Python may have been given
    (Slicer's console is a Qt object, not to be touched from a forked copy of the application)."""
    for name in ("stdout", "stderr"):
        stream = getattr(sys, f"__{name}__", None)
        setattr(sys, name, stream if stream is not None else open(os.devnull, "w"))
    try:
        message = ("ok", work(item))
    except BaseException as exc:  # noqa: BLE001 - every failure goes back to the caller
        message = ("error", exc)
    try:
        conn.send(message)
    except Exception as exc:  # noqa: BLE001 - an exception or result that does not pickle
        conn.send(("error", RuntimeError(f"{type(exc).__name__}: {exc} (result of {item!r})")))
    finally:
        conn.close()


def _map_in_children(work: Callable, order, done: Optional[Callable], width: int) -> Dict:
    """``{item: work(item)}`` with each item in a child forked from this process, *width* at once.

    A child that dies without an answer (a crash in a C library) is a RuntimeError naming the
    item. Nothing is pickled on the way in: the child is a copy of this process.
    """
    import multiprocessing as mp
    from multiprocessing.connection import wait
    ctx = mp.get_context("fork")
    pending = list(order)
    running = {}                              # receiving end -> (item, process)
    results = {}
    try:
        while pending or running:
            while pending and len(running) < width:
                item = pending.pop(0)
                receive, send = ctx.Pipe(duplex=False)
                child = ctx.Process(target=_run_in_child, args=(work, item, send), daemon=True,
                                    name=f"brainmesh-{item}")
                with warnings.catch_warnings():
                    # the libraries' idle worker threads make Python warn of fork in a
                    # multi-threaded process; the child runs only this work and exits
                    warnings.simplefilter("ignore", DeprecationWarning)
                    child.start()
                send.close()
                running[receive] = (item, child)
            for receive in wait(list(running)):
                item, child = running.pop(receive)
                try:
                    status, value = receive.recv()
                except EOFError:
                    status, value = "died", None
                receive.close()
                child.join()
                if status == "error":
                    raise value
                if status == "died":
                    raise RuntimeError(f"the worker process for {item!r} died "
                                       f"(exit code {child.exitcode})")
                results[item] = value
                if done is not None:
                    done(item)
    finally:
        for receive, (_, child) in running.items():
            child.terminate()
            child.join()
            receive.close()
    return results


class Background:
    """Work handed to other threads while the caller goes on, e.g. each surface smoothed as soon
    as its level is settled, while the caller settles the next one::

        with Background() as bg:
            for name in names:
                ...                                   # the caller's serial work
                bg.submit(name, smooth, name)
            results = bg.results(done=report)         # {name: smooth(name)}, submission order

    On :func:`thread_count` 1 the work runs at once in the caller's thread. *done* is called on
    the caller's thread as each result is collected; an exception from the work is raised by
    :meth:`results`.
    """

    def __init__(self, threads: Optional[int] = None):
        self.threads = threads or thread_count()
        self._pool = None
        self._futures: Dict = {}

    def __enter__(self) -> "Background":
        if self.threads > 1:
            self._pool = ThreadPoolExecutor(max_workers=self.threads, thread_name_prefix="brainmesh")
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            for future in self._futures.values():
                future.cancel()
            self._pool.shutdown(wait=True)

    def submit(self, key: Hashable, work: Callable, *args) -> None:
        if self._pool is None:
            from concurrent.futures import Future
            future: Future = Future()
            try:
                future.set_result(work(*args))
            except BaseException as exc:  # noqa: BLE001 - raised by results(), as in threads
                future.set_exception(exc)
            self._futures[key] = future
        else:
            self._futures[key] = self._pool.submit(work, *args)

    def results(self, done: Optional[Callable] = None) -> Dict:
        """``{key: result}`` in the order submitted, waiting for each."""
        out = {}
        for key, future in self._futures.items():
            out[key] = future.result()
            if done is not None:
                done(key)
        return out
