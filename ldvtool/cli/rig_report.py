"""How commands show what a rig can sense: the predicted per-DOF 1-sigma errors (deg/s and
mm/s, in tables and JSON) and the warning for a nearly degenerate layout."""

from __future__ import annotations

import math
from typing import Any

#: The twist's components, in the order of ``X = (wx, wy, wz, vx, vy, vz)``.
DOF_NAMES = ("wx", "wy", "wz", "vx", "vy", "vz")


def sigma_json(sigma: Any) -> dict[str, float]:
    """Per-DOF 1-sigma (6,) in rad/s and mm/s -> ``{"wx_deg_s": ..., "vz_mm_s": ...}``."""
    return {
        (f"{n}_deg_s" if k < 3 else f"{n}_mm_s"): (
            math.degrees(float(sigma[k])) if k < 3 else float(sigma[k])
        )
        for k, n in enumerate(DOF_NAMES)
    }


def sigma_table(title: str, first: str | None = None, units: bool = True) -> Any:
    """A rich table for per-DOF 1-sigma rows: an optional ``first`` column, then wx, wy, wz
    (deg/s) and vx, vy, vz (mm/s) (without the units for shares: ``units=False``)."""
    from rich.table import Table

    table = Table(title=title, title_justify="left")
    if first is not None:
        table.add_column(first, justify="right")
    for name in DOF_NAMES:
        unit = f" ({'deg/s' if name[0] == 'w' else 'mm/s'})" if units else ""
        table.add_column(f"{name}{unit}", justify="right")
    return table


def sigma_cells(sigma: Any, digits: int = 3) -> list[str]:
    """Per-DOF 1-sigma (6,) in rad/s and mm/s as table cells in deg/s and mm/s (all ``-``
    when one is not finite)."""
    if not all(math.isfinite(float(s)) for s in sigma):
        return ["-"] * 6
    return [f"{math.degrees(float(s)):.{digits}g}" for s in sigma[:3]] + [
        f"{float(s):.{digits}g}" for s in sigma[3:]
    ]


def warn_near_degenerate(out: Any, report: Any) -> None:
    """Warn when a rig (its :class:`~ldvtool.core.conditions.RigReport`) reaches rank 6 only
    through small deviations from a layout that fails a sensing condition."""
    if report.failed_conditions():
        out.warn(
            "rank(A) is 6 only through small deviations from a degenerate layout "
            f"({', '.join(report.failed_conditions())}); expect poor conditioning"
        )


def calibration_error_report(
    out: Any,
    cal: Any,
    noise_sigma: Any,
    motion_scale: Any,
    like: Any = None,
) -> dict[str, Any]:
    """Print the calibration's 1-sigma per DOF (for ``motion_scale`` W,V, or the motion of the
    recording ``like``; ``motion_scale`` as ``--motion-scale`` gives it: (W, V) or None) beside
    the noise's (``noise_sigma``, (6,) rad/s and mm/s), the budget
    per beam and the advice it gives; return the ``--json`` keys (``calibration_sigma``,
    ``calibration_budget``, ``calibration_beam_parts``, ``calibration_sources``,
    ``motion_scale``)."""
    import numpy as np

    from ldvtool.cli.calibration_error_options import DEFAULT_MOTION_SCALE
    from ldvtool.core.calibration_error import budget_lines, expected_covariance, second_moment
    from ldvtool.io.calibration_error import load_error_model, recording_moment

    model = load_error_model(cal)
    for w in model.warnings:
        out.warn(w)
    if like is not None:
        if motion_scale is not None:
            from ldvtool.errors import OptionError

            raise OptionError("give --motion-scale or --like, not both")
        moment = recording_moment(like, cal)
        scale: dict[str, Any] = {"like": str(like)}
        what = f"the motion of {like}"
    else:
        w_rms, v_rms = motion_scale or DEFAULT_MOTION_SCALE
        moment = second_moment(w_rms, v_rms)
        scale = {"w_rms_rad_s": w_rms, "v_rms_mm_s": v_rms}
        what = f"a motion of {w_rms:g} rad/s and {v_rms:g} mm/s RMS per component"
    expected = expected_covariance(model, moment)
    cal_sigma = expected.sigma
    total = np.sqrt(np.asarray(noise_sigma, dtype=float) ** 2 + cal_sigma**2)
    table = sigma_table(f"Predicted 1-sigma error from the calibration, for {what}", "part")
    table.add_row("calibration", *sigma_cells(cal_sigma, digits=4))
    table.add_row("noise + calibration", *sigma_cells(total, digits=4))
    out.print(table)
    budget = sigma_table("Share of each DOF's calibration variance, per beam (%)", "beam", False)
    budget.add_column("from direction / position", justify="right")
    shares = expected.shares()
    rows = [
        (str(bid), shares[i], f"{100 * expected.direction_part[i]:.0f} / "
         f"{100 * expected.position_part[i]:.0f}")
        for i, bid in enumerate(expected.ids)
    ]  # fmt: skip
    if np.any(expected.frame_variance):
        rows.append(("frame", expected.frame_variance / np.diag(expected.covariance), ""))
    for name, share, split in rows:
        budget.add_row(name, *[f"{100 * s:.1f}" for s in share], split)
    out.print(budget)
    for line in budget_lines(expected):
        out.print(line)
    sources = {str(b.id): src for b, src in zip(cal.rig.beams, model.sources, strict=True)}
    return {**expected.to_dict(), "calibration_sources": sources, "motion_scale": scale}


def replay_error_model(out: Any, cal: Any, covariance: bool, compared: Any) -> Any:
    """The calibration error model ``replay`` uses (warnings printed): with ``--covariance`` or
    a truth or reference (``compared``), else None."""
    if not covariance and compared is None:
        return None
    from ldvtool.io.calibration_error import load_error_model

    model = load_error_model(cal)
    for w in model.warnings:
        out.warn(w)
    return model


def print_replay_calibration(out: Any, res: Any) -> None:
    """The calibration part of a replay (its ``ReplayResult.calibration``): the noise's and the
    calibration's 1-sigma, the drift the calibration predicts and the coverage of the total."""
    import numpy as np

    cal = res.calibration
    if cal is None:
        return
    table = sigma_table(f"1-sigma error per row (RMS over {cal.rows} rows)", "part")
    total = np.sqrt(cal.noise_sigma**2 + cal.calibration_sigma**2)
    for name, sig in (("noise", cal.noise_sigma), ("calibration", cal.calibration_sigma)):
        table.add_row(name, *sigma_cells(sig, digits=4))
    table.add_row("noise + calibration", *sigma_cells(total, digits=4))
    out.print(table)
    drifts = [(cal.drift_time_s, cal.drift_sigma)]
    if cal.drift_at is not None and cal.drift_at[0] < cal.drift_time_s:
        drifts.insert(0, cal.drift_at)
    for t, s in drifts:
        out.print(
            f"pose drift from the calibration alone after {t:.3g} s (1-sigma): rotation "
            f"{_sig3(np.degrees(s[:3]))} deg, translation {_sig3(s[3:])} mm"
        )
    if cal.coverage is not None:
        from ldvtool.core.calibration_error import NORMAL_COVERAGE

        cov = sigma_table(
            f"Rows within the predicted total's bounds (noise + calibration; {cal.coverage_rows} "
            "rows, %)",
            "bound",
            False,
        )
        cov.add_column("normal", justify="right")
        for n in range(3):
            cells = [f"{100 * x:.1f}" for x in cal.coverage[n]]
            cov.add_row(f"{n + 1} sigma", *cells, f"{100 * NORMAL_COVERAGE[n]:.1f}")
        out.print(cov)


def _sig3(values: Any) -> str:
    """``[a, b, c]`` with 3 significant digits."""
    return "[" + ", ".join(f"{float(x):.3g}" for x in values) + "]"
