"""Surface polish: the compiled flips, collapses and tangential moves mend bad triangles safely.

The polish runs on every surface of the head right before TetGen, which keeps each surface
triangle: a triangle under 14.5 degrees forces tetrahedra over the radius-edge bound. Here it
runs on a small closed surface with many bad triangles (a ball of 8 mm radius contoured by
marching tetrahedra on a 1 mm grid, vertices jittered by 0.01 mm), once per module, and the
tests check that it mends them without breaking what the meshes must keep.
"""

import numpy as np
import pytest
import vtk

from BrainMeshLib.surfaces import polish as SP
from BrainMeshLib.surfaces.checks import self_intersecting_pairs
from BrainMeshLib.surfaces.arrays import polydata_from_arrays, signed_volume_mm3
from BrainMeshLib.surfaces.contouring import marching_tetrahedra

MIN_ANGLE_DEG = 20.0
MAX_SHIFT_MM = 0.25
SHORT_MM = 0.3
#: the volume-keeping shift along the normals after the sweeps (documented bound, mm)
VOLUME_SHIFT_MM = 0.1


@pytest.fixture(scope="module")
def ball():
    """(points, triangles) of the jittered ball: closed, manifold, outward, self-intersection free."""
    z, y, x = np.mgrid[:24, :24, :24].astype(float)
    field = np.sqrt((z - 11.5) ** 2 + (y - 11.7) ** 2 + (x - 11.3) ** 2) - 8.0
    points, tris = marching_tetrahedra(field, min_abs=0.1)
    points = points + np.random.default_rng(1).normal(0.0, 0.01, points.shape)
    assert len(self_intersecting_pairs(polydata_from_arrays(points, tris))[0]) == 0, \
        "the test surface itself must be clean"
    return points, tris


@pytest.fixture(scope="module")
def seeds(ball):
    points, tris = ball
    bad = (SP.triangle_angles_deg(points, tris).min(axis=1) < MIN_ANGLE_DEG) \
        | (SP._shortest_edges(points, tris) < SHORT_MM)
    return np.flatnonzero(bad)


@pytest.fixture(scope="module")
def swept(ball, seeds):
    """The compiled sweeps alone, every vertex of a bad triangle movable."""
    points, tris = ball
    movable = np.zeros(len(points), dtype=bool)
    movable[tris[seeds].ravel()] = True
    in_play = np.flatnonzero(movable[tris].any(axis=1))
    out = SP.polish_sweeps(points, tris, in_play, movable, min_angle_deg=MIN_ANGLE_DEG,
                           max_shift_mm=MAX_SHIFT_MM, short_mm=SHORT_MM)
    return out, movable


@pytest.fixture(scope="module")
def polished(ball, seeds):
    """The whole patch polish (sweeps, volume-keeping shift), every patch kept."""
    points, tris = ball
    edit = SP._improve_patches(points, tris, seeds, min_angle_deg=MIN_ANGLE_DEG,
                               max_shift_mm=MAX_SHIFT_MM, short_mm=SHORT_MM, rings=1)
    q, f, _ = SP._patched(points, tris, edit, np.ones(edit[5], dtype=bool))
    return q, f


def _angles(points, tris):
    return SP.triangle_angles_deg(points, tris).min(axis=1)


def test_the_polish_raises_the_smallest_angle_and_mends_most_bad_triangles(ball, polished):
    """Every triangle under 14.5 degrees forces a tetrahedron over the radius-edge bound of 2:
    the polish must raise the worst angle and leave few of them."""
    before, after = _angles(*ball), _angles(*polished)
    assert after.min() > before.min(), \
        f"smallest angle {before.min():.2f} -> {after.min():.2f} degrees: it did not rise"
    n0, n1 = int((before < 14.5).sum()), int((after < 14.5).sum())
    assert n1 <= 0.1 * n0, f"triangles under 14.5 degrees {n0} -> {n1}: fewer than 90 % mended"
    m0, m1 = int((before < MIN_ANGLE_DEG).sum()), int((after < MIN_ANGLE_DEG).sum())
    assert m1 <= 0.1 * m0, f"triangles under 20 degrees {m0} -> {m1}: fewer than 90 % mended"
    s0 = int((SP._shortest_edges(*ball) < SHORT_MM).sum())
    s1 = int((SP._shortest_edges(*polished) < SHORT_MM).sum())
    assert s1 <= 0.25 * s0, f"triangles with an edge under {SHORT_MM} mm {s0} -> {s1}"


def test_the_polished_surface_stays_closed_manifold_and_consistently_oriented(polished):
    """TetGen needs a watertight, manifold boundary with every face oriented alike."""
    q, f = polished
    assert SP._edges_manifold(f), "a directed edge is missing its reverse or appears twice"
    fe = vtk.vtkFeatureEdges()
    fe.SetInputData(polydata_from_arrays(q, f))
    fe.BoundaryEdgesOn()
    fe.NonManifoldEdgesOn()
    fe.FeatureEdgesOff()
    fe.ManifoldEdgesOff()
    fe.Update()
    assert fe.GetOutput().GetNumberOfCells() == 0, \
        f"{fe.GetOutput().GetNumberOfCells()} boundary or non-manifold edges (VTK)"
    assert signed_volume_mm3(polydata_from_arrays(q, f)) > 0, "the normals no longer face outward"


def test_the_polished_surface_is_free_of_self_intersections(polished):
    """A self-intersecting surface makes TetGen abort."""
    i, _ = self_intersecting_pairs(polydata_from_arrays(*polished))
    assert len(i) == 0, f"{len(i)} pairs of triangles cross after the polish"


def test_the_sweeps_move_no_vertex_farther_than_max_shift_and_never_a_fixed_one(ball, swept):
    """The surfaces are a gap apart; the moves stay within a bound so that they keep near
    the labels, and patch borders stay put so that a patch can be given back alone."""
    points, tris = ball
    (pts, faces, alive, _, counts), movable = swept
    assert counts["collapses"] > 0 and counts["moves"] > 0, f"the sweeps did nothing: {counts}"
    live = np.unique(faces[alive].ravel())
    shift = np.linalg.norm(pts[live] - points[live], axis=1)
    assert shift.max() <= MAX_SHIFT_MM + 1e-9, \
        f"a vertex moved {shift.max():.3f} mm, over the {MAX_SHIFT_MM} mm bound"
    fixed = ~movable
    assert np.array_equal(pts[fixed], points[fixed]), "a vertex that may not move moved"
    kept = np.flatnonzero(~movable[tris].any(axis=1))
    assert np.array_equal(faces[kept], tris[kept]) and alive[kept].all(), \
        "a face without a movable vertex changed"


def test_the_whole_polish_keeps_every_vertex_near_its_input(ball, polished):
    """Sweeps plus the volume-keeping normal shift stay within max_shift + 0.1 mm."""
    from scipy.spatial import cKDTree
    q, _ = polished
    points, _ = ball
    # vertices keep their order in _patched (the dead ones dropped): match each to its input
    d, _ = cKDTree(points).query(q)
    assert d.max() <= MAX_SHIFT_MM + VOLUME_SHIFT_MM + 1e-9, \
        f"a vertex ended {d.max():.3f} mm from every input vertex"


def test_the_polish_keeps_the_enclosed_volume_within_half_a_percent(ball, polished):
    """The surfaces enclose the label volumes (issue target 3 %): the polish may spend little."""
    v0 = signed_volume_mm3(polydata_from_arrays(*ball))
    v1 = signed_volume_mm3(polydata_from_arrays(*polished))
    assert abs(v1 - v0) <= 0.005 * v0, f"volume {v0:.1f} -> {v1:.1f} mm3 ({(v1 - v0) / v0:+.2%})"


def test_the_manifold_check_catches_a_flipped_or_missing_triangle(ball):
    """polish_to_exact gives a surface back whole when this check fails: it must see a face
    turned the wrong way and a hole."""
    _, tris = ball
    assert SP._edges_manifold(tris), "the clean ball fails the check"
    flipped = tris.copy()
    flipped[7] = flipped[7, ::-1]
    assert not SP._edges_manifold(flipped), "a face turned inside out passed"
    assert not SP._edges_manifold(np.delete(tris, 7, axis=0)), "a surface with a hole passed"
    assert not SP._edges_manifold(np.concatenate([tris, tris[:1]])), "a doubled face passed"


def test_each_mended_patch_can_be_kept_or_given_back_on_its_own(ball, seeds):
    """The stage gives back, one by one, the patches near a problem the exact checks find; if
    two patches shared an edited face (an edge flip between them), keeping one without the
    other would tear the surface, and the whole surface's mending would be lost."""
    points, tris = ball
    edit = SP._improve_patches(points, tris, seeds[::7], min_angle_deg=MIN_ANGLE_DEG,
                               max_shift_mm=MAX_SHIFT_MM, short_mm=SHORT_MM, rings=1)
    n_patches = edit[5]
    assert n_patches >= 20, f"the test needs many separate patches, got {n_patches}"
    rng = np.random.default_rng(3)
    torn = 0
    for trial in range(40):
        accepted = rng.random(n_patches) < 0.5
        _, f, _ = SP._patched(points, tris, edit, accepted)
        torn += not SP._edges_manifold(f)
    for k in range(n_patches):
        accepted = np.zeros(n_patches, dtype=bool)
        accepted[k] = True
        _, f, _ = SP._patched(points, tris, edit, accepted)
        torn += not SP._edges_manifold(f)
    assert torn == 0, f"{torn} of {40 + n_patches} partial acceptances tore the surface open"


def test_no_patch_spans_two_cubes_and_cube_patches_can_be_kept_on_their_own(ball):
    """A cluster of short edges makes one patch of thousands of faces, and one problem the
    exact checks find in it gives back every mend of the cluster (on the 1 mm phantom two such
    patches held half of the white matter's short edges). With patch cubes of 4 mm every
    patch stays in one cube, each can still be kept or given back alone, and most of the
    seeds' vertices stay movable."""
    points, tris = ball
    every = np.arange(len(tris))                    # every face a seed: one patch without cubes
    whole = SP._improve_patches(points, tris, every, min_angle_deg=MIN_ANGLE_DEG,
                                max_shift_mm=MAX_SHIFT_MM, short_mm=SHORT_MM, rings=1)
    assert whole[5] == 1
    movable = SP._split_by_cells(points, tris, np.ones(len(points), dtype=bool), 4.0)
    assert len(tris) > SP.MAX_PATCH_FACES, "the ball must make a large patch"
    assert movable.mean() > 0.6, f"only {100 * movable.mean():.0f} % of the vertices stay movable"
    edit = SP._improve_patches(points, tris, every, min_angle_deg=MIN_ANGLE_DEG,
                               max_shift_mm=MAX_SHIFT_MM, short_mm=SHORT_MM, rings=1,
                               patch_cell_mm=4.0)
    face_patch, n_patches = edit[3], edit[5]
    assert n_patches >= 20
    cube = np.floor(points / 4.0).astype(np.int64)
    for k in range(n_patches):
        verts = np.unique(tris[face_patch == k].ravel())
        inner = verts[movable[verts]]
        assert len(np.unique(cube[inner], axis=0)) == 1, f"patch {k} spans two cubes"
    rng = np.random.default_rng(5)
    for trial in range(20):
        _, f, _ = SP._patched(points, tris, edit, rng.random(n_patches) < 0.5)
        assert SP._edges_manifold(f), "keeping some cube patches tore the surface"


def test_the_ring_of_a_vertex_is_each_of_its_neighbours_once(ball):
    """Collapses keep the surface manifold by the link condition (the common neighbours of
    the edge's two ends are the two opposite vertices), and tangential moves aim at the mean
    of the neighbours: both count on the ring holding every neighbour exactly once."""
    points, tris = ball
    n = len(points)
    fans = [[] for _ in range(n)]
    for f, t in enumerate(tris):
        for x in t:
            fans[x].append(f)
    cap = max(len(v) for v in fans)
    vf = np.full((n, cap), -1, dtype=np.int64)
    cnt = np.array([len(v) for v in fans], dtype=np.int64)
    for x, v in enumerate(fans):
        vf[x, :len(v)] = v
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    wrong = 0
    for x in range(0, n, 7):
        out = np.empty(3 * cap, dtype=np.int64)
        k = SP._ring(tris.astype(np.int64), vf, cnt, x, x, out)
        truth = set(edges[edges[:, 0] == x, 1]) | set(edges[edges[:, 1] == x, 0])
        wrong += k != len(truth) or set(out[:k].tolist()) != truth
    assert wrong == 0, f"{wrong} vertices whose ring is not their set of neighbours, each once"


def _bipyramid(sides: int, radius_mm: float = 10.0, height_mm: float = 10.0):
    """A closed, outward bipyramid: two apices of *sides* faces each (thin triangles)."""
    a = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([radius_mm * np.cos(a), radius_mm * np.sin(a), np.zeros(sides)], axis=1)
    points = np.concatenate([ring, [[0, 0, height_mm], [0, 0, -height_mm]]])
    i, j = np.arange(sides), (np.arange(sides) + 1) % sides
    top, bottom = np.full(sides, sides), np.full(sides, sides + 1)
    tris = np.concatenate([np.stack([i, j, top], axis=1), np.stack([j, i, bottom], axis=1)])
    return points, tris.astype(np.int64)


def test_vertices_beyond_the_face_table_are_frozen_and_the_user_is_warned():
    """A vertex with more faces than the polish's table (VALENCE_CAP) is left as it was: the
    user must learn that part of a surface was not polished, not find it in the mesh."""
    from BrainMeshLib.core.progress import Progress
    sides = SP.VALENCE_CAP + 10
    points, tris = _bipyramid(sides)
    seeds = np.arange(len(tris))
    movable = np.ones(len(points), dtype=bool)
    pts, _, _, mov, counts = SP.polish_sweeps(points, tris, seeds, movable,
                                              min_angle_deg=MIN_ANGLE_DEG, max_shift_mm=1.0)
    assert counts["frozen"] == 2, f"{counts['frozen']} frozen vertices, the two apices expected"
    assert counts["overflows"] == 2 * (sides - SP.VALENCE_CAP), f"table overflows: {counts}"
    assert np.array_equal(pts[sides:], points[sides:]) and not mov[sides:].any(), \
        "an apex beyond the face table moved or stayed movable"
    messages = []
    progress = Progress(lambda stage, f, m: messages.append(m), quiet=True)
    surface = {"bipyramid": polydata_from_arrays(points, tris)}
    SP.polish_to_exact(surface, [], 0.2, 2.0, progress=progress)
    warned = [m for m in messages if m.startswith("warning:") and "bipyramid" in m]
    assert warned and " 2 vertices" in warned[0], \
        f"no warning names the surface and its 2 unpolished vertices: {messages}"
    few = _bipyramid(SP.VALENCE_CAP // 2 - 1)
    messages.clear()
    SP.polish_to_exact({"bipyramid": polydata_from_arrays(*few)}, [], 0.2, 2.0, progress=progress)
    assert not [m for m in messages if m.startswith("warning:")], \
        f"a warning where every vertex fits the table: {messages}"


_FIRST_RUN = """
import json, sys, time
import numpy as np
sys.path.insert(0, {testing!r})
from test_surface_polish import _bipyramid
from BrainMeshLib.surfaces import polish as SP
from BrainMeshLib.core.progress import Progress
from BrainMeshLib.surfaces.arrays import polydata_from_arrays
events = []
progress = Progress(lambda stage, f, m: events.append((time.perf_counter(), m)), quiet=True)
before = SP.kernels_compiled()
for run in range(2):
    t0 = time.perf_counter()
    events.append((t0, "start %d" % run))
    SP.polish_to_exact({{"b": polydata_from_arrays(*_bipyramid(20))}}, [], 0.2, 2.0,
                       progress=progress)
    events.append((time.perf_counter(), "run %d done in %.2f s" % (run, time.perf_counter() - t0)))
print(json.dumps({{"before": before, "after": SP.kernels_compiled(), "events": events}}))
"""


def test_a_first_run_says_it_is_compiling_the_polish_and_later_runs_do_not():
    """The first polish in a fresh process (no numba cache yet) compiles for about 10 s; with
    no message the stage looks hung. The message must come before the compile, once."""
    import json
    import os
    import subprocess
    import sys
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        code = _FIRST_RUN.format(testing=str(Path(__file__).parent))
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    messages = [m for _, m in res["events"]]
    assert not res["before"] and res["after"], \
        f"compiled before the first run {res['before']}, after it {res['after']}: wrong"
    said = [i for i, m in enumerate(messages) if m == SP.COMPILING_MESSAGE]
    done = [i for i, m in enumerate(messages) if m.startswith("run ")]
    assert len(said) == 1 and said[0] < done[0], \
        f"the compile message must come once, before the first run ends: {messages}"
    t_start, t_said, t_done = (res["events"][messages.index(m)][0]
                               for m in ("start 0", SP.COMPILING_MESSAGE, messages[done[0]]))
    assert t_said - t_start < 0.25 * (t_done - t_start), \
        f"the message came late, after most of the compile: {res['events']}"


def test_the_plain_python_fallback_polishes_exactly_as_the_compiled_kernels(monkeypatch):
    """Without numba (a Python where it does not install) the polish runs the same functions
    as plain Python: the surfaces, and so the tetrahedral mesh, must not depend on it."""
    z, y, x = np.mgrid[:12, :12, :12].astype(float)
    field = np.sqrt((z - 5.5) ** 2 + (y - 5.7) ** 2 + (x - 5.3) ** 2) - 3.6
    points, tris = marching_tetrahedra(field, min_abs=0.1)
    points = points + np.random.default_rng(2).normal(0.0, 0.01, points.shape)
    assert len(tris) < 2000, f"{len(tris)} faces: too many for plain Python in a test"
    seeds = np.flatnonzero((SP.triangle_angles_deg(points, tris).min(axis=1) < MIN_ANGLE_DEG)
                           | (SP._shortest_edges(points, tris) < SHORT_MM))

    def polish():
        return SP._improve_patches(points, tris, seeds, min_angle_deg=MIN_ANGLE_DEG,
                                   max_shift_mm=MAX_SHIFT_MM, short_mm=SHORT_MM, rings=1)

    compiled = polish()
    kernels = [n for n, v in vars(SP).items() if hasattr(v, "py_func")]
    if not kernels:
        pytest.skip("numba is not installed: the polish is plain Python already")
    assert "_sweep_patches" in kernels and "_try_collapse" in kernels, kernels
    for n in kernels:                   # each kernel calls the others through the module
        monkeypatch.setattr(SP, n, getattr(SP, n).py_func)
    plain = polish()
    counts = compiled[6]
    assert counts["flips"] and counts["collapses"] and counts["moves"], \
        f"the test surface needs every kind of move: {counts}"
    assert plain[6] == counts, f"moves made: plain Python {plain[6]}, compiled {counts}"
    for name, a, b in zip(("points", "faces", "alive", "face patches", "vertex patches"),
                          compiled[:5], plain[:5]):
        assert np.array_equal(a, b), f"the {name} differ between plain Python and compiled"


_AFTER_SETUP = """
import json, sys
sys.path.insert(0, {module!r})
import numpy as np, SimpleITK as sitk
from BrainMeshLib.surfaces import kernels
from BrainMeshLib.surfaces import polish as surface_polish
from BrainMeshLib.surfaces.extraction import compile_kernels, extract_surfaces
if sys.argv[1] == "setup":
    compile_kernels()
else:       # another label map than the set-up's: a head of three shells at 1.2 mm
    z, y, x = np.mgrid[:40, :44, :40] - np.array([19.5, 21.5, 19.5])[:, None, None, None]
    r = np.sqrt(x ** 2 + y ** 2 + 1.3 * z ** 2)
    lab = np.zeros(r.shape, dtype=np.uint8)
    for radius, value in ((19, 1), (17, 2), (15, 3), (13, 4), (9, 5)):
        lab[r < radius] = value
    lab[(r < 6) & (np.abs(y) > 1.2)] = 6
    image = sitk.GetImageFromArray(lab)
    image.SetSpacing((1.2, 1.2, 1.2))
    extract_surfaces(image)
kernels_of = [o for m in (kernels, surface_polish) for o in vars(m).values()
              if hasattr(o, "signatures") and hasattr(o, "stats")]
print(json.dumps({{"kernels": len(kernels_of),
                  "names": [k.py_func.__module__.split(".")[-1] + "." + k.__name__ for k in kernels_of],
                  "run": sum(bool(k.signatures) for k in kernels_of),
                  "compiled": sum(sum(k.stats.cache_misses.values()) for k in kernels_of),
                  "loaded": sum(sum(k.stats.cache_hits.values()) for k in kernels_of)}}))
"""


def test_the_set_up_compiles_every_kernel_a_later_run_uses():
    """scripts/venv.sh calls surfaces.compile_kernels once, so that a user's first surfaces do
    not spend 15 s compiling: a later process on another label map must load the kernels it
    runs from numba's cache and compile none (numba writes every compile to its cache: the
    cache, children's included, must be left as the set-up wrote it)."""
    import json
    import os
    import subprocess
    import sys
    import tempfile
    from pathlib import Path
    code = _AFTER_SETUP.format(module=str(Path(__file__).resolve().parents[1] / "BrainMeshModule"))

    def cache_files(root):
        return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
                for p in Path(root).rglob("*") if p.is_file()}

    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        res, files = {}, {}
        for step in ("setup", "later"):
            out = subprocess.run([sys.executable, "-c", code, step], env=env, capture_output=True,
                                 text=True, timeout=600)
            assert out.returncode == 0, out.stderr[-2000:]
            res[step] = json.loads(out.stdout.strip().splitlines()[-1])
            files[step] = cache_files(cache)
    assert res["setup"]["compiled"] >= res["setup"]["run"] > 0, res
    # every kernel has machine code in the cache (the remeshing's run in child processes)
    cached_kernels = {Path(name).name.split("-")[0] for name in files["setup"] if name.endswith(".nbc")}
    missing = sorted(set(res["setup"]["names"]) - cached_kernels)
    assert not missing, f"the set-up left these kernels to compile on first use: {missing}"
    assert res["later"]["run"] > 0 and res["later"]["loaded"] >= res["later"]["run"], res
    assert res["later"]["compiled"] == 0 and files["later"] == files["setup"], \
        f"the later run compiled kernels the set-up did not: {res}, " \
        f"new in the cache: {sorted(set(files['later'].items()) - set(files['setup'].items()))}"
