"""``ldvtool refine``: refine every beam's line against a reference motion.

The work is :func:`ldvtool.core.refine.refine_against_reference`; this module reads the
files, prints the result and writes the refined calibration.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli import reference_options as ro
from ldvtool.cli.common import (
    CalibrationOption,
    JsonOption,
    Output,
    QuietOption,
    fmt_vec,
    reference_smoothing,
)
from ldvtool.cli.options import ForceOption, at_least, checked, output_option, positive


def refine(
    calibration: CalibrationOption,
    recording: Annotated[
        Path,
        typer.Option("--recording", help="The beams' recording (.csv or .h5).", dir_okay=False),
    ],
    reference: Annotated[
        Path,
        typer.Option(
            "--reference",
            help="Reference of the same motion: a twist table (for example from ldvtool track) "
            "or a tracker's poses (see --reference-format).",
        ),
    ],
    reference_format: ro.ReferenceFormatOption = "auto",
    reference_topic: ro.ReferenceTopicOption = None,
    reference_columns: ro.ReferenceColumnsOption = None,
    reference_frame: ro.ReferenceFrameOption = None,
    output: Annotated[
        Path | None, output_option("Write the refined calibration here (default: into -c).")
    ] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Report only; write nothing.")] = False,
    max_offset: Annotated[
        float | None,
        typer.Option(
            "--max-offset",
            help="Largest clock offset between the two streams, s (default: 1 s, or a fifth "
            "of the streams' overlap when that is less).",
            show_default=False,
            callback=positive("s"),
        ),
    ] = None,
    holdout_block: Annotated[
        float,
        typer.Option(
            "--holdout-block",
            help="Every third block of this length (s) is held out of the fit.",
            callback=positive("s"),
        ),
    ] = 1.0,
    window: Annotated[
        float | None,
        typer.Option(
            "--window",
            help="Smooth the beams over this window (s) with the reference's own filter before "
            "solving (0: interpolate them, unsmoothed); default: the reference file's window_s "
            "(written by ldvtool track), else 0.",
            show_default=False,
            callback=checked(lambda x: math.isfinite(x) and x >= 0, "a number of s >= 0"),
        ),
    ] = None,
    polyorder: Annotated[
        int | None,
        typer.Option(
            "--polyorder",
            help="Degree of the reference's fit that --window matches; default: the "
            "reference file's polyorder, else 2.",
            show_default=False,
            callback=at_least(1),
        ),
    ] = None,
    force: ForceOption = False,
    json_out: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """Refine every beam's line (4 parameters each) so that the recording matches the reference.

    The reference is first aligned in time by cross-correlating the beam values the recording
    and the reference imply. Each beam's value at the reference's times is then its samples
    smoothed with the filter the reference itself went through (a local polynomial fit of degree
    --polyorder over --window s, as ldvtool track differentiates the poses), so that both
    streams have the same bandwidth and the beam noise, which no calibration removes, does not
    hide the calibration error. The fit minimises, by nonlinear least squares, the difference
    between these values and the beam values predicted from the reference twist, starting from
    the chessboard calibration, the residuals whitened by their covariance across the beams (the
    noise of both streams together, estimated from the data over a few passes), with a residual
    clock offset fitted alongside so that a timing error is not absorbed into the lines.
    Uncertainties allow for the residuals' correlation in time. Reports each line's change with
    its uncertainty, the offset, and the twist errors against the reference before and after on
    data held out of the fit (every third --holdout-block), with warnings for DOFs whose
    held-out error grew and for lines the motion determines less well than the chessboard did.
    Writes into the calibration file (or -o) unless --dry-run, or unless the held-out error
    grew over the six DOFs (then nothing is written, exit 1).
    """
    from ldvtool.cli.common import load_calibration_file, print_warnings
    from ldvtool.core.reference import AlignmentError
    from ldvtool.core.refine import (
        RefineError,
        UncoveredWindowError,
        refine_against_reference,
        refine_warnings,
        with_refinement_stats,
        worse_ratio,
    )
    from ldvtool.core.timing import TimingError, checked_timing
    from ldvtool.errors import InputFileError, OptionError, RecordingError, RigError
    from ldvtool.io.atomic import check_outputs
    from ldvtool.io.calibration import check_calibration_output, save_calibration
    from ldvtool.io.recording import RecordingReader

    out = Output(json_out, quiet)
    if not dry_run:  # -c itself is updated in place, atomically
        check_calibration_output(output if output is not None else calibration)
        inputs = {"the calibration": calibration, "the recording": recording}
        check_outputs([output], force=force, inputs={**inputs, "--reference": reference})
    cal = load_calibration_file(calibration)
    rig = cal.rig
    reader = RecordingReader(recording, known_ids=rig.ids)
    print_warnings(reader.warnings)
    samples, meta = reader.read_all(), reader.metadata
    how = ro.reference_how(reference, reference_format, reference_topic, reference_columns)
    ref, ref_meta = ro.read_reference_option(out, reference, how, meta, reference_frame)
    stated_s, stated_order = reference_smoothing(ref_meta, reference)
    window_s = window if window is not None else stated_s
    order = polyorder if polyorder is not None else stated_order
    if window is None and window_s == 0:
        out.warn(
            f"{reference} does not state its fitting window (window_s): the beams are not "
            "smoothed like it; give --window"
        )
    try:
        (mode, rate), mismatch = checked_timing(meta, cal.acquisition, samples, rig.n_beams)
    except TimingError as exc:
        raise RecordingError(recording, str(exc)) from None
    if mismatch is not None:
        out.warn(f"{recording}: {mismatch.message}")
    try:
        fit = refine_against_reference(
            rig,
            samples,
            ref,
            mode=mode,
            rate_hz=rate,
            max_offset_s=max_offset,
            holdout_block_s=holdout_block,
            window_s=window_s,
            polyorder=order,
        )
    except AlignmentError as exc:
        raise InputFileError(reference, str(exc)) from None
    except UncoveredWindowError as exc:
        raise OptionError(f"--window {window_s:g} s: {exc}") from None
    except RefineError as exc:
        why = f" (with --window {window_s:g} s)" if window is not None else ""
        raise RigError(f"{reference}{why}: {exc}") from None
    res = fit.result
    _print(out, fit)
    smoothing = None
    if window is not None and stated_s > 0 and not math.isclose(window_s, stated_s):
        smoothing = (
            f"the beams were smoothed over {window_s:g} s (--window), the reference over "
            f"{stated_s:g} s"
        )
    warnings = refine_warnings(rig, res, smoothing)
    for message in warnings:
        out.warn(message)
    target = output if output is not None else Path(calibration)
    written = None
    if not dry_run:
        if (worse := worse_ratio(res)) > 1.0:
            raise RigError(
                f"{target}: not written: the refined lines fit the held-out data worse than "
                f"the calibration (error {worse:.3g} times as large, over the six DOFs); see "
                "the figures above"
            )
        save_calibration(
            target,
            with_refinement_stats(res, str(reference)),
            cal.document,
            details={
                "refined_against": str(reference),
                "recording": str(recording),
                "time_offset_s": fit.offset.offset_s,
                "window_s": window_s,
                "polyorder": order,
                "holdout_rms_before": res.rms_before,
                "holdout_rms_after": res.rms_after,
            },
        )
        written = str(target)
        out.print(f"wrote {target}")
    else:
        out.print("dry run: nothing written")
    out.emit_json(fit.to_dict(warnings, written))


def _print(out: Output, fit: Any) -> None:
    from rich.table import Table

    from ldvtool.core.refine import line_sigmas, rms_by_dof

    res, off = fit.result, fit.offset

    out.print(
        f"time offset of the reference: {off.offset_s * 1e3:.3f} ms "
        f"(+/- {off.sigma_s * 1e3:.3f} ms, correlation {off.correlation:.4f})"
    )
    tab = Table(title="Refined beams", title_justify="left")
    for col in ("beam", "direction change (deg)", "+/- (deg)", "shift (mm)", "+/- (mm)"):
        tab.add_column(col, justify="right")
    for k, b in enumerate(res.rig.beams):
        sd, sp = line_sigmas(res, k)
        tab.add_row(
            str(b.id),
            f"{res.direction_change_deg[k]:.4f}",
            f"{sd:.4f}",
            f"{res.position_change_mm[k]:.3f}",
            f"{sp:.3f}",
        )
    out.print(tab)
    before = rms_by_dof(res.rms_before)
    after = rms_by_dof(res.rms_after)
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
