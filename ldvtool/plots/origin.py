"""Fig. 5-like figure: kappa(A(c)) over sampled origins c, the optimum marked."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ldvtool.plots.figures import figure_path, pyplot, save_figure


def plot_origin_search(
    result: Any,
    path: str | Path,
    *,
    variance_origin_mm: ArrayLike | None = None,
    stored_origin_mm: ArrayLike | None = None,
    title: str = "kappa(A(c)) over origins c",
) -> Path:
    """Scatter the sampled origins in 3-D, coloured by kappa on a log scale; mark the optima.

    Parameters
    ----------
    result:
        An :class:`~ldvtool.core.origin.OriginResult` (``samples_mm`` (M, 3) mm,
        ``sample_kappa`` (M,), ``origin_mm`` (3,) mm, ``path_mm`` (K, 3) mm).
    path:
        Output file, ``.png`` or ``.pdf``.
    variance_origin_mm, stored_origin_mm:
        (3,) further origins to mark, mm.
    title:
        Figure title.

    Returns
    -------
    The path written. Axes are the calibration frame's x, y, z in mm.
    """
    out = figure_path(path)
    plt = pyplot()
    from matplotlib.colors import LogNorm

    pts = np.asarray(result.samples_mm, dtype=float)
    k = np.asarray(result.sample_kappa, dtype=float)
    finite = np.isfinite(k)
    fig = plt.figure(figsize=(8.0, 6.5))
    ax = fig.add_subplot(projection="3d", computed_zorder=False)
    order = np.argsort(-k[finite])  # best drawn last, on top
    sc = ax.scatter(
        pts[finite][order, 0],
        pts[finite][order, 1],
        pts[finite][order, 2],
        c=k[finite][order],
        norm=LogNorm(vmin=float(np.min(k[finite])), vmax=float(np.max(k[finite]))),
        cmap="viridis_r",
        s=6,
        alpha=0.6,
        depthshade=False,
        zorder=1,
    )
    c = np.asarray(result.origin_mm, dtype=float)
    ax.scatter(
        *c,
        marker="*",
        s=260,
        c="red",
        edgecolors="black",
        label=(
            f"kappa optimum ({result.method}): kappa {result.kappa:.1f}\n"
            f"c* = [{c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}] mm"
        ),
        depthshade=False,
        zorder=10,
    )
    path_mm = np.asarray(getattr(result, "path_mm", np.zeros((0, 3))), dtype=float)
    if len(path_mm) > 1:
        ax.plot(
            path_mm[:, 0],
            path_mm[:, 1],
            path_mm[:, 2],
            "r-",
            lw=1.5,
            label="steepest descent",
            zorder=9,
        )
    if variance_origin_mm is not None:
        _mark(ax, variance_origin_mm, "variance optimum (closed form)", 11, marker="D", c="orange")
    if stored_origin_mm is not None:
        _mark(ax, stored_origin_mm, "stored origin", 12, marker="o", facecolors="none")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(title)
    ax.view_init(elev=20, azim=-60)
    cb = fig.colorbar(sc, ax=ax, shrink=0.7, pad=0.1)
    cb.set_label("kappa(A(c)) (mm, rad/s; log scale)")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, out)


def _mark(ax: Any, point_mm: ArrayLike, label: str, zorder: int, **style: Any) -> None:
    """One further origin (3,) mm, drawn above the samples with a black edge."""
    p = np.asarray(point_mm, dtype=float)
    ax.scatter(*p, s=70, edgecolors="black", label=label, depthshade=False, zorder=zorder, **style)
