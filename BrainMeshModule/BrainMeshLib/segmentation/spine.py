"""Spinal cord (label 11) and spinal subarachnoid CSF (label 12) from a stitched T2.

The paper's way (Hsu et al. 2015, section 2.4 and Fig. 7): multilevel Otsu thresholds of the
T2 and connectivity along the canal. What BrainMesh adds, step by step:

1. Otsu with three thresholds (four classes) over the voxels with signal; the brightest class
   holds the CSF (and the brightest fat).
2. The canal is the 3D connected component of that class with the most axial slices whose
   cross-section is canal-sized (:data:`CANAL_AREA_MM2`): subcutaneous fat, also bright, is a
   ring far larger; the discs and the cranial cavity are not tubes.
3. A canal centreline tracked slice by slice from the middle of that component up and down:
   in each slice the bright 2D components that overlap the previous cross-section (dilated
   by :data:`TRACK_REACH_MM`) continue it; a few empty slices are bridged; going up, the
   tracking stops where the cross-section opens out beyond the canal's size: the foramen
   magnum, above which the bright space is the cranial CSF (the spinal CSF joins it there).
4. Partial volume: along the track, the CSF level (median of the bright core), the wall level
   (a ring outside) and the cord level (inside) are smoothed over :data:`LEVEL_WINDOW_MM`;
   the dural sac is what exceeds the midpoint of CSF and wall (filled to its convex hull,
   the sac being convex in an axial plane), the cord what stays below the midpoint of CSF
   and cord inside it, away from the sac's boundary voxels. Below the conus there is no
   dark core and the whole sac is CSF (cauda equina).

The cord's length is measured along the smoothed centreline of its cross-sections, its
cross-section area corrected for the canal's tilt to the slices.
"""

from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np
import SimpleITK as sitk
from scipy import ndimage
from skimage.filters import threshold_multiotsu
from skimage.morphology import convex_hull_image

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.core.progress import Progress, silent

#: cross-section areas (mm^2) of the bright part of a spinal canal in an axial slice
CANAL_AREA_MM2 = (12.0, 900.0)
#: a tracked cross-section may move this far (mm) from one slice to the next
TRACK_REACH_MM = 4.0
#: empty slices bridged by the tracking (mm along the canal)
MAX_GAP_MM = 6.0
#: window (mm along the slices) over which the CSF, wall and cord levels are smoothed
LEVEL_WINDOW_MM = 21.0
#: a sac whose filled area is below this fraction of its convex hull's is a broken ring: take the hull
HULL_FILL = 0.9
#: the wall level is read in this ring (voxels, in-plane) just outside the canal's bright core
WALL_RING_VOX = (0.5, 1.5)
#: bright components examined as the canal (the largest canal-sized ones)
CANDIDATES = 5
#: the canal needs this many canal-sized slices (mm) to be one
MIN_CANAL_MM = 60.0


@dataclass
class SpineResult:
    """Spine labels on the T2 grid and what was measured along the canal.

    labels : uint8 image, 11 spinal cord, 12 spinal CSF, 0 elsewhere.
    profile : per tracked slice (top down): distance from the top of the canal (mm), cord and
        CSF cross-section areas perpendicular to the canal (mm^2), centre (LPS mm).
    cord_length_mm : along the cord's centreline, from its top to the conus.
    reaches_cranium : the canal opens into the cranial CSF at its top (foramen magnum found).
    foramen_magnum_mm : top centre of the spinal canal (LPS), when it reaches the cranium.
    """
    labels: sitk.Image
    profile: List[dict] = field(default_factory=list)
    cord_length_mm: float = 0.0
    reaches_cranium: bool = False
    foramen_magnum_mm: Optional[List[float]] = None
    thresholds: List[float] = field(default_factory=list)


def _slice_axis(image: sitk.Image) -> int:
    """Numpy axis of the array most aligned with the body's long (S-I, LPS z) axis."""
    d = np.array(image.GetDirection()).reshape(3, 3)
    return 2 - int(np.argmax(np.abs(d[2])))


def _disk(radius_vox: np.ndarray) -> np.ndarray:
    ry, rx = (max(int(np.ceil(r)), 1) for r in radius_vox)
    yy, xx = np.mgrid[-ry:ry + 1, -rx:rx + 1]
    return (yy / max(radius_vox[0], 1e-6)) ** 2 + (xx / max(radius_vox[1], 1e-6)) ** 2 <= 1.0


def _smooth_levels(values: np.ndarray, window: int) -> np.ndarray:
    """Running median of the finite values (NaN where unknown), then filled by the nearest."""
    out = np.full(values.shape, np.nan)
    ok = np.isfinite(values)
    if not ok.any():
        return out
    idx = np.nonzero(ok)[0]
    for i in range(len(values)):
        sel = idx[np.abs(idx - i) <= window]
        if sel.size:
            out[i] = float(np.median(values[sel]))
    if np.isnan(out).any():
        good = np.nonzero(np.isfinite(out))[0]
        out = out[good[np.argmin(np.abs(good[None, :] - np.arange(len(out))[:, None]), axis=1)]]
    return out


def _longest_tube(mask: np.ndarray, lo: float, hi: float, reach_px: float) -> Tuple[int, int]:
    """(length in slices, middle slice) of the longest run of consecutive slices where *mask*
    is one or two pieces of canal size whose centre moves less than *reach_px* per slice."""
    best, best_mid, run, start, prev = 0, 0, 0, 0, None
    for z in range(mask.shape[0]):
        area = int(mask[z].sum())
        ok = lo <= area <= hi
        if ok:
            ok = ndimage.label(mask[z])[1] <= 2
        c = np.array(ndimage.center_of_mass(mask[z])) if ok else None
        if ok and prev is not None and run and np.linalg.norm(c - prev) > reach_px:
            run = 0
        if ok:
            if run == 0:
                start = z
            run += 1
            prev = c
            if run > best:
                best, best_mid = run, start + run // 2
        else:
            run, prev = 0, None
    return best, best_mid


def _canal_component(bright: np.ndarray, area_px: float, reach_px: float):
    """The bright 3D component that is the longest canal-like tube: (mask, slices, middle slice)."""
    lab, n = ndimage.label(bright)
    if n == 0:
        raise InputError("spine: no bright (CSF) voxels in the stitched T2")
    nz = bright.shape[0]
    z = np.broadcast_to(np.arange(nz)[:, None, None], bright.shape)
    keys = lab[bright].astype(np.int64) * nz + z[bright]
    per = np.bincount(keys, minlength=(n + 1) * nz).reshape(n + 1, nz)
    lo, hi = CANAL_AREA_MM2[0] * area_px, CANAL_AREA_MM2[1] * area_px
    score = ((per >= lo) & (per <= hi)).sum(1)
    score[0] = 0
    best = (None, 0, 0)
    for cand in np.argsort(score)[::-1][:CANDIDATES]:
        if score[cand] <= best[1]:
            break
        sl = ndimage.find_objects((lab == cand).astype(np.int8))[0]
        mask = lab[sl] == cand
        length, mid = _longest_tube(mask, lo, hi, reach_px)
        if length > best[1]:
            full = np.zeros(bright.shape, bool)
            full[sl] = mask
            best = (full, length, mid + sl[0].start)
    return best
def _track(bright: np.ndarray, seed_mask: np.ndarray, start: int, step: int, reach: np.ndarray,
           max_area: float, max_gap: int):
    """Cross-sections from *start* in direction *step*; returns (dict z -> mask, stop reason)."""
    out = {}
    prev = seed_mask
    gap = 0
    z = start + step
    while 0 <= z < bright.shape[0]:
        lab, n = ndimage.label(bright[z])
        near = ndimage.binary_dilation(prev, _disk(reach))
        ids = np.unique(lab[near & (lab > 0)])
        if ids.size == 0:
            gap += 1
            if gap > max_gap:
                return out, "ended"
            z += step
            continue
        cur = np.isin(lab, ids)
        if ndimage.binary_fill_holes(cur).sum() > max_area:
            return out, "opens"
        gap = 0
        out[z] = cur
        prev = cur
        z += step
    return out, "edge"


def segment_spine(t2: sitk.Image, progress: Optional[Progress] = None) -> SpineResult:
    """Spinal cord and spinal subarachnoid CSF of a stitched spine T2 (see the module text).

    Parameters
    ----------
    t2 : T2-weighted volume covering the spinal canal (CSF bright), any orientation; the
        canal must run roughly along one of its axes (within 60 deg).

    Returns
    -------
    :class:`SpineResult`.

    Raises
    ------
    InputError : no canal-like bright tube (not a spine T2, or the canal is too short).
    """
    progress = progress or silent()
    axis = _slice_axis(t2)
    arr = np.moveaxis(sitk.GetArrayFromImage(t2).astype(np.float32), axis, 0)
    sp = np.moveaxis(np.array(t2.GetSpacing())[::-1].reshape(3, 1), axis, 0).ravel()
    dz, inplane = float(sp[0]), sp[1:]
    px_mm2 = float(np.prod(inplane))
    values = arr[arr > 0.02 * float(np.percentile(arr, 99.9))]
    if values.size < 1000:
        raise InputError("spine: the stitched T2 has almost no signal")
    sample = values[:: max(1, values.size // 2_000_000)]
    thresholds = [float(t) for t in threshold_multiotsu(sample, classes=4)]
    bright = arr > thresholds[-1]
    progress(0.2, "multilevel Otsu")
    reach = TRACK_REACH_MM / inplane
    canal, canal_slices, start = _canal_component(bright, 1.0 / px_mm2, float(reach.max()))
    if canal is None or canal_slices * dz < MIN_CANAL_MM:
        raise InputError(f"spine: no spinal canal found (the longest bright tube spans {canal_slices * dz:.0f} mm, "
                         f"{MIN_CANAL_MM:.0f} mm needed): is this a T2 of the spine?")
    max_area = CANAL_AREA_MM2[1] / px_mm2
    gap = max(1, int(round(MAX_GAP_MM / dz)))
    seed = canal[start]
    up_step = 1 if _up_is_higher_index(t2, axis) else -1
    up, up_stop = _track(bright, seed, start, up_step, reach, max_area, gap)
    down, _ = _track(bright, seed, start, -up_step, reach, max_area, gap)
    track = {start: seed, **up, **down}
    zs = np.array(sorted(track))
    progress(0.45, f"canal tracked over {len(zs)} slices")

    # --- partial-volume levels along the track
    ring_in, ring_out = _disk(WALL_RING_VOX[0] * np.ones(2)), _disk(WALL_RING_VOX[1] * np.ones(2))
    csf_l, wall_l, cord_l = (np.full(len(zs), np.nan) for _ in range(3))
    for i, z in enumerate(zs):
        core = track[z]
        filled = ndimage.binary_fill_holes(core)
        csf_l[i] = np.median(arr[z][core])
        ring = ndimage.binary_dilation(filled, ring_out) & ~ndimage.binary_dilation(filled, ring_in)
        if ring.any():
            wall_l[i] = np.median(arr[z][ring])
        hole = filled & ~ndimage.binary_dilation(core)
        if hole.sum() >= 2:
            cord_l[i] = np.median(arr[z][hole])
    w = max(1, int(round(0.5 * LEVEL_WINDOW_MM / dz)))
    csf_l, wall_l = _smooth_levels(csf_l, w), _smooth_levels(wall_l, w)
    cord_s = _smooth_levels(cord_l, w)

    out = np.zeros(arr.shape, np.uint8)
    grow = _disk(np.maximum(3.0 / inplane, 1.0))
    for i, z in enumerate(zs):
        core = track[z]
        region = ndimage.binary_dilation(ndimage.binary_fill_holes(core), grow)
        t_out = 0.5 * (csf_l[i] + wall_l[i])
        img = arr[z]
        lab, _n = ndimage.label(region & (img >= t_out))
        ids = np.unique(lab[core & (lab > 0)])
        if ids.size == 0:
            continue
        sac = ndimage.binary_fill_holes(np.isin(lab, ids))
        hull = convex_hull_image(sac, offset_coordinates=False) if sac.sum() >= 3 else sac
        if sac.sum() < HULL_FILL * hull.sum():      # a ring broken where the cord touches the wall
            sac = hull
        cord = np.zeros_like(sac)
        if np.isfinite(cord_s[i]):
            t_in = 0.5 * (csf_l[i] + cord_s[i])
            inner = ndimage.binary_erosion(sac) & (img < t_in)
            cl, cn = ndimage.label(inner)
            if cn:
                sizes = ndimage.sum(inner, cl, range(1, cn + 1))
                k = int(np.argmax(sizes)) + 1
                if sizes[k - 1] >= 2:
                    cord = cl == k
        out[z][sac] = L.SPINAL_CSF
        out[z][cord] = L.SPINAL_CORD
    # isolated cord specks (noise) are CSF: keep the cord's largest 3D component
    cl, cn = ndimage.label(out == L.SPINAL_CORD, structure=np.ones((3, 3, 3), bool))
    if cn > 1:
        sizes = ndimage.sum(np.ones_like(cl), cl, range(1, cn + 1))
        out[(cl > 0) & (cl != int(np.argmax(sizes)) + 1)] = L.SPINAL_CSF
    progress(0.8, "cord and CSF")

    image = sitk.GetImageFromArray(np.ascontiguousarray(np.moveaxis(out, 0, axis)))
    image.CopyInformation(t2)
    profile, length, top = _profile(out, zs, axis, t2, up_step)
    result = SpineResult(image, profile, length, up_stop == "opens", None, thresholds)
    if result.reaches_cranium and top is not None:
        result.foramen_magnum_mm = top
    progress(1.0, "spine segmented")
    return result


def _up_is_higher_index(image: sitk.Image, axis: int) -> bool:
    d = np.array(image.GetDirection()).reshape(3, 3)
    return bool(d[2, 2 - axis] > 0)


def _profile(out: np.ndarray, zs: np.ndarray, axis: int, image: sitk.Image, up_step: int):
    """Per slice (top down) centre, distance along the canal, tilt-corrected areas; cord length."""
    rest = [a for a in range(3) if a != axis]

    def phys(z, cy, cx):
        orig = np.zeros(3)
        orig[axis], orig[rest[0]], orig[rest[1]] = z, cy, cx
        return np.array(image.TransformContinuousIndexToPhysicalPoint(orig[::-1].tolist()))

    sp = np.moveaxis(np.array(image.GetSpacing())[::-1].reshape(3, 1), axis, 0).ravel()
    px = float(sp[1] * sp[2])
    order = sorted((int(z) for z in zs if out[z].any()), key=lambda z: -z * up_step)
    if not order:
        return [], 0.0, None
    centres, cord_a, csf_a, has_cord = [], [], [], []
    for z in order:
        m = out[z] > 0
        cy, cx = ndimage.center_of_mass(m)
        centres.append(phys(z, cy, cx))
        cord_a.append(float((out[z] == L.SPINAL_CORD).sum()) * px)
        csf_a.append(float((out[z] == L.SPINAL_CSF).sum()) * px)
        has_cord.append(cord_a[-1] > 0)
    c = np.array(centres)
    k = min(5, len(c))
    smooth = ndimage.uniform_filter1d(c, size=k, axis=0, mode="nearest")
    seg = np.linalg.norm(np.diff(smooth, axis=0), axis=1)
    dist = np.concatenate([[0.0], np.cumsum(seg)])
    tangent = np.gradient(smooth, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.array(image.GetDirection()).reshape(3, 3)[:, 2 - axis]
    cos = np.abs(tangent @ normal)
    rows = [{"distance_from_top_mm": round(float(d), 3), "cord_area_mm2": round(a * ct, 3),
             "csf_area_mm2": round(b * ct, 3), "centre_x_mm": round(float(p[0]), 3),
             "centre_y_mm": round(float(p[1]), 3), "centre_z_mm": round(float(p[2]), 3)}
            for d, a, b, ct, p in zip(dist, cord_a, csf_a, cos, c)]
    cord_idx = np.nonzero(has_cord)[0]
    length = float(dist[cord_idx[-1]] - dist[cord_idx[0]]) if cord_idx.size > 1 else 0.0
    return rows, length, np.round(c[0], 3).tolist()
