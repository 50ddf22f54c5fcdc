"""Import an existing FreeSurfer segmentation (aseg.mgz or aparc+aseg.mgz, and optionally
ribbon.mgz) as the grey/white matter and ventricle source, in BrainMesh label values.

FreeSurfer (Fischl 2012) labels each voxel with a code of its FreeSurferColorLUT: cortex
and deep grey nuclei, cerebral and cerebellar white matter, brainstem, ventricles, CSF. The
table :data:`FREESURFER_TO_BRAINMESH` maps every code onto the docs/DESIGN.md labels (cortex,
cerebellar cortex and deep grey -> grey matter; cerebral/cerebellar white matter, brainstem,
corpus callosum -> white matter; lateral and inferior lateral ventricles -> lateral
ventricles; 3rd -> third, 4th -> fourth; CSF -> CSF). The ribbon (2/41 white, 3/42 cortex),
computed from the cortical surfaces, is more accurate at the cortex and overrides the aseg
there. nibabel reads .mgz; its RAS voxel-to-world matrix becomes an LPS SimpleITK geometry,
and the labels are resampled (nearest neighbour, identity in scanner space) onto the T1.

References
----------
Fischl B. FreeSurfer. NeuroImage 62(2):774, 2012. doi:10.1016/j.neuroimage.2012.01.021
FreeSurferColorLUT.txt (label codes), https://surfer.nmr.mgh.harvard.edu/fswiki/FsTutorial/AnatomicalROI/FreeSurferColorLUT
"""

import os
from typing import Dict, Optional, Tuple, Union

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.imageio import read_nibabel

PathLike = Union[str, os.PathLike]

_GM_CODES = (3, 42,                      # cerebral cortex
             8, 47,                      # cerebellar cortex
             9, 10, 48, 49,              # thalamus (proper)
             11, 50, 12, 51, 13, 52,     # caudate, putamen, pallidum
             17, 53, 18, 54, 26, 58,     # hippocampus, amygdala, accumbens
             28, 60,                     # ventral diencephalon
             80)                         # non-WM hypointensities
_WM_CODES = (2, 41, 7, 46, 16, 77, 78, 79, 85, 251, 252, 253, 254, 255, 5001, 5002)

#: FreeSurferColorLUT code -> BrainMesh label value (codes not listed map to 0)
FREESURFER_TO_BRAINMESH: Dict[int, int] = {
    **{c: L.GREY_MATTER for c in _GM_CODES},
    **{c: L.WHITE_MATTER for c in _WM_CODES},
    4: L.LATERAL_VENTRICLES, 43: L.LATERAL_VENTRICLES,     # lateral ventricles
    5: L.LATERAL_VENTRICLES, 44: L.LATERAL_VENTRICLES,     # inferior lateral ventricles
    31: L.LATERAL_VENTRICLES, 63: L.LATERAL_VENTRICLES,    # choroid plexus (inside them)
    14: L.THIRD_VENTRICLE, 15: L.FOURTH_VENTRICLE,
    24: L.CSF, 72: L.CSF,                                  # CSF, 5th ventricle (cavum)
}

#: aparc / aparc.a2009s cortical parcels are cortex; wmparc parcels are white matter
_PARCEL_RANGES = ((1000, 2999, L.GREY_MATTER), (11100, 12999, L.GREY_MATTER),
                  (3000, 4999, L.WHITE_MATTER))

#: ribbon.mgz codes: cerebral white matter and cortex
RIBBON_WM, RIBBON_GM = (2, 41), (3, 42)


def map_freesurfer_codes(codes: np.ndarray) -> Tuple[np.ndarray, Dict[int, int]]:
    """BrainMesh labels (uint8, same shape) for an array of FreeSurferColorLUT codes.

    Returns the label array and {code: voxel count} of the non-zero codes that map to
    nothing (vessels, optic nerves, unknown codes), which the caller may report.
    """
    codes = np.asarray(codes).astype(np.int64)
    out = np.zeros(codes.shape, np.uint8)
    values, inverse = np.unique(codes, return_inverse=True)
    mapped = np.zeros(values.shape, np.uint8)
    unmapped: Dict[int, int] = {}
    counts = np.bincount(inverse.ravel())
    for i, c in enumerate(values):
        c = int(c)
        v = FREESURFER_TO_BRAINMESH.get(c, 0)
        if v == 0:
            for lo, hi, lab in _PARCEL_RANGES:
                if lo <= c <= hi:
                    v = lab
        mapped[i] = v
        if v == 0 and c != 0:
            unmapped[c] = int(counts[i])
    out[...] = mapped[inverse].reshape(codes.shape)
    return out, unmapped


def read_mgz(path: PathLike, what: str = "FreeSurfer volume") -> sitk.Image:
    """An .mgz (or any nibabel-readable) label volume as a SimpleITK image in LPS, int32 codes."""
    return sitk.Cast(read_nibabel(path, what), sitk.sitkInt32)


def read_freesurfer_labels(aseg: PathLike, ribbon: Optional[PathLike] = None,
                           reference: Optional[sitk.Image] = None) -> sitk.Image:
    """BrainMesh label map (uint8) from aseg.mgz / aparc+aseg.mgz (+ optional ribbon.mgz).

    Parameters
    ----------
    aseg : aseg.mgz or aparc+aseg.mgz of a FreeSurfer subject (mri/ folder).
    ribbon : optional ribbon.mgz of the same subject (same grid as *aseg*); its cortex and
        cerebral white matter replace the aseg's cerebral cortex/white matter voxels.
    reference : optional image (the T1) to resample the labels onto, nearest neighbour,
        identity in physical space (FreeSurfer keeps the scanner coordinates of its input).

    Returns
    -------
    uint8 label map with values 0, 3..8 on the aseg grid or on *reference*.
    """
    codes_img = read_mgz(aseg, "aseg")
    codes = sitk.GetArrayFromImage(codes_img)
    labels, _ = map_freesurfer_codes(codes)
    if ribbon is not None:
        rib_img = read_mgz(ribbon, "ribbon")
        if rib_img.GetSize() != codes_img.GetSize() or not np.allclose(
                np.array(rib_img.GetOrigin()), np.array(codes_img.GetOrigin()), atol=1e-3):
            raise InputError(f"ribbon: {ribbon}: not on the grid of the aseg {aseg}")
        rib = sitk.GetArrayFromImage(rib_img)
        cerebral = np.isin(codes, (0, 2, 3, 41, 42))
        labels[cerebral & np.isin(rib, RIBBON_GM)] = L.GREY_MATTER
        labels[cerebral & np.isin(rib, RIBBON_WM)] = L.WHITE_MATTER
    out = sitk.GetImageFromArray(labels)
    out.CopyInformation(codes_img)
    if reference is not None:
        out = sitk.Resample(out, reference, sitk.Transform(), sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
    return out


def with_freesurfer_brain(labels: sitk.Image, freesurfer: sitk.Image) -> sitk.Image:
    """Replace the brain of a BrainMesh label map by a FreeSurfer one (same grid).

    Scalp and skull stay; inside the cranial cavity (labels 3..8) and wherever FreeSurfer
    labels tissue, FreeSurfer's labels are used, and cavity voxels FreeSurfer leaves
    unlabelled become CSF. One label per voxel by construction.
    """
    a = sitk.GetArrayFromImage(labels)
    f = sitk.GetArrayViewFromImage(freesurfer)
    if a.shape != f.shape:
        raise InputError("FreeSurfer labels are not on the grid of the label map; resample them first")
    cavity = np.isin(a, L.INTRACRANIAL)
    out = a.copy()
    out[cavity] = L.CSF
    fs = f > 0
    out[fs] = f[fs]
    img = sitk.GetImageFromArray(out.astype(np.uint8))
    img.CopyInformation(labels)
    return img


#: a registration that moves no point of the brain's box by more than this (mm) leaves the
#: labels where they are (FreeSurfer keeps the scanner coordinates of the T1 it ran on)
ALIGNED_WITHIN_MM = 1.0


#: pseudo-intensities of the labels that drive the registration of two label maps: the
#: grey/white and ventricle walls inside the brain fix its pose better than its outline does
_PSEUDO_T1 = {L.CSF: 0.3, L.GREY_MATTER: 1.0, L.WHITE_MATTER: 2.0, L.LATERAL_VENTRICLES: 0.3,
              L.THIRD_VENTRICLE: 0.3, L.FOURTH_VENTRICLE: 0.3}


def _brain_overlap(fs_on_ref: sitk.Image, cavity: np.ndarray) -> float:
    fs = sitk.GetArrayViewFromImage(fs_on_ref) > 0
    return float((fs & cavity).sum()) / max(int(fs.sum()), 1)


def _pseudo_t1(labels: sitk.Image, spacing_mm: float = 2.0) -> sitk.Image:
    """Label map -> smooth pseudo-T1 at *spacing_mm*, cropped to the labelled box."""
    a = sitk.GetArrayViewFromImage(labels)
    lut = np.zeros(256, np.float32)
    for value, level in _PSEUDO_T1.items():
        lut[value] = level
    img = sitk.GetImageFromArray(lut[np.clip(a, 0, 255)])
    img.CopyInformation(labels)
    nz = np.argwhere(a > 0)
    if len(nz):
        lo = np.maximum(nz.min(axis=0) - 8, 0)[::-1]
        hi = np.minimum(nz.max(axis=0) + 9, a.shape)[::-1]
        img = sitk.RegionOfInterest(img, [int(h - lo_) for lo_, h in zip(lo, hi)], [int(v) for v in lo])
    img = sitk.SmoothingRecursiveGaussian(img, spacing_mm / 2)
    size = [max(int(round(n * s / spacing_mm)), 8) for n, s in zip(img.GetSize(), img.GetSpacing())]
    return sitk.Resample(img, size, sitk.Transform(), sitk.sitkLinear, img.GetOrigin(), (spacing_mm,) * 3,
                         img.GetDirection(), 0.0, sitk.sitkFloat32)


def _largest_shift_mm(transform: sitk.Transform, image: sitk.Image) -> float:
    """Largest displacement (mm) *transform* gives the corners of *image*'s box."""
    size = image.GetSize()
    corners = [image.TransformContinuousIndexToPhysicalPoint([c * (n - 1) for c, n in zip(corner, size)])
               for corner in np.ndindex(2, 2, 2)]
    return max(float(np.linalg.norm(np.subtract(transform.TransformPoint(p), p))) for p in corners)


def align_freesurfer_labels(fs_labels: sitk.Image, reference_labels: sitk.Image):
    """FreeSurfer labels (BrainMesh values, own grid) onto BrainMesh's label grid, registered when needed.

    The two label maps, as smooth pseudo-T1 images at 2 mm, are registered rigidly (mean
    squares, centred by their moments); a transform that moves the brain's box by under
    :data:`ALIGNED_WITHIN_MM` means the labels were already in place (same scanner space)
    and they are resampled through physical space alone, otherwise through the transform
    (an aseg of another scan of the subject).

    Returns
    -------
    (labels on *reference_labels*' grid, uint8; dict with "registered", "shift_mm" and
    "fraction_inside_cavity": the share of FreeSurfer's brain inside BrainMesh's cavity)
    """
    fixed, moving = _pseudo_t1(reference_labels), _pseudo_t1(fs_labels)
    start = sitk.CenteredTransformInitializer(fixed, moving, sitk.Euler3DTransform(),
                                              sitk.CenteredTransformInitializerFilter.MOMENTS)
    reg = sitk.ImageRegistrationMethod()
    reg.SetMetricAsMeanSquares()
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetOptimizerAsRegularStepGradientDescent(learningRate=1.0, minStep=1e-4, numberOfIterations=300,
                                                 relaxationFactor=0.7)
    reg.SetOptimizerScalesFromPhysicalShift()
    reg.SetShrinkFactorsPerLevel([2, 1])
    reg.SetSmoothingSigmasPerLevel([2.0, 0.0])
    reg.SmoothingSigmasAreSpecifiedInPhysicalUnitsOn()
    reg.SetInitialTransform(sitk.Euler3DTransform(start), inPlace=False)
    transform = reg.Execute(fixed, moving)
    shift = _largest_shift_mm(transform, moving)
    registered = shift > ALIGNED_WITHIN_MM
    moved = sitk.Resample(fs_labels, reference_labels, transform if registered else sitk.Transform(),
                          sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
    cav = np.isin(sitk.GetArrayViewFromImage(reference_labels), L.INTRACRANIAL)
    return moved, {"registered": registered, "shift_mm": round(shift, 2),
                   "fraction_inside_cavity": round(_brain_overlap(moved, cav), 4)}
