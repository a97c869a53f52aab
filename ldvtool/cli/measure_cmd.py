"""``ldvtool measure``: live acquisition, streaming solve, live view, crash-safe recording."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.common import JsonOption, Output, QuietOption
from ldvtool.cli.estimator_options import (
    BandwidthOption,
    BeamNoiseOption,
    CovarianceOption,
    EstimatorOption,
    GateOption,
    ModelOption,
    RobustOption,
)


def _check_positive(name: str, value: float | None, allow_none: bool = True) -> None:
    from ldvtool.errors import OptionError

    if value is None and allow_none:
        return
    if value is None or not (math.isfinite(value) and value > 0):
        raise OptionError(f"{name} must be a positive number, got {value}")


def _file_metadata(kind: str, cal: Any, source: Any, estimator: Any) -> dict[str, Any]:
    from ldvtool.cli.common import json_safe
    from ldvtool.io.provenance import provenance_entry

    md: dict[str, Any] = {
        "format": kind,
        "version": 1,
        "units": "s, mm/s" if kind == "ldvtool-recording" else "s, rad/s, mm/s",
        "source": source.name,
        "mode": source.mode,
        "beam_ids": list(cal.rig.ids),
        "calibration": str(cal.path) if cal.path else None,
        "origin_mm": [float(x) for x in cal.rig.origin_mm],
    }
    if source.rate_hz:
        key = "slot_rate_hz" if source.mode == "time-division" else "sample_rate_hz"
        md[key] = float(source.rate_hz)
    if kind != "ldvtool-recording":
        md.update(estimator.metadata())
    md["provenance"] = provenance_entry()
    return dict(json_safe(md))


def measure(
    calibration: Annotated[
        Path | None,
        typer.Option(
            "--calibration",
            "-c",
            help="Calibration file (rig.yaml). Default: the bundled example rig.",
            show_default=False,
            dir_okay=False,
        ),
    ] = None,
    source_spec: Annotated[
        str,
        typer.Option(
            "--source",
            help="Where samples come from: sim (simulator), stdin or udp:HOST:PORT (lines "
            "'t_s,beam,velocity_mm_s[,valid]'), nidaqmx (NI DAQ, per the calibration's "
            "acquisition.daq section).",
        ),
    ] = "sim",
    duration: Annotated[
        float | None,
        typer.Option("--duration", help="Stop after this many seconds (default: until Ctrl-C)."),
    ] = None,
    record: Annotated[
        Path | None,
        typer.Option(
            "--record",
            help="Record the raw samples to rec.csv or rec.h5 (append-only, crash-safe).",
            dir_okay=False,
        ),
    ] = None,
    output: Annotated[
        Path | None,
        typer.Option(
            "--output", "-o", help="Write the twists to twist.csv or twist.h5.", dir_okay=False
        ),
    ] = None,
    udp_out: Annotated[
        str | None,
        typer.Option("--udp-out", help="Publish every twist as a JSON datagram to HOST:PORT."),
    ] = None,
    estimator_name: EstimatorOption = "interp",
    max_gap: Annotated[
        float | None,
        typer.Option(
            "--max-gap",
            help="Longest gap between valid samples of a beam that is interpolated across, s "
            "(default 2.5 beam periods).",
        ),
    ] = None,
    fast: Annotated[
        bool,
        typer.Option("--fast", help="sim: run unpaced, as fast as possible (tests, benchmarks)."),
    ] = False,
    pattern: Annotated[
        str,
        typer.Option(
            "--pattern",
            help="sim: motion (wx, vx, wy, vy, wz, vz: the paper's patterns; rotate-z, "
            "translate-z, static, random).",
        ),
    ] = "random",
    noise: Annotated[
        float, typer.Option("--noise", help="sim: 1-sigma noise per beam, mm/s.")
    ] = 0.5,
    dropout_rate: Annotated[
        float,
        typer.Option("--dropout-rate", help="sim: speckle dropout bursts per second per beam."),
    ] = 0.0,
    seed: Annotated[int, typer.Option("--seed", help="sim: seed of motion and noise.", min=0)] = 0,
    sim_calibration: Annotated[
        Path | None,
        typer.Option(
            "--sim-calibration",
            help="sim: generate the data with this rig's beams (a calibration error); its "
            "beam ids must match.",
            dir_okay=False,
        ),
    ] = None,
    block_ms: Annotated[float, typer.Option("--block-ms", help="sim: block length, ms.")] = 10.0,
    timeout: Annotated[
        float,
        typer.Option(
            "--timeout", help="stdin/udp: stop with an error after this long without data, s."
        ),
    ] = 5.0,
    beam_noise: BeamNoiseOption = None,
    bandwidth: BandwidthOption = 0.5,
    model: ModelOption = "ca",
    gate: GateOption = None,
    covariance: CovarianceOption = False,
    robust: RobustOption = False,
    quiet: QuietOption = False,
    json_out: JsonOption = False,
) -> None:
    """Measure live: acquire beam samples, solve the twist as they stream, show, record.

    With no calibration and no source it runs the simulator on the bundled
    example rig. The live view shows the six velocities (deg/s, mm/s) with
    trend lines, the integrated pose, the input and output rates, the latency
    (the estimator's algorithmic delay, 5 slots for a 6-beam time-division
    rig, plus the processing delay), invalid and not-estimated counts and
    kappa. Ctrl-C or SIGTERM stop cleanly (files flushed and closed, exit 0).
    --record and -o files are append-only: after a crash at most the last
    100 ms are missing.
    """
    from ldvtool.acquisition.factory import SimOptions, open_source
    from ldvtool.acquisition.run import assumed_beam_noise, measure_live, warm_up
    from ldvtool.cli.estimator_options import check_estimator_options
    from ldvtool.cli.live_view import LiveView
    from ldvtool.core.estimators import build_estimator
    from ldvtool.core.solver import condition_number
    from ldvtool.errors import OptionError, RigError
    from ldvtool.io.calibration import load_calibration
    from ldvtool.io.examples import example_rig_path

    spec = check_estimator_options(
        estimator_name, beam_noise, bandwidth, model, gate, covariance, live=True, robust=robust
    )
    _check_positive("--duration", duration)
    _check_positive("--timeout", timeout, allow_none=False)
    _check_positive("--block-ms", block_ms, allow_none=False)
    _check_positive("--max-gap", max_gap)
    if not (math.isfinite(noise) and noise >= 0):
        raise OptionError(f"--noise must be a non-negative number of mm/s, got {noise}")
    if not (math.isfinite(dropout_rate) and dropout_rate >= 0):
        raise OptionError(f"--dropout-rate must be a non-negative number, got {dropout_rate}")
    if record is not None and output is not None and record.resolve() == output.resolve():
        raise OptionError("--record and --output must be different files")

    cal = load_calibration(Path(calibration) if calibration is not None else example_rig_path())
    kappa = condition_number(cal.rig.matrix())
    if not math.isfinite(kappa):
        raise RigError(
            f"{cal.path}: this rig cannot sense 6 DOF (rank of A < 6); see ldvtool inspect"
        )
    true_cal = load_calibration(sim_calibration) if sim_calibration is not None else None
    sim_opts = SimOptions(
        pattern=pattern,
        noise_mm_s=noise,
        dropout_rate_hz=dropout_rate,
        seed=seed,
        fast=fast,
        block_s=block_ms / 1e3,
        true_calibration=true_cal,
    )
    kind = source_spec.split(":", 1)[0].strip().lower()
    own_clock = kind in ("sim", "nidaqmx")
    source = open_source(
        source_spec,
        cal,
        duration_s=duration if own_clock else None,
        timeout_s=timeout,
        sim=sim_opts,
    )
    rate = source.rate_hz
    if rate is None and max_gap is None:
        raise OptionError(
            "the sample rate is unknown: set acquisition.slot_rate_hz (or sample_rate_hz) in "
            "the calibration, or give --max-gap"
        )
    sigma = assumed_beam_noise(
        spec.beam_noise_mm_s, cal.acquisition, noise if kind == "sim" else None
    )
    try:
        # the live view shows kalman's 1-sigma bands even without --covariance (interp's
        # covariance is left to replay)
        live = dataclasses.replace(spec, covariance=spec.name != "interp")
        estimator = build_estimator(live, cal.rig, source.mode, rate, sigma, max_gap)
    except (ValueError, TypeError) as exc:
        raise OptionError(f"--estimator: {exc}") from None
    out = Output(json_mode=json_out, quiet=quiet)
    # compile and warm the estimator before the source starts (see run.warm_up)
    warm_up(estimator)
    summary = measure_live(
        source,
        estimator,
        rig_ids=list(cal.rig.ids),
        kappa=kappa,
        record=record,
        output=output,
        file_metadata=lambda kind: _file_metadata(kind, cal, source, estimator),
        sigma_columns=covariance,
        udp_out=udp_out,
        display=LiveView(enabled=not quiet),
        duration_s=None if own_clock else duration,
        integrate_pose=not quiet,
    )
    if not json_out:
        out.print(summary.summary_line())
        for label, path in (("samples", record), ("twists", output)):
            if path is not None and label in summary.rows_written:
                out.print(f"{label}: {path} ({summary.rows_written[label]} rows)")
    out.emit_json(summary.as_dict())
