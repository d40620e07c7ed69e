"""Reruns of a wall-clock test step the clock stopped: a shared VM's bad spells last seconds to
minutes, and a supervisor stopping the rig then is the envelope working, not a failure."""

from __future__ import annotations

import time


class Backoff:
    """Pauses before each rerun, doubling from ``first_s`` up to ``longest_s``, for as long as
    ``window_s`` has not passed since the first attempt."""

    def __init__(self, window_s: float = 240.0, first_s: float = 2.0, longest_s: float = 30.0) -> None:
        self.give_up = time.monotonic() + window_s
        self.pause_s, self.longest_s = first_s, longest_s

    def another(self) -> bool:
        """Wait for the next attempt; False once the window is over (the last stop stands)."""
        if time.monotonic() > self.give_up:
            return False
        time.sleep(self.pause_s)
        self.pause_s = min(2 * self.pause_s, self.longest_s)
        return True
