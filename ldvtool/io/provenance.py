"""Provenance recorded in every file the tool writes: tool version, UTC time, command line."""

from __future__ import annotations

import datetime as _dt
import shlex
import sys
from collections.abc import Mapping, Sequence
from typing import Any

from ldvtool._version import __version__


def command_line(argv: Sequence[str] | None = None) -> str:
    """The command line as a shell would need it typed (defaults to ``sys.argv``)."""
    args = list(sys.argv if argv is None else argv)
    if args and args[0].replace("\\", "/").endswith(("/ldvtool", "ldvtool/__main__.py")):
        args[0] = "ldvtool"
    return " ".join(shlex.quote(a) for a in args)


def utc_now() -> str:
    """The current UTC time, ISO 8601 with a ``Z``, to the second."""
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def provenance_entry(
    command: str | None = None, details: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """One provenance record: ``{tool, version, written_utc, command[, details]}``."""
    entry: dict[str, Any] = {
        "tool": "ldvtool",
        "version": __version__,
        "written_utc": utc_now(),
        "command": command if command is not None else command_line(),
    }
    if details:
        entry["details"] = dict(details)
    return entry
