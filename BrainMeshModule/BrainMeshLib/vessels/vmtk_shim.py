"""One import of VMTK's VTK classes, wherever they come from.

VMTK (the Vascular Modeling Toolkit, Antiga et al. 2008) ships its VTK filters
(``vtkvmtkPolyDataCenterlines``, ``vtkvmtkCenterlineBranchExtractor``, ...) in two layouts:

- the ``vmtk`` wheel from PyPI (outside Slicer: the ``brainmesh`` CLI and the tests), where
  ``from vmtk import vtkvmtk`` gathers every kit (Common, ComputationalGeometry,
  DifferentialGeometry, IO, ITK, Misc, Segmentation) in one namespace;
- the SlicerVMTK extension (inside Slicer), where each kit is its own top-level module,
  ``vtkvmtkComputationalGeometryPython``, ``vtkvmtkMiscPython`` and so on.

Every stage that needs VMTK calls :func:`import_vtkvmtk` and never imports either layout
itself, so the vessel core runs unchanged in both places.

References
----------
Antiga L, Piccinelli M, Botti L, Ene-Iordache B, Remuzzi A, Steinman DA. An image-based
modeling framework for patient-specific computational hemodynamics. Med Biol Eng Comput
2008;46:1097-1112. doi:10.1007/s11517-008-0420-1
"""

import importlib
import importlib.util
import types
from functools import lru_cache

from BrainMeshLib.core.errors import InputError

#: the kits of the SlicerVMTK layout, in dependency order; the first two are required
SLICER_VMTK_KITS = (
    "vtkvmtkCommonPython",
    "vtkvmtkComputationalGeometryPython",
    "vtkvmtkDifferentialGeometryPython",
    "vtkvmtkMiscPython",
    "vtkvmtkSegmentationPython",
    "vtkvmtkIOPython",
    "vtkvmtkITKPython",
)
_REQUIRED_KITS = SLICER_VMTK_KITS[:2]

MISSING_MESSAGE = ("VMTK is not available: outside Slicer `pip install vmtk` (Python 3.12), "
                   "inside Slicer install the SlicerVMTK extension")
#: the one line the vessel stage stops with when VMTK is missing (the CLI's exit 2)
REFUSAL = ("the vessel stage needs VMTK's centerlines: inside 3D Slicer install the SlicerVMTK extension "
           "(Extensions Manager) and restart Slicer; outside Slicer `pip install vmtk`")


def _from_wheel():
    from vmtk import vtkvmtk  # the PyPI wheel: every kit in one module
    return vtkvmtk


def _findable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):   # ValueError: blocked in sys.modules
        return False


def _from_slicer_extension():
    missing = [name for name in _REQUIRED_KITS if not _findable(name)]
    if missing:
        raise ImportError(f"no module named {missing[0]!r}")
    import vtk  # noqa: F401  the kits' classes derive from VTK's; VTK's wrappers must be loaded first
    namespace = types.SimpleNamespace()
    found = []
    for name in SLICER_VMTK_KITS:
        try:
            module = importlib.import_module(name)
        except ImportError:
            if name in _REQUIRED_KITS:
                raise
            continue
        found.append(name)
        for attr in dir(module):
            if attr.startswith("vtkvmtk"):
                setattr(namespace, attr, getattr(module, attr))
    namespace.__name__ = "vtkvmtk (SlicerVMTK: " + ", ".join(found) + ")"
    return namespace


@lru_cache(maxsize=1)
def import_vtkvmtk():
    """The VMTK VTK classes as one namespace: ``import_vtkvmtk().vtkvmtkPolyDataCenterlines()``.

    Tries the ``vmtk`` wheel first, then the SlicerVMTK extension's per-kit modules.

    Returns
    -------
    module or types.SimpleNamespace
        An object whose attributes are the ``vtkvmtk*`` classes.

    Raises
    ------
    ImportError
        Neither layout is importable; the message says what to install.
    """
    errors = []
    for loader in (_from_wheel, _from_slicer_extension):
        try:
            return loader()
        except ImportError as error:
            errors.append(f"{loader.__name__}: {error}")
    raise ImportError(MISSING_MESSAGE + " (" + "; ".join(errors) + ")")


def vmtk_available() -> bool:
    """True when :func:`import_vtkvmtk` would succeed (for a friendly check before a long run)."""
    try:
        import_vtkvmtk()
    except ImportError:
        return False
    return True


def require_vmtk() -> None:
    """Stop before any vessel work when VMTK is missing, with one line naming SlicerVMTK.

    Raises
    ------
    BrainMeshLib.core.errors.InputError
        Neither the wheel nor SlicerVMTK's kits import.
    """
    if not vmtk_available():
        raise InputError(REFUSAL)
