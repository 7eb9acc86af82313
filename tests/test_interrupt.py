"""SIGINT / SIGTERM: the run stops at the end of the epoch, saves, prints one line naming the
command that resumes it, and `--out <run>` alone finishes it (issue: runs a user never loses).

A real run stopped by Ctrl-C, then resumed: `test_resume.py`, in
`test_interrupted_and_killed_run_resumes_exactly`.
"""

from __future__ import annotations

import os
import signal

import pytest

from camrl_jax.interrupt import RunInterrupted, StopRequest


def test_the_first_signal_is_a_request_and_the_second_stops_at_once():
    before = signal.getsignal(signal.SIGINT)
    with StopRequest() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.signum == signal.SIGTERM  # noted, nothing raised
        with pytest.raises(RunInterrupted) as exc:
            os.kill(os.getpid(), signal.SIGINT)
    assert not exc.value.saved and exc.value.exit_code == 130
    assert signal.getsignal(signal.SIGINT) is before  # the handlers are restored
