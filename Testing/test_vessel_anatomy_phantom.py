"""Named arteries on the phantom at 1.5 mm (two seeds): the vessel stage only, once per seed.

Must show (issue 26): >= 90 % of the truth points of the circle of Willis arteries have an
output point within 2 mm with the same name; each tree's centerline network in one piece.
"""

import pytest

from _anatomy_phantom import pieces, stage_on_phantom

pytestmark = pytest.mark.slow

CASES = [(1, 1.5), (2, 1.5)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return {c: stage_on_phantom(tmp_path_factory.mktemp(f"anatomy_s{c[0]}"), *c) for c in CASES}


@pytest.mark.parametrize("case", CASES)
def test_the_circle_of_willis_is_named_where_the_truth_has_it(runs, case):
    r = runs[case]
    assert r["accuracy"] >= 0.90, f"seed {case[0]} at {case[1]} mm: {r['accuracy']:.3f} {r['per_name']}"
    missing = [nm for nm, (h, n) in r["per_name"].items() if h < 0.5 * n]
    assert not missing, f"seed {case[0]} at {case[1]} mm: arteries mostly unnamed {missing}: {r['per_name']}"


@pytest.mark.parametrize("case", CASES)
def test_each_tree_is_one_centerline_network(runs, case):
    g = runs[case]["graph"]
    for system in ("artery", "vein"):
        p = pieces(g, system)
        assert len(p) == 1, f"seed {case[0]} at {case[1]} mm: the {system} centerlines fall into {len(p)} pieces {p}"
