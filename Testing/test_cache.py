"""The stage cache recomputes exactly what depends on a changed input (the review loop's basis)."""

from BrainMeshLib.workflow.cache import StageCache


def _pipeline(out, calls):
    """a.txt -> b.txt -> c.txt, with an independent d.txt from the same source."""
    cache = StageCache(out)
    src = out / "src.txt"

    def stage_b():
        calls.append("b")
        (out / "b.txt").write_text(src.read_text(encoding="utf-8").upper())
        return [out / "b.txt"]

    def stage_c():
        calls.append("c")
        (out / "c.txt").write_text((out / "b.txt").read_text(encoding="utf-8") + "!")
        return [out / "c.txt"]

    def stage_d():
        calls.append("d")
        (out / "d.txt").write_text(str(len(src.read_text(encoding="utf-8"))))
        return [out / "d.txt"]

    cache.run("b", [src], {}, stage_b)
    cache.run("c", [out / "b.txt"], {"bang": 1}, stage_c)
    cache.run("d", [src], {}, stage_d)
    return cache


def test_a_second_run_with_unchanged_inputs_recomputes_nothing(tmp_path):
    """Re-running on a finished folder must be instant and must not rewrite results."""
    (tmp_path / "src.txt").write_text("abc")
    calls = []
    _pipeline(tmp_path, calls)
    assert calls == ["b", "c", "d"]
    calls.clear()
    cache = _pipeline(tmp_path, calls)
    assert calls == [], f"stages re-ran although nothing changed: {calls}"
    assert [s for s, what in cache.log if what == "reused"] == ["b", "c", "d"]


def test_a_changed_input_reruns_its_downstream_only(tmp_path):
    """Editing one input must re-run the stages that read it and what follows, nothing else."""
    (tmp_path / "src.txt").write_text("abc")
    calls = []
    _pipeline(tmp_path, calls)
    (tmp_path / "src.txt").write_text("xyz")  # same length: d's output will be identical
    calls.clear()
    _pipeline(tmp_path, calls)
    assert calls == ["b", "c", "d"]
    assert (tmp_path / "c.txt").read_text(encoding="utf-8") == "XYZ!"


def test_an_upstream_stage_that_rewrites_identical_bytes_does_not_trigger_downstream(tmp_path):
    """Keys hash contents, not times: a re-run that changes nothing stops the cascade."""
    (tmp_path / "src.txt").write_text("abc")
    calls = []
    _pipeline(tmp_path, calls)
    (tmp_path / "src.txt").write_text("ABC")  # b.txt = "ABC" again
    calls.clear()
    _pipeline(tmp_path, calls)
    assert calls == ["b", "d"], f"c re-ran although its input bytes are the same: {calls}"


def test_a_deleted_or_edited_output_is_recomputed(tmp_path):
    """A result the user deleted or overwrote by hand must be rebuilt, not trusted."""
    (tmp_path / "src.txt").write_text("abc")
    calls = []
    _pipeline(tmp_path, calls)
    (tmp_path / "c.txt").unlink()
    (tmp_path / "d.txt").write_text("tampered")
    calls.clear()
    _pipeline(tmp_path, calls)
    assert calls == ["c", "d"]


def test_changed_options_rerun_the_stage(tmp_path):
    (tmp_path / "src.txt").write_text("abc")
    cache = StageCache(tmp_path)
    ran = [cache.run("s", [tmp_path / "src.txt"], {"gap_mm": 0.2}, lambda: []),
           cache.run("s", [tmp_path / "src.txt"], {"gap_mm": 0.2}, lambda: []),
           cache.run("s", [tmp_path / "src.txt"], {"gap_mm": 0.3}, lambda: [])]
    assert ran == [True, False, True]
