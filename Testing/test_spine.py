"""The spine on the phantom: `brainmesh phantom --spine` then `brainmesh spine` on its four
stations, measured against the phantom's truth (one phantom and one run for the module).

The paper's Fig. 7 and Table 1: the spinal CSF from T2 stations joins the cranial CSF into one
space; a station left misplaced, a cord lost where the CSF ring is thin, or a spinal CSF cut
off from the cranium at the foramen magnum would each break a whole-neuraxis CSF model.
"""

import hashlib
import json

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage

from BrainMeshLib.cli import main
from BrainMeshLib.core import labels as L
from BrainMeshLib.io.tables import read_table_tsv
from BrainMeshLib.io.vtkio import read_mesh
from BrainMeshLib.surfaces.checks import check_surfaces

pytestmark = pytest.mark.slow

SPACING_MM = 1.5


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The phantom with its spine (seed 0, 1.5 mm) and `brainmesh spine` on its four stations."""
    root = tmp_path_factory.mktemp("spine")
    ph, out = root / "phantom", root / "out"
    assert main(["phantom", "--quiet", "--out", str(ph), "--spacing", str(SPACING_MM), "--spine"]) == 0
    stations = [str(ph / "spine" / f"T2_station{k}.nii.gz") for k in range(1, 5)]
    assert main(["spine", "--quiet", "--stations", *stations, "--out", str(out)]) == 0
    truth = json.loads((ph / "spine" / "truth" / "stations.json").read_text(encoding="utf-8"))
    return ph, out, truth


def _on(image_path, reference: sitk.Image) -> np.ndarray:
    """A truth image of the stitched lattice resampled (nearest) onto *reference*."""
    return sitk.GetArrayFromImage(sitk.Resample(sitk.ReadImage(str(image_path)), reference, sitk.Transform(),
                                                sitk.sitkNearestNeighbor, 0))


def test_every_station_is_put_back_and_its_gain_matched(run):
    """Table offsets of up to 3 mm per axis and gains of 0.8-1.3: every station's correction
    within 0.5 mm of the truth, its gain within 5 %."""
    _ph, out, truth = run
    side = json.loads((out / "stitched_T2.json").read_text(encoding="utf-8"))
    g0 = truth["stations"][0]["gain"]
    for found, true in zip(side["stations"], truth["stations"]):
        miss = float(np.linalg.norm(np.subtract(found["correction_mm"], true["correction_mm"])))
        assert miss <= 0.5, f"station {true['station']}: {miss:.3f} mm from its true position"
        assert abs(found["gain"] * true["gain"] / g0 - 1) <= 0.05, (found, true)


def test_cord_and_spinal_csf_match_the_truth(run):
    """Dice >= 0.85 for the cord and the spinal CSF, spinal CSF volume within 5 %."""
    ph, out, _truth = run
    found_img = sitk.ReadImage(str(out / "spine_labels.nii.gz"))
    found = sitk.GetArrayFromImage(found_img)
    truth = _on(ph / "spine" / "truth" / "labels.nii.gz", found_img)
    assert set(np.unique(found).tolist()) == {0, L.SPINAL_CORD, L.SPINAL_CSF}
    for value in (L.SPINAL_CORD, L.SPINAL_CSF):
        a, b = found == value, truth == value
        dice = 2 * (a & b).sum() / (a.sum() + b.sum())
        assert dice >= 0.85, f"{L.SPINE_BY_VALUE[value].name}: Dice {dice:.3f}"
    a, b = (found == L.SPINAL_CSF).sum(), (truth == L.SPINAL_CSF).sum()
    assert abs(a / b - 1) <= 0.05, f"spinal CSF {a} voxels against {b} true"


def test_biometrics_give_the_spinal_csf_against_the_paper_and_the_cord_length(run):
    """biometrics.tsv: spinal_csf volume with the paper's reference (103 mL +-50 %), within 5 %
    of the truth; the cord's length within 5 % of the true foramen-to-conus length."""
    _ph, out, truth = run
    rows = {(r["structure"], r["quantity"]): r for r in read_table_tsv(out / "biometrics.tsv").rows()}
    csf = rows[("spinal_csf", "volume")]
    assert float(csf["reference_low"]) <= 103.0 <= float(csf["reference_high"]) and csf["status"] == "in-range"
    assert abs(float(csf["value"]) / truth["volumes_ml"]["spinal_csf"] - 1) <= 0.05, csf
    length = float(rows[("spinal_cord", "length")]["value"])
    assert abs(length / truth["cord_length_mm"] - 1) <= 0.05, length
    assert float(rows[("spinal_cord", "cross_section_max")]["value"]) > float(
        rows[("spinal_cord", "cross_section_median")]["value"]), "no cervical enlargement"
    profile = read_table_tsv(out / "spine_profile.tsv")
    assert len(profile.rows()) > 300


def test_surfaces_are_closed_nested_and_intersection_free(run):
    """spinal_csf.vtp (the dural sac) and spinal_cord.vtp: closed, manifold, no self- or mutual
    intersection, the cord inside the sac (checked as the head's CSF and grey matter)."""
    _ph, out, _truth = run
    surf = {"csf": read_mesh(out / "surfaces" / "spinal_csf.vtp"),
            "grey_matter": read_mesh(out / "surfaces" / "spinal_cord.vtp")}
    report = check_surfaces(surf)
    assert report["ok"], report["problems"]
    for name, r in report["surfaces"].items():
        assert r["boundary_edges"] == 0 and r["self_intersections"] == 0, (name, r)


def test_spinal_and_cranial_csf_are_one_space_at_the_foramen_magnum(run):
    """With the brain station, the spinal CSF found reaches the foramen magnum and touches the
    cranial CSF there: found spinal CSF and true cranial CSF are one connected space."""
    ph, out, truth = run
    found_img = sitk.ReadImage(str(out / "spine_labels.nii.gz"))
    csf = sitk.GetArrayFromImage(found_img) == L.SPINAL_CSF
    cranial = _on(ph / "spine" / "truth" / "cranial_csf.nii.gz", found_img) > 0
    # the phantom's ventricles are closed cavities: the cranial CSF space is its largest component
    clab, _ = ndimage.label(cranial)
    space = clab == int(np.argmax(np.bincount(clab.ravel())[1:])) + 1
    lab, _ = ndimage.label(csf | space)
    assert np.unique(lab[csf | space]).size == 1, "spinal and cranial CSF are not one connected space"
    touching = ndimage.binary_dilation(csf) & cranial
    assert touching.sum() >= 20, f"spinal CSF touches the cranial CSF at only {touching.sum()} voxels"
    # where they touch: at the foramen magnum (within 5 mm in height)
    z_touch = np.mean([found_img.TransformIndexToPhysicalPoint([int(i) for i in p[::-1]])[2]
                       for p in np.argwhere(touching)])
    assert abs(z_touch - truth["foramen_magnum_mm"][2]) <= 5.0, (z_touch, truth["foramen_magnum_mm"])
    rows = {(r["structure"], r["quantity"]): r for r in read_table_tsv(out / "biometrics.tsv").rows()}
    assert int(rows[("spinal_csf", "joins_cranial_csf")]["value"]) == 1


def test_without_the_brain_station_the_canal_does_not_claim_the_cranium(run):
    """The spine stations alone (no brain): the canal is found and does not open into a cranium."""
    from BrainMeshLib.segmentation.spine import segment_spine
    ph, out, truth = run
    img = sitk.ReadImage(str(out / "stitched_T2.nii.gz"))
    below = truth["foramen_magnum_mm"][2] - 80.0
    k = int(img.TransformPhysicalPointToIndex([0.0, 0.0, below])[2])
    cut = img[:, :, :k]
    result = segment_spine(cut)
    assert not result.reaches_cranium and result.foramen_magnum_mm is None
    assert (sitk.GetArrayViewFromImage(result.labels) == L.SPINAL_CSF).sum() > 1000


def test_the_phantom_spine_is_adult_sized(run):
    """The truth itself: spinal CSF 81-113 mL (Edsbagge 2011's mean to Hsu 2015's measure),
    the cord ending at the conus at L1-L2, 40-48 cm below the foramen magnum."""
    _ph, _out, truth = run
    assert 81.0 <= truth["volumes_ml"]["spinal_csf"] <= 113.0, truth["volumes_ml"]
    assert 400.0 <= truth["cord_length_mm"] <= 480.0
    levels = truth["levels"]
    assert levels["L1"] < truth["cord_length_mm"] < levels["L2"] + 27.0


def _digests(folder):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_the_spine_option_leaves_the_head_phantom_unchanged(tmp_path):
    """--spine only adds spine/: every file of the head phantom keeps its bytes."""
    from BrainMeshLib.phantom.writer import write_phantom
    write_phantom(tmp_path / "a", seed=3, spacing_mm=4.0)
    write_phantom(tmp_path / "b", seed=3, spacing_mm=4.0, spine=True)
    a, b = _digests(tmp_path / "a"), _digests(tmp_path / "b")
    assert {k: v for k, v in b.items() if not k.startswith("spine/")} == a
    assert {"spine/T2_station1.nii.gz", "spine/T2_station4.nii.gz", "spine/truth/labels.nii.gz",
            "spine/truth/stations.json"} <= set(b)
