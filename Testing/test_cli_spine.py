"""`brainmesh spine` refuses bad input with one line and exit 2 and writes nothing."""

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage

from BrainMeshLib.cli import main


def _station(arr, z0):
    img = sitk.GetImageFromArray(arr.astype(np.float32))
    img.SetSpacing((3.0, 3.0, 3.0))
    img.SetOrigin((0.0, 0.0, z0))
    return img


@pytest.mark.parametrize("case", ["no_overlap", "no_canal", "one_station"])
def test_spine_refuses_bad_stations_and_writes_nothing(tmp_path, capsys, case):
    """Stations that do not overlap, or a stitchable volume with no spinal canal (a smooth
    texture), or a single station: exit 2, one line, the output folder not created."""
    tex = ndimage.gaussian_filter(np.random.default_rng(5).random((70, 30, 30)), 2.0) * 1000 + 200
    a = _station(tex[:40], 0.0)
    b = _station(tex[25:], 400.0 if case == "no_overlap" else 75.0)
    paths = []
    for k, img in enumerate([a] if case == "one_station" else [a, b]):
        paths.append(str(tmp_path / f"st{k + 1}.nii.gz"))
        sitk.WriteImage(img, paths[-1])
    out = tmp_path / "out"
    code = main(["spine", "--quiet", "--stations", *paths, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and err.startswith("brainmesh spine: error:"), err
    assert not out.exists(), "the output folder was written"
