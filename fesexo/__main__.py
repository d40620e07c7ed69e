"""The `fesexo` command and `python -m fesexo`: the command-line interface.

A Ctrl-C or SIGTERM before the command starts has nothing to clean up (no device is open, no file is
being written), so it ends fesexo at once with one line and the usual exit code (130 or 143) instead
of a traceback from inside an import; while the command runs, its own handling takes over (the CLI's
guard, and the rig's supervisor while it drives the rig). Once the command has ended, one is ignored:
its work is done and its exit status says how it ended (else, while the interpreter exits, Python
resets the handlers and the signal kills the process instead: exit status −2).
"""

from __future__ import annotations

import os
import signal
from types import FrameType

from fesexo.signals import SIGNAL_EXIT_CODES


def _stop_while_loading(signum: int, _frame: FrameType | None) -> None:
    name = signal.Signals(signum).name
    os.write(2, f"error: stopped by {name} while no command was running; nothing was done\n".encode())
    os._exit(SIGNAL_EXIT_CODES.get(signal.Signals(signum), 1))


def main() -> None:
    """Console-script entry point."""
    # a signal the parent told us to ignore (nohup, a background job) stays ignored
    handled = [sig for sig in SIGNAL_EXIT_CODES if signal.getsignal(sig) is not signal.SIG_IGN]
    for sig in handled:
        signal.signal(sig, _stop_while_loading)
    from fesexo.cli import run_app

    try:
        run_app()  # the command installs its own handling for as long as it runs
    finally:
        for sig in handled:  # ended (typer's SystemExit, or an error on its way out)
            signal.signal(sig, signal.SIG_IGN)


if __name__ == "__main__":
    main()
