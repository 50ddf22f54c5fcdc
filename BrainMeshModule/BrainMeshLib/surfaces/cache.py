"""Caches of the surfaces stage: geometry-keyed search structures and MeshLib topologies.

The exact checks and the gap searches ask the same surfaces again and again, so their
locators, k-d trees and MeshLib meshes are kept by a fingerprint of the surface arrays
(:func:`fingerprint`). This module owns the two process-wide caches (``_GEOMETRY_CACHE``:
search structures by geometry; ``_TOPOLOGY_CACHE``: MeshLib half-edge topologies by
triangulation) and their lock; :func:`clear` empties both, which
:func:`BrainMeshLib.surfaces.extraction.extract_surfaces` does at its end. MeshLib is a heavy
optional dependency, imported where a mesh is first built.
"""

import threading

import numpy as np
import vtk

from BrainMeshLib.surfaces.arrays import polydata_arrays

_GEOMETRY_CACHE: dict = {}
_TOPOLOGY_CACHE: dict = {}
_CACHE_LOCK = threading.Lock()        # the per-surface work runs in threads (parallel.py)


def fingerprint(*arrays: np.ndarray) -> tuple:
    """A key for the exact content of numpy arrays (shape, type and a 64-bit hash of the bytes):
    the caches of this stage are looked up many times on surfaces of a million values, where
    a cryptographic digest cost seconds per run."""
    out = []
    for a in arrays:
        a = np.ascontiguousarray(a)
        out.append((a.shape, a.dtype.str, hash(a.tobytes())))
    return tuple(out)


def geometry_cached(surface: vtk.vtkPolyData, what: str, make):
    """``make(surface)``, kept by the surface geometry (the exact checks ask the same surfaces
    again and again)."""
    pts, tris = polydata_arrays(surface)
    return cached(_GEOMETRY_CACHE, (what, fingerprint(pts, tris)), lambda: make(surface), 48)


def cached(cache: dict, key, make, limit: int):
    """``cache[key]``, made by ``make()`` when missing (the cache is emptied past *limit*
    entries); safe from several threads (two may make the same entry: the same value)."""
    with _CACHE_LOCK:
        if key in cache:
            return cache[key]
    value = make()
    with _CACHE_LOCK:
        if len(cache) > limit:
            cache.clear()
        cache[key] = value
    return value


def cached_meshlib_mesh(points: np.ndarray, tris: np.ndarray):
    """The MeshLib mesh of a surface, kept by geometry, for searches only (not to be changed):
    the exact checks and the gap searches ask the same surfaces again and again."""
    return cached(_GEOMETRY_CACHE, ("meshlib", fingerprint(points, tris)),
                  lambda: meshlib_mesh(points, tris), 48)


def meshlib_mesh(points: np.ndarray, tris: np.ndarray):
    """A MeshLib mesh of a triangle surface (float32 points), the caller's own to change.

    Building MeshLib's half-edge topology takes 0.3 s for a million faces, and this stage asks
    for many meshes of one triangulation with moved vertices (each round of the exact checks,
    each relaxation step): the topology is built once per triangulation and copied (20 ms),
    and the points are set.
    """
    import meshlib.mrmeshnumpy as mn
    import meshlib.mrmeshpy as mr
    tris = np.ascontiguousarray(tris, dtype=np.int32)
    verts = np.ascontiguousarray(points, dtype=np.float32)
    key = fingerprint(tris) + ((len(verts),),)
    with _CACHE_LOCK:
        base = _TOPOLOGY_CACHE.get(key)
    if base is None:
        base = mn.meshFromFacesVerts(tris, verts)
        with _CACHE_LOCK:
            if len(_TOPOLOGY_CACHE) >= 8:
                _TOPOLOGY_CACHE.pop(next(iter(_TOPOLOGY_CACHE)))
            _TOPOLOGY_CACHE[key] = base
    if base.points.size() != len(verts):     # MeshLib added vertices (non-manifold input)
        return mn.meshFromFacesVerts(tris, verts)
    mesh = mr.Mesh(base)
    mesh.points.vec = mn.fromNumpyArray(verts)
    mesh.invalidateCaches()
    return mesh


def clear() -> None:
    """Empty both caches (the search structures by geometry, then the MeshLib topologies)."""
    _GEOMETRY_CACHE.clear()
    _TOPOLOGY_CACHE.clear()
