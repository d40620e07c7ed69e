"""Shared terminal presentation: consoles, the one-line error format, and the command guard."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import ParamSpec, TypeVar

import typer
from rich.console import Console
from rich.markup import escape

from fesexo.errors import FesexoError

console = Console()
err_console = Console(stderr=True)

P = ParamSpec("P")
R = TypeVar("R")


class _Options:
    debug = False


options = _Options()


def print_error(exc: FesexoError) -> None:
    """One clear red line: what is wrong, then the hint that fixes it."""
    hint = f" [yellow]— fix: {escape(exc.hint)}[/]" if exc.hint else ""
    err_console.print(
        f"[bold red]error:[/] {escape(exc.message)}{hint}", highlight=False, soft_wrap=True, markup=True
    )


def guarded(func: Callable[P, R]) -> Callable[P, R]:
    """Turn a FesexoError raised by a command into its message and exit code (traceback with --debug)."""

    @functools.wraps(func)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return func(*args, **kwargs)
        except FesexoError as exc:
            if options.debug:
                raise
            print_error(exc)
            raise typer.Exit(exc.exit_code) from None

    return wrapper
