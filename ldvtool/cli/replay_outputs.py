"""What ``ldvtool replay`` writes and prints around :func:`ldvtool.core.replay.replay_recording`:
the writers it passes in for the twist table, the pose file and the figure, and the human
report of the :class:`~ldvtool.core.replay.ReplayResult`."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ldvtool.cli.common import Output, fmt_vec
from ldvtool.cli.rig_report import print_replay_calibration

if TYPE_CHECKING:
    from ldvtool.core.estimators import EstimatorSpec
    from ldvtool.core.replay import ReplayResult

#: Silent stretches listed one by one in human output (the rest are counted).
SHOWN_STRETCHES = 5


def check_replay_outputs(
    recording: Path,
    calibration: Path,
    outputs: dict[str, Path | None],
    comparisons: dict[str, Path | None],
    *,
    force: bool,
    json_out: bool,
) -> None:
    """Before any work: something is asked for (an output, a comparison or ``--json``), the
    outputs have the suffixes they need, and :func:`ldvtool.io.atomic.check_outputs` accepts
    them (``outputs`` and ``comparisons``: option name to path)."""
    from ldvtool.errors import OptionError
    from ldvtool.io.atomic import check_outputs
    from ldvtool.io.uff import twist_kind

    if not json_out and all(p is None for p in (*outputs.values(), *comparisons.values())):
        raise OptionError(
            "nothing to do: give -o, --pose-out, --truth, --reference, --plot, --rerun, --bag, "
            "--beams-uff or --json"
        )
    for name, suffixes in (("--pose-out", (".tum", ".csv")), ("--plot", (".png", ".pdf"))):
        p = outputs[name]
        if p is not None and p.suffix.lower() not in suffixes:
            raise OptionError(f"{name} must end in {' or '.join(suffixes)}, got {p}")
    if outputs["--output"] is not None:
        twist_kind(outputs["--output"])
    inputs = {"the recording": recording, "the calibration": calibration, **comparisons}
    check_outputs(outputs, force=force, inputs=inputs)


def twist_writer(
    output: Path | None,
    recording: Path,
    calibration: Path,
    rig: Any,
    sigmas: bool,
    error_model: Any = None,
    reference: bool = False,
) -> Any:
    """``open_output`` of :func:`~ldvtool.core.replay.replay_recording`: the twist table (None
    without ``output``; with ``sigmas`` and the calibration's ``error_model``, its 1-sigma
    columns are the noise's, the calibration's and the total's; with a ``reference``, a CSV
    keeps room in its header for the alignment given at the end)."""
    if output is None:
        return None
    from ldvtool.io.provenance import provenance_entry
    from ldvtool.io.results import TwistTableWriter

    def open_output(meta: dict[str, Any]) -> Any:
        meta = {"recording": str(recording), "calibration": str(calibration), **meta}
        meta["provenance"] = provenance_entry()
        if output.suffix.lower() == ".uff":
            from ldvtool.io.uff import UffTwistWriter

            return UffTwistWriter(output, rig.origin_mm, meta)
        return TwistTableWriter(
            output,
            rig.origin_mm,
            meta,
            sigma_columns=sigmas,
            calibration=error_model,
            late_metadata=reference,
        )

    return open_output


def pose_writer(path: Path | None, rig: Any) -> Any:
    """``write_pose`` of :func:`~ldvtool.core.replay.replay_recording` (None without a path):
    the file's metadata are the origin, the frame and those the replay adds (the reference's
    alignment)."""
    if path is None:
        return None
    from ldvtool.io.results import write_pose

    md = {"origin_mm": rig.origin_mm.tolist(), "frame": "calibration axes, origin c"}
    return lambda t_s, poses, extra: write_pose(path, t_s, poses, {**md, **extra})


def figure(path: Path | None, title: str) -> Any:
    """``draw`` of :func:`~ldvtool.core.replay.replay_recording` (None without a path)."""
    if path is None:
        return None

    def draw(fig: Any) -> None:
        from ldvtool.plots.replay import plot_replay

        how = " through the reference's filter" if fig.through_filter else ""
        plot_replay(
            path,
            fig.t_s,
            fig.twist,
            fig.pose,
            fig.truth_twist,
            fig.truth_pose,
            title=f"{title}{how}: velocity (top) and integrated pose (bottom)",
            truth_label=fig.label,
        )

    return draw


def _print_offset(out: Output, off: Any) -> None:
    spread = (
        f"+/- {off.sigma_s * 1e3:.3f} ms"
        if math.isfinite(off.sigma_s)
        else "uncertainty unknown: the overlap is too short to compare segments"
    )
    out.print(
        f"reference clock offset: {off.offset_s * 1e3:+.3f} ms "
        f"({spread}, correlation {off.correlation:.4f}); added to the reference's times"
    )
    for line in [] if off.frame is None else off.frame.summary_lines():
        out.print(line)


def _warn_silences(out: Output, stretches: list[Any], gap: float, default: bool) -> None:
    from ldvtool.core.timing import DEFAULT_GAP_PERIODS

    shown = "; ".join(
        f"beam {s.beam} {s.t_from_s:.4f}-"
        + ("end" if math.isnan(s.t_to_s) else f"{s.t_to_s:.4f}")
        + " s"
        for s in stretches[:SHOWN_STRETCHES]
    )
    more = (
        f" and {len(stretches) - SHOWN_STRETCHES} more" if len(stretches) > SHOWN_STRETCHES else ""
    )
    out.warn(
        f"{len(stretches)} silent stretch(es) longer than {gap * 1e3:.3g} ms "
        f"({DEFAULT_GAP_PERIODS if default else 'set by --max-gap'}"
        f"{' beam periods' if default else ''}), not interpolated across: "
        f"{shown}{more}"
    )


def print_report(
    out: Output,
    res: ReplayResult,
    spec: EstimatorSpec,
    recording: Path,
    output: Path | None,
    pose_out: Path | None,
    plot: Path | None,
    default_gap: bool,
    compared: Path | None = None,
) -> None:
    """The human output of a replay: the reference's offset, whether the truth or reference
    (the file ``compared``) belongs to the recording, the metrics, the summary line, the files
    written, the silent stretches (``default_gap``: the gap was not set by --max-gap)."""
    if res.offset is not None:
        _print_offset(out, res.offset)
    if res.agreement is not None and (problems := res.agreement.problems()):
        out.warn(f"{compared} does not match {recording}: {'; '.join(problems)}")
    if res.reference_filter is not None:
        window_s, order = res.reference_filter
        out.print(
            f"compared through the reference's filter ({window_s * 1e3:.3g} ms "
            f"window, degree {order}) at its {res.compared_rows} times"
        )
    if res.metrics is not None:
        _print_metrics(out, res.metrics, res.label)
    print_replay_calibration(out, res)
    finite = math.isfinite(res.latency_s)
    out.print(
        f"replayed {recording}: {res.samples} samples -> {res.twists} twists "
        f"({res.solved} solved, {res.flagged} flagged), {res.mode} at {res.rate_hz:g} Hz, "
        f"estimator {spec.name}, latency "
        + (f"{res.latency_slots} slots ({res.latency_s * 1e3:.3g} ms)" if finite else "offline")
        + ("" if output is None else f"; wrote {output}")
    )
    if res.estimator.get("rejected"):
        out.print(
            f"outlier test ({spec.gate:g} sigma): {res.estimator['rejected']} samples rejected"
        )
    if pose_out is not None:
        out.print(f"wrote {pose_out}: integrated pose")
    if plot is not None:
        out.print(f"wrote {plot}")
    if res.silent_stretches:
        _warn_silences(out, res.silent_stretches, res.max_gap_s, default_gap)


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
