"""Exceptions shared by every stage, the CLI and the Slicer logic."""


class InputError(ValueError):
    """The user's input cannot be used (missing file, wrong dimension, NaNs...).

    The CLI prints ``str(error)`` as one line on stderr and exits with status 2.
    """


class Cancelled(RuntimeError):
    """The user cancelled a long operation through the progress callback."""
