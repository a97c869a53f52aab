"""``--force``, ``--json`` and ``--quiet``, declared once: :func:`output_options` adds them to a
command and hands it their :class:`~ldvtool.cli.common.Output`; :func:`print_options` adds
``--json`` and ``--quiet`` alone, for the commands without ``--force`` (or with one of their own).
"""

from __future__ import annotations

from typing import Any

from ldvtool.cli.common import JsonOption, Output, QuietOption
from ldvtool.cli.option_group import F, option_group
from ldvtool.cli.options import ForceOption

#: The parameters :func:`output_options` adds, with their annotations and defaults.
OUTPUT_PARAMETERS: tuple[tuple[str, Any, Any], ...] = (
    ("force", ForceOption, False),
    ("json_out", JsonOption, False),
    ("quiet", QuietOption, False),
)


def output(force: bool = False, json_out: bool = False, quiet: bool = False) -> Output:
    """The :class:`Output` of the options' values."""
    return Output(json_out, quiet, force=force)


def output_options(command: F) -> F:
    """Give a command ``--force``, ``--json`` and ``--quiet`` where it declares its parameter
    ``out`` (an :class:`Output`, whose ``force`` says whether ``--force`` was given)."""
    return option_group("out", OUTPUT_PARAMETERS, output)(command)


def print_options(command: F) -> F:
    """Give a command ``--json`` and ``--quiet`` where it declares its parameter ``out`` (an
    :class:`Output` whose ``force`` is False: a command with a ``--force`` of its own reads
    that parameter)."""
    return option_group("out", OUTPUT_PARAMETERS[1:], output)(command)
