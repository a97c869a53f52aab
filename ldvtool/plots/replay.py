"""The replay figure, like the paper's Fig. 8: six velocity panels above six pose panels."""

from __future__ import annotations

import os

import numpy as np

from ldvtool._arrays import FloatArray
from ldvtool.plots.figures import POSE_LABELS, TWIST_LABELS, figure_path, pyplot, save_figure

#: At most this many points per curve (longer series are decimated for drawing).
MAX_POINTS = 20000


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
    out = figure_path(path)
    plt = pyplot()

    sl = _decimate(len(t_s))
    t = t_s[sl] - (t_s[0] if len(t_s) else 0.0)
    scale = np.array([180 / np.pi] * 3 + [1.0] * 3)
    fig, axes = plt.subplots(4, 3, figsize=(13, 10), sharex=True, constrained_layout=True)

    def panel(
        row: int,
        k: int,
        label: tuple[str, str],
        curve: tuple[FloatArray, str, str],
        truth: FloatArray | None,
    ) -> None:
        ax = axes[row + k // 3, k % 3]
        values, colour, name = curve
        if truth is not None:
            ax.plot(t, truth[sl, k] * scale[k], color="0.3", lw=1.6, label=truth_label)
        ax.plot(t, values[sl, k] * scale[k], color=colour, lw=0.8, label=name)
        ax.set_ylabel(f"{label[0]} ({label[1]})")
        ax.grid(alpha=0.3)

    for k in range(6):
        panel(0, k, TWIST_LABELS[k], (twist, "tab:blue", "measured"), truth_twist)
        panel(2, k, POSE_LABELS[k], (pose, "tab:red", "integrated"), truth_pose)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[2, 0].legend(loc="best", fontsize=8)
    fig.suptitle(title or "Velocity (top) and integrated pose (bottom)")
    save_figure(fig, out, dpi=110)
