"""RunPaths: one object names every file and folder of a results folder, as docs/DESIGN.md lists them.

Users, scripts and the Slicer modules find results by these names; a name the code writes but the
contract does not list (or a file a run writes that no name covers) is a name that can drift.
"""

import dataclasses
import re
from pathlib import Path, PurePosixPath

import pytest

from BrainMeshLib.core.run_paths import NAMES, RunPaths
from conftest import ROOT

#: the files of a `brainmesh demo` folder (T1, T2, MRA, MRV), as the demo writes them
DEMO_FILES = """
.brainmesh/biometrics_merge.tsv .brainmesh/inputs.json .brainmesh/stages.json BrainMeshViridis.ctbl biometrics.tsv
branches.schema.tsv branches.tsv centerlines.mrk.json centerlines.vtp centerlines/artery_000.mrk.json
centerlines/vein_059.mrk.json centerlines_flow.vtp compartments.seg.nrrd dye.seq.mrb dye.tsv dye.vtp dye_frame.vtk
flow.tsv head.gltf head.mtl head.obj head_mesh.msh head_mesh.vtu hex_quality.tsv hexmesh.msh hexmesh.vtu
hexmesh_boundary.vtp labels.nii.gz mesh_quality.tsv phantom/T1.nii.gz phantom/truth/labels.nii.gz quality.json
registration/MRA.json registration/MRA.tfm registration/MRA_on_T1.nii.gz registration/MRV.json registration/MRV.tfm
registration/MRV_on_T1.nii.gz registration/T2.json registration/T2.tfm registration/T2_on_T1.nii.gz report.html
report_files/render_brain.png report_files/slices_axial.png scene.mrb scene.mrml surface_biometrics.tsv
surfaces/arteries.vtp surfaces/csf.stl surfaces/csf.vtp surfaces/grey_matter.vtp surfaces/veins.vtp
vessel_labels.nii.gz vessels.json vessels.seg.nrrd volume_biometrics.schema.tsv volume_biometrics.tsv
""".split()


def _design_listing() -> set:
    """The names docs/DESIGN.md's "Results folder" section lists (folders with their trailing /)."""
    text = (ROOT / "docs" / "DESIGN.md").read_text(encoding="utf-8")
    section = re.search(r"^## Results folder.*?(?=^## )", text, re.S | re.M)
    assert section, "docs/DESIGN.md has no 'Results folder' section"
    return set(re.findall(r"[A-Za-z0-9_.<>/-]+", section.group(0)))


def test_every_name_run_paths_gives_is_listed_in_the_design():
    """The code's names and the contract's must be the same list: a file the code names but the design
    does not list is a file users cannot rely on."""
    listed = _design_listing()
    missing = []
    for attr, rel in {**NAMES.named(), **NAMES.templates()}.items():
        name = f"{rel}/" if attr.endswith("_dir") or attr == "report_files" else str(rel)
        if name not in listed:
            missing.append(f"{attr}: {name}")
    assert not missing, f"RunPaths names these, docs/DESIGN.md's results folder does not list them: {missing}"


def test_every_file_of_a_demo_folder_is_named_by_run_paths(tmp_path):
    """A demo folder holds nothing RunPaths does not name, and it tells a stray file from a result."""
    for rel in DEMO_FILES:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"")
    layout = RunPaths(tmp_path)
    unnamed = [str(p.relative_to(tmp_path)) for p in sorted(tmp_path.rglob("*")) if not layout.owns(p)]
    assert not unnamed, f"files of a demo folder RunPaths does not name: {unnamed}"
    for stray in ("notes.txt", "surfaces/old/scalp.vtp", "registration/T2.txt", "labels.nii"):
        assert not layout.owns(tmp_path / stray), f"RunPaths claims the stray file {stray}"
    assert not layout.owns(tmp_path.parent / "labels.nii.gz"), "a file outside the folder is not the folder's"


def test_run_paths_are_paths_under_the_folder_and_the_names_are_relative():
    layout = RunPaths(str(Path("/data/run")))
    assert layout.labels == Path("/data/run/labels.nii.gz")
    assert layout.transform("T2") == Path("/data/run/registration/T2.tfm")
    assert layout.surface("scalp", ".stl") == Path("/data/run/surfaces/scalp.stl")
    assert layout.edited("labels.nii.gz") == Path("/data/run/.brainmesh/edited_labels.nii.gz")
    assert NAMES.on_t1("MRA") == PurePosixPath("registration/MRA_on_T1.nii.gz")
    assert str(NAMES.stage_record) == ".brainmesh/stages.json"
    with pytest.raises(dataclasses.FrozenInstanceError):
        layout.root = Path("/elsewhere")
