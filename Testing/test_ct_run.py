"""The skull from a CT, end to end on the phantom: the CT registered to the T1 as `brainmesh run
--ct` registers it (Mattes MI through the soft-tissue window), then the compartments with the
CT's bone (docs/DESIGN.md: `brainmesh run ... --ct IMG`)."""

import json

import numpy as np
import pytest
import SimpleITK as sitk

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.progress import silent
from BrainMeshLib.core.run_paths import RunPaths
from BrainMeshLib.workflow.pipeline import _register_modality, run_compartments
from test_ct import dice, true_transform


@pytest.fixture(scope="module")
def ct_run(phantom_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ct_run")
    layout = RunPaths(out)
    _register_modality(phantom_dir / "T1.nii.gz", phantom_dir / "CT.nii.gz", "CT", out, silent())
    t2_tfm = out / "T2_true.tfm"
    sitk.WriteTransform(true_transform(phantom_dir, "T2"), str(t2_tfm))
    run_compartments(phantom_dir / "T1.nii.gz", phantom_dir / "T2.nii.gz", out, progress=silent(),
                     t2_transform=t2_tfm, ct=phantom_dir / "CT.nii.gz", ct_transform=layout.transform("CT"))
    return {"out": out, "layout": layout, "phantom": phantom_dir}


def test_the_ct_registers_to_the_t1_within_a_fifth_of_a_millimetre(ct_run):
    """A skull from a CT is only as good as its registration: over the head's voxels the found
    transform is within 0.2 mm of the truth on average, 0.4 mm at worst (through the CT's
    soft-tissue window; docs/ct.md)."""
    found = sitk.ReadTransform(str(ct_run["layout"].transform("CT")))
    true = true_transform(ct_run["phantom"], "CT")
    truth = sitk.ReadImage(str(ct_run["phantom"] / "truth" / "labels.nii.gz"))
    idx = np.argwhere(sitk.GetArrayViewFromImage(truth) > 0)[::400]
    pts = [truth.TransformIndexToPhysicalPoint([int(i) for i in p[::-1]]) for p in idx]
    err = np.array([np.linalg.norm(np.subtract(found.TransformPoint(p), true.TransformPoint(p))) for p in pts])
    assert err.mean() <= 0.2 and err.max() <= 0.4, f"CT registration error {err.mean():.2f} mm mean, {err.max():.2f} max"
    record = json.loads(ct_run["layout"].transform("CT").with_suffix(".json").read_text(encoding="utf-8"))
    assert record.get("better_than_identity", True)
    on_t1 = sitk.ReadImage(str(ct_run["layout"].on_t1("CT")))
    assert float(np.min(sitk.GetArrayViewFromImage(on_t1))) <= -1000, "CT_on_T1 is not in Hounsfield units"


def test_the_skull_and_scalp_from_the_ct_match_the_truth(ct_run):
    """The issue's target: the skull from the CT, Dice >= 0.97 against the truth; the scalp
    (its outline from the CT too) >= 0.97, the cranial cavity >= 0.99, and the brain labels
    as good as from the MRI alone (grey and white matter >= 0.95)."""
    lab = sitk.GetArrayFromImage(sitk.ReadImage(str(ct_run["layout"].labels)))
    truth = sitk.GetArrayFromImage(sitk.ReadImage(str(ct_run["phantom"] / "truth" / "labels.nii.gz")))
    tissue = ~np.isin(truth, (L.ARTERIES, L.VEINS))
    scores = {v: dice((lab == v) & tissue, (truth == v) & tissue) for v in (L.SCALP, L.SKULL, L.GREY_MATTER, L.WHITE_MATTER)}
    assert scores[L.SKULL] >= 0.97, f"skull from the CT: Dice {scores[L.SKULL]:.4f}"
    assert scores[L.SCALP] >= 0.97, f"scalp: Dice {scores[L.SCALP]:.4f}"
    assert min(scores[L.GREY_MATTER], scores[L.WHITE_MATTER]) >= 0.95, scores
    ic = dice(np.isin(lab, L.INTRACRANIAL) & tissue, np.isin(truth, L.INTRACRANIAL) & tissue)
    assert ic >= 0.99, f"cranial cavity: Dice {ic:.4f}"


def test_the_quality_record_says_the_skull_came_from_the_ct(ct_run):
    quality = json.loads(ct_run["layout"].quality.read_text(encoding="utf-8"))
    assert quality["skull_source"] == "CT"
