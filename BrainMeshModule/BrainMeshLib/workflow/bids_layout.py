"""A BIDS dataset's participants and their inputs (pybids), and the BIDS-derivative names of a run.

Recognised per subject and session, in ``anat/`` (CT also in ``ct/``), ``.nii`` or ``.nii.gz``:

=========  ===========================================================================
T1         ``*_T1w`` (required; the reference grid of every output)
T2         ``*_T2w``
MRA        ``*_angio`` whose ``acq`` is not a venography label (``acq-tof``, none, ...)
MRV        ``*_angio`` with ``acq-`` one of :data:`MRV_ACQ` (e.g. ``_acq-mrv_angio``)
CT         ``*_ct`` (the skull and the head's outline from it, as ``brainmesh run --ct``)
=========  ===========================================================================

When several files match one role, the one with the fewest other entities (``run``, ``rec``,
``ce``...) and then the lowest run and name is taken; the others are recorded as ignored.
The derivative names are docs/DESIGN.md, "BIDS derivatives".
"""

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

from BrainMeshLib import __version__
from BrainMeshLib.core import labels as L
from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.core.run_paths import RunPaths

#: ``acq-`` labels of an ``_angio`` that make it the MR venogram (compared lower-case)
MRV_ACQ = ("mrv", "venous", "vein", "veins", "venogram", "venography", "tofvenous", "pcvenous")
#: the roles a participant's files can take, in run order
ROLES = ("T1", "T2", "MRA", "MRV", "CT")
#: BIDS-style names of the roles (the ``from-`` label of a transform)
ROLE_LABEL = {"T1": "T1w", "T2": "T2w", "MRA": "TOF", "MRV": "MRV", "CT": "CT"}
#: BIDS labels (alphanumeric) of the label values, for file names and the dseg table's abbreviation
ABBREVIATION = {"scalp": "Scalp", "skull": "Skull", "csf": "CSF", "grey_matter": "GM", "white_matter": "WM",
                "lateral_ventricles": "LatVent", "third_ventricle": "3rdVent", "fourth_ventricle": "4thVent",
                "arteries": "Art", "veins": "Vein"}
#: the folder of each subject (and session) holding the BrainMesh results folder of its run
RUN_FOLDER = "brainmesh"
_IMAGE_EXT = (".nii", ".nii.gz")
_LABEL = re.compile(r"^[A-Za-z0-9]+$")


@dataclass
class Participant:
    """One subject (and session) of the dataset with the files found for each role."""
    label: str                                  # without "sub-"
    session: Optional[str] = None               # without "ses-"
    inputs: Dict[str, Path] = field(default_factory=dict)   # role -> file
    ignored: List[str] = field(default_factory=list)        # "path: why"

    @property
    def key(self) -> str:
        """sub-<label>[_ses-<session>]: the prefix of every derivative file name."""
        return f"sub-{self.label}" + (f"_ses-{self.session}" if self.session else "")

    def to_json(self) -> dict:
        return {"participant_id": f"sub-{self.label}", "session": self.session,
                "inputs": {k: str(v) for k, v in self.inputs.items()}, "ignored": list(self.ignored)}

    @classmethod
    def from_json(cls, d: dict) -> "Participant":
        return cls(d["participant_id"][4:], d.get("session"), {k: Path(v) for k, v in d["inputs"].items()},
                   list(d.get("ignored", [])))


def clean_label(text: str, what: str, prefix: str) -> str:
    """A participant/session label given on the command line, without its ``sub-``/``ses-``."""
    label = text[len(prefix):] if text.startswith(prefix) else text
    if not _LABEL.match(label):
        raise InputError(f"{what} {text!r}: a BIDS label is letters and digits only")
    return label


def _role(entities: dict) -> Optional[str]:
    suffix = entities.get("suffix")
    if suffix == "T1w":
        return "T1"
    if suffix == "T2w":
        return "T2"
    if suffix == "angio":
        return "MRV" if str(entities.get("acquisition", "")).lower() in MRV_ACQ else "MRA"
    if suffix == "ct":
        return "CT"
    return None


def _choose(candidates: List[Tuple[dict, Path]]) -> Tuple[Path, List[Path]]:
    """The file a role takes among several (fewest extra entities, lowest run, name), and the rest."""
    plain = {"subject", "session", "suffix", "extension", "datatype", "acquisition"}

    def rank(item):
        ent, path = item
        return (len(set(ent) - plain), int(ent.get("run", 0) or 0), path.name)
    ordered = sorted(candidates, key=rank)
    return ordered[0][1], [p for _, p in ordered[1:]]


def discover(bids_dir: Path, participant_labels: Sequence[str] = (), session_labels: Sequence[str] = (),
             ignore: Iterable[str] = (), output_dir: Optional[Path] = None) -> List[Participant]:
    """The participants (one per subject and session) of *bids_dir*, sorted, with their inputs.

    *participant_labels*, *session_labels*: keep only these (labels with or without the prefix);
    a label the dataset lacks is an :class:`InputError`. *ignore*: roles to leave out (T2, MRA,
    MRV). *output_dir*: left out of the index when it lies inside the dataset.
    """
    bids_dir = Path(bids_dir)
    if not bids_dir.is_dir():
        raise InputError(f"BIDS_DIR {bids_dir}: not a folder")
    if not (bids_dir / "dataset_description.json").is_file():
        raise InputError(f"BIDS_DIR {bids_dir}: no dataset_description.json (not a BIDS dataset)")
    wanted = [clean_label(t, "--participant-label", "sub-") for t in participant_labels]
    sessions = [clean_label(t, "--session-label", "ses-") for t in session_labels]
    from bids import BIDSLayout, BIDSLayoutIndexer      # heavy (SQL index): only when a dataset is read
    skip = ["derivatives", "sourcedata", "code", "stimuli", "models", re.compile(r"/\.")]
    if output_dir is not None:
        try:
            skip.append(str(Path(output_dir).resolve().relative_to(bids_dir.resolve())))
        except ValueError:
            pass
    layout = BIDSLayout(str(bids_dir), validate=False, derivatives=False,   # sidecars are not read: no metadata index
                        indexer=BIDSLayoutIndexer(validate=False, ignore=skip, index_metadata=False))
    subjects = sorted(layout.get_subjects())
    missing = [w for w in wanted if w not in subjects]
    if missing:
        raise InputError(f"--participant-label {' '.join(missing)}: no such subject in {bids_dir} "
                         f"(it has {', '.join(subjects) or 'none'})")
    subjects = [s for s in subjects if not wanted or s in wanted]
    if not subjects:
        raise InputError(f"BIDS_DIR {bids_dir}: no sub-* folders")
    found_sessions = set(layout.get_sessions())
    unknown = [s for s in sessions if s not in found_sessions]
    if unknown:
        raise InputError(f"--session-label {' '.join(unknown)}: no such session in {bids_dir}")
    ignore = set(ignore)
    out: List[Participant] = []
    for sub in subjects:
        files = layout.get(subject=sub, extension=list(_IMAGE_EXT))
        by_session: Dict[Optional[str], List] = {}
        for f in files:
            ent, path = f.get_entities(), Path(f.path)
            if path.relative_to(bids_dir).parts[0] != f"sub-{sub}":
                continue       # a BIDS name outside the subject's folder (a stray copy, another derivative)
            by_session.setdefault(ent.get("session"), []).append((ent, path))
        for ses in sorted(by_session, key=lambda s: s or ""):
            if sessions and ses not in sessions:
                continue
            p = Participant(sub, ses)
            roles: Dict[str, List] = {}
            for ent, path in by_session[ses]:
                role = _role(ent)
                datatype = ent.get("datatype")
                if role is None or not (datatype == "anat" or (role == "CT" and datatype in (None, "ct"))):
                    continue
                if role in ignore:
                    p.ignored.append(f"{path.relative_to(bids_dir)}: left out (--ignore {role})")
                    continue
                roles.setdefault(role, []).append((ent, path))
            for role in ROLES:
                if role in roles:
                    chosen, rest = _choose(roles[role])
                    p.inputs[role] = chosen
                    p.ignored += [f"{r.relative_to(bids_dir)}: another {role} ({chosen.name} taken)" for r in rest]
            out.append(p)
    return out


# ---------------------------------------------------------------- derivative names

class DerivativeNames:
    """The BIDS-derivative files of one participant in OUTPUT_DIR (docs/DESIGN.md, "BIDS derivatives")."""

    def __init__(self, output_dir: Path, label: str, session: Optional[str] = None):
        self.root = Path(output_dir)
        self.prefix = f"sub-{label}" + (f"_ses-{session}" if session else "")
        self.folder = self.root / f"sub-{label}"
        if session:
            self.folder = self.folder / f"ses-{session}"

    @property
    def run_dir(self) -> Path:
        """brainmesh/: the BrainMesh results folder of the participant's run (with its stage cache)."""
        return self.folder / RUN_FOLDER

    def _f(self, sub: str, rest: str) -> Path:
        return (self.folder / sub if sub else self.folder) / f"{self.prefix}_{rest}"

    @property
    def status(self) -> Path:
        return self._f("", "status.json")

    @property
    def dseg(self) -> Path:
        return self._f("anat", "space-T1w_dseg.nii.gz")

    @property
    def dseg_tsv(self) -> Path:
        return self._f("anat", "space-T1w_dseg.tsv")

    def xfm(self, role: str) -> Path:
        return self._f("anat", f"from-{ROLE_LABEL[role]}_to-T1w_mode-image_xfm.tfm")

    def surface(self, name: str) -> Path:
        return self._f("mesh", f"space-T1w_label-{ABBREVIATION.get(name, name)}_surf.vtp")

    @property
    def biometrics(self) -> Path:
        return self._f("", "biometrics.tsv")

    @property
    def report(self) -> Path:
        return self._f("", "report.html")

    @property
    def scene(self) -> Path:
        return self._f("", "scene.mrb")

    def copies(self) -> List[Tuple[Path, Path]]:
        """(file of the results folder, its derivative name) for every file copied as it is."""
        run = RunPaths(self.run_dir)
        pairs = [(run.transform(role), self.xfm(role)) for role in ("T2", "MRA", "MRV", "CT")]
        pairs += [(run.surface(lab.name), self.surface(lab.name)) for lab in L.LABELS]
        pairs += [
            (run.head_mesh, self._f("mesh", "space-T1w_desc-head_tetmesh.vtu")),
            (run.head_mesh_msh, self._f("mesh", "space-T1w_desc-head_tetmesh.msh")),
            (run.hexmesh, self._f("mesh", "space-T1w_desc-vessels_hexmesh.vtu")),
            (run.hexmesh_msh, self._f("mesh", "space-T1w_desc-vessels_hexmesh.msh")),
            (run.centerlines, self._f("vessels", "space-T1w_centerlines.vtp")),
            (run.centerlines_mrk, self._f("vessels", "space-T1w_centerlines.mrk.json")),
            (run.branches, self._f("vessels", "branches.tsv")),
            (run.flow, self._f("vessels", "flow.tsv")),
            (run.dye, self._f("vessels", "dye.tsv")),
            (run.biometrics, self.biometrics),
            (run.mesh_quality, self._f("", "desc-tet_meshquality.tsv")),
            (run.hex_quality, self._f("", "desc-hex_meshquality.tsv")),
            (run.scene_mrb, self.scene),
        ]
        return pairs


def dseg_table(values: Iterable[int]) -> str:
    """The BIDS ``_dseg.tsv`` of *values*: index, name, abbreviation, color (#rrggbb)."""
    lines = ["index\tname\tabbreviation\tcolor"]
    for v in sorted(set(int(x) for x in values) - {0}):
        lab = L.BY_VALUE[v]
        lines.append(f"{v}\t{lab.name}\t{ABBREVIATION[lab.name]}\t#" + "".join(f"{c:02x}" for c in lab.color))
    return "\n".join(lines) + "\n"


def dataset_description(bids_dir: Path) -> dict:
    """dataset_description.json of the derivatives of *bids_dir* (BIDS 1.9: DatasetType, GeneratedBy,
    SourceDatasets)."""
    source = {}
    try:
        source = json.loads((Path(bids_dir) / "dataset_description.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        pass
    src = {"URL": Path(bids_dir).resolve().as_uri()}
    if source.get("DatasetDOI"):
        src["DOI"] = source["DatasetDOI"]
    if source.get("DatasetVersion") or source.get("Version"):
        src["Version"] = source.get("DatasetVersion") or source.get("Version")
    return {"Name": f"BrainMesh head models of {source.get('Name') or Path(bids_dir).name}",
            "BIDSVersion": source.get("BIDSVersion", "1.9.0"), "DatasetType": "derivative",
            "GeneratedBy": [{"Name": "BrainMesh", "Version": __version__,
                             "Description": "whole-head meshes from MRI after Hsu et al. 2015"}],
            "SourceDatasets": [src]}


def write_dataset_description(output_dir: Path, bids_dir: Path) -> Path:
    text = json.dumps(dataset_description(bids_dir), indent=2) + "\n"
    target = Path(output_dir) / "dataset_description.json"
    if target.is_file() and target.read_text(encoding="utf-8") == text:
        return target        # many runs share OUTPUT_DIR: rewrite only what changed
    return write_text(target, text)
