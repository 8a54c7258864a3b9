"""The installation file: the documented example reads, bad files name the key, and the twin's
geometry is what its parameters say."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from control import frames
from control.errors import InvalidInput
from server.installation import for_twin, from_file
from sim.twin import TwinParams

DOC = Path(__file__).resolve().parents[2] / "docs" / "installation.md"


def _example() -> str:
    match = re.search(r"```toml\n(.*?)```", DOC.read_text(encoding="utf-8"), re.S)
    assert match is not None
    return match.group(1)


def test_the_documented_example_reads(tmp_path: Path):
    path = tmp_path / "site.toml"
    path.write_text(_example(), encoding="utf-8")
    site = from_file(path)
    assert site.T_flange_tool[2, 3] == pytest.approx(0.142)
    assert site.tip_stylus.tolist() == [0.16, 0.0, 0.0]
    assert (site.coil_tool, site.head_tool, site.stylus_tool) == ("coil", "head", "stylus")


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda text: text.replace("T_tool_marker", "T_tool_markr"), "missing T_tool_marker"),
        (lambda text: text.replace("[0.0, 0.0, 1.0, 0.142]", "[0.0, 0.0, 2.0, 0.142]"), "T_flange"),
        (lambda text: text.replace("tip_stylus", "tip"), "missing tip_stylus"),
        (lambda text: text + "\n[[[", "not TOML"),
    ],
)
def test_a_bad_file_names_the_file_and_the_key(tmp_path: Path, edit, match):
    path = tmp_path / "site.toml"
    path.write_text(edit(_example()), encoding="utf-8")
    with pytest.raises(InvalidInput, match=match):
        from_file(path)


def test_a_missing_file_is_a_clear_error(tmp_path: Path):
    with pytest.raises(InvalidInput, match="installation file"):
        from_file(tmp_path / "nope.toml")


def test_the_twins_geometry_is_its_true_mounting():
    params = TwinParams()
    site = for_twin(params)
    np.testing.assert_allclose(
        site.T_flange_tool @ site.T_tool_marker, params.T_flange_marker, atol=1e-12
    )
    np.testing.assert_allclose(site.T_tool_flange, frames.invert(site.T_flange_tool))
