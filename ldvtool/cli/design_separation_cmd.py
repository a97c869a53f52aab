"""``ldvtool design separation``: kappa against viewpoint separation (paper Fig. 2(a)).

The study is :func:`ldvtool.core.design.separation_study`; this module parses the options and
prints its result.
"""

from __future__ import annotations

import math
from typing import Annotated

import typer

from ldvtool.cli import study_options as st
from ldvtool.cli.common import fmt_vec
from ldvtool.cli.options import (
    DesignPattern,
    seed_option,
    values_option,
)
from ldvtool.cli.parsing import parse_values
from ldvtool.cli.progress import progress_steps
from ldvtool.cli.rig_report import sigma_cells, sigma_json, sigma_table
from ldvtool.errors import OptionError


@st.study_options
def separation(
    *,
    separations: Annotated[
        str,
        values_option(
            "--separations",
            "Viewpoint separations d, mm: a list (300,650) or start:stop:step.",
            "-d",
        ),
    ] = "100:1200:100",
    viewpoints: Annotated[
        int, st.viewpoints_option("Viewpoints on the plane z = 0 (>= 2).", 2)
    ] = 3,
    beams_per_viewpoint: Annotated[
        int, typer.Option("--beams-per-viewpoint", help="Beams from each viewpoint.", min=1)
    ] = 2,
    distance: st.DistanceOption = 1500.0,
    pattern: Annotated[
        DesignPattern,
        typer.Option(
            "--pattern",
            help="Target points: interleaved (a ring, point p from viewpoint p mod V), "
            "grouped (a ring, consecutive points from one viewpoint) or random (in the disc).",
        ),
    ] = "interleaved",
    radius: Annotated[float, st.radius_option("Radius of the target pattern, mm.")] = 100.0,
    seed: Annotated[int, seed_option("Seed (random pattern, origin search).")] = 0,
    shared: st.Study,
) -> None:
    """kappa against viewpoint separation d, for the paper's Fig. 2(a) layout.

    Viewpoint 1 at [0, 0, 0], viewpoints 2 and 3 on the x and y axes at
    distance d (more viewpoints: at distance d between the x and y axes), each
    sending its beams to fixed points on a target plane at --distance mm. For
    each d: kappa at the optimised origin c* (global search), kappa at the
    frame origin, c*, and the predicted 1-sigma error per DOF at c* (deg/s,
    mm/s) for --noise mm/s per beam.
    """
    from rich.table import Table

    from ldvtool.core.design import Layout, separation_study

    d_values = parse_values(separations, "--separations", examples=("300,650", "100:1200:100"))
    if any(d < 0 for d in d_values):
        raise OptionError(f"--separations must be >= 0 mm, got {separations!r}")
    layout = Layout(
        n_viewpoints=viewpoints,
        beams_per_viewpoint=beams_per_viewpoint,
        target_distance_mm=distance,
        pattern=pattern,
        pattern_radius_mm=radius,
        seed=seed,
    )
    out, noise, plot = shared.out, shared.noise_mm_s, shared.plot
    with progress_steps(out, len(d_values), "separation study", "separations") as advance:
        study = separation_study(d_values, layout, noise_mm_s=noise, seed=seed, progress=advance)

    table = Table(
        title=(
            f"kappa against viewpoint separation: {viewpoints} viewpoints x "
            f"{beams_per_viewpoint} beams, target at {distance:g} mm, {pattern} pattern "
            f"R = {radius:g} mm"
        ),
        title_justify="left",
    )
    for col in ("d (mm)", "kappa at c*", "kappa at [0,0,0]", "c* (mm)"):
        table.add_column(col, justify="right")
    sig_table = sigma_table(f"Predicted 1-sigma error at c* for {noise:g} mm/s per beam", "d (mm)")
    rows = []
    for j, d in enumerate(study.d_mm):
        k = float(study.kappa[j])
        kf = float(study.kappa_frame_origin[j])
        table.add_row(
            f"{d:g}",
            f"{k:.1f}" if math.isfinite(k) else "inf",
            f"{kf:.1f}" if math.isfinite(kf) else "inf",
            fmt_vec(study.origin_mm[j], 1) if math.isfinite(k) else "-",
        )
        sig_table.add_row(f"{d:g}", *sigma_cells(study.sigma[j]))
        rows.append(
            {
                "d_mm": float(d),
                "kappa": k,
                "kappa_frame_origin": kf,
                "origin_mm": study.origin_mm[j].tolist(),
                "starts_agreeing": int(study.n_agree[j]),
                "starts": int(study.n_starts[j]),
                "sigma": sigma_json(study.sigma[j]),
            }
        )
    out.print(table)
    out.print(sig_table)
    out.print("kappa in mm with rad/s; 'inf': rank(A) < 6 (fewer than 3 non-collinear viewpoints)")
    if plot is not None:
        from ldvtool.plots.design import plot_separation

        paper_like = (viewpoints, beams_per_viewpoint, distance) == (3, 2, 1500.0)
        plot_separation(study, plot, paper_point=paper_like)
        out.print(f"wrote plot {plot}")
    out.emit_json(
        {
            "study": "separation",
            "layout": {
                "viewpoints": viewpoints,
                "beams_per_viewpoint": beams_per_viewpoint,
                "target_distance_mm": distance,
                "pattern": pattern,
                "pattern_radius_mm": radius,
                "seed": seed,
            },
            "origin": "optimised (global method); kappa_frame_origin at [0, 0, 0]",
            "noise_mm_s": noise,
            "rows": rows,
            "plot": plot,
        }
    )
