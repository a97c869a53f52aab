"""``ldvtool refine``'s options, one ``Annotated`` alias each, and how its result is printed."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from ldvtool.cli.options import at_least, checked, output_option, positive

if TYPE_CHECKING:
    from ldvtool.cli.common import Output
    from ldvtool.core.refine import ReferenceRefinement

RecordingOption = Annotated[
    Path,
    typer.Option("--recording", help="The beams' recording (.csv or .h5).", dir_okay=False),
]
RefineReferenceOption = Annotated[
    Path,
    typer.Option(
        "--reference",
        help="Reference of the same motion: a twist table in the rig's frame (for example "
        "from ldvtool track), or a tracker's poses, whose frame T_R_W is then fitted with the "
        "lines (its formats: --reference-format).",
    ),
]
RefinedOutputOption = Annotated[
    Path | None, output_option("Write the refined calibration here (default: into -c).")
]
DryRunOption = Annotated[bool, typer.Option("--dry-run", help="Report only; write nothing.")]
MaxOffsetOption = Annotated[
    float | None,
    typer.Option(
        "--max-offset",
        help="Largest clock offset between the two streams, s (default: 1 s, or a fifth of the "
        "streams' overlap when that is less).",
        show_default=False,
        callback=positive("s"),
    ),
]
HoldoutBlockOption = Annotated[
    float,
    typer.Option(
        "--holdout-block",
        help="Every third block of this length (s) is held out of the fit.",
        callback=positive("s"),
    ),
]
WindowOption = Annotated[
    float | None,
    typer.Option(
        "--window",
        help="Smooth the beams over this window (s) with the reference's own filter before "
        "solving (0: interpolate them, unsmoothed); default: the reference file's window_s "
        "(written by ldvtool track; a pose reference's differentiation window), else 0.",
        show_default=False,
        callback=checked(lambda x: math.isfinite(x) and x >= 0, "a number of s >= 0"),
    ),
]
PolyorderOption = Annotated[
    int | None,
    typer.Option(
        "--polyorder",
        help="Degree of the reference's fit that --window matches; default: the reference "
        "file's polyorder, else 2.",
        show_default=False,
        callback=at_least(1),
    ),
]
PriorOption = Annotated[
    bool,
    typer.Option(
        "--prior/--no-prior",
        help="Fit with the calibration's covariance as a prior (MAP; a stated default, with a "
        "warning, for beams without one), or with the motion alone.",
    ),
]


def print_refinement(out: Output, fit: ReferenceRefinement) -> None:
    """The offset (and a tracker's frame), each beam's change with its 1-sigma and what the
    motion added to the prior, and the held-out errors before and after."""
    from rich.table import Table

    from ldvtool.cli.common import fmt_vec
    from ldvtool.core.refine_report import line_sigmas, rms_by_dof

    res, off = fit.result, fit.offset
    out.print(
        f"time offset of the reference: {off.offset_s * 1e3:.3f} ms "
        f"(+/- {off.sigma_s * 1e3:.3f} ms, correlation {off.correlation:.4f})"
    )
    if off.frame is not None and not off.frame.given:
        fr = off.frame
        out.print(
            f"T_R_W fitted with the lines: translation {fmt_vec(fr.translation_mm.tolist(), 2)} "
            f"mm (+/- {fmt_vec(fr.translation_sigma_mm.tolist(), 2)}), rotation +/- "
            f"{fmt_vec([math.degrees(x) for x in fr.rotation_sigma_rad], 4)} deg"
        )
    tab = Table(title="Refined beams", title_justify="left")
    cols = ["beam", "direction change (deg)", "+/- (deg)", "shift (mm)", "+/- (mm)"]
    gain = res.gain
    if gain is not None:
        cols += ["prior/posterior sigma (dir, pos)"]
    for col in cols:
        tab.add_column(col, justify="right")
    for k, b in enumerate(res.rig.beams):
        sd, sp = line_sigmas(res, k)
        row = [f"{res.direction_change_deg[k]:.4f}", f"{sd:.4f}"]
        row += [f"{res.position_change_mm[k]:.3f}", f"{sp:.3f}"]
        if gain is not None:
            row.append(f"{gain[k, :2].mean():.2f}, {gain[k, 2:].mean():.2f}")
        tab.add_row(str(b.id), *row)
    out.print(tab)
    before, after = rms_by_dof(res.rms_before), rms_by_dof(res.rms_after)
    how = (
        f"beams smoothed like it ({fit.window_s * 1e3:.3g} ms window, degree {fit.polyorder})"
        if fit.window_s > 0
        else "beams interpolated, unsmoothed"
    )
    out.print(
        f"held-out twist RMS against the reference, {res.n_holdout} samples, {how}:\n"
        f"  before {fmt_vec(list(before.values()), 3)}"
        f"\n  after  {fmt_vec(list(after.values()), 3)} (deg/s x3, mm/s x3)"
    )


def refinement_details(
    fit: ReferenceRefinement, reference: Path, recording: Path, window_s: float, order: int
) -> dict[str, Any]:
    """The provenance details of the refined calibration file."""
    res = fit.result
    details: dict[str, Any] = {
        "refined_against": str(reference),
        "recording": str(recording),
        "window_s": window_s,
        "polyorder": order,
        "prior": res.prior_sigma is not None,
        "holdout_rms_before": res.rms_before,
        "holdout_rms_after": res.rms_after,
    }
    # the clock offset and the tracker's frame under replay's keys
    details["reference"] = fit.offset.to_dict((window_s, order) if window_s > 0 else None)
    return details
