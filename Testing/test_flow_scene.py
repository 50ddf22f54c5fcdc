"""Flow, pressure and the dye run in the Slicer scene.

The user opens the run in Slicer and must see the centerline model colored by blood flow
(or pressure) over the whole range of the run, and play the artificial angiogram with the
time slider: a sequence of centerline models, one per 0.1 s over 10 s, colored by dye
concentration. All of it must survive "save as .mrb" and reopening. Checked with
slicer-core's real MRML on the phantom's true vessel tree, against the flow.tsv and
dye.tsv the same run wrote (the files the user can read).
"""

import zipfile

import numpy as np
import pytest
from vtk.util import numpy_support

slicer = pytest.importorskip("slicer")

from BrainMeshLib.slicer.mrml import SceneBuilder, demo_scene, save_mrb  # noqa: E402
from BrainMeshLib.slicer.nodes import load_scene, model_node_from_polydata, new_scene, nodes_by_class  # noqa: E402
from BrainMeshLib.slicer.scalars import (  # noqa: E402
    CONCENTRATION_ARRAY, FLOW_ARRAY, PRESSURE_ARRAY, SEGMENT_CONCENTRATION_ARRAY, show_scalars_on_model)
from BrainMeshLib.slicer.sequences import dye_sequence_node  # noqa: E402
from BrainMeshLib.core.errors import InputError  # noqa: E402
from BrainMeshLib.io.vtkio import read_mesh  # noqa: E402

#: the defaults of BrainMeshLib.flow.dye.run_dye: 0.1 s steps over 10 s
EXPECTED_TIMES_S = np.arange(101) * 0.1
#: sample times (s) at which items are compared with dye.tsv
SAMPLE_TIMES_S = (0.5, 3.0, 8.0)


def read_tsv(path) -> dict:
    """Columns of a numeric .tsv (header row, tab-separated), read independently of BrainMesh."""
    lines = path.read_text(encoding="utf-8").splitlines()
    header = lines[0].split("\t")
    rows = [line.split("\t") for line in lines[1:] if line]
    return {name: [row[k] for row in rows] for k, name in enumerate(header)}


def array_of(dataset, name, cell=False) -> np.ndarray:
    data = dataset.GetCellData() if cell else dataset.GetPointData()
    array = data.GetArray(name)
    assert array is not None, f"the model carries no {'cell' if cell else 'point'} array {name!r}"
    return numpy_support.vtk_to_numpy(array).astype(float)


@pytest.fixture(scope="module")
def flow_run(phantom_dir, tmp_path_factory):
    """``brainmesh flow`` on the phantom's true centerlines: flow.tsv, dye.tsv, centerlines_flow.vtp, dye.vtp."""
    from BrainMeshLib.workflow.vessel_stage import run_flow
    out = tmp_path_factory.mktemp("flow")
    result = run_flow(phantom_dir / "truth" / "centerlines.vtp", out)
    flow = read_tsv(out / "flow.tsv")
    dye = read_tsv(out / "dye.tsv")
    numeric_flow = {k: np.array(v, dtype=float) for k, v in flow.items() if k not in ("system", "name")}
    return {"dir": out, "result": result, "flow": numeric_flow,
            "dye": {k: np.array(v, dtype=float) for k, v in dye.items()}}


def dye_at(flow_run, t: float) -> dict:
    """branch_id -> concentration in dye.tsv at time *t* (s)."""
    dye = flow_run["dye"]
    at = np.isclose(dye["time_s"], t, atol=1e-9)
    assert at.any(), f"dye.tsv has no rows at {t} s"
    return dict(zip(dye["branch_id"][at].astype(int), dye["concentration"][at]))


@pytest.fixture(scope="module")
def live(flow_run):
    """The Slicer module's way: results in memory, flow-colored model and dye sequence."""
    scene = new_scene()
    model = model_node_from_polydata(scene, read_mesh(flow_run["dir"] / "centerlines_flow.vtp"),
                                          "centerlines with flow")
    show_scalars_on_model(model, FLOW_ARRAY)
    dye = dye_sequence_node(scene, flow_run["dir"] / "dye.vtp", flow_run["dir"] / "dye.tsv")
    return {"scene": scene, "model": model, "dye": dye}


@pytest.fixture(scope="module")
def reopened(live, tmp_path_factory):
    """The live scene saved as .mrb (Slicer's bundle writer) and opened in a fresh scene."""
    path = save_mrb(live["scene"], tmp_path_factory.mktemp("bundle") / "flow.mrb")
    return load_scene(path)


@pytest.fixture(scope="module")
def demo(phantom_dir, flow_run, tmp_path_factory):
    """The demo scene with the flow run, written as files (.mrml and .mrb) and reopened."""
    out = tmp_path_factory.mktemp("demo")
    written = demo_scene(phantom_dir, out, mrb=True, flow_dir=flow_run["dir"])
    return {"written": written, "mrml": load_scene(written["mrml"]), "mrb": load_scene(written["mrb"])}


def only(scene, class_name, name=None):
    nodes = [n for n in nodes_by_class(scene, class_name) if name is None or n.GetName() == name]
    assert len(nodes) == 1, f"expected one {class_name} {name or ''}, the scene has {[n.GetName() for n in nodes]}"
    return nodes[0]


def check_colored_by(model, array_name, values, cell: bool) -> None:
    """The model shows *array_name* through a 256-color table over a range that covers *values*."""
    display = model.GetDisplayNode()
    where = f"model {model.GetName()!r}"
    assert display is not None, f"{where} has no display node"
    assert display.GetScalarVisibility(), f"{where} does not show its scalars"
    assert display.GetActiveScalarName() == array_name, \
        f"{where} shows {display.GetActiveScalarName()!r}, not {array_name!r}"
    location = display.GetActiveAttributeLocation()
    assert location == (1 if cell else 0), f"{where}: {array_name} shown as {'point' if location == 0 else 'cell'} data"
    color = display.GetColorNode()
    assert color is not None and color.GetNumberOfColors() == 256, f"{where} has no continuous color table"
    lo, hi = display.GetScalarRange()
    span = values.max() - values.min()
    assert lo <= values.min() + 1e-6 * span and hi >= values.max() - 1e-6 * span, \
        f"{where}: color range {lo:.4g}..{hi:.4g} leaves out data {values.min():.4g}..{values.max():.4g}"
    assert hi - lo <= 1.01 * span, f"{where}: color range {lo:.4g}..{hi:.4g} is much wider than the data"


def check_items_match_dye_tsv(sequence, flow_run, times=SAMPLE_TIMES_S) -> None:
    values = [float(sequence.GetNthIndexValue(i)) for i in range(sequence.GetNumberOfDataNodes())]
    moving = 0
    for t in times:
        item = sequence.GetNthDataNode(int(np.argmin(np.abs(np.array(values) - t))))
        poly = item.GetPolyData()
        shown = dict(zip(array_of(poly, "BranchId", cell=True).astype(int),
                         array_of(poly, SEGMENT_CONCENTRATION_ARRAY, cell=True)))
        expected = dye_at(flow_run, t)
        assert shown.keys() == expected.keys(), f"at {t} s the item's branches differ from dye.tsv's"
        worst = max(abs(shown[b] - expected[b]) for b in expected)
        assert worst <= 1e-6, f"at {t} s an item's segment concentration differs from dye.tsv by {worst:.2e}"
        moving += sum(0.01 < c < 0.99 for c in expected.values())
    assert moving > 0, "no dye in flight at the sample times: the comparison would prove nothing"


# ---------------------------------------------------------------- flow and pressure as colors

def test_the_centerline_model_is_colored_by_flow_over_its_whole_range(live, flow_run):
    """Flow (mL/min, per segment) is what the user looks for on the tree: every segment's
    value must fall inside the colors shown, so no branch is clipped to the end color."""
    check_colored_by(live["model"], FLOW_ARRAY, flow_run["flow"]["flow_ml_min"], cell=True)
    shown = array_of(live["model"].GetPolyData(), FLOW_ARRAY, cell=True)
    assert np.allclose(np.sort(shown), np.sort(flow_run["flow"]["flow_ml_min"]), rtol=1e-6, atol=1e-9), \
        "the colored model's flow differs from flow.tsv"


def test_the_same_model_can_show_pressure_instead(flow_run):
    """Pressure (mmHg, along the centerline) is the other quantity of the flow run."""
    scene = new_scene()
    model = model_node_from_polydata(scene, read_mesh(flow_run["dir"] / "centerlines_flow.vtp"), "pressure")
    show_scalars_on_model(model, PRESSURE_ARRAY)
    ends = np.r_[flow_run["flow"]["pressure_start_mmhg"], flow_run["flow"]["pressure_end_mmhg"]]
    check_colored_by(model, PRESSURE_ARRAY, ends, cell=False)


def test_a_model_without_the_array_is_refused_in_one_line(live):
    """Asking to color by an array the model lacks must say which arrays it has, not crash."""
    with pytest.raises(InputError, match="no data array 'Speed'.*Flow_mL_min"):
        show_scalars_on_model(live["model"], "Speed")


# ---------------------------------------------------------------- the dye sequence

def test_the_dye_sequence_has_one_item_per_tenth_of_a_second_over_ten_seconds(live):
    """The time slider must step through the run's own time steps, labelled in seconds."""
    sequence = live["dye"].sequence
    values = np.array([float(sequence.GetNthIndexValue(i)) for i in range(sequence.GetNumberOfDataNodes())])
    assert len(values) == 101, f"{len(values)} items, not one per 0.1 s over 10 s"
    assert np.allclose(values, EXPECTED_TIMES_S, atol=1e-9), f"item times {values[:3]}...{values[-2:]}"
    assert (sequence.GetIndexName(), sequence.GetIndexUnit()) == ("time", "s"), \
        f"index {sequence.GetIndexName()!r} in {sequence.GetIndexUnit()!r}"
    assert sequence.GetIndexType() == sequence.NumericIndex, "time index is not numeric"
    assert live["dye"].browser.GetMasterSequenceNode() is sequence, "the browser does not play the dye"


def test_each_item_carries_the_concentrations_of_dye_tsv(live, flow_run):
    """What the animation shows must be what dye.tsv says, segment by segment, at the
    same time; along the centerline it is dye.vtp's concentration of that time step."""
    check_items_match_dye_tsv(live["dye"].sequence, flow_run)
    dye_vtp = read_mesh(flow_run["dir"] / "dye.vtp")
    for t in SAMPLE_TIMES_S:
        i = int(round(t / 0.1))
        along = array_of(live["dye"].sequence.GetNthDataNode(i).GetPolyData(), CONCENTRATION_ARRAY)
        expected = array_of(dye_vtp, f"Concentration_t{i:03d}")
        worst = np.max(np.abs(along - expected))
        assert worst <= 1e-6, f"at {t} s the concentration along the centerlines differs from dye.vtp by {worst:.2e}"


def test_moving_the_time_slider_changes_the_shown_model(live):
    """Moving the slider must replace the shown concentrations with the item of that time,
    under one fixed color range (0 to the bolus concentration) so frames compare."""
    dye = live["dye"]
    shown = []
    for t in (0.0, 2.0, 5.0):
        i = int(round(t / 0.1))
        dye.browser.SetSelectedItemNumber(i)
        now = array_of(dye.proxy.GetPolyData(), CONCENTRATION_ARRAY)
        item = array_of(dye.sequence.GetNthDataNode(i).GetPolyData(), CONCENTRATION_ARRAY)
        assert np.array_equal(now, item), f"at {t} s the shown model is not the item of {t} s"
        shown.append(now)
    assert not np.allclose(shown[0], shown[1]) and not np.allclose(shown[1], shown[2]), \
        "the shown concentrations did not change with the slider"
    every = np.concatenate([array_of(dye.sequence.GetNthDataNode(i).GetPolyData(), CONCENTRATION_ARRAY)
                            for i in range(dye.sequence.GetNumberOfDataNodes())])
    check_colored_by(dye.proxy, CONCENTRATION_ARRAY, every, cell=False)
    assert dye.browser.GetPlaybackRateFps() == pytest.approx(10.0), "playback is not real time (0.1 s per item)"


def test_the_in_memory_dye_run_gives_the_same_sequence_as_its_files(flow_run):
    """The Slicer module holds the dye run in memory (no files yet): built from it, the
    sequence must show what dye.tsv says."""
    from BrainMeshLib.flow.dye import dye_polydata
    scene = new_scene()
    dye = flow_run["result"]["dye"]
    made = dye_sequence_node(scene, dye_polydata(dye), dye, name="dye in memory")
    assert made.sequence.GetNumberOfDataNodes() == 101, f"{made.sequence.GetNumberOfDataNodes()} items in memory"
    check_items_match_dye_tsv(made.sequence, flow_run)
    assert made.proxy.GetName() == "dye in memory", f"the shown model is named {made.proxy.GetName()!r}"


def test_a_dye_table_missing_a_branch_is_refused_before_any_node_is_made(flow_run):
    """A dye.tsv that does not cover the tree (an older run, another tree) must be refused
    in one line, leaving the scene as it was."""
    scene = new_scene()
    dye = flow_run["dye"]
    keep = dye["branch_id"] != dye["branch_id"].max()
    partial = {k: v[keep] for k, v in dye.items()}
    n_nodes = scene.GetNumberOfNodes()
    with pytest.raises(InputError, match="no concentration for some branches"):
        dye_sequence_node(scene, flow_run["dir"] / "dye.vtp", partial)
    assert scene.GetNumberOfNodes() == n_nodes, "a refused dye table left nodes in the scene"


def test_a_scene_asking_for_a_missing_array_is_refused_before_any_file_is_written(flow_run, tmp_path):
    """A run scene that names an array the model lacks (an older centerlines file) must
    fail in one line and leave no partial scene, sequence or color file behind."""
    builder = (SceneBuilder("flow")
               .add_dye_sequence("dye", flow_run["dir"] / "dye.tsv", flow_run["dir"] / "dye.vtp")
               .add_model("centerlines with flow", flow_run["dir"] / "centerlines_flow.vtp", scalars="Speed"))
    with pytest.raises(InputError, match="no data array 'Speed'"):
        builder.write(tmp_path / "scene.mrml", tmp_path / "scene.mrb")
    assert not any(tmp_path.iterdir()), f"a refused scene left {sorted(p.name for p in tmp_path.iterdir())}"


# ---------------------------------------------------------------- saved and reopened

def test_the_reopened_bundle_keeps_the_colored_model_and_the_dye_sequence(reopened, flow_run):
    """Save as .mrb and open again: the flow colors, the 101 items with their values and a
    working time slider must all come back."""
    model = only(reopened, "vtkMRMLModelNode", "centerlines with flow")
    check_colored_by(model, FLOW_ARRAY, flow_run["flow"]["flow_ml_min"], cell=True)
    sequence = only(reopened, "vtkMRMLSequenceNode")
    values = np.array([float(sequence.GetNthIndexValue(i)) for i in range(sequence.GetNumberOfDataNodes())])
    assert len(values) == 101 and np.allclose(values, EXPECTED_TIMES_S), f"reopened items at {values}"
    assert (sequence.GetIndexName(), sequence.GetIndexUnit()) == ("time", "s"), "the time index lost its name or unit"
    check_items_match_dye_tsv(sequence, flow_run)
    browser = only(reopened, "vtkMRMLSequenceBrowserNode")
    proxy = browser.GetProxyNode(sequence)
    assert proxy is not None and proxy.GetName() == "dye", "the reopened browser lost its shown model"
    browser.SetSelectedItemNumber(30)
    assert np.array_equal(array_of(proxy.GetPolyData(), CONCENTRATION_ARRAY),
                          array_of(sequence.GetNthDataNode(30).GetPolyData(), CONCENTRATION_ARRAY)), \
        "after reopening, the slider no longer changes the shown model"
    assert proxy.GetDisplayNode().GetActiveScalarName() == CONCENTRATION_ARRAY, "the dye lost its colors"


@pytest.mark.parametrize("kind", ["mrml", "mrb"])
def test_the_demo_scene_shows_flow_and_plays_the_dye(demo, flow_run, kind):
    """The demo's scene file (and its bundle) opens with the flow-colored centerlines and
    the dye ready to play: the first frame shows before the slider moves."""
    scene = demo[kind]
    model = only(scene, "vtkMRMLModelNode", "centerlines with flow")
    assert model.GetPolyData() is not None, "the flow model has no data"
    check_colored_by(model, FLOW_ARRAY, flow_run["flow"]["flow_ml_min"], cell=True)
    sequence = only(scene, "vtkMRMLSequenceNode")
    assert sequence.GetNumberOfDataNodes() == 101, f"{sequence.GetNumberOfDataNodes()} dye items"
    check_items_match_dye_tsv(sequence, flow_run, times=SAMPLE_TIMES_S[:1])
    proxy = only(scene, "vtkMRMLSequenceBrowserNode").GetProxyNode(sequence)
    assert proxy is not None and proxy.GetPolyData() is not None, "the dye model shows nothing until the slider moves"
    assert np.array_equal(array_of(proxy.GetPolyData(), CONCENTRATION_ARRAY),
                          array_of(sequence.GetNthDataNode(0).GetPolyData(), CONCENTRATION_ARRAY)), \
        "the dye model does not show the first time step"
    tables = sorted(n.GetName() for n in nodes_by_class(scene, "vtkMRMLTableNode"))
    assert tables == ["dye", "flow"], f"demo tables {tables}"
    if kind == "mrml":
        missing = [k for k, p in demo["written"].items() if not p.is_file()]
        assert not missing, f"demo_scene reports files it did not write: {missing}"
        inner = zipfile.ZipFile(demo["written"]["dye sequence"]).namelist()
        assert all(name.startswith("dye.seq/") for name in inner), f"the sequence bundle holds {inner[:3]}"
        header = demo["written"]["colors"].read_text(encoding="utf-8").splitlines()[0]
        assert "writing" not in header and "/" not in header, f"the color table names a temporary file: {header}"
