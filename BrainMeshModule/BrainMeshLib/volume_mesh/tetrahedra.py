"""Tetrahedral multi-compartment head mesh from the nested compartment surfaces (Gmsh, TetGen).

The closed, disjoint compartment surfaces together form a piecewise linear complex; the
mesher fills it and every surface triangle becomes a face of tetrahedra, so the mesh
conforms across each interface. The surfaces come from the surfaces stage clean by
construction and are checked here (:func:`require_clean`): a surface that is not clean is
refused with the failed check named, never repaired. Each region the surfaces bound takes
the label the label map holds at most of its tetrahedron centroids.

Default mesher: Gmsh's HXT (parallel Delaunay) on the surfaces as they are, with its
sliver optimisation. The interior is graded: a simulation needs fine tetrahedra at the
tissue interfaces, not deep in the white matter, so the sizes grow with the distance from
the nearest surface triangle (and short surface edge) by :data:`INTERIOR_GROWTH` mm per mm,
through Gmsh's Extend fields (:func:`_size_fields`); on the 1 mm phantom 24 % fewer
tetrahedra and 40 % less CPU time in the tetrahedra step (:data:`INTERIOR_GROWTH` has the table).
What limits quality is the surface: a tetrahedron's circumsphere holds the circumcircle of
each face, so one on a triangle whose smallest angle is under 14.5 degrees has a
radius-edge ratio over 2 whatever the mesher does, and a short surface edge in a layer too
thin for interior nodes (the cortex between the white- and grey-matter surfaces) gives the
same; :func:`mesh_quality.bad_tetrahedra_causes` splits the bad tetrahedra so. Most of
the latter are not forced, though: HXT sizes a surface node by the mean of its edges, so
next to a short edge the interior tetrahedra are too large. Sizes graded from the short
surface edges (:func:`short_edge_sizes`, Gmsh distance fields as the background size)
raise the share of tetrahedra within both quality bounds (figures and the options tried:
docs/validation.md, "Tetrahedral mesh: trials").

TetGen remains the fallback and the start of the optional MMG3D improvement (``improve``):
TetGen ``-pY``, then the bad tetrahedra and two rings of neighbours remeshed with MMG3D
(mmgpy), surfaces and cut frozen (``-nosurf``), stitched back. Every mesher runs in a child
process (:func:`_in_child`): a crash of its C/C++ code is an error, not the end of the caller.

References
----------
Geuzaine C, Remacle J-F. Gmsh: a 3-D finite element mesh generator with built-in pre- and
post-processing facilities. Int J Numer Methods Eng 2009;79(11):1309-1331. doi:10.1002/nme.2579
Marot C, Pellerin J, Remacle J-F. One machine, one minute, three billion tetrahedra (HXT).
Int J Numer Methods Eng 2019;117(9):967-990. doi:10.1002/nme.5987
Si H. TetGen, a Delaunay-based quality tetrahedral mesh generator. ACM Trans Math Softw
2015;41(2):11. doi:10.1145/2629697
Dapogny C, Dobrzynski C, Frey P. Three-dimensional adaptive domain remeshing, implicit domain
meshing, and applications to free and moving boundary problems (MMG3D). J Comput Phys
2014;262:358-378. doi:10.1016/j.jcp.2014.01.005
Tran AP, Yan S, Fang Q. Improving model-based fNIRS analysis using mesh-based anatomical and
light-transport models (brain2mesh). Neurophotonics 2020;7(1):015008. doi:10.1117/1.NPh.7.1.015008
"""

import os
import tempfile
import warnings
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import SimpleITK as sitk
import vtk

from BrainMeshLib.core.parallel import in_slicer_application
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.surfaces.arrays import polydata_arrays
from BrainMeshLib.surfaces.checks import check_surfaces
from BrainMeshLib.surfaces.fields import tissue_map
from BrainMeshLib.surfaces.pieces import surface_components
from BrainMeshLib.surfaces.tree import SURFACE_TREE
from BrainMeshLib.volume_mesh.grids import tet_grid, tet_volumes
from BrainMeshLib.volume_mesh.quality import min_dihedral_angles_deg, radius_edge_ratios

#: quality asked of TetGen: the bounds checked in mesh_quality.tsv (2.0, 10 degrees)
TETGEN_RADIUS_EDGE = 2.0
TETGEN_MIN_DIHEDRAL_DEG = 10.0
#: HXT optimises the tetrahedra with an aspect ratio under this (Gmsh's default 0.3).
#: 0.2 keeps the quality of 0.3 at three quarters of its CPU time (docs/validation.md, "Tetrahedral mesh: trials").
GMSH_OPTIMIZE_THRESHOLD = 0.2
#: Graded interior: sizes grow by this many mm per mm of distance from the nearest surface
#: triangle and from the nearest short surface edge, up to INTERIOR_MAX_MM (None: the sizes HXT
#: interpolates from the surface triangles, about the surface edge throughout, and the
#: short-edge ramps alone). 0.25 keeps the quality bound for fewer tetrahedra than no grading
#: (docs/validation.md, "Tetrahedral mesh: trials").
INTERIOR_GROWTH: Optional[float] = 0.25
INTERIOR_MAX_MM = 6.0


def tetrahedralize(surfaces: Dict[str, vtk.vtkPolyData], labels: sitk.Image, *,
                   gap_mm: float = 0.2,
                   max_volume_mm3: Optional[float] = None,
                   radius_edge: float = TETGEN_RADIUS_EDGE,
                   min_dihedral_deg: float = TETGEN_MIN_DIHEDRAL_DEG,
                   improve: bool = False,
                   mesher: str = "gmsh",
                   interior_growth: Optional[float] = INTERIOR_GROWTH,
                   progress: Optional[Progress] = None) -> vtk.vtkUnstructuredGrid:
    """Tetrahedra filling the scalp surface, conforming to every compartment surface.

    Parameters
    ----------
    surfaces : name -> closed, disjoint surface (from :func:`surfaces.extract_surfaces`);
        only the compartment surfaces (:data:`surfaces.SURFACE_TREE`) are used. They must
        pass :func:`surface_checks.check_surfaces` (closed, manifold, unfolded, outward,
        nested without crossing, *gap_mm* apart): they are meshed as they are, never repaired.
    labels : the label map, to name the regions (vessels count as the tissue around them).
    gap_mm : smallest distance (mm) the surfaces must keep from each other.
    max_volume_mm3 : largest tetrahedron volume (mm^3); default none (sizes follow the surfaces).
    radius_edge : largest circumradius / shortest edge (dimensionless) a tetrahedron may have.
    min_dihedral_deg : smallest dihedral angle (degrees) a tetrahedron may have.
    improve : start from TetGen with the surfaces kept (``-pY``) and remesh the tetrahedra
        that miss the bounds with MMG3D, surfaces frozen (:func:`improve_quality`). Off by
        default: on the 1.5 mm phantom it raises the share within both bounds from 96.7 %
        (TetGen ``-pY``; 97.5 % with TetGen's refinement) to 99.05 % but costs about 380 s of
        CPU (MMG3D on nearly the whole mesh, since the bad
        tetrahedra line every surface); the remaining ones sit on short surface edges that a
        frozen surface cannot lose.
    mesher : ``"gmsh"`` (default: :func:`gmsh_tetrahedra`, surfaces kept, HXT with its
        optimisation; TetGen when Gmsh is missing or fails, said in the notes) or
        ``"tetgen"`` (:func:`tetgen_attempts`). *improve* and *max_volume_mm3* use TetGen.
    interior_growth : Gmsh only: growth of the sizes (mm per mm) away from the surfaces, the
        graded interior (:func:`gmsh_tetrahedra`); None for the surface sizes throughout.
    progress : progress reporter.

    Returns
    -------
    vtkUnstructuredGrid of linear tetrahedra (LPS mm) with cell data "label" (uint8,
    docs/DESIGN.md values).

    Raises
    ------
    ValueError
        when there is no compartment surface, or the surfaces fail a check (the message
        names the first failed check, e.g. ``grey_matter: 2 self-intersecting triangle pairs``).
    RuntimeError
        when TetGen fails on every attempt.
    """
    progress = progress or silent()
    names = [n for n, _, _ in SURFACE_TREE if n in surfaces]
    if not names:
        raise ValueError("no compartment surface to mesh")
    notes: List[str] = []
    surfaces = {n: surfaces[n] for n in names}
    if mesher not in ("gmsh", "tetgen"):
        raise ValueError(f"mesher must be 'gmsh' or 'tetgen', not {mesher!r}")
    checked: List[bool] = []
    tissue: List[np.ndarray] = []

    def check() -> None:         # refused before any mesh is used (never repaired)
        if not checked:
            require_clean(surfaces, gap_mm)
            checked.append(True)

    def meanwhile() -> None:     # while Gmsh works: the checks, and the labels to name regions
        check()
        tissue.append(label_tissue(labels))
    n_tri = sum(s.GetNumberOfPolys() for s in surfaces.values())
    nodes = None
    if mesher == "gmsh" and not improve and max_volume_mm3 is None:
        progress(0.05, f"Gmsh (HXT) on {n_tri} surface triangles")
        try:
            # the surfaces are checked while Gmsh meshes them in its child process (the check's
            # time hides behind Gmsh's); a failed check stops Gmsh
            nodes, elems, region = gmsh_tetrahedra([surfaces[n] for n in names],
                                                   interior_growth=interior_growth, meanwhile=meanwhile)
        except (ImportError, RuntimeError) as exc:
            check()              # unclean surfaces: that is the error, not the mesher's
            notes.append(f"Gmsh failed ({str(exc).strip().splitlines()[0]}); meshed with TetGen")
            nodes = None
        except Exception:
            check()
            raise
    check()
    if nodes is None:
        progress(0.05, f"TetGen on {n_tri} surface triangles")
        nodes, elems, region = _tetgen_with_fallbacks(surfaces, names, notes, radius_edge,
                                                      min_dihedral_deg, max_volume_mm3, improve)
    if improve:
        progress(0.6, f"{len(elems)} tetrahedra; improving the ones off the quality bounds (MMG3D)")
        nodes, elems, region, improve_notes = improve_quality(
            nodes, elems, region, radius_edge=radius_edge, min_dihedral_deg=min_dihedral_deg)
        notes.extend(improve_notes)
    progress(0.85, f"{len(elems)} tetrahedra; naming regions")
    tet_label = region_labels(nodes, elems, region, labels, tissue=tissue[0] if tissue else None)
    grid = tet_grid(nodes, elems, tet_label)
    _set_notes(grid, notes)
    for note in notes:
        progress(0.99, f"note: {note}")
    progress(1.0, "tetrahedral mesh ready")
    return grid


def _tetgen_with_fallbacks(surfaces, names, notes, radius_edge, min_dihedral_deg, max_volume_mm3,
                           surface_kept_first):
    """TetGen through :func:`tetgen_attempts`; as a last resort without a ventricle."""
    nodes = elems = attrib = None
    errors: List[str] = []
    kept = list(names)
    # last resort: mesh without a ventricle (never without a main compartment: a mesh that
    # calls the whole head scalp is worse than none)
    main = {"scalp", "skull", "csf", "grey_matter", "white_matter"}
    for drop in [None] + [n for n in reversed(names) if n not in main]:
        if drop is not None:
            kept.remove(drop)
        points, faces = _plc_arrays([surfaces[n] for n in kept])
        for label, kw in tetgen_attempts(radius_edge, min_dihedral_deg, max_volume_mm3,
                                         surface_kept_first=surface_kept_first):
            try:
                nodes, elems, attrib = _run_tetgen(points, faces, kw)
            except RuntimeError as exc:
                errors.append(f"{label}: {str(exc).strip().splitlines()[0]}")
                continue
            if errors:
                notes.append("TetGen failed with " + "; ".join(errors) + f"; meshed {label}")
            if drop is not None:
                notes.append("surfaces left out of the tetrahedral mesh: "
                             + ", ".join(n for n in names if n not in kept))
            break
        if nodes is not None:
            break
    if nodes is None:
        raise RuntimeError("TetGen failed on every strategy: " + "; ".join(errors))
    elems = np.asarray(elems, dtype=np.int64)[:, :4]
    region = np.asarray(attrib).reshape(-1).astype(np.int64) if np.size(attrib) else np.zeros(len(elems), np.int64)
    return nodes, elems, region


def require_clean(surfaces: Dict[str, vtk.vtkPolyData], gap_mm: float = 0.2) -> None:
    """Raise ValueError unless the surfaces pass :func:`surface_checks.check_surfaces`.

    The surfaces stage makes them clean by construction; a surface that is not (a fold, a
    crossing, a gap under *gap_mm* mm) would make TetGen fail or mesh the wrong region, so
    it is refused with the failed checks named, not repaired here.
    """
    report = check_surfaces(surfaces, gap_mm=gap_mm)
    if not report["ok"]:
        problems = report["problems"]
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise ValueError(f"surfaces not clean enough to mesh: {problems[0]}{more}")


def tetgen_attempts(radius_edge: float, min_dihedral_deg: float,
                    max_volume_mm3: Optional[float],
                    surface_kept_first: bool = False) -> List[Tuple[str, dict]]:
    """The TetGen runs tried in turn, from the asked quality to a plain conforming mesh.

    1. quality (``-pq/a -A``) as asked; 2. the same without splitting the surface
    triangles (``-Y``: Steiner points only inside, which avoids ``split_subface`` /
    ``recoversubfaces`` failures on close, thin layers); 3. ``-Y`` with a looser quality
    (radius-edge 3, no dihedral bound); 4. ``-pY -A`` without quality refinement.
    With *surface_kept_first* (the start for :func:`improve_quality`), 4 comes first: every
    surface triangle stays a mesh face and TetGen takes a third of the time (20 s instead of
    63 s of CPU on the 1.5 mm phantom; 96.7 % instead of 97.5 % of tetrahedra within both
    bounds, the refinement leaving the same tetrahedra on the surfaces bad).
    """
    base = dict(plc=True, regionattrib=True, quiet=True, steinerleft=-1)
    vol = dict(fixedvolume=True, maxvolume=float(max_volume_mm3)) if max_volume_mm3 else {}
    quality = dict(quality=True, minratio=float(radius_edge), mindihedral=float(min_dihedral_deg))
    attempts = [
        ("with quality bounds", {**base, **quality, **vol}),
        ("with quality bounds, surface kept (-Y)", {**base, **quality, **vol, "nobisect": True}),
        ("with looser quality (radius-edge 3), surface kept (-Y)",
         {**base, **vol, "quality": True, "minratio": max(3.0, float(radius_edge)),
          "mindihedral": 0.0, "nobisect": True}),
        ("without quality refinement, surface kept (-Y)", {**base, "nobisect": True}),
    ]
    return attempts[-1:] + attempts[:-1] if surface_kept_first else attempts


def gmsh_tetrahedra(polys: Sequence[vtk.vtkPolyData], *, optimize: bool = True,
                    optimize_threshold: float = GMSH_OPTIMIZE_THRESHOLD,
                    grade_short_edges: bool = True,
                    interior_growth: Optional[float] = INTERIOR_GROWTH,
                    interior_max_mm: float = INTERIOR_MAX_MM,
                    threads: Optional[int] = None,
                    meanwhile: Optional[Callable[[], None]] = None) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gmsh (HXT, parallel Delaunay) tetrahedra of the regions the closed surfaces bound.

    Every connected piece of a surface is a discrete Gmsh surface whose triangles are kept
    as they are (every surface triangle is a face of the mesh); each piece bounds one volume
    from outside, less the pieces directly inside it (:func:`surface_components`). Sizes
    inside follow the surface triangles (HXT: the mean length of the edges at each surface
    node, interpolated), except near short surface edges (:func:`short_edge_sizes`), where
    the size starts at the short edge and grows with distance; HXT's optimisation
    (``Mesh.Optimize``) removes the slivers. With *interior_growth* (the default) the sizes
    grow away from the surfaces instead (graded interior, :func:`_size_fields`): each surface
    triangle and each short-edge point sizes the space around it, growing by
    *interior_growth* mm per mm up to *interior_max_mm*, so a compartment's depth (the white
    matter, the thick scalp) gets fewer, larger tetrahedra; the surface triangles stay as
    they are. Two Gmsh Extend fields (a kd-tree query each) give these sizes, against the 11
    Distance fields of the short-edge ramps otherwise (6 s of Gmsh's 27 s on the 1.5 mm
    phantom for the queries alone): the tetrahedra step takes 45 % less wall time on the
    1 mm phantom (19 s instead of 36 s).

    Parameters
    ----------
    polys : the closed, disjoint surfaces (LPS mm).
    optimize : run HXT's optimisation (edge removal, flips, node relocation).
    grade_short_edges : graded sizes from the short surface edges (Gmsh Distance and
        Threshold fields, the background size). Without, a node of a 0.6 mm edge among
        1.6 mm edges gets a 1.2 mm size and its tetrahedra a radius-edge ratio over 2:
        on the 1.5 mm phantom truth 99.66 % of 1.98 M tetrahedra within both bounds
        without, 99.90 % of 2.32 M with (Gmsh 17 -> 35 s CPU).
    optimize_threshold : HXT optimises the tetrahedra whose aspect ratio (inradius over
        longest edge, 1 for the regular tetrahedron) is under this value
        (``Mesh.OptimizeThreshold``; Gmsh's default 0.3). See :data:`GMSH_OPTIMIZE_THRESHOLD`.
    interior_growth : size increase (mm per mm of distance, dimensionless) away from the
        surfaces and the short surface edges; None (or 0) for the sizes of the surfaces throughout
        (the behaviour before the graded interior). Measured figures at
        :data:`INTERIOR_GROWTH`; above 0.3 the share of tetrahedra within both bounds drops
        under 99.9 % on the phantom.
    interior_max_mm : largest interior size (mm) of the graded interior.
    threads : threads of the Delaunay and optimisation passes (default: all cores).
    meanwhile : called while Gmsh works in its child process (:func:`_in_child`).

    Returns
    -------
    (nodes (n, 3) mm, elems (m, 4) positively oriented, region (m,) number of the piece
    that bounds each tetrahedron from outside).
    """
    pieces, parent = surface_components(polys)
    threads = threads or os.cpu_count() or 1
    sizes = short_edge_sizes(pieces) if grade_short_edges else []
    interior = interior_extension(pieces, interior_growth, interior_max_mm) if interior_growth else None
    nodes, elems, region = _in_child(_gmsh_worker, pieces, parent, optimize, float(optimize_threshold),
                                     sizes, interior, int(threads), crashed="Gmsh crashed",
                                     meanwhile=meanwhile)
    if len(elems) == 0:
        raise RuntimeError("Gmsh made no tetrahedra")
    # the size points are Gmsh nodes of no tetrahedron (a mask: np.unique of the 4 m node
    # numbers takes seconds)
    mark = np.zeros(len(nodes), dtype=bool)
    mark[elems.ravel()] = True
    used = np.flatnonzero(mark)
    if len(used) < len(nodes):
        renum = np.full(len(nodes), -1, dtype=np.int64)
        renum[used] = np.arange(len(used))
        nodes, elems = nodes[used], renum[elems]
    flip = tet_volumes(nodes, elems) < 0
    elems[flip] = elems[flip][:, [0, 2, 1, 3]]
    return nodes, elems, region


#: a surface node is "short" when its shortest edge is under this share of its mean edge
SHORT_EDGE_RATIO = 0.8
#: sizes near a short edge: grow by this many mm per mm of distance, over this reach (mm); the
#: pair tried that keeps the quality bound with the fewest tetrahedra (docs/validation.md, "Figures behind the constants")
SIZE_GROWTH = 0.3
SIZE_REACH_MM = 3.0
#: short-edge sizes are grouped in classes this wide (mm), one Gmsh distance field each
SIZE_CLASS_MM = 0.2
#: graded interior: the short-edge classes in this many groups, one Gmsh Extend field each
#: (the nearest short-edge point of a group sizes a point); more groups cost tetrahedra and
#: gained no quality (docs/validation.md, "Figures behind the constants")
SHORT_EDGE_GROUPS = 1


def short_edge_sizes(pieces: Sequence[Tuple[np.ndarray, np.ndarray]], *,
                     ratio: float = SHORT_EDGE_RATIO,
                     class_mm: float = SIZE_CLASS_MM) -> List[Tuple[float, np.ndarray]]:
    """Mesh sizes (mm) to start from at the surface nodes with a short edge.

    A node whose shortest edge is under *ratio* times its mean edge (where the surfaces
    stage halved the edges in a thin sheet, or a remeshed edge came out short) is a size
    point; the points are grouped by their shortest edge in classes *class_mm* wide (each
    class sized at its lower bound, at least half a class).

    Parameters
    ----------
    pieces : (points (n, 3) mm, triangles (m, 3)) of each surface piece.
    ratio : shortest over mean edge under which a node counts as short.
    class_mm : width of a size class (mm).

    Returns
    -------
    list of (size_mm, points (k, 3) mm), one per class.
    """
    pts_all, shortest = [], []
    for pts, tris in pieces:
        if len(tris) == 0:
            continue
        edges = _unique_edges(tris)
        length = np.linalg.norm(pts[edges[:, 0]] - pts[edges[:, 1]], axis=1)
        low = np.full(len(pts), np.inf)
        total = np.zeros(len(pts))
        count = np.zeros(len(pts))
        for end in (0, 1):
            np.minimum.at(low, edges[:, end], length)
            np.add.at(total, edges[:, end], length)
            np.add.at(count, edges[:, end], 1)
        short = (count > 0) & (low < ratio * total / np.maximum(count, 1))
        pts_all.append(pts[short])
        shortest.append(low[short])
    if not pts_all:
        return []
    pts_all, shortest = np.concatenate(pts_all), np.concatenate(shortest)
    cls = np.floor(shortest / class_mm).astype(np.int64)
    return [(max(float(c) * class_mm, 0.5 * class_mm), pts_all[cls == c]) for c in np.unique(cls)]


def _unique_edges(tris: np.ndarray) -> np.ndarray:
    """The edges (k, 2) of triangles (m, 3), each once, lower node first (sorted int64 keys:
    np.unique with axis=0 is far slower)."""
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [0, 2]]]), axis=1).astype(np.int64)
    n = int(e.max()) + 1 if len(e) else 1
    key = np.sort(e[:, 0] * n + e[:, 1])
    key = key[np.concatenate([[True], key[1:] != key[:-1]])]
    return np.stack([key // n, key % n], axis=1)


def interior_extension(pieces: Sequence[Tuple[np.ndarray, np.ndarray]], growth: float,
                       max_mm: float) -> Tuple[float, float, float]:
    """Reach and size (mm) of the Gmsh Extend field that grows the sizes away from the surfaces.

    Gmsh's Extend field sizes a point at distance d from the nearest surface triangle
    (barycentre) of mean edge s as s + (max_mm - s) d / dist_max up to dist_max, max_mm beyond;
    dist_max is chosen so that the growth is *growth* mm per mm at the median triangle size.

    Parameters
    ----------
    pieces : (points (n, 3) mm, triangles (m, 3)) of each surface piece.
    growth : size increase (mm) per mm of distance from the surfaces.
    max_mm : largest size (mm).

    Returns
    -------
    (dist_max_mm, size_max_mm, growth)
    """
    means = []
    for pts, tris in pieces:
        if len(tris):
            c = pts[tris]
            means.append((np.linalg.norm(c[:, 0] - c[:, 1], axis=1) + np.linalg.norm(c[:, 1] - c[:, 2], axis=1)
                          + np.linalg.norm(c[:, 2] - c[:, 0], axis=1)) / 3.0)
    typical = float(np.median(np.concatenate(means))) if means else 1.0
    size_max = max(float(max_mm), typical)
    return max((size_max - typical) / float(growth), 1e-3), size_max, float(growth)


def _size_fields(gmsh, sizes, interior=None, n_surfaces: int = 0, first_node: int = 1,
                 first_element: int = 1) -> None:
    """Background size of the Gmsh model, the smaller of these fields.

    Without *interior*: for each class of :func:`short_edge_sizes`, size_mm at its points
    growing by SIZE_GROWTH per mm up to SIZE_REACH_MM (Distance and Threshold fields; a
    kd-tree query per class and point); elsewhere the sizes HXT interpolates from the surfaces.

    With *interior* (dist_max_mm, size_max_mm, growth from :func:`interior_extension`): Gmsh's
    Extend field of the surfaces (the mean edge of the nearest surface triangle, growing to
    size_max_mm at dist_max_mm), and one more Extend field per group of short-edge classes
    (:data:`SHORT_EDGE_GROUPS`): each short-edge point is the barycentre of a small equilateral
    triangle with edges of its class size (an extra discrete surface of no volume, numbered
    from *first_node* / *first_element*; Extend sizes by the mean edge of the nearest
    triangle), so one kd-tree query gives the nearest short-edge size, growing by about
    *growth* per mm. HXT then takes the interior sizes from the fields alone
    (``Mesh.MeshSizeExtendFromBoundary`` 0); the surface nodes keep their mean-edge sizes.
    """
    fields = []
    if interior is not None:
        dist_max, size_max, growth = interior
        ext = gmsh.model.mesh.field.add("Extend")
        gmsh.model.mesh.field.setNumbers(ext, "SurfacesList", list(range(1, n_surfaces + 1)))
        gmsh.model.mesh.field.setNumber(ext, "DistMax", float(dist_max))
        gmsh.model.mesh.field.setNumber(ext, "SizeMax", float(size_max))
        gmsh.model.mesh.field.setNumber(ext, "Power", 1.0)
        fields.append(ext)
        # the interior sizes come from the fields alone, not from the surface sizes interpolated
        # (HXT takes the smaller of the two, which would cap the growth at the surface sizes)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        groups = np.array_split(np.arange(len(sizes)), max(1, min(SHORT_EDGE_GROUPS, len(sizes)))) if sizes else []
        tag = n_surfaces
        for group in groups:
            size = np.concatenate([np.full(len(sizes[k][1]), sizes[k][0]) for k in group])
            centre = np.concatenate([sizes[k][1] for k in group])
            # corners at size / sqrt(3) from the centre: edges of length size, barycentre the point
            turn = np.radians([90.0, 210.0, 330.0])
            u, v = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
            corners = centre[:, None, :] + (size[:, None, None] / np.sqrt(3.0)) * (
                np.cos(turn)[None, :, None] * u + np.sin(turn)[None, :, None] * v)
            tag += 1
            gmsh.model.addDiscreteEntity(2, tag)
            gmsh.model.mesh.addNodes(2, tag, np.arange(first_node, first_node + 3 * len(size)),
                                     corners.ravel())
            gmsh.model.mesh.addElementsByType(tag, 2, np.arange(first_element, first_element + len(size)),
                                              np.arange(first_node, first_node + 3 * len(size)))
            first_node += 3 * len(size)
            first_element += len(size)
            s_ref = float(np.median(size))
            short = gmsh.model.mesh.field.add("Extend")
            gmsh.model.mesh.field.setNumbers(short, "SurfacesList", [tag])
            gmsh.model.mesh.field.setNumber(short, "DistMax", max(size_max - s_ref, 0.0) / growth + 1e-3)
            gmsh.model.mesh.field.setNumber(short, "SizeMax", float(size_max))
            gmsh.model.mesh.field.setNumber(short, "Power", 1.0)
            fields.append(short)
        sizes = []
    for size, pts in sizes:
        tags = [gmsh.model.geo.addPoint(float(x), float(y), float(z)) for x, y, z in pts]
        gmsh.model.geo.synchronize()
        dist = gmsh.model.mesh.field.add("Distance")
        gmsh.model.mesh.field.setNumbers(dist, "PointsList", tags)
        ramp = gmsh.model.mesh.field.add("Threshold")
        gmsh.model.mesh.field.setNumber(ramp, "InField", dist)
        gmsh.model.mesh.field.setNumber(ramp, "SizeMin", size)
        gmsh.model.mesh.field.setNumber(ramp, "SizeMax", size + SIZE_GROWTH * SIZE_REACH_MM)
        gmsh.model.mesh.field.setNumber(ramp, "DistMin", 0.0)
        gmsh.model.mesh.field.setNumber(ramp, "DistMax", SIZE_REACH_MM)
        gmsh.model.mesh.field.setNumber(ramp, "StopAtDistMax", 1)   # no bound farther away
        fields.append(ramp)
    if fields:
        smallest = gmsh.model.mesh.field.add("Min")
        gmsh.model.mesh.field.setNumbers(smallest, "FieldsList", fields)
        gmsh.model.mesh.field.setAsBackgroundMesh(smallest)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)


def _gmsh_worker(pieces, parent, optimize, optimize_threshold, sizes, interior, threads):
    import gmsh
    gmsh.initialize(readConfigFiles=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.NumThreads", int(threads))
        gmsh.model.add("head")
        node0 = elem0 = 1
        for k, (pts, tris) in enumerate(pieces):
            gmsh.model.addDiscreteEntity(2, k + 1)
            gmsh.model.mesh.addNodes(2, k + 1, np.arange(node0, node0 + len(pts)), pts.ravel())
            gmsh.model.mesh.addElementsByType(k + 1, 2, np.arange(elem0, elem0 + len(tris)),
                                              (tris + node0).ravel())
            node0 += len(pts)
            elem0 += len(tris)
        loops = [gmsh.model.geo.addSurfaceLoop([k + 1]) for k in range(len(pieces))]
        for k in range(len(pieces)):
            gmsh.model.geo.addVolume([loops[k]] + [loops[j] for j in np.nonzero(parent == k)[0]], k + 1)
        gmsh.model.geo.synchronize()
        gmsh.option.setNumber("Mesh.Algorithm3D", 10)
        gmsh.option.setNumber("Mesh.MaxNumThreads3D", int(threads))
        gmsh.option.setNumber("Mesh.Optimize", 1 if optimize else 0)
        gmsh.option.setNumber("Mesh.OptimizeThreshold", float(optimize_threshold))
        _size_fields(gmsh, sizes, interior, len(pieces), node0, elem0)
        gmsh.model.mesh.generate(3)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        index = np.zeros(int(tags.max()) + 1, dtype=np.int64)
        index[tags] = np.arange(len(tags))
        elems, region = [], []
        for _, tag in gmsh.model.getEntities(3):
            types, _, conn = gmsh.model.mesh.getElements(3, tag)
            for kind, c in zip(types, conn):
                if kind == 4:       # 4-node tetrahedron
                    e = index[np.asarray(c, dtype=np.int64).reshape(-1, 4)]
                    elems.append(e)
                    region.append(np.full(len(e), tag, dtype=np.int64))
        if not elems:
            return coords.reshape(-1, 3), np.zeros((0, 4), np.int64), np.zeros(0, np.int64)
        return coords.reshape(-1, 3).astype(np.float64), np.concatenate(elems), np.concatenate(region)
    finally:
        gmsh.finalize()


def _in_child(worker, *args, crashed: str, meanwhile: Optional[Callable[[], None]] = None):
    """``worker(*args)`` run in one child process; its result, or RuntimeError if the child dies.

    *meanwhile*: called here while the child works (the checks of the surfaces it meshes);
    an exception from it stops the child and is raised.

    The meshers are C/C++ libraries that can abort the whole process (TetGen corrupts its
    heap on crossing surfaces and glibc aborts it; Gmsh and MMG3D may crash on bad input).
    In a child the caller survives: a dead child is a RuntimeError saying *crashed*, with
    the last line the child printed (e.g. ``malloc(): corrupted top size``). The child works
    in a temporary directory (TetGen drops ``_skipped.face`` / ``.node`` where it runs) and
    its output goes to a log there instead of the terminal, so an expected failure is quiet.
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool
    method = "fork" if "fork" in mp.get_all_start_methods() and not in_slicer_application() else "spawn"
    with tempfile.TemporaryDirectory(prefix="brainmesh_mesher_") as tmp:
        log = os.path.join(tmp, "child.log")
        try:
            with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context(method),
                                     initializer=_quiet_child, initargs=(tmp, log)) as pool:
                with warnings.catch_warnings():
                    # the libraries' idle worker threads make Python warn of fork in a
                    # multi-threaded process; the child runs only the mesher and exits
                    warnings.simplefilter("ignore", DeprecationWarning)
                    future = pool.submit(worker, *args)      # (the child is forked here)
                if meanwhile is not None:
                    try:
                        meanwhile()
                    except BaseException:
                        for child in list((getattr(pool, "_processes", None) or {}).values()):
                            child.terminate()
                        raise
                return future.result()
        except BrokenProcessPool:
            last = ""
            if os.path.exists(log):
                with open(log, "rb") as fh:
                    lines = [ln.strip() for ln in fh.read().decode("utf-8", "replace").splitlines() if ln.strip()]
                # the last words before Python's own abort report
                said = [ln for ln in lines if not ln.startswith(("Fatal Python error", "Current thread",
                                                                  "File ", "Extension modules"))]
                last = said[-1] if said else ""
            raise RuntimeError(crashed + (f": {last}" if last else "")) from None


def _quiet_child(workdir: str, log: str) -> None:
    """Child set-up for :func:`_in_child`: work in *workdir*, print into *log*, no crash report."""
    import faulthandler
    import sys
    os.chdir(workdir)
    faulthandler.disable()
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - a closed stream has nothing to flush
            pass
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)


def _plc_arrays(polys: Sequence[vtk.vtkPolyData]) -> Tuple[np.ndarray, np.ndarray]:
    pts_all, tris_all, offset = [], [], 0
    for poly in polys:
        p, t = polydata_arrays(poly)
        pts_all.append(p)
        tris_all.append(t + offset)
        offset += len(p)
    return np.concatenate(pts_all), np.concatenate(tris_all).astype(np.int32)


def _run_tetgen(points: np.ndarray, faces: np.ndarray, kw: dict):
    """One TetGen run in a child process working in a temporary directory (:func:`_in_child`).

    TetGen writes ``_skipped.face`` / ``_skipped.node`` into the current directory when it
    rejects the input, and on self-intersecting inputs it corrupts its heap and glibc aborts
    the process (every attempt of :func:`tetgen_attempts` on two crossing spheres); in a
    child neither reaches the caller: a crash is a one-line RuntimeError, printed nowhere.
    :func:`tetrahedralize` refuses crossing surfaces before TetGen sees them.
    """
    nodes, elems, attrib = _in_child(_tetgen_worker, points, faces, kw,
                                     crashed="TetGen crashed (the surfaces probably intersect)")
    if len(elems) == 0:
        raise RuntimeError("no tetrahedra")
    return nodes, elems, attrib


def _tetgen_worker(points, faces, kw):
    import tetgen
    nodes, elems, attrib, _ = tetgen.TetGen(points, faces).tetrahedralize(**kw)
    return np.asarray(nodes, dtype=np.float64), np.asarray(elems), np.asarray(attrib)


def quality_ok(nodes: np.ndarray, elems: np.ndarray, radius_edge: float = TETGEN_RADIUS_EDGE,
               min_dihedral_deg: float = TETGEN_MIN_DIHEDRAL_DEG) -> np.ndarray:
    """Which tetrahedra meet both bounds (radius-edge <= *radius_edge*, dihedral >= *min_dihedral_deg*)."""
    rer = radius_edge_ratios(nodes, elems)
    dih = min_dihedral_angles_deg(tet_grid(nodes, elems, np.zeros(len(elems), np.uint8)))
    return (rer <= radius_edge) & (dih >= min_dihedral_deg)


def improve_quality(nodes: np.ndarray, elems: np.ndarray, region: np.ndarray, *,
                    radius_edge: float = TETGEN_RADIUS_EDGE,
                    min_dihedral_deg: float = TETGEN_MIN_DIHEDRAL_DEG,
                    rings: int = 2, passes: int = 2) -> Tuple[np.ndarray, np.ndarray, np.ndarray, List[str]]:
    """Remesh the tetrahedra that miss the quality bounds with MMG3D, surfaces and cut frozen.

    Each pass cuts out the bad tetrahedra with *rings* rings of neighbours (tetrahedra that
    share a node), gives the piece to MMG3D in optimisation mode with the surface frozen
    (``-optim -nosurf``; the faces between regions and the faces where the piece was cut are
    required triangles with required edges and vertices), and puts the result back in place
    of the piece: the cut faces come back unchanged, so the mesh stays conforming, and no
    surface node moves. MMG3D 5.8 still swaps a few interface edges (4 of 1600 interface
    triangles on the jittered test spheres; region volumes change by less than 1e-4 of
    their value), so the interfaces are the input surfaces up to those swaps.

    Parameters
    ----------
    nodes : (n, 3) node coordinates (mm); elems : (m, 4) positively oriented tetrahedra;
    region : (m,) region number of each tetrahedron (TetGen ``-A``), kept per tetrahedron.
    radius_edge, min_dihedral_deg : the bounds (dimensionless, degrees).
    rings : rings of neighbours remeshed with the bad tetrahedra.
    passes : at most this many rounds (stops early when every tetrahedron meets the bounds
        or a round does not help).

    Returns
    -------
    (nodes, elems, region, notes): the improved mesh; notes say what was done or why not.
    """
    notes: List[str] = []
    elems = np.asarray(elems, dtype=np.int64)
    region = np.asarray(region, dtype=np.int64)
    ok = quality_ok(nodes, elems, radius_edge, min_dihedral_deg)
    for _ in range(passes):
        n_bad = int((~ok).sum())
        if n_bad == 0:
            break
        piece = _piece_around(elems, ~ok, rings)
        try:
            new_nodes, new_elems, new_region = _run_mmg(nodes, elems, region, piece)
        except RuntimeError as exc:
            notes.append(f"MMG3D quality improvement skipped: {str(exc).strip().splitlines()[0]}")
            break
        new_ok = quality_ok(new_nodes, new_elems, radius_edge, min_dihedral_deg)
        if int((~new_ok).sum()) >= n_bad or np.any(tet_volumes(new_nodes, new_elems) <= 0):
            break
        nodes, elems, region, ok = new_nodes, new_elems, new_region, new_ok
    return nodes, elems, region, notes


def _piece_around(elems: np.ndarray, bad: np.ndarray, rings: int) -> np.ndarray:
    """Tetrahedra within *rings* node-rings of the *bad* ones (boolean mask)."""
    sel = np.asarray(bad, dtype=bool).copy()
    n = int(elems.max()) + 1
    for _ in range(rings):
        mark = np.zeros(n, dtype=bool)
        mark[elems[sel].ravel()] = True
        sel = mark[elems].any(axis=1)
    return sel


def _tet_faces(elems: np.ndarray) -> np.ndarray:
    """The 4 faces of every tetrahedron, node numbers sorted, (4 m, 3); face k of tet t at k m + t."""
    return np.sort(np.concatenate([elems[:, [1, 2, 3]], elems[:, [0, 2, 3]],
                                   elems[:, [0, 1, 3]], elems[:, [0, 1, 2]]]), axis=1)


def _run_mmg(nodes, elems, region, piece):
    """MMG3D on the tetrahedra *piece* of the mesh, in a child process; the mesh with it replaced."""
    from scipy.spatial import cKDTree
    try:
        import mmgpy  # noqa: F401
    except ImportError:
        raise RuntimeError("mmgpy is not installed") from None
    used = np.unique(elems[piece])
    local = np.full(len(nodes), -1, dtype=np.int64)
    local[used] = np.arange(len(used))
    sub = local[elems[piece]]
    sub_region = region[piece]
    faces = _tet_faces(sub)
    key = (faces[:, 0] * len(used) + faces[:, 1]) * len(used) + faces[:, 2]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    pair = ks[1:] == ks[:-1]
    once = np.ones(len(key), dtype=bool)
    once[order[:-1][pair]] = False
    once[order[1:][pair]] = False
    a, b = order[:-1][pair], order[1:][pair]
    owner = np.tile(np.arange(len(sub)), 4)
    between = sub_region[owner[a]] != sub_region[owner[b]]
    cut = faces[once]                      # cut faces and the outer surface of the head
    interfaces = faces[a[between]]        # surfaces between compartments inside the piece
    v2, t2, r2 = _in_child(_mmg_worker, nodes[used], sub, sub_region, cut, interfaces, crashed="MMG3D crashed")
    if len(t2) == 0:
        raise RuntimeError("MMG3D returned no tetrahedra")
    # MMG scales coordinates to a unit box and back: kept nodes come back within rounding
    dist, nearest = cKDTree(nodes[used]).query(v2, k=1)
    kept = dist < 1e-6
    fixed = used[np.unique(cut)]
    if not np.all(np.isin(fixed, used[nearest[kept]])):
        raise RuntimeError("MMG3D moved a node of the cut")
    gid = np.empty(len(v2), dtype=np.int64)
    gid[kept] = used[nearest[kept]]
    gid[~kept] = len(nodes) + np.arange(int((~kept).sum()))
    all_nodes = np.concatenate([nodes, v2[~kept]])
    all_elems = np.concatenate([elems[~piece], gid[t2]])
    all_region = np.concatenate([region[~piece], r2])
    alive = np.unique(all_elems)           # nodes MMG removed inside the piece are dropped
    renum = np.full(len(all_nodes), -1, dtype=np.int64)
    renum[alive] = np.arange(len(alive))
    return all_nodes[alive], renum[all_elems], all_region


def _mmg_worker(points, tets, refs, cut, interfaces):
    import mmgpy
    tris = np.concatenate([cut, interfaces]).astype(np.int32)
    edges = np.unique(np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [0, 2]]]), axis=1),
                      axis=0).astype(np.int32)
    mesh = mmgpy.MmgMesh3D()
    mesh.set_mesh_size(vertices=len(points), tetrahedra=len(tets), triangles=len(tris), edges=len(edges))
    mesh.set_vertices(np.ascontiguousarray(points, dtype=np.float64))
    mesh.set_tetrahedra(np.ascontiguousarray(tets, dtype=np.int32), np.ascontiguousarray(refs, dtype=np.int32))
    mesh.set_triangles(tris, np.concatenate([np.full(len(cut), 1), np.full(len(interfaces), 2)]).astype(np.int32))
    # triangles, their edges and their vertices all required (MMG3D 5.8 in -optim mode still
    # swaps a few interface edges: 4 of 1600 interface triangles on the test spheres)
    mesh.set_required_triangles(np.arange(len(tris), dtype=np.int32))
    mesh.set_edges(edges, np.ones(len(edges), dtype=np.int32))
    mesh.set_required_edges(np.arange(len(edges), dtype=np.int32))
    mesh.set_required_vertices(np.unique(tris).astype(np.int32))
    mesh.remesh(optim=1, nosurf=1, verbose=-1)
    out, out_refs = mesh.get_tetrahedra_with_refs()
    return (np.asarray(mesh.get_vertices(), dtype=np.float64), np.asarray(out, dtype=np.int64),
            np.asarray(out_refs, dtype=np.int64))


def _set_notes(grid: vtk.vtkUnstructuredGrid, notes: Sequence[str]) -> None:
    arr = vtk.vtkStringArray()
    arr.SetName("notes")
    for note in notes:
        arr.InsertNextValue(note)
    grid.GetFieldData().AddArray(arr)


def mesh_notes(grid: vtk.vtkUnstructuredGrid) -> List[str]:
    """What :func:`tetrahedralize` had to do (fallback TetGen runs, surfaces left out), one line each."""
    arr = grid.GetFieldData().GetAbstractArray("notes") if grid is not None else None
    return [arr.GetValue(i) for i in range(arr.GetNumberOfValues())] if arr is not None else []


def label_tissue(labels: sitk.Image) -> np.ndarray:
    """The label array (z, y, x) with the vessels given to the tissue around them
    (:func:`BrainMeshLib.surfaces.fields.tissue_map`)."""
    return tissue_map(np.asarray(sitk.GetArrayViewFromImage(labels)), np.asarray(labels.GetSpacing())[::-1])


def region_labels(nodes: np.ndarray, elems: np.ndarray, region: np.ndarray,
                  labels: sitk.Image, tissue: Optional[np.ndarray] = None) -> np.ndarray:
    """Label of each tetrahedron: the volume-weighted majority label of its TetGen region.

    The label map (vessels given to the tissue around them: *tissue*, :func:`label_tissue`
    of *labels*, when the caller has it) is sampled at the centroids.
    """
    if tissue is None:
        tissue = label_tissue(labels)
    cent = 0.25 * (nodes[elems[:, 0]] + nodes[elems[:, 1]] + nodes[elems[:, 2]] + nodes[elems[:, 3]])
    idx = np.array([labels.TransformPhysicalPointToContinuousIndex(tuple(map(float, c))) for c in cent]) \
        if len(cent) < 1000 else _continuous_index(labels, cent)
    ijk = np.rint(idx).astype(np.int64)
    size = np.asarray(labels.GetSize())
    inside = np.all((ijk >= 0) & (ijk < size), axis=1)
    sampled = np.zeros(len(cent), dtype=np.int64)
    sampled[inside] = tissue[ijk[inside, 2], ijk[inside, 1], ijk[inside, 0]]
    vol = np.abs(tet_volumes(nodes, elems))
    # one table of votes (region x label), summed in one pass over the tetrahedra
    regions, which = np.unique(region, return_inverse=True)
    n_labels = max(int(sampled.max(initial=0)) + 1, 11)
    votes = np.bincount(which * n_labels + sampled, weights=vol,
                        minlength=len(regions) * n_labels).reshape(len(regions), n_labels)
    votes[:, 0] = 0    # a region inside the scalp surface is tissue
    winner = np.where(votes.sum(axis=1) > 0, np.argmax(votes, axis=1), 0)
    return winner[which].astype(np.uint8)


def _continuous_index(image: sitk.Image, points: np.ndarray) -> np.ndarray:
    direction = np.asarray(image.GetDirection()).reshape(3, 3)
    spacing = np.asarray(image.GetSpacing())
    return ((points - np.asarray(image.GetOrigin())) @ direction) / spacing
