"""Boxes around masks: where a stage may crop its volume before working on a compartment.

Most stages work on one compartment at a time (a brain mask, a CSF region, one surface's
label union); cutting the arrays to the compartment's bounding box, grown by the reach of the
operation (a structuring element's radius, a smoothing kernel's support), keeps their cost
proportional to the compartment rather than the head, with the same result inside the box.
"""

from typing import Tuple

import numpy as np


def bounding_box(mask: np.ndarray, margin_vox) -> Tuple[Tuple[slice, ...], list]:
    """Bounding box of a boolean (z, y, x) *mask* grown by *margin_vox* voxels.

    Parameters
    ----------
    mask : boolean array (not empty).
    margin_vox : int (every axis) or (z, y, x) ints: voxels added on either side
        (:func:`BrainMeshLib.segmentation.brain._margin_vox` converts a radius in mm).

    Returns
    -------
    (box, beyond): the numpy slices (z, y, x) of the box clipped to the grid (a SimpleITK
    image is cut with them reversed, ``image[box[2], box[1], box[0]]``), and per axis how far
    the box reaches beyond the grid on either side (voxels).
    """
    if np.isscalar(margin_vox):
        margin_vox = (int(margin_vox),) * mask.ndim
    slices, beyond = [], []
    for axis, m in enumerate(margin_vox):
        other = tuple(i for i in range(mask.ndim) if i != axis)
        idx = np.flatnonzero(mask.any(axis=other))
        lo, hi = int(idx[0]) - m, int(idx[-1]) + 1 + m
        slices.append(slice(max(lo, 0), min(hi, mask.shape[axis])))
        beyond.append((max(0, -lo), max(0, hi - mask.shape[axis])))
    return tuple(slices), beyond
