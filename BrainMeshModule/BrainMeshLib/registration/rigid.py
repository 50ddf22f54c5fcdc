"""Rigid co-registration of one MR volume (T2, MRA, MRV, PD, FLAIR) to another (the T1).

Every modality of a subject is brought onto the T1 by a rigid (Euler 3D: three rotations,
three translations) transform that maximises Mattes mutual information (MI), as in Hsu et
al. 2015. MI compares intensity *statistics*, not intensities, so it works across contrasts
(T1 vs T2 inversions, TOF with zeroed background). The search is made robust by
(1) choosing the best of three starts (scanner coordinates, image centres, centres of mass),
(2) a coarse grid over rotations (+-20 degrees about each axis) scored on 4 mm images, and
(3) a pyramid (4 mm, 2 mm, native) of local optimisation, each level on images smoothed and
resampled in physical units. The transform maps fixed (T1) physical points to moving
points: ITK's resampling convention, which Slicer reads as a linear transform node.

References
----------
Hsu, C.-Y., Ghaffari, M., Alaraj, A., et al. (2015). Medical image processing for fully
integrated subject specific whole brain mesh generation. Technologies 3(2), 126-141.
https://doi.org/10.3390/technologies3020126

Mattes, D., Haynor, D. R., Vesselle, H., Lewellen, T. K., Eubank, W. (2003). PET-CT image
registration in the chest using free-form deformations. IEEE TMI 22(1), 120-128.
https://doi.org/10.1109/TMI.2003.809072

Styner, M., Brechbuhler, C., Szekely, G., Gerig, G. (2000). Parametric estimate of
intensity inhomogeneities applied to MRI (the one-plus-one evolutionary optimizer).
IEEE TMI 19(3), 153-165. https://doi.org/10.1109/42.845174
"""

import itertools
import json
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core.atomic import atomic_path, write_text
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.imageio import read_image, validate_image, write_image
from BrainMeshLib.io.headgate import CT_AIR_BELOW_HU
from BrainMeshLib.core.progress import Progress, silent

#: optimizers offered; "auto" picks the one measured best (see README / benchmarks)
OPTIMIZERS = ("auto", "gradient", "oneplusone")
#: what "auto" resolves to: regular-step gradient descent reached the lower TRE in
#: benchmarks/registration.py at a fraction of the time (numbers in the README section)
AUTO_OPTIMIZER = "gradient"
#: a CT is registered with its Hounsfield units clamped to this window: air, fat and bone
#: saturate and the metric sees the brain, its CSF spaces and the soft tissue (the raw range
#: lets the bins hold air, soft tissue and bone only; docs/validation.md, CT registration)
CT_WINDOW_HU = (-100.0, 200.0)

#: the pyramid: (least grid spacing in mm, Gaussian smoothing sigma in mm); a finer input
#: is resampled to that spacing, a coarser one keeps its own
PYRAMID_MM: Tuple[Tuple[float, float], ...] = ((4.0, 2.0), (2.0, 1.0), (1.0, 0.5))
#: fraction of the masked fixed voxels sampled by the metric, per pyramid level
SAMPLING_PER_LEVEL = (0.5, 0.15, 0.03)
#: rotations of the coarse grid search, degrees, about each axis
ROTATION_GRID_DEG = (-20.0, -10.0, 0.0, 10.0, 20.0)
#: fraction of the masked voxels the coarse rotation grid samples
GRID_SAMPLING = 0.3
#: how many of the best grid rotations are refined at the coarsest level
REFINED_CANDIDATES = 4
#: gradient descent stops when its step falls below this fraction of the level spacing
MIN_STEP_FRACTION = 1e-3
#: a moving image with more zero voxels than this is a TOF with zeroed background
SPARSE_ZERO_FRACTION = 0.8
#: Mattes histogram bins
HISTOGRAM_BINS = 32
#: fixed seed of the metric's random sampling: same inputs, same transform
SAMPLING_SEED = 20150515
#: one-plus-one iterations per pyramid level (it rarely meets its radius tolerance first)
ONEPLUSONE_ITERATIONS = 300


class RegistrationWarning(UserWarning):
    """The registration finished but its result looks unreliable (e.g. worse than identity)."""


@dataclass
class RegistrationResult:
    """Outcome of :func:`register_rigid`.

    Attributes
    ----------
    transform : sitk.Euler3DTransform mapping fixed physical points (mm, LPS) to moving ones.
    metric_final, metric_identity, metric_initial : Mattes MI (negative; lower is better) of
        the result, of the identity and of the best start, all on the same native-grid samples.
    optimizer : the optimizer used ("gradient" or "oneplusone").
    iterations : optimizer iterations, summed over pyramid levels.
    seconds : wall time.
    start : which start won ("identity", "geometry", "moments") and its grid rotation (deg).
    """

    transform: sitk.Euler3DTransform
    metric_final: float
    metric_identity: float
    metric_initial: float
    optimizer: str
    iterations: int
    seconds: float
    start: str = ""
    levels: List[dict] = field(default_factory=list)
    moving_is_label: bool = False

    def resample(self, fixed: sitk.Image, moving: sitk.Image) -> sitk.Image:
        """*moving* on the grid of *fixed* through this result (nearest for a label map)."""
        return resample_to(fixed, moving, self.transform, is_label=self.moving_is_label)

    @property
    def better_than_identity(self) -> bool:
        """True when the final MI is at least as good as leaving the images where they are."""
        if not math.isfinite(self.metric_identity):
            return math.isfinite(self.metric_final)
        return self.metric_final <= self.metric_identity + 1e-9

    @property
    def rotation_deg(self) -> Tuple[float, float, float]:
        return tuple(math.degrees(a) for a in self.transform.GetParameters()[:3])

    @property
    def translation_mm(self) -> Tuple[float, float, float]:
        return tuple(self.transform.GetParameters()[3:])

    def quality(self) -> dict:
        """A JSON-ready record of the figures a user checks."""
        def num(x):
            return float(x) if math.isfinite(x) else None
        return {
            "metric": "MattesMutualInformation (negative; lower is better)",
            "metric_final": num(self.metric_final),
            "metric_identity": num(self.metric_identity),
            "metric_initial": num(self.metric_initial),
            "better_than_identity": bool(self.better_than_identity),
            "optimizer": self.optimizer,
            "iterations": int(self.iterations),
            "seconds": round(float(self.seconds), 3),
            "start": self.start,
            "rotation_deg": [round(a, 4) for a in self.rotation_deg],
            "translation_mm": [round(t, 4) for t in self.translation_mm],
            "center_mm": [round(c, 4) for c in self.transform.GetCenter()],
            "levels": self.levels,
            "convention": "fixed physical point (LPS mm) -> moving physical point",
        }


# ---------------------------------------------------------------- geometry helpers

def _corners_mm(image: sitk.Image) -> np.ndarray:
    """The 8 corners of the image's field of view (voxel centres), physical mm, shape (8, 3)."""
    size = image.GetSize()
    return np.array([image.TransformContinuousIndexToPhysicalPoint([float(c) for c in idx])
                     for idx in itertools.product(*[(0, s - 1) for s in size])])


def fields_of_view_overlap(fixed: sitk.Image, moving: sitk.Image, margin_mm: float = 0.0) -> bool:
    """True when the axis-aligned physical boxes of the two fields of view intersect."""
    a, b = _corners_mm(fixed), _corners_mm(moving)
    lo = np.maximum(a.min(0), b.min(0))
    hi = np.minimum(a.max(0), b.max(0))
    return bool(np.all(hi - lo > -margin_mm))


def _resample_level(image: sitk.Image, spacing_mm: float, sigma_mm: float,
                    is_mask: bool = False) -> sitk.Image:
    """Smooth (sigma in mm) and resample onto a grid of at least *spacing_mm* per axis."""
    if spacing_mm <= 0:
        return image
    old_sp = np.array(image.GetSpacing())
    new_sp = np.maximum(old_sp, spacing_mm)
    if np.allclose(new_sp, old_sp):
        if sigma_mm > 0 and not is_mask:
            return sitk.SmoothingRecursiveGaussian(image, float(sigma_mm))
        return image
    size = np.array(image.GetSize())
    new_size = np.maximum(np.round(size * old_sp / new_sp).astype(int), 2)
    # keep the field of view centred: origin of the new grid from the old centre
    centre = np.array(image.TransformContinuousIndexToPhysicalPoint(((size - 1) / 2.0).tolist()))
    d = np.array(image.GetDirection()).reshape(3, 3)
    origin = centre - d @ ((new_size - 1) / 2.0 * new_sp)
    src = image
    if is_mask:
        interp = sitk.sitkNearestNeighbor
    else:
        interp = sitk.sitkLinear
        if sigma_mm > 0:
            src = sitk.SmoothingRecursiveGaussian(image, float(sigma_mm))
    return sitk.Resample(src, [int(s) for s in new_size], sitk.Transform(), interp,
                         origin.tolist(), new_sp.tolist(), image.GetDirection(), 0.0,
                         image.GetPixelID())


def zero_background_fraction(image: sitk.Image) -> float:
    """Fraction of voxels exactly at the image minimum (a zeroed background)."""
    a = sitk.GetArrayViewFromImage(image)
    return float(np.count_nonzero(a == a.min())) / a.size


def head_mask(image: sitk.Image, dilate_mm: float = 3.0) -> sitk.Image:
    """Foreground (Otsu) of *image*, dilated by *dilate_mm*: where the metric samples.

    Parameters
    ----------
    image : scalar volume.
    dilate_mm : dilation radius in mm, so that the head/brain boundary (the strongest
        registration cue) is sampled on both sides.

    Returns
    -------
    sitk.Image (UInt8, 0/1) on the grid of *image*.
    """
    mask = sitk.OtsuThreshold(image, 0, 1, 128)
    if dilate_mm > 0:
        radius = [max(1, int(round(dilate_mm / s))) for s in image.GetSpacing()]
        mask = sitk.BinaryDilate(mask, radius, sitk.sitkBall, 0, 1)
    return sitk.Cast(mask, sitk.sitkUInt8)


def _physical_shift_scales(fixed: sitk.Image, transform: sitk.Euler3DTransform) -> np.ndarray:
    """Largest corner displacement (mm) per unit change of each parameter (ITK's idea)."""
    corners = _corners_mm(fixed)
    p0 = np.array(transform.GetParameters())
    t = sitk.Euler3DTransform(transform)
    base = np.array([t.TransformPoint(c.tolist()) for c in corners])
    shifts = []
    for i in range(6):
        delta = 1e-3
        p = p0.copy()
        p[i] += delta
        t.SetParameters(p.tolist())
        moved = np.array([t.TransformPoint(c.tolist()) for c in corners])
        shifts.append(np.max(np.linalg.norm(moved - base, axis=1)) / delta)
    return np.maximum(np.array(shifts), 1e-6)


# ---------------------------------------------------------------- the method

class _Problem:
    """The images of one pyramid level with the metric set up once."""

    def __init__(self, fixed, moving, mask, sampling, bins=HISTOGRAM_BINS):
        self.fixed, self.moving, self.mask, self.sampling = fixed, moving, mask, sampling
        self.bins = bins

    def method(self) -> sitk.ImageRegistrationMethod:
        r = sitk.ImageRegistrationMethod()
        r.SetMetricAsMattesMutualInformation(numberOfHistogramBins=self.bins)
        if self.sampling < 1.0:
            r.SetMetricSamplingStrategy(r.RANDOM)
            r.SetMetricSamplingPercentage(self.sampling, SAMPLING_SEED)
        else:
            r.SetMetricSamplingStrategy(r.NONE)
        if self.mask is not None:
            r.SetMetricFixedMask(self.mask)
        r.SetInterpolator(sitk.sitkLinear)
        # gradients from the interpolator at the samples: no full gradient image per run
        r.SetMetricUseFixedImageGradientFilter(False)
        r.SetMetricUseMovingImageGradientFilter(False)
        r.SetShrinkFactorsPerLevel([1])
        r.SetSmoothingSigmasPerLevel([0.0])
        return r

    def evaluate(self, transform: sitk.Transform) -> float:
        """MI of *transform* (lower is better); +inf when too few samples overlap."""
        r = self.method()
        r.SetInitialTransform(transform, inPlace=False)
        try:
            value = r.MetricEvaluate(self.fixed, self.moving)
        except RuntimeError:
            return math.inf
        return float(value) if math.isfinite(value) else math.inf


def _mask_in_moving_view(fixed: sitk.Image, mask: sitk.Image, moving: sitk.Image,
                         transform: sitk.Transform) -> sitk.Image:
    """Restrict *mask* to fixed voxels that *transform* maps inside the moving field of view.

    A partial slab (MRA) then spends every metric sample where both images have data.
    """
    ones = sitk.Image(moving.GetSize(), sitk.sitkUInt8)
    ones.CopyInformation(moving)
    ones = ones + 1
    inside = sitk.Resample(ones, fixed, transform, sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
    out = sitk.And(mask, inside)
    if sitk.GetArrayViewFromImage(out).sum() < 500:   # barely any overlap: keep the head mask
        return mask
    return out


def _starts(fixed, moving) -> List[Tuple[str, sitk.Euler3DTransform]]:
    """Identity (scanner coordinates), centred on geometry and on moments."""
    centre = fixed.TransformContinuousIndexToPhysicalPoint(
        [(s - 1) / 2.0 for s in fixed.GetSize()])
    ident = sitk.Euler3DTransform()
    ident.SetCenter(centre)
    starts = [("identity", ident)]
    for name, mode in (("geometry", sitk.CenteredTransformInitializerFilter.GEOMETRY),
                       ("moments", sitk.CenteredTransformInitializerFilter.MOMENTS)):
        try:
            t = sitk.CenteredTransformInitializer(fixed, moving, sitk.Euler3DTransform(), mode)
            starts.append((name, sitk.Euler3DTransform(t)))
        except RuntimeError:
            pass
    return starts


def _with_rotation(start: sitk.Euler3DTransform, angles_rad: Sequence[float]) -> sitk.Euler3DTransform:
    t = sitk.Euler3DTransform(start)
    p = list(t.GetParameters())
    p[0:3] = [p[0] + angles_rad[0], p[1] + angles_rad[1], p[2] + angles_rad[2]]
    t.SetParameters(p)
    return t


def _as_euler(transform: sitk.Transform) -> sitk.Euler3DTransform:
    """The Euler3D transform inside what ImageRegistrationMethod.Execute returns."""
    if transform.GetName() == "CompositeTransform":
        composite = sitk.CompositeTransform(transform)
        transform = composite.GetNthTransform(composite.GetNumberOfTransforms() - 1)
    return sitk.Euler3DTransform(transform)


def _rotation_grid_search(problem: "_Problem", start: sitk.Euler3DTransform) -> List[Tuple[float, tuple]]:
    """Metric at every rotation of :data:`ROTATION_GRID_DEG` about each axis around *start*.

    One exhaustive-optimizer run (translations held); returns [(metric, angles_deg)].
    """
    steps = ROTATION_GRID_DEG
    step_deg = steps[1] - steps[0]
    n = (len(steps) - 1) // 2
    r = problem.method()
    r.SetInitialTransform(sitk.Euler3DTransform(start), inPlace=False)
    r.SetOptimizerAsExhaustive([n, n, n, 0, 0, 0], math.radians(step_deg))
    r.SetOptimizerScales([1.0] * 6)
    p0 = np.array(start.GetParameters()[:3])
    values = []
    r.AddCommand(sitk.sitkIterationEvent, lambda: values.append(
        (float(r.GetMetricValue()),
         tuple(np.round(np.degrees(np.array(r.GetOptimizerPosition()[:3]) - p0), 6)))))
    try:
        r.Execute(problem.fixed, problem.moving)
    except RuntimeError:
        pass   # a rotation that leaves too few samples in the moving view ends the sweep
    return [v for v in values if math.isfinite(v[0])]


def _optimise_level(problem: _Problem, transform: sitk.Euler3DTransform, optimizer: str,
                    level_mm: float, progress: Optional[Progress],
                    max_iterations: int = 200) -> Tuple[sitk.Euler3DTransform, int, float]:
    """One pyramid level of local search; returns (transform, iterations, metric)."""
    r = problem.method()
    r.SetInitialTransform(sitk.Euler3DTransform(transform), inPlace=False)
    step_mm = max(level_mm, 1.0)
    if optimizer == "gradient":
        # learning rate in mm of the largest point shift, thanks to physical-shift scales
        r.SetOptimizerAsRegularStepGradientDescent(
            learningRate=step_mm, minStep=MIN_STEP_FRACTION * step_mm, numberOfIterations=max_iterations,
            relaxationFactor=0.6, gradientMagnitudeTolerance=1e-8,
            estimateLearningRate=r.Never, maximumStepSizeInPhysicalUnits=step_mm)
        r.SetOptimizerScalesFromPhysicalShift()
    elif optimizer == "oneplusone-stock":
        # ITK's defaults with physical-shift scales: kept for benchmarks/registration.py only,
        # to show why the scales above are needed
        r.SetOptimizerAsOnePlusOneEvolutionary(numberOfIterations=ONEPLUSONE_ITERATIONS, seed=SAMPLING_SEED)
        r.SetOptimizerScalesFromPhysicalShift()
    elif optimizer == "oneplusone":
        # ITK divides the search radius by the scales; the physical-shift scales are squared
        # shifts (1e4 for a rotation of a head), which shrinks rotation steps to 0.006 degree
        # and stalls the search. sqrt of them = mm of largest shift per unit parameter, so
        # that the radius is the same mm for rotations and translations.
        scales = _physical_shift_scales(problem.fixed, transform)
        r.SetOptimizerAsOnePlusOneEvolutionary(
            numberOfIterations=ONEPLUSONE_ITERATIONS, epsilon=0.01 * step_mm, initialRadius=step_mm / 2.0,
            growthFactor=1.5, shrinkFactor=-1.0, seed=SAMPLING_SEED)
        r.SetOptimizerScales(scales.tolist())
    else:
        raise InputError(f"optimizer {optimizer!r}: choose one of {', '.join(OPTIMIZERS)}")
    if progress is not None:
        r.AddCommand(sitk.sitkIterationEvent, lambda: progress.cancelled and r.StopRegistration())
    out = _as_euler(r.Execute(problem.fixed, problem.moving))
    return out, int(r.GetOptimizerIteration()), float(r.GetMetricValue())


def register_rigid(fixed: sitk.Image, moving: sitk.Image, *, optimizer: str = "auto",
                   fixed_mask: Optional[sitk.Image] = None, moving_is_label: bool = False,
                   progress: Optional[Progress] = None) -> RegistrationResult:
    """Rigidly register *moving* to *fixed* by Mattes mutual information.

    Parameters
    ----------
    fixed : the reference volume (usually the T1); any grid, spacing_mm, direction.
    moving : the volume to align (T2, MRA, MRV, PD, FLAIR; any grid, may be a partial slab).
    optimizer : "gradient" (regular-step gradient descent), "oneplusone" (the paper's
        one-plus-one evolutionary optimizer, with scales made physical, see the source) or
        "auto" (= :data:`AUTO_OPTIMIZER`, the one measured best).
    fixed_mask : optional 0/1 image on the fixed grid where the metric samples; default the
        Otsu foreground of *fixed* dilated by 3 mm, restricted to the moving field of view.
    moving_is_label : the moving image is a label map: the result then resamples it with
        nearest neighbour (:meth:`RegistrationResult.resample`); the metric is unchanged.
    progress : Progress reporter; cancellation raises Cancelled.

    Returns
    -------
    RegistrationResult whose ``transform`` maps fixed points to moving points (mm, LPS).

    Raises
    ------
    InputError : a 2D or constant image, or fields of view that do not overlap at all.

    Notes
    -----
    A result whose MI is worse than that of the identity is *reported*, not refused: a
    :class:`RegistrationWarning` is issued and ``better_than_identity`` is False in the
    quality record, so a pipeline can stop or ask the user (the images may be unrelated).
    """
    t0 = time.perf_counter()
    progress = progress or silent()
    if optimizer not in OPTIMIZERS + ("oneplusone-stock",):
        raise InputError(f"optimizer {optimizer!r}: choose one of {', '.join(OPTIMIZERS)}")
    used = AUTO_OPTIMIZER if optimizer == "auto" else optimizer
    fixed = validate_image(fixed, "fixed image")
    moving = validate_image(moving, "moving image")
    if not fields_of_view_overlap(fixed, moving):
        raise InputError("fixed and moving images do not overlap at all in physical space "
                         "(check their origins and orientation)")
    progress(0.02, "building the pyramid")
    # finest level first, each coarser one from the previous (cheap: smaller images)
    fixed_levels, moving_levels = [], []
    f_prev, m_prev, sigma_prev = fixed, moving, 0.0
    for sp_mm, sigma_mm in reversed(PYRAMID_MM):
        extra = math.sqrt(max(sigma_mm ** 2 - sigma_prev ** 2, 0.0))
        f_prev = _resample_level(f_prev, sp_mm, extra)
        m_prev = _resample_level(m_prev, sp_mm, extra)
        fixed_levels.insert(0, f_prev)
        moving_levels.insert(0, m_prev)
        sigma_prev = sigma_mm
    if fixed_mask is not None:
        mask = sitk.Cast(fixed_mask > 0, sitk.sitkUInt8)
        if mask.GetSize() != fixed.GetSize():
            raise InputError("fixed_mask: not on the fixed image grid")
    else:
        mask = head_mask(fixed_levels[1])   # on the 2 mm level: same head, 8x cheaper
    sparse = zero_background_fraction(moving) > SPARSE_ZERO_FRACTION
    if sparse and fixed_mask is None:
        # TOF with its background zeroed: only vessels carry signal. Sample the fixed image
        # around them (moving non-zero voxels, dilated 4 mm, in scanner coordinates).
        nonzero = sitk.Cast(sitk.BinaryDilate(sitk.Cast(moving > 0, sitk.sitkUInt8), [1, 1, 1]), sitk.sitkUInt8)
        near = sitk.Resample(nonzero, fixed_levels[1], sitk.Transform(), sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
        near = sitk.BinaryDilate(near, [2, 2, 2])
        if sitk.GetArrayViewFromImage(near).sum() >= 500:
            mask = sitk.Cast(near, sitk.sitkUInt8)
    if not sitk.GetArrayViewFromImage(mask).any():
        raise InputError("fixed_mask: empty; the metric has nowhere to sample")
    levels = []
    for (sp_mm, _), frac, f, m in zip(PYRAMID_MM, SAMPLING_PER_LEVEL, fixed_levels, moving_levels):
        mk = sitk.Resample(mask, f, sitk.Transform(), sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
        levels.append((sp_mm, f, m, mk, frac))

    # --- starts and coarse rotation grid on the coarsest level
    coarse_f, coarse_m, coarse_mask = levels[0][1], levels[0][2], levels[0][3]
    if sparse:
        # the centre of a vessel tree says nothing of the head's, and a +-20 degree search
        # on a few vessels finds spurious maxima: start from the scanner coordinates
        starts = _starts(coarse_f, coarse_m)[:1]
    else:
        starts = _starts(coarse_f, coarse_m)   # centres of mass on 4 mm images: same, faster
    coarse = _Problem(coarse_f, coarse_m, coarse_mask, 1.0)
    start_scores = [(coarse.evaluate(t), name, t) for name, t in starts]
    start_scores.sort(key=lambda s: s[0])
    if not math.isfinite(start_scores[0][0]):
        raise InputError("fixed and moving images share too few voxels to compare "
                         "(no usable overlap of their fields of view)")
    progress(0.08, f"start: {start_scores[0][1]}")
    iterations = 0
    level_records = []

    def refine(t: sitk.Euler3DTransform) -> Tuple[float, sitk.Euler3DTransform]:
        nonlocal iterations
        cm = _mask_in_moving_view(coarse_f, coarse_mask, coarse_m, t)
        t1, it, _ = _optimise_level(_Problem(coarse_f, coarse_m, cm, levels[0][4]), t, used,
                                    levels[0][0], progress, max_iterations=100)
        iterations += it
        return coarse.evaluate(t1), t1

    # (1) local search from every start: translations (and small rotations) settle first,
    # so that (2) a grid of rotations around the best is scored with the head in place
    refined = []
    for k, (s_value, s_name, s_t) in enumerate(start_scores):
        if math.isfinite(s_value):
            score, t1 = refine(s_t)
            refined.append((score, s_name, (0.0, 0.0, 0.0), t1))
        progress(0.08 + 0.1 * (k + 1) / len(start_scores), f"start {s_name} refined")
    refined.sort(key=lambda c: c[0])
    if not sparse:
        b_score, b_name, _, b_t = refined[0]
        cm = _mask_in_moving_view(coarse_f, coarse_mask, coarse_m, b_t)
        grid = _rotation_grid_search(_Problem(coarse_f, coarse_m, cm, GRID_SAMPLING), b_t)
        grid = sorted(g for g in grid if any(abs(a) > 0 for a in g[1]))
        progress(0.25, "coarse rotation search")
        for value, angles in grid[:REFINED_CANDIDATES]:
            score, t1 = refine(_with_rotation(b_t, np.radians(angles)))
            refined.append((score, b_name, angles, t1))
        refined.sort(key=lambda c: c[0])
    best = refined[0]
    progress(0.4, "coarse level done")
    transform = best[3]
    start_name = f"{best[1]}+rot{tuple(round(a) for a in best[2])}"
    initial_transform = [t for name, t in starts if name == best[1]][0]
    level_records.append({"spacing_mm": [round(x, 3) for x in coarse_f.GetSpacing()],
                          "metric": float(best[0])})

    # --- finer levels
    for k, (sp_mm, f, m, mk, frac) in enumerate(levels[1:], start=1):
        mk = _mask_in_moving_view(f, mk, m, transform)
        transform, it, value = _optimise_level(_Problem(f, m, mk, frac), transform, used,
                                               sp_mm, progress)
        iterations += it
        level_records.append({"spacing_mm": [round(x, 3) for x in f.GetSpacing()],
                              "metric": value, "iterations": it})
        progress(0.4 + 0.55 * k / (len(levels) - 1), f"level {sp_mm} mm done")

    # --- quality: identity, start and result on the same samples (restricted to
    # the moving view under the result so that all three see the same fixed voxels)
    # (on the 2 mm level: MetricEvaluate visits every masked voxel, 8x cheaper there)
    _, qf, qm, qmask, _ = levels[1]
    q = _Problem(qf, qm, _mask_in_moving_view(qf, qmask, qm, transform), 1.0)
    ident = sitk.Euler3DTransform()
    ident.SetCenter(transform.GetCenter())
    result = RegistrationResult(
        transform=transform, metric_final=q.evaluate(transform), metric_identity=q.evaluate(ident),
        metric_initial=q.evaluate(initial_transform), optimizer=used, iterations=iterations,
        seconds=time.perf_counter() - t0, start=start_name, levels=level_records,
        moving_is_label=moving_is_label)
    if not result.better_than_identity:
        warnings.warn(f"registration result (MI {result.metric_final:.4f}) is worse than the "
                      f"identity (MI {result.metric_identity:.4f}): the images may not show the same "
                      "head; check the overlay", RegistrationWarning, stacklevel=2)
    progress(1.0, f"MI {result.metric_final:.4f} (identity {result.metric_identity:.4f}), "
                  f"rotation {np.round(result.rotation_deg, 2).tolist()} deg, "
                  f"translation {np.round(result.translation_mm, 2).tolist()} mm")
    return result


def resample_to(reference: sitk.Image, moving: sitk.Image, transform: sitk.Transform,
                is_label: bool = False, outside: float = 0.0) -> sitk.Image:
    """*moving* resampled onto the grid of *reference* through *transform* (fixed->moving).

    Linear interpolation for intensities, nearest neighbour for label maps; *outside* (0)
    outside the moving field of view; the moving pixel type is kept.
    """
    interp = sitk.sitkNearestNeighbor if is_label else sitk.sitkLinear
    return sitk.Resample(moving, reference, transform, interp, float(outside), moving.GetPixelID())


def write_transform(transform: sitk.Transform, path, quality: Optional[dict] = None) -> Path:
    """Write *transform* as an ITK .tfm (atomically) and *quality* as JSON beside it.

    Returns the .tfm path; the record is ``<path without suffix>.json``.
    """
    path = Path(path)
    with atomic_path(path) as tmp:
        sitk.WriteTransform(transform, str(tmp))
    if quality is not None:
        write_text(quality_path(path), json.dumps(quality, indent=2) + "\n")
    return path


def quality_path(transform_path) -> Path:
    """Where the quality record of a .tfm is stored: same name, .json."""
    p = Path(transform_path)
    return p.with_name(p.name[: -len(p.suffix)] + ".json" if p.suffix else p.name + ".json")


def register_files(fixed, moving, out_transform, out_volume=None, optimizer: str = "auto",
                   progress: Optional[Progress] = None) -> dict:
    """The ``brainmesh register`` command: read, register, write .tfm (+ .json, + volume).

    Parameters
    ----------
    fixed, moving : image paths (anything :func:`~BrainMeshLib.io.imageio.read_image` reads).
    out_transform : output .tfm path (fixed->moving, ITK convention).
    out_volume : optional output path of the moving image resampled onto the fixed grid.
    optimizer : see :func:`register_rigid`.

    A moving CT (values below :data:`~BrainMeshLib.io.headgate.CT_AIR_BELOW_HU`: Hounsfield
    units) is registered through :data:`CT_WINDOW_HU` (the volume written keeps its HU, with
    -1024 outside the CT's field of view).

    Returns
    -------
    dict with "transform", "quality" (paths), optionally "volume", and "result".
    """
    progress = progress or silent()
    out_transform = Path(out_transform)
    if out_transform.suffix.lower() not in (".tfm", ".txt", ".h5", ".hdf5", ".mat"):
        raise InputError(f"--out-transform {out_transform}: give an ITK transform file name (.tfm)")
    inputs = {Path(p).resolve() for p in (fixed, moving)}
    for out in [out_transform, quality_path(out_transform)] + ([Path(out_volume)] if out_volume else []):
        if out.resolve() in inputs:
            raise InputError(f"{out}: is an input; choose another output name")
    fixed_img = read_image(fixed, "--fixed")
    moving_raw = read_image(moving, "--moving", pixel_type=None)
    moving_img = validate_image(moving_raw, f"--moving: {moving}")
    is_ct = float(np.min(sitk.GetArrayViewFromImage(moving_img))) <= CT_AIR_BELOW_HU
    if is_ct:
        moving_img = sitk.Clamp(moving_img, sitk.sitkFloat32, *CT_WINDOW_HU)
    result = register_rigid(fixed_img, moving_img, optimizer=optimizer,
                            progress=progress.sub("register", 0.0, 0.95))
    quality = result.quality()
    quality.update({"fixed": str(fixed), "moving": str(moving)})
    outputs = {"result": result}
    if out_volume:
        vol = resample_to(fixed_img, moving_raw, result.transform, outside=-1024.0 if is_ct else 0.0)
        outputs["volume"] = write_image(vol, out_volume)
    outputs["transform"] = write_transform(result.transform, out_transform, quality)
    outputs["quality"] = quality_path(out_transform)
    progress(1.0, f"wrote {out_transform}")
    return outputs


# ---------------------------------------------------------------- a picture a person checks

def _normalised(a: np.ndarray, mask: Optional[np.ndarray] = None) -> np.ndarray:
    vals = a[mask] if mask is not None and mask.any() else a[a > a.min()] if (a > a.min()).any() else a
    lo, hi = np.percentile(vals, [1, 99.5]) if vals.size else (0.0, 1.0)
    return np.clip((a - lo) / max(hi - lo, 1e-6), 0, 1)


def overlay_planes(fixed: sitk.Image, moving_on_fixed: sitk.Image, squares_mm: float = 16.0) -> np.ndarray:
    """An RGB picture (uint8, H x W x 3) to judge an alignment by eye.

    Top row: checkerboard of fixed and moving (squares of *squares_mm*); bottom row: fusion
    (fixed green, moving magenta: aligned structures turn grey, misaligned edges colour),
    for the axial, coronal and sagittal planes through the centre, on a 1 mm display grid.
    A sparse moving image (a TOF angiogram, mostly zero) is shown instead as its 9 mm slab
    maximum in red over the fixed image, on planes through the vessels.
    """
    if moving_on_fixed.GetSize() != fixed.GetSize():
        raise InputError("overlay: the moving image must be resampled onto the fixed grid first")
    # display grid: 1 mm, axes aligned with the fixed image (LPS after direction cosines)
    spacing = [1.0, 1.0, 1.0]
    size = [int(round(n * s)) for n, s in zip(fixed.GetSize(), fixed.GetSpacing())]
    ref = sitk.Image(size, sitk.sitkFloat32)
    ref.SetSpacing(spacing)
    ref.SetOrigin(fixed.GetOrigin())
    ref.SetDirection(fixed.GetDirection())
    f = sitk.GetArrayFromImage(sitk.Resample(sitk.Cast(fixed, sitk.sitkFloat32), ref))
    m = sitk.GetArrayFromImage(sitk.Resample(sitk.Cast(moving_on_fixed, sitk.sitkFloat32), ref))
    sparse = np.count_nonzero(m > m.min()) < 0.2 * m.size
    f, m = _normalised(f), _normalised(m)
    if sparse:
        # a vessel image: planes through its content, moving as a 9 mm slab maximum in red
        w = m ** 2
        cz, cy, cx = (int(round((w.sum(axis=tuple(j for j in range(3) if j != i)) * np.arange(n)).sum()
                                / max(w.sum(), 1e-9))) for i, n in enumerate(m.shape))
        slab = 4
        mz = m[max(cz - slab, 0):cz + slab + 1].max(0)
        my = m[:, max(cy - slab, 0):cy + slab + 1, :].max(1)
        mx = m[:, :, max(cx - slab, 0):cx + slab + 1].max(2)
        planes = [(f[cz], mz), (f[:, cy, :][::-1], my[::-1]), (f[:, :, cx][::-1], mx[::-1])]
    else:
        cz, cy, cx = (n // 2 for n in f.shape)
        planes = [(f[cz], m[cz]), (f[:, cy, :][::-1], m[:, cy, :][::-1]), (f[:, :, cx][::-1], m[:, :, cx][::-1])]
    h = max(p[0].shape[0] for p in planes)
    tops, bottoms = [], []
    for a, b in planes:
        yy, xx = np.mgrid[0:a.shape[0], 0:a.shape[1]]
        board = ((yy // squares_mm + xx // squares_mm) % 2).astype(bool)
        check = np.where(board, a, b)
        top = np.stack([check] * 3, -1)
        if sparse:
            bottom = np.stack([np.maximum(0.7 * a, b), 0.7 * a * (1 - b), 0.7 * a * (1 - b)], -1)
        else:
            bottom = np.stack([b, a, b], -1)
        pad = ((0, h - a.shape[0]), (0, 4), (0, 0))
        tops.append(np.pad(top, pad))
        bottoms.append(np.pad(bottom, pad))
    picture = np.concatenate([np.concatenate(tops, 1), np.zeros((4, sum(t.shape[1] for t in tops), 3)),
                              np.concatenate(bottoms, 1)], 0)
    return (255 * picture).astype(np.uint8)


def write_overlay(fixed: sitk.Image, moving_on_fixed: sitk.Image, path) -> Path:
    """Write :func:`overlay_planes` as a PNG (atomically); return its path."""
    rgb = overlay_planes(fixed, moving_on_fixed)
    img = sitk.GetImageFromArray(rgb, isVector=True)
    with atomic_path(path) as tmp:
        sitk.WriteImage(img, str(tmp))
    return Path(path)
