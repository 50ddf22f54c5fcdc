"""Compartment segmentation: one label map of the head (scalp, skull, CSF, grey and white
matter, lateral, third and fourth ventricles) on the T1 grid, with no overlaps.

The stages run in the order of Hsu et al. (2015): bias correction (:mod:`.bias`), brain
extraction (:mod:`.brain`), CSF from T2 by four-level Otsu (:mod:`.csf`), the cranial
cavity (brain and its CSF), grey/white/CSF tissue mixture (:mod:`.tissues`), sulcal
separation (:mod:`.separation`), ventricle naming (:mod:`.csf`) and skull and scalp by
morphology (:mod:`.skull_scalp`, Dogdas et al. 2005). Each compartment is built as a mask
nested in the previous ones (head ⊃ outer skull ⊃ cavity ⊃ parenchyma), so the masks are
disjoint by construction; :func:`merge_disjoint` checks it before writing one label map.

References
----------
Hsu CY et al. Medical image processing for fully integrated subject specific whole brain
mesh generation. Technologies 3(2):126, 2015. doi:10.3390/technologies3020126
Dogdas B, Shattuck DW, Leahy RM. Hum Brain Mapp 26(4):273, 2005. doi:10.1002/hbm.20159
"""

import math
import numbers
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Callable, Dict, Mapping, Optional

import numpy as np
import SimpleITK as sitk
from scipy import ndimage as ndi

from BrainMeshLib.core import labels as L
from BrainMeshLib.segmentation.bias import bias_from_tissues, correct_bias, denoise_nonlocal, denoise_nonlocal_joint, noise_sigma
from BrainMeshLib.segmentation.brain import close_mm, dilate_mm, erode_mm, extract_brain, is_brain_extracted, largest_component
from BrainMeshLib.segmentation.csf import csf_from_t2, resolve_ventricle_lining
from BrainMeshLib.segmentation.ventricles import fit_atlas, name_ventricles
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.headgate import check_grid, check_head, check_hounsfield
from BrainMeshLib.io.imageio import validate_image
from BrainMeshLib.core.masks import bounding_box
from BrainMeshLib.core.parallel import Background
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.segmentation.sulcal_seam import sulcal_seam
from BrainMeshLib.segmentation.skull_scalp import bone_on_grid, head_mask, outer_skull, skull_from_ct, skull_from_t1
from BrainMeshLib.segmentation.tissues import CSF_CLASS, GM_CLASS, WM_CLASS, classify_tissues, refine_grey_white
from BrainMeshLib.registration.rigid import register_rigid
from BrainMeshLib.segmentation.learned_brain import learned_brain_available, learned_brain_mask, learned_brain_reason

#: the choices of each option that takes a name, and the message refusing another one
_CHOICES = {
    "t2_interpolation": (("bspline", "linear"), "T2 interpolation {!r}: use 'bspline' or 'linear'"),
    "brain_extraction": (("auto", "learned", "classical"), "brain_extraction: {!r}; choose auto, learned or classical"),
    "csf_source": (("t1_mixture", "t2_otsu"), "csf_source: {!r}; choose t1_mixture or t2_otsu"),
    "atlas": (("auto", "atlas", "none"), "atlas option {!r}: use 'auto', 'atlas' or 'none'"),
}
#: closed range (low, high) of each numeric option; None: unbounded
_RANGES = {
    "mrf_beta": (0.0, None), "tissue_bias_spline_mm": (0.0, None), "denoise_iterations": (0, None),
    "tissue_bias_iterations": (0, None), "nonlocal_below_cnr": (0.0, None), "learned_margin_mm": (0.0, None),
    "learned_core_mm": (0.0, None), "brain_erosion_mm": (0.0, None), "max_brain_ml": (0.0, None),
    "skull_thickness_mm": (0.0, None), "min_skull_mm": (0.0, None), "min_scalp_mm": (0.0, None),
    "ventricle_lining": (0, None), "csf_histogram_margin_mm": (0.0, None), "seam_min_csf_posterior": (0.0, 1.0),
    "t1_cavity_edge_min_cnr": (0.0, None), "ct_bone_hu": (0.0, 3000.0), "ct_min_bone_ml": (0.0, None),
}


@dataclass(frozen=True)
class CompartmentOptions:
    """Options of :func:`segment_compartments`; checked when made (InputError names the bad one).

    Change some with ``dataclasses.replace(CompartmentOptions(), atlas="none")``; from a dict of
    user input (JSON, a benchmark's variants) with :meth:`from_mapping`, which refuses unknown names.
    The field order is the order of ``CompartmentResult.options``.
    """
    mrf_beta: float = 0.35              # Potts weight of the tissue mixture (dimensionless)
    check_bias_correction: bool = True  # keep N4 only if it sharpens grey/white (see source)
    tissue_bias_spline_mm: float = 100.0  # the tissue mixture's T1: one-level N4 of this control spacing, mm (0: the cavity's N4)
    t2_interpolation: str = "bspline"   # T2 onto the T1 grid: "bspline" (cubic) or "linear"
    refine_bias_in_cavity: bool = False  # second N4 pass in the cavity: flattens GM/WM contrast on the phantom
    denoise_iterations: int = 3         # curvature-flow iterations on the T1 before the mixture
    pv_majority: bool = True            # partial-volume voxels go to the tissue filling most of them
    use_t2_channel: bool = False        # T2 as a second channel of the whole tissue mixture
    grey_white_t2: bool = True          # with a T2: grey and white split again on T1 and T2 together
    tissue_bias_iterations: int = 2     # residual bias removed with the tissue classes as model, then reclassified
    nonlocal_below_cnr: float = 3.5     # non-local means (T1 with T2) when grey/white contrast / noise is below this (0: never)
    brain_extraction: str = "auto"      # "learned" (deepbet's networks, segmentation/learned_brain.py), "classical" (segmentation/brain.py), "auto": learned when installed
    learned_margin_mm: float = 3.0      # the classical brain is kept within this of the learned mask, mm ...
    learned_core_mm: float = 3.0        # ... and holds the learned mask eroded by this, mm (cerebellum, brainstem)
    brain_erosion_mm: float = 3.5       # erosion that cuts the brain from the scalp, mm (brain.py)
    max_brain_ml: float = 1800.0        # a larger extracted brain (mL) means scalp was included
    skull_thickness_mm: float = 7.0     # T1-only cavity: the outer table surface eroded by this, mm
    min_skull_mm: float = 2.0           # the skull is at least this thick everywhere, mm
    min_scalp_mm: float = 2.0           # and at least this much scalp covers it, mm
    separate_sulci: bool = True         # keep a CSF layer between touching sulcal banks
    ventricle_lining: int = 1           # passes giving the grey lining partial volume draws around the ventricles back to CSF / white (0: off)
    csf_histogram_margin_mm: float = 2.0  # T2 Otsu classes computed in the brain dilated by this, mm
    seam_min_csf_posterior: float = 0.1  # a sulcal seam is cut only where P(CSF) reaches this (0-1)
    csf_source: str = "t1_mixture"      # CSF inside the cavity: "t1_mixture" or "t2_otsu" (the paper)
    t1_cavity_edge: bool = True         # with a T2: the cavity's edge redrawn at the CSF/bone midpoint of the T1
    t1_cavity_edge_min_cnr: float = 7.0  # ... where the T1's CSF/bone contrast is at least this many noise deviations
    atlas: str = "auto"                 # ventricles named from a registered template ("auto", "atlas") or by geometry alone ("none")
    ct_bone_hu: float = 250.0           # with a CT: bone is at least this many Hounsfield units
    ct_min_bone_ml: float = 50.0        # ... and a head CT holds at least this much of it on the T1's grid, mL

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type is bool and not isinstance(value, (bool, np.bool_)):
                raise InputError(f"compartment option {f.name}: {value!r} is not true or false")
            if f.type in (int, float):
                whole = f.type is int
                if (isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral if whole else numbers.Real)
                        or not math.isfinite(value)):
                    raise InputError(f"compartment option {f.name}: {value!r} is not a{' whole' if whole else ' finite'} number")
                low, high = _RANGES.get(f.name, (None, None))
                if (low is not None and value < low) or (high is not None and value > high):
                    bounds = f"at least {low:g}" if high is None else f"between {low:g} and {high:g}"
                    raise InputError(f"compartment option {f.name}: {value!r} must be {bounds}")
            if f.name in _CHOICES and value not in _CHOICES[f.name][0]:
                raise InputError(_CHOICES[f.name][1].format(value))

    @classmethod
    def from_mapping(cls, options: Mapping[str, Any]) -> "CompartmentOptions":
        """Options from a name -> value mapping (the others at their defaults); InputError for an unknown name."""
        unknown = set(options) - {f.name for f in fields(cls)}
        if unknown:
            raise InputError(f"unknown compartment options: {', '.join(sorted(unknown))}")
        return cls(**options)


@dataclass
class CompartmentResult:
    """labels: uint8 image on the T1 grid (docs/DESIGN.md values 0..8).

    masks: name -> boolean (z, y, x) array of each compartment before merging (disjoint).
    t1_corrected: bias-corrected, denoised T1; t2_on_t1: T2 resampled onto the T1 grid
    (bias-corrected) or None; head, intracranial, brain: uint8 masks on the T1 grid;
    brain_extracted: the input T1 was already skull-stripped (no scalp or skull made);
    tissue_means: T1 means of CSF, GM, WM from the mixture; options: the options used;
    quality: what a reviewer checks first (the head gate's measures, which brain extraction
    and which ventricle naming ran, the atlas registration's figures), JSON-serialisable.
    """
    labels: sitk.Image
    masks: Dict[str, np.ndarray]
    t1_corrected: sitk.Image
    t2_on_t1: Optional[sitk.Image]
    head: sitk.Image
    intracranial: sitk.Image
    brain: sitk.Image
    brain_extracted: bool
    tissue_means: np.ndarray
    options: dict = field(default_factory=dict)
    quality: dict = field(default_factory=dict)


def _image(array: np.ndarray, reference: sitk.Image) -> sitk.Image:
    img = sitk.GetImageFromArray(array.astype(np.uint8))
    img.CopyInformation(reference)
    return img


def same_grid(a: sitk.Image, b: sitk.Image, tol: float = 1e-4) -> bool:
    """True when two images share size, origin, spacing and direction."""
    return (a.GetSize() == b.GetSize()
            and np.allclose(a.GetOrigin(), b.GetOrigin(), atol=tol * 100)
            and np.allclose(a.GetSpacing(), b.GetSpacing(), atol=tol)
            and np.allclose(a.GetDirection(), b.GetDirection(), atol=tol))


def t2_onto_t1(t1: sitk.Image, t2: sitk.Image, t2_to_t1: Optional[sitk.Transform] = None,
               progress: Optional[Progress] = None, interpolation: str = "bspline") -> sitk.Image:
    """Resample *t2* onto the T1 grid.

    *t2_to_t1* is the rigid transform in ITK's resampling convention that maps T1 physical
    points to T2 physical points (what ``brainmesh register --fixed T1 --moving T2`` writes,
    and what the phantom's truth/transforms.json holds for "T2"). Without it, a T2 on the T1
    grid is used as is, and a T2 on another grid is registered rigidly to the T1 first
    (:func:`BrainMeshLib.registration.rigid.register_rigid`).

    *interpolation* "bspline" (cubic B-spline, the default) or "linear". A T2 is often
    acquired on thicker slices than the T1 (the phantom: 1.5 x 1.5 x 2.25 mm against 1.5 mm);
    linear interpolation blurs it a second time, and thin white-matter blades then look grey
    (noise-free phantom, T2 alone at the grey/white midpoint: WM Dice 0.928 linear, 0.941 cubic).
    """
    interp = {"bspline": sitk.sitkBSpline, "linear": sitk.sitkLinear}.get(interpolation)
    if interp is None:
        raise InputError(f"T2 interpolation {interpolation!r}: use 'bspline' or 'linear'")
    if t2_to_t1 is None:
        if same_grid(t1, t2):
            return sitk.Cast(t2, sitk.sitkFloat32)
        t2_to_t1 = register_rigid(t1, t2, progress=progress).transform
    return sitk.Resample(sitk.Cast(t2, sitk.sitkFloat32), t1, t2_to_t1, interp, 0.0, sitk.sitkFloat32)


def every_other_voxel(mask: np.ndarray) -> np.ndarray:
    """*mask* kept on every second voxel along each axis (an eighth of it, on a regular
    lattice). A mixture without a spatial prior (``mrf_beta=0``) treats voxels as independent
    samples, so its class means and deviations are the same on this subsample up to sampling
    error (~0.1 % with the 10^5 voxels of a brain), at an eighth of the cost."""
    out = np.zeros(mask.shape, bool)
    out[::2, ::2, ::2] = mask[::2, ::2, ::2]
    return out


def _quick_mixture(image: sitk.Image, mask: np.ndarray):
    """3-class T1 mixture without spatial prior on :func:`every_other_voxel` of *mask*."""
    sub = every_other_voxel(mask)
    if np.count_nonzero(sub) < 1000:
        sub = mask
    m = sitk.GetImageFromArray(sub.astype(np.uint8))
    m.CopyInformation(image)
    return classify_tissues(image, m, mrf_beta=0.0, iterations=6, pv_majority=False)


def grey_white_separation(image: sitk.Image, mask: np.ndarray) -> float:
    """Fisher ratio (mu_WM - mu_GM) / sqrt(s_GM^2 + s_WM^2) of a quick 3-class T1 mixture in
    *mask*: how well grey and white matter separate on *image*."""
    r = _quick_mixture(image, np.asarray(mask, bool))
    return float((r.means[2, 0] - r.means[1, 0]) / np.sqrt(r.stds[1, 0] ** 2 + r.stds[2, 0] ** 2 + 1e-12))


def grey_white_cnr(image: sitk.Image, mask: sitk.Image, sigma: Optional[float] = None) -> float:
    """Grey/white contrast-to-noise ratio (mu_WM - mu_GM) / sigma_noise of *image* in *mask*:
    class means of a quick 3-class T1 mixture; *sigma* the noise deviation in image units
    (default :func:`BrainMeshLib.segmentation.bias.noise_sigma` in *mask*)."""
    if sigma is None:
        sigma = noise_sigma(image, mask)
    r = _quick_mixture(image, sitk.GetArrayViewFromImage(mask) > 0)
    return float((r.means[2, 0] - r.means[1, 0]) / sigma) if sigma > 0 else float("inf")


def sharper_tissue_contrast(corrected: sitk.Image, make_plain: Callable[[sitk.Image], sitk.Image],
                            source: sitk.Image, head: np.ndarray, spacing_mm, margin: float = 1.05,
                            box_margin: int = 8) -> sitk.Image:
    """The bias-corrected image, unless correction did not sharpen the tissue classes.

    A B-spline field can fit a smooth tissue layout (white core, grey rim) or the blur of a
    template as if it were bias, and then flattens the grey/white contrast. The correction is
    kept unless the uncorrected (denoised) image separates grey from white better by more
    than *margin* (Fisher ratio measured 15 mm inside the head, away from the scalp).
    *make_plain* makes that uncorrected image from *source* (the uncorrected T1) or any box
    of it: it is made on the core's box (grown by *box_margin* voxels, beyond the reach of a
    few curvature-flow iterations) for the comparison, and on the whole grid only when it wins.
    """
    core = erode_mm(head, 15.0, spacing_mm)
    if core.sum() < 1000:
        return corrected
    box, _ = bounding_box(core, box_margin)
    xyz = box[::-1]                                  # SimpleITK images are cut in (x, y, z)
    sub_core = core[box]
    win = grey_white_separation(make_plain(source[xyz]), sub_core) > margin * grey_white_separation(
        corrected[xyz], sub_core)
    return make_plain(source) if win else corrected


def refine_cavity_edge(icv: np.ndarray, image: sitk.Image, csf: np.ndarray, head: np.ndarray,
                       spacing_mm, reach_mm: float = 2.5, trim: bool = False,
                       min_ratio: float = 1.0, noise_sd: Optional[float] = None,
                       min_cnr: float = 0.0) -> np.ndarray:
    """Move the cavity's edge to the CSF/bone partial-volume midpoint of *image*.

    CSF is brighter than bone on T2 and on the phantom-like T1 gradient echo alike. The
    midpoint is halfway between the CSF level (median of *image* in the core of *csf*)
    and the bone level (median of the darker half of the voxels within *reach_mm* outside
    it). Voxels within *reach_mm* outside the cavity and above the midpoint join it when they
    touch it. With *trim*, cavity voxels within *reach_mm* of its edge and below the midpoint
    leave it when they touch the outside, so the edge moves both ways: on T2 the Otsu CSF
    threshold lies above the midpoint (the cavity stops short of the inner skull), while
    the T2's coarser grid and the closing of the CSF candidates round the edge outwards
    elsewhere; the T1's finer grid then draws it (phantom at 1.5 mm: cavity Dice 0.988 ->
    0.998, all-CSF 0.926 -> 0.96). Where CSF is not at least *min_ratio* times as bright as
    bone on *image* the edge is left alone; the T1 pass asks for 2: on an MPRAGE-like T1
    (MNI avg152: CSF 0.47, bone 0.36; phantom 406 against 36) both are dark and the midpoint
    falls inside the grey matter (MNI GM 0.824 -> 0.807). Nor is it moved where the CSF/bone
    contrast is less than *min_cnr* times the noise deviation *noise_sd* (image units): a
    voxel three quarters CSF falls below the midpoint with probability Phi(-CNR / 4), 4 % at
    a CNR of 7 but 16 % at 4, and the edge then frays (phantom T1 at 9 % noise: CNR 3.9-5.3,
    all-CSF Dice 0.902 with the pass, 0.911 without; at 3 %: CNR 9.5, 0.96 with it).
    """
    a = sitk.GetArrayViewFromImage(image)
    shell = dilate_mm(icv, reach_mm, spacing_mm) & ~icv & head
    if not shell.any() or not np.any(csf & icv):
        return icv
    # pure CSF: the candidates' core (ventricles, cisterns), free of the partial volume with
    # tissue that thin sulcal CSF carries
    core = csf & icv & erode_mm(csf, max(spacing_mm) * 1.01, spacing_mm)
    csf_level = float(np.median(a[core if np.count_nonzero(core) >= 100 else csf & icv]))
    outside = a[shell]
    bone_level = float(np.median(outside[outside < np.median(outside)]))
    if not csf_level > min_ratio * bone_level:
        return icv
    if noise_sd and min_cnr > 0 and (csf_level - bone_level) / noise_sd < min_cnr:
        return icv
    half = 0.5 * (csf_level + bone_level)
    grow = shell & (a > half)
    lab, _ = ndi.label(grow | icv)
    keep = np.unique(lab[icv])
    out = icv | (np.isin(lab, keep[keep > 0]) & grow)
    if trim:
        rim = out & ~erode_mm(out, reach_mm, spacing_mm) & (a <= half)
        lab, _ = ndi.label(rim | ~out)
        outer_ids = np.unique(lab[~out])
        out = out & ~(np.isin(lab, outer_ids[outer_ids > 0]) & rim)
        out = largest_component(out)
    return out


def merge_disjoint(masks: Dict[str, np.ndarray], reference: sitk.Image) -> sitk.Image:
    """One label map from compartment masks named as in :data:`BrainMeshLib.core.labels.BY_NAME`.

    Raises RuntimeError when two masks share a voxel (the construction failed): a voxel is
    never silently given to one of two compartments.
    """
    shape = next(iter(masks.values())).shape
    out = np.zeros(shape, np.uint8)
    count = np.zeros(shape, np.uint8)
    for name, m in masks.items():
        out[m] = L.BY_NAME[name].value
        count += m.astype(np.uint8)
    if np.any(count > 1):
        raise RuntimeError(f"{int(np.count_nonzero(count > 1))} voxels fall in two compartments")
    return _image(out, reference)


#: least grey and white matter (mL) a brain shows; adult ranges are 710-980 and 260-600 mL (Hsu
#: et al. 2015, Table 1), and a newborn's brain holds over 150 mL of each
MIN_GREY_ML = 150.0
MIN_WHITE_ML = 100.0


def check_brain_tissue(grey: np.ndarray, white: np.ndarray, voxel_ml: float) -> None:
    """Refuse a T1 whose cavity holds too little grey or white matter to be a brain."""
    grey_ml, white_ml = float(grey.sum()) * voxel_ml, float(white.sum()) * voxel_ml
    if grey_ml < MIN_GREY_ML or white_ml < MIN_WHITE_ML:
        raise InputError(f"T1: no brain found: the cavity holds {grey_ml:.0f} mL of grey and {white_ml:.0f} mL "
                         f"of white matter (a brain: over {MIN_GREY_ML:g} and {MIN_WHITE_ML:g}); is this a head MRI?")


#: a learned brain mask outside these volumes (mL) is not trusted: the classical one runs
LEARNED_BRAIN_ML = (500.0, 2500.0)


def guided_brain(classical: np.ndarray, learned: np.ndarray, spacing_mm, margin_mm: float,
                 core_mm: float) -> np.ndarray:
    """The classical brain mask corrected by a learned one: cut to within *margin_mm* of it (no
    scalp, neck or orbit joined through a thin band) and holding its core (the learned mask
    eroded by *core_mm*: cerebellum and brainstem, which a thresholded erosion can cut off).

    The learned mask (deepbet's) also holds the CSF around the brain; its eroded core keeps the
    classical edge, along which the T1-only skull is grown, where the classical one found it.
    """
    return largest_component((classical & dilate_mm(learned, margin_mm, spacing_mm))
                             | erode_mm(learned, core_mm, spacing_mm))


def _learned_plan(method: str) -> Optional[str]:
    """None when the learned brain extraction is to run for the option *method* ("auto",
    "learned" or "classical"), else what runs instead; InputError when "learned" cannot run."""
    if method not in ("auto", "learned", "classical"):
        raise InputError(f"brain_extraction: {method!r}; choose auto, learned or classical")
    if method == "classical":
        return "classical"
    if not learned_brain_available():
        if method == "learned":
            raise InputError(f"learned brain extraction unavailable: {learned_brain_reason()}")
        return f"classical (learned unavailable: {learned_brain_reason()})"
    return None


def _learned_in_head(learned: sitk.Image, head: np.ndarray, t1: sitk.Image):
    """(brain mask or None, what ran) from the learned mask image, kept inside *head*."""
    mask = (sitk.GetArrayFromImage(learned) > 0) & head
    volume_ml = float(mask.sum() * np.prod(t1.GetSpacing())) / 1000.0
    if not LEARNED_BRAIN_ML[0] <= volume_ml <= LEARNED_BRAIN_ML[1]:
        return None, f"classical (the learned mask held {volume_ml:.0f} mL)"
    return mask, "learned (deepbet 1.0.2 networks on ONNX Runtime)"


def _tissue_image(t1: sitk.Image, t1c: Optional[sitk.Image], head: sitk.Image, head_arr: np.ndarray,
                  opt: CompartmentOptions, extracted: bool):
    """(T1 the tissue mixture reads, whether the uncorrected one won); *t1c*, the cavity's N4
    image, is read only without a tissue N4 (``tissue_bias_spline_mm`` 0)."""
    t1_tissue = t1c
    plain_won = False
    if opt.tissue_bias_spline_mm:
        t1_tissue = correct_bias(t1, head, iterations=(40,),
                                 spline_distance_mm=float(opt.tissue_bias_spline_mm)).corrected
    if opt.check_bias_correction and not extracted:
        def plain(image):
            return sitk.CurvatureFlow(sitk.Cast(image, sitk.sitkFloat32), timeStep=0.0625, numberOfIterations=3)
        corrected = t1_tissue
        t1_tissue = sharper_tissue_contrast(corrected, plain, t1, head_arr, t1.GetSpacing())
        plain_won = t1_tissue is not corrected
    return t1_tissue, plain_won


def _classify(opt: CompartmentOptions, t1_tissue: sitk.Image, t2_tissue: Optional[sitk.Image],
              icv_img: sitk.Image, noisy: bool, before_last: Callable[[sitk.Image], None]):
    """The tissue mixture with its residual bias removed ``tissue_bias_iterations`` times:
    (TissueResult, final T1, final T2). *before_last* is called with the final T1 before the
    last (longest) classification, which does not change it any more."""
    tis = None
    for it in range(int(opt.tissue_bias_iterations) + 1):
        if tis is not None:
            # residual bias measured on the classified grey and white matter (Wells 1996)
            t1_tissue = bias_from_tissues(t1_tissue, tis.classes, tis.posteriors)
            if t2_tissue is not None and not noisy:
                # a noisy T1's classes put partial-volume CSF, bright on T2, into the T2 field
                t2_tissue = bias_from_tissues(t2_tissue, tis.classes, tis.posteriors)
        last = it == int(opt.tissue_bias_iterations)
        if last:
            before_last(t1_tissue)
        # the passes before the last only measure the residual field (20 mm smooth, from the
        # confident voxels): half the EM iterations serve them
        tis = classify_tissues(t1_tissue, icv_img, t2_tissue if opt.use_t2_channel else None,
                               mrf_beta=opt.mrf_beta, pv_majority=opt.pv_majority,
                               iterations=12 if last else 6)
        if t2_tissue is not None and opt.grey_white_t2 and not opt.use_t2_channel:
            joint = None
            if noisy:
                # the T1's own "pure" voxels are picked by its noise: take them from T1+T2
                joint = classify_tissues(t1_tissue, icv_img, t2_tissue, mrf_beta=opt.mrf_beta,
                                         pv_majority=opt.pv_majority)
            tis = refine_grey_white(tis, t1_tissue, t2_tissue, mrf_beta=opt.mrf_beta, pure_from=joint)
    return tis, t1_tissue, t2_tissue


def segment_compartments(t1: sitk.Image, t2: Optional[sitk.Image] = None, *,
                         t2_to_t1: Optional[sitk.Transform] = None,
                         ct: Optional[sitk.Image] = None, ct_to_t1: Optional[sitk.Transform] = None,
                         progress: Optional[Progress] = None,
                         options: Optional[CompartmentOptions] = None) -> CompartmentResult:
    """Segment a head MRI into the docs/DESIGN.md compartments on the T1 grid.

    Parameters
    ----------
    t1 : T1-weighted volume (whole head, or already brain-extracted), any spacing_mm.
    t2 : optional T2-weighted volume, on the T1 grid or any other (then registered, or
        resampled through *t2_to_t1*). With it CSF follows the paper (four-level Otsu on T2).
    t2_to_t1 : optional rigid transform mapping T1 physical points to T2 points (mm, LPS).
    ct : optional CT (Hounsfield units, any grid; *ct_to_t1* maps T1 points to CT points, as
        for the T2, identity when omitted): the skull, the cavity's bony edge and the head's
        outline come from it (:func:`BrainMeshLib.segmentation.skull_scalp.skull_from_ct`).
    progress : Progress reporter (cancellation raises Cancelled).
    options : :class:`CompartmentOptions` (default: its defaults).

    Returns
    -------
    CompartmentResult; ``labels`` holds 1 scalp, 2 skull, 3 CSF, 4 grey matter,
    5 white matter, 6 lateral, 7 third, 8 fourth ventricle (1 and 2 absent for a
    brain-extracted T1).
    """
    if options is not None and not isinstance(options, CompartmentOptions):
        raise TypeError(f"options: a CompartmentOptions, not {type(options).__name__} "
                        "(a dict: CompartmentOptions.from_mapping)")
    opt = options if options is not None else CompartmentOptions()
    progress = progress or silent()
    t1 = validate_image(t1, "T1")
    head_measures = check_head(t1, "T1")
    if t2 is not None:
        t2 = validate_image(t2, "T2")
        check_grid(t2, "T2")
    ct_masks = None
    if ct is not None:
        ct = validate_image(ct, "CT")
        check_grid(ct, "CT")
        check_hounsfield(ct, "CT")
        ct_masks = bone_on_grid(ct, t1, ct_to_t1, bone_hu=opt.ct_bone_hu)
        if not ct_masks[2].any():
            raise InputError("CT: its field of view does not reach the T1's (is the transform right?)")
        if np.count_nonzero(ct_masks[0]) * float(np.prod(t1.GetSpacing())) / 1000.0 < opt.ct_min_bone_ml:
            raise InputError(f"CT: less than {opt.ct_min_bone_ml:g} mL at {opt.ct_bone_hu:g} HU or more on the "
                             "T1's grid: not a head CT in Hounsfield units")
    sp = t1.GetSpacing()

    progress(0.0, "bias correction")
    extracted = is_brain_extracted(t1)
    extraction = "none (brain-extracted input)" if extracted else _learned_plan(opt.brain_extraction)
    with Background() as bg:
        if extraction is None:
            # deepbet's networks read the T1 alone: they run while the bias is corrected
            bg.submit("learned", learned_brain_mask, t1)
        if extracted:
            fg = sitk.GetArrayViewFromImage(t1) > float(sitk.GetArrayViewFromImage(t1).min())
            head_arr = ndi.binary_fill_holes(largest_component(close_mm(fg, 2.0, sp)))
            head = _image(head_arr, t1)
        else:
            head = head_mask(t1)
            head_arr = sitk.GetArrayFromImage(head) > 0
        # the tissue mixture reads the image on which grey and white separate best; brain,
        # cavity and skull use the corrected one (a strong bias moves their thresholds more).
        # A fine N4 grid fits part of the white core / grey rim layout as bias; one coarse level
        # keeps the grey/white contrast (docs/validation.md, "Figures behind the constants")
        if opt.tissue_bias_spline_mm:
            bg.submit("tissue", _tissue_image, t1, None, head, head_arr, opt, extracted)
        t1c = correct_bias(t1, head).corrected
        progress(0.2, "T2 onto T1")
        t2c = None
        if t2 is not None:
            t2r = t2_onto_t1(t1, t2, t2_to_t1, progress=progress.sub("T2 registration", 0.2, 0.3),
                             interpolation=opt.t2_interpolation)
            inside = _image(head_arr & (sitk.GetArrayViewFromImage(t2r) > 0), t1)
            t2c = correct_bias(t2r, inside).corrected if np.any(sitk.GetArrayViewFromImage(inside)) else t2r
        progress(0.35, "brain extraction")
        done = bg.results()
    t1_tissue, plain_won = done["tissue"] if "tissue" in done else _tissue_image(t1, t1c, head, head_arr, opt, extracted)
    learned = None
    if "learned" in done:
        learned, extraction = _learned_in_head(done["learned"], head_arr, t1)
    if extracted:
        brain_arr = head_arr.copy()
    else:
        brain_arr = sitk.GetArrayFromImage(
            extract_brain(t1c, head, erosion_mm=opt.brain_erosion_mm)) > 0
        voxel_ml = float(np.prod(sp)) / 1000.0
        if brain_arr.sum() * voxel_ml > opt.max_brain_ml and plain_won:
            # no adult brain is that large: the corrected image joined brain and scalp (a
            # flattened template); the image the tissue check preferred may cut them apart
            other = sitk.GetArrayFromImage(
                extract_brain(t1_tissue, head, erosion_mm=opt.brain_erosion_mm)) > 0
            if other.sum() < brain_arr.sum():
                brain_arr = other
        if learned is not None:
            brain_arr = guided_brain(brain_arr, learned, sp, opt.learned_margin_mm, opt.learned_core_mm)

    progress(0.5, "CSF and cranial cavity")
    csf_t2 = None
    outer_t1 = None
    if t2c is not None:
        region = _image(dilate_mm(brain_arr, 6.0, sp) & head_arr, t1)
        hist_region = _image(dilate_mm(brain_arr, opt.csf_histogram_margin_mm, sp) & head_arr, t1)
        csf_t2 = sitk.GetArrayFromImage(csf_from_t2(t2c, head, region=region,
                                                    histogram_region=hist_region)) > 0
    if extracted:
        icv = head_arr.copy()
    elif csf_t2 is not None:
        icv = ndi.binary_fill_holes(close_mm(brain_arr | csf_t2, 3.0, sp))
        icv = largest_component(icv)
        icv = refine_cavity_edge(icv, t2c, csf_t2, head_arr, sp)
        if opt.t1_cavity_edge:
            icv = refine_cavity_edge(icv, t1c, csf_t2, head_arr, sp, trim=True, min_ratio=2.0,
                                     noise_sd=noise_sigma(t1c, head), min_cnr=opt.t1_cavity_edge_min_cnr)
    else:
        # T1 only: CSF and bone are both dark; the cavity is the outer table surface (brain
        # grown through the dark band to the bright scalp) less a skull thickness, and never
        # less than the brain
        icv, outer_t1 = skull_from_t1(t1c, head, brain_arr, skull_thickness_mm=opt.skull_thickness_mm,
                                      min_skull_mm=opt.min_skull_mm, min_scalp_mm=opt.min_scalp_mm)
    if not extracted:
        # room for a skull and a scalp outside the cavity
        # (where the field of view cuts the head, the cavity may reach the cut)
        icv &= erode_mm(head_arr, opt.min_skull_mm + opt.min_scalp_mm, sp, open_border=True)
        icv = largest_component(icv)
    if not icv.any():
        raise InputError("T1: no brain found (is this a head MRI?)")
    outer_ct = None
    if ct_masks is not None and not extracted:
        # the CT's bone draws the skull and the cavity's bony edge; the head's outline too
        icv, outer_ct, head_arr = skull_from_ct(*ct_masks, icv, head_arr, sp, min_skull_mm=opt.min_skull_mm,
                                                min_scalp_mm=opt.min_scalp_mm)
        head = _image(head_arr, t1)
    icv_img = _image(icv, t1)

    progress(0.6, "grey and white matter")
    if opt.refine_bias_in_cavity and not extracted:
        # second N4 pass inside the cavity only: scalp fat and bone no longer pull the field
        t1_tissue = correct_bias(t1, icv_img, iterations=(50, 40, 30),
                                 denoise_iterations=opt.denoise_iterations).corrected
    t2_tissue = t2c
    sigma = noise_sigma(t1_tissue, icv_img)
    cnr = grey_white_cnr(t1_tissue, icv_img, sigma=sigma)
    noisy = cnr < opt.nonlocal_below_cnr
    if noisy:
        # noise as large as a third of the grey/white contrast: curvature flow is not enough
        # (phantom at 9 % noise: CNR 2.2-3.0; at 3 %: CNR 4.7, left alone). With a T2 both
        # are denoised together: the T2's patches tell grey from white where the T1's cannot
        if t2_tissue is not None:
            t1_tissue, t2_tissue = denoise_nonlocal_joint(
                [t1_tissue, t2_tissue], icv_img, sigmas=[sigma, noise_sigma(t2_tissue, icv_img)])
        else:
            t1_tissue = denoise_nonlocal(t1_tissue, icv_img, sigma=sigma)
    with Background() as bg:
        def start_atlas(final_t1):
            # the template's registration reads the final T1 and the cavity alone: it runs
            # while the last mixture is fitted
            bg.submit("atlas", fit_atlas, opt.atlas, final_t1, icv)
        tis, t1_tissue, t2_tissue = _classify(opt, t1_tissue, t2_tissue, icv_img, noisy, start_atlas)
        post = tis.posteriors
        cls = sitk.GetArrayViewFromImage(tis.classes)
        if csf_t2 is not None and opt.csf_source == "t2_otsu":
            # the paper's CSF: T2 above the second of three Otsu thresholds
            csf = csf_t2 & icv
            rest = icv & ~csf
            white = rest & (post[WM_CLASS - 1] > post[GM_CLASS - 1])
            grey = rest & ~white
        else:
            # T2 has drawn the cavity (CSF against bone, which T1 cannot tell apart); inside it
            # the T1 mixture, on the T1's own finer grid, tells CSF from grey matter
            csf = icv & (cls == CSF_CLASS)
            white = icv & (cls == WM_CLASS)
            grey = icv & (cls == GM_CLASS)
        check_brain_tissue(grey, white, float(np.prod(sp)) / 1000.0)
        if opt.separate_sulci:
            seam = sulcal_seam(grey, largest_component(white), sp, csf_evidence=post[CSF_CLASS - 1],
                               min_evidence=opt.seam_min_csf_posterior)
            grey &= ~seam
            csf |= seam

        progress(0.75, "ventricles")
        fit = bg.results()["atlas"]
    csf_named, grey, white, naming = name_ventricles(
        opt.atlas, t1_tissue, icv, csf, grey, white, t2=t2_tissue, grey_level=float(tis.means[GM_CLASS - 1, 0]),
        fit=fit)
    for _ in range(int(opt.ventricle_lining)):
        csf_named, grey, white = resolve_ventricle_lining(
            csf_named, grey, white, sitk.GetArrayViewFromImage(t1_tissue), float(tis.means[WM_CLASS - 1, 0]), sp)

    progress(0.85, "skull and scalp")
    masks: Dict[str, np.ndarray] = {}
    if not extracted:
        if outer_ct is not None:
            outer = outer_ct
        elif outer_t1 is not None:
            # the skull is the shell between cavity and outer table (marrow included)
            outer = outer_t1
        else:
            outer = sitk.GetArrayFromImage(outer_skull(t1c, head, icv_img, t2=t2c,
                                                       min_skull_mm=opt.min_skull_mm,
                                                       min_scalp_mm=opt.min_scalp_mm)) > 0
        masks["scalp"] = head_arr & ~outer
        masks["skull"] = outer & ~icv
    masks["csf"] = csf_named == L.CSF
    masks["grey_matter"] = grey
    masks["white_matter"] = white
    masks["lateral_ventricles"] = csf_named == L.LATERAL_VENTRICLES
    masks["third_ventricle"] = csf_named == L.THIRD_VENTRICLE
    masks["fourth_ventricle"] = csf_named == L.FOURTH_VENTRICLE
    labels = merge_disjoint(masks, t1)
    quality = {"head_gate": head_measures.as_dict(),
               "brain_extraction": extraction,
               "skull_source": "none (brain-extracted input)" if extracted else (
                   "CT" if ct_masks is not None else ("T1+T2" if t2c is not None else "T1")),
               "grey_white_cnr": round(cnr, 2), **naming}
    progress(1.0, "compartments done")
    return CompartmentResult(labels=labels, masks=masks, t1_corrected=t1c, t2_on_t1=t2c,
                             head=head, intracranial=icv_img, brain=_image(brain_arr, t1),
                             brain_extracted=extracted, tissue_means=tis.means,
                             options=dict(asdict(opt), stds=tis.stds.ravel().round(1).tolist(), grey_white_cnr=round(cnr, 2),
                                          **naming),
                             quality=quality)
