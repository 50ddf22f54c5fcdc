"""Compartment surfaces from a label map: closed, manifold, nested, with a minimum gap.

Each compartment is bounded by the surface of a *union* of labels: the scalp surface encloses
the whole head, the skull surface everything inside the scalp, the CSF surface (inner skull)
the intracranial space, the grey-matter (pial) surface the brain, the white-matter surface the
white matter with the ventricles, and each ventricle its own cavity. These unions are nested,
so their surfaces are made clean by construction, not by repair:

1. every union becomes a smooth implicit field (a signed distance in mm, Gaussian-smoothed),
   sampled on ONE contouring grid for all surfaces (the label grid when its spacing is 0.75-1
   target edge, else that range's nearest end: finer than coarse labels, so that a cortex
   thinner than a voxel keeps its volume; never coarser than labels of about the target
   edge, which would round off thin sulci and gyral blades); on that grid each child field is raised
   to stay a field gap inside its parent (``phi_child >= phi_parent + gap``) and siblings'
   fields sum to at least the gap, and each level is shifted to enclose the label volume;
2. marching tetrahedra (:func:`BrainMeshLib.surfaces.contouring.marching_tetrahedra`)
   extracts the exact zero set of each field's piecewise-linear interpolant: closed,
   manifold, free of self-intersections, and disjoint from the others, a field gap apart
   (the interpolant of the difference of two fields is the difference of their interpolants);
3. windowed-sinc smoothing and a tangential relaxation move the vertices; an exact check of
   the whole set (self-intersections, crossings, vertex-to-surface gaps) puts back to their
   raw position the vertices around every problem, until none is left
   (:func:`BrainMeshLib.surfaces.settling.settle_to_exact`: it ends, at worst on the raw surfaces, which pass);
4. isotropic remeshing (MeshLib: split, collapse, flip; then tangential relaxation back onto
   the surface; a vertex that the relaxation moves across a thin sheet goes back) makes
   near-equilateral triangles of about the target edge, which TetGen
   needs (it keeps every surface vertex and cannot refine around a short edge or a small
   angle); where a sheet is thin, and near every problem the exact check finds, faces are
   remeshed at half the edge, then kept as they came (:func:`BrainMeshLib.surfaces.remeshing.remesh_to_exact`);
5. the triangles still holding an angle under 20 degrees or an edge under half the target
   are mended in place (edge flips, short-edge collapses, tangential vertex moves), patch
   by patch, each patch kept only where the exact checks pass
   (:func:`BrainMeshLib.surfaces.polish.polish_to_exact`; a large patch is cut along 8 mm
   cubes, and a second pass on cubes shifted by half mends the cube borders): a face angle
   under 14.5 degrees forces a tetrahedron of radius-edge ratio over 2 on each side of the
   face, and a short surface edge beside long ones makes such tetrahedra too.

Before contouring on a grid coarser than the labels, white-matter blades thinner than 4/3
of its step (one voxel of 1 mm labels on a 1.5 mm grid) are thickened where they stay clear
of the pial surface
(:func:`BrainMeshLib.surfaces.fields.thicken_thin_parts`): a part thinner than the grid falls
between its nodes and comes out as slivers.

:mod:`BrainMeshLib.surfaces.checks` verifies the result with the same exact checks.

References
----------
Hsu C-W, Fiala J, Yu D et al. Medical image processing for fully integrated subject specific
whole brain mesh generation. Technologies 2015;3(2):126-141. doi:10.3390/technologies3020126
Taubin G, Zhang T, Golub G. Optimal surface smoothing as filter design. ECCV 1996.
doi:10.1007/BFb0015544
Schroeder W, Maynard R, Geveci B. Flexible isosurfaces: simplifying and displaying scalar
topology using the contour tree (flying edges). IEEE LDAV 2015. doi:10.1109/LDAV.2015.7348069
Botsch M, Kobbelt L. A remeshing approach to multiresolution modeling. Eurographics SGP 2004.
doi:10.1145/1057432.1057457
Doi A, Koide A. An efficient method of triangulating equi-valued surfaces by using
tetrahedral cells. IEICE Trans Inf Syst 1991;E74-D(1):214-224.
"""

import math
import time
from typing import Dict, List, Optional, Tuple

import numpy as np
import SimpleITK as sitk
import vtk

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.masks import bounding_box
from BrainMeshLib.core.parallel import Background, map_items
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.surfaces import cache
from BrainMeshLib.surfaces.arrays import (drop_small_components, relax_tangentially, signed_volume_mm3,
                                          smooth_surface, with_normals)
from BrainMeshLib.surfaces.checks import structural_pairs
from BrainMeshLib.surfaces.contouring import (calibrate_volume, coarse_steps, contour_spacing_for, field_inside,
                                              surface_from_field, tetra_surface)
from BrainMeshLib.surfaces.fields import (clean_mask, crop, implicit_field, thicken_thin_parts, tissue_map,
                                          to_contour_grid)
from BrainMeshLib.surfaces.pieces import surface_components
from BrainMeshLib.surfaces.polish import polish_to_exact
from BrainMeshLib.surfaces.remeshing import remesh_to_exact
from BrainMeshLib.surfaces.settling import settle_to_exact
from BrainMeshLib.surfaces.tree import surface_label_sets

#: surfaces whose thin parts are thickened (:func:`BrainMeshLib.surfaces.fields.thicken_thin_parts`):
#: the gyral blades of white matter, a voxel thin on 1 mm labels, come out of a 1.5 mm contouring grid as
#: slivers; thickening the slit ventricles too moved them from the truth (docs/validation.md, "Figures behind the constants")
THICKENED = ("white_matter",)
#: children that share the field gap with their parent where their wall runs along the parent's
#: (the ventricles against the deep grey matter: the white-matter surface runs along their
#: wall there, and the nesting kept them the whole gap inside it, their calibration giving the
#: volume back elsewhere; sharing at every level moved no other surface nearer: docs/validation.md, "Figures behind the constants")
SHARE_GAP_WITH_PARENT = ("lateral_ventricles", "third_ventricle", "fourth_ventricle")
#: how far (mm, in the parent's raw field) a thickened part stays inside its parent's surface:
#: a thickened blade near the pial surface makes the grey-matter triangles there finer and its
#: mends fail (docs/validation.md, "Figures behind the constants")
THICKENING_CLEARANCE_MM = 2.0
#: the thinnest part of a :data:`THICKENED` compartment, in target edges: a part thinner than
#: about 1.3 contouring steps can fall between the grid's nodes. One target edge is 4/3 of the 1.5 mm
#: grid's step and 8/7 of the 1.75 mm grid that 1 mm labels get
#: (:func:`BrainMeshLib.surfaces.contouring.contour_spacing_for`); docs/validation.md, "Figures behind the constants"
MIN_THICKNESS_EDGES = 1.0
_PAD = 4  # voxels of background around every cropped field, so surfaces always close


def extract_surfaces(labels: sitk.Image, *, gap_mm: float = 0.2, target_edge_mm: float = 2.0,
                     smoothing_mm: Optional[float] = None, smoothing_iterations: int = 15,
                     smoothing_margin_mm: float = 0.3,
                     contour_spacing_mm: Optional[float] = None,
                     min_thickness_mm: Optional[float] = None,
                     include_vessels: bool = False,
                     progress: Optional[Progress] = None) -> Dict[str, vtk.vtkPolyData]:
    """Closed, nested, non-touching surfaces of the compartments of a label map.

    Parameters
    ----------
    labels : label map (values of docs/DESIGN.md), any grid and orientation.
    gap_mm : minimum distance kept between nested surfaces and between siblings (mm).
    target_edge_mm : edge length of the output triangles (mm; half of it where the surface
        is thin or near a problem).
    smoothing_mm : Gaussian scale of the implicit fields (mm); default 0.4 voxel (largest
        spacing); the windowed sinc removes the rest of the staircase.
    smoothing_iterations : windowed-sinc iterations.
    smoothing_margin_mm : field gap beyond *gap_mm* kept for the smoothing to move vertices in
        (mm): the larger, the fewer vertices go back to their raw position.
    contour_spacing_mm : spacing of the one contouring grid of all fields (mm); default
        :func:`BrainMeshLib.surfaces.contouring.contour_spacing_for` (the label spacing within 0.75-1 target edge, 0.875
        target edge for finer labels).
    min_thickness_mm : the parts of the :data:`THICKENED` compartments thinner than this (mm)
        are thickened to it (:func:`BrainMeshLib.surfaces.fields.thicken_thin_parts`); default
        :data:`MIN_THICKNESS_EDGES` target edges (and not under 8/7 of the grid step) when the
        contouring grid is coarser than the labels, else 0 (none:
        on the 1.5 mm demo labels, contoured on their own grid, thickening left 1367
        tetrahedra over the bounds instead of 1116).
    include_vessels : also return stand-alone "arteries" / "veins" surfaces when labelled.
    progress : progress reporter.

    Returns
    -------
    dict name -> vtkPolyData (triangles, LPS physical mm, outward orientation, point normals),
    names from :mod:`BrainMeshLib.core.labels`, ordered from the outside in. Each surface encloses
    its own label and every label nested in it (see :data:`BrainMeshLib.surfaces.tree.SURFACE_TREE`). Field data
    ``SmoothingVolumeChange`` records the relative volume change of the smoothing and
    ``RawVertices`` the number of vertices kept at their unsmoothed position, and
    ``UnremeshedFraction`` the share of faces left as contoured (not remeshed), and
    ``MendedPatches`` the number of patches around small-angle triangles mended
    (:func:`BrainMeshLib.surfaces.polish.polish_to_exact`).
    """
    progress = progress or silent()
    arr = sitk.GetArrayFromImage(labels).astype(np.uint8)
    spacing_zyx = np.asarray(labels.GetSpacing(), dtype=float)[::-1]
    if smoothing_mm is None:
        smoothing_mm = 0.4 * float(spacing_zyx.max())
    if contour_spacing_mm is None:
        contour_spacing_mm = contour_spacing_for(spacing_zyx, target_edge_mm)
    steps = coarse_steps(spacing_zyx, contour_spacing_mm)
    if min_thickness_mm is None:       # only a grid coarser than the labels loses thin parts
        # (not under 8/7 of the grid step, the 2 mm of the 1.75 mm grid: a grid coarser than
        # asked for drops thicker blades between its nodes)
        min_thickness_mm = (max(MIN_THICKNESS_EDGES * target_edge_mm, 8.0 * contour_spacing_mm / 7.0)
                            if steps.max() > 1 else 0.0)
    pad = _PAD + int(math.ceil(3 * smoothing_mm / spacing_zyx.min())) + int(math.ceil(steps.max()))
    present = [int(v) for v in np.unique(arr) if v]
    tissue = tissue_map(arr, spacing_zyx)
    tree = surface_label_sets(np.unique(tissue))
    # padded grid: every surface closes even when a compartment touches the image border
    tissue = np.pad(tissue, pad)
    voxel_mm3 = float(np.prod(spacing_zyx))
    names = list(tree)
    n_steps = len(names) + 3
    raw_fields: Dict[str, Tuple[np.ndarray, Tuple[slice, ...]]] = {}
    volumes: Dict[str, float] = {}

    def field(name):
        union = np.isin(tissue, tree[name]["union"])
        # the label volume (before specks are dropped) is what the surface must enclose
        volume = float(np.count_nonzero(union)) * voxel_mm3
        mask = clean_mask(union, spacing_zyx)
        del union
        if not mask.any():
            return None
        box = bounding_box(mask, pad - 1)[0]
        phi = implicit_field(mask[box], spacing_zyx, smoothing_mm)
        thick = None
        if name in THICKENED and min_thickness_mm > 0:
            thick = to_contour_grid(thicken_thin_parts(phi, spacing_zyx, 0.5 * min_thickness_mm),
                                     box, steps)[0]
        return to_contour_grid(phi, box, steps), thick, volume

    finished: List[str] = []
    made = map_items(field, names, cost=lambda n: len(tree[n]["union"]), done=lambda n: (
        finished.append(n), progress(0.5 * len(finished) / n_steps, f"field {n}")))
    for name in names:
        if made[name] is None:
            continue
        raw_fields[name], thick, volumes[name] = made[name]
        parent = tree[name]["parent"]
        if thick is not None and parent in raw_fields:
            # thickened only where it stays THICKENING_CLEARANCE_MM inside its parent: closer,
            # the parent's triangles there are remeshed finer and its mends given back
            bare, cbox = raw_fields[name]
            pphi = crop(*raw_fields[parent], cbox, fill=np.inf)
            raw_fields[name] = (np.maximum(thick, np.minimum(bare, pphi + THICKENING_CLEARANCE_MM)), cbox)
    del made
    # nesting and separation are imposed on the contour-grid fields, top-down: a child stays a
    # field gap inside its parent, siblings a field gap apart (their fields sum to at least
    # the gap). Marching tetrahedra then gives disjoint surfaces at least about that gap apart.
    field_gap = gap_mm + smoothing_margin_mm
    fields: Dict[str, Tuple[np.ndarray, Tuple[slice, ...]]] = {}
    min_volume_mm3 = 8.0 * voxel_mm3
    raw_surfaces: Dict[str, vtk.vtkPolyData] = {}
    smooth: Dict[str, vtk.vtkPolyData] = {}
    changes: Dict[str, float] = {}

    def surface(name):
        poly = drop_small_components(tetra_surface(*fields[name], steps, spacing_zyx, pad, labels),
                                     min_volume_mm3)
        if poly.GetNumberOfPolys() == 0:
            return None
        # windowed sinc takes the staircase off; the tangential relaxation evens out the
        # slivers of the tetrahedra cuts (TetGen keeps every surface vertex)
        return poly, relax_tangentially(smooth_surface(poly, iterations=smoothing_iterations))

    # each surface is smoothed on another thread as soon as its level is settled, while the
    # next, nested in it, is settled here
    with Background() as smoothing:
        for name in names:
            if name not in raw_fields:
                continue
            raw, cbox = raw_fields[name]
            parent = tree[name]["parent"]
            siblings = [s for s in names if s != name and s in raw_fields and parent is not None
                        and tree[s]["parent"] == parent]

            # where a child's wall runs along this surface (a ventricle against the deep grey
            # matter), this surface stands off half the field gap outside it and the child the
            # other half inside: the two share the error the nesting makes there
            walls = None
            for c in names:
                if c in raw_fields and tree[c]["parent"] == name and c in SHARE_GAP_WITH_PARENT:
                    wall = crop(*raw_fields[c], cbox, fill=np.inf) - 0.5 * field_gap
                    walls = wall if walls is None else np.minimum(walls, wall)

            def nested(shift, raw=raw, cbox=cbox, parent=parent, siblings=siblings, walls=walls):
                phi = raw - shift
                if walls is not None:
                    phi = np.minimum(phi, walls)
                if parent in fields:
                    pphi, pbox = fields[parent]
                    phi = np.maximum(phi, crop(pphi, pbox, cbox, fill=np.inf) + field_gap)
                for s in siblings:
                    if s in fields:     # settled sibling: the two fields sum to the gap at least
                        sphi, sbox = fields[s]
                        phi = np.maximum(phi, field_gap - crop(sphi, sbox, cbox, fill=np.inf))
                    else:               # the bisector with the raw sibling shares the gap between them
                        sphi, sbox = raw_fields[s]
                        other = crop(sphi, sbox, cbox, fill=np.inf)
                        phi = np.maximum(phi, 0.5 * (phi - other + field_gap))
                return phi

            fields[name] = (calibrate_volume(nested, volumes[name], cbox, steps, spacing_zyx,
                                             pad, labels), cbox)
            smoothing.submit(name, surface, name)
        made = list(fields)
        finished: List[str] = []
        built = smoothing.results(done=lambda n: (
            finished.append(n), progress(0.5 + 0.3 * len(finished) / len(made), f"surface {n}")))
    for name in made:
        if built[name] is None:
            continue
        raw_surfaces[name], smooth[name] = built[name]
        v0 = signed_volume_mm3(raw_surfaces[name])
        changes[name] = (signed_volume_mm3(smooth[name]) - v0) / v0 if v0 else 0.0
    present_tree = surface_label_sets([tree[n]["value"] for n in raw_surfaces])
    pairs = [(a, b) for a, b, _ in structural_pairs(present_tree)]
    settled, reverted = settle_to_exact(raw_surfaces, smooth, pairs, gap_mm,
                                        progress=progress.sub("exact checks", 0.8, 0.97))
    inside = {n: field_inside(*fields[n], steps, spacing_zyx, pad, labels) for n in settled}
    settled, unremeshed = remesh_to_exact(settled, pairs, gap_mm, target_edge_mm, inside=inside,
                                          progress=progress.sub("remeshing", 0.97, 0.985))
    # short edges and small angles first; then small angles again, with no collapse of short
    # edges, where the first pass was given back
    settled, mended = polish_to_exact(settled, pairs, gap_mm, target_edge_mm,
                                      progress=progress.sub("short edges", 0.985, 0.987))
    # the large patches were cut along cubes: a second pass on cubes shifted by half mends
    # what the cube borders kept
    settled, shifted = polish_to_exact(settled, pairs, gap_mm, target_edge_mm, cell_offset=0.5,
                                       progress=progress.sub("short edges", 0.987, 0.988))
    settled, again = polish_to_exact(settled, pairs, gap_mm, target_edge_mm, short_edge=0.0,
                                     progress=progress.sub("small angles", 0.988, 0.99))
    mended = {n: mended[n] + shifted[n] + again[n] for n in mended}
    out: Dict[str, vtk.vtkPolyData] = {}
    for name in raw_surfaces:
        poly = with_normals(settled[name])
        _tag(poly, "SmoothingVolumeChange", changes[name])
        _tag(poly, "RawVertices", reverted[name])
        _tag(poly, "UnremeshedFraction", unremeshed[name])
        _tag(poly, "MendedPatches", mended[name])
        out[name] = poly
    if include_vessels:
        for value, name in ((L.ARTERIES, "arteries"), (L.VEINS, "veins")):
            if value in present:
                mask = clean_mask(np.pad(arr == value, pad), spacing_zyx, min_part_mm3=1.0)
                box = bounding_box(mask, pad)[0]
                phi = implicit_field(mask[box], spacing_zyx, smoothing_mm)
                offset = np.array([b.start for b in box]) - pad
                poly, dv = surface_from_field(phi, spacing_zyx, offset, labels,
                                               min(target_edge_mm, 2 * float(spacing_zyx.min())),
                                               smoothing_iterations)
                if poly.GetNumberOfPolys():
                    poly = with_normals(poly)
                    _tag(poly, "SmoothingVolumeChange", dv)
                    out[name] = poly
    cache.clear()           # locators and MeshLib meshes of the intermediate surfaces
    progress(1.0, f"{len(out)} surfaces")
    return out


def compile_kernels(progress: Optional[Progress] = None) -> float:
    """Compile the numba kernels into numba's disk cache now (the set-up does it once per
    machine): the first surfaces of a fresh install would otherwise spend about 15 s compiling
    (1 mm phantom, labels to surfaces: 39 s instead of 25 s). Runs the stage on a small label
    map of nested ellipsoids (1.5 mm voxels, 48 per side), and the tetrahedral mesh's enclosure
    test of the surface pieces on its surfaces: every kernel, with the argument types of a real
    run. Returns the seconds it took."""
    t0 = time.perf_counter()
    n = 48
    z, y, x = np.mgrid[:n, :n, :n] - (n - 1) / 2.0
    r = np.sqrt(x ** 2 + 1.2 * y ** 2 + z ** 2)
    lab = np.zeros((n, n, n), dtype=np.uint8)
    for radius, value in ((22, L.SCALP), (20, L.SKULL), (18, L.CSF), (16, L.GREY_MATTER),
                          (12, L.WHITE_MATTER)):
        lab[r < radius] = value
    lab[(r < 8) & (np.abs(x) > 1.5)] = L.LATERAL_VENTRICLES
    image = sitk.GetImageFromArray(lab)
    image.SetSpacing((1.5, 1.5, 1.5))
    surfaces = extract_surfaces(image, progress=progress)
    surface_components(list(surfaces.values()))
    return time.perf_counter() - t0


def _tag(poly: vtk.vtkPolyData, name: str, value: float) -> None:
    arr = vtk.vtkDoubleArray()
    arr.SetName(name)
    arr.InsertNextValue(float(value))
    fd = poly.GetFieldData()
    if fd.GetArray(name) is not None:
        fd.RemoveArray(name)
    fd.AddArray(arr)
