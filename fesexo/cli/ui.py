"""Shared terminal presentation: consoles, the one-line error format, and the command guard."""

from __future__ import annotations

import functools
import importlib
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, ClassVar, NoReturn, ParamSpec, TypeVar

import typer
import typer.core
import typer.main
from rich.console import Console
from rich.markup import escape
from typer.core import TyperGroup

from fesexo.errors import ConfigError, FesexoError
from fesexo.signals import SIGNALS_RECEIVED, lost_signal

console = Console()
err_console = Console(stderr=True)

# Where a hardware rig's devices are today (a replugged adapter can move): these override the
# protocol's rig.exo.interface, rig.exo.channel and rig.stimulator.port, not the protocol (or its hash).
CanInterfaceOpt = Annotated[
    str | None, typer.Option("--can-interface", help="Hardware rig: the python-can interface to use.")
]
CanChannelOpt = Annotated[str | None, typer.Option("--can-channel", help="Hardware rig: the CAN channel.")]
StimulatorPortOpt = Annotated[
    str | None, typer.Option("--stimulator-port", help="Hardware rig: the stimulator's serial port.")
]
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


class Terminated(BaseException):
    """SIGTERM outside a rig's supervision (loading, analysis, saving): unwinds through the clean-up."""


class CtrlC(BaseException):
    """SIGINT outside a rig's supervision: unwinds through the clean-up like SIGTERM. Not a
    KeyboardInterrupt, which Typer turns into a silent exit code."""


def _raise_terminated(signum: int, _frame: object) -> None:
    SIGNALS_RECEIVED.add(signum)
    raise Terminated


def _raise_ctrl_c(signum: int, _frame: object) -> None:
    SIGNALS_RECEIVED.add(signum)
    raise CtrlC


def raise_if_signalled() -> None:
    """Raise for a signal that arrived but whose exception was lost: some libraries catch everything
    while they import (a bare except), and a Ctrl-C in that moment must still stop the command."""
    received = lost_signal()
    if received == signal.SIGTERM:
        raise Terminated
    if received == signal.SIGINT:
        raise CtrlC


@contextmanager
def signals_raise() -> Iterator[None]:
    """While inside, Ctrl-C raises CtrlC and SIGTERM raises Terminated (a signal the parent told us to
    ignore, nohup or a background job, stays ignored). One that lands where Python cannot raise it (in a
    weakref callback while a module imports, in a finalizer) is dropped without the traceback Python
    would print: it is recorded, and the next checkpoint, or the rig's supervisor, acts on it."""
    SIGNALS_RECEIVED.clear()
    handlers = {signal.SIGTERM: _raise_terminated, signal.SIGINT: _raise_ctrl_c}
    previous = {
        sig: signal.signal(sig, handler)
        for sig, handler in handlers.items()
        if signal.getsignal(sig) is not signal.SIG_IGN
    }
    previous_hook = sys.unraisablehook

    def quiet_lost_signal(unraisable: Any) -> None:
        if not isinstance(unraisable.exc_value, (CtrlC, Terminated)):
            previous_hook(unraisable)

    sys.unraisablehook = quiet_lost_signal
    try:
        yield
    finally:
        sys.unraisablehook = previous_hook
        for sig, old in previous.items():
            signal.signal(sig, old)


class OneLineErrors(TyperGroup):
    """The root command group: wrong arguments get fesexo's one error line (Typer draws a box), and
    Ctrl-C or SIGTERM at any moment ends the command through its clean-up with one line and exit code
    130 or 143 (the rig's supervisor takes the signals over while it drives the rig)."""

    def main(
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        windows_expand_args: bool = True,
        **extra: Any,
    ) -> Any:
        def run() -> Any:
            return super(OneLineErrors, self).main(
                args, prog_name, complete_var, False, windows_expand_args, **extra
            )

        if not standalone_mode:
            return run()
        with signals_raise():
            try:
                code = run()
                raise_if_signalled()  # one whose exception was lost while nothing was checking
            except CtrlC:
                interrupted()
            except typer.Abort as exc:
                if isinstance(exc.__cause__, KeyboardInterrupt):
                    interrupted()
                err_console.print("[bold red]aborted[/]")
                sys.exit(1)
            except Terminated:
                err_console.print("[bold red]stopped by SIGTERM[/] — rerun the command to resume")
                sys.exit(143)
            except typer.TyperException as exc:  # a usage error (click's ClickException family)
                _usage_error(exc)
        if code == 130:  # Typer's own answer to a KeyboardInterrupt: say what happened
            interrupted()
        sys.exit(code if isinstance(code, int) else 0)


def show_next(command: str, sessions: Path, protocol_file: Path | None = None) -> None:
    """The command an operator types next, with the options this one was given."""
    extra = f" --sessions {sessions}" if Path(sessions) != Path("sessions") else ""
    extra += f" --protocol {protocol_file}" if protocol_file is not None else ""
    console.print(f"next: [bold]{escape(command + extra)}[/]", highlight=False)


def interrupted() -> NoReturn:
    """Ctrl-C outside the rig's supervision (loading, analysis, saving): one line, exit 130."""
    err_console.print("[bold red]stopped by SIGINT[/] — rerun the command to resume")
    sys.exit(130)


class LazyCommands(OneLineErrors):
    """A root group whose sub-commands are imported when used: ``lazy`` maps a name to (module,
    attribute: a Typer app or a command function, one-line help). Listing them (the root's help, shell
    completion of their names) imports nothing; running one, or asking for its help, imports its module.
    """

    lazy: ClassVar[dict[str, tuple[str, str, str]]] = {}

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._loaded: dict[str, Any] = {}

    def list_commands(self, ctx: Any) -> list[str]:
        return list(self.lazy)

    def get_command(self, ctx: Any, cmd_name: str) -> Any:
        """For listing: a stand-in carrying the command's name and help, unless it is loaded already."""
        if cmd_name in self._loaded:
            return self._loaded[cmd_name]
        if cmd_name not in self.lazy:
            return None
        short = self.lazy[cmd_name][2]
        return typer.core.TyperCommand(cmd_name, help=short, short_help=short)

    def resolve_command(self, ctx: Any, args: list[str]) -> tuple[str | None, Any, list[str]]:
        name, command, rest = super().resolve_command(ctx, args)
        if name is not None and name in self.lazy:
            command = self._load(name)
        return name, command, rest

    def _load(self, name: str) -> Any:
        if name not in self._loaded:
            module, attribute, _ = self.lazy[name]
            target = getattr(importlib.import_module(module), attribute)
            raise_if_signalled()  # a Ctrl-C during the import stops here even if the import swallowed it
            if isinstance(target, typer.Typer):
                command: Any = typer.main.get_group(target)
            else:
                single = typer.Typer()
                single.command(name)(target)
                command = typer.main.get_command(single)
            command.name = name
            self._loaded[name] = command
        return self._loaded[name]


def _usage_error(exc: typer.TyperException) -> NoReturn:
    code = int(getattr(exc, "exit_code", 2))
    if type(exc).__name__ == "NoArgsIsHelpError":  # a bare group: its help is the answer
        typer.echo(exc.format_message())
        sys.exit(code)
    ctx = getattr(exc, "ctx", None)
    where = ctx.command_path if ctx is not None else "fesexo"
    message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
    print_error(ConfigError(message, hint=f"see '{where} --help'"))
    sys.exit(code)
