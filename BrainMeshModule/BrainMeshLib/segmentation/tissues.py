"""Grey matter, white matter and CSF classification of the brain by a Gaussian mixture with
spatial regularisation (as FSL FAST and ANTs Atropos do).

Inside the brain each tissue's T1 intensity (and T2, when given) is about Gaussian. EM fits
the class means, covariances and proportions; a Potts Markov random field, solved by mean
field, makes a voxel's prior depend on its neighbours' posteriors, which removes the salt and
pepper that noise leaves. Partial volume: voxels whose intensity lies between two classes get
posteriors shared between them; the hard label is the larger one, so a mixed voxel goes to
the tissue that fills most of it (Zhang et al. 2001). Deep grey nuclei are grey matter.
With a T2, grey and white matter are split again on both channels (:func:`refine_grey_white`):
their T2 contrast is about three times their T1 contrast.

References
----------
Zhang Y, Brady M, Smith S. Segmentation of brain MR images through a hidden Markov random
field model and the expectation-maximization algorithm. IEEE TMI 20(1):45, 2001.
doi:10.1109/42.906424
Avants BB et al. An open source multivariate framework for n-tissue segmentation with
evaluation on public data (Atropos). Neuroinformatics 9(4):381, 2011.
doi:10.1007/s12021-011-9109-y
"""

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import SimpleITK as sitk
from scipy import ndimage as ndi

from BrainMeshLib.core.masks import bounding_box

#: class indices of :class:`TissueResult.classes`
BACKGROUND, CSF_CLASS, GM_CLASS, WM_CLASS = 0, 1, 2, 3


@dataclass
class TissueResult:
    """classes: uint8 image, 0 outside the mask, 1 CSF, 2 grey matter, 3 white matter.
    posteriors: float32 array (3, z, y, x) of P(CSF), P(GM), P(WM) (0 outside the mask).
    means, stds: per class and channel (T1 first), in image units. iterations: EM steps run."""
    classes: sitk.Image
    posteriors: np.ndarray
    means: np.ndarray
    stds: np.ndarray
    iterations: int


def _init_kmeans(x: np.ndarray, k: int = 3, iterations: int = 20, max_samples: int = 200_000) -> np.ndarray:
    """1-D k-means on the first channel, initialised at the 10/50/90 % quantiles.

    The centres are fitted on a regular subsample of at most *max_samples* values (they are
    only the EM's starting point), then every voxel goes to its nearest centre."""
    v = x[:: max(1, x.shape[0] // max_samples), 0]
    c = np.quantile(v, np.linspace(0.1, 0.9, k))
    for _ in range(iterations):
        lab = np.argmin(np.abs(v[:, None] - c[None, :]), axis=1)
        new = np.array([v[lab == j].mean() if np.any(lab == j) else c[j] for j in range(k)])
        if np.allclose(new, c):
            break
        c = new
    return np.argmin(np.abs(x[:, :1] - c[None, :]), axis=1)


def _rowwise_max(a: np.ndarray) -> np.ndarray:
    """Maximum over the few columns of an (n, k) array (elementwise over columns: numpy's
    reduction along a short last axis is several times slower)."""
    out = a[:, 0].copy()
    for j in range(1, a.shape[1]):
        np.maximum(out, a[:, j], out=out)
    return out


def _mrf_posteriors(logp: np.ndarray, post_vol: np.ndarray, mask: np.ndarray, beta: float,
                    index: Optional[np.ndarray] = None) -> np.ndarray:
    """Mean-field E-step of the Potts prior: add ``beta`` times each class's neighbour
    posterior sum (26 neighbours, scaled by 6 / 26 so that beta is a 6-neighbour Potts
    weight) to the log-likelihoods *logp* (n_voxels, k), normalise, and write the
    posteriors back into *post_vol* (k, z, y, x) at *mask*. *index*: ``np.flatnonzero(mask)``
    when the caller has it. Returns the (n_voxels, k) posteriors; *logp* is modified in place."""
    idx = np.flatnonzero(mask) if index is None else index
    if beta > 0:
        def neighbours(j):
            # read at the mask's voxels only (flat indices: a boolean mask rescans the box)
            return np.take(ndi.uniform_filter(post_vol[j], size=3, mode="constant").reshape(-1), idx) * 27.0 \
                - np.take(post_vol[j].reshape(-1), idx)
        for j in range(logp.shape[1]):
            logp[:, j] += beta * (6.0 / 26.0) * neighbours(j)
    logp -= _rowwise_max(logp)[:, None]
    p = np.exp(logp)
    total = p[:, 0].copy()
    for j in range(1, p.shape[1]):
        total += p[:, j]
    p /= total[:, None]
    for j in range(logp.shape[1]):
        post_vol[j].reshape(-1)[idx] = p[:, j]
    return p


def classify_tissues(t1: sitk.Image, mask: sitk.Image, t2: Optional[sitk.Image] = None, *,
                     mrf_beta: float = 0.35, iterations: int = 12, tolerance: float = 1e-3,
                     pv_majority: bool = True, pv_iterations: int = 3,
                     order: Sequence[int] = (CSF_CLASS, GM_CLASS, WM_CLASS)) -> TissueResult:
    """Three-class (CSF, grey, white) Gaussian mixture with a mean-field Potts prior.

    Parameters
    ----------
    t1 : bias-corrected T1 (classes are ordered by T1 intensity: CSF darkest, WM brightest).
    mask : uint8 mask of the voxels to classify (intracranial volume or brain).
    t2 : optional second channel on the T1 grid (bias-corrected T2).
    mrf_beta : Potts interaction per neighbour (0: plain mixture). Applied to the sum of the
        26 neighbours' posteriors, normalised by 26 / 6 so that beta means the same as a
        6-neighbour Potts weight.
    iterations : maximum EM iterations; stops early when the means move by < *tolerance*
        (relative).
    pv_majority : after EM, label partial-volume voxels by majority (decision at the
        midpoints between class means, see the source), with *pv_iterations* mean-field
        passes of the Potts prior.

    Returns
    -------
    TissueResult on the T1 grid.
    """
    m_full = sitk.GetArrayViewFromImage(mask) > 0
    if not m_full.any():
        raise ValueError("the tissue mask is empty")
    box = bounding_box(m_full, 1)[0]
    m = m_full[box]
    chans = [sitk.GetArrayViewFromImage(t1)[box].astype(np.float32)]
    if t2 is not None:
        chans.append(sitk.GetArrayViewFromImage(t2)[box].astype(np.float32))
    x = np.stack([c[m] for c in chans], axis=1).astype(np.float64)
    scale = x.std(axis=0) + 1e-12
    offset = x.mean(axis=0)
    xn = (x - offset) / scale
    lab = _init_kmeans(xn)
    k, d = 3, xn.shape[1]
    means = np.array([xn[lab == j].mean(axis=0) for j in range(k)])
    covs = np.array([np.cov(xn[lab == j].T).reshape(d, d) + 1e-4 * np.eye(d) for j in range(k)])
    props = np.array([np.mean(lab == j) for j in range(k)])
    post_vol = np.zeros((k,) + m.shape, np.float32)
    for j in range(k):
        post_vol[j][m] = (lab == j)
    index = np.flatnonzero(m)
    n_it = 0
    for n_it in range(1, iterations + 1):
        # E-step: Gaussian likelihood x MRF prior (mean field over the 26-neighbourhood)
        logp = np.empty((xn.shape[0], k))
        for j in range(k):
            inv = np.linalg.inv(covs[j])
            diff = xn - means[j]
            maha = np.einsum("ni,ij,nj->n", diff, inv, diff)
            logp[:, j] = -0.5 * maha - 0.5 * np.log(np.linalg.det(covs[j])) + np.log(props[j] + 1e-12)
        p = _mrf_posteriors(logp, post_vol, m, mrf_beta, index)
        # M-step
        w = p.sum(axis=0) + 1e-12
        new_means = (p.T @ xn) / w[:, None]
        for j in range(k):
            diff = xn - new_means[j]
            covs[j] = (p[:, j, None] * diff).T @ diff / w[j] + 1e-4 * np.eye(d)
        props = w / w.sum()
        shift = np.max(np.abs(new_means - means))
        means = new_means
        if shift < tolerance:
            break
    # order classes by T1 mean: CSF < GM < WM
    rank = np.argsort(means[:, 0])
    if pv_majority:
        # partial volume: a voxel mixing two tissues has an intensity between their means and
        # belongs to the one that fills more than half of it, i.e. the nearer mean. Equal
        # (pooled pure-tissue) covariances and equal proportions put the decision at the
        # midpoints; the Potts prior still acts. The CSF class is left out of the pooling:
        # its variance holds the partial-volume voxels, not noise.
        shared = 0.5 * (covs[rank[1]] + covs[rank[2]])
        inv = np.linalg.inv(shared)
        for _ in range(pv_iterations):
            logp = np.empty((xn.shape[0], k))
            for j in range(k):
                diff = xn - means[j]
                logp[:, j] = -0.5 * np.einsum("ni,ij,nj->n", diff, inv, diff)
            _mrf_posteriors(logp, post_vol, m, mrf_beta, index)
    posteriors = np.zeros((3,) + m_full.shape, np.float32)
    for out_index, j in enumerate(rank):
        posteriors[out_index][box] = post_vol[j]
    classes = np.zeros(m_full.shape, np.uint8)
    classes[m_full] = (np.argmax(posteriors[:, m_full], axis=0) + 1).astype(np.uint8)
    out = sitk.GetImageFromArray(classes)
    out.CopyInformation(t1)
    means_u = means[rank] * scale + offset
    stds_u = np.sqrt(np.array([np.diag(covs[j]) for j in rank])) * scale
    return TissueResult(classes=out, posteriors=posteriors, means=means_u, stds=stds_u,
                        iterations=n_it)


def refine_grey_white(result: TissueResult, t1: sitk.Image, t2: sitk.Image, *,
                      mrf_beta: float = 0.35, pure_posterior: float = 0.97,
                      iterations: int = 4, em_iterations: int = 0,
                      pure_from: Optional[TissueResult] = None) -> TissueResult:
    """Split grey from white matter again with the T2 as a second channel.

    On T2 grey and white matter differ by about half the white-matter signal, on T1 by a
    fifth, so the T2 adds much of the evidence; but its grid is often coarser and partial
    volume with CSF spreads further on it, so CSF stays as the T1 mixture drew it and only
    the voxels of the grey and white classes are relabelled. Two Gaussians with one pooled
    covariance (the decision falls at the partial-volume midpoint, see
    :func:`classify_tissues`), means from the voxels the T1 mixture called pure
    (posterior >= *pure_posterior*), the two classes' proportions as priors (MAP), and
    *iterations* mean-field passes of the Potts prior of weight *mrf_beta*; the first
    *em_iterations* of them also re-fit means, covariance and proportions (EM). EM helps a
    noisy T1 whose "pure" voxels are unreliable (phantom at 9 % noise: GM 0.86 -> 0.90) but
    drifts on a blurred template T2 (MNI avg152: WM 0.83 -> 0.68), hence 0 by default.
    With a noisy T1 the voxels its mixture calls pure are picked by T1 noise as much as by
    tissue (pure GM too dark, pure WM too bright), which exaggerates the T1 contrast; the
    pure voxels are then taken from *pure_from*, a joint T1+T2 mixture (phantom at 9 % noise,
    40 % bias: WM 0.87 -> 0.90, GM 0.90 -> 0.92; at 3 % it is not used, it gives WM 0.94).

    Parameters
    ----------
    result : the T1 mixture (:func:`classify_tissues`).
    t1, t2 : the images it was computed on and the T2 on the same grid (bias-corrected).
    pure_from : optional mixture on the same grid (e.g. :func:`classify_tissues` on T1 and T2)
        whose confident grey and white voxels give the class means and covariance
        (default *result*); the relabelled region stays *result*'s grey and white matter.

    Returns
    -------
    TissueResult with new classes and GM/WM posteriors (CSF unchanged).
    """
    cls = sitk.GetArrayFromImage(result.classes)
    region = cls >= GM_CLASS
    if not region.any():
        return result
    box = bounding_box(region, 1)[0]
    m = region[box]
    c = cls[box][m]
    post_in = result.posteriors[:, box[0], box[1], box[2]]
    x = np.stack([sitk.GetArrayViewFromImage(img)[box][m].astype(np.float64) for img in (t1, t2)], axis=1)
    x = (x - x.mean(axis=0)) / (x.std(axis=0) + 1e-12)
    src = result if pure_from is None else pure_from
    c_src = sitk.GetArrayViewFromImage(src.classes)[box][m]
    pure = [(c_src == j) & (src.posteriors[j - 1][box][m] >= pure_posterior) for j in (GM_CLASS, WM_CLASS)]
    if min(int(p.sum()) for p in pure) < 50:
        return result
    means = [x[p].mean(axis=0) for p in pure]
    inv = np.linalg.inv(0.5 * (np.cov(x[pure[0]].T) + np.cov(x[pure[1]].T)) + 1e-6 * np.eye(2))
    log_prior = np.log(np.array([np.mean(c == GM_CLASS), np.mean(c == WM_CLASS)]) + 1e-12)
    post_vol = np.zeros((2,) + m.shape, np.float32)
    post_vol[0][m] = c == GM_CLASS
    post_vol[1][m] = c == WM_CLASS
    index = np.flatnonzero(m)
    p = None
    for it in range(iterations):
        logp = np.stack([-0.5 * np.einsum("ni,ij,nj->n", x - mu, inv, x - mu) for mu in means], axis=1)
        p = _mrf_posteriors(logp + log_prior, post_vol, m, mrf_beta, index)
        if it < em_iterations:
            # M-step: means, pooled covariance and proportions from the posteriors
            w = p.sum(axis=0) + 1e-12
            means = [(p[:, j] @ x) / w[j] for j in range(2)]
            cov = sum((p[:, j, None] * (x - means[j])).T @ (x - means[j]) for j in range(2)) / w.sum()
            inv = np.linalg.inv(cov + 1e-6 * np.eye(2))
            log_prior = np.log(w / w.sum())
    tissue_mass = post_in[GM_CLASS - 1][m] + post_in[WM_CLASS - 1][m]
    posteriors = result.posteriors.copy()
    sub = posteriors[:, box[0], box[1], box[2]]
    sub[GM_CLASS - 1][m] = p[:, 0] * tissue_mass
    sub[WM_CLASS - 1][m] = p[:, 1] * tissue_mass
    new = cls.copy()
    new[box][m] = np.where(p[:, 1] > p[:, 0], WM_CLASS, GM_CLASS)
    out = sitk.GetImageFromArray(new)
    out.CopyInformation(result.classes)
    return TissueResult(classes=out, posteriors=posteriors, means=result.means, stds=result.stds,
                        iterations=result.iterations)
