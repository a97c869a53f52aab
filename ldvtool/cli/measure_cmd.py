"""``ldvtool measure``: live acquisition, streaming solve, live view, crash-safe recording."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import signal
import threading
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.common import JsonOption, Output, QuietOption, handle_errors
from ldvtool.cli.estimator_options import (
    BandwidthOption,
    BeamNoiseOption,
    CovarianceOption,
    EstimatorOption,
    GateOption,
    ModelOption,
)

#: The summary line's words for each ``stop_reason`` of the ``--json`` summary.
STOP_REASONS = {
    "duration": "duration reached",
    "end of input": "end of input",
    "stopped": "Ctrl-C or SIGTERM",
}


def _check_positive(name: str, value: float | None, allow_none: bool = True) -> None:
    from ldvtool.errors import OptionError

    if value is None and allow_none:
        return
    if value is None or not (math.isfinite(value) and value > 0):
        raise OptionError(f"{name} must be a positive number, got {value}")


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Any:
    """Ctrl-C and SIGTERM set ``stop`` (a second Ctrl-C interrupts at once)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous: dict[int, Any] = {}

    def handler(signum: int, frame: Any) -> None:
        if stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt
        stop.set()

    for sig in (int(signal.SIGINT), int(signal.SIGTERM)):
        previous[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _assumed_beam_noise(given: float | None, cal: Any, source_spec: str, sim_noise: float) -> float:
    """The beam noise the estimators assume, mm/s: --beam-noise, else the calibration's
    ``acquisition.ldv.noise_mm_s``, else the simulator's noise (sim source), else 1."""
    if given is not None:
        return float(given)
    ldv = cal.acquisition.get("ldv")
    value = ldv.get("noise_mm_s") if isinstance(ldv, dict) else None
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0:
        return float(value)
    if source_spec.split(":", 1)[0].strip().lower() == "sim" and sim_noise > 0:
        return float(sim_noise)
    return 1.0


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
    if source.slot_rate_hz:
        key = "slot_rate_hz" if source.mode == "time-division" else "sample_rate_hz"
        md[key] = float(source.slot_rate_hz)
    if kind != "ldvtool-recording":
        md.update(estimator.metadata())
    md["provenance"] = provenance_entry()
    return dict(json_safe(md))


@handle_errors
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
    from ldvtool.acquisition.run import Outputs, run_measurement, warm_up
    from ldvtool.cli.estimator_options import build_estimator, check_estimator_options
    from ldvtool.cli.live_view import LiveView
    from ldvtool.core.solver import condition_number
    from ldvtool.errors import OptionError
    from ldvtool.io.calibration import load_calibration
    from ldvtool.io.examples import example_rig_path

    choice = check_estimator_options(
        estimator_name, beam_noise, bandwidth, model, gate, covariance, live=True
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
        from ldvtool.errors import RigError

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
    own_clock = source_spec.split(":", 1)[0].strip().lower() in ("sim", "nidaqmx")
    source = open_source(
        source_spec,
        cal,
        duration_s=duration if own_clock else None,
        timeout_s=timeout,
        sim=sim_opts,
    )
    rate = source.slot_rate_hz
    if rate is None and max_gap is None:
        raise OptionError(
            "the sample rate is unknown: set acquisition.slot_rate_hz (or sample_rate_hz) in "
            "the calibration, or give --max-gap"
        )
    sigma = _assumed_beam_noise(choice.beam_noise_mm_s, cal, source_spec, noise)
    try:
        # the live view shows 1-sigma bands whenever the estimator has a covariance
        live_choice = dataclasses.replace(choice, covariance=True)
        estimator = build_estimator(live_choice, cal.rig, source.mode, rate, sigma, max_gap)
    except (ValueError, TypeError) as exc:
        raise OptionError(f"--estimator: {exc}") from None
    out = Output(json_mode=json_out, quiet=quiet)
    # compile and warm the estimator before the source starts (see run.warm_up)
    warm_up(estimator)
    stop = threading.Event()
    summary = None
    samples_rec = twist_rec = publisher = None
    with contextlib.ExitStack() as stack:
        from ldvtool.acquisition.base import check_source_matches_rig
        from ldvtool.io.recorder import open_sample_recorder, open_twist_recorder

        stack.enter_context(_stop_on_signals(stop))
        # the publisher and the source are opened (and the source's beams checked) before any
        # file is created, so that a run that cannot even start leaves the files as they were
        if udp_out is not None:
            from ldvtool.io.udp_out import TwistPublisher, parse_address

            publisher = stack.enter_context(TwistPublisher(*parse_address(udp_out)))
        stack.enter_context(source)
        check_source_matches_rig(source.beam_ids, list(cal.rig.ids))
        if record is not None:
            samples_rec = stack.enter_context(
                open_sample_recorder(
                    record, _file_metadata("ldvtool-recording", cal, source, estimator)
                )
            )
        if output is not None:
            twist_rec = stack.enter_context(
                open_twist_recorder(
                    output,
                    _file_metadata("ldvtool-twist", cal, source, estimator),
                    sigma_columns=covariance,
                    upstream=samples_rec,
                )
            )
        view = stack.enter_context(LiveView(enabled=not quiet))
        outputs = Outputs(samples_rec, twist_rec, publisher)
        summary = run_measurement(
            source,
            estimator,
            outputs,
            rig_ids=list(cal.rig.ids),
            kappa=kappa,
            duration_s=None if own_clock else duration,
            stop=stop,
            on_update=view.update,
            integrate_pose=not quiet,
        )
        summary.state.recording = str(record) if record else None
        summary.state.twist_file = str(output) if output else None
        view.update(summary.state)
        for rec in (samples_rec, twist_rec):
            if rec is not None:
                rec.flush()
    # files are closed here; a write error found while closing is still an error
    for rec in (samples_rec, twist_rec):
        if rec is not None and rec.error is not None:
            raise rec.error
    assert summary is not None
    result = summary.as_dict()
    if publisher is not None:
        result["udp_out"] = {"sent": publisher.sent, "dropped": publisher.dropped}
    st = summary.state
    if not json_out:
        out.print(
            f"stopped ({STOP_REASONS.get(summary.stop_reason, summary.stop_reason)}): "
            f"{st.samples} samples -> {st.estimates} twists "
            f"({st.not_estimated} not estimated, {st.invalid} invalid samples, "
            f"{st.malformed} malformed lines) in {st.wall_s:.1f} s; latency "
            f"{st.latency_s * 1e3:.2f} ms + {result['latency']['processing_p50_ms'] or 0:.2f} ms"
        )
        for label, path, rec in (("samples", record, samples_rec), ("twists", output, twist_rec)):
            if path is not None and rec is not None:
                out.print(f"{label}: {path} ({rec.rows_written} rows)")
    out.emit_json(result)
