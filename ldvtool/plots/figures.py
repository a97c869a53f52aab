"""What every figure shares: the output path check, matplotlib, the atomic save, the labels.

Figures are PNG or PDF, chosen by the file's suffix. Commands call :func:`figure_path` before
any work, so that a bad figure path fails at once and nothing else is written; the plotting
functions draw on :func:`pyplot` (matplotlib with the Agg backend, imported only then) and end
with :func:`save_figure`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

FIGURE_SUFFIXES = (".png", ".pdf")

#: The twist's components with their display units (w shown in deg/s).
TWIST_LABELS: tuple[tuple[str, str], ...] = (
    ("wx", "deg/s"),
    ("wy", "deg/s"),
    ("wz", "deg/s"),
    ("vx", "mm/s"),
    ("vy", "mm/s"),
    ("vz", "mm/s"),
)
#: A pose as rotation vector and translation, with display units (rotation shown in deg).
POSE_LABELS: tuple[tuple[str, str], ...] = (
    ("rx", "deg"),
    ("ry", "deg"),
    ("rz", "deg"),
    ("x", "mm"),
    ("y", "mm"),
    ("z", "mm"),
)


def figure_path(path: str | os.PathLike[str], option: str = "--plot") -> Path:
    """``path`` as a Path if a figure can be written there: it ends in .png or .pdf
    (:class:`~ldvtool.errors.OptionError` naming ``option`` otherwise) and its folder exists
    and it is not a folder (:func:`~ldvtool.io.atomic.check_writable`)."""
    from ldvtool.io.atomic import check_writable

    p = Path(path)
    if p.suffix.lower() not in FIGURE_SUFFIXES:
        from ldvtool.errors import OptionError

        raise OptionError(
            f"{p}: {option} figures are written as .png or .pdf, got {p.suffix or 'no suffix'!r}"
        )
    check_writable(p)
    return p


def pyplot() -> Any:
    """``matplotlib.pyplot``, drawing off screen (the Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike[str], dpi: int = 120) -> Path:
    """Write a matplotlib figure atomically (format from the suffix) and close it."""
    import matplotlib.pyplot as plt

    from ldvtool.errors import InputFileError
    from ldvtool.io.atomic import atomic_path

    out = Path(path)
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, dpi=dpi, format=out.suffix.lstrip(".").lower() or "png")
    except (OSError, ValueError) as exc:
        raise InputFileError(
            out, f"cannot write the figure: {getattr(exc, 'strerror', None) or exc}"
        ) from None
    finally:
        plt.close(fig)
    return out
