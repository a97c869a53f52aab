"""Option values written as text: lists and ranges of numbers, 3-vectors, image sizes.

Each parser raises :class:`~ldvtool.errors.OptionError` naming the option and an example of
what fits it.
"""

from __future__ import annotations

import math
import re

from ldvtool.errors import OptionError


def parse_values(
    text: str,
    option: str,
    *,
    integer: bool = False,
    examples: tuple[str, str] = ("6,9,12", "100:1200:100"),
) -> list[float]:
    """``"a,b,c"`` or ``"start:stop:step"`` (stop included) -> numbers, or OptionError naming
    ``option`` (with ``examples``, a list and a range that fit it)."""
    text = text.strip()
    usage = f"numbers like {examples[0]} or start:stop:step like {examples[1]}"
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3:
                raise ValueError
        else:
            parts = []
            values = [float(p) for p in text.replace(" ", ",").split(",") if p]
    except ValueError:
        raise OptionError(f"{option} expects {usage}, got {text!r}") from None
    if parts:
        start, stop, step = parts
        if not all(math.isfinite(v) for v in parts):
            raise OptionError(f"{option} expects finite numbers, got {text!r}")
        if step <= 0:
            raise OptionError(f"{option} {text!r}: the step must be > 0, got {step:g}")
        if stop < start:
            raise OptionError(
                f"{option} {text!r}: the stop ({stop:g}) is below the start ({start:g})"
            )
        n = math.floor((stop - start) / step + 1e-9) + 1
        if n > 10_000:
            raise OptionError(f"{option} {text!r} gives {n} values; at most 10000")
        values = [start + k * step for k in range(n)]
    if not values or not all(math.isfinite(v) for v in values):
        raise OptionError(f"{option} expects finite {usage}, got {text!r}")
    if integer:
        if any(v != int(v) for v in values):
            raise OptionError(f"{option} expects whole numbers, got {text!r}")
        values = [float(int(v)) for v in values]
    return values


def parse_triple(
    text: str, option: str, example: str = "1000,1000,3000"
) -> tuple[float, float, float]:
    """``"x,y,z"`` -> three finite floats, or :class:`OptionError` naming the option (with
    ``example``, a value that fits it)."""
    parts = [p for p in text.replace(" ", ",").split(",") if p]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise OptionError(
            f"{option} expects three numbers in mm like {example}, got {text!r}"
        ) from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise OptionError(
            f"{option} expects three finite numbers in mm like {example}, got {text!r}"
        )
    return values[0], values[1], values[2]


def parse_image_size(text: str) -> tuple[int, int]:
    """``"WIDTHxHEIGHT"`` in pixels (each at least 64); :class:`OptionError` otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text or "")
    if not m or int(m.group(1)) < 64 or int(m.group(2)) < 64:
        raise OptionError(f"--size must be WIDTHxHEIGHT in pixels (at least 64x64), got {text!r}")
    return int(m.group(1)), int(m.group(2))
