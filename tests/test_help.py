"""Every command's ``--help`` at 80 columns: whole option names, choices listed, no typer type
placeholders (``<bool>``, ``<str>`` for a choice), no ``{ARG}`` in usage lines, and ``-h``
the same as ``--help`` everywhere."""

from __future__ import annotations

import re
from typing import Any

import pytest
import typer
from typer.testing import CliRunner

from ldvtool.cli.main import app

runner = CliRunner()


def _commands() -> list[tuple[list[str], Any]]:
    """Every command and group of the app, as (path of names, click command)."""
    from typer._click import Context

    root = typer.main.get_command(app)
    found: list[tuple[list[str], Any]] = []

    def walk(path: list[str], command: Any, parent: Any) -> None:
        found.append((path, command))
        ctx = Context(command, info_name=path[-1] if path else "ldvtool", parent=parent)
        if hasattr(command, "list_commands"):
            for name in command.list_commands(ctx):
                walk([*path, name], command.get_command(ctx, name), ctx)

    walk([], root, None)
    return found


COMMANDS = _commands()
IDS = [" ".join(path) or "ldvtool" for path, _ in COMMANDS]


def _help(args: list[str]) -> str:
    res = runner.invoke(app, args, env={"COLUMNS": "80", "TERM": "dumb"})
    assert res.exit_code == 0, res.output
    return res.output


def test_every_command_is_walked() -> None:
    assert {"calibrate", "track", "design separation", "simulate frames"} <= set(IDS)


@pytest.mark.parametrize(("path", "command"), COMMANDS, ids=IDS)
def test_help_reads_well_at_80_columns(path: list[str], command: Any) -> None:
    text = _help([*path, "--help"])
    assert text == _help([*path, "-h"])  # -h works like --help
    assert "-h, --help" in text
    for line in text.splitlines():
        assert len(line) <= 80, line
    assert "<bool>" not in text and "<str>" not in text
    assert not re.search(r"\{[A-Za-z_]+\}", text), text  # usage reads DATASET, not {DATASET}
    assert "contract" not in text  # no internal documents
    assert "…" not in text  # nothing cut
    # no option name broken at one of its hyphens by the wrapping
    assert not re.search(r"(^|[\s(])--?[a-z0-9]+(-[a-z0-9]+)*-$", text, re.MULTILINE), text
    flat = re.sub(r"\s+", " ", text)
    for param in getattr(command, "params", []):
        if getattr(param, "hidden", False):
            continue
        for name in [*param.opts, *param.secondary_opts]:
            if param.param_type_name == "argument":
                name = str(param.metavar or name).upper()
            # the name whole, not cut and not followed by more of a longer name
            assert re.search(rf"(?<![\w-]){re.escape(name)}(?![\w-])", text), name
        choices = param.type_descriptor.choices if param.type_descriptor.is_choice else None
        for choice in choices or ():
            # the paper's patterns 1-6 are accepted by number, and listed by name
            assert str(choice) in flat or str(choice).isdigit(), (param.name, choice)
    assert "`" not in text  # markdown is not rendered


def test_fixed_sets_of_values_are_choices() -> None:
    """Options with a fixed set of values list them, and shells complete them."""
    expected = {
        ("calibrate",): {"--fit"},
        ("optimize-origin",): {"--objective", "--method"},
        ("simulate", "recording"): {"--mode", "--pattern"},
        ("simulate", "frames"): {"--pattern"},
        ("design", "separation"): {"--pattern"},
        ("replay",): {"--estimator", "--model"},
        ("measure",): {"--estimator", "--model", "--pattern"},
    }
    by_path = {tuple(path): command for path, command in COMMANDS}
    for path, names in expected.items():
        params = {o: p for p in by_path[path].params for o in p.opts if o.startswith("--")}
        for name in names:
            assert params[name].type_descriptor.is_choice, (path, name)


def test_root_help_lists_every_command_in_full_and_offers_completion() -> None:
    text = _help(["--help"])
    assert "..." not in text.split("Commands:")[1]  # short helps not cut
    assert "--install-completion" in text and "--show-completion" in text


def test_bad_choice_is_one_error_line() -> None:
    res = runner.invoke(app, ["simulate", "recording", "-o", "x.csv", "--mode", "foo"])
    assert res.exit_code == 1
    assert res.stderr.strip().splitlines() == [
        "error: --mode must be one of time-division, simultaneous, got 'foo'"
    ]


def test_choice_types_are_the_librarys_values() -> None:
    from typing import get_args

    from ldvtool.cli import options
    from ldvtool.core.design import PATTERNS
    from ldvtool.core.motion import MOTION_NAMES
    from ldvtool.core.origin import METHODS, OBJECTIVES
    from ldvtool.core.simulate import MODES

    assert set(get_args(options.Motion)) == {*MOTION_NAMES, "1", "2", "3", "4", "5", "6"}
    assert get_args(options.AcquisitionMode) == MODES
    assert set(get_args(options.Objective)) == set(OBJECTIVES)
    assert set(get_args(options.OriginMethod)) == set(METHODS)
    assert get_args(options.DesignPattern) == PATTERNS
    from ldvtool.cli.estimator_options import Estimator
    from ldvtool.core.estimators import ESTIMATORS

    assert get_args(Estimator) == tuple(ESTIMATORS)
    meta = options.pattern_option("x").metavar
    assert meta == "<" + "|".join(MOTION_NAMES) + ">"  # the names, without the numbers


def test_shell_completion_offers_commands_and_choices() -> None:
    """Typer's completion (bash here) completes commands of the lazy groups and the values
    of a choice option."""
    import os
    import subprocess
    import sys

    def complete(words: str) -> list[str]:
        env = {
            **os.environ,
            "_LDVTOOL_COMPLETE": "complete_bash",
            "COMP_WORDS": words,
            "COMP_CWORD": str(len(words.split()) - (0 if words.endswith(" ") else 1)),
        }
        code = "from ldvtool.cli.main import app; app(prog_name='ldvtool')"
        res = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
        )
        return res.stdout.split()

    assert complete("ldvtool sim") == ["simulate"]
    assert complete("ldvtool simulate recording --mode ") == ["time-division", "simultaneous"]
    assert complete("ldvtool replay rec.csv --estimator k") == ["kalman"]
