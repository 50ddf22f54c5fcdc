"""Physiological gaps: compartments that must not touch keep a layer of CSF between them.

At a voxel size comparable to the width of a sulcus, partial volume fills the CSF of a
closed sulcus with grey matter, and the two banks of the sulcus fuse into one sheet; a mesh
built from such labels joins gyri that are separate in the head. Each cortical bank is
grown from its own white matter: for every grey-matter voxel the nearest white-matter voxel
is found with a Euclidean feature transform. Where two face-neighbouring grey voxels take
their nearest white matter from far-apart places (farther apart than the two cortical
depths allow for one bank) the voxels lie on the seam between two banks; the deeper voxel
of each such pair becomes CSF, which leaves at least a one-voxel CSF layer along the seam.
Deep grey nuclei between white-matter walls look the same geometrically; they are told apart
by the CSF partial-volume signal a fused sulcus keeps along its seam.

References
----------
Danielsson PE. Euclidean distance mapping. Computer Graphics and Image Processing 14:227,
1980. doi:10.1016/0146-664X(80)90054-4 (the feature transform behind
scipy.ndimage.distance_transform_edt)
Han X et al. CRUISE: cortical reconstruction using implicit surface evolution. NeuroImage
23(3):997, 2004. doi:10.1016/j.neuroimage.2004.06.043 (sulcal separation by the
anatomically consistent enhancement of the CSF skeleton)
"""

from typing import Optional

import numpy as np
from scipy import ndimage as ndi


def sulcal_seam(grey: np.ndarray, white: np.ndarray, spacing_mm, *,
                csf_evidence: Optional[np.ndarray] = None, min_evidence: float = 0.1,
                jump_factor: float = 0.7, min_depth_mm: float = 1.0) -> np.ndarray:
    """Grey-matter voxels on the seam where two sulcal banks touch.

    Parameters
    ----------
    grey, white : boolean (z, y, x) masks.
    spacing_mm : (x, y, z) voxel size in mm.
    jump_factor : a pair of neighbours is on a seam when their nearest white-matter points
        are farther apart than ``jump_factor * (d_a + d_b) + voxel``, with d the distances (mm)
        to white matter; within one bank the nearest points move by about a voxel.
    min_depth_mm : ignore voxels closer than this to the white matter.
    csf_evidence : optional float (z, y, x) array, e.g. the CSF posterior of the tissue
        mixture. A fused sulcus still holds some CSF signal (partial volume) along its seam,
        a deep grey nucleus between two white-matter walls holds none: only voxels with
        evidence >= *min_evidence* are cut. Without it every geometric seam is cut.

    Returns
    -------
    Boolean (z, y, x) mask of the seam voxels (a subset of *grey*).
    """
    grey = grey.astype(bool)
    white = white.astype(bool)
    if not grey.any() or not white.any():
        return np.zeros(grey.shape, bool)
    # the feature transform (and its index arrays) only on the box around the tissue
    both = grey | white
    box = tuple(slice(max(0, int(np.flatnonzero(both.any(axis=tuple(j for j in range(3) if j != i)))[0]) - 1),
                      int(np.flatnonzero(both.any(axis=tuple(j for j in range(3) if j != i)))[-1]) + 2)
                for i in range(3))
    if any(b.stop - b.start < grey.shape[i] for i, b in enumerate(box)):
        evidence = None if csf_evidence is None else csf_evidence[box]
        seam = np.zeros(grey.shape, bool)
        seam[box] = sulcal_seam(grey[box], white[box], spacing_mm, csf_evidence=evidence,
                                min_evidence=min_evidence, jump_factor=jump_factor,
                                min_depth_mm=min_depth_mm)
        return seam
    sp = np.array(tuple(spacing_mm)[::-1], float)        # z, y, x
    dist, idx = ndi.distance_transform_edt(~white, sampling=sp, return_indices=True)
    near = idx.astype(np.float32) * sp[:, None, None, None].astype(np.float32)   # mm
    seam = np.zeros(grey.shape, bool)
    for axis in range(3):
        sl_a = [slice(None)] * 3
        sl_b = [slice(None)] * 3
        sl_a[axis] = slice(0, -1)
        sl_b[axis] = slice(1, None)
        a, b = tuple(sl_a), tuple(sl_b)
        both = grey[a] & grey[b]
        if not both.any():
            continue
        jump = np.sqrt(((near[(slice(None),) + a] - near[(slice(None),) + b]) ** 2).sum(axis=0))
        da, db = dist[a], dist[b]
        on_seam = both & (jump > jump_factor * (da + db) + sp[axis]) & (np.minimum(da, db) >= min_depth_mm)
        # the deeper voxel of the pair becomes CSF (ties: the first)
        pick_a = on_seam & (da >= db)
        pick_b = on_seam & (db > da)
        seam[a] |= pick_a
        seam[b] |= pick_b
    seam &= grey
    if csf_evidence is not None:
        seam &= csf_evidence >= min_evidence
    return seam
