"""Long work in a child process with Slicer's Python, which the GUI polls and can cancel.

Inside Slicer ``PythonSlicer`` is a launcher (CTKAppLauncher): it sets the environment and
starts ``python-real`` as its own child. Ending the launcher alone leaves that child working.
So each command starts in a session (process group) of its own, and Cancel ends the whole
group: SIGTERM, then SIGKILL after :data:`KILL_AFTER_S`; on Windows ``taskkill /T /F`` ends
the tree, and ``CREATE_NO_WINDOW`` keeps each command from opening a console window.

Nothing here waits: :meth:`BackgroundRun.poll` and :meth:`BackgroundRun.cancel` return at once
(the child's stderr is read by a thread into a queue), so a QTimer can drive them from the GUI.
Only the standard library is imported, so the module files may import this at load time.
"""

import os
import pathlib
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import List, Optional, Sequence, Union

#: seconds between SIGTERM and SIGKILL of a cancelled process group
KILL_AFTER_S = 3.0
#: seconds after SIGKILL after which a group that still shows members is given up on (zombies)
GIVE_UP_AFTER_S = 5.0


def popenOptions() -> dict:
    """subprocess.Popen keywords that give the child a process group of its own (and no console window)."""
    if os.name == "nt":
        return {"creationflags": subprocess.CREATE_NEW_PROCESS_GROUP | subprocess.CREATE_NO_WINDOW}
    return {"start_new_session": True}


def signalProcessTree(process: subprocess.Popen, force: bool = False) -> None:
    """Ask every process of *process*'s group to end (SIGTERM; SIGKILL with *force*); never waits."""
    if os.name == "nt":
        subprocess.Popen(["taskkill", "/T", "/F", "/PID", str(process.pid)], stdin=subprocess.DEVNULL,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, creationflags=subprocess.CREATE_NO_WINDOW)
        return
    try:
        os.killpg(process.pid, signal.SIGKILL if force else signal.SIGTERM)   # the group id is the child's pid
    except (ProcessLookupError, PermissionError):
        pass


def processTreeAlive(process: subprocess.Popen) -> bool:
    """Whether any live (not zombie) process of *process*'s group remains."""
    if os.name == "nt":
        return process.poll() is None
    proc = pathlib.Path("/proc")
    if proc.is_dir():
        for stat in proc.glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if int(fields[2]) == process.pid and fields[0] != "Z":   # fields: state, ppid, pgrp, ...
                return True
        return False
    try:
        os.killpg(process.pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def corePythonPath() -> list:
    """The folder that holds the BrainMeshLib package (BrainMeshModule/ in a source tree; Slicer's
    qt-scripted-modules folder once installed), for the child's PYTHONPATH."""
    return [str(pathlib.Path(__file__).resolve().parents[2])]


def slicerPython() -> List[str]:
    """The command that starts Slicer's Python: the PythonSlicer launcher, else this interpreter."""
    return [shutil.which("PythonSlicer") or sys.executable]


class BackgroundRun:
    """Commands run one after another as ``python -m <module> <arguments>`` in a child process.

    *commands* are argument lists (``["surfaces", "--labels", ...]`` for the default module,
    ``BrainMeshLib.cli``). The GUI polls :meth:`poll` (a QTimer). Progress lines
    (``[stage]  42.0%  12.3s message``) set :attr:`stage`, :attr:`fraction` (over all
    commands) and :attr:`message`; any other line is kept as :attr:`lastError` (the CLI's
    one-line error on exit 2). :meth:`cancel` ends the whole process tree; the results folder
    then holds only whole files (the core writes atomically; half-written ``.tmp-`` files of the
    ended command are removed).
    """

    PROGRESS = re.compile(r"^\[(?P<stage>[^\]]*)\]\s+(?P<percent>[0-9.]+)%\s+[0-9.]+s\s?(?P<message>.*)$")
    ANSI = re.compile(r"\x1b\[[0-9;]*m")   # VTK's logger colours its lines
    #: follow stdout and stderr merged (True) or stderr alone
    mergeStdout = False
    #: variables added to the child's environment
    environment = {}

    def __init__(self, commands, outDir=None, python: Union[None, str, Sequence[str]] = None,
                 module: str = "BrainMeshLib.cli") -> None:
        self.commands = [list(c) for c in commands]
        self.outDir = pathlib.Path(outDir) if outDir is not None else None
        self.python = [python] if isinstance(python, str) else list(python or slicerPython())
        self.module = module
        self.index = 0
        self.process = None
        self.stage, self.fraction, self.message = "", 0.0, ""
        self.lastError, self.log = "", []
        self.cancelled = False
        self.returncode = None
        self._lines = queue.Queue()
        self._reader = None
        self._killAt = None
        self._killed = False
        self._giveUpAt = None

    def _startCommand(self) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(corePythonPath() + [p for p in [env.get("PYTHONPATH")] if p])
        env["PYTHONUNBUFFERED"] = "1"
        env.update(self.environment)
        # the lines followed are stderr's (the CLI's progress), or both streams merged (pip's progress is on stdout)
        streams = ({"stdout": subprocess.PIPE, "stderr": subprocess.STDOUT} if self.mergeStdout
                   else {"stdout": subprocess.DEVNULL, "stderr": subprocess.PIPE})
        self.process = subprocess.Popen(self.python + ["-m", self.module] + self.commands[self.index],
                                        stdin=subprocess.DEVNULL, text=True, encoding="utf-8", errors="replace",
                                        env=env, **streams, **popenOptions())
        followed = self.process.stdout if self.mergeStdout else self.process.stderr
        self._reader = threading.Thread(target=self._read, args=(followed,), daemon=True)
        self._reader.start()

    def _read(self, stream) -> None:
        for line in stream:
            self._lines.put(self.ANSI.sub("", line.rstrip("\n")))

    def start(self) -> "BackgroundRun":
        if not self.commands:
            self.returncode = 0
            return self
        self._startCommand()
        return self

    def parseLine(self, line: str) -> None:
        """Take in one line of the child's stderr (progress or error)."""
        match = self.PROGRESS.match(line)
        if match:
            part = min(max(float(match.group("percent")) / 100.0, 0.0), 1.0)
            self.stage, self.message = match.group("stage"), match.group("message")
            self.fraction = (self.index + part) / len(self.commands)
        elif line.startswith("brainmesh ") or (line.strip() and not self.lastError.startswith("brainmesh ")):
            self.lastError = line.strip()   # the CLI's own one-line error wins over library warnings

    def _drain(self) -> None:
        while True:
            try:
                line = self._lines.get_nowait()
            except queue.Empty:
                return
            self.log.append(line)
            self.parseLine(line)

    def _endCancelled(self) -> Optional[int]:
        """Poll step of a cancelled run: escalate to SIGKILL, and end once the group has gone."""
        now = time.monotonic()
        if processTreeAlive(self.process) and (self._giveUpAt is None or now < self._giveUpAt):
            if not self._killed and now >= self._killAt:
                signalProcessTree(self.process, force=True)
                self._killed, self._giveUpAt = True, now + GIVE_UP_AFTER_S
            return None
        self.process.poll()
        self._drain()
        self._removeHalfWritten()
        self.returncode = self.process.returncode if self.process.returncode not in (None, 0) else 1
        return self.returncode

    def _removeHalfWritten(self) -> None:
        if self.outDir is not None and self.outDir.is_dir():
            for path in self.outDir.rglob(".tmp-*"):
                try:
                    path.unlink()
                except OSError:
                    pass

    def poll(self) -> Optional[int]:
        """Take in what the child printed; None while work remains, else the exit code (0: every command ran).

        Never waits: a finished command whose stderr is still open (a grandchild holds it) is
        looked at again on the next call."""
        if self.returncode is not None:
            return self.returncode
        self._drain()
        if self.process is None:
            return None
        if self.cancelled:
            return self._endCancelled()
        code = self.process.poll()
        if code is None or (self._reader.is_alive() and processTreeAlive(self.process)):
            return None
        self._reader.join(timeout=0.05)
        self._drain()
        if code != 0:
            self.returncode = code
            return code
        self.index += 1
        if self.index == len(self.commands):
            self.returncode, self.fraction = 0, 1.0
            return 0
        self._startCommand()
        return None

    def wait(self, timeout_s: float = 3600.0, interval_s: float = 0.1, idle=None) -> int:
        """Poll until the end (scripts and self-tests; the GUI polls from a QTimer instead).

        *idle()* is called between polls (the self-tests keep Slicer drawing with it); it may
        return True to cancel."""
        deadline = time.monotonic() + timeout_s
        while (code := self.poll()) is None:
            if (idle is not None and idle()) or time.monotonic() > deadline:
                self.cancel()
            time.sleep(interval_s)
        return code

    def cancel(self) -> None:
        """End the whole process tree of the running command (returns at once; :meth:`poll` finishes it)."""
        if self.cancelled:
            return
        self.cancelled = True
        if self.process is not None and self.returncode is None:
            signalProcessTree(self.process)
            self._killAt = time.monotonic() + KILL_AFTER_S

    def outputFiles(self) -> list:
        """Every file in the results folder (the scene step keeps only the results)."""
        if self.outDir is None:
            return []
        return sorted(p for p in self.outDir.rglob("*") if p.is_file() and not p.name.startswith(".tmp-"))


def raiseIfFailed(run: BackgroundRun, code: int) -> None:
    """Raise what a finished run means for a script: Cancelled, InputError (the CLI's exit 2, its one
    line), RuntimeError (an internal error, with the last lines of the log); nothing on 0."""
    from BrainMeshLib.core.errors import Cancelled, InputError
    if run.cancelled:
        raise Cancelled("cancelled")
    if code == 2:
        raise InputError(run.lastError)
    if code != 0:
        raise RuntimeError((run.lastError or f"exit code {code}") + "\n" + "\n".join(run.log[-40:]))
