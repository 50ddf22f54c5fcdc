"""Progress reaches stderr and the Slicer logic's callback; cancelling stops the work."""

import io

import pytest

from BrainMeshLib.core.errors import Cancelled
from BrainMeshLib.core.progress import Progress


def test_progress_of_sub_stages_reaches_the_callback_in_order():
    """The Slicer progress bar is driven by this callback: it must see every stage, in order, 0..1."""
    seen = []
    top = Progress(callback=lambda stage, f, msg: seen.append((stage, round(f, 6), msg)), quiet=True)
    a = top.sub("registration", 0.0, 0.5)
    b = top.sub("compartments", 0.5, 1.0)
    for f in (0.0, 0.5, 1.0):
        a(f, "T2")
    for f in (0.0, 1.0):
        b(f, "labels")
    assert [s for s, _, _ in seen] == ["registration"] * 3 + ["compartments"] * 2
    fractions = [f for _, f, _ in seen]
    assert fractions == sorted(fractions), f"overall progress went backwards: {fractions}"
    assert fractions[0] == 0.0 and fractions[-1] == 1.0 and fractions[2] == 0.5


def test_a_callback_returning_true_cancels_the_work():
    """Cancel in Slicer must stop the stage at its next progress report."""
    top = Progress(callback=lambda stage, f, msg: f >= 0.5, quiet=True)
    child = top.sub("vessels", 0.0, 1.0)
    child(0.2, "vesselness")
    with pytest.raises(Cancelled):
        child(0.6, "segmentation")


def test_cancelling_the_parent_cancels_its_sub_stages():
    top = Progress(quiet=True)
    child = top.sub("surfaces", 0.2, 0.8)
    top.cancel()
    with pytest.raises(Cancelled):
        child(0.1, "marching cubes")


def test_progress_lines_go_to_the_stream_and_quiet_silences_them():
    """The CLI prints one line per report on stderr; --quiet prints nothing."""
    stream = io.StringIO()
    Progress(stream=stream, stage="phantom")(0.25, "anatomy")
    line = stream.getvalue().strip()
    assert line.startswith("[phantom]") and "25.0%" in line and "anatomy" in line, line
    quiet = io.StringIO()
    Progress(stream=quiet, quiet=True, stage="phantom")(0.25, "anatomy")
    assert quiet.getvalue() == ""
