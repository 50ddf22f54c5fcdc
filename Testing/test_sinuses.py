"""Sinuses without an MRV: veins recognised in the TOF-MRA by size and position.

A TOF-MRA shows, besides the arteries, the venous stretches whose blood flows in fast
enough: in the phantom the posterior superior sagittal sinus (segments SSS_8 and SSS_9,
listed in truth/phantom.json "tof_bright_veins"; the other sinuses and the cortical veins
are saturated, invisible in the MRA, so they are no fair truth for an MRA-only run); in the
real TOF the deep veins and a sigmoid sinus. They must be labelled veins (10) and kept out
of the arterial tree (9), while the arterial tree keeps its accuracy.
"""

import json

import numpy as np
import pytest
import SimpleITK as sitk

from test_vessel_segmentation import chris_vessels, dice, phantom_vessels, rasterize, t1_to, truth_tubes  # noqa: F401


@pytest.fixture(scope="module")
def mra_only(phantom_vessels, phantom_dir):
    """Arteries and veins segmented from the phantom MRA alone (no MRV), with the truth on the MRA grid."""
    from BrainMeshLib.progress import silent
    from VesselLib.vessel_segmentation import segment_arteries_and_veins
    mra = phantom_vessels["mra"]
    both = segment_arteries_and_veins(mra, None, progress=silent())
    truth = phantom_vessels["truth_centerlines"]
    info = json.loads((phantom_dir / "truth" / "phantom.json").read_text(encoding="utf-8"))
    names = truth.GetCellData().GetAbstractArray("Name")
    bright = set(info["tof_bright_veins"])
    tubes = truth_tubes(truth, t1_to(phantom_dir, "MRA"))
    visible = [t for c, t in enumerate(tubes) if names.GetValue(c) in bright]
    return dict(both=both, mra=mra, truth_sinus=rasterize(visible, mra, 1),
                truth_arteries=phantom_vessels["truth_arteries_mra"], truth_veins=phantom_vessels["truth_veins_mra"])


def test_the_sinus_the_mra_shows_is_labelled_vein_without_an_mrv(mra_only):
    """Without a venogram the sinus must still be a vein: counted as artery it would falsify flow and volumes."""
    veins = mra_only["both"].veins
    assert veins is not None, f"no vein found in the MRA alone; notes: {mra_only['both'].notes}"
    d = dice(veins, mra_only["truth_sinus"])
    assert d >= 0.90, f"vein Dice {d:.3f} against the sinus visible in the phantom MRA (need >= 0.90)"


def test_without_an_mrv_the_arteries_stay_accurate_and_apart_from_the_veins(mra_only):
    """Sinus detection must not eat arteries, nor leave the sinus in the arterial tree."""
    both = mra_only["both"]
    d = dice(both.arteries.mask, mra_only["truth_arteries"])
    assert d >= 0.90, f"artery Dice {d:.3f} against the phantom truth without an MRV (need >= 0.90)"
    art = sitk.GetArrayViewFromImage(both.arteries.mask) > 0
    vein = sitk.GetArrayViewFromImage(both.veins) > 0
    ta = sitk.GetArrayViewFromImage(mra_only["truth_arteries"]) > 0
    tv = sitk.GetArrayViewFromImage(mra_only["truth_veins"]) > 0
    a_as_v = np.count_nonzero(vein & ta & ~tv) / max(1, np.count_nonzero(ta))
    v_as_a = np.count_nonzero(art & tv & ~ta) / max(1, np.count_nonzero(art))
    assert a_as_v <= 0.05, f"{100 * a_as_v:.1f} % of the arterial volume is labelled vein"
    assert v_as_a <= 0.05, f"{100 * v_as_a:.1f} % of the arterial label is truly vein"
    assert int(sitk.GetArrayFromImage(sitk.ConnectedComponent(both.arteries.mask, True)).max()) == 1, \
        "the arterial label is not one connected tree"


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
