"""Reading and validating input volumes, writing output volumes atomically.

Every command and the Slicer logic read their images through :func:`read_image`, so the
same bad input gives the same one-line :class:`~BrainMeshLib.core.errors.InputError` everywhere.
Readable: whatever SimpleITK reads (NIfTI, NRRD, MHA/MHD, ...), a DICOM series folder (with
its true geometry: :mod:`.dicom`), and FreeSurfer's .mgz/.mgh (through nibabel, which
SimpleITK does not read).
"""

import gzip
import os
import re
import struct
from pathlib import Path
from typing import Optional, Union

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core.atomic import atomic_path
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.dicom import read_dicom_series
from BrainMeshLib.io.headgate import check_grid

PathLike = Union[str, os.PathLike]

#: default largest volume accepted (voxels); 512^3 is 134 M. Override with BRAINMESH_MAX_VOXELS.
DEFAULT_MAX_VOXELS = 400_000_000


def max_voxels_default() -> int:
    env = os.environ.get("BRAINMESH_MAX_VOXELS")
    return int(env) if env else DEFAULT_MAX_VOXELS


#: suffixes read through nibabel: FreeSurfer's volume format
NIBABEL_SUFFIXES = (".mgz", ".mgh")


def read_nibabel(path: PathLike, what: str = "image") -> sitk.Image:
    """A volume nibabel reads (.mgz/.mgh) as a SimpleITK image in LPS, values as stored.

    nibabel's affine maps voxel (i, j, k) to RAS mm; LPS = diag(-1, -1, 1) RAS.
    """
    import nibabel as nib
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what}: {p}: no such file")
    try:
        img = nib.load(str(p))
        data = np.asanyarray(img.dataobj)
    except Exception as exc:  # nibabel raises several types for unreadable files
        raise InputError(f"{what}: {p}: not a volume nibabel can read ({type(exc).__name__})") from None
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise InputError(f"{what}: {p}: {data.ndim}D data; a 3D volume is needed")
    affine = np.diag([-1.0, -1.0, 1.0, 1.0]) @ img.affine
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    if not np.all(np.isfinite(affine)) or np.any(spacing <= 0):
        raise InputError(f"{what}: {p}: degenerate voxel-to-world matrix")
    data = data.astype(data.dtype.newbyteorder("="), copy=False)  # MGH files are big-endian
    if data.dtype == np.float64:
        data = data.astype(np.float32)
    out = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(data, (2, 1, 0))))
    out.SetSpacing(tuple(float(s) for s in spacing))
    out.SetOrigin(tuple(float(o) for o in affine[:3, 3]))
    out.SetDirection(tuple(float(d) for d in (affine[:3, :3] / spacing).ravel()))
    return out


def _spacing_in_header(p: Path) -> Optional[list]:
    """Voxel spacings as written in the file header, before ITK "repairs" them.

    ITK silently turns a zero spacing into 1 and a negative one into its absolute value
    (flipping the direction); both mean a broken header, which we refuse. Returns None
    when the format is not one we parse (ITK's own checks then apply).
    """
    name = p.name.lower()
    try:
        if name.endswith((".nii", ".nii.gz", ".hdr")):
            opener = gzip.open if name.endswith(".gz") else open
            with opener(p, "rb") as f:
                head = f.read(348)
            if len(head) < 348:
                return None
            for endian in ("<", ">"):
                if struct.unpack(endian + "i", head[:4])[0] == 348:
                    ndim = struct.unpack(endian + "h", head[40:42])[0]
                    pixdim = struct.unpack(endian + "8f", head[76:108])
                    return list(pixdim[1:1 + min(max(ndim, 1), 3)])
            return None
        if name.endswith((".nrrd", ".nhdr")):
            with open(p, "rb") as f:
                lines = []
                for raw in f:
                    line = raw.decode("latin-1").strip()
                    if not line:
                        break
                    lines.append(line)
                    if len(lines) > 200:
                        break
            for line in lines:
                if line.startswith("spacings:"):
                    return [float(v) for v in line.split(":", 1)[1].split() if v.lower() != "nan"]
                if line.startswith("space directions:"):
                    vecs = re.findall(r"\(([^)]*)\)", line)
                    return [float(sum(float(c) ** 2 for c in v.split(",")) ** 0.5) for v in vecs]
            return None
        if name.endswith((".mha", ".mhd")):
            with open(p, "rb") as f:
                for _ in range(100):
                    raw = f.readline()
                    if not raw:
                        break
                    line = raw.decode("latin-1", "replace").strip()
                    key = line.split("=", 1)[0].strip()
                    if key == "ElementSpacing":
                        return [float(v) for v in line.split("=", 1)[1].split()]
                    if key == "ElementDataFile":
                        break
            return None
    except (OSError, ValueError, struct.error, EOFError):
        return None
    return None


def _nonfinite_in_nifti(p: Path) -> int:
    """Count NaN/inf voxels of a float NIfTI file as stored (ITK's reader turns NaN into 0)."""
    if not p.name.lower().endswith((".nii", ".nii.gz")):
        return 0
    try:
        import nibabel as nib
        img = nib.load(str(p))
        if img.header.get_data_dtype().kind != "f":
            return 0
        data = np.asanyarray(img.dataobj)
    except Exception:  # unreadable here: ITK's reader reports it
        return 0
    return int(data.size - np.count_nonzero(np.isfinite(data)))


def read_image(path: PathLike, what: str = "image", *, scalar: bool = True,
               max_voxels: Optional[int] = None, allow_constant: bool = False,
               pixel_type: Optional[int] = sitk.sitkFloat32) -> sitk.Image:
    """Read a 3D volume from *path* and validate it; raise InputError with one clear line.

    Parameters
    ----------
    path : file (NIfTI, NRRD, MHA, ...) or a folder holding a DICOM series.
    what : the role of the image in messages ("T1", "MRA", "--labels").
    scalar : require one component per voxel.
    max_voxels : refuse larger volumes (default :data:`DEFAULT_MAX_VOXELS`).
    allow_constant : accept an image with a single value (a blank label map, say).
    pixel_type : cast to this SimpleITK pixel type (None keeps the file's type).

    Returns
    -------
    sitk.Image, 3D, physical geometry (origin, spacing in mm, direction) of the file.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what}: {p}: no such file or folder")
    if p.is_file():
        spacing = _spacing_in_header(p)
        if spacing is not None and not all(s > 0 for s in spacing):
            raise InputError(f"{what}: {p}: voxel spacing {tuple(spacing)} mm in the header; "
                             "every spacing must be positive")
        n_bad = _nonfinite_in_nifti(p)
        if n_bad:
            raise InputError(f"{what}: {p}: {n_bad} voxels are NaN or infinite")
    warnings = sitk.ProcessObject.GetGlobalWarningDisplay()
    sitk.ProcessObject.SetGlobalWarningDisplay(False)
    try:
        if p.is_dir():
            image = read_dicom_series(p)
        elif p.name.lower().endswith(NIBABEL_SUFFIXES):
            image = read_nibabel(p, what)
        else:
            image = sitk.ReadImage(str(p))
    except InputError:
        raise
    except RuntimeError as exc:
        if "spacing" in str(exc).lower():
            raise InputError(f"{what}: {p}: invalid voxel spacing in the header "
                             "(zero or negative); every spacing must be positive") from None
        first = str(exc).strip().splitlines()
        detail = next((line for line in first if "Could not create IO" in line or "Unable" in line), "")
        detail = detail.replace("sitk::ERROR:", "").strip()
        raise InputError(f"{what}: {p}: not an image SimpleITK can read"
                         + (f" ({detail})" if detail else "")) from None
    finally:
        sitk.ProcessObject.SetGlobalWarningDisplay(warnings)
    image = validate_image(image, what=f"{what}: {p}", scalar=scalar, max_voxels=max_voxels,
                           allow_constant=allow_constant, pixel_type=pixel_type)
    check_grid(image, f"{what}: {p}")
    return image


def validate_image(image: sitk.Image, what: str = "image", *, scalar: bool = True,
                   max_voxels: Optional[int] = None, allow_constant: bool = False,
                   pixel_type: Optional[int] = sitk.sitkFloat32) -> sitk.Image:
    """Check an in-memory image the way :func:`read_image` checks a file; return it (cast)."""
    dim = image.GetDimension()
    if dim == 4:
        size = image.GetSize()
        if size[3] != 1:
            raise InputError(f"{what}: 4D image with {size[3]} volumes; give one 3D volume")
        image = image[:, :, :, 0]
        dim = 3
    if dim != 3:
        raise InputError(f"{what}: {dim}D image; a 3D volume is needed")
    if min(image.GetSize()) < 2:
        raise InputError(f"{what}: image of size {image.GetSize()} is a single slice; a 3D volume is needed")
    n_comp = image.GetNumberOfComponentsPerPixel()
    if scalar and n_comp != 1:
        raise InputError(f"{what}: {n_comp} components per voxel (color or vector image); a scalar volume is needed")
    spacing = image.GetSpacing()
    if not all(np.isfinite(s) and s > 0 for s in spacing):
        raise InputError(f"{what}: spacing {tuple(spacing)} mm; every spacing must be positive")
    direction = np.array(image.GetDirection()).reshape(3, 3)
    if not np.all(np.isfinite(direction)) or abs(abs(np.linalg.det(direction)) - 1) > 1e-3:
        raise InputError(f"{what}: direction matrix is not a rotation")
    limit = max_voxels if max_voxels is not None else max_voxels_default()
    n_vox = int(np.prod(image.GetSize()))
    if n_vox > limit:
        raise InputError(f"{what}: {n_vox} voxels exceeds the limit of {limit} "
                         "(set BRAINMESH_MAX_VOXELS or --max-voxels to raise it)")
    if pixel_type is not None and scalar and image.GetPixelID() != pixel_type:
        image = sitk.Cast(image, pixel_type)
    arr = sitk.GetArrayViewFromImage(image)
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)):
            n_bad = int(np.count_nonzero(~np.isfinite(arr)))
            raise InputError(f"{what}: {n_bad} voxels are NaN or infinite")
    if not allow_constant:
        lo, hi = (arr.min(), arr.max())
        if lo == hi:
            raise InputError(f"{what}: every voxel has the value {lo}; the image carries no contrast")
    return image


def write_image(image: sitk.Image, path: PathLike, compress: bool = True) -> Path:
    """Write *image* atomically (temporary name, then rename); return the final path."""
    with atomic_path(path) as tmp:
        sitk.WriteImage(image, str(tmp), compress)
    return Path(path)
