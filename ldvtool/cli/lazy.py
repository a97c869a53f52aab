"""Command groups whose commands are imported only when one of them runs.

A :class:`LazyGroup` knows each command by name, the module and function that run it and its
short help (the first paragraph of the function's docstring): its ``--help`` lists them
without importing anything, and ``ldvtool <cmd>`` imports ``<cmd>``'s module only. The commands
are :class:`LdvCommand` objects, whose usage line names an argument as its help does (``DATASET``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from typer.core import TyperCommand, TyperGroup


class LdvCommand(TyperCommand):
    """A command whose usage line reads ``ldvtool calibrate [OPTIONS] DATASET``: typer would
    write a required argument ``{DATASET}``, a notation its help uses nowhere else."""

    def collect_usage_pieces(self, ctx: Any) -> list[str]:
        pieces = super().collect_usage_pieces(ctx)
        return [p[1:-1] if p.startswith("{") and p.endswith("}") else p for p in pieces]


@dataclass(frozen=True)
class LazyCommand:
    """A command known by the function that runs it, imported only when it is needed."""

    module: str
    function: str
    #: The first paragraph of the function's docstring, shown in its group's ``--help``.
    short_help: str


class LazyGroup(TyperGroup):
    """A group whose commands (:attr:`lazy`) are imported when one of them is resolved to
    run or to show its own help. Its ``--help`` lists them from their short helps, importing
    nothing; sub-groups added with ``add_typer`` follow them, as typer orders a group."""

    lazy: ClassVar[dict[str, LazyCommand]] = {}

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._listing = False
        self._loaded: set[str] = set()
        # stand-ins until a command is loaded: typer's listing and its "Did you mean" use them
        stubs = {
            name: TyperCommand(name=name, help=spec.short_help) for name, spec in self.lazy.items()
        }
        self.commands = {**stubs, **self.commands}

    def get_command(self, ctx: Any, cmd_name: str) -> Any:
        spec = self.lazy.get(cmd_name)
        if spec is None or self._listing or cmd_name in self._loaded:
            return self.commands.get(cmd_name)
        import importlib

        from typer.main import get_command_from_info
        from typer.models import CommandInfo

        function = getattr(importlib.import_module(spec.module), spec.function)
        command = get_command_from_info(
            CommandInfo(name=cmd_name, callback=function, cls=LdvCommand),
            pretty_exceptions_short=True,
            rich_markup_mode=self.rich_markup_mode,
        )
        self.commands[cmd_name] = command
        self._loaded.add(cmd_name)
        return command

    def format_commands(self, ctx: Any, formatter: Any) -> None:
        """The commands with their whole short help, wrapped (typer cuts it to one line)."""
        rows = []
        for name in self.list_commands(ctx):
            cmd = self.get_command(ctx, name)
            if cmd is not None and not cmd.hidden:
                text = cmd.short_help or (cmd.help or "").split("\n\n")[0]
                rows.append((name, " ".join(text.split())))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)

    def format_help(self, ctx: Any, formatter: Any) -> None:
        self._listing = True
        try:
            super().format_help(ctx, formatter)
        finally:
            self._listing = False


def command(name: str, function: str, short_help: str) -> LazyCommand:
    """The command run by ``function`` of the module ``ldvtool.cli.<name>``."""
    return LazyCommand(f"ldvtool.cli.{name}", function, short_help)
