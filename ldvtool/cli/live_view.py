"""The live display of ``ldvtool measure``: a rich live panel on a terminal, plain lines if not.

The panel shows the six velocities (deg/s and mm/s) with trend lines of the last few seconds,
the integrated pose, the input and output rates, the latency (the estimator's algorithmic delay
plus the measured processing delay), the invalid-sample, not-estimated, malformed-line and
overrun counts, and the rig's kappa. When stderr is not a terminal, one plain line is printed
every second instead.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any, TextIO

import numpy as np

from ldvtool.acquisition.run import LiveState
from ldvtool.plots.figures import TWIST_LABELS

SPARK = "▁▂▃▄▅▆▇█"
#: The panel is redrawn at most this often, Hz.
REFRESH_HZ = 10.0
#: Plain lines are printed this often, s.
PLAIN_PERIOD_S = 1.0


def sparkline(values: np.ndarray, width: int | None = None) -> str:
    """A one-line trend of ``values`` (P,) with block characters, scaled to their range."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if width is not None and len(v) > width:
        v = v[-width:]
    if len(v) == 0:
        return ""
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < 1e-12 * max(1.0, abs(hi)):
        return SPARK[3] * len(v)
    idx = np.clip(((v - lo) / (hi - lo) * (len(SPARK) - 1)).round().astype(int), 0, len(SPARK) - 1)
    return "".join(SPARK[i] for i in idx)


def human_values(twist: np.ndarray) -> np.ndarray:
    """(6,) twist in display units: deg/s for w, mm/s for v."""
    X = np.asarray(twist, dtype=np.float64).copy()
    X[:3] = np.degrees(X[:3])
    return X


def _fmt(x: float, width: int = 9, digits: int = 3) -> str:
    if not math.isfinite(x):
        return "—".rjust(width)
    return f"{x:{width}.{digits}f}"


def _pose_text(G: np.ndarray) -> tuple[str, str]:
    from ldvtool.core.se3 import pose_components

    comp = pose_components(G)[0]
    rot = np.degrees(comp[:3])
    return (
        "[" + ", ".join(f"{x:.2f}" for x in rot) + "] deg",
        "[" + ", ".join(f"{x:.2f}" for x in comp[3:]) + "] mm",
    )


def _rate(x: float) -> str:
    return f"{x:,.0f}" if math.isfinite(x) else "—"


def status_line(state: LiveState) -> str:
    """The one-line summary printed when stderr is not a terminal."""
    X = human_values(state.twist)
    w = ", ".join(f"{x:.3f}" for x in X[:3])
    v = ", ".join(f"{x:.3f}" for x in X[3:])
    return (
        f"t={state.t_s:.2f} s  in {_rate(state.input_rate_hz)}/s  "
        f"out {_rate(state.output_rate_hz)}/s  "
        f"w=[{w}] deg/s  v=[{v}] mm/s  latency {state.latency_s * 1e3:.2f} ms + "
        f"{state.delay_percentile_ms(50):.2f} ms  invalid {state.invalid}  "
        f"not estimated {state.not_estimated}  malformed {state.malformed}"
    )


def render(state: LiveState) -> Any:
    """The rich renderable of the live panel."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    X = human_values(state.twist)
    trend = np.array(list(state.trend)) if state.trend else np.zeros((0, 6))
    table = Table(
        title=f"ldvtool measure — {state.source}, estimator {state.estimator}",
        title_justify="left",
        expand=False,
    )
    table.add_column("DOF")
    table.add_column("value", justify="right")
    table.add_column("unit")
    table.add_column(f"trend (last {len(trend) * 0.1:.1f} s)", no_wrap=True)
    S = human_values(state.sigma)
    has_sigma = bool(np.any(np.isfinite(S)))
    if has_sigma:
        table.add_column("1-sigma", justify="right")
    for k, (name, unit) in enumerate(TWIST_LABELS):
        col = trend[:, k] if len(trend) else np.zeros(0)
        if len(col) and k < 3:
            col = np.degrees(col)
        cells = [name, _fmt(X[k]), unit, sparkline(col)]
        if has_sigma:
            cells.append(f"± {_fmt(S[k])}")
        table.add_row(*cells)
    rot, trans = _pose_text(state.pose)
    p50, p99 = state.delay_percentile_ms(50), state.delay_percentile_ms(99)
    lines = [
        f"pose      rotation {rot}   translation {trans}",
        f"rates     input {_rate(state.input_rate_hz)} samples/s   "
        f"output {_rate(state.output_rate_hz)} twists/s   elapsed {state.wall_s:.1f} s",
        f"latency   {state.latency_s * 1e3:.2f} ms algorithmic + {p50:.2f} ms processing "
        f"(p99 {p99:.2f} ms)",
        f"counts    samples {state.samples:,}   invalid {state.invalid:,}   "
        f"not estimated {state.not_estimated:,}   malformed {state.malformed:,}   "
        f"overruns {state.overruns:,}",
        f"rig       kappa {state.kappa:.1f}"
        + (f"   recording {state.recording}" if state.recording else "")
        + (f"   twists {state.twist_file}" if state.twist_file else ""),
        "Ctrl-C stops (files are flushed and closed)",
    ]
    return Group(table, Text("\n".join(lines)))


class LiveView:
    """Display driver: ``with LiveView(...) as view: ... view.update(state)``.

    Parameters
    ----------
    enabled:
        False with ``--quiet``: nothing is shown.
    stream:
        Where to draw (stderr).
    terminal:
        Whether ``stream`` is a terminal (rich panel) or not (plain periodic lines); detected
        when None.
    """

    def __init__(
        self, enabled: bool = True, stream: TextIO | None = None, terminal: bool | None = None
    ) -> None:
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self.terminal = self.stream.isatty() if terminal is None else terminal
        self._live: Any = None
        self._last = -math.inf
        self._last_state: LiveState | None = None

    def __enter__(self) -> LiveView:
        if self.enabled and self.terminal:
            from rich.console import Console
            from rich.live import Live
            from rich.text import Text

            console = Console(file=self.stream, highlight=False)
            self._live = Live(
                Text("starting ..."), console=console, auto_refresh=False, transient=False
            )
            self._live.__enter__()
        return self

    def update(self, state: LiveState) -> None:
        """Redraw if the refresh period has passed."""
        if not self.enabled:
            return
        self._last_state = state
        now = time.monotonic()
        if self._live is not None:
            if now - self._last >= 1.0 / REFRESH_HZ:
                self._last = now
                self._live.update(render(state), refresh=True)
        elif now - self._last >= PLAIN_PERIOD_S:
            self._last = now
            print(status_line(state), file=self.stream, flush=True)

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            if self._last_state is not None:
                self._live.update(render(self._last_state), refresh=True)
            self._live.__exit__(None, None, None)
            self._live = None
