"""Stopping a run on SIGINT or SIGTERM without losing it (README, "Stopping and resuming").

While `StopRequest` is entered, the first signal only asks the run to stop: the train loop
finishes the epoch it is in (the next point from which a resume is exact), writes a checkpoint
and raises `RunInterrupted(saved=True)`. A second signal raises `RunInterrupted(saved=False)`
at once, wherever the run is; the last complete checkpoint stays as it was (a checkpoint being
written is never committed half-way, see `camrl_jax.checkpoint`).
"""

from __future__ import annotations

import signal
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class RunInterrupted(Exception):
    """The run stopped on a signal; `saved` says whether it wrote a checkpoint on the way out.
    `exit_code` is the shell's convention for a process ended by that signal (130, 143)."""

    def __init__(self, signum: int, saved: bool, run_dir=None, epoch: int | None = None):
        self.signum, self.saved, self.run_dir, self.epoch = signum, saved, run_dir, epoch
        super().__init__(f"interrupted by {signal.Signals(signum).name}")

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signum).name


class StopRequest:
    """Context manager holding the first SIGINT / SIGTERM as a request (`signum`, None until
    one came); outside the main thread it installs nothing and `signum` stays None."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict = {}

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}

    def _handle(self, signum: int, frame) -> None:
        if self.signum is None:  # (the run prints one line when it has stopped)
            self.signum = signum
            return
        raise RunInterrupted(signum, saved=False)
