"""``ldvtool optimize-origin``: the computation origin c* (paper Eqs. 13-14, Sec. 3.4)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.common import CalibrationOption, Output, fmt_vec
from ldvtool.cli.options import (
    Objective,
    OriginMethod,
    SigmaNoiseOption,
    checked,
    file_option,
    seed_option,
)
from ldvtool.cli.output_options import output_options
from ldvtool.cli.parsing import parse_triple
from ldvtool.cli.rig_report import DOF_NAMES, sigma_json


@output_options
def optimize_origin(
    calibration: CalibrationOption,
    objective: Annotated[
        Objective,
        typer.Option(
            "--objective",
            help="What to minimise: 'condition' = kappa(A(c)) (the paper, Eq. 14); 'variance' = "
            "the trace of the predicted covariance of the linear velocity (closed form).",
        ),
    ] = "condition",
    method: Annotated[
        OriginMethod,
        typer.Option(
            "--method",
            help="How to minimise kappa: 'global' = box sampling, then batched quasi-Newton "
            "descents on log kappa from --starts starts (the best samples, random ones, the "
            "variance optimum and the stored origin), each distinct end point polished by "
            "Nelder-Mead, with the starts' agreement reported; 'paper' = Sec. 3.4 exactly (box "
            "sampling, then steepest descent until kappa changes by less than --kappa-tol).",
        ),
    ] = "global",
    box_size: Annotated[
        str,
        typer.Option(
            "--box-size",
            help="Edges of the box in which origins are sampled, mm (x,y,z; the paper's Fig. 5).",
            metavar="X,Y,Z",
        ),
    ] = "1000,1000,3000",
    box_centre: Annotated[
        str,
        typer.Option(
            "--box-centre",
            help="Centre of the sampling box, mm, calibration frame (default: on the camera "
            "axis, spanning z = 0 to 3000 mm).",
            metavar="X,Y,Z",
        ),
    ] = "0,0,1500",
    samples: Annotated[
        int | None,
        typer.Option(
            "--samples",
            help="Origins sampled in the box (default: 1000 for paper, 4000 for global).",
            min=1,
        ),
    ] = None,
    starts: Annotated[
        int,
        typer.Option("--starts", help="Local searches of the global method (plus 2 fixed).", min=1),
    ] = 10,
    kappa_tol: Annotated[
        float,
        typer.Option(
            "--kappa-tol",
            help="Paper method: stop when kappa changes by less.",
            callback=checked(lambda x: math.isfinite(x) and x > 0, "positive"),
        ),
    ] = 10.0,
    seed: Annotated[int, seed_option("Seed of the origin sampling.")] = 0,
    noise: SigmaNoiseOption = 1.0,
    out_path: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="Write the updated calibration here instead of over -c.",
            dir_okay=False,
        ),
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Compute and report; write no calibration file.")
    ] = False,
    plot: Annotated[
        Path | None,
        file_option(
            "--plot",
            "Write a figure like the paper's Fig. 5 (sampled origins coloured by kappa); "
            ".png or .pdf.",
        ),
    ] = None,
    *,
    out: Output,
) -> None:
    """Find the computation origin c that minimises kappa(A(c)), or the variance.

    Reports side by side the stored origin, the kappa optimum (--method) and
    the closed-form variance optimum, each with kappa (mm, rad/s), the trace of
    the linear-velocity covariance and the predicted 1-sigma error per DOF
    (deg/s, mm/s) for --noise mm/s per beam. Then writes the optimum of
    --objective as origin into the calibration file (atomically, recording
    objective, method and kappa before and after in its provenance), or into
    --out. --dry-run writes nothing.
    """
    import numpy as np

    from ldvtool.cli.common import load_calibration_file
    from ldvtool.core.conditions import analyse_rig
    from ldvtool.core.origin import Box, choose_origin
    from ldvtool.errors import OptionError, RigError
    from ldvtool.io.atomic import check_outputs, check_writable
    from ldvtool.io.calibration import check_calibration_output, save_calibration

    size = parse_triple(box_size, "--box-size")
    centre = parse_triple(box_centre, "--box-centre", "0,0,1500")
    if min(size) <= 0:
        raise OptionError(f"--box-size must be three positive lengths in mm, got {box_size!r}")
    # every output is checked before any work, so that nothing is written when one is bad
    if not dry_run and out_path is not None:
        check_calibration_output(out_path, "--out")
    elif not dry_run:
        check_writable(calibration)
    if plot is not None:
        from ldvtool.plots.figures import figure_path

        figure_path(plot)
    outputs = {"--out": None if dry_run else out_path, "--plot": plot}
    check_outputs(outputs, force=out.force, inputs={"the calibration": calibration})

    cal = load_calibration_file(Path(calibration))
    rig = cal.rig
    report = analyse_rig(rig)
    if not report.can_sense_6dof:
        failed = ", ".join(report.failed_conditions()) or "the beams are degenerate"
        raise RigError(
            f"{calibration}: this rig cannot sense 6 DOF (rank(A) = {report.rank} < 6, failed: "
            f"{failed}); moving the origin cannot change the rank"
        )
    box = Box(np.array(centre), np.array(size))
    choice = choose_origin(
        rig,
        box,
        objective=objective,
        method=method,
        n_samples=samples,
        n_starts=starts,
        kappa_tol=kappa_tol,
        seed=seed,
        noise_mm_s=noise,
    )
    result, chosen = choice.search, choice.origin_mm
    rows: list[dict[str, Any]] = [
        {
            "label": c.label,
            "origin_mm": c.origin_mm.tolist(),
            "kappa": c.kappa,
            "trace_cov_v_mm2_s2": c.trace_cov_v_mm2_s2,
            "sigma": sigma_json(c.sigma),
        }
        for c in choice.candidates
    ]
    _print_table(out, rows, choice.chosen, noise, calibration)
    evidence = result.evidence()
    out.print(evidence["text"])
    if method == "global" and result.spread is not None and result.spread.n_agree < 2:
        out.warn(
            "only one start reached the best kappa: the minimum may not be global; "
            "try more --starts or another --box-centre/--box-size"
        )
    out.print(
        f"objective {objective}: origin {fmt_vec(rig.origin_mm, 1)} -> {fmt_vec(chosen, 1)} mm, "
        f"kappa {choice.kappa_before:.1f} -> {choice.kappa_after:.1f}"
    )

    target = Path(out_path or calibration)
    if dry_run:
        out.print(f"dry run: {target} not written")
    else:
        details = choice.provenance(rig, box, seed)
        save_calibration(target, rig.with_origin(chosen), cal.document, details=details)
        out.print(f"wrote origin to {target}")

    if plot is not None:
        from ldvtool.plots.origin import plot_origin_search

        plot_origin_search(
            result,
            plot,
            variance_origin_mm=choice.variance.origin_mm,
            stored_origin_mm=rig.origin_mm,
            title=f"kappa(A(c)) over origins c: {Path(calibration).name}",
        )
        out.print(f"wrote plot {plot}")

    out.emit_json(
        {
            "calibration": str(calibration),
            "objective": objective,
            "method": method,
            "origin_before_mm": rig.origin_mm.tolist(),
            "origin_after_mm": np.asarray(chosen).tolist(),
            "kappa_before": choice.kappa_before,
            "kappa_after": choice.kappa_after,
            "noise_mm_s": noise,
            "candidates": rows,
            "evidence": evidence,
            "box": {"centre_mm": list(centre), "size_mm": list(size)},
            "samples": len(result.sample_kappa),
            "written": None if dry_run else target,
            "plot": plot,
        }
    )


def _print_table(out: Output, rows: list[Any], chosen: int, noise: float, cal: Any) -> None:
    """The candidate origins side by side: one column each, one row per quantity."""
    from rich.table import Table

    table = Table(
        title=f"Computation origin for {cal} (sigmas for {noise:g} mm/s per beam)",
        title_justify="left",
    )
    table.add_column("")
    for k, row in enumerate(rows):
        table.add_column(row["label"] + (" *" if k == chosen else ""), justify="right")
    table.add_row("c (mm)", *[fmt_vec(r["origin_mm"], 1) for r in rows])
    table.add_row("kappa (mm, rad/s)", *[f"{r['kappa']:.1f}" for r in rows])
    table.add_row("tr Cov v ((mm/s)^2)", *[f"{r['trace_cov_v_mm2_s2']:.4g}" for r in rows])
    for k, name in enumerate(DOF_NAMES):
        unit = "deg/s" if k < 3 else "mm/s"
        key = f"{name}_{unit.replace('/', '_')}"
        table.add_row(f"sigma {name} ({unit})", *[f"{r['sigma'][key]:.4g}" for r in rows])
    out.print(table)
    out.print("* the optimum of --objective; the rotational sigmas do not depend on the origin")
