"""The 3-D view's options (``--rerun``, ``--rerun-addr``, ``--rerun-save``) of ``measure``,
``replay`` and ``calibrate``, declared once (:func:`rerun_options`), and what the commands call
to use them; the work is :mod:`ldvtool.plots.rerun_view` (the optional extra ``viz``)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from ldvtool.cli.common import print_warnings
from ldvtool.cli.option_group import F, option_group

if TYPE_CHECKING:
    from ldvtool.plots.rerun_view import RerunLog, RerunTarget

RerunOption = Annotated[
    bool,
    typer.Option(
        "--rerun",
        help='Show it live in a 3-D viewer (Rerun, spawned; needs pip install "ldvtool[viz]").',
    ),
]
RerunAddrOption = Annotated[
    str | None,
    typer.Option(
        "--rerun-addr",
        help="Connect to the Rerun viewer running at HOST:PORT (its default port is 9876) "
        "instead of spawning one; implies --rerun. Nobody listening there: a warning.",
        metavar="HOST:PORT",
    ),
]
RerunSaveOption = Annotated[
    Path | None,
    typer.Option(
        "--rerun-save",
        help="Write what the 3-D view shows to this .rrd file (rerun FILE.rrd opens it).",
        dir_okay=False,
    ),
]


@dataclass(frozen=True)
class RerunRequest:
    """The three options as given (checked by :func:`rerun_target` once ``--force`` is known)."""

    rerun: bool = False
    addr: str | None = None
    save: Path | None = None

    @property
    def given(self) -> bool:
        """Whether any of the three is given."""
        return self.rerun or self.addr is not None or self.save is not None


def rerun_options(command: F) -> F:
    """Give a command ``--rerun``, ``--rerun-addr`` and ``--rerun-save`` where it declares its
    parameter ``view`` (a :class:`RerunRequest`)."""
    parameters: tuple[tuple[str, Any, Any], ...] = (
        ("rerun", RerunOption, False),
        ("rerun_addr", RerunAddrOption, None),
        ("rerun_save", RerunSaveOption, None),
    )

    def build(rerun: bool, rerun_addr: str | None, rerun_save: Path | None) -> RerunRequest:
        return RerunRequest(rerun, rerun_addr, rerun_save)

    return option_group("view", parameters, build)(command)


def rerun_target(
    view: RerunRequest, *, force: bool, inputs: Mapping[str, Any] | None = None
) -> RerunTarget | None:
    """The three options checked before any work (None when none is given)."""
    from ldvtool.plots.rerun_view import rerun_target as checked_target

    return checked_target(view.rerun, view.addr, view.save, force=force, inputs=inputs)


def rerun_logs(target: RerunTarget | None, cal: Any, beam_noise_mm_s: Any) -> list[RerunLog]:
    """``measure``'s sinks: a :class:`~ldvtool.plots.rerun_view.RerunLog` of the run, or none."""
    if target is None:
        return []
    from ldvtool.plots.rerun_view import RerunLog

    return [
        RerunLog(
            target,
            cal.rig,
            name="ldvtool measure",
            camera=cal.camera,
            beam_noise_mm_s=beam_noise_mm_s,
            on_warning=lambda message: print_warnings([message]),
        )
    ]


def live_display(display: Any, logs: list[RerunLog]) -> Any:
    """``measure``'s display: ``display`` and the logs' live counters."""
    if not logs:
        return display
    from ldvtool.plots.rerun_view import live_display as with_logs

    return with_logs(display, logs)


def replay_with_rerun(
    target: RerunTarget | None, reader: Any, open_output: Any, cal: Any, recording: Path
) -> tuple[Any, Any]:
    """``replay``'s recording and ``open_output``, also logging to ``target``."""
    if target is None:
        return reader, open_output
    from ldvtool.plots.rerun_view import replay_with_rerun as with_log

    return with_log(
        target,
        reader,
        open_output,
        cal.rig,
        name=f"ldvtool replay {recording}",
        camera=cal.camera,
        on_warning=lambda message: print_warnings([message]),
    )


def log_calibration(target: RerunTarget | None, run: Any, base: Any) -> None:
    """``calibrate``'s 3-D view of the run (nothing when ``target`` is None)."""
    if target is None:
        return
    from ldvtool.plots.rerun_view import log_calibration as log_run

    log_run(target, run, base, on_warning=lambda message: print_warnings([message]))
