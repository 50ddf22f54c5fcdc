"""Scalp and skull by mathematical morphology, after Dogdas, Shattuck and Leahy (2005).

The head is everything brighter than air: an automatic (Otsu) threshold of the smoothed
image, a closing, the largest component and hole filling give the scalp's outer surface.
Bone is dark on T1 and T2: between the inner skull (the intracranial mask) and the scalp,
the dark voxels next to the cranial cavity are skull. The outer skull is the union of the
cavity, dilated by a minimum thickness, with those dark voxels, closed and filled. The skull
is then forced to be a closed shell of at least *min_skull_mm* around the cavity and at
least *min_scalp_mm* of scalp is kept outside it, so that the surfaces never touch.

References
----------
Dogdas B, Shattuck DW, Leahy RM. Segmentation of skull and scalp in 3-D human MRI using
mathematical morphology. Hum Brain Mapp 26(4):273, 2005. doi:10.1002/hbm.20159
"""

from typing import Optional

import numpy as np
import SimpleITK as sitk
from scipy import ndimage as ndi

from .brain import close_mm, dilate_mm, erode_mm, largest_component, open_mm


def _fill_holes_slicewise(mask: np.ndarray) -> np.ndarray:
    """Fill holes in 3D and then in every axial slice (closes the nasal and ear cavities)."""
    out = ndi.binary_fill_holes(mask)
    for k in range(out.shape[0]):
        out[k] = ndi.binary_fill_holes(out[k])
    return out


def head_mask(image: sitk.Image, *, closing_mm: float = 4.0) -> sitk.Image:
    """Head (scalp outer surface) mask: Otsu threshold of the smoothed image, closing,
    hole filling in 3D and per axial slice, largest component.

    Parameters
    ----------
    image : any head MRI (T1 best).
    closing_mm : closing radius (mm).

    Returns
    -------
    uint8 mask on the image grid.
    """
    sp = image.GetSpacing()
    smooth = sitk.SmoothingRecursiveGaussian(sitk.Cast(image, sitk.sitkFloat32), float(max(sp)))
    a = sitk.GetArrayViewFromImage(smooth)
    f = sitk.OtsuThresholdImageFilter()
    f.SetInsideValue(0)
    f.SetOutsideValue(1)
    f.SetNumberOfHistogramBins(128)
    f.Execute(smooth)
    t = f.GetThreshold()
    # (the skin and scalp are a closed shell around a dark skull: fill before choosing the
    # largest component, or the brain inside would win over the ring of scalp)
    m = a > t
    # the skin edge lies where the signal falls to half that of the outer tissue (partial
    # volume 50 %), which is above Otsu's air/head threshold when the scalp is bright
    inner = erode_mm(_fill_holes_slicewise(close_mm(m, closing_mm, sp)), 3.0, sp)
    rim = m & ~inner
    if rim.any():
        raw = sitk.GetArrayViewFromImage(image)
        edge = 0.5 * float(np.median(raw[rim]))
        if edge > t:
            m = (raw > edge) | inner
    m = close_mm(m, closing_mm, sp)
    m = _fill_holes_slicewise(m)
    m = largest_component(open_mm(m, 1.0, sp))
    out = sitk.GetImageFromArray(m.astype(np.uint8))
    out.CopyInformation(image)
    return out


def outer_skull(t1: sitk.Image, head: sitk.Image, intracranial: sitk.Image, *,
                t2: Optional[sitk.Image] = None, min_skull_mm: float = 2.0,
                max_skull_mm: float = 12.0, min_scalp_mm: float = 2.0,
                closing_mm: float = 4.0) -> sitk.Image:
    """Outer skull mask (skull + everything inside it).

    Parameters
    ----------
    t1 : bias-corrected T1.
    head : uint8 head mask (:func:`head_mask`).
    intracranial : uint8 mask of the cranial cavity (inner skull).
    t2 : optional bias-corrected T2 on the T1 grid; bone is dark on both, so a voxel is
        bone-dark when it is dark on each given image.
    min_skull_mm, max_skull_mm : the skull is at least / at most this thick (mm).
    min_scalp_mm : scalp kept outside the outer skull (mm).
    closing_mm : closing radius of the dark shell (mm).

    Returns
    -------
    uint8 mask on the T1 grid: intracranial ⊂ outer skull ⊂ head, with the margins above.
    """
    sp = t1.GetSpacing()
    h = sitk.GetArrayViewFromImage(head) > 0
    icv = sitk.GetArrayViewFromImage(intracranial) > 0
    shell = dilate_mm(icv, max_skull_mm, sp) & h & ~icv
    dark = np.ones(h.shape, bool)
    for img in (t1, t2):
        if img is None:
            continue
        a = sitk.GetArrayViewFromImage(img)
        vals = a[shell]
        if vals.size < 10:
            continue
        # two classes in the shell: bone (dark) against scalp, muscle and fat
        v = sitk.GetImageFromArray(vals.astype(np.float32).reshape(1, 1, -1))
        f = sitk.OtsuThresholdImageFilter()
        f.SetNumberOfHistogramBins(128)
        f.Execute(v)
        dark &= a < f.GetThreshold()
    bone = shell & dark
    # keep the dark voxels connected to the cavity's outer face
    seed = dilate_mm(icv, max(sp) * 1.01, sp)
    lab, n = ndi.label(bone | icv)
    keep = np.isin(lab, np.unique(lab[seed & (bone | icv)]))
    outer = close_mm(keep | icv, closing_mm, sp)
    outer = ndi.binary_fill_holes(outer)
    outer = open_mm(outer, 2.0, sp) | icv
    outer |= dilate_mm(icv, min_skull_mm, sp)
    outer &= dilate_mm(icv, max_skull_mm, sp)
    # keep a scalp layer; where the head is too thin the skull gives way, not the cavity
    outer &= erode_mm(h, min_scalp_mm, sp) | dilate_mm(icv, min_skull_mm, sp)
    outer &= h
    out = sitk.GetImageFromArray(outer.astype(np.uint8))
    out.CopyInformation(t1)
    return out


def outer_table_from_t1(t1: sitk.Image, head: sitk.Image, brain: np.ndarray, *,
                        reach_mm: float = 15.0, scalp_mm: float = 3.0,
                        closing_mm: float = 8.0, air_fraction: float = 0.2,
                        air_thickness_mm: float = 10.0, air_reach_mm: float = 3.0) -> np.ndarray:
    """Outer skull surface of a T1-only head: the brain grown through the dark CSF/bone band
    up to the bright scalp (or marrow-free outer table).

    On T1, CSF and bone are both dark and differ too little to draw the inner table, but the
    scalp outside the skull is bright (fat). Voxels darker than grey matter (below
    ``grey - 0.3 (white - grey)`` of :func:`BrainMeshLib.brain.estimate_intensities`) within
    *reach_mm* of the closed brain and deeper than *scalp_mm* in the head are joined to the
    brain; an opening (1.5 mm) cuts thin leaks into the face, and a closing and hole filling
    take the bright marrow between the tables in. Air (paranasal sinuses, mastoid cells) is as
    dark as bone on T1 and the growth runs into it; it has no signal at all, though, while CSF
    and most bone keep some: voxels below *air_fraction* of the grey-matter level within
    *air_reach_mm* of a core thicker than *air_thickness_mm* (thicker than a skull: a signal-free
    skull, as on the phantom, keeps its bone) are taken out again, so that the cranial cavity
    drawn from this surface does not reach into the sinuses (Seg3D head: intracranial Dice
    0.941 -> 0.953).

    Parameters
    ----------
    t1 : bias-corrected T1.
    head : uint8 head mask.
    brain : boolean (z, y, x) brain mask (:func:`BrainMeshLib.brain.extract_brain`).
    reach_mm : farthest the outer table lies from the closed brain (mm).
    scalp_mm : scalp depth never taken (mm).
    closing_mm : closing radius of the grown mask (mm).
    air_fraction : air is darker than this fraction of the grey-matter T1 level.
    air_thickness_mm : only air around a core thicker than this (an opening by half of it)
        is removed ...
    air_reach_mm : ... up to this far from the core (mm).

    Returns
    -------
    boolean (z, y, x) mask of the outer skull surface and everything inside it.
    """
    from .brain import estimate_intensities
    sp = t1.GetSpacing()
    a = sitk.GetArrayViewFromImage(t1)
    h = sitk.GetArrayViewFromImage(head) > 0
    core = erode_mm(h, 15.0, sp)
    ti = estimate_intensities(a, core if core.sum() > 1000 else h)
    dark = (a < ti.grey - 0.3 * (ti.white - ti.grey)) & erode_mm(h, scalp_mm, sp, open_border=True)
    closed = ndi.binary_fill_holes(close_mm(brain, 10.0, sp))
    grown = (dark & dilate_mm(closed, reach_mm, sp)) | closed
    grown = open_mm(grown, 1.5, sp) | closed
    lab, _ = ndi.label(grown)
    ids = np.unique(lab[closed])
    grown = np.isin(lab, ids[ids > 0])
    outer = ndi.binary_fill_holes(close_mm(grown, closing_mm, sp))
    air = (a < air_fraction * ti.grey) & h
    air &= dilate_mm(open_mm(air, 0.5 * air_thickness_mm, sp), air_reach_mm, sp)
    return outer & ~air
