"""``ldvtool refine``: refine every beam's line against a reference motion."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.common import CalibrationOption, JsonOption, Output, fmt_vec, handle_errors


def align_reference(
    rig: Any, samples: Any, reference: Any, max_offset_s: float, mode: str, rate: float, gap: float
) -> tuple[Any, Any]:
    """The reference shifted onto the recording's clock, and the offset found.

    The recording is solved with the paper's pipeline and its angular speed cross-correlated
    with the reference's (:func:`ldvtool.core.reference.estimate_time_offset`).
    """
    import numpy as np

    from ldvtool.core.pipeline import InterpolationPipeline
    from ldvtool.core.reference import estimate_time_offset
    from ldvtool.core.samples import TwistSeries
    from ldvtool.errors import InputFileError

    pipe = InterpolationPipeline(rig, gap)
    parts = [pipe.push(samples), pipe.finish()]
    t = np.concatenate([p.t_s for p in parts])
    X = np.concatenate([p.twist for p in parts])
    try:
        off = estimate_time_offset(t, X, reference.t_s, reference.twist, max_offset_s)
    except ValueError as exc:
        raise InputFileError("reference", str(exc)) from None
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
        float,
        typer.Option("--max-offset", help="Largest clock offset between the two streams, s."),
    ] = 1.0,
    holdout_block: Annotated[
        float,
        typer.Option(
            "--holdout-block", help="Every third block of this length (s) is held out of the fit."
        ),
    ] = 1.0,
    json_out: JsonOption = False,
) -> None:
    """Refine every beam's line (4 parameters each) so that the recording matches the reference.

    The reference is first aligned in time by cross-correlating the angular velocities. The fit
    then minimises, by nonlinear least squares, the difference between the twists reconstructed
    from the recording (the paper's pipeline, at the reference's times) and the reference,
    starting from the chessboard calibration, with a residual clock offset fitted alongside so
    that a timing error is not absorbed into the lines. Reports each line's change with its
    uncertainty, the offset, and the twist errors before and after on data held out of the fit
    (every third --holdout-block). Writes into the calibration file (or -o) unless --dry-run.
    """
    import numpy as np

    from ldvtool.core.model import shift_twist
    from ldvtool.core.pipeline import beam_values_at, default_max_gap_s
    from ldvtool.core.refine import RefineError, refine_beams
    from ldvtool.core.samples import TwistSeries
    from ldvtool.errors import InputFileError, OptionError, RigError
    from ldvtool.io.calibration import load_calibration, save_calibration
    from ldvtool.io.recording import read_recording
    from ldvtool.io.results import read_twist_table

    out = Output(json_out)
    if not (math.isfinite(max_offset) and max_offset > 0):
        raise OptionError(f"--max-offset must be a positive number of s, got {max_offset}")
    if not (math.isfinite(holdout_block) and holdout_block > 0):
        raise OptionError(f"--holdout-block must be a positive number of s, got {holdout_block}")
    cal = load_calibration(calibration)
    rig = cal.rig
    samples, meta = read_recording(recording, known_ids=rig.ids)
    ref, _ = read_twist_table(reference)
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
    shifted, off = align_reference(rig, samples, ref, max_offset, mode, rate, gap)
    inside = (shifted.t_s > samples.t_s[0]) & (shifted.t_s < samples.t_s[-1]) & shifted.ok
    t_ref = shifted.t_s[inside]
    values, available = beam_values_at(
        t_ref, samples.t_s, cols, samples.velocity_mm_s, samples.valid, rig.n_beams, gap
    )
    full = available.all(axis=1)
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
        raise RigError(f"{reference}: {exc}") from None
    # the offset to add to the reference's times: the correlation's, less the fitted residual
    # (the shifted reference is read at t + tau)
    from ldvtool.core.reference import TimeOffset

    off = TimeOffset(
        off.offset_s - res.time_offset_s, res.time_offset_sigma_s, off.correlation, off.segments
    )
    _print(out, res, off)
    target = output if output is not None else Path(calibration)
    written = None
    if not dry_run:
        save_calibration(
            target,
            res.rig,
            cal.document,
            details={
                "refined_against": str(reference),
                "recording": str(recording),
                "time_offset_s": off.offset_s,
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
            "written": written,
        }
    )


def _rms_dict(rms: Any) -> dict[str, float]:
    import numpy as np

    names = ("wx_deg_s", "wy_deg_s", "wz_deg_s", "vx_mm_s", "vy_mm_s", "vz_mm_s")
    vals = [*np.degrees(rms[:3]), *rms[3:]]
    return {n: float(v) for n, v in zip(names, vals, strict=True)}


def _print(out: Output, res: Any, off: Any) -> None:
    import numpy as np
    from rich.table import Table

    out.print(
        f"time offset of the reference: {off.offset_s * 1e3:.3f} ms "
        f"(+/- {off.sigma_s * 1e3:.3f} ms, correlation {off.correlation:.4f})"
    )
    tab = Table(title="Refined beams", title_justify="left")
    for col in ("beam", "direction change (deg)", "+/- (deg)", "shift (mm)", "+/- (mm)"):
        tab.add_column(col, justify="right")
    for k, b in enumerate(res.rig.beams):
        sd = np.degrees(np.hypot(*res.theta_sigma[k, :2]))
        sp = float(np.hypot(*res.theta_sigma[k, 2:]))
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
    out.print(
        f"held-out twist RMS ({res.n_holdout} samples): before {fmt_vec(list(before.values()), 3)}"
        f"\n  after {fmt_vec(list(after.values()), 3)} (deg/s x3, mm/s x3)"
    )
