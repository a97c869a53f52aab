"""Rig planning figures: kappa against viewpoint separation (Fig. 2(b)-like), kappa histograms."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ldvtool.plots.figures import figure_path, pyplot, save_figure


def plot_separation(study: Any, path: str | Path, *, paper_point: bool = True) -> Path:
    """kappa against d (a :class:`~ldvtool.core.design.SeparationStudy`), log scale.

    Shows kappa at the optimised origin and at the frame origin, and (``paper_point``) the
    paper's design point (d = 650 mm, kappa about 550) for comparison when the layout is the
    paper's. Returns the path written (``.png`` or ``.pdf``).
    """
    out = figure_path(path)
    plt = pyplot()

    d = np.asarray(study.d_mm, dtype=float)
    fig, ax = plt.subplots(figsize=(7.0, 4.5))
    ok = np.isfinite(study.kappa)
    ax.plot(d[ok], study.kappa[ok], "o-", label="at the optimised origin c* (Eq. 14)")
    okf = np.isfinite(study.kappa_frame_origin)
    ax.plot(
        d[okf],
        study.kappa_frame_origin[okf],
        "s--",
        alpha=0.6,
        label="at the frame origin [0, 0, 0]",
    )
    if paper_point:
        ax.plot([650.0], [550.0], "r*", ms=14, label="paper: d = 650 mm, kappa about 550")
    ax.set_yscale("log")
    ax.set_xlabel("viewpoint separation d (mm)")
    ax.set_ylabel("kappa (mm, rad/s)")
    lay = study.layout
    ax.set_title(
        f"{lay.n_viewpoints} viewpoints x {lay.beams_per_viewpoint} beams, target at "
        f"{lay.target_distance_mm:g} mm, {lay.pattern} pattern R = {lay.pattern_radius_mm:g} mm",
        fontsize=10,
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, out)


def plot_patterns(study: Any, path: str | Path) -> Path:
    """Histograms of kappa over random patterns (a :class:`~ldvtool.core.design.PatternStudy`).

    One step histogram per point count, log-spaced bins, the thresholds as vertical lines.
    Returns the path written (``.png`` or ``.pdf``).
    """
    out = figure_path(path)
    plt = pyplot()

    k = np.asarray(study.kappa, dtype=float)
    finite = k[np.isfinite(k)]
    lo = max(float(np.min(finite)), 1.0)
    hi = float(np.percentile(finite, 99.5))
    bins = np.geomspace(lo, max(hi, lo * 1.01), 60)
    fig, ax = plt.subplots(figsize=(7.0, 4.5))
    fr = study.fractions_below
    for j, n in enumerate(study.n_points):
        label = f"{n} points: " + ", ".join(
            f"{100 * fr[j, t]:.1f} % < {thr:g}" for t, thr in enumerate(study.thresholds)
        )
        ax.hist(k[j][np.isfinite(k[j])], bins=list(bins), histtype="step", lw=1.5, label=label)
    for thr in study.thresholds:
        ax.axvline(thr, color="grey", ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_xlabel("kappa at the optimised origin (mm, rad/s)")
    ax.set_ylabel("patterns")
    ax.set_title(
        f"{k.shape[1]} random patterns within R = {study.pattern_radius_mm:g} mm at "
        f"{study.target_distance_mm:g} mm, d = {study.d_mm:g} mm",
        fontsize=10,
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, out)
