"""MR simulation of the digital head phantom: contrasts at 3 T, partial volume, bias, Rician noise.

Signals come from the textbook steady-state equations with tissue relaxation times at 3 T:
spoiled gradient echo S = PD sin(a) (1 - E1) / (1 - cos(a) E1) exp(-TE/T2*), E1 = exp(-TR/T1),
for the T1-weighted image (TR 11 ms, TE 3 ms, 15 deg), the 3D TOF angiogram (TR 22 ms,
TE 3.4 ms, 18 deg) and the 2D TOF venogram (TR 25 ms, TE 5 ms, 50 deg); spin echo
S = PD (1 - exp(-TR/T1)) exp(-TE/T2) for the T2-weighted image (TR 5000 ms, TE 100 ms).
Inflowing blood in TOF is unsaturated: S = PD sin(a) exp(-TE/T2*); a saturation band
darkens the other system (veins in TOF-MRA except part of the superior sagittal sinus,
arteries in the venogram). Flowing blood is a flow void on the spin-echo T2 and GM-like on
the T1 gradient echo.

Relaxation times at 3 T (ms): WM T1 850 / T2 75 / T2* 53, GM 1350 / 95 / 66 (Wansapura
et al. 1999, doi:10.1002/(SICI)1522-2586(199904)9:4<531::AID-JMRI4>3.0.CO;2-L; Stanisz et
al. 2005, doi:10.1002/mrm.20605; Peters et al. 2007, doi:10.1016/j.mri.2006.09.018), CSF
4200 / 2000 (Lu et al. 2005, doi:10.1002/jmri.20356), blood T1 1650 (Lu et al. 2004,
doi:10.1002/mrm.20178), subcutaneous fat 380 / 130 (Stanisz 2005), cortical bone T2* ~0.5
(Du & Bydder 2013, doi:10.1002/nbm.2906). Proton densities: WM 0.69, GM 0.80, CSF 1.0.

Partial volume: the labels are rasterized on a grid twice as fine as the T1, mapped to
signal, blurred by a Gaussian of the variance of the target voxel's box (s^2 / 12 per axis)
and resampled through the truth transform; vessels are added analytically on
each grid as the fraction of the voxel inside the lumen. Then a smooth multiplicative bias
field 1 + b f(x) (|f| <= 1 over the grid) and Rician noise of standard deviation
noise * reference signal (white matter for T1/T2, inflowing blood for MRA/MRV).
"""


import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from BrainMeshLib.core.labels import (ARTERIES, CSF, FOURTH_VENTRICLE, GREY_MATTER, LATERAL_VENTRICLES, SCALP,
                     SKULL, THIRD_VENTRICLE, VEINS, WHITE_MATTER)
from BrainMeshLib.phantom.anatomy import Grid, rasterize_tubes, random_waves, smooth_field

#: label -> (PD, T1 ms, T2 ms, T2* ms) at 3 T
TISSUE = {
    0: (0.0, 1000.0, 1.0, 1.0),
    SCALP: (0.90, 380.0, 130.0, 40.0),
    SKULL: (0.10, 300.0, 1.0, 0.5),
    CSF: (1.00, 4200.0, 2000.0, 400.0),
    GREY_MATTER: (0.80, 1350.0, 95.0, 66.0),
    WHITE_MATTER: (0.69, 850.0, 75.0, 53.0),
    LATERAL_VENTRICLES: (1.00, 4200.0, 2000.0, 400.0),
    THIRD_VENTRICLE: (1.00, 4200.0, 2000.0, 400.0),
    FOURTH_VENTRICLE: (1.00, 4200.0, 2000.0, 400.0),
}
BLOOD = (0.85, 1650.0, 150.0, 50.0)

#: sequence parameters: kind, TR ms, TE ms, flip deg
SEQUENCES = {
    "T1": ("gre", 11.0, 3.0, 15.0),
    "T2": ("se", 5000.0, 100.0, 90.0),
    "MRA": ("gre", 22.0, 3.4, 18.0),
    "MRV": ("gre", 25.0, 5.0, 50.0),
}
#: fraction of fully relaxed inflow of TOF-MRA in the superior sagittal sinus segments
SSS_TOF_INFLOW = 0.55


def signal(params, modality: str) -> float:
    pd, t1, t2, t2s = params
    kind, tr, te, flip = SEQUENCES[modality]
    if kind == "se":
        return float(pd * (1 - np.exp(-tr / t1)) * np.exp(-te / t2))
    a = np.radians(flip)
    e1 = np.exp(-tr / t1)
    return float(pd * np.sin(a) * (1 - e1) / (1 - np.cos(a) * e1) * np.exp(-te / t2s))


def fresh_blood(modality: str) -> float:
    """Signal of fully relaxed inflowing blood (TOF)."""
    pd, _t1, _t2, t2s = BLOOD
    _k, _tr, te, flip = SEQUENCES[modality]
    return float(pd * np.sin(np.radians(flip)) * np.exp(-te / t2s))


def tissue_table(modality: str) -> np.ndarray:
    """Signal per label value (vessel labels get the CSF of their sheath; vessels are added later)."""
    lut = np.zeros(256, np.float32)
    for value, params in TISSUE.items():
        lut[value] = signal(params, modality)
    lut[ARTERIES] = lut[VEINS] = lut[CSF]
    return lut


def vessel_signals(modality: str):
    """(artery, vein, SSS) lumen signals of *modality*."""
    if modality == "T1":
        gm = signal(TISSUE[GREY_MATTER], "T1")
        return gm, 0.85 * gm, 0.85 * gm
    if modality == "T2":
        void = 0.03 * signal(TISSUE[WHITE_MATTER], "T2")
        return void, void, void
    sat = signal(BLOOD, modality)
    fresh = fresh_blood(modality)
    if modality == "MRA":
        return fresh, sat, sat + SSS_TOF_INFLOW * (fresh - sat)
    return 0.9 * sat, fresh, fresh     # MRV: arteries saturated by the band


def reference_signal(modality: str) -> float:
    if modality in ("T1", "T2"):
        return signal(TISSUE[WHITE_MATTER], modality)
    return fresh_blood(modality)


def partial_volume_image(lut: np.ndarray, fine_labels: np.ndarray, fine: Grid, target: Grid,
                         t1_to_target: np.ndarray) -> np.ndarray:
    """float32 [z, y, x] array on *target*: *lut* of the fine labels, blurred by the box of the
    target voxel (the fine labels are point samples: variance s^2 / 12 per axis) and resampled
    through the 4x4 rigid *t1_to_target* (linear; ``lut[0]`` outside the fine grid)."""
    img = lut[fine_labels]
    var = np.array(target.spacing) ** 2 / 12.0
    sigma_vox = np.sqrt(np.maximum(var, 0.0)) / np.array(fine.spacing)
    if np.any(sigma_vox > 0.05):
        img = ndimage.gaussian_filter(img, sigma=tuple(sigma_vox[::-1]), truncate=3.0, mode="nearest")
    src = fine.to_image(img)
    del img
    inverse = np.linalg.inv(t1_to_target)
    tx = sitk.AffineTransform(3)
    tx.SetMatrix(inverse[:3, :3].ravel().tolist())
    tx.SetTranslation(inverse[:3, 3].tolist())
    out = sitk.Resample(src, target.reference_image(sitk.sitkFloat32), tx, sitk.sitkLinear,
                        float(lut[0]), sitk.sitkFloat32)
    return sitk.GetArrayFromImage(out)


def simulate(modality: str, fine_labels: np.ndarray, fine: Grid, target: Grid,
             t1_to_target: np.ndarray, graph_tubes, sss_mask, rng: np.random.Generator,
             noise: float, bias: float) -> sitk.Image:
    """One MR image on *target* grid (its own physical space).

    Parameters
    ----------
    modality : "T1", "T2", "MRA" or "MRV".
    fine_labels : uint8 [z, y, x] labels on *fine* (T1 physical space).
    t1_to_target : 4x4 rigid matrix, T1 physical -> target physical (mm).
    graph_tubes : list of (points in T1 physical mm, radius_mm, type) per vessel segment.
    sss_mask : bool per segment, True for superior-sagittal-sinus segments.
    noise, bias : fractions (noise of the reference signal, bias amplitude).

    Returns
    -------
    int16 sitk.Image scaled so that the reference signal is 1000.
    """
    ref = reference_signal(modality)
    lut = tissue_table(modality) * (1000.0 / ref)
    arr = partial_volume_image(lut, fine_labels, fine, target, t1_to_target)
    # vessels: analytic lumen fraction on the target grid
    s_art, s_vein, s_sss = (v * 1000.0 / ref for v in vessel_signals(modality))
    h = float(np.prod(target.spacing) ** (1 / 3))
    frac = np.zeros(arr.shape, np.float32)
    vsig = np.zeros(arr.shape, np.float32)
    tubes = [((p @ t1_to_target[:3, :3].T + t1_to_target[:3, 3]), r) for p, r, _t in graph_tubes]
    depth, ids = rasterize_tubes(target, tubes, floor=-0.5 * h, want_id=True)
    inside = ids >= 0
    if inside.any():
        per_seg = np.array([s_art if t == 0 else (s_sss if sss else s_vein)
                            for (_p, _r, t), sss in zip(graph_tubes, sss_mask)], np.float32)
        frac[inside] = np.clip(0.5 + depth[inside] / h, 0.0, 1.0)
        vsig[inside] = per_seg[ids[inside]]
    arr = arr * (1.0 - frac) + vsig * frac
    del depth, ids, frac, vsig
    # smooth multiplicative bias in the scanner frame, then Rician noise
    if bias > 0:
        waves = random_waves(rng, 3, 300.0)
        z, y, x = target.coords((slice(None), slice(None), slice(None)))
        f = smooth_field(x, y, z, waves).astype(np.float32)
        f /= max(float(np.abs(f).max()), 1e-6)
        arr *= 1.0 + bias * f
        del f
    if noise > 0:
        sigma = noise * 1000.0
        n1 = rng.standard_normal(arr.shape, dtype=np.float32)
        n2 = rng.standard_normal(arr.shape, dtype=np.float32)
        arr = np.sqrt((arr + sigma * n1) ** 2 + (sigma * n2) ** 2)
    # int16 like a scanner's output (the reference signal is 1000)
    return target.to_image(np.clip(np.rint(arr), 0, 32767).astype(np.int16))
