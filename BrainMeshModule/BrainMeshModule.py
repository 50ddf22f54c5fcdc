"""BrainMesh in 3D Slicer: whole-head compartments, surfaces and meshes from MRI.

The Slicer face of the BrainMesh core (:mod:`BrainMeshLib`), after Hsu et al., Technologies
2015, 3(2):126 (doi:10.3390/technologies3020126). This file holds only Slicer's scripted-module
template: the Module (title, help), a parameter node (the user's choices, saved with the
scene), the Widget (the .ui in Resources/UI, bound to the parameter node), the Logic (all the
work, callable without the GUI; it calls :mod:`BrainMeshLib.workflow.pipeline` and leaves node creation
to :mod:`BrainMeshLib.slicer.mrml`) and the Test (self-tests on a small digital phantom).

Long work: the buttons (Apply, Run all, Update) and the self-tests run the ``brainmesh``
command line of the same core in a child process with Slicer's Python
(:class:`BrainMeshLib.slicer.background.BackgroundRun`), polled by a QTimer, so the GUI never
freezes and Slicer's process is never forked; Cancel ends the child's whole process tree.
The first run offers the install of what Slicer lacks (:mod:`BrainMeshLib.slicer.install`).
Scripts may call the Logic in-process (:meth:`BrainMeshModuleLogic.process`). Either way
results reach the scene only after every stage has finished, so Cancel or an error leaves
the scene as it was.
"""

import json
import logging
import pathlib
import tempfile
import time
from typing import Annotated, Optional

import vtk

import slicer
from slicer import vtkMRMLScalarVolumeNode, vtkMRMLSegmentationNode
from slicer.i18n import tr as _
from slicer.i18n import translate
from slicer.parameterNodeWrapper import Choice, parameterNodeWrapper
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
from BrainMeshLib.slicer.scene import (
    addResultFilesToScene,
    exportNodeTo,
    rereadChangedFiles,
    resultFiles,
    showResults,
    volumesToRegister,
)

#: where the README (set-up, usage, method) lives
README_URL = "https://github.com/brainmesh/BrainMesh#readme"
PAPER = ("Hsu et al., Medical Image Processing for Fully Integrated Subject Specific Whole Brain Mesh "
         "Generation, Technologies 2015, 3(2):126, doi:10.3390/technologies3020126")

#
# BrainMeshModule
#

class BrainMeshModule(ScriptedLoadableModule):
    """Uses ScriptedLoadableModule base class, available at:
    https://github.com/Slicer/Slicer/blob/main/Base/Python/slicer/ScriptedLoadableModule.py
    """

    def __init__(self, parent):
        ScriptedLoadableModule.__init__(self, parent)
        self.parent.title = _("BrainMesh")
        self.parent.categories = [translate("qSlicerAbstractCoreModule", "BrainMesh")]
        self.parent.dependencies = []
        self.parent.contributors = ["BrainMesh contributors"]
        self.parent.helpText = _(
            "Subject-specific meshes of the whole head from MRI: co-registration of T2, MRA and MRV "
            "to the T1; scalp, skull, CSF, grey and white matter and ventricles as one segmentation; "
            "nested surfaces and a tetrahedral head mesh; biometrics against literature ranges. "
            "Arteries and veins are in the Vessel Mesh module. After editing a segment in the "
            "Segment Editor, Update recomputes only what depends on it. "
            'See the <a href="{url}">README</a>.').format(url=README_URL)
        self.parent.acknowledgementText = _(
            "The method follows {paper}. Built on SimpleITK, VTK, VMTK, scikit-image, slicerio, "
            "meshio and TetGen.").format(paper=PAPER)


#
# BrainMeshModuleParameterNode
#

@parameterNodeWrapper
class BrainMeshModuleParameterNode:
    """The user's choices (saved with the scene).

    t1Volume..ctVolume - the input volumes (T1 required; each other one optional; the CT in Hounsfield units).
    runRegistration - co-register T2, MRA, MRV, CT to the T1 (rigid, Mattes MI).
    registrationOptimizer - "auto", "gradient" or "oneplusone" (BrainMeshLib.registration.rigid).
    registerAllLoaded - also register every other scalar volume of the scene to the T1.
    hardenTransforms - harden each registration transform into its moved volume.
    runCompartments, runSurfaces, runVessels, runHexMesh, runFlow - the stages Apply runs.
    outputSegmentation - receives the compartments (created when empty).
    outputDirectory - folder of the result files (empty: a new temporary folder).
    freesurferAseg - optional FreeSurfer aseg.mgz: the brain labels inside the cranial cavity (empty: BrainMesh's).
    """

    t1Volume: Optional[vtkMRMLScalarVolumeNode]
    t2Volume: Optional[vtkMRMLScalarVolumeNode]
    mraVolume: Optional[vtkMRMLScalarVolumeNode]
    mrvVolume: Optional[vtkMRMLScalarVolumeNode]
    ctVolume: Optional[vtkMRMLScalarVolumeNode]
    runRegistration: bool = True
    registrationOptimizer: Annotated[str, Choice(["auto", "gradient", "oneplusone"])] = "auto"
    registerAllLoaded: bool = False
    hardenTransforms: bool = False
    runCompartments: bool = True
    runSurfaces: bool = True
    runVessels: bool = True
    runHexMesh: bool = True
    runFlow: bool = True
    outputSegmentation: Optional[vtkMRMLSegmentationNode]
    outputDirectory: pathlib.Path
    freesurferAseg: pathlib.Path


#
# BrainMeshModuleWidget
#

class BrainMeshModuleWidget(ScriptedLoadableModuleWidget, VTKObservationMixin):
    """Uses ScriptedLoadableModuleWidget base class, available at:
    https://github.com/Slicer/Slicer/blob/main/Base/Python/slicer/ScriptedLoadableModule.py
    """

    def __init__(self, parent=None) -> None:
        """Called when the user opens the module the first time and the widget is initialized."""
        ScriptedLoadableModuleWidget.__init__(self, parent)
        VTKObservationMixin.__init__(self)  # needed for parameter node observation
        self.logic = None
        self._parameterNode = None
        self._parameterNodeGuiTag = None
        self._controls = None

    def setup(self) -> None:
        """Called when the user opens the module the first time and the widget is initialized."""
        ScriptedLoadableModuleWidget.setup(self)

        # Load widget from .ui file (created by Qt Designer).
        uiWidget = slicer.util.loadUI(self.resourcePath("UI/BrainMeshModule.ui"))
        self.layout.addWidget(uiWidget)
        self.ui = slicer.util.childWidgetVariables(uiWidget)

        # Set scene in MRML widgets (the .ui connects mrmlSceneChanged to each node selector).
        uiWidget.setMRMLScene(slicer.mrmlScene)

        self.logic = BrainMeshModuleLogic()

        # Connections
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.StartCloseEvent, self.onSceneStartClose)
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.EndCloseEvent, self.onSceneEndClose)

        self.ui.applyButton.connect("clicked(bool)", self.onApplyButton)
        self.ui.runAllButton.connect("clicked(bool)", self.onRunAllButton)
        self.ui.updateButton.connect("clicked(bool)", self.onUpdateButton)
        self.ui.cancelButton.connect("clicked(bool)", self.onCancelButton)
        self._controls = RunControls(self.ui, self.logic, self._checkCanApply)

        # Make sure parameter node is initialized (needed for module reload)
        self.initializeParameterNode()

    def cleanup(self) -> None:
        """Called when the application closes and the module widget is destroyed."""
        self.removeObservers()

    def enter(self) -> None:
        """Called each time the user opens this module."""
        self.initializeParameterNode()

    def exit(self) -> None:
        """Called each time the user opens a different module."""
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self._parameterNodeGuiTag = None
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._checkCanApply)

    def onSceneStartClose(self, caller, event) -> None:
        """Called just before the scene is closed."""
        self.setParameterNode(None)

    def onSceneEndClose(self, caller, event) -> None:
        """Called just after the scene is closed."""
        if self.parent.isEntered:
            self.initializeParameterNode()

    def initializeParameterNode(self) -> None:
        """Ensure parameter node exists and observed."""
        self.setParameterNode(self.logic.getParameterNode())

        # Select default input nodes if nothing is selected yet to save a few clicks for the user
        if not self._parameterNode.t1Volume:
            firstVolumeNode = slicer.mrmlScene.GetFirstNodeByClass("vtkMRMLScalarVolumeNode")
            if firstVolumeNode:
                self._parameterNode.t1Volume = firstVolumeNode

    def setParameterNode(self, inputParameterNode: Optional[BrainMeshModuleParameterNode]) -> None:
        """Set and observe the parameter node; the .ui's SlicerParameterName properties bind the GUI."""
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
        ready = bool(p and p.t1Volume) and not running
        self.ui.applyButton.enabled = ready and bool(self.logic.checkedStages(p))
        self.ui.runAllButton.enabled = ready
        self.ui.updateButton.enabled = (not running and bool(p and p.outputSegmentation)
                                        and self.logic.hasResults(p))
        self.ui.cancelButton.enabled = running
        self.ui.applyButton.toolTip = (_("Run the checked stages") if ready
                                       else _("Select a T1 volume"))

    # ---- running

    def _loadResults(self, run) -> None:
        added = self.logic.addResultsToScene(self._parameterNode, {"files": run.outputFiles()}, run.outDir)
        if added:
            fitViews()

    def onApplyButton(self) -> None:
        stages = self.logic.checkedStages(self._parameterNode)
        self._controls.runAfterInstall(_("BrainMesh ({stages})").format(stages=", ".join(stages)),
                                       lambda: self.logic.startInBackground(self._parameterNode, stages),
                                       self._loadResults)

    def onRunAllButton(self) -> None:
        self._controls.runAfterInstall(_("BrainMesh run all"),
                                       lambda: self.logic.startInBackground(self._parameterNode, ["all"]),
                                       self._loadResults)

    def onUpdateButton(self) -> None:
        self._controls.runAfterInstall(_("BrainMesh update"),
                                       lambda: self.logic.startUpdateInBackground(self._parameterNode),
                                       self._loadResults)

    def onCancelButton(self) -> None:
        self._controls.cancel()


#
# BrainMeshModuleLogic
#

class BrainMeshModuleLogic(ScriptedLoadableModuleLogic):
    """All the work of the module, callable without the GUI (scripts, self-tests).

    Every stage is a function of :mod:`BrainMeshLib.workflow.pipeline` (or :mod:`BrainMeshLib.workflow.vessel_stage`)
    that reads files and writes files in the results folder; this class exports the input
    nodes to files, calls those functions, and hands the written files to
    :mod:`BrainMeshLib.slicer.mrml`, which makes the nodes. Nodes are added only after every stage
    has finished, so a cancelled or failed run leaves the scene as it was.
    """

    #: stages in pipeline order, each with the parameter-node switch that enables it
    STAGES = (("registration", "runRegistration"), ("compartments", "runCompartments"),
              ("surfaces", "runSurfaces"), ("vessels", "runVessels"), ("hexmesh", "runHexMesh"),
              ("flow", "runFlow"))

    #: modalities co-registered to the T1, with their parameter-node field
    MOVING = (("T2", "t2Volume"), ("MRA", "mraVolume"), ("MRV", "mrvVolume"), ("CT", "ctVolume"))

    def __init__(self) -> None:
        """Called when the logic class is instantiated. Can be used for initializing member variables."""
        ScriptedLoadableModuleLogic.__init__(self)
        self.cancelRequested = False
        #: (stage, seconds) of the stages the last run (or Update) ran, for the review-loop test and the status line
        self.stageLog = []
        #: (stage, "ran" | "reused") of every stage the last Update considered (the stage cache's log)
        self.cacheLog = []

    def getParameterNode(self):
        return BrainMeshModuleParameterNode(super().getParameterNode())

    # ---- what to run

    def checkedStages(self, parameters) -> list:
        """The stages switched on in the parameter node that the chosen inputs allow."""
        return [s for s, switch in self.STAGES if getattr(parameters, switch) and self._possible(s, parameters)]

    def _possible(self, stage: str, p) -> bool:
        if not p.t1Volume:
            return False
        if stage == "registration":
            chosen = [p.t1Volume] + [getattr(p, field) for _name, field in self.MOVING]
            return any(chosen[1:]) or bool(p.registerAllLoaded and volumesToRegister(slicer.mrmlScene, chosen))
        if stage in ("vessels", "hexmesh", "flow"):   # the vessel stage starts from the MRA (MRV optional)
            return bool(p.mraVolume)
        return True

    def resultsDirectory(self, parameters) -> pathlib.Path:
        """The results folder: the chosen one, or a new folder under Slicer's temporary folder."""
        chosen = str(parameters.outputDirectory or "")
        if chosen in ("", "."):
            root = pathlib.Path(slicer.app.temporaryPath) / "BrainMesh"
            root.mkdir(parents=True, exist_ok=True)
            parameters.outputDirectory = pathlib.Path(tempfile.mkdtemp(prefix="run-", dir=str(root)))
        out = pathlib.Path(parameters.outputDirectory)
        out.mkdir(parents=True, exist_ok=True)
        return out

    @staticmethod
    def asegPath(parameters):
        """The chosen FreeSurfer aseg file, or None."""
        chosen = str(getattr(parameters, "freesurferAseg", "") or "")
        return None if chosen in ("", ".") else pathlib.Path(chosen)

    def hasResults(self, parameters) -> bool:
        chosen = str(parameters.outputDirectory or "")
        return chosen not in ("", ".") and RunPaths(chosen).labels.exists()

    # ---- running

    def _reporter(self, progressCallback):
        from BrainMeshLib.core.progress import Progress

        def callback(stage, fraction, message):
            logging.info("[%s] %5.1f%% %s", stage or "brainmesh", 100 * fraction, message)
            return bool(progressCallback(stage, fraction, message)) if progressCallback else self.cancelRequested
        return Progress(callback, quiet=True)

    def exportInputs(self, parameters, outDir: pathlib.Path) -> dict:
        """Write each chosen input volume to outDir/inputs/<modality>.nrrd (the nodes are not changed).

        With registerAllLoaded (and registration on) every other volume of the scene
        (:func:`volumesToRegister`) is written too, as inputs/<file stem>.nrrd, and
        inputs/volume-names.json maps each such stem to its node's name.
        """
        from BrainMeshLib.core.errors import InputError
        if not parameters.t1Volume:
            raise InputError("T1 volume: none selected")
        chosen = [(name, getattr(parameters, field)) for name, field in (("T1", "t1Volume"),) + self.MOVING]
        chosen = [(name, node) for name, node in chosen if node is not None]
        extra = []
        if parameters.runRegistration and parameters.registerAllLoaded:
            extra = volumesToRegister(slicer.mrmlScene, [node for _name, node in chosen])
        paths = {}
        for name, node in chosen + extra:
            if node.GetImageData() is None:
                raise InputError(f"{name} volume '{node.GetName()}': holds no image")
            paths[name] = exportNodeTo(slicer.util.exportNode, node, RunPaths(outDir).input_copy(name, ".nrrd"), f"{name} volume")
        if extra:
            from BrainMeshLib.core.atomic import write_text
            write_text(RunPaths(outDir).volume_names,
                       json.dumps({name: node.GetName() for name, node in extra}, indent=2, sort_keys=True) + "\n")
        return paths

    def process(self, parameters, stages, progressCallback=None) -> dict:
        """Run *stages* (names of :attr:`STAGES`, in pipeline order) and add their results to the scene.

        progressCallback(stage, fraction, message) -> True to cancel. Returns
        {stage: the pipeline function's result}; raises Cancelled or InputError (the scene
        is then unchanged).
        """
        from BrainMeshLib.workflow import pipeline
        order = [s for s, _switch in self.STAGES]
        stages = sorted(set(stages), key=order.index)
        outDir = self.resultsDirectory(parameters)
        progress = self._reporter(progressCallback)
        inputs = self.exportInputs(parameters, outDir)
        results, self.stageLog = {}, []
        for i, stage in enumerate(stages):
            started = time.perf_counter()
            results[stage] = self._runStage(stage, parameters, inputs, outDir,
                                            progress.sub(stage, i / len(stages), (i + 1) / len(stages)))
            if stage in pipeline.RECORDED_STAGES:   # so that Update reuses it (the command line records it too)
                pipeline.record_stage(outDir, stage, outDir / pipeline.RECORDED_STAGES[stage], results[stage])
            self.stageLog.append((stage, time.perf_counter() - started))
        self.addResultsToScene(parameters, results, outDir)
        return results

    def runAll(self, parameters, progressCallback=None) -> dict:
        """Every stage the inputs allow, in one call of :func:`BrainMeshLib.workflow.pipeline.run_all`."""
        from BrainMeshLib.workflow import pipeline
        outDir = self.resultsDirectory(parameters)
        progress = self._reporter(progressCallback)
        inputs = self.exportInputs(parameters, outDir)
        named = ("T1",) + tuple(name for name, _field in self.MOVING)
        others = {name: path for name, path in inputs.items() if name not in named}
        started = time.perf_counter()
        result = pipeline.run_all(outDir, t1=inputs["T1"], t2=inputs.get("T2"), mra=inputs.get("MRA"),
                                  mrv=inputs.get("MRV"), progress=progress.sub("all", 0.0, 0.8 if others else 1.0),
                                  aseg=self.asegPath(parameters), ct=inputs.get("CT"))
        self.stageLog = [("all", time.perf_counter() - started)]
        results = {"all": result}
        if others:   # registerAllLoaded: the other loaded volumes, which `run` does not know
            started = time.perf_counter()
            results["registration"] = self._runStage("registration", parameters, dict(others, T1=inputs["T1"]),
                                                     outDir, progress.sub("registration", 0.8, 1.0))
            self.stageLog.append(("registration", time.perf_counter() - started))
        self.addResultsToScene(parameters, results, outDir)
        return results

    def _runStage(self, stage, p, inputs, outDir, progress):
        """One stage through the core; inputs are files, outputs are files in outDir."""
        from BrainMeshLib.workflow import pipeline
        if stage == "registration":
            from BrainMeshLib.registration.rigid import register_files
            moving = [name for name in inputs if name != "T1"]   # T2, MRA, MRV, then the other loaded volumes
            done = {}
            for j, name in enumerate(moving):
                sub = progress.sub(name, j / len(moving), (j + 1) / len(moving))
                done[name] = register_files(inputs["T1"], inputs[name], outDir / "registration" / f"{name}.tfm",
                                            out_volume=outDir / "registration" / f"{name}_on_T1.nii.gz",
                                            optimizer=p.registrationOptimizer, progress=sub)
            files = {}
            for n in moving:
                files[f"registration/{n}.tfm"] = outDir / "registration" / f"{n}.tfm"
                files[f"registration/{n}_on_T1.nii.gz"] = outDir / "registration" / f"{n}_on_T1.nii.gz"
            return {"paths": files, "registrations": done}
        if stage == "compartments":
            t2 = outDir / "registration" / "T2_on_T1.nii.gz"
            t2 = t2 if (p.runRegistration and t2.exists()) else inputs.get("T2")
            ctTransform = RunPaths(outDir).transform("CT")
            ctTransform = ctTransform if (p.runRegistration and "CT" in inputs and ctTransform.exists()) else None
            return pipeline.run_compartments(inputs["T1"], t2, outDir, progress=progress, aseg=self.asegPath(p),
                                             ct=inputs.get("CT"), ct_transform=ctTransform)
        if stage == "surfaces":
            return pipeline.run_surfaces(RunPaths(outDir).labels, outDir, progress=progress)
        from BrainMeshLib.workflow import vessel_stage as vessel_pipeline
        if stage == "vessels":
            return vessel_pipeline.run_vessels(inputs.get("MRA"), inputs.get("MRV"), outDir,
                                               reference=inputs["T1"], progress=progress)
        if stage == "hexmesh":
            return vessel_pipeline.run_hexmesh(RunPaths(outDir).centerlines, outDir, progress=progress)
        if stage == "flow":
            return vessel_pipeline.run_flow(RunPaths(outDir).centerlines, outDir, progress=progress)
        raise ValueError(f"unknown stage {stage!r}")

    def commands(self, parameters, stages, inputs: dict, outDir: pathlib.Path) -> list:
        """The `brainmesh` command lines (arguments after `brainmesh`) that run *stages* on files.

        The same stages as :meth:`process`, as the command line runs them ("all": `brainmesh run`).
        """
        out = str(outDir)
        named = [name for name, _field in self.MOVING if name in inputs]
        # the other loaded volumes exportInputs wrote (registerAllLoaded), after T2, MRA, MRV
        others = ([name for name in inputs if name != "T1" and name not in named]
                  if getattr(parameters, "registerAllLoaded", False) else [])

        chosen = str(getattr(parameters, "freesurferAseg", "") or "")
        aseg = [] if chosen in ("", ".") else ["--aseg", chosen]

        def register(name):
            return ["register", "--fixed", str(inputs["T1"]), "--moving", str(inputs[name]),
                    "--out-transform", str(outDir / "registration" / f"{name}.tfm"),
                    "--out-volume", str(outDir / "registration" / f"{name}_on_T1.nii.gz"),
                    "--optimizer", parameters.registrationOptimizer]
        if "all" in stages:   # `brainmesh run` registers T2, MRA, MRV itself
            command = ["run", "--t1", str(inputs["T1"]), "--out", out]
            for name in named:
                command += [f"--{name.lower()}", str(inputs[name])]
            command += aseg
            return [command] + [register(name) for name in others]
        order = [s for s, _switch in self.STAGES]
        commands = []
        for stage in sorted(set(stages), key=order.index):
            if stage == "registration":
                commands += [register(name) for name in named + others]
            elif stage == "compartments":
                command = ["compartments", "--t1", str(inputs["T1"]), "--out", out]
                for name in ("T2", "CT"):
                    if name in inputs:
                        command += [f"--{name.lower()}", str(inputs[name])]
                command += aseg
                commands.append(command)
            elif stage == "surfaces":
                commands.append(["surfaces", "--labels", str(RunPaths(outDir).labels), "--out", out])
            elif stage == "vessels":
                command = ["vessels", "--reference", str(inputs["T1"]), "--out", out]
                for name in ("MRA", "MRV"):
                    if name in inputs:
                        command += [f"--{name.lower()}", str(inputs[name])]
                commands.append(command)
            elif stage in ("hexmesh", "flow"):
                commands.append([stage, "--centerlines", str(RunPaths(outDir).centerlines), "--out", out])
        return commands

    def startInBackground(self, parameters, stages) -> "BackgroundRun":
        """Export the inputs and start *stages* ("all" for every stage) as `brainmesh` commands in a child process.

        Poll the returned :class:`BackgroundRun`; when it ends with 0, give its
        :meth:`BackgroundRun.outputFiles` to :meth:`addResultsToScene`.
        """
        outDir = self.resultsDirectory(parameters)
        inputs = self.exportInputs(parameters, outDir)
        run = BackgroundRun(self.commands(parameters, stages, inputs, outDir), outDir)
        run.start()
        return run

    def processInBackground(self, parameters, stages, idle=None) -> list:
        """What Apply does, waited for here (scripts, self-tests): *stages* in the child process, then
        their results added to the scene; returns the new nodes. *idle()* runs between polls (the
        self-tests keep Slicer drawing with it) and may return True to cancel. Raises Cancelled or
        InputError (the scene is then unchanged), RuntimeError on an internal error."""
        run = self.startInBackground(parameters, stages)
        raiseIfFailed(run, run.wait(idle=idle))
        return self.addResultsToScene(parameters, {"files": run.outputFiles()}, run.outDir)

    def _exportEdit(self, parameters) -> tuple:
        """(results folder, review/compartments.seg.nrrd written from the output segmentation)."""
        from BrainMeshLib.core.errors import InputError
        segmentation = parameters.outputSegmentation
        if segmentation is None or not self.hasResults(parameters):
            raise InputError("no compartments to update from: run the compartments first")
        outDir = self.resultsDirectory(parameters)
        return outDir, exportNodeTo(slicer.util.exportNode, segmentation, RunPaths(outDir).review_compartments, "segmentation")

    def startUpdateInBackground(self, parameters) -> "BackgroundRun":
        """The review loop's Update as ``brainmesh update`` in a child process (see :meth:`update`)."""
        outDir, edited = self._exportEdit(parameters)
        return BackgroundRun([["update", "--out", str(outDir), "--labels", str(edited)]], outDir).start()

    def updateInBackground(self, parameters, idle=None) -> list:
        """:meth:`startUpdateInBackground` waited for here, its results re-read or added; returns the new nodes."""
        run = self.startUpdateInBackground(parameters)
        raiseIfFailed(run, run.wait(idle=idle))
        return self.addResultsToScene(parameters, {"files": run.outputFiles()}, run.outDir)

    def update(self, parameters, progressCallback=None) -> dict:
        """Review loop: the edited compartments segmentation -> only the stages downstream of it.

        The segmentation node is written to review/compartments.seg.nrrd and handed to
        :func:`BrainMeshLib.workflow.pipeline.run_update` (the same as ``brainmesh update``): the edit
        becomes the folder's compartments (a later run keeps it), and through the core's stage
        cache (keyed by the content of each stage's inputs) only what depends on it runs again:
        surfaces and the tetrahedral mesh, biometrics (and report and scene for a folder of
        Run all); registration and vessels are not touched. Nodes that show a rewritten file
        re-read it. :attr:`stageLog` holds (stage, seconds) of the stages that ran,
        :attr:`cacheLog` (stage, "edited" | "unchanged" | "ran" | "reused") of every stage considered.
        """
        from BrainMeshLib.workflow import pipeline
        outDir, edited = self._exportEdit(parameters)
        result = pipeline.run_update(outDir, labels=edited, progress=self._reporter(progressCallback))
        self.cacheLog = list(result["log"])
        self.stageLog = [(stage, result["seconds"].get(stage, 0.0)) for stage, what in result["log"]
                         if what in ("ran", "edited")]
        results = {"update": {"paths": result["paths"]}}
        self.addResultsToScene(parameters, results, outDir)
        return results

    # ---- results to nodes

    def addResultsToScene(self, parameters, results: dict, outDir: pathlib.Path) -> list:
        """Hand the files the stages wrote to the MRML adapter; returns the new nodes.

        Nodes already showing one of the files (an earlier run in the same folder) re-read it;
        the compartments go into the chosen output segmentation if there is one; with
        hardenTransforms the moved volumes are hardened (no parent transform left).
        """
        files = sorted({p for r in results.values() for p in resultFiles(r)})
        files = rereadChangedFiles(slicer.mrmlScene, files)
        added = addResultFilesToScene(slicer.mrmlScene, files, outDir, f"BrainMesh {outDir.name}",
                                      referenceVolume=parameters.t1Volume,
                                      harden=bool(parameters.hardenTransforms))
        segmentations = [n for n in added if n.IsA("vtkMRMLSegmentationNode")]
        if segmentations:
            if parameters.outputSegmentation is None:
                parameters.outputSegmentation = segmentations[0]
            elif parameters.outputSegmentation not in segmentations:
                parameters.outputSegmentation.GetSegmentation().DeepCopy(segmentations[0].GetSegmentation())
                slicer.mrmlScene.RemoveNode(segmentations[0])
                added.remove(segmentations[0])
        showResults(slicer.mrmlScene, added + ([parameters.outputSegmentation] if segmentations else []),
                    parameters.t1Volume)
        return added


#
# BrainMeshModuleTest
#

class BrainMeshModuleTest(ScriptedLoadableModuleTest):
    """Self-tests on a small digital head phantom (3 mm), run from Slicer's Reload and Test.

    Uses ScriptedLoadableModuleTest base class, available at:
    https://github.com/Slicer/Slicer/blob/main/Base/Python/slicer/ScriptedLoadableModule.py
    """

    def setUp(self):
        """Start each test from an empty scene."""
        slicer.mrmlScene.Clear()

    def runTest(self):
        """Run every test of this class."""
        self.setUp()
        self.test_a_missing_t1_is_refused_in_one_line_and_the_scene_is_unchanged()
        self.setUp()
        self.test_cancel_leaves_the_scene_as_it_was()
        self.setUp()
        self.test_the_phantom_becomes_a_named_colored_segmentation_close_to_the_truth()
        self.setUp()
        self.test_an_edited_segment_recomputes_only_the_stages_after_it()
        self.setUp()
        self.test_the_results_come_back_after_saving_the_scene_as_mrb()

    # ---- helpers

    def _phantom(self):
        """Write the 3 mm phantom once per Slicer session and load its volumes."""
        from BrainMeshLib.phantom.writer import write_phantom
        from BrainMeshLib.core.progress import silent
        folder = pathlib.Path(slicer.app.temporaryPath) / "BrainMeshSelfTest" / "phantom"
        if not (folder / "truth" / "labels.nii.gz").exists():
            write_phantom(folder, seed=0, spacing_mm=3.0, progress=silent())
        volumes = {name: slicer.util.loadVolume(str(folder / f"{name}.nii.gz")) for name in ("T1", "T2")}
        return folder, volumes

    def _prepared(self):
        """(phantom folder, loaded volumes, a fresh logic, its parameter node with T1 and T2 set, an empty
        output folder): the set-up every phantom test starts from."""
        folder, volumes = self._phantom()
        logic = BrainMeshModuleLogic()
        outDir = pathlib.Path(tempfile.mkdtemp(prefix="BrainMeshSelfTest-"))
        p = logic.getParameterNode()
        p.t1Volume = volumes["T1"]
        p.t2Volume = volumes.get("T2")
        p.outputDirectory = outDir
        return folder, volumes, logic, p, outDir

    @staticmethod
    def _idle():
        """Between polls of the background run: Slicer keeps drawing; never cancels."""
        slicer.app.processEvents()
        return False

    @staticmethod
    def _stamps(outDir):
        """relative path -> (size, modification time) of every file of the results folder."""
        return {p.relative_to(outDir).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
                for p in pathlib.Path(outDir).rglob("*") if p.is_file()}

    def _nodeIds(self):
        return {slicer.mrmlScene.GetNthNode(i).GetID() for i in range(slicer.mrmlScene.GetNumberOfNodes())}

    # ---- tests

    def test_a_missing_t1_is_refused_in_one_line_and_the_scene_is_unchanged(self):
        """Without a T1 nothing can be computed: the user must get one clear line, not a traceback."""
        from BrainMeshLib.core.errors import InputError
        self.delayDisplay("A run without a T1 is refused")
        logic = BrainMeshModuleLogic()
        p = logic.getParameterNode()
        p.outputDirectory = pathlib.Path(tempfile.mkdtemp(prefix="BrainMeshSelfTest-"))
        before = self._nodeIds()
        with self.assertRaises(InputError) as raised:
            logic.processInBackground(p, ["compartments"], self._idle)
        self.assertIn("T1", str(raised.exception), "the message does not say that the T1 is missing")
        self.assertEqual("\n" in str(raised.exception), False, "the message is more than one line")
        self.assertEqual(self._nodeIds(), before, "a refused run changed the scene")

    def test_cancel_leaves_the_scene_as_it_was(self):
        """A user who presses Cancel must find the scene exactly as before the run, and no process left working."""
        from BrainMeshLib.core.errors import Cancelled
        self.delayDisplay("Cancel leaves the scene as it was")
        _folder, _volumes, logic, p, _outDir = self._prepared()
        before = self._nodeIds()
        with self.assertRaises(Cancelled):
            logic.processInBackground(p, ["compartments", "surfaces"], lambda: True)
        self.assertEqual(self._nodeIds(), before, "the cancelled run left nodes in the scene")

    def test_the_phantom_becomes_a_named_colored_segmentation_close_to_the_truth(self):
        """The compartments must reach the user as one segmentation with the label table's names and colors,
        and agree with the phantom's truth (Dice of the brain >= 0.8 at 3 mm)."""
        import numpy as np
        import SimpleITK as sitk
        from BrainMeshLib.core import labels as label_table
        self.delayDisplay("Compartments of the 3 mm phantom")
        folder, _volumes, logic, p, outDir = self._prepared()
        logic.processInBackground(p, ["compartments", "surfaces"], self._idle)

        segmentation = p.outputSegmentation
        self.assertIsNotNone(segmentation, "no segmentation node was created for the compartments")
        names = {segmentation.GetSegmentation().GetNthSegment(i).GetName()
                 for i in range(segmentation.GetSegmentation().GetNumberOfSegments())}
        for label in label_table.LABELS:
            if label.value in (label_table.SCALP, label_table.SKULL, label_table.WHITE_MATTER):
                self.assertIn(label.name, names, f"the segmentation has no '{label.name}' segment")
                segment = segmentation.GetSegmentation().GetSegment(
                    segmentation.GetSegmentation().GetSegmentIdBySegmentName(label.name))
                for got, want in zip(segment.GetColor(), label.color_float):
                    self.assertAlmostEqual(got, want, places=2, msg=f"'{label.name}' is not in its table color")
        models = slicer.util.getNodesByClass("vtkMRMLModelNode")
        self.assertGreater(len(models), 0, "no surface model reached the scene")

        truth = sitk.GetArrayFromImage(sitk.ReadImage(str(folder / "truth" / "labels.nii.gz")))
        found = sitk.GetArrayFromImage(sitk.ReadImage(str(outDir / "labels.nii.gz")))
        brain = (label_table.GREY_MATTER, label_table.WHITE_MATTER)
        t, f = np.isin(truth, brain), np.isin(found, brain)
        dice = 2.0 * np.logical_and(t, f).sum() / max(t.sum() + f.sum(), 1)
        self.assertGreaterEqual(dice, 0.8, f"the brain (grey + white matter) overlaps the truth only {dice:.2f} (Dice)")
        self.delayDisplay("Test passed")

    def test_an_edited_segment_recomputes_only_the_stages_after_it(self):
        """The review loop: after the user thins the skull in the Segment Editor, Update must rerun the surfaces
        (with the tetrahedral mesh) and the biometrics only, not the compartments; the skull surface and the
        skull volume the user sees must change; a second Update without an edit must reuse everything."""
        import numpy as np
        from scipy import ndimage
        from BrainMeshLib.io.tables import read_table_tsv
        self.delayDisplay("Update after editing the skull")
        _folder, volumes, logic, p, outDir = self._prepared()
        logic.processInBackground(p, ["compartments", "surfaces"], self._idle)
        skullFile = outDir / "surfaces" / "skull.vtp"
        skullBefore = skullFile.read_bytes()
        labelsBefore = (outDir / "labels.nii.gz").read_bytes()
        skullModel = next(m for m in slicer.util.getNodesByClass("vtkMRMLModelNode") if m.GetName() == "skull")
        pointsBefore = skullModel.GetPolyData().GetNumberOfPoints()

        def skullMl():
            rows = read_table_tsv(outDir / "biometrics.tsv").rows()
            return next(float(r["value"]) for r in rows if r["structure"] == "skull" and r["quantity"] == "volume")
        mlBefore = skullMl()

        segmentation = p.outputSegmentation
        segmentId = segmentation.GetSegmentation().GetSegmentIdBySegmentName("skull")
        skull = slicer.util.arrayFromSegmentBinaryLabelmap(segmentation, segmentId, volumes["T1"]) > 0
        # thin the skull from outside over the top half of the head, where it is two voxels or more thick
        # (a plain erosion of a skull two voxels thick would erase it)
        import SimpleITK as sitk
        outside = np.isin(sitk.GetArrayFromImage(sitk.ReadImage(str(outDir / "labels.nii.gz"))), (0, 1))
        outer = skull & ndimage.binary_dilation(outside)
        k = np.nonzero(skull.any(axis=(1, 2)))[0]
        outer[:k.min() + (k.max() - k.min()) // 2] = False
        thinner = (skull & ~(outer & ndimage.binary_dilation(skull & ~outer))).astype(np.uint8)
        self.assertGreater(int(skull.sum() - thinner.sum()), 0, "the edit removes no skull voxel")
        slicer.util.updateSegmentBinaryLabelmapFromArray(thinner, segmentation, segmentId, volumes["T1"])

        stamps = self._stamps(outDir)
        logic.updateInBackground(p, self._idle)
        changed = sorted(f for f, stamp in self._stamps(outDir).items() if stamps.get(f) != stamp)
        self.assertFalse([f for f in changed if f.startswith("registration/")],
                         f"Update rewrote the registration: {changed}")
        self.assertEqual((outDir / "labels.nii.gz").read_bytes(), labelsBefore,
                         "Update overwrote the computed compartments instead of keeping the edit apart")
        self.assertNotEqual(skullFile.read_bytes(), skullBefore, "the skull surface did not change after the edit")
        self.assertNotEqual(skullModel.GetPolyData().GetNumberOfPoints(), pointsBefore,
                            "the skull model in the scene still shows the surface from before the edit")
        self.assertLess(skullMl(), mlBefore, "the skull volume in biometrics.tsv did not shrink with the edit")
        stamps = self._stamps(outDir)
        logic.updateInBackground(p, self._idle)
        rewritten = sorted(f for f, stamp in self._stamps(outDir).items()
                           if stamps.get(f) != stamp and not f.startswith(("review/", ".brainmesh/")))
        self.assertEqual(rewritten, [], f"a second Update without an edit rewrote {rewritten}")
        self.delayDisplay("Test passed")

    def test_the_results_come_back_after_saving_the_scene_as_mrb(self):
        """The user saves the scene with the run as a .mrb and opens it later: every result node (segmentation,
        models, tables, transform and moved volume) must come back with its data."""
        from BrainMeshLib.slicer.mrml import save_mrb
        self.delayDisplay("Save as .mrb and reopen")
        _folder, _volumes, logic, p, outDir = self._prepared()
        logic.processInBackground(p, ["registration", "compartments"], self._idle)

        def summary():
            found = {}
            for className in ("vtkMRMLSegmentationNode", "vtkMRMLModelNode", "vtkMRMLTableNode",
                              "vtkMRMLLinearTransformNode", "vtkMRMLScalarVolumeNode"):
                for node in slicer.util.getNodesByClass(className):
                    if node.GetClassName() == className:
                        found[(className, node.GetName())] = node.IsA("vtkMRMLStorableNode") and (
                            node.GetImageData() is not None if node.IsA("vtkMRMLVolumeNode") else True)
            return found
        before = summary()
        bundle = save_mrb(slicer.mrmlScene, outDir / "review.mrb")
        slicer.mrmlScene.Clear()
        slicer.util.loadScene(str(bundle))
        after = summary()
        self.assertEqual(sorted(set(before) - set(after)), [], "nodes missing after reopening the .mrb")
        self.assertTrue(all(after[k] for k in before), "a reopened volume holds no image")
        self.delayDisplay("Test passed")
