"""``ldvtool measure``: live acquisition, streaming solve, live view, crash-safe recording."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from ldvtool.cli.common import Output, print_warnings
from ldvtool.cli.estimator_options import MaxGapOption, estimator_options
from ldvtool.cli.export_options import ExportRequest, export_options
from ldvtool.cli.options import (
    checked,
    given_options,
    positive,
)
from ldvtool.cli.output_options import output_options
from ldvtool.cli.sim_options import SIM_ONLY, SimRequest, sim_options
from ldvtool.cli.viz_options import (
    RerunRequest,
    live_display,
    rerun_logs,
    rerun_options,
    rerun_target,
)

if TYPE_CHECKING:
    from ldvtool.core.estimators import EstimatorSpec


@output_options
@export_options(uff=False)
@rerun_options
@sim_options
@estimator_options(live=True)
def measure(
    ctx: typer.Context,
    *,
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
            metavar="<sim|stdin|udp:HOST:PORT|nidaqmx>",
        ),
    ] = "sim",
    duration: Annotated[
        float | None,
        typer.Option(
            "--duration",
            help="Stop after this many seconds (default: until Ctrl-C).",
            callback=positive(),
        ),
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
        typer.Option(
            "--udp-out", help="Publish every twist as a JSON datagram.", metavar="HOST:PORT"
        ),
    ] = None,
    spec: EstimatorSpec,
    max_gap: MaxGapOption = None,
    sim: SimRequest,
    timeout: Annotated[
        float,
        typer.Option(
            "--timeout",
            help="stdin/udp: end the run (exit 0) after this long without data, s; 0 or inf: "
            "wait for data forever.",
            callback=checked(lambda x: x >= 0, "a number of s >= 0 (0 or inf: no timeout)"),
        ),
    ] = 5.0,
    view: RerunRequest,
    export: ExportRequest,
    out: Output,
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
    from ldvtool.acquisition.factory import open_source
    from ldvtool.acquisition.run import LiveEstimatorBuilder, assumed_beam_noise, measure_live
    from ldvtool.cli.export_options import exports, live_bags
    from ldvtool.cli.live_view import LiveView
    from ldvtool.cli.measure_outputs import RunStart, file_metadata, print_end
    from ldvtool.core.solver import condition_number
    from ldvtool.errors import RigError
    from ldvtool.io.atomic import check_outputs
    from ldvtool.io.calibration import load_calibration
    from ldvtool.io.examples import example_rig_path

    cal_path = Path(calibration) if calibration is not None else example_rig_path()
    inputs = {"the calibration": cal_path, "--sim-calibration": sim.calibration}
    check_outputs({"--record": record, "--output": output}, force=out.force, inputs=inputs)
    viz = rerun_target(view, force=out.force, inputs=inputs)
    ex = exports(export, force=out.force, inputs=inputs)
    cal = load_calibration(cal_path)
    kappa = condition_number(cal.rig.matrix())
    if not math.isfinite(kappa):
        raise RigError(
            f"{cal.path}: this rig cannot sense 6 DOF (rank of A < 6); see ldvtool inspect"
        )
    true_cal = load_calibration(sim.calibration) if sim.calibration is not None else None
    kind = source_spec.split(":", 1)[0].strip().lower()
    own_clock = kind in ("sim", "nidaqmx")
    source = open_source(
        source_spec,
        cal,
        duration_s=duration if own_clock else None,
        timeout_s=timeout or math.inf,
        sim=sim.with_calibration(true_cal),
    )
    if kind != "sim" and (sim_given := given_options(ctx, SIM_ONLY)):
        print_warnings([f"{', '.join(sim_given)} apply to --source sim; ignored by {kind}"])
    sigma = assumed_beam_noise(
        spec.beam_noise_mm_s, cal.acquisition, sim.options.noise_mm_s if kind == "sim" else None
    )
    # without a stated rate (or --max-gap) the first samples tell it, as replay finds it in a
    # file that states none, and they check the rate a line source states
    builder = LiveEstimatorBuilder(spec, cal.rig, sigma, max_gap)
    logs = rerun_logs(viz, cal, sigma)
    start = RunStart(own_clock)
    recording_md = lambda: file_metadata("ldvtool-recording", cal, source, builder.last, start)  # noqa: E731
    bags = live_bags(ex, cal, sigma, recording_md)
    summary = measure_live(
        source,
        builder.initial(source, own_clock),
        make_estimator=builder,
        rig_ids=list(cal.rig.ids),
        kappa=kappa,
        record=record,
        output=output,
        file_metadata=lambda kind: file_metadata(kind, cal, source, builder.last, start),
        sigma_columns=spec.covariance,
        udp_out=udp_out,
        display=live_display(LiveView(enabled=not out.quiet), logs),
        sinks=[*logs, *bags],
        duration_s=None if own_clock else duration,
        integrate_pose=not out.quiet,
        on_warning=lambda message: print_warnings([f"{source.name}: {message}"]),
    )
    print_end(out, summary, record, output, [*bags, *logs])
