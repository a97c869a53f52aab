"""``ldvtool optimize-origin``: the computation origin c* (paper Eqs. 13-14, Sec. 3.4)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.common import (
    CalibrationOption,
    JsonOption,
    Output,
    QuietOption,
    fmt_vec,
    handle_errors,
)
from ldvtool.errors import OptionError, RigError

OBJECTIVES = ("condition", "variance")
METHODS = ("paper", "global")


def parse_triple(
    text: str, option: str, example: str = "1000,1000,3000"
) -> tuple[float, float, float]:
    """``"x,y,z"`` -> three finite floats, or :class:`OptionError` naming the option (with
    ``example``, a value that fits it)."""
    parts = [p for p in text.replace(" ", ",").split(",") if p]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise OptionError(
            f"{option} expects three numbers in mm like {example}, got {text!r}"
        ) from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise OptionError(
            f"{option} expects three finite numbers in mm like {example}, got {text!r}"
        )
    return values[0], values[1], values[2]


def _sigma_dict(sigma: Any) -> dict[str, float]:
    names = ("wx", "wy", "wz", "vx", "vy", "vz")
    out: dict[str, float] = {}
    for k, name in enumerate(names):
        if k < 3:
            out[f"{name}_deg_s"] = math.degrees(float(sigma[k]))
        else:
            out[f"{name}_mm_s"] = float(sigma[k])
    return out


@handle_errors
def optimize_origin(
    calibration: CalibrationOption,
    objective: Annotated[
        str,
        typer.Option(
            "--objective",
            help="What to minimise: 'condition' = kappa(A(c)) (the paper, Eq. 14); 'variance' = "
            "the trace of the predicted covariance of the linear velocity (closed form).",
        ),
    ] = "condition",
    method: Annotated[
        str,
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
        ),
    ] = "1000,1000,3000",
    box_centre: Annotated[
        str,
        typer.Option(
            "--box-centre",
            help="Centre of the sampling box, mm, calibration frame (default: on the camera "
            "axis, spanning z = 0 to 3000 mm).",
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
        typer.Option("--kappa-tol", help="Paper method: stop when kappa changes by less."),
    ] = 10.0,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the origin sampling.", min=0)] = 0,
    noise: Annotated[
        float, typer.Option("--noise", help="1-sigma noise of each beam, mm/s, for the sigmas.")
    ] = 1.0,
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
        typer.Option(
            "--plot",
            help="Write a figure like the paper's Fig. 5 (sampled origins coloured by kappa); "
            ".png or .pdf.",
            dir_okay=False,
        ),
    ] = None,
    json_out: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """Find the computation origin c that minimises kappa(A(c)), or the variance.

    Reports side by side the stored origin, the kappa optimum (--method) and
    the closed-form variance optimum, each with kappa (mm, rad/s), the trace of
    the linear-velocity covariance and the predicted 1-sigma error per DOF
    (deg/s, mm/s) for --noise mm/s per beam. Then writes the optimum of
    --objective as `origin` into the calibration file (atomically, recording
    objective, method and kappa before and after in its provenance), or into
    --out. --dry-run writes nothing.
    """
    import numpy as np

    from ldvtool.core.conditions import analyse_rig
    from ldvtool.core.origin import (
        Box,
        global_method,
        kappa_at,
        paper_method,
        translational_trace,
        variance_optimal_origin,
    )
    from ldvtool.core.solver import predicted_sigma
    from ldvtool.io.calibration import load_calibration, save_calibration

    if objective not in OBJECTIVES:
        raise OptionError(f"--objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    if method not in METHODS:
        raise OptionError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    size = parse_triple(box_size, "--box-size")
    centre = parse_triple(box_centre, "--box-centre", "0,0,1500")
    if min(size) <= 0:
        raise OptionError(f"--box-size must be three positive lengths in mm, got {box_size!r}")
    if not (math.isfinite(noise) and noise > 0):
        raise OptionError(f"--noise must be a positive number of mm/s, got {noise}")
    if not (math.isfinite(kappa_tol) and kappa_tol > 0):
        raise OptionError(f"--kappa-tol must be positive, got {kappa_tol}")
    box = Box(np.array(centre), np.array(size))
    # every output is checked before any work, so that nothing is written when one is bad
    from ldvtool.io.atomic import check_writable
    from ldvtool.io.calibration import check_calibration_output

    if not dry_run:
        if out_path is not None:
            check_calibration_output(out_path, "--out")
        else:
            check_writable(calibration)
    if plot is not None:
        from ldvtool.plots.figures import figure_path

        figure_path(plot)

    cal = load_calibration(Path(calibration))
    rig = cal.rig
    report = analyse_rig(rig)
    if not report.can_sense_6dof:
        failed = ", ".join(report.failed_conditions()) or "the beams are degenerate"
        raise RigError(
            f"{calibration}: this rig cannot sense 6 DOF (rank(A) = {report.rank} < 6, failed: "
            f"{failed}); moving the origin cannot change the rank"
        )
    out = Output(json_out, quiet)

    if method == "paper":
        result = paper_method(rig, box, n_samples=samples or 1000, kappa_tol=kappa_tol, seed=seed)
    else:
        result = global_method(rig, box, n_samples=samples or 4000, n_starts=starts, seed=seed)
    var_opt = variance_optimal_origin(rig, noise)

    candidates = [
        ("stored origin", rig.origin_mm),
        (f"kappa optimum, {method}", result.origin_mm),
        ("variance optimum", var_opt.origin_mm),
    ]
    rows = []
    for label, c in candidates:
        A = rig.matrix(c)
        rows.append(
            {
                "label": label,
                "origin_mm": np.asarray(c, dtype=float).tolist(),
                "kappa": float(kappa_at(rig, c)),
                "trace_cov_v_mm2_s2": translational_trace(rig, c, noise),
                "sigma": _sigma_dict(predicted_sigma(A, noise)),
            }
        )
    chosen = result.origin_mm if objective == "condition" else var_opt.origin_mm
    kappa_before = rows[0]["kappa"]
    kappa_after = float(kappa_at(rig, chosen))

    _print_table(out, rows, 1 if objective == "condition" else 2, noise, calibration)
    evidence = _evidence(result)
    out.print(evidence["text"])
    if method == "global" and result.spread is not None and result.spread.n_agree < 2:
        out.warn(
            "only one start reached the best kappa: the minimum may not be global; "
            "try more --starts or another --box-centre/--box-size"
        )
    out.print(
        f"objective {objective}: origin {fmt_vec(rig.origin_mm, 1)} -> {fmt_vec(chosen, 1)} mm, "
        f"kappa {kappa_before:.1f} -> {kappa_after:.1f}"
    )

    target = Path(out_path) if out_path is not None else Path(calibration)
    written = None
    if not dry_run:
        details = {
            "objective": objective,
            "method": method if objective == "condition" else "closed form",
            "kappa_before": round(kappa_before, 3),
            "kappa_after": round(kappa_after, 3),
            "origin_before_mm": [round(float(x), 6) for x in rig.origin_mm],
            "box_centre_mm": list(centre),
            "box_size_mm": list(size),
            "seed": seed,
        }
        save_calibration(target, rig.with_origin(chosen), cal.document, details=details)
        written = str(target)
        out.print(f"wrote origin to {target}")
    else:
        out.print("dry run: no file written")

    if plot is not None:
        from ldvtool.plots.origin import plot_origin_search

        plot_origin_search(
            result,
            plot,
            variance_origin_mm=var_opt.origin_mm,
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
            "kappa_before": kappa_before,
            "kappa_after": kappa_after,
            "noise_mm_s": noise,
            "candidates": rows,
            "evidence": evidence,
            "box": {"centre_mm": list(centre), "size_mm": list(size)},
            "samples": len(result.sample_kappa),
            "written": written,
            "plot": str(plot) if plot is not None else None,
        }
    )


def _evidence(result: Any) -> dict[str, Any]:
    """How the kappa optimum was reached, as data and as one line of text."""
    import numpy as np

    n = len(result.sample_kappa)
    best_sample = float(np.min(result.sample_kappa))
    if result.spread is None:
        return {
            "best_sample_kappa": best_sample,
            "descent_steps": result.iterations,
            "stop_reason": result.stop_reason,
            "text": (
                f"paper method: best of {n} sampled origins kappa {best_sample:.1f}, then "
                f"{result.iterations} steepest-descent steps to kappa {result.kappa:.1f} "
                f"(stopped: {result.stop_reason})"
            ),
        }
    sp = result.spread
    return {
        "best_sample_kappa": best_sample,
        "starts": sp.n_starts,
        "starts_agreeing": sp.n_agree,
        "agree_spread_mm": sp.agree_spread_mm,
        "local_minima": sp.n_minima,
        "start_kappas": sp.kappas.tolist(),
        "text": (
            f"global method: {sp.n_agree} of {sp.n_starts} starts ended within 0.1 % of the "
            f"best kappa, their descents within {sp.agree_spread_mm:.2g} mm of the optimum; "
            f"{sp.n_minima} distinct local minim{'um' if sp.n_minima == 1 else 'a'} found "
            f"(best of {n} samples: {best_sample:.1f})"
        ),
    }


def _print_table(
    out: Output, rows: list[dict[str, Any]], chosen: int, noise: float, cal: Any
) -> None:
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
    for name in ("wx", "wy", "wz"):
        table.add_row(
            f"sigma {name} (deg/s)", *[f"{r['sigma'][name + '_deg_s']:.4g}" for r in rows]
        )
    for name in ("vx", "vy", "vz"):
        table.add_row(f"sigma {name} (mm/s)", *[f"{r['sigma'][name + '_mm_s']:.4g}" for r in rows])
    out.print(table)
    out.print("* the optimum of --objective; the rotational sigmas do not depend on the origin")
