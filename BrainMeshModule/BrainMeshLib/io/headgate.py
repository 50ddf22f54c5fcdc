"""The head gate: refuse, before any work, volumes the stages cannot use.

Two checks, each raising :class:`~BrainMeshLib.core.errors.InputError` with one line that says
what was measured:

- :func:`check_grid` (every input volume): enough voxels along each axis for the stages'
  filters, and a voxel spacing an MRI or CT scanner can produce.
- :func:`check_head` (the T1, the reference of every result): the volume shows a body large
  enough to hold a brain (foreground volume and extent), intensities that are spatially
  coherent (image noise is not: its neighbouring voxels do not correlate), and inner
  structure at the scale of tissues (a uniform ball has none: only noise and slow bias).

The thresholds leave a wide margin on every real head, template and phantom the project
tests (docs/validation.md lists the measures); what is not a head and still passes (a limb,
say) is stopped later by the brain-volume check of :func:`~BrainMeshLib.segmentation.compartments.segment_compartments`.
"""

from dataclasses import dataclass
from typing import Tuple

import numpy as np
import SimpleITK as sitk
from scipy import ndimage as ndi

from BrainMeshLib.core.errors import InputError

#: fewest voxels along any axis (the stages smooth, erode and resample several voxels deep)
MIN_VOXELS_PER_AXIS = 8
#: voxel spacing limits (mm): below 0.05 mm or above 20 mm no head scanner writes
MIN_SPACING_MM = 0.05
MAX_SPACING_MM = 20.0
#: a head (or an extracted brain) spans at least this along every axis (mm)
MIN_HEAD_EXTENT_MM = 64.0
#: a body of at least this volume (mL) shows above the background (a newborn's brain is ~400 mL)
MIN_FOREGROUND_ML = 250.0
#: lag-1 correlation of neighbouring voxels inside the body; white noise gives 0
MIN_AUTOCORRELATION = 0.3
#: tissue-scale structure: SD of the image less its 6 mm smoothing, over its median, inside
MIN_STRUCTURE = 0.07


@dataclass
class HeadMeasures:
    """What :func:`check_head` measured (inputs to its decision; units in the names)."""

    foreground_ml: float
    extent_mm: Tuple[float, float, float]
    autocorrelation: float
    structure: float

    def as_dict(self) -> dict:
        return {"foreground_ml": round(self.foreground_ml, 1),
                "extent_mm": [round(e, 1) for e in self.extent_mm],
                "autocorrelation": round(self.autocorrelation, 3), "structure": round(self.structure, 3)}


def check_grid(image: sitk.Image, what: str = "image") -> None:
    """Refuse a grid too small or too degenerate for the stages (InputError, one line)."""
    size = image.GetSize()
    if min(size[:3]) < MIN_VOXELS_PER_AXIS:
        raise InputError(f"{what}: {size} voxels; every axis needs at least {MIN_VOXELS_PER_AXIS}")
    spacing = image.GetSpacing()
    if min(spacing[:3]) < MIN_SPACING_MM or max(spacing[:3]) > MAX_SPACING_MM:
        raise InputError(f"{what}: voxel spacing {tuple(round(s, 6) for s in spacing[:3])} mm; "
                         f"a head scan has {MIN_SPACING_MM}-{MAX_SPACING_MM:g} mm voxels")


def _otsu(values: np.ndarray) -> float:
    hist, edges = np.histogram(values, 256)
    centres = (edges[:-1] + edges[1:]) / 2
    w = np.cumsum(hist, dtype=np.float64)
    m = np.cumsum(hist * centres)
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (m[-1] * w / w[-1] - m) ** 2 / (w * (w[-1] - w))
    return float(centres[np.nanargmax(between[:-1])])


def measure_head(image: sitk.Image) -> HeadMeasures:
    """Foreground volume (mL) and extent (mm, x y z), neighbour correlation and structure."""
    a = sitk.GetArrayViewFromImage(image).astype(np.float32)
    sp_zyx = np.array(image.GetSpacing()[::-1], dtype=float)
    smooth = ndi.gaussian_filter(a, 1.0 / sp_zyx)
    body = ndi.binary_fill_holes(smooth > _otsu(smooth[::2, ::2, ::2].ravel()))
    labels, n = ndi.label(body)
    if n:
        body = labels == (np.argmax(np.bincount(labels.ravel())[1:]) + 1)
    if body.sum() < 64:
        return HeadMeasures(0.0, (0.0, 0.0, 0.0), 0.0, 0.0)
    foreground_ml = float(body.sum() * np.prod(sp_zyx)) / 1000.0
    extent = []
    for ax in range(3):
        idx = np.nonzero(body.any(axis=tuple(j for j in range(3) if j != ax)))[0]
        extent.append(float((idx[-1] - idx[0] + 1) * sp_zyx[ax]))
    # correlation along the finest axis (thick slices correlate less across them)
    ax = int(np.argmin(sp_zyx))
    lo = [slice(None)] * 3
    hi = [slice(None)] * 3
    lo[ax], hi[ax] = slice(0, -1), slice(1, None)
    both = body[tuple(lo)] & body[tuple(hi)]
    x = a[tuple(lo)][both][::5].astype(np.float64)
    y = a[tuple(hi)][both][::5].astype(np.float64)
    corr = float(np.corrcoef(x, y)[0, 1]) if x.size > 100 and x.std() > 0 and y.std() > 0 else 0.0
    inner = ndi.binary_erosion(body, np.ones((3, 3, 3), bool), iterations=max(1, int(round(4.0 / sp_zyx.min()))))
    if inner.sum() < 1000:
        inner = body
    detail = smooth - ndi.gaussian_filter(smooth, 6.0 / sp_zyx)
    median = float(np.median(smooth[inner]))
    structure = float(np.std(detail[inner]) / abs(median)) if median else 0.0
    return HeadMeasures(foreground_ml, tuple(extent[::-1]), corr, structure)


def check_head(image: sitk.Image, what: str = "T1") -> HeadMeasures:
    """Refuse a volume that cannot be a head scan; return the measures when it passes.

    Raises
    ------
    InputError, one line naming the measure that failed and its value.
    """
    check_grid(image, what)
    extent_fov = [n * s for n, s in zip(image.GetSize(), image.GetSpacing())]
    if min(extent_fov) < MIN_HEAD_EXTENT_MM:
        raise InputError(f"{what}: field of view {tuple(round(e) for e in extent_fov)} mm; "
                         f"a head needs at least {MIN_HEAD_EXTENT_MM:g} mm along every axis")
    m = measure_head(image)
    fail = None
    if m.foreground_ml < MIN_FOREGROUND_ML:
        fail = f"the body above the background is {m.foreground_ml:.0f} mL (a head is more than {MIN_FOREGROUND_ML:g})"
    elif min(m.extent_mm) < MIN_HEAD_EXTENT_MM:
        fail = (f"the body spans {tuple(round(e) for e in m.extent_mm)} mm "
                f"(a head spans more than {MIN_HEAD_EXTENT_MM:g} mm every way)")
    elif m.autocorrelation < MIN_AUTOCORRELATION:
        fail = (f"neighbouring voxels correlate at {m.autocorrelation:.2f} (noise; an MR image of a head: "
                f"above {MIN_AUTOCORRELATION})")
    elif m.structure < MIN_STRUCTURE:
        fail = (f"no tissue structure inside the body (detail {m.structure:.3f} of the median intensity; "
                f"a head shows more than {MIN_STRUCTURE})")
    if fail:
        raise InputError(f"{what}: not a head scan: {fail}")
    return m


#: a CT in Hounsfield units holds air, near -1000 HU, around the head: its lowest value is below this
CT_AIR_BELOW_HU = -500.0


def check_hounsfield(image: sitk.Image, what: str = "CT") -> None:
    """Refuse a volume given as CT that is not in Hounsfield units (an MRI, or raw stored values
    without the rescale intercept): air around a head is near -1000 HU."""
    lowest = float(np.min(sitk.GetArrayViewFromImage(image)))
    if lowest > CT_AIR_BELOW_HU:
        raise InputError(f"{what}: its lowest value is {lowest:g}, so it is not in Hounsfield units "
                         "(air around a head is near -1000 HU; an MRI given as CT, or stored values without "
                         "the rescale intercept?)")
