"""The bundled example rig (a model of the paper's system), wherever ldvtool is installed."""

from __future__ import annotations

from pathlib import Path

from ldvtool.errors import InputFileError

EXAMPLE_RIG_NAME = "paper_rig.yaml"


def example_rig_path() -> Path:
    """Path of ``paper_rig.yaml``: ``calib_data/`` in a source checkout, else the wheel's copy."""
    package = Path(__file__).resolve().parent.parent
    for candidate in (
        package.parent / "calib_data" / EXAMPLE_RIG_NAME,
        package / "data" / EXAMPLE_RIG_NAME,
    ):
        if candidate.is_file():
            return candidate
    raise InputFileError(
        EXAMPLE_RIG_NAME, "the bundled example rig is missing from this installation"
    )
