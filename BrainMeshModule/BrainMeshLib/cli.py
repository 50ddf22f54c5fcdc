"""The ``brainmesh`` command line (contract: docs/DESIGN.md, "Command line").

Every subcommand prints progress on stderr (``--quiet`` silences it) and exits 0 on
success, 2 on bad input with one line on stderr, 1 on an internal error. Inputs are never
modified; outputs are written atomically. Stage code is imported lazily so that
``--help`` answers at once.
"""

import argparse
import os
import re
import sys
import traceback
from pathlib import Path, PurePosixPath
from typing import List, Optional

from BrainMeshLib.core.errors import Cancelled, InputError
from BrainMeshLib.core.parallel import thread_count
from BrainMeshLib.core.progress import Progress
from BrainMeshLib.core.run_paths import NAMES, RunPaths


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line and exit 2."""

    def error(self, message):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message}\n")


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be positive")
    return value


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be between 0 and 1")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be at least 1")
    return value


#: --ignore of brainmesh bids: BIDS suffix -> the participant's input role
_BIDS_IGNORE = {"T2w": "T2", "angio": "MRA", "mrv": "MRV", "ct": "CT"}


def _check_outputs_apart(out_dir: Path, inputs: List[Optional[str]]) -> None:
    """Refuse an output folder that is an input file (inputs are never touched)."""
    for inp in inputs:
        if inp and Path(inp).exists() and Path(inp).resolve() == out_dir.resolve():
            raise InputError(f"--out {out_dir}: is an input; choose another output folder")
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out {out_dir}: exists and is not a folder")


# ---------------------------------------------------------------- subcommands

def cmd_info(args, progress: Progress) -> None:
    """Validate volumes the way every stage does and print their geometry (one line each)."""
    import numpy as np
    import SimpleITK as sitk
    from BrainMeshLib.io.imageio import read_image
    for path in args.images:
        img = read_image(path, what="image", allow_constant=args.allow_constant)
        arr = sitk.GetArrayViewFromImage(img)
        d = np.round(np.array(img.GetDirection()), 4).tolist()
        print(f"{path}\tsize={img.GetSize()}\tspacing_mm={tuple(round(s, 4) for s in img.GetSpacing())}"
              f"\torigin_mm={tuple(round(o, 3) for o in img.GetOrigin())}\tdirection={d}"
              f"\trange=({float(arr.min()):.4g}, {float(arr.max()):.4g})")


def cmd_phantom(args, progress: Progress) -> None:
    from BrainMeshLib.phantom.writer import write_phantom
    out = Path(args.out)
    _check_outputs_apart(out, [])
    write_phantom(out, seed=args.seed, spacing_mm=args.spacing, noise=args.noise,
                  bias=args.bias, progress=progress, spine=args.spine)


def cmd_stitch(args, progress: Progress) -> None:
    from BrainMeshLib.registration.stitching import stitch_files
    stitch_files(args.stations, args.out, rigid=args.rigid, progress=progress)


def cmd_spine(args, progress: Progress) -> None:
    from BrainMeshLib.workflow.spine import run_spine
    out = Path(args.out)
    _check_outputs_apart(out, args.stations)
    run_spine(args.stations, out, rigid=args.rigid, progress=progress)


def cmd_register(args, progress: Progress) -> None:
    from BrainMeshLib.registration.rigid import register_files
    register_files(args.fixed, args.moving, args.out_transform, out_volume=args.out_volume,
                   optimizer=args.optimizer, progress=progress)


def cmd_compartments(args, progress: Progress) -> None:
    from BrainMeshLib.workflow.pipeline import run_compartments
    out = Path(args.out)
    _check_outputs_apart(out, [args.t1, args.t2, args.aseg, args.ribbon, args.ct])
    run_compartments(args.t1, args.t2, out, progress=progress, aseg=args.aseg, ribbon=args.ribbon, ct=args.ct)


def cmd_surfaces(args, progress: Progress) -> None:
    from BrainMeshLib.workflow.pipeline import record_stage, run_surfaces
    out = Path(args.out)
    _check_outputs_apart(out, [args.labels])
    record_stage(out, "surfaces", args.labels, run_surfaces(args.labels, out, progress=progress))


def cmd_vessels(args, progress: Progress) -> None:
    from BrainMeshLib.workflow.vessel_stage import run_vessels
    from BrainMeshLib.vessels.vmtk_shim import require_vmtk
    require_vmtk()   # one line naming SlicerVMTK, exit 2, before anything is read or written
    out = Path(args.out)
    _check_outputs_apart(out, [args.mra, args.mrv, args.reference, args.seeds])
    seeds = None
    if args.seeds:
        from BrainMeshLib.vessels.seeds import read_seed_points
        seeds = read_seed_points(args.seeds, with_system=True)
    run_vessels(args.mra, args.mrv, out, reference=args.reference, progress=progress, seeds_lps=seeds)


def cmd_hexmesh(args, progress: Progress) -> None:
    from BrainMeshLib.workflow.vessel_stage import run_hexmesh
    from BrainMeshLib.workflow.pipeline import record_stage
    out = Path(args.out)
    _check_outputs_apart(out, [args.centerlines])
    record_stage(out, "hexmesh", args.centerlines, run_hexmesh(args.centerlines, out, progress=progress))


def cmd_flow(args, progress: Progress) -> None:
    from BrainMeshLib.workflow.vessel_stage import run_flow
    from BrainMeshLib.workflow.pipeline import record_stage
    out = Path(args.out)
    _check_outputs_apart(out, [args.centerlines])
    record_stage(out, "flow", args.centerlines, run_flow(args.centerlines, out, progress=progress))


def cmd_run(args, progress: Progress) -> None:
    from BrainMeshLib.workflow.pipeline import run_all
    out = Path(args.out)
    _check_outputs_apart(out, [args.t1, args.t2, args.mra, args.mrv, args.aseg, args.ribbon, args.ct])
    run_all(out, t1=args.t1, t2=args.t2, mra=args.mra, mrv=args.mrv, progress=progress,
            aseg=args.aseg, ribbon=args.ribbon, ct=args.ct)


def cmd_update(args, progress: Progress) -> None:
    from BrainMeshLib.workflow.pipeline import run_update
    out = Path(args.out)
    _check_outputs_apart(out, [args.labels, args.vessel_labels])
    run_update(out, labels=args.labels, vessel_labels=args.vessel_labels, progress=progress, skip=tuple(args.skip))


def cmd_bids(args, progress: Progress) -> int:
    """The BIDS App: participant level (Dask) or group level; exit 1 unless every participant is ok."""
    from BrainMeshLib.workflow.bids_layout import discover
    bids_dir, out = Path(args.bids_dir), Path(args.output_dir)
    if out.exists() and bids_dir.exists() and out.resolve() == bids_dir.resolve():
        raise InputError("OUTPUT_DIR: is BIDS_DIR; derivatives go to their own folder (e.g. BIDS_DIR/derivatives/brainmesh)")
    if out.exists() and not out.is_dir():
        raise InputError(f"OUTPUT_DIR {out}: exists and is not a folder")
    if args.scheduler and not re.match(r"^([a-z]+://)?[^\s:/]+(:\d+)?$", args.scheduler):
        raise InputError(f"--scheduler {args.scheduler!r}: not a scheduler address (tcp://host:port)")
    ignore = [_BIDS_IGNORE[i] for i in args.ignore]
    participants = discover(bids_dir, args.participant_label, args.session_label, ignore=ignore, output_dir=out)
    if args.analysis_level == "group":
        from BrainMeshLib.workflow.group import merge_participants, participants_with_outputs, write_group
        if not args.participant_label and not args.session_label:
            participants = merge_participants(participants, participants_with_outputs(out))
        rows = write_group(out, participants, progress=progress)["rows"]
        return 0 if all(r["status"] == "ok" for r in rows) else 1
    from BrainMeshLib.workflow.cohort import run_participants
    statuses = run_participants(bids_dir, out, participants, workers=args.workers, scheduler=args.scheduler,
                                progress=progress, max_voxels=args.max_voxels, retries=args.retries)
    failed = [s for s in statuses if s["status"] != "ok"]
    progress(1.0, f"{len(statuses) - len(failed)} of {len(statuses)} participants ok"
             + (f"; failed: {', '.join(p['participant_id'] + (' ses-' + p['session'] if p.get('session') else '') for p in failed)}"
                if failed else ""))
    return 1 if failed else 0


def cmd_demo(args, progress: Progress) -> None:
    from BrainMeshLib.workflow.pipeline import run_demo
    run_demo(Path(args.out), seed=args.seed, spacing_mm=args.spacing, progress=progress)


# ---------------------------------------------------------------- parser

_OUT_HELP = "output folder (created if missing)"
_CENTERLINES_HELP = f"{NAMES.centerlines} of brainmesh vessels (point data Radius, mm)"
_CT_HELP = ("head CT in Hounsfield units (optional; any grid, registered to the T1): the skull and the head's "
            "outline from it instead of the MRI")
#: the output files as the help texts name them
_OUT = RunPaths(PurePosixPath("OUT"))


def _freesurfer_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--aseg", default=None,
                   help="FreeSurfer aseg.mgz or aparc+aseg.mgz: its grey/white matter and ventricles replace "
                        "BrainMesh's inside the cranial cavity (registered to the T1 when it lies elsewhere)")
    p.add_argument("--ribbon", default=None, help="FreeSurfer ribbon.mgz of the same subject (with --aseg): "
                                                  "its cortex and cerebral white matter refine the aseg's")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="brainmesh",
                     description="Whole-head meshes from MRI (T1, T2, MRA, MRV), after Hsu et al. 2015.")
    parser.add_argument("--version", action="version", version=f"brainmesh {__import__('BrainMeshLib').__version__}")
    common = _Parser(add_help=False)
    common.add_argument("--quiet", action="store_true", help="no progress on stderr")
    common.add_argument("--debug", action="store_true", help="show the traceback of an internal error")
    common.add_argument("--max-voxels", type=int, default=None,
                        help="refuse input volumes larger than this many voxels (default 400 M)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = sub.add_parser("info", parents=[common], help="validate input volumes and print their geometry",
                       description="Read each volume exactly as the stages do (same checks, same errors) "
                                   "and print size, spacing, origin, direction and value range.")
    p.add_argument("images", nargs="+", help="volume files or DICOM series folders")
    p.add_argument("--allow-constant", action="store_true", help="accept a volume with a single value")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("phantom", parents=[common], help="write the digital head phantom with its ground truth",
                       description="Write T1, T2, MRA, MRV of a procedural head (each on its own grid, rigidly "
                                   "misaligned) and truth/ (labels, transforms, centerlines).")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0): same seed, same bytes")
    p.add_argument("--spacing", type=_positive_float, default=None,
                   help="T1 voxel size in mm, 0.75 to 4 (default 1.0); every other grid scales with it (larger: smaller, faster phantom)")
    p.add_argument("--noise", type=_fraction, default=0.03, help="Rician noise sigma as a fraction of the reference signal (default 0.03; 0 to 0.25)")
    p.add_argument("--bias", type=_fraction, default=0.20, help="amplitude of the smooth multiplicative bias field (default 0.20; 0 to 0.6)")
    p.add_argument("--spine", action="store_true",
                   help="also OUT/spine/: four overlapping T2 stations (brain to sacrum) with table offsets and "
                        "gains, and their truth (spinal cord 11, spinal CSF 12 on the stitched grid)")
    p.set_defaults(func=cmd_phantom)

    p = sub.add_parser("register", parents=[common], help="rigid co-registration of a moving volume to a fixed one",
                       description="Rigid (Euler 3D) registration, Mattes mutual information. The transform maps "
                                   "fixed physical points to moving physical points (ITK resampling convention).")
    p.add_argument("--fixed", required=True, help="fixed image (usually the T1)")
    p.add_argument("--moving", required=True, help="moving image (T2, MRA, MRV, PD, FLAIR)")
    p.add_argument("--out-transform", required=True, help="output ITK transform file (.tfm)")
    p.add_argument("--out-volume", default=None, help="optional: the moving image resampled onto the fixed grid")
    p.add_argument("--optimizer", choices=["auto", "gradient", "oneplusone"], default="auto",
                   help="optimizer (default auto: the one measured best, see README)")
    p.set_defaults(func=cmd_register)

    p = sub.add_parser("stitch", parents=[common], help="overlapping stations of one sequence into one volume",
                       description="Place each station on its neighbour (translation, or rigid with --rigid, "
                                   "maximising the normalized correlation in their overlap), match its gain "
                                   "there and blend them (linear ramps across the overlaps) on a grid with the "
                                   "first station's orientation and voxel size. OUT's sidecar .json holds each "
                                   "station's correction (mm, LPS), gain and overlap correlation. Stations that "
                                   "do not overlap, differ in voxel size or orientation, or do not look alike "
                                   "in their overlap are refused.")
    p.add_argument("--stations", nargs="+", required=True, metavar="IMG",
                   help="two or more stations in acquisition order (each overlaps the next)")
    p.add_argument("--out", required=True, help="stitched volume (e.g. stitched_T2.nii.gz); its .json beside it")
    p.add_argument("--rigid", action="store_true", help="also estimate a rotation per station (patient motion)")
    p.set_defaults(func=cmd_stitch)

    p = sub.add_parser("spine", parents=[common], help="spinal cord and CSF from overlapping T2 stations",
                       description="Stitch the stations (as brainmesh stitch), then segment the spinal cord (11) and "
                                   "the spinal subarachnoid CSF (12) along the canal (multilevel Otsu, connectivity, "
                                   "the canal tracked slice by slice); writes DIR/stitched_T2.nii.gz (+ .json), "
                                   "DIR/spine_labels.nii.gz, DIR/surfaces/spinal_cord.vtp and spinal_csf.vtp, "
                                   "DIR/biometrics.tsv and DIR/spine_profile.tsv. With the brain station the spinal "
                                   "CSF ends at the foramen magnum, where it joins the cranial CSF.")
    p.add_argument("--stations", nargs="+", required=True, metavar="IMG",
                   help="T2 stations in acquisition order (e.g. brain, cervical-thoracic, thoracic-lumbar, lumbar-sacral)")
    p.add_argument("--out", required=True, help=_OUT_HELP)
    p.add_argument("--rigid", action="store_true", help="also estimate a rotation per station when stitching")
    p.set_defaults(func=cmd_spine)

    p = sub.add_parser("compartments", parents=[common], help="scalp, skull, CSF, grey and white matter labels",
                       description="Segment the head into the labels of docs/DESIGN.md on the T1 grid (bias "
                                   "correction, brain extraction, grey/white matter, CSF and ventricles, skull "
                                   f"and scalp); writes {_OUT.labels}, {_OUT.compartments_seg} and "
                                   f"{_OUT.biometrics}. A brain-extracted T1 gets no scalp or skull.")
    p.add_argument("--t1", required=True, help="T1-weighted volume (NIfTI, NRRD, MHA or a DICOM series folder): "
                                               "every label is on its grid")
    p.add_argument("--t2", default=None, help="T2 (any grid; it is registered to the T1) for CSF")
    p.add_argument("--ct", default=None, help=_CT_HELP)
    _freesurfer_options(p)
    p.add_argument("--out", required=True, help=_OUT_HELP)
    p.set_defaults(func=cmd_compartments)

    p = sub.add_parser("surfaces", parents=[common], help="surfaces and tetrahedral head mesh from a label map",
                       description="Closed, nested, intersection-free surfaces (0.2 mm apart) of every compartment "
                                   f"and the tetrahedral head mesh conforming to them; writes {_OUT.surface('<name>')} "
                                   f"(and .stl), {_OUT.head_mesh} and .msh, {_OUT.mesh_quality}.")
    p.add_argument("--labels", required=True, help=f"label map with the values of docs/DESIGN.md (e.g. {NAMES.labels} "
                                                   "of brainmesh compartments, or an edited one)")
    p.add_argument("--out", required=True, help=_OUT_HELP)
    p.set_defaults(func=cmd_surfaces)

    p = sub.add_parser("vessels", parents=[common], help="arteries and veins, centerlines, vessel graph",
                       description="Segment arteries (and veins) by Hessian vesselness, fast marching and a "
                                   "geodesic active contour; centerlines with radii and the branch graph; writes "
                                   f"{_OUT.vessel_labels}, {_OUT.vessels_seg}, {_OUT.surface('arteries')} "
                                   f"({NAMES.surface('veins').name}), {_OUT.centerlines}, {_OUT.centerlines_mrk}, "
                                   f"{_OUT.branches}.")
    p.add_argument("--mra", required=True, help="time-of-flight MR angiogram (arteries bright)")
    p.add_argument("--mrv", default=None, help="MR venogram (veins bright); without it the veins are not segmented")
    p.add_argument("--reference", default=None, help="grid to write vessel labels on (usually the T1)")
    p.add_argument("--seeds", default=None,
                   help="Slicer markups fiducials (.mrk.json): extra seed points (LPS/RAS, frame of --reference "
                        "or the MRA) for vessels the automatic seeding missed; a point labelled 'vein...' seeds the veins")
    p.add_argument("--out", required=True, help=_OUT_HELP)
    p.set_defaults(func=cmd_vessels)

    p = sub.add_parser("hexmesh", parents=[common], help="structured hexahedral vessel mesh from centerlines",
                       description="Structured hexahedral mesh of the vessel lumen swept along the centerlines "
                                   f"(butterfly cross-sections, meshed junctions); writes {_OUT.hexmesh} and "
                                   f"{_OUT.hex_quality}.")
    p.add_argument("--centerlines", required=True, help=_CENTERLINES_HELP)
    p.add_argument("--out", required=True, help=_OUT_HELP)
    p.set_defaults(func=cmd_hexmesh)

    p = sub.add_parser("flow", parents=[common], help="Poiseuille network flow and dye transport",
                       description="Steady Poiseuille flow through the vessel graph (conductance from each "
                                   "segment's radius and length) and the transport of a dye bolus along it; "
                                   f"writes {_OUT.flow} and {_OUT.dye}.")
    p.add_argument("--centerlines", required=True, help=_CENTERLINES_HELP)
    p.add_argument("--out", required=True, help=_OUT_HELP)
    p.set_defaults(func=cmd_flow)

    p = sub.add_parser("run", parents=[common], help="every stage on one subject",
                       description="Every stage on one subject into one results folder: registration of T2, "
                                   "MRA and MRV to the T1, compartments, vessels, surfaces and tetrahedra, hex "
                                   f"mesh, flow, biometrics, {NAMES.report} and {NAMES.scene_mrml}/{NAMES.scene_mrb} for Slicer. "
                                   "Stages whose inputs did not change since the last run are reused.")
    p.add_argument("--t1", required=True, help="T1-weighted volume: the reference grid of every result")
    p.add_argument("--t2", default=None, help="T2 for the CSF (optional; without it CSF comes from the T1)")
    p.add_argument("--mra", default=None, help="time-of-flight MR angiogram for the arteries (optional)")
    p.add_argument("--mrv", default=None, help="MR venogram for the veins (optional; used together with --mra)")
    p.add_argument("--ct", default=None, help=_CT_HELP)
    _freesurfer_options(p)
    p.add_argument("--out", required=True, help="results folder (created if missing; re-used on a re-run)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("update", parents=[common],
                       help="review loop: take an edited segmentation, re-run only what depends on it",
                       description="Take an edited label map (NIfTI/NRRD on the T1 grid, or a .seg.nrrd "
                                   "saved by Slicer) into a results folder and re-run only the stages "
                                   "downstream of it; unchanged stages are reused.")
    p.add_argument("--out", required=True, help="a results folder of brainmesh run / compartments")
    p.add_argument("--labels", default=None, help="edited compartments (labels 1-8)")
    p.add_argument("--vessel-labels", default=None, help="edited vessels (labels 9 arteries, 10 veins)")
    p.add_argument("--skip", action="append", choices=["hexmesh", "flow"], default=[],
                   help="a downstream stage to leave out (repeatable; the Vessel module's switches)")
    p.set_defaults(func=cmd_update)

    p = sub.add_parser("bids", parents=[common], help="BIDS App: many participants on Dask, then a group report",
                       description="BIDS-App conventions. participant: finds sub-*/[ses-*/]anat/*_T1w, _T2w, _angio "
                                   "(TOF), _acq-mrv_angio (MRV) and *_ct (recorded, not used yet), runs every stage "
                                   "of each participant as one Dask task (a local cluster, or --scheduler) and writes "
                                   "BIDS derivatives into OUTPUT_DIR (docs/DESIGN.md, 'BIDS derivatives'); a "
                                   "participant's failure is recorded and the others go on. group: OUTPUT_DIR/group/ "
                                   "(group.tsv, report.html) from the participants' outputs. Exit 0 when every "
                                   "participant is ok, 1 otherwise.")
    p.add_argument("bids_dir", metavar="BIDS_DIR", help="the BIDS dataset (read only)")
    p.add_argument("output_dir", metavar="OUTPUT_DIR", help="the derivatives folder (shared by parallel runs)")
    p.add_argument("analysis_level", choices=["participant", "group"], help="participant or group")
    p.add_argument("--participant-label", nargs="+", action="extend", default=[], metavar="L",
                   help="only these subjects (labels without 'sub-'; default all)")
    p.add_argument("--session-label", nargs="+", action="extend", default=[], metavar="S",
                   help="only these sessions (labels without 'ses-'; default all)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_positive_int, default=None,
                       help="size of the local Dask cluster (processes of one thread; default from the cores and memory)")
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="an existing Dask scheduler (tcp://host:port) instead of a local cluster")
    p.add_argument("--ignore", nargs="+", action="extend", default=[], choices=sorted(_BIDS_IGNORE),
                   help="leave these inputs out (T2w, angio = TOF, mrv, ct)")
    p.add_argument("--retries", type=int, default=1, help="retries of a task that raised (default 1; a lost "
                                                          "worker's task is rescheduled by the scheduler)")
    p.set_defaults(func=cmd_bids)

    p = sub.add_parser("demo", parents=[common], help="phantom + run: the README's first command",
                       description=f"Write the digital head phantom into {_OUT.phantom_dir} and run every stage on it "
                                   "into OUT; the phantom's truth/ makes the results' accuracy measurable.")
    p.add_argument("--out", default="demo", help="output folder (default ./demo)")
    p.add_argument("--seed", type=int, default=0, help="phantom random seed (default 0)")
    p.add_argument("--spacing", type=_positive_float, default=1.5,
                   help="phantom T1 voxel size in mm (default 1.5: a few minutes on 2 cores; 1.0 = full size)")
    p.set_defaults(func=cmd_demo)
    return parser


def _quiet_library_warnings():
    """VTK/VMTK and ITK print internal warnings (e.g. a centerline 'target not reached')
    that the stages already handle and record: keep them off the user's console.

    Only the console verbosity changes (VTK's error events, which Slicer's storage nodes
    rely on to detect unreadable files, still fire). Returns a function restoring the state.
    """
    import SimpleITK as sitk
    from vtkmodules.vtkCommonCore import vtkLogger
    previous = (vtkLogger.GetCurrentVerbosityCutoff(), sitk.ProcessObject.GetGlobalWarningDisplay())
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    sitk.ProcessObject.SetGlobalWarningDisplay(False)

    def restore():
        vtkLogger.SetStderrVerbosity(previous[0])
        sitk.ProcessObject.SetGlobalWarningDisplay(previous[1])
    return restore


def main(argv: Optional[List[str]] = None) -> int:
    if not os.environ.get("DISPLAY"):  # off-screen rendering (report pictures) without X
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # usage errors (2) and --help/--version (0)
        return int(exc.code or 0)
    restore_warnings = _quiet_library_warnings() if not args.debug else (lambda: None)
    progress = Progress(quiet=args.quiet, stage=args.command)
    saved_limit = os.environ.get("BRAINMESH_MAX_VOXELS")
    try:
        if args.max_voxels is not None:
            os.environ["BRAINMESH_MAX_VOXELS"] = str(args.max_voxels)
        try:                    # a bad thread count is refused before any work
            thread_count()
        except ValueError as exc:
            raise InputError(str(exc)) from None
        code = args.func(args, progress)
    except InputError as exc:
        print(f"brainmesh {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except Cancelled as exc:
        print(f"brainmesh {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"brainmesh {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # an internal error: say so in one line, traceback with --debug
        if args.debug:
            traceback.print_exc()
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"brainmesh {args.command}: internal error: {type(exc).__name__}: {msg} "
              "(run with --debug for the traceback)", file=sys.stderr)
        return 1
    finally:
        restore_warnings()
        if saved_limit is None:
            os.environ.pop("BRAINMESH_MAX_VOXELS", None)
        else:
            os.environ["BRAINMESH_MAX_VOXELS"] = saved_limit
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
