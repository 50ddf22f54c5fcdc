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


def _playwright():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return None
    return sync_playwright


@pytest.mark.skipif(CHROMIUM is None or _playwright() is None,
                    reason="headless Chromium or Playwright is not installed (apt-get install chromium; the [test] extra)")
def test_the_interactive_viewer_works_offline_in_a_real_browser(report, output_dir):
    """Teachers and reviewers open report.html on a laptop with no network: NiiVue must draw the
    T1 with its labels and the surfaces in 3D from file:// alone. In headless Chromium with every
    request outside file:// and data: cut off: no page error, no request leaves, the slice and
    3D views are not blank, moving the slice slider changes the slice shown, hiding a surface
    changes the 3D picture."""
    from BrainMeshLib.workflow.viewer import BUNDLE
    if not BUNDLE.is_file():
        pytest.skip("the viewer bundle is not built (scripts/viewer_bundle.sh needs npm)")
    import numpy as np
    from io import BytesIO
    from PIL import Image

    def picture(page, selector):
        return np.asarray(Image.open(BytesIO(page.locator(selector).screenshot())).convert("L"), dtype=float)

    left, errors = [], []
    with _playwright()() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--use-gl=angle", "--use-angle=swiftshader",
                                                                     "--enable-unsafe-swiftshader"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)

            def guard(route):
                if route.request.url.startswith(("file:", "data:")):
                    route.continue_()
                else:
                    left.append(route.request.url)
                    route.abort()
            page.route("**/*", guard)
            page.goto(report.as_uri())
            page.wait_for_function("document.body.dataset.viewer !== undefined", timeout=120_000)
            assert page.evaluate("document.body.dataset.viewer") == "ready", page.evaluate("document.body.dataset.viewer")
            page.wait_for_timeout(500)
            slices, render = picture(page, "#slices"), picture(page, "#render")
            page.locator("#viewer").screenshot(path=str(output_dir / "report_viewer.png"))
            assert slices.std() > 10 and render.std() > 10, "a view of the viewer is blank"
            page.locator("#slice").fill("250")
            page.wait_for_timeout(300)
            moved = picture(page, "#slices")
            assert np.abs(moved - slices).mean() > 2.0, "moving the slice slider did not change the slice shown"
            page.locator("input.mesh").first.uncheck()
            page.wait_for_timeout(300)
            hidden = picture(page, "#render")
            assert np.abs(hidden - render).mean() > 1.0, "hiding a surface did not change the 3D view"
        finally:
            browser.close()
    assert not errors, f"page errors: {errors[:3]}"
    assert not left, f"requests left file://: {left[:3]}"


def test_the_report_folder_stays_small_enough_for_a_laptop(report):
    """The viewer's data (8-bit T1, labels, decimated surfaces) keep the report's folder under
    50 MB; every surface in it has at most viewer.MAX_TRIANGLES triangles."""
    import json
    from BrainMeshLib.workflow.viewer import BUNDLE, MAX_TRIANGLES
    if not BUNDLE.is_file():
        pytest.skip("the viewer bundle is not built (scripts/viewer_bundle.sh needs npm)")
    total = sum(p.stat().st_size for p in report.parent.rglob("*") if p.is_file())
    assert total < 50e6, f"the report folder holds {total / 1e6:.1f} MB"
    text = (report.parent / "report_files" / "viewer_data.js").read_text(encoding="utf-8")
    data = json.loads(text[text.index("{"):text.rindex("}") + 1])
    import base64
    for mesh in data["meshes"]:
        stl = base64.b64decode(mesh["url"].split(",", 1)[1])
        triangles = int.from_bytes(stl[80:84], "little")
        assert 0 < triangles <= MAX_TRIANGLES, f"{mesh['name']}: {triangles} triangles in the viewer"
