"""The run controls both module widgets share: the install step, Apply / Run all / Update, Cancel.

Imports Slicer's application (qt, slicer.util) at load time: only the module widgets import
this file (the headless tests use :mod:`BrainMeshLib.slicer.background` and the others).
"""

import importlib
import logging
import pathlib
import time

import qt

import slicer
from slicer.i18n import tr as _

from BrainMeshLib.slicer.background import BackgroundRun
from BrainMeshLib.slicer.install import NO_DEPS_FILE, InstallRun, missingRequirements


class RunControls:
    """Apply / Run all / Update / Cancel, the progress bar and the status line of a module widget.

    Shared by BrainMeshModule and VesselModule (both .ui files have these controls).
    :meth:`runAfterInstall` first offers the install of what the core needs and Slicer lacks
    (Resources/slicer-requirements.txt): consent, then pip in the background with a progress
    dialog whose Cancel ends it, and pip's own message in an error dialog when it fails; then
    :meth:`runInBackground` starts the work as a :class:`BackgroundRun` polled by a QTimer, so
    the GUI never blocks. Results are loaded only on success; errors are shown with
    slicer.util.errorDisplay, never as tracebacks.
    """

    def __init__(self, ui, logic, stateChanged) -> None:
        self.ui, self.logic, self.stateChanged = ui, logic, stateChanged
        self.running = False
        self.background = None
        self.install = None
        self.installDialog = None
        self.timer = qt.QTimer()
        self.timer.setInterval(250)
        self.timer.connect("timeout()", self._poll)
        self._what, self._started, self._load, self._next = "", 0.0, None, None
        self.ui.progressBar.setVisible(False)

    # ---- state shown to the user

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
        from BrainMeshLib.core.errors import InputError
        self.ui.statusLabel.text = str(error)
        if isinstance(error, InputError):
            slicer.util.errorDisplay(_("Cannot run {what}: {error}").format(what=what, error=error))
        else:
            slicer.util.errorDisplay(_("{what} failed: {error}").format(what=what, error=error),
                                     detailedText=details or _("See the Python console / application log for details."))

    # ---- the install step

    def runAfterInstall(self, what: str, start, load) -> None:
        """:meth:`runInBackground` once every package of the list is installed (asking the user first)."""
        missing, bare = missingRequirements(), missingRequirements(NO_DEPS_FILE)
        if not missing and not bare:
            self.runInBackground(what, start, load)
            return
        names = ", ".join(missing + bare)
        if not slicer.util.confirmOkCancelDisplay(
                _("BrainMesh needs Python packages that Slicer does not include:\n{names}\n\n"
                  "Install them now? This downloads a few hundred MB once and takes several minutes; "
                  "Slicer stays usable meanwhile. Slicer's own numpy, scipy, VTK and SimpleITK are not "
                  "changed.").format(names=names), windowTitle=_("BrainMesh: install packages")):
            self.ui.statusLabel.text = _("Not started: the packages BrainMesh needs are not installed")
            return
        constraints = pathlib.Path(slicer.app.temporaryPath) / "BrainMesh-host-constraints.txt"
        try:
            self.install = InstallRun(missing, constraints, noDeps=bare).start()
        except Exception as error:
            logging.exception("the install could not start")
            self._failed(_("the install"), error)
            return
        dialog = qt.QProgressDialog(_("Installing {names}...").format(names=names), _("Cancel"), 0, 100,
                                    slicer.util.mainWindow())
        dialog.windowTitle = _("BrainMesh: installing packages")
        dialog.setWindowModality(qt.Qt.WindowModal)
        dialog.minimumDuration = 0
        dialog.autoClose = False
        dialog.autoReset = False
        dialog.connect("canceled()", self.install.cancel)
        dialog.show()
        self.installDialog = dialog
        self._next = (what, start, load)
        self._started = time.perf_counter()
        self._setRunning(True)
        self.timer.start()

    def _pollInstall(self) -> None:
        run, dialog = self.install, self.installDialog
        code = run.poll()
        dialog.setValue(int(round(100 * run.fraction)))
        if run.message:
            dialog.setLabelText(run.message)
        self._show(_("install"), run.fraction, run.message)
        if code is None:
            return
        self.timer.stop()
        self.install, self.installDialog = None, None
        dialog.close()
        self._setRunning(False)
        if run.cancelled:
            self.ui.statusLabel.text = _("Install cancelled; nothing was run")
        elif code != 0:
            self.ui.statusLabel.text = _("The install failed")
            slicer.util.errorDisplay(
                _("The packages BrainMesh needs could not be installed (no network, a proxy, or a conflict). "
                  "pip said:\n{error}").format(error=(run.lastError or "").splitlines()[0] if run.lastError else
                                               _("exit code {code}").format(code=code)),
                detailedText=run.lastError + "\n\n" + "\n".join(run.log[-200:]))
        else:
            importlib.invalidate_caches()
            what, start, load = self._next
            self.runInBackground(what, start, load)

    # ---- the work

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
        if self.install is not None:
            self._pollInstall()
            return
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
                from BrainMeshLib.core.errors import InputError
                self._failed(what, InputError(run.lastError))
            else:
                self._failed(what, RuntimeError(run.lastError or f"exit code {code}"), "\n".join(run.log[-200:]))
        except Exception as error:
            logging.exception("%s: loading the results failed", what)
            self._failed(what, error)
        finally:
            self._setRunning(False)

    def cancel(self) -> None:
        """End the install or the work in the background (returns at once; the next poll finishes it)."""
        self.logic.cancelRequested = True
        for run in (self.install, self.background):
            if isinstance(run, BackgroundRun):
                run.cancel()
        self.ui.statusLabel.text = _("Cancelling...")


def fitViews() -> None:
    """The application's part of showing a run's results (after :func:`BrainMeshLib.slicer.scene.showResults`):
    the slice views fitted to the volumes, each 3D view centred on what it shows."""
    layout = slicer.app.layoutManager()
    if layout is None:
        return
    slicer.util.resetSliceViews()
    for i in range(layout.threeDViewCount):
        layout.threeDWidget(i).threeDView().resetFocalPoint()
