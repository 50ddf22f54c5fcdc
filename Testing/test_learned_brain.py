"""Learned brain extraction (deepbet's networks through ONNX Runtime) against truth masks,
an independent NumPy forward pass of the TorchScript layers, and its failure modes."""

import io
import re
import zipfile

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage

from conftest import real_data

from BrainMeshLib.segmentation import learned_brain as lb
from BrainMeshLib.core.errors import InputError


@pytest.fixture(scope="module")
def runtime():
    """Fails (not skips) without the runtime: scripts/venv.sh installs it, so its absence is a set-up bug."""
    reason = lb.learned_brain_reason()
    if reason:
        pytest.fail(f"learned brain extraction unavailable: {reason}")


def dice(a, b) -> float:
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    return 2.0 * (a & b).sum() / (a.sum() + b.sum())


def on_grid(image: sitk.Image, grid: sitk.Image) -> np.ndarray:
    """*image* resampled (nearest) onto *grid* through physical space, as an array."""
    return sitk.GetArrayFromImage(sitk.Resample(image, grid, sitk.Transform(), sitk.sitkNearestNeighbor, 0))


def volume_ml(mask: sitk.Image) -> float:
    return float(sitk.GetArrayViewFromImage(mask).astype(bool).sum() * np.prod(mask.GetSpacing()) / 1000.0)


def below_front(mask: sitk.Image):
    """(mm, mL) of the mask below the lowest point of its anterior third: the posterior fossa
    (cerebellum, brainstem) hangs there; a cerebrum-only mask has next to nothing below it."""
    ijk = np.argwhere(sitk.GetArrayViewFromImage(mask) > 0)[:, ::-1].astype(float)
    d = np.array(mask.GetDirection()).reshape(3, 3) * np.array(mask.GetSpacing())
    lps = ijk @ d.T + np.array(mask.GetOrigin())
    ant, sup = -lps[:, 1], lps[:, 2]
    front = ant > ant.min() + 2.0 * (ant.max() - ant.min()) / 3.0
    floor = sup[front].min()
    return floor - sup.min(), (sup < floor).sum() * np.prod(mask.GetSpacing()) / 1000.0


#: voxels in deepbet 1.0.2's own masks (PyTorch 2.14.1 on the CPU, threshold 0.5, no dilation)
#: of the shared heads: the truth for "the same network, the same steps"
DEEPBET_TORCH_VOXELS = {"seg3d": 1918267, "chris": 2267969, "spm": 244875}


def assert_as_deepbet(mask: sitk.Image, head: str):
    n = int(sitk.GetArrayViewFromImage(mask).astype(bool).sum())
    want = DEEPBET_TORCH_VOXELS[head]
    assert abs(n - want) <= 1e-4 * want, f"{n} mask voxels, deepbet's own mask of this head has {want}"


# --- the graph against an independent forward pass ------------------------------------------

def _conv(x, w, b, stride, pad):
    """PyTorch's Conv3d (cross-correlation, zero padding) of x (C, D, H, W)."""
    k = w.shape[2]
    xp = np.pad(x, [(0, 0)] + [(pad, pad)] * 3)
    win = np.lib.stride_tricks.sliding_window_view(xp, (k, k, k), axis=(1, 2, 3))[:, ::stride, ::stride, ::stride]
    y = np.tensordot(win, w, axes=([0, 4, 5, 6], [1, 2, 3, 4])).transpose(3, 0, 1, 2)
    return y if b is None else y + b[:, None, None, None]


def _conv_transpose(x, w, b, stride, pad, out_pad):
    """PyTorch's ConvTranspose3d by its definition: every input voxel scatters w[c, o] at stride·i."""
    k, n = w.shape[2], np.array(x.shape[1:])
    full = np.zeros((w.shape[1], *((n - 1) * stride + k + out_pad)))
    for a in range(k):
        for bb in range(k):
            for c in range(k):
                full[:, a:a + (n[0] - 1) * stride + 1:stride, bb:bb + (n[1] - 1) * stride + 1:stride,
                     c:c + (n[2] - 1) * stride + 1:stride] += np.tensordot(w[:, :, a, bb, c], x, axes=([0], [0]))
    size = (n - 1) * stride - 2 * pad + k + out_pad
    y = full[:, pad:pad + size[0], pad:pad + size[1], pad:pad + size[2]]
    return y if b is None else y + b[:, None, None, None]


def _norm(x):
    m, v = x.mean(axis=(1, 2, 3), keepdims=True), x.var(axis=(1, 2, 3), keepdims=True)
    return (x - m) / np.sqrt(v + 1e-5)


def _relu(x):
    return np.maximum(x, 0)


def _maxpool(x):
    xp = np.pad(x, [(0, 0)] + [(1, 1)] * 3, constant_values=-np.inf)
    return np.lib.stride_tricks.sliding_window_view(xp, (3, 3, 3), axis=(1, 2, 3))[:, ::2, ::2, ::2].max(axis=(4, 5, 6))


def _reference_forward(path, x):
    """deepbet's LinkNet3d forward as its TorchScript code (code/__torch__.py) writes it, with every
    convolution's stride, padding and output padding read from the archive's own code."""
    weights, classes = lb.read_torchscript(path)
    with zipfile.ZipFile(path) as z:
        root = z.namelist()[0].split("/")[0]
        code = {n: z.read(n).decode() for n in z.namelist() if n.startswith(f"{root}/code/") and n.endswith(".py")}

    def args(module):
        qual = classes[module].split(".")
        text = code[f"{root}/code/{'/'.join(qual[:-1])}.py"]
        body = text[text.index(f"class {qual[-1]}("):]
        m = re.search(r"_convolution\(\w+, weight, \w+, \[(\d), \d, \d\], \[(\d), \d, \d\], \[1, 1, 1\], "
                      r"(True|False), \[(\d), \d, \d\]", body)
        return int(m[1]), int(m[2]), m[3] == "True", int(m[4])

    def conv(module, x):
        stride, pad, transposed, out_pad = args(module)
        w = weights[f"{module}.weight"].astype(np.float64)
        b = weights.get(f"{module}.bias")
        return _conv_transpose(x, w, b, stride, pad, out_pad) if transposed else _conv(x, w, b, stride, pad)

    def block(p, x):
        y = _norm(conv(f"{p}.double_conv.3", _relu(_norm(conv(f"{p}.double_conv.0", x)))))
        skip = _norm(conv(f"{p}.downsample.0", x)) if f"{p}.downsample.0.weight" in weights else x
        return _relu(y + skip)

    def down(p, x):
        return block(f"{p}.block2", block(f"{p}.block1", x))

    def cnr(module, x):
        return _relu(_norm(conv(module, x)))

    def up(p, x):
        return cnr(f"{p}.conv2.0", cnr(f"{p}.tp_conv.0", cnr(f"{p}.conv1.0", x)))

    x0 = _maxpool(cnr("init.0", x))
    x1 = down("down0", x0)
    x3 = down("down1", x1)
    x4 = down("down2", x3)
    y = up("up0", down("down3", x4)) + x4
    y = up("up1", y) + x3
    y = up("up2", y) + x1
    y = up("up3", y) + x0
    z = conv("tp_conv2", cnr("conv.0", cnr("tp_conv1.0", y)))
    e = np.exp(z - z.max(axis=0))
    return e / e.sum(axis=0)


@pytest.mark.parametrize("which", [0, 1], ids=["bbox_model", "model"])
def test_onnx_graph_computes_what_the_torchscript_layers_define(runtime, which):
    """The ONNX graph is built from a hand-written layer table; an independent NumPy forward pass
    (PyTorch's definitions of each layer, strides and paddings read from the archive's code)
    must give the same probabilities, else the masks would be the wrong network's."""
    path = lb._model_paths()[which]
    rng = np.random.default_rng(0)
    x = ndimage.gaussian_filter(rng.normal(size=(64, 64, 64)), 3).astype(np.float32)
    x = 0.449 + 0.226 * (x - x.mean()) / x.std()
    ours = lb._sessions()[which].run(["p"], {"x": x[None, None]})[0][0, 0]
    ref = _reference_forward(path, x[None].astype(np.float64))[1]
    assert ours.shape == ref.shape == (64, 64, 64)
    assert np.abs(ours - ref).max() < 1e-4


def test_torchscript_reader_refuses_code():
    """The weights are read by unpickling: a pickle that names anything but module classes,
    tensors and storages (here os.system) must be refused, not run."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("m/data.pkl", b"cos\nsystem\n(S'echo owned'\ntR.")
    with pytest.raises(ValueError, match="refusing to load os.system"):
        lb.read_torchscript(io.BytesIO(buf.getvalue()))


def test_nearest_exact_resizing_follows_torch_rule():
    """deepbet resizes with torch's 'nearest-exact' (source floor((i + 0.5) · in/out)); another
    rounding would shift the crop the network sees by a voxel."""
    x = np.arange(5)[:, None, None] * np.ones((1, 1, 1))
    assert lb.nearest_exact(x, (3, 1, 1))[:, 0, 0].tolist() == [0, 2, 4]
    y = np.arange(3)[:, None, None] * np.ones((1, 1, 1))
    assert lb.nearest_exact(y, (5, 1, 1))[:, 0, 0].tolist() == [0, 0, 1, 2, 2]


def test_graphs_are_cached_outside_the_repo_and_a_damaged_cache_is_rebuilt(runtime, tmp_path, monkeypatch):
    """The ONNX graphs are built once into the user's cache folder (never the repository); a
    truncated cache file (a full disk, a killed run) must be rebuilt, not break every later run."""
    monkeypatch.setenv("BRAINMESH_CACHE", str(tmp_path))
    lb._sessions.cache_clear()
    try:
        lb._sessions()
        cached = sorted(tmp_path.glob("deepbet-*.onnx"))
        assert len(cached) == 2 and all(p.stat().st_size > 8_000_000 for p in cached)
        for p in cached:
            p.write_bytes(p.read_bytes()[:1000])
        lb._sessions.cache_clear()
        bbox, _ = lb._sessions()
        assert all(p.stat().st_size > 8_000_000 for p in cached)
        assert bbox.run(["p"], {"x": np.zeros((1, 1, 32, 32, 32), np.float32)})[0].shape == (1, 1, 32, 32, 32)
    finally:
        lb._sessions.cache_clear()


# --- availability and bad input -------------------------------------------------------------

def test_availability_reports_a_missing_runtime(monkeypatch):
    """Without ONNX Runtime the check must say so (a caller shows the reason to the user) and the
    mask must fail with a clear InputError, not an ImportError deep inside."""
    import builtins
    real_import = builtins.__import__

    def no_ort(name, *a, **k):
        if name == "onnxruntime" or name.startswith("onnxruntime."):
            raise ImportError("No module named 'onnxruntime'")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_ort)
    assert not lb.learned_brain_available()
    assert "onnxruntime" in lb.learned_brain_reason()
    with pytest.raises(InputError, match="onnxruntime"):
        lb.learned_brain_mask(sitk.Image(32, 32, 32, sitk.sitkFloat32))


def test_availability_reports_missing_weights(monkeypatch):
    """Without deepbet's wheel the reason must name it and how to install it."""
    from importlib import metadata

    def none(name):
        raise metadata.PackageNotFoundError(name)

    monkeypatch.setattr(metadata, "distribution", none)
    assert not lb.learned_brain_available()
    assert "pip install --no-deps deepbet" in lb.learned_brain_reason()


def test_bad_images_are_refused_with_a_clear_message(runtime):
    """A 2-D slice, a vector image or a blank volume cannot be brain-extracted: InputError, one line."""
    with pytest.raises(InputError, match="3-D scalar"):
        lb.learned_brain_mask(sitk.Image(64, 64, sitk.sitkFloat32))
    with pytest.raises(InputError, match="3-D scalar"):
        lb.learned_brain_mask(sitk.Image([32, 32, 32], sitk.sitkVectorFloat32, 3))
    with pytest.raises(InputError, match="contrast"):
        lb.learned_brain_mask(sitk.Image(48, 48, 48, sitk.sitkFloat32))


# --- the phantom ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def phantom_masks(runtime, phantom_dir):
    t1 = sitk.ReadImage(str(phantom_dir / "T1.nii.gz"), sitk.sitkFloat32)
    labels = sitk.ReadImage(str(phantom_dir / "truth" / "labels.nii.gz"))
    return t1, labels, lb.learned_brain_mask(t1)


def test_phantom_mask_covers_the_brain_tissue(phantom_masks):
    """deepbet's mask is the brain with its sulcal CSF (what it sums as TIV): against the phantom's
    tissue labels 4..8 the CSF share caps the Dice near 0.91, so it must reach 0.88 there, miss
    under 1 % of the tissue, and match the tissue-plus-CSF labels 3..8 with Dice 0.95."""
    t1, labels, mask = phantom_masks
    assert mask.GetSize() == t1.GetSize() and mask.GetPixelID() == sitk.sitkUInt8
    m = sitk.GetArrayFromImage(mask).astype(bool)
    lab = on_grid(labels, mask)
    tissue, intracranial = (lab >= 4) & (lab <= 8), (lab >= 3) & (lab <= 8)
    assert dice(m, tissue) >= 0.88
    assert (tissue & ~m).sum() < 0.01 * tissue.sum()
    assert dice(m, intracranial) >= 0.95


def test_a_flipped_or_permuted_storage_gives_the_same_mask_in_space(phantom_masks):
    """The direction matrix must be honoured: the same head stored with an axis flipped (and its
    axes permuted) is the same physical image, so its mask must be the same in physical space."""
    t1, _, mask = phantom_masks
    stored = sitk.PermuteAxes(sitk.Flip(t1, [False, True, False], flipAboutOrigin=False), [2, 0, 1])
    assert stored.GetDirection() != t1.GetDirection()
    again = lb.learned_brain_mask(stored)
    assert again.GetSize() == stored.GetSize()
    assert dice(on_grid(again, mask), sitk.GetArrayFromImage(mask)) >= 0.999


# --- real heads -----------------------------------------------------------------------------

@pytest.mark.realdata
def test_seg3d_mask_matches_the_intracranial_truth(runtime):
    """On a real whole-head T1 the mask must match the Seg3D tutorial's intracranial mask
    (brain + CSF, a careful but not expert segmentation) with Dice 0.92, and be deepbet's own
    mask of this head to 0.01 % of its voxels (the reimplementation without PyTorch)."""
    t1 = sitk.ReadImage(str(real_data("seg3d_mit", "MR_T1_wholehead.nii.gz")), sitk.sitkFloat32)
    truth = sitk.ReadImage(str(real_data("seg3d_mit", "Brain.nrrd")))
    mask = lb.learned_brain_mask(t1)
    assert dice(sitk.GetArrayFromImage(mask), on_grid(truth, mask)) >= 0.92
    assert_as_deepbet(mask, "seg3d")


@pytest.mark.realdata
def test_spm_single_subject_mask_matches_its_inner_skull(runtime):
    """On the 2 mm Colin27 head (stored LAS, its inner-skull mask RAS) the mask must match the
    inner skull with Dice 0.93 (deepbet's envelope is the intracranial space) and be deepbet's
    own mask to 0.01 % of its voxels."""
    t1 = sitk.ReadImage(str(real_data("spm12_mni", "single_subj_T1.nii")), sitk.sitkFloat32)
    iskull = sitk.ReadImage(str(real_data("spm12_mni", "EEGtemplates_iskull.nii")), sitk.sitkFloat32) > 0.5
    mask = lb.learned_brain_mask(t1)
    assert dice(sitk.GetArrayFromImage(mask), on_grid(iskull, mask)) >= 0.93
    assert_as_deepbet(mask, "spm")


@pytest.fixture(scope="module")
def chris(runtime):
    t1 = sitk.ReadImage(str(real_data("chris_ccbync", "chris_t1.nii.gz")), sitk.sitkFloat32)
    return t1, lb.learned_brain_mask(t1)


@pytest.mark.realdata
def test_chris_mask_is_an_adult_brain_inside_the_head_with_its_posterior_fossa(chris):
    """On a real head with neck the mask must lie inside the head, hold an adult volume
    (1000-1800 mL) and reach 15 mm and 30 mL below the floor of its front third: the cerebellum
    and brainstem, which deepbet's masks include, hang below the tentorium there; and it must
    be deepbet's own mask to 0.01 % of its voxels."""
    t1, mask = chris
    a = sitk.GetArrayFromImage(t1)
    head = ndimage.binary_fill_holes(ndimage.binary_closing(a > 0.1 * np.percentile(a, 99), iterations=3))
    m = sitk.GetArrayFromImage(mask).astype(bool)
    assert (m & ~head).sum() < 0.001 * m.sum()
    assert 1000 <= volume_ml(mask) <= 1800
    depth_mm, below_ml = below_front(mask)
    assert depth_mm >= 15 and below_ml >= 30
    assert_as_deepbet(mask, "chris")


@pytest.mark.realdata
def test_a_coarser_head_with_neck_keeps_cerebellum_and_brainstem(chris):
    """The same head resampled to 1.5 mm (other grid, other voxel count the networks resize) must
    give the same mask (Dice 0.97 against the native one) and still its posterior fossa."""
    t1, native = chris
    size = [int(round(n * s / 1.5)) for n, s in zip(t1.GetSize(), t1.GetSpacing())]
    coarse = sitk.Resample(t1, size, sitk.Transform(), sitk.sitkLinear, t1.GetOrigin(), (1.5,) * 3,
                           t1.GetDirection(), 0.0, sitk.sitkFloat32)
    mask = lb.learned_brain_mask(coarse)
    assert dice(sitk.GetArrayFromImage(mask), on_grid(native, mask)) >= 0.97
    depth_mm, below_ml = below_front(mask)
    assert depth_mm >= 15 and below_ml >= 30
