"""``ldvtool inspect``: can this rig sense 6 DOF, how well conditioned, what noise to expect."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.calibration_error_options import LikeOption, MotionScaleOption
from ldvtool.cli.common import CalibrationOption, Output, fmt_vec, load_calibration_file
from ldvtool.cli.options import noise_option, positive
from ldvtool.cli.output_options import print_options
from ldvtool.cli.rig_report import (
    DOF_NAMES,
    calibration_error_report,
    sigma_cells,
    sigma_json,
    sigma_table,
    warn_near_degenerate,
)


def _meeting_json(m: Any) -> dict[str, Any]:
    return {
        "point_mm": m.point_mm.tolist(),
        "beam_ids": list(m.beam_ids),
        "spread_mm": m.spread_mm,
        "sigma_mm": m.sigma_mm,
    }


def report_dict(report: Any, rig: Any) -> dict[str, Any]:
    """The ``--json`` form of a :class:`~ldvtool.core.conditions.RigReport`."""
    sigma = sigma_json([report.sigma[name] for name in DOF_NAMES])
    return {
        "beams": report.n_beams,
        "distinct_beams": report.n_distinct_beams,
        "viewpoints": len(report.viewpoints),
        "rank": report.rank,
        "can_sense_6dof": report.can_sense_6dof,
        "conditions": report.conditions,
        "condition_number": report.condition_number,
        "origin": report.origin_mm.tolist(),
        "noise_mm_s": report.noise_mm_s,
        "sigma": sigma,
        "viewpoint_list": [_meeting_json(vp) for vp in report.viewpoints],
        "crossing_list": [_meeting_json(c) for c in report.crossings],
        "ambiguous_beams": list(report.ambiguous),
        "viewpoint_notes": list(report.notes),
        "beam_list": [
            {
                "id": b.id,
                "origin_mm": b.point_mm.tolist(),
                "direction": b.direction.tolist(),
                "viewpoint": report.viewpoint_of(b.id),
            }
            for b in rig.beams
        ],
        "overlapping": [list(p) for p in report.overlapping],
    }


def print_report(out: Output, report: Any, rig: Any, title: str) -> None:
    """Rich tables of beams, viewpoints, conditions, kappa and predicted sigmas."""
    from rich.table import Table

    beams = Table(title=title, title_justify="left")
    beams.add_column("beam", justify="right")
    beams.add_column("origin o_i (mm)")
    beams.add_column("direction l_i")
    beams.add_column("viewpoint", justify="right")
    for b in rig.beams:
        beams.add_row(
            str(b.id),
            fmt_vec(b.point_mm, 1),
            fmt_vec(b.direction, 4),
            str(report.viewpoint_of(b.id) + 1),
        )
    out.print(beams)

    # calibrated lines: how well each group's lines are known where they meet
    shared = [*report.viewpoints, *report.crossings]
    with_sigma = any(m.sigma_mm > 0 for m in shared)
    for title, label, meetings in (
        ("Equivalent viewpoints", "viewpoint", report.viewpoints),
        ("Crossings on the target side (not viewpoints)", "crossing", report.crossings),
    ):
        if not meetings:
            continue
        table = Table(title=title, title_justify="left")
        table.add_column(label, justify="right")
        table.add_column("point (mm)")
        table.add_column("beams")
        table.add_column("spread (mm)", justify="right")
        if with_sigma:
            table.add_column("line 1-sigma (mm)", justify="right")
        for k, m in enumerate(meetings):
            cells = [str(k + 1), fmt_vec(m.point_mm, 1), ", ".join(map(str, m.beam_ids))]
            cells.append(f"{m.spread_mm:.3f}")
            table.add_row(*cells, *([f"{m.sigma_mm:.3f}"] if with_sigma else []))
        out.print(table)

    cond = Table(title="Conditions for 6-DOF sensing (Sec. 2.2.1)", title_justify="left")
    cond.add_column("condition")
    cond.add_column("value", justify="right")
    cond.add_column("result")

    def mark(ok: bool) -> str:
        return "[green]pass[/green]" if ok else "[red]FAIL[/red]"

    cond.add_row(
        "at least six non-overlapping beams", str(report.n_distinct_beams), mark(report.six_beams)
    )
    n_vp = len(report.viewpoints)
    # crossings can leave fewer common points than viewpoints: those bound the rank
    shown = str(n_vp) if report.fewest_points >= n_vp else f"{report.fewest_points} shared"
    cond.add_row("at least three viewpoints", shown, mark(report.three_viewpoints))
    cond.add_row("viewpoints not collinear", "", mark(report.non_collinear))
    cond.add_row("rank of A", str(report.rank), mark(report.rank == 6))
    out.print(cond)

    kappa = report.condition_number
    kappa_text = f"{kappa:.1f}" if math.isfinite(kappa) else "inf"
    out.print(
        f"condition number kappa(A(c)) = [bold]{kappa_text}[/bold]  "
        f"(mm, rad/s; c = {fmt_vec(report.origin_mm, 1)} mm)"
    )
    if report.can_sense_6dof:
        sig = sigma_table(f"Predicted 1-sigma error for {report.noise_mm_s:g} mm/s noise per beam")
        sig.add_row(*sigma_cells([report.sigma[n] for n in DOF_NAMES], digits=4))
        out.print(sig)


@print_options
def inspect(
    calibration: CalibrationOption,
    noise: Annotated[float, noise_option("1-sigma noise of each beam, mm/s.")] = 1.0,
    viewpoint_tol: Annotated[
        float,
        typer.Option(
            "--viewpoint-tol",
            help="Lines passing within this distance (mm) share a viewpoint; lines with a "
            "stored covariance meet within 3 sigma of their own uncertainty instead.",
            callback=positive("mm"),
        ),
    ] = 2.0,
    motion_scale: MotionScaleOption = None,
    like: LikeOption = None,
    *,
    out: Output,
) -> None:
    """Check whether the rig can sense 6 DOF, its conditioning (kappa) and the noise to expect.

    Reports the beams, their equivalent viewpoints (scanners, on the rig's side) and the
    crossings of beams on the target's side, the three conditions of the paper's
    Sec. 2.2.1 each on its own, the rank of A, kappa(A(c)) at the stored origin c, and the
    predicted 1-sigma error of each DOF (deg/s, mm/s) for --noise mm/s per beam; beside it the
    calibration's 1-sigma for a motion of --motion-scale (or --like a recording) and each
    beam's share of it. Exits with status 1 when 6-DOF sensing is impossible.
    """
    from ldvtool.core.conditions import analyse_rig
    from ldvtool.errors import RigError

    cal = load_calibration_file(Path(calibration))
    report = analyse_rig(cal.rig, noise_mm_s=noise, viewpoint_tol_mm=viewpoint_tol)
    print_report(out, report, cal.rig, f"Rig {calibration}: {report.n_beams} beams")
    for note in report.notes:
        out.warn(note)
    extra: dict[str, Any] = {}
    if report.can_sense_6dof:
        noise_sigma = [report.sigma[n] for n in DOF_NAMES]
        extra = calibration_error_report(out, cal, noise_sigma, motion_scale, like)
    if cal.unknown_sections:
        out.print(f"unknown sections, kept as they are: {', '.join(cal.unknown_sections)}")
    unknown = cal.unknown_sections
    out.emit_json({**report_dict(report, cal.rig), "unknown_sections": unknown, **extra})
    if not report.can_sense_6dof:
        failed = ", ".join(report.failed_conditions()) or "the beams are degenerate"
        raise RigError(
            f"{calibration}: this rig cannot sense 6 DOF: "
            f"rank(A) = {report.rank} < 6 (failed: {failed})"
        )
    warn_near_degenerate(out, report)
