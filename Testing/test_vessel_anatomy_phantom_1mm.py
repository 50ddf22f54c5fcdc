"""Named arteries on the phantom at 1 mm (its own module, so that it runs beside the 1.5 mm cases)."""

import pytest

from _anatomy_phantom import pieces, stage_on_phantom

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return stage_on_phantom(tmp_path_factory.mktemp("anatomy_1mm"), 3, 1.0)


def test_the_circle_of_willis_is_named_where_the_truth_has_it_at_1mm(run):
    assert run["accuracy"] >= 0.90, f"seed 3 at 1 mm: {run['accuracy']:.3f} {run['per_name']}"


def test_each_tree_is_one_centerline_network_at_1mm(run):
    for system in ("artery", "vein"):
        p = pieces(run["graph"], system)
        assert len(p) == 1, f"seed 3 at 1 mm: the {system} centerlines fall into {len(p)} pieces {p}"
