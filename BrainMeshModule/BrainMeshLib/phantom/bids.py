"""A synthetic BIDS dataset of phantom heads (tests, benchmarks, trying ``brainmesh bids``).

Each subject is the digital head phantom with its own seed, its images under BIDS names
(``anat/sub-<L>_T1w.nii.gz``, ``_T2w``, ``_acq-tof_angio`` (MRA), ``_acq-mrv_angio`` (MRV));
a *broken* subject's T1 is noise on the phantom's T1 grid (no head: the run refuses it).
"""

import json
import shutil
import tempfile
from pathlib import Path
from typing import Dict, Iterable, Optional

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.io.imageio import write_image
from BrainMeshLib.phantom.writer import write_phantom

#: phantom file -> BIDS suffix (with its entities)
BIDS_NAMES = {"T1": "T1w", "T2": "T2w", "MRA": "acq-tof_angio", "MRV": "acq-mrv_angio"}


def write_bids_dataset(root: Path, subjects: Dict[str, int], spacing_mm: float = 4.0,
                       modalities: Iterable[str] = ("T1", "T2"), broken: Iterable[str] = (),
                       session: Optional[str] = None, progress: Optional[Progress] = None) -> Path:
    """Write a BIDS dataset at *root*: one phantom per subject (label -> seed) with *modalities*
    (T1, T2, MRA, MRV); subjects in *broken* get a noise T1. *session*: a ``ses-`` level."""
    root = Path(root)
    progress = progress or silent()
    modalities, broken = list(modalities), set(broken)
    write_text(root / "dataset_description.json",
               json.dumps({"Name": "BrainMesh phantom cohort", "BIDSVersion": "1.9.0", "DatasetType": "raw"}) + "\n")
    write_text(root / "participants.tsv", "participant_id\n" + "".join(f"sub-{s}\n" for s in sorted(subjects)))
    for i, (label, seed) in enumerate(sorted(subjects.items())):
        progress(i / len(subjects), f"sub-{label}")
        anat = root / f"sub-{label}" / (f"ses-{session}" if session else "") / "anat"
        prefix = f"sub-{label}" + (f"_ses-{session}" if session else "")
        with tempfile.TemporaryDirectory() as tmp:
            paths = write_phantom(Path(tmp), seed=seed, spacing_mm=spacing_mm)
            for m in modalities:
                anat.mkdir(parents=True, exist_ok=True)
                target = anat / f"{prefix}_{BIDS_NAMES[m]}.nii.gz"
                if m == "T1" and label in broken:
                    write_image(noise_like(sitk.ReadImage(str(paths["T1"])), seed), target)
                else:
                    shutil.copyfile(paths[m], target)
    progress(1.0, f"{len(subjects)} subjects in {root}")
    return root


def noise_like(image: sitk.Image, seed: int) -> sitk.Image:
    """Uniform noise with *image*'s grid and value range: a scan of nothing."""
    arr = sitk.GetArrayViewFromImage(image)
    rng = np.random.default_rng(seed)
    out = sitk.GetImageFromArray(rng.uniform(0, float(arr.max()), arr.shape).astype(np.float32))
    out.CopyInformation(image)
    return out
