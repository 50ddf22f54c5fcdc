"""`brainmesh stitch`: the command writes the stitched volume and its sidecar, or refuses
with one line and exit 2 and writes nothing."""

import json

import numpy as np
import pytest
import SimpleITK as sitk

from BrainMeshLib.cli import main
from conftest import real_data


def _station(arr, z0, spacing=3.0):
    img = sitk.GetImageFromArray(arr.astype(np.float32))
    img.SetSpacing((spacing, spacing, spacing))
    img.SetOrigin((0.0, 0.0, z0))
    return img


@pytest.fixture(scope="module")
def texture():
    from scipy import ndimage
    rng = np.random.default_rng(5)
    return ndimage.gaussian_filter(rng.random((70, 30, 30)), 2.0) * 1000 + 200


def _write(tmp_path, images):
    paths = []
    for k, img in enumerate(images):
        p = tmp_path / f"st{k + 1}.nii.gz"
        sitk.WriteImage(img, str(p))
        paths.append(str(p))
    return paths


@pytest.mark.parametrize("rigid", [False, True])
def test_stitch_writes_the_volume_and_each_stations_correction_and_gain(tmp_path, texture, rigid):
    """Two stations of one texture, the second 2 mm off in its header and 1.2x brighter: the
    sidecar must give station 2's correction (-2 mm in z, within 0.5) and gain (1/1.2, 5 %),
    with and without --rigid."""
    a = _station(texture[:40], 0.0)
    b = _station(texture[25:] * 1.2, 25 * 3.0 + 2.0)
    paths = _write(tmp_path, [a, b])
    out = tmp_path / "out" / "stitched.nii.gz"
    assert main(["stitch", "--quiet", "--stations", *paths, "--out", str(out)] + (["--rigid"] if rigid else [])) == 0
    side = json.loads((tmp_path / "out" / "stitched.json").read_text(encoding="utf-8"))
    assert side["rigid"] is rigid
    st = side["stations"]
    assert [s["station"] for s in st] == [1, 2] and st[0]["gain"] == 1.0
    assert np.linalg.norm(np.array(st[1]["correction_mm"]) - (0.0, 0.0, -2.0)) <= 0.5, st[1]
    assert abs(st[1]["gain"] * 1.2 - 1.0) <= 0.05, st[1]
    img = sitk.ReadImage(str(out))
    assert img.GetSize()[2] >= 68, img.GetSize()


@pytest.mark.parametrize("case", ["no_overlap", "voxel_size", "contrast", "one_station", "missing"])
def test_stitch_refuses_bad_stations_with_one_line_and_writes_nothing(tmp_path, texture, capsys, case):
    a = _station(texture[:40], 0.0)
    other = {"no_overlap": _station(texture[30:], 400.0),
             "voxel_size": _station(texture[30:], 80.0, spacing=2.0),
             "contrast": _station(texture.max() + 200 - texture[25:], 75.0)}
    paths = _write(tmp_path, [a] + ([other[case]] if case in other else []))
    if case == "missing":
        paths.append(str(tmp_path / "nope.nii.gz"))
    out = tmp_path / "out" / "stitched.nii.gz"
    before = sorted(p.name for p in tmp_path.rglob("*"))
    code = main(["stitch", "--quiet", "--stations", *paths, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2, (case, err)
    assert len(err.splitlines()) == 1 and err.startswith("brainmesh stitch: error:"), err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before, "something was written"


@pytest.mark.realdata
def test_stitch_command_on_real_stations(tmp_path):
    """The command end to end on a real T2 cut in three: exit 0 and a sidecar with three stations."""
    src = sitk.ReadImage(str(real_data("spm12_mni", "avg152T2.nii")), sitk.sitkFloat32)
    parts = [src[:, :, 0:40], src[:, :, 25:65], src[:, :, 50:91]]
    paths = _write(tmp_path, parts)
    out = tmp_path / "s.nii.gz"
    assert main(["stitch", "--quiet", "--stations", *paths, "--out", str(out)]) == 0
    side = json.loads((tmp_path / "s.json").read_text(encoding="utf-8"))
    assert len(side["stations"]) == 3
    assert all(s["correction_norm_mm"] <= 0.5 for s in side["stations"]), side
