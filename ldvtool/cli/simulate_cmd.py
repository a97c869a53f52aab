"""``ldvtool simulate recording``: a synthetic recording and its ground-truth twist.

The physics is :class:`ldvtool.core.simulate.Simulator`, the writing
:func:`ldvtool.io.simulated.write_simulation`; this module checks the options, builds the
simulator and prints what was written.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from ldvtool.cli.common import Output
from ldvtool.cli.options import (
    Motion,
    duration_option,
    example_rig_option,
    file_option,
    finite,
    output_option,
    pattern_option,
    seed_option,
)
from ldvtool.cli.output_options import output_options
from ldvtool.cli.progress import progress_callback
from ldvtool.cli.reference_options import TrackerOption, TrackerPosesOption
from ldvtool.cli.sampling_options import Sampling, sampling_options, zero_up


@output_options
@sampling_options
def recording(
    *,
    output: Annotated[Path, output_option("Recording to write: .csv or .h5.")],
    calibration: Annotated[Path | None, example_rig_option("Calibration file (rig.yaml)")] = None,
    pattern: Annotated[
        Motion,
        pattern_option(
            "Motion: wx, vx, wy, vy, wz, vz (the paper's patterns 1-6, also given as 1-6), "
            "rotate-z, translate-z (constant, Sec. 4.3), static, random."
        ),
    ] = "wx",
    duration: Annotated[float, duration_option("Length of the recording, s.")] = 10.0,
    truth: Annotated[
        Path | None,
        file_option("--truth", "Also write the true twist at every sample time (.csv or .h5)."),
    ] = None,
    sampling: Sampling,
    beam_error_deg: Annotated[
        float,
        zero_up(
            "--beam-error-deg",
            "Calibration error: 1-sigma beam direction error, deg (the recording is "
            "made with perturbed beams; the calibration file keeps the stored ones).",
            "deg",
        ),
    ] = 0.0,
    beam_error_mm: Annotated[
        float, zero_up("--beam-error-mm", "Calibration error: 1-sigma beam offset, mm.", "mm")
    ] = 0.0,
    scale: Annotated[
        float, zero_up("--scale", "Amplitude factor of the hand-like motions.", "")
    ] = 1.0,
    rate: Annotated[
        float,
        typer.Option("--rate", help="rotate-z: rotation rate, deg/s.", callback=finite("deg/s")),
    ] = 90.0,
    speed: Annotated[
        float, typer.Option("--speed", help="translate-z: speed, mm/s.", callback=finite("mm/s"))
    ] = 100.0,
    seed: Annotated[int, seed_option("Seed of the motion and the noise.")] = 0,
    tracker_poses: TrackerPosesOption = None,
    tracker: TrackerOption = "",
    out: Output,
) -> None:
    """Write a synthetic recording of a rig watching a moving body, and the true twist.

    The beams are sampled as the calibration's acquisition section says (time-division in the
    scan order of the beams, or simultaneous), with optional noise, timing jitter, speckle
    dropouts and calibration error. The truth file is a twist table (t_s, w in rad/s, v in
    mm/s) at the calibration's origin, one row per sample time, as replay --truth reads it.
    """
    from ldvtool.cli.common import load_calibration_file
    from ldvtool.core.simulate import (
        MAX_RATE_RAD_S,
        MAX_SPEED_MM_S,
        motion_out_of_range,
        recording_simulator,
    )
    from ldvtool.errors import OptionError
    from ldvtool.io.examples import example_rig_path
    from ldvtool.io.poses import parse_simulated_tracker, write_simulated_tracker
    from ldvtool.io.simulated import check_mode_options, check_simulation_outputs, write_simulation

    check_simulation_outputs(
        output, truth, force=out.force, calibration=calibration, tracker_poses=tracker_poses
    )
    if tracker and tracker_poses is None:
        raise OptionError("--tracker needs --tracker-poses")
    tracker_spec = parse_simulated_tracker(tracker)
    cal_path = Path(calibration) if calibration is not None else example_rig_path()
    cal = load_calibration_file(cal_path)
    rig = cal.rig
    check_mode_options(cal.acquisition, **sampling)
    try:
        sim = recording_simulator(
            rig,
            cal.acquisition,
            pattern=pattern,
            seed=seed,
            scale=scale,
            rate_rad_s=math.radians(rate),
            speed_mm_s=speed,
            beam_error_rad=math.radians(beam_error_deg),
            beam_error_mm=beam_error_mm,
            **sampling,
        )
    except ValueError as exc:
        hint = " (give a shorter --settle)" if "settle_s" in str(exc) else ""
        raise OptionError(f"{exc}{hint}") from None
    key = pattern.strip().lower()
    given = {"rotate-z": f"--rate {rate:g} deg/s", "translate-z": f"--speed {speed:g} mm/s"}
    problem = motion_out_of_range(sim.motion, duration)
    if problem is not None:
        raise OptionError(
            f"the motion {problem} with --pattern {pattern} and "
            f"{given.get(key, f'--scale {scale:g}')}: at most {MAX_RATE_RAD_S:g} rad/s and "
            f"{MAX_SPEED_MM_S:g} mm/s can be simulated"
        )
    errors = (beam_error_deg, beam_error_mm) if beam_error_deg > 0 or beam_error_mm > 0 else None
    with progress_callback(out, "simulating", "samples") as progress:
        written = write_simulation(
            sim,
            duration,
            output,
            pattern=pattern,
            calibration=cal_path,
            truth=truth,
            beam_error=errors,
            progress=progress,
        )
    config = sim.config
    rate_text = (
        f"{config.slot_rate_hz:g} Hz slots"
        if config.mode == "time-division"
        else f"{config.sample_rate_hz:g} Hz instants"
    )
    out.print(
        f"wrote {output}: {written.rows} samples of {rig.n_beams} beams, {duration:g} s, "
        f"{config.mode} at {rate_text}, pattern {pattern}"
        + (f", {written.invalid} flagged invalid" if written.invalid else "")
    )
    if truth is not None:
        out.print(f"wrote {truth}: true twist at {rig.origin_mm.round(1).tolist()} mm")
    if tracker_poses is not None:
        poses = write_simulated_tracker(tracker_poses, sim.motion, duration, tracker_spec, seed)
        out.print(
            f"wrote {tracker_poses}: {len(poses)} tracker poses at {tracker_spec.rate_hz:g} Hz"
        )
    out.emit_json(
        {
            "recording": str(output),
            "truth": None if truth is None else str(truth),
            "tracker_poses": None if tracker_poses is None else str(tracker_poses),
            "tracker": None if tracker_poses is None else tracker_spec.to_dict(),
            "samples": written.rows,
            "invalid_samples": written.invalid,
            "beams": rig.ids,
            "duration_s": duration,
            "mode": config.mode,
            "rate_hz": config.row_rate_hz,
            "pattern": pattern,
            "seed": seed,
        }
    )
