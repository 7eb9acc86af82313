"""The project's named run-stopping errors and the one NaN/inf check, in a leaf module (no
camrl_jax imports) so that every part of the loop can raise them: `camrl_jax.train` re-exports
`NonFiniteError`."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

# A training step's losses in the order they are computed: a NaN critic loss makes every later
# loss NaN too, so the first non-finite one is named.
METRIC_ORDER = ("critic_loss", "q_mean", "actor_loss", "regulariser", "alpha_loss", "alpha")


class NonFiniteError(RuntimeError):
    """A loss, action, observation or reward (in training or in an evaluation) became NaN or
    inf; the message names the task and the quantity. `experiments/run.py` exits 1 on it."""


def check_finite(values: dict, task_names: Sequence[str], when: str | Callable[[int], str]) -> None:
    """Raise `NonFiniteError` naming the quantity and the task of the first NaN/inf in `values`
    (`{quantity: [T, ...]}`, rows in `task_names` order; the losses of `METRIC_ORDER` first,
    the rest in their order). `when` ends the message ("after 40 env steps per task", "during
    evaluation ..."), or `when(t)` for the row `t` found. Integer and boolean values (discrete
    actions, uint8 frames) are always finite."""
    rank = lambda name: METRIC_ORDER.index(name) if name in METRIC_ORDER else len(METRIC_ORDER)
    for name in sorted(values, key=rank):
        x = np.asarray(values[name])
        if not np.issubdtype(x.dtype, np.inexact):
            continue
        bad = np.flatnonzero(~np.isfinite(x.reshape(len(task_names), -1)).all(axis=1))
        if bad.size:
            t = int(bad[0])
            raise NonFiniteError(
                f"non-finite {name} in task '{task_names[t]}' {when(t) if callable(when) else when}"
                "; stopping (everything written so far is kept)"
            )
