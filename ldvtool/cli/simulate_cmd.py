"""``ldvtool simulate recording``: a synthetic recording and its ground-truth twist."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.common import JsonOption, Output, QuietOption, handle_errors

#: Rows generated and written per block.
BLOCK_ROWS = 1 << 18


#: A simulated motion faster than this is refused as absurd (the simulated numbers would lose
#: all precision, or overflow): mm/s ...
MAX_SPEED_MM_S = 1e9
#: ... and rad/s.
MAX_RATE_RAD_S = 1e6


def _positive(value: float | None, option: str, unit: str, zero_ok: bool = False) -> None:
    from ldvtool.errors import OptionError

    if value is None:
        return
    if not math.isfinite(value) or value < 0 or (value == 0 and not zero_ok):
        kind = "a non-negative" if zero_ok else "a positive"
        of = f" of {unit}" if unit else ""
        raise OptionError(f"{option} must be {kind} number{of}, got {value}")


def _finite(value: float, option: str, unit: str) -> None:
    from ldvtool.errors import OptionError

    if not math.isfinite(value):
        raise OptionError(f"{option} must be a finite number of {unit}, got {value}")


def _check_mode_options(
    mode: str,
    from_calibration: bool,
    slot_rate: float | None,
    sample_rate: float | None,
    settle: float | None,
) -> None:
    """Refuse timing options that do not apply to the acquisition mode (they would be ignored)."""
    from ldvtool.errors import OptionError

    why = " (the calibration's acquisition.mode)" if from_calibration else ""
    if mode == "time-division" and sample_rate is not None:
        raise OptionError(
            f"--sample-rate applies to --mode simultaneous only; this recording is "
            f"time-division{why}: give --slot-rate, or --mode simultaneous"
        )
    if mode == "simultaneous":
        for value, name in ((slot_rate, "--slot-rate"), (settle, "--settle")):
            if value is not None:
                raise OptionError(
                    f"{name} applies to --mode time-division only; this recording is "
                    f"simultaneous{why}: give --sample-rate, or --mode time-division"
                )


def _check_motion(motion: Any, duration: float, options: str) -> None:
    """Refuse a motion whose twist or pose is not finite, or absurdly fast, over the recording
    (checked on a fine time grid before anything is written)."""
    import numpy as np

    from ldvtool.errors import OptionError

    t = np.linspace(0.0, duration, 2001)
    with np.errstate(all="ignore"):
        twist = motion.twist(t)
        pose = motion.pose(t[::100])
        w = float(np.max(np.linalg.norm(twist[:, :3], axis=1)))
        v = float(np.max(np.linalg.norm(twist[:, 3:], axis=1)))
    finite = bool(np.all(np.isfinite(twist)) and np.all(np.isfinite(pose)))
    if not finite or not (w <= MAX_RATE_RAD_S and v <= MAX_SPEED_MM_S):
        reach = "overflows" if not finite else f"reaches {w:.3g} rad/s and {v:.3g} mm/s"
        raise OptionError(
            f"the motion {reach} with {options}: at most {MAX_RATE_RAD_S:g} rad/s and "
            f"{MAX_SPEED_MM_S:g} mm/s can be simulated"
        )


@handle_errors
def recording(
    output: Annotated[
        Path,
        typer.Option("--output", "-o", help="Recording to write: .csv or .h5.", dir_okay=False),
    ],
    calibration: Annotated[
        Path | None,
        typer.Option(
            "--calibration",
            "-c",
            help="Calibration file (rig.yaml); default: the bundled example rig.",
            dir_okay=False,
        ),
    ] = None,
    pattern: Annotated[
        str,
        typer.Option(
            "--pattern",
            "-p",
            help=(
                "Motion: wx, vx, wy, vy, wz, vz (the paper's patterns 1-6, also given as 1-6), "
                "rotate-z, translate-z (constant, Sec. 4.3), static, random."
            ),
        ),
    ] = "wx",
    duration: Annotated[
        float, typer.Option("--duration", "-d", help="Length of the recording, s.")
    ] = 10.0,
    truth: Annotated[
        Path | None,
        typer.Option(
            "--truth",
            help="Also write the true twist at every sample time (.csv or .h5).",
            dir_okay=False,
        ),
    ] = None,
    mode: Annotated[
        str | None,
        typer.Option(
            "--mode",
            help="time-division or simultaneous (default: the calibration's acquisition.mode, "
            "else time-division).",
        ),
    ] = None,
    slot_rate: Annotated[
        float | None,
        typer.Option(
            "--slot-rate",
            help="Time-division scanner slots per second, Hz, all beams together "
            "(default: acquisition.slot_rate_hz, else 1500).",
        ),
    ] = None,
    sample_rate: Annotated[
        float | None,
        typer.Option(
            "--sample-rate",
            help="Simultaneous sample instants per second, Hz (default 250).",
        ),
    ] = None,
    settle: Annotated[
        float | None,
        typer.Option("--settle", help="Galvo settle time before each sample, s."),
    ] = None,
    jitter: Annotated[
        float, typer.Option("--jitter", help="1-sigma timing jitter of the samples, s.")
    ] = 0.0,
    noise: Annotated[
        float, typer.Option("--noise", help="1-sigma Gaussian noise per beam, mm/s.")
    ] = 0.0,
    dropout_rate: Annotated[
        float,
        typer.Option("--dropout-rate", help="Speckle dropout bursts per second per beam, Hz."),
    ] = 0.0,
    dropout_detected: Annotated[
        float,
        typer.Option(
            "--dropout-detected",
            help="Fraction of dropout bursts the source flags valid = 0 (the rest are "
            "undetected spikes).",
        ),
    ] = 1.0,
    beam_error_deg: Annotated[
        float,
        typer.Option(
            "--beam-error-deg",
            help="Calibration error: 1-sigma beam direction error, deg (the recording is "
            "made with perturbed beams; the calibration file keeps the stored ones).",
        ),
    ] = 0.0,
    beam_error_mm: Annotated[
        float,
        typer.Option("--beam-error-mm", help="Calibration error: 1-sigma beam offset, mm."),
    ] = 0.0,
    scale: Annotated[
        float, typer.Option("--scale", help="Amplitude factor of the hand-like motions.")
    ] = 1.0,
    rate: Annotated[float, typer.Option("--rate", help="rotate-z: rotation rate, deg/s.")] = 90.0,
    speed: Annotated[float, typer.Option("--speed", help="translate-z: speed, mm/s.")] = 100.0,
    seed: Annotated[
        int, typer.Option("--seed", help="Seed of the motion and the noise.", min=0)
    ] = 0,
    json_out: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """Write a synthetic recording of a rig watching a moving body, and the true twist.

    The beams are sampled as the calibration's acquisition section says (time-division in the
    scan order of the beams, or simultaneous), with optional noise, timing jitter, speckle
    dropouts and calibration error. The truth file has the twist columns of the design
    contract (rad/s, mm/s) at the calibration's origin, one row per sample time.
    """
    import numpy as np

    from ldvtool.core.motion import make_motion
    from ldvtool.core.samples import TwistSeries
    from ldvtool.core.simulate import MODES, AcquisitionConfig, Simulator, perturb_rig
    from ldvtool.errors import OptionError
    from ldvtool.io.atomic import check_writable
    from ldvtool.io.calibration import load_calibration
    from ldvtool.io.examples import example_rig_path
    from ldvtool.io.provenance import provenance_entry
    from ldvtool.io.recording import RecordingWriter
    from ldvtool.io.results import write_twist_table
    from ldvtool.io.tables import file_kind

    out = Output(json_out, quiet)
    _positive(duration, "--duration", "s")
    _positive(slot_rate, "--slot-rate", "Hz")
    _positive(sample_rate, "--sample-rate", "Hz")
    for value, name, unit in (
        (settle, "--settle", "s"),
        (jitter, "--jitter", "s"),
        (noise, "--noise", "mm/s"),
        (dropout_rate, "--dropout-rate", "Hz"),
        (beam_error_deg, "--beam-error-deg", "deg"),
        (beam_error_mm, "--beam-error-mm", "mm"),
        (scale, "--scale", ""),
    ):
        _positive(value, name, unit, zero_ok=True)
    _finite(rate, "--rate", "deg/s")
    _finite(speed, "--speed", "mm/s")
    if not 0.0 <= dropout_detected <= 1.0:
        raise OptionError(f"--dropout-detected must be within [0, 1], got {dropout_detected}")
    if mode is not None and mode not in MODES:
        raise OptionError(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
    file_kind(output)
    if truth is not None:
        file_kind(truth)
        if Path(truth).resolve() == Path(output).resolve():
            raise OptionError("--truth and --output must be different files")
    check_writable(output, truth)
    cal_path = Path(calibration) if calibration is not None else example_rig_path()
    cal = load_calibration(cal_path)
    rig = cal.rig
    _check_mode_options(
        mode or cal.acquisition.get("mode") or "time-division",
        mode is None and cal.acquisition.get("mode") is not None,
        slot_rate,
        sample_rate,
        settle,
    )
    try:
        config = AcquisitionConfig.from_acquisition(
            cal.acquisition,
            mode=mode,
            slot_rate_hz=slot_rate,
            sample_rate_hz=sample_rate,
            settle_s=settle,
            jitter_s=jitter,
            noise_mm_s=noise,
            dropout_rate_hz=dropout_rate,
            dropout_detected=dropout_detected,
        )
        motion = make_motion(
            pattern,
            seed=seed,
            origin_mm=rig.origin_mm,
            scale=scale,
            rate_rad_s=math.radians(rate),
            speed_mm_s=speed,
        )
    except ValueError as exc:
        hint = " (give a shorter --settle)" if "settle_s" in str(exc) else ""
        raise OptionError(f"{exc}{hint}") from None
    key = pattern.strip().lower()
    given = (
        f"--rate {rate:g} deg/s"
        if key == "rotate-z"
        else f"--speed {speed:g} mm/s"
        if key == "translate-z"
        else f"--scale {scale:g}"
    )
    _check_motion(motion, duration, f"--pattern {pattern} and {given}")
    true_rig = None
    if beam_error_deg > 0 or beam_error_mm > 0:
        true_rig = perturb_rig(rig, seed, math.radians(beam_error_deg), beam_error_mm)
    sim = Simulator(rig, motion, config, seed, true_rig)
    prov = provenance_entry()
    metadata: dict[str, Any] = {
        **sim.metadata(),
        "pattern": pattern,
        "duration_s": duration,
        "calibration": str(cal_path),
        "origin_mm": rig.origin_mm.tolist(),
        "provenance": prov,
    }
    if true_rig is not None:
        metadata["beam_error_deg"] = beam_error_deg
        metadata["beam_error_mm"] = beam_error_mm
    row_end = sim.row_at(duration)
    t_parts: list[Any] = []
    invalid = 0
    progress = None
    if out.progress_enabled:
        from rich.progress import Progress

        progress = Progress(console=out.err, transient=True)
        progress.start()
        task = progress.add_task("simulating", total=row_end)
    try:
        with RecordingWriter(output, metadata) as writer:
            for lo in range(0, row_end, BLOCK_ROWS):
                block = sim.generate_rows(lo, min(row_end, lo + BLOCK_ROWS))
                writer.write(block)
                invalid += int((~block.valid).sum())
                if truth is not None:
                    t_parts.append(np.unique(block.t_s))
                if progress is not None:
                    progress.update(task, completed=min(row_end, lo + BLOCK_ROWS))
            if truth is not None:
                t_true = np.unique(np.concatenate(t_parts)) if t_parts else np.zeros(0)
                series = TwistSeries(t_true, sim.truth(t_true), rig.origin_mm)
                write_twist_table(
                    truth,
                    series,
                    {
                        "pattern": pattern,
                        "seed": seed,
                        "recording": str(output),
                        "provenance": prov,
                    },
                    extras=False,
                )
    finally:
        if progress is not None:
            progress.stop()
    rate_text = (
        f"{config.slot_rate_hz:g} Hz slots"
        if config.mode == "time-division"
        else f"{config.sample_rate_hz:g} Hz instants"
    )
    out.print(
        f"wrote {output}: {writer.rows} samples of {rig.n_beams} beams, {duration:g} s, "
        f"{config.mode} at {rate_text}, pattern {pattern}"
        + (f", {invalid} flagged invalid" if invalid else "")
    )
    if truth is not None:
        out.print(f"wrote {truth}: true twist at {rig.origin_mm.round(1).tolist()} mm")
    out.emit_json(
        {
            "recording": str(output),
            "truth": None if truth is None else str(truth),
            "samples": writer.rows,
            "invalid_samples": invalid,
            "beams": rig.ids,
            "duration_s": duration,
            "mode": config.mode,
            "rate_hz": config.row_rate_hz,
            "pattern": pattern,
            "seed": seed,
        }
    )
