"""``ldvtool design``: rig planning studies (paper Sec. 2.2.2, Fig. 2)."""

from __future__ import annotations

import math
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.common import JsonOption, Output, QuietOption, fmt_vec, handle_errors
from ldvtool.errors import OptionError

NoiseOption = Annotated[
    float, typer.Option("--noise", help="1-sigma noise of each beam, mm/s, for the sigmas.")
]
PlotOption = Annotated[
    Path | None,
    typer.Option("--plot", help="Write the study's figure (.png or .pdf).", dir_okay=False),
]


def parse_values(
    text: str,
    option: str,
    *,
    integer: bool = False,
    examples: tuple[str, str] = ("6,9,12", "100:1200:100"),
) -> list[float]:
    """``"a,b,c"`` or ``"start:stop:step"`` (stop included) -> numbers, or OptionError naming
    ``option`` (with ``examples``, a list and a range that fit it)."""
    text = text.strip()
    usage = f"numbers like {examples[0]} or start:stop:step like {examples[1]}"
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3:
                raise ValueError
        else:
            parts = []
            values = [float(p) for p in text.replace(" ", ",").split(",") if p]
    except ValueError:
        raise OptionError(f"{option} expects {usage}, got {text!r}") from None
    if parts:
        start, stop, step = parts
        if not all(math.isfinite(v) for v in parts):
            raise OptionError(f"{option} expects finite numbers, got {text!r}")
        if step <= 0:
            raise OptionError(f"{option} {text!r}: the step must be > 0, got {step:g}")
        if stop < start:
            raise OptionError(
                f"{option} {text!r}: the stop ({stop:g}) is below the start ({start:g})"
            )
        n = math.floor((stop - start) / step + 1e-9) + 1
        if n > 10_000:
            raise OptionError(f"{option} {text!r} gives {n} values; at most 10000")
        values = [start + k * step for k in range(n)]
    if not values or not all(math.isfinite(v) for v in values):
        raise OptionError(f"{option} expects finite {usage}, got {text!r}")
    if integer:
        if any(v != int(v) for v in values):
            raise OptionError(f"{option} expects whole numbers, got {text!r}")
        values = [float(int(v)) for v in values]
    return values


def _positive(value: float, option: str, unit: str) -> None:
    if not (math.isfinite(value) and value > 0):
        raise OptionError(f"{option} must be a positive number of {unit}, got {value}")


@contextmanager
def _progress(out: Output, total: int, what: str) -> Any:
    if not out.progress_enabled:
        yield None
        return
    from rich.progress import Progress

    with Progress(transient=True) as bar:
        task = bar.add_task(what, total=total)
        yield lambda n: bar.advance(task, n)


def _sigma_cells(sigma: Any) -> list[str]:
    if not all(math.isfinite(float(s)) for s in sigma):
        return ["-"] * 6
    return [f"{math.degrees(float(s)):.3g}" for s in sigma[:3]] + [
        f"{float(s):.3g}" for s in sigma[3:]
    ]


def _sigma_json(sigma: Any) -> dict[str, float]:
    names = ("wx", "wy", "wz", "vx", "vy", "vz")
    return {
        (f"{n}_deg_s" if k < 3 else f"{n}_mm_s"): (
            math.degrees(float(sigma[k])) if k < 3 else float(sigma[k])
        )
        for k, n in enumerate(names)
    }


@handle_errors
def separation(
    separations: Annotated[
        str,
        typer.Option(
            "--separations",
            "-d",
            help="Viewpoint separations d, mm: a list (300,650) or start:stop:step.",
        ),
    ] = "100:1200:100",
    viewpoints: Annotated[
        int, typer.Option("--viewpoints", help="Viewpoints on the plane z = 0 (>= 2).", min=2)
    ] = 3,
    beams_per_viewpoint: Annotated[
        int, typer.Option("--beams-per-viewpoint", help="Beams from each viewpoint.", min=1)
    ] = 2,
    distance: Annotated[float, typer.Option("--distance", help="Target distance D, mm.")] = 1500.0,
    pattern: Annotated[
        str,
        typer.Option(
            "--pattern",
            help="Target points: 'interleaved' (a ring, point p from viewpoint p mod V), "
            "'grouped' (a ring, consecutive points from one viewpoint) or 'random' (in the disc).",
        ),
    ] = "interleaved",
    radius: Annotated[
        float, typer.Option("--radius", help="Radius of the target pattern, mm.")
    ] = 100.0,
    seed: Annotated[
        int, typer.Option("--seed", help="Seed (random pattern, origin search).", min=0)
    ] = 0,
    noise: NoiseOption = 1.0,
    plot: PlotOption = None,
    json_out: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """kappa against viewpoint separation d, for the paper's Fig. 2(a) layout.

    Viewpoint 1 at [0, 0, 0], viewpoints 2 and 3 on the x and y axes at
    distance d (more viewpoints: at distance d between the x and y axes), each
    sending its beams to fixed points on a target plane at --distance mm. For
    each d: kappa at the optimised origin c* (global search), kappa at the
    frame origin, c*, and the predicted 1-sigma error per DOF at c* (deg/s,
    mm/s) for --noise mm/s per beam.
    """
    from ldvtool.core.design import PATTERNS, Layout, separation_study

    d_values = parse_values(separations, "--separations", examples=("300,650", "100:1200:100"))
    if any(d < 0 for d in d_values):
        raise OptionError(f"--separations must be >= 0 mm, got {separations!r}")
    if pattern not in PATTERNS:
        raise OptionError(f"--pattern must be one of {', '.join(PATTERNS)}, got {pattern!r}")
    _positive(distance, "--distance", "mm")
    _positive(radius, "--radius", "mm")
    _positive(noise, "--noise", "mm/s")
    if plot is not None:
        from ldvtool.plots.figures import figure_path

        figure_path(plot)
    layout = Layout(
        n_viewpoints=viewpoints,
        beams_per_viewpoint=beams_per_viewpoint,
        target_distance_mm=distance,
        pattern=pattern,
        pattern_radius_mm=radius,
        seed=seed,
    )
    out = Output(json_out, quiet)
    with _progress(out, len(d_values), "separation study") as advance:
        study = separation_study(d_values, layout, noise_mm_s=noise, seed=seed, progress=advance)

    from rich.table import Table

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
    sig_table = Table(
        title=f"Predicted 1-sigma error at c* for {noise:g} mm/s per beam", title_justify="left"
    )
    sig_table.add_column("d (mm)", justify="right")
    for name in ("wx", "wy", "wz"):
        sig_table.add_column(f"{name} (deg/s)", justify="right")
    for name in ("vx", "vy", "vz"):
        sig_table.add_column(f"{name} (mm/s)", justify="right")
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
        sig_table.add_row(f"{d:g}", *_sigma_cells(study.sigma[j]))
        rows.append(
            {
                "d_mm": float(d),
                "kappa": k,
                "kappa_frame_origin": kf,
                "origin_mm": study.origin_mm[j].tolist(),
                "starts_agreeing": int(study.n_agree[j]),
                "starts": int(study.n_starts[j]),
                "sigma": _sigma_json(study.sigma[j]),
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
            "plot": str(plot) if plot is not None else None,
        }
    )


@handle_errors
def patterns(
    n_patterns: Annotated[
        int, typer.Option("--patterns", "-n", help="Random patterns per point count.", min=1)
    ] = 10_000,
    points: Annotated[
        str,
        typer.Option(
            "--points",
            help="Points per pattern (each >= 6): a list like 6,9,12 or a range like 6:12:3.",
        ),
    ] = "6,9,12",
    separation_mm: Annotated[
        float, typer.Option("--separation", "-d", help="Viewpoint separation d, mm.")
    ] = 600.0,
    viewpoints: Annotated[
        int, typer.Option("--viewpoints", help="Viewpoints (>= 3); point p from p mod V.", min=3)
    ] = 3,
    distance: Annotated[float, typer.Option("--distance", help="Target distance D, mm.")] = 1500.0,
    radius: Annotated[
        float, typer.Option("--radius", help="Points are uniform in a disc of this radius, mm.")
    ] = 100.0,
    thresholds: Annotated[
        str, typer.Option("--thresholds", help="kappa thresholds for the fractions.")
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
    seed: Annotated[int, typer.Option("--seed", help="Seed of the patterns.", min=0)] = 0,
    noise: NoiseOption = 1.0,
    plot: PlotOption = None,
    json_out: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """The distribution of kappa over random scan patterns (paper Sec. 2.2.2).

    Draws --patterns random patterns of n points uniformly in a disc of
    --radius mm at --distance mm, for each n in --points, with the Fig. 2(a)
    viewpoints at --separation mm. Each pattern's kappa is taken at its own
    optimised origin. Prints the fraction of patterns below each threshold,
    kappa percentiles and the median predicted 1-sigma error per DOF (deg/s,
    mm/s) for --noise mm/s per beam.
    """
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
    _positive(separation_mm, "--separation", "mm")
    _positive(distance, "--distance", "mm")
    _positive(radius, "--radius", "mm")
    _positive(noise, "--noise", "mm/s")
    if plot is not None:
        from ldvtool.plots.figures import figure_path

        figure_path(plot)
    out = Output(json_out, quiet)
    with _progress(out, len(counts), "pattern study") as advance:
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
    from rich.table import Table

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
    sig_table = Table(
        title=f"Median predicted 1-sigma error for {noise:g} mm/s per beam", title_justify="left"
    )
    sig_table.add_column("points", justify="right")
    for name in ("wx", "wy", "wz"):
        sig_table.add_column(f"{name} (deg/s)", justify="right")
    for name in ("vx", "vy", "vz"):
        sig_table.add_column(f"{name} (mm/s)", justify="right")
    fr = study.fractions_below
    pc = study.percentiles()
    med = study.median_sigma
    rows = []
    for j, n in enumerate(study.n_points):
        table.add_row(
            str(int(n)), *[f"{100 * f:.1f} %" for f in fr[j]], *[f"{v:.0f}" for v in pc[j]]
        )
        sig_table.add_row(str(int(n)), *_sigma_cells(med[j]))
        rows.append(
            {
                "points": int(n),
                "fractions_below": {
                    f"{t:g}": float(f) for t, f in zip(study.thresholds, fr[j], strict=True)
                },
                "kappa_percentiles": {"p10": pc[j, 0], "p50": pc[j, 1], "p90": pc[j, 2]},
                "median_sigma": _sigma_json(med[j]),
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
            "plot": str(plot) if plot is not None else None,
        }
    )
