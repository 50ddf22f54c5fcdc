"""Scalp and skull by mathematical morphology, after Dogdas, Shattuck and Leahy (2005).

The head is everything brighter than air: an automatic (Otsu) threshold of the smoothed
image, a closing, the largest component and hole filling give the scalp's outer surface.
Bone is dark on T1 and T2: between the inner skull (the intracranial mask) and the scalp,
the dark voxels next to the cranial cavity are skull. The outer skull is the union of the
cavity, dilated by a minimum thickness, with those dark voxels, closed and filled. The skull
is then forced to be a closed shell of at least *min_skull_mm* around the cavity and at
least *min_scalp_mm* of scalp is kept outside it, so that the surfaces never touch.

With a T1 alone CSF and bone are both dark, so the cavity cannot be drawn first: the outer
table is (:func:`skull_from_t1`), by a growth of the brain through the dark band, redrawn
along the cavity's normals at the last rise from bone-dark into the scalp fat (the bright
diploe between the tables stays in the skull), and the cavity is that surface less a
skull thickness. Air (paranasal sinuses, mastoid cells: signal-free regions thicker than a
skull, :func:`air_in_head`) is neither cavity nor skull; the cavity keeps a bony wall from it.

References
----------
Dogdas B, Shattuck DW, Leahy RM. Segmentation of skull and scalp in 3-D human MRI using
mathematical morphology. Hum Brain Mapp 26(4):273, 2005. doi:10.1002/hbm.20159
"""

from typing import Optional, Tuple

import numpy as np
import SimpleITK as sitk
from scipy import ndimage as ndi

from BrainMeshLib.segmentation.brain import _margin_vox, close_mm, dilate_mm, erode_mm, largest_component, open_mm
from BrainMeshLib.core.masks import bounding_box
from BrainMeshLib.segmentation.brain import estimate_intensities
from BrainMeshLib.segmentation.bias import noise_sigma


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


def cavity_from_outer_table(outer: np.ndarray, brain: np.ndarray, head: np.ndarray, spacing_mm, *,
                            skull_thickness_mm: float = 7.0, margin_mm: float = 4.0) -> np.ndarray:
    """T1-only cranial cavity: the outer table surface less a skull thickness, never less than
    the brain, and at least *margin_mm* (skull and scalp) inside the head.

    Parameters
    ----------
    outer : boolean (z, y, x) outer skull mask (:func:`outer_table_from_t1`).
    brain : boolean brain mask.
    head : boolean head mask.
    spacing_mm : voxel size (x, y, z) in mm, as SimpleITK reports it.
    skull_thickness_mm : typical skull thickness taken off the outer surface (mm).
    margin_mm : room kept for a skull and a scalp inside the head (mm); where the field of
        view cuts the head the cavity may reach the cut.

    Returns
    -------
    boolean (z, y, x) mask of the cavity (one component).
    """
    cavity = largest_component((erode_mm(outer, skull_thickness_mm, spacing_mm, open_border=True) | brain) & outer)
    cavity &= erode_mm(head, margin_mm, spacing_mm, open_border=True)
    return largest_component(cavity)


def outer_table_along_normals(t1: np.ndarray, cavity: np.ndarray, head: np.ndarray, spacing_mm,
                              fallback: np.ndarray, *, fat_fraction: float = 0.75,
                              window_mm: float = 3.0, noise_sd: float = 0.0,
                              noise_k: float = 1.0, plateau_mm: float = 3.0,
                              min_skull_mm: float = 2.0, dark_below: float = np.inf,
                              reach_mm: float = 20.0, step_mm: float = 0.25,
                              smooth_mm: float = 2.0) -> np.ndarray:
    """Outer skull surface from T1 profiles along the outward normals of the cranial cavity.

    Over the calvarium a T1 profile leaving the cavity crosses dark CSF and the inner table,
    often the bright marrow of the diploe, the dark outer table, and then the subcutaneous fat
    of the scalp, the brightest tissue of the head (Seg3D head, 8-bit: bone 40-110, diploe
    170-290, fat 340-470). The scalp fat is where the profile last rises from bone-dark (below
    *dark_below* within *window_mm*) to above *fat_fraction* of the fat level (95th
    percentile of the head's outer 10 mm) within *reach_mm*; a diploe as bright as fat is
    followed by the dark outer table and so is not taken for it. The outer table is the
    outermost sample of that window within *noise_k* noise deviations of its darkest one:
    the darkest point of a thin table, and where the dark bottom spans *plateau_mm* or more
    (a thick, signal-free table with a sharp edge, as on the phantom) the half-rise to the
    fat. The diploe thus lies inside the skull, while a growth through dark voxels stops at
    it. Thicknesses, at least *min_skull_mm*, are smoothed over the surface (normalised
    Gaussian, *smooth_mm*) and drawn back on the grid through the nearest cavity edge voxel
    (feature transform). Where no such rise lies within reach (temporal muscle between bone
    and fat, the skull base) *fallback* is kept.

    Parameters
    ----------
    t1 : (z, y, x) bias-corrected T1 array.
    cavity, head, fallback : boolean (z, y, x) masks: cranial cavity, head, and the outer
        skull used where the profiles find no scalp fat.
    spacing_mm : voxel size (x, y, z) in mm.
    fat_fraction : the scalp fat starts above this fraction of the fat level.
    window_mm : the outer table lies at most this far inside the fat (mm).
    noise_sd, noise_k : image noise deviation (:func:`BrainMeshLib.segmentation.bias.noise_sigma`) and the
        multiple of it that still counts as the dark bottom.
    plateau_mm : a dark bottom this wide is a signal-free table: edge at the half-rise (mm).
    min_skull_mm : thinnest skull (mm).
    reach_mm : farthest the outer table is looked for from *cavity* (mm): more than a
        skull is thick, since the cavity given may stop short of the inner table (under the
        superior sagittal sinus of the Seg3D head by 6 mm; 12 mm: intracranial Dice 0.952,
        20 mm: 0.957); the cavity drawn from the result is what sets the skull's thickness.
    dark_below : bone-dark level (image units): the window before the fat must hold a
        darker sample (not so where temporal muscle lies between bone and fat: *fallback*).
    step_mm : sampling step along the normals (mm).
    smooth_mm : Gaussian radius of the thickness smoothing over the surface (mm).

    Returns
    -------
    boolean (z, y, x) outer skull mask (the cavity included).
    """
    spz = np.array(tuple(spacing_mm)[::-1], float)
    reach = reach_mm
    scalp = head & ~fallback & ~cavity
    if np.count_nonzero(scalp) < 100 or not cavity.any():
        return fallback | cavity
    fat = float(np.percentile(t1[scalp], 95))
    # everything on the cavity's box grown by the reach
    box, _ = bounding_box(cavity, _margin_vox(reach + 2.0, spacing_mm))
    cav, img, hd = cavity[box], t1[box], head[box]
    # outward normals: down the gradient of the smoothed cavity mask
    normal = np.gradient(-ndi.gaussian_filter(cav.astype(np.float32), 2.0), *spz)
    edge = cav & ~ndi.binary_erosion(cav)
    pts = np.array(np.nonzero(edge))
    n = np.stack([g[edge] for g in normal])
    n /= np.linalg.norm(n, axis=0) + 1e-12
    t = np.arange(0.0, reach + 1e-6, step_mm)
    where = (pts[:, :, None] + n[:, :, None] * t[None, None, :] / spz[:, None, None]).reshape(3, -1)
    prof = ndi.map_coordinates(img, where, order=1, mode="nearest").reshape(pts.shape[1], -1)
    inside = ndi.map_coordinates(hd.astype(np.uint8), where, order=0).reshape(prof.shape) > 0
    prof = ndi.gaussian_filter1d(prof, 0.5 / step_mm, axis=1)
    # the scalp fat: the last rise from bone-dark into fat-bright within reach (a diploe as
    # bright as fat lies before the outer table, not after it)
    is_fat = (prof > fat_fraction * fat) & (t[None] >= min_skull_mm) & inside
    w = int(round(window_mm / step_mm))
    start = is_fat & ~np.pad(is_fat, ((0, 0), (1, 0)))[:, :-1]
    darkest_before = ndi.minimum_filter1d(prof, w + 1, axis=1, origin=w // 2, mode="nearest")
    start &= darkest_before < dark_below
    found = start.any(axis=1)
    k_fat = prof.shape[1] - 1 - np.argmax(start[:, ::-1], axis=1)
    k = np.arange(t.size)[None]
    before = (k <= k_fat[:, None]) & (k >= k_fat[:, None] - w)
    # the outer table: the outermost sample of the window within *noise_k* noise deviations of
    # its darkest sample (the darkest point of a thin table; the outer end of the flat bottom
    # of a thick, signal-free one)
    low = np.min(np.where(before, prof, np.inf), axis=1)
    dark = before & (prof <= low[:, None] + noise_k * noise_sd)
    last = prof.shape[1] - 1 - np.argmax(dark[:, ::-1], axis=1)
    edge = t[last]
    # a flat bottom wider than *plateau_mm* is a thick signal-free table with a sharp edge
    # (as on the phantom): there the edge is the half-rise to the fat (partial volume 50 %)
    span = (k <= last[:, None]) & (k >= last[:, None] - int(round(plateau_mm / step_mm)))
    flat = ~np.any(span & (prof > low[:, None] + noise_k * noise_sd), axis=1)
    rows = np.arange(prof.shape[0])
    half = 0.5 * (low + prof[rows, k_fat])
    rise = (k >= last[:, None]) & (k <= k_fat[:, None]) & (prof >= half[:, None])
    edge = np.where(flat, t[np.argmax(rise, axis=1)] - 0.5 * step_mm, edge)
    thick = np.clip(edge, min_skull_mm, reach_mm)
    thick[~found] = np.nan
    if not np.any(found):
        return fallback | cavity
    # thickness smoothed over the surface (normalised convolution of the found rays)
    val = np.zeros(cav.shape, np.float32)
    wgt = np.zeros(cav.shape, np.float32)
    sel = tuple(pts[:, found])
    val[sel] = thick[found]
    wgt[sel] = 1.0
    sigma = [smooth_mm / s for s in spz]
    val = ndi.gaussian_filter(val, sigma)
    wgt = ndi.gaussian_filter(wgt, sigma)
    thick[found] = val[sel] / np.maximum(wgt[sel], 1e-6)
    # every voxel takes the thickness of its nearest cavity edge voxel (feature transform)
    index = np.full(cav.shape, -1, np.int64)
    index[tuple(pts)] = np.arange(pts.shape[1])
    dist, nearest = ndi.distance_transform_edt(index < 0, sampling=tuple(spz), return_indices=True)
    th = thick[index[tuple(nearest)]]
    del nearest
    drawn = ~cav & ~np.isnan(th) & (dist <= reach)
    out = fallback.copy()
    sub = out[box]
    sub[drawn] = dist[drawn] <= th[drawn]
    out[box] = sub
    out |= cavity
    return ndi.binary_fill_holes(close_mm(out, 2.0, spacing_mm))


def _head_intensities(t1: np.ndarray, head: np.ndarray, spacing_mm):
    """Grey/white T1 levels read 15 mm inside the head, away from the scalp's fat."""
    core = erode_mm(head, 15.0, spacing_mm)
    return estimate_intensities(t1, core if core.sum() > 1000 else head)


def air_in_head(t1: np.ndarray, head: np.ndarray, grey_level: float, spacing_mm, *,
                air_fraction: float = 0.2, thickness_mm: float = 10.0,
                reach_mm: float = 3.0) -> np.ndarray:
    """Air inside the head on T1: the paranasal sinuses (frontal, ethmoid, sphenoid,
    maxillary), the nasal cavity and the mastoid cells.

    Air has no signal at all, while CSF and most bone keep some: voxels below *air_fraction*
    of the grey-matter level within *reach_mm* of a signal-free core thicker than
    *thickness_mm* (an opening by half of it). The core must be thicker than any skull
    (5-8 mm; Hsu et al. 2015, Table 1), so that a signal-free skull, as on the phantom, stays
    bone; the rim within *reach_mm* takes the smaller cells and the partial volume around it.

    Parameters
    ----------
    t1 : (z, y, x) bias-corrected T1 array.
    head : boolean (z, y, x) head mask.
    grey_level : grey-matter T1 level (image units; :func:`BrainMeshLib.segmentation.brain.estimate_intensities`).
    spacing_mm : voxel size (x, y, z) in mm, as SimpleITK reports it.
    air_fraction : air is darker than this fraction of *grey_level*.
    thickness_mm : only signal-free regions thicker than this are air (mm) ...
    reach_mm : ... with their darker-than-air rim up to this far (mm).

    Returns
    -------
    boolean (z, y, x) mask of air voxels in the head.
    """
    air = (t1 < air_fraction * grey_level) & head
    return air & dilate_mm(open_mm(air, 0.5 * thickness_mm, spacing_mm), reach_mm, spacing_mm)


def outer_table_from_t1(t1: sitk.Image, head: sitk.Image, brain: np.ndarray, *,
                        reach_mm: float = 15.0, scalp_mm: float = 3.0,
                        closing_mm: float = 8.0, air_fraction: float = 0.2,
                        air_thickness_mm: float = 10.0, air_reach_mm: float = 3.0,
                        along_normals: bool = True, skull_thickness_mm: float = 7.0,
                        margin_mm: float = 4.0, intensities=None,
                        air: Optional[np.ndarray] = None) -> np.ndarray:
    """Outer skull surface of a T1-only head: the brain grown through the dark CSF/bone band
    up to the bright scalp, then redrawn along the cavity's normals at the outer table.

    On T1, CSF and bone are both dark and differ too little to draw the inner table, but the
    scalp outside the skull is bright (fat). Voxels darker than grey matter (below
    ``grey - 0.3 (white - grey)`` of :func:`BrainMeshLib.segmentation.brain.estimate_intensities`) within
    *reach_mm* of the closed brain and deeper than *scalp_mm* in the head are joined to the
    brain; an opening (1.5 mm) cuts thin leaks into the face, and a closing and hole filling
    take the bright marrow between the tables in. Air (paranasal sinuses, mastoid cells) is as
    dark as bone on T1 and the growth runs into it; it has no signal at all, though, while CSF
    and most bone keep some: voxels below *air_fraction* of the grey-matter level within
    *air_reach_mm* of a core thicker than *air_thickness_mm* (thicker than a skull: a signal-free
    skull, as on the phantom, keeps its bone) are taken out again, so that the cranial cavity
    drawn from this surface does not reach into the sinuses (Seg3D head: intracranial Dice
    0.941 -> 0.953).

    The growth stops at the bright diploe where the outer table is thinner than the opening
    and elsewhere runs into the dark galea under the fat; with *along_normals* the surface is
    redrawn by :func:`outer_table_along_normals` from the cavity this growth gives
    (:func:`cavity_from_outer_table`), and the growth is kept where no scalp fat is found
    (Seg3D head: skull Dice 0.678 -> 0.713, 0.80 above the skull base; intracranial
    0.9535 -> 0.957; T1-only 1.5 mm phantom: skull 0.959 -> 0.965).

    Parameters
    ----------
    t1 : bias-corrected T1.
    head : uint8 head mask.
    brain : boolean (z, y, x) brain mask (:func:`BrainMeshLib.segmentation.brain.extract_brain`).
    reach_mm : farthest the outer table lies from the closed brain (mm).
    scalp_mm : scalp depth never taken (mm).
    closing_mm : closing radius of the grown mask (mm).
    air_fraction : air is darker than this fraction of the grey-matter T1 level.
    air_thickness_mm : only air around a core thicker than this (an opening by half of it)
        is removed ...
    air_reach_mm : ... up to this far from the core (mm).
    along_normals : redraw the surface along the cavity's normals (see above).
    skull_thickness_mm, margin_mm : the provisional cavity of that step
        (:func:`cavity_from_outer_table`; the same values as the cavity drawn from the result).
    intensities : grey/white T1 levels (default :func:`BrainMeshLib.segmentation.brain.estimate_intensities`
        15 mm inside the head).
    air : air mask (default :func:`air_in_head` with the air_* parameters above).

    Returns
    -------
    boolean (z, y, x) mask of the outer skull surface and everything inside it.
    """
    sp = t1.GetSpacing()
    a = sitk.GetArrayViewFromImage(t1)
    h = sitk.GetArrayViewFromImage(head) > 0
    ti = intensities if intensities is not None else _head_intensities(a, h, sp)
    dark_level = ti.grey - 0.3 * (ti.white - ti.grey)
    dark = (a < dark_level) & erode_mm(h, scalp_mm, sp, open_border=True)
    closed = ndi.binary_fill_holes(close_mm(brain, 10.0, sp))
    grown = (dark & dilate_mm(closed, reach_mm, sp)) | closed
    grown = open_mm(grown, 1.5, sp) | closed
    lab, _ = ndi.label(grown)
    ids = np.unique(lab[closed])
    grown = np.isin(lab, ids[ids > 0])
    outer = ndi.binary_fill_holes(close_mm(grown, closing_mm, sp))
    if air is None:
        air = air_in_head(a, h, ti.grey, sp, air_fraction=air_fraction,
                          thickness_mm=air_thickness_mm, reach_mm=air_reach_mm)
    outer &= ~air
    if not along_normals:
        return outer
    cavity = cavity_from_outer_table(outer, brain, h, sp, skull_thickness_mm=skull_thickness_mm,
                                     margin_mm=margin_mm)
    return outer_table_along_normals(a, cavity, h, sp, outer, noise_sd=noise_sigma(t1, head),
                                     dark_below=dark_level) & h


def skull_from_t1(t1: sitk.Image, head: sitk.Image, brain: np.ndarray, *,
                  skull_thickness_mm: float = 7.0, min_skull_mm: float = 2.0,
                  min_scalp_mm: float = 2.0) -> Tuple[np.ndarray, np.ndarray]:
    """Cranial cavity and outer skull of a T1-only head, from one outer table surface.

    In the skull base the cranial cavity borders the paranasal sinuses and the mastoid
    cells, whose air is as dark as bone on T1, and the growth of :func:`outer_table_from_t1`
    and its hole filling take them in. Air (:func:`air_in_head`) is neither cavity nor
    skull: the cavity keeps a bony wall of *min_skull_mm* from it (the thin roof of the
    sphenoid sinus and the ethmoid, the posterior wall of the frontal sinus), and the air
    itself falls outside the outer skull (to the scalp label, the head's other soft tissue
    and air, as the nasal cavity filled into the head mask does), unless bone encloses it
    on every side. This is the convention of the Seg3D segmentation too, which leaves the
    sinus air out of both its brain and its skull (Seg3D head: intracranial Dice 0.957 ->
    0.960, the cavity no longer dips into the sphenoid sinus and the ethmoid between the
    orbits; skull 0.714 -> 0.710, or 0.7145 if the 7 mL of sphenoid sinus air that bone
    encloses on this grid were left out of the skull too, as a pocket of scalp inside it).

    Parameters
    ----------
    t1 : bias-corrected T1.
    head : uint8 head mask.
    brain : boolean (z, y, x) brain mask.
    skull_thickness_mm : the cavity is the outer table surface eroded by this (mm).
    min_skull_mm : the skull is at least this thick around the cavity, and the cavity at
        least this far from air (mm).
    min_scalp_mm : scalp kept outside the outer skull (mm).

    Returns
    -------
    (cavity, outer) boolean (z, y, x) masks: cavity ⊂ outer ⊂ head; the skull is
    ``outer & ~cavity``.
    """
    sp = t1.GetSpacing()
    a = sitk.GetArrayViewFromImage(t1)
    h = sitk.GetArrayViewFromImage(head) > 0
    ti = _head_intensities(a, h, sp)
    air = air_in_head(a, h, ti.grey, sp)
    surface = outer_table_from_t1(t1, head, brain, skull_thickness_mm=skull_thickness_mm,
                                  margin_mm=min_skull_mm + min_scalp_mm, intensities=ti, air=air)
    cavity = cavity_from_outer_table(surface, brain, h, sp, skull_thickness_mm=skull_thickness_mm,
                                     margin_mm=min_skull_mm + min_scalp_mm)
    # no air in the cavity, and a bony wall between them
    cavity = largest_component(cavity & ~dilate_mm(air, min_skull_mm, sp))
    keep = dilate_mm(cavity, min_skull_mm, sp)
    outer = ((surface & ~air) | keep) & (erode_mm(h, min_scalp_mm, sp, open_border=True) | keep) & h
    # air enclosed by bone on every side (a sinus whose opening the grid does not resolve)
    # stays skull: a pocket of soft tissue inside the skull would break the nesting
    # of the compartment surfaces (scalp over skull over CSF) that the meshes rely on
    return cavity, ndi.binary_fill_holes(outer) & h


def bone_on_grid(ct: sitk.Image, reference: sitk.Image, ct_to_reference: Optional[sitk.Transform] = None, *,
                 bone_hu: float = 250.0, air_hu: float = -1000.0,
                 peak_radius_mm: float = 3.0) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bone, head and field of view of a CT on *reference*'s grid.

    Bone is found where the CT reaches *bone_hu* (the 226 HU of InVesalius' bone preset and the
    200-300 HU of common skull presets find the diploe and thin bone). Its outer voxels (those
    with a neighbour below *bone_hu*) are bone where they reach the half-maximum between soft
    tissue (the head's median in -200..200 HU) and the bone's local peak (the highest HU within
    *peak_radius_mm*): a fixed threshold moves the edge by the partial volume, outward by a
    fifth of a voxel on each side at 250 HU for a 1300 HU bone, while the half-maximum stays on
    it (the full-width-at-half-maximum rule; Treece et al. 2010, doi:10.1016/j.media.2010.01.003,
    on its bias for bone thinner than the blur). The HU above the edge level is resampled
    (linear) and cut at zero, so that the edge stays where the CT's profile crosses it,
    between the CT's voxels, not on the reference's.

    Parameters
    ----------
    ct : CT in Hounsfield units, any grid.
    reference : the grid of the result (the T1).
    ct_to_reference : transform mapping *reference* physical points to CT points (ITK's
        resampling convention, as ``brainmesh register`` writes it); identity when omitted.

    Returns
    -------
    (bone, head, covered): boolean (z, y, x) masks on *reference*; *head* is above the
    half-way level between *air_hu* and soft tissue, *covered* where the CT's field of view reaches.
    """
    tx = ct_to_reference if ct_to_reference is not None else sitk.Transform()
    hu = sitk.Cast(ct, sitk.sitkFloat32)
    a = sitk.GetArrayViewFromImage(hu)
    soft_values = a[(a > -200.0) & (a < 200.0)]
    soft = float(np.median(soft_values)) if soft_values.size else 40.0
    core = hu >= bone_hu
    floor = float(a.min())
    peaks = sitk.GrayscaleDilate(sitk.Mask(hu, core, outsideValue=floor),
                                 [max(1, int(round(peak_radius_mm / s))) for s in ct.GetSpacing()],
                                 sitk.sitkBall)
    # the distance above the edge level, resampled (linear) and cut at zero: the edge lies where
    # the interpolated profile crosses it, between the CT's voxels. Voxels whose neighbours are
    # all bone (the diploe, darker than the tables) stay bone: the rule is the edge's only
    above_edge = hu - 0.5 * (peaks + soft)
    deep = sitk.BinaryErode(core, [1, 1, 1], sitk.sitkBox)
    above_edge = sitk.Mask(_at_least_where(above_edge, deep, 1.0), peaks >= bone_hu, outsideValue=-1000.0)

    def positive(image: sitk.Image) -> np.ndarray:
        r = sitk.Resample(image, reference, tx, sitk.sitkLinear, -1000.0, sitk.sitkFloat32)
        return sitk.GetArrayFromImage(r) >= 0.0

    # the skin's edge: half-way between air and soft tissue
    return positive(above_edge), positive(hu - 0.5 * (air_hu + soft)), positive(sitk.Cast(_ones_like(ct), sitk.sitkFloat32) - 0.5)


def _at_least_where(image: sitk.Image, where: sitk.Image, value: float) -> sitk.Image:
    """*image*, raised to *value* where *where* is set."""
    raised = sitk.Maximum(image, value)
    return sitk.Mask(image, where, outsideValue=0.0, maskingValue=1) + sitk.Mask(raised, where, outsideValue=0.0)


def _ones_like(image: sitk.Image) -> sitk.Image:
    one = sitk.Image(image.GetSize(), sitk.sitkUInt8) + 1
    one.CopyInformation(image)
    return one


def skull_from_ct(bone: np.ndarray, soft: np.ndarray, covered: np.ndarray, cavity: np.ndarray,
                  head: np.ndarray, spacing_mm, *, min_skull_mm: float = 2.0, min_scalp_mm: float = 2.0,
                  reach_mm: float = 3.0, min_bone_ml: float = 0.5) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cranial cavity, outer skull and head of a head with a CT: the bone from the CT.

    The MRI's cavity (*cavity*) loses what the CT calls bone, and grows by up to *reach_mm*
    into CT soft tissue that is not bone (on T1, CSF and bone are both dark and the MRI's
    inner table may stop short of the CT's). The skull is the CT's bone (components of at
    least *min_bone_ml*) with the holes its shell encloses (the diploe, air cells), and at
    least *min_skull_mm* around the cavity, which closes the foramen magnum and any opening
    the CT has (the surfaces nest: scalp over skull over cavity). Inside the CT's field of
    view the head is the CT's (above air); outside it, *head*.

    Parameters
    ----------
    bone, soft, covered : boolean (z, y, x) masks on the T1 grid (:func:`bone_on_grid`).
    cavity, head : the MRI's cranial cavity and head masks.
    spacing_mm : voxel size (x, y, z), mm.

    Returns
    -------
    (cavity, outer, head): cavity ⊂ outer ⊂ head; the skull is ``outer & ~cavity``.
    """
    sp = spacing_mm
    voxel_ml = float(np.prod(sp)) / 1000.0
    head_out = np.where(covered, ndi.binary_fill_holes(soft | bone), head) | cavity
    head_out = largest_component(head_out)
    lab, n = ndi.label(bone & head_out)
    if n:
        sizes = np.bincount(lab.ravel())[1:] * voxel_ml
        bone = np.isin(lab, 1 + np.nonzero(sizes >= min_bone_ml)[0])
    else:
        bone = np.zeros_like(bone)
    # geodesic growth: through non-bone tissue only, never across a bone into the scalp
    allowed = (soft & ~bone & covered) | cavity
    steps = max(1, int(round(reach_mm / float(min(sp)))))
    grown = ndi.binary_dilation(cavity, iterations=steps, mask=allowed)
    cav = largest_component(grown & ~bone)
    keep = dilate_mm(cav, min_skull_mm, sp)
    outer = ndi.binary_fill_holes(bone | cav) | keep
    outer &= erode_mm(head_out, min_scalp_mm, sp, open_border=True) | keep
    outer &= head_out
    return cav, ndi.binary_fill_holes(outer) & head_out, head_out
