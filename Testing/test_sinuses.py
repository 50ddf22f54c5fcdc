"""Sinuses without an MRV: veins recognised in the TOF-MRA by size and position.

A TOF-MRA shows, besides the arteries, the venous stretches whose blood flows in fast
enough: in the phantom the posterior superior sagittal sinus (segments SSS_8 and SSS_9,
listed in truth/phantom.json "tof_bright_veins"; the other sinuses and the cortical veins
are saturated, invisible in the MRA, so they are no fair truth for an MRA-only run; the
phantom is run through `brainmesh vessels --reference T1` and judged on the T1 grid); in the
real TOF the deep veins and a sigmoid sinus. They must be labelled veins (10) and kept out
of the arterial tree (9), while the arterial tree keeps its accuracy.
"""

import json

import numpy as np
import pytest
import SimpleITK as sitk

from test_vessel_segmentation import chris_vessels, phantom_mra_on_t1, rasterize, truth_tubes  # noqa: F401


@pytest.fixture(scope="module")
def mra_only(phantom_mra_on_t1, phantom_dir):
    """The phantom's vessels from the MRA alone (brainmesh vessels --reference T1, no MRV), with the truth.

    Judged on the T1 grid inside the MRA slab: the visible sinus (tof_bright_veins) rasterised
    from truth/centerlines.vtp, the arteries and veins of truth/labels.nii.gz.
    """
    r = phantom_mra_on_t1
    assert r["code"] == 0, f"brainmesh vessels exited with {r['code']}"
    truth = r["truth_centerlines"]
    info = json.loads((phantom_dir / "truth" / "phantom.json").read_text(encoding="utf-8"))
    names = truth.GetCellData().GetAbstractArray("Name")
    bright = set(info["tof_bright_veins"])
    visible = [t for c, t in enumerate(truth_tubes(truth)) if names.GetValue(c) in bright]
    s = r["in_slab"]
    lab = sitk.GetArrayViewFromImage(r["labels"])
    t = sitk.GetArrayViewFromImage(r["truth"])
    return dict(art=(lab == 9) & s, vein=(lab == 10) & s, truth_art=(t == 9) & s, truth_vein=(t == 10) & s,
                truth_sinus=(sitk.GetArrayFromImage(rasterize(visible, r["t1"], 1)) > 0) & s, out=r["out"])


def _dice(a, b):
    return 2.0 * np.count_nonzero(a & b) / max(1, np.count_nonzero(a) + np.count_nonzero(b))


def test_the_sinus_the_mra_shows_is_labelled_vein_without_an_mrv(mra_only):
    """Without a venogram the sinus must still be a vein: counted as artery it would falsify flow and volumes."""
    notes = json.loads((mra_only["out"] / "vessels.json").read_text(encoding="utf-8"))["notes"]
    assert mra_only["vein"].any(), f"no vein found in the MRA alone; notes: {notes}"
    d = _dice(mra_only["vein"], mra_only["truth_sinus"])
    assert d >= 0.90, f"vein Dice {d:.3f} against the sinus visible in the phantom MRA (need >= 0.90)"


def test_without_an_mrv_the_arteries_stay_accurate_and_apart_from_the_veins(mra_only):
    """Sinus detection must not eat arteries, nor leave the sinus in the arterial label."""
    m = mra_only
    d = _dice(m["art"], m["truth_art"])
    assert d >= 0.90, f"artery Dice {d:.3f} against the phantom truth without an MRV (need >= 0.90)"
    a_as_v = np.count_nonzero(m["vein"] & m["truth_art"]) / max(1, np.count_nonzero(m["truth_art"]))
    v_as_a = np.count_nonzero(m["art"] & m["truth_vein"]) / max(1, np.count_nonzero(m["art"]))
    assert a_as_v <= 0.05, f"{100 * a_as_v:.1f} % of the arterial volume is labelled vein"
    assert v_as_a <= 0.05, f"{100 * v_as_a:.1f} % of the arterial label is truly vein"


def test_the_real_deep_veins_and_sinus_are_labelled_vein_not_artery(chris_vessels):
    """On the real TOF the venous structures it shows must end up in label 10, not 9.

    chris_MRA's slab ends about 55 mm behind the basilar, before the occipital bone, so the
    superior sagittal sinus itself is outside its field of view; what it shows are the
    internal cerebral veins joining the great cerebral vein (midline, behind and above the
    basilar tip) and the stumps of the sigmoid sinuses (posterior, lateral, at the bottom of
    the slab). Checked by position: bright voxels on the midline in the upper half of the
    slab and behind the arterial tree, and in the posterior-lateral-inferior corners.
    """
    labels = chris_vessels["labels"]
    lab = sitk.GetArrayViewFromImage(labels)
    mra = chris_vessels["mra"]
    a = sitk.GetArrayViewFromImage(mra)

    def lps_of(idx):
        return np.array([mra.TransformIndexToPhysicalPoint((int(i[2]), int(i[1]), int(i[0]))) for i in idx])

    lo, hi = (f(lps_of(np.argwhere(a > 0)[::4]), axis=0) for f in (np.min, np.max))   # the imaged slab
    mid_x = float(np.median(lps_of(np.argwhere(lab == 9)[::5])[:, 0]))
    lumen = float(np.median(a[lab == 9]))
    bright = np.argwhere(a >= 0.5 * lumen)                 # above half the arterial lumen intensity
    lps = lps_of(bright)
    vals = lab[tuple(bright.T)]
    posterior = lps[:, 1] > lo[1] + 0.65 * (hi[1] - lo[1])  # LPS +y: the back 35 % of the slab
    upper = lps[:, 2] > lo[2] + 0.5 * (hi[2] - lo[2])
    deep = posterior & upper & (np.abs(lps[:, 0] - mid_x) < 12)
    assert deep.sum() > 100, f"only {deep.sum()} bright voxels behind and above on the midline: nothing to judge"
    as_vein, as_artery = float(np.mean(vals[deep] == 10)), float(np.mean(vals[deep] == 9))
    assert as_artery <= 0.05, f"{100 * as_artery:.1f} % of the deep midline veins are labelled artery (need <= 5 %)"
    assert as_vein >= 0.85, f"only {100 * as_vein:.0f} % of the deep midline veins are labelled vein (need >= 85 %)"
    sigmoid = posterior & ~upper & (np.abs(lps[:, 0] - mid_x) > 30)
    assert sigmoid.sum() > 50, f"only {sigmoid.sum()} bright voxels in the posterior lower corners: nothing to judge"
    s_vein, s_artery = float(np.mean(vals[sigmoid] == 10)), float(np.mean(vals[sigmoid] == 9))
    assert s_artery <= 0.05, f"{100 * s_artery:.1f} % of the sigmoid sinus stumps are labelled artery (need <= 5 %)"
    assert s_vein >= 0.7, f"only {100 * s_vein:.0f} % of the sigmoid sinus stumps are labelled vein (need >= 70 %)"
