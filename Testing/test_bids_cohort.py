"""brainmesh bids without a cluster: discovery, derivative names, the group table's outliers, the folder lock,
and the command line's refusals (quick: empty files, tables written by hand)."""

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from BrainMeshLib.cli import main
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.core.run_paths import RunPaths
from BrainMeshLib.workflow import group as G
from BrainMeshLib.workflow.bids_layout import (DerivativeNames, Participant, dataset_description, discover,
                                               dseg_table)
from BrainMeshLib.workflow.lock import FolderLocked, folder_lock, read_owner

ROOT = Path(__file__).resolve().parents[1]


def _touch(root: Path, *rels: str) -> None:
    for rel in rels:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(b"")


@pytest.fixture()
def dataset(tmp_path) -> Path:
    root = tmp_path / "bids"
    _touch(root, "sub-01/ses-a/anat/sub-01_ses-a_T1w.nii.gz", "sub-01/ses-a/anat/sub-01_ses-a_T2w.nii.gz",
           "sub-01/ses-a/anat/sub-01_ses-a_acq-tof_angio.nii.gz", "sub-01/ses-a/anat/sub-01_ses-a_acq-mrv_angio.nii.gz",
           "sub-01/ses-b/anat/sub-01_ses-b_T1w.nii.gz", "sub-01/ses-b/anat/sub-01_ses-b_angio.nii.gz",
           "sub-01/ses-b/anat/sub-01_ses-b_acq-venous_angio.json",
           "sub-02/ses-a/anat/sub-02_ses-a_run-2_T1w.nii.gz", "sub-02/ses-a/anat/sub-02_ses-a_run-1_T1w.nii.gz",
           "sub-02/ses-a/anat/sub-02_ses-a_ct.nii.gz", "sub-02/ses-a/func/sub-02_ses-a_task-rest_bold.nii.gz",
           "sub-03/ses-a/anat/sub-03_ses-a_T2w.nii", "derivatives/brainmesh/sub-01/anat/sub-01_T1w.nii.gz",
           "out/sub-01/anat/sub-01_T1w.nii.gz", "old/sub-02/ses-a/anat/sub-02_ses-a_T2w.nii.gz")
    (root / "dataset_description.json").write_text(json.dumps({"Name": "toy", "BIDSVersion": "1.9.0",
                                                               "DatasetDOI": "10.0/toy"}))
    return root


def test_discovery_finds_each_role_by_its_bids_name(dataset):
    """T1w, T2w, TOF (angio, acq-tof or none), MRV (acq-mrv / acq-venous angio), CT; sessions apart;
    another run of a role recorded as ignored; func/ and derivatives/ left alone."""
    found = {(p.label, p.session): p for p in discover(dataset, output_dir=dataset / "out")}
    assert sorted(found) == [("01", "a"), ("01", "b"), ("02", "a"), ("03", "a")]
    a = found[("01", "a")].inputs
    assert {k: v.name for k, v in a.items()} == {
        "T1": "sub-01_ses-a_T1w.nii.gz", "T2": "sub-01_ses-a_T2w.nii.gz",
        "MRA": "sub-01_ses-a_acq-tof_angio.nii.gz", "MRV": "sub-01_ses-a_acq-mrv_angio.nii.gz"}
    assert found[("01", "b")].inputs["MRA"].name == "sub-01_ses-b_angio.nii.gz"
    assert "MRV" not in found[("01", "b")].inputs, "a sidecar .json is not an image"
    two = found[("02", "a")]
    assert two.inputs["T1"].name == "sub-02_ses-a_run-1_T1w.nii.gz", "the lowest run is taken"
    assert two.inputs["CT"].name == "sub-02_ses-a_ct.nii.gz"
    assert any("run-2_T1w" in i for i in two.ignored)
    assert not any("_ct" in i for i in two.ignored), "the CT is an input of the run, not an ignored file"
    assert "T1" not in found[("03", "a")].inputs, "a subject without T1w is listed (it fails as a participant)"
    assert "T2" not in two.inputs, "a BIDS name outside the subject's folder is not the subject's"
    assert found[("01", "a")].key == "sub-01_ses-a"


def test_discovery_filters_labels_and_refuses_unknown_ones(dataset):
    assert [(p.label, p.session) for p in discover(dataset, ["sub-02", "03"])] == [("02", "a"), ("03", "a")]
    assert [p.session for p in discover(dataset, ["01"], ["b"])] == ["b"]
    assert "MRA" not in discover(dataset, ["01"], ["a"], ignore=["MRA"])[0].inputs
    with pytest.raises(InputError, match="07"):
        discover(dataset, ["07"])
    with pytest.raises(InputError, match="session"):
        discover(dataset, session_labels=["zz"])
    with pytest.raises(InputError, match="letters and digits"):
        discover(dataset, ["0_1"])
    with pytest.raises(InputError, match="dataset_description"):
        discover(dataset / "sub-01")


def test_derivative_names_follow_bids(tmp_path):
    n = DerivativeNames(tmp_path, "01", "a")
    base = tmp_path / "sub-01" / "ses-a"
    assert n.dseg == base / "anat" / "sub-01_ses-a_space-T1w_dseg.nii.gz"
    assert n.dseg_tsv.name == "sub-01_ses-a_space-T1w_dseg.tsv"
    assert n.xfm("T2") == base / "anat" / "sub-01_ses-a_from-T2w_to-T1w_mode-image_xfm.tfm"
    assert n.surface("grey_matter").name == "sub-01_ses-a_space-T1w_label-GM_surf.vtp"
    assert n.run_dir == base / "brainmesh" and n.status.name == "sub-01_ses-a_status.json"
    assert DerivativeNames(tmp_path, "02").xfm("MRV") == tmp_path / "sub-02" / "anat" / "sub-02_from-MRV_to-T1w_mode-image_xfm.tfm"
    targets = [dst for _, dst in n.copies()]
    assert len(set(targets)) == len(targets), "two results under one derivative name"
    for dst in targets:   # every BIDS entity is key-value with an alphanumeric value
        stem = dst.name.split(".")[0]
        for part in stem.split("_")[:-1]:
            key, _, value = part.partition("-")
            assert key and value.isalnum(), f"{dst.name}: entity {part!r}"


def test_dseg_table_and_dataset_description(dataset):
    rows = [line.split("\t") for line in dseg_table([0, 4, 1, 9]).splitlines()]
    assert rows == [["index", "name", "abbreviation", "color"], ["1", "scalp", "Scalp", "#f1d691"],
                    ["4", "grey_matter", "GM", "#5a5a5a"], ["9", "arteries", "Art", "#dc1e1e"]]
    d = dataset_description(dataset)
    assert d["DatasetType"] == "derivative" and d["GeneratedBy"][0]["Name"] == "BrainMesh"
    assert d["GeneratedBy"][0]["Version"] and d["SourceDatasets"][0]["DOI"] == "10.0/toy"


def test_robust_z_flags_only_what_lies_beyond_three_mads():
    values = [100.0, 101.0, 99.0, 100.5, 99.5, 130.0]
    z = G.robust_z(values)
    assert abs(z[5]) > G.OUTLIER_Z and all(abs(v) < 1.5 for v in z[:5])
    assert G.robust_z([5.0, 5.0, 5.0]) == [0.0, 0.0, 0.0], "no spread, no outlier"
    z = G.robust_z([5.0, 5.0, 5.0, 9.0])   # MAD 0: the mean absolute deviation takes over
    assert abs(z[3]) > G.OUTLIER_Z and z[0] == 0.0
    assert math.isnan(G.robust_z([1.0, math.nan])[1])


def _fake_participant(out: Path, label: str, gm_ml: float, status: str = "ok", all_csf_ml: float = 300) -> Participant:
    n = DerivativeNames(out, label)
    n.folder.mkdir(parents=True, exist_ok=True)
    n.status.write_text(json.dumps({"participant_id": f"sub-{label}", "status": status,
                                    "reason": "" if status == "ok" else "T1: not a head"}))
    if status == "ok":
        n.biometrics.write_text(
            "structure\tquantity\tvalue\tunit\treference_low\treference_high\tstatus\n"
            f"grey_matter\tvolume\t{gm_ml}\tml\t710\t980\tin-range\n"
            "scalp\tsurface_area\t600\tcm2\t300\t900\tin-range\n"
            "skull\tsurface_area\t800\tcm2\t\t\tno-reference\n"
            f"csf\tvolume\t{100 + int(label)}\tml\t15\t45\tout-of-range\n"
            f"all_csf\tvolume\t{all_csf_ml}\tml\t\t\tno-reference\n")
    return Participant(label)


def test_group_table_marks_failures_and_outliers(tmp_path):
    """One row per participant; status, reason; the gross outlier flagged; surface areas without a
    reference left out; a participant never run is failed; the report links every report."""
    people = [_fake_participant(tmp_path, f"0{i}", v, all_csf_ml=500 if i == 4 else 300 + i)
              for i, v in enumerate([800, 810, 790, 805, 1400], 1)]
    people.append(_fake_participant(tmp_path, "06", 0, status="failed"))
    people.append(Participant("07"))
    written = G.write_group(tmp_path, people)
    lines = [line.split("\t") for line in written["table"].read_text().splitlines()]
    head = lines[0]
    assert head[:5] == ["participant_id", "status", "reason", "outlier", "outlier_measures"]
    assert "grey_matter_volume_ml" in head and "scalp_surface_area_cm2" in head
    assert "skull_surface_area_cm2" not in head
    rows = {r[0]: dict(zip(head, r)) for r in lines[1:]}
    assert [rows[f"sub-0{i}"]["outlier"] for i in range(1, 6)] == ["no", "no", "no", "yes", "yes"]
    assert rows["sub-05"]["outlier_measures"].startswith("grey_matter_volume_ml (z=+")
    assert rows["sub-04"]["outlier_measures"].startswith("all_csf_volume_ml (z=+"), "csf_volume_ml is not all_csf's"
    assert rows["sub-06"]["status"] == "failed" and rows["sub-06"]["reason"] == "T1: not a head"
    assert rows["sub-07"]["reason"] == "no participant-level output"
    assert rows["sub-06"]["grey_matter_volume_ml"] == "n/a"
    page = written["report"].read_text()
    assert "http" not in page.replace("http-equiv", ""), "the group report needs no network"
    assert page.count("<circle") == 5 * 4 and "literature 710-980" in page
    assert page.count("class='out'") == 2 and page.count("fill='#d33'") == 2, "exactly the two outliers marked"
    assert json.loads(written["sidecar"].read_text())["grey_matter_volume_ml"]["Units"] == "ml"


def test_an_unfinished_participant_counts_as_failed(tmp_path):
    n = DerivativeNames(tmp_path, "01")
    n.folder.mkdir(parents=True)
    n.status.write_text(json.dumps({"participant_id": "sub-01", "status": "running", "pid": 999999999,
                                    "host": os.uname().nodename}))
    row = G.write_group(tmp_path, [Participant("01")])["rows"][0]
    assert row["status"] == "failed" and row["reason"].startswith("interrupted")


def test_the_lock_keeps_a_second_run_out_and_names_the_owner(tmp_path):
    with folder_lock(tmp_path, what="first run"):
        owner = read_owner(RunPaths(tmp_path).lock)
        assert owner["pid"] == os.getpid() and owner["what"] == "first run"
        with folder_lock(tmp_path):      # re-entrant in the owner's process
            pass
        assert RunPaths(tmp_path).lock.is_file()
        other = subprocess.run([sys.executable, "-c", (
            "import sys; from BrainMeshLib.workflow.lock import folder_lock, FolderLocked\n"
            "try:\n    with folder_lock(sys.argv[1], wait_s=0.3): print('got it')\n"
            "except FolderLocked as e: print('refused:', e)"), str(tmp_path)],
            capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT / "BrainMeshModule")))
        assert other.stdout.startswith("refused:") and "first run" in other.stdout and str(os.getpid()) in other.stdout
    assert not RunPaths(tmp_path).lock.exists(), "the lock goes with its owner"


def test_a_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock = RunPaths(tmp_path).lock
    lock.parent.mkdir(parents=True)
    lock.write_text(json.dumps({"pid": dead.pid, "host": os.uname().nodename, "started": "", "what": "killed run"}))
    with folder_lock(tmp_path):
        assert read_owner(lock)["pid"] == os.getpid()
    assert not lock.parent.exists(), "the lock's folder goes with the lock when nothing else is in it"
    foreign = {"pid": os.getpid(), "host": "another-host", "started": "", "what": "remote run"}
    lock.parent.mkdir(parents=True)
    lock.write_text(json.dumps(foreign))
    t0 = time.monotonic()
    with pytest.raises(FolderLocked, match="another-host.*remove"):
        with folder_lock(tmp_path, wait_s=0.5):
            pass
    assert time.monotonic() - t0 >= 0.5 and read_owner(lock) == foreign, "another host's lock is never taken"


def test_a_second_run_on_a_locked_folder_stops_with_one_line(tmp_path, capsys):
    """brainmesh update on a folder a live process writes: one line naming it, exit 2, nothing changed."""
    import numpy as np
    import SimpleITK as sitk
    out = tmp_path / "out"
    arr = np.zeros((8, 8, 8), np.uint8)
    arr[2:6, 2:6, 2:6] = 4
    out.mkdir()
    sitk.WriteImage(sitk.GetImageFromArray(arr), str(out / "labels.nii.gz"))
    arr[3, 3, 3] = 5
    sitk.WriteImage(sitk.GetImageFromArray(arr), str(tmp_path / "edited.nii.gz"))
    before = (out / "labels.nii.gz").read_bytes()
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from BrainMeshLib.workflow.lock import folder_lock\n"
        "with folder_lock(sys.argv[1], what='the other run'):\n    print('held', flush=True); time.sleep(60)"),
        str(out)], stdout=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT / "BrainMeshModule")))
    try:
        assert holder.stdout.readline().strip() == "held"
        code = main(["update", "--quiet", "--out", str(out), "--labels", str(tmp_path / "edited.nii.gz")])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1, err
        assert "the other run" in err[0] and f"pid {holder.pid}" in err[0]
        assert (out / "labels.nii.gz").read_bytes() == before
        assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == [".brainmesh", ".brainmesh/lock",
                                                                           "labels.nii.gz"]
    finally:
        holder.kill()
        holder.wait()


@pytest.mark.parametrize("argv, needle", [
    (["{bids}", "{out}", "participant", "--participant-label", "09"], "09"),
    (["{bids}", "{bids}", "participant"], "is BIDS_DIR"),
    (["{bids}/nope", "{out}", "group"], "not a folder"),
    (["{bids}", "{out}", "participant", "--scheduler", "tcp://a b"], "scheduler"),
    (["{bids}", "{out}", "participant", "--workers", "0"], "at least 1"),
    (["{bids}", "{out}", "cohort"], "invalid choice"),
    (["{bids}", "{out}", "participant", "--workers", "2", "--scheduler", "tcp://h:1"], "not allowed with"),
])
def test_bids_refuses_bad_command_lines_with_one_line(dataset, tmp_path, capsys, argv, needle):
    args = [a.format(bids=dataset, out=tmp_path / "out") for a in argv]
    assert main(["bids", "--quiet"] + args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "out").exists(), "nothing written on bad input"


def test_export_copies_under_bids_names_only_what_changed(tmp_path):
    """dseg = compartments with the vessels over them; copies byte for byte; the report's pictures found
    from its new place; a second export rewrites nothing; a result gone takes its derivative along."""
    import numpy as np
    import SimpleITK as sitk
    from BrainMeshLib.workflow.participant import export_derivatives
    n = DerivativeNames(tmp_path, "01", "a")
    run = RunPaths(n.run_dir)
    arr = np.zeros((6, 6, 6), np.uint8)
    arr[1:5, 1:5, 1:5] = 4
    arr[2:4, 2:4, 2:4] = 5
    vessels = np.zeros_like(arr)
    vessels[3, 3, 3] = 9
    for a, path in ((arr, run.labels), (vessels, run.vessel_labels)):
        path.parent.mkdir(parents=True, exist_ok=True)
        sitk.WriteImage(sitk.GetImageFromArray(a), str(path))
    run.transform("T2").parent.mkdir(parents=True)
    run.transform("T2").write_text("#Insight Transform File V1.0\n")
    run.surface("grey_matter").parent.mkdir(parents=True)
    run.surface("grey_matter").write_bytes(b"vtp bytes")
    run.report.write_text("<img src='report_files/render_head.png'>")
    written = export_derivatives(n)
    dseg = sitk.GetArrayFromImage(sitk.ReadImage(str(n.dseg)))
    assert dseg[3, 3, 3] == 9 and dseg[2, 2, 2] == 5 and dseg[1, 1, 1] == 4 and dseg[0, 0, 0] == 0
    assert [r.split("\t")[0] for r in n.dseg_tsv.read_text().splitlines()[1:]] == ["4", "5", "9"]
    assert n.xfm("T2").read_text() == run.transform("T2").read_text()
    assert n.surface("grey_matter").read_bytes() == b"vtp bytes"
    assert n.report.read_text() == "<img src='brainmesh/report_files/render_head.png'>"
    assert set(written) >= {n.dseg, n.dseg_tsv, n.xfm("T2"), n.surface("grey_matter"), n.report}
    assert export_derivatives(n) == [], "nothing changed, nothing rewritten"
    run.surface("grey_matter").unlink()
    export_derivatives(n)
    assert not n.surface("grey_matter").exists()
    assert not list(tmp_path.rglob(".tmp-*")) and not list(tmp_path.rglob(".new-*"))


def test_a_participant_that_fails_is_recorded_by_its_own_process(tmp_path):
    """participant_task without a cluster: the participant's process refuses a noise T1, its status
    says why, its log holds the attempt, nothing else is written."""
    import numpy as np
    import SimpleITK as sitk
    from BrainMeshLib.workflow.cohort import participant_spec, participant_task
    t1 = tmp_path / "bids" / "sub-09" / "anat" / "sub-09_T1w.nii.gz"
    t1.parent.mkdir(parents=True)
    noise = sitk.GetImageFromArray(np.random.default_rng(0).uniform(0, 100, (40, 48, 40)).astype(np.float32))
    noise.SetSpacing((4.0, 4.0, 4.0))
    sitk.WriteImage(noise, str(t1))
    out = tmp_path / "out"
    n = DerivativeNames(out, "09")
    left = [n.run_dir / ".tmp-4242-labels.nii.gz", n.folder / "mesh" / ".tmp-4242-x_surf.vtp"]
    for p in left:    # what an attempt killed mid-write leaves
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"half")
    status = participant_task(participant_spec(Participant("09", inputs={"T1": t1}), out))
    assert not any(p.exists() for p in left), "a killed attempt's temporary files are cleared"
    assert status["status"] == "failed" and status["kind"] == "input" and status["reason"].startswith("T1:")
    assert json.loads(n.status.read_text())["reason"] == status["reason"]
    assert "=== brainmesh attempt" in (n.folder / "sub-09_log.txt").read_text()
    assert not RunPaths(n.run_dir).lock.exists() and not (n.folder / "anat").exists()
    assert sorted(p.name for p in n.folder.iterdir()) == ["brainmesh", "mesh", "sub-09_log.txt", "sub-09_status.json"]
