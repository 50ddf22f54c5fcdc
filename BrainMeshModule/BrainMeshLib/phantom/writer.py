"""The digital head phantom: T1, T2, TOF-MRA and MRV of a procedural adult head, with its truth.

A head is drawn from the seed (:mod:`.phantom_anatomy`: nested scalp, skull, CSF, folded
cortex, white matter, ventricles; :mod:`.phantom_vessels`: arterial and venous trees),
rasterized on a grid twice as fine as the T1 and imaged four times (:mod:`.phantom_mri`),
each modality on its own grid and rigidly misaligned from the T1 by a known transform.
The truth written beside the images is what every stage of BrainMesh is measured against:
labels on the T1 grid, the transforms, and the vessel centerlines with radii.

A CT (Hounsfield units, :mod:`.ct`) is written beside them, on its own grid and misaligned
the same way; its random draws come from generators of their own, so the MR images and the
truth are the same with it as they were without it.

Same seed and options give byte-identical files. Grids at ``spacing_mm`` s (default 1):
T1 s isotropic; T2 s x s x 1.5 s; MRA slab 0.4 s x 0.4 s x 0.6 s; MRV 0.5 s x s x 0.5 s;
CT 0.75 s x 0.75 s x s.
"""

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.imageio import write_image
from BrainMeshLib.phantom.anatomy import Grid, draw_anatomy, enforce_nesting, label_map
from BrainMeshLib.phantom.ct import CT_HU, simulate_ct
from BrainMeshLib.phantom.mri import SEQUENCES, TISSUE, simulate
from BrainMeshLib.phantom.spine import write_spine
from BrainMeshLib.phantom.vessels import VEIN, build_vessels, centerlines_polydata
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.io.vtkio import write_mesh

MODALITIES = ("T1", "T2", "MRA", "MRV")
#: voxel size of each modality at spacing_mm = 1 (x, y, z), mm
BASE_SPACING_MM = {"T1": (1.0, 1.0, 1.0), "T2": (1.0, 1.0, 1.5),
                   "MRA": (0.4, 0.4, 0.6), "MRV": (0.5, 1.0, 0.5), "CT": (0.75, 0.75, 1.0)}
#: the CT's field of view: the head box grown by this (mm)
CT_MARGIN_MM = 10.0
#: physical position (LPS, mm) of the head centre in the T1 scanner frame
HEAD_CENTER_MM = (1.5, -14.0, 22.0)
#: MRA slab in head coordinates (circle of Willis and the branches above it)
MRA_SLAB_MM = ((-68.0, -90.0, -64.0), (68.0, 90.0, 30.0))
MAX_ROTATION_DEG, MAX_TRANSLATION_MM = 10.0, 10.0
NOISE_RANGE, BIAS_RANGE, SPACING_RANGE_MM = (0.0, 0.25), (0.0, 0.6), (0.75, 4.0)
#: below this T1 spacing the anatomy is rasterized on the T1 grid itself (memory), not twice finer
FINE_FACTOR_MIN_SPACING_MM = 0.95


@dataclass
class Phantom:
    """An in-memory phantom: images per modality, truth labels, transforms, centerlines."""
    images: Dict[str, sitk.Image]
    labels: sitk.Image
    transforms: Dict[str, dict]
    centerlines: object              # vtkPolyData, T1 physical (LPS) mm
    info: dict


def _check(seed, spacing_mm, noise, bias) -> float:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed {seed!r}: must be a non-negative integer")
    s = 1.0 if spacing_mm is None else spacing_mm
    try:
        s = float(s)
    except (TypeError, ValueError):
        raise InputError(f"spacing {spacing_mm!r} mm: not a number") from None
    if not (np.isfinite(s) and SPACING_RANGE_MM[0] <= s <= SPACING_RANGE_MM[1]):
        raise InputError(f"spacing {spacing_mm} mm: must be between {SPACING_RANGE_MM[0]} and "
                         f"{SPACING_RANGE_MM[1]} mm")
    for name, v, (lo, hi) in (("noise", noise, NOISE_RANGE), ("bias", bias, BIAS_RANGE)):
        try:
            ok = lo <= float(v) <= hi
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise InputError(f"{name} {v!r}: must be a fraction between {lo} and {hi}")
    return s


def _rotation(axis, angle_rad) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * (k @ k)


def draw_transform(rng: np.random.Generator, center_mm) -> dict:
    """A rigid transform (T1 physical -> modality physical) about the head centre."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(4.0, MAX_ROTATION_DEG)
    tdir = rng.normal(size=3)
    t = tdir / np.linalg.norm(tdir) * rng.uniform(4.0, MAX_TRANSLATION_MM)
    R = _rotation(axis, np.radians(angle))
    c = np.asarray(center_mm, float)
    m = np.eye(4)
    m[:3, :3] = R
    m[:3, 3] = c + t - R @ c
    return {"matrix": np.round(m, 12).tolist(), "rotation_deg": round(float(angle), 9),
            "rotation_axis": np.round(axis, 12).tolist(), "translation_mm": np.round(t, 9).tolist(),
            "center_mm": list(map(float, c))}


def _grid_around(center, lo, hi, spacing) -> Grid:
    spacing = tuple(round(float(s), 6) for s in spacing)
    size = tuple(int(np.ceil((hi[i] - lo[i]) / spacing[i])) + 1 for i in range(3))
    origin = tuple(round(float(center[i] + lo[i]), 4) for i in range(3))
    return Grid(origin, spacing, size)


def make_phantom(seed: int = 0, spacing_mm: Optional[float] = None, noise: float = 0.03,
                 bias: float = 0.20, progress: Optional[Progress] = None) -> Phantom:
    """Build the phantom in memory (see :func:`write_phantom` for the parameters).

    Returns
    -------
    Phantom: images (int16 sitk.Image per modality, reference tissue = 1000), labels (uint8
    on the T1 grid), transforms (T1 -> modality, 4x4 "matrix" and its parts), centerlines
    (vtkPolyData, T1 physical LPS mm), info (the content of truth/phantom.json).
    """
    s = _check(seed, spacing_mm, noise, bias)
    progress = progress or silent()
    rng = np.random.default_rng(seed)
    an = draw_anatomy(rng)
    c0 = np.array(HEAD_CENTER_MM)
    transforms = {"T1": {"matrix": np.eye(4).tolist(), "rotation_deg": 0.0, "rotation_axis": [0.0, 0.0, 1.0],
                         "translation_mm": [0.0, 0.0, 0.0], "center_mm": list(map(float, c0))}}
    for m in MODALITIES[1:]:
        transforms[m] = draw_transform(rng, c0)
    graph = build_vessels(an, rng)
    # the CT's draws from generators of its own: the MR phantom stays as it was without it
    transforms["CT"] = draw_transform(np.random.default_rng([seed, 2000]), c0)
    progress(0.05, "vessel trees")

    lo, hi = an.head_box()
    t1 = _grid_around(c0, lo, hi, np.array(BASE_SPACING_MM["T1"]) * s)
    k = 2 if s >= FINE_FACTOR_MIN_SPACING_MM else 1
    fine = Grid(t1.origin, tuple(round(x / k, 6) for x in t1.spacing), tuple(k * (n - 1) + 1 for n in t1.size))
    fine_head = Grid(tuple(o - c for o, c in zip(fine.origin, c0)), fine.spacing, fine.size)
    vessel_tubes = [(seg.points, seg.radius_mm, L.VEINS if seg.type == VEIN else L.ARTERIES)
                    for seg in graph.segments]
    fine_labels = label_map(an, fine_head, vessel_tubes,
                            progress=lambda f, msg="": progress(0.05 + 0.4 * f, msg))
    truth = fine_labels[::k, ::k, ::k].copy()
    truth = enforce_nesting(truth)
    progress(0.5, "truth labels")

    # each modality's field of view, in its own scanner frame around the moved head centre;
    # T2 padded for the rotation, MRA a slab, MRV the cranial cavity (an ellipsoid barely
    # widens when rotated by 10 degrees)
    grids = {"T1": t1}
    clo, chi = an.cavity_box()
    boxes = {"T2": (lo - 14.0, hi + 14.0), "MRA": MRA_SLAB_MM, "MRV": (clo - 6.0, chi + 6.0)}
    for m in MODALITIES[1:]:
        mat = np.array(transforms[m]["matrix"])
        centre = mat[:3, :3] @ c0 + mat[:3, 3]
        blo, bhi = (np.asarray(b, float) for b in boxes[m])
        grids[m] = _grid_around(centre, blo, bhi, np.array(BASE_SPACING_MM[m]) * s)
    tubes_t1 = [(seg.points + c0, seg.radius_mm, seg.type) for seg in graph.segments]
    # TOF keeps signal in the posterior SSS (slow in-plane flow near the torcula): last two segments
    n_sss = sum(seg.name.startswith("SSS_") for seg in graph.segments)
    sss = [seg.name.startswith("SSS_") and int(seg.name[4:]) > n_sss - 2 for seg in graph.segments]
    images = {}
    for i, m in enumerate(MODALITIES):
        mrng = np.random.default_rng([seed, 1000 + i])
        images[m] = simulate(m, fine_labels, fine, grids[m], np.array(transforms[m]["matrix"]),
                             tubes_t1, sss, mrng, noise, bias)
        progress(0.55 + 0.1 * i, f"{m} image")
    mat = np.array(transforms["CT"]["matrix"])
    grids["CT"] = _grid_around(mat[:3, :3] @ c0 + mat[:3, 3], lo - CT_MARGIN_MM, hi + CT_MARGIN_MM,
                               np.array(BASE_SPACING_MM["CT"]) * s)
    images["CT"] = simulate_ct(fine_labels, fine, grids["CT"], mat, np.random.default_rng([seed, 2001]), noise)
    progress(0.95, "CT image")
    del fine_labels
    labels_img = t1.to_image(truth)
    centerlines = centerlines_polydata(graph, offset=c0)
    voxel_ml = float(np.prod(t1.spacing)) / 1000.0
    counts = np.bincount(truth.ravel(), minlength=11)
    info = {
        "description": "BrainMesh digital head phantom (procedural adult head); truth for every stage",
        "seed": int(seed), "spacing_mm": s, "noise": float(noise), "bias": float(bias),
        "head_center_mm": list(map(float, c0)),
        "coordinates": "LPS millimetres (ITK physical space); transforms map T1 points to modality points",
        "grids": {m: {"origin_mm": list(g.origin), "spacing_mm": list(g.spacing), "size": list(g.size),
                      "direction": [1, 0, 0, 0, 1, 0, 0, 0, 1]} for m, g in grids.items()},
        "fine_grid_spacing_mm": list(fine.spacing),
        "sequences": {m: dict(zip(("kind", "TR_ms", "TE_ms", "flip_deg"), v)) for m, v in SEQUENCES.items()},
        "tissue_pd_t1_t2_t2star_ms": {L.BY_VALUE[v].name if v else "background": list(p)
                                      for v, p in TISSUE.items()},
        "ct_hounsfield_units": {L.BY_VALUE[v].name if v else "background": hu for v, hu in CT_HU.items()},
        "volumes_ml": {L.BY_VALUE[v].name: round(float(counts[v]) * voxel_ml, 3) for v in range(1, 11)},
        "n_segments": len(graph.segments),
        "arterial_inlets": ["R_ICA", "L_ICA", "basilar"],
        "venous_outlets": ["R_sigmoid", "L_sigmoid"],
        "inlet_outlet_end": "the start point of an inlet segment, the end point of an outlet segment",
        "tof_bright_veins": [seg.name for seg, b in zip(graph.segments, sss) if b],
        "noise_reference": "sigma = noise x white-matter signal (T1, T2) or inflow blood signal (MRA, MRV)",
    }
    progress(1.0, "phantom ready")
    return Phantom(images, labels_img, transforms, centerlines, info)


def write_phantom(out_dir, seed: int = 0, spacing_mm: Optional[float] = None, noise: float = 0.03,
                  bias: float = 0.20, progress: Optional[Progress] = None, spine: bool = False) -> Dict[str, Path]:
    """Write the phantom and its truth to *out_dir*; return the written paths by key.

    Parameters
    ----------
    out_dir : folder (created); receives T1/T2/MRA/MRV/CT.nii.gz and truth/.
    seed : non-negative integer; same seed and options -> byte-identical files.
    spacing_mm : T1 voxel size in mm (default 1.0, allowed 0.75-4); every grid scales with it.
    noise : Rician noise sigma as a fraction of the reference signal (0-0.25, default 0.03).
    bias : bias-field amplitude, fraction (0-0.6, default 0.20).
    progress : :class:`~BrainMeshLib.core.progress.Progress` (default silent).
    spine : also write spine/ (four T2 stations and their truth, :mod:`.spine`).

    Returns
    -------
    dict: "T1", "T2", "MRA", "MRV", "CT", "labels", "transforms", "centerlines", "info" -> Path
    (with *spine* also the keys of :func:`~BrainMeshLib.phantom.spine.write_spine`).
    """
    _check(seed, spacing_mm, noise, bias)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    progress = progress or silent()
    ph = make_phantom(seed, spacing_mm, noise, bias, progress=progress.sub("phantom", 0.0, 0.9))
    paths = {}
    for m in MODALITIES + ("CT",):
        paths[m] = write_image(ph.images[m], out / f"{m}.nii.gz")
    truth = out / "truth"
    paths["labels"] = write_image(ph.labels, truth / "labels.nii.gz")
    paths["transforms"] = write_text(truth / "transforms.json",
                                     json.dumps(ph.transforms, indent=2, sort_keys=True) + "\n")
    paths["centerlines"] = write_mesh(ph.centerlines, truth / "centerlines.vtp")
    paths["info"] = write_text(truth / "phantom.json", json.dumps(ph.info, indent=2, sort_keys=True) + "\n")
    if spine:   # the spine's draws use their own generators: the files above do not change
        paths.update(write_spine(out / "spine", ph.labels, seed=seed, spacing_mm=ph.info["spacing_mm"],
                                 noise=noise, head_center_mm=HEAD_CENTER_MM,
                                 progress=progress.sub("spine", 0.9, 1.0)))
    progress(1.0, f"phantom written to {out}")
    return paths
