"""report.html: one page a person reads to judge a run; it must show its pictures offline.

Reuses the surfaces-stage run of test_surfaces.py (phantom truth labels on the phantom T1).
"""

import re
import subprocess
from pathlib import Path

import pytest
import SimpleITK as sitk

from test_surfaces import phantom_run, phantom_truth  # noqa: F401  (module fixtures)

from BrainMeshLib.workflow.report import write_report

CHROMIUM = next((p for p in ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome")
                 if Path(p).exists()), None)


@pytest.fixture(scope="module")
def report(phantom_run, phantom_dir, phantom_truth, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    t1 = sitk.ReadImage(str(phantom_dir / "T1.nii.gz"))
    # the T1 is on its own grid; the truth labels on the T1 grid (docs/DESIGN.md)
    path = write_report(out, t1, phantom_truth, phantom_run["surfaces"],
                        phantom_run["biometrics_rows"], phantom_run["quality_rows"])
    return path


def _images(page: Path):
    return re.findall(r"<img src='([^']+)'", page.read_text(encoding="utf-8"))


def test_every_picture_of_the_report_exists_next_to_it_and_decodes(report):
    """A report with broken pictures hides exactly what a person must check."""
    srcs = _images(report)
    assert len(srcs) >= 5, f"only {len(srcs)} pictures in the report"
    for src in srcs:
        assert not src.startswith(("http:", "https:", "/")), f"picture {src} is not a file next to the page"
        img = sitk.ReadImage(str(report.parent / src))
        arr = sitk.GetArrayFromImage(img)
        assert arr.size > 0 and arr.std() > 1, f"{src} is blank"


def test_the_renderings_show_the_surfaces(report):
    """An off-screen render that failed silently is a white square."""
    for src in _images(report):
        if "render_" in src:
            arr = sitk.GetArrayFromImage(sitk.ReadImage(str(report.parent / src)))
            coloured = (arr[..., :3] < 250).any(axis=-1).mean()
            assert coloured > 0.05, f"{src}: only {100 * coloured:.1f} % of the picture shows a surface"


def test_the_report_marks_values_out_of_range(report, phantom_run):
    """The point of the biometrics table is to flag values off the literature."""
    text = report.read_text(encoding="utf-8")
    assert "Biometrics" in text and "Mesh quality" in text, "a table is missing"
    for r in phantom_run["biometrics_rows"]:
        if r["status"] == "out-of-range":
            assert "out of range" in text, "an out-of-range value is not marked"
            break


def test_the_quality_record_comes_first_with_its_flags(phantom_run, phantom_dir, phantom_truth, tmp_path):
    """A reviewer opens the report to know where to look first: which extraction and atlas ran,
    and every compartment outside its adult range, above the pictures."""
    t1 = sitk.ReadImage(str(phantom_dir / "T1.nii.gz"))
    quality = {"brain_extraction": "classical", "atlas": {"name": "test atlas", "brain_dice": 0.93},
               "flags": ["third_ventricle volume 0.3 ml outside 0.45-1.35"]}
    page = write_report(tmp_path, t1, phantom_truth, {}, phantom_run["biometrics_rows"],
                        phantom_run["quality_rows"], run_quality=quality).read_text(encoding="utf-8")
    assert "Quality record" in page and page.index("Quality record") < page.index("Label map on the T1")
    assert "third_ventricle volume 0.3 ml outside 0.45-1.35" in page, "a flag is not shown"
    assert "brain_dice 0.93" in page and "classical" in page, "what ran is not said"
    clean = write_report(tmp_path / "clean", t1, phantom_truth, {}, phantom_run["biometrics_rows"],
                         phantom_run["quality_rows"], run_quality=dict(quality, flags=[]))
    assert "within its reference range" in clean.read_text(encoding="utf-8")


@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium is not installed (apt-get install chromium)")
def test_the_report_renders_in_headless_chromium_with_every_image_loaded(report, tmp_path, output_dir):
    """What a person opens is the page in a browser: every image must load, with no network."""
    probe = report.parent / "probe.html"
    script = ("<script>window.addEventListener('load', function () {"
              "var imgs = Array.from(document.images);"
              "var bad = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); });"
              "document.title = 'IMAGES ' + imgs.length + ' BROKEN ' + bad.length; });</script>")
    probe.write_text(report.read_text(encoding="utf-8").replace("</body>", script + "</body>"))
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files",
           "--virtual-time-budget=5000"]
    dom = subprocess.run(cmd + ["--dump-dom", probe.as_uri()], capture_output=True, text=True, encoding="utf-8", errors="replace", timeout=120)
    title = re.search(r"<title>(IMAGES \d+ BROKEN \d+)</title>", dom.stdout)
    assert title, f"the page did not finish loading in Chromium: {dom.stderr[-500:]}"
    n, broken = map(int, re.findall(r"\d+", title.group(1)))
    assert n >= 5 and broken == 0, f"{broken} of {n} images did not load in Chromium"
    shot = output_dir / "report_screenshot.png"
    subprocess.run(cmd + ["--window-size=1200,1600", f"--screenshot={shot}", report.as_uri()],
                   capture_output=True, text=True, encoding="utf-8", errors="replace", timeout=120)
    assert shot.is_file() and shot.stat().st_size > 10_000, "Chromium took no screenshot of the report"
