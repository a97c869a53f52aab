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
    reference_smoothing,
    require_estimates,
)
from ldvtool.cli.estimator_options import (
    BandwidthOption,
    BeamNoiseOption,
    CovarianceOption,
    EstimatorOption,
    GateOption,
    ModelOption,
    check_estimator_options,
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
            metavar="RECORDING",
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
    reference: Annotated[
        Path | None,
        typer.Option(
            "--reference",
            help="Reference twist table of the same motion (for example from ldvtool track): "
            "its clock offset is estimated by cross-correlating the beam values the two imply, "
            "then it is compared like --truth on common times and drawn in --plot.",
            dir_okay=False,
        ),
    ] = None,
    max_offset: Annotated[
        float | None,
        typer.Option(
            "--max-offset",
            help="--reference: largest clock offset searched, s (default: 1 s, or a fifth of "
            "the streams' overlap when that is less).",
            show_default=False,
        ),
    ] = None,
    like_reference: Annotated[
        bool,
        typer.Option(
            "--like-reference",
            help="--reference: compare (and plot) the LDV's twists seen through the reference's "
            "own filter at the reference's times (its window_s and polyorder, as ldvtool track "
            "writes them), so that both have the same bandwidth; without it the estimator's "
            "twists are compared as they are.",
        ),
    ] = False,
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
    estimator: EstimatorOption = "interp",
    beam_noise: BeamNoiseOption = None,
    bandwidth: BandwidthOption = 0.5,
    model: ModelOption = "ca",
    gate: GateOption = None,
    covariance: CovarianceOption = False,
    json_out: JsonOption = False,
    quiet: QuietOption = False,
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
    from concurrent.futures import Future, ThreadPoolExecutor

    import numpy as np

    from ldvtool.core.pipeline import (
        DEFAULT_GAP_PERIODS,
        SilenceTracker,
        beam_period_s,
        concatenate_series,
        default_max_gap_s,
        estimate_beam_period_s,
    )
    from ldvtool.errors import OptionError, RecordingError
    from ldvtool.io.atomic import check_writable
    from ldvtool.io.calibration import load_calibration
    from ldvtool.io.provenance import provenance_entry
    from ldvtool.io.recording import RecordingReader
    from ldvtool.io.results import TwistTableWriter
    from ldvtool.io.tables import file_kind

    out = Output(json_out, quiet)
    choice = check_estimator_options(
        estimator, beam_noise, bandwidth, model, gate, covariance, live=False
    )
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
    for name, p in (("--truth", truth), ("--reference", reference)):
        if p is not None and Path(p).resolve() == Path(output).resolve():
            raise OptionError(f"-o must differ from {name}: it would overwrite it")
    if max_offset is not None and reference is None:
        raise OptionError("--max-offset needs --reference")
    check_writable(output, pose_out, plot)
    cal = load_calibration(Path(calibration))
    rig = cal.rig
    if truth is not None and reference is not None:
        raise OptionError("give --truth or --reference, not both")
    if max_offset is not None and not (math.isfinite(max_offset) and max_offset > 0):
        raise OptionError(f"--max-offset must be a positive number of s, got {max_offset}")
    if like_reference and reference is None:
        raise OptionError("--like-reference needs --reference")
    truth_series = None
    ref_filter = None
    compare_to = truth if truth is not None else reference
    if compare_to is not None:
        from ldvtool.core.model import shift_twist
        from ldvtool.core.samples import TwistSeries
        from ldvtool.io.results import read_twist_table

        truth_series, truth_meta = read_twist_table(compare_to)
        require_estimates(truth_series, compare_to)
        if like_reference:
            ref_filter = _reference_window(truth_meta, compare_to)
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
    sigma = _beam_noise(choice.beam_noise_mm_s, first, rig)
    solver = _Solver(choice, rig, mode, rate, gap, sigma)
    latency_slots = solver.latency_slots
    latency_s = solver.latency_s
    meta = {
        "recording": str(recording),
        "calibration": str(calibration),
        "mode": mode,
        "rate_hz": rate,
        "max_gap_s": gap,
        "latency_slots": latency_slots if math.isfinite(latency_s) else None,
        "latency_s": latency_s if math.isfinite(latency_s) else None,
        "method": solver.method,
        "estimator": choice.name,
        "beam_noise_mm_s": np.asarray(sigma).tolist(),
        "provenance": provenance_entry(),
    }
    tracker = SilenceTracker(rig.ids, gap)
    keep = pose_out is not None or compare_to is not None or plot is not None
    offset = None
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
        with (
            TwistTableWriter(output, rig.origin_mm, meta, sigma_columns=covariance) as writer,
            ThreadPoolExecutor(1) as worker,
        ):
            # a chunk is solved in the worker while the next one is read and the twists of the
            # one before are written (the solvers' compiled loops run without the GIL)
            done = 0
            pending: Future[Any] | None = None
            for chunk in _chain(first, chunks):
                job = worker.submit(solver.push, chunk)
                tracker.update(chunk)
                if pending is not None:
                    consume(pending.result())
                pending = job
                done += len(chunk)
                if progress is not None:
                    progress.update(task, completed=done)
            if pending is not None:
                consume(pending.result())
            consume(solver.finish())
            stretches = tracker.finish()
            series = concatenate_series(kept, rig.origin_mm) if keep else None
            compared = None
            if reference is not None and series is not None:
                truth_series, offset = _align(
                    out, series, truth_series, reference, max_offset, rig.matrix()
                )
                if ref_filter is not None:
                    compared = _through_filter(series, truth_series, *ref_filter, gap)
                    out.print(
                        f"compared through the reference's filter ({ref_filter[0] * 1e3:.3g} ms "
                        f"window, degree {ref_filter[1]}) at its {len(compared)} times"
                    )
            result = _finish_outputs(
                out,
                series,
                truth_series,
                pose_out,
                plot,
                drift_after,
                str(recording),
                "reference" if reference is not None else "truth",
                compared,
            )
    finally:
        if progress is not None:
            progress.stop()
    n_in = solver.rows_in
    meta_final = solver.metadata()
    out.print(
        f"replayed {recording}: {n_in} samples -> {rows_out} twists "
        f"({ok_rows} solved, {rows_out - ok_rows} flagged), {mode} at {rate:g} Hz, "
        f"estimator {choice.name}, latency "
        + (
            f"{latency_slots} slots ({latency_s * 1e3:.3g} ms)"
            if math.isfinite(latency_s)
            else "offline"
        )
        + f"; wrote {output}"
    )
    if meta_final.get("rejected"):
        out.print(
            f"outlier test ({choice.gate:g} sigma): {meta_final['rejected']} samples rejected"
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
        "estimator": meta_final,
        "origin_mm": rig.origin_mm.tolist(),
        "silent_stretches": [
            {"beam": s.beam, "from_s": s.t_from_s, "to_s": s.t_to_s} for s in stretches
        ],
        "pose_out": None if pose_out is None else str(pose_out),
        "plot": None if plot is None else str(plot),
    }
    if result is not None:
        payload["metrics"] = result.to_dict()
    if offset is not None:
        payload["reference"] = {
            "offset_s": offset.offset_s,
            "offset_sigma_s": offset.sigma_s,
            "correlation": offset.correlation,
            "filter": None
            if ref_filter is None
            else {"window_s": ref_filter[0], "polyorder": ref_filter[1]},
        }
    out.emit_json(payload)


def _beam_noise(given: float | None, first: Any, rig: Any) -> Any:
    """The beam noise (N,) mm/s: as given, or measured from the recording's first chunk."""
    import numpy as np

    from ldvtool.core.kalman import estimate_beam_noise

    if given is not None:
        return np.full(rig.n_beams, float(given))
    rows = np.array([rig.index_of(int(b)) for b in np.unique(first.beam)])
    index = np.searchsorted(np.unique(first.beam), first.beam)
    return estimate_beam_noise(rows[index], first.velocity_mm_s, rig.n_beams, first.valid)


class _Solver:
    """The chosen estimator behind one push/finish interface.

    interp uses the batch pipeline (the fastest path, bit for bit the streaming one) after the
    spike test; kalman and smoother their streaming estimators.
    """

    def __init__(self, choice: Any, rig: Any, mode: str, rate: float, gap: float, sigma: Any):
        import numpy as np

        from ldvtool.cli.estimator_options import build_estimator
        from ldvtool.core.pipeline import InterpolationPipeline

        self.choice = choice
        self.rig = rig
        self.rows_in = 0
        self.despike = None
        self.sigma = np.asarray(sigma, dtype=np.float64)
        if choice.name == "interp":
            self.pipe: Any = InterpolationPipeline(rig, gap)
            if math.isfinite(choice.gate):
                from ldvtool.core.despike import Despiker

                self.despike = Despiker(rig.ids, sigma, choice.gate)
            self.latency_slots = rig.n_beams - 1 if mode == "time-division" else 0
            self.latency_s = self.latency_slots / rate if mode == "time-division" else 0.0
            self.method = "interpolation pipeline (Sec. 3.5, Fig. 6), least squares (Eq. 6)"
            if choice.covariance:
                from ldvtool.core.solver import covariance

                self._cov = covariance(rig.matrix(), self.sigma)
        else:
            self.est = build_estimator(choice, rig, mode, rate, sigma, gap)
            self.latency_slots = self.est.latency_slots
            self.latency_s = self.est.latency_s
            self.method = (
                "Kalman filter over the twist"
                if choice.name == "kalman"
                else "Kalman filter and Rauch-Tung-Striebel smoother"
            ) + f" ({choice.model} model, {choice.bandwidth_hz:g} Hz bandwidth)"

    def _interp_cov(self, series: Any) -> Any:
        import numpy as np

        if not self.choice.covariance or len(series) == 0:
            return series
        cov = np.full((len(series), 6, 6), np.nan)
        n_used = getattr(series, "n_used", None)
        full = series.ok if n_used is None else series.ok & (np.asarray(n_used) == self.rig.n_beams)
        cov[full] = self._cov
        series.covariance = cov
        return series

    def push(self, chunk: Any) -> Any:
        self.rows_in += len(chunk)
        if self.choice.name == "interp":
            if self.despike is not None:
                chunk = self.despike.apply(chunk)
            return self._interp_cov(self.pipe.push(chunk))
        return self.est.update(chunk)

    def finish(self) -> Any:
        if self.choice.name == "interp":
            return self._interp_cov(self.pipe.finish())
        return self.est.finish()

    def metadata(self) -> dict[str, Any]:
        if self.choice.name == "interp":
            md: dict[str, Any] = {
                "estimator": "interp",
                "latency_slots": self.latency_slots,
                "latency_s": self.latency_s,
                "spike_test_sigma": self.choice.gate,
                "rejected": self.despike.n_rejected if self.despike is not None else 0,
            }
        else:
            md = self.est.metadata()
        md["beam_noise_mm_s"] = self.sigma.tolist()
        return md


def _chain(first: Any, rest: Any) -> Any:
    yield first
    yield from rest


def _align(
    out: Output, series: Any, ref: Any, path: Path, max_offset: float | None, A: Any
) -> tuple[Any, Any]:
    """The reference on the recording's clock, and the offset found (printed).

    The offset is the cross-correlation of the beam values ``A X`` the two twist streams imply
    (``A`` the rig's matrix at the estimate's origin), which a calibration error hardly shifts.
    """
    from ldvtool.core.model import shift_twist
    from ldvtool.core.reference import estimate_beam_offset
    from ldvtool.core.samples import TwistSeries
    from ldvtool.errors import RecordingError

    if ref.t_s[-1] < series.t_s[0] or ref.t_s[0] > series.t_s[-1]:
        raise RecordingError(path, "the reference does not overlap the recording in time")
    ref_twist = shift_twist(ref.twist, ref.origin_mm, series.origin_mm)
    try:
        off = estimate_beam_offset(A, series.t_s, series.twist, ref.t_s, ref_twist, max_offset)
    except ValueError as exc:
        raise RecordingError(path, str(exc)) from None
    spread = (
        f"+/- {off.sigma_s * 1e3:.3f} ms"
        if math.isfinite(off.sigma_s)
        else "uncertainty unknown: the overlap is too short to compare segments"
    )
    out.print(
        f"reference clock offset: {off.offset_s * 1e3:+.3f} ms "
        f"({spread}, correlation {off.correlation:.4f}); added to the reference's times"
    )
    shifted = TwistSeries(ref.t_s + off.offset_s, ref.twist, ref.origin_mm, ref.ok)
    return shifted, off


def _reference_window(meta: dict[str, Any], path: Path) -> tuple[float, int]:
    """The reference's fitting window (s) and degree, from its metadata (for
    ``--like-reference``)."""
    from ldvtool.errors import InputFileError

    window_s, order = reference_smoothing(meta, path)
    if window_s == 0:
        raise InputFileError(
            path,
            "does not state its fitting window (window_s) for --like-reference; "
            "ldvtool track writes it",
        )
    return window_s, order


def _through_filter(series: Any, ref: Any, window_s: float, order: int, gap: float) -> Any:
    """The twists of ``series`` seen through the reference's filter at the reference's times
    (those inside the recording; ``ok`` where the filter's window is covered)."""
    import numpy as np

    from ldvtool.core.refine import smoothed_beam_values
    from ldvtool.core.samples import TwistSeries

    t_q = ref.t_s[(ref.t_s >= series.t_s[0]) & (ref.t_s <= series.t_s[-1])]
    k = len(series)
    # each DOF is a stream of its own: the filter is linear, like the solve
    values, available = smoothed_beam_values(
        t_q,
        np.repeat(series.t_s, 6),
        np.tile(np.arange(6), k),
        series.twist.reshape(-1),
        np.repeat(series.ok, 6),
        6,
        window_s,
        order,
        gap,
    )
    ok = np.asarray(available.all(axis=1), dtype=bool)
    return TwistSeries(t_q, np.where(ok[:, None], values, 0.0), series.origin_mm, ok)


def _integrated(series: Any, title: str) -> tuple[int, Any, Any]:
    """From the first solved row on: its index, the times (K,) and the integrated poses."""
    import numpy as np

    from ldvtool.core.metrics import fill_missing
    from ldvtool.core.se3 import integrate_twists
    from ldvtool.errors import RecordingError

    have = np.flatnonzero(series.ok)
    if len(have) == 0:
        raise RecordingError(title, "no row could be solved: no twist to integrate or compare")
    lo = int(have[0])
    t_p = series.t_s[lo:]
    return lo, t_p, integrate_twists(t_p, fill_missing(t_p, series.twist[lo:]))


def _finish_outputs(
    out: Output,
    series: Any,
    truth_series: Any,
    pose_out: Path | None,
    plot: Path | None,
    drift_after: float,
    title: str,
    label: str = "truth",
    compared: Any = None,
) -> Any:
    """Pose file, metrics and figure from the kept twists; returns the metrics or None.

    ``compared``, if given, stands for ``series`` in the metrics and the figure (the LDV's
    twists through the reference's filter); the pose file is always integrated from ``series``.
    """
    if series is None:
        return None
    import numpy as np

    from ldvtool.core.metrics import compare, fill_missing, truth_at
    from ldvtool.core.se3 import integrate_twists, pose_components
    from ldvtool.errors import RecordingError

    # the pose starts at the first solved row
    lo, t_p, poses = _integrated(series, title)
    if pose_out is not None:
        from ldvtool.io.results import write_pose

        write_pose(
            pose_out,
            t_p,
            poses,
            {"origin_mm": series.origin_mm.tolist(), "frame": "calibration axes, origin c"},
        )
    how = ""
    if compared is not None:
        series = compared
        lo, t_p, poses = _integrated(series, title)
        how = " through the reference's filter"
    metrics = None
    truth_tw = truth_pose = None
    if truth_series is not None:
        metrics = compare(series, truth_series, drift_after)
        if metrics.n_rows == 0:
            raise RecordingError(title, f"the {label} file does not overlap the recording in time")
        _print_metrics(out, metrics, label)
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
            title=f"{title}{how}: velocity (top) and integrated pose (bottom)",
            truth_label=label,
        )
    return metrics


def _print_metrics(out: Output, m: Any, label: str = "truth") -> None:
    import math as _m

    from rich.table import Table

    tab = Table(
        title=f"Errors against the {label} ({m.n_rows} rows; Table 1 / Sec. 4.3)",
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
