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


def parse_utc_ns(text: str) -> int:
    """``2026-12-17T03:08:14.250Z`` (ISO 8601 in UTC: ``Z`` or ``+00:00``, up to 9 decimals)
    -> ns since the Unix epoch; ValueError naming what is wrong otherwise."""
    import datetime as dt
    import re

    found = re.fullmatch(
        r"(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d)(?:\.(\d{1,9}))?(Z|[+-]\d\d:\d\d)?", text
    )
    if found is None:
        raise ValueError(f"{text!r} is not an ISO 8601 time such as 2026-01-31T12:00:00.5Z")
    whole, fraction, zone = found.groups()
    if zone not in ("Z", "+00:00", "-00:00"):
        raise ValueError(f"{text!r} is not in UTC (end it in Z)")
    try:
        when = dt.datetime.strptime(whole, "%Y-%m-%dT%H:%M:%S").replace(tzinfo=dt.timezone.utc)
    except ValueError as exc:
        raise ValueError(f"{text!r} is not a valid time ({exc})") from None
    seconds = int(when.timestamp())
    return seconds * 1_000_000_000 + int((fraction or "0").ljust(9, "0"))


def format_utc_ns(stamp_ns: int) -> str:
    """ns since the Unix epoch -> ``2026-12-17T03:08:14.250000000Z`` (read back exactly by
    :func:`parse_utc_ns`)."""
    import datetime as dt

    seconds, nanoseconds = divmod(int(stamp_ns), 1_000_000_000)
    when = dt.datetime.fromtimestamp(seconds, tz=dt.timezone.utc)
    return f"{when.strftime('%Y-%m-%dT%H:%M:%S')}.{nanoseconds:09d}Z"
