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


def sigma_table(title: str, first: str | None = None) -> Any:
    """A rich table for per-DOF 1-sigma rows: an optional ``first`` column, then wx, wy, wz
    (deg/s) and vx, vy, vz (mm/s)."""
    from rich.table import Table

    table = Table(title=title, title_justify="left")
    if first is not None:
        table.add_column(first, justify="right")
    for name in DOF_NAMES:
        table.add_column(f"{name} ({'deg/s' if name[0] == 'w' else 'mm/s'})", justify="right")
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
