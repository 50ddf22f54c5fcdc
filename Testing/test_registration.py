"""Rigid co-registration (BrainMeshLib.registration.rigid): accuracy against known transforms.

Every later stage reads the T2, MRA and MRV on the T1 grid: a registration error of 2 mm
moves a 1 mm vessel out of its place. Accuracy is the target registration error (TRE):
the distance between brain points mapped by the estimated and by the true transform.
"""

import json
import math

import numpy as np
import pytest
import SimpleITK as sitk

from conftest import real_data
from BrainMeshLib.registration import rigid as reg
from BrainMeshLib.cli import main as cli_main
from BrainMeshLib.core.errors import InputError

BRAIN_LABELS = (3, 4, 5, 6, 7, 8)


# ---------------------------------------------------------------- helpers

def _euler(rotation_deg, translation_mm, centre_mm) -> sitk.Euler3DTransform:
    t = sitk.Euler3DTransform()
    t.SetCenter([float(c) for c in centre_mm])
    t.SetParameters([*np.radians(rotation_deg).tolist(), *map(float, translation_mm)])
    return t


def _centre(image):
    return image.TransformContinuousIndexToPhysicalPoint([(s - 1) / 2.0 for s in image.GetSize()])


def moved_copy(image, truth: sitk.Transform, spacing_mm=(1.0, 1.0, 2.0)) -> sitk.Image:
    """*image* seen through *truth* (fixed -> moving points), on a new grid of *spacing_mm*.

    The new grid has the image's direction and covers the moved field of view, so the
    registration has to undo the motion, a new voxel size and a new field of view at once.
    """
    size = image.GetSize()
    corners = [image.TransformContinuousIndexToPhysicalPoint([c[i] * (size[i] - 1) for i in range(3)])
               for c in np.ndindex(2, 2, 2)]
    moved = np.array([truth.TransformPoint(p) for p in corners])
    d = np.array(image.GetDirection()).reshape(3, 3)
    idx = moved @ d           # coordinates along the direction cosines
    lo, hi = idx.min(0), idx.max(0)
    sp = np.array(spacing_mm, float)
    grid = sitk.Image([int(n) for n in np.ceil((hi - lo) / sp) + 1], sitk.sitkFloat32)
    grid.SetSpacing(sp.tolist())
    grid.SetDirection(image.GetDirection())
    grid.SetOrigin((d @ lo).tolist())
    return sitk.Resample(image, grid, truth.GetInverse(), sitk.sitkLinear, 0.0, sitk.sitkFloat32)


def tre_mm(estimated: sitk.Transform, truth, points_mm: np.ndarray):
    """(mean, max) distance in mm between points mapped by *estimated* and by *truth*.

    *truth* is a transform or a 4x4 matrix (fixed physical -> moving physical)."""
    est = np.array([estimated.TransformPoint(p) for p in points_mm.tolist()])
    if isinstance(truth, np.ndarray):
        ref = points_mm @ truth[:3, :3].T + truth[:3, 3]
    else:
        ref = np.array([truth.TransformPoint(p) for p in points_mm.tolist()])
    err = np.linalg.norm(est - ref, axis=1)
    return float(err.mean()), float(err.max())


def points_where(image: sitk.Image, mask: np.ndarray, every: int = 5) -> np.ndarray:
    """Physical points (mm) of the voxels where *mask* (numpy z,y,x) holds, one in *every*."""
    idx = np.argwhere(mask)[::every][:, ::-1].astype(float)
    origin = np.array(image.GetOrigin())
    d = np.array(image.GetDirection()).reshape(3, 3)
    return origin + (idx * np.array(image.GetSpacing())) @ d.T


# ---------------------------------------------------------------- real T2 moved by known transforms

#: (rotation about x, y, z in degrees, translation in mm): up to 15 degrees and 15 mm
STROKE_CASES = [((15.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                ((-12.0, 15.0, -10.0), (-15.0, 12.0, 10.0))]


@pytest.fixture(scope="module")
def stroke_t2():
    return sitk.ReadImage(str(real_data("stroke_mit", "T2.nii.gz")), sitk.sitkFloat32)


@pytest.fixture(scope="module")
def stroke_results(stroke_t2):
    brain = sitk.GetArrayViewFromImage(stroke_t2) > 0
    points = points_where(stroke_t2, brain, every=7)
    out = []
    for rot, shift in STROKE_CASES:
        truth = _euler(rot, shift, _centre(stroke_t2))
        moving = moved_copy(stroke_t2, truth)
        result = reg.register_rigid(stroke_t2, moving)
        out.append((rot, shift, result, tre_mm(result.transform, truth, points)))
    return out


@pytest.mark.realdata
def test_a_real_t2_moved_by_up_to_15_degrees_and_15_mm_comes_back(stroke_results):
    """A patient's head moves between sequences by several degrees and millimetres; the
    registration must undo it to a fraction of a voxel, also from a 1x1x2 mm slice grid."""
    for rot, shift, result, (mean, worst) in stroke_results:
        assert mean <= 0.15, f"rotation {rot} deg, shift {shift} mm: mean TRE {mean:.3f} mm > 0.15 mm"
        assert worst <= 0.4, f"rotation {rot} deg, shift {shift} mm: max TRE {worst:.3f} mm > 0.4 mm"


@pytest.mark.realdata
def test_the_quality_record_says_the_result_beats_the_identity(stroke_results):
    """The user reads the quality record to trust a registration; it must say better than
    identity when the images were in fact moved, and carry finite metric values."""
    for rot, shift, result, _ in stroke_results:
        q = result.quality()
        assert q["better_than_identity"], f"{rot} deg: result not better than identity: {q}"
        assert q["metric_final"] < q["metric_identity"], f"{rot} deg: MI did not improve: {q}"
        assert q["optimizer"] == reg.AUTO_OPTIMIZER
        json.dumps(q)   # must be writable as JSON


# ---------------------------------------------------------------- determinism, optimizers (small images)

@pytest.fixture(scope="module")
def small_pair(stroke_t2):
    """The stroke T2 at 2 mm and a copy moved by 12 degrees and 8 mm, on a 2x2x3 mm grid."""
    fixed = reg._resample_level(stroke_t2, 2.0, 1.0)
    truth = _euler((0.0, 12.0, -6.0), (8.0, -5.0, 4.0), _centre(fixed))
    moving = moved_copy(fixed, truth, spacing_mm=(2.0, 2.0, 3.0))
    points = points_where(fixed, sitk.GetArrayViewFromImage(fixed) > 20, every=3)
    return fixed, moving, truth, points


@pytest.mark.realdata
def test_the_same_inputs_give_the_same_transform(small_pair):
    """A rerun of a pipeline must reproduce its meshes: the metric's random sampling is
    seeded, so the same inputs give the same transform. The metric's threads add their
    partial sums in a varying order, so the last digits move: brain points must agree to
    a hundred-thousandth of a millimetre, far below anything a mesh can show."""
    fixed, moving, _, points = small_pair
    a = reg.register_rigid(fixed, moving).transform
    b = reg.register_rigid(fixed, moving).transform
    _, worst = tre_mm(a, b, points)
    assert worst < 1e-5, f"two runs on the same images place brain points up to {worst:.2e} mm apart"


@pytest.mark.realdata
def test_the_one_plus_one_optimizer_recovers_a_rotation(small_pair):
    """The paper's one-plus-one evolutionary optimizer stalls on rotations with ITK's
    default scales; with physical scales it must recover a 12-degree rotation too."""
    fixed, moving, truth, points = small_pair
    result = reg.register_rigid(fixed, moving, optimizer="oneplusone")
    mean, worst = tre_mm(result.transform, truth, points)
    assert result.optimizer == "oneplusone"
    assert mean <= 0.5, f"one-plus-one: mean TRE {mean:.3f} mm on a 2 mm grid"


# ---------------------------------------------------------------- the digital phantom

@pytest.fixture(scope="module")
def phantom_results(phantom_dir):
    t1 = sitk.ReadImage(str(phantom_dir / "T1.nii.gz"), sitk.sitkFloat32)
    labels = sitk.GetArrayFromImage(sitk.ReadImage(str(phantom_dir / "truth" / "labels.nii.gz")))
    truth = json.loads((phantom_dir / "truth" / "transforms.json").read_text(encoding="utf-8"))
    points = points_where(t1, np.isin(labels, BRAIN_LABELS), every=5)
    out = {}
    for modality in ("T2", "MRA", "MRV"):
        moving = sitk.ReadImage(str(phantom_dir / f"{modality}.nii.gz"), sitk.sitkFloat32)
        result = reg.register_rigid(t1, moving)
        out[modality] = (result, tre_mm(result.transform, np.array(truth[modality]["matrix"]), points),
                         truth[modality])
    return out


@pytest.mark.parametrize("modality", ["T2", "MRA", "MRV"])
def test_each_phantom_modality_lands_on_the_t1_within_half_a_millimetre(phantom_results, modality):
    """The phantom's modalities are rotated and shifted from its T1 by known amounts, each
    on its own grid (MRA a partial slab); brain points must come back within 0.5 mm on
    average and 1 mm at worst."""
    result, (mean, worst), truth = phantom_results[modality]
    what = f"{modality} (rotated {truth['rotation_deg']:.1f} deg, shifted {np.linalg.norm(truth['translation_mm']):.1f} mm)"
    assert mean <= 0.5, f"{what}: mean TRE {mean:.3f} mm > 0.5 mm"
    assert worst <= 1.0, f"{what}: max TRE {worst:.3f} mm > 1.0 mm"
    assert result.better_than_identity, f"{what}: result reported worse than identity"


# ---------------------------------------------------------------- real multi-modal pairs

@pytest.fixture(scope="module")
def chris_t1():
    """The real T1 (0.88 mm), at 1.5 mm to keep the suite fast: the check is MI and a picture."""
    t1 = sitk.ReadImage(str(real_data("chris_ccbync", "chris_t1.nii.gz")), sitk.sitkFloat32)
    return reg._resample_level(t1, 1.5, 0.6)


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["chris_PD", "chris_MRA"])
def test_a_real_pd_and_tof_register_to_the_t1_with_a_picture_to_check(chris_t1, name, output_dir):
    """Real PD (2.4 mm slices) and TOF-MRA (a slab with zeroed background) of the same
    person: mutual information must improve on the scanner coordinates, and a person
    checks the overlay written to Testing/_output/registration_<name>.png."""
    moving = sitk.ReadImage(str(real_data("chris_ccbync", f"{name}.nii.gz")), sitk.sitkFloat32)
    result = reg.register_rigid(chris_t1, moving)
    picture = reg.write_overlay(chris_t1, reg.resample_to(chris_t1, moving, result.transform),
                                output_dir / f"registration_{name}.png")
    assert result.metric_final < result.metric_identity, (
        f"{name}: MI {result.metric_final:.4f} not better than identity {result.metric_identity:.4f}")
    assert max(abs(a) for a in result.rotation_deg) < 25, f"{name}: implausible rotation {result.rotation_deg}"
    assert picture.stat().st_size > 10_000, f"{name}: overlay picture {picture} is empty"


# ---------------------------------------------------------------- the command line

def _write(image, path):
    sitk.WriteImage(image, str(path))
    return str(path)


@pytest.fixture(scope="module")
def small_files(small_pair, tmp_path_factory):
    fixed, moving, truth, points = small_pair
    folder = tmp_path_factory.mktemp("register")
    return folder, _write(fixed, folder / "fixed.nii.gz"), _write(moving, folder / "moving.nii.gz")


@pytest.fixture(scope="module")
def cli_outputs(small_files):
    folder, fixed, moving = small_files
    out_tfm, out_vol = folder / "out" / "T2.tfm", folder / "out" / "T2_on_T1.nii.gz"
    code = cli_main(["register", "--quiet", "--fixed", fixed, "--moving", moving,
                     "--out-transform", str(out_tfm), "--out-volume", str(out_vol)])
    return code, out_tfm, out_vol


@pytest.mark.realdata
def test_the_command_writes_a_transform_a_record_and_the_resampled_volume(cli_outputs, small_pair):
    """`brainmesh register` is what users and the pipeline call: it must write the .tfm
    (fixed -> moving), its quality record and the moving volume on the fixed grid."""
    code, out_tfm, out_vol = cli_outputs
    assert code == 0, "brainmesh register failed on a valid pair"
    tfm = sitk.ReadTransform(str(out_tfm))
    _, _, truth, points = small_pair
    mean, _ = tre_mm(tfm, truth, points)
    assert mean < 0.5, f"the written .tfm is {mean:.2f} mm off the truth (convention or precision lost)"
    record = json.loads(reg.quality_path(out_tfm).read_text(encoding="utf-8"))
    assert record["better_than_identity"] is True and math.isfinite(record["metric_final"])
    vol = sitk.ReadImage(str(out_vol))
    assert vol.GetSize() == small_pair[0].GetSize(), "the resampled volume is not on the fixed grid"
    assert not list(out_tfm.parent.glob(".tmp-*")), "temporary files left behind"


@pytest.mark.realdata
def test_slicer_reads_the_transform_as_a_linear_node_that_aligns_the_moving_volume(cli_outputs, small_pair):
    """In Slicer the user puts the moving volume under the loaded transform node; the
    node's to-parent matrix (RAS) must then carry moving points onto the fixed ones."""
    slicer = pytest.importorskip("slicer")
    import vtk
    code, out_tfm, _ = cli_outputs
    assert code == 0
    scene = slicer.vtkMRMLScene()
    node = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode")
    storage = scene.AddNewNodeByClass("vtkMRMLTransformStorageNode")
    storage.SetFileName(str(out_tfm))
    assert storage.ReadData(node), f"Slicer could not read {out_tfm}"
    m = vtk.vtkMatrix4x4()
    node.GetMatrixTransformToParent(m)
    to_parent = np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])
    _, _, truth, points = small_pair
    moving_pts = np.array([truth.TransformPoint(p) for p in points.tolist()])
    lps_ras = np.array([-1.0, -1.0, 1.0])
    back = (moving_pts * lps_ras) @ to_parent[:3, :3].T + to_parent[:3, 3]
    err = np.linalg.norm(back * lps_ras - points, axis=1)
    assert err.mean() < 0.5, f"under the Slicer transform node the moving volume is {err.mean():.2f} mm off"


def _inputs_snapshot(paths):
    return {p: open(p, "rb").read() for p in paths}


@pytest.mark.realdata
@pytest.mark.parametrize("bad", ["2D moving image", "no overlap", "constant image"])
def test_bad_input_is_refused_in_one_line_with_exit_2(small_files, small_pair, bad, capsys):
    """A wrong file must be refused at once with one clear line, not a traceback or a
    silently wrong transform; the inputs stay untouched and no output is written."""
    folder, fixed, moving = small_files
    mov = small_pair[1]
    if bad == "2D moving image":
        moving = _write(mov[:, :, mov.GetSize()[2] // 2], folder / "slice2d.nii.gz")
    elif bad == "no overlap":
        far = sitk.Image(mov)
        far.SetOrigin([o + 1000.0 for o in mov.GetOrigin()])
        moving = _write(far, folder / "far.nii.gz")
    else:
        flat = sitk.Image(mov.GetSize(), sitk.sitkFloat32) + 7.0
        flat.CopyInformation(mov)
        moving = _write(flat, folder / "flat.nii.gz")
    before = _inputs_snapshot([fixed, moving])
    out_tfm = folder / f"bad_{bad.replace(' ', '_')}" / "x.tfm"
    capsys.readouterr()
    code = cli_main(["register", "--quiet", "--fixed", fixed, "--moving", moving,
                     "--out-transform", str(out_tfm)])
    err = capsys.readouterr().err.strip()
    assert code == 2, f"{bad}: exit {code}, expected 2 (stderr: {err})"
    assert len(err.splitlines()) == 1 and "error" in err, f"{bad}: not one clear line: {err!r}"
    assert _inputs_snapshot([fixed, moving]) == before, f"{bad}: an input file was modified"
    assert not out_tfm.exists() and not reg.quality_path(out_tfm).exists(), f"{bad}: output written"


def test_images_that_do_not_overlap_are_refused_in_memory_too():
    """The pipeline calls register_rigid directly; far-apart images must raise InputError."""
    a = sitk.GaussianSource(sitk.sitkFloat32, [20, 20, 20], [5.0] * 3, [10.0] * 3, 100.0)
    b = sitk.Image(a)
    b.SetOrigin([500.0, 0.0, 0.0])
    with pytest.raises(InputError, match="overlap"):
        reg.register_rigid(a, b)
