"""The replay figure, like the paper's Fig. 8: six velocity panels above six pose panels."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ldvtool.errors import InputFileError

FloatArray = NDArray[np.float64]

#: At most this many points per curve (longer series are decimated for drawing).
MAX_POINTS = 20000

_VEL_LABELS = (
    ("wx", "deg/s"),
    ("wy", "deg/s"),
    ("wz", "deg/s"),
    ("vx", "mm/s"),
    ("vy", "mm/s"),
    ("vz", "mm/s"),
)
_POSE_LABELS = (
    ("rx", "deg"),
    ("ry", "deg"),
    ("rz", "deg"),
    ("x", "mm"),
    ("y", "mm"),
    ("z", "mm"),
)


def _decimate(n: int) -> slice:
    return slice(None, None, max(1, -(-n // MAX_POINTS)))


def plot_replay(
    path: str | os.PathLike[str],
    t_s: FloatArray,
    twist: FloatArray,
    pose: FloatArray,
    truth_twist: FloatArray | None = None,
    truth_pose: FloatArray | None = None,
    title: str = "",
    truth_label: str = "truth",
) -> None:
    """Save the figure (PNG or PDF by extension).

    Parameters
    ----------
    t_s:
        (K,) times, s.
    twist:
        (K, 6) measured twists (rad/s, mm/s); NaN rows are gaps.
    pose:
        (K, 6) integrated pose as rotation vector (rad) and translation (mm).
    truth_twist, truth_pose:
        Optional (K, 6) ground truth on the same times, same units.
    title:
        Figure title.
    truth_label:
        Legend of the comparison curves ("truth", "reference").
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".png", ".pdf"):
        raise InputFileError(path, f"unknown figure type {suffix!r}: use .png or .pdf")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ldvtool.io.atomic import atomic_path

    sl = _decimate(len(t_s))
    t = t_s[sl] - (t_s[0] if len(t_s) else 0.0)
    scale = np.array([180 / np.pi] * 3 + [1.0] * 3)
    fig, axes = plt.subplots(4, 3, figsize=(13, 10), sharex=True, constrained_layout=True)
    for k in range(6):
        ax = axes[k // 3, k % 3]
        name, unit = _VEL_LABELS[k]
        if truth_twist is not None:
            ax.plot(t, truth_twist[sl, k] * scale[k], color="0.3", lw=1.6, label=truth_label)
        ax.plot(t, twist[sl, k] * scale[k], color="tab:blue", lw=0.8, label="measured")
        ax.set_ylabel(f"{name} ({unit})")
        ax.grid(alpha=0.3)
        ax = axes[2 + k // 3, k % 3]
        name, unit = _POSE_LABELS[k]
        if truth_pose is not None:
            ax.plot(t, truth_pose[sl, k] * scale[k], color="0.3", lw=1.6, label=truth_label)
        ax.plot(t, pose[sl, k] * scale[k], color="tab:red", lw=0.8, label="integrated")
        ax.set_ylabel(f"{name} ({unit})")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[2, 0].legend(loc="best", fontsize=8)
    fig.suptitle(title or "Velocity (top) and integrated pose (bottom)")
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format=suffix[1:], dpi=110)
    except OSError as exc:
        raise InputFileError(path, f"cannot write: {exc.strerror or exc}") from exc
    finally:
        plt.close(fig)
