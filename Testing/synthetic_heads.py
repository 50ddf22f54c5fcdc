"""T1 and T2 images synthesised from real whole-head label maps (SynthSeg's idea: Billot et al.
2023), to test on real anatomy where no image with an expert segmentation exists.

Each label gets a Gaussian intensity drawn around its tissue's mean (CSF dark on T1 and bright
on T2, white above grey on T1, below it on T2), a little texture, partial-volume blur (a
Gaussian of the acquisition's point spread), a smooth multiplicative bias field and Rician
noise. Everything is seeded. The truth is the label map mapped to BrainMesh's values.

Billot B, Greve DN, Puonti O, et al. SynthSeg: segmentation of brain MRI scans of any contrast
and resolution without retraining. Med Image Anal 86:102789, 2023. doi:10.1016/j.media.2023.102789
"""

from dataclasses import dataclass
from typing import Dict, Optional

import numpy as np
import SimpleITK as sitk
from scipy import ndimage as ndi

# FreeSurfer labels of the SynthSeg maps -> (T1, T2) means relative to white matter on T1 and
# CSF on T2. Extra-cerebral labels (500+) have no published names: their roles follow from
# their position (515 the shell nearest the cavity: bone; 516, 511 fat / skin further out;
# 507 soft tissue (muscle) of face and neck, darker than grey matter; 506 eyes).
FS_CONTRAST = {
    2: (1.0, 0.40), 41: (1.0, 0.40),            # cerebral white matter
    3: (0.62, 0.58), 42: (0.62, 0.58),          # cortex
    4: (0.28, 1.0), 43: (0.28, 1.0), 5: (0.28, 1.0), 44: (0.28, 1.0),   # lateral ventricles
    14: (0.28, 1.0), 15: (0.28, 1.0), 24: (0.28, 1.0),                  # third, fourth, CSF
    7: (0.95, 0.42), 46: (0.95, 0.42),          # cerebellar white matter
    8: (0.65, 0.56), 47: (0.65, 0.56),          # cerebellar cortex
    10: (0.82, 0.46), 49: (0.82, 0.46),         # thalamus
    11: (0.70, 0.52), 50: (0.70, 0.52),         # caudate
    12: (0.74, 0.50), 51: (0.74, 0.50),         # putamen
    13: (0.86, 0.44), 52: (0.86, 0.44),         # pallidum
    16: (0.88, 0.44),                           # brainstem
    17: (0.64, 0.60), 53: (0.64, 0.60), 18: (0.65, 0.58), 54: (0.65, 0.58),   # hippocampus, amygdala
    26: (0.70, 0.52), 58: (0.70, 0.52), 28: (0.85, 0.45), 60: (0.85, 0.45),   # accumbens, ventral DC
    515: (0.08, 0.06), 516: (0.75, 0.55), 511: (0.85, 0.60), 507: (0.40, 0.35),
    506: (0.25, 0.95), 509: (0.45, 0.35), 502: (0.50, 0.45), 508: (0.40, 0.50),
    512: (0.15, 0.25), 514: (0.45, 0.40), 530: (0.30, 0.60),
}
DEFAULT_CONTRAST = (0.65, 0.55)   # other small brain labels (vessels, choroid plexus, chiasm)

FS_TO_BRAINMESH = {4: 6, 43: 6, 5: 6, 44: 6, 14: 7, 15: 8, 24: 3}
FS_WHITE = (2, 41, 7, 46, 16, 28, 60)
FS_REFERENCE = {"left_thalamus": (10,), "right_thalamus": (49,), "brainstem": (16,),
                "cerebellum": (7, 8, 46, 47), "third": (14,), "fourth": (15,),
                "lateral": (4, 5, 43, 44)}

# GIF (NiftySeg) labels (the TorchIO head) are the Neuromorphometrics protocol's numbers + 1
# (not synthesised yet: its grey / white parcels are not told apart here): 5 third ventricle,
# 12 fourth, 50/51 inferior lateral, 52/53 lateral, 36 brainstem, 39-42 cerebellum,
# 60/61 thalamus (their volumes agree: 1.2, 2.5, 0.4, 7-11, 8, 50 + 14, 8 mL)
GIF_TO_BRAINMESH = {50: 6, 51: 6, 52: 6, 53: 6, 5: 7, 12: 8}
GIF_REFERENCE = {"left_thalamus": (61,), "right_thalamus": (60,), "brainstem": (36,),
                 "cerebellum": (39, 40, 41, 42), "third": (5,), "fourth": (12,),
                 "lateral": (50, 51, 52, 53)}


@dataclass
class SyntheticHead:
    t1: sitk.Image
    t2: sitk.Image
    truth: np.ndarray                 # (z, y, x) uint8 BrainMesh values 3, 6, 7, 8 (0 elsewhere)
    reference: Dict[str, np.ndarray]  # boolean (z, y, x) reference structures (thalami, brainstem...)


def crop_to_head(labels: sitk.Image, below_mm: float = 15.0, margin_mm: float = 8.0) -> sitk.Image:
    """*labels* cut to the box of its labelled voxels, and below the brain (labels 1-499) by at
    most *below_mm*: the neck adds time, not anatomy of the cavity."""
    a = sitk.GetArrayViewFromImage(labels)
    head = np.argwhere(a > 0)
    brain_axes = np.argwhere((a > 0) & (a < 500))
    lo, hi = head.min(0), head.max(0)
    # which array axis is superior: the one whose direction has the largest z component
    d = np.array(labels.GetDirection()).reshape(3, 3)
    sup_axis_xyz = int(np.argmax(np.abs(d[2])))
    ax = 2 - sup_axis_xyz
    step = labels.GetSpacing()[sup_axis_xyz]
    cut = int(round(below_mm / step))
    if d[2, sup_axis_xyz] > 0:
        lo[ax] = max(lo[ax], brain_axes[:, ax].min() - cut)
    else:
        hi[ax] = min(hi[ax], brain_axes[:, ax].max() + cut)
    m = int(round(margin_mm / min(labels.GetSpacing())))
    lo = np.maximum(lo - m, 0)
    hi = np.minimum(hi + m, np.array(a.shape) - 1)
    return labels[int(lo[2]):int(hi[2]) + 1, int(lo[1]):int(hi[1]) + 1, int(lo[0]):int(hi[0]) + 1]


def _bias(shape, rng, strength):
    """exp of a random smooth field (a 4x4x4 grid of normal values upsampled cubically)."""
    coarse = rng.normal(0.0, 1.0, (4, 4, 4))
    f = ndi.zoom(coarse, [s / 4.0 for s in shape], order=3)[: shape[0], : shape[1], : shape[2]]
    f = f / (np.abs(f).max() + 1e-9)
    return np.exp(strength * f)


def synthesise(labels: sitk.Image, *, contrast: Optional[dict] = None, seed: int = 0,
               spacing_mm: Optional[float] = None, noise: float = 0.03, bias: float = 0.15,
               jitter: float = 0.03, texture: float = 0.02, to_brainmesh: Optional[dict] = None,
               reference: Optional[dict] = None) -> SyntheticHead:
    """A T1 and a T2 of the anatomy *labels* (integer label image).

    Parameters
    ----------
    contrast : label -> (T1, T2) means (default :data:`FS_CONTRAST`).
    seed : random seed (label means, texture, bias, noise).
    spacing_mm : acquisition voxel (isotropic mm): images are blurred with its point spread
        and resampled onto it (default: the label grid).
    noise : Rician noise deviation, as a fraction of white matter (T1) / CSF (T2).
    bias : strength of the multiplicative bias (field exp(bias * f), |f| <= 1).
    jitter : deviation of each label's mean, as a fraction of the reference tissue.
    texture : within-label deviation (before blur).
    to_brainmesh : label -> BrainMesh value of the truth (default :data:`FS_TO_BRAINMESH`).
    reference : name -> labels of the reference structures (default :data:`FS_REFERENCE`).
    """
    contrast = FS_CONTRAST if contrast is None else contrast
    to_brainmesh = FS_TO_BRAINMESH if to_brainmesh is None else to_brainmesh
    reference = FS_REFERENCE if reference is None else reference
    rng = np.random.default_rng(seed)
    lab = sitk.GetArrayFromImage(labels).astype(np.int32)
    values = np.unique(lab)
    lut_max = int(values.max()) + 1
    images = []
    for channel in (0, 1):
        lut = np.zeros(lut_max, np.float32)
        for v in values:
            if v == 0:
                continue
            mean = contrast.get(int(v), DEFAULT_CONTRAST)[channel]
            lut[v] = max(mean + rng.normal(0.0, jitter), 0.02)
        img = lut[lab] * (1.0 + rng.normal(0.0, texture, lab.shape).astype(np.float32))
        img[lab == 0] = 0.0
        images.append(img.astype(np.float32))
    src_sp = np.array(labels.GetSpacing())
    out_sp = src_sp if spacing_mm is None else np.array([spacing_mm] * 3, float)
    field = _bias(lab.shape, rng, bias).astype(np.float32)
    result = []
    for img in images:
        # point spread: a Gaussian of FWHM one acquisition voxel (plus the label grid's own)
        sigma = np.maximum(out_sp / 2.355, 0.4 * src_sp) / src_sp
        img = ndi.gaussian_filter(img * field, sigma[::-1])
        im = sitk.GetImageFromArray(img)
        im.CopyInformation(labels)
        if spacing_mm is not None:
            size = [int(round(n * s / spacing_mm)) for n, s in zip(labels.GetSize(), src_sp)]
            im = sitk.Resample(im, size, sitk.Transform(), sitk.sitkLinear, labels.GetOrigin(),
                               [spacing_mm] * 3, labels.GetDirection(), 0.0, sitk.sitkFloat32)
        a = sitk.GetArrayFromImage(im)
        a = np.sqrt((a + rng.normal(0, noise, a.shape)) ** 2 + rng.normal(0, noise, a.shape) ** 2)
        o = sitk.GetImageFromArray((a * 1000.0).astype(np.float32))
        o.CopyInformation(im)
        result.append(o)
    grid = result[0]
    on = sitk.Resample(labels, grid, sitk.Transform(), sitk.sitkNearestNeighbor, 0) if spacing_mm else labels
    la = sitk.GetArrayFromImage(on).astype(np.int32)
    truth = np.zeros(la.shape, np.uint8)
    for k, v in to_brainmesh.items():
        truth[la == k] = v
    ref = {name: np.isin(la, vals) for name, vals in reference.items()}
    return SyntheticHead(t1=result[0], t2=result[1], truth=truth, reference=ref)

