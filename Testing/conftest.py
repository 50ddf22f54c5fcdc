"""Shared fixtures: the project root, the real data folder and a small phantom made once per session."""

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
OUTPUT = ROOT / "Testing" / "_output"   # pictures a person can check (git-ignored)

for sub in ("BrainMeshModule", "VesselModule"):
    p = str(ROOT / sub)
    if p not in sys.path:
        sys.path.insert(0, p)

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

#: T1 voxel size of the session phantom (mm); every grid of the phantom scales with it
SMALL_PHANTOM_SPACING_MM = 1.5


def real_data(*parts: str) -> Path:
    """Path under ../shared/data; skips the test when the data is not there."""
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not available: {p}")
    return p


@pytest.fixture(scope="session")
def output_dir() -> Path:
    OUTPUT.mkdir(parents=True, exist_ok=True)
    return OUTPUT


@pytest.fixture(scope="session")
def phantom_dir(tmp_path_factory) -> Path:
    """The digital head phantom (seed 0, default noise and bias) at SMALL_PHANTOM_SPACING_MM."""
    from BrainMeshLib.phantom.writer import write_phantom
    from BrainMeshLib.core.progress import silent
    out = tmp_path_factory.mktemp("phantom")
    write_phantom(out, seed=0, spacing_mm=SMALL_PHANTOM_SPACING_MM, progress=silent())
    return out


def true_t2_transform(phantom: Path):
    """The phantom's true T2 -> T1 transform (truth/transforms.json) as a SimpleITK transform."""
    import json
    import numpy as np
    import SimpleITK as sitk
    m = np.array(json.loads((phantom / "truth" / "transforms.json").read_text(encoding="utf-8"))["T2"]["matrix"])
    return sitk.AffineTransform(m[:3, :3].ravel().tolist(), m[:3, 3].tolist())


@pytest.fixture(scope="session")
def segmented_phantom(phantom_dir):
    """(CompartmentResult, truth label array) of the session phantom segmented from its T1
    and T2 (true T2 transform): the labels a user of the demo gets, shared by the
    compartment tests and the meshing tests of segmented labels."""
    import SimpleITK as sitk
    from BrainMeshLib.segmentation.compartments import segment_compartments
    from BrainMeshLib.core.progress import silent
    t1 = sitk.ReadImage(str(phantom_dir / "T1.nii.gz"), sitk.sitkFloat32)
    t2 = sitk.ReadImage(str(phantom_dir / "T2.nii.gz"), sitk.sitkFloat32)
    result = segment_compartments(t1, t2, t2_to_t1=true_t2_transform(phantom_dir), progress=silent())
    truth = sitk.GetArrayFromImage(sitk.ReadImage(str(phantom_dir / "truth" / "labels.nii.gz")))
    return result, truth


#: modules that run whole stages on phantom or real heads (minutes each): marked "e2e" and left
#: out of the quick lane (`bash scripts/test.sh --quick`)
E2E_MODULES = {
    "test_bids_cluster",
    "test_centerlines", "test_compartments", "test_compartments_real", "test_ct_run", "test_freesurfer_run", "test_hexmesh",
    "test_learned_brain", "test_mesh_1mm", "test_mesh_segmented", "test_real_heads_15mm", "test_registration",
    "test_report", "test_run_pipeline", "test_sinuses", "test_slicer_logic", "test_slicer_review",
    "test_surface_polish", "test_surfaces", "test_ventricles_atlas", "test_vessel_segmentation", "test_volume_mesh",
}


#: modules that share a costly per-process result (a session fixture or a cached run) go to one
#: worker together (`--dist loadgroup`, scripts/test.sh); every other module is a group of its own,
#: as with `--dist loadfile`, so that its module fixtures are computed once
SHARED_WORKER = {
    # harness.brainmesh_run / vessel_run: the Slicer Logic on the phantom, once per process
    "test_slicer_logic": "slicer_phantom_runs", "test_slicer_review": "slicer_phantom_runs",
    "test_vessel_review": "slicer_phantom_runs",
    # test_surfaces.surfaces_run (cached per process) of the phantom truth
    "test_surfaces": "phantom_truth_surfaces", "test_volume_mesh": "phantom_truth_surfaces",
    "test_report": "phantom_truth_surfaces",
    # the session fixture segmented_phantom
    "test_compartments": "segmented_phantom", "test_mesh_segmented": "segmented_phantom",
    "test_ventricles_atlas": "segmented_phantom",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__
        if module in E2E_MODULES:
            item.add_marker(pytest.mark.e2e)
        item.add_marker(pytest.mark.xdist_group(SHARED_WORKER.get(module, module)))
