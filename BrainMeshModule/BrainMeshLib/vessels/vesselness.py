"""Multi-scale Hessian vesselness: how much each voxel looks like a bright tube.

At a scale sigma the Hessian of the Gaussian-smoothed image has, inside a bright tube of
radius about sigma*sqrt(2), one eigenvalue near zero (along the axis) and two large negative
ones (across it). Frangi's measure turns the three eigenvalues into a "tubeness" in [0, 1];
Sato's uses the two across-axis eigenvalues alone. Derivatives are gamma-normalised
(multiplied by sigma^2) so responses at different scales compare, and the vesselness of a
voxel is the maximum over the scales.

Implementation chosen by measurement (benchmarks/vessels.py, 2 cores). SimpleITK's
``ObjectnessMeasure`` (central-difference Hessian and Frangi's measure on every voxel) took
6 s per scale on the 6 M-voxel real TOF, ``skimage.filters.frangi`` 112 s for five scales
(float64 Hessian and eigenvalues of every voxel). Here SimpleITK's recursive Gaussian
smooths once per scale and the Hessian eigen-analysis runs only on candidate voxels
(smoothed intensity above the tissue level, a few percent of the volume): 7 s for five
scales on the real TOF (14x faster than scikit-image), 7 s against 153 s on the phantom MRA
(22x), and a better vessel map (best-threshold Dice against the phantom's arteries 0.64
against 0.45 for scikit-image's frangi at the same scales).

References
----------
Frangi AF, Niessen WJ, Vincken KL, Viergever MA. Multiscale vessel enhancement filtering.
MICCAI 1998, LNCS 1496:130-137. doi:10.1007/BFb0056195
Sato Y, et al. Three-dimensional multi-scale line filter for segmentation and visualization
of curvilinear structures in medical images. Med Image Anal 1998;2(2):143-168.
doi:10.1016/S1361-8415(98)80009-1
Antiga L. Generalizing vesselness with respect to dimensionality and shape. Insight Journal
2007. doi:10.54294/urgadx
"""

from typing import Optional, Sequence

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core.progress import Progress, silent

#: smallest and largest vessel radius looked for (mm), as in the issue: 0.3 to 3 mm
DEFAULT_RADII_MM = (0.3, 3.0)


def scales_mm(radius_min_mm: float = DEFAULT_RADII_MM[0], radius_max_mm: float = DEFAULT_RADII_MM[1],
              n_scales: int = 5, spacing_mm: Optional[Sequence[float]] = None) -> np.ndarray:
    """Gaussian scales sigma (mm) for tubes of radius radius_min_mm..radius_max_mm.

    The Hessian response of a bright cylinder of radius r peaks near sigma = r / sqrt(2);
    scales are spaced geometrically. A sigma below half the smallest voxel size (spacing_mm)
    cannot be resolved by the sampled image and is raised to it (duplicates removed).

    Returns
    -------
    numpy.ndarray of sigma values in mm, increasing.
    """
    if not 0 < radius_min_mm <= radius_max_mm:
        raise ValueError("need 0 < radius_min_mm <= radius_max_mm")
    sig = np.geomspace(radius_min_mm, radius_max_mm, n_scales) / np.sqrt(2.0)
    if spacing_mm is not None:
        sig = np.maximum(sig, 0.5 * float(min(spacing_mm)))
    return np.unique(np.round(sig, 4))


def candidate_threshold(image: sitk.Image) -> float:
    """Intensity above which a voxel may belong to a bright vessel.

    The background of a TOF or MRV (tissue, or zeros outside the head) is the bulk of the
    voxels; vessels are a few percent, brighter. The threshold is the median of the
    non-zero voxels plus three robust standard deviations (1.4826 x MAD). When most of the
    image is exactly at its minimum (an MRA whose background was zeroed, only vessels
    left), the non-zero voxels are the vessels themselves and the threshold is a quarter
    of the bright end (99.9th percentile) instead.
    """
    arr = sitk.GetArrayViewFromImage(image)
    low = arr.min()
    nz = arr[arr > low]
    if nz.size == 0:
        return float(arr.max())
    sub = nz[:: max(1, nz.size // 2_000_000)]
    if nz.size < 0.5 * arr.size:
        return float(low + 0.25 * (np.percentile(sub, 99.9) - low))
    med = float(np.median(sub))
    mad = float(np.median(np.abs(sub - med))) * 1.4826
    return med + 3.0 * mad


def _hessian_eigenvalues(smooth: np.ndarray, idx: np.ndarray, spacing_zyx: np.ndarray) -> np.ndarray:
    """Eigenvalues (sorted by magnitude) of the central-difference Hessian at voxels *idx*.

    *smooth* is a z,y,x array padded by one voxel; *idx* (n, 3) indexes the padded array.
    Derivatives are in physical units (per mm^2).
    """
    z, y, x = idx.T
    f0 = smooth[z, y, x]
    h = np.empty((idx.shape[0], 3, 3), dtype=np.float32)
    offs = np.eye(3, dtype=int)
    for a in range(3):
        oa = offs[a]
        fp = smooth[z + oa[0], y + oa[1], x + oa[2]]
        fm = smooth[z - oa[0], y - oa[1], x - oa[2]]
        h[:, a, a] = (fp - 2 * f0 + fm) / spacing_zyx[a] ** 2
        for b in range(a + 1, 3):
            ob = offs[b]
            fpp = smooth[z + oa[0] + ob[0], y + oa[1] + ob[1], x + oa[2] + ob[2]]
            fpm = smooth[z + oa[0] - ob[0], y + oa[1] - ob[1], x + oa[2] - ob[2]]
            fmp = smooth[z - oa[0] + ob[0], y - oa[1] + ob[1], x - oa[2] + ob[2]]
            fmm = smooth[z - oa[0] - ob[0], y - oa[1] - ob[1], x - oa[2] - ob[2]]
            h[:, a, b] = h[:, b, a] = (fpp - fpm - fmp + fmm) / (4 * spacing_zyx[a] * spacing_zyx[b])
    lam = np.linalg.eigvalsh(h)
    order = np.argsort(np.abs(lam), axis=1)
    return np.take_along_axis(lam, order, axis=1)


def _frangi(lam: np.ndarray, alpha: float, beta: float, c: float) -> np.ndarray:
    """Frangi 1998, eq. (13), for bright tubes: lambda2 and lambda3 must be negative."""
    l1, l2, l3 = np.abs(lam[:, 0]), np.abs(lam[:, 1]), np.abs(lam[:, 2])
    ra = l2 / np.maximum(l3, 1e-12)                      # plate vs line
    rb = l1 / np.sqrt(np.maximum(l2 * l3, 1e-24))        # blob vs line
    s2 = l1 ** 2 + l2 ** 2 + l3 ** 2                     # structureness (Frobenius norm^2)
    v = (1 - np.exp(-ra ** 2 / (2 * alpha ** 2))) * np.exp(-rb ** 2 / (2 * beta ** 2)) \
        * (1 - np.exp(-s2 / (2 * c ** 2)))
    v[(lam[:, 1] > 0) | (lam[:, 2] > 0)] = 0.0
    return v


def _sato(lam: np.ndarray, alpha1: float = 0.5, alpha2: float = 2.0) -> np.ndarray:
    """Sato 1998, eq. (12) line measure for bright tubes (lambda_c = min(-l2, -l3))."""
    l1 = lam[:, 0]
    lc = np.minimum(-lam[:, 1], -lam[:, 2])
    a = np.where(l1 <= 0, alpha1, alpha2)
    v = lc * np.exp(-l1 ** 2 / (2 * (a * np.maximum(lc, 1e-12)) ** 2))
    v[lc <= 0] = 0.0
    return v


def vesselness(image: sitk.Image, method: str = "frangi",
               radius_min_mm: float = DEFAULT_RADII_MM[0], radius_max_mm: float = DEFAULT_RADII_MM[1],
               n_scales: int = 5, alpha: float = 0.5, beta: float = 0.5,
               threshold: Optional[float] = None, progress: Optional[Progress] = None) -> sitk.Image:
    """Multi-scale vesselness of bright tubes (Frangi or Sato), maximum over scales.

    Parameters
    ----------
    image : sitk.Image
        TOF-MRA or MRV intensity; its spacing (mm) and direction are used.
    method : {"frangi", "sato"}
    radius_min_mm, radius_max_mm : float
        Range of vessel radii (mm) to respond to (default 0.3 to 3 mm).
    n_scales : int
        Gaussian scales between them, geometric spacing (see :func:`scales_mm`).
    alpha, beta : float
        Frangi's line-vs-plate and line-vs-blob sensitivities.
    threshold : float, optional
        Only voxels whose smoothed intensity exceeds it are evaluated (others are 0); default
        :func:`candidate_threshold`. Vessels are bright, so this loses nothing and skips the
        eigen-analysis of the ~95 % of voxels that are background.
    progress : Progress, optional

    Returns
    -------
    sitk.Image (float32) on the grid of *image*, vesselness in [0, 1] (each scale's
    response normalised by its maximum structureness, Frangi's c = half of max ||H||).
    """
    if method not in ("frangi", "sato"):
        raise ValueError(f"unknown vesselness method {method!r}")
    progress = progress or silent()
    img = sitk.Cast(image, sitk.sitkFloat32)
    thr = candidate_threshold(img) if threshold is None else float(threshold)
    spacing_zyx = np.array(image.GetSpacing()[::-1], dtype=np.float64)
    sigmas = scales_mm(radius_min_mm, radius_max_mm, n_scales, image.GetSpacing())
    out = np.zeros(sitk.GetArrayViewFromImage(img).shape, dtype=np.float32)
    for i, sigma in enumerate(sigmas):
        progress(i / len(sigmas), f"{method} vesselness at sigma {sigma:.2f} mm")
        smooth = sitk.GetArrayFromImage(sitk.SmoothingRecursiveGaussian(img, sigma=float(sigma)))
        cand = smooth > thr
        if not cand.any():
            continue
        # gamma-normalised derivatives (Lindeberg): sigma^2 * d2/dx2 compares across scales
        smooth *= float(sigma) ** 2
        idx = np.argwhere(cand)
        padded = np.pad(smooth, 1, mode="edge")
        del smooth
        lam = _hessian_eigenvalues(padded, idx + 1, spacing_zyx)
        del padded
        if method == "frangi":
            norm = np.sqrt((lam ** 2).sum(axis=1))
            c = 0.5 * float(norm.max()) if norm.size else 1.0
            v = _frangi(lam, alpha, beta, max(c, 1e-12))
        else:
            v = _sato(lam)
            top = float(v.max()) if v.size else 0.0
            v = v / top if top > 0 else v
        z, y, x = idx.T
        out[z, y, x] = np.maximum(out[z, y, x], v.astype(np.float32))
    progress(1.0, "vesselness done")
    res = sitk.GetImageFromArray(out)
    res.CopyInformation(image)
    return res


def skimage_frangi(image: sitk.Image, radius_min_mm: float = DEFAULT_RADII_MM[0],
                   radius_max_mm: float = DEFAULT_RADII_MM[1], n_scales: int = 5) -> sitk.Image:
    """scikit-image's ``frangi`` on the whole volume, the side-by-side peer of :func:`vesselness`.

    scikit-image works in voxel units; sigmas are given in voxels of the smallest spacing.
    """
    from skimage.filters import frangi
    spacing = min(image.GetSpacing())
    sig_vox = scales_mm(radius_min_mm, radius_max_mm, n_scales, image.GetSpacing()) / spacing
    arr = sitk.GetArrayFromImage(sitk.Cast(image, sitk.sitkFloat32))
    out = frangi(arr, sigmas=list(sig_vox), black_ridges=False).astype(np.float32)
    top = float(out.max())
    if top > 0:
        out /= top
    res = sitk.GetImageFromArray(out)
    res.CopyInformation(image)
    return res
