"""The SIGINT and SIGTERM a fesexo command received: one record shared by the command line (which
raises them) and the rig's supervisor (which trips on them), at the bottom of the layers."""

from __future__ import annotations

import signal

SIGNAL_EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}
SIGNALS_RECEIVED: set[int] = set()
"""Every SIGINT/SIGTERM the command's own handlers received and nothing has yet acted on, even one
whose exception Python had to drop (raised inside a weakref callback, a finalizer or a library's bare
except): the supervisor trips on it as soon as it takes the signals over, so a Ctrl-C never goes
unheard while a rig is driven."""


def lost_signal() -> int | None:
    """The signal received but not yet acted on (SIGTERM before SIGINT), if any."""
    if signal.SIGTERM in SIGNALS_RECEIVED:
        return signal.SIGTERM
    if signal.SIGINT in SIGNALS_RECEIVED:
        return signal.SIGINT
    return None
