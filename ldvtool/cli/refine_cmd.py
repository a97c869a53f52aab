"""``ldvtool refine``: refine every beam's line against a reference motion.

The work is :func:`ldvtool.core.refine.refine_against_reference`; this module reads the
files, prints the result and writes the refined calibration.
"""

from __future__ import annotations

import math
from pathlib import Path

from ldvtool.cli import reference_options as ro
from ldvtool.cli import refine_options as rf
from ldvtool.cli.common import CalibrationOption, Output, reference_smoothing
from ldvtool.cli.output_options import output_options


@output_options
def refine(
    calibration: CalibrationOption,
    recording: rf.RecordingOption,
    reference: rf.RefineReferenceOption,
    reference_format: ro.ReferenceFormatOption = "auto",
    reference_topic: ro.ReferenceTopicOption = None,
    reference_columns: ro.ReferenceColumnsOption = None,
    reference_frame: ro.ReferenceFrameOption = None,
    reference_shift: ro.ReferenceShiftOption = None,
    output: rf.RefinedOutputOption = None,
    dry_run: rf.DryRunOption = False,
    max_offset: rf.MaxOffsetOption = None,
    holdout_block: rf.HoldoutBlockOption = 1.0,
    window: rf.WindowOption = None,
    polyorder: rf.PolyorderOption = None,
    prior: rf.PriorOption = True,
    *,
    out: Output,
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
    With --prior (the default) it is a MAP fit: each beam's covariance from the calibration
    file (a stated default, with a warning, where a beam has none) is the prior, so that what
    the motion determines poorly stays near the chessboard's; a motion that adds too little
    leaves the lines as calibrated and names the DOFs it missed. Against a tracker's poses the
    frame T_R_W is fitted with the lines (from a first alignment), the beams' mean pose held at
    the calibration's. Uncertainties (the posterior's) allow for the residuals' correlation in
    time. Reports each line's change with its uncertainty and how much the motion added to the
    prior, the offset (and T_R_W), and the twist errors against the reference before and after
    on data held out of the fit (every third --holdout-block), with warnings for DOFs whose
    held-out error grew. Writes into the calibration file (or -o) unless --dry-run, unless the
    lines were left as calibrated, or unless the held-out error grew over the six DOFs (then
    nothing is written, exit 1).
    """
    from ldvtool.cli.common import load_calibration_file, print_warnings
    from ldvtool.core.calibration_error import CovarianceError
    from ldvtool.core.reference import AlignmentError
    from ldvtool.core.refine import RefineError, UncoveredWindowError, refine_against_reference
    from ldvtool.core.refine_report import refine_warnings, with_refinement_stats, worse_ratio
    from ldvtool.core.timing import TimingError, checked_timing
    from ldvtool.errors import InputFileError, OptionError, RecordingError, RigError
    from ldvtool.io.atomic import check_outputs
    from ldvtool.io.calibration import check_calibration_output, save_calibration
    from ldvtool.io.recording import RecordingReader

    if not dry_run:  # -c itself is updated in place, atomically
        check_calibration_output(output if output is not None else calibration)
        inputs = {"the calibration": calibration, "the recording": recording}
        check_outputs([output], force=out.force, inputs={**inputs, "--reference": reference})
    cal = load_calibration_file(calibration)
    rig = cal.rig
    reader = RecordingReader(recording, known_ids=rig.ids)
    print_warnings(reader.warnings)
    samples, meta = reader.read_all(), reader.metadata
    how = ro.reference_how(
        reference, reference_format, reference_topic, reference_columns, shift_s=reference_shift
    )
    ref, ref_meta, poses = ro.read_reference_option(out, reference, how, meta, reference_frame)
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
            use_prior=prior,
        )
    except CovarianceError as exc:
        raise InputFileError(calibration, str(exc)) from None
    except AlignmentError as exc:
        raise InputFileError(reference, ro.alignment_message(exc)) from None
    except UncoveredWindowError as exc:
        raise OptionError(f"--window {window_s:g} s: {exc}") from None
    except RefineError as exc:
        why = f" (with --window {window_s:g} s)" if window is not None else ""
        raise RigError(f"{reference}{why}: {exc}") from None
    res = fit.result
    rf.print_refinement(out, fit)
    smoothing = None
    if window is not None and stated_s > 0 and not math.isclose(window_s, stated_s):
        smoothing = (
            f"the beams were smoothed over {window_s:g} s (--window), the reference over "
            f"{stated_s:g} s"
        )
    warnings = fit.prior_warnings + refine_warnings(rig, res, smoothing)
    for message in warnings:
        out.warn(message)
    target = output if output is not None else Path(calibration)
    written = None
    if not dry_run and res.motion is not None and not res.motion.informative:
        out.print("the lines are left as calibrated: nothing written")
    elif not dry_run:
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
            details=rf.refinement_details(fit, reference, recording, window_s, order),
        )
        written = str(target)
        out.print(f"wrote {target}")
    else:
        out.print("dry run: nothing written")
    out.emit_json({**fit.to_dict(warnings, written), **poses})
