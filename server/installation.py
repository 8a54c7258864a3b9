"""The installation's fixed geometry: coil on the flange, marker on the coil, stylus tip.

These are CAD or calibration constants of one site, not per-session results:

* ``T_flange_tool``: the coil's TCP (centre of the coil floor, tool +z into the head) in the
  flange frame (the coil holder's CAD);
* ``T_tool_marker``: the coil marker in the tool frame from CAD (the paper's single-sample
  calibration needs it, SPEC §1; the multi-pose calibration measures it instead);
* ``tip_stylus``: the stylus tip in the stylus tool frame (the stylus's own calibration);
* the tracker's tool names.

On the twin they come from the twin's parameters (:func:`for_twin`); on real hardware from a
TOML file named by ``COILPILOT_INSTALLATION_FILE`` (:func:`from_file`, format in
docs/installation.md).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from control import frames
from control.arrays import Transform, Vec3, as_vec3
from control.errors import InvalidInput
from sim.twin import TwinParams


@dataclass(frozen=True)
class Installation:
    """One site's fixed geometry (module docstring); (4, 4) transforms [m]."""

    T_flange_tool: Transform
    T_tool_marker: Transform
    tip_stylus: Vec3
    coil_tool: str = "coil"
    head_tool: str = "head"
    stylus_tool: str = "stylus"

    def __post_init__(self) -> None:
        for name in ("T_flange_tool", "T_tool_marker"):
            object.__setattr__(self, name, frames.validate_transform(getattr(self, name), name))
        object.__setattr__(self, "tip_stylus", as_vec3(self.tip_stylus, "tip_stylus"))
        for name in ("coil_tool", "head_tool", "stylus_tool"):
            value = getattr(self, name)
            if not isinstance(value, str) or not 1 <= len(value) <= 64:
                raise InvalidInput(f"{name} must be a tool name of 1-64 characters, got {value!r}")

    @property
    def T_tool_flange(self) -> Transform:  # noqa: N802 (frame names read like the math)
        """(4, 4) the flange in the tool frame."""
        return frames.invert(self.T_flange_tool)

    def as_json(self) -> dict[str, Any]:
        """JSON-ready (lists) for the API."""
        return {
            "T_flange_tool": self.T_flange_tool.tolist(),
            "T_tool_marker": self.T_tool_marker.tolist(),
            "tip_stylus": self.tip_stylus.tolist(),
            "coil_tool": self.coil_tool,
            "head_tool": self.head_tool,
            "stylus_tool": self.stylus_tool,
        }


def for_twin(params: TwinParams) -> Installation:
    """The twin's geometry: what its CAD would say (the true mountings)."""
    T_flange_tool = params.scene.coil.T_flange_tool
    return Installation(
        T_flange_tool=T_flange_tool,
        T_tool_marker=frames.invert(T_flange_tool) @ params.T_flange_marker,
        tip_stylus=np.array(params.polaris.tip_stylus_m),
    )


def _matrix(table: dict[str, Any], key: str, path: Path) -> Transform:
    if key not in table:
        raise InvalidInput(f"{path}: missing {key} (a 4x4 matrix, metres)")
    try:
        value = np.array(table[key], dtype=float)
    except (TypeError, ValueError):
        raise InvalidInput(f"{path}: {key} must be a 4x4 list of numbers") from None
    return frames.validate_transform(value, f"{path}: {key}")


def from_file(path: Path) -> Installation:
    """Read an installation TOML file (docs/installation.md).

    Raises:
        InvalidInput: the file is missing, not TOML, or a value is missing or invalid (the
            message names the file and the key).
    """
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InvalidInput(f"installation file {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise InvalidInput(f"installation file {path} is not TOML: {exc}") from None
    tools = table.get("tools", {})
    if not isinstance(tools, dict):
        raise InvalidInput(f"{path}: [tools] must be a table of tool names")
    if "tip_stylus" not in table:
        raise InvalidInput(f"{path}: missing tip_stylus ([x, y, z] in the stylus frame, metres)")
    return Installation(
        T_flange_tool=_matrix(table, "T_flange_tool", path),
        T_tool_marker=_matrix(table, "T_tool_marker", path),
        tip_stylus=as_vec3(table["tip_stylus"], f"{path}: tip_stylus"),
        coil_tool=str(tools.get("coil", "coil")),
        head_tool=str(tools.get("head", "head")),
        stylus_tool=str(tools.get("stylus", "stylus")),
    )
