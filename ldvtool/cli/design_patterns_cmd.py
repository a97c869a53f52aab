"""``ldvtool design patterns``: kappa over random scan patterns (paper Sec. 2.2.2).

The study is :func:`ldvtool.core.design.pattern_study`; this module parses the options and
prints its result.
"""

from __future__ import annotations

from typing import Annotated

import typer

from ldvtool.cli import study_options as st
from ldvtool.cli.options import (
    positive,
    seed_option,
    values_option,
)
from ldvtool.cli.parsing import parse_values
from ldvtool.cli.progress import progress_steps
from ldvtool.cli.rig_report import sigma_cells, sigma_json, sigma_table
from ldvtool.errors import OptionError


@st.study_options
def patterns(
    *,
    n_patterns: Annotated[
        int, typer.Option("--patterns", "-n", help="Random patterns per point count.", min=1)
    ] = 10_000,
    points: Annotated[
        str,
        values_option(
            "--points", "Points per pattern (each >= 6): a list like 6,9,12 or a range like 6:12:3."
        ),
    ] = "6,9,12",
    separation_mm: Annotated[
        float,
        typer.Option(
            "--separation", "-d", help="Viewpoint separation d, mm.", callback=positive("mm")
        ),
    ] = 600.0,
    viewpoints: Annotated[
        int, st.viewpoints_option("Viewpoints (>= 3); point p from p mod V.", 3)
    ] = 3,
    distance: st.DistanceOption = 1500.0,
    radius: Annotated[
        float, st.radius_option("Points are uniform in a disc of this radius, mm.")
    ] = 100.0,
    thresholds: Annotated[
        str, values_option("--thresholds", "kappa thresholds for the fractions.")
    ] = "500,1000",
    refine_steps: Annotated[
        int,
        typer.Option(
            "--refine-iterations",
            help="Batched quasi-Newton iterations on log kappa from each pattern's "
            "variance-optimal origin (0: kappa at the variance-optimal origin).",
            min=0,
        ),
    ] = 25,
    seed: Annotated[int, seed_option("Seed of the patterns.")] = 0,
    shared: st.Study,
) -> None:
    """The distribution of kappa over random scan patterns (paper Sec. 2.2.2).

    Draws --patterns random patterns of n points uniformly in a disc of
    --radius mm at --distance mm, for each n in --points, with the Fig. 2(a)
    viewpoints at --separation mm. Each pattern's kappa is taken at its own
    optimised origin. Prints the fraction of patterns below each threshold,
    kappa percentiles and the median predicted 1-sigma error per DOF (deg/s,
    mm/s) for --noise mm/s per beam.
    """
    from rich.table import Table

    from ldvtool.core.design import pattern_study

    counts = [
        int(v)
        for v in parse_values(points, "--points", integer=True, examples=("6,9,12", "6:12:3"))
    ]
    if any(n < 6 for n in counts):
        raise OptionError(
            f"--points must all be >= 6 (6-DOF sensing needs 6 beams), got {points!r}"
        )
    thr = parse_values(thresholds, "--thresholds", examples=("500,1000", "500:2000:500"))
    if any(t <= 0 for t in thr):
        raise OptionError(f"--thresholds must be positive, got {thresholds!r}")
    out, noise, plot = shared.out, shared.noise_mm_s, shared.plot
    with progress_steps(out, len(counts), "pattern study", "point counts") as advance:
        study = pattern_study(
            n_patterns=n_patterns,
            n_points=counts,
            d_mm=separation_mm,
            n_viewpoints=viewpoints,
            target_distance_mm=distance,
            pattern_radius_mm=radius,
            thresholds=thr,
            noise_mm_s=noise,
            refine_iterations=refine_steps,
            seed=seed,
            progress=advance,
        )
    table = Table(
        title=(
            f"kappa over {n_patterns} random patterns within R = {radius:g} mm at {distance:g} mm, "
            f"d = {separation_mm:g} mm, {viewpoints} viewpoints (kappa at each pattern's "
            "optimised origin)"
        ),
        title_justify="left",
    )
    table.add_column("points", justify="right")
    for t in study.thresholds:
        table.add_column(f"kappa < {t:g}", justify="right")
    for q in ("p10", "median", "p90"):
        table.add_column(f"kappa {q}", justify="right")
    sig_table = sigma_table(f"Median predicted 1-sigma error for {noise:g} mm/s per beam", "points")
    fr = study.fractions_below
    pc = study.percentiles()
    med = study.median_sigma
    rows = []
    for j, n in enumerate(study.n_points):
        table.add_row(
            str(int(n)), *[f"{100 * f:.1f} %" for f in fr[j]], *[f"{v:.0f}" for v in pc[j]]
        )
        sig_table.add_row(str(int(n)), *sigma_cells(med[j]))
        rows.append(
            {
                "points": int(n),
                "fractions_below": {
                    f"{t:g}": float(f) for t, f in zip(study.thresholds, fr[j], strict=True)
                },
                "kappa_percentiles": {"p10": pc[j, 0], "p50": pc[j, 1], "p90": pc[j, 2]},
                "median_sigma": sigma_json(med[j]),
            }
        )
    out.print(table)
    out.print(sig_table)
    if plot is not None:
        from ldvtool.plots.design import plot_patterns

        plot_patterns(study, plot)
        out.print(f"wrote plot {plot}")
    out.emit_json(
        {
            "study": "patterns",
            "patterns": n_patterns,
            "separation_mm": separation_mm,
            "viewpoints": viewpoints,
            "target_distance_mm": distance,
            "pattern_radius_mm": radius,
            "origin": "optimised per pattern (variance-optimal start + batched quasi-Newton)",
            "refine_iterations": refine_steps,
            "seed": seed,
            "noise_mm_s": noise,
            "rows": rows,
            "plot": plot,
        }
    )
