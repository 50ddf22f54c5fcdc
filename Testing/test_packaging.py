"""Packaging metadata a user's `pip install` and the Slicer Extensions Index rely on."""

import pathlib
import re
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_the_licence_is_an_spdx_expression_with_its_text_shipped():
    """setuptools drops the old `license = {text = ...}` table (deprecated, unsupported from
    2027-02-18), and a wheel without the licence text may not be redistributed under
    BSD-3-Clause: the licence must be an SPDX expression whose file exists and is shipped."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    meta = project["project"]
    assert isinstance(meta.get("license"), str), "project.license must be an SPDX string, not a table"
    assert meta["license"] == "BSD-3-Clause", f"licence {meta['license']!r} is not the project's BSD-3-Clause"
    files = meta.get("license-files", [])
    assert files, "project.license-files does not name the licence text"
    for name in files:
        text = (ROOT / name).read_text()
        assert "Redistribution and use in source and binary forms" in text, f"{name} is not the BSD licence text"
    req = " ".join(project["build-system"]["requires"])
    version = re.search(r"setuptools>=(\d+)", req)
    assert version and int(version.group(1)) >= 77, "PEP 639 licence fields need setuptools >= 77"
