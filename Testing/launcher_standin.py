"""A stand-in for Slicer's PythonSlicer launcher (CTKAppLauncher): it starts the real Python as its
own child with the same arguments and waits for it, so that ending the launcher alone leaves the
child running, as in Slicer. The child's pid is written to $LAUNCHER_CHILD_PID_FILE (for the tests)."""

import os
import subprocess
import sys

if __name__ == "__main__":
    child = subprocess.Popen([sys.executable] + sys.argv[1:])
    pid_file = os.environ.get("LAUNCHER_CHILD_PID_FILE")
    if pid_file:
        with open(pid_file, "a", encoding="utf-8") as f:
            f.write(f"{child.pid}\n")
    sys.exit(child.wait())
