"""``ldvtool replay``: offline solve of a recording with the paper's pipeline, metrics, plots.

The work is :func:`ldvtool.core.replay.replay_recording`; this module reads the options and the
comparison table, opens the outputs and prints the result.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from ldvtool.cli.common import CalibrationOption, Output, reference_smoothing, require_estimates
from ldvtool.cli.estimator_options import MaxGapOption, estimator_options
from ldvtool.cli.export_options import (
    ExportRequest,
    export_options,
    exports,
    import_options,
    replay_exports,
)
from ldvtool.cli.output_options import output_options
from ldvtool.cli.progress import progress_callback
from ldvtool.cli.reference_options import (
    ReferenceColumnsOption,
    ReferenceFormatOption,
    ReferenceFrameOption,
    ReferenceShiftOption,
    ReferenceTopicOption,
    alignment_message,
    read_reference_option,
    reference_how,
)
from ldvtool.cli.replay_options import (
    ChunkRowsOption,
    DriftAfterOption,
    LikeReferenceOption,
    MaxOffsetOption,
    PlotOption,
    PoseOutOption,
    RecordingArgument,
    ReferenceOption,
    TruthOption,
    TwistOutputOption,
)
from ldvtool.cli.replay_outputs import (
    check_replay_outputs,
    figure,
    pose_writer,
    print_report,
    twist_writer,
)
from ldvtool.cli.rig_report import replay_error_model
from ldvtool.cli.viz_options import RerunRequest, replay_with_rerun, rerun_options, rerun_target

if TYPE_CHECKING:
    from ldvtool.core.estimators import EstimatorSpec


@output_options
@export_options(uff=True)
@rerun_options
@estimator_options(live=False)
def replay(
    recording: RecordingArgument,
    calibration: CalibrationOption,
    *,
    output: TwistOutputOption = None,
    pose_out: PoseOutOption = None,
    truth: TruthOption = None,
    reference: ReferenceOption = None,
    reference_format: ReferenceFormatOption = "auto",
    reference_topic: ReferenceTopicOption = None,
    reference_columns: ReferenceColumnsOption = None,
    reference_frame: ReferenceFrameOption = None,
    reference_shift: ReferenceShiftOption = None,
    max_offset: MaxOffsetOption = None,
    like_reference: LikeReferenceOption = False,
    plot: PlotOption = None,
    max_gap: MaxGapOption = None,
    drift_after: DriftAfterOption = 10.0,
    chunk_rows: ChunkRowsOption = 1 << 18,
    spec: EstimatorSpec,
    view: RerunRequest,
    export: ExportRequest,
    out: Output,
) -> None:
    """Solve a recording offline, by default with the paper's pipeline (Sec. 3.5, Fig. 6).

    interp, time-division: at every sample time, the sampled beam's value and every other
    beam's value linearly interpolated between its neighbouring valid samples, then Eq. 6 at
    the stored origin (latency N - 1 slots); simultaneous: each instant solved directly. With
    --gate, a per-beam spike test marks speckle spikes invalid first. kalman: one estimate per
    sample from a Kalman filter over the twist; smoother: the same plus a backward pass.
    Samples marked invalid are left out; rows with too few beams are flagged (ok = 0), not
    invented. The recording is processed in chunks, so its length is not limited by memory
    when only -o is given (--pose-out, --truth and --plot keep the twists in memory).
    """
    from ldvtool.cli.common import load_calibration_file, print_warnings
    from ldvtool.core.reference import AlignmentError
    from ldvtool.core.replay import ReplayError, replay_recording
    from ldvtool.core.timing import TimingError
    from ldvtool.errors import OptionError, RecordingError
    from ldvtool.io.recording import RecordingReader

    if max_offset is not None and reference is None:
        raise OptionError("--max-offset needs --reference")
    if truth is not None and reference is not None:
        raise OptionError("give --truth or --reference, not both")
    if like_reference and reference is None:
        raise OptionError("--like-reference needs --reference")
    how = reference_how(
        reference,
        reference_format,
        reference_topic,
        reference_columns,
        reference_frame,
        reference_shift,
    )
    inputs = {"the recording": recording, "the calibration": calibration}
    viz = rerun_target(view, force=out.force, inputs=inputs)
    ex = exports(export, force=out.force, inputs=inputs)
    check_replay_outputs(
        recording,
        calibration,
        {"--output": output, "--pose-out": pose_out, "--plot": plot},
        {"--truth": truth, "--reference": reference},
        force=out.force,
        json_out=out.json_mode or viz is not None or ex.asked,
    )
    cal = load_calibration_file(Path(calibration))
    reader = RecordingReader(recording, cal.rig.ids, chunk_rows, import_options(export))
    print_warnings(reader.warnings)
    table, ref_filter, poses_json = _comparison_table(
        out, truth, reference, like_reference, how, reader
    )
    model = replay_error_model(out, cal, spec.covariance, truth or reference)
    writer = twist_writer(
        output, recording, calibration, cal.rig, spec.covariance, model, reference is not None
    )
    source, open_output = replay_with_rerun(viz, reader, writer, cal, recording)
    poses = pose_writer(pose_out, cal.rig)
    source, open_output, poses = replay_exports(ex, source, open_output, poses, cal)
    with progress_callback(out, "replaying", "samples") as progress:
        try:
            res = replay_recording(
                source,
                cal.rig,
                spec,
                open_output=open_output,
                acquisition=cal.acquisition,
                max_gap_s=max_gap,
                truth=table if truth is not None else None,
                reference=table if reference is not None else None,
                max_offset_s=max_offset,
                reference_filter=ref_filter,
                drift_after_s=drift_after,
                write_pose=poses,
                draw=figure(plot, str(recording)),
                on_progress=None if progress is None else lambda n: progress(n, reader.n_rows),
                calibration=model,
            )
        except TimingError as exc:
            raise RecordingError(recording, f"{exc}: give --max-gap") from None
        except AlignmentError as exc:
            raise RecordingError(
                reference, f"{'' if exc.overlap else 'the reference '}{alignment_message(exc)}"
            ) from None
        except ReplayError as exc:
            raise RecordingError(recording, str(exc)) from None
    print_warnings(f"{recording}: {w}" for w in res.warnings)
    print_report(
        out, res, spec, recording, output, pose_out, plot, max_gap is None, truth or reference
    )
    for what, path in ex.written().items():
        out.print(f"wrote {path} ({'ROS 2 bag' if what == 'bag' else 'beam velocities, UFF 58'})")
    out.emit_json({**res.to_dict(recording, output, pose_out, plot), **ex.written(), **poses_json})


def _comparison_table(
    out: Output,
    truth: Path | None,
    reference: Path | None,
    like_reference: bool,
    how: Any,
    reader: Any,
) -> tuple[Any, Any, dict[str, Any]]:
    """The truth (a twist table) or the reference (a twist table or a tracker's poses), with
    ``--like-reference`` its fitting window (s) and degree (None without), and what
    :func:`read_reference_option` gives ``--json`` of a pose reference."""
    from ldvtool.errors import InputFileError
    from ldvtool.io.results import read_twist_table

    poses: dict[str, Any] = {}
    if truth is not None:
        path = truth
        table, meta = read_twist_table(truth)
        require_estimates(table, truth)
    elif reference is not None:
        path = reference
        table, meta, poses = read_reference_option(out, reference, how, reader.metadata)
    else:
        return None, None, poses
    if not like_reference:
        return table, None, poses
    window_s, order = reference_smoothing(meta, path)
    if window_s == 0:
        raise InputFileError(
            path,
            "does not state its fitting window (window_s) for --like-reference; "
            "ldvtool track writes it",
        )
    return table, (window_s, order), poses
