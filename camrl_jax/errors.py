"""The project's named run-stopping errors, in a leaf module (no camrl_jax imports) so that
every part of the loop can raise them: `camrl_jax.train` re-exports `NonFiniteError`."""

from __future__ import annotations


class NonFiniteError(RuntimeError):
    """A loss, action, observation or reward (in training or in an evaluation) became NaN or
    inf; the message names the task and the quantity. `experiments/run.py` exits 1 on it."""
