"""CT of the digital head phantom: Hounsfield units, partial volume, Gaussian noise.

Attenuation per tissue in Hounsfield units (HU; air -1000, water 0: Hounsfield 1980,
doi:10.1126/science.6997993), typical values of a non-contrast head CT: CSF 8, white matter 28,
grey matter 40, blood 45; the phantom's skull is one bone, its HU between those of the cortical
tables and the diploe (1300); its scalp, a mix of skin, galea and subcutaneous fat, -40. Noise: Gaussian (reconstructed CT noise is near
Gaussian), 12 HU at the default noise of 3 %, scaled with it. No bias field: a CT has none.

Partial volume as in :mod:`.mri` (:func:`~BrainMeshLib.phantom.mri.partial_volume_image`): the
fine labels mapped to HU, blurred by the box of the CT voxel, resampled through the truth transform.
"""

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core.labels import (ARTERIES, CSF, FOURTH_VENTRICLE, GREY_MATTER, LATERAL_VENTRICLES, SCALP,
                                      SKULL, THIRD_VENTRICLE, VEINS, WHITE_MATTER)
from BrainMeshLib.phantom.anatomy import Grid
from BrainMeshLib.phantom.mri import partial_volume_image

#: label -> Hounsfield units
CT_HU = {0: -1000.0, SCALP: -40.0, SKULL: 1300.0, CSF: 8.0, GREY_MATTER: 40.0, WHITE_MATTER: 28.0,
         LATERAL_VENTRICLES: 8.0, THIRD_VENTRICLE: 8.0, FOURTH_VENTRICLE: 8.0, ARTERIES: 45.0, VEINS: 45.0}
#: noise standard deviation (HU) at the phantom's default noise fraction (0.03)
NOISE_HU_AT_DEFAULT = 12.0
#: the value stored outside the scanned field of view, as scanners pad (HU)
PADDING_HU = -1024


def simulate_ct(fine_labels: np.ndarray, fine: Grid, target: Grid, t1_to_target: np.ndarray,
                rng: np.random.Generator, noise: float) -> sitk.Image:
    """The phantom's CT on *target* (its own physical space), int16 Hounsfield units.

    Parameters
    ----------
    fine_labels : uint8 [z, y, x] labels on *fine* (T1 physical space).
    t1_to_target : 4x4 rigid matrix, T1 physical -> CT physical (mm).
    noise : the phantom's noise fraction (0.03 -> 12 HU standard deviation).
    """
    lut = np.full(256, CT_HU[0], np.float32)
    for value, hu in CT_HU.items():
        lut[value] = hu
    arr = partial_volume_image(lut, fine_labels, fine, target, t1_to_target)
    if noise > 0:
        arr += (NOISE_HU_AT_DEFAULT * noise / 0.03) * rng.standard_normal(arr.shape, dtype=np.float32)
    return target.to_image(np.clip(np.rint(arr), PADDING_HU, 3071).astype(np.int16))
