"""Brain extraction from a bias-corrected T1 without an atlas (BSE-style morphology).

Brain tissue (grey and white matter) on T1 lies in an intensity band between CSF and bone
(dark) and fat (bright). Thresholding that band keeps the brain, but it is joined to the
scalp and dura by thin bridges; an erosion cuts those bridges, the largest component near
the centre of the head is the brain, and a geodesic dilation back inside the band, a
closing and hole filling restore its shape (Shattuck et al. 2001, BSE; Dogdas et al. 2005).
A volume that is already brain-extracted (zero background hugging the brain) is detected
and its foreground is taken as the intracranial mask.

References
----------
Shattuck DW et al. Magnetic resonance image tissue classification using a partial volume
model. NeuroImage 13(5):856, 2001. doi:10.1006/nimg.2000.0730
Dogdas B, Shattuck DW, Leahy RM. Segmentation of skull and scalp in 3-D human MRI using
mathematical morphology. Hum Brain Mapp 26(4):273, 2005. doi:10.1002/hbm.20159
Maurer CR, Qi R, Raghavan V. A linear time algorithm for computing exact Euclidean distance
transforms of binary images in arbitrary dimensions. IEEE TPAMI 25(2):265, 2003.
doi:10.1109/TPAMI.2003.1177156 (the distance maps behind the *_mm morphology)
"""

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import SimpleITK as sitk
from scipy import ndimage as ndi

from BrainMeshLib.core.masks import bounding_box


@dataclass
class TissueIntensities:
    """Typical T1 intensities (same units as the image): grey matter, white matter peaks."""
    grey: float
    white: float

    @property
    def low(self) -> float:
        """Lower end of the brain band (between CSF and grey matter)."""
        return self.grey - 0.8 * (self.white - self.grey)

    @property
    def high(self) -> float:
        """Upper end of the brain band (between white matter and fat)."""
        return self.white + 1.0 * (self.white - self.grey)


def ball(radius_mm: float, spacing_mm: Tuple[float, float, float]) -> np.ndarray:
    """Boolean ellipsoidal structuring element of radius *radius_mm* in an array (z, y, x)
    with voxel size *spacing_mm* given in (x, y, z) order, as SimpleITK reports it."""
    sx, sy, sz = spacing_mm
    r = [max(0, int(np.floor(radius_mm / s))) for s in (sz, sy, sx)]
    zz, yy, xx = np.ogrid[-r[0]:r[0] + 1, -r[1]:r[1] + 1, -r[2]:r[2] + 1]
    return (zz * sz) ** 2 + (yy * sy) ** 2 + (xx * sx) ** 2 <= radius_mm ** 2 + 1e-6


def _margin_vox(radius_mm: float, spacing_mm) -> Tuple[int, int, int]:
    """Voxels (z, y, x) that a radius of *radius_mm* spans on a grid of *spacing_mm* (x, y, z)."""
    return tuple(int(np.ceil(radius_mm / s)) + 1 for s in tuple(spacing_mm)[::-1])


def _squared_distance_mm2(mask: np.ndarray, spacing_mm) -> np.ndarray:
    """Squared Euclidean distance (mm^2) of every voxel outside *mask* to the nearest voxel of
    *mask* (Maurer et al. 2003, SimpleITK's SignedMaurerDistanceMap; <= 0 inside)."""
    img = sitk.GetImageFromArray(mask.astype(np.uint8))
    img.SetSpacing(tuple(float(s) for s in spacing_mm))
    d = sitk.SignedMaurerDistanceMap(img, insideIsPositive=False, squaredDistance=True,
                                     useImageSpacing=True)
    return sitk.GetArrayFromImage(d)


#: structuring elements up to this many voxels are applied directly (scipy's binary
#: morphology is faster than a distance map for radii of a voxel or two)
_SMALL_BALL = 125


def _grow(mask: np.ndarray, radius_mm: float, spacing_mm) -> np.ndarray:
    """Voxels within *radius_mm* of *mask* (the array is assumed to leave room for them)."""
    se = ball(radius_mm, spacing_mm)
    if se.sum() <= _SMALL_BALL:
        return ndi.binary_dilation(mask, structure=se)
    return _squared_distance_mm2(mask, spacing_mm) <= radius_mm ** 2 + 1e-6


def _shrink(mask: np.ndarray, radius_mm: float, spacing_mm) -> np.ndarray:
    """Voxels of *mask* farther than *radius_mm* from every voxel outside it (beyond the array
    counts as outside)."""
    se = ball(radius_mm, spacing_mm)
    if se.sum() <= _SMALL_BALL:
        return ndi.binary_erosion(mask, structure=se, border_value=0)
    inside = _squared_distance_mm2(~np.pad(mask, 1), spacing_mm) > radius_mm ** 2 + 1e-6
    return inside[1:-1, 1:-1, 1:-1]


def dilate_mm(mask: np.ndarray, radius_mm: float, spacing_mm) -> np.ndarray:
    """Exact Euclidean dilation of a boolean (z, y, x) array by *radius_mm*.

    *spacing_mm* is in SimpleITK (x, y, z) order. Above a voxel or two the distance map
    (Maurer's linear-time exact transform) costs the same for any radius, unlike a structuring
    element; either is computed only on the bounding box of the mask grown by the radius."""
    mask = np.asarray(mask, bool)
    if radius_mm <= 0 or not mask.any():
        return mask.copy()
    box, _ = bounding_box(mask, _margin_vox(radius_mm, spacing_mm))
    out = np.zeros(mask.shape, bool)
    out[box] = _grow(mask[box], radius_mm, spacing_mm)
    return out


def erode_mm(mask: np.ndarray, radius_mm: float, spacing_mm, *, open_border: bool = False) -> np.ndarray:
    """Exact Euclidean erosion by *radius_mm*: the voxels farther than *radius_mm* from any
    voxel outside the mask.

    Voxels outside the grid count as outside, unless *open_border*: then the mask continues
    beyond the grid as it ends on it (a head cut by the field of view is not eroded from the
    cut)."""
    mask = np.asarray(mask, bool)
    if radius_mm <= 0 or not mask.any():
        return mask.copy()
    box, beyond = bounding_box(mask, (1, 1, 1))
    sub = mask[box]
    pads = [(0, 0)] * 3
    if open_border:
        # where the box meets the grid's edge the mask continues beyond it
        reach = _margin_vox(radius_mm, spacing_mm)
        pads = [(r if b0 else 0, r if b1 else 0) for r, (b0, b1) in zip(reach, beyond)]
        sub = np.pad(sub, pads, mode="edge")
    inside = _shrink(sub, radius_mm, spacing_mm)
    inner = tuple(slice(p0, inside.shape[i] - p1) for i, (p0, p1) in enumerate(pads))
    out = np.zeros(mask.shape, bool)
    out[box] = inside[inner]
    return out


def close_mm(mask: np.ndarray, radius_mm: float, spacing_mm) -> np.ndarray:
    """Closing (dilation then erosion) by *radius_mm*, computed on a padded bounding box so
    that objects touching the border are not eroded from outside."""
    mask = np.asarray(mask, bool)
    if radius_mm <= 0 or not mask.any():
        return mask.copy()
    margin = _margin_vox(radius_mm, spacing_mm)
    box, beyond = bounding_box(mask, margin)
    # room beyond the grid for the dilation to grow into
    pads = [(m if b0 or s.start == 0 else 0, m if b1 or s.stop == n else 0)
            for m, (b0, b1), s, n in zip(margin, beyond, box, mask.shape)]
    sub = np.pad(mask[box], pads)
    closed = _shrink(_grow(sub, radius_mm, spacing_mm), radius_mm, spacing_mm)
    inner = tuple(slice(p0, closed.shape[i] - p1) for i, (p0, p1) in enumerate(pads))
    out = np.zeros(mask.shape, bool)
    out[box] = closed[inner]
    return out | mask


def open_mm(mask: np.ndarray, radius_mm: float, spacing_mm) -> np.ndarray:
    """Opening (erosion then dilation) by *radius_mm*."""
    return dilate_mm(erode_mm(mask, radius_mm, spacing_mm), radius_mm, spacing_mm) & np.asarray(mask, bool)


def largest_component(mask: np.ndarray, connectivity: int = 1) -> np.ndarray:
    """The largest connected component of a boolean array (empty stays empty)."""
    lab, n = ndi.label(mask, structure=ndi.generate_binary_structure(3, connectivity))
    if n == 0:
        return mask.astype(bool)
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == int(np.argmax(sizes))


def estimate_intensities(t1: np.ndarray, mask: np.ndarray) -> TissueIntensities:
    """Grey and white matter T1 peaks from the histogram inside *mask*.

    White matter is the brightest histogram peak at least 30 % as high as the highest one
    (fat is brighter but rarer); grey matter is the highest peak below it, or 0.75 of the
    white matter value when none stands out.
    """
    v = t1[mask]
    hi = np.percentile(v, 99.5)
    lo = np.percentile(v, 0.5)
    hist, edges = np.histogram(v, bins=128, range=(lo, hi))
    hist = ndi.gaussian_filter1d(hist.astype(float), 2.0)
    centers = 0.5 * (edges[1:] + edges[:-1])
    peaks = [i for i in range(1, len(hist) - 1) if hist[i] >= hist[i - 1] and hist[i] > hist[i + 1]]
    strong = [i for i in peaks if hist[i] >= 0.3 * hist.max()]
    iw = max(strong) if strong else int(np.argmax(hist))
    white = float(centers[iw])
    below = [i for i in peaks if i < iw and centers[i] > 0.45 * white and hist[i] >= 0.2 * hist.max()]
    if below:
        grey = float(centers[max(below, key=lambda i: hist[i])])
    else:
        grey = 0.75 * white
    if not (0.4 * white < grey < 0.95 * white):
        grey = 0.75 * white
    return TissueIntensities(grey=grey, white=white)


def is_brain_extracted(image: sitk.Image, max_volume_ml: float = 2200.0) -> bool:
    """True when *image* looks already brain-extracted (skull-stripped).

    Such a volume has a constant background (usually 0) filling much of the grid, and its
    foreground (every voxel above that background) is brain-sized (below *max_volume_ml*,
    while a head is 3-5 L) and compact (no second object around it).
    """
    a = sitk.GetArrayViewFromImage(image)
    bg = a.min()
    fg = a > bg
    if fg.mean() > 0.8 or fg.mean() < 0.02:
        return False
    voxel_ml = float(np.prod(image.GetSpacing())) / 1000.0
    # a skull-stripped volume has a sharp edge: its filled foreground is about its foreground
    filled = ndi.binary_fill_holes(ndi.binary_closing(fg, iterations=2))
    volume = filled.sum() * voxel_ml
    return volume < max_volume_ml


def extract_brain(t1: sitk.Image, head: sitk.Image, *, erosion_mm: float = 3.5,
                  closing_mm: float = 4.0, max_brain_ml: float = 1700.0,
                  intensities: Optional[TissueIntensities] = None) -> sitk.Image:
    """Brain (grey + white matter, with the CSF it encloses) mask from a bias-corrected T1.

    Parameters
    ----------
    t1 : bias-corrected T1 (:func:`BrainMeshLib.segmentation.bias.correct_bias`).
    head : uint8 head mask on the same grid.
    erosion_mm : erosion radius that cuts the brain from scalp and dura (mm).
    closing_mm : closing radius applied to the result (mm), fills sulci partly.
    max_brain_ml : when the extracted brain is larger, the erosion is increased (by 1.5 mm,
        up to three times): the band still joined the brain to scalp or neck.
    intensities : grey/white peaks (default: :func:`estimate_intensities` in the head
        eroded by 15 mm, which leaves out the scalp and its fat).

    Returns
    -------
    uint8 mask on the T1 grid.
    """
    a = sitk.GetArrayFromImage(t1)
    h = sitk.GetArrayViewFromImage(head) > 0
    sp = t1.GetSpacing()
    if intensities is None:
        # the peaks are read away from the scalp (fat is bright on T1): 15 mm inside the head
        core = erode_mm(h, 15.0, sp)
        intensities = estimate_intensities(a, core if core.sum() > 1000 else h)
    band = h & (a > intensities.low) & (a < intensities.high)
    band = ndi.binary_opening(band, structure=ball(1.0, sp))
    voxel_ml = float(np.prod(sp)) / 1000.0
    # a larger erosion when the band still joins the brain to the scalp (blurred or thin
    # skulls): the brain (grey + white matter) of an adult is below max_brain_ml
    grown = None
    for radius in sorted({erosion_mm, erosion_mm + 1.5, erosion_mm + 3.0, erosion_mm + 4.5}):
        core = erode_mm(band, radius, sp)
        lab, n = ndi.label(core)
        if n == 0:
            break
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        keep = lab == int(np.argmax(sizes))
        # geodesic dilation back inside the band
        grown = largest_component(dilate_mm(keep, radius + 1.0, sp) & band)
        if grown.sum() * voxel_ml <= max_brain_ml:
            break
    if grown is None:
        return sitk.Cast(head, sitk.sitkUInt8)
    grown = close_mm(grown, closing_mm, sp)
    grown = ndi.binary_fill_holes(grown)
    out = sitk.GetImageFromArray(grown.astype(np.uint8))
    out.CopyInformation(t1)
    return out
