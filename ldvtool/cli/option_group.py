"""Groups of options declared once and shared by several commands (:func:`option_group`)."""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])


def option_group(
    target: str, parameters: tuple[tuple[str, Any, Any], ...], build: Callable[..., Any]
) -> Callable[[F], F]:
    """A decorator that gives a command a group of options declared once.

    ``parameters`` are ``(name, Annotated type, default)`` of the options. The command declares
    a parameter ``target`` where they are to stand in its ``--help``: typer sees them there
    instead, and the command is called with ``target`` = ``build(**their values)``. Every
    parameter becomes keyword-only (typer passes them all by name).
    """

    def decorate(command: F) -> F:
        # the annotations are strings (``from __future__ import annotations``); evaluate those of
        # the options typer reads, as inspect.signature(eval_str=True) would, but not target's,
        # whose type the command module may import only for type checking
        signature = inspect.signature(command)
        added = [
            inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=d, annotation=a)
            for name, a, d in parameters
        ]
        params: list[inspect.Parameter] = []
        for p in signature.parameters.values():
            a = p.annotation
            a = eval(a, command.__globals__) if isinstance(a, str) and p.name != target else a
            keyword = p.replace(kind=inspect.Parameter.KEYWORD_ONLY, annotation=a)
            params.extend(added if p.name == target else [keyword])
        if target not in signature.parameters:
            raise TypeError(f"{command.__name__} has no parameter {target!r} for its options")

        @functools.wraps(command)
        def wrapper(**kwargs: Any) -> Any:
            kwargs[target] = build(**{name: kwargs.pop(name) for name, _, _ in parameters})
            return command(**kwargs)

        setattr(wrapper, "__signature__", signature.replace(parameters=params))  # noqa: B010
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        return wrapper  # type: ignore[return-value]

    return decorate
