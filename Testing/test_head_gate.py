"""The head gate: what is not a head, or too degenerate for the stages, is refused before any
work with exit 2, one line on stderr that says what was measured, and nothing written."""

import hashlib
import subprocess
import sys

import numpy as np
import pytest
import SimpleITK as sitk

from conftest import ROOT, real_data
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.headgate import (MIN_AUTOCORRELATION, MIN_FOREGROUND_ML, MIN_HEAD_EXTENT_MM, MIN_STRUCTURE,
                                   check_head, measure_head)

RNG = np.random.default_rng(7)


def _write(tmp_path, name, array, spacing=(1.0, 1.0, 1.0)):
    img = sitk.GetImageFromArray(np.asarray(array, np.float32))
    img.SetSpacing(spacing)
    path = tmp_path / name
    sitk.WriteImage(img, str(path))
    return path


def _sphere(shape, radius_vox):
    z, y, x = np.indices(shape)
    c = [(n - 1) / 2 for n in shape]
    return np.sqrt((z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2) < radius_vox


def _limb(spacing_mm=2.0):
    """A limb-like cylinder running through the field of view: skin and fat, muscle, bone cortex, marrow."""
    n = int(round(160 / spacing_mm))
    z, y, x = np.indices((n, n, n)) * spacing_mm
    r = np.hypot(y - 80, x - 80)
    a = np.select([r < 13, r < 18, r < 52, r < 60], [320, 10, 120, 300], 0).astype(np.float32)
    return a + RNG.normal(0, 8, a.shape)


def _brainmesh(*args):
    code = "import sys; from BrainMeshLib.cli import main; sys.exit(main())"
    env = {"PYTHONPATH": f"{ROOT / 'BrainMeshModule'}:{ROOT / 'VesselModule'}", "PATH": "/usr/bin:/bin",
           "VTK_DEFAULT_OPENGL_WINDOW": "vtkEGLRenderWindow"}
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=600)


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _assert_refused(proc, out, inputs, what):
    assert proc.returncode == 2, f"{what}: exit {proc.returncode}, expected 2 (bad input); stderr: {proc.stderr[-400:]}"
    lines = [line for line in proc.stderr.splitlines() if "error" in line]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, f"{what}: not one clear line: {proc.stderr[-600:]}"
    assert not out.exists() or not any(out.rglob("*")), f"{what}: files were written into {out}"
    for path, sha in inputs.items():
        assert _sha(path) == sha, f"{what}: the input {path} was modified"
    return lines[0]


NOT_HEADS = {
    "a 40 mm cube of noise": (lambda: RNG.random((40, 40, 40)), (1.0, 1.0, 1.0), "field of view"),
    "a head-sized block of noise": (lambda: RNG.random((90, 100, 90)), (2.0, 2.0, 2.0), "correlate"),
    "a uniform ball": (lambda: 100.0 * _sphere((80, 100, 80), 35) + RNG.normal(0, 3, (80, 100, 80)),
                       (2.0, 2.0, 2.0), "correlate"),
    "a ball with a smooth bias": (lambda: (100.0 + 20 * np.sin(np.indices((80, 100, 80))[1] / 20.0))
                                  * _sphere((80, 100, 80), 35) + RNG.normal(0, 3, (80, 100, 80)),
                                  (2.0, 2.0, 2.0), "structure"),
    "a limb": (_limb, (2.0, 2.0, 2.0), "no brain found"),
}


@pytest.mark.parametrize("name", list(NOT_HEADS))
def test_a_volume_that_is_not_a_head_is_refused_with_what_was_measured(tmp_path, name):
    """A user who gives the wrong file must hear so at once, not get a head mesh of noise."""
    make, spacing, said = NOT_HEADS[name]
    t1 = _write(tmp_path, "t1.nii.gz", make(), spacing)
    out = tmp_path / "out"
    line = _assert_refused(_brainmesh("run", "--t1", t1, "--out", out, "--quiet"), out, {t1: _sha(t1)}, name)
    assert said in line, f"{name}: the refusal does not say what was measured: {line}"


DEGENERATE = {
    "a 4-voxel image": (lambda: RNG.random((4, 4, 4)) * 100, (1.0, 1.0, 1.0), "at least 8"),
    "a 1e-6 mm spacing": (lambda: RNG.random((20, 20, 20)) * 100, (1e-6, 1e-6, 1e-6), "voxel spacing"),
    "a 50 mm spacing": (lambda: RNG.random((20, 20, 20)) * 100, (50.0, 50.0, 50.0), "voxel spacing"),
}


@pytest.mark.parametrize("command", ["compartments", "vessels", "surfaces", "register", "run"])
@pytest.mark.parametrize("name", list(DEGENERATE))
def test_degenerate_inputs_are_refused_by_every_stage(tmp_path, name, command):
    """A few voxels a side or a broken spacing must give a clear refusal, never an internal error."""
    make, spacing, said = DEGENERATE[name]
    img = _write(tmp_path, "img.nii.gz", make(), spacing)
    out = tmp_path / "out"
    args = {"compartments": ["--t1", img, "--out", out], "vessels": ["--mra", img, "--out", out],
            "surfaces": ["--labels", img, "--out", out], "run": ["--t1", img, "--out", out],
            "register": ["--fixed", img, "--moving", img, "--out-transform", out / "t.tfm"]}[command]
    line = _assert_refused(_brainmesh(command, *args, "--quiet"), out, {img: _sha(img)}, f"{command} with {name}")
    assert said in line, f"{command} with {name}: {line}"


def test_the_phantom_passes_the_gate_at_every_test_spacing(phantom_dir):
    """The gate must never stop the project's own phantom (the demo and most tests run on it)."""
    m = check_head(sitk.ReadImage(str(phantom_dir / "T1.nii.gz"), sitk.sitkFloat32))
    assert m.autocorrelation > MIN_AUTOCORRELATION and m.structure > MIN_STRUCTURE


REAL_T1 = [("seg3d_mit", "MR_T1_wholehead.nii.gz"), ("chris_ccbync", "chris_t1.nii.gz"),
           ("spm12_mni", "single_subj_T1.nii"), ("spm12_mni", "avg152T1.nii"), ("stroke_mit", "T1.nii.gz")]


@pytest.mark.realdata
@pytest.mark.parametrize("parts", REAL_T1, ids=[p[0] for p in REAL_T1])
def test_real_heads_pass_the_gate_with_a_margin(parts):
    """Every real T1 here (whole heads, a template, a brain-extracted brain) passes, each measure
    at least 30 % above its threshold: unseen heads vary, and a refused head is a lost user."""
    img = sitk.ReadImage(str(real_data(*parts)), sitk.sitkFloat32)
    m = check_head(img)
    assert m.foreground_ml > 1.3 * MIN_FOREGROUND_ML, m
    assert min(m.extent_mm) > 1.3 * MIN_HEAD_EXTENT_MM, m
    assert m.autocorrelation > 1.3 * MIN_AUTOCORRELATION, m
    assert m.structure > 1.3 * MIN_STRUCTURE, m


def test_noise_and_a_ball_fail_by_a_margin():
    """The measures separate noise and a featureless ball from heads by a margin, not by luck."""
    noise = sitk.GetImageFromArray(RNG.random((90, 100, 90)).astype(np.float32))
    noise.SetSpacing((2.0, 2.0, 2.0))
    assert measure_head(noise).autocorrelation < 0.5 * MIN_AUTOCORRELATION
    ball = sitk.GetImageFromArray((100.0 * _sphere((80, 100, 80), 35) + RNG.normal(0, 3, (80, 100, 80))).astype(np.float32))
    ball.SetSpacing((2.0, 2.0, 2.0))
    assert measure_head(ball).structure < 0.8 * MIN_STRUCTURE
    with pytest.raises(InputError, match="not a head scan"):
        check_head(ball)
