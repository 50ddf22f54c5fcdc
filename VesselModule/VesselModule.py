"""Vessel Mesh in 3D Slicer: arteries and veins, centerlines with radii, hex meshes and flow.

The Slicer face of the BrainMesh vessel core (:mod:`VesselLib`), after Hsu et al., Technologies
2015, 3(2):126 (doi:10.3390/technologies3020126): vesselness and segmentation of the arteries
(TOF-MRA) and veins (MRV), surfaces, VMTK centerlines with the maximal-inscribed-sphere
radius, a vessel graph and a table of branches; a structured hexahedral mesh swept along the
centerlines; a Poiseuille network flow and dye transport. Slicer's scripted-module template:
Module, parameter node, Widget, Logic (all the work, callable without the GUI), Test.

It depends on BrainMeshModule (shared core :mod:`BrainMeshLib`, MRML adapter, and the Slicer
side both modules share, :mod:`BrainMeshSlicer`: the install step, the background runs that
Cancel ends, the scene step) and, inside Slicer, on the SlicerVMTK extension for VMTK
(:mod:`BrainMeshLib.vessels.vmtk_shim`); without it the module says so in one line before any work.
"""

import logging
import pathlib
import tempfile
import time
from typing import Optional

import vtk

import slicer
from slicer import vtkMRMLMarkupsFiducialNode, vtkMRMLScalarVolumeNode, vtkMRMLSegmentationNode
from slicer.i18n import tr as _
from slicer.i18n import translate
from slicer.parameterNodeWrapper import parameterNodeWrapper
from slicer.ScriptedLoadableModule import (
    ScriptedLoadableModule,
    ScriptedLoadableModuleLogic,
    ScriptedLoadableModuleTest,
    ScriptedLoadableModuleWidget,
)
from slicer.util import VTKObservationMixin

from BrainMeshLib.core.run_paths import RunPaths
from BrainMeshLib.slicer.background import BackgroundRun, raiseIfFailed
from BrainMeshLib.slicer.controls import RunControls, fitViews
from BrainMeshLib.slicer.scene import (addResultFilesToScene, exportNodeTo, rereadChangedFiles, resultFiles,
                                      showResults)

#: the same as in BrainMeshModule.py (the static tests check it)
README_URL = "https://github.com/brainmesh/BrainMesh#readme"
PAPER = ("Hsu et al., Medical Image Processing for Fully Integrated Subject Specific Whole Brain Mesh "
         "Generation, Technologies 2015, 3(2):126, doi:10.3390/technologies3020126")


#
# VesselModule
#

class VesselModule(ScriptedLoadableModule):
    """Uses ScriptedLoadableModule base class, available at:
    https://github.com/Slicer/Slicer/blob/main/Base/Python/slicer/ScriptedLoadableModule.py
    """

    def __init__(self, parent):
        ScriptedLoadableModule.__init__(self, parent)
        self.parent.title = _("Vessel Mesh")
        self.parent.categories = [translate("qSlicerAbstractCoreModule", "BrainMesh")]
        self.parent.dependencies = ["BrainMeshModule"]
        self.parent.contributors = ["BrainMesh contributors"]
        self.parent.helpText = _(
            "Arteries from a time-of-flight MR angiogram and veins from an MR venogram: segmentation, "
            "surfaces, centerline curves with their radius (VMTK), a table of branches; a structured "
            "hexahedral vessel mesh; Poiseuille network flow and dye transport. "
            'See the <a href="{url}">README</a>.').format(url=README_URL)
        self.parent.acknowledgementText = _(
            "The method follows {paper}. Centerlines and radii by VMTK (Antiga et al. 2008, "
            "doi:10.1007/s11517-008-0420-1) through the SlicerVMTK extension.").format(paper=PAPER)


#
# VesselModuleParameterNode
#

@parameterNodeWrapper
class VesselModuleParameterNode:
    """The user's choices (saved with the scene).

    mraVolume - TOF-MRA (arteries, required); mrvVolume - MR venogram (veins, optional).
    referenceVolume - grid of the vessel labels (usually the T1; optional).
    runVessels, runHexMesh, runFlow - the stages Apply runs.
    vesselSegmentation - receives arteries and veins (created when empty); Update reads it back.
    seedMarkups - optional point list: "seed here" for vessels the automatic seeding missed
    (a point labelled "vein..." seeds the veins, any other the arteries).
    outputDirectory - folder of the result files (empty: a new temporary folder).
    """

    mraVolume: Optional[vtkMRMLScalarVolumeNode]
    mrvVolume: Optional[vtkMRMLScalarVolumeNode]
    referenceVolume: Optional[vtkMRMLScalarVolumeNode]
    runVessels: bool = True
    runHexMesh: bool = True
    runFlow: bool = True
    vesselSegmentation: Optional[vtkMRMLSegmentationNode]
    seedMarkups: Optional[vtkMRMLMarkupsFiducialNode]
    outputDirectory: pathlib.Path


#
# VesselModuleWidget
#

class VesselModuleWidget(ScriptedLoadableModuleWidget, VTKObservationMixin):
    """Uses ScriptedLoadableModuleWidget base class, available at:
    https://github.com/Slicer/Slicer/blob/main/Base/Python/slicer/ScriptedLoadableModule.py
    """

    def __init__(self, parent=None) -> None:
        ScriptedLoadableModuleWidget.__init__(self, parent)
        VTKObservationMixin.__init__(self)
        self.logic = None
        self._parameterNode = None
        self._parameterNodeGuiTag = None
        self._controls = None

    def setup(self) -> None:
        ScriptedLoadableModuleWidget.setup(self)
        uiWidget = slicer.util.loadUI(self.resourcePath("UI/VesselModule.ui"))
        self.layout.addWidget(uiWidget)
        self.ui = slicer.util.childWidgetVariables(uiWidget)
        uiWidget.setMRMLScene(slicer.mrmlScene)

        self.logic = VesselModuleLogic()

        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.StartCloseEvent, self.onSceneStartClose)
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.EndCloseEvent, self.onSceneEndClose)

        self.ui.applyButton.connect("clicked(bool)", self.onApplyButton)
        self.ui.runAllButton.connect("clicked(bool)", self.onRunAllButton)
        self.ui.updateButton.connect("clicked(bool)", self.onUpdateButton)
        self.ui.cancelButton.connect("clicked(bool)", self.onCancelButton)
        self._controls = RunControls(self.ui, self.logic, self._checkCanApply)

        self.initializeParameterNode()

    def cleanup(self) -> None:
        self.removeObservers()

    def enter(self) -> None:
        self.initializeParameterNode()

    def exit(self) -> None:
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self._parameterNodeGuiTag = None
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._checkCanApply)

    def onSceneStartClose(self, caller, event) -> None:
        self.setParameterNode(None)

    def onSceneEndClose(self, caller, event) -> None:
        if self.parent.isEntered:
            self.initializeParameterNode()

    def initializeParameterNode(self) -> None:
        self.setParameterNode(self.logic.getParameterNode())

    def setParameterNode(self, inputParameterNode: Optional[VesselModuleParameterNode]) -> None:
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._checkCanApply)
        self._parameterNode = inputParameterNode
        if self._parameterNode:
            self._parameterNodeGuiTag = self._parameterNode.connectGui(self.ui)
            self.addObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._checkCanApply)
            self._checkCanApply()

    def _checkCanApply(self, caller=None, event=None) -> None:
        p = self._parameterNode
        running = bool(self._controls and self._controls.running)
        ready = bool(p and p.mraVolume) and not running
        self.ui.applyButton.enabled = ready and bool(self.logic.checkedStages(p))
        self.ui.runAllButton.enabled = ready
        self.ui.updateButton.enabled = (not running and bool(p and p.vesselSegmentation)
                                        and self.logic.canUpdate())
        self.ui.cancelButton.enabled = running
        self.ui.applyButton.toolTip = _("Run the checked stages") if ready else _("Select an MRA volume")

    # ---- running (BrainMeshSlicer's RunControls: the same buttons and behaviour as BrainMesh)

    def _vmtkFound(self) -> bool:
        if self.logic.vmtkAvailable():
            return True
        slicer.util.errorDisplay(_("Vessel Mesh needs VMTK: install the SlicerVMTK extension "
                                   "(Extensions Manager) and restart Slicer."))
        return False

    def _loadResults(self, run) -> None:
        added = self.logic.addResultsToScene(self._parameterNode, {"files": run.outputFiles()}, run.outDir)
        if added:
            fitViews()

    def onApplyButton(self) -> None:
        stages = self.logic.checkedStages(self._parameterNode)
        if self._vmtkFound():
            self._controls.runAfterInstall(_("Vessel Mesh ({stages})").format(stages=", ".join(stages)),
                                           lambda: self.logic.startInBackground(self._parameterNode, stages),
                                           self._loadResults)

    def onRunAllButton(self) -> None:
        stages = [s for s, _switch in VesselModuleLogic.STAGES]
        if self._vmtkFound():
            self._controls.runAfterInstall(_("Vessel Mesh run all"),
                                           lambda: self.logic.startInBackground(self._parameterNode, stages),
                                           self._loadResults)

    def onUpdateButton(self) -> None:
        if self._vmtkFound():
            self._controls.runAfterInstall(_("Vessel Mesh update"),
                                           lambda: self.logic.startUpdateInBackground(self._parameterNode),
                                           self._loadResults)

    def onCancelButton(self) -> None:
        self._controls.cancel()


#
# VesselModuleLogic
#

class VesselModuleLogic(ScriptedLoadableModuleLogic):
    """All the work of the module, callable without the GUI (scripts, self-tests).

    Calls :mod:`BrainMeshLib.workflow.vessel_stage` on files written from the input nodes and hands the
    files it writes to :mod:`BrainMeshLib.slicer.mrml` (through BrainMeshModuleLogic's helper) only
    after every stage has finished: Cancel or an error leaves the scene as it was.
    """

    STAGES = (("vessels", "runVessels"), ("hexmesh", "runHexMesh"), ("flow", "runFlow"))

    def __init__(self) -> None:
        ScriptedLoadableModuleLogic.__init__(self)
        self.cancelRequested = False
        #: (stage, seconds) of the stages the last run (or Update) ran
        self.stageLog = []
        #: (stage, "ran" | "reused") of every stage the last Update considered (the stage cache's log)
        self.cacheLog = []

    def getParameterNode(self):
        return VesselModuleParameterNode(super().getParameterNode())

    def vmtkAvailable(self) -> bool:
        from BrainMeshLib.vessels.vmtk_shim import vmtk_available
        return vmtk_available()

    def canUpdate(self) -> bool:
        """The review loop needs a vessel-labels entry point in the core (BrainMeshLib.workflow.vessel_stage)."""
        from BrainMeshLib.workflow import vessel_stage as vessel_pipeline
        return hasattr(vessel_pipeline, "run_vessels_from_labels")

    def checkedStages(self, parameters) -> list:
        if not parameters.mraVolume:   # the vessel stage starts from the MRA; the MRV adds the veins
            return []
        return [s for s, switch in self.STAGES if getattr(parameters, switch)]

    def _exportVolumes(self, parameters, outDir: pathlib.Path) -> dict:
        from BrainMeshLib.core.errors import InputError
        if not parameters.mraVolume:
            raise InputError("MRA volume: none selected (the vessel stage starts from the MRA)")
        paths = {}
        for name, node in (("MRA", parameters.mraVolume), ("MRV", parameters.mrvVolume),
                           ("reference", parameters.referenceVolume)):
            if node is None:
                continue
            if node.GetImageData() is None:
                raise InputError(f"{name} volume '{node.GetName()}': holds no image")
            paths[name] = exportNodeTo(slicer.util.exportNode, node, RunPaths(outDir).input_copy(name, ".nrrd"), f"{name} volume")
        seeds = getattr(parameters, "seedMarkups", None)
        if seeds is not None and seeds.GetNumberOfControlPoints() > 0:
            paths["seeds"] = writeSeedPoints(seeds, RunPaths(outDir).inputs_dir / "seeds.mrk.json")
        return paths

    def _resultsDirectory(self, parameters) -> pathlib.Path:
        chosen = str(parameters.outputDirectory or "")
        if chosen in ("", "."):
            root = pathlib.Path(slicer.app.temporaryPath) / "BrainMesh"
            root.mkdir(parents=True, exist_ok=True)
            parameters.outputDirectory = pathlib.Path(tempfile.mkdtemp(prefix="vessels-", dir=str(root)))
        out = pathlib.Path(parameters.outputDirectory)
        out.mkdir(parents=True, exist_ok=True)
        return out

    def _reporter(self, progressCallback):
        from BrainMeshLib.core.progress import Progress

        def callback(stage, fraction, message):
            logging.info("[%s] %5.1f%% %s", stage or "vessels", 100 * fraction, message)
            return bool(progressCallback(stage, fraction, message)) if progressCallback else self.cancelRequested
        return Progress(callback, quiet=True)

    def commands(self, parameters, stages, inputs: dict, outDir: pathlib.Path) -> list:
        """The `brainmesh` command lines of *stages* ("vessels", "hexmesh", "flow") on the exported inputs."""
        order = [s for s, _switch in self.STAGES]
        commands = []
        for stage in sorted(set(stages), key=order.index):
            if stage == "vessels":
                if "MRA" not in inputs:
                    from BrainMeshLib.core.errors import InputError
                    raise InputError("MRA volume: none selected (the vessel stage starts from the MRA)")
                command = ["vessels", "--mra", str(inputs["MRA"]), "--out", str(outDir)]
                if "MRV" in inputs:
                    command += ["--mrv", str(inputs["MRV"])]
                if "reference" in inputs:
                    command += ["--reference", str(inputs["reference"])]
                if "seeds" in inputs:
                    command += ["--seeds", str(inputs["seeds"])]
                commands.append(command)
            else:
                commands.append([stage, "--centerlines", str(RunPaths(outDir).centerlines), "--out", str(outDir)])
        return commands

    def startInBackground(self, parameters, stages):
        """Export the inputs and start *stages* as `brainmesh` commands in a child process (BrainMeshSlicer's BackgroundRun)."""
        outDir = self._resultsDirectory(parameters)
        inputs = self._exportVolumes(parameters, outDir)
        return BackgroundRun(self.commands(parameters, stages, inputs, outDir), outDir).start()

    def process(self, parameters, stages, progressCallback=None) -> dict:
        """Run *stages* ("vessels", "hexmesh", "flow", in that order) and add their results to the scene.

        progressCallback(stage, fraction, message) -> True to cancel. Returns {stage: result};
        raises Cancelled or InputError with the scene unchanged.
        """
        from BrainMeshLib.workflow import pipeline
        from BrainMeshLib.workflow import vessel_stage as vessel_pipeline
        order = [s for s, _switch in self.STAGES]
        stages = sorted(set(stages), key=order.index)
        outDir = self._resultsDirectory(parameters)
        progress = self._reporter(progressCallback)
        inputs = self._exportVolumes(parameters, outDir)
        centerlines = RunPaths(outDir).centerlines
        results, self.stageLog = {}, []
        for i, stage in enumerate(stages):
            sub = progress.sub(stage, i / len(stages), (i + 1) / len(stages))
            started = time.perf_counter()
            if stage == "vessels":
                from BrainMeshLib.vessels.seeds import read_seed_points
                seeds = read_seed_points(inputs["seeds"], with_system=True) if "seeds" in inputs else None
                results[stage] = vessel_pipeline.run_vessels(inputs.get("MRA"), inputs.get("MRV"), outDir,
                                                             reference=inputs.get("reference"), progress=sub,
                                                             seeds_lps=seeds)
            elif stage == "hexmesh":
                results[stage] = vessel_pipeline.run_hexmesh(centerlines, outDir, progress=sub)
            elif stage == "flow":
                results[stage] = vessel_pipeline.run_flow(centerlines, outDir, progress=sub)
            if stage in pipeline.RECORDED_STAGES:   # so that Update reuses it (the command line records it too)
                pipeline.record_stage(outDir, stage, outDir / pipeline.RECORDED_STAGES[stage], results[stage])
            self.stageLog.append((stage, time.perf_counter() - started))
        self.addResultsToScene(parameters, results, outDir)
        return results

    def processInBackground(self, parameters, stages, idle=None) -> list:
        """What Apply does, waited for here (scripts, self-tests): *stages* in the child process, then their
        results added to the scene; returns the new nodes. *idle()* runs between polls and may return True
        to cancel. Raises Cancelled or InputError (the scene is then unchanged)."""
        run = self.startInBackground(parameters, stages)
        raiseIfFailed(run, run.wait(idle=idle))
        return self.addResultsToScene(parameters, {"files": run.outputFiles()}, run.outDir)

    def _exportEdit(self, parameters) -> tuple:
        """(results folder, review/vessels.seg.nrrd written from the vessel segmentation)."""
        from BrainMeshLib.core.errors import InputError
        if not self.canUpdate():
            raise InputError("the vessel review loop is not available in this version of the core")
        segmentation = parameters.vesselSegmentation
        if segmentation is None:
            raise InputError("no vessel segmentation to update from: run the vessels first")
        outDir = self._resultsDirectory(parameters)
        return outDir, exportNodeTo(slicer.util.exportNode, segmentation, RunPaths(outDir).review_vessels, "segmentation")

    def _skipped(self, parameters) -> tuple:
        return tuple(stage for stage, on in (("hexmesh", parameters.runHexMesh), ("flow", parameters.runFlow))
                     if not on)

    def startUpdateInBackground(self, parameters) -> BackgroundRun:
        """The review loop's Update as ``brainmesh update --vessel-labels`` in a child process (see :meth:`update`)."""
        outDir, edited = self._exportEdit(parameters)
        command = ["update", "--out", str(outDir), "--vessel-labels", str(edited)]
        for stage in self._skipped(parameters):
            command += ["--skip", stage]
        return BackgroundRun([command], outDir).start()

    def updateInBackground(self, parameters, idle=None) -> list:
        """:meth:`startUpdateInBackground` waited for here, its results re-read or added; returns the new nodes."""
        run = self.startUpdateInBackground(parameters)
        raiseIfFailed(run, run.wait(idle=idle))
        return self.addResultsToScene(parameters, {"files": run.outputFiles()}, run.outDir)

    def update(self, parameters, progressCallback=None) -> dict:
        """Review loop: the edited vessel segmentation -> centerlines, graph and branches, hex mesh and flow.

        The segmentation node is written to review/vessels.seg.nrrd and handed to
        :func:`BrainMeshLib.workflow.pipeline.run_update` (the same as ``brainmesh update --vessel-labels``):
        the edit becomes the folder's vessels (a later run keeps it), vessel surfaces,
        centerlines and branches are redone from it
        (:func:`BrainMeshLib.workflow.vessel_stage.run_vessels_from_labels`), then, through the core's stage
        cache (keyed by the content of each stage's inputs), the hex mesh and flow (when switched
        on) and the biometrics; compartments and registration are not touched.
        :attr:`stageLog` holds (stage, seconds) of the stages that ran, :attr:`cacheLog`
        (stage, "edited" | "unchanged" | "ran" | "reused") of every stage considered.
        """
        from BrainMeshLib.workflow import pipeline
        outDir, edited = self._exportEdit(parameters)
        result = pipeline.run_update(outDir, vessel_labels=edited, progress=self._reporter(progressCallback),
                                     skip=self._skipped(parameters))
        self.cacheLog = list(result["log"])
        self.stageLog = [(stage, result["seconds"].get(stage, 0.0)) for stage, what in result["log"]
                         if what in ("ran", "edited")]
        results = {"update": {"paths": result["paths"]}}
        self.addResultsToScene(parameters, results, outDir)
        return results

    def addResultsToScene(self, parameters, results: dict, outDir: pathlib.Path) -> list:
        """Hand the files the stages wrote to the MRML adapter (BrainMeshLib.slicer.scene); returns the new nodes."""
        files = sorted({p for r in results.values() for p in resultFiles(r)})
        files = rereadChangedFiles(slicer.mrmlScene, files)
        added = addResultFilesToScene(slicer.mrmlScene, files, outDir, f"Vessels {outDir.name}",
                                      referenceVolume=parameters.referenceVolume)
        segmentations = [n for n in added if n.IsA("vtkMRMLSegmentationNode")]
        if segmentations:
            if parameters.vesselSegmentation is None:
                parameters.vesselSegmentation = segmentations[0]
            elif parameters.vesselSegmentation not in segmentations:
                parameters.vesselSegmentation.GetSegmentation().DeepCopy(segmentations[0].GetSegmentation())
                slicer.mrmlScene.RemoveNode(segmentations[0])
                added.remove(segmentations[0])
        showResults(slicer.mrmlScene, added + ([parameters.vesselSegmentation] if segmentations else []),
                    parameters.referenceVolume)
        return added


def writeSeedPoints(markupsNode, path: pathlib.Path) -> pathlib.Path:
    """The control points of a point list as a .mrk.json in LPS (world coordinates: a transform above the
    list is applied), with their labels (a label "vein..." seeds the veins); read by BrainMeshLib.vessels.seeds."""
    import json
    points = []
    for i in range(markupsNode.GetNumberOfControlPoints()):
        ras = [0.0, 0.0, 0.0]
        markupsNode.GetNthControlPointPositionWorld(i, ras)
        points.append({"label": markupsNode.GetNthControlPointLabel(i),
                       "position": [-ras[0], -ras[1], ras[2]]})
    document = {"@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
                           "Resources/Schema/markups-schema-v1.0.3.json#",
                "markups": [{"type": "Fiducial", "coordinateSystem": "LPS", "controlPoints": points}]}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(document, indent=1), encoding="utf-8")
    return path


#
# VesselModuleTest
#

class VesselModuleTest(ScriptedLoadableModuleTest):
    """Self-tests on the small digital head phantom (3 mm) with its true centerlines.

    Uses ScriptedLoadableModuleTest base class, available at:
    https://github.com/Slicer/Slicer/blob/main/Base/Python/slicer/ScriptedLoadableModule.py
    """

    def setUp(self):
        slicer.mrmlScene.Clear()

    def runTest(self):
        self.setUp()
        self.test_vmtk_is_found_inside_slicer()
        self.setUp()
        self.test_cancel_leaves_the_scene_as_it_was()
        self.setUp()
        self.test_the_phantom_vessels_become_curves_on_the_true_centerlines_with_their_radius()
        self.setUp()
        self.test_an_erased_branch_recomputes_the_centerlines_hexmesh_and_flow_only()

    def _phantom(self):
        from BrainMeshLib.phantom.writer import write_phantom
        from BrainMeshLib.core.progress import silent
        folder = pathlib.Path(slicer.app.temporaryPath) / "BrainMeshSelfTest" / "phantom"
        if not (folder / "truth" / "centerlines.vtp").exists():
            write_phantom(folder, seed=0, spacing_mm=3.0, progress=silent())
        volumes = {name: slicer.util.loadVolume(str(folder / f"{name}.nii.gz")) for name in ("T1", "MRA", "MRV")}
        return folder, volumes

    @staticmethod
    def _idle():
        """Between polls of the background run: Slicer keeps drawing; never cancels."""
        slicer.app.processEvents()
        return False

    def _nodeIds(self):
        return {slicer.mrmlScene.GetNthNode(i).GetID() for i in range(slicer.mrmlScene.GetNumberOfNodes())}

    def test_vmtk_is_found_inside_slicer(self):
        """Centerlines need VMTK: the SlicerVMTK extension must be found through the one import shim."""
        from BrainMeshLib.vessels.vmtk_shim import import_vtkvmtk
        self.delayDisplay("VMTK through the shim")
        vtkvmtk = import_vtkvmtk()
        self.assertTrue(hasattr(vtkvmtk, "vtkvmtkPolyDataCenterlines"), "VMTK has no centerline filter")

    def test_cancel_leaves_the_scene_as_it_was(self):
        """A user who presses Cancel must find the scene exactly as before the run."""
        from BrainMeshLib.core.errors import Cancelled
        self.delayDisplay("Cancel leaves the scene as it was")
        _folder, volumes = self._phantom()
        logic = VesselModuleLogic()
        p = logic.getParameterNode()
        p.mraVolume, p.mrvVolume = volumes["MRA"], volumes["MRV"]
        p.outputDirectory = pathlib.Path(tempfile.mkdtemp(prefix="VesselSelfTest-"))
        before = self._nodeIds()
        with self.assertRaises(Cancelled):
            logic.processInBackground(p, ["vessels"], lambda: True)
        self.assertEqual(self._nodeIds(), before, "the cancelled run left nodes in the scene")

    def test_the_phantom_vessels_become_curves_on_the_true_centerlines_with_their_radius(self):
        """Centerlines reach the user as markups curves with a Radius measurement; they must lie on the phantom's
        true centerlines (>= 90 % of points within 1.5 voxels, 4.5 mm) with the true radius (median error <= 25 %
        where the vessel is at least one 3 mm voxel in radius). Measured outside Slicer on the same phantom through
        the same command line: 99.9 % and 10 %."""
        import numpy as np
        from scipy.spatial import cKDTree
        from vtk.util.numpy_support import vtk_to_numpy
        self.delayDisplay("Vessels of the 3 mm phantom")
        folder, volumes = self._phantom()
        logic = VesselModuleLogic()
        p = logic.getParameterNode()
        p.mraVolume, p.mrvVolume, p.referenceVolume = volumes["MRA"], volumes["MRV"], volumes["T1"]
        p.outputDirectory = pathlib.Path(tempfile.mkdtemp(prefix="VesselSelfTest-"))
        logic.processInBackground(p, ["vessels"], self._idle)

        curves = slicer.util.getNodesByClass("vtkMRMLMarkupsCurveNode")
        self.assertGreater(len(curves), 0, "no centerline curve reached the scene")
        points, radii = [], []
        for curve in curves:
            measurement = curve.GetMeasurement("Radius")
            self.assertIsNotNone(measurement, f"curve '{curve.GetName()}' carries no radius")
            values = vtk_to_numpy(measurement.GetControlPointValues())
            self.assertEqual(len(values), curve.GetNumberOfControlPoints(), f"curve '{curve.GetName()}' lacks radii")
            for i in range(curve.GetNumberOfControlPoints()):
                r, a, s = curve.GetNthControlPointPositionWorld(i)
                points.append((-r, -a, s))   # RAS (scene) -> LPS (the truth file)
            radii += list(values)
        reader = vtk.vtkXMLPolyDataReader()
        reader.SetFileName(str(folder / "truth" / "centerlines.vtp"))
        reader.Update()
        truthPoints = vtk_to_numpy(reader.GetOutput().GetPoints().GetData())
        truthRadii = vtk_to_numpy(reader.GetOutput().GetPointData().GetArray("Radius"))
        distance, nearest = cKDTree(truthPoints).query(np.asarray(points))
        onTruth = float(np.mean(distance <= 4.5))
        self.assertGreaterEqual(onTruth, 0.9, f"only {100 * onTruth:.0f} % of the centerline lies on the true vessels")
        big = (distance <= 3.0) & (truthRadii[nearest] >= 3.0)
        self.assertGreater(big.sum(), 0, "no centerline point lies in a vessel of one voxel radius or more")
        error = float(np.median(np.abs(np.asarray(radii)[big] - truthRadii[nearest][big]) / truthRadii[nearest][big]))
        self.assertLessEqual(error, 0.25, f"the centerline radius is {100 * error:.0f} % off the truth (median)")
        self.delayDisplay("Test passed")

    def test_an_erased_branch_recomputes_the_centerlines_hexmesh_and_flow_only(self):
        """The review loop for vessels: after the user erases part of the arteries in the Segment Editor, Update
        (in the background process, as the button runs it) must redo the centerlines and the flow, the artery
        tree must get shorter, and the curves in the scene must be the new ones, once."""
        import numpy as np
        from BrainMeshLib.io.tables import read_table_tsv
        self.delayDisplay("Update after erasing arteries")
        _folder, volumes = self._phantom()
        logic = VesselModuleLogic()
        p = logic.getParameterNode()
        p.mraVolume, p.mrvVolume, p.referenceVolume = volumes["MRA"], volumes["MRV"], volumes["T1"]
        outDir = pathlib.Path(tempfile.mkdtemp(prefix="VesselSelfTest-"))
        p.outputDirectory = outDir
        logic.processInBackground(p, ["vessels", "hexmesh", "flow"], self._idle)

        def arteryLength():
            return sum(float(r["length_mm"]) for r in read_table_tsv(outDir / "branches.tsv").rows()
                       if r["system"] == "artery")
        lengthBefore = arteryLength()
        flowBefore = (outDir / "flow.tsv").read_bytes()
        segmentation = p.vesselSegmentation
        segmentId = segmentation.GetSegmentation().GetSegmentIdBySegmentName("arteries")
        arteries = slicer.util.arrayFromSegmentBinaryLabelmap(segmentation, segmentId, volumes["T1"])
        k = np.nonzero(arteries.any(axis=(1, 2)))[0]
        erased = arteries.copy()
        erased[k.min() + (k.max() - k.min()) * 3 // 4:] = 0   # the upper quarter of the artery tree
        slicer.util.updateSegmentBinaryLabelmapFromArray(erased, segmentation, segmentId, volumes["T1"])

        logic.updateInBackground(p, self._idle)
        self.assertLess(arteryLength(), lengthBefore, "the arteries did not get shorter after erasing a part")
        self.assertNotEqual((outDir / "flow.tsv").read_bytes(), flowBefore, "the flow was not recomputed")
        branches = read_table_tsv(outDir / "branches.tsv").rows()
        self.assertEqual(len(slicer.util.getNodesByClass("vtkMRMLMarkupsCurveNode")), len(branches),
                         "the scene does not show one curve per new branch")
        self.delayDisplay("Test passed")
