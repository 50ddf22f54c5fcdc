"""Separating veins from arteries: venous contamination of the MRA, and the dural sinuses.

A TOF-MRA shows the arteries, but also the large veins with fast in-plane flow (the dural
sinuses). When an MRV is given, its vessels are the veins: once both are on one grid, the
voxels common to the MRA's vessels and the MRV's are removed from the arteries (Hsu et al.
2015). Without an MRV, the sinuses are recognised in the MRA by size and position: the
superior sagittal sinus is the thickest tube of the head, on the midline, under the skull
at the top and back; the transverse sinuses run laterally at the back, low; the straight
sinus joins them at the confluence. Three kinds of evidence are used, all required to lie
where sinuses run (posterior part of the head; midline and high, or lateral and low):
thick cores of the segmented vessels (distance to the wall above the radius of any
artery); tubes thicker than any artery, found by Frangi's measure at sinus scales, that the
arterial segmentation never reached (partly saturated, a TOF sinus is dimmer than arterial
inflow); and pieces apart from the arterial tree (deep veins, sinus stumps cut by the slab).
Measured on the phantom MRA alone: vein Dice 0.95 against the visible sinus on the MRA grid
(0.94 on the T1 grid), artery Dice unchanged (0.96), no artery labelled vein.

References
----------
Hsu CY, Ghaffari M, Alaraj A, Flannery M, Zhou XJ, Linninger A. Medical image processing for
fully integrated subject specific whole brain mesh generation. Technologies 2015;3(2):126-141.
doi:10.3390/technologies3020126
Kilic T, Akakin A. Anatomy of cerebral veins and sinuses. Front Neurol Neurosci
2008;23:4-15. doi:10.1159/000111256
"""

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.vessels.vesselness import vesselness


@dataclass
class SinusReport:
    """The thick posterior tubes kept as sinuses and the ones rejected, with reasons."""
    kept: List[str] = field(default_factory=list)
    rejected: List[str] = field(default_factory=list)


def remove_venous_contamination(arteries: sitk.Image, veins: sitk.Image, margin_mm: float = 0.0) -> sitk.Image:
    """Arteries without the voxels they share with the veins (both masks on one grid).

    Parameters
    ----------
    arteries, veins : sitk.Image
        Binary masks on the same grid (veins from the MRV resampled onto the MRA grid).
    margin_mm : float
        The veins are dilated by this margin first (registration error, partial volume).

    Returns
    -------
    sitk.Image uint8.
    """
    v = sitk.Cast(veins > 0, sitk.sitkUInt8)
    if margin_mm > 0:
        radius = [max(1, int(round(margin_mm / s))) for s in v.GetSpacing()]
        v = sitk.BinaryDilate(v, radius, sitk.sitkBall)
    return sitk.And(sitk.Cast(arteries > 0, sitk.sitkUInt8), sitk.Not(v))


def head_box_lps(image: sitk.Image) -> np.ndarray:
    """Bounding box (2, 3) in LPS mm of the head: voxels above the darkest 5 % of the range."""
    arr = sitk.GetArrayViewFromImage(image)
    lo, hi = float(np.percentile(arr, 1)), float(np.percentile(arr, 99.9))
    fg = np.argwhere(arr > lo + 0.05 * (hi - lo))
    if fg.size == 0:
        fg = np.argwhere(np.ones(arr.shape, bool))
    corners = []
    a, b = fg.min(axis=0), fg.max(axis=0)
    for z in (a[0], b[0]):
        for y in (a[1], b[1]):
            for x in (a[2], b[2]):
                corners.append(image.TransformIndexToPhysicalPoint((int(x), int(y), int(z))))
    corners = np.array(corners)
    return np.array([corners.min(axis=0), corners.max(axis=0)])


def detect_sinuses(mask: sitk.Image, image: sitk.Image, min_radius_mm: float = 2.6,
                   min_length_mm: float = 15.0, posterior_fraction: float = 0.45,
                   report: Optional[SinusReport] = None) -> sitk.Image:
    """Dural sinuses in an MRA vessel mask, by size and position (no MRV needed).

    Parameters
    ----------
    mask : sitk.Image
        All bright vessels of the MRA (binary).
    image : sitk.Image
        The MRA (its bright head region gives the head's extent).
    min_radius_mm : float
        A sinus core is at least this far from the wall: thicker than any intracranial
        artery (internal carotid radius about 2 to 2.5 mm).
    min_length_mm : float
        A sinus core is a tube at least this long (largest extent).
    posterior_fraction : float
        The core's centre lies in this posterior fraction of the head (LPS: +y posterior).
    report : SinusReport, optional
        Receives one line per core kept or rejected.

    Returns
    -------
    sitk.Image uint8: the sinus voxels (core and the wall around it, within the mask).
    """
    report = report if report is not None else SinusReport()
    m = sitk.Cast(mask > 0, sitk.sitkUInt8)
    dist = sitk.SignedMaurerDistanceMap(m, insideIsPositive=True, squaredDistance=False, useImageSpacing=True)
    core = sitk.BinaryThreshold(dist, min_radius_mm, 1e9, 1, 0)
    out = sitk.Image(m.GetSize(), sitk.sitkUInt8)
    out.CopyInformation(m)
    if not np.any(sitk.GetArrayViewFromImage(core)):
        return out
    box = head_box_lps(image)
    size = box[1] - box[0]
    centre = box.mean(axis=0)
    cc = sitk.ConnectedComponent(core, True)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(cc)
    keep = []
    for lab in stats.GetLabels():
        c = np.array(stats.GetCentroid(lab))
        bb = stats.GetBoundingBox(lab)
        extent = max(bb[3 + i] * m.GetSpacing()[i] for i in range(3))
        posterior = (c[1] - box[0][1]) / max(size[1], 1e-6)     # 0 anterior .. 1 posterior
        lateral = abs(c[0] - centre[0]) / max(size[0], 1e-6)     # 0 midline .. 0.5 edge
        superior = (c[2] - box[0][2]) / max(size[2], 1e-6)       # 0 inferior .. 1 superior
        where = f"core at LPS {tuple(np.round(c, 1))} mm, {extent:.0f} mm long"
        if extent < min_length_mm:
            report.rejected.append(f"{where}: shorter than {min_length_mm} mm")
            continue
        if posterior < 1.0 - posterior_fraction:
            report.rejected.append(f"{where}: not in the posterior part of the head (an artery)")
            continue
        kind = ("superior sagittal sinus" if lateral < 0.12 and superior > 0.5
                else "transverse sinus" if lateral >= 0.12
                else "straight sinus / confluence")
        report.kept.append(f"{where}: {kind}")
        keep.append(lab)
    if not keep:
        return out
    arr = np.isin(sitk.GetArrayViewFromImage(cc), keep).astype(np.uint8)
    core_keep = sitk.GetImageFromArray(arr)
    core_keep.CopyInformation(m)
    # the wall around the core: mask voxels within the sinus radius (plus a voxel) of it
    reach = float(sitk.GetArrayViewFromImage(dist)[arr > 0].max()) + max(m.GetSpacing())
    to_core = sitk.SignedMaurerDistanceMap(core_keep, insideIsPositive=False, squaredDistance=False,
                                           useImageSpacing=True)
    near = sitk.BinaryThreshold(to_core, -1e9, reach - min_radius_mm, 1, 0)
    return sitk.And(near, m)


def _lps(c) -> tuple:
    return tuple(round(float(v), 1) for v in c)


def _position(c, box):
    """(posterior, lateral, superior) fractions of a LPS point in the head box."""
    size = np.maximum(box[1] - box[0], 1e-6)
    centre = box.mean(axis=0)
    return ((c[1] - box[0][1]) / size[1], abs(c[0] - centre[0]) / size[0], (c[2] - box[0][2]) / size[2])


def sinus_kind(c, box, posterior_fraction: float = 0.45) -> Optional[str]:
    """Which dural sinus a piece centred at LPS point *c* can be, by position; None if none.

    In the posterior *posterior_fraction* of the head: on the midline (within 12 % of the
    head's width) and in its upper half, the superior sagittal sinus (or, deeper, the great
    cerebral vein and straight sinus that drain into it); laterally (beyond 25 %) and in
    the lower half, the transverse and sigmoid sinuses.
    """
    posterior, lateral, superior = _position(np.asarray(c, float), box)
    if posterior < 1.0 - posterior_fraction:
        return None
    if lateral < 0.12 and superior > 0.5:
        return "superior sagittal sinus / great cerebral vein"
    if lateral >= 0.25 and superior < 0.5:
        return "transverse / sigmoid sinus"
    return None


def thick_tube_cores(image: sitk.Image, level: float, radius_min_mm: float = 2.0, radius_max_mm: float = 5.0,
                     spacing_mm: float = 1.0, vesselness_min: float = 0.2) -> sitk.Image:
    """Axes of bright tubes thicker than the arteries: Frangi vesselness at sinus scales.

    The sinuses (radius 3 to 5 mm) are wider than the largest scale of the vessel
    vesselness (3 mm) and, partly saturated, dimmer than arterial inflow, so the arterial
    segmentation never starts in them. Here Frangi's measure runs at radii *radius_min_mm*
    to *radius_max_mm* on a copy resampled to *spacing_mm* (large scales need no fine grid)
    and only where the smoothed intensity exceeds *level*; sheets (scalp fat) and blobs
    score low, tubes high.

    Returns
    -------
    sitk.Image uint8 on the grid of *image*, 1 where the sinus-scale vesselness >= *vesselness_min*.
    """
    img = sitk.Cast(image, sitk.sitkFloat32)
    size = [max(4, int(round(s * p / spacing_mm))) for s, p in zip(img.GetSize(), img.GetSpacing())]
    small = sitk.Resample(sitk.SmoothingRecursiveGaussian(img, 0.5 * spacing_mm), size, sitk.Transform(),
                          sitk.sitkLinear, img.GetOrigin(), [spacing_mm] * 3, img.GetDirection(), 0.0,
                          sitk.sitkFloat32)
    v = vesselness(small, radius_min_mm=radius_min_mm, radius_max_mm=radius_max_mm, n_scales=3, threshold=level)
    back = sitk.Resample(v, img, sitk.Transform(), sitk.sitkLinear, 0.0)
    return sitk.BinaryThreshold(back, vesselness_min, 1e9, 1, 0)


def find_sinuses_in_mra(image: sitk.Image, vessels: sitk.Image, lumen: float, background: float,
                        min_length_mm: float = 15.0, posterior_fraction: float = 0.45,
                        report: Optional[SinusReport] = None) -> sitk.Image:
    """The dural sinuses of a TOF-MRA without an MRV, by size and position.

    Two kinds of evidence, both required to lie where sinuses run (:func:`sinus_kind`):
    (1) thick cores inside the segmented vessels (:func:`detect_sinuses`: a sinus bright
    enough to be segmented with the arteries); (2) bright tubes thicker than any artery
    that the arterial segmentation did not reach (:func:`thick_tube_cores`), grown to
    their wall (intensity above half-way between their lumen and the *background*, within
    their radius plus 2 mm of the core) and kept when at least *min_length_mm* long and
    not part of the segmented vessels.

    Parameters
    ----------
    image : sitk.Image
        The MRA.
    vessels : sitk.Image
        Every bright vessel segmented in the MRA (binary, same grid).
    lumen, background : float
        Arterial lumen and tissue intensities (from the arterial seeds).
    report : SinusReport, optional

    Returns
    -------
    sitk.Image uint8: sinus voxels on the grid of *image*.
    """
    report = report if report is not None else SinusReport()
    out = detect_sinuses(vessels, image, min_length_mm=min_length_mm, posterior_fraction=posterior_fraction,
                         report=report)
    box = head_box_lps(image)
    level = background + 0.3 * (lumen - background)
    cores = thick_tube_cores(image, level)
    ves = sitk.GetArrayViewFromImage(vessels) > 0
    cc = sitk.ConnectedComponent(cores, True)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(cc)
    cc_arr = sitk.GetArrayViewFromImage(cc)
    arr = sitk.GetArrayViewFromImage(image)
    found = sitk.GetArrayFromImage(out).astype(bool)
    short = 0
    for lab in stats.GetLabels():
        sel = cc_arr == lab
        c = np.array(stats.GetCentroid(lab))
        bb = stats.GetBoundingBox(lab)
        extent = max(bb[3 + i] * image.GetSpacing()[i] for i in range(3))
        where = f"thick tube at LPS {_lps(c)} mm, {extent:.0f} mm long"
        if np.mean(ves[sel]) > 0.5:
            continue                                     # a segmented vessel (carotid): not new
        if extent < min_length_mm:
            short += 1
            continue
        kind = sinus_kind(c, box, posterior_fraction)
        if kind is None:
            report.rejected.append(f"{where}: not where a sinus runs")
            continue
        # the wall: voxels above half-way between the core's lumen and the tissue, near the core
        core_img = sitk.GetImageFromArray(sel.astype(np.uint8))
        core_img.CopyInformation(image)
        lum = float(np.median(arr[sel]))
        wall = background + 0.5 * (lum - background)
        to_core = sitk.GetArrayFromImage(sitk.SignedMaurerDistanceMap(
            core_img, insideIsPositive=False, squaredDistance=False, useImageSpacing=True))
        bright = (arr >= wall) & (to_core <= 5.0)
        b_img = sitk.GetImageFromArray(bright.astype(np.uint8))
        b_img.CopyInformation(image)
        pieces = sitk.GetArrayFromImage(sitk.ConnectedComponent(b_img, True))
        touching = np.unique(pieces[sel & bright])
        region = np.isin(pieces, touching[touching > 0]) & ~ves
        report.kept.append(f"{where}: {kind} ({np.count_nonzero(region)} voxels)")
        found |= region
    if short:
        report.rejected.append(f"{short} thick tubes shorter than {min_length_mm} mm (blobs, vessel crossings)")
    res = sitk.GetImageFromArray(found.astype(np.uint8))
    res.CopyInformation(image)
    return res


def venous_pieces(pieces: sitk.Image, image: sitk.Image, min_volume_mm3: float = 20.0,
                  posterior_fraction: float = 0.45, report: Optional[SinusReport] = None) -> sitk.Image:
    """Segmented pieces not connected to the arterial tree that lie where sinuses run.

    A TOF shows stretches of the sinuses and deep veins (great cerebral vein, sigmoid
    sinuses) too thin or too short for :func:`find_sinuses_in_mra`; unconnected to the
    arterial tree, they lie in the posterior part of the head on the midline above or
    laterally below (:func:`sinus_kind`). Pieces smaller than *min_volume_mm3* are noise.

    Returns
    -------
    sitk.Image uint8: the pieces judged venous.
    """
    report = report if report is not None else SinusReport()
    box = head_box_lps(image)
    cc = sitk.ConnectedComponent(sitk.Cast(pieces > 0, sitk.sitkUInt8), True)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(cc)
    voxel_mm3 = float(np.prod(image.GetSpacing()))
    keep = []
    for lab in stats.GetLabels():
        vol = stats.GetNumberOfPixels(lab) * voxel_mm3
        if vol < min_volume_mm3:
            continue
        c = np.array(stats.GetCentroid(lab))
        kind = sinus_kind(c, box, posterior_fraction)
        if kind is not None:
            report.kept.append(f"unconnected piece at LPS {_lps(c)} mm, {vol:.0f} mm^3: {kind}")
            keep.append(lab)
    arr = np.isin(sitk.GetArrayFromImage(cc), keep).astype(np.uint8)
    out = sitk.GetImageFromArray(arr)
    out.CopyInformation(image)
    return out


def bright_pieces_apart(image: sitk.Image, vessels: sitk.Image, level: float, min_volume_mm3: float = 20.0,
                        max_volume_ml: float = 3.0, min_elongation: float = 2.0) -> sitk.Image:
    """Bright, elongated pieces of the image that the vessel segmentation never reached.

    The segmentation grows from the arterial seeds, so a venous stretch that no artery
    touches (a sigmoid sinus cut by the slab, the great cerebral vein) is never segmented.
    Candidates are the 26-connected pieces of voxels brighter than *level* that keep at
    least one voxel away from *vessels*, between *min_volume_mm3* and *max_volume_ml* (tissue
    above the level forms far bigger pieces) and at least *min_elongation* times longer than
    wide (principal moments, not blobs).

    Returns
    -------
    sitk.Image uint8 of the candidate pieces (to be judged by :func:`venous_pieces`).
    """
    img = sitk.Cast(image, sitk.sitkFloat32)
    near = sitk.BinaryDilate(sitk.Cast(vessels > 0, sitk.sitkUInt8), [1, 1, 1])
    bright = sitk.And(sitk.BinaryThreshold(img, float(level), 1e30, 1, 0), sitk.Not(near))
    cc = sitk.ConnectedComponent(bright, True)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(cc)
    voxel_mm3 = float(np.prod(image.GetSpacing()))
    touching = set(np.unique(sitk.GetArrayFromImage(cc)[sitk.GetArrayFromImage(
        sitk.BinaryDilate(near, [1, 1, 1])) > 0]).tolist())
    keep = [lab for lab in stats.GetLabels()
            if lab not in touching
            and min_volume_mm3 <= stats.GetNumberOfPixels(lab) * voxel_mm3 <= 1000.0 * max_volume_ml
            and stats.GetElongation(lab) >= min_elongation]
    out = sitk.GetImageFromArray(np.isin(sitk.GetArrayFromImage(cc), keep).astype(np.uint8))
    out.CopyInformation(image)
    return out
