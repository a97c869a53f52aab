"""``ldvtool replay``: offline solve of a recording with the paper's pipeline, metrics, plots."""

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
)

#: Silent stretches listed one by one in human output (the rest are counted).
SHOWN_STRETCHES = 5


def acquisition_timing(
    metadata: dict[str, Any], acquisition: dict[str, Any]
) -> tuple[str | None, float | None]:
    """(mode, rate in Hz) from the recording's metadata, else the calibration's acquisition."""
    for src in (metadata, acquisition):
        mode = src.get("mode")
        if mode == "time-division" and _number(src.get("slot_rate_hz")):
            return mode, float(src["slot_rate_hz"])
        if mode == "simultaneous" and _number(src.get("sample_rate_hz")):
            return mode, float(src["sample_rate_hz"])
    return None, None


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


@handle_errors
def replay(
    recording: Annotated[
        Path,
        typer.Argument(
            help="Recording to solve (.csv or .h5), as written by simulate/measure.",
            show_default=False,
            dir_okay=False,
        ),
    ],
    calibration: CalibrationOption,
    output: Annotated[
        Path,
        typer.Option(
            "--output",
            "-o",
            help="Twist table to write (.csv or .h5): t_s, w (rad/s), "
            "v (mm/s) at the calibration's origin, plus ok and beams_used.",
            dir_okay=False,
        ),
    ],
    pose_out: Annotated[
        Path | None,
        typer.Option(
            "--pose-out",
            help="Integrated pose: .tum (metres, TUM format) or .csv (mm).",
            dir_okay=False,
        ),
    ] = None,
    truth: Annotated[
        Path | None,
        typer.Option(
            "--truth",
            help="Ground-truth or reference twist table (.csv/.h5): print "
            "Table 1 figures (bias, std, RMS per DOF and norm; 10-s pose drift).",
            dir_okay=False,
        ),
    ] = None,
    plot: Annotated[
        Path | None,
        typer.Option(
            "--plot", help="Figure like the paper's Fig. 8 (.png or .pdf).", dir_okay=False
        ),
    ] = None,
    max_gap: Annotated[
        float | None,
        typer.Option(
            "--max-gap",
            help="Longest gap between two valid samples of a beam that is "
            "interpolated across, s (default 2.5 beam periods).",
        ),
    ] = None,
    drift_after: Annotated[
        float, typer.Option("--drift-after", help="Time after the start for the drift, s.")
    ] = 10.0,
    chunk_rows: Annotated[
        int, typer.Option("--chunk-rows", help="Samples read and solved per chunk.")
    ] = 1 << 18,
    json_out: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """Solve a recording offline with the paper's pipeline (Sec. 3.5, Fig. 6).

    Time-division: at every sample time, the sampled beam's value and every other beam's value
    linearly interpolated between its neighbouring valid samples, then Eq. 6 at the stored
    origin (latency N - 1 slots). Simultaneous: each instant solved directly. Samples marked
    invalid are left out; rows with too few beams are flagged (ok = 0), not invented. The
    recording is processed in chunks, so its length is not limited by memory when only -o is
    given (--pose-out, --truth and --plot keep the twists in memory).
    """
    import numpy as np

    from ldvtool.core.pipeline import (
        DEFAULT_GAP_PERIODS,
        InterpolationPipeline,
        SilenceTracker,
        beam_period_s,
        concatenate_series,
        default_max_gap_s,
        estimate_beam_period_s,
    )
    from ldvtool.errors import OptionError, RecordingError
    from ldvtool.io.calibration import load_calibration
    from ldvtool.io.provenance import provenance_entry
    from ldvtool.io.recording import RecordingReader, file_kind
    from ldvtool.io.results import TwistTableWriter

    out = Output(json_out, quiet)
    file_kind(output)
    if pose_out is not None and Path(pose_out).suffix.lower() not in (".tum", ".csv"):
        raise OptionError(f"--pose-out must end in .tum or .csv, got {pose_out}")
    if plot is not None and Path(plot).suffix.lower() not in (".png", ".pdf"):
        raise OptionError(f"--plot must end in .png or .pdf, got {plot}")
    if max_gap is not None and not (math.isfinite(max_gap) and max_gap > 0):
        raise OptionError(f"--max-gap must be a positive number of s, got {max_gap}")
    if chunk_rows < 1:
        raise OptionError(f"--chunk-rows must be positive, got {chunk_rows}")
    if not (math.isfinite(drift_after) and drift_after > 0):
        raise OptionError(f"--drift-after must be a positive number of s, got {drift_after}")
    for p in (pose_out, plot):
        if p is not None and Path(p).resolve() in (
            Path(output).resolve(),
            Path(recording).resolve(),
        ):
            raise OptionError(f"{p}: output files must differ from each other and the recording")
    if Path(output).resolve() == Path(recording).resolve():
        raise OptionError("-o must not be the recording itself")
    cal = load_calibration(Path(calibration))
    rig = cal.rig
    truth_series = None
    if truth is not None:
        from ldvtool.core.model import shift_twist
        from ldvtool.core.samples import TwistSeries
        from ldvtool.io.results import read_twist_table

        truth_series, _ = read_twist_table(truth)
        if not np.allclose(truth_series.origin_mm, rig.origin_mm):
            truth_series = TwistSeries(
                truth_series.t_s,
                shift_twist(truth_series.twist, truth_series.origin_mm, rig.origin_mm),
                rig.origin_mm,
                truth_series.ok,
            )
    reader = RecordingReader(recording, known_ids=rig.ids, chunk_rows=chunk_rows)
    mode, rate = acquisition_timing(reader.metadata, cal.acquisition)
    chunks = reader.chunks()
    first = next(chunks)
    if mode is None:
        period = estimate_beam_period_s(first)
        if not math.isfinite(period):
            raise RecordingError(recording, "cannot tell the beam sampling period: give --max-gap")
        mode = "time-division" if len(np.unique(first.t_s)) == len(first) else "simultaneous"
        rate = rig.n_beams / period if mode == "time-division" else 1.0 / period
    assert rate is not None
    gap = max_gap if max_gap is not None else default_max_gap_s(rig.n_beams, mode, rate)
    latency_slots = rig.n_beams - 1 if mode == "time-division" else 0
    latency_s = latency_slots / rate if mode == "time-division" else 0.0
    meta = {
        "recording": str(recording),
        "calibration": str(calibration),
        "mode": mode,
        "rate_hz": rate,
        "max_gap_s": gap,
        "latency_slots": latency_slots,
        "latency_s": latency_s,
        "method": "interpolation pipeline (Sec. 3.5, Fig. 6), least squares (Eq. 6)",
        "provenance": provenance_entry(),
    }
    pipe = InterpolationPipeline(rig, gap)
    tracker = SilenceTracker(rig.ids, gap)
    keep = pose_out is not None or truth is not None or plot is not None
    kept: list[Any] = []
    rows_out = 0
    ok_rows = 0
    progress = None
    if out.progress_enabled:
        from rich.progress import Progress

        progress = Progress(console=out.err, transient=True)
        progress.start()
        task = progress.add_task("replaying", total=reader.n_rows)

    def consume(block: Any) -> None:
        nonlocal rows_out, ok_rows
        if len(block) == 0:
            return
        writer.write(block)
        rows_out += len(block)
        ok_rows += int(block.ok.sum())
        if keep:
            kept.append(block)

    try:
        with TwistTableWriter(output, rig.origin_mm, meta) as writer:
            done = 0
            for chunk in _chain(first, chunks):
                tracker.update(chunk)
                consume(pipe.push(chunk))
                done += len(chunk)
                if progress is not None:
                    progress.update(task, completed=done)
            consume(pipe.finish())
            stretches = tracker.finish()
            series = concatenate_series(kept, rig.origin_mm) if keep else None
            result = _finish_outputs(
                out, series, truth_series, pose_out, plot, drift_after, str(recording)
            )
    finally:
        if progress is not None:
            progress.stop()
    n_in = pipe.rows_in
    out.print(
        f"replayed {recording}: {n_in} samples -> {rows_out} twists "
        f"({ok_rows} solved, {rows_out - ok_rows} flagged), {mode} at {rate:g} Hz, "
        f"latency {latency_slots} slots ({latency_s * 1e3:.3g} ms); wrote {output}"
    )
    if pose_out is not None:
        out.print(f"wrote {pose_out}: integrated pose")
    if plot is not None:
        out.print(f"wrote {plot}")
    if stretches:
        shown = "; ".join(
            f"beam {s.beam} {s.t_from_s:.4f}-"
            + ("end" if math.isnan(s.t_to_s) else f"{s.t_to_s:.4f}")
            + " s"
            for s in stretches[:SHOWN_STRETCHES]
        )
        more = (
            f" and {len(stretches) - SHOWN_STRETCHES} more"
            if len(stretches) > SHOWN_STRETCHES
            else ""
        )
        out.warn(
            f"{len(stretches)} silent stretch(es) longer than {gap * 1e3:.3g} ms "
            f"({DEFAULT_GAP_PERIODS if max_gap is None else 'set by --max-gap'}"
            f"{' beam periods' if max_gap is None else ''}), not interpolated across: "
            f"{shown}{more}"
        )
    payload: dict[str, Any] = {
        "recording": str(recording),
        "output": str(output),
        "samples": n_in,
        "twists": rows_out,
        "solved": ok_rows,
        "flagged": rows_out - ok_rows,
        "mode": mode,
        "rate_hz": rate,
        "beam_period_s": beam_period_s(rig.n_beams, mode, rate),
        "max_gap_s": gap,
        "latency_slots": latency_slots,
        "latency_s": latency_s,
        "origin_mm": rig.origin_mm.tolist(),
        "silent_stretches": [
            {"beam": s.beam, "from_s": s.t_from_s, "to_s": s.t_to_s} for s in stretches
        ],
        "pose_out": None if pose_out is None else str(pose_out),
        "plot": None if plot is None else str(plot),
    }
    if result is not None:
        payload["metrics"] = result.to_dict()
    out.emit_json(payload)


def _chain(first: Any, rest: Any) -> Any:
    yield first
    yield from rest


def _finish_outputs(
    out: Output,
    series: Any,
    truth_series: Any,
    pose_out: Path | None,
    plot: Path | None,
    drift_after: float,
    title: str,
) -> Any:
    """Pose file, metrics and figure from the kept twists; returns the metrics or None."""
    if series is None:
        return None
    import numpy as np

    from ldvtool.core.metrics import compare, fill_missing, truth_at
    from ldvtool.core.se3 import integrate_twists, pose_components
    from ldvtool.errors import RecordingError

    t = series.t_s
    have = np.flatnonzero(series.ok)
    if len(have) == 0:
        raise RecordingError(title, "no row could be solved: no twist to integrate or compare")
    # the pose starts at the first solved row
    lo = int(have[0])
    t_p = t[lo:]
    X = fill_missing(t_p, series.twist[lo:])
    poses = integrate_twists(t_p, X)
    if pose_out is not None:
        from ldvtool.io.results import write_pose

        write_pose(
            pose_out,
            t_p,
            poses,
            {"origin_mm": series.origin_mm.tolist(), "frame": "calibration axes, origin c"},
        )
    metrics = None
    truth_tw = truth_pose = None
    if truth_series is not None:
        metrics = compare(series, truth_series, drift_after)
        if metrics.n_rows == 0:
            raise RecordingError(title, "the truth file does not overlap the recording in time")
        _print_metrics(out, metrics)
        truth_tw = truth_at(truth_series, t_p)
        if np.all(np.isfinite(truth_tw[0])):
            truth_pose = pose_components(integrate_twists(t_p, fill_missing(t_p, truth_tw)))
    if plot is not None:
        from ldvtool.plots.replay import plot_replay

        plot_replay(
            plot,
            t_p,
            series.twist[lo:],
            pose_components(poses),
            truth_tw,
            truth_pose,
            title=f"{title}: velocity (top) and integrated pose (bottom)",
        )
    return metrics


def _print_metrics(out: Output, m: Any) -> None:
    import math as _m

    from rich.table import Table

    tab = Table(
        title=f"Errors against the truth ({m.n_rows} rows; Table 1 / Sec. 4.3)",
        title_justify="left",
    )
    tab.add_column("DOF")
    tab.add_column("unit")
    tab.add_column("mean (bias)", justify="right")
    tab.add_column("std", justify="right")
    tab.add_column("RMS", justify="right")
    for name, st in m.errors.items():
        rot = name in ("wx", "wy", "wz", "|w|")
        f = _m.degrees if rot else float
        tab.add_row(
            name,
            "deg/s" if rot else "mm/s",
            f"{f(st.mean):.4g}",
            f"{f(st.std):.4g}",
            f"{f(st.rms):.4g}",
        )
    out.print(tab)
    out.print(
        f"drift after {m.drift_time_s:.3g} s: rotation {m.drift_rotation_angle_deg:.4g} deg "
        f"{fmt_vec(m.drift_rotation_deg, 3)} deg, translation "
        f"{m.drift_translation_norm_mm:.4g} mm {fmt_vec(m.drift_translation_mm, 3)} mm"
    )
