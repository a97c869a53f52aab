"""The ``ldvtool calibrate --report`` figure: residuals per image, and the rig in 3-D."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ldvtool.plots.figures import figure_path, pyplot, save_figure


def plot_calibration_report(run: Any, rig: Any, path: str | Path) -> None:
    """Write the calibration report figure (PNG or PDF by extension).

    Panels: (a) each spot's distance from its beam's fitted line, mm, per image (rejected spots
    marked); (b) the board's corner reprojection error and the spot-centre uncertainty per
    image, px; (c) a 3-D view, camera frame, mm: the fitted beams over the depth they were
    measured at, the spots, the board outlines, the camera and the equivalent viewpoints.

    Parameters
    ----------
    run:
        A :class:`~ldvtool.calibration.pipeline.CalibrationRun`.
    rig:
        The calibrated rig.
    path:
        Output file.
    """
    from ldvtool.core.conditions import analyse_rig
    from ldvtool.errors import InputFileError

    figure_path(path, "--report")
    plt = pyplot()

    fig = plt.figure(figsize=(14, 9), constrained_layout=True)
    gs = fig.add_gridspec(2, 2, width_ratios=[1.0, 1.2])
    ax_d = fig.add_subplot(gs[0, 0])
    ax_p = fig.add_subplot(gs[1, 0])
    ax3 = fig.add_subplot(gs[:, 1], projection="3d")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    x = 0
    ticks, labels = [], []
    for k, (bid, bc) in enumerate(run.beams.items()):
        col = colours[k % len(colours)]
        f = bc.fit
        idx = np.arange(x, x + len(bc.images))
        used = f.inliers
        ax_d.bar(idx[used], f.distances_mm[used], color=col, label=f"beam {bid}")
        if (~used).any():
            ax_d.bar(
                idx[~used],
                f.distances_mm[~used],
                color="none",
                edgecolor="red",
                hatch="//",
                linewidth=1.2,
            )
        ticks.append(float(idx.mean()))
        labels.append(str(bid))
        x += len(bc.images) + 1
    ax_d.set_xticks(ticks, labels)
    ax_d.set_xlabel("beam (one bar per image)")
    ax_d.set_ylabel("distance of spot from fitted line (mm)")
    ax_d.set_title("(a) spot residuals; hatched red: rejected by the robust fit")
    ax_d.set_yscale("symlog", linthresh=0.1)
    # per-image pixel statistics
    names, rms, sig, colr = [], [], [], []
    beam_ids = list(run.beams)
    for r in run.beam_images:
        if r.pose is None:
            continue
        names.append(r.name)
        rms.append(r.pose.rms_px)
        sig.append(r.spot["sigma_px"] if r.spot else np.nan)
        colr.append(
            colours[beam_ids.index(r.beam) % len(colours)] if r.beam in beam_ids else "grey"
        )
    idx = np.arange(len(names))
    ax_p.bar(idx - 0.2, rms, width=0.4, color=colr, label="board corners RMS")
    ax_p.bar(idx + 0.2, sig, width=0.4, color=colr, alpha=0.45, label="spot centre 1-sigma")
    ax_p.set_xticks(idx, [n.split("/")[-1] for n in names], rotation=90, fontsize=6)
    ax_p.set_ylabel("px")
    ax_p.set_title("(b) per image: corner reprojection RMS (solid), spot-centre sigma (light)")
    ax_p.legend(loc="upper right", fontsize=8)

    # 3-D view, camera frame; plotted as (x, z, -y) so that up is up and depth goes away
    def P(a: Any) -> tuple[Any, Any, Any]:
        a = np.asarray(a).reshape(-1, 3)
        return a[:, 0], a[:, 2], -a[:, 1]

    zmax = 0.0
    for k, (bid, bc) in enumerate(run.beams.items()):
        col = colours[k % len(colours)]
        f = bc.fit
        z1 = float(f.z_range_mm[1]) * 1.1
        zmax = max(zmax, z1)
        ends = np.array([f.point_at_z(0.0), f.point_at_z(z1)])
        ax3.plot(*P(ends), color=col, lw=1.5, label=f"beam {bid}")
        ax3.scatter(*P(bc.points_mm[f.inliers]), color=col, s=12)
        if (~f.inliers).any():
            ax3.scatter(*P(bc.points_mm[~f.inliers]), color="red", marker="x", s=30)
    outline = run.board.outline_mm(1.0)
    for r in run.beam_images:
        if r.pose is None or r.beam not in run.beams:
            continue
        q = outline @ r.pose.R_cam_board.T + r.pose.t_cam_board_mm
        q = np.vstack([q, q[:1]])
        ax3.plot(*P(q), color="grey", lw=0.6, alpha=0.7)
    ax3.scatter(*P(np.zeros(3)), color="black", marker="^", s=60, label="camera")
    try:
        rep = analyse_rig(rig)
        vps = np.array([vp.point_mm for vp in rep.viewpoints])
        if len(vps):
            ax3.scatter(*P(vps), color="black", marker="*", s=80, label="viewpoints")
    except (ValueError, InputFileError):  # pragma: no cover - degenerate rigs
        pass
    ax3.set_xlabel("x (mm)")
    ax3.set_ylabel("z (mm)")
    ax3.set_zlabel("-y (mm)")
    ax3.set_title("(c) beams, spots, board poses, camera and viewpoints (camera frame)")
    ax3.legend(loc="upper left", fontsize=8)
    fig.suptitle(
        f"ldvtool calibrate {run.layout.root}: {len(run.beams)} beams, "
        f"{sum(bc.fit.n_used for bc in run.beams.values())} spots used, "
        f"{len(run.problems())} images skipped"
    )
    save_figure(fig, path, dpi=110)
