"""Ctrl-C and SIGTERM while a command runs: one that lands where Python cannot raise it is not lost."""

from __future__ import annotations

import os
import signal
import sys
import weakref
from collections.abc import Iterator
from typing import Any

import pytest

from fesexo.cli.ui import CtrlC, raise_if_signalled, signals_raise
from fesexo.signals import SIGNALS_RECEIVED, lost_signal


class _Object:
    pass


@pytest.fixture
def unraisable_seen() -> Iterator[list[Any]]:
    """What reaches the hook Python prints dropped exceptions with (pytest's own, or the default)."""
    seen: list[Any] = []
    previous = sys.unraisablehook
    sys.unraisablehook = seen.append
    try:
        yield seen
    finally:
        sys.unraisablehook = previous
        SIGNALS_RECEIVED.clear()


def _drop_while_signalled(signum: int) -> None:
    """A weakref callback (as importlib's module locks have) that is running when the signal arrives."""

    def callback(_ref: object) -> None:
        os.kill(os.getpid(), signum)
        for _ in range(10_000):  # the handler runs here, inside the callback
            pass

    obj = _Object()
    ref = weakref.ref(obj, callback)
    del obj
    assert ref() is None


def test_a_ctrl_c_lost_in_a_weakref_callback_prints_no_traceback_and_still_stops_the_command(
    unraisable_seen: list[Any],
) -> None:
    with signals_raise():
        _drop_while_signalled(signal.SIGINT)
        assert not unraisable_seen  # Python would have printed "Exception ignored in ..." + traceback
        assert lost_signal() == signal.SIGINT
        with pytest.raises(CtrlC):
            raise_if_signalled()


def test_other_dropped_exceptions_are_still_reported(unraisable_seen: list[Any]) -> None:
    def callback(_ref: object) -> None:
        raise RuntimeError("a real bug in a callback")

    with signals_raise():
        obj = _Object()
        ref = weakref.ref(obj, callback)
        del obj
        assert ref() is None
    assert [type(u.exc_value) for u in unraisable_seen] == [RuntimeError]
    assert lost_signal() is None


def test_the_python_handlers_and_hook_are_restored_after_the_command(unraisable_seen: list[Any]) -> None:
    before = signal.getsignal(signal.SIGINT)
    hook = sys.unraisablehook
    with signals_raise():
        assert signal.getsignal(signal.SIGINT) is not before
    assert signal.getsignal(signal.SIGINT) is before
    assert sys.unraisablehook is hook
