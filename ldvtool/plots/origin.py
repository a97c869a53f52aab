"""Fig. 5-like figure: kappa(A(c)) over sampled origins c, the optimum marked."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

FIGURE_SUFFIXES = (".png", ".pdf")


def figure_path(path: str | Path, option: str = "--plot") -> Path:
    """``path`` as a Path if a figure can be written there: it ends in .png or .pdf
    (:class:`~ldvtool.errors.OptionError` naming ``option`` otherwise) and its folder exists
    and it is not a folder (:func:`~ldvtool.io.atomic.check_writable`). Commands call it before
    any work, so that a bad figure path fails at once and nothing else is written."""
    from ldvtool.io.atomic import check_writable

    p = Path(path)
    if p.suffix.lower() not in FIGURE_SUFFIXES:
        from ldvtool.errors import OptionError

        raise OptionError(
            f"{p}: {option} figures are written as .png or .pdf, got {p.suffix or 'no suffix'!r}"
        )
    check_writable(p)
    return p


def save_figure(fig: Any, path: str | Path, dpi: int = 120) -> Path:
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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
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
        v = np.asarray(variance_origin_mm, dtype=float)
        ax.scatter(
            *v,
            marker="D",
            s=70,
            c="orange",
            edgecolors="black",
            label="variance optimum (closed form)",
            depthshade=False,
            zorder=11,
        )
    if stored_origin_mm is not None:
        s = np.asarray(stored_origin_mm, dtype=float)
        ax.scatter(
            *s,
            marker="o",
            s=70,
            facecolors="none",
            edgecolors="black",
            label="stored origin",
            depthshade=False,
            zorder=12,
        )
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
