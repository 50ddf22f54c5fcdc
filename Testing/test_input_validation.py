"""Bad input gives one clear line and exit 2, the inputs stay untouched, nothing half-written.

Every command and the Slicer logic read volumes through BrainMeshLib.io.imageio.read_image,
so these checks cover all of them; the CLI checks go through ``brainmesh info``, which
reads exactly as the stages do.
"""

import gzip
import hashlib
import struct

import numpy as np
import pytest
import SimpleITK as sitk

from BrainMeshLib import cli
from BrainMeshLib.core.atomic import atomic_path, write_text
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.imageio import read_image, validate_image, write_image


def _volume(shape=(8, 9, 10), seed=0):
    rng = np.random.default_rng(seed)
    img = sitk.GetImageFromArray(rng.random(shape).astype(np.float32))
    img.SetSpacing((1.0, 1.2, 1.5))
    img.SetOrigin((-10.0, 5.0, 2.0))
    return img


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _run_cli(argv, capsys):
    code = cli.main(argv)
    captured = capsys.readouterr()
    return code, captured.err


def _assert_one_line_exit_2(argv, capsys, expect):
    code, err = _run_cli(argv, capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, f"bad input must exit 2, got {code}; stderr: {err!r}"
    assert len(lines) == 1, f"bad input must give exactly one line on stderr, got {lines!r}"
    assert "Traceback" not in err, "a user must never see a traceback for bad input"
    assert expect.lower() in lines[0].lower(), f"the message does not say what is wrong: {lines[0]!r}"


def _nifti_with_pixdim(path, pixdim_x):
    write_image(_volume(), path, compress=False)
    head = bytearray(path.read_bytes())
    pixdim = list(struct.unpack("<8f", head[76:108]))
    pixdim[1] = pixdim_x
    head[76:108] = struct.pack("<8f", *pixdim)
    path.write_bytes(bytes(head))


# ------------------------------------------------------------------ each bad input

def test_a_missing_path_is_named_in_the_error(tmp_path, capsys):
    """A typo in a path must say 'no such file', not crash inside ITK."""
    _assert_one_line_exit_2(["info", str(tmp_path / "nope.nii.gz")], capsys, "no such file")


@pytest.mark.parametrize("name,content", [("notes.nii.gz", b"this is text, not a volume\n"),
                                          ("random.nrrd", bytes(range(256)) * 4),
                                          ("broken.nii.gz", gzip.compress(b"\0" * 100, mtime=0))],
                         ids=["text", "garbage", "truncated-gzip"])
def test_a_file_that_is_not_an_image_is_refused(tmp_path, capsys, name, content):
    """A wrong file (text, truncated, garbage) must be refused in one line."""
    p = tmp_path / name
    p.write_bytes(content)
    before = _sha(p)
    _assert_one_line_exit_2(["info", str(p)], capsys, "not an image")
    assert _sha(p) == before, "the input file was modified"


def test_a_2d_image_is_refused(tmp_path, capsys):
    """The pipeline works on volumes; a single 2D slice is a user error."""
    p = tmp_path / "slice.nii.gz"
    sitk.WriteImage(sitk.GetImageFromArray(np.random.default_rng(0).random((20, 30)).astype(np.float32)), str(p))
    _assert_one_line_exit_2(["info", str(p)], capsys, "2D")


def test_a_4d_image_with_several_volumes_is_refused_and_one_volume_is_accepted(tmp_path, capsys):
    """fMRI/DWI series are not one anatomy; a 4D file holding one volume is just a volume."""
    many = tmp_path / "series.nii.gz"
    vols = [sitk.GetImageFromArray(np.random.default_rng(k).random((8, 9, 10)).astype(np.float32)) for k in range(3)]
    sitk.WriteImage(sitk.JoinSeries(vols), str(many))
    _assert_one_line_exit_2(["info", str(many)], capsys, "3 volumes")

    one = tmp_path / "one.nii.gz"
    arr = np.random.default_rng(1).random((1, 8, 9, 10)).astype(np.float32)
    sitk.WriteImage(sitk.JoinSeries([sitk.GetImageFromArray(arr[0])]), str(one))
    img = read_image(one)
    assert img.GetDimension() == 3 and img.GetSize() == (10, 9, 8), "a single-volume 4D file must read as its 3D volume"
    np.testing.assert_allclose(sitk.GetArrayFromImage(img), arr[0])


def test_a_color_image_is_refused_where_a_scalar_is_needed(tmp_path, capsys):
    """An RGB screenshot or a vector field cannot be segmented as an MRI."""
    p = tmp_path / "rgb.nrrd"
    rgb = sitk.GetImageFromArray(np.random.default_rng(0).integers(0, 255, (8, 9, 10, 3)).astype(np.uint8), isVector=True)
    sitk.WriteImage(rgb, str(p))
    _assert_one_line_exit_2(["info", str(p)], capsys, "3 components")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("ext", [".nii.gz", ".nrrd"])
def test_nan_or_infinite_values_are_refused(tmp_path, capsys, bad, ext):
    """NaNs propagate silently through filters and wreck every downstream figure.

    (ITK's NIfTI reader silently turns NaN into 0, so NIfTI is checked as stored.)
    """
    arr = np.random.default_rng(0).random((8, 9, 10)).astype(np.float32)
    arr[2, 3, 4] = bad
    p = tmp_path / f"nan{ext}"
    sitk.WriteImage(sitk.GetImageFromArray(arr), str(p))
    _assert_one_line_exit_2(["info", str(p)], capsys, "NaN or infinite")


@pytest.mark.parametrize("fmt,value", [("nii", 0.0), ("nii", -2.0), ("nhdr", 0.0), ("mha", 0.0), ("mha", -1.0)])
def test_zero_or_negative_spacing_is_refused(tmp_path, capsys, fmt, value):
    """ITK silently 'repairs' such headers to 1 mm, which would give wrong millimetres everywhere."""
    if fmt == "nii":
        p = tmp_path / "bad.nii"
        _nifti_with_pixdim(p, value)
    elif fmt == "nhdr":
        (tmp_path / "bad.raw").write_bytes(np.zeros(64, "<f4").tobytes())
        p = tmp_path / "bad.nhdr"
        p.write_text(f"NRRD0004\ntype: float\ndimension: 3\nsizes: 4 4 4\nspacings: {value} 1 1\n"
                     "endian: little\nencoding: raw\ndata file: bad.raw\n")
    else:
        p = tmp_path / "bad.mha"
        p.write_bytes(f"ObjectType = Image\nNDims = 3\nDimSize = 4 4 4\nElementSpacing = {value} 1 1\n"
                      "ElementType = MET_FLOAT\nElementDataFile = LOCAL\n".encode() + np.zeros(64, "<f4").tobytes())
    before = _sha(p)
    _assert_one_line_exit_2(["info", str(p)], capsys, "spacing")
    assert _sha(p) == before, "the input file was modified"


def test_a_constant_image_is_refused(tmp_path, capsys):
    """A blank volume (failed export, wrong series) carries no anatomy."""
    p = tmp_path / "blank.nii.gz"
    sitk.WriteImage(sitk.Image(10, 10, 10, sitk.sitkInt16), str(p))
    _assert_one_line_exit_2(["info", str(p)], capsys, "every voxel has the value")


def test_a_volume_over_the_voxel_limit_is_refused(tmp_path, capsys, monkeypatch):
    """A huge volume would exhaust memory hours later; refuse it at once, with the way out."""
    p = tmp_path / "big.nii.gz"
    write_image(_volume((20, 20, 20)), p)
    _assert_one_line_exit_2(["info", "--max-voxels", "1000", str(p)], capsys, "exceeds the limit of 1000")
    monkeypatch.setenv("BRAINMESH_MAX_VOXELS", "7999")
    with pytest.raises(InputError, match="8000 voxels exceeds"):
        read_image(p)
    monkeypatch.setenv("BRAINMESH_MAX_VOXELS", "8000")
    assert read_image(p).GetSize() == (20, 20, 20), "a volume at the limit must be accepted"


def test_a_thread_count_that_is_no_number_is_refused_before_any_work(tmp_path, capsys, monkeypatch):
    """BRAINMESH_THREADS sets the threads of the surfaces stage; a typo must not surface as an
    internal error minutes into a run, and nothing may be written."""
    labels = tmp_path / "labels.nii.gz"
    write_image(_volume(), labels)
    monkeypatch.setenv("BRAINMESH_THREADS", "two")
    out = tmp_path / "out"
    _assert_one_line_exit_2(["surfaces", "--labels", str(labels), "--out", str(out)], capsys,
                            "BRAINMESH_THREADS must be a whole number")
    assert not out.exists(), "a refused run wrote its output folder"


# ------------------------------------------------------------------ what must be accepted

@pytest.mark.parametrize("ext", [".nii.gz", ".nii", ".nrrd", ".mha", ".mhd"])
def test_every_common_format_reads_with_its_geometry(tmp_path, ext):
    """Users bring NIfTI, NRRD and MetaImage; geometry (mm) must survive the reading."""
    src = _volume()
    src.SetDirection((0, 1, 0, 1, 0, 0, 0, 0, -1))
    p = tmp_path / f"vol{ext}"
    sitk.WriteImage(src, str(p))
    img = read_image(p)
    assert img.GetSize() == src.GetSize()
    np.testing.assert_allclose(img.GetSpacing(), src.GetSpacing(), err_msg="spacing lost")
    np.testing.assert_allclose(img.GetOrigin(), src.GetOrigin(), atol=1e-4, err_msg="origin lost")
    np.testing.assert_allclose(img.GetDirection(), src.GetDirection(), atol=1e-6, err_msg="direction lost")
    np.testing.assert_allclose(sitk.GetArrayFromImage(img), sitk.GetArrayFromImage(src), rtol=1e-6)


def test_a_dicom_series_folder_reads_as_one_volume(tmp_path):
    """Scanner exports are DICOM folders; the slices must stack into the right geometry."""
    src = sitk.Cast(sitk.RescaleIntensity(_volume((8, 16, 16)), 0, 1000), sitk.sitkInt16)
    folder = tmp_path / "dicom"
    folder.mkdir()
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    for k in range(src.GetDepth()):
        sl = src[:, :, k]
        for key, value in [("0020|000d", "1.2.826.0.1.3680043.2.1125.1"), ("0020|000e", "1.2.826.0.1.3680043.2.1125.2"),
                           ("0020|0032", "\\".join(map(str, src.TransformIndexToPhysicalPoint((0, 0, k))))),
                           ("0020|0037", "1\\0\\0\\0\\1\\0"), ("0020|0013", str(k + 1)), ("0008|0060", "MR"),
                           ("0018|0050", str(src.GetSpacing()[2]))]:
            sl.SetMetaData(key, value)
        writer.SetFileName(str(folder / f"slice{k:03d}.dcm"))
        writer.Execute(sl)
    img = read_image(folder)
    assert img.GetSize() == src.GetSize(), "the DICOM slices did not stack into the volume"
    np.testing.assert_allclose(img.GetSpacing(), src.GetSpacing(), atol=1e-3)
    np.testing.assert_allclose(img.GetOrigin(), src.GetOrigin(), atol=1e-3)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(img), sitk.GetArrayFromImage(src).astype(np.float32))


def test_an_empty_folder_is_not_a_dicom_series(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    _assert_one_line_exit_2(["info", str(tmp_path / "empty")], capsys, "no DICOM series")


def test_validate_image_checks_in_memory_images_the_same_way():
    """The Slicer logic validates node images in memory with the same rules."""
    with pytest.raises(InputError, match="every voxel"):
        validate_image(sitk.Image(4, 4, 4, sitk.sitkFloat32))
    img = _volume()
    assert validate_image(img).GetPixelID() == sitk.sitkFloat32


# ------------------------------------------------------------------ atomic output

def test_a_failed_write_leaves_neither_a_partial_file_nor_a_temporary(tmp_path):
    """A crash or a full disk mid-write must not leave a half file a later stage would trust."""
    target = tmp_path / "out" / "labels.nii.gz"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("disk full")
    assert not target.exists(), "a partial output was left behind"
    assert list(target.parent.iterdir()) == [], "a temporary file was left behind"


def test_an_atomic_write_replaces_the_old_file_whole(tmp_path):
    target = tmp_path / "table.tsv"
    write_text(target, "a\tb\n1\t2\n")
    write_text(target, "a\tb\n3\t4\n")
    assert target.read_text(encoding="utf-8") == "a\tb\n3\t4\n"
    assert [p.name for p in tmp_path.iterdir()] == ["table.tsv"]


def test_a_usage_error_is_one_line_with_exit_2(capsys):
    """argparse's multi-line usage dump is replaced by one line."""
    _assert_one_line_exit_2(["phantom"], capsys, "required")
    _assert_one_line_exit_2(["phantom", "--out", "x", "--noise", "2"], capsys, "between 0 and 1")


def test_every_subcommand_and_option_says_what_it_is_for():
    """`brainmesh COMMAND --help` is the first thing a user reads: every subcommand has a
    description and every option a help text (an option without one shows a bare name)."""
    import argparse
    parser = cli.build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    undocumented = []
    for name, sub in subparsers.choices.items():
        if not sub.description:
            undocumented.append(f"{name} (no description)")
        for action in sub._actions:
            if action.option_strings and not action.help:
                undocumented.append(f"{name} {action.option_strings[0]}")
            elif not action.option_strings and not action.help:
                undocumented.append(f"{name} <{action.dest}>")
    assert not undocumented, f"undocumented in --help: {undocumented}"
