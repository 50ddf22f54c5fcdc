"""BrainMesh in 3D Slicer: whole-head compartments, surfaces and meshes from MRI.

The Slicer face of the BrainMesh core (:mod:`BrainMeshLib`), after Hsu et al., Technologies
2015, 3(2):126 (doi:10.3390/technologies3020126). This file holds only Slicer's scripted-module
template: the Module (title, help), a parameter node (the user's choices, saved with the
scene), the Widget (the .ui in Resources/UI, bound to the parameter node), the Logic (all the
work, callable without the GUI; it calls :mod:`BrainMeshLib.pipeline` and leaves node creation
to :mod:`BrainMeshLib.mrml`) and the Test (self-tests on a small digital phantom).

Long work: the buttons run the ``brainmesh`` command line of the same core in a child process
with Slicer's Python (:class:`BackgroundRun`), polled by a QTimer, its progress lines read from
stderr, so the GUI never freezes; Cancel stops the child. Scripts and self-tests call the Logic
directly (in-process, a progress callback that may cancel). Either way results reach the scene
only after every stage has finished, so Cancel or an error leaves the scene as it was.
"""

import json
import logging
import os
import pathlib
import queue
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from typing import Annotated, Optional

import qt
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

#: where the README (set-up, usage, method) lives
README_URL = "https://github.com/brainmesh/BrainMesh#readme"
PAPER = ("Hsu et al., Medical Image Processing for Fully Integrated Subject Specific Whole Brain Mesh "
         "Generation, Technologies 2015, 3(2):126, doi:10.3390/technologies3020126")

#: pip name of each module the core imports that Slicer does not ship (installed on demand)
PIP_PACKAGES = {"skimage": "scikit-image", "slicerio": "slicerio", "meshio": "meshio",
                "tetgen": "tetgen", "nibabel": "nibabel", "meshlib": "meshlib", "gmsh": "gmsh",
                "numba": "numba"}


def pinnedRequirements(pipNames) -> list:
    """The pip requirements that install *pipNames* into Slicer's Python without moving its
    numpy: numpy pinned to the version installed (Slicer and its extensions are built against
    it, and a package's own pins, e.g. numba 0.68's numpy < 2.6, would otherwise let pip up-
    or downgrade it)."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        numpyVersion = version("numpy")
    except PackageNotFoundError:                  # numpy without its metadata: ask the module
        import numpy
        numpyVersion = numpy.__version__
    return [name for name in pipNames if name != "numpy"] + [f"numpy=={numpyVersion}"]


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

    t1Volume..mrvVolume - the input volumes (T1 required; each other one optional).
    runRegistration - co-register T2, MRA, MRV to the T1 (rigid, Mattes MI).
    registrationOptimizer - "auto", "gradient" or "oneplusone" (BrainMeshLib.registration).
    registerAllLoaded - also register every other scalar volume of the scene to the T1.
    hardenTransforms - harden each registration transform into its moved volume.
    runCompartments, runSurfaces, runVessels, runHexMesh, runFlow - the stages Apply runs.
    outputSegmentation - receives the compartments (created when empty).
    outputDirectory - folder of the result files (empty: a new temporary folder).
    """

    t1Volume: Optional[vtkMRMLScalarVolumeNode]
    t2Volume: Optional[vtkMRMLScalarVolumeNode]
    mraVolume: Optional[vtkMRMLScalarVolumeNode]
    mrvVolume: Optional[vtkMRMLScalarVolumeNode]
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

    def _installMissingPackages(self) -> bool:
        """Offer to pip-install what the core needs and Slicer lacks (never at import)."""
        missing = self.logic.missingPackages()
        if not missing:
            return True
        if not slicer.util.confirmOkCancelDisplay(
                _("BrainMesh needs these Python packages: {names}. Install them now?").format(names=", ".join(missing)),
                windowTitle=_("BrainMesh dependencies")):
            return False
        with slicer.util.WaitCursor():
            self.logic.installPackages(missing)
        return True

    def onApplyButton(self) -> None:
        stages = self.logic.checkedStages(self._parameterNode)
        if self._installMissingPackages():
            self._controls.runInBackground(_("BrainMesh ({stages})").format(stages=", ".join(stages)),
                                           lambda: self.logic.startInBackground(self._parameterNode, stages),
                                           lambda run: self.logic.addResultsToScene(
                                               self._parameterNode, {"files": run.outputFiles()}, run.outDir))

    def onRunAllButton(self) -> None:
        if self._installMissingPackages():
            self._controls.runInBackground(_("BrainMesh run all"),
                                           lambda: self.logic.startInBackground(self._parameterNode, ["all"]),
                                           lambda run: self.logic.addResultsToScene(
                                               self._parameterNode, {"files": run.outputFiles()}, run.outDir))

    def onUpdateButton(self) -> None:
        if self._installMissingPackages():
            self._controls.runInProcess(_("BrainMesh update"),
                                        lambda progress: self.logic.update(self._parameterNode, progress))

    def onCancelButton(self) -> None:
        self._controls.cancel()


class RunControls:
    """Apply / Run all / Update / Cancel, the progress bar and the status line of a BrainMesh module widget.

    Shared by BrainMeshModule and VesselModule (both .ui files have these controls).
    :meth:`runInBackground` starts a :class:`BackgroundRun` and polls it with a QTimer, so the
    GUI never blocks; :meth:`runInProcess` runs a Logic call here, with processEvents in its
    progress callback. Results are loaded only on success; errors are shown with
    slicer.util.errorDisplay, never as tracebacks.
    """

    def __init__(self, ui, logic, stateChanged) -> None:
        self.ui, self.logic, self.stateChanged = ui, logic, stateChanged
        self.running = False
        self.background = None
        self.timer = qt.QTimer()
        self.timer.setInterval(250)
        self.timer.connect("timeout()", self._poll)
        self._what, self._started, self._load = "", 0.0, None
        self.ui.progressBar.setVisible(False)

    def _setRunning(self, running: bool) -> None:
        self.running = running
        self.logic.cancelRequested = False
        self.ui.progressBar.value = 0
        self.ui.progressBar.setVisible(running)
        self.stateChanged()

    def _show(self, stage: str, fraction: float, message: str) -> None:
        self.ui.progressBar.value = int(round(100 * fraction))
        self.ui.statusLabel.text = f"{stage}: {message}" if stage else message

    def _finished(self, what: str) -> None:
        self.ui.statusLabel.text = _("{what} finished in {s:.0f} s").format(what=what, s=time.perf_counter() - self._started)

    def _failed(self, what: str, error, details: str = "") -> None:
        from BrainMeshLib.errors import InputError
        self.ui.statusLabel.text = str(error)
        if isinstance(error, InputError):
            slicer.util.errorDisplay(_("Cannot run {what}: {error}").format(what=what, error=error))
        else:
            slicer.util.errorDisplay(_("{what} failed: {error}").format(what=what, error=error),
                                     detailedText=details or _("See the Python console / application log for details."))

    def runInProcess(self, what: str, work) -> None:
        """Run *work(progressCallback)* here; the callback keeps the GUI drawing and reports Cancel."""
        from BrainMeshLib.errors import Cancelled

        def progress(stage, fraction, message):
            self._show(stage, fraction, message)
            slicer.app.processEvents()
            return self.logic.cancelRequested

        self._setRunning(True)
        self._started = time.perf_counter()
        try:
            work(progress)
            self._finished(what)
        except Cancelled:
            self.ui.statusLabel.text = _("{what} cancelled; the scene is as it was").format(what=what)
        except Exception as error:
            logging.exception("%s failed", what)
            self._failed(what, error)
        finally:
            self._setRunning(False)

    def runInBackground(self, what: str, start, load) -> None:
        """*start()* returns a started BackgroundRun; *load(run)* adds its results once it ended with 0."""
        try:
            self.background = start()
        except Exception as error:
            logging.exception("%s could not start", what)
            self._failed(what, error)
            return
        self._what, self._load, self._started = what, load, time.perf_counter()
        self._setRunning(True)
        self.timer.start()

    def _poll(self) -> None:
        run, what = self.background, self._what
        if run is None:
            self.timer.stop()
            return
        code = run.poll()
        self._show(run.stage, run.fraction, run.message)
        if code is None:
            return
        self.timer.stop()
        self.background = None
        try:
            if run.cancelled:
                self.ui.statusLabel.text = _("{what} cancelled; the scene is as it was").format(what=what)
            elif code == 0:
                self._load(run)
                self._finished(what)
            elif code == 2:
                from BrainMeshLib.errors import InputError
                self._failed(what, InputError(run.lastError))
            else:
                self._failed(what, RuntimeError(run.lastError or f"exit code {code}"), "\n".join(run.log[-200:]))
        except Exception as error:
            logging.exception("%s: loading the results failed", what)
            self._failed(what, error)
        finally:
            self._setRunning(False)

    def cancel(self) -> None:
        self.logic.cancelRequested = True
        if self.background is not None:
            self.background.cancel()
        self.ui.statusLabel.text = _("Cancelling...")


#
# BrainMeshModuleLogic
#

class BrainMeshModuleLogic(ScriptedLoadableModuleLogic):
    """All the work of the module, callable without the GUI (scripts, self-tests).

    Every stage is a function of :mod:`BrainMeshLib.pipeline` (or :mod:`VesselLib.pipeline`)
    that reads files and writes files in the results folder; this class exports the input
    nodes to files, calls those functions, and hands the written files to
    :mod:`BrainMeshLib.mrml`, which makes the nodes. Nodes are added only after every stage
    has finished, so a cancelled or failed run leaves the scene as it was.
    """

    #: stages in pipeline order, each with the parameter-node switch that enables it
    STAGES = (("registration", "runRegistration"), ("compartments", "runCompartments"),
              ("surfaces", "runSurfaces"), ("vessels", "runVessels"), ("hexmesh", "runHexMesh"),
              ("flow", "runFlow"))

    #: modalities co-registered to the T1, with their parameter-node field
    MOVING = (("T2", "t2Volume"), ("MRA", "mraVolume"), ("MRV", "mrvVolume"))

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

    # ---- dependencies

    def missingPackages(self) -> list:
        """pip names of the core's packages that this Python cannot import."""
        import importlib.util
        return [pip for module, pip in PIP_PACKAGES.items() if importlib.util.find_spec(module) is None]

    def installPackages(self, pipNames) -> None:
        """Install *pipNames* into Slicer's Python (the widget asks the user first), numpy kept
        at Slicer's version (:func:`pinnedRequirements`)."""
        if pipNames:
            slicer.util.pip_install(pinnedRequirements(pipNames))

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

    def hasResults(self, parameters) -> bool:
        chosen = str(parameters.outputDirectory or "")
        return chosen not in ("", ".") and (pathlib.Path(chosen) / "labels.nii.gz").exists()

    # ---- running

    def _reporter(self, progressCallback):
        from BrainMeshLib.progress import Progress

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
        from BrainMeshLib.errors import InputError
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
            path = outDir / "inputs" / f"{name}.nrrd"
            path.parent.mkdir(parents=True, exist_ok=True)
            # a fresh properties dict each call: exportNode stores the file format in it
            if not slicer.util.exportNode(node, str(path), {}, world=True):
                raise InputError(f"{name} volume '{node.GetName()}': could not be written to {path}")
            paths[name] = path
        if extra:
            from BrainMeshLib.atomic import write_text
            write_text(outDir / "inputs" / VOLUME_NAMES_FILE,
                       json.dumps({name: node.GetName() for name, node in extra}, indent=2, sort_keys=True) + "\n")
        return paths

    def process(self, parameters, stages, progressCallback=None) -> dict:
        """Run *stages* (names of :attr:`STAGES`, in pipeline order) and add their results to the scene.

        progressCallback(stage, fraction, message) -> True to cancel. Returns
        {stage: the pipeline function's result}; raises Cancelled or InputError (the scene
        is then unchanged).
        """
        from BrainMeshLib import pipeline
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
        """Every stage the inputs allow, in one call of :func:`BrainMeshLib.pipeline.run_all`."""
        from BrainMeshLib import pipeline
        outDir = self.resultsDirectory(parameters)
        progress = self._reporter(progressCallback)
        inputs = self.exportInputs(parameters, outDir)
        named = ("T1",) + tuple(name for name, _field in self.MOVING)
        others = {name: path for name, path in inputs.items() if name not in named}
        started = time.perf_counter()
        result = pipeline.run_all(outDir, t1=inputs["T1"], t2=inputs.get("T2"), mra=inputs.get("MRA"),
                                  mrv=inputs.get("MRV"), progress=progress.sub("all", 0.0, 0.8 if others else 1.0))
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
        from BrainMeshLib import pipeline
        if stage == "registration":
            from BrainMeshLib.registration import register_files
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
            return pipeline.run_compartments(inputs["T1"], t2, outDir, progress=progress)
        if stage == "surfaces":
            return pipeline.run_surfaces(outDir / "labels.nii.gz", outDir, progress=progress)
        from VesselLib import pipeline as vessel_pipeline
        if stage == "vessels":
            return vessel_pipeline.run_vessels(inputs.get("MRA"), inputs.get("MRV"), outDir,
                                               reference=inputs["T1"], progress=progress)
        if stage == "hexmesh":
            return vessel_pipeline.run_hexmesh(outDir / "centerlines.vtp", outDir, progress=progress)
        if stage == "flow":
            return vessel_pipeline.run_flow(outDir / "centerlines.vtp", outDir, progress=progress)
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

        def register(name):
            return ["register", "--fixed", str(inputs["T1"]), "--moving", str(inputs[name]),
                    "--out-transform", str(outDir / "registration" / f"{name}.tfm"),
                    "--out-volume", str(outDir / "registration" / f"{name}_on_T1.nii.gz"),
                    "--optimizer", parameters.registrationOptimizer]
        if "all" in stages:   # `brainmesh run` registers T2, MRA, MRV itself
            command = ["run", "--t1", str(inputs["T1"]), "--out", out]
            for name in named:
                command += [f"--{name.lower()}", str(inputs[name])]
            return [command] + [register(name) for name in others]
        order = [s for s, _switch in self.STAGES]
        commands = []
        for stage in sorted(set(stages), key=order.index):
            if stage == "registration":
                commands += [register(name) for name in named + others]
            elif stage == "compartments":
                command = ["compartments", "--t1", str(inputs["T1"]), "--out", out]
                if "T2" in inputs:
                    command += ["--t2", str(inputs["T2"])]
                commands.append(command)
            elif stage == "surfaces":
                commands.append(["surfaces", "--labels", str(outDir / "labels.nii.gz"), "--out", out])
            elif stage == "vessels":
                command = ["vessels", "--reference", str(inputs["T1"]), "--out", out]
                for name in ("MRA", "MRV"):
                    if name in inputs:
                        command += [f"--{name.lower()}", str(inputs[name])]
                commands.append(command)
            elif stage in ("hexmesh", "flow"):
                commands.append([stage, "--centerlines", str(outDir / "centerlines.vtp"), "--out", out])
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

    def update(self, parameters, progressCallback=None) -> dict:
        """Review loop: the edited compartments segmentation -> only the stages downstream of it.

        The segmentation node is written to review/compartments.seg.nrrd and handed to
        :func:`BrainMeshLib.pipeline.run_update` (the same as ``brainmesh update``): the edit
        becomes the folder's compartments (a later run keeps it), and through the core's stage
        cache (keyed by the content of each stage's inputs) only what depends on it runs again:
        surfaces and the tetrahedral mesh, biometrics (and report and scene for a folder of
        Run all); registration and vessels are not touched. Nodes that show a rewritten file
        re-read it. :attr:`stageLog` holds (stage, seconds) of the stages that ran,
        :attr:`cacheLog` (stage, "edited" | "unchanged" | "ran" | "reused") of every stage considered.
        """
        from BrainMeshLib import pipeline
        from BrainMeshLib.errors import InputError
        segmentation = parameters.outputSegmentation
        if segmentation is None or not self.hasResults(parameters):
            raise InputError("no compartments to update from: run the compartments first")
        outDir = self.resultsDirectory(parameters)
        edited = outDir / "review" / "compartments.seg.nrrd"
        edited.parent.mkdir(parents=True, exist_ok=True)
        if not slicer.util.exportNode(segmentation, str(edited), {}, world=True):
            raise InputError(f"segmentation '{segmentation.GetName()}': could not be written to {edited}")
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
        return added


def corePythonPath() -> list:
    """Folders that hold BrainMeshLib and VesselLib (one folder once installed; two in a source tree)."""
    here = pathlib.Path(__file__).resolve().parent
    folders = [here, here.parent / "VesselModule"]
    return [str(f) for f in folders if (f / "BrainMeshLib").is_dir() or (f / "VesselLib").is_dir()]


class BackgroundRun:
    """`brainmesh` commands run one after another in a child process with Slicer's Python.

    The GUI polls :meth:`poll` (a QTimer); the child's stderr is read by a thread into a
    queue, so polling never blocks. Progress lines (``[stage]  42.0%  12.3s message``) set
    :attr:`stage`, :attr:`fraction` (over all commands) and :attr:`message`; any other line
    is kept as :attr:`lastError` (the CLI's one-line error on exit 2). :meth:`cancel` stops
    the child; the results folder then holds only whole files (the core writes atomically).
    """

    PROGRESS = re.compile(r"^\[(?P<stage>[^\]]*)\]\s+(?P<percent>[0-9.]+)%\s+[0-9.]+s\s?(?P<message>.*)$")

    def __init__(self, commands, outDir, python: Optional[str] = None) -> None:
        self.commands = [list(c) for c in commands]
        self.outDir = pathlib.Path(outDir)
        self.python = python or shutil.which("PythonSlicer") or sys.executable
        self.index = 0
        self.process = None
        self.stage, self.fraction, self.message = "", 0.0, ""
        self.lastError, self.log = "", []
        self.cancelled = False
        self.returncode = None
        self._lines = queue.Queue()
        self._reader = None

    def _startCommand(self) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(corePythonPath() + [p for p in [env.get("PYTHONPATH")] if p])
        self.process = subprocess.Popen([self.python, "-m", "BrainMeshLib.cli"] + self.commands[self.index],
                                        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.PIPE, text=True, encoding="utf-8", errors="replace", env=env)
        self._reader = threading.Thread(target=self._read, args=(self.process.stderr,), daemon=True)
        self._reader.start()

    ANSI = re.compile(r"\x1b\[[0-9;]*m")   # VTK's logger colours its lines

    def _read(self, stream) -> None:
        for line in stream:
            self._lines.put(self.ANSI.sub("", line.rstrip("\n")))

    def start(self) -> "BackgroundRun":
        if not self.commands:
            self.returncode = 0
            return self
        self._startCommand()
        return self

    def _drain(self) -> None:
        while True:
            try:
                line = self._lines.get_nowait()
            except queue.Empty:
                return
            self.log.append(line)
            match = self.PROGRESS.match(line)
            if match:
                part = min(max(float(match.group("percent")) / 100.0, 0.0), 1.0)
                self.stage, self.message = match.group("stage"), match.group("message")
                self.fraction = (self.index + part) / len(self.commands)
            elif line.startswith("brainmesh ") or (line.strip() and not self.lastError.startswith("brainmesh ")):
                self.lastError = line.strip()   # the CLI's own one-line error wins over library warnings

    def poll(self) -> Optional[int]:
        """Take in what the child printed; None while work remains, else the exit code (0: every command ran)."""
        if self.returncode is not None:
            return self.returncode
        self._drain()
        code = self.process.poll()
        if code is None:
            return None
        self._reader.join(timeout=5)
        self._drain()
        if code != 0 or self.cancelled:
            self.returncode = code if code != 0 else 1
            return self.returncode
        self.index += 1
        if self.index == len(self.commands):
            self.returncode, self.fraction = 0, 1.0
            return 0
        self._startCommand()
        return None

    def wait(self, timeout_s: float = 3600.0, interval_s: float = 0.1) -> int:
        """Poll until the end (scripts and tests; the GUI polls from a QTimer instead)."""
        deadline = time.monotonic() + timeout_s
        while (code := self.poll()) is None:
            if time.monotonic() > deadline:
                self.cancel()
            time.sleep(interval_s)
        return code

    def cancel(self) -> None:
        """Stop the child (terminate, then kill after 5 s)."""
        self.cancelled = True
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()

    def outputFiles(self) -> list:
        """Every file in the results folder (the scene step keeps only the results)."""
        return sorted(p for p in self.outDir.rglob("*") if p.is_file() and not p.name.startswith(".tmp-"))


def rereadChangedFiles(scene, files) -> list:
    """Let nodes whose storage file is one of *files* read it again; returns the files no node shows yet."""
    wanted = {str(pathlib.Path(f).resolve()): pathlib.Path(f) for f in files}
    for i in range(scene.GetNumberOfNodes()):
        node = scene.GetNthNode(i)
        storage = node.GetStorageNode() if node.IsA("vtkMRMLStorableNode") else None
        if storage is not None and storage.GetFileName():
            key = str(pathlib.Path(storage.GetFileName()).resolve())
            if key in wanted:
                if not storage.ReadData(node):
                    raise RuntimeError(f"Slicer could not read {storage.GetFileName()}")
                wanted.pop(key)
    return sorted(wanted.values())


def resultFiles(result) -> list:
    """Every existing file named in a pipeline result (its "paths" mapping, possibly nested)."""
    if isinstance(result, dict):
        values = result["paths"].values() if isinstance(result.get("paths"), dict) else result.values()
    elif isinstance(result, (list, tuple)):
        values = result
    else:
        values = [result]
    found = []
    for value in values:
        if isinstance(value, (dict, list, tuple)):
            found += resultFiles(value)
        elif isinstance(value, (str, os.PathLike)) and pathlib.Path(value).is_file():
            found.append(pathlib.Path(value))
    return found


def _modality(fileName: str) -> str:
    """"T2" of registration/T2.tfm or registration/T2_on_T1.nii.gz."""
    stem = fileName.split(".")[0]
    return stem[:-len("_on_T1")] if stem.endswith("_on_T1") else stem


def resultKind(path: pathlib.Path, resultsDir: pathlib.Path):
    """(kind, node name) a result file becomes in the scene, or None for files the user does not need as nodes.

    kind is one of "segmentation", "model", "curves", "table", "transform", "volume" (DESIGN.md file names).
    """
    path = pathlib.Path(path)
    try:
        relative = path.relative_to(resultsDir).as_posix()
    except ValueError:
        relative = path.name
    name = path.name
    if relative.startswith(("inputs/", "review/", "scene/", ".brainmesh/")) or name.startswith(".tmp-"):
        return None
    if name.endswith(".seg.nrrd"):
        return "segmentation", name[:-len(".seg.nrrd")]
    if name.endswith(".mrk.json"):   # the run's curves file, not the per-curve copies a written scene keeps
        return ("curves", name[:-len(".mrk.json")]) if "/" not in relative else None
    if name.endswith(".schema.tsv"):
        return None
    if name.endswith(".tsv"):
        return "table", name[:-len(".tsv")]
    if path.suffix in (".tfm", ".h5") and relative.startswith("registration/"):
        return "transform", f"{name.split('.')[0]} to T1"
    if name.endswith((".nii.gz", ".nrrd", ".nii")) and relative.startswith("registration/"):
        return "volume", f"{_modality(name)} on T1"   # registration/<M>_on_T1.nii.gz (pipeline.run_all's name)
    if path.suffix == ".stl" and path.with_suffix(".vtp").is_file():
        return None   # the STL export of a surface that is there as .vtp: one model per surface
    if path.suffix in (".vtp", ".vtu", ".vtk", ".stl") and name != "centerlines.vtp":
        return "model", name.split(".")[0]
    return None


#: the node attribute that marks the nodes a run added (registerAllLoaded never registers them again)
CREATED_BY_RUN = "BrainMesh.CreatedByRun"
#: inputs/<this file>: the node name of each other loaded volume exportInputs wrote (file stem -> name)
VOLUME_NAMES_FILE = "volume-names.json"


def volumesToRegister(scene, chosen) -> list:
    """(file stem, node) of every scalar volume of *scene* that "Register all loaded volumes" registers to the T1.

    Left out: the *chosen* input nodes (the T1 and the selected T2, MRA, MRV), label maps, and
    the volumes a BrainMesh run added (marked with :data:`CREATED_BY_RUN`). The stem is the
    node name made file-safe and unique, never one of T1, T2, MRA, MRV (those are the inputs').
    """
    chosen = {node.GetID() for node in chosen if node is not None}
    used = {"t1", "t2", "mra", "mrv"}
    found = []
    for i in range(scene.GetNumberOfNodes()):
        node = scene.GetNthNode(i)
        if (not node.IsA("vtkMRMLScalarVolumeNode") or node.IsA("vtkMRMLLabelMapVolumeNode")
                or node.GetID() in chosen or node.GetAttribute(CREATED_BY_RUN)):
            continue
        stem = re.sub(r"[^A-Za-z0-9_-]+", "_", node.GetName() or "volume").strip("_") or "volume"
        unique, n = stem, 1
        while unique.lower() in used:
            n += 1
            unique = f"{stem}_{n}"
        used.add(unique.lower())
        found.append((unique, node))
    return found


def addResultFilesToScene(scene, files, resultsDir: pathlib.Path, folderName: str, referenceVolume=None,
                          harden: bool = False) -> list:
    """Make nodes of result *files* in *scene* through :class:`BrainMeshLib.mrml.SceneBuilder` and read their data.

    Everything lands under one subject-hierarchy folder *folderName*; segmentations take the
    geometry of *referenceVolume*. A registration transform comes with the moving volume under
    it ("T2 moved": the exported input, shown aligned with the T1 as in Slicer's registration
    modules; the user's own node is left alone), or, when the input file is not there, with the
    volume resampled onto the T1 grid. Another loaded volume registered with "Register all loaded
    volumes" keeps its node name: "<volume> to T1" and "<volume> moved" (inputs/volume-names.json).
    With *harden* each moved volume is hardened: the transform goes into its IJK-to-RAS matrix and
    it has no parent transform left. Every node added is marked with :data:`CREATED_BY_RUN`.
    If anything fails, every item added is removed again and the error is raised: the scene is as
    it was. Returns the new data nodes.
    """
    import json
    from BrainMeshLib import mrml
    # the literals of VOLUME_NAMES_FILE and CREATED_BY_RUN: this function also runs compiled alone (static tests)
    createdByRun = "BrainMesh.CreatedByRun"
    resultsDir = pathlib.Path(resultsDir)
    namesFile = resultsDir / "inputs" / "volume-names.json"
    names = json.loads(namesFile.read_text(encoding="utf-8")) if namesFile.is_file() else {}
    builder = mrml.SceneBuilder(folderName)
    adders = {"segmentation": builder.add_segmentation, "model": builder.add_model, "curves": builder.add_curves,
              "table": builder.add_table, "volume": builder.add_volume}
    files = sorted(pathlib.Path(f) for f in files)
    for path in files:
        kind = resultKind(path, resultsDir)
        if not kind:
            continue
        modality = _modality(path.name)
        name = names.get(modality, modality)
        if kind[0] == "transform":
            moving = resultsDir / "inputs" / f"{modality}.nrrd"
            if moving.is_file():
                builder.add_volume(f"{name} moved", moving)
                builder.add_transform(f"{name} to T1", path, applies_to=[f"{name} moved"])
            else:
                builder.add_transform(f"{name} to T1", path)
        elif kind[0] == "volume" and (resultsDir / "inputs" / f"{_modality(path.name)}.nrrd").is_file() \
                and any(f.suffix == ".tfm" and _modality(f.name) == _modality(path.name) for f in files):
            continue   # the moved volume under its transform shows the same, at its own resolution
        elif kind[0] == "volume":
            builder.add_volume(f"{name} on T1", path)
        elif kind == ("model", "centerlines_flow"):   # the flow network, colored by flow (mL/min)
            builder.add_model(kind[1], path, scalars=mrml.FLOW_ARRAY)
        elif kind == ("model", "dye") and (resultsDir / "dye.tsv").is_file():
            builder.add_dye_sequence("dye", resultsDir / "dye.tsv", path)   # the angiogram: a time slider
        else:
            adders[kind[0]](kind[1], path)
    sh = slicer.vtkMRMLSubjectHierarchyNode.ResolveSubjectHierarchy(scene)

    def items():
        ids = vtk.vtkIdList()
        sh.GetItemChildren(sh.GetSceneItemID(), ids, True)
        return {ids.GetId(i) for i in range(ids.GetNumberOfIds())}

    if not builder.items:
        return []   # nothing new (an Update whose files the scene's nodes re-read): no empty folder either
    itemsBefore = items()
    nodesBefore = {scene.GetNthNode(i).GetID() for i in range(scene.GetNumberOfNodes())}
    existing = _folderItem(sh, sh.GetSceneItemID(), folderName)
    # curves are written anew for each run (one file per curve): an Update replaces the ones this folder holds
    oldCurves = ([scene.GetNthNode(i) for i in range(scene.GetNumberOfNodes())
                  if scene.GetNthNode(i).IsA("vtkMRMLMarkupsCurveNode")
                  and scene.GetNthNode(i).GetAttribute(createdByRun) == folderName]
                 if any(item.kind == "curves" for item in builder.items) else [])
    try:
        builder.build(resultsDir / "scene", scene=scene)
        added = [scene.GetNthNode(i) for i in range(scene.GetNumberOfNodes())]
        added = [n for n in added if n.GetID() not in nodesBefore and n.IsA("vtkMRMLStorableNode")
                 and n.GetStorageNode() is not None]
        for node in added:
            if not node.GetStorageNode().ReadData(node):
                raise RuntimeError(f"Slicer could not read {node.GetStorageNode().GetFileName()}")
            if node.IsA("vtkMRMLSegmentationNode") and referenceVolume is not None:
                node.SetReferenceImageGeometryParameterFromVolumeNode(referenceVolume)
        for node in added:
            node.SetAttribute(createdByRun, folderName)
            if harden and node.IsA("vtkMRMLVolumeNode") and node.GetParentTransformNode() is not None:
                node.HardenTransform()
    except Exception:
        for i in reversed(range(scene.GetNumberOfNodes())):   # nodes first (their items go with them)
            node = scene.GetNthNode(i)
            if node is not None and node.GetID() not in nodesBefore:
                scene.RemoveNode(node)
        for item in sorted(items() - itemsBefore, reverse=True):   # then the run's (now empty) folders
            sh.RemoveItem(item, False, False)
        raise
    for curve in oldCurves:
        _removeWithItsNodes(scene, curve)
    _groupCurvesBySystem(sh, [n for n in added if n.IsA("vtkMRMLMarkupsCurveNode")])
    if existing:   # a later run in the same folder (Update): its items join the folder the user already has
        newRoot = next(item for item in sorted(items() - itemsBefore)
                       if sh.GetItemParent(item) == sh.GetSceneItemID() and sh.GetItemName(item) == folderName)
        _mergeFolder(sh, newRoot, existing)
    return added


def _groupCurvesBySystem(sh, curves) -> None:
    """Put each centerline curve (``artery_007``, ``vein_012``) into an "arteries" / "veins" folder inside its
    curves folder, so the user can show or hide one vessel system at once."""
    folders = {"artery": "arteries", "vein": "veins"}   # name prefix of BrainMeshLib.markups.curve_name -> folder
    made = {}
    for curve in curves:
        system = folders.get(curve.GetName().rpartition("_")[0])
        if system is None:
            continue
        item = sh.GetItemByDataNode(curve)
        parent = sh.GetItemParent(item)
        if (parent, system) not in made:
            made[(parent, system)] = _folderItem(sh, parent, system) or sh.CreateFolderItem(parent, system)
        sh.SetItemParent(item, made[(parent, system)])


def _folderItem(sh, parent: int, name: str) -> int:
    """The subject-hierarchy folder *name* directly under *parent* that holds no data node (0 when none)."""
    ids = vtk.vtkIdList()
    sh.GetItemChildren(parent, ids, False)
    for i in range(ids.GetNumberOfIds()):
        item = ids.GetId(i)
        if sh.GetItemName(item) == name and sh.GetItemDataNode(item) is None:
            return item
    return 0


def _mergeFolder(sh, source: int, target: int) -> None:
    """Move the children of folder *source* into folder *target* (sub-folders of the same name merged), then
    remove *source*; folders left empty (the curves an Update replaced) go too."""
    ids = vtk.vtkIdList()
    sh.GetItemChildren(source, ids, False)
    for item in [ids.GetId(i) for i in range(ids.GetNumberOfIds())]:
        same = _folderItem(sh, target, sh.GetItemName(item)) if sh.GetItemDataNode(item) is None else 0
        if same:
            _mergeFolder(sh, item, same)
        else:
            sh.SetItemParent(item, target)
    sh.RemoveItem(source, False, False)
    children = vtk.vtkIdList()
    sh.GetItemChildren(target, children, False)
    for item in [children.GetId(i) for i in range(children.GetNumberOfIds())]:
        inner = vtk.vtkIdList()
        sh.GetItemChildren(item, inner, True)
        if sh.GetItemDataNode(item) is None and inner.GetNumberOfIds() == 0:
            sh.RemoveItem(item, False, False)


def _removeWithItsNodes(scene, node) -> None:
    """Remove *node* with its display and storage nodes."""
    attached = [node.GetNthDisplayNode(i) for i in range(node.GetNumberOfDisplayNodes())]
    attached += [node.GetStorageNode()] if node.GetStorageNode() is not None else []
    scene.RemoveNode(node)
    for other in attached:
        if other is not None and other.GetScene() is scene:
            scene.RemoveNode(other)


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
        from BrainMeshLib.phantom import write_phantom
        from BrainMeshLib.progress import silent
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

    def _nodeIds(self):
        return {slicer.mrmlScene.GetNthNode(i).GetID() for i in range(slicer.mrmlScene.GetNumberOfNodes())}

    # ---- tests

    def test_a_missing_t1_is_refused_in_one_line_and_the_scene_is_unchanged(self):
        """Without a T1 nothing can be computed: the user must get one clear line, not a traceback."""
        from BrainMeshLib.errors import InputError
        self.delayDisplay("A run without a T1 is refused")
        logic = BrainMeshModuleLogic()
        p = logic.getParameterNode()
        p.outputDirectory = pathlib.Path(tempfile.mkdtemp(prefix="BrainMeshSelfTest-"))
        before = self._nodeIds()
        with self.assertRaises(InputError) as raised:
            logic.process(p, ["compartments"])
        self.assertIn("T1", str(raised.exception), "the message does not say that the T1 is missing")
        self.assertEqual("\n" in str(raised.exception), False, "the message is more than one line")
        self.assertEqual(self._nodeIds(), before, "a refused run changed the scene")

    def test_cancel_leaves_the_scene_as_it_was(self):
        """A user who presses Cancel must find the scene exactly as before the run."""
        from BrainMeshLib.errors import Cancelled
        self.delayDisplay("Cancel leaves the scene as it was")
        _folder, _volumes, logic, p, _outDir = self._prepared()
        before = self._nodeIds()
        with self.assertRaises(Cancelled):
            logic.process(p, ["compartments", "surfaces"], lambda stage, fraction, message: True)
        self.assertEqual(self._nodeIds(), before, "the cancelled run left nodes in the scene")

    def test_the_phantom_becomes_a_named_colored_segmentation_close_to_the_truth(self):
        """The compartments must reach the user as one segmentation with the label table's names and colors,
        and agree with the phantom's truth (Dice of the brain >= 0.8 at 3 mm)."""
        import numpy as np
        import SimpleITK as sitk
        from BrainMeshLib import labels as label_table
        self.delayDisplay("Compartments of the 3 mm phantom")
        folder, _volumes, logic, p, outDir = self._prepared()
        logic.process(p, ["compartments", "surfaces"])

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
        from BrainMeshLib.tables import read_table_tsv
        self.delayDisplay("Update after editing the skull")
        _folder, volumes, logic, p, outDir = self._prepared()
        logic.process(p, ["compartments", "surfaces"])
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

        logic.update(p)
        self.assertEqual([stage for stage, _seconds in logic.stageLog], ["surfaces", "biometrics"],
                         f"Update ran {logic.stageLog}, not only the surfaces and the biometrics")
        self.assertEqual((outDir / "labels.nii.gz").read_bytes(), labelsBefore,
                         "Update overwrote the computed compartments instead of keeping the edit apart")
        self.assertNotEqual(skullFile.read_bytes(), skullBefore, "the skull surface did not change after the edit")
        self.assertNotEqual(skullModel.GetPolyData().GetNumberOfPoints(), pointsBefore,
                            "the skull model in the scene still shows the surface from before the edit")
        self.assertLess(skullMl(), mlBefore, "the skull volume in biometrics.tsv did not shrink with the edit")
        logic.update(p)
        self.assertEqual(logic.stageLog, [], f"a second Update without an edit ran {logic.stageLog}")
        self.delayDisplay("Test passed")

    def test_the_results_come_back_after_saving_the_scene_as_mrb(self):
        """The user saves the scene with the run as a .mrb and opens it later: every result node (segmentation,
        models, tables, transform and moved volume) must come back with its data."""
        from BrainMeshLib import mrml
        self.delayDisplay("Save as .mrb and reopen")
        _folder, _volumes, logic, p, outDir = self._prepared()
        logic.process(p, ["registration", "compartments"])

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
        bundle = mrml.save_mrb(slicer.mrmlScene, outDir / "review.mrb")
        slicer.mrmlScene.Clear()
        slicer.util.loadScene(str(bundle))
        after = summary()
        self.assertEqual(sorted(set(before) - set(after)), [], "nodes missing after reopening the .mrb")
        self.assertTrue(all(after[k] for k in before), "a reopened volume holds no image")
        self.delayDisplay("Test passed")
