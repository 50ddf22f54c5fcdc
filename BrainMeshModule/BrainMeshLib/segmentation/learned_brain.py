"""Learned brain extraction: deepbet's two networks run on the CPU through ONNX Runtime.

deepbet (Fisch et al., Comput. Biol. Med. 2024, 185:109568; MIT licence) ships two
TorchScript LinkNet3d models in its wheel: one finds the brain's bounding box on a
128³ copy of the head, the other segments the brain in that box resized to 256³. This
module reads their weights without PyTorch (a TorchScript file is a zip of a pickle and
raw storages), builds the same network as an ONNX graph (cached in the user's cache
folder) and repeats deepbet 1.0.2's ``BrainExtraction.run`` step by step: closest
canonical (RAS) orientation, nearest-exact resizing, quantile / z-score intensity
normalisation, largest component and hole filling. The mask (1 = brain with cerebellum
and brainstem, as deepbet's training masks define it) lands on the T1's own grid.

The weights come from ``pip install --no-deps deepbet`` (scripts/venv.sh): deepbet's
own dependencies would pull PyTorch and its CUDA libraries. Nothing is downloaded at
run time.
"""

import hashlib
import io
import os
import pickle
import zipfile
from functools import lru_cache
from pathlib import Path
from typing import Dict, Tuple

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core.errors import InputError
from BrainMeshLib.core.atomic import atomic_path

#: deepbet's model files inside its installed distribution (the wheel puts them at site-packages/data/)
BBOX_MODEL = "data/models/bbox_model.pt"
BRAIN_MODEL = "data/models/model.pt"
#: deepbet's defaults (bet.py): network grids, box margin per side, probability threshold
SMALL_SHAPE = (128, 128, 128)
SHAPE = (256, 256, 256)
BBOX_MARGIN = 0.1
THRESHOLD = 0.5
#: bumped when the graph built from the weights changes, so cached graphs are rebuilt
GRAPH_VERSION = "3"
OPSET = 17


class _Unavailable(RuntimeError):
    pass


# --- availability --------------------------------------------------------------------------

def _model_paths() -> Tuple[Path, Path]:
    """(bbox model, brain model) files of the installed deepbet distribution."""
    from importlib import metadata
    try:
        dist = metadata.distribution("deepbet")
    except metadata.PackageNotFoundError:
        raise _Unavailable("deepbet's weights are not installed (pip install --no-deps deepbet==1.0.2)") from None
    paths = tuple(Path(dist.locate_file(p)) for p in (BBOX_MODEL, BRAIN_MODEL))
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise _Unavailable(f"deepbet {dist.version} is installed but its model files are missing: {', '.join(missing)}")
    return paths


def learned_brain_reason() -> str:
    """Why learned brain extraction cannot run here ('' when it can)."""
    for module, package in (("onnxruntime", "onnxruntime"), ("onnx", "onnx")):
        try:
            __import__(module)
        except ImportError as e:
            return f"the {package} package is not importable ({e}); install it with pip install {package}"
    try:
        _model_paths()
    except _Unavailable as e:
        return str(e)
    return ""


def learned_brain_available() -> bool:
    """True when ONNX Runtime, onnx and deepbet's model files are all installed."""
    return learned_brain_reason() == ""


# --- TorchScript weights without torch ------------------------------------------------------

_STORAGE_DTYPES = {"FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
                   "LongStorage": np.int64, "IntStorage": np.int32}


class _Module:
    """Stand-in for a scripted module of the pickle: keeps its class name and attributes."""
    qualname = ""

    def __setstate__(self, state):
        self.state = state


def read_torchscript(path) -> Tuple[Dict[str, np.ndarray], Dict[str, str]]:
    """The tensors and module classes of a TorchScript archive.

    Returns ``({"down0.block1.double_conv.0.weight": array, ...}, {"down0.block1.double_conv.0":
    "__torch__.torch.nn.modules.conv.___torch_mangle_0.Conv3d", ...})``. A restricted
    unpickler: only scripted-module classes, tensor rebuilding, storage types and OrderedDict
    are resolved, so the file cannot run code. Raises ``ValueError`` for a file that is not
    such an archive or asks for anything else.
    """
    try:
        z = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path} is not a TorchScript archive: {e}") from None
    with z:
        names = z.namelist()
        root = names[0].split("/")[0] if names else ""
        if f"{root}/data.pkl" not in names:
            raise ValueError(f"{path} is not a TorchScript archive (no data.pkl)")
        storages: Dict[str, bytes] = {}

        def storage(key, dtype, numel):
            if key not in storages:
                storages[key] = z.read(f"{root}/data/{key}")
            return np.frombuffer(storages[key], dtype=dtype, count=numel)

        class Unpickler(pickle.Unpickler):
            def find_class(self, module, name):
                if module.startswith("__torch__"):
                    return type(name, (_Module,), {"qualname": f"{module}.{name}"})
                if module == "torch" and name in _STORAGE_DTYPES:
                    return _STORAGE_DTYPES[name]
                if module == "torch._utils" and name == "_rebuild_tensor_v2":
                    return _rebuild_tensor
                if module == "collections" and name == "OrderedDict":
                    import collections
                    return collections.OrderedDict
                raise pickle.UnpicklingError(f"refusing to load {module}.{name}")

            def persistent_load(self, pid):
                kind, dtype, key, _location, numel = pid
                if kind != "storage":
                    raise pickle.UnpicklingError(f"unknown persistent id {kind!r}")
                return storage(key, dtype, numel)

        try:
            top = Unpickler(io.BytesIO(z.read(f"{root}/data.pkl"))).load()
        except (pickle.UnpicklingError, ValueError, TypeError, KeyError, EOFError) as e:
            raise ValueError(f"{path}: not a TorchScript archive of plain modules ({e})") from None
    if not isinstance(top, _Module):
        raise ValueError(f"{path}: its pickle holds no scripted module")
    weights: Dict[str, np.ndarray] = {}
    classes: Dict[str, str] = {}

    def walk(m, prefix):
        for k, v in m.state.items():
            if isinstance(v, _Module):
                classes[prefix + k] = v.qualname
                walk(v, f"{prefix}{k}.")
            elif isinstance(v, np.ndarray):
                weights[prefix + k] = v
    walk(top, "")
    return weights, classes


def _rebuild_tensor(storage, offset, size, stride, *_):
    item = storage.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(storage[offset:], tuple(size), tuple(s * item for s in stride))
    return np.ascontiguousarray(view)


# --- the network as an ONNX graph -----------------------------------------------------------

def _linknet_layers():
    """deepbet's LinkNet3d as (weight name, kind, kernel, stride, pad, output pad, norm+relu) rows.

    Read from the TorchScript code of deepbet 1.0.2's models (both share it); the forward
    wiring is in :func:`_linknet_onnx`.
    """
    rows = {"init.0": ("conv", 7, 2, 3, 0, True)}
    for d in range(4):
        for b in (1, 2):
            first_stride = 2 if (d > 0 and b == 1) else 1
            rows[f"down{d}.block{b}.double_conv.0"] = ("conv", 3, first_stride, 1, 0, True)
            rows[f"down{d}.block{b}.double_conv.3"] = ("conv", 3, 1, 1, 0, False)   # norm, relu after the sum
        if d > 0:
            rows[f"down{d}.block1.downsample.0"] = ("conv", 1, 2, 0, 0, False)
    for u in range(4):
        s = 1 if u == 3 else 2
        rows[f"up{u}.conv1.0"] = ("conv", 1, 1, 0, 0, True)
        rows[f"up{u}.tp_conv.0"] = ("convT", 3, s, 1, s - 1, True)
        rows[f"up{u}.conv2.0"] = ("conv", 1, 1, 0, 0, True)
    rows["tp_conv1.0"] = ("convT", 3, 2, 1, 1, True)
    rows["conv.0"] = ("conv", 3, 1, 1, 0, True)
    rows["tp_conv2"] = ("convT", 2, 2, 0, 0, False)
    return rows


def _linknet_onnx(weights: Dict[str, np.ndarray]) -> bytes:
    """Serialized ONNX model of deepbet's LinkNet3d with *weights*; input ``x`` (1, 1, D, H, W),
    output ``p`` (1, 1, D, H, W) the brain class's softmax probability.

    A two-class softmax's second channel is sigmoid(z1 - z0), and the last transposed
    convolution is linear, so it is folded into one output channel (weights w1 - w0, bias
    b1 - b0) followed by a sigmoid: the same probability without a softmax across channels,
    which ONNX Runtime computes by transposing the whole 256³ volume.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rows = _linknet_layers()
    expected = {f"{k}.weight" for k in rows} | {"tp_conv1.0.bias", "conv.0.bias", "tp_conv2.bias"}
    if set(weights) != expected:
        raise ValueError("the model file's tensors are not deepbet 1.0.2's LinkNet3d: "
                         f"unexpected {sorted(set(weights) - expected)[:3]}, missing {sorted(expected - set(weights))[:3]}")
    w, b = weights["tp_conv2.weight"].astype(np.float64), weights["tp_conv2.bias"].astype(np.float64)
    if w.ndim != 5 or w.shape[1] != 2 or b.shape != (2,):
        raise ValueError(f"the model's last layer is not a two-class transposed convolution: {w.shape}")
    weights = dict(weights)
    weights["tp_conv2.weight"] = (w[:, 1:2] - w[:, 0:1]).astype(np.float32)
    weights["tp_conv2.bias"] = (b[1:2] - b[0:1]).astype(np.float32)
    nodes, inits = [], []
    names = iter(range(1 << 30))

    def fresh(stem):
        return f"{stem}_{next(names)}"

    def init(name, array):
        inits.append(numpy_helper.from_array(np.ascontiguousarray(array, dtype=np.float32), name))
        return name

    eps = "eps"
    inits.append(numpy_helper.from_array(np.array(1e-5, np.float32), eps))

    def norm(x):
        """Instance normalisation (no affine) with its mean and variance summed in float64:
        ONNX Runtime's InstanceNormalization sums in float32 over up to 2 M voxels and
        drifts from PyTorch's cascade sums enough to move mask voxels."""
        t = fresh("norm")
        nodes.extend([
            helper.make_node("Cast", [x], [f"{t}_x64"], to=TensorProto.DOUBLE),
            helper.make_node("ReduceMean", [f"{t}_x64"], [f"{t}_m64"], axes=[2, 3, 4], keepdims=1),
            helper.make_node("Cast", [f"{t}_m64"], [f"{t}_m"], to=TensorProto.FLOAT),
            helper.make_node("Sub", [x, f"{t}_m"], [f"{t}_c"]),
            helper.make_node("Mul", [f"{t}_c", f"{t}_c"], [f"{t}_c2"]),
            helper.make_node("Cast", [f"{t}_c2"], [f"{t}_c2_64"], to=TensorProto.DOUBLE),
            helper.make_node("ReduceMean", [f"{t}_c2_64"], [f"{t}_v64"], axes=[2, 3, 4], keepdims=1),
            helper.make_node("Cast", [f"{t}_v64"], [f"{t}_v"], to=TensorProto.FLOAT),
            helper.make_node("Add", [f"{t}_v", eps], [f"{t}_ve"]),
            helper.make_node("Sqrt", [f"{t}_ve"], [f"{t}_sd"]),
            helper.make_node("Div", [f"{t}_c", f"{t}_sd"], [t]),
        ])
        return t

    def relu(x):
        y = fresh("relu")
        nodes.append(helper.make_node("Relu", [x], [y]))
        return y

    def add(a, b):
        y = fresh("add")
        nodes.append(helper.make_node("Add", [a, b], [y]))
        return y

    def layer(name, x):
        kind, k, s, p, op, then_relu = rows[name]
        w = weights[f"{name}.weight"]
        if w.shape[2:] != (k, k, k):
            raise ValueError(f"{name}: kernel {w.shape[2:]} is not {k}³")
        inputs = [x, init(f"{name}.weight", w)]
        if f"{name}.bias" in weights:
            inputs.append(init(f"{name}.bias", weights[f"{name}.bias"]))
        y = fresh(kind)
        attrs = dict(kernel_shape=[k] * 3, strides=[s] * 3, pads=[p] * 6)
        if kind == "conv":
            nodes.append(helper.make_node("Conv", inputs, [y], **attrs))
        else:   # torch's ConvTranspose3d weight is (in, out, k, k, k), as ONNX's
            nodes.append(helper.make_node("ConvTranspose", inputs, [y], output_padding=[op] * 3, **attrs))
        if name == "tp_conv2":
            return y
        y = norm(y)
        return relu(y) if then_relu else y

    def block(prefix, x):
        y = layer(f"{prefix}.double_conv.3", layer(f"{prefix}.double_conv.0", x))
        skip = layer(f"{prefix}.downsample.0", x) if f"{prefix}.downsample.0" in rows else x
        return relu(add(y, skip))

    def up(prefix, x):
        return layer(f"{prefix}.conv2.0", layer(f"{prefix}.tp_conv.0", layer(f"{prefix}.conv1.0", x)))

    x0 = layer("init.0", "x")
    e0 = fresh("pool")
    nodes.append(helper.make_node("MaxPool", [x0], [e0], kernel_shape=[3] * 3, strides=[2] * 3, pads=[1] * 6))
    enc = [e0]
    for d in range(4):
        enc.append(block(f"down{d}.block2", block(f"down{d}.block1", enc[-1])))
    y = enc[4]
    for u, skip in zip(range(4), (enc[3], enc[2], enc[1], enc[0])):
        y = add(up(f"up{u}", y), skip)
    y = layer("tp_conv2", layer("conv.0", layer("tp_conv1.0", y)))
    nodes.append(helper.make_node("Sigmoid", [y], ["p"]))
    graph = helper.make_graph(
        nodes, "deepbet_linknet3d",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, None, None, None])],
        [helper.make_tensor_value_info("p", TensorProto.FLOAT, [1, 1, None, None, None])],
        initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="brainmesh")
    model.ir_version = 8   # the IR of opset 17, which every ONNX Runtime since 1.11 reads
    onnx.checker.check_model(model)
    return model.SerializeToString()


def cache_dir() -> Path:
    """The user's cache folder for the built graphs ($BRAINMESH_CACHE, else $XDG_CACHE_HOME/brainmesh)."""
    if os.environ.get("BRAINMESH_CACHE"):
        return Path(os.environ["BRAINMESH_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "brainmesh"


def _graph_bytes(model_path: Path, rebuild: bool = False) -> bytes:
    """The ONNX graph of one deepbet model: from the cache, else built from its weights and cached."""
    digest = hashlib.sha256(model_path.read_bytes()).hexdigest()[:16]
    cached = cache_dir() / f"deepbet-{model_path.stem}-{digest}-g{GRAPH_VERSION}.onnx"
    if cached.is_file() and not rebuild:
        return cached.read_bytes()
    data = _linknet_onnx(read_torchscript(model_path)[0])
    try:
        with atomic_path(cached) as tmp:
            tmp.write_bytes(data)
    except OSError:
        pass   # a read-only home still runs, building the graph each time
    return data


@lru_cache(maxsize=None)
def _sessions():
    """(bbox, brain) ONNX Runtime sessions on the CPU; built once per process."""
    try:
        import onnxruntime as ort
        paths = _model_paths()
    except (ImportError, _Unavailable) as e:
        raise InputError(f"learned brain extraction is not available: {learned_brain_reason() or e}") from None
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    sessions = []
    for path in paths:
        try:
            data = _graph_bytes(path)
            try:
                sessions.append(ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"]))
            except Exception:   # a damaged cache file: build the graph again from the weights
                data = _graph_bytes(path, rebuild=True)
                sessions.append(ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"]))
        except ValueError as e:
            raise InputError(f"learned brain extraction cannot use {path}: {e}") from None
    return tuple(sessions)


# --- deepbet's pre- and post-processing -----------------------------------------------------

def nearest_exact(x: np.ndarray, shape) -> np.ndarray:
    """torch.nn.functional.interpolate(mode='nearest-exact') of a 3-D array to *shape*.

    Source index floor((i + 0.5) · in/out), clamped, with torch's roundings: the scale in
    float32, the product in float64 rounded to float32 before the floor (ATen UpSample.h).
    """
    idx = []
    for n, o in zip(x.shape, shape):
        scale = np.float64(np.float32(n) / np.float32(o))
        src = np.floor(((np.arange(o) + 0.5) * scale).astype(np.float32)).astype(np.int64)
        idx.append(np.minimum(src, n - 1))
    return x[np.ix_(*idx)]


def torch_quantile(x: np.ndarray, q: float) -> np.float32:
    """torch.quantile (linear) of a float32 array as torch computes it: rank q·(n - 1) in
    float32, truncated and ceiled, then torch's lerp."""
    flat = x.ravel()
    rank = np.float32(q) * np.float32(flat.size - 1)
    lo, hi = int(rank), int(np.ceil(rank))
    part = np.partition(flat, [lo, hi]) if hi != lo else np.partition(flat, lo)
    a, b, w = np.float32(part[lo]), np.float32(part[hi]), np.float32(rank - np.float32(lo))
    return a + w * (b - a) if w < 0.5 else b - (b - a) * (np.float32(1) - w)


def _normalize(x: np.ndarray, low, high) -> np.ndarray:
    """deepbet's utils.normalize: window [low, high] to [0, 1], z-score (unbiased std), ImageNet grey."""
    x = np.clip((x - low) / (high - low), 0.0, 1.0)
    x = (x - x.mean(dtype=np.float64)) / x.std(ddof=1, dtype=np.float64)
    return (0.226 * x + 0.449).astype(np.float32)


def _largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 26-connected component (cc3d's default, as deepbet uses it)."""
    from scipy import ndimage
    labels, n = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
    if n == 0:
        return np.zeros(mask.shape, bool)
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == sizes.argmax()


def _bbox_with_margin(mask_small: np.ndarray, shape, margin=BBOX_MARGIN):
    """deepbet's get_bbox_with_margin in float32 as torch computes it: slices of *shape*."""
    rs = [np.nonzero(mask_small.mean(axis=dims) > 0.02)[0] for dims in ((1, 2), (0, 2), (0, 1))]
    if any(r.size == 0 for r in rs):
        raise InputError("learned brain extraction found no head in the image (too little foreground for the "
                         "brain's bounding box); is it a T1-weighted head MRI?")
    f32 = np.float32
    center = np.array([(r.max() + 1 + r.min()) / 2 for r in rs], f32)
    size = np.array([(r.max() + 1) - r.min() for r in rs], f32)
    scale = np.array(shape, f32) / np.array(mask_small.shape, f32)
    center, size = scale * center, scale * size
    size = (f32(1) + f32(2) * f32(margin)) * size
    center, size = np.round(center), np.round(size)
    return tuple(slice(max(0, int(c - s / f32(2))), min(n, int(c + s / f32(2))))
                 for c, s, n in zip(center, size, shape))


def deepbet_mask_canonical(x: np.ndarray, progress=None) -> np.ndarray:
    """deepbet's run_model, threshold and postprocess on a RAS-canonical array: bool mask."""
    report = progress or (lambda f, m="": None)
    bbox_sess, brain_sess = _sessions()
    x = np.nan_to_num(x.astype(np.float32, copy=False))
    x_small = nearest_exact(x, SMALL_SHAPE)
    low, high = torch_quantile(x_small, 0.005), torch_quantile(x_small, 0.995)
    if not high > low:
        raise InputError("learned brain extraction needs an image with contrast: its 0.5 and 99.5 percentiles are equal")
    report(0.2, "locating the brain (128³ network)")
    p_small = bbox_sess.run(["p"], {"x": _normalize(x_small, low, high)[None, None]})[0][0, 0]
    mask_small = _largest_component(p_small > 0.5)
    box = _bbox_with_margin(mask_small.astype(np.float32), x.shape)
    report(0.4, "segmenting the brain (256³ network)")
    crop = nearest_exact(x[box], SHAPE)
    p = brain_sess.run(["p"], {"x": _normalize(crop, low, high)[None, None]})[0][0, 0]
    report(0.85, "largest component, holes filled")
    inside = nearest_exact(p, x[box].shape) > THRESHOLD
    from scipy import ndimage
    if not inside.any():
        raise InputError("learned brain extraction found no brain in the image; is it a T1-weighted head MRI?")
    inside = ndimage.binary_fill_holes(_largest_component(inside))
    mask = np.zeros(x.shape, bool)
    mask[box] = inside
    return mask


def _ras_affine(image: sitk.Image) -> np.ndarray:
    """The nibabel-style voxel (i, j, k) to RAS mm affine of a SimpleITK (LPS) image."""
    d = np.array(image.GetDirection(), float).reshape(3, 3) * np.array(image.GetSpacing(), float)
    a = np.eye(4)
    a[:3, :3] = d
    a[:3, 3] = image.GetOrigin()
    return np.diag([-1.0, -1.0, 1.0, 1.0]) @ a


def learned_brain_mask(t1: sitk.Image, *, progress=None) -> sitk.Image:
    """Brain mask (uint8, 1 = brain, cerebellum and brainstem) of a T1 by deepbet's networks.

    Parameters
    ----------
    t1 : sitk.Image
        T1-weighted head MRI, 3-D scalar, any spacing (mm) and direction; with neck or not.
    progress : callable, optional
        ``progress(fraction, message)`` (a :class:`~BrainMeshLib.core.progress.Progress`).

    Returns
    -------
    sitk.Image
        uint8 mask on *t1*'s grid (same size, spacing, origin, direction).

    Raises
    ------
    InputError
        The image is not 3-D scalar, has no contrast or no head, or the runtime or weights
        are not installed.

    Notes
    -----
    deepbet 1.0.2 (Fisch et al. 2024): the image is turned to the closest RAS orientation
    (axes permuted and flipped only, never resampled), resized nearest-exact to 128³ for
    the bounding-box network and its box (10 % margin per side) to 256³ for the brain
    network, intensities windowed at the 0.5/99.5 % quantiles and z-scored.
    """
    import nibabel as nib
    report = progress or (lambda f, m="": None)
    if t1.GetDimension() != 3 or t1.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(f"learned brain extraction needs a 3-D scalar T1 image, got {t1.GetDimension()}-D "
                         f"with {t1.GetNumberOfComponentsPerPixel()} component(s) per voxel")
    if min(t1.GetSize()) < 8:
        raise InputError(f"learned brain extraction needs a head volume, got a {t1.GetSize()} voxel image")
    reason = learned_brain_reason()
    if reason:
        raise InputError(f"learned brain extraction is not available: {reason}")
    report(0.0, "learned brain extraction (deepbet)")
    _sessions()
    report(0.1, "networks ready")
    arr = sitk.GetArrayViewFromImage(t1).transpose(2, 1, 0)   # to nibabel's (i, j, k)
    ornt = nib.orientations.io_orientation(_ras_affine(t1))
    canonical = nib.orientations.apply_orientation(np.asarray(arr, np.float32), ornt)
    mask = deepbet_mask_canonical(np.ascontiguousarray(canonical), progress=report)
    back = nib.orientations.ornt_transform(np.array([[0, 1], [1, 1], [2, 1]]), ornt)
    mask = nib.orientations.apply_orientation(mask, back)
    out = sitk.GetImageFromArray(np.ascontiguousarray(mask.transpose(2, 1, 0)).astype(np.uint8))
    out.CopyInformation(t1)
    report(1.0, f"brain mask: {mask.sum() * np.prod(t1.GetSpacing()) / 1000:.0f} mL")
    return out
