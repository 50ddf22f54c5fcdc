"""Every file and folder of a results folder (``brainmesh run --out DIR``), by name.

The names are the contract of docs/DESIGN.md ("Results folder"): the stages, the scene and
the Slicer side take them from :class:`RunPaths` instead of repeating literals. Standard
library only: :mod:`BrainMeshLib.slicer.scene` imports this while Slicer starts.
"""

import os
import re
from dataclasses import dataclass
from pathlib import Path, PurePath, PurePosixPath
from typing import Dict, Union

#: folders whose files their writers name (report pictures, the phantom, the Slicer module's scene copies)
_OPAQUE = ("report_files", "phantom", "scene")


@dataclass(frozen=True)
class RunPaths:
    """The files and folders of the results folder *root*, as docs/DESIGN.md ("Results folder") lists them.

    ``RunPaths(out_dir).labels`` is ``out_dir / "labels.nii.gz"``; ``NAMES`` (a
    ``RunPaths(PurePosixPath())``) gives the same names relative to the folder, with ``/``
    on every system (help texts, stage-record keys). *modality* is T1, T2, MRA, MRV or CT;
    *name* a compartment or vessel system (docs/DESIGN.md labels).
    """
    root: Union[Path, PurePath]

    def __post_init__(self):
        if not isinstance(self.root, PurePath):
            object.__setattr__(self, "root", Path(os.fspath(self.root)))

    # ---- folders
    @property
    def registration_dir(self):
        """registration/: rigid registrations of T2, MRA, MRV, CT to the T1."""
        return self.root / "registration"

    @property
    def inputs_dir(self):
        """inputs/: inputs as the stages read them (NIfTI copies of .mgz; the Slicer module's exports)."""
        return self.root / "inputs"

    @property
    def surfaces_dir(self):
        """surfaces/: one closed surface per compartment and vessel system."""
        return self.root / "surfaces"

    @property
    def report_files(self):
        """report_files/: the pictures of report.html."""
        return self.root / "report_files"

    @property
    def curves_dir(self):
        """centerlines/: the scene's centerline curves, one .mrk.json each."""
        return self.root / "centerlines"

    @property
    def scene_dir(self):
        """scene/: the files of the nodes the Slicer module adds to the open scene."""
        return self.root / "scene"

    @property
    def review_dir(self):
        """review/: the Slicer modules' edited segmentations, handed to the review loop."""
        return self.root / "review"

    @property
    def cache_dir(self):
        """.brainmesh/: the stage records and the review loop's working files."""
        return self.root / ".brainmesh"

    @property
    def phantom_dir(self):
        """phantom/: ``brainmesh demo``'s phantom and its truth (``brainmesh phantom``'s layout)."""
        return self.root / "phantom"

    # ---- registration and inputs
    def transform(self, modality: str):
        """registration/<M>.tfm: maps T1 physical points to *modality*'s (ITK resampling convention)."""
        return self.registration_dir / f"{modality}.tfm"

    def registration_record(self, modality: str):
        """registration/<M>.json: the registration's quality record."""
        return self.registration_dir / f"{modality}.json"

    def on_t1(self, modality: str):
        """registration/<M>_on_T1.nii.gz: *modality* resampled onto the T1 grid."""
        return self.registration_dir / f"{modality}_on_T1.nii.gz"

    def input_copy(self, modality: str, suffix: str = ".nii.gz"):
        """inputs/<M>.nii.gz (a readable copy of an .mgz input) or inputs/<M>.nrrd (the Slicer module's export)."""
        return self.inputs_dir / f"{modality}{suffix}"

    @property
    def volume_names(self):
        """inputs/volume-names.json: the Slicer node name of each other registered volume (file stem -> name)."""
        return self.inputs_dir / "volume-names.json"

    # ---- compartments
    @property
    def labels(self):
        """labels.nii.gz: compartments 1-8 on the T1 grid."""
        return self.root / "labels.nii.gz"

    @property
    def compartments_seg(self):
        """compartments.seg.nrrd: the compartments as a Slicer segmentation."""
        return self.root / "compartments.seg.nrrd"

    @property
    def volume_biometrics(self):
        """volume_biometrics.tsv: the volume rows of the biometrics (``run`` merges them into biometrics.tsv)."""
        return self.root / "volume_biometrics.tsv"

    @property
    def volume_biometrics_schema(self):
        """volume_biometrics.schema.tsv: its column types and units for Slicer."""
        return self.root / "volume_biometrics.schema.tsv"

    @property
    def quality(self):
        """quality.json: what ran (head gate, brain extraction, atlas) and the out-of-range flags."""
        return self.root / "quality.json"

    # ---- surfaces and tetrahedra
    def surface(self, name: str, suffix: str = ".vtp"):
        """surfaces/<name>.vtp (LPS mm), or its export surfaces/<name>.stl."""
        return self.surfaces_dir / f"{name}{suffix}"

    @property
    def head_mesh(self):
        """head_mesh.vtu: the tetrahedral head mesh (cell data "label")."""
        return self.root / "head_mesh.vtu"

    @property
    def head_mesh_msh(self):
        """head_mesh.msh: the same for gmsh."""
        return self.root / "head_mesh.msh"

    @property
    def mesh_quality(self):
        """mesh_quality.tsv: tetrahedra and surface quality."""
        return self.root / "mesh_quality.tsv"

    @property
    def surface_biometrics(self):
        """surface_biometrics.tsv: the surface rows of the biometrics."""
        return self.root / "surface_biometrics.tsv"

    @property
    def head_obj(self):
        """head.obj: every surface in one Wavefront file (materials in head.mtl)."""
        return self.root / "head.obj"

    @property
    def head_mtl(self):
        """head.mtl: the materials (label colours) of head.obj."""
        return self.root / "head.mtl"

    @property
    def head_gltf(self):
        """head.gltf: every surface in one glTF file."""
        return self.root / "head.gltf"

    # ---- vessels
    @property
    def vessel_labels(self):
        """vessel_labels.nii.gz: arteries 9 and veins 10 on the T1 grid."""
        return self.root / "vessel_labels.nii.gz"

    @property
    def vessels_seg(self):
        """vessels.seg.nrrd: the vessels as a Slicer segmentation."""
        return self.root / "vessels.seg.nrrd"

    @property
    def vessels_json(self):
        """vessels.json: the vessel stage's summary (volumes, notes, centerline failures)."""
        return self.root / "vessels.json"

    @property
    def centerlines(self):
        """centerlines.vtp: centerlines (point data Radius mm; cell data Type, BranchId)."""
        return self.root / "centerlines.vtp"

    @property
    def centerlines_mrk(self):
        """centerlines.mrk.json: the centerlines as Slicer curves."""
        return self.root / "centerlines.mrk.json"

    @property
    def branches(self):
        """branches.tsv: the vessel graph's branches."""
        return self.root / "branches.tsv"

    @property
    def branches_schema(self):
        """branches.schema.tsv: its column types and units for Slicer."""
        return self.root / "branches.schema.tsv"

    # ---- hex mesh
    @property
    def hexmesh(self):
        """hexmesh.vtu: the structured hexahedral vessel mesh (cell data region)."""
        return self.root / "hexmesh.vtu"

    @property
    def hexmesh_msh(self):
        """hexmesh.msh: the same for gmsh, boundaries as physical groups."""
        return self.root / "hexmesh.msh"

    @property
    def hexmesh_boundary(self):
        """hexmesh_boundary.vtp: its boundary quads (cell data boundary)."""
        return self.root / "hexmesh_boundary.vtp"

    @property
    def hex_quality(self):
        """hex_quality.tsv: the hex mesh's quality."""
        return self.root / "hex_quality.tsv"

    # ---- flow and dye
    @property
    def flow(self):
        """flow.tsv: Poiseuille flow per branch."""
        return self.root / "flow.tsv"

    @property
    def centerlines_flow(self):
        """centerlines_flow.vtp: the centerlines with pressure (mmHg), flow (mL/min) and velocity (mm/s)."""
        return self.root / "centerlines_flow.vtp"

    @property
    def dye(self):
        """dye.tsv: dye concentration per branch and time step."""
        return self.root / "dye.tsv"

    @property
    def dye_vtp(self):
        """dye.vtp: the centerlines with one concentration array per time step."""
        return self.root / "dye.vtp"

    # ---- biometrics, report, scene
    @property
    def biometrics(self):
        """biometrics.tsv: volume, surface and vessel rows against literature ranges."""
        return self.root / "biometrics.tsv"

    @property
    def report(self):
        """report.html: slice overlays, renderings and tables (pictures in report_files/)."""
        return self.root / "report.html"

    @property
    def scene_mrml(self):
        """scene.mrml: every result as a Slicer node under one folder."""
        return self.root / "scene.mrml"

    @property
    def scene_mrb(self):
        """scene.mrb: the same scene in one bundle."""
        return self.root / "scene.mrb"

    def curve(self, name: str):
        """centerlines/<curve>.mrk.json: one centerline curve of the scene."""
        return self.curves_dir / f"{name}.mrk.json"

    @property
    def dye_sequence(self):
        """dye.seq.mrb: the scene's dye sequence (a time slider)."""
        return self.root / "dye.seq.mrb"

    @property
    def dye_frame(self):
        """dye_frame.vtk: the model the dye sequence shows."""
        return self.root / "dye_frame.vtk"

    @property
    def color_table(self):
        """BrainMeshViridis.ctbl: the scene's colour table for scalars."""
        return self.root / "BrainMeshViridis.ctbl"

    # ---- the Slicer modules' review files
    @property
    def review_compartments(self):
        """review/compartments.seg.nrrd: the edited compartments segmentation."""
        return self.review_dir / "compartments.seg.nrrd"

    @property
    def review_vessels(self):
        """review/vessels.seg.nrrd: the edited vessels segmentation."""
        return self.review_dir / "vessels.seg.nrrd"

    # ---- stage records and review working files
    @property
    def stage_record(self):
        """.brainmesh/stages.json: each stage's key and output hashes."""
        return self.cache_dir / "stages.json"

    @property
    def lock(self):
        """.brainmesh/lock: the owner (pid, host) of the run writing the folder now; one writer at a time."""
        return self.cache_dir / "lock"

    @property
    def run_inputs(self):
        """.brainmesh/inputs.json: the run's input paths (the review loop rebuilds report and scene)."""
        return self.cache_dir / "inputs.json"

    @property
    def biometrics_merge(self):
        """.brainmesh/biometrics_merge.tsv: working copy of the biometrics merge."""
        return self.cache_dir / "biometrics_merge.tsv"

    def edited(self, file_name: str):
        """.brainmesh/edited_<file>: the reviewer's last edit of labels.nii.gz or vessel_labels.nii.gz."""
        return self.cache_dir / f"edited_{file_name}"

    # ---- every name at once
    def named(self) -> Dict[str, PurePath]:
        """attribute -> path of every fixed file and folder (the parametrised ones not included)."""
        return {k: getattr(self, k) for k, v in vars(type(self)).items() if isinstance(v, property)}

    def templates(self) -> Dict[str, PurePath]:
        """The parametrised names with ``<M>``, ``<name>``, ``<curve>``, ``<file>`` standing for the parameter."""
        return {"transform": self.transform("<M>"), "registration_record": self.registration_record("<M>"),
                "on_t1": self.on_t1("<M>"), "input_copy": self.input_copy("<M>"),
                "input_copy_nrrd": self.input_copy("<M>", ".nrrd"), "surface": self.surface("<name>"),
                "surface_stl": self.surface("<name>", ".stl"), "curve": self.curve("<curve>"),
                "edited": self.edited("<file>")}

    def owns(self, path) -> bool:
        """True when *path* (absolute, or relative to the folder) is a file or folder this layout names."""
        path = PurePath(path)
        if path.is_absolute():
            try:
                path = path.relative_to(self.root)
            except ValueError:   # outside the folder
                return False
        rel = PurePosixPath(path.as_posix())
        names = RunPaths(PurePosixPath())
        if rel in names.named().values() or (rel.parts and rel.parts[0] in _OPAQUE and len(rel.parts) > 1):
            return True
        for template in names.templates().values():
            pattern = re.escape(str(template))
            for stand_in in ("<M>", "<name>", "<curve>", "<file>"):
                pattern = pattern.replace(re.escape(stand_in), "[^/]+")
            if re.fullmatch(pattern, str(rel)):
                return True
        return False


#: the names relative to a results folder, "/"-separated (``NAMES.labels`` is ``labels.nii.gz``)
NAMES = RunPaths(PurePosixPath())
