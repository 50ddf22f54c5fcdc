"""Cerebrospinal fluid from T2 (four-level Otsu, as Hsu et al. 2015) and its split into the
subarachnoid space and the lateral, third and fourth ventricles.

On T2 CSF is the brightest tissue. A four-class Otsu partition of the head's intensities
(three thresholds) puts CSF in the upper classes: voxels above the second threshold are CSF
candidates; a closing joins them and the largest connected component is the CSF system (the
eyes, also bright, are a separate component and drop out). Without a T2 the CSF class of the
T1 tissue mixture is used.

The ventricles are the CSF enclosed by brain tissue. After closing the parenchyma over the
thin channels that join them to the outside (foramina, aqueduct, sulci), they are cavities of
it; an opening drops the thin sulcal sheets. The components are then named by size and
position in the cranial cavity: the lateral pair (large, above the centre), the third (thin,
on the midline), the fourth (posterior and inferior, in the posterior fossa).

References
----------
Hsu CY, Schneller B, Alaraj A, Flannery M, Zhou XJ, Linninger A. Medical image processing for
fully integrated subject specific whole brain mesh generation. Technologies 3(2):126, 2015.
doi:10.3390/technologies3020126
Otsu N. A threshold selection method from gray-level histograms. IEEE Trans SMC 9(1):62, 1979.
doi:10.1109/TSMC.1979.4310076
"""

from typing import Dict, Optional, Tuple

import numpy as np
import SimpleITK as sitk
from scipy import ndimage as ndi

from BrainMeshLib.segmentation.brain import close_mm, largest_component, open_mm
from BrainMeshLib.core.masks import bounding_box
from BrainMeshLib.core.labels import CSF, FOURTH_VENTRICLE, LATERAL_VENTRICLES, THIRD_VENTRICLE


def otsu_thresholds(image: sitk.Image, mask: sitk.Image, n_thresholds: int = 3, bins: int = 128):
    """The *n_thresholds* multi-level Otsu thresholds of *image* inside *mask* (ascending)."""
    a = sitk.GetArrayViewFromImage(image)
    m = sitk.GetArrayViewFromImage(mask) > 0
    v = sitk.GetImageFromArray(a[m].astype(np.float32).reshape(1, 1, -1))
    f = sitk.OtsuMultipleThresholdsImageFilter()
    f.SetNumberOfThresholds(int(n_thresholds))
    f.SetNumberOfHistogramBins(int(bins))
    f.Execute(v)
    return sorted(float(t) for t in f.GetThresholds())


def csf_from_t2(t2: sitk.Image, head: sitk.Image, *, region: Optional[sitk.Image] = None,
                histogram_region: Optional[sitk.Image] = None, closing_mm: float = 1.5) -> sitk.Image:
    """CSF mask from a T2 on the T1 grid: four-level Otsu, above the second threshold,
    closing, largest connected component.

    Parameters
    ----------
    t2 : T2 resampled onto the T1 grid (bias-corrected is better).
    head : uint8 head (or brain-extracted foreground) mask; the Otsu classes are computed there.
    region : optional uint8 mask (e.g. the dilated brain) where candidates are kept; it
        keeps bright scalp fat out of the component.
    histogram_region : optional uint8 mask where the Otsu thresholds are computed (default
        *head*, as the paper). The brain with a thin margin gives the four classes
        WM, GM, CSF and their partial volumes without scalp, bone and air shifting them.
    closing_mm : closing radius (mm) that joins CSF pieces split by partial volume.

    Returns
    -------
    uint8 mask on the T2 (= T1) grid.
    """
    # the Otsu classes are computed where CSF is looked for (the brain's neighbourhood), so
    # that background and scalp do not move the thresholds; the paper used the head
    th = otsu_thresholds(t2, histogram_region if histogram_region is not None else head, 3)
    a = sitk.GetArrayViewFromImage(t2)
    cand = (a > th[1]) & (sitk.GetArrayViewFromImage(head) > 0)
    if region is not None:
        cand &= sitk.GetArrayViewFromImage(region) > 0
    sp = t2.GetSpacing()
    closed = close_mm(cand, closing_mm, sp) & (sitk.GetArrayViewFromImage(head) > 0)
    comp = largest_component(closed)
    out = sitk.GetImageFromArray(comp.astype(np.uint8))
    out.CopyInformation(t2)
    return out


def split_ventricles(csf: np.ndarray, parenchyma: np.ndarray, intracranial: np.ndarray,
                     spacing_mm, *, direction=None, surface_mm: float = 3.0, deep_mm: float = 12.0,
                     opening_mm: float = 2.0, min_volume_ml: float = 0.05,
                     min_depth_mm: float = 15.0, side_share: float = 0.25,
                     side_mm: float = 4.0) -> np.ndarray:
    """Name the CSF voxels: subarachnoid (3), lateral (6), third (7), fourth (8) ventricles.

    Parameters
    ----------
    csf : boolean (z, y, x) CSF mask (all CSF).
    parenchyma : boolean grey + white matter mask (ventricles are enclosed by it).
    intracranial : boolean intracranial mask. Its centroid and extent along the patient's
        axes (LPS: +x left, +y posterior, +z superior) orient the naming.
    spacing_mm : (x, y, z) voxel size.
    direction : the image's direction cosines (SimpleITK ``GetDirection()``, 9 numbers, row
        major), which turn voxel axes into patient axes: a NIfTI stored RAS-wise (direction
        diag(-1, -1, 1), as the Seg3D head) has its array's y running anterior. Default
        identity (the array's axes are LPS).
    surface_mm : a CSF component reaching this close to the inner skull is outer CSF.
    deep_mm, opening_mm, min_depth_mm : inside the outer CSF, ventricles still joined to it
        (foramina, aqueduct) are found as thick (survive an opening of *opening_mm*) parts
        deeper than *deep_mm*, whose median depth is at least *min_depth_mm*.
    min_volume_ml : smaller candidates stay subarachnoid CSF.
    side_share, side_mm : a single candidate on the midline is the lateral pair (the septum
        not resolved) only when at least *side_share* of it lies more than *side_mm* to each
        side of the midline; the deep interhemispheric fissure above the corpus callosum, a
        sheet on the midline, does not (Seg3D head: 24 mL of fissure named lateral ventricle
        before, 14 / 15 % of it beyond 4 mm each side, the lateral pair 42 / 45 %).

    Returns
    -------
    uint8 (z, y, x) array: 0 outside *csf*, else one of 3, 6, 7, 8.
    """
    out = np.zeros(csf.shape, np.uint8)
    out[csf] = CSF
    if not csf.any() or not parenchyma.any() or not np.any(intracranial):
        return out
    # all CSF lies in the cavity: work on its bounding box (a voxel of margin keeps the
    # cavity's edge, from which depth is measured, inside the box)
    idx = np.nonzero(intracranial)
    box = tuple(slice(max(int(i.min()) - 1, 0), int(i.max()) + 2) for i in idx)
    csf = csf[box] & intracranial[box]
    # voxel (z, y, x) -> patient LPS offsets (mm); the origin does not matter for positions
    # relative to the cavity
    axes = np.eye(3) if direction is None else np.asarray(direction, dtype=float).reshape(3, 3)
    to_lps = (axes * np.asarray(spacing_mm, dtype=float)[None, :])[:, ::-1].T    # rows: z, y, x steps
    out[box][csf] = _name_ventricles(csf, parenchyma[box], intracranial[box], spacing_mm, surface_mm,
                                     deep_mm, opening_mm, min_volume_ml, min_depth_mm, to_lps,
                                     side_share, side_mm)[csf]
    return out


def _name_ventricles(csf, parenchyma, intracranial, spacing_mm, surface_mm, deep_mm, opening_mm,
                     min_volume_ml, min_depth_mm, to_lps, side_share, side_mm) -> np.ndarray:
    """:func:`split_ventricles` on arrays cropped to the cavity; *to_lps*: (3, 3) matrix whose
    rows are the LPS steps (mm) of one voxel along z, y and x."""
    out = np.zeros(csf.shape, np.uint8)
    out[csf] = CSF
    sp = tuple(spacing_mm)
    voxel_ml = float(np.prod(sp)) / 1000.0
    depth = ndi.distance_transform_edt(np.pad(intracranial, 1), sampling=sp[::-1])[1:-1, 1:-1, 1:-1]
    lab, n = ndi.label(csf)
    touching = np.unique(lab[(depth < surface_mm) & csf])
    outer = np.isin(lab, touching[touching > 0])
    cand = csf & ~outer
    # ventricles joined to the outer CSF: thick, deep parts of it
    deep = open_mm(outer & (depth > deep_mm), opening_mm, sp)
    dl, dn = ndi.label(deep)
    if dn:
        med = ndi.median(depth, dl, range(1, dn + 1))
        keep = [i + 1 for i, m in enumerate(np.atleast_1d(med)) if m >= min_depth_mm]
        cand |= np.isin(dl, keep)
    lab, n = ndi.label(cand)
    if n == 0:
        return out
    cavity = np.argwhere(intracranial[::2, ::2, ::2]) * 2 @ to_lps     # every 8th voxel: enough
    centre = cavity.mean(axis=0)
    extent = np.ptp(cavity, axis=0) + np.abs(to_lps).sum(axis=0)
    objs = ndi.find_objects(lab)
    vols = np.bincount(lab.ravel())
    info = []
    for i in range(1, n + 1):
        vol = vols[i] * voxel_ml
        if vol < min_volume_ml:
            continue
        piece = lab[objs[i - 1]] == i
        where = (np.argwhere(piece) + [s.start for s in objs[i - 1]]) @ to_lps
        rel = (where.mean(axis=0) - centre) / extent    # -0.5..0.5 of the cavity, LPS
        width_mm = float(np.ptp(where[:, 0])) + abs(to_lps[:, 0]).max()
        off = where[:, 0] - centre[0]
        both_sides = min(np.mean(off > side_mm), np.mean(off < -side_mm)) >= side_share
        joined = bool(np.any(outer[objs[i - 1]][piece]))
        info.append((i, vol, rel, width_mm, joined, both_sides))
    named: Dict[int, int] = {}
    # the lateral pair: large, one each side of the midline, at or above the centre of the
    # cavity (or one component spanning both sides when the septum is not resolved)
    big = [i for i, vol, rel, w, j, both in info
           if vol >= 1.0 and abs(rel[1]) < 0.2 and -0.1 < rel[2] < 0.3
           and (0.04 <= abs(rel[0]) < 0.2 or (abs(rel[0]) < 0.04 and w > 25.0 and vol >= 5.0 and both))]
    for i in big:
        named[i] = LATERAL_VENTRICLES
    if big:
        near_big = ndi.distance_transform_edt(~np.isin(lab, big), sampling=sp[::-1])
        for i, vol, rel, w, j, _ in info:
            if (i not in named and not j and abs(rel[0]) >= 0.04 and rel[2] > -0.25
                    and np.min(near_big[lab == i]) <= 6.0):
                named[i] = LATERAL_VENTRICLES     # pieces of a horn cut by partial volume
    # the third: thin, on the midline, below the lateral bodies
    third = [(vol, i) for i, vol, rel, w, j, _ in info if i not in named and abs(rel[0]) < 0.04
             and w < 12.0 and vol < 3.0 and abs(rel[1]) < 0.15 and -0.25 < rel[2] < 0.1]
    if third:
        named[max(third)[1]] = THIRD_VENTRICLE
    # the fourth: posterior and inferior, on the midline; an enclosed one first
    fourth = [(not j, vol, i) for i, vol, rel, w, j, _ in info if i not in named
              and rel[2] < -0.12 and rel[1] > 0.05 and abs(rel[0]) < 0.08 and vol < 5.0]
    if fourth:
        named[max(fourth)[2]] = FOURTH_VENTRICLE
    seeds = np.zeros(csf.shape, np.uint8)
    for i, v in named.items():
        seeds[lab == i] = v
    interior = seeds.copy()
    interior[outer] = 0
    out[interior > 0] = interior[interior > 0]
    # deep parts cut from the outer CSF by the opening: give back their rim (nearest seed),
    # no farther than the opening radius plus a voxel
    joined = seeds * outer
    if joined.any():
        dist, (iz, iy, ix) = ndi.distance_transform_edt(joined == 0, sampling=sp[::-1],
                                                        return_indices=True)
        reach = outer & (dist <= opening_mm + max(sp)) & (depth > deep_mm - opening_mm)
        grown = joined[iz, iy, ix]
        out[reach] = grown[reach]
    return out


def resolve_ventricle_lining(named: np.ndarray, grey: np.ndarray, white: np.ndarray,
                             t1: np.ndarray, white_level: float, spacing_mm, *,
                             pv_voxels: float = 1.0) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Give the grey-matter lining that partial volume draws around the ventricles back to
    the ventricle or the white matter it is made of.

    A voxel half ventricular CSF, half white matter has a T1 between theirs, where grey
    matter lies, and the tissue mixture calls it grey: the ventricles of a real head come
    out lined with a one- or two-voxel sheet of grey matter (Seg3D head: grey is 90 % of the
    grey and white voxels touching the lateral ventricles, T1 median 163 between ventricle 87
    and white 259), which walls them off from the white matter they lie in. A grey voxel
    touching a ventricle (26-neighbours) and a white voxel (within *pv_voxels* voxels) goes to
    the ventricle when its T1 is below the CSF/white midpoint (more than half CSF), else to
    the white matter; grey voxels behind it, the deep grey nuclei beside the ventricles
    (caudate, thalamus), keep their grey. 1.5 mm phantom (truth: grey 34 % of the wall): grey
    63 -> 33 % of the wall, grey Dice 0.9670 -> 0.9684, white 0.9578 -> 0.9604 (within 2
    voxels, or two passes, took the truth's nuclei too: 23 / 7 %); Seg3D head: 90 -> 35 %.
    See :class:`BrainMeshLib.segmentation.compartments.CompartmentOptions` ``ventricle_lining``.

    Parameters
    ----------
    named : uint8 (z, y, x) CSF naming of :func:`split_ventricles` (0 outside the CSF).
    grey, white : boolean (z, y, x) grey and white matter masks.
    t1 : (z, y, x) T1 array the tissues were classified on.
    white_level : white matter T1 level (image units).
    spacing_mm : voxel size (x, y, z) in mm.
    pv_voxels : largest distance (voxels) from white matter of a lining voxel.

    Returns
    -------
    (named, grey, white): new arrays, the lining moved.
    """
    ventricles = np.isin(named, (LATERAL_VENTRICLES, THIRD_VENTRICLE, FOURTH_VENTRICLE))
    if not ventricles.any() or not white.any():
        return named, grey, white
    box, _ = bounding_box(ventricles, int(np.ceil(pv_voxels)) + 2)
    vent, g, w = ventricles[box], grey[box], white[box]
    pure = ndi.binary_erosion(vent)                     # the ventricles' core: no partial volume
    csf_level = float(np.median(t1[box][pure if pure.sum() >= 50 else vent]))
    step = float(max(spacing_mm))
    near_white = ndi.distance_transform_edt(~w, sampling=tuple(spacing_mm)[::-1]) <= pv_voxels * step * 1.01
    lining = g & near_white & ndi.binary_dilation(vent, structure=np.ones((3, 3, 3), bool))
    if not lining.any():
        return named, grey, white
    to_csf = lining & (t1[box] < 0.5 * (csf_level + float(white_level)))
    # a voxel going to the ventricles takes the name of the nearest ventricle voxel
    _, nearest = ndi.distance_transform_edt(~vent, return_indices=True)
    sub_named = named[box].copy()
    sub_named[to_csf] = sub_named[tuple(i[to_csf] for i in nearest)]
    named, grey, white = named.copy(), grey.copy(), white.copy()
    named[box] = sub_named
    grey[box] &= ~lining
    white[box] |= lining & ~to_csf
    return named, grey, white
