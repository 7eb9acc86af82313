"""What an epoch is: parallel mode for every algorithm but CAMRL, whose schedule (Algorithm 1) is
`camrl_jax.camrl.schedule.CAMRLSchedule` with the same interface."""

from __future__ import annotations


class ParallelSchedule:
    """Every epoch trains all tasks together (SPEC section 2): the env loop's parallel epoch."""

    kind = "parallel"

    def __init__(self, loop):
        self.loop = loop

    def epoch(self, epoch: int) -> dict:
        return self.loop.parallel_epoch()

    def checkpoint_arrays(self) -> dict:
        return {}

    def checkpoint_host(self) -> dict:
        return {}

    def load(self, arrays: dict, host: dict) -> None:
        """Nothing of its own to restore."""

    def describe(self) -> dict:
        return {}
