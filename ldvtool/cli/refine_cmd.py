"""``ldvtool refine``: refine every beam's line against a reference motion."""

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
    reference_smoothing,
    require_estimates,
)


def align_reference(
    rig: Any,
    samples: Any,
    reference: Any,
    max_offset_s: float | None,
    mode: str,
    rate: float,
    gap: float,
    reference_path: Any = "reference",
) -> tuple[Any, Any]:
    """The reference shifted onto the recording's clock, and the offset found.

    The recording is solved with the paper's pipeline, and the beam values it implies
    cross-correlated with those the reference implies
    (:func:`ldvtool.core.reference.estimate_beam_offset`).
    """
    import numpy as np

    from ldvtool.core.pipeline import InterpolationPipeline
    from ldvtool.core.reference import estimate_beam_offset
    from ldvtool.core.samples import TwistSeries
    from ldvtool.errors import InputFileError

    pipe = InterpolationPipeline(rig, gap)
    parts = [pipe.push(samples), pipe.finish()]
    t = np.concatenate([p.t_s for p in parts])
    X = np.concatenate([p.twist for p in parts])
    try:
        off = estimate_beam_offset(rig.matrix(), t, X, reference.t_s, reference.twist, max_offset_s)
    except ValueError as exc:
        raise InputFileError(reference_path, str(exc)) from None
    shifted = TwistSeries(
        reference.t_s + off.offset_s, reference.twist, reference.origin_mm, reference.ok
    )
    return shifted, off


@handle_errors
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
            help="Reference twist table of the same motion (for example from ldvtool track).",
            dir_okay=False,
        ),
    ],
    output: Annotated[
        Path | None,
        typer.Option(
            "--output",
            "-o",
            help="Write the refined calibration here (default: into -c).",
            dir_okay=False,
        ),
    ] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Report only; write nothing.")] = False,
    max_offset: Annotated[
        float | None,
        typer.Option(
            "--max-offset",
            help="Largest clock offset between the two streams, s (default: 1 s, or a fifth "
            "of the streams' overlap when that is less).",
            show_default=False,
        ),
    ] = None,
    holdout_block: Annotated[
        float,
        typer.Option(
            "--holdout-block", help="Every third block of this length (s) is held out of the fit."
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
        ),
    ] = None,
    polyorder: Annotated[
        int | None,
        typer.Option(
            "--polyorder",
            help="Degree of the reference's fit that --window matches; default: the "
            "reference file's polyorder, else 2.",
            show_default=False,
        ),
    ] = None,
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
    import numpy as np

    from ldvtool.core.model import shift_twist
    from ldvtool.core.pipeline import beam_values_at, default_max_gap_s
    from ldvtool.core.refine import RefineError, refine_beams, smoothed_beam_values
    from ldvtool.core.samples import TwistSeries
    from ldvtool.errors import InputFileError, OptionError, RigError
    from ldvtool.io.calibration import (
        check_calibration_output,
        load_calibration,
        save_calibration,
    )
    from ldvtool.io.recording import read_recording
    from ldvtool.io.results import read_twist_table

    out = Output(json_out, quiet)
    if max_offset is not None and not (math.isfinite(max_offset) and max_offset > 0):
        raise OptionError(f"--max-offset must be a positive number of s, got {max_offset}")
    if not (math.isfinite(holdout_block) and holdout_block > 0):
        raise OptionError(f"--holdout-block must be a positive number of s, got {holdout_block}")
    if window is not None and not (math.isfinite(window) and window >= 0):
        raise OptionError(f"--window must be a number of s >= 0, got {window}")
    if polyorder is not None and polyorder < 1:
        raise OptionError(f"--polyorder must be at least 1, got {polyorder}")
    if not dry_run:
        check_calibration_output(output if output is not None else calibration)
    cal = load_calibration(calibration)
    rig = cal.rig
    samples, meta = read_recording(recording, known_ids=rig.ids)
    ref, ref_meta = read_twist_table(reference)
    require_estimates(ref, reference)
    stated_s, stated_order = reference_smoothing(ref_meta, reference)
    window_s = window if window is not None else stated_s
    order = polyorder if polyorder is not None else stated_order
    if window is None and window_s == 0:
        out.warn(
            f"{reference} does not state its fitting window (window_s): the beams are not "
            "smoothed like it; give --window"
        )
    if not np.allclose(ref.origin_mm, rig.origin_mm):
        ref = TwistSeries(
            ref.t_s, shift_twist(ref.twist, ref.origin_mm, rig.origin_mm), rig.origin_mm, ref.ok
        )
    from ldvtool.cli.replay_cmd import acquisition_timing

    mode, rate = acquisition_timing(meta, cal.acquisition)
    if mode is None or rate is None:
        from ldvtool.core.pipeline import estimate_beam_period_s

        period = estimate_beam_period_s(samples)
        mode = "time-division" if len(np.unique(samples.t_s)) == len(samples) else "simultaneous"
        rate = rig.n_beams / period if mode == "time-division" else 1.0 / period
    gap = default_max_gap_s(rig.n_beams, mode, rate)
    if ref.t_s[-1] < samples.t_s[0] or ref.t_s[0] > samples.t_s[-1]:
        raise InputFileError(reference, "does not overlap the recording in time")
    index = np.array([rig.index_of(int(b)) for b in np.unique(samples.beam)])
    cols = index[np.searchsorted(np.unique(samples.beam), samples.beam)]
    # the cross-correlation gives the offset to a frame or so; the fit refines it together
    # with the lines, so that a timing error is not absorbed into them
    shifted, off = align_reference(rig, samples, ref, max_offset, mode, rate, gap, reference)
    inside = (shifted.t_s > samples.t_s[0]) & (shifted.t_s < samples.t_s[-1]) & shifted.ok
    t_ref = shifted.t_s[inside]
    if window_s > 0:
        values, available = smoothed_beam_values(
            t_ref, samples.t_s, cols, samples.velocity_mm_s, samples.valid, rig.n_beams,
            window_s, order, gap,
        )  # fmt: skip
    else:
        values, available = beam_values_at(
            t_ref, samples.t_s, cols, samples.velocity_mm_s, samples.valid, rig.n_beams, gap
        )
    full = available.all(axis=1)
    if not full.any() and window_s > 0:
        period = float(np.median(np.diff(np.unique(samples.t_s)))) * (
            rig.n_beams if mode == "time-division" else 1
        )
        overlap = min(samples.t_s[-1], t_ref[-1]) - max(samples.t_s[0], t_ref[0])
        raise OptionError(
            f"--window {window_s:g} s: no reference time has every beam smoothed over a whole "
            f"window (a fit of degree {order} needs {order + 2} samples of each beam in it; "
            f"each is sampled every {period * 1e3:.3g} ms, and the streams overlap "
            f"{overlap:.3g} s)"
        )
    try:
        res = refine_beams(
            rig,
            t_ref[full],
            values[full],
            shifted.twist[inside][full],
            holdout_block,
            reference=(shifted.t_s[shifted.ok], shifted.twist[shifted.ok]),
        )
    except RefineError as exc:
        why = f" (with --window {window_s:g} s)" if window is not None else ""
        raise RigError(f"{reference}{why}: {exc}") from None
    # the offset to add to the reference's times: the correlation's, less the fitted residual
    # (the shifted reference is read at t + tau)
    from ldvtool.core.reference import TimeOffset

    off = TimeOffset(
        off.offset_s - res.time_offset_s, res.time_offset_sigma_s, off.correlation, off.segments
    )
    _print(out, res, off, window_s, order)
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
    worse = _overall_ratio(res)
    if not dry_run and worse > 1.0:
        raise RigError(
            f"{target}: not written: the refined lines fit the held-out data worse than "
            f"the calibration (error {worse:.3g} times as large, over the six DOFs); see the "
            "figures above"
        )
    if not dry_run:
        save_calibration(
            target,
            with_refinement_stats(res, str(reference)),
            cal.document,
            details={
                "refined_against": str(reference),
                "recording": str(recording),
                "time_offset_s": off.offset_s,
                "window_s": window_s,
                "polyorder": order,
                "holdout_rms_before": res.rms_before,
                "holdout_rms_after": res.rms_after,
            },
        )
        written = str(target)
        out.print(f"wrote {target}")
    out.emit_json(
        {
            "time_offset_s": off.offset_s,
            "time_offset_sigma_s": off.sigma_s,
            "correlation": off.correlation,
            "window_s": window_s,
            "polyorder": order,
            "samples_fit": res.n_fit,
            "samples_held_out": res.n_holdout,
            "holdout_rms_before": _rms_dict(res.rms_before),
            "holdout_rms_after": _rms_dict(res.rms_after),
            "beams": [
                {
                    "id": b.id,
                    "direction_change_deg": float(res.direction_change_deg[k]),
                    "position_change_mm": float(res.position_change_mm[k]),
                    "theta": res.theta[k].tolist(),
                    "theta_sigma": res.theta_sigma[k].tolist(),
                }
                for k, b in enumerate(res.rig.beams)
            ],
            "warnings": warnings,
            "written": written,
        }
    )


def _sigmas(res: Any, k: int) -> tuple[float, float]:
    """Beam ``k``'s refined 1-sigma: direction (deg) and perpendicular shift (mm)."""
    import numpy as np

    sig = res.theta_sigma[k]
    return float(np.degrees(np.hypot(sig[0], sig[1]))), float(np.hypot(sig[2], sig[3]))


def _overall_ratio(res: Any) -> float:
    """The held-out error after refinement against before, over the six DOFs: the RMS of each
    DOF's ratio."""
    import numpy as np

    ratio = np.asarray(res.rms_after) / np.asarray(res.rms_before)
    return float(np.sqrt(np.mean(ratio**2)))


def refine_warnings(rig: Any, res: Any, smoothing: str | None = None) -> list[str]:
    """What the user should know before trusting the refined lines: DOFs whose held-out error
    grew, and beams whose direction the motion determined less well than their chessboard fit
    (its ``fit.direction_sigma_deg`` in the calibration file). ``smoothing`` says how the
    beams' smoothing differs from the reference's, if it does (the likely cause then)."""
    import numpy as np

    messages = []
    names = ("wx", "wy", "wz", "vx", "vy", "vz")
    units = ("deg/s",) * 3 + ("mm/s",) * 3
    scale = np.array([*(np.degrees(1.0),) * 3, 1.0, 1.0, 1.0])
    before, after = res.rms_before * scale, res.rms_after * scale
    worse = [
        f"{names[j]} {before[j]:.3g} -> {after[j]:.3g} {units[j]}"
        for j in range(6)
        if after[j] > before[j]
    ]
    if worse:
        messages.append(
            "the refined lines give larger held-out errors than the calibration in "
            + ", ".join(worse)
            + (
                f": {smoothing}"
                if smoothing
                else ": check that the reference and the recording are of the same motion"
            )
        )
    loose = []
    for k, beam in enumerate(rig.beams):
        fit = beam.extra.get("fit")
        prior = fit.get("direction_sigma_deg") if isinstance(fit, dict) else None
        if not isinstance(prior, (int, float)) or not prior > 0:
            continue
        sd, _ = _sigmas(res, k)
        if sd > prior:
            loose.append(f"beam {beam.id} +/- {sd:.3g} deg against {prior:.3g} deg")
    if loose:
        messages.append(
            "the motion determines these directions less well than the chessboard did: "
            + "; ".join(loose)
            + " (a longer recording, or more rotation about every axis, pins them better)"
        )
    return messages


def with_refinement_stats(res: Any, reference: str) -> Any:
    """The refined rig with, per beam, a ``refined`` entry: its change and 1-sigma (``fit``
    and ``covariance``, when present, stay those of the chessboard fit before refinement)."""
    from ldvtool.core.model import Beam

    beams = []
    for k, b in enumerate(res.rig.beams):
        sd, sp = _sigmas(res, k)
        stats = {
            "against": reference,
            "direction_change_deg": float(res.direction_change_deg[k]),
            "position_change_mm": float(res.position_change_mm[k]),
            "direction_sigma_deg": sd,
            "position_sigma_mm": sp,
        }
        beams.append(Beam(b.id, b.point_mm, b.direction, {**b.extra, "refined": stats}))
    return res.rig.with_beams(beams)


def _rms_dict(rms: Any) -> dict[str, float]:
    import numpy as np

    names = ("wx_deg_s", "wy_deg_s", "wz_deg_s", "vx_mm_s", "vy_mm_s", "vz_mm_s")
    vals = [*np.degrees(rms[:3]), *rms[3:]]
    return {n: float(v) for n, v in zip(names, vals, strict=True)}


def _print(out: Output, res: Any, off: Any, window_s: float, order: int) -> None:
    from rich.table import Table

    out.print(
        f"time offset of the reference: {off.offset_s * 1e3:.3f} ms "
        f"(+/- {off.sigma_s * 1e3:.3f} ms, correlation {off.correlation:.4f})"
    )
    tab = Table(title="Refined beams", title_justify="left")
    for col in ("beam", "direction change (deg)", "+/- (deg)", "shift (mm)", "+/- (mm)"):
        tab.add_column(col, justify="right")
    for k, b in enumerate(res.rig.beams):
        sd, sp = _sigmas(res, k)
        tab.add_row(
            str(b.id),
            f"{res.direction_change_deg[k]:.4f}",
            f"{sd:.4f}",
            f"{res.position_change_mm[k]:.3f}",
            f"{sp:.3f}",
        )
    out.print(tab)
    before = _rms_dict(res.rms_before)
    after = _rms_dict(res.rms_after)
    how = (
        f"beams smoothed like it ({window_s * 1e3:.3g} ms window, degree {order})"
        if window_s > 0
        else "beams interpolated, unsmoothed"
    )
    out.print(
        f"held-out twist RMS against the reference, {res.n_holdout} samples, {how}:\n"
        f"  before {fmt_vec(list(before.values()), 3)}"
        f"\n  after  {fmt_vec(list(after.values()), 3)} (deg/s x3, mm/s x3)"
    )
