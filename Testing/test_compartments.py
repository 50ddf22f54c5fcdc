"""Compartment segmentation: scalp, skull, CSF with ventricles, grey and white matter.

Accuracy is measured against truth: the digital phantom's labels (Dice, ventricle volumes)
and real masks (Seg3D intracranial and skull masks, SPM grey/white priors). Each
segmentation runs once per module (fixtures) and many properties are checked on it.
Phantom Dice is computed outside the truth's vessel lumen (labels 9, 10): the vessel stage
labels those voxels and overrides tissue there.
"""

import numpy as np
import pytest
import SimpleITK as sitk

from conftest import true_t2_transform
from BrainMeshLib.core import labels as L
from BrainMeshLib.segmentation.compartments import CompartmentOptions, merge_disjoint, segment_compartments
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.core.progress import silent

COMPARTMENTS = {"scalp": (L.SCALP,), "skull": (L.SKULL,), "all CSF": L.ALL_CSF,
                "grey matter": (L.GREY_MATTER,), "white matter": (L.WHITE_MATTER,)}


def dice(a: np.ndarray, b: np.ndarray) -> float:
    return 2.0 * np.count_nonzero(a & b) / max(1, np.count_nonzero(a) + np.count_nonzero(b))


def _segment_phantom(folder):
    t1 = sitk.ReadImage(str(folder / "T1.nii.gz"), sitk.sitkFloat32)
    t2 = sitk.ReadImage(str(folder / "T2.nii.gz"), sitk.sitkFloat32)
    result = segment_compartments(t1, t2, t2_to_t1=true_t2_transform(folder), progress=silent())
    truth = sitk.GetArrayFromImage(sitk.ReadImage(str(folder / "truth" / "labels.nii.gz")))
    return result, truth


@pytest.fixture(scope="module")
def phantom(segmented_phantom):
    return segmented_phantom


@pytest.fixture(scope="module")
def noisy_phantom(tmp_path_factory):
    from BrainMeshLib.phantom.writer import write_phantom
    out = tmp_path_factory.mktemp("noisy_phantom")
    write_phantom(out, seed=1, spacing_mm=1.5, noise=0.09, bias=0.40, progress=silent())
    return _segment_phantom(out)


def _phantom_dices(result, truth):
    lab = sitk.GetArrayViewFromImage(result.labels)
    tissue = ~np.isin(truth, (L.ARTERIES, L.VEINS))
    return {name: dice(np.isin(lab, v) & tissue, np.isin(truth, v) & tissue)
            for name, v in COMPARTMENTS.items()}


# ------------------------------------------------------------------ naming the ventricles

def _named_csf(labels: sitk.Image) -> sitk.Image:
    """The CSF of a label map named again by split_ventricles (grey + white as parenchyma)."""
    from BrainMeshLib.segmentation.csf import split_ventricles
    arr = sitk.GetArrayFromImage(labels)
    csf = np.isin(arr, L.ALL_CSF)
    named = split_ventricles(csf, np.isin(arr, (L.GREY_MATTER, L.WHITE_MATTER)),
                             np.isin(arr, L.INTRACRANIAL), labels.GetSpacing(),
                             direction=labels.GetDirection())
    arr[csf] = named[csf]
    out = sitk.GetImageFromArray(arr)
    out.CopyInformation(labels)
    return out


@pytest.fixture(scope="module")
def phantom_tissue(phantom_dir):
    """The phantom's true labels with the vessel voxels given to the tissue around them, as
    the compartments stage sees the head (it labels no vessels)."""
    from BrainMeshLib.surfaces.fields import tissue_map
    truth = sitk.ReadImage(str(phantom_dir / "truth" / "labels.nii.gz"), sitk.sitkUInt8)
    out = sitk.GetImageFromArray(tissue_map(sitk.GetArrayFromImage(truth), np.array(truth.GetSpacing())[::-1]))
    out.CopyInformation(truth)
    return out


@pytest.mark.parametrize("order", ["RAS", "PIR"])
def test_the_ventricles_are_named_alike_whatever_the_voxel_order_of_the_file(phantom_tissue, order):
    """A NIfTI stored right-to-left and anterior-first (RAS-wise, as dcm2niix and the Seg3D
    head write them) or with permuted axes is the same head: the ventricles must be found
    where they are in the patient, not where the array's indices point (the fourth
    ventricle, behind the brainstem, was looked for in front of it)."""
    truth = sitk.GetArrayFromImage(phantom_tissue)
    reference = sitk.GetArrayFromImage(_named_csf(phantom_tissue))
    stored = sitk.DICOMOrient(phantom_tissue, order)
    assert not np.allclose(stored.GetDirection(), np.eye(3).ravel()), "the test grid is not reoriented"
    back = sitk.GetArrayFromImage(sitk.Resample(_named_csf(stored), phantom_tissue, sitk.Transform(),
                                                sitk.sitkNearestNeighbor, 0))
    changed = np.count_nonzero(back != reference)
    assert changed == 0, f"{changed} voxels named differently when the file is stored {order}"
    for value in L.VENTRICLES:
        d = dice(back == value, truth == value)
        assert d >= 0.95, f"{L.BY_VALUE[value].name} stored {order}: Dice {d:.3f} with the truth"


def test_a_deep_interhemispheric_fissure_is_not_taken_for_the_lateral_ventricles():
    """In an atrophic brain the interhemispheric fissure above the corpus callosum is a deep,
    wide CSF sheet on the midline, with sulci branching off it; joined to the outer CSF like
    ventricles whose foramina partial volume opens, it was named lateral ventricle (24 mL on
    the Seg3D head, which more than doubled its lateral ventricles). A synthetic cavity with
    two lateral ventricles and such a fissure: the fissure stays subarachnoid CSF, the
    ventricles are named."""
    from BrainMeshLib.segmentation.csf import split_ventricles
    h = 1.25                                                       # mm
    z, y, x = np.mgrid[-64:64:h, -90:90:h, -74:74:h]
    cavity = (x / 70) ** 2 + (y / 86) ** 2 + (z / 60) ** 2 <= 1
    outer_csf = cavity & ((x / 67) ** 2 + (y / 83) ** 2 + (z / 57) ** 2 > 1)
    ventricles = {side: cavity & (((x - side * 12) / 5) ** 2 + (y / 25) ** 2 + ((z - 5) / 8) ** 2 <= 1)
                  for side in (-1, 1)}
    fissure = cavity & (np.abs(y) <= 40) & (((np.abs(x) <= 3) & (z >= 20))
                                             | ((np.abs(x) <= 16) & (z >= 20) & (z <= 24)))
    csf = outer_csf | fissure | ventricles[-1] | ventricles[1]
    named = split_ventricles(csf, cavity & ~csf, cavity, (h, h, h))
    fissure_ml = np.count_nonzero(fissure) * h ** 3 / 1000
    taken = np.count_nonzero(np.isin(named[fissure], L.VENTRICLES)) * h ** 3 / 1000
    assert taken == 0, f"{taken:.1f} of {fissure_ml:.1f} mL of midline fissure named ventricle"
    for side, mask in ventricles.items():
        share = np.mean(named[mask] == L.LATERAL_VENTRICLES)
        assert share >= 0.99, f"only {100 * share:.0f} % of the {'right' if side < 0 else 'left'} lateral ventricle named"


# ------------------------------------------------------------------ phantom, default noise

@pytest.mark.parametrize("name", ["scalp", "skull", "grey matter", "white matter"])
def test_each_compartment_matches_the_phantom(phantom, name):
    """A head model is only as good as its compartments: each must overlap the phantom's
    truth with Dice >= 0.95 at the default noise (3 %) and bias (20 %)."""
    d = _phantom_dices(*phantom)[name]
    assert d >= 0.95, f"{name} overlaps the phantom truth with Dice {d:.3f} < 0.95"


def test_all_csf_matches_the_phantom(phantom):
    """CSF carries the flow of the model: all CSF labels together need Dice >= 0.95."""
    d = _phantom_dices(*phantom)["all CSF"]
    assert d >= 0.95, f"all CSF overlaps the phantom truth with Dice {d:.3f} < 0.95"


@pytest.mark.parametrize("value", L.VENTRICLES)
def test_each_ventricle_has_its_true_volume(phantom, value):
    """Ventricle volumes are biometrics users compare with the literature: each must be
    within 10 % of the phantom's."""
    result, truth = phantom
    lab = sitk.GetArrayViewFromImage(result.labels)
    got, want = np.count_nonzero(lab == value), np.count_nonzero(truth == value)
    name = L.BY_VALUE[value].name
    assert want > 0, f"the phantom has no {name}"
    assert abs(got - want) <= 0.10 * want, (f"{name}: {got} voxels against {want} in the truth "
                                            f"({100 * (got - want) / want:+.1f} %)")


def _wall_grey_share(lab: np.ndarray) -> float:
    """Share of grey matter among the grey and white voxels touching the lateral ventricles."""
    from scipy import ndimage as ndi
    vent = lab == L.LATERAL_VENTRICLES
    wall = lab[ndi.binary_dilation(vent) & ~vent]
    grey, white = np.count_nonzero(wall == L.GREY_MATTER), np.count_nonzero(wall == L.WHITE_MATTER)
    return grey / max(1, grey + white)


def test_the_lateral_ventricles_are_walled_by_the_tissue_the_truth_has(phantom):
    """Partial volume between ventricle and white matter looks grey on T1; a grey lining would
    wall the ventricles off from the white matter they lie in (and shrink their surfaces,
    which must stay inside the white matter's). Where the truth has caudate and thalamus the
    wall is grey (taking those for partial volume too would be as wrong); elsewhere it must be
    white: the grey share of the wall within 0.1 of the truth's (63 % against 34 % before)."""
    result, truth = phantom
    got = _wall_grey_share(sitk.GetArrayViewFromImage(result.labels))
    want = _wall_grey_share(np.where(np.isin(truth, (L.ARTERIES, L.VEINS)), 0, truth))
    assert abs(got - want) <= 0.10, f"grey matter is {100 * got:.0f} % of the ventricles' wall, {100 * want:.0f} % in the truth"


def test_a_partial_volume_lining_goes_to_the_ventricle_or_the_white_matter_it_is_made_of():
    """A one-voxel grey sheet between a ventricle and white matter whose T1 says how much of
    each it holds goes to the one filling more than half of it; a thick grey nucleus beside
    the ventricle (a caudate) stays grey."""
    from BrainMeshLib.segmentation.csf import resolve_ventricle_lining
    rng = np.random.default_rng(0)
    z, y, x = np.mgrid[:40, :40, :60]
    vent = ((x - 30) / 8.0) ** 2 + ((y - 20) / 5.0) ** 2 + ((z - 20) / 5.0) ** 2 <= 1
    from scipy import ndimage as ndi
    lining = ndi.binary_dilation(vent) & ~vent
    caudate = (x >= 39) & (x < 50) & (np.abs(y - 20) <= 6) & (np.abs(z - 20) <= 6) & ~vent & ~lining
    grey = lining | caudate
    white = ~vent & ~grey
    csf_t1, grey_t1, white_t1 = 90.0, 190.0, 260.0
    wm_fraction = rng.uniform(0.1, 0.9, size=vent.shape)
    t1 = np.where(vent, csf_t1, np.where(caudate, grey_t1, white_t1)).astype(np.float32)
    t1[lining] = (csf_t1 + wm_fraction * (white_t1 - csf_t1))[lining]
    named = np.where(vent, L.LATERAL_VENTRICLES, 0).astype(np.uint8)
    named2, grey2, white2 = resolve_ventricle_lining(named, grey, white, t1, white_t1, (1.0, 1.0, 1.0))
    sheet = lining & ~ndi.binary_dilation(caudate)       # lining voxels away from the nucleus
    to_csf = wm_fraction < 0.5
    wrong = np.count_nonzero(sheet & to_csf & (named2 != L.LATERAL_VENTRICLES)) + \
        np.count_nonzero(sheet & ~to_csf & ~white2)
    assert wrong == 0, f"{wrong} of {np.count_nonzero(sheet)} lining voxels went to the tissue filling less of them"
    deep = caudate & (ndi.distance_transform_edt(~white) > 2.5)
    kept = np.mean(grey2[deep])
    assert kept == 1.0, f"only {100 * kept:.1f} % of the nucleus farther than 2 voxels from white matter kept grey"
    assert not np.any(grey2 & white2) and not np.any((named2 > 0) & (grey2 | white2)), "a voxel got two tissues"


def test_the_skull_is_a_closed_shell_between_csf_and_scalp(phantom):
    """A mesh needs nested surfaces: nothing inside the skull may touch the scalp or the air,
    and the skull must be at least a voxel thick everywhere around the cavity."""
    result, _ = phantom
    lab = sitk.GetArrayFromImage(result.labels)
    cavity = np.isin(lab, L.INTRACRANIAL)
    grown = sitk.GetArrayFromImage(sitk.BinaryDilate(
        sitk.GetImageFromArray(cavity.astype(np.uint8)), [1, 1, 1], sitk.sitkBall))
    ring = (grown > 0) & ~cavity
    assert ring.any(), "no voxel around the cranial cavity"
    others = np.unique(lab[ring])
    assert set(others.tolist()) <= {L.SKULL}, f"the cavity touches labels {sorted(set(others) - {L.SKULL})}"


def test_compartment_masks_are_disjoint_before_merging(phantom):
    """One label per voxel: the compartments are built nested, and the merge must lose
    nothing (each mask is exactly its label in the map)."""
    result, _ = phantom
    total = sum(m.astype(np.uint16) for m in result.masks.values())
    assert total.max() <= 1, f"{int(np.count_nonzero(total > 1))} voxels lie in two compartments"
    lab = sitk.GetArrayViewFromImage(result.labels)
    for name, m in result.masks.items():
        assert np.array_equal(lab == L.BY_NAME[name].value, m), f"the merge changed the {name} mask"


def test_overlapping_masks_are_refused_rather_than_resolved_silently():
    """If a construction bug ever made two compartments share voxels the merge must fail
    loudly, not give the voxel to whichever came last."""
    ref = sitk.Image([4, 4, 4], sitk.sitkUInt8)
    a = np.zeros((4, 4, 4), bool)
    a[1:3, 1:3, 1:3] = True
    with pytest.raises(RuntimeError, match="two compartments"):
        merge_disjoint({"grey_matter": a, "white_matter": a.copy()}, ref)


# ------------------------------------------------------------------ phantom, T1 only

@pytest.fixture(scope="module")
def t1_only_phantom(phantom_dir):
    t1 = sitk.ReadImage(str(phantom_dir / "T1.nii.gz"), sitk.sitkFloat32)
    truth = sitk.GetArrayFromImage(sitk.ReadImage(str(phantom_dir / "truth" / "labels.nii.gz")))
    return segment_compartments(t1, None, progress=silent()), truth


@pytest.mark.parametrize("name", ["scalp", "skull"])
def test_scalp_and_skull_from_the_t1_alone_match_the_phantom(t1_only_phantom, name):
    """Many heads come without a T2: the outer table is then drawn from T1 profiles along the
    cavity's normals (tuned on the real Seg3D head); on the phantom it must still give
    Dice >= 0.95, so the rule is not fitted to one subject."""
    d = _phantom_dices(*t1_only_phantom)[name]
    assert d >= 0.95, f"{name} from the T1 alone: Dice {d:.3f} < 0.95"


def test_the_cranial_cavity_from_the_t1_alone_matches_the_phantom(t1_only_phantom):
    """The cavity (CSF and brain, labels 3-8) bounds every intracranial model: Dice >= 0.95
    against the phantom's from the T1 alone."""
    result, truth = t1_only_phantom
    lab = sitk.GetArrayViewFromImage(result.labels)
    d = dice(np.isin(lab, L.INTRACRANIAL), np.isin(truth, L.INTRACRANIAL))
    assert d >= 0.95, f"cranial cavity from the T1 alone: Dice {d:.3f} < 0.95"


# ------------------------------------------------------------------ T1 only: a sinus in the skull base

@pytest.fixture(scope="module")
def head_with_a_sinus():
    """A synthetic T1 head at 1.5 mm (the phantom has no skull base anatomy): fat-bright
    scalp, a 7 mm signal-free skull like the phantom's, CSF, grey and white matter, and under
    the front of the cavity a 26 mm air sinus in a 3 mm bony wall that pushes into it and
    opens into the soft tissue below (as the sphenoid sinus does, and the ethmoid cells
    between the orbits, into the nasal cavity), then the T1-only cavity and outer skull drawn
    from it."""
    from BrainMeshLib.segmentation.skull_scalp import head_mask, skull_from_t1
    sp, n = 1.5, 120
    ax = (np.arange(n) - n / 2 + 0.5) * sp
    z, y, x = np.meshgrid(ax, ax, ax, indexing="ij")
    r = np.sqrt(x ** 2 + y ** 2 + (1.15 * z) ** 2)
    to_sinus = np.sqrt(x ** 2 + (y - 40.0) ** 2 + (z + 38.0) ** 2)
    wall, air = to_sinus < 16.0, to_sinus < 13.0
    img = np.zeros(r.shape, np.float32)
    for radius, value in ((80, 400), (72, 10), (65, 100), (60, 190), (40, 260)):
        img[r < radius] = value
    img[wall & (r < 72)] = 10.0
    img[air] = 0.0
    img += np.random.default_rng(0).normal(0.0, 4.0, img.shape).astype(np.float32)
    img[r >= 80] = np.abs(img[r >= 80])
    t1 = sitk.GetImageFromArray(img)
    t1.SetSpacing((sp, sp, sp))
    head = head_mask(t1)
    cavity, outer = skull_from_t1(t1, head, (r < 60) & ~wall)
    truth = {"air": air, "cavity": (r < 65) & ~wall, "skull": (r < 72) & ~((r < 65) & ~wall) & ~air}
    return cavity, outer, truth, sp, sitk.GetArrayFromImage(head) > 0


def test_sinus_air_is_neither_cranial_cavity_nor_skull(head_with_a_sinus):
    """On T1 the air of the paranasal sinuses and mastoid cells is as dark as bone; taken into
    the cavity it puts brain or CSF into a sinus, taken into the skull it makes a solid block
    of bone of an air space (the Seg3D segmentation leaves it out of both). The air
    must lie outside both, and the cavity keep a bony wall of at least 2 mm from it."""
    from scipy import ndimage as ndi
    cavity, outer, truth, sp, _ = head_with_a_sinus
    air = truth["air"]
    skull = outer & ~cavity
    assert not np.any(air & cavity), f"{int(np.count_nonzero(air & cavity))} of {int(air.sum())} sinus air voxels lie in the cranial cavity"
    assert not np.any(air & skull), f"{int(np.count_nonzero(air & skull))} of {int(air.sum())} sinus air voxels were made skull"
    gap = ndi.distance_transform_edt(~air, sampling=(sp,) * 3)[cavity].min()
    assert gap >= 2.0, f"the cavity comes within {gap:.1f} mm of the sinus (no bony wall)"


def test_a_signal_free_skull_is_not_taken_for_sinus_air(head_with_a_sinus):
    """A compact skull can be as dark as air on T1 (the phantom's is): only a signal-free
    region thicker than any skull is air, so the cavity and the skull around the sinus
    still match the truth, Dice >= 0.95 and >= 0.93, and the soft tissue and air outside
    the skull stay one piece (no pocket inside the skull, which the nested surfaces of the
    head mesh cannot hold)."""
    from scipy import ndimage as ndi
    cavity, outer, truth, _, head = head_with_a_sinus
    _, pieces = ndi.label(head & ~outer)
    assert pieces == 1, f"the scalp label falls into {pieces} pieces (a pocket inside the skull)"
    d_cavity = dice(cavity, truth["cavity"])
    d_skull = dice(outer & ~cavity, truth["skull"])
    assert d_cavity >= 0.95, f"cranial cavity of the head with a sinus: Dice {d_cavity:.3f} < 0.95"
    assert d_skull >= 0.93, f"skull of the head with a sinus: Dice {d_skull:.3f} < 0.93"


# ------------------------------------------------------------------ phantom, noise 9 %, bias 40 %

@pytest.mark.parametrize("name", ["scalp", "skull"])
def test_scalp_and_skull_survive_strong_noise_and_bias(noisy_phantom, name):
    """Scanners differ: at 9 % noise and 40 % bias each compartment still needs Dice >= 0.90."""
    d = _phantom_dices(*noisy_phantom)[name]
    assert d >= 0.90, f"{name}: Dice {d:.3f} < 0.90 at noise 9 %, bias 40 %"


@pytest.mark.parametrize("name", ["all CSF", "grey matter", "white matter"])
def test_tissues_survive_strong_noise_and_bias(noisy_phantom, name):
    """Scanners differ: at 9 % noise and 40 % bias each compartment still needs Dice >= 0.90."""
    d = _phantom_dices(*noisy_phantom)[name]
    assert d >= 0.90, f"{name}: Dice {d:.3f} < 0.90 at noise 9 %, bias 40 %"


# ------------------------------------------------------------------ bad input

def test_bad_inputs_are_refused_in_one_line_and_nothing_is_written(tmp_path):
    """A wrong file must give the user one clear line (CLI exit 2) and leave no partial
    output behind."""
    from BrainMeshLib.workflow.pipeline import run_compartments
    flat = sitk.Image([8, 8, 8], sitk.sitkFloat32)
    sitk.WriteImage(flat, str(tmp_path / "flat.nii.gz"))
    two_d = sitk.Image([8, 8], sitk.sitkFloat32)
    sitk.WriteImage(two_d, str(tmp_path / "slice.nii.gz"))
    good = sitk.Image([8, 8, 8], sitk.sitkFloat32)
    good[2, 2, 2] = 1.0
    sitk.WriteImage(good, str(tmp_path / "good.nii.gz"))
    out = tmp_path / "out"
    for t1, t2 in ((tmp_path / "missing.nii.gz", None), (tmp_path / "flat.nii.gz", None),
                   (tmp_path / "slice.nii.gz", None), (tmp_path / "good.nii.gz", tmp_path / "flat.nii.gz")):
        with pytest.raises(InputError) as err:
            run_compartments(t1, t2, out, progress=silent())
        assert "\n" not in str(err.value), "the error message is not one line"
        assert not out.exists() or not any(out.iterdir()), f"output was written for bad input {t1.name}"
    with pytest.raises(InputError, match="unknown compartment options"):
        CompartmentOptions.from_mapping({"not_an_option": 1})


def test_compartment_options_refuse_a_bad_value_in_one_line():
    """A misspelt choice or an impossible value must stop before hours of work with one line naming the
    option, and a frozen, typed set of options is what the quality record lists (in field order)."""
    import dataclasses
    for bad, words in (({"atlas": "atlass"}, "atlas"), ({"brain_extraction": "deep"}, "brain_extraction"),
                       ({"t2_interpolation": "nearest"}, "T2 interpolation"), ({"csf_source": "t2"}, "csf_source"),
                       ({"mrf_beta": -0.1}, "mrf_beta"), ({"seam_min_csf_posterior": 1.5}, "seam_min_csf_posterior"),
                       ({"ventricle_lining": 0.5}, "ventricle_lining"), ({"pv_majority": "yes"}, "pv_majority"),
                       ({"max_brain_ml": float("nan")}, "max_brain_ml")):
        with pytest.raises(InputError, match=words) as err:
            CompartmentOptions.from_mapping(bad)
        assert "\n" not in str(err.value)
    options = CompartmentOptions.from_mapping({"atlas": "none", "min_skull_mm": 3})
    assert (options.atlas, options.min_skull_mm, options.mrf_beta) == ("none", 3, 0.35)
    with pytest.raises(dataclasses.FrozenInstanceError):
        options.atlas = "auto"
    assert list(dataclasses.asdict(CompartmentOptions()))[:3] == ["mrf_beta", "check_bias_correction",
                                                                  "tissue_bias_spline_mm"]
    with pytest.raises(TypeError, match="from_mapping"):
        segment_compartments(sitk.Image([8, 8, 8], sitk.sitkFloat32), options={"atlas": "none"})


def test_the_command_line_exits_2_with_one_line_on_a_missing_t1(tmp_path):
    """`brainmesh compartments` is what batch users script: a missing input must end with exit
    status 2, one line on stderr and no output folder."""
    import subprocess
    import sys
    from conftest import ROOT
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-c", "import sys; from BrainMeshLib.cli import main; sys.exit(main())",
                           "compartments", "--t1", str(tmp_path / "missing.nii.gz"), "--out", str(out)],
                          capture_output=True, text=True, encoding="utf-8", errors="replace", cwd=str(ROOT),
                          env={**__import__("os").environ, "PYTHONPATH": str(ROOT / "BrainMeshModule")})
    assert proc.returncode == 2, f"exit status {proc.returncode}, expected 2: {proc.stderr}"
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "missing.nii.gz" in lines[0], f"stderr is not one clear line: {proc.stderr!r}"
    assert not out.exists(), "an output folder was created for a bad input"


# ------------------------------------------------------------------ physiological gap

def _touching_banks(shape=(24, 24, 40)):
    """Two white-matter plates whose 4-voxel cortices meet in the middle (a fused sulcus), and
    a faint CSF signal along the seam, as partial volume leaves it."""
    white = np.zeros(shape, bool)
    white[:, :, 4:12] = True
    white[:, :, 28:36] = True
    grey = np.zeros(shape, bool)
    grey[:, :, 12:28] = True
    evidence = np.zeros(shape, np.float32)
    evidence[:, :, 19:21] = 0.3
    return grey, white, evidence


def test_grey_matter_of_opposite_sulcal_banks_keeps_a_csf_layer():
    """A mesh must not fuse two gyri: where partial volume makes the banks of a sulcus touch,
    a layer of at least one voxel is cut out of the grey matter (and becomes CSF), so the two
    banks are separate components."""
    from scipy import ndimage as ndi
    from BrainMeshLib.segmentation.sulcal_seam import sulcal_seam
    grey, white, evidence = _touching_banks()
    seam = sulcal_seam(grey, white, (1.0, 1.0, 1.0), csf_evidence=evidence)
    assert seam.any(), "no seam found between touching sulcal banks"
    _, n_before = ndi.label(grey)
    _, n_after = ndi.label(grey & ~seam)
    assert n_before == 1 and n_after == 2, f"the banks are still joined ({n_after} grey component(s))"
    assert np.count_nonzero(seam) <= 2 * grey.shape[0] * grey.shape[1], "the cut is thicker than two voxels"


def test_deep_grey_between_white_matter_walls_is_not_cut():
    """Deep grey nuclei lie between white matter like a fused sulcus but hold no CSF: without
    CSF evidence nothing may be cut, or the thalamus would be split."""
    from BrainMeshLib.segmentation.sulcal_seam import sulcal_seam
    grey, white, _ = _touching_banks()
    seam = sulcal_seam(grey, white, (1.0, 1.0, 1.0), csf_evidence=np.zeros(grey.shape, np.float32))
    assert not seam.any(), f"{int(seam.sum())} grey voxels were cut without any CSF signal"


# ------------------------------------------------------------------ denoising of a noisy T1

@pytest.fixture(scope="module")
def noisy_blade():
    """A 2-voxel white-matter blade (T1 1200, T2 700) in grey matter (1000, 1000) at 1.5 mm,
    with noise as at 9 % (T1 sigma 100: a grey/white CNR of 2; T2 sigma 60), and both images
    denoised by non-local means: the T1 alone and T1 with T2 together."""
    from BrainMeshLib.segmentation.bias import denoise_nonlocal, denoise_nonlocal_joint
    rng = np.random.default_rng(0)
    shape = (24, 40, 40)
    blade = np.zeros(shape, bool)
    blade[11:13] = True

    def image(a):
        img = sitk.GetImageFromArray(a.astype(np.float32))
        img.SetSpacing((1.5, 1.5, 1.5))
        return img
    t1 = image(np.where(blade, 1200.0, 1000.0) + rng.normal(0.0, 100.0, shape))
    t2 = image(np.where(blade, 700.0, 1000.0) + rng.normal(0.0, 60.0, shape))
    mask = sitk.Cast(image(np.ones(shape)), sitk.sitkUInt8)
    alone = sitk.GetArrayFromImage(denoise_nonlocal(t1, mask))
    joint = [sitk.GetArrayFromImage(x) for x in denoise_nonlocal_joint([t1, t2], mask)]
    flat = np.zeros(shape, bool)
    flat[2:8] = True
    return dict(blade=blade, flat=flat, raw=sitk.GetArrayFromImage(t1), alone=alone, joint=joint[0])


def test_non_local_means_removes_most_of_the_noise_of_a_t1(noisy_blade):
    """At 9 % noise grey and white matter overlap voxel by voxel; the denoised T1 must carry at
    most a third of the noise, alone or with a T2."""
    b = noisy_blade
    before = b["raw"][b["flat"]].std()
    for name in ("alone", "joint"):
        after = b[name][b["flat"]].std()
        assert after <= before / 3, f"denoising ({name}) left noise {after:.0f} of {before:.0f}"


def test_denoising_with_the_t2_keeps_a_thin_white_matter_blade(noisy_blade):
    """Gyral white matter is often two voxels thick; the T2's patches must keep it white
    (>= 98 % of its voxels above the grey/white midpoint) where the T1's own patches lose
    some of it to the grey around."""
    b = noisy_blade
    kept = {name: float(np.mean(b[name][b["blade"]] > 1100.0)) for name in ("alone", "joint")}
    assert kept["joint"] >= 0.98, f"only {100 * kept['joint']:.1f} % of the blade stays white with the T2"
    assert kept["joint"] > kept["alone"], (f"the T2 did not help: {100 * kept['joint']:.1f} % of the blade "
                                           f"kept jointly, {100 * kept['alone']:.1f} % from the T1 alone")
    grey_as_white = float(np.mean(b["joint"][~b["blade"]] > 1100.0))
    assert grey_as_white <= 0.01, f"{100 * grey_as_white:.1f} % of the grey matter turned white"
