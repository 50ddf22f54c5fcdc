"""Intensity non-uniformity (bias field) correction and mild denoising of a head MRI.

MR intensities carry a smooth multiplicative field from coil sensitivity. N4 (Tustison et
al. 2010) models its logarithm as a B-spline and sharpens the intensity histogram inside a
mask. We fit N4 on a shrunk copy (fast) and apply the fitted log field at full resolution,
then smooth noise with a few iterations of curvature flow, which keeps tissue edges.
Strong noise (noise level comparable to the grey/white contrast) is further removed by
non-local means (:func:`denoise_nonlocal`), which averages voxels whose neighbourhoods look
alike rather than voxels that are near, and so keeps thin cortex and white-matter blades;
the noise level is measured on the image itself (:func:`noise_sigma`). With a T2 on the
same grid both are denoised together (:func:`denoise_nonlocal_joint`): a voxel is averaged
with those whose neighbourhoods look alike on both images.

References
----------
Tustison NJ et al. N4ITK: improved N3 bias correction. IEEE TMI 29(6):1310, 2010.
doi:10.1109/TMI.2010.2046908
Buades A, Coll B, Morel JM. A non-local algorithm for image denoising. CVPR 2005.
doi:10.1109/CVPR.2005.38
Coupe P et al. An optimized blockwise nonlocal means denoising filter for 3-D magnetic
resonance images. IEEE TMI 27(4):425, 2008. doi:10.1109/TMI.2007.906087
Immerkaer J. Fast noise variance estimation. CVIU 64(2):300, 1996. doi:10.1006/cviu.1996.0060
"""

from dataclasses import dataclass
from typing import List, Optional, Sequence

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core.masks import bounding_box


@dataclass
class BiasResult:
    """corrected: bias-corrected (and denoised) image, float32; log_field: the N4 log bias
    field at full resolution; mask: the mask N4 was fitted in (uint8)."""
    corrected: sitk.Image
    log_field: sitk.Image
    mask: sitk.Image


def foreground_mask(image: sitk.Image) -> sitk.Image:
    """Voxels above an Otsu threshold of the smoothed image: the object (head) against air.

    Returns a uint8 mask on the image grid. Used to fit the bias field, not as a final
    head mask (see :func:`BrainMeshLib.segmentation.skull_scalp.head_mask`).
    """
    smooth = sitk.SmoothingRecursiveGaussian(image, float(2 * max(image.GetSpacing())))
    mask = sitk.OtsuThreshold(smooth, 0, 1, 128)
    return sitk.Cast(mask, sitk.sitkUInt8)


def correct_bias(image: sitk.Image, mask: Optional[sitk.Image] = None, *,
                 shrink_factor: Optional[int] = None, fit_spacing_mm: float = 6.0,
                 iterations: Sequence[int] = (30, 20),
                 spline_distance_mm: float = 60.0, denoise_iterations: int = 3) -> BiasResult:
    """N4 bias correction fitted on a shrunk copy, applied at full resolution; then denoising.

    Parameters
    ----------
    image : sitk.Image, 3D scalar MRI (any intensity scale).
    mask : optional uint8 mask where the field is fitted (default :func:`foreground_mask`).
    shrink_factor : integer shrink of the grid for the fit (default: the factor that makes
        the finest input spacing about *fit_spacing_mm*).
    fit_spacing_mm : voxel size of the fitting grid when *shrink_factor* is not given (mm).
        The field is smooth on the scale of its control points (*spline_distance_mm*, and
        half of it at the second level), so 6 mm voxels sample it densely: 4 x 4 x 4 at
        1.5 mm, 6 x 6 x 6 at 1 mm (there 3.4 times fewer voxels to fit than 4 x 4 x 4).
    iterations : N4 iterations per fitting level (one level per entry).
    spline_distance_mm : approximate B-spline control point spacing of the field (mm).
    denoise_iterations : curvature-flow iterations after correction (0: none).

    Returns
    -------
    BiasResult with the corrected image (same grid, float32, its mean inside the mask kept),
    the log field and the mask.
    """
    image = sitk.Cast(image, sitk.sitkFloat32)
    if mask is None:
        mask = foreground_mask(image)
    mask = sitk.Cast(mask, sitk.sitkUInt8)
    arr = sitk.GetArrayViewFromImage(image)
    # N4 works on the log of intensities: shift so that the masked values are positive
    lo = float(arr[sitk.GetArrayViewFromImage(mask) > 0].min()) if np.any(sitk.GetArrayViewFromImage(mask)) else float(arr.min())
    shift = 1.0 - lo if lo < 1.0 else 0.0
    positive = image + shift if shift else image

    if shrink_factor is None:
        shrink_factor = int(round(float(fit_spacing_mm) / min(image.GetSpacing())))
    factor = [max(1, int(shrink_factor))] * 3
    small = sitk.Shrink(positive, factor)
    small_mask = sitk.Shrink(mask, factor)
    n4 = sitk.N4BiasFieldCorrectionImageFilter()
    n4.SetMaximumNumberOfIterations([int(i) for i in iterations])
    extent = [sz * sp for sz, sp in zip(small.GetSize(), small.GetSpacing())]
    n4.SetNumberOfControlPoints([max(4, int(round(e / spline_distance_mm)) + 3) for e in extent])
    n4.Execute(small, small_mask)
    log_field = n4.GetLogBiasFieldAsImage(positive)
    corrected = positive / sitk.Exp(log_field)
    if shift:
        corrected = corrected - shift
    # keep the intensity scale: the mean inside the mask is unchanged
    m = sitk.GetArrayViewFromImage(mask) > 0
    before = float(np.mean(arr[m])) if m.any() else 1.0
    after = float(np.mean(sitk.GetArrayViewFromImage(corrected)[m])) if m.any() else 1.0
    if after != 0:
        corrected = corrected * (before / after)
    if denoise_iterations > 0:
        corrected = sitk.CurvatureFlow(corrected, timeStep=0.0625, numberOfIterations=int(denoise_iterations))
    corrected = sitk.Cast(corrected, sitk.sitkFloat32)
    return BiasResult(corrected=corrected, log_field=log_field, mask=mask)


def bias_from_tissues(image: sitk.Image, classes: sitk.Image, posteriors: np.ndarray, *,
                      sigma_mm: float = 20.0, min_posterior: float = 0.9,
                      tissue_classes=(2, 3)) -> sitk.Image:
    """Residual bias removed with the tissue classes as a model (Wells et al. 1996).

    N4 sharpens the histogram of the whole head; with strong noise and bias it leaves a
    field of several per cent, as large as the grey/white contrast. Once the brain is
    classified, each confidently classified voxel (posterior >= *min_posterior*) of
    *tissue_classes* (grey and white matter) measures the field as its intensity over its
    class's median; a normalised Gaussian smoothing of width *sigma_mm* interpolates the
    field between them, and the image is divided by it. Voxels without a tissue voxel near
    them keep their value.

    Parameters
    ----------
    image : the image the classes were computed on (or a second channel on its grid).
    classes : uint8 classes (:class:`BrainMeshLib.segmentation.tissues.TissueResult`), 0 outside the brain.
    posteriors : float (3, z, y, x) posteriors of CSF, GM, WM.
    sigma_mm : smoothness of the field (mm).

    Returns
    -------
    float32 image on the same grid.

    References
    ----------
    Wells WM et al. Adaptive segmentation of MRI data. IEEE TMI 15(4):429, 1996.
    doi:10.1109/42.511747
    """
    full = sitk.GetArrayFromImage(image).astype(np.float32)
    c_full = sitk.GetArrayViewFromImage(classes)
    if not np.any(c_full):
        return sitk.Cast(image, sitk.sitkFloat32)
    # the field is measured and applied in the classified region only: its bounding box with
    # a voxel of zeros around it gives the same normalised smoothing (zero data outside)
    idx = np.nonzero(c_full)
    box = tuple(slice(max(int(i.min()) - 1, 0), int(i.max()) + 2) for i in idx)
    a = full[box]
    c = c_full[box]
    posteriors = posteriors[(slice(None),) + box]
    weight = np.zeros(a.shape, np.float32)
    ratio = np.zeros(a.shape, np.float32)
    for j in tissue_classes:
        sel = (c == j) & (posteriors[j - 1] >= min_posterior)
        if np.count_nonzero(sel) < 100:
            continue
        ratio[sel] = a[sel] / max(float(np.median(a[sel])), 1e-6)
        weight[sel] = 1.0

    def smooth(x):
        im = sitk.GetImageFromArray(x)
        im.SetSpacing(image.GetSpacing())
        return sitk.GetArrayFromImage(sitk.SmoothingRecursiveGaussian(im, float(sigma_mm)))

    if not weight.any():
        return sitk.Cast(image, sitk.sitkFloat32)
    w = smooth(weight)
    field = np.where(w > 1e-3, smooth(ratio) / np.maximum(w, 1e-3), 1.0)
    field[(c == 0) | ~(field > 0.2)] = 1.0
    full[box] = a / field
    out = sitk.GetImageFromArray(full)
    out.CopyInformation(image)
    return out


def noise_sigma(image: sitk.Image, mask: sitk.Image) -> float:
    """Standard deviation of the image noise inside *mask* (image units), after Immerkaer (1996).

    The 6-neighbour Laplacian cancels smooth signal; on white noise of deviation sigma its
    output has deviation sqrt(42) sigma. The median absolute value (x 1.4826) inside the mask
    makes the estimate robust to the tissue edges the Laplacian also answers to.
    """
    m = sitk.GetArrayViewFromImage(mask) > 0
    if not m.any():
        return 0.0
    # on the mask's bounding box with a voxel of margin (the Laplacian's reach)
    box, _ = bounding_box(m, 1)
    m = m[box]
    sub = image[box[2], box[1], box[0]]      # SimpleITK slices in (x, y, z)
    lap = sitk.GetArrayFromImage(sitk.Laplacian(sitk.Cast(sub, sitk.sitkFloat64), useImageSpacing=False))
    return float(1.4826 * np.median(np.abs(lap[m])) / np.sqrt(42.0))


def denoise_nonlocal(image: sitk.Image, mask: sitk.Image, *, sigma: Optional[float] = None,
                     h_factor: float = 0.2, patch_size: int = 3, patch_distance: int = 2,
                     margin_voxels: int = 3) -> sitk.Image:
    """Non-local means denoising (Buades 2005; blockwise for 3-D MRI, Coupe 2008) in the box of *mask*.

    Each voxel becomes the weighted mean of the voxels within *patch_distance* voxels whose
    *patch_size*-cube neighbourhoods differ from its own by no more than noise of deviation
    *sigma* would make them (weight 1), with weights falling off over *h_factor* x sigma beyond
    that (scikit-image's ``denoise_nl_means`` with its noise-variance correction). Voxels
    outside the mask's bounding box (grown by *margin_voxels*) keep their value.

    Parameters
    ----------
    image : scalar image (e.g. the bias-corrected T1).
    mask : uint8 mask whose bounding box is denoised (e.g. the cranial cavity).
    sigma : noise deviation in image units (default :func:`noise_sigma` in the mask).

    Returns
    -------
    float32 image on the same grid.

    See also
    --------
    denoise_nonlocal_joint : the same on several co-registered images at once.
    """
    return denoise_nonlocal_joint([image], mask, sigmas=None if sigma is None else [sigma],
                                  h_factor=h_factor, patch_size=patch_size,
                                  patch_distance=patch_distance, margin_voxels=margin_voxels)[0]


def denoise_nonlocal_joint(images: Sequence[sitk.Image], mask: sitk.Image, *,
                           sigmas: Optional[Sequence[float]] = None, h_factor: float = 0.2,
                           patch_size: int = 3, patch_distance: int = 2,
                           margin_voxels: int = 3) -> List[sitk.Image]:
    """Non-local means on several images of the same grid at once (e.g. T1 and T2 on the T1 grid).

    Each image is divided by its noise deviation, and the patch distance is the mean over the
    images (scikit-image's multichannel ``denoise_nl_means``), so two voxels are averaged only
    when their neighbourhoods look alike on every image. Where one image has the contrast the
    other lacks (grey/white: about 1.2 on a T1 gradient echo, 1.5 on a T2 spin echo at 3 T),
    the patches of the clearer one decide which voxels are alike, and a thin white-matter blade
    of a noisy T1 is averaged with white matter rather than with the grey around it (phantom at
    9 % noise, 40 % bias, 1.5 mm, seeds 1 and 3: WM 0.904 and 0.895 with the T1
    alone, 0.916 and 0.910 jointly).

    Parameters
    ----------
    images : scalar images on one grid.
    mask : uint8 mask whose bounding box (grown by *margin_voxels*) is denoised; voxels
        outside it keep their values.
    sigmas : noise deviation of each image, in its units (default :func:`noise_sigma` of each
        in *mask*).
    h_factor, patch_size, patch_distance : as :func:`denoise_nonlocal`.

    Returns
    -------
    list of float32 images, one per input, on the same grid.
    """
    from skimage.restoration import denoise_nl_means
    arrays = [sitk.GetArrayFromImage(im).astype(np.float32) for im in images]
    m = sitk.GetArrayViewFromImage(mask) > 0
    if m.any():
        if sigmas is None:
            sigmas = [noise_sigma(im, mask) for im in images]
        sigmas = [max(float(s), 1e-6) for s in sigmas]
        box, _ = bounding_box(m, margin_voxels)
        stack = np.stack([a[box] / s for a, s in zip(arrays, sigmas)], axis=-1)
        # in units of each image's noise: sigma 1, and h a fraction of it
        den = denoise_nl_means(stack, patch_size=int(patch_size), patch_distance=int(patch_distance),
                               h=float(h_factor), sigma=1.0, fast_mode=True, channel_axis=-1)
        if den.ndim < stack.ndim:        # one channel comes back without its axis
            den = den[..., None]
        for k, (a, s) in enumerate(zip(arrays, sigmas)):
            a[box] = den[..., k] * s
    out = []
    for a, im in zip(arrays, images):
        o = sitk.GetImageFromArray(a)
        o.CopyInformation(im)
        out.append(o)
    return out
